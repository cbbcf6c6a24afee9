//! `pipelines/navigate.toml` through the real binary on simulated dual-axis records: the
//! calibration file takes the rate-biased errors out of the navigation, the plot is written,
//! and a recording without the outer-gimbal angle is an error naming it.

use std::fs::File;
use std::path::Path;

use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde_json::Value;

use super::common::{recipe_path, sagnac, write};

fn recipe() -> String {
    recipe_path("navigate.toml")
}

fn simulate(dir: &Path, out: &str, sets: &[&str]) {
    let mut args = vec!["simulate", "--preset", "navigation", "--out", out];
    for s in sets {
        args.push("--set");
        args.push(s);
    }
    let o = sagnac(dir, &args);
    assert_eq!(o.code, 0, "{}", o.stderr);
}

/// Runs the recipe, returns the `strapdown` result rows.
fn navigate(dir: &Path, input: &str, out: &str, sets: &[&str]) -> Vec<Value> {
    let mut args = vec!["run", "--input", input, "--out", out, "--format", "json"];
    let r = recipe();
    args.insert(1, &r);
    for s in sets {
        args.push("--set");
        args.push(s);
    }
    let o = sagnac(dir, &args);
    assert_eq!(o.code, 0, "{}", o.stderr);
    let summary: Value = serde_json::from_str(&o.stdout).unwrap();
    summary["results"]["strapdown"].as_array().unwrap().clone()
}

fn max_horizontal(rows: &[Value]) -> f64 {
    rows.iter()
        .map(|r| r["v_e"].as_f64().unwrap().hypot(r["v_n"].as_f64().unwrap()))
        .fold(0.0, f64::max)
}

#[test]
fn the_recipe_is_valid() {
    let dir = tempfile::tempdir().unwrap();
    let o = sagnac(dir.path(), &["validate", &recipe()]);
    assert_eq!(o.code, 0, "{}{}", o.stdout, o.stderr);
}

#[test]
fn the_calibration_takes_the_rate_biased_errors_out_of_the_navigation() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // The navigation preset (inner 60, outer 6 deg/s) for 300 s with the rate-biased b'
    // errors of methods.md 9 and the preset's noise (1" pulses, ARW, VRW, bias instability,
    // accelerometer quantum), but without what a b' calibration does not model: the real
    // gyros' own biases and rotation harmonics (a first harmonic of the inner angle on a
    // transverse axis rectifies into a fixed n-frame drift, 0.08 m/s here), the lock-in law,
    // the run scatter and the drift of the scale factor.
    simulate(
        d,
        "nav.parquet",
        &[
            "duration_s=300",
            "sf_run_scatter_ppm=[0, 0]",
            "lock_in_deg_s=0",
            "sf_drift_ppm=0",
            "bias_deg_h=[0, 0, 0]",
            "harmonics=[]",
            "temperature_trend=false",
        ],
    );
    let raw = navigate(d, "nav.parquet", "raw", &[]);
    assert_eq!(raw.len(), 300);
    // The simulator's b' errors, as a calibration file (TOML, the units named).
    write(
        d,
        "rb.toml",
        "dK_x = 9.0\ndK_y = 7.0\ndK_z = 3.5\ngamma_xz = 3.0\ngamma_yx = -2.0\ngamma_yz = 4.0\n\
         gamma_zx = -3.0\ngamma_zy = 2.0\neps_x = 0.017\neps_y = 0.011\neps_z = 0.020\n",
    );
    let cal = navigate(d, "nav.parquet", "cal", &["calibration=rb.toml"]);
    let (e_raw, e_cal) = (max_horizontal(&raw), max_horizontal(&cal));
    eprintln!("300 s static: max horizontal velocity {e_raw:e} m/s raw, {e_cal:e} calibrated");
    // Measured: 0.30 m/s raw, 0.0085 calibrated. What is left is the 1" counters' quantisation
    // and their unknown starting phase, which methods.md 9 puts at up to 0.02 m/s per 600 s
    // (with 1e-5" pulses and no noise the same chain leaves 1.9e-5 m/s, the accelerometers'
    // quantum).
    assert!(e_raw > 0.1 && e_cal < 0.03, "{e_cal} vs {e_raw}");
    for f in ["velocity.svg", "velocity.png", "summary.json"] {
        assert!(d.join("cal").join(f).exists(), "{f}");
    }
    // Free inertial runs too, holding height and vertical velocity.
    let free = navigate(
        d,
        "nav.parquet",
        "free",
        &["mode=free", "calibration=rb.toml"],
    );
    assert!(free.iter().all(|r| r["v_u"].as_f64() == Some(0.0)));
}

#[test]
fn a_recording_without_the_outer_angle_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    simulate(d, "nav.parquet", &["duration_s=20"]);
    // The same file without `outer_angle`, metadata kept.
    let builder =
        ParquetRecordBatchReaderBuilder::try_new(File::open(d.join("nav.parquet")).unwrap())
            .unwrap();
    // The builder's schema carries the file metadata (pulse weight, sample rate, site).
    let schema = builder.schema().clone();
    let batches: Vec<_> = builder.build().unwrap().map(Result::unwrap).collect();
    let keep: Vec<usize> = (0..schema.fields().len())
        .filter(|&i| schema.field(i).name() != "outer_angle")
        .collect();
    let projected = schema.project(&keep).unwrap();
    let file = File::create(d.join("no_outer.parquet")).unwrap();
    let mut w = ArrowWriter::try_new(file, projected.into(), None).unwrap();
    for b in &batches {
        w.write(&b.project(&keep).unwrap()).unwrap();
    }
    w.close().unwrap();
    let r = recipe();
    let o = sagnac(
        d,
        &["run", &r, "--input", "no_outer.parquet", "--out", "out"],
    );
    // Exit code 2: the pipeline is invalid against this file, found before a row is read.
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(
        // The first stage that needs it says so, at its TOML line: `sync` compensates both
        // angles.
        o.stderr.contains("stage `sync`")
            && o.stderr
                .contains("the column `outer_angle`, but the input has no numeric angle column")
            && o.stderr.contains("navigate.toml:35"),
        "{}",
        o.stderr
    );
    assert!(!d.join("out").exists() || !d.join("out").join("summary.json").exists());
    // A calibration with an unknown parameter is named too, before anything is read.
    write(d, "bad.toml", "dK_q = 1.0\n");
    let o = sagnac(
        d,
        &[
            "run",
            &r,
            "--input",
            "nav.parquet",
            "--out",
            "out2",
            "--set",
            "calibration=bad.toml",
        ],
    );
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(o.stderr.contains("dK_q"), "{}", o.stderr);
    assert!(!d.join("out2").exists() || !d.join("out2").join("summary.json").exists());
}
