//! `sagnac demo`: simulate a recording, run the ARW recipe of its mode on it and print
//! recovered against injected ARW per gyro. The default is the paper's headline case, a
//! 5-hour rate-biased recording at 60 deg/s; `--mode dithered` runs a 2-hour dithered one.

use crate::stdout::outln;
use std::path::Path;
use std::process::ExitCode;

use arrow::array::{AsArray, Float64Array};
use sagnac_engine::Registry;
use sagnac_engine::exec::NoProgress;
use sagnac_engine::runner::{RunRequest, run as run_pipeline};

use crate::simulate_cmd::write_recording;
use sagnac_stages::kernels::simulate::preset;

/// The recipes the demo runs (the files in `pipelines/`).
const DITHERED: &str = include_str!("../pipelines/arw_dithered.toml");
const RATE_BIASED: &str = include_str!("../pipelines/arw_rate_biased.toml");

/// Which demo.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DemoMode {
    RateBiased,
    Dithered,
}
/// Seed of the demo recording.
const DEMO_SEED: u64 = 20_191_104;

pub fn run(registry: &Registry, out: &Path, mode: DemoMode) -> ExitCode {
    match demo(registry, out, mode) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(1)
        }
    }
}

fn demo(registry: &Registry, out: &Path, mode: DemoMode) -> Result<(), String> {
    let start = std::time::Instant::now();
    let (preset_name, recipe_name, recipe_text) = match mode {
        DemoMode::RateBiased => ("rate_biased", "arw_rate_biased.toml", RATE_BIASED),
        DemoMode::Dithered => ("dithered", "arw_dithered.toml", DITHERED),
    };
    let is_demo = ["arw_dithered.toml", "arw_rate_biased.toml"]
        .iter()
        .any(|f| out.join(f).is_file());
    if out.exists() && !is_demo {
        return Err(format!(
            "{} exists and is not a sagnac demo directory; choose another --out",
            out.display()
        ));
    }
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let mut params = preset(preset_name).expect("preset exists");
    params.seed = DEMO_SEED;
    let recording = out.join("recording.parquet");
    eprintln!(
        "simulating {} s of {preset_name} data at 200 Hz (seed {DEMO_SEED}) ...",
        params.duration_s
    );
    let truth = write_recording(&params, &recording)?;
    let recipe = out.join(recipe_name);
    std::fs::write(&recipe, recipe_text).map_err(|e| format!("{}: {e}", recipe.display()))?;
    eprintln!("running {} ...", recipe.display());
    let req = RunRequest {
        pipeline: recipe,
        inputs: vec![recording.clone()],
        sets: Vec::new(),
        out: out.join("results"),
        threads: None,
        shard: None,
    };
    let report = run_pipeline(&req, registry, &NoProgress).map_err(|e| e.to_string())?;
    let results = report.files[0].outcome.as_ref().map_err(Clone::clone)?;
    let fit = &results
        .iter()
        .find(|(n, _)| n == "fit")
        .ok_or("the recipe has no `fit` result")?
        .1;
    let b = fit.to_batch().map_err(|e| e.to_string())?;
    let col = |name: &str| -> Result<Float64Array, String> {
        Ok(b.column_by_name(name)
            .ok_or_else(|| format!("`fit` has no column `{name}`"))?
            .as_primitive::<arrow::datatypes::Float64Type>()
            .clone())
    };
    let channel = b
        .column_by_name("channel")
        .ok_or("no channel")?
        .as_string::<i32>()
        .clone();
    let (n, n_err, q) = (col("N")?, col("N_err")?, col("Q")?);
    match mode {
        DemoMode::RateBiased => {
            outln!(
                "ARW of three RLGs in rate-biased mode, {} h at 200 Hz and {} deg/s: delay compensated, rotation harmonics and temperature trend removed, 1-s averages, weighted NNLS Allan fit",
                params.duration_s / 3600.0,
                params.inner_rate_deg_s
            );
            if let Some((_, d)) = results.iter().find(|(n, _)| n == "sync.delay") {
                let v = d.f64_values("delay_s").unwrap_or_default();
                let e = d.f64_values("delay_std_s").unwrap_or_default();
                if let (Some(v), Some(e)) = (v.first(), e.first()) {
                    outln!(
                        "turntable delay: {:.4} +- {:.4} ms (injected {:.4} ms)",
                        1e3 * v,
                        1e3 * e,
                        1e3 * truth.delay_s
                    );
                }
            }
        }
        DemoMode::Dithered => outln!(
            "ARW of three RLGs in dithered mode, {} h at 200 Hz, 1-s averages, weighted NNLS Allan fit",
            params.duration_s / 3600.0
        ),
    }
    outln!();
    outln!(
        "  gyro    injected N      recovered N (1 sigma)        error   in 3 sigma   Q [arcsec] (w/sqrt(12))"
    );
    outln!("          [deg/sqrt(h)]   [deg/sqrt(h)]");
    for i in 0..b.num_rows() {
        let injected = truth.arw_deg_rth[i];
        let err = n.value(i) - injected;
        outln!(
            "  {:6}  {:<14.6}  {:.6} +- {:.6}       {:+6.1} %   {:<10}   {:.3} ({:.3})",
            channel.value(i),
            injected,
            n.value(i),
            n_err.value(i),
            100.0 * err / injected,
            if err.abs() <= 3.0 * n_err.value(i) {
                "yes"
            } else {
                "NO"
            },
            q.value(i),
            truth.pulse_weight_arcsec[i] / 12f64.sqrt(),
        );
    }
    outln!();
    if matches!(mode, DemoMode::RateBiased) {
        outln!(
            "(rate-biased: Q is held at the counter's w/sqrt(12) and N fitted from 64 s; see pipelines/arw_rate_biased.toml)"
        );
    }
    outln!("recording: {}", recording.display());
    outln!(
        "results:   {} (Allan deviation in adev.parquet, fit in fit.parquet, plots as SVG)",
        report.out_dir.display()
    );
    outln!("finished in {:.1} s", start.elapsed().as_secs_f64());
    Ok(())
}
