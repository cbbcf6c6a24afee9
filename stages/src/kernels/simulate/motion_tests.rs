//! Table motion of the simulator: spin-up control, ramp shapes, the table jitter, and the
//! ranges of start angle, rest, schedule, lost samples, pulse weight and delay that the
//! randomized studies draw from.

#![allow(clippy::needless_range_loop)]

use super::geometry::transpose;
use super::tests::{cumulative_arcsec, noise_free, total_arcsec};
use super::trajectory::trapezoid_steps;
use super::*;

const FS: f64 = 200.0;

/// `(x + 180) mod 360 - 180`.
fn wrap180(x: f64) -> f64 {
    (x + 180.0).rem_euclid(360.0) - 180.0
}

/// Cumulative z virtual gyro (b-frame z, the inner axis), arcsec, per row.
fn z_cumulative_arcsec(rec: &Recording) -> Vec<f64> {
    let cum = cumulative_arcsec(rec);
    let cab = transpose(&C_B_A);
    (0..rec.time.len())
        .map(|k| mat_vec(&cab, [cum[0][k], cum[1][k], cum[2][k]])[2])
        .collect()
}

/// Earth rate on the inner axis with the outer axis at 0, arcsec/s.
fn omega_up_arcsec_s(p: &SimParams) -> f64 {
    EARTH_RATE_RAD_S * (p.latitude_deg * DEG).sin() / ARCSEC
}

/// The noise-free z virtual gyro follows the true table angle at every row (outer axis at 0:
/// `sum dtheta_z = theta(t) - theta(0) + Omega_U t`), to the 1e-5" pulses.
fn assert_z_gyro_follows_table(rec: &Recording, what: &str) {
    let p = &rec.truth.params;
    let zb = z_cumulative_arcsec(rec);
    let omega_u = omega_up_arcsec_s(p);
    let th0 = rec.inner_angle_deg_at(0.0);
    for (k, t) in rec.time.iter().enumerate() {
        let want = (rec.inner_angle_deg_at(*t) - th0) * 3600.0 + omega_u * t;
        assert!(
            (zb[k] - want).abs() < 5e-5,
            "{what}: t={t}: z_b {} vs {want}",
            zb[k]
        );
    }
}

/// The reported inner angle is the true one at `time - delay`, wrapped and rounded.
fn assert_encoder_reports_delayed_angle(rec: &Recording, what: &str) {
    let p = &rec.truth.params;
    let tol = 0.5 * p.encoder_resolution_deg + 1e-9;
    for (k, t) in rec.time.iter().enumerate() {
        let rep = rec.inner_angle_deg[k];
        assert!((0.0..360.0).contains(&rep), "{what}: {rep}");
        let truth = rec.inner_angle_deg_at(t - p.delay_s);
        let d = wrap180(rep - truth);
        assert!(d.abs() <= tol, "{what}: t={t}: reported {rep} true {truth}");
    }
}

#[test]
fn trapezoid_staircase_follows_the_linear_edges() {
    // Slow reference: the ideal jerk-limited ramp in units of peak acceleration and samples,
    // acceleration s / n1 rising, 1 held, (n - s) / n1 falling; W(s) its rate gain.
    for n in (3..400).chain([1600, 1601, 1602, 6000]) {
        let steps = trapezoid_steps(n);
        let n1 = (n as f64 / 3.0).round() as u64;
        let n2 = n - 2 * n1;
        let m = n1.min(STAIR_STEPS);
        assert_eq!(steps.iter().map(|s| s.0).sum::<u64>(), n, "n {n}");
        assert_eq!(steps.len() as u64, 2 * m + u64::from(n2 > 0), "n {n}");
        let (n, n1f, n2f) = (n as f64, n1 as f64, n2 as f64);
        let ideal = |s: f64| {
            if s <= n1f {
                s * s / (2.0 * n1f)
            } else if s <= n1f + n2f {
                n1f / 2.0 + (s - n1f)
            } else {
                n1f / 2.0 + n2f + (n1f * n1f - (n - s).powi(2)) / (2.0 * n1f)
            }
        };
        // At every step boundary the staircase has gained exactly the ideal rate; inside a
        // step of L samples it departs from it by at most L^2 / (8 n1) (a constant against a
        // line of slope 1 / n1 with the same mean).
        let longest = steps.iter().map(|s| s.0).max().unwrap() as f64;
        let bound = longest * longest / (8.0 * n1f) + 1e-9 * n;
        // Rising, held at the peak, falling.
        let m = m as usize;
        let fracs: Vec<f64> = steps.iter().map(|s| s.1).collect();
        assert!(
            fracs[0] > 0.0 && fracs[..m].windows(2).all(|w| w[0] < w[1]),
            "n {n}"
        );
        assert!(fracs[m - 1] < 1.0 && fracs[m] == 1.0, "n {n}");
        assert!(fracs[m + 1] < 1.0 && fracs[m + 1..].windows(2).all(|w| w[0] > w[1]));
        assert!(*fracs.last().unwrap() > 0.0, "n {n}");
        let (mut s, mut gain) = (0.0, 0.0);
        for &(len, frac) in &steps {
            for j in 1..=len {
                let here = gain + frac * j as f64;
                let d = here - ideal(s + j as f64);
                assert!(
                    d.abs() <= bound,
                    "n {n}: sample {} off by {d}",
                    s + j as f64
                );
            }
            s += len as f64;
            gain += frac * len as f64;
            assert!((gain - ideal(s)).abs() < 1e-9 * n, "n {n}: boundary {s}");
        }
        assert!((gain - (n - n1f)).abs() < 1e-9 * n, "n {n}: gain {gain}");
    }
}

/// Profile pieces of the inner axis, checked for continuity of angle and rate.
fn checked_pieces(rec: &Recording) -> &[ProfilePiece] {
    let pieces = &rec.truth.inner_profile;
    for w in pieces.windows(2) {
        let (a, b) = (w[0], w[1]);
        let u = b.t_start_s - a.t_start_s;
        let rate = a.rate0_deg_s + a.accel_deg_s2 * u;
        let angle = a.angle0_deg + u * (a.rate0_deg_s + 0.5 * a.accel_deg_s2 * u);
        assert!(
            (b.rate0_deg_s - rate).abs() < 1e-9,
            "rate jump at {}",
            b.t_start_s
        );
        assert!(
            (b.angle0_deg - angle).abs() < 1e-9,
            "angle jump at {}",
            b.t_start_s
        );
    }
    pieces
}

#[test]
fn spin_up_s_sets_the_first_ramp_and_later_ramps_keep_max_accel() {
    for (spin_up, shape, pause_first) in [
        (8.0, RampShape::Uniform, false),
        (8.0012, RampShape::Uniform, false),
        (30.0, RampShape::Trapezoidal, false),
        (0.5, RampShape::Uniform, true),
        (8.0, RampShape::Trapezoidal, true),
    ] {
        let mut schedule = vec![
            Segment {
                rate_deg_s: 60.0,
                duration_s: 3.0,
            },
            Segment {
                rate_deg_s: 20.0,
                duration_s: 0.0,
            },
        ];
        if pause_first {
            schedule.insert(
                0,
                Segment {
                    rate_deg_s: 0.0,
                    duration_s: 3.0,
                },
            );
        }
        let p = SimParams {
            rest_s: 2.0,
            spin_up_s: Some(spin_up),
            ramp_shape: shape,
            inner_schedule: schedule,
            ..noise_free(45.0)
        };
        let rec = simulate(&p).unwrap();
        let what = format!("spin-up {spin_up} {shape:?}");
        let pieces = checked_pieces(&rec);
        let start = if pause_first { 1000 } else { 400 };
        let n = (spin_up * FS).round() as u64;
        let first = pieces.iter().position(|q| q.start_row == start).unwrap();
        let hold = pieces
            .iter()
            .position(|q| q.start_row == start + n)
            .unwrap();
        assert!(
            pieces[..first]
                .iter()
                .all(|q| q.rate0_deg_s == 0.0 && q.accel_deg_s2 == 0.0)
        );
        assert!(
            pieces[first..hold].iter().all(|q| q.accel_deg_s2 > 0.0),
            "{what}"
        );
        assert_eq!(pieces[hold].accel_deg_s2, 0.0, "{what}");
        assert!((pieces[hold].rate0_deg_s - 60.0).abs() < 1e-12, "{what}");
        let peak = pieces[first..hold]
            .iter()
            .map(|q| q.accel_deg_s2)
            .fold(0.0, f64::max);
        let mean = 60.0 / (n as f64 / FS);
        match shape {
            RampShape::Uniform => {
                assert_eq!(hold - first, 1, "{what}");
                assert!((peak - mean).abs() < 1e-9, "{what}: {peak} vs {mean}");
            }
            RampShape::Trapezoidal => {
                assert_eq!(hold - first, 2 * STAIR_STEPS as usize + 1, "{what}");
                let n1 = (n as f64 / 3.0).round();
                let want = 60.0 / ((n as f64 - n1) / FS);
                // The top step holds the peak exactly; 1.5 x the mean up to the rounding of n1.
                assert!((peak - want).abs() < 1e-9, "{what}: peak {peak} vs {want}");
                assert!((peak / mean - 1.5).abs() < 3.0 / n as f64, "{what}");
            }
        }
        // The later 60 -> 20 ramp keeps max_accel_deg_s2 = 30: ceil(40 / 30 * 200) samples.
        let second = start + n + 600;
        let after = pieces.iter().position(|q| q.start_row == second).unwrap();
        let end = pieces[after + 1..]
            .iter()
            .find(|q| q.accel_deg_s2 == 0.0)
            .unwrap();
        assert_eq!(end.start_row - second, 267, "{what}");
        assert!((end.rate0_deg_s - 20.0).abs() < 1e-12, "{what}");
        assert_z_gyro_follows_table(&rec, &what);
        assert_encoder_reports_delayed_angle(&rec, &what);
    }
}

#[test]
fn trapezoidal_ramps_shape_every_ramp_of_both_axes() {
    let inner = SimParams {
        ramp_shape: RampShape::Trapezoidal,
        inner_schedule: vec![
            Segment {
                rate_deg_s: 60.0,
                duration_s: 5.0,
            },
            Segment {
                rate_deg_s: -30.0,
                duration_s: 0.0,
            },
        ],
        ..noise_free(20.0)
    };
    let rec = simulate(&inner).unwrap();
    let pieces = checked_pieces(&rec);
    // Rest, 2 x 21 ramp pieces (400 and 600 samples: 10 steps per edge and the hold), 2 holds.
    assert_eq!(pieces.len(), 1 + 2 * 21 + 2);
    assert!((pieces.last().unwrap().rate0_deg_s + 30.0).abs() < 1e-12);
    assert_eq!(rec.truth.ramp_shape, RampShape::Trapezoidal);
    // The kernel integrates the staircase exactly.
    assert_z_gyro_follows_table(&rec, "trapezoidal inner");
    assert_encoder_reports_delayed_angle(&rec, "trapezoidal inner");
    // The outer axis, inner at rest at 0: sum dtheta_x^b = beta(t) - beta(0) (the Earth rate
    // has no East component).
    let outer = SimParams {
        ramp_shape: RampShape::Trapezoidal,
        outer_schedule: vec![Segment {
            rate_deg_s: 6.0,
            duration_s: 0.0,
        }],
        ..noise_free(20.0)
    };
    let rec = simulate(&outer).unwrap();
    assert_eq!(rec.truth.outer_profile.len(), 1 + 21 + 1);
    let ramp_end = &rec.truth.outer_profile[22];
    assert_eq!(ramp_end.start_row, 1000 + 40);
    assert!((ramp_end.rate0_deg_s - 6.0).abs() < 1e-12);
    let cum = cumulative_arcsec(&rec);
    let cab = transpose(&C_B_A);
    for (k, t) in rec.time.iter().enumerate() {
        let xb = mat_vec(&cab, [cum[0][k], cum[1][k], cum[2][k]])[0];
        let want = rec.truth.outer_angle_deg_at(*t) * 3600.0;
        assert!((xb - want).abs() < 5e-5, "t={t}: x_b {xb} vs {want}");
    }
}

#[test]
fn at_speed_from_the_first_row_extrapolates_before_the_record() {
    for (delay, ripple) in [
        (0.0, false),
        (0.003, false),
        (0.005, false),
        (0.007, false),
        (0.0123, true),
        (-0.002, true),
    ] {
        let mut p = SimParams {
            rest_s: 0.0,
            spin_up_s: Some(0.0),
            inner_rate_deg_s: 60.0,
            inner_start_deg: 174.0,
            delay_s: delay,
            encoder_resolution_deg: 0.0,
            ..noise_free(20.0)
        };
        if ripple {
            p.rate_ripple = None;
            p.mode = Mode::RateBiased;
            p.harmonics = Some(Vec::new());
        }
        let rec = simulate(&p).unwrap();
        let what = format!("delay {delay}, ripple {ripple}");
        let pieces = &rec.truth.inner_profile;
        assert_eq!(pieces.len(), 1, "{what}");
        assert!((pieces[0].rate0_deg_s - 60.0).abs() < 1e-12, "{what}");
        assert_eq!(pieces[0].accel_deg_s2, 0.0, "{what}");
        // Before the record the table turns at 60 deg/s, not at rest.
        let before = rec.truth.inner_angle_deg_at(-0.002);
        let nominal = 174.0 - 0.12;
        // The ripple moves the angle by rho (theta - theta_start) ~ 4e-8 rad over 0.12 deg.
        let tol = if ripple { 1e-5 } else { 1e-9 };
        assert!((before - nominal).abs() < tol, "{what}: {before}");
        if !ripple {
            for (k, t) in rec.time.iter().enumerate().take(400) {
                let want = (174.0 + 60.0 * (t - delay)).rem_euclid(360.0);
                let got = rec.inner_angle_deg[k];
                assert!(
                    wrap180(got - want).abs() < 1e-9,
                    "{what}: row {k}: {got} vs {want}"
                );
            }
            // The gyros see the full rate from the first sample on.
            let zb = z_cumulative_arcsec(&rec);
            let want = 60.0 * 3600.0 / FS + omega_up_arcsec_s(&p) / FS;
            assert!((zb[0] - want).abs() < 5e-5, "{what}: {} vs {want}", zb[0]);
        }
        assert_z_gyro_follows_table(&rec, &what);
        assert_encoder_reports_delayed_angle(&rec, &what);
    }
    // With a ramp from t = 0 (rest_s = 0, spin-up from max_accel_deg_s2) the table was at rest
    // before the record.
    let p = SimParams {
        rest_s: 0.0,
        inner_rate_deg_s: 60.0,
        inner_start_deg: 174.0,
        delay_s: 0.007,
        encoder_resolution_deg: 0.0,
        ..noise_free(10.0)
    };
    let rec = simulate(&p).unwrap();
    assert!((rec.truth.inner_angle_deg_at(-0.002) - 174.0).abs() < 1e-12);
    assert!((rec.inner_angle_deg[0] - 174.0).abs() < 1e-12);
    assert_eq!(rec.truth.inner_profile[0].start_row, 0);
    assert!((rec.truth.inner_profile[0].accel_deg_s2 - 30.0).abs() < 1e-12);
    assert_z_gyro_follows_table(&rec, "ramp from t = 0");
    assert_encoder_reports_delayed_angle(&rec, "ramp from t = 0");
}

#[test]
fn table_jitter_is_a_gauss_markov_angle() {
    // Known zero mean: the mean square of n AR(1) samples has relative std
    // sqrt(2 (1 + phi^2) / ((1 - phi^2) n)), the lag-1 autocorrelation std sqrt((1 - phi^2) / n)
    // (Bartlett). Bounds at 5 of those sigmas, on 3 seeds and 2 correlation times.
    let rows = 200_000;
    let sigma = 2.0 * ARCSEC;
    for tau in [0.02, 0.1] {
        let phi = (-1.0 / (FS * tau)).exp();
        for seed in 1..=3 {
            let jt = TableJitter::generate(sigma, tau, FS, rows, 0.003, seed);
            // The grid covers the gyro instants 0..rows and the encoder instants.
            assert!(jt.first_index <= -1);
            assert!(jt.first_index + jt.angle_rad.len() as i64 > rows as i64);
            let x = &jt.angle_rad;
            let n = x.len() as f64;
            let ms: f64 = x.iter().map(|v| v * v).sum::<f64>() / n;
            let rel = ms / (sigma * sigma) - 1.0;
            let rel_sd = (2.0 * (1.0 + phi * phi) / ((1.0 - phi * phi) * n)).sqrt();
            assert!(
                rel.abs() < 5.0 * rel_sd,
                "tau {tau} seed {seed}: variance off by {rel}"
            );
            let c1: f64 = x.windows(2).map(|w| w[0] * w[1]).sum::<f64>()
                / x.iter().map(|v| v * v).sum::<f64>();
            let r_sd = ((1.0 - phi * phi) / n).sqrt();
            assert!(
                (c1 - phi).abs() < 5.0 * r_sd,
                "tau {tau} seed {seed}: lag-1 {c1} vs {phi}"
            );
        }
    }
    // Linear between the grid instants.
    let jt = TableJitter::generate(sigma, 0.02, FS, 100, 0.0, 9);
    let (a, b) = (jt.at_row(10), jt.at_row(11));
    assert!((jt.at_position(10.25) - (0.75 * a + 0.25 * b)).abs() < 1e-18);
    assert!((jt.angle_deg_at(10.25 / FS) - (0.75 * a + 0.25 * b).to_degrees()).abs() < 1e-15);
}

#[test]
fn gyros_and_encoder_both_see_the_table_jitter() {
    // Noise-free, no encoder rounding: the encoder reports the nominal angle plus the jitter,
    // the z gyro sums the same motion, so their difference is a constant (-j(0)).
    let p = SimParams {
        inner_rate_deg_s: 60.0,
        rest_s: 1.0,
        delay_s: 0.0,
        encoder_resolution_deg: 0.0,
        table_jitter_arcsec: 2.0,
        ..noise_free(60.0)
    };
    let rec = simulate(&p).unwrap();
    let jt = rec.table_jitter.as_ref().unwrap();
    assert_eq!(rec.truth.table_jitter_arcsec, 2.0);
    assert_eq!(rec.truth.table_jitter_tau_s, 0.02);
    let zb = z_cumulative_arcsec(&rec);
    let omega_u = omega_up_arcsec_s(&p);
    let j0 = jt.angle_deg_at(0.0) * 3600.0;
    let mut ss = 0.0;
    for (k, t) in rec.time.iter().enumerate() {
        let nominal = rec.truth.inner_angle_deg_at(*t);
        let jit = jt.angle_deg_at(*t) * 3600.0;
        let enc = wrap180(rec.inner_angle_deg[k] - nominal) * 3600.0;
        assert!(
            (enc - jit).abs() < 1e-6,
            "t={t}: encoder sees {enc}, jitter {jit}"
        );
        ss += enc * enc;
        let gyro = zb[k] - omega_u * t - (nominal - p.inner_start_deg) * 3600.0;
        assert!((gyro - (jit - j0)).abs() < 5e-5, "t={t}: gyro sees {gyro}");
        assert!(
            (gyro - enc + j0).abs() < 5e-5,
            "t={t}: gyro - table = {}",
            gyro - enc
        );
    }
    // The jitter is there: 2" rms. Its mean square over n = 12000 samples has relative std
    // sqrt(2 (1 + phi^2) / ((1 - phi^2) n)) = 2.6 % (phi = exp(-1/4)), the rms half that;
    // bound 5 of those: 0.13".
    let rms = (ss / rec.time.len() as f64).sqrt();
    assert!((rms - 2.0).abs() < 0.13, "jitter rms {rms}");
    assert_z_gyro_follows_table(&rec, "jitter");
    assert_encoder_reports_delayed_angle(&rec, "jitter");
}

#[test]
fn gyro_angle_minus_table_angle_holds_no_jitter_with_realistic_sensors() {
    // 1.6" pulses, 1e-4 deg encoder rounding (and noise), a delay of one sample and one that
    // falls between samples, at 60 deg/s from the first row. The gyro angle at time - delay
    // (linear between rows: exact for the constant rate and the jitter) minus the reported
    // angle is -j(0) plus the z_b counter error minus the encoder error. Each counter's
    // cumulative error lies in ((u_i - 1) S, u_i S] (u_i its initial phase), z_b is their sum
    // over sqrt(3), the rounding within +-res/2, the noise within 6 sigma (2e-9 per row), so
    // every row lies in a window of width sqrt(3) S + res (+ 12 sigma). A side that missed the
    // 2" rms jitter would leave it in the difference, far outside the window somewhere.
    for delay in [0.005, 0.003] {
        for noise in [0.0, 1e-4] {
            let p = SimParams {
                rest_s: 0.0,
                spin_up_s: Some(0.0),
                inner_rate_deg_s: 60.0,
                inner_start_deg: 174.0,
                pulse_weight_arcsec: [1.6; 3],
                delay_s: delay,
                encoder_resolution_deg: 1e-4,
                encoder_noise_deg: noise,
                table_jitter_arcsec: 2.0,
                ..noise_free(120.0)
            };
            let rec = simulate(&p).unwrap();
            let what = format!("delay {delay} noise {noise}");
            let jt = rec.table_jitter.as_ref().unwrap();
            let zb = z_cumulative_arcsec(&rec);
            let omega_u = omega_up_arcsec_s(&p);
            let s = 1.6;
            let u: f64 = rec.truth.initial_counter_phase.iter().sum();
            let r3 = 3f64.sqrt();
            let slack = 0.5 * 1e-4 * 3600.0 + 6.0 * noise * 3600.0 + 1e-6;
            let (lo, hi) = ((u - 3.0) * s / r3 - slack, u * s / r3 + slack);
            let j0 = jt.angle_deg_at(0.0) * 3600.0;
            let lag = delay * FS;
            let (mut outside_without_jitter, mut rows) = (0, 0);
            for k in 2..rec.time.len() {
                // Gyro angle at (k + 1 - lag) / fs; row m - 1 ends at m / fs.
                let x = k as f64 + 1.0 - lag;
                let i = x.floor() as usize;
                let f = x - i as f64;
                let z = |m: usize| zb[m - 1];
                let zg = if f == 0.0 {
                    z(i)
                } else {
                    z(i) + f * (z(i + 1) - z(i))
                };
                let t = x / FS;
                let nominal = 60.0 * 3600.0 * t;
                let table = wrap180(rec.inner_angle_deg[k] - (174.0 + 60.0 * t)) * 3600.0 + nominal;
                let d = zg - omega_u * t - table + j0;
                assert!(
                    d > lo && d <= hi,
                    "{what}: row {k}: {d} outside ({lo}, {hi}]"
                );
                // The same check against a jitter-free table angle fails.
                let d_nominal = zg - omega_u * t - nominal + j0;
                if !(d_nominal > lo && d_nominal <= hi) {
                    outside_without_jitter += 1;
                }
                rows += 1;
            }
            assert!(
                outside_without_jitter > rows / 50,
                "{what}: {outside_without_jitter}"
            );
        }
    }
}

/// A 2-chunk record with every new parameter on.
fn all_motion(seed: u64) -> SimParams {
    SimParams {
        seed,
        duration_s: 200.0,
        mode: Mode::RateBiased,
        rest_s: 2.0,
        spin_up_s: Some(8.0),
        ramp_shape: RampShape::Trapezoidal,
        inner_start_deg: 174.0,
        inner_schedule: vec![
            Segment {
                rate_deg_s: 60.0,
                duration_s: 80.0,
            },
            Segment {
                rate_deg_s: 0.0,
                duration_s: 10.0,
            },
            Segment {
                rate_deg_s: -90.0,
                duration_s: 0.0,
            },
        ],
        pulse_weight_arcsec: [1.6; 3],
        delay_s: 0.003,
        encoder_noise_deg: 1e-4,
        table_jitter_arcsec: 2.0,
        table_jitter_tau_s: 0.02,
        drop_rate_per_hour: 180.0,
        ..SimParams::default()
    }
}

#[test]
fn new_motion_is_deterministic_across_threads_and_in_the_truth() {
    let p = all_motion(5);
    let a = simulate(&p).unwrap();
    for threads in [1, 2, 3] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        assert_eq!(
            a,
            pool.install(|| simulate(&p).unwrap()),
            "{threads} threads"
        );
    }
    let other = simulate(&all_motion(6)).unwrap();
    assert_ne!(a.table_jitter, other.table_jitter);
    assert_ne!(a.gyro, other.gyro);
    // The truth carries every new value and survives JSON.
    let t = &a.truth;
    assert_eq!(t.table_jitter_arcsec, 2.0);
    assert_eq!(t.table_jitter_tau_s, 0.02);
    assert_eq!(t.spin_up_s, Some(8.0));
    assert_eq!(t.ramp_shape, RampShape::Trapezoidal);
    assert_eq!(t.params, p);
    // (serde_json's float parsing is not bit-exact for every value, so the new fields are
    // compared, not the whole truth.)
    let json = serde_json::to_string(t).unwrap();
    let back: Truth = serde_json::from_str(&json).unwrap();
    assert_eq!(
        (
            back.table_jitter_arcsec,
            back.table_jitter_tau_s,
            back.spin_up_s,
            back.ramp_shape
        ),
        (2.0, 0.02, Some(8.0), RampShape::Trapezoidal)
    );
    assert_eq!(back.params.table_jitter_arcsec, 2.0);
    let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["ramp_shape"], "trapezoidal");
    assert_eq!(v["params"]["spin_up_s"], 8.0);
    // A truth written before these fields existed still reads (defaults: off, uniform).
    let obj = v.as_object_mut().unwrap();
    for k in [
        "table_jitter_arcsec",
        "table_jitter_tau_s",
        "spin_up_s",
        "ramp_shape",
    ] {
        assert!(obj.remove(k).is_some(), "{k}");
    }
    let old: Truth = serde_json::from_value(v).unwrap();
    assert_eq!((old.table_jitter_arcsec, old.spin_up_s), (0.0, None));
    assert_eq!(old.ramp_shape, RampShape::Uniform);
    // Off by default: no series.
    assert!(simulate(&noise_free(1.0)).unwrap().table_jitter.is_none());
    // Bad values name the parameter.
    for (bad, name) in [
        (
            SimParams {
                spin_up_s: Some(-1.0),
                ..SimParams::default()
            },
            "spin_up_s",
        ),
        (
            SimParams {
                table_jitter_arcsec: f64::NAN,
                ..SimParams::default()
            },
            "table_jitter_arcsec",
        ),
        (
            SimParams {
                table_jitter_tau_s: 0.0,
                ..SimParams::default()
            },
            "table_jitter_tau_s",
        ),
        (
            SimParams {
                duration_s: 1.0,
                table_jitter_arcsec: 1.0,
                delay_s: 2.0,
                ..SimParams::default()
            },
            "delay_s",
        ),
    ] {
        let e = simulate(&bad).unwrap_err().to_string();
        assert!(e.contains(name), "{e}");
    }
}

#[test]
fn any_start_angle_and_rest_from_0_to_60_s() {
    for (start, rest) in [
        (0.0, 0.0),
        (90.0, 0.0025),
        (174.0, 2.0),
        (270.0, 5.0),
        (359.99, 60.0),
    ] {
        let p = SimParams {
            inner_start_deg: start,
            rest_s: rest,
            inner_rate_deg_s: 60.0,
            rate_ripple: Some(vec![Ripple {
                k: 1,
                rho: 2e-5,
                phase_rad: 0.4,
            }]),
            ..noise_free(rest + 10.0)
        };
        let rec = simulate(&p).unwrap();
        let what = format!("start {start} rest {rest}");
        let ramp = rec
            .truth
            .inner_profile
            .iter()
            .find(|q| q.accel_deg_s2 != 0.0)
            .unwrap();
        assert_eq!(ramp.start_row, (rest * FS).round() as u64, "{what}");
        assert_eq!(
            rec.truth.earth_rate_at_rest_deg_h,
            earth_rate_on_gyros_deg_h(p.latitude_deg, 0.0, start)
        );
        // At rest the gyros sum the Earth rate at the start angle.
        let rest_rows = ramp.start_row as usize;
        if rest_rows > 0 {
            let t = rest_rows as f64 / FS;
            let e = earth_rate_on_gyros_deg_h(p.latitude_deg, 0.0, start);
            let cum = cumulative_arcsec(&rec);
            for i in 0..3 {
                let got = cum[i][rest_rows - 1];
                assert!((got - e[i] * t).abs() < 5e-5, "{what}: gyro {i} {got}");
            }
        }
        assert_z_gyro_follows_table(&rec, &what);
        assert_encoder_reports_delayed_angle(&rec, &what);
    }
}

#[test]
fn pauses_reversals_and_rate_changes_mid_record() {
    let seg = |rate_deg_s, duration_s| Segment {
        rate_deg_s,
        duration_s,
    };
    let p = SimParams {
        inner_start_deg: 174.0,
        inner_schedule: vec![
            seg(60.0, 5.0),
            seg(0.0, 5.0),
            seg(-30.0, 5.0),
            seg(90.0, 0.0),
        ],
        ..noise_free(35.0)
    };
    let rec = simulate(&p).unwrap();
    let pieces = checked_pieces(&rec);
    let holds: Vec<f64> = pieces
        .iter()
        .filter(|q| q.accel_deg_s2 == 0.0)
        .map(|q| q.rate0_deg_s)
        .collect();
    assert_eq!(holds.len(), 5);
    for (got, want) in holds.iter().zip([0.0, 60.0, 0.0, -30.0, 90.0]) {
        assert!((got - want).abs() < 1e-12, "{holds:?}");
    }
    // The pause holds the angle: 5 s rest, 2 s ramp, 5 s at 60, 2 s ramp, then 5 s paused.
    let a = rec.truth.inner_angle_deg_at(14.5);
    let b = rec.truth.inner_angle_deg_at(18.5);
    assert_eq!(a, b);
    assert!((a - (174.0 + 60.0 + 300.0 + 60.0)).abs() < 1e-9, "{a}");
    assert_z_gyro_follows_table(&rec, "schedule");
    assert_encoder_reports_delayed_angle(&rec, "schedule");
}

#[test]
fn lost_samples_take_their_pulses_with_them() {
    let full = SimParams {
        seed: 4,
        duration_s: 100.0,
        mode: Mode::RateBiased,
        inner_rate_deg_s: 60.0,
        table_jitter_arcsec: 2.0,
        encoder_noise_deg: 1e-4,
        ..SimParams::default()
    };
    let lossy = SimParams {
        dropped_rows: vec![0, 15_999, 16_000, 19_999],
        drop_rate_per_hour: 72.0, // one per 50 s
        ..full.clone()
    };
    let a = simulate(&full).unwrap();
    let b = simulate(&lossy).unwrap();
    let dropped = &b.truth.dropped_rows;
    assert!(dropped.len() >= 4);
    let kept: Vec<usize> = (0..20_000)
        .filter(|r| dropped.binary_search(r).is_err())
        .collect();
    assert_eq!(kept.len(), b.time.len());
    // Every kept row is the full record's row, bit for bit; the lost rows' pulses are gone.
    for (j, &r) in kept.iter().enumerate() {
        assert_eq!(b.time[j], a.time[r]);
        assert_eq!(b.inner_angle_deg[j], a.inner_angle_deg[r]);
        assert_eq!(b.temperature_degc[j], a.temperature_degc[r]);
        for i in 0..3 {
            assert_eq!(b.gyro[i][j], a.gyro[i][r]);
            assert_eq!(b.acc.as_ref().unwrap()[i][j], a.acc.as_ref().unwrap()[i][r]);
        }
    }
    let (ta, tb) = (total_arcsec(&a), total_arcsec(&b));
    for i in 0..3 {
        let lost: i64 = dropped.iter().map(|&r| a.gyro[i][r]).sum();
        let s = a.truth.pulse_weight_arcsec[i];
        assert!((ta[i] - tb[i] - lost as f64 * s).abs() < 1e-6);
        assert!(lost > 0);
    }
    assert_eq!(a.table_jitter, b.table_jitter);
}

#[test]
fn pulse_weights_from_half_to_three_arcsec_quantise_within_one_pulse() {
    for weight in [0.5, 1.6, 3.0] {
        let mut p = SimParams {
            seed: 3,
            duration_s: 300.0,
            mode: Mode::RateBiased,
            inner_rate_deg_s: 60.0,
            pulse_weight_arcsec: [weight; 3],
            table_jitter_arcsec: 2.0,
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
                let e = (a - b) / weight;
                lo = lo.min(e);
                hi = hi.max(e);
            }
            // floor(u + x) - x lies in (u - 1, u] pulses, plus the fine run's 1e-5" steps.
            let slack = 3e-5 / weight;
            assert!(
                lo > u - 1.0 - slack && hi <= u + slack,
                "weight {weight} gyro {i}: [{lo}, {hi}], phase {u}"
            );
            assert!(
                hi - lo > 0.99,
                "weight {weight} gyro {i}: range {}",
                hi - lo
            );
        }
        assert_eq!(coarse.metadata[1].1, format!("{weight},{weight},{weight}"));
    }
}

#[test]
fn delays_from_0_to_5_ms_with_spin_up_and_jitter() {
    for delay in [0.0, 0.001, 0.003, 0.0049, 0.005] {
        for (rest, spin_up) in [(2.0, Some(8.0)), (0.0, Some(0.0))] {
            let p = SimParams {
                duration_s: 20.0,
                mode: Mode::RateBiased,
                rest_s: rest,
                spin_up_s: spin_up,
                inner_rate_deg_s: 60.0,
                inner_start_deg: 174.0,
                delay_s: delay,
                table_jitter_arcsec: 2.0,
                accelerometers: false,
                ..SimParams::default()
            };
            let rec = simulate(&p).unwrap();
            let what = format!("delay {delay} rest {rest}");
            assert_eq!(rec.truth.delay_s, delay);
            assert_encoder_reports_delayed_angle(&rec, &what);
            // The delay is visible at speed: the undelayed nominal angle is 60 * delay away,
            // up to the jitter (2" rms, 5 sigma 2.8e-3 deg) and the rounding.
            if delay > 0.0 {
                let k = 15 * 200;
                let now = rec.truth.inner_angle_deg_at(rec.time[k]);
                let d = wrap180(now - rec.inner_angle_deg[k]);
                assert!((d - 60.0 * delay).abs() < 2.8e-3 + 5e-5, "{what}: {d}");
            }
        }
    }
}
