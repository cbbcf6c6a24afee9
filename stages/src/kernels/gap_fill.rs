//! Lost rows of an increment record bridged for an integrator.
//!
//! A row holds the increment of its own sample interval (recording-format.md), so a lost row
//! takes its increment with it: summing the rows that are left skips that interval's rotation
//! (0.3 deg at 60 deg/s and 200 Hz), which no later row repairs. An integrator of attitude
//! needs every interval, so each run of lost rows is bridged with increments interpolated
//! between the rows on both sides of the gap: the cubic through two rows on each side where
//! they are there without gaps of their own, else the line through the row before and the row
//! after. Why cubic: on a turntable the transverse increments turn with the spin, and a line
//! misses `(1/2) (w dt)^2` of them per lost row (7e-9 rad at 60 and 6 deg/s, 200 Hz), which
//! through gravity grows into a velocity error; the cubic's error is of order `(w dt)^4`. Both
//! are far below the counter's own quantisation on a lost row (methods.md 12.7) for real
//! pulse weights. The caller reports what was bridged: the data are invented, and say so.
//!
//! Gaps are found on the nominal sample grid: row `k` sits at grid index
//! `round((t_k - t_0) fs)`, and a step of `m` grid indices has `m - 1` lost rows. Timing
//! jitter below half a step therefore moves no row.

/// One run of lost rows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gap {
    /// The recorded row after the gap.
    pub row: usize,
    /// Its time, s.
    pub time: f64,
    /// Rows lost before it.
    pub lost: usize,
}

/// Rows on the nominal grid and the gaps: `grid[k]` is the grid index of recorded row `k`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GridMap {
    pub grid: Vec<usize>,
    pub gaps: Vec<Gap>,
    /// Recorded steps shorter than half a nominal step (a clock that stepped back, or a row
    /// logged twice): `(row, step_s)`, the row kept on the next grid index.
    pub short_steps: Vec<(usize, f64)>,
}

impl GridMap {
    /// Rows of the bridged record.
    pub fn rows(&self) -> usize {
        self.grid.last().map_or(0, |g| g + 1)
    }

    pub fn lost_rows(&self) -> usize {
        self.gaps.iter().map(|g| g.lost).sum()
    }
}

/// Places the rows of `time` (s, increasing) on the grid of step `1 / fs`.
pub fn grid_map(time: &[f64], fs: f64) -> GridMap {
    let mut out = GridMap {
        grid: Vec::with_capacity(time.len()),
        ..GridMap::default()
    };
    let Some(&t0) = time.first() else {
        return out;
    };
    out.grid.push(0);
    for k in 1..time.len() {
        let prev = out.grid[k - 1];
        // Rounded from the start, not step by step, so that jitter does not accumulate.
        let at = ((time[k] - t0) * fs).round();
        let idx = if at.is_finite() && at > prev as f64 {
            at as usize
        } else {
            out.short_steps.push((k, time[k] - time[k - 1]));
            prev + 1
        };
        if idx > prev + 1 {
            out.gaps.push(Gap {
                row: k,
                time: time[k],
                lost: idx - prev - 1,
            });
        }
        out.grid.push(idx);
    }
    out
}

/// `values` on the grid of `map`, lost rows interpolated between their neighbours (see the
/// module doc).
pub fn bridge(values: &[f64], map: &GridMap) -> Vec<f64> {
    debug_assert_eq!(values.len(), map.grid.len());
    if map.gaps.is_empty() {
        return values.to_vec();
    }
    let grid = &map.grid;
    let mut out = vec![0.0; map.rows()];
    for (k, (&g, &v)) in grid.iter().zip(values).enumerate() {
        out[g] = v;
        if k == 0 || g == grid[k - 1] + 1 {
            continue;
        }
        let (g0, v0) = (grid[k - 1], values[k - 1]);
        // Two rows on each side, each side without a gap of its own.
        let cubic =
            k >= 2 && k + 1 < grid.len() && grid[k - 1] == grid[k - 2] + 1 && grid[k + 1] == g + 1;
        for (j, x) in out.iter_mut().enumerate().take(g).skip(g0 + 1) {
            *x = if cubic {
                let nodes = [g0 - 1, g0, g, g + 1].map(|n| n as f64);
                let vals = [values[k - 2], v0, v, values[k + 1]];
                lagrange(&nodes, &vals, j as f64)
            } else {
                v0 + (v - v0) * (j - g0) as f64 / (g - g0) as f64
            };
        }
    }
    out
}

/// The polynomial through `(nodes[i], vals[i])` at `x`.
fn lagrange(nodes: &[f64; 4], vals: &[f64; 4], x: f64) -> f64 {
    let mut sum = 0.0;
    for i in 0..4 {
        let mut w = 1.0;
        for j in 0..4 {
            if j != i {
                w *= (x - nodes[j]) / (nodes[i] - nodes[j]);
            }
        }
        sum += w * vals[i];
    }
    sum
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn a_clean_record_maps_to_itself_despite_jitter() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let time: Vec<f64> = (0..1000)
            .map(|k| 10.0 + f64::from(k) * 0.005 + rng.random_range(-0.002..0.002))
            .collect();
        let map = grid_map(&time, 200.0);
        assert_eq!(map.grid, (0..1000).collect::<Vec<_>>());
        assert!(map.gaps.is_empty() && map.short_steps.is_empty());
        let v: Vec<f64> = (0..1000).map(f64::from).collect();
        assert_eq!(bridge(&v, &map), v);
    }

    #[test]
    fn gaps_are_found_and_bridged_linearly() {
        // Rows 3 and 6, 7, 8 lost from 12.
        let keep = [0, 1, 2, 4, 5, 9, 10, 11];
        let time: Vec<f64> = keep.iter().map(|&k| k as f64 / 200.0).collect();
        let values: Vec<f64> = keep.iter().map(|&k| 2.0 * k as f64 + 1.0).collect();
        let map = grid_map(&time, 200.0);
        assert_eq!(map.grid, keep.to_vec());
        assert_eq!(
            map.gaps,
            vec![
                Gap {
                    row: 3,
                    time: 0.02,
                    lost: 1
                },
                Gap {
                    row: 5,
                    time: 0.045,
                    lost: 3
                }
            ]
        );
        assert_eq!(map.lost_rows(), 4);
        assert_eq!(map.rows(), 12);
        // A linear sequence is restored exactly (the slow obvious oracle: the formula).
        let want: Vec<f64> = (0..12).map(|k| 2.0 * f64::from(k) + 1.0).collect();
        let got = bridge(&values, &map);
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-12, "{got:?}");
        }
        // A cubic too: both gaps have two rows on each side.
        let f = |k: f64| 0.5 * k * k * k - 2.0 * k * k + k - 3.0;
        let cubic: Vec<f64> = keep.iter().map(|&k| f(k as f64)).collect();
        let got = bridge(&cubic, &map);
        for j in [3, 6, 7, 8] {
            assert!((got[j] - f(j as f64)).abs() < 1e-9, "{j}: {}", got[j]);
        }
        // Without a second row on the right (the record ending at row 9) the second gap is a line.
        let map = grid_map(&time[..6], 200.0);
        let got = bridge(&cubic[..6], &map);
        let line = |j: f64| f(5.0) + (f(9.0) - f(5.0)) * (j - 5.0) / 4.0;
        for (j, g) in got.iter().enumerate().take(9).skip(6) {
            assert!((g - line(j as f64)).abs() < 1e-12);
        }
    }

    #[test]
    fn a_smooth_signal_is_bridged_to_fourth_order() {
        // Cell integrals of cos(w t) with row 20 lost: the cubic's error falls as (w dt)^4,
        // sixteen times per halving of w dt; with row 22 lost too (row 20's right side then
        // has one row only) row 20 is bridged by the line, whose error falls as (w dt)^2.
        let err = |wdt: f64, also_lost: Option<usize>| {
            // The phase at row 20 stays put as w dt changes.
            let phase = |k: usize| wdt * (k as f64 - 20.0) + 0.7;
            let cell = |k: usize| ((phase(k + 1)).sin() - (phase(k)).sin()) / wdt;
            let keep: Vec<usize> = (0..40)
                .filter(|&k| k != 20 && Some(k) != also_lost)
                .collect();
            let time: Vec<f64> = keep.iter().map(|&k| k as f64).collect();
            let vals: Vec<f64> = keep.iter().map(|&k| cell(k)).collect();
            let map = grid_map(&time, 1.0);
            (bridge(&vals, &map)[20] - cell(20)).abs()
        };
        let (c1, c2) = (err(0.02, None), err(0.01, None));
        assert!(
            (c1 / c2 / 16.0 - 1.0).abs() < 0.05,
            "cubic ratio {}",
            c1 / c2
        );
        let (l1, l2) = (err(0.02, Some(22)), err(0.01, Some(22)));
        assert!((l1 / l2 / 4.0 - 1.0).abs() < 0.05, "line ratio {}", l1 / l2);
        assert!(c1 < 1e-3 * l1, "{c1} {l1}");
    }

    #[test]
    fn a_step_back_is_reported_not_a_panic() {
        let time = [0.0, 0.005, 0.0051, 0.015];
        let map = grid_map(&time, 200.0);
        assert_eq!(map.grid, vec![0, 1, 2, 3]);
        assert_eq!(map.short_steps.len(), 1);
        assert_eq!(map.short_steps[0].0, 2);
        assert!(grid_map(&[], 200.0).grid.is_empty());
        assert_eq!(grid_map(&[], 200.0).rows(), 0);
    }
}
