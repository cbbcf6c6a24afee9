//! The spread across sources of one quantity sampled at chosen times: which row of a source
//! stands for a time, and the mean, standard deviation and its standard error of the values,
//! plain or as angles on a circle.
//!
//! * **Sampling.** A source's row for time `T` is the row whose time offset is nearest `T`. A
//!   row farther from `T` than the source's median row spacing is not a sample of `T`: the
//!   source does not reach it (a run shorter than `T`, or a gap around `T`). The median, not
//!   the mean, so that a few lost rows do not widen what counts as reaching.
//! * **Angles.** Values on a circle (a heading near +-180 deg) have no plain mean. Their
//!   deviations are taken from the circular mean `atan2(sum sin, sum cos)`, each wrapped to
//!   half a turn either side, and the values put back on one branch around that mean
//!   (`mean + deviation`): their plain mean and standard deviation are then those of the
//!   deviations, which is what a bootstrap over the sources must resample.
//! * **Standard error of the std.** Under normality the sample variance with `n - 1` degrees
//!   of freedom has relative standard deviation `sqrt(2 / (n - 1))`, so the std has
//!   `std / sqrt(2 (n - 1))` to first order.

/// The median spacing of increasing offsets; `None` with fewer than two.
pub fn median_spacing(offsets: &[f64]) -> Option<f64> {
    if offsets.len() < 2 {
        return None;
    }
    let mut d: Vec<f64> = offsets.windows(2).map(|w| w[1] - w[0]).collect();
    let mid = d.len() / 2;
    let (_, m, _) = d.select_nth_unstable_by(mid, f64::total_cmp);
    Some(*m)
}

/// Where a source's rows end when they do not reach a time: its first and last offsets.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reach {
    pub first: f64,
    pub last: f64,
}

/// The index of the offset nearest `t` (ties to the earlier row), or the source's reach when
/// that offset is more than `spacing` from `t`. `offsets` is increasing and not empty.
pub fn nearest_row(offsets: &[f64], t: f64, spacing: f64) -> Result<usize, Reach> {
    let reach = Reach {
        first: offsets[0],
        last: offsets[offsets.len() - 1],
    };
    let after = offsets.partition_point(|&o| o < t);
    let best = match (after.checked_sub(1), offsets.get(after)) {
        (Some(b), Some(&a)) if t - offsets[b] <= a - t => b,
        (Some(b), None) => b,
        (_, Some(_)) => after,
        (None, None) => return Err(reach),
    };
    if (offsets[best] - t).abs() <= spacing {
        Ok(best)
    } else {
        Err(reach)
    }
}

/// Mean, sample standard deviation (`n - 1`), the std's standard error under normality, and
/// the count.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spread {
    pub mean: f64,
    pub std: f64,
    pub std_se: f64,
    pub n: usize,
}

/// The spread of plain values; `None` with fewer than two.
pub fn spread(values: &[f64]) -> Option<Spread> {
    let n = values.len();
    if n < 2 {
        return None;
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    let ss: f64 = values.iter().map(|v| (v - mean) * (v - mean)).sum();
    let std = (ss / (n - 1) as f64).sqrt();
    Some(Spread {
        mean,
        std,
        std_se: std / (2.0 * (n - 1) as f64).sqrt(),
        n,
    })
}

/// `x` wrapped to `(-turn / 2, turn / 2]`.
pub fn wrap_half_turn(x: f64, turn: f64) -> f64 {
    x - turn * ((x - 0.5 * turn) / turn).ceil()
}

/// The circular mean of angles whose full turn is `turn` (360 in deg), in `(-turn/2, turn/2]`.
pub fn circular_mean(values: &[f64], turn: f64) -> f64 {
    let k = std::f64::consts::TAU / turn;
    let (s, c) = values.iter().fold((0.0, 0.0), |(s, c), v| {
        (s + (k * v).sin(), c + (k * v).cos())
    });
    wrap_half_turn(s.atan2(c) / k, turn)
}

/// Angles put on one branch around their circular mean: `mean + wrap(v - mean)`.
pub fn around_circular_mean(values: &[f64], turn: f64) -> Vec<f64> {
    let m = circular_mean(values, turn);
    values
        .iter()
        .map(|v| m + wrap_half_turn(v - m, turn))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_row_picks_the_closest_and_refuses_beyond_one_spacing() {
        let o = [0.0, 1.0, 2.0, 3.0, 10.0];
        assert_eq!(median_spacing(&o), Some(1.0));
        assert_eq!(nearest_row(&o, 1.4, 1.0), Ok(1));
        assert_eq!(nearest_row(&o, 1.6, 1.0), Ok(2));
        assert_eq!(nearest_row(&o, 1.5, 1.0), Ok(1), "ties to the earlier row");
        assert_eq!(nearest_row(&o, 3.9, 1.0), Ok(3));
        assert_eq!(nearest_row(&o, 4.0, 1.0), Ok(3), "exactly one spacing away");
        let far = Reach {
            first: 0.0,
            last: 10.0,
        };
        assert_eq!(nearest_row(&o, 5.0, 1.0), Err(far), "a gap");
        assert_eq!(nearest_row(&o, 11.5, 1.0), Err(far), "past the end");
        assert_eq!(nearest_row(&o, -1.5, 1.0), Err(far), "before the start");
        assert_eq!(nearest_row(&o, 10.9, 1.0), Ok(4));
    }

    #[test]
    fn spread_is_the_textbook_sample_std() {
        let s = spread(&[1.0, 2.0, 4.0]).unwrap();
        assert!((s.mean - 7.0 / 3.0).abs() < 1e-15);
        // Deviations -4/3, -1/3, 5/3: sum of squares 42/9, over 2.
        assert!((s.std - (42.0f64 / 18.0).sqrt()).abs() < 1e-15);
        assert!((s.std_se - s.std / 2.0).abs() < 1e-15);
        assert_eq!(s.n, 3);
        assert!(spread(&[1.0]).is_none());
    }

    #[test]
    fn angles_are_taken_around_their_circular_mean() {
        for (x, w) in [
            (180.0, 180.0),
            (-180.0, 180.0),
            (190.0, -170.0),
            (-190.0, 170.0),
            (540.0, 180.0),
            (0.0, 0.0),
        ] {
            assert!((wrap_half_turn(x, 360.0) - w).abs() < 1e-12, "{x} -> {w}");
        }
        // Headings straddling +-180: the deviations are -2, -1, +1, +2 deg from 180.
        let v = [178.0, 179.0, -179.0, -178.0];
        let m = circular_mean(&v, 360.0);
        assert!((m - 180.0).abs() < 1e-9, "{m}");
        let a = around_circular_mean(&v, 360.0);
        for (got, want) in a.iter().zip([178.0, 179.0, 181.0, 182.0]) {
            assert!((got - want).abs() < 1e-9, "{a:?}");
        }
        let s = spread(&a).unwrap();
        assert!((s.std - (10.0f64 / 3.0).sqrt()).abs() < 1e-9);
    }
}
