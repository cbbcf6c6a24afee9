//! Scale factor versus rate, the "traditional method" (methods.md 2): per pair of + and -
//! moves of whole revolutions, `K_rel = (w+ - w-) / (cos(alpha) (W+ - W-))`, `w` the mean
//! gyro rate and `W` the mean table rate over each move's span of whole revolutions. The
//! bias and the Earth rate about the axis cancel in the difference, the horizontal Earth rate
//! and the periodic errors over the whole revolutions.
//!
//! Uncertainty, per move and channel, from the record itself: the span is cut into its whole
//! revolutions and the scatter of the per-revolution mean rates gives the error of the
//! move's mean rate (`s_rev^2 / M`). That covers the angle random walk, the bias's wander
//! within the move and any noise the model does not know; for the counter's quantisation it
//! is an upper bound (the readings' errors telescope over the span, so the true error is
//! `M` times smaller than this counts it). Between the two moves of a pair the bias may
//! change: its linear part is taken out with the slope of the pairs' bias estimates
//! `b = (w+ + w-)/2 - K cos(alpha) (W+ + W-)/2` in time, and what is left is counted as a
//! random walk `D |t+ - t-|` whose `D` comes from the same estimates' departures from a
//! straight line through their neighbours (zero when those departures are all noise). With
//! fewer than three pairs per channel neither is available and the pair carries only the
//! within-move error.

/// Everything measured over one move's span for one channel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MoveRates {
    /// Mean gyro rate over the span, rad/s (pulses of the lost rows restored at that rate).
    pub gyro_rate: f64,
    /// Variance of `gyro_rate`, (rad/s)^2.
    pub gyro_rate_var: f64,
    /// Mean table rate over the span, rad/s (signed).
    pub table_rate: f64,
    /// Variance of `table_rate` from the encoder's rounding at the span's ends, (rad/s)^2.
    pub table_rate_var: f64,
    /// Span mid time, s.
    pub mid_time: f64,
}

/// Mean rates of one move's span: `inc` the channel's angle increment per row (rad, row `n`
/// over `(t[n-1], t[n]]`), `angle` the table angle (rad), `r0 < r1` the span's rows,
/// `revolutions` the whole revolutions in it, `nominal_step` the sample period (s),
/// `angle_step_var` the variance of one table-angle reading (rad^2).
pub fn move_rates(
    time: &[f64],
    angle: &[f64],
    inc: &[f64],
    span: (usize, usize),
    revolutions: u32,
    nominal_step: f64,
    angle_step_var: f64,
) -> MoveRates {
    let (r0, r1) = span;
    let t = time[r1] - time[r0];
    // Blocks: the whole revolutions (two halves for a single one), cut where the table angle
    // passes the span's start angle plus whole turns.
    let blocks = revolutions.max(2) as usize;
    let turn = (angle[r1] - angle[r0]) / blocks as f64;
    let mut edges = Vec::with_capacity(blocks + 1);
    edges.push(r0);
    let mut row = r0;
    for b in 1..blocks {
        let target = angle[r0] + turn * b as f64;
        while row < r1 && (angle[row + 1] - target) * turn.signum() <= 0.0 {
            row += 1;
        }
        // The nearer of the two rows around the crossing.
        let pick = if row < r1 && (angle[row + 1] - target).abs() < (angle[row] - target).abs() {
            row + 1
        } else {
            row
        };
        edges.push(pick.max(*edges.last().unwrap_or(&r0)));
    }
    edges.push(r1);
    let mut block_rates = Vec::with_capacity(blocks);
    let mut total = 0.0;
    for w in edges.windows(2) {
        let (a, b) = (w[0], w[1]);
        if b <= a {
            continue;
        }
        let sum: f64 = inc[a + 1..=b].iter().sum();
        let dt = time[b] - time[a];
        let present = b - a;
        let expected = (dt / nominal_step).round() as usize;
        // Lost rows took their pulses: restore them at the block's own mean rate.
        let restored = if expected > present && present > 0 {
            sum * expected as f64 / present as f64
        } else {
            sum
        };
        total += restored;
        block_rates.push(restored / dt);
    }
    let m = block_rates.len();
    let gyro_rate = total / t;
    let gyro_rate_var = if m >= 2 {
        let mean = block_rates.iter().sum::<f64>() / m as f64;
        let s2 = block_rates.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (m - 1) as f64;
        s2 / m as f64
    } else {
        f64::INFINITY
    };
    MoveRates {
        gyro_rate,
        gyro_rate_var,
        table_rate: (angle[r1] - angle[r0]) / t,
        table_rate_var: 2.0 * angle_step_var / (t * t),
        mid_time: 0.5 * (time[r0] + time[r1]),
    }
}

/// One pair's result for one channel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairScale {
    /// `K_rel`, dimensionless.
    pub k_rel: f64,
    /// Its standard deviation.
    pub k_rel_std: f64,
    /// Bias estimate of the pair `b`, rad/s (bias plus the Earth rate on the channel).
    pub bias: f64,
    pub bias_var: f64,
    /// The pair's mid time, s.
    pub time: f64,
    /// The linear bias-drift correction applied to `k_rel`.
    pub drift_correction: f64,
}

/// `K_rel`, its bias and their uncertainties for one pair and channel, before any bias-drift
/// term (see [`correct_for_bias_drift`]).
pub fn pair_scale(plus: &MoveRates, minus: &MoveRates, cos_alpha: f64) -> PairScale {
    let dw = plus.table_rate - minus.table_rate;
    let den = cos_alpha * dw;
    let num = plus.gyro_rate - minus.gyro_rate;
    let k = num / den;
    let var_num = plus.gyro_rate_var + minus.gyro_rate_var;
    let var_den_rel = (plus.table_rate_var + minus.table_rate_var) / (dw * dw);
    let k_var = var_num / (den * den) + k * k * var_den_rel;
    let bias = 0.5 * (plus.gyro_rate + minus.gyro_rate)
        - k * cos_alpha * 0.5 * (plus.table_rate + minus.table_rate);
    PairScale {
        k_rel: k,
        k_rel_std: k_var.sqrt(),
        bias,
        bias_var: 0.25 * var_num,
        time: 0.5 * (plus.mid_time + minus.mid_time),
        drift_correction: 0.0,
    }
}

/// Applies the bias-drift terms to one channel's pairs in time order: `moves[k]` the pair's
/// (plus, minus) rates, `pairs[k]` from [`pair_scale`]. Returns the random-walk coefficient
/// `D` ((rad/s)^2 per s) it used, `None` with fewer than three pairs.
pub fn correct_for_bias_drift(
    pairs: &mut [PairScale],
    moves: &[(MoveRates, MoveRates)],
    cos_alpha: f64,
) -> Option<f64> {
    let n = pairs.len();
    if n < 3 {
        return None;
    }
    // The random walk's coefficient from the interior departures from the neighbours' line.
    let mut excess = 0.0;
    let mut length = 0.0;
    for k in 1..n - 1 {
        let (a, b, c) = (&pairs[k - 1], &pairs[k], &pairs[k + 1]);
        let (d1, d2) = (b.time - a.time, c.time - b.time);
        if d1 <= 0.0 || d2 <= 0.0 {
            continue;
        }
        let wa = d2 / (d1 + d2);
        let wc = d1 / (d1 + d2);
        let e = b.bias - (wa * a.bias + wc * c.bias);
        let noise = b.bias_var + wa * wa * a.bias_var + wc * wc * c.bias_var;
        excess += e * e - noise;
        length += d1 * d2 / (d1 + d2);
    }
    let d = if length > 0.0 {
        (excess / length).max(0.0)
    } else {
        0.0
    };
    let biases: Vec<(f64, f64, f64)> = pairs.iter().map(|p| (p.time, p.bias, p.bias_var)).collect();
    for k in 0..n {
        let (lo, hi) = if k == 0 {
            (0, 1)
        } else if k == n - 1 {
            (n - 2, n - 1)
        } else {
            (k - 1, k + 1)
        };
        let span = biases[hi].0 - biases[lo].0;
        if span <= 0.0 {
            continue;
        }
        let slope = (biases[hi].1 - biases[lo].1) / span;
        let slope_var = (biases[hi].2 + biases[lo].2) / (span * span) + d / span;
        let (plus, minus) = &moves[k];
        let dt = plus.mid_time - minus.mid_time;
        let den = cos_alpha * (plus.table_rate - minus.table_rate);
        // b+ - b- = slope (t+ - t-): it entered the numerator of K_rel.
        let corr = -slope * dt / den;
        let p = &mut pairs[k];
        p.k_rel += corr;
        p.drift_correction = corr;
        let var = p.k_rel_std.powi(2) + (slope_var * dt * dt + d * dt.abs()) / (den * den);
        p.k_rel_std = var.sqrt();
    }
    Some(d)
}

/// The lock-in fit of one channel: `ppm(W) = c - 1e6 W_L^2 / (2 W_in^2)`, `W_in` the gyro's
/// input rate, by weighted least squares in `(c, W_L^2)` on points `(W_in rad/s, ppm, std)`.
/// The points' stds are themselves estimates from a few runs; the covariance is the larger of
/// the weighted one scaled by the reduced chi-square and the weight-free sandwich estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LockInFit {
    /// `W_L`, rad/s (0 when the fitted square is not positive).
    pub lock_in: f64,
    /// Its standard deviation, rad/s (for `W_L = 0`: the square root of the square's std, a
    /// one-sigma upper bound).
    pub lock_in_std: f64,
    /// The constant, ppm.
    pub offset_ppm: f64,
    pub offset_std_ppm: f64,
    pub chi2: f64,
    pub dof: usize,
}

pub fn fit_lock_in(points: &[(f64, f64, f64)]) -> Option<LockInFit> {
    let pts: Vec<_> = points
        .iter()
        .filter(|(w, y, s)| {
            w.is_finite() && *w != 0.0 && y.is_finite() && s.is_finite() && *s > 0.0
        })
        .collect();
    if pts.len() < 3 {
        return None;
    }
    // y = c + b x, x = -1e6 / (2 W_in^2), b = W_L^2.
    let (mut s, mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (w, y, sd) in &pts {
        let x = -0.5e6 / (w * w);
        let wt = 1.0 / (sd * sd);
        s += wt;
        sx += wt * x;
        sy += wt * y;
        sxx += wt * x * x;
        sxy += wt * x * y;
    }
    let det = s * sxx - sx * sx;
    if det <= 0.0 {
        return None;
    }
    let b = (s * sxy - sx * sy) / det;
    let c = (sxx * sy - sx * sxy) / det;
    let chi2: f64 = pts
        .iter()
        .map(|(w, y, sd)| ((y - c - b * (-0.5e6 / (w * w))) / sd).powi(2))
        .sum();
    let dof = pts.len() - 2;
    let scale = (chi2 / dof as f64).max(1.0);
    // The weights come from a few runs per rate, so they are themselves noisy: besides the
    // weighted covariance (scaled by the reduced chi-square) take the sandwich estimate,
    // which holds whatever the weights (`A^-1 M A^-1` with `M = sum w^2 r^2 x x^T`, times
    // `n / (n - 2)`), and report the larger.
    let (mut m00, mut m01, mut m11) = (0.0, 0.0, 0.0);
    for (w, y, sd) in &pts {
        let x = -0.5e6 / (w * w);
        let wt = 1.0 / (sd * sd);
        let r = y - c - b * x;
        let q = (wt * r).powi(2);
        m00 += q;
        m01 += q * x;
        m11 += q * x * x;
    }
    // A^-1 = [[sxx, -sx], [-sx, s]] / det for (c, b).
    let (a00, a01, a11) = (sxx / det, -sx / det, s / det);
    let n = pts.len() as f64;
    let small = n / (n - 2.0);
    let sandwich_c = small * (a00 * a00 * m00 + 2.0 * a00 * a01 * m01 + a01 * a01 * m11);
    let sandwich_b = small * (a01 * a01 * m00 + 2.0 * a01 * a11 * m01 + a11 * a11 * m11);
    let var_b = (s / det * scale).max(sandwich_b);
    let var_c = (sxx / det * scale).max(sandwich_c);
    let (lock_in, lock_in_std) = if b > 0.0 {
        let l = b.sqrt();
        (l, var_b.sqrt() / (2.0 * l))
    } else {
        (0.0, var_b.sqrt().sqrt())
    };
    Some(LockInFit {
        lock_in,
        lock_in_std,
        offset_ppm: c,
        offset_std_ppm: var_c.sqrt(),
        chi2,
        dof,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A constant-rate span: table at `rate` rad/s, gyro `k cos_a rate + bias` plus white rate
    /// noise of `sigma` per row, at 200 Hz.
    #[allow(clippy::too_many_arguments)]
    fn span(
        rate: f64,
        k: f64,
        cos_a: f64,
        bias: f64,
        revs: u32,
        sigma: f64,
        seed: u64,
        t0: f64,
    ) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let dt = 0.005;
        let n = (f64::from(revs) * std::f64::consts::TAU / rate.abs() / dt).round() as usize;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let time: Vec<f64> = (0..=n).map(|i| t0 + i as f64 * dt).collect();
        let angle: Vec<f64> = (0..=n).map(|i| rate * i as f64 * dt).collect();
        let inc: Vec<f64> = (0..=n)
            .map(|_| {
                let g: f64 = (0..12).map(|_| rng.random::<f64>()).sum::<f64>() - 6.0;
                (k * cos_a * rate + bias + sigma * g) * dt
            })
            .collect();
        (time, angle, inc)
    }

    #[test]
    fn noise_free_pairs_give_k_rel_exactly_and_the_bias_cancels() {
        let cos_a = 1.0 / 3f64.sqrt();
        let rate = 30f64.to_radians();
        let (t, a, i) = span(rate, 1.000_002, cos_a, 1e-6, 4, 0.0, 1, 0.0);
        let plus = move_rates(&t, &a, &i, (0, t.len() - 1), 4, 0.005, 0.0);
        let (t, a, i) = span(-rate, 1.000_002, cos_a, 1e-6, 4, 0.0, 2, 100.0);
        let minus = move_rates(&t, &a, &i, (0, t.len() - 1), 4, 0.005, 0.0);
        let p = pair_scale(&plus, &minus, cos_a);
        assert!((p.k_rel - 1.000_002).abs() < 1e-12, "{}", p.k_rel);
        assert!((p.bias - 1e-6).abs() < 1e-13, "{}", p.bias);
        assert!(p.k_rel_std < 1e-12);
    }

    #[test]
    fn the_within_move_error_covers_white_rate_noise() {
        // 400 pairs: the reported sigma matches the scatter of K_rel within its sampling error.
        let cos_a = 1.0 / 3f64.sqrt();
        let rate = 20f64.to_radians();
        let sigma = 1e-4;
        let mut z = Vec::new();
        for s in 0..400 {
            let (t, a, i) = span(rate, 1.0, cos_a, 0.0, 10, sigma, 2 * s, 0.0);
            let plus = move_rates(&t, &a, &i, (0, t.len() - 1), 10, 0.005, 0.0);
            let (t, a, i) = span(-rate, 1.0, cos_a, 0.0, 10, sigma, 2 * s + 1, 0.0);
            let minus = move_rates(&t, &a, &i, (0, t.len() - 1), 10, 0.005, 0.0);
            let p = pair_scale(&plus, &minus, cos_a);
            z.push((p.k_rel - 1.0) / p.k_rel_std);
        }
        let n = z.len() as f64;
        let rms = (z.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
        // The per-revolution variance has 9 degrees of freedom: z follows a t(9), rms 1.13.
        assert!((rms - 1.13).abs() < 0.15, "rms z {rms}");
        let inside = z.iter().filter(|x| x.abs() < 3.0).count() as f64 / n;
        assert!(inside > 0.97, "{inside}");
    }

    #[test]
    fn a_linear_bias_drift_is_taken_out_between_the_moves() {
        let cos_a = 1.0 / 3f64.sqrt();
        let rate = 5f64.to_radians();
        let slope = 1e-9; // rad/s per s: 0.0007 deg/h per s, a steep warm-up
        let mut pairs = Vec::new();
        let mut moves = Vec::new();
        let mut t0 = 0.0;
        for _ in 0..5 {
            let mk = |r: f64, start: f64| {
                let (t, a, i0) = span(r, 1.0, cos_a, 0.0, 2, 0.0, 0, start);
                let i: Vec<f64> = t
                    .iter()
                    .zip(&i0)
                    .map(|(t, x)| x + slope * (t - 0.0025) * 0.005)
                    .collect();
                move_rates(&t, &a, &i, (0, t.len() - 1), 2, 0.005, 0.0)
            };
            let plus = mk(rate, t0);
            let minus = mk(-rate, t0 + 150.0);
            pairs.push(pair_scale(&plus, &minus, cos_a));
            moves.push((plus, minus));
            t0 += 400.0;
        }
        let before = (pairs[2].k_rel - 1.0) * 1e6;
        assert!(before.abs() > 1.0, "{before} ppm: the drift should show");
        let d = correct_for_bias_drift(&mut pairs, &moves, cos_a).unwrap();
        assert!(d < 1e-25, "{d}");
        for p in &pairs {
            assert!(
                ((p.k_rel - 1.0) * 1e6).abs() < 1e-3,
                "{} ppm",
                (p.k_rel - 1.0) * 1e6
            );
        }
    }

    #[test]
    fn the_lock_in_fit_recovers_the_law() {
        let wl = 0.05f64.to_radians();
        let pts: Vec<(f64, f64, f64)> = [5.0, 10.0, 20.0, 30.0, 60.0, 90.0]
            .iter()
            .map(|r: &f64| {
                let w = r.to_radians() / 3f64.sqrt();
                (w, 2.0 + ((1.0 - (wl / w).powi(2)).sqrt() - 1.0) * 1e6, 0.1)
            })
            .collect();
        let f = fit_lock_in(&pts).unwrap();
        assert!(
            (f.lock_in.to_degrees() - 0.05).abs() < 1e-5,
            "{}",
            f.lock_in.to_degrees()
        );
        assert!((f.offset_ppm - 2.0).abs() < 0.02);
        assert!(fit_lock_in(&pts[..2]).is_none());
        // No lock-in: zero, with a one-sigma upper bound.
        let flat: Vec<_> = pts.iter().map(|(w, _, s)| (*w, 1.0, *s)).collect();
        let f = fit_lock_in(&flat).unwrap();
        assert_eq!(f.lock_in, 0.0);
        assert!(f.lock_in_std > 0.0);
    }
}
