//! ARW in dithered mode recovered from simulated recordings with known truth.
//!
//! Accuracy is a statement about many runs: the mean error over seeds must be within two
//! standard errors of the mean (plus 1 % for model approximations), and every run must lie
//! within its own reported 3 sigma. The 5-hour, 16-seed study is `#[ignore]` (CI runs it in
//! release mode); a 2-hour single run checks the same chain on every `cargo test`.
//!
//! For studies, `SAGNAC_SIM_EXTRA` is appended to the simulator parameters (e.g.
//! `, rrw_deg_h_rth = [0.0, 0.0, 0.0]`) and `SAGNAC_FIT_EXTRA` replaces the fit's `terms = [...]`
//! (e.g. `tau_min = 32.0`); unset, the test runs the shipped recipe.

use sagnac_engine::config::{UnsetVars, parse_pipeline};
use sagnac_engine::diagnostic::SourceFile;
use sagnac_engine::exec::{NoProgress, execute};
use sagnac_engine::plan::plan_pipeline;
use sagnac_engine::stage::CreateCtx;
use sagnac_engine::table::Table;

/// The dithered recipe with the simulator as its source instead of a file.
fn recipe(seed: u64, duration_s: f64) -> String {
    let shipped =
        std::fs::read_to_string(super::common::repo().join("pipelines/arw_dithered.toml")).unwrap();
    let source = format!(
        "[stages.raw]\ntype = \"simulate\"\nparams = {{ seed = {seed}, duration_s = {duration_s}, mode = \"dithered\", accelerometers = false{} }}\n",
        std::env::var("SAGNAC_SIM_EXTRA").unwrap_or_default()
    );
    let start = shipped.find("[stages.raw]").unwrap();
    let end = start + shipped[start..].find("\n\n").unwrap() + 1;
    let text = format!("{}{source}{}", &shipped[..start], &shipped[end..]);
    match std::env::var("SAGNAC_FIT_EXTRA") {
        Ok(x) => text.replace("terms = [\"Q\", \"N\", \"B\", \"K\", \"R\"]", &x),
        Err(_) => text,
    }
}

struct Fit {
    n: Vec<f64>,
    n_err: Vec<f64>,
    q: Vec<f64>,
}

fn column(t: &Table, name: &str) -> Vec<f64> {
    t.f64_values(name).unwrap()
}

fn run(seed: u64, duration_s: f64) -> Fit {
    let text = recipe(seed, duration_s);
    let config = parse_pipeline(&SourceFile::new("arw.toml", text), &[], UnsetVars::Error).unwrap();
    let registry = sagnac_stages::builtin_registry();
    let planned = plan_pipeline(config, &registry, &CreateCtx::default()).unwrap();
    let out = execute(&planned, &[], 65_536, &NoProgress).unwrap();
    let fit = &out.results.iter().find(|(n, _)| n == "fit").unwrap().1;
    Fit {
        n: column(fit, "N"),
        n_err: column(fit, "N_err"),
        q: column(fit, "Q"),
    }
}

/// Injected ARW per gyro (simulator default for dithered mode) and the pulse weight.
const N_TRUE: f64 = 0.0010;
const PULSE_ARCSEC: f64 = 1.0;

#[test]
fn two_hour_run_recovers_arw_within_its_uncertainty() {
    let f = run(7, 7200.0);
    for g in 0..3 {
        let err = f.n[g] - N_TRUE;
        assert!(
            err.abs() <= 3.0 * f.n_err[g],
            "gyro {g}: N = {} +- {}",
            f.n[g],
            f.n_err[g]
        );
        // An honest sigma for 2 h of data is a few percent, not 0.1 % and not 50 %.
        assert!(
            f.n_err[g] > 0.005 * N_TRUE && f.n_err[g] < 0.3 * N_TRUE,
            "sigma {}",
            f.n_err[g]
        );
        let q_expect = PULSE_ARCSEC / 12f64.sqrt();
        assert!(
            (f.q[g] / q_expect - 1.0).abs() < 0.25,
            "gyro {g}: Q = {}",
            f.q[g]
        );
    }
}

#[test]
#[ignore = "16 five-hour recordings: run in release (`cargo test --release -- --ignored`)"]
fn five_hour_runs_over_sixteen_seeds_are_unbiased_and_covered() {
    let seeds: Vec<u64> = (1..=16).collect();
    let mut errors = Vec::new();
    let mut sigmas = Vec::new();
    let mut q = Vec::new();
    let mut outside = Vec::new();
    for &s in &seeds {
        let f = run(s, 18_000.0);
        for g in 0..3 {
            let e = f.n[g] - N_TRUE;
            if e.abs() > 3.0 * f.n_err[g] {
                outside.push((s, g, f.n[g], f.n_err[g]));
            }
            errors.push(e);
            sigmas.push(f.n_err[g]);
            q.push(f.q[g]);
        }
    }
    let k = errors.len() as f64;
    let mean = errors.iter().sum::<f64>() / k;
    let sd = (errors.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (k - 1.0)).sqrt();
    let se = sd / k.sqrt();
    let mean_sigma = sigmas.iter().sum::<f64>() / k;
    let q_mean = q.iter().sum::<f64>() / k;
    eprintln!(
        "dithered 5 h, {} runs: mean error {:+.2} % (SE {:.2} %), scatter {:.2} %, mean reported sigma {:.2} %, Q mean {:.3} arcsec",
        errors.len(),
        100.0 * mean / N_TRUE,
        100.0 * se / N_TRUE,
        100.0 * sd / N_TRUE,
        100.0 * mean_sigma / N_TRUE,
        q_mean
    );
    assert!(
        mean.abs() <= 2.0 * se + 0.01 * N_TRUE,
        "bias {mean} (SE {se})"
    );
    assert!(
        outside.is_empty(),
        "runs outside their 3 sigma: {outside:?}"
    );
    let q_expect = PULSE_ARCSEC / 12f64.sqrt();
    for (i, qi) in q.iter().enumerate() {
        assert!((qi / q_expect - 1.0).abs() < 0.25, "run {i}: Q = {qi}");
    }
}
