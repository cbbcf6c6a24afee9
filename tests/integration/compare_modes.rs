//! `pipelines/compare_modes.toml` through the real binary: the rate-biased over dithered ARW
//! ratio per gyro, with its uncertainty, on simulated recordings whose true ratio is 1/3
//! (simulator defaults: 0.00033 and 0.0010 deg/sqrt(h)).

use serde_json::Value;

use super::common::{repo, sagnac};

/// The recipe plans against the recording-format schema without any file.
#[test]
fn compare_modes_recipe_is_valid() {
    let dir = tempfile::tempdir().unwrap();
    let recipe = repo().join("pipelines/compare_modes.toml");
    let o = sagnac(dir.path(), &["validate", recipe.to_str().unwrap()]);
    assert_eq!(o.code, 0, "{}{}", o.stdout, o.stderr);
}

#[test]
#[ignore = "two 5-hour recordings: run in release (`cargo test --release -- --ignored`)"]
fn five_hour_recordings_give_a_ratio_of_one_third_within_its_uncertainty() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    for (preset, file) in [
        ("dithered_5h", "dithered.parquet"),
        ("rate_biased", "rate_biased.parquet"),
    ] {
        // No bias instability: see tests/integration/arw_rate_biased.rs for why it hides the
        // rate-biased ARW.
        let o = sagnac(
            d,
            &[
                "simulate",
                "--preset",
                preset,
                "--set",
                "seed=3",
                "--set",
                "accelerometers=false",
                "--set",
                "bias_instability_deg_h=[0.0, 0.0, 0.0]",
                "--out",
                file,
            ],
        );
        assert_eq!(o.code, 0, "{}", o.stderr);
    }
    let recipe = repo().join("pipelines/compare_modes.toml");
    let o = sagnac(
        d,
        &[
            "run",
            recipe.to_str().unwrap(),
            "--set",
            "dithered=dithered.parquet",
            "--set",
            "rate_biased=rate_biased.parquet",
            "--out",
            "out",
            "--format",
            "json",
        ],
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    let summary: Value = serde_json::from_str(&o.stdout).unwrap();
    let rows = summary["results"]["compare"].as_array().unwrap();
    let mut seen = 0;
    for r in rows.iter().filter(|r| r["column"] == "N") {
        let ratio = r["ratio"].as_f64().unwrap();
        let err = r["ratio_err"].as_f64().unwrap();
        eprintln!("{}: N ratio {ratio:.3} +- {err:.3}", r["channel"]);
        assert!(
            (ratio - 0.33).abs() <= 3.0 * err,
            "{}: {ratio} +- {err}",
            r["channel"]
        );
        // A 5-hour pair measures the ratio to about 10-20 %, not to 1 % and not to 100 %.
        assert!(err > 0.01 && err < 0.15, "uncertainty {err}");
        seen += 1;
    }
    assert_eq!(seen, 3);
}
