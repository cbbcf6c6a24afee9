//! `pipelines/navigation_check.toml` through the real binary: a simulated hour of the
//! navigation preset with the paper's mode differences navigates with half the horizontal
//! velocity error (or less) once the rate-biased result is applied (the criterion).

use serde_json::Value;

use super::common::{recipe_path, sagnac, write};

fn recipe() -> String {
    recipe_path("navigation_check.toml")
}

#[test]
fn the_recipe_is_valid() {
    let dir = tempfile::tempdir().unwrap();
    let o = sagnac(dir.path(), &["validate", &recipe()]);
    assert_eq!(o.code, 0, "{}{}", o.stdout, o.stderr);
}

#[test]
fn the_rate_biased_result_halves_the_free_inertial_velocity_error() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // The whole preset: an hour at 60 and 6 deg/s with every error and noise of methods.md 9.
    let o = sagnac(
        d,
        &["simulate", "--preset", "navigation", "--out", "nav.parquet"],
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    // The rate-biased result: here the simulator's b' errors themselves.
    write(
        d,
        "rb.toml",
        "dK_x = 9.0\ndK_y = 7.0\ndK_z = 3.5\ngamma_xz = 3.0\ngamma_yx = -2.0\ngamma_yz = 4.0\n\
         gamma_zx = -3.0\ngamma_zy = 2.0\neps_x = 0.017\neps_y = 0.011\neps_z = 0.020\n",
    );
    let o = sagnac(
        d,
        &[
            "run",
            &recipe(),
            "--input",
            "nav.parquet",
            "--out",
            "out",
            "--set",
            "calibration=rb.toml",
            "--format",
            "json",
        ],
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    let summary: Value = serde_json::from_str(&o.stdout).unwrap();
    let rows = summary["results"]["navigation_check"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    let get = |k: usize, c: &str| rows[k][c].as_f64().unwrap();
    assert_eq!(rows[0]["calibration"], "dithered");
    assert_eq!(rows[1]["calibration"], "rate_biased");
    let (before, after) = (get(0, "rms_v_horizontal"), get(1, "rms_v_horizontal"));
    eprintln!(
        "horizontal velocity error RMS over the hour: {before:.3} m/s dithered only, {after:.3} m/s with the rate-biased result"
    );
    // Measured 9.80 and 2.41 m/s. What is left is what a b' calibration does not model: the
    // rotation harmonics, the real gyros' own biases, the lock-in law and the run scatter.
    assert!(after <= 0.5 * before, "{after} vs {before}");
    assert!(get(0, "duration") > 3600.0);
    for f in ["navigation_check.svg", "navigation_check.png"] {
        assert!(d.join("out").join(f).exists(), "{f}");
    }
}
