//! The alignment experiment's Monte Carlo (methods.md 8, validation): independent sets of 15
//! simulated alignment runs per mode with known horizontal ARW and every other error off,
//! each set through `pipelines/alignment_experiment.toml` as a user runs it (the files on disk,
//! one fan-in over them). Over the sets: the bias and scatter of every form's N, whether the
//! reported `N_std` covers the set-to-set scatter, and the rate-biased over dithered ratio
//! against the simulated one.
//!
//! Conditions are drawn per set: latitude U(20, 60) deg, dithered ARW log-U(0.0006, 0.002)
//! deg/sqrt(h) with the rate-biased ARW a third of it (methods.md 7), accelerometer VRW
//! U(2, 10) ug/sqrt(Hz), turntable delay U(0.5, 3) ms; per run a seed and the inner gimbal's
//! start angle U(0, 360) deg.

use std::fmt::Write as _;
use std::path::Path;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::Value;

use super::common::{recipe_path, sagnac};

/// Runs per set (methods.md 8: the paper's 15).
const RUNS: usize = 15;
/// The forms of Eq. 19 the fit reports, in its order.
const FORMS: [&str; 3] = ["additive", "rss", "one_term"];

/// One set's fit of one mode: N and `N_std` per form, relative to the simulated N.
struct SetFit {
    rel: [f64; 3],
    rel_std: [f64; 3],
    sigma0_arcsec: [f64; 3],
    /// The filter's own heading std over Eq. 19's ideal one, mean over runs, at the first and
    /// the last T: what the filter expects of the spread beyond the ARW's part.
    filter_excess: [f64; 2],
}

fn simulate_runs(dir: &Path, mode: &str, arw: f64, cond: &Condition, rng: &mut ChaCha8Rng) {
    for k in 0..RUNS {
        let seed: u32 = rng.random();
        let start: f64 = rng.random_range(0.0..360.0);
        let sets = [
            format!("seed={seed}"),
            format!("mode={mode}"),
            format!("arw_deg_rth=[{arw}, {arw}, {arw}]"),
            format!("latitude_deg={}", cond.latitude_deg),
            format!("acc_vrw_ug_rthz={}", cond.vrw_ug),
            format!("delay_s={}", cond.delay_s),
            format!("inner_start_deg={start}"),
            // Every other error off (methods.md 8's validation): the fit's N is then the
            // simulated one. Pulses of 0.01" leave quantisation 1e-3 of the ARW's share.
            "pulse_weight_arcsec=[0.01, 0.01, 0.01]".to_owned(),
            "bias_deg_h=[0, 0, 0]".to_owned(),
            "bias_instability_deg_h=[0, 0, 0]".to_owned(),
            "rrw_deg_h_rth=[0, 0, 0]".to_owned(),
            "temperature_trend=false".to_owned(),
            "harmonics=[]".to_owned(),
            "rate_ripple=[]".to_owned(),
            "lock_in_deg_s=0".to_owned(),
            "sf_run_scatter_ppm=[0, 0]".to_owned(),
            // The preset's b'-frame errors (the paper's mode differences, which a calibration
            // removes): a z bias of 0.02 deg/h alone moves the mean heading by 30".
            "sf_error_ppm=[0, 0, 0]".to_owned(),
            "misalignment_arcsec=[0, 0, 0, 0, 0]".to_owned(),
            "bprime_bias_deg_h=[0, 0, 0]".to_owned(),
            "sf_drift_ppm=0".to_owned(),
        ];
        let name = format!("run{k:02}.parquet");
        let mut args = vec!["simulate", "--preset", "alignment", "--out", name.as_str()];
        for s in &sets {
            args.extend(["--set", s.as_str()]);
        }
        let o = sagnac(dir, &args);
        assert_eq!(o.code, 0, "simulate: {}", o.stderr);
    }
}

struct Condition {
    latitude_deg: f64,
    arw_dithered: f64,
    vrw_ug: f64,
    delay_s: f64,
}

/// One set of runs of one mode through the recipe: the fit per form.
fn one_set(dir: &Path, mode: &str, arw: f64, cond: &Condition, rng: &mut ChaCha8Rng) -> SetFit {
    let runs = dir.join(mode);
    std::fs::create_dir_all(&runs).unwrap();
    simulate_runs(&runs, mode, arw, cond, rng);
    let recipe = recipe_path("alignment_experiment.toml");
    let arw_set = format!("arw={arw}");
    let o = sagnac(
        &runs,
        &[
            "run",
            &recipe,
            "-i",
            "run*.parquet",
            "-o",
            "out",
            "--set",
            &arw_set,
            "--format",
            "json",
        ],
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    let s: Value = serde_json::from_str(&o.stdout).unwrap();
    let fit = s["results"]["alignment_fit"].as_array().unwrap();
    let spread = s["results"]["spread"].as_array().unwrap();
    assert_eq!(spread.len(), 8, "T = 12, 16, ..., 40 min");
    assert!(spread.iter().all(|r| r["sources"] == RUNS), "{spread:?}");
    // The base heading's mean across runs is the table's (north), within its standard error.
    for r in spread {
        let (mean, std) = (num(&r["mean_arcsec"]), num(&r["std_arcsec"]));
        assert!(
            mean.abs() < 4.0 * std / (RUNS as f64).sqrt(),
            "mean {mean}\" std {std}\" at {} min",
            r["T_min"]
        );
    }
    let mut out = SetFit {
        rel: [0.0; 3],
        rel_std: [0.0; 3],
        sigma0_arcsec: [0.0; 3],
        filter_excess: filter_excess(&runs.join("out/fine.parquet"), arw, cond.latitude_deg),
    };
    for (k, form) in FORMS.iter().enumerate() {
        let row = fit.iter().find(|r| r["form"] == *form).unwrap();
        out.rel[k] = num(&row["N"]) / arw;
        out.rel_std[k] = num(&row["N_std"]) / arw;
        out.sigma0_arcsec[k] = num(&row["sigma0_arcsec"]);
    }
    std::fs::remove_dir_all(&runs).unwrap();
    out
}

/// The filter's heading std at 12 and 40 min over `N / (W_ie cos L sqrt(T))`, mean over runs.
fn filter_excess(fine: &Path, arw: f64, latitude_deg: f64) -> [f64; 2] {
    use arrow::array::{Array, Float64Array};
    let file = std::fs::File::open(fine).unwrap();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap();
    let (mut sums, mut counts) = ([0.0; 2], [0.0; 2]);
    let w_ie_deg_h = 15.041_067;
    for batch in reader {
        let batch = batch.unwrap();
        let col = |name: &str| {
            batch
                .column_by_name(name)
                .unwrap()
                .as_any()
                .downcast_ref::<Float64Array>()
                .unwrap()
                .clone()
        };
        let (elapsed, std) = (col("elapsed"), col("heading_std"));
        for r in 0..elapsed.len() {
            for (k, t_min) in [12.0, 40.0].iter().enumerate() {
                if (elapsed.value(r) - t_min * 60.0).abs() < 0.5 {
                    let ideal = arw
                        / (w_ie_deg_h
                            * latitude_deg.to_radians().cos()
                            * (t_min / 60.0_f64).sqrt());
                    sums[k] += std.value(r).to_radians() / ideal;
                    counts[k] += 1.0;
                }
            }
        }
    }
    [sums[0] / counts[0], sums[1] / counts[1]]
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

fn std(x: &[f64]) -> f64 {
    let m = mean(x);
    (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() - 1) as f64).sqrt()
}

fn rms(x: &[f64]) -> f64 {
    (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64).sqrt()
}

#[test]
#[ignore = "24 sets x 2 modes x 15 runs of 40 min (7 min): run in release (`cargo test --release -- --ignored`)"]
fn over_independent_sets_of_15_runs_the_fits_recover_the_arw_with_honest_uncertainty() {
    let sets: usize = std::env::var("SAGNAC_ALIGN_SETS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(24);
    let dir = tempfile::tempdir().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(16);
    let modes = ["dithered", "rate_biased"];
    let mut fits: Vec<[SetFit; 2]> = Vec::new();
    let mut table = String::new();
    for set in 0..sets {
        let cond = Condition {
            latitude_deg: rng.random_range(20.0..60.0),
            arw_dithered: (rng.random_range(0.0006_f64.ln()..0.002_f64.ln())).exp(),
            vrw_ug: rng.random_range(2.0..10.0),
            delay_s: rng.random_range(0.0005..0.003),
        };
        let pair = modes.map(|mode| {
            let arw = if mode == "dithered" {
                cond.arw_dithered
            } else {
                cond.arw_dithered / 3.0
            };
            one_set(dir.path(), mode, arw, &cond, &mut rng)
        });
        let _ = writeln!(
            table,
            "set {set:2}: L {:4.1} N_d {:.5} | dithered N/N_true {:.3} {:.3} {:.3} | rate-biased {:.3} {:.3} {:.3} | sigma0 {:.1}\" {:.1}\"",
            cond.latitude_deg,
            cond.arw_dithered,
            pair[0].rel[0],
            pair[0].rel[1],
            pair[0].rel[2],
            pair[1].rel[0],
            pair[1].rel[1],
            pair[1].rel[2],
            pair[0].sigma0_arcsec[0],
            pair[1].sigma0_arcsec[0],
        );
        fits.push(pair);
    }
    eprintln!("{table}");
    for (m, mode) in modes.iter().enumerate() {
        let e12: Vec<f64> = fits.iter().map(|f| f[m].filter_excess[0]).collect();
        let e40: Vec<f64> = fits.iter().map(|f| f[m].filter_excess[1]).collect();
        eprintln!(
            "{mode:11}: the filter's heading std over Eq. 19's, mean over sets: {:.3} at 12 min, {:.3} at 40 min",
            mean(&e12),
            mean(&e40)
        );
    }
    let n = fits.len() as f64;
    let mut failures = Vec::new();
    for (m, mode) in modes.iter().enumerate() {
        for (k, form) in FORMS.iter().enumerate() {
            let rel: Vec<f64> = fits.iter().map(|f| f[m].rel[k]).collect();
            let reported: Vec<f64> = fits.iter().map(|f| f[m].rel_std[k]).collect();
            let (bias, scatter, stated) = (mean(&rel) - 1.0, std(&rel), rms(&reported));
            let se = scatter / n.sqrt();
            eprintln!(
                "{mode:11} {form:8}: N/N_true - 1 = {bias:+.3} +- {se:.3} (se), scatter {scatter:.3}, reported std {stated:.3} (ratio {:.2})",
                stated / scatter
            );
            if *form == "one_term" && bias.abs() > 2.0 * se {
                failures.push(format!("{mode} one_term biased {bias:+.3} (se {se:.3})"));
            }
            if (stated / scatter - 1.0).abs() > 0.25 {
                failures.push(format!(
                    "{mode} {form}: reported std {stated:.3} against scatter {scatter:.3}"
                ));
            }
        }
    }
    // Rate-biased over dithered, one-term, as a user would form it from the two fits (first
    // order, independent sets); the simulated ratio is 1/3 in every set. Judged in logs, whose
    // mean is not biased by the scatter of the denominator as the ratio's is.
    let log_ratio: Vec<f64> = fits
        .iter()
        .map(|f| (f[1].rel[2] / f[0].rel[2] / 3.0).ln())
        .collect();
    let z: Vec<f64> = fits
        .iter()
        .zip(&log_ratio)
        .map(|(f, lr)| {
            let e = ((f[1].rel_std[2] / f[1].rel[2]).powi(2)
                + (f[0].rel_std[2] / f[0].rel[2]).powi(2))
            .sqrt();
            (lr - (1.0_f64 / 3.0).ln()) / e
        })
        .collect();
    let (m, se) = (mean(&log_ratio).exp(), std(&log_ratio) / n.sqrt());
    eprintln!(
        "rate-biased / dithered (one term): geometric mean {m:.4} (log se {se:.3}), simulated 0.3333; rms z of the per-set ratio against its stated std {:.2}",
        rms(&z)
    );
    if (mean(&log_ratio) - (1.0_f64 / 3.0).ln()).abs() > 2.0 * se {
        failures.push(format!("ratio {m:.4} (log se {se:.3}) against 1/3"));
    }
    assert!(failures.is_empty(), "{failures:#?}");
}
