//! Turntable angles: unwrapping a wrapped record, and the angle that belongs to a sample
//! interval.

use std::f64::consts::TAU;

use rayon::prelude::*;

use super::rounding;

/// Unwraps angles reported modulo `period` (e.g. 360 deg, or 2 pi rad), sampled at `time`.
///
/// Each step is taken as the multiple of `period` nearest to the step the previous rate
/// predicts over the actual time step, so a wrap is recognised as such even across lost rows
/// at a high rate; without a previous rate (the first step) a step of more than half a period
/// is a wrap. Already unwrapped input comes back unchanged, and the first value is kept, so
/// the result stays an absolute angle (its value modulo `period` is the reported one).
pub fn unwrap(time: &[f64], angle: &[f64], period: f64, out: &mut Vec<f64>) {
    out.clear();
    let n = angle.len();
    if n == 0 {
        return;
    }
    if has_no_turns(time, angle, period) {
        // Every turn of `unwrap_by_turns` would be zero: the same values, in one pass.
        out.reserve(n);
        out.push(angle[0]);
        out.extend(angle[1..].iter().map(|a| a + 0.0));
    } else {
        unwrap_by_turns(time, angle, period, out);
    }
}

/// [`unwrap`] in the angle's own buffer: already unwrapped input (as `sync` hands it on) stays
/// where it is instead of being copied, and wrapped input is replaced by its unwrapped angles.
pub fn unwrap_in_place(time: &[f64], angle: &mut Vec<f64>, period: f64) {
    if angle.is_empty() {
        return;
    }
    if has_no_turns(time, angle, period) {
        // The bits of `unwrap`'s copy: `+ 0.0` turns a -0.0 after the first row into +0.0.
        for a in &mut angle[1..] {
            *a += 0.0;
        }
    } else {
        let mut out = Vec::new();
        unwrap_by_turns(time, angle, period, &mut out);
        *angle = out;
    }
}

/// [`unwrap`] by deciding the turns of every row (`out` is cleared, `angle` not empty).
///
/// The decision for row k needs only the reported steps and the previous decision
/// (predicted - candidate = previous unwrapped step * time ratio - reported step). It is first
/// made for every row as if the previous row had not wrapped, with no dependence between rows,
/// in parallel; then remade in order only for the rows after a wrap (a few per turn of the
/// table, which are all a walk in order has to visit); then every row gets the sum of the
/// turns before it, in parallel stretches that each start from the sum at their first row.
/// The additions are those of one walk over all the rows, in the same order, so the bits are
/// too (tested against that walk).
fn unwrap_by_turns(time: &[f64], angle: &[f64], period: f64, out: &mut Vec<f64>) {
    let n = angle.len();
    let per_period = 1.0 / period;
    let step = |k: usize| angle[k] - angle[k - 1];
    let ratio = |k: usize| (time[k] - time[k - 1]) / (time[k - 1] - time[k - 2]);
    // Row 1 has no previous rate: a step of more than half a period is a wrap.
    out.clear();
    out.par_extend((0..n).into_par_iter().map(|k| match k {
        0 => 0.0,
        1 => rounding::nearest((angle[0] - angle[1]) * per_period),
        _ => rounding::nearest((step(k - 1) * ratio(k) - step(k)) * per_period),
    }));
    let tentative_wraps: Vec<usize> = out
        .par_iter()
        .enumerate()
        .filter(|&(_, &t)| t != 0.0)
        .map(|(k, _)| k)
        .collect();
    // The rows whose final turns are not zero, with the sum of the turns up to them (times
    // the period); the last of them with its turns, whose successor is remade.
    let mut wraps: Vec<(usize, f64)> = Vec::new();
    let mut last_wrap: Option<(usize, f64)> = None;
    let mut next = 0;
    let mut offset = 0.0;
    loop {
        let after = last_wrap.map(|(r, _)| r + 1).filter(|&r| r < n);
        let k = match (after, tentative_wraps.get(next)) {
            (Some(a), Some(&z)) => a.min(z),
            (Some(a), None) => a,
            (None, Some(&z)) => z,
            (None, None) => break,
        };
        while tentative_wraps.get(next).is_some_and(|&z| z <= k) {
            next += 1;
        }
        let turns = match last_wrap {
            Some((r, previous_turns)) if r + 1 == k => {
                let previous_step = step(k - 1) + period * previous_turns;
                rounding::nearest((previous_step * ratio(k) - step(k)) * per_period)
            }
            _ => out[k],
        };
        if turns == 0.0 {
            last_wrap = None;
        } else {
            offset += period * turns;
            wraps.push((k, offset));
            last_wrap = Some((k, turns));
        }
    }
    out[..]
        .par_chunks_mut(UNWRAP_STRETCH)
        .enumerate()
        .for_each(|(c, part)| {
            let start = c * UNWRAP_STRETCH;
            let mut w = wraps.partition_point(|w| w.0 < start);
            let mut offset = if w == 0 { 0.0 } else { wraps[w - 1].1 };
            for (j, o) in part.iter_mut().enumerate() {
                let k = start + j;
                if wraps.get(w).is_some_and(|x| x.0 == k) {
                    offset = wraps[w].1;
                    w += 1;
                }
                *o = if k == 0 { angle[0] } else { angle[k] + offset };
            }
        });
}

/// Rows per parallel task of [`unwrap_by_turns`].
const UNWRAP_STRETCH: usize = 1 << 16;

/// True when every decision of [`unwrap`] is certainly "no turn": each step and its
/// prediction from the previous one are under half a period apart with a margin far above
/// rounding (angles already unwrapped, as `sync` hands them on). Checked in stretches with a
/// branch-free fold, so wrapped input is refused within its first turn.
#[allow(clippy::needless_bitwise_bool)] // `&` keeps the fold free of branches
fn has_no_turns(time: &[f64], angle: &[f64], period: f64) -> bool {
    const STRETCH: usize = 4096;
    let n = angle.len();
    let limit = 0.45 * period;
    // `>=` would let a NaN step through.
    if n >= 2 && (angle[0] - angle[1]).abs().partial_cmp(&limit) != Some(std::cmp::Ordering::Less) {
        return false;
    }
    let mut k0 = 2;
    while k0 < n {
        let k1 = (k0 + STRETCH).min(n);
        let calm = (k0..k1).fold(true, |ok, k| {
            let (previous, reported) = (angle[k - 1] - angle[k - 2], angle[k] - angle[k - 1]);
            let (dt, dt_previous) = (time[k] - time[k - 1], time[k - 1] - time[k - 2]);
            // |previous dt / dt_previous - reported| < limit, without the division; NaN and
            // non-increasing times fail it.
            ok & (previous.abs() < limit)
                & (reported.abs() < limit)
                & ((previous * dt - reported * dt_previous).abs() < limit * dt_previous)
        });
        if !calm {
            return false;
        }
        k0 = k1;
    }
    true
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
    // Each row needs only its neighbours: stretches of rows run in parallel.
    let n = theta.len();
    out.clear();
    out.resize(n, 0.0);
    out.par_chunks_mut(CENTRE_STRETCH)
        .enumerate()
        .for_each(|(c, part)| {
            let k0 = c * CENTRE_STRETCH;
            for (j, o) in part.iter_mut().enumerate() {
                *o = interval_centre(theta, time, dt, k0 + j);
            }
        });
}

/// Rows per parallel task of [`interval_centred`].
const CENTRE_STRETCH: usize = 1 << 16;

/// [`interval_centred`] of row `i`.
#[inline]
fn interval_centre(theta: &[f64], time: &[f64], dt: f64, i: usize) -> f64 {
    let n = theta.len();
    let rate = |a: usize, b: usize| -> Option<f64> {
        let span = time[b] - time[a];
        (span > 0.0 && span <= 2.5 * dt).then(|| wrapped_step(theta[b] - theta[a]) / span)
    };
    let r = (i > 0)
        .then(|| rate(i - 1, i))
        .flatten()
        .or_else(|| (i + 1 < n).then(|| rate(i, i + 1)).flatten())
        .unwrap_or(0.0);
    theta[i] - r * dt / 2.0
}

/// An angle step (rad) reduced to `(-pi, pi]`.
fn wrapped_step(d: f64) -> f64 {
    d - TAU * rounding::nearest(d * (1.0 / TAU))
}

/// The turn an angle (rad) is in: `floor(x / 2 pi)`.
pub fn winding(x: f64) -> f64 {
    rounding::floor(x / TAU)
}

/// `x` (rad) within its turn, in `[0, 2 pi)`; consistent with [`winding`] even for angles
/// that lie on a boundary to rounding (an angle counted in turn `j` is never reported just
/// below 2 pi).
pub fn wrap_tau(x: f64) -> f64 {
    wrap_in_turn(x, winding(x))
}

/// [`wrap_tau`] of an angle whose [`winding`] is known to be `turn` (the rows of one
/// revolution), without computing it again.
#[inline]
pub fn wrap_in_turn(x: f64, turn: f64) -> f64 {
    let r = x - turn * TAU;
    if r >= TAU { 0.0 } else { r.max(0.0) }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The sequential walk [`unwrap_by_turns`] must match to the bit: each row's turns decided
    /// in order from the previous row's, and the turns summed row by row.
    fn unwrap_one_walk(time: &[f64], angle: &[f64], period: f64) -> Vec<f64> {
        let n = angle.len();
        let per_period = 1.0 / period;
        let mut out = vec![angle[0]];
        let (mut offset, mut previous_turns) = (0.0, 0.0);
        for k in 1..n {
            let previous_step = if k >= 2 {
                angle[k - 1] - angle[k - 2] + period * previous_turns
            } else {
                0.0
            };
            let turns = if k == 1 {
                rounding::nearest((angle[0] - angle[1]) * per_period)
            } else {
                let ratio = (time[k] - time[k - 1]) / (time[k - 1] - time[k - 2]);
                rounding::nearest((previous_step * ratio - (angle[k] - angle[k - 1])) * per_period)
            };
            if turns != 0.0 {
                offset += period * turns;
            }
            previous_turns = turns;
            out.push(angle[k] + offset);
        }
        out
    }

    #[test]
    fn turns_decided_in_parallel_give_the_bits_of_one_walk() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for case in 0..12 {
            // Wrapped angles of a table turning at up to 170 deg/s (0.85 deg a row), reversing,
            // jumping, with lost rows, over several parallel stretches.
            let n = [1, 2, 3, 5000, 3 * UNWRAP_STRETCH + 17][case % 5];
            let (mut t, mut a, mut rate) = (0.0, 360.0 * rng.random::<f64>(), 0.85);
            let (mut time, mut angle) = (Vec::new(), Vec::new());
            for _ in 0..n {
                let lost = if rng.random::<f64>() < 0.001 {
                    40.0
                } else {
                    1.0
                };
                if rng.random::<f64>() < 1e-4 {
                    rate = -rate;
                }
                let jump = if rng.random::<f64>() < 2e-5 {
                    720.0
                } else {
                    0.0
                };
                t += 0.005 * lost;
                a += rate * lost + jump + 0.01 * (rng.random::<f64>() - 0.5);
                time.push(t);
                angle.push(a.rem_euclid(360.0));
            }
            if n > 0 && case % 2 == 1 {
                angle[0] = -0.0;
            }
            let mut got = Vec::new();
            unwrap_by_turns(&time, &angle, 360.0, &mut got);
            assert_eq!(
                bits(&got),
                bits(&unwrap_one_walk(&time, &angle, 360.0)),
                "case {case}"
            );
        }
    }

    /// Regular sample times, 5 ms apart.
    fn steps(n: usize) -> Vec<f64> {
        (1..=n).map(|k| k as f64 * 0.005).collect()
    }

    #[test]
    fn the_shortcut_for_unwrapped_input_gives_the_bits_of_the_turn_by_turn_path() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        for case in 0..40 {
            // Unwrapped angles with steps up to `max_step` deg and lost rows; the larger
            // steps come near the shortcut's limit (0.45 period) or beyond it.
            let max_step = [0.3, 10.0, 150.0, 170.0, 200.0][case % 5];
            let n = 1 + case * 97;
            let (mut t, mut a) = (0.0, -1e5 * rng.random::<f64>());
            let (mut time, mut angle) = (Vec::new(), Vec::new());
            for _ in 0..n {
                let lost = if rng.random::<f64>() < 0.02 { 3.0 } else { 1.0 };
                t += 0.005 * lost;
                a += max_step * (2.0 * rng.random::<f64>() - 1.0);
                time.push(t);
                angle.push(a);
            }
            let (mut fast, mut slow) = (Vec::new(), Vec::new());
            unwrap(&time, &angle, 360.0, &mut fast);
            unwrap_by_turns(&time, &angle, 360.0, &mut slow);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&fast), bits(&slow), "case {case}");
            if max_step <= 10.0 {
                assert!(has_no_turns(&time, &angle, 360.0), "case {case}");
            }
        }
        // Wrapped input is refused by the shortcut within the first turn.
        let time = steps(10_000);
        let wrapped: Vec<f64> = time.iter().map(|t| (60.0 * t) % 360.0).collect();
        assert!(!has_no_turns(&time, &wrapped, 360.0));
        assert!(!has_no_turns(&time[..1300], &wrapped[..1300], 360.0));
    }

    #[test]
    fn unwrapping_in_place_gives_the_bits_of_unwrap() {
        let time = steps(3000);
        let ramp: Vec<f64> = (0..3000).map(|i| -0.0 - 0.3 * f64::from(i)).collect();
        let mut wrapped: Vec<f64> = ramp.iter().map(|a| a.rem_euclid(360.0)).collect();
        wrapped[7] = -0.0;
        let mut signed = ramp.clone();
        signed[5] = -0.0;
        for angle in [ramp, wrapped, signed, vec![-0.0], Vec::new()] {
            let mut want = Vec::new();
            unwrap(&time[..angle.len()], &angle, 360.0, &mut want);
            let mut got = angle.clone();
            unwrap_in_place(&time[..angle.len()], &mut got, 360.0);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want));
        }
    }

    #[test]
    fn unwrap_undoes_wraps_even_across_a_gap() {
        let fs = 200.0;
        // 170 deg/s: 0.85 deg per sample, a lost stretch of 150 rows is 127.5 deg.
        let time: Vec<f64> = (1..=2000)
            .filter(|k| !(500..650).contains(k))
            .map(|k| f64::from(k) / fs)
            .collect();
        let truth: Vec<f64> = time.iter().map(|t| 10.0 + 170.0 * t).collect();
        let wrapped: Vec<f64> = truth.iter().map(|a| a.rem_euclid(360.0)).collect();
        let mut out = Vec::new();
        unwrap(&time, &wrapped, 360.0, &mut out);
        for (a, b) in out.iter().zip(&truth) {
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }
        // Backwards rotation wraps the other way.
        let back: Vec<f64> = truth.iter().map(|a| (-a).rem_euclid(360.0)).collect();
        unwrap(&time, &back, 360.0, &mut out);
        for (a, b) in out.iter().zip(&truth) {
            let want = out[0] - (b - truth[0]);
            assert!((a - want).abs() < 1e-9, "{a} vs {want}");
        }
        // The same in radians.
        let rad: Vec<f64> = truth
            .iter()
            .map(|a| a.to_radians().rem_euclid(TAU))
            .collect();
        unwrap(&time, &rad, TAU, &mut out);
        for (a, b) in out.iter().zip(&truth) {
            assert!((a - b.to_radians()).abs() < 1e-9, "{a} vs {b}");
        }
    }

    #[test]
    fn unwrap_restores_a_wrapped_ramp_and_leaves_unwrapped_input_alone() {
        let truth: Vec<f64> = (0..5000).map(|i| 17.0 + 0.3 * f64::from(i)).collect();
        let wrapped: Vec<f64> = truth.iter().map(|a| a.rem_euclid(360.0)).collect();
        let mut out = Vec::new();
        unwrap(&steps(wrapped.len()), &wrapped, 360.0, &mut out);
        for (a, b) in out.iter().zip(&truth) {
            assert!((a - b).abs() < 1e-9, "{a} {b}");
        }
        let mut again = Vec::new();
        unwrap(&steps(out.len()), &out, 360.0, &mut again);
        assert_eq!(again, out);
    }

    #[test]
    fn unwrap_handles_backwards_motion_and_jumps_over_several_turns() {
        let truth: Vec<f64> = (0..3000).map(|i| 5.0 - 0.7 * f64::from(i)).collect();
        let wrapped: Vec<f64> = truth.iter().map(|a| a.rem_euclid(360.0)).collect();
        let mut out = Vec::new();
        unwrap(&steps(wrapped.len()), &wrapped, 360.0, &mut out);
        for (a, b) in out.iter().zip(&truth) {
            assert!((a - b).abs() < 1e-9);
        }
        // Without a rate yet, a step of more than half a turn is a wrap; after that the rate
        // predicts the next angle (here -20 deg a step, so 20 deg is -340 deg + one turn).
        let mut out = Vec::new();
        unwrap(&steps(3), &[10.0, 350.0, 20.0], 360.0, &mut out);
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
    fn interval_centres_in_parallel_stretches_are_those_of_one_sequential_walk() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
        let dt = 0.005;
        for n in [0, 1, 2, 3, (1 << 16) - 1, (1 << 16) + 1, 200_003] {
            // Lost rows (2 dt) and cut stretches (10 dt), a wrapped angle.
            let mut t = 0.0;
            let time: Vec<f64> = (0..n)
                .map(|_| {
                    let u = rng.random::<f64>();
                    t += dt
                        * if u < 0.001 {
                            10.0
                        } else if u < 0.01 {
                            2.0
                        } else {
                            1.0
                        };
                    t
                })
                .collect();
            let theta: Vec<f64> = time.iter().map(|&t| (1.05 * t).rem_euclid(TAU)).collect();
            // The definition, one row after another.
            let rate = |a: usize, b: usize| -> Option<f64> {
                let span = time[b] - time[a];
                (span > 0.0 && span <= 2.5 * dt).then(|| wrapped_step(theta[b] - theta[a]) / span)
            };
            let want: Vec<f64> = (0..n)
                .map(|i| {
                    let r = (i > 0)
                        .then(|| rate(i - 1, i))
                        .flatten()
                        .or_else(|| (i + 1 < n).then(|| rate(i, i + 1)).flatten())
                        .unwrap_or(0.0);
                    theta[i] - r * dt / 2.0
                })
                .collect();
            let mut out = vec![f64::NAN; 5];
            interval_centred(&theta, &time, dt, &mut out);
            assert_eq!(out, want, "{n}");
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
