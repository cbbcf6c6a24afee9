#![allow(clippy::needless_range_loop)]

use super::geometry::{mat_mul, mat_vec, transpose};
use super::*;

/// All stochastic and systematic errors off, negligible quantisation.
pub(super) fn noise_free(duration_s: f64) -> SimParams {
    SimParams {
        seed: 7,
        duration_s,
        pulse_weight_arcsec: [1e-5; 3],
        arw_deg_rth: Some([0.0; 3]),
        bias_deg_h: [0.0; 3],
        bias_instability_deg_h: [0.0; 3],
        rrw_deg_h_rth: [0.0; 3],
        temperature_trend: Some(false),
        harmonics: Some(Vec::new()),
        rate_ripple: Some(Vec::new()),
        accelerometers: false,
        ..SimParams::default()
    }
}

/// Cumulative angle per gyro (arcsec) from the pulses: exact i64 sums times the weight.
pub(super) fn cumulative_arcsec(rec: &Recording) -> [Vec<f64>; 3] {
    std::array::from_fn(|i| {
        let s = rec.truth.pulse_weight_arcsec[i];
        let mut n: i64 = 0;
        rec.gyro[i]
            .iter()
            .map(|&x| {
                n += x;
                n as f64 * s
            })
            .collect()
    })
}

pub(super) fn total_arcsec(rec: &Recording) -> [f64; 3] {
    std::array::from_fn(|i| {
        rec.gyro[i].iter().sum::<i64>() as f64 * rec.truth.pulse_weight_arcsec[i]
    })
}

#[test]
fn geometry_c_b_a() {
    let cab = transpose(&C_B_A);
    let id = mat_mul(&C_B_A, &cab);
    for (i, row) in id.iter().enumerate() {
        for (j, x) in row.iter().enumerate() {
            let want = if i == j { 1.0 } else { 0.0 };
            assert!((x - want).abs() < 1e-15, "C C^T [{i}][{j}] = {x}");
        }
    }
    let m = &C_B_A;
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    assert!((det - 1.0).abs() < 1e-15, "det = {det}");
    for (i, row) in C_B_A.iter().enumerate() {
        let tilt = row[2].acos() / DEG;
        assert!((tilt - 54.735_610_317).abs() < 1e-8, "tilt {tilt}");
        let az = row[1].atan2(row[0]).rem_euclid(TAU) / DEG;
        assert!((az - 120.0 * i as f64).abs() < 1e-12, "azimuth {az}");
    }
    // Static, level, North-aligned (theta = 0, beta = 0): omega^b = (0, Omega_N, Omega_U).
    let wb = geometry::earth_rate_body(geometry::earth_rate_enu(39.98), 0.0, 0.0);
    assert!((wb[1] / DEG_PER_H - 11.52).abs() < 0.01 && (wb[2] / DEG_PER_H - 9.67).abs() < 0.01);
    let e = earth_rate_on_gyros_deg_h(39.98, 0.0, 0.0);
    let back = mat_vec(&cab, e);
    assert!(
        back[0].abs() < 1e-12 && (back[1] - 11.52).abs() < 0.01 && (back[2] - 9.67).abs() < 0.01
    );
}

fn small_rate_biased(seed: u64) -> SimParams {
    SimParams {
        seed,
        duration_s: 200.0, // 40000 rows = 3 chunks
        mode: Mode::RateBiased,
        inner_rate_deg_s: 60.0,
        bias_instability_model: InstabilityModel::Flicker,
        encoder_noise_deg: 1e-4,
        drop_rate_per_hour: 360.0,
        ..SimParams::default()
    }
}

#[test]
fn deterministic_across_seeds_and_threads() {
    let p = small_rate_biased(42);
    let a = simulate(&p).unwrap();
    let b = simulate(&p).unwrap();
    assert_eq!(a, b);
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let two = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let a1 = one.install(|| simulate(&p).unwrap());
    let a2 = two.install(|| simulate(&p).unwrap());
    assert_eq!(a, a1);
    assert_eq!(a, a2);
    let c = simulate(&small_rate_biased(43)).unwrap();
    assert_ne!(a.gyro, c.gyro);
    assert_ne!(a.truth.harmonics, c.truth.harmonics);
    assert_eq!(a.truth.harmonics.len(), 9);
    assert_eq!(a.truth.rate_ripple.len(), 2);
}

#[test]
fn noise_free_rest_sums_to_earth_rate() {
    let mut p = noise_free(600.0);
    p.accelerometers = true;
    p.acc_vrw_ug_rthz = 0.0;
    let rec = simulate(&p).unwrap();
    let t = 600.0;
    let want = earth_rate_on_gyros_deg_h(p.latitude_deg, 0.0, 0.0);
    assert_eq!(want, rec.truth.earth_rate_at_rest_deg_h);
    let got = total_arcsec(&rec);
    for i in 0..3 {
        let expect = want[i] * t; // deg/h * s = arcsec
        assert!(
            (got[i] - expect).abs() <= 2e-5,
            "gyro {i}: {} vs {expect}",
            got[i]
        );
    }
    // Accelerometers: f^a = C_b^a (0, 0, g) = g / sqrt(3) on each axis.
    let acc = rec.acc.as_ref().unwrap();
    for a in acc {
        let dv: f64 = a.iter().sum();
        let want = rec.truth.gravity_m_s2 / 3f64.sqrt() * t;
        assert!((dv - want).abs() <= 1.0001e-5, "{dv} vs {want}");
        assert!(
            a.iter()
                .all(|x| (x / 1e-5 - (x / 1e-5).round()).abs() < 1e-6),
            "not quantised"
        );
    }
}

#[test]
fn noise_free_rotation_z_virtual_gyro_follows_table() {
    let mut p = noise_free(600.0);
    p.inner_rate_deg_s = 60.0;
    let rec = simulate(&p).unwrap();
    let cum = cumulative_arcsec(&rec);
    let omega_u = EARTH_RATE_RAD_S * (p.latitude_deg * DEG).sin() / ARCSEC; // arcsec/s
    let cab = transpose(&C_B_A);
    let mut checked = 0;
    // Every 0.1 s, including rest (0-5 s), spin-up (5-7 s) and constant rate.
    for (k, t) in rec.time.iter().enumerate().step_by(20) {
        let zb = mat_vec(&cab, [cum[0][k], cum[1][k], cum[2][k]])[2];
        let table = (rec.truth.inner_angle_deg_at(*t) - p.inner_start_deg) * 3600.0;
        let want = table + omega_u * t;
        assert!((zb - want).abs() < 5e-5, "t={t}: z_b {zb} vs {want}");
        checked += 1;
    }
    assert_eq!(checked, 6000);
    // End of record: 593 s at 60 deg/s plus 60 deg during the 2 s spin-up.
    let end = rec.truth.inner_angle_deg_at(600.0);
    assert!((end - (593.0 * 60.0 + 60.0)).abs() < 1e-9, "{end}");
}

#[test]
fn noise_free_outer_rotation_x_virtual_gyro_follows_outer_axis() {
    // Inner at rest at 0: omega^b = (beta_dot, 0, 0) + C_n^b omega_ie^n, and the Earth rate has
    // no East component, so sum dtheta_x^b = beta(t) - beta(0).
    let mut p = noise_free(120.0);
    p.outer_schedule = vec![
        Segment {
            rate_deg_s: 6.0,
            duration_s: 50.0,
        },
        Segment {
            rate_deg_s: -10.0,
            duration_s: 0.0,
        },
    ];
    p.encoder_resolution_deg = 0.0;
    let rec = simulate(&p).unwrap();
    let cum = cumulative_arcsec(&rec);
    let cab = transpose(&C_B_A);
    for (k, t) in rec.time.iter().enumerate().step_by(10) {
        let xb = mat_vec(&cab, [cum[0][k], cum[1][k], cum[2][k]])[0];
        let want = (rec.truth.outer_angle_deg_at(*t) - p.outer_angle_deg) * 3600.0;
        assert!((xb - want).abs() < 5e-5, "t={t}: x_b {xb} vs {want}");
        let rep = rec.outer_angle_deg[k];
        let truth = rec
            .truth
            .outer_angle_deg_at(t - p.delay_s)
            .rem_euclid(360.0);
        let d = (rep - truth + 180.0).rem_euclid(360.0) - 180.0;
        assert!(d.abs() < 1e-9, "t={t}: outer {rep} vs {truth}");
    }
}

#[test]
fn bprime_errors_scale_z_virtual_gyro() {
    let mut p = noise_free(300.0);
    p.inner_rate_deg_s = 60.0;
    p.sf_error_ppm = [9.0, 7.0, 3.5];
    p.misalignment_arcsec = [3.0, -2.0, 4.0, -3.0, 2.0];
    p.bprime_bias_deg_h = [0.017, 0.011, 0.020];
    let rec = simulate(&p).unwrap();
    let tot = total_arcsec(&rec);
    let zb = mat_vec(&transpose(&C_B_A), tot)[2];
    let t = 300.0;
    let omega_u = EARTH_RATE_RAD_S * (p.latitude_deg * DEG).sin() / ARCSEC;
    let theta = rec.truth.inner_angle_deg_at(t) * 3600.0;
    // Horizontal body rates integrate to ~Omega_N / omega (bounded) and see only arcsec gammas.
    let want = (1.0 + 3.5e-6) * (theta + omega_u * t) + 0.020 * t;
    assert!(
        (zb - want).abs() < 1e-3,
        "{zb} vs {want}, diff {}",
        zb - want
    );
    assert!(
        (zb - (theta + omega_u * t + 0.02 * t)).abs() > 100.0,
        "SF error not applied"
    );
}

#[test]
fn bias_trend_integrates_to_analytic() {
    let mut p = noise_free(1800.0);
    p.temperature_trend = Some(true);
    p.bias_deg_h = [0.01, -0.02, 0.015];
    let rec = simulate(&p).unwrap();
    let t = 1800.0;
    let tau = p.thermal_tau_s;
    let earth = earth_rate_on_gyros_deg_h(p.latitude_deg, 0.0, 0.0);
    let got = total_arcsec(&rec);
    for i in 0..3 {
        let trend = 0.02 * (t - tau * (1.0 - (-t / tau).exp())) + 0.005 * t / 2.0;
        let want = (earth[i] + p.bias_deg_h[i]) * t + trend;
        assert!(
            (got[i] - want).abs() < 1e-4,
            "gyro {i}: {} vs {want}",
            got[i]
        );
    }
    let temp_end = rec.temperature_degc.last().unwrap();
    assert!((temp_end - (25.0 + 10.0 * (1.0 - (-t / tau).exp()))).abs() < 1e-12);
    assert!(rec.truth.temperature_trend);
}

#[test]
fn harmonic_written_as_sine_of_table_angle() {
    let mut p = noise_free(60.0);
    p.inner_rate_deg_s = 60.0;
    let base = simulate(&p).unwrap();
    p.harmonics = Some(vec![Harmonic {
        k: 3,
        amplitude_deg_h: [1.0, 0.0, 0.5],
        phase_rad: [0.3, 0.0, -1.0],
    }]);
    let with = simulate(&p).unwrap();
    let (cb, cw) = (cumulative_arcsec(&base), cumulative_arcsec(&with));
    let w = 60.0 * DEG;
    // Constant rate from 7 s: int A sin(3 theta + phi) dt = A / (3 w) (cos(3 th1 + phi) - cos(3 th2 + phi)).
    let (r1, r2) = (7 * 200 - 1, 50 * 200 - 1 + 37);
    let (t1, t2) = (with.time[r1], with.time[r2]);
    let (th1, th2) = (
        with.truth.inner_angle_deg_at(t1) * DEG,
        with.truth.inner_angle_deg_at(t2) * DEG,
    );
    for (i, (a, ph)) in [(1.0, 0.3), (0.0, 0.0), (0.5, -1.0)]
        .into_iter()
        .enumerate()
    {
        let got = (cw[i][r2] - cw[i][r1]) - (cb[i][r2] - cb[i][r1]);
        let want = a / (3.0 * w) * ((3.0 * th1 + ph).cos() - (3.0 * th2 + ph).cos()); // deg/h * s
        assert!((got - want).abs() < 3e-5, "gyro {i}: {got} vs {want}");
    }
}

#[test]
fn white_angle_noise_has_injected_variance() {
    let mut p = noise_free(600.0);
    p.arw_deg_rth = Some([0.001, 0.00033, 0.002]);
    let rec = simulate(&p).unwrap();
    let dt = 1.0 / p.sample_rate_hz;
    let earth = earth_rate_on_gyros_deg_h(p.latitude_deg, 0.0, 0.0);
    let n = rec.time.len() as f64;
    for i in 0..3 {
        let s = p.pulse_weight_arcsec[i];
        let r: Vec<f64> = rec.gyro[i]
            .iter()
            .map(|&x| x as f64 * s - earth[i] * dt)
            .collect();
        let mean = r.iter().sum::<f64>() / n;
        let ss: f64 = r.iter().map(|x| (x - mean).powi(2)).sum();
        // Angle-increment std N [rad/sqrt s] sqrt(dt); quantisation adds S^2/6 (negligible).
        let sigma = p.arw_deg_rth.unwrap()[i] * DEG_PER_RTH * dt.sqrt() / ARCSEC;
        let var = sigma * sigma + s * s / 6.0;
        // (n-1) s^2 / sigma^2 ~ chi2(n-1): 6-sigma normal bound of the chi-square.
        let chi = ss / var;
        let dof = n - 1.0;
        let bound = 6.0 * (2.0 * dof).sqrt();
        assert!(
            (chi - dof).abs() < bound,
            "gyro {i}: chi2 {chi} dof {dof} bound {bound}"
        );
        // White: lag-1 autocorrelation within 6 / sqrt(n).
        let c1: f64 = r
            .windows(2)
            .map(|w| (w[0] - mean) * (w[1] - mean))
            .sum::<f64>()
            / ss;
        assert!(
            c1.abs() < 6.0 / n.sqrt(),
            "gyro {i}: lag-1 correlation {c1}"
        );
    }
}

#[test]
fn slow_noise_grid_has_injected_statistics() {
    // Gauss-Markov innovations x[m+1] - phi x[m] and random-walk steps are white with the
    // injected variance: chi-square bounds on n = 2e5 grid steps.
    let grid_dt = SLOW_STEP as f64 / 200.0;
    let n = 200_000;
    let chi_ok = |ss: f64, var: f64, dof: f64| (ss / var - dof).abs() < 6.0 * (2.0 * dof).sqrt();
    let gm = instability_terms(InstabilityModel::GaussMarkov, 2.0, 600.0, grid_dt);
    let (phi, q, s0) = gm[0];
    assert_eq!(s0, 2.0);
    assert!((q * q - 4.0 * (1.0 - phi * phi)).abs() < 1e-12);
    let x = slow_grid(&gm, 0.0, n + 1, 11, 0);
    let ss: f64 = x.windows(2).map(|w| (w[1] - phi * w[0]).powi(2)).sum();
    assert!(
        chi_ok(ss, q * q, n as f64),
        "GM innovation chi2 {}",
        ss / (q * q)
    );
    let r = slow_grid(&[], 0.3, n + 1, 11, 1);
    assert_eq!(r[0], 0.0);
    let ss: f64 = r.windows(2).map(|w| (w[1] - w[0]).powi(2)).sum();
    assert!(chi_ok(ss, 0.09, n as f64), "RRW chi2 {}", ss / 0.09);
    // Flicker components: one per decade.
    let fl = instability_terms(InstabilityModel::Flicker, 1.0, 600.0, grid_dt);
    assert_eq!(fl.len(), 6);
    assert!(fl.iter().all(|t| (t.2 - FLICKER_SCALE).abs() < 1e-15));
}

#[test]
fn pulse_quantisation_error_bounded_by_one_pulse() {
    // Same seed: the angle noise is identical for any pulse weight; the 1e-5" run is the
    // continuous angle (to 1e-5"), so the difference is the quantisation error of the 1" run.
    let mut p = SimParams {
        seed: 3,
        duration_s: 1800.0,
        mode: Mode::RateBiased,
        inner_rate_deg_s: 60.0,
        accelerometers: false,
        ..SimParams::default()
    };
    let coarse = simulate(&p).unwrap();
    p.pulse_weight_arcsec = [1e-5; 3];
    let fine = simulate(&p).unwrap();
    let (cc, cf) = (cumulative_arcsec(&coarse), cumulative_arcsec(&fine));
    for i in 0..3 {
        let u = coarse.truth.initial_counter_phase[i];
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for (a, b) in cc[i].iter().zip(&cf[i]) {
            let e = a - b;
            lo = lo.min(e);
            hi = hi.max(e);
        }
        // floor(u + x) - x lies in (u - 1, u] pulses; allow the fine run's own 1e-5" steps.
        assert!(
            lo > u - 1.0 - 3e-5 && hi <= u + 3e-5,
            "gyro {i}: error range [{lo}, {hi}], phase {u}"
        );
        assert!(hi - lo > 0.99, "gyro {i}: quantisation range {}", hi - lo);
    }
}

/// With the dither's scrambling the cumulative count still follows the continuous angle,
/// without bias, but its error is independent from row to row: at rest (the Earth rate, a
/// few pulses per second) the plain counter's error moves by less than a tenth of a pulse
/// between rows, the scrambled one's errors have variance 1/6 pulse^2 (f (1 - f) averaged over
/// the fraction f) and no correlation between rows.
#[test]
fn dither_scrambling_makes_the_quantisation_error_white() {
    let mut p = SimParams {
        seed: 11,
        duration_s: 600.0,
        accelerometers: false,
        dither_scramble: true,
        ..SimParams::default()
    };
    let coarse = simulate(&p).unwrap();
    p.pulse_weight_arcsec = [1e-5; 3];
    p.dither_scramble = false;
    let fine = simulate(&p).unwrap();
    p.pulse_weight_arcsec = SimParams::default().pulse_weight_arcsec;
    let plain = simulate(&p).unwrap();
    let (cc, cf, cp) = (
        cumulative_arcsec(&coarse),
        cumulative_arcsec(&fine),
        cumulative_arcsec(&plain),
    );
    for i in 0..3 {
        let w = p.pulse_weight_arcsec[i];
        let e: Vec<f64> = cc[i].iter().zip(&cf[i]).map(|(a, b)| (a - b) / w).collect();
        let n = e.len() as f64;
        let mean = e.iter().sum::<f64>() / n;
        let var = e.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        let lag1 = e
            .windows(2)
            .map(|x| (x[0] - mean) * (x[1] - mean))
            .sum::<f64>()
            / (n - 1.0)
            / var;
        // The error of one reading is floor(x + u) - x plus the latch's; over 120000 rows the
        // mean is known to 0.003 pulse (4 sigma), the variance to 1 % and lag 1 to 0.012.
        let latch = e[0];
        assert!(latch.abs() < 1.0 + 1e-4, "gyro {i}: latch error {latch}");
        assert!(
            (var - 1.0 / 6.0).abs() < 0.01,
            "gyro {i}: error variance {var}"
        );
        assert!(
            lag1.abs() < 0.012 + 0.05,
            "gyro {i}: lag-1 correlation {lag1}"
        );
        let steps_plain = cp[i]
            .iter()
            .zip(&cf[i])
            .map(|(a, b)| (a - b) / w)
            .collect::<Vec<_>>();
        let jumps = steps_plain
            .windows(2)
            .filter(|x| (x[1] - x[0]).abs() > 0.5)
            .count();
        let moved = steps_plain
            .windows(2)
            .filter(|x| (x[1] - x[0]).abs() > 0.1 && (x[1] - x[0]).abs() < 0.5)
            .count();
        assert_eq!(
            moved, 0,
            "gyro {i}: the plain counter's error follows the angle"
        );
        assert!(
            jumps < steps_plain.len() / 5,
            "gyro {i}: {jumps} whole-pulse steps"
        );
    }
}

#[test]
fn turntable_angle_is_delayed_wrapped_and_quantised() {
    for (rate, delay) in [(60.0, 0.001), (-45.0, 0.0123), (90.0, -0.002)] {
        let p = SimParams {
            duration_s: 30.0,
            mode: Mode::RateBiased, // with rate ripple
            inner_start_deg: 350.0,
            inner_schedule: vec![
                Segment {
                    rate_deg_s: rate,
                    duration_s: 10.0,
                },
                Segment {
                    rate_deg_s: -rate,
                    duration_s: 0.0,
                },
            ],
            outer_angle_deg: -90.0,
            delay_s: delay,
            ..SimParams::default()
        };
        let rec = simulate(&p).unwrap();
        let res = p.encoder_resolution_deg;
        for (k, t) in rec.time.iter().enumerate() {
            let rep = rec.inner_angle_deg[k];
            assert!((0.0..360.0).contains(&rep), "{rep}");
            assert!(
                ((rep / res) - (rep / res).round()).abs() < 1e-6,
                "not on the encoder grid: {rep}"
            );
            let truth = rec.truth.inner_angle_deg_at(t - p.delay_s);
            let d = (rep - truth + 180.0).rem_euclid(360.0) - 180.0;
            assert!(
                d.abs() <= 0.5 * res + 1e-9,
                "t={t}: reported {rep} true {truth}"
            );
            assert!((rec.outer_angle_deg[k] - 270.0).abs() < 1e-9);
        }
        // The delay is visible: without it the error would be rate * delay >= 0.06 deg.
        let k = 10 * 200;
        let no_delay = rec.truth.inner_angle_deg_at(rec.time[k]).rem_euclid(360.0);
        assert!((rec.inner_angle_deg[k] - no_delay).abs() > 0.05);
    }
}

#[test]
fn dropped_rows_leave_gaps_and_are_listed() {
    let p = SimParams {
        duration_s: 10.0,
        dropped_rows: vec![1000, 0, 5, 6, 5],
        ..SimParams::default()
    };
    let rec = simulate(&p).unwrap();
    assert_eq!(rec.truth.dropped_rows, vec![0, 5, 6, 1000]);
    assert_eq!(rec.truth.rows_generated, 2000);
    assert_eq!(rec.time.len(), 1996);
    assert_eq!(rec.truth.rows_written, 1996);
    for v in rec.gyro.iter().chain([&rec.gyro[0]]) {
        assert_eq!(v.len(), 1996);
    }
    assert_eq!(rec.inner_angle_deg.len(), 1996);
    assert_eq!(rec.acc.as_ref().unwrap()[2].len(), 1996);
    // Reconstruct the generated row index from the time and compare with the listing.
    let rows: Vec<usize> = rec
        .time
        .iter()
        .map(|t| (t * 200.0).round() as usize - 1)
        .collect();
    let missing: Vec<usize> = (0..2000)
        .filter(|r| rows.binary_search(r).is_err())
        .collect();
    assert_eq!(missing, rec.truth.dropped_rows);
    for (r, t) in rows.iter().zip(&rec.time) {
        assert_eq!(*t, (*r + 1) as f64 / 200.0);
    }
    // Random drops: listed and consistent with the row count.
    let q = SimParams {
        duration_s: 600.0,
        drop_rate_per_hour: 720.0,
        ..SimParams::default()
    };
    let rq = simulate(&q).unwrap();
    let nd = rq.truth.dropped_rows.len();
    assert!(nd > 60 && nd < 190, "{nd} drops, expected ~120");
    assert_eq!(rq.time.len() + nd, 120_000);
    let out_of_range = SimParams {
        duration_s: 10.0,
        dropped_rows: vec![2000],
        ..SimParams::default()
    };
    assert!(simulate(&out_of_range).is_err());
}

fn is_serde<T: serde::Serialize + serde::de::DeserializeOwned>() {}

#[test]
fn metadata_and_serde() {
    use serde::Deserialize;
    use serde::de::value::{Error, MapDeserializer};
    let empty: Vec<(&str, u64)> = Vec::new();
    let p = SimParams::deserialize(MapDeserializer::<_, Error>::new(empty.into_iter())).unwrap();
    assert_eq!(p, SimParams::default());
    let typo = MapDeserializer::<_, Error>::new(vec![("sede", 1u64)].into_iter());
    assert!(SimParams::deserialize(typo).is_err());
    let mode = MapDeserializer::<_, Error>::new(vec![("mode", "rate_biased")].into_iter());
    assert_eq!(SimParams::deserialize(mode).unwrap().mode, Mode::RateBiased);
    // Params and truth are serde structs (compile-time check).
    is_serde::<SimParams>();
    is_serde::<Truth>();
    let p = SimParams {
        mode: Mode::RateBiased,
        duration_s: 20.0,
        pulse_weight_arcsec: [1.0, 1.5, 2.0],
        inner_schedule: vec![
            Segment {
                rate_deg_s: 60.0,
                duration_s: 5.0,
            },
            Segment {
                rate_deg_s: -60.0,
                duration_s: 0.0,
            },
        ],
        ..SimParams::default()
    };
    let rec = simulate(&p).unwrap();
    let keys: Vec<&str> = rec.metadata.iter().map(|(k, _)| k.as_str()).collect();
    assert_eq!(
        keys,
        [
            "sample_rate_hz",
            "pulse_weight_arcsec",
            "mode",
            "latitude_deg",
            "height_m",
            "description"
        ]
    );
    assert_eq!(rec.metadata[0].1, "200");
    assert_eq!(rec.metadata[1].1, "1,1.5,2");
    assert_eq!(rec.metadata[2].1, "rate_biased");
    assert_eq!(rec.metadata[3].1, "39.98");
    assert_eq!(rec.time[0], 1.0 / 200.0);
    assert_eq!(rec.truth.arw_deg_rth, [0.00033; 3]);
    let bad = SimParams {
        sample_rate_hz: 0.0,
        ..SimParams::default()
    };
    assert!(matches!(simulate(&bad), Err(SimError::InvalidParam(_))));
}
