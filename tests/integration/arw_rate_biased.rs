//! The rate-biased ARW recipe on simulated recordings with known truth (methods.md 4-7, 9).
//!
//! A recording is 200 Hz, 60 deg/s about the vertical inner axis after 5 s at rest and a
//! spin-up, with the Earth rate, nine periodic errors per gyro, turntable rate ripple, a 1 ms
//! turntable delay, 1 arcsec pulses, and the temperature trend. The 5-hour, 16-seed study is
//! `#[ignore]` (CI runs it in release); a 40-minute run checks the chain on every `cargo test`.
//!
//! The studies switch the simulator's bias instability off (the case: ARW 0.00033
//! deg/sqrt(h), 1 arcsec pulses, nine harmonics, 1 ms delay, spin-up, temperature trend): a
//! Gauss-Markov instability of 0.002 deg/h with a 600 s correlation time is, beyond its
//! correlation time, white noise of 0.0012 deg/sqrt(h), and sits exactly in the octaves
//! (256-2048 s) that carry the rate-biased ARW under the quantisation; no 5-term model can
//! separate the two (see the issue note for the numbers). `SAGNAC_SIM_EXTRA` replaces that
//! default (e.g. `SAGNAC_SIM_EXTRA=""` for the simulator's defaults).

use sagnac_engine::config::{UnsetVars, parse_pipeline};
use sagnac_engine::diagnostic::SourceFile;
use sagnac_engine::exec::{NoProgress, RunOutput, execute_into};
use sagnac_engine::plan::plan_pipeline;
use sagnac_engine::stage::CreateCtx;
use sagnac_engine::table::Table;
use sagnac_stages::kernels::simulate::{SimParams, Truth, simulate};

/// Injected rate-biased ARW per gyro (simulator default), deg/sqrt(h).
const N_TRUE: f64 = 0.00033;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    /// The shipped recipe.
    Shipped,
    /// Without the harmonic fit: the detrend reads the revolutions directly.
    NoHarmonicFit,
    /// The Allan variance at 1-s taus from the full-rate residual (all start offsets).
    AllOffsets,
}

fn sim_params(seed: u64, duration_s: f64) -> String {
    format!(
        "seed = {seed}, duration_s = {duration_s}, mode = \"rate_biased\", inner_rate_deg_s = 60.0, accelerometers = false{}",
        std::env::var("SAGNAC_SIM_EXTRA")
            .unwrap_or_else(|_| ", bias_instability_deg_h = [0.0, 0.0, 0.0]".to_owned())
    )
}

/// The shipped recipe with the simulator as its source instead of a file.
pub fn recipe(seed: u64, duration_s: f64, variant: Variant) -> String {
    let shipped =
        std::fs::read_to_string(super::common::repo().join("pipelines/arw_rate_biased.toml"))
            .unwrap();
    let source = format!(
        "[stages.read]\ntype = \"simulate\"\nparams = {{ {} }}\n",
        sim_params(seed, duration_s)
    );
    let start = shipped.find("[stages.read]").unwrap();
    let end = start + shipped[start..].find("\n\n").unwrap() + 1;
    let text = format!("{}{source}{}", &shipped[..start], &shipped[end..]);
    match variant {
        Variant::Shipped => text,
        Variant::NoHarmonicFit => text.replace(
            "inputs = [\"harmonic_fit.residual\"]",
            "inputs = [\"revolution\"]",
        ),
        Variant::AllOffsets => text
            .replace(
                "[stages.adev]\ntype = \"allan\"\ninputs = [\"average\"]",
                "[stages.adev]\ntype = \"allan\"\ninputs = [\"detrend.residual\"]",
            )
            .replace("taus = \"octave\" }", "taus = \"octave\", base_s = 1.0 }"),
    }
}

pub struct Outcome {
    pub out: RunOutput,
    pub truth: Truth,
    /// Where the plots went.
    pub plots: tempfile::TempDir,
}

impl Outcome {
    pub fn table(&self, name: &str) -> &Table {
        &self
            .out
            .results
            .iter()
            .find(|(n, _)| n == name)
            .unwrap_or_else(|| panic!("no result `{name}`"))
            .1
    }

    pub fn f64s(&self, table: &str, column: &str) -> Vec<f64> {
        self.table(table).f64_values(column).unwrap()
    }
}

pub fn run(seed: u64, duration_s: f64, variant: Variant) -> Outcome {
    let text = recipe(seed, duration_s, variant);
    let config =
        parse_pipeline(&SourceFile::new("arw_rb.toml", text), &[], UnsetVars::Error).unwrap();
    let registry = sagnac_stages::builtin_registry();
    let planned =
        plan_pipeline(config, &registry, &CreateCtx::default()).unwrap_or_else(|d| panic!("{d}"));
    // The recipe draws its plots into the result directory.
    let plots = tempfile::tempdir().unwrap();
    let out = execute_into(&planned, &[], 65_536, Some(plots.path()), &NoProgress)
        .unwrap_or_else(|e| panic!("{e}"));
    // The same parameters through the simulator kernel give the truth (it is deterministic).
    let mut table: toml::Table =
        toml::from_str(&format!("p = {{ {} }}", sim_params(seed, duration_s))).unwrap();
    let params: SimParams = table
        .remove("p")
        .expect("inline table")
        .try_into()
        .expect("simulator parameters");
    let truth = simulate(&SimParams {
        duration_s: 1.0,
        ..params.clone()
    })
    .unwrap()
    .truth;
    let truth = Truth { params, ..truth };
    Outcome { out, truth, plots }
}

#[test]
fn forty_minute_run_recovers_delay_harmonics_and_arw() {
    let o = run(5, 2400.0, Variant::Shipped);
    // Delay: 1 ms injected, observable from the spin-up; methods.md 4 asks for 10 us.
    let delay = o.f64s("sync.delay", "delay_s")[0];
    let delay_std = o.f64s("sync.delay", "delay_std_s")[0];
    assert!(
        (delay - o.truth.params.delay_s).abs() < 1e-5,
        "delay {delay} +- {delay_std}"
    );
    let n = o.f64s("fit", "N");
    let n_err = o.f64s("fit", "N_err");
    for plot in ["adev", "spectrum", "trend", "sync"] {
        for ext in ["svg", "png"] {
            let f = o.plots.path().join(format!("{plot}.{ext}"));
            assert!(f.is_file(), "{} missing", f.display());
        }
    }
    for g in 0..3 {
        assert!(
            (n[g] - N_TRUE).abs() <= 3.0 * n_err[g],
            "gyro {g}: N = {} +- {}",
            n[g],
            n_err[g]
        );
    }
    // What the recipe chose is a note; a warning is kept for what the data lost (the rest and
    // spin-up rows `revolution` drops), so a clean run's warnings are few and meaningful.
    let (notes, warnings) = (o.out.notes.join("\n"), o.out.warnings.join("\n"));
    for note in ["spectrum: spectrum of revolutions", "detrend: "] {
        assert!(
            notes.contains(note),
            "`{note}` not among the notes:\n{notes}"
        );
    }
    assert!(
        !warnings.contains("spectrum:") && !warnings.contains("detrend:"),
        "{warnings}"
    );
    assert!(warnings.contains("revolution: "), "{warnings}");
    assert!(
        !warnings.contains(" 1 whole revolutions"),
        "singular: {warnings}"
    );
}

/// Mean, standard error of the mean and scatter of `v`.
fn stats(v: &[f64]) -> (f64, f64, f64) {
    let k = v.len() as f64;
    let mean = v.iter().sum::<f64>() / k;
    let sd = (v.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (k - 1.0)).sqrt();
    (mean, sd / k.sqrt(), sd)
}

#[test]
#[ignore = "16 five-hour recordings, three recipe variants: run in release (`cargo test --release -- --ignored`)"]
fn five_hour_runs_over_sixteen_seeds_are_unbiased_and_covered() {
    let mut errors = Vec::new();
    let mut sigmas = Vec::new();
    let mut outside = Vec::new();
    let mut delay_errors = Vec::new();
    let mut bare = Vec::new();
    let mut offsets = Vec::new();
    let mut offsets_z = Vec::new();
    for seed in 1..=16 {
        let o = run(seed, 18_000.0, Variant::Shipped);
        let delay = o.f64s("sync.delay", "delay_s")[0];
        delay_errors.push(delay - o.truth.params.delay_s);
        let (n, n_err) = (o.f64s("fit", "N"), o.f64s("fit", "N_err"));
        for g in 0..3 {
            let e = n[g] - N_TRUE;
            if e.abs() > 3.0 * n_err[g] {
                outside.push((seed, g, n[g], n_err[g]));
            }
            errors.push(e);
            sigmas.push(n_err[g]);
        }
        drop(o);
        // The Allan variance from every start offset (methods.md 12.2) on every seed; the
        // recipe without the harmonic fit on the first six (its effect is gross).
        let o = run(seed, 18_000.0, Variant::AllOffsets);
        let (n_all, err_all) = (o.f64s("fit", "N"), o.f64s("fit", "N_err"));
        for g in 0..3 {
            offsets.push(n_all[g] - N_TRUE);
            offsets_z.push(((n_all[g] - N_TRUE) / err_all[g]).abs());
        }
        drop(o);
        if seed <= 6 {
            let o = run(seed, 18_000.0, Variant::NoHarmonicFit);
            bare.extend(o.f64s("fit", "N").iter().map(|n| n - N_TRUE));
        }
    }
    let (mean, se, sd) = stats(&errors);
    let mean_sigma = sigmas.iter().sum::<f64>() / sigmas.len() as f64;
    let (bare_mean, _, bare_sd) = stats(&bare);
    let (off_mean, off_se, off_sd) = stats(&offsets);
    let worst_delay = delay_errors.iter().fold(0.0_f64, |a, d| a.max(d.abs()));
    let off_outside = offsets_z.iter().filter(|&&z| z > 3.0).count();
    eprintln!(
        "rate-biased 5 h, {} runs: mean error {:+.2} % (SE {:.2} %), scatter {:.2} %, mean reported sigma {:.2} %, outside 3 sigma {}; \
         without harmonic fit {:+.1} % (scatter {:.1} %); all start offsets {:+.2} % (SE {:.2} %, scatter {:.2} %, outside 3 sigma {}); worst delay error {:.2} us",
        errors.len(),
        100.0 * mean / N_TRUE,
        100.0 * se / N_TRUE,
        100.0 * sd / N_TRUE,
        100.0 * mean_sigma / N_TRUE,
        outside.len(),
        100.0 * bare_mean / N_TRUE,
        100.0 * bare_sd / N_TRUE,
        100.0 * off_mean / N_TRUE,
        100.0 * off_se / N_TRUE,
        100.0 * off_sd / N_TRUE,
        off_outside,
        1e6 * worst_delay,
    );
    // No detectable bias: within two standard errors of the mean plus 1 %. (Before Q was taken
    // from the pulse weight and the fit started at 64 s, this was -6.5 % +- 1.8 %.)
    assert!(
        mean.abs() <= 2.0 * se + 0.01 * N_TRUE,
        "bias {mean} (SE {se}), limit 2 SE + 1 %"
    );
    // Coverage. With calibrated Gaussian errors a run falls outside its 3 sigma with
    // probability 0.27 %: among 48 runs none does with probability 88 %, at most one with
    // 99.2 %. "Every run inside" would fail one honest study in eight, so the test allows one
    // (binomial, 0.8 % false alarm) and checks the calibration itself: the fraction inside
    // 1 sigma within 3 binomial standard deviations of 68.3 %, and nothing beyond 4 sigma.
    let z: Vec<f64> = errors
        .iter()
        .zip(&sigmas)
        .map(|(e, s)| (e / s).abs())
        .collect();
    let k = z.len() as f64;
    let inside1 = z.iter().filter(|&&v| v <= 1.0).count() as f64 / k;
    let inside2 = z.iter().filter(|&&v| v <= 2.0).count() as f64 / k;
    let worst_z = z.iter().copied().fold(0.0, f64::max);
    eprintln!(
        "coverage: {:.1} % inside 1 sigma, {:.1} % inside 2 sigma, worst |z| {worst_z:.2}; outside 3 sigma: {outside:?}",
        100.0 * inside1,
        100.0 * inside2
    );
    assert!(
        outside.len() <= 1,
        "runs outside their 3 sigma: {outside:?}"
    );
    assert!(worst_z < 4.0, "a run at {worst_z:.2} sigma");
    let p1 = 0.682_7;
    let band = 3.0 * (p1 * (1.0 - p1) / k).sqrt();
    assert!(
        (inside1 - p1).abs() <= band,
        "{inside1} of the runs inside 1 sigma, expected {p1} +- {band}"
    );
    assert!(worst_delay < 1e-5, "delay error {worst_delay} s");
    // The method matters: without the harmonic fit the rotation lines reach the Allan
    // variance and the mean N moves by many standard errors of the two means.
    let (_, bare_se, _) = stats(&bare);
    let shift = (bare_mean - mean).abs();
    let shift_se = se.hypot(bare_se);
    assert!(
        shift > 5.0 * shift_se,
        "without harmonic fit N moves by {shift} (SE {shift_se})"
    );
}
