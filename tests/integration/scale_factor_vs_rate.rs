//! `pipelines/scale_factor_vs_rate.toml` through the real binary on a simulated sweep: the
//! schedule is found in the table angle, the results and the plot are where the test report
//! reads them, and bad input is named.

use serde_json::Value;

use super::common::{recipe_path, sagnac};

fn recipe() -> String {
    recipe_path("scale_factor_vs_rate.toml")
}

#[test]
fn the_recipe_is_valid() {
    let dir = tempfile::tempdir().unwrap();
    let o = sagnac(dir.path(), &["validate", &recipe()]);
    assert_eq!(o.code, 0, "{}{}", o.stdout, o.stderr);
}

#[test]
fn a_short_sweep_gives_runs_rates_and_the_plot() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Three rates, two runs of 2 revolutions each way: a few minutes of record.
    let schedule = "[{rate_deg_s = 30, duration_s = 26}, {rate_deg_s = -30, duration_s = 26}, {rate_deg_s = 0, duration_s = 5}, \
                    {rate_deg_s = 30, duration_s = 26}, {rate_deg_s = -30, duration_s = 26}, {rate_deg_s = 0, duration_s = 5}, \
                    {rate_deg_s = 60, duration_s = 14}, {rate_deg_s = -60, duration_s = 14}, {rate_deg_s = 0, duration_s = 5}, \
                    {rate_deg_s = 60, duration_s = 14}, {rate_deg_s = -60, duration_s = 14}, {rate_deg_s = 0, duration_s = 5}, \
                    {rate_deg_s = 90, duration_s = 10}, {rate_deg_s = -90, duration_s = 10}, {rate_deg_s = 0, duration_s = 5}, \
                    {rate_deg_s = 90, duration_s = 10}, {rate_deg_s = -90, duration_s = 10}, {rate_deg_s = 0, duration_s = 5}]";
    let sched = format!("inner_schedule={schedule}");
    let o = sagnac(
        d,
        &[
            "simulate",
            "--preset",
            "sf_sweep",
            "--set",
            &sched,
            "--set",
            "duration_s=330",
            "--set",
            "accelerometers=false",
            "--out",
            "sweep.parquet",
        ],
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    let o = sagnac(
        d,
        &[
            "run",
            &recipe(),
            "--input",
            "sweep.parquet",
            "--out",
            "out",
            "--format",
            "json",
        ],
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    let summary: Value = serde_json::from_str(&o.stdout).unwrap();
    let runs = summary["results"]["scale_factor"].as_array().unwrap();
    // 3 rates x 2 runs x (3 gyros + z_b).
    assert_eq!(runs.len(), 24, "{runs:?}");
    for r in runs {
        let ppm = r["k_rel_ppm"].as_f64().unwrap();
        let sd = r["k_rel_ppm_std"].as_f64().unwrap();
        // The preset's b' errors and lock-in keep every channel within tens of ppm of 1.
        assert!(ppm.abs() < 50.0 && sd > 0.0 && sd < 5.0, "{r}");
        assert_eq!(r["revolutions"], 2);
    }
    let rates = summary["results"]["scale_factor.rates"].as_array().unwrap();
    assert_eq!(rates.len(), 12);
    assert!(rates.iter().all(|r| r["runs"] == 2));
    for f in ["scale_factor.svg", "scale_factor.png"] {
        assert!(d.join("out").join(f).exists(), "{f}");
    }
}

#[test]
fn a_recording_without_pairs_is_an_error_naming_the_angle() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // One direction only: moves, but no pair of + and - moves.
    let o = sagnac(
        d,
        &[
            "simulate",
            "--preset",
            "rate_biased",
            "--set",
            "duration_s=60",
            "--set",
            "accelerometers=false",
            "--out",
            "one_way.parquet",
        ],
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    let o = sagnac(
        d,
        &[
            "run",
            &recipe(),
            "--input",
            "one_way.parquet",
            "--out",
            "out",
        ],
    );
    assert_eq!(o.code, 1, "{}", o.stderr);
    assert!(
        o.stderr.contains("scale_factor") && o.stderr.contains("no pair"),
        "{}",
        o.stderr
    );
    assert!(!d.join("out").join("summary.json").exists());
}
