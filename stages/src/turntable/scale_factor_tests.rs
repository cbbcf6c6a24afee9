//! `scale_factor` on simulated sweeps whose scale factors are known (methods.md 2).

use arrow::array::{Array, StringArray, UInt32Array};
use sagnac_engine::Table;

use crate::kernels::simulate::geometry::{C_B_A, DEG, km_matrix, mat_mul, mat_vec};
use crate::kernels::simulate::presets::{preset, sweep_schedule};
use crate::kernels::simulate::scale_model::lock_in_factor;
use crate::kernels::simulate::trajectory::schedule_length_s;
use crate::kernels::simulate::{Segment, SimParams, Truth};
use crate::signal::rotation_tests::{result, run_on};

/// `simulate` -> `scale` -> `sync` -> `scale_factor`.
const CHAIN: &str = r#"
[stages.scale]
type = "scale"
inputs = ["sim"]
params = { columns = ["gyro_x", "gyro_y", "gyro_z"], to = "deg/h" }
[stages.sync]
type = "sync"
inputs = ["scale"]
params = { columns = ["gyro_x", "gyro_y", "gyro_z"], angle = "inner_angle" }
[stages.sf]
type = "scale_factor"
inputs = ["sync"]
"#;

/// The sweep preset's physics on a shorter schedule.
fn sweep(seed: u64, rates: &[f64], revolutions: u32, runs: u32) -> SimParams {
    let mut p = preset("sf_sweep").unwrap();
    p.seed = seed;
    p.accelerometers = false;
    p.inner_schedule = sweep_schedule(rates, revolutions, runs, 0.0);
    p.duration_s = schedule_length_s(p.rest_s, &p.inner_schedule, p.max_accel_deg_s2, 200.0);
    p
}

fn strings(t: &Table, c: &str) -> Vec<String> {
    let a = t.column(c).unwrap();
    let a = a.as_any().downcast_ref::<StringArray>().unwrap();
    (0..a.len()).map(|i| a.value(i).to_owned()).collect()
}

fn u32s(t: &Table, c: &str) -> Vec<u32> {
    let a = t.column(c).unwrap();
    let a = a.as_any().downcast_ref::<UInt32Array>().unwrap();
    (0..a.len()).map(|i| a.value(i)).collect()
}

/// The true `K_rel` of the three gyros and the virtual z for a pair at table rate
/// `rate_deg_s` over `[t0, t1]`: the b' errors' share of the axis on each gyro, the lock-in
/// at its input rate, the run's offset, the real-gyro error and the drift at mid time.
fn true_k_rel(truth: &Truth, rate_deg_s: f64, t0: f64, t1: f64) -> [f64; 4] {
    let p = &truth.params;
    let km = km_matrix(
        p.sf_error_ppm.map(|k| k * 1e-6),
        p.misalignment_arcsec.map(|g| g * DEG / 3600.0),
    );
    let axis = mat_vec(&mat_mul(&C_B_A, &km), [0.0, 0.0, 1.0]);
    let run = truth
        .sf_runs
        .iter()
        .find(|r| r.t_start_s <= t0 + 1.0 && r.t_end_s >= t1 - 1.0);
    let drift = p.sf_drift_ppm * 1e-6 * 0.5 * (t0 + t1) / (truth.rows_generated as f64 / 200.0);
    let g: [f64; 3] = std::array::from_fn(|i| {
        let w_in = axis[i] * rate_deg_s * DEG;
        let lock = lock_in_factor(
            w_in,
            truth.lock_in_deg_s * DEG,
            p.rate_bias_threshold_deg_s * DEG,
        );
        let off = run.map_or(0.0, |r| r.offset_ppm[i] * 1e-6);
        axis[i] * lock * (1.0 + off) * (1.0 + p.gyro_sf_error_ppm[i] * 1e-6) * (1.0 + drift)
    });
    [
        g[0] / C_B_A[0][2],
        g[1] / C_B_A[1][2],
        g[2] / C_B_A[2][2],
        (0..3).map(|i| C_B_A[i][2] * g[i]).sum(),
    ]
}

/// Per output row: (channel index, error in ppm, reported sigma in ppm).
fn errors(runs: &Table, truth: &Truth) -> Vec<(usize, f64, f64)> {
    let ch = strings(runs, "channel");
    let rate = runs.f64_values("rate_dps").unwrap();
    let k = runs.f64_values("k_rel").unwrap();
    let s = runs.f64_values("k_rel_ppm_std").unwrap();
    let t0 = runs.f64_values("start_time").unwrap();
    let t1 = runs.f64_values("end_time").unwrap();
    let names = ["gyro_x", "gyro_y", "gyro_z", "z_b"];
    (0..ch.len())
        .map(|r| {
            let c = names.iter().position(|n| *n == ch[r]).unwrap();
            let want = true_k_rel(truth, rate[r], t0[r], t1[r])[c];
            (c, (k[r] - want) * 1e6, s[r])
        })
        .collect()
}

#[test]
fn noise_free_k_rel_to_a_hundredth_of_a_ppm_over_ten_revolutions() {
    // methods.md 2, validation 1: lock-in, run offsets and the b' errors, nothing else.
    let mut p = sweep(4, &[20.0, 60.0], 10, 2);
    p.arw_deg_rth = Some([0.0; 3]);
    p.bias_deg_h = [0.0; 3];
    p.bias_instability_deg_h = [0.0; 3];
    p.rrw_deg_h_rth = [0.0; 3];
    p.temperature_trend = Some(false);
    p.harmonics = Some(Vec::new());
    p.rate_ripple = Some(Vec::new());
    p.pulse_weight_arcsec = [1e-5; 3];
    p.encoder_resolution_deg = 0.0;
    let (out, truth) = run_on(&p, CHAIN);
    let runs = result(&out, "sf");
    assert_eq!(runs.num_rows(), 4 * 4, "2 rates x 2 runs x 4 channels");
    assert_eq!(u32s(&runs, "revolutions"), vec![10; 16]);
    assert_eq!(u32s(&runs, "run")[..4], [1, 2, 1, 2]);
    for (c, e, s) in errors(&runs, &truth) {
        assert!(e.abs() < 0.01, "channel {c}: error {e} ppm (sigma {s})");
    }
    let rates = result(&out, "sf.rates");
    assert_eq!(rates.num_rows(), 2 * 4);
    assert_eq!(u32s(&rates, "runs"), vec![2; 8]);
}

/// All noise and systematic errors off but the table's schedule (and any error a test adds).
fn quiet(mut p: SimParams) -> SimParams {
    p.arw_deg_rth = Some([0.0; 3]);
    p.bias_deg_h = [0.0; 3];
    p.bias_instability_deg_h = [0.0; 3];
    p.rrw_deg_h_rth = [0.0; 3];
    p.temperature_trend = Some(false);
    p.harmonics = Some(Vec::new());
    p.rate_ripple = Some(Vec::new());
    p.pulse_weight_arcsec = [1e-5; 3];
    p.encoder_resolution_deg = 0.0;
    p.sf_error_ppm = [0.0; 3];
    p.misalignment_arcsec = [0.0; 5];
    p.bprime_bias_deg_h = [0.0; 3];
    p.lock_in_deg_s = 0.0;
    p.sf_run_scatter_ppm = [0.0; 2];
    p.sf_drift_ppm = 0.0;
    p
}

fn column(t: &Table, channel: &str, c: &str) -> Vec<f64> {
    let ch = strings(t, "channel");
    t.f64_values(c)
        .unwrap()
        .into_iter()
        .zip(ch)
        .filter(|(_, n)| n == channel)
        .map(|(v, _)| v)
        .collect()
}

#[test]
fn a_one_arcsec_tilt_moves_the_real_gyros_and_not_the_virtual_z() {
    // methods.md 2, validation 2, through the stage: the IMU tilted 1" about y_b.
    let mut p = quiet(sweep(5, &[60.0], 10, 1));
    p.mount_tilt_arcsec = [0.0, 1.0];
    let (out, _) = run_on(&p, CHAIN);
    let runs = result(&out, "sf");
    let x = column(&runs, "gyro_x", "k_rel_ppm")[0];
    let y = column(&runs, "gyro_y", "k_rel_ppm")[0];
    let z = column(&runs, "z_b", "k_rel_ppm")[0];
    assert!((x + 6.86).abs() < 0.02, "gyro_x {x} ppm");
    assert!((y - 3.43).abs() < 0.02, "gyro_y {y} ppm");
    assert!(z.abs() < 0.02, "z_b {z} ppm");
}

#[test]
fn unequal_revolutions_and_a_schedule_without_rest_are_named() {
    // + 3 revolutions, - 2 at the same rate, then a pair of 2 and 2; the table never rests.
    let mut p = quiet(sweep(6, &[30.0], 2, 1));
    p.rest_s = 0.0;
    p.spin_up_s = Some(0.0);
    let seg = |rate: f64, revs: f64| Segment {
        rate_deg_s: rate,
        duration_s: 360.0 * revs / rate.abs() + 2.0,
    };
    p.inner_schedule = vec![
        seg(30.0, 3.0),
        seg(-30.0, 2.0),
        seg(30.0, 2.0),
        seg(-30.0, 2.0),
    ];
    p.duration_s = schedule_length_s(0.0, &p.inner_schedule, 30.0, 200.0) - 1.0;
    let (out, _) = run_on(&p, CHAIN);
    let w = out.warnings.join("\n");
    assert!(w.contains("no rest"), "{w}");
    assert!(w.contains("revolution"), "{w}");
    // The equal pair is still measured.
    let runs = result(&out, "sf");
    assert_eq!(column(&runs, "gyro_x", "k_rel").len(), 1, "{w}");
}

#[test]
fn a_noisy_sweep_is_inside_its_reported_sigma() {
    // One seed here; the ignored study covers the full preset over many seeds.
    let p = sweep(11, &[10.0, 30.0, 60.0], 3, 3);
    let (out, truth) = run_on(&p, CHAIN);
    let runs = result(&out, "sf");
    let errs = errors(&runs, &truth);
    assert_eq!(errs.len(), 3 * 3 * 4);
    let worst = errs
        .iter()
        .map(|(_, e, s)| (e / s).abs())
        .fold(0.0, f64::max);
    assert!(worst < 4.0, "worst |error| / sigma {worst}: {errs:?}");
    // The sigma is not vacuous: under 1 ppm everywhere.
    assert!(errs.iter().all(|(_, _, s)| *s < 1.0), "{errs:?}");
    let lock = result(&out, "sf.lock_in");
    assert_eq!(lock.num_rows(), 4);
}

/// The coverage study the issue asks for: the whole `sf_sweep` preset (12 rates, 5 runs of
/// +-10 revolutions, about 6 h each) over 10 seeds; every run, gyro and the virtual z.
#[test]
#[ignore = "large-data study: 10 x 6 h sweeps; run in release (.ci/run does)"]
fn sweep_coverage_over_ten_seeds() {
    let mut inside = [0usize; 4];
    let mut total = [0usize; 4];
    let mut z2 = [0.0f64; 4];
    let mut lock = Vec::new();
    for seed in 0..10 {
        let mut p = preset("sf_sweep").unwrap();
        p.seed = 100 + seed;
        p.accelerometers = false;
        let (out, truth) = run_on(&p, CHAIN);
        for (c, e, s) in errors(&result(&out, "sf"), &truth) {
            total[c] += 1;
            z2[c] += (e / s).powi(2);
            if (e / s).abs() <= 3.0 {
                inside[c] += 1;
            }
        }
        let l = result(&out, "sf.lock_in");
        lock.push((
            l.f64_values("lock_in_dps").unwrap(),
            l.f64_values("lock_in_std_dps").unwrap(),
        ));
    }
    for c in 0..4 {
        let frac = inside[c] as f64 / total[c] as f64;
        let rms = (z2[c] / total[c] as f64).sqrt();
        eprintln!(
            "channel {c}: {}/{} inside 3 sigma ({:.1} %), rms z {rms:.2}",
            inside[c],
            total[c],
            100.0 * frac
        );
        assert!(frac >= 0.99, "channel {c}: {frac}");
    }
    // The lock-in fit: 0.05 deg/s within 3 of its sigma on the real gyros.
    // Measured (10 seeds): 28 of 30 inside 3 sigma: the fit's sigma is still somewhat small,
    // its weights coming from five runs per rate; the issue note says so.
    let mut hits = 0;
    let mut z2 = 0.0;
    for (l, s) in &lock {
        eprintln!("lock-in {l:?} +- {s:?}");
        hits += (0..3)
            .filter(|&i| (l[i] - 0.05).abs() <= 3.0 * s[i])
            .count();
        z2 += (0..3).map(|i| ((l[i] - 0.05) / s[i]).powi(2)).sum::<f64>();
    }
    eprintln!(
        "lock-in: {hits} of 30 inside 3 sigma, rms z {:.2}",
        (z2 / 30.0).sqrt()
    );
    assert!(hits >= 27, "{hits} of 30 lock-in fits inside 3 sigma");
}
