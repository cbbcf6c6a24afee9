//! The dual-axis additions against independent truth: the lock-in law, run scatter and drift
//! read back from the pulses over whole revolutions (methods.md 2), the IMU tilt case, the
//! turntable imperfections and the accelerometer errors (methods.md 1.4, 1.5, 9).

#![allow(clippy::needless_range_loop)]

use super::geometry::{C_B_A, transpose};
use super::tests::noise_free;
use super::*;

const FS: f64 = 200.0;

/// Angle per gyro (rad) over rows `r0..r1` from the pulses.
fn gyro_angle(rec: &Recording, r0: usize, r1: usize) -> [f64; 3] {
    std::array::from_fn(|i| {
        rec.gyro[i][r0..r1].iter().sum::<i64>() as f64 * rec.truth.pulse_weight_arcsec[i] * ARCSEC
    })
}

/// The plateaus (constant non-zero rate pieces) of the inner profile: `(start_row, rate)`.
fn plateaus(rec: &Recording) -> Vec<(usize, f64)> {
    rec.truth
        .inner_profile
        .iter()
        .filter(|p| p.accel_deg_s2 == 0.0 && p.rate0_deg_s != 0.0)
        .map(|p| (p.start_row as usize, p.rate0_deg_s))
        .collect()
}

/// `K_rel` per real gyro and for the b-frame z virtual gyro from a + and a - move of
/// `revolutions` whole revolutions each, starting at the rows given (methods.md 2).
fn k_rel(rec: &Recording, plus: (usize, f64), minus: (usize, f64), revolutions: usize) -> [f64; 4] {
    let rows_per_rev = |rate: f64| (360.0 / (rate.abs() / FS)).round() as usize;
    let n_p = revolutions * rows_per_rev(plus.1);
    let n_m = revolutions * rows_per_rev(minus.1);
    let a_p = gyro_angle(rec, plus.0, plus.0 + n_p);
    let a_m = gyro_angle(rec, minus.0, minus.0 + n_m);
    let turn = 2.0 * std::f64::consts::PI * revolutions as f64;
    let mut out = [0.0; 4];
    for i in 0..3 {
        out[i] = (a_p[i] - a_m[i]) / (2.0 * turn * C_B_A[i][2]);
    }
    // b-frame z: the third row of C_a^b = C_B_A^T.
    let z = |a: [f64; 3]| (0..3).map(|i| C_B_A[i][2] * a[i]).sum::<f64>();
    out[3] = (z(a_p) - z(a_m)) / (2.0 * turn);
    out
}

fn quiet_sweep(rates: &[f64], revolutions: u32, runs: u32) -> SimParams {
    let mut p = noise_free(1.0);
    p.mode = Mode::RateBiased;
    p.inner_schedule = presets::sweep_schedule(rates, revolutions, runs, 0.0);
    p.duration_s = trajectory::schedule_length_s(p.rest_s, &p.inner_schedule, 30.0, FS);
    p
}

#[test]
fn lock_in_and_run_offsets_are_what_the_pulses_say_over_whole_revolutions() {
    // Rates with whole samples per revolution, so the sums cover exactly M revolutions.
    let rates = [30.0, 60.0];
    let mut p = quiet_sweep(&rates, 2, 2);
    p.lock_in_deg_s = 0.05;
    p.sf_run_scatter_ppm = [0.5, 2.5];
    let rec = simulate(&p).unwrap();
    let runs = &rec.truth.sf_runs;
    assert_eq!(runs.len(), 4, "{runs:?}");
    let pl = plateaus(&rec);
    assert_eq!(pl.len(), 8);
    for (r, pair) in pl.chunks(2).enumerate() {
        let got = k_rel(&rec, pair[0], pair[1], 2);
        let run = &runs[r];
        assert!((run.max_rate_deg_s - pair[0].1.abs()).abs() < 1e-9);
        assert!(
            (run.sigma_ppm - scale_model::run_sigma_ppm([0.5, 2.5], run.max_rate_deg_s)).abs()
                < 1e-12
        );
        let lock = scale_model::lock_in_factor(pair[0].1 * DEG * C_B_A[0][2], 0.05 * DEG, DEG);
        for i in 0..3 {
            let want = lock * (1.0 + run.offset_ppm[i] * 1e-6);
            assert!(
                ((got[i] - want) * 1e6).abs() < 0.01,
                "run {r} gyro {i}: {} ppm vs {} ppm",
                (got[i] - 1.0) * 1e6,
                (want - 1.0) * 1e6
            );
        }
        // The virtual z is the mean of the three (methods.md 1.3).
        let mean = (got[0] + got[1] + got[2]) / 3.0;
        assert!(((got[3] - mean) * 1e6).abs() < 0.01);
    }
    // Dithered mode: no lock-in, no run scatter, whatever the parameters say.
    let rec = simulate(&SimParams {
        mode: Mode::Dithered,
        ..p.clone()
    })
    .unwrap();
    assert!(rec.truth.sf_runs.is_empty() && rec.truth.lock_in_deg_s == 0.0);
    let pl = plateaus(&rec);
    let got = k_rel(&rec, pl[0], pl[1], 2);
    for k in got {
        assert!(((k - 1.0) * 1e6).abs() < 0.01, "{}", (k - 1.0) * 1e6);
    }
}

#[test]
fn the_run_offsets_scatter_as_sigma_run_says() {
    // Many short runs: the drawn offsets over sigma are standard normal.
    let mut p = quiet_sweep(&[30.0, 90.0], 1, 30);
    p.sf_run_scatter_ppm = [0.5, 2.5];
    p.seed = 3;
    p.duration_s = p.rest_s + 1.0;
    // Only the schedule matters for the draws; one second of record holds the first run.
    p.duration_s = trajectory::schedule_length_s(p.rest_s, &p.inner_schedule, 30.0, FS);
    let truth = simulate(&SimParams {
        accelerometers: false,
        ..p
    })
    .unwrap()
    .truth;
    assert_eq!(truth.sf_runs.len(), 60);
    let z: Vec<f64> = truth
        .sf_runs
        .iter()
        .flat_map(|r| r.offset_ppm.map(|x| x / r.sigma_ppm))
        .collect();
    let n = z.len() as f64;
    let mean = z.iter().sum::<f64>() / n;
    let var = z.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    // 180 standard normals: mean within 3 / sqrt(180), variance within 3 sqrt(2 / 179).
    assert!(mean.abs() < 3.0 / n.sqrt(), "{mean}");
    assert!((var - 1.0).abs() < 3.0 * (2.0 / (n - 1.0)).sqrt(), "{var}");
    // The law: 3 ppm at 30 deg/s, 0.5 + 2.5 / 9 at 90 deg/s.
    assert!((truth.sf_runs[0].sigma_ppm - 3.0).abs() < 1e-12);
    assert!((truth.sf_runs[59].sigma_ppm - (0.5 + 2.5 / 9.0)).abs() < 1e-12);
}

#[test]
fn the_thermal_drift_scales_each_move_by_its_mid_time() {
    let mut p = quiet_sweep(&[60.0], 2, 3);
    p.sf_drift_ppm = 0.5;
    let rec = simulate(&p).unwrap();
    let run_s = rec.truth.rows_generated as f64 / FS;
    let pl = plateaus(&rec);
    for pair in pl.chunks(2) {
        let got = k_rel(&rec, pair[0], pair[1], 2);
        let mid = |start: usize| (start as f64 + 0.5 * 2.0 * 1200.0) / FS;
        let t_mid = 0.5 * (mid(pair[0].0) + mid(pair[1].0));
        let want = 0.5 * t_mid / run_s;
        for i in 0..4 {
            assert!(
                ((got[i] - 1.0) * 1e6 - want).abs() < 0.01,
                "{} vs {want}",
                (got[i] - 1.0) * 1e6
            );
        }
    }
}

#[test]
fn a_one_arcsec_tilt_moves_the_real_gyros_and_leaves_the_virtual_z() {
    let mut p = quiet_sweep(&[60.0], 10, 1);
    p.mount_tilt_arcsec = [0.0, 1.0];
    let rec = simulate(&p).unwrap();
    let pl = plateaus(&rec);
    let got = k_rel(&rec, pl[0], pl[1], 10).map(|k| (k - 1.0) * 1e6);
    // Exact: the axis (0, 0, 1) reaches the IMU as (-sin t, 0, cos t).
    let t = ARCSEC;
    let want: [f64; 3] = std::array::from_fn(|i| {
        ((-C_B_A[i][0] * t.sin() + C_B_A[i][2] * t.cos()) / C_B_A[i][2] - 1.0) * 1e6
    });
    for i in 0..3 {
        assert!(
            (got[i] - want[i]).abs() < 0.01,
            "gyro {i}: {} vs {}",
            got[i],
            want[i]
        );
    }
    // methods.md 2: -6.9 ppm on the gyro tilted in elevation, +3.4 on the others; the virtual
    // z moves by the second order only (1 - cos t ~ 1e-11).
    assert!((got[0] + 6.86).abs() < 0.01, "{}", got[0]);
    assert!((got[1] - 3.43).abs() < 0.01 && (got[2] - 3.43).abs() < 0.01);
    assert!(got[3].abs() < 0.01, "{}", got[3]);
}

/// Velocity increments (m/s) of the accelerometers turned back into the b-frame.
fn acc_body(rec: &Recording, row: usize) -> [f64; 3] {
    let a = rec.acc.as_ref().unwrap();
    mat_vec(&transpose(&C_B_A), [a[0][row], a[1][row], a[2][row]])
}

fn quiet_acc(mut p: SimParams) -> SimParams {
    p.accelerometers = true;
    p.acc_vrw_ug_rthz = 0.0;
    p.acc_quantum_m_s = 0.0;
    p
}

#[test]
fn the_lever_arm_adds_the_centripetal_force_at_constant_rate() {
    let mut p = quiet_acc(noise_free(20.0));
    p.inner_rate_deg_s = 60.0;
    p.rest_s = 0.0;
    p.spin_up_s = Some(0.0);
    p.lever_arm_m = [0.03, -0.02, 0.05];
    let rec = simulate(&p).unwrap();
    let g = rec.truth.gravity_m_s2;
    let w = 60.0 * DEG;
    let dt = 1.0 / FS;
    for row in [10, 1000, 3999] {
        let f = acc_body(&rec, row).map(|v| v / dt);
        // Level table: f^b = (0, 0, g) - w^2 (r_x, r_y, 0), plus the Coriolis term
        // 2 w_ie^b x (w x r) (about 5e-6 m/s^2 here, rotating with the table).
        let want = [-w * w * 0.03, w * w * 0.02, g];
        for k in 0..3 {
            assert!(
                (f[k] - want[k]).abs() < 2e-5,
                "row {row} axis {k}: {} vs {}",
                f[k],
                want[k]
            );
        }
    }
    // Over whole revolutions the Coriolis term of the horizontal Earth rate averages out (it
    // turns with the table); that of the vertical one, 2 Omega_U e_z x (w e_z x r) =
    // -2 Omega_U w (r_x, r_y, 0), is fixed in the body.
    let rev = (360.0 / 60.0 * FS) as usize;
    let mean: [f64; 3] = std::array::from_fn(|k| {
        (0..2 * rev).map(|r| acc_body(&rec, r)[k]).sum::<f64>() / (2 * rev) as f64 / dt
    });
    let up = EARTH_RATE_RAD_S * (p.latitude_deg * DEG).sin();
    let c = w * w + 2.0 * up * w;
    let want = [-c * 0.03, c * 0.02, g];
    for k in 0..3 {
        assert!(
            (mean[k] - want[k]).abs() < 1e-9,
            "axis {k}: {} vs {}",
            mean[k],
            want[k]
        );
    }
}

#[test]
fn the_wobble_tilts_gravity_in_the_body_once_per_revolution() {
    let mut p = quiet_acc(noise_free(12.0));
    p.inner_rate_deg_s = 30.0;
    p.rest_s = 0.0;
    p.spin_up_s = Some(0.0);
    p.wobble_arcsec = 2.0;
    let rec = simulate(&p).unwrap();
    let wob = rec.truth.wobble.unwrap();
    let g = rec.truth.gravity_m_s2;
    let dt = 1.0 / FS;
    // f^b = (I - [rho x]) (0, 0, g) = (-rho_y g, rho_x g, g), rho_b = w (cos a, sin a, 0),
    // a = (m - 1) theta + phase, over a sample (the mean of sin over the sample: sinc ~ 1 - 1e-6).
    let amp = wob.amplitude_rad * g;
    for row in [3, 500, 2001] {
        let th = (row as f64 + 0.5) * dt * 30.0 * DEG;
        let a = th + wob.phase_rad;
        let f = acc_body(&rec, row).map(|v| v / dt);
        assert!(
            (f[0] + amp * a.sin()).abs() < 1e-3 * amp,
            "{} vs {}",
            f[0],
            -amp * a.sin()
        );
        assert!(
            (f[1] - amp * a.cos()).abs() < 1e-3 * amp,
            "{} vs {}",
            f[1],
            amp * a.cos()
        );
    }
    // Harmonic 1 is a constant tilt: the force's x, y in the body do not move.
    let rec = simulate(&SimParams {
        wobble_harmonic: 1,
        ..p
    })
    .unwrap();
    let f0 = acc_body(&rec, 10);
    let f1 = acc_body(&rec, 1700);
    assert!((f0[0] - f1[0]).abs() < 1e-12 && (f0[1] - f1[1]).abs() < 1e-12);
}

#[test]
fn the_axis_non_orthogonality_puts_the_outer_rate_on_the_inner_axis() {
    // Inner locked, outer turning: the z gyro triad sees beta_dot sin(delta) more than with a
    // perpendicular axis (the Earth-rate difference is delta times Earth rate, 1e-10 rad/s).
    let mut p = noise_free(20.0);
    p.outer_schedule = vec![Segment {
        rate_deg_s: 6.0,
        duration_s: 0.0,
    }];
    p.rest_s = 0.0;
    let ideal = simulate(&p).unwrap();
    let skew = simulate(&SimParams {
        axis_nonorthogonality_arcsec: 30.0,
        ..p
    })
    .unwrap();
    let n = ideal.time.len();
    let z = |rec: &Recording| {
        let a = gyro_angle(rec, 0, n);
        (0..3).map(|i| C_B_A[i][2] * a[i]).sum::<f64>()
    };
    let t = n as f64 / FS;
    // The ramp lasts 0.2 s at 30 deg/s^2: the outer axis turns 6 (t - 0.1) deg.
    let beta = 6.0 * DEG * (t - 0.1);
    let want = beta * (30.0 * ARCSEC).sin();
    assert!(
        ((z(&skew) - z(&ideal)) - want).abs() < 1e-3 * want,
        "{} vs {want}",
        z(&skew) - z(&ideal)
    );
}

/// An angle difference in arcsec, wrapped to (-648000, 648000].
fn wrap_arcsec(x: f64) -> f64 {
    let turn = 1_296_000.0;
    x - turn * ((x + 0.5 * turn) / turn).floor()
}

#[test]
fn the_encoder_reports_its_once_and_twice_per_revolution_error() {
    let mut p = noise_free(10.0);
    p.inner_rate_deg_s = 45.0;
    p.rest_s = 1.0;
    p.delay_s = 0.0;
    p.encoder_resolution_deg = 0.0;
    p.encoder_error_arcsec = [2.0, 1.0];
    p.outer_angle_deg = 30.0;
    let rec = simulate(&p).unwrap();
    let [ph_in, ph_out] = rec.truth.encoder_error_phase_rad;
    for row in [0, 150, 999, 1999] {
        let t = rec.time[row];
        let th = rec.inner_angle_deg_at(t) * DEG;
        let err = 2.0 * (th + ph_in[0]).sin() + (2.0 * th + ph_in[1]).sin();
        let got = wrap_arcsec((rec.inner_angle_deg[row] - th / DEG) * 3600.0);
        assert!((got - err).abs() < 1e-6, "row {row}: {got} vs {err}");
    }
    let be = 30.0 * DEG;
    let err = 2.0 * (be + ph_out[0]).sin() + (2.0 * be + ph_out[1]).sin();
    let got = wrap_arcsec((rec.outer_angle_deg[5] - 30.0) * 3600.0);
    assert!((got - err).abs() < 1e-6, "{got} vs {err}");
}

#[test]
fn accelerometer_scale_factors_and_misalignments_act_in_the_a_frame() {
    let mut p = quiet_acc(noise_free(1.0));
    p.acc_sf_error_ppm = [100.0, -50.0, 20.0];
    p.acc_misalignment_arcsec = [10.0, -5.0, 3.0, 8.0, -2.0, 6.0];
    let rec = simulate(&p).unwrap();
    let g = rec.truth.gravity_m_s2;
    let dt = 1.0 / FS;
    let k = p.acc_sf_error_ppm.map(|x| x * 1e-6);
    let m = p.acc_misalignment_arcsec.map(|x| x * ARCSEC);
    let e = [
        [1.0 + k[0], m[0], m[1]],
        [m[2], 1.0 + k[1], m[3]],
        [m[4], m[5], 1.0 + k[2]],
    ];
    // Level and at rest: a-frame ideal force C_b^a (0, 0, g).
    let ideal = mat_vec(&C_B_A, [0.0, 0.0, g]);
    let want = mat_vec(&e, ideal);
    let a = rec.acc.as_ref().unwrap();
    for i in 0..3 {
        assert!(
            (a[i][7] / dt - want[i]).abs() < 1e-12,
            "{} vs {}",
            a[i][7] / dt,
            want[i]
        );
    }
    assert!(
        rec.metadata
            .iter()
            .any(|(k, v)| k == "height_m" && v == &format!("{}", p.height_m))
    );
}

#[test]
fn out_of_range_turntable_values_are_named() {
    let base = noise_free(1.0);
    let cases: [(SimParams, &str); 4] = [
        (
            SimParams {
                lock_in_deg_s: 2.0,
                ..base.clone()
            },
            "rate_bias_threshold_deg_s",
        ),
        (
            SimParams {
                wobble_harmonic: 0,
                ..base.clone()
            },
            "wobble_harmonic",
        ),
        (
            SimParams {
                sf_run_scatter_ppm: [-1.0, 0.0],
                ..base.clone()
            },
            "sf_run_scatter_ppm",
        ),
        (
            SimParams {
                lever_arm_m: [f64::NAN, 0.0, 0.0],
                ..base
            },
            "lever_arm_m",
        ),
    ];
    for (p, name) in cases {
        let e = simulate(&p).unwrap_err().to_string();
        assert!(e.contains(name), "{e}");
    }
}
