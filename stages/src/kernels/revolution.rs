//! Cutting an unwrapped table angle into whole revolutions.
//!
//! Revolution boundaries are the table's zero (multiples of 2 pi of the absolute angle), so the
//! in-revolution angle is the table angle itself and harmonic phases mean the same in every
//! recording. A revolution is complete when the table enters it across one boundary and leaves
//! it across the next one in the same direction without turning back in between; everything
//! else (rest, the part before the first and after the last boundary, the revolutions around a
//! reversal) is incomplete.

use std::f64::consts::TAU;

use super::angle::winding;

/// One complete revolution: rows `start_row..end_row` of the input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Revolution {
    pub start_row: usize,
    pub end_row: usize,
    /// `+1` for increasing angle, `-1` for decreasing.
    pub direction: i8,
    /// Times the angle crossed the boundaries (linear interpolation between rows), s.
    pub start_time: f64,
    pub end_time: f64,
}

impl Revolution {
    pub fn rows(&self) -> usize {
        self.end_row - self.start_row
    }

    pub fn duration(&self) -> f64 {
        self.end_time - self.start_time
    }
}

/// The complete revolutions of a record and what was left out.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RevolutionCut {
    pub revolutions: Vec<Revolution>,
    /// Rows in no complete revolution.
    pub incomplete_rows: usize,
    /// Maximal runs of such rows (the part before the first revolution, after the last one,
    /// around each reversal, and at rest).
    pub incomplete_runs: usize,
    /// Changes of direction between consecutive complete revolutions.
    pub reversals: usize,
}

/// Finds the complete revolutions of `theta` (unwrapped, rad) sampled at `time`.
/// `tolerance` (rad) is the backward step tolerated inside a revolution (encoder noise); a
/// larger one makes the revolution incomplete.
pub fn cut_revolutions(theta: &[f64], time: &[f64], tolerance: f64) -> RevolutionCut {
    let n = theta.len();
    let mut cut = RevolutionCut::default();
    if n == 0 {
        return cut;
    }
    // Runs of rows with the same winding number.
    let mut runs: Vec<(usize, usize, f64)> = Vec::new();
    // The winding of the run's first row is kept, not found again for every row.
    let (mut start, mut turn) = (0, winding(theta[0]));
    for (i, &a) in theta.iter().enumerate().skip(1) {
        let next = winding(a);
        if next != turn {
            runs.push((start, i, turn));
            (start, turn) = (i, next);
        }
    }
    runs.push((start, n, turn));
    let mut complete = vec![false; runs.len()];
    for r in 1..runs.len().saturating_sub(1) {
        let (s, e, w) = runs[r];
        let entry = w - runs[r - 1].2;
        let exit = runs[r + 1].2 - w;
        if entry != exit || entry.abs() != 1.0 {
            continue;
        }
        let dir = entry;
        // Monotone from the last row before the revolution to the first row after it.
        let monotone = (s..=e).all(|i| dir * (theta[i] - theta[i - 1]) >= -tolerance);
        if !monotone {
            continue;
        }
        complete[r] = true;
        let (lo, hi) = if dir > 0.0 {
            (w * TAU, (w + 1.0) * TAU)
        } else {
            ((w + 1.0) * TAU, w * TAU)
        };
        cut.revolutions.push(Revolution {
            start_row: s,
            end_row: e,
            direction: if dir > 0.0 { 1 } else { -1 },
            start_time: crossing_time(theta, time, s, lo),
            end_time: crossing_time(theta, time, e, hi),
        });
    }
    let mut in_gap = false;
    for (r, &(s, e, _)) in runs.iter().enumerate() {
        if complete[r] {
            in_gap = false;
        } else {
            cut.incomplete_rows += e - s;
            if !in_gap {
                cut.incomplete_runs += 1;
            }
            in_gap = true;
        }
    }
    cut.reversals = cut
        .revolutions
        .windows(2)
        .filter(|w| w[0].direction != w[1].direction)
        .count();
    cut
}

/// Time at which the angle crossed `level` between rows `i - 1` and `i`.
fn crossing_time(theta: &[f64], time: &[f64], i: usize, level: f64) -> f64 {
    let (a0, a1) = (theta[i - 1], theta[i]);
    let (t0, t1) = (time[i - 1], time[i]);
    if a1 == a0 {
        return t1;
    }
    let f = ((level - a0) / (a1 - a0)).clamp(0.0, 1.0);
    t0 + f * (t1 - t0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Slow oracle: from every row where the angle has just crossed a multiple of 2 pi, walk
    /// on while it stays inside that turn; the turn is complete if the walk leaves it across
    /// the far boundary and the angle never stepped back on the way.
    fn oracle(theta: &[f64]) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        for s in 1..theta.len() {
            let (prev, cur) = (theta[s - 1], theta[s]);
            let up = (cur / TAU).floor() > (prev / TAU).floor();
            let down = (cur / TAU).floor() < (prev / TAU).floor();
            if !(up || down) {
                continue;
            }
            let lo = (cur / TAU).floor() * TAU;
            let mut e = s;
            while e < theta.len() && theta[e] >= lo && theta[e] < lo + TAU {
                e += 1;
            }
            if e == theta.len() {
                continue;
            }
            let left_far = if up {
                theta[e] >= lo + TAU
            } else {
                theta[e] < lo
            };
            let sign = if up { 1.0 } else { -1.0 };
            let monotone = (s..=e).all(|i| sign * (theta[i] - theta[i - 1]) >= 0.0);
            let entered_near = if up { prev < lo } else { prev >= lo + TAU };
            if left_far && monotone && entered_near {
                out.push((s, e));
            }
        }
        out
    }

    fn profile(rates: &[(f64, usize)], dt: f64) -> (Vec<f64>, Vec<f64>) {
        let mut theta = vec![0.3];
        let mut time = vec![dt];
        for &(rate, rows) in rates {
            for _ in 0..rows {
                theta.push(theta.last().unwrap() + rate * dt);
                time.push(time.last().unwrap() + dt);
            }
        }
        (theta, time)
    }

    #[test]
    fn agrees_with_the_oracle_on_rest_spin_up_and_reversals() {
        let dt = 0.005;
        // rest, forward 10 revolutions-ish, rest, backward, forward again
        let (theta, time) = profile(
            &[
                (0.0, 400),
                (1.0, 13_000),
                (0.0, 300),
                (-1.3, 9_000),
                (2.1, 7_000),
            ],
            dt,
        );
        let cut = cut_revolutions(&theta, &time, 0.0);
        let got: Vec<(usize, usize)> = cut
            .revolutions
            .iter()
            .map(|r| (r.start_row, r.end_row))
            .collect();
        assert_eq!(got, oracle(&theta));
        assert_eq!(cut.reversals, 2);
        let kept: usize = cut.revolutions.iter().map(Revolution::rows).sum();
        assert_eq!(kept + cut.incomplete_rows, theta.len());
        for r in &cut.revolutions {
            let rate = TAU / r.duration();
            let expected = if r.direction > 0 {
                [1.0, 2.1]
            } else {
                [1.3, 1.3]
            };
            assert!(
                expected.iter().any(|e| (rate - e).abs() < 1e-9),
                "rate {rate}"
            );
        }
    }

    #[test]
    fn encoder_noise_at_rest_on_a_boundary_makes_no_revolution() {
        let dt = 0.005;
        let theta: Vec<f64> = (0..2000)
            .map(|i| TAU + if i % 2 == 0 { 1e-6 } else { -1e-6 })
            .collect();
        let time: Vec<f64> = (0..2000).map(|i| f64::from(i) * dt).collect();
        let cut = cut_revolutions(&theta, &time, 1e-5);
        assert!(cut.revolutions.is_empty());
        assert_eq!(cut.incomplete_rows, 2000);
        assert_eq!(cut.incomplete_runs, 1);
    }

    #[test]
    fn a_turn_back_inside_a_revolution_makes_it_incomplete() {
        let dt = 0.01;
        let (mut theta, time) = profile(&[(1.0, 3000)], dt);
        // A 0.1 rad wobble back inside the second revolution.
        let i = theta.iter().position(|&a| a > TAU + 2.0).unwrap();
        theta[i] -= 0.1;
        let with_wobble = cut_revolutions(&theta, &time, 1e-3);
        let starts: Vec<f64> = with_wobble
            .revolutions
            .iter()
            .map(|r| (theta[r.start_row] / TAU).floor())
            .collect();
        assert!(!starts.contains(&1.0), "{starts:?}");
        assert_eq!(with_wobble.revolutions.len(), oracle(&theta).len());
        // Within tolerance it is kept.
        let tolerant = cut_revolutions(&theta, &time, 0.2);
        assert!(tolerant.revolutions.len() > with_wobble.revolutions.len());
    }

    #[test]
    fn crossing_times_are_interpolated_between_rows() {
        let dt = 0.01;
        let (theta, time) = profile(&[(1.0, 2000)], dt);
        let cut = cut_revolutions(&theta, &time, 0.0);
        let r = cut.revolutions[0];
        // theta = 0.3 + (t - dt) -> crosses 2 pi at t = 2 pi - 0.3 + dt
        assert!((r.start_time - (TAU - 0.3 + dt)).abs() < 1e-9);
        assert!((r.duration() - TAU).abs() < 1e-9);
    }
}
