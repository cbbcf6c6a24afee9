//! Turntable angles: unwrapping a wrapped record, and the angle that belongs to a sample
//! interval.

use std::f64::consts::TAU;

/// Unwraps angles reported modulo `period` (e.g. 360 deg): a step of more than half a period
/// is taken as a wrap. Already unwrapped input comes back unchanged. The first value is kept,
/// so the result stays an absolute angle (its value modulo `period` is the reported one).
pub fn unwrap(angle: &[f64], period: f64, out: &mut Vec<f64>) {
    out.clear();
    out.reserve(angle.len());
    let Some(&first) = angle.first() else {
        return;
    };
    let half = period / 2.0;
    let mut turns = 0.0_f64;
    let mut prev = first;
    out.push(first);
    for &a in &angle[1..] {
        let step = a - prev;
        // Whole periods, so an input that is already unwrapped (steps below half a period)
        // is not touched, and a wrapped one can jump several periods after a gap.
        if step.abs() > half {
            turns -= (step / period).round();
        }
        prev = a;
        out.push(a + turns * period);
    }
}

/// The table angle (rad) at the middle of each sample interval.
///
/// A row's gyro value is the mean over `(t[n] - dt, t[n]]` (recording-format v1), so the
/// angle it belongs to is the one half a sample before the row's time; using `theta[n]` would
/// turn every harmonic phase by `k * rate * dt / 2`. The rate comes from the neighbouring
/// row, scaled to the time between them, so a lost row does not shift the angle; across a
/// longer gap (rows cut out upstream) the following row is used instead. Steps are taken
/// modulo 2 pi, so `theta` may be wrapped.
pub fn interval_centred(theta: &[f64], time: &[f64], dt: f64, out: &mut Vec<f64>) {
    out.clear();
    out.reserve(theta.len());
    let n = theta.len();
    let rate = |a: usize, b: usize| -> Option<f64> {
        let span = time[b] - time[a];
        (span > 0.0 && span <= 2.5 * dt).then(|| wrapped_step(theta[b] - theta[a]) / span)
    };
    for (i, &th) in theta.iter().enumerate() {
        let r = (i > 0)
            .then(|| rate(i - 1, i))
            .flatten()
            .or_else(|| (i + 1 < n).then(|| rate(i, i + 1)).flatten())
            .unwrap_or(0.0);
        out.push(th - r * dt / 2.0);
    }
}

/// An angle step (rad) reduced to `(-pi, pi]`.
fn wrapped_step(d: f64) -> f64 {
    d - TAU * (d / TAU).round()
}

/// The turn an angle (rad) is in: `floor(x / 2 pi)`.
pub fn winding(x: f64) -> f64 {
    (x / TAU).floor()
}

/// `x` (rad) within its turn, in `[0, 2 pi)`; consistent with [`winding`] even for angles
/// that lie on a boundary to rounding (an angle counted in turn `j` is never reported just
/// below 2 pi).
pub fn wrap_tau(x: f64) -> f64 {
    let r = x - winding(x) * TAU;
    if r >= TAU { 0.0 } else { r.max(0.0) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unwrap_restores_a_wrapped_ramp_and_leaves_unwrapped_input_alone() {
        let truth: Vec<f64> = (0..5000).map(|i| 17.0 + 0.3 * f64::from(i)).collect();
        let wrapped: Vec<f64> = truth.iter().map(|a| a.rem_euclid(360.0)).collect();
        let mut out = Vec::new();
        unwrap(&wrapped, 360.0, &mut out);
        for (a, b) in out.iter().zip(&truth) {
            assert!((a - b).abs() < 1e-9, "{a} {b}");
        }
        let mut again = Vec::new();
        unwrap(&out, 360.0, &mut again);
        assert_eq!(again, out);
    }

    #[test]
    fn unwrap_handles_backwards_motion_and_jumps_over_several_turns() {
        let truth: Vec<f64> = (0..3000).map(|i| 5.0 - 0.7 * f64::from(i)).collect();
        let wrapped: Vec<f64> = truth.iter().map(|a| a.rem_euclid(360.0)).collect();
        let mut out = Vec::new();
        unwrap(&wrapped, 360.0, &mut out);
        for (a, b) in out.iter().zip(&truth) {
            assert!((a - b).abs() < 1e-9);
        }
        // A step of 2.2 turns arrives as 0.2 of a turn after wrapping: it cannot be told from
        // a small step, which is why gaps longer than half a revolution are reported upstream.
        let mut out = Vec::new();
        unwrap(&[10.0, 350.0, 20.0], 360.0, &mut out);
        assert_eq!(out, vec![10.0, -10.0, 20.0]);
    }

    #[test]
    fn interval_centre_is_half_a_sample_back_even_after_a_lost_row() {
        let dt = 0.005;
        let rate = 1.05_f64;
        // A lost row after the second, a long cut after the fourth, and a wrap.
        let time = [dt, 2.0 * dt, 4.0 * dt, 5.0 * dt, 90.0, 90.0 + dt];
        let theta: Vec<f64> = time.iter().map(|t| (rate * t).rem_euclid(TAU)).collect();
        let mut out = Vec::new();
        interval_centred(&theta, &time, dt, &mut out);
        for (c, t) in out.iter().zip(time) {
            let expected = rate * (t - dt / 2.0);
            assert!(wrapped_step(c - expected).abs() < 1e-12, "{t}");
        }
    }

    #[test]
    fn wrap_tau_stays_in_range() {
        for x in [-1e-18, 0.0, TAU, -TAU, 7.0, -7.0] {
            let w = wrap_tau(x);
            assert!((0.0..TAU).contains(&w), "{x} -> {w}");
        }
        // Angles on a boundary (720 deg computed in degrees) sit at the start of their turn.
        for j in 0..5000 {
            let x = f64::from(j) * 0.3 * std::f64::consts::PI / 180.0;
            let w = wrap_tau(x);
            assert!(w < TAU - 1e-9 || winding(x + 1e-9) > winding(x), "{x}: {w}");
        }
    }
}
