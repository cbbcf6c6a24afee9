//! `pipelines/calibration_3step.toml` through the real binary: noise-free recovery of the
//! paper's mode differences through the iterated recipe (methods.md 3.5 item 3), its estimate
//! read by `compensate` as it is (Parquet and summary.json), and the records it refuses.

use serde_json::Value;

use super::common::{recipe_path, sagnac, write};

fn recipe() -> String {
    recipe_path("calibration_3step.toml")
}

/// The step-3 schedule with the outer axis reversing halfway: 60 deg/s inner, +-6 deg/s outer.
pub const REVERSING_OUTER: &str = "outer_schedule=[{rate_deg_s=6.0,duration_s=450.0},{rate_deg_s=-6.0,duration_s=450.0},{rate_deg_s=0.0,duration_s=5.0}]";

/// Everything but the b' errors off, pulses of 1e-5": the noise-free records of methods.md 9.
const NOISE_FREE: &[&str] = &[
    "pulse_weight_arcsec=[1e-5,1e-5,1e-5]",
    "arw_deg_rth=[0,0,0]",
    "bias_deg_h=[0,0,0]",
    "bias_instability_deg_h=[0,0,0]",
    "rrw_deg_h_rth=[0,0,0]",
    "temperature_trend=false",
    "harmonics=[]",
    "rate_ripple=[]",
    "lock_in_deg_s=0",
    "sf_run_scatter_ppm=[0,0]",
    "sf_drift_ppm=0",
    "acc_vrw_ug_rthz=0",
    "acc_quantum_m_s=0",
    "encoder_resolution_deg=0",
];

/// The b' errors the turntable presets simulate (methods.md 9: the paper's mode differences and
/// misalignment changes), in the order of the calibration's parameters.
pub fn truth() -> Vec<(&'static str, f64)> {
    let p = sagnac_stages::kernels::simulate::preset("step1").expect("preset");
    let values = p
        .sf_error_ppm
        .iter()
        .chain(&p.misalignment_arcsec)
        .chain(&p.bprime_bias_deg_h);
    sagnac_stages::turntable::calibration::PARAMETERS
        .into_iter()
        .zip(values.copied())
        .collect()
}

/// Simulates `preset` into `dir/name` with `sets`.
pub fn simulate(dir: &std::path::Path, preset: &str, name: &str, sets: &[&str]) {
    let mut args = vec!["simulate", "--preset", preset, "--out", name];
    for s in sets {
        args.push("--set");
        args.push(s);
    }
    let o = sagnac(dir, &args);
    assert_eq!(o.code, 0, "simulate {preset}: {}", o.stderr);
}

/// Runs the recipe; the summary and stderr.
pub fn calibrate(dir: &std::path::Path, extra: &[&str]) -> (Value, String) {
    let r = recipe();
    let mut args = vec![
        "run",
        &r,
        "--set",
        "step1=step1.parquet",
        "--set",
        "step3=step3.parquet",
        "--out",
        "cal",
        "--format",
        "json",
    ];
    args.extend_from_slice(extra);
    let o = sagnac(dir, &args);
    assert_eq!(o.code, 0, "{}", o.stderr);
    (serde_json::from_str(&o.stdout).unwrap(), o.stderr)
}

/// `name`'s row of the estimate.
pub fn row<'a>(summary: &'a Value, name: &str) -> &'a Value {
    summary["results"]["estimate"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["parameter"] == name)
        .unwrap_or_else(|| panic!("no {name}"))
}

#[test]
fn the_recipe_is_valid() {
    let dir = tempfile::tempdir().unwrap();
    let o = sagnac(dir.path(), &["validate", &recipe()]);
    assert_eq!(o.code, 0, "{}{}", o.stdout, o.stderr);
}

#[test]
fn noise_free_records_give_back_every_mode_difference_and_compensate_reads_the_result() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    simulate(d, "step1", "step1.parquet", NOISE_FREE);
    let mut three = NOISE_FREE.to_vec();
    three.push(REVERSING_OUTER);
    simulate(d, "step3", "step3.parquet", &three);
    let (summary, stderr) = calibrate(d, &[]);
    let rows = summary["results"]["estimate"].as_array().unwrap();
    assert_eq!(rows.len(), 11);
    for (name, truth) in truth() {
        let r = row(&summary, name);
        let v = r["value"].as_f64().unwrap();
        eprintln!(
            "{name}: {v:.6} (truth {truth}), from {} ({}), std {}",
            r["step"], r["domain"], r["std"]
        );
        assert!((v / truth - 1.0).abs() < 1e-3, "{name}: {v} vs {truth}");
        assert_eq!(r["observable"], true, "{name}");
        assert_eq!(r["prior"].as_f64(), Some(0.0));
        assert!((r["difference"].as_f64().unwrap() - v).abs() < 1e-12);
        assert_eq!(
            r["updates"].as_i64(),
            Some(3),
            "{name}: one update per pass"
        );
    }
    // Where the parameters come from (methods.md 3.1-3.3): dK_z from step 1 (velocity) or 2
    // (rate), the tilts toward z and the x/y biases in rate, step 3's five from 3 or 3b,
    // whichever has the smaller std.
    let dk_z = row(&summary, "dK_z")["step"].as_str().unwrap().to_owned();
    assert!(dk_z == "step1" || dk_z == "step2", "dK_z: {dk_z}");
    assert_eq!(row(&summary, "gamma_yz")["domain"], "rate");
    assert_eq!(row(&summary, "eps_x")["step"], "step2");
    for name in ["dK_x", "dK_y", "gamma_yx", "gamma_zx", "gamma_zy"] {
        let step = row(&summary, name)["step"].as_str().unwrap().to_owned();
        assert!(step == "step3" || step == "step3b", "{name}: {step}");
    }
    assert!(!stderr.contains("has not converged"), "{stderr}");
    for step in ["1", "2", "3", "3b"] {
        for ext in ["svg", "png"] {
            let f = d.join("cal").join(format!("convergence_step{step}.{ext}"));
            assert!(f.exists(), "{}", f.display());
        }
    }

    // The estimate is a calibration table as it is: the step-1 record compensated with it (from
    // Parquet and from summary.json) has nothing left for step 1 to find.
    for file in ["cal/estimate.parquet", "cal/summary.json"] {
        write(
            d,
            "check.toml",
            &format!(
                "version = 1\n[stages.read]\ntype = \"read\"\nparams = {{ path = \"step1.parquet\" }}\n\
                 [stages.scale]\ntype = \"scale\"\ninputs = [\"read\"]\nparams = {{ columns = [\"gyro_x\", \"gyro_y\", \"gyro_z\"], to = \"rad/s\" }}\n\
                 [stages.comp]\ntype = \"compensate\"\ninputs = [\"scale\"]\nparams = {{ dithered = \"{file}\" }}\n\
                 [stages.step2]\ntype = \"calib_step2\"\ninputs = [\"comp\"]\n\
                 [stages.fit]\ntype = \"rls\"\ninputs = [\"step2\"]\n\
                 params = {{ states = [{{ name = \"gamma_xz\", unit = \"arcsec\", prior = 100.0 }}, {{ name = \"eps_x\", unit = \"deg/h\", prior = 0.1 }}], measurements = [{{ column = \"r_x\", noise = 0.41 }}] }}\n"
            ),
        );
        let o = sagnac(
            d,
            &["run", "check.toml", "--out", "check", "--format", "json"],
        );
        assert_eq!(o.code, 0, "{file}: {}", o.stderr);
        let s: Value = serde_json::from_str(&o.stdout).unwrap();
        for r in s["results"]["fit"].as_array().unwrap() {
            let v = r["value"].as_f64().unwrap();
            let limit = if r["parameter"] == "gamma_xz" {
                3e-3
            } else {
                2e-5
            };
            assert!(v.abs() < limit, "{file}: {} left {v}", r["parameter"]);
        }
    }
}

#[test]
fn records_of_the_wrong_step_and_missing_records_are_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let short: &[&str] = &["duration_s=60"];
    simulate(d, "step1", "s1.parquet", short);
    simulate(d, "step3", "s3.parquet", short);
    let r = recipe();
    // The two records swapped: the outer axis moves in "step 1" and stands in "step 3".
    let o = sagnac(
        d,
        &[
            "run",
            &r,
            "--set",
            "step1=s3.parquet",
            "--set",
            "step3=s1.parquet",
            "--out",
            "o",
        ],
    );
    assert_eq!(o.code, 1, "{}", o.stderr);
    assert!(
        o.stderr.contains("calib_step1 needs the outer axis locked")
            || o.stderr
                .contains("calib_step3 needs the outer axis to turn"),
        "{}",
        o.stderr
    );
    assert!(!d.join("o").exists(), "nothing written");
    // No step-3 record given.
    let o = sagnac(d, &["run", &r, "--set", "step1=s1.parquet", "--out", "o"]);
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(
        o.stderr.contains("variable `step3` has no value"),
        "{}",
        o.stderr
    );
    // A calibration with a parameter no one knows.
    write(d, "md.toml", "dK_q = 1.0\n");
    let o = sagnac(
        d,
        &[
            "run",
            &r,
            "--set",
            "step1=s1.parquet",
            "--set",
            "step3=s3.parquet",
            "--set",
            "dithered=md.toml",
            "--out",
            "o",
        ],
    );
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(
        o.stderr.contains("unknown parameter `dK_q`"),
        "{}",
        o.stderr
    );
    assert_eq!(
        o.stderr.matches("unknown parameter `dK_q`").count(),
        3,
        "once per stage that reads it, not per pass: {}",
        o.stderr
    );
}

#[test]
fn the_estimate_of_simulated_step_records_halves_the_free_inertial_velocity_error() {
    // The navigation check fed by this recipe's own result: step records with every
    // error and noise of the presets (the step-3 record with its outer axis reversing), then
    // an hour of the navigation preset navigated with the dithered calibration only (here the
    // identity) and with the estimate, read from its Parquet file as it is.
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    simulate(d, "step1", "step1.parquet", &["seed=21"]);
    simulate(d, "step3", "step3.parquet", &["seed=22", REVERSING_OUTER]);
    calibrate(d, &[]);
    simulate(d, "navigation", "nav.parquet", &["seed=23"]);
    let check = recipe_path("navigation_check.toml");
    let o = sagnac(
        d,
        &[
            "run",
            &check,
            "--input",
            "nav.parquet",
            "--set",
            "calibration=cal/estimate.parquet",
            "--out",
            "nav",
            "--format",
            "json",
        ],
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    let s: Value = serde_json::from_str(&o.stdout).unwrap();
    let rows = s["results"]["navigation_check"].as_array().unwrap();
    let rms = |k: usize| rows[k]["rms_v_horizontal"].as_f64().unwrap();
    eprintln!(
        "horizontal velocity error RMS over the hour: {:.3} m/s dithered only, {:.3} m/s with the estimate",
        rms(0),
        rms(1)
    );
    // Measured 10.72 and 2.08 m/s.
    assert!(rms(1) <= 0.5 * rms(0), "{} vs {}", rms(1), rms(0));
}
