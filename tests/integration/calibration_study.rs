//! Monte Carlo of `pipelines/calibration_3step.toml` (methods.md 3.5 item 4): pairs of step-1
//! and step-3 records drawn over the conditions a lab's differ in (pulse weight, turntable
//! delay, ARW, the inner axis's start angle, rows lost on the link, the outer axis turning one
//! way or reversing, bias instability), each calibrated with three passes. Per parameter and condition: the RMS
//! error against the injected b' errors (the real gyros' constant biases included, as the
//! b-frame sees them), against methods.md 3.5's tolerances, and the fraction of runs inside 3
//! reported sigma.
//!
//! The lock-in law and the run-to-run scale-factor scatter are in every record, and the truth
//! compared with is what they make of the b' errors ([`effective_truth`]). Left out because
//! the b' model has no constant they could be compared to: the thermal scale-factor drift and
//! the temperature trend of the bias (a scale factor and a bias that change during the
//! record).
//!
//! `#[ignore]`d (CI runs it in release): `SAGNAC_CAL_RUNS` sets the number of record pairs
//! (default 24).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use parquet::arrow::arrow_reader::{ArrowReaderMetadata, ArrowReaderOptions};
use sagnac_stages::kernels::simulate::Truth;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use sagnac_stages::turntable::compensate::c_b_a;

use super::calibration_3step::{REVERSING_OUTER, calibrate, row, simulate, truth};

/// methods.md 3.5's Monte Carlo tolerances, by parameter and the domain it came from.
fn tolerance(name: &str, domain: &str) -> f64 {
    match (name, domain) {
        ("dK_z", _) => 0.1,
        ("eps_z" | "eps_x" | "eps_y", _) => 0.003,
        ("dK_x" | "dK_y", _) => 0.2,
        ("gamma_yx", "velocity") => 2.0,
        (_, _) => 0.05,
    }
}

/// The constant biases of the real gyros (deg/h) as the b-frame sees them: `C_a^b b`, the
/// transpose of the recording format's nominal `C_b^a` (orthonormal).
fn real_bias_in_b(b: [f64; 3]) -> [f64; 3] {
    let c = gyro_axes();
    std::array::from_fn(|j| (0..3).map(|i| c[i][j] * b[i]).sum())
}

/// The nominal gyro axes in the b-frame (rows of the recording format's `C_b^a`).
fn gyro_axes() -> [[f64; 3]; 3] {
    c_b_a(
        (1.0 / 3f64.sqrt()).acos().to_degrees(),
        &[0.0, 120.0, 240.0],
    )
}

/// The truth a simulated Parquet file carries in its metadata.
fn record_truth(path: &Path) -> Truth {
    let file = std::fs::File::open(path).unwrap();
    let md = ArrowReaderMetadata::load(&file, ArrowReaderOptions::new()).unwrap();
    serde_json::from_str(&md.schema().metadata()["truth"]).unwrap()
}

/// The b' errors as the records show them, with a rate-biased gyro's scale factor that
/// depends on its input rate (methods.md 2).
///
/// * Lock-in: a gyro's apparent scale factor at input rate `W` is `sqrt(1 - (W_L / W)^2)`, so
///   its rate error is about `-W_L^2 / (2 W)`. Under the inner rate alone every gyro sees
///   `W = Omega_1 / sqrt(3)`: a scale-factor error `k_main = -(W_L / W)^2 / 2` on all three,
///   which the b-frame sees as `dK_z` (their axes sum to `I`). What the outer rate adds to a
///   gyro's input, it reads with the slope of that error, `k_diff = +(W_L / W)^2 / 2`: the
///   step-3 scale factors `dK_x`, `dK_y`.
/// * Run scatter: offsets `k_i` per gyro and run, the b-frame matrix `M = sum k_i a_i a_i^T`.
///   The step-1 record's run gives `dK_z`, `gamma_xz`, `gamma_yz` (`M_zz`, `M_xz`, `M_yz`), the
///   step-3 record's `dK_x`, `dK_y`, `gamma_zx`, `gamma_zy` (`M_xx`, `M_yy`, `M_zx`, `M_zy`) and
///   `gamma_yx = M_yx + M_xy`: `gamma_xy = 0` defines the frame, so the inner angle's offset
///   takes up `M_xy` and hands it to the y row.
fn effective_truth(
    truth: &[(&'static str, f64)],
    one: &Truth,
    three: &Truth,
) -> Vec<(&'static str, f64)> {
    let axes = gyro_axes();
    let ppm_to_arcsec = 1e-6 / (1.0f64 / 3600.0).to_radians();
    // The b-frame matrix of a record's run offsets (ppm); a record is one run.
    let m = |t: &Truth| -> [[f64; 3]; 3] {
        assert!(
            t.sf_runs.len() <= 1,
            "one run per step record: {:?}",
            t.sf_runs
        );
        let k = t.sf_runs.first().map_or([0.0; 3], |r| r.offset_ppm);
        std::array::from_fn(|r| {
            std::array::from_fn(|c| (0..3).map(|i| k[i] * axes[i][r] * axes[i][c]).sum())
        })
    };
    let (m1, m3) = (m(one), m(three));
    let lock = |t: &Truth| {
        let omega = t.sf_runs.first().map_or(60.0, |r| r.max_rate_deg_s) / 3f64.sqrt();
        0.5 * (t.params.lock_in_deg_s / omega).powi(2) * 1e6
    };
    let (k_main, k_diff) = (-lock(one), lock(three));
    truth
        .iter()
        .map(|&(name, v)| {
            let add = match name {
                "dK_z" => k_main + m1[2][2],
                "gamma_xz" => m1[0][2] * ppm_to_arcsec,
                "gamma_yz" => m1[1][2] * ppm_to_arcsec,
                "dK_x" => k_diff + m3[0][0],
                "dK_y" => k_diff + m3[1][1],
                "gamma_yx" => (m3[1][0] + m3[0][1]) * ppm_to_arcsec,
                "gamma_zx" => m3[2][0] * ppm_to_arcsec,
                "gamma_zy" => m3[2][1] * ppm_to_arcsec,
                _ => 0.0,
            };
            (name, v + add)
        })
        .collect()
}

#[derive(Debug, Clone)]
struct Condition {
    seed: u64,
    reversing: bool,
    instability: bool,
    pulse_arcsec: f64,
    delay_s: f64,
    arw: f64,
    start_deg: f64,
    drops_per_hour: f64,
    lock_in_deg_s: f64,
}

impl Condition {
    fn draw(k: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(1000 + k);
        Self {
            seed: 1000 + k,
            reversing: k.is_multiple_of(2),
            instability: k % 4 >= 2,
            pulse_arcsec: 0.5 + 1.5 * rng.random::<f64>(),
            delay_s: 0.0005 + 0.0025 * rng.random::<f64>(),
            arw: (0.0002f64.ln() + rng.random::<f64>() * 5f64.ln()).exp(),
            start_deg: 360.0 * rng.random::<f64>(),
            // A serial link that loses a row now and then: 2 to 200 per hour.
            drops_per_hour: (2f64.ln() + rng.random::<f64>() * 100f64.ln()).exp(),
            // Small RLGs: 0.01-0.1 deg/s (methods.md 2 takes 0.05).
            lock_in_deg_s: 0.01 + 0.09 * rng.random::<f64>(),
        }
    }

    fn label(&self) -> String {
        format!(
            "outer {}, {}",
            if self.reversing {
                "reversing"
            } else {
                "one way"
            },
            if self.instability {
                "bias instability 0.002 deg/h"
            } else {
                "no bias instability"
            }
        )
    }

    fn sets(&self, step: u64) -> Vec<String> {
        let p = self.pulse_arcsec;
        let mut s = vec![
            format!("seed={}", self.seed * 2 + step),
            format!("pulse_weight_arcsec=[{p},{p},{p}]"),
            format!("delay_s={}", self.delay_s),
            format!("arw_deg_rth=[{a},{a},{a}]", a = self.arw),
            format!("inner_start_deg={}", self.start_deg),
            format!("drop_rate_per_hour={}", self.drops_per_hour),
            format!("lock_in_deg_s={}", self.lock_in_deg_s),
            // methods.md 2's run-to-run scatter law.
            "sf_run_scatter_ppm=[0.5,2.5]".into(),
            "sf_drift_ppm=0".into(),
            "temperature_trend=false".into(),
        ];
        if !self.instability {
            s.push("bias_instability_deg_h=[0,0,0]".into());
        }
        if step == 3 && self.reversing {
            s.push(REVERSING_OUTER.into());
        }
        s
    }
}

#[derive(Default)]
struct Tally {
    runs: usize,
    sum_sq: f64,
    inside3: usize,
    worst_z: f64,
}

#[test]
#[ignore = "dozens of calibration record pairs: run in release (`cargo test --release -- --ignored`)"]
fn calibration_errors_are_inside_the_tolerances_and_covered_by_the_reported_std() {
    let runs: u64 = std::env::var("SAGNAC_CAL_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(24);
    // The real gyros' constant biases of the records (the presets' default).
    let preset = sagnac_stages::kernels::simulate::preset("step1").expect("preset");
    let bias_b = real_bias_in_b(preset.bias_deg_h);
    let truth = truth();
    // (condition, parameter) -> tally
    let mut tallies: BTreeMap<(String, &str), Tally> = BTreeMap::new();
    let mut domains: BTreeMap<&str, String> = BTreeMap::new();
    for k in 0..runs {
        let c = Condition::draw(k);
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let s1 = c.sets(1);
        let s3 = c.sets(3);
        let s1: Vec<&str> = s1.iter().map(String::as_str).collect();
        let s3: Vec<&str> = s3.iter().map(String::as_str).collect();
        simulate(d, "step1", "step1.parquet", &s1);
        simulate(d, "step3", "step3.parquet", &s3);
        let (summary, _) = calibrate(d, &[]);
        let mut line = format!("run {k} ({c:?}):");
        let seen = effective_truth(
            &truth,
            &record_truth(&d.join("step1.parquet")),
            &record_truth(&d.join("step3.parquet")),
        );
        for (i, &(name, truth)) in seen.iter().enumerate() {
            let truth = if i >= 8 { truth + bias_b[i - 8] } else { truth };
            let r = row(&summary, name);
            let v = r["value"].as_f64().unwrap();
            let std = r["std"].as_f64().unwrap();
            let err = v - truth;
            let z = err / std;
            let _ = write!(line, " {name} {err:+.4}/{std:.4}");
            domains
                .entry(name)
                .or_insert_with(|| r["domain"].as_str().unwrap().to_owned());
            let t = tallies.entry((c.label(), name)).or_default();
            t.runs += 1;
            t.sum_sq += err * err;
            t.inside3 += usize::from(z.abs() <= 3.0);
            t.worst_z = t.worst_z.max(z.abs());
        }
        eprintln!("{line}");
    }
    let mut report = String::new();
    let mut failures = Vec::new();
    let mut condition = String::new();
    for ((cond, name), t) in &tallies {
        if *cond != condition {
            let _ = write!(report, "\n{cond}:\n");
            condition.clone_from(cond);
        }
        let rms = (t.sum_sq / t.runs as f64).sqrt();
        let tol = tolerance(name, &domains[name]);
        let cover = t.inside3 as f64 / t.runs as f64;
        let _ = writeln!(
            report,
            "  {name:9} rms error {rms:.4} (tolerance {tol}), inside 3 sigma {:.0} % of {} runs, worst |z| {:.1}",
            100.0 * cover,
            t.runs,
            t.worst_z
        );
        // The figure must be right or say it is not sure: its error inside the tolerance, or
        // its std covering it.
        let honest = rms <= tol || cover >= 0.9;
        if !honest {
            failures.push(format!(
                "{cond}: {name} rms {rms:.4} > {tol} and covered in {:.0} %",
                100.0 * cover
            ));
        }
    }
    eprintln!("{report}");
    assert!(failures.is_empty(), "{failures:#?}");
}
