//! Lost samples in a pulse counter's record: the angle step each gap leaves, and its removal
//! from an Allan fit's white-rate (ARW) term (methods.md 12.7).
//!
//! # The step a gap leaves
//! Row `k` holds the pulses of `(t_{k-1}, t_k]`: `n_k = floor(phi_k) - floor(phi_{k-1})`, with
//! `phi = phi_0 + theta / w` the counter phase in pulses (`w` the pulse weight). Summed over
//! the rows, the fractions `frac(phi_k)` cancel except at the two ends: the quantisation of a
//! counter is a bounded angle error, white phase noise. A run of lost rows takes its count
//! `C = floor(phi_b) - floor(phi_a)` with it. The true increment `delta = phi_b - phi_a` is not
//! what is missed (the block means average the rate over the rows they have), but the
//! quantisation part `s = C - delta = frac(phi_a) - frac(phi_b)` no longer cancels: the angle
//! the rows add up to takes a step of `s w`.
//!
//! * If the two fractions are independent and uniform (the angle moved by an unpredictable
//!   number of pulses, e.g. a dithered gyro, whose increments swing by hundreds of pulses
//!   from row to row), `s` is the difference of two independent `U(0, 1)`: triangular on
//!   `(-1, 1)`, `E[s^2] = 2 / 12 = 1/6`, `E[s^4] = 2 int_0^1 s^4 (1 - s) ds = 1/15`, so
//!   `Var(s^2) = 1/15 - 1/36 = 7/180`: the realised `s^2` has the relative standard
//!   deviation `6 sqrt(7/180) = 1.183`, and the sum over `G` gaps `1.183 / sqrt(G)`.
//! * If the lost increment is known (a steady rate: the counts around the gap lie within one
//!   pulse of a straight line), only `u = frac(phi_a)` is random and `s = 1 - f` with
//!   probability `f`, `-f` otherwise (`f = frac(delta)`): `E[s^2] = f (1 - f)`,
//!   `E[s^4] = f (1 - f) ((1 - f)^3 + f^3)`. At the low steady rate of a gyro at rest (the
//!   Earth rate: 0.05 to 0.3 pulse per 5 ms row for 1 arcsec pulses) this is up to 3.5 times
//!   below 1/6; at `f = 1/2` it is 1/4 and does not scatter at all.
//!
//! * If every reading is scrambled (a dithered gyro whose dither of many pulses is sampled at
//!   phases incommensurate with it and stripped in whole pulses), reading `k` has its own
//!   independent error `e_k` (`1 - f` with probability `f`, `-f` otherwise, `E[e^2] = 1/6`
//!   over the fraction `f`), each row's count holds `e_k - e_{k-1}`, and the step is
//!   `e_b - e_a`: `E[s^2] = 2 E[e^2] = 1/3`, twice the uniform case. The counts' residuals
//!   then have the signature of a first difference of white noise: lag-1 autocorrelation
//!   -1/2, lag 2 zero, and `E[e^2]` is minus their lag-1 autocovariance.
//!
//! [`gap_step`] estimates the lost increment from the rows on both sides of the gap; a steady
//! plain counter gives the steady moments, scrambled readings their own, and otherwise the
//! steady moments are averaged over the increment's uncertainty (a Gaussian spread of
//! `delta`, which for a spread of a pulse or more gives the uniform case).
//!
//! # What the steps add to the Allan variance
//! Steps `s_g w` in the angle are a random walk of it. Every second difference of the
//! overlapping estimator at `tau = m tau0` that straddles a step gets `+- s_g w` (`2 m` of its
//! `M` terms do), so the estimate gains `sum_g (s_g w)^2 2m / (2 m^2 tau0^2 M) = sum_g (s_g w)^2 /
//! (tau T)` with `T = M tau0`, the record length: a white-rate term
//! `A_-1 = sum_g (s_g w)^2 / T` (arcsec^2/s, i.e. (deg/h)^2 s), the same at every tau. With
//! `G` uniform steps per hour, `A_-1 = w^2 G / (6 * 3600)` and
//! `N_gap = sqrt(A_-1) / 60 = w sqrt(G / 6) / 3600` deg/sqrt(h) (methods.md 12.7).

use crate::kernels::allan_fit::AllanFit;

/// The second and fourth moments of a gap's quantisation step `s` (pulses).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepMoments {
    /// `E[s^2]`, pulse^2.
    pub mean_sq: f64,
    /// `Var(s^2)`, pulse^4: the scatter of the realised `s^2` about `mean_sq`.
    pub var_sq: f64,
}

/// Two independent uniform fractions: `E[s^2] = 1/6`, `Var(s^2) = 7/180`.
pub const UNIFORM_STEP: StepMoments = StepMoments {
    mean_sq: 1.0 / 6.0,
    var_sq: 7.0 / 180.0,
};

/// The step of scrambled readings: the difference of two independent reading errors,
/// `E[s^2] = 2/6`, and `E[s^4] = 2/15 + 6/30` with the two ends' fractions alike (a short
/// gap), so `Var(s^2) = 1/3 - 1/9 = 2/9`.
pub const SCRAMBLED_STEP: StepMoments = StepMoments {
    mean_sq: 1.0 / 3.0,
    var_sq: 2.0 / 9.0,
};

/// Rows taken on each side of a gap to estimate the lost increment: one second at 200 Hz.
/// The mean of `n` counts of a steady rate is within `1/n` pulse of the true increment (the
/// fractions telescope), so `f` is known to 0.005 pulse.
pub const WINDOW_ROWS: usize = 200;

/// Fewer rows than this on either side: the lost increment is not estimated (uniform step).
const MIN_WINDOW_ROWS: usize = 8;

/// The moments of `s` for a known lost increment whose fraction is `f`.
pub fn steady_step(f: f64) -> StepMoments {
    let f = f - f.floor();
    let g = f * (1.0 - f);
    let m4 = g * ((1.0 - f).powi(3) + f.powi(3));
    StepMoments {
        mean_sq: g,
        var_sq: (m4 - g * g).max(0.0),
    }
}

/// The moments of `s` when the lost increment is Gaussian with mean `delta` and standard
/// deviation `spread` (pulses): [`steady_step`] averaged over it (trapezoid rule on +-8
/// spreads, 4000 intervals; beyond a spread of 2 pulses the first Fourier component of the
/// periodic moments is damped by `exp(-2 pi^2 spread^2) < 1e-34`: the uniform case).
pub fn step_moments(delta: f64, spread: f64) -> StepMoments {
    if spread.is_nan() || spread <= 1e-9 {
        return steady_step(delta);
    }
    if spread >= 2.0 {
        return UNIFORM_STEP;
    }
    let n = 4000;
    let h = 16.0 * spread / f64::from(n);
    let (mut w_sum, mut m2, mut m4) = (0.0, 0.0, 0.0);
    for k in 0..=n {
        let x = -8.0 * spread + f64::from(k) * h;
        let edge = if k == 0 || k == n { 0.5 } else { 1.0 };
        let w = edge * (-0.5 * (x / spread).powi(2)).exp();
        let s = steady_step(delta + x);
        w_sum += w;
        m2 += w * s.mean_sq;
        m4 += w * (s.var_sq + s.mean_sq * s.mean_sq);
    }
    let (m2, m4) = (m2 / w_sum, m4 / w_sum);
    StepMoments {
        mean_sq: m2,
        var_sq: (m4 - m2 * m2).max(0.0),
    }
}

/// The moments of the step left by `lost` lost rows, from the counts (pulses per row) of the
/// rows just `before` the gap (in order, the last one adjacent to it) and just `after` it.
///
/// The same number of rows is used on both sides (the nearer ones), and a straight line is
/// fitted to them against their row position (the lost rows at positions `0..lost`): its sum
/// over the lost rows estimates `delta`, unbiased for a rate that changes linearly. If every
/// count lies within one pulse (plus the line's own error `3/n`) of the line, the rate is
/// steady and `delta` is known; otherwise the row-to-row rate variation (the residual variance
/// less the quantisation's `f (1 - f)`) spreads it, by `sqrt(lost)` times its per-row standard
/// deviation. With fewer than 8 rows on a side the step is taken as uniform.
pub fn gap_step(before: &[f64], after: &[f64], lost: usize) -> StepMoments {
    let n = before.len().min(after.len()).min(WINDOW_ROWS);
    if n < MIN_WINDOW_ROWS || lost == 0 {
        return UNIFORM_STEP;
    }
    let lost_f = lost as f64;
    let points: Vec<(f64, f64)> = before[before.len() - n..]
        .iter()
        .enumerate()
        .map(|(i, &c)| (i as f64 - n as f64, c))
        .chain(
            after[..n]
                .iter()
                .enumerate()
                .map(|(i, &c)| (lost_f + i as f64, c)),
        )
        .collect();
    let k = points.len() as f64;
    let (mx, my) = points
        .iter()
        .fold((0.0, 0.0), |(a, b), &(x, y)| (a + x / k, b + y / k));
    let (sxx, sxy) = points.iter().fold((0.0, 0.0), |(a, b), &(x, y)| {
        (a + (x - mx) * (x - mx), b + (x - mx) * (y - my))
    });
    let slope = sxy / sxx;
    let line = |x: f64| my + slope * (x - mx);
    // Sum of the line over the lost rows 0..lost: lost times its value at their middle.
    let delta = lost_f * line((lost_f - 1.0) / 2.0);
    let residuals: Vec<f64> = points.iter().map(|&(x, y)| y - line(x)).collect();
    // Scrambled readings first: at a slow rate (under 3/n pulse per row) their counts also lie
    // within a pulse of the line, but take three values where a plain counter's take two.
    let (lo, hi) = points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.1), b.max(p.1))
        });
    // (Counts converted back from a rate are whole only to rounding: a span of 2 is > 1.5.)
    if hi - lo > 1.5 && readings_look_scrambled(&residuals[..n], &residuals[n..]) {
        return SCRAMBLED_STEP;
    }
    let steady = residuals.iter().all(|r| r.abs() <= 1.0 + 3.0 / n as f64);
    if steady {
        return steady_step(delta);
    }
    let per_row = delta / lost_f;
    let f = per_row - per_row.floor();
    let var = residuals.iter().map(|r| r * r).sum::<f64>() / (k - 2.0);
    let rate_var = (var - f * (1.0 - f)).max(0.0);
    step_moments(delta, (lost_f * rate_var).sqrt())
}

/// Whether the residual counts on the two sides of a gap have the signature of a first
/// difference of white reading errors (scrambled readings): lag-1 autocorrelation within
/// 4 standard errors (`1/sqrt(k)` for `k` pairs) of -1/2 and lag 2 within 4 of 0. A plain
/// counter's deterministic pattern, a rate that swings, or a smooth rate change, does not.
fn readings_look_scrambled(before: &[f64], after: &[f64]) -> bool {
    let lag = |l: usize| -> (f64, usize) {
        let mut sum = 0.0;
        let mut count = 0;
        for side in [before, after] {
            for w in side.windows(l + 1) {
                sum += w[0] * w[l];
                count += 1;
            }
        }
        (sum / count.max(1) as f64, count)
    };
    let (c0, k) = lag(0);
    let (c1, _) = lag(1);
    let (c2, _) = lag(2);
    if k < 2 * MIN_WINDOW_ROWS || c0 <= 0.0 {
        return false;
    }
    let limit = 4.0 / (k as f64).sqrt();
    (c1 / c0 + 0.5).abs() <= limit && (c2 / c0).abs() <= limit
}

/// The fit with a known white-rate part `part` (`A_-1` units) removed from `A_-1`, and the
/// variance `part_var` of what was removed added to its variance. A remainder below zero
/// leaves `A_-1` at 0 with the one-sided bound of the combined variance (as the fit reports a
/// clamped term); so does a term the fit had already clamped. A fit without an `A_-1` term is
/// returned unchanged.
pub fn remove_white_rate_part(fit: &AllanFit, part: f64, part_var: f64) -> AllanFit {
    let mut out = fit.clone();
    if !fit.allowed[1] {
        return out;
    }
    if fit.active[1] {
        let a = fit.coeffs[1] - part;
        let v = fit.cov[1][1] + part_var;
        if a > 0.0 {
            out.coeffs[1] = a;
            out.cov[1][1] = v;
        } else {
            out.coeffs[1] = 0.0;
            out.active[1] = false;
            for j in 0..5 {
                out.cov[1][j] = 0.0;
                out.cov[j][1] = 0.0;
            }
            out.free_var[1] = v;
        }
    } else {
        out.free_var[1] += part_var;
    }
    out
}

#[cfg(test)]
mod tests {
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// The moments by brute force: `s = C - delta` over many uniform start fractions and
    /// (optionally) Gaussian increments.
    fn monte_carlo(delta: f64, spread: f64, runs: usize, seed: u64) -> (f64, f64) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let normal = rand_distr::Normal::new(0.0, spread.max(1e-300)).unwrap();
        let (mut m2, mut m4) = (0.0, 0.0);
        for _ in 0..runs {
            let u: f64 = rng.random();
            let d = delta + rand_distr::Distribution::sample(&normal, &mut rng);
            let c = (u + d).floor() - u.floor();
            let s = c - d;
            m2 += s * s;
            m4 += s.powi(4);
        }
        let m2 = m2 / runs as f64;
        (m2, m4 / runs as f64 - m2 * m2)
    }

    #[test]
    fn the_uniform_step_is_the_triangular_distribution() {
        // Two independent uniform fractions, by simulation: 1/6 and 7/180, relative std 1.183.
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let runs = 400_000;
        let (mut m2, mut m4) = (0.0, 0.0);
        for _ in 0..runs {
            let (a, b): (f64, f64) = (rng.random(), rng.random());
            let s = a - b;
            m2 += s * s;
            m4 += s.powi(4);
        }
        let m2 = m2 / f64::from(runs);
        let v = m4 / f64::from(runs) - m2 * m2;
        // Standard errors: sqrt(7/180 / 4e5) = 3.1e-4 for m2; about 2e-4 for v; 4 of them.
        assert!((m2 - UNIFORM_STEP.mean_sq).abs() < 1.3e-3, "{m2}");
        assert!((v - UNIFORM_STEP.var_sq).abs() < 1e-3, "{v}");
        let rel = UNIFORM_STEP.var_sq.sqrt() / UNIFORM_STEP.mean_sq;
        assert!((rel - 1.183).abs() < 1e-3, "{rel}");
    }

    #[test]
    fn step_moments_match_monte_carlo_for_steady_and_spread_increments() {
        for (delta, spread) in [
            (0.05, 0.0),
            (623.6, 0.0),
            (0.5, 0.0),
            (3.3, 0.1),
            (0.05, 0.3),
            (10.2, 1.0),
            (7.0, 5.0),
        ] {
            let runs = 200_000;
            let (m2, v) = monte_carlo(delta, spread, runs, 7);
            let s = step_moments(delta, spread);
            // Standard error of m2 is sqrt(Var(s^2) / runs) <= sqrt(0.04 / 2e5) = 4.5e-4.
            let se = (s.var_sq / runs as f64).sqrt().max(1e-12);
            assert!(
                (m2 - s.mean_sq).abs() <= 5.0 * se + 1e-9,
                "delta {delta} spread {spread}: {m2} vs {}",
                s.mean_sq
            );
            assert!(
                (v - s.var_sq).abs() <= 0.03 * s.var_sq.max(1e-3) + 1e-6,
                "delta {delta} spread {spread}: {v} vs {}",
                s.var_sq
            );
        }
        // f = 1/2: s = +-1/2 always.
        let half = steady_step(0.5);
        assert!((half.mean_sq - 0.25).abs() < 1e-15 && half.var_sq < 1e-15);
        // Large spread: uniform, to the trapezoid rule's error at the kinks of g at whole
        // pulses (about h^2 / 12 with h = 16 * 1.5 / 4000).
        let wide = step_moments(0.3, 1.5);
        assert!((wide.mean_sq - 1.0 / 6.0).abs() < 1e-5, "{wide:?}");
    }

    /// Counts of a counter around a gap at a steady (linearly changing) rate: the estimate is
    /// the steady formula at the lost increment's fraction; an erratic rate gives the uniform
    /// step.
    #[test]
    fn gap_step_reads_the_lost_increment_from_the_neighbours() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for (rate0, slope, lost) in [(0.05, 0.0, 1), (623.61, 1e-4, 1), (0.27, 0.0, 3)] {
            let phi0: f64 = rng.random();
            let phi = |k: f64| phi0 + rate0 * k + 0.5 * slope * k * k;
            // Row k (k = -200..lost+200) holds floor(phi(k+1)) - floor(phi(k)).
            let count = |k: i64| (phi(k as f64 + 1.0)).floor() - phi(k as f64).floor();
            let before: Vec<f64> = (-200..0).map(count).collect();
            let after: Vec<f64> = (lost as i64..lost as i64 + 200).map(count).collect();
            let got = gap_step(&before, &after, lost);
            let delta = phi(lost as f64) - phi(0.0);
            let want = steady_step(delta);
            // The line's increment is good to about 2/200 pulse; g' is at most 1.
            assert!(
                (got.mean_sq - want.mean_sq).abs() < 0.011 * lost as f64,
                "rate {rate0}: {got:?} vs {want:?}"
            );
        }
        // A dither-like rate: increments swing by tens of pulses.
        let noisy = |k: i64| (50.0 * (k as f64 * 2.1).sin()).round() + 10.0;
        let before: Vec<f64> = (-200..0).map(noisy).collect();
        let after: Vec<f64> = (1..201).map(noisy).collect();
        let got = gap_step(&before, &after, 1);
        assert!((got.mean_sq - 1.0 / 6.0).abs() < 1e-9, "{got:?}");
        // Scrambled readings (a dithered gyro at rest, 0.05 pulse per row): each reading has
        // its own uniform offset, so the step is the difference of two reading errors.
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut reading = |k: i64| (0.05 * k as f64 + rng.random::<f64>()).floor();
        let readings: Vec<f64> = (-201..202).map(&mut reading).collect();
        let counts: Vec<f64> = readings.windows(2).map(|w| w[1] - w[0]).collect();
        // Row k holds reading k minus reading k-1; row 0 is lost.
        let (before, after) = (&counts[..200], &counts[201..401]);
        assert_eq!(gap_step(before, after, 1), SCRAMBLED_STEP);
        // The plain counter at the same rate is steady, not scrambled.
        let plain =
            |k: i64| (0.05 * (k + 1) as f64 + 0.3).floor() - (0.05 * k as f64 + 0.3).floor();
        let before: Vec<f64> = (-200..0).map(plain).collect();
        let after: Vec<f64> = (1..201).map(plain).collect();
        assert_ne!(gap_step(&before, &after, 1), SCRAMBLED_STEP);
        // Too few neighbours: uniform.
        assert_eq!(gap_step(&[1.0; 3], &[1.0; 300], 1), UNIFORM_STEP);
    }

    /// Scrambled readings are recognised at slow and fast rates in at least 99 % of gaps (the
    /// signature test is 4 sigma wide on each of two lags), a plain counter at any steady rate
    /// never.
    #[test]
    fn scrambled_readings_are_told_from_a_plain_counter() {
        for rate in [0.002, 0.01, 0.023, 0.05, 0.1, 0.3, 0.6, 3.7] {
            let mut hits = 0;
            for seed in 0..200u64 {
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let mut reading = |k: i64| (rate * k as f64 + rng.random::<f64>()).floor();
                let readings: Vec<f64> = (-201..202).map(&mut reading).collect();
                // As `gaps` reads them: pulses to a rate and back, whole only to rounding.
                let (w, fs) = (2.796_855_928_781_904, 200.0);
                let counts: Vec<f64> = readings
                    .windows(2)
                    .map(|r| ((r[1] - r[0]) * w * fs / 3600.0) * (3600.0 / fs / w))
                    .collect();
                let (before, after) = (&counts[..200], &counts[201..401]);
                hits += usize::from(gap_step(before, after, 1) == SCRAMBLED_STEP);
            }
            assert!(hits >= 198, "rate {rate}: {hits}/200 recognised");
        }
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for _ in 0..2000 {
            let rate = 5.0 * rng.random::<f64>();
            let phi0: f64 = rng.random();
            let plain =
                |k: i64| (phi0 + rate * (k + 1) as f64).floor() - (phi0 + rate * k as f64).floor();
            let before: Vec<f64> = (-200..0).map(plain).collect();
            let after: Vec<f64> = (1..201).map(plain).collect();
            assert_ne!(gap_step(&before, &after, 1), SCRAMBLED_STEP, "rate {rate}");
        }
    }

    fn fit_with(a1: f64, var1: f64, active: bool) -> AllanFit {
        let mut cov = [[0.0; 5]; 5];
        cov[1][1] = if active { var1 } else { 0.0 };
        cov[0][1] = 1e-9;
        cov[1][0] = 1e-9;
        AllanFit {
            coeffs: [0.25, if active { a1 } else { 0.0 }, 0.0, 0.0, 0.0],
            cov,
            active: [true, active, false, false, false],
            allowed: [true, true, true, false, false],
            pruned: [false; 5],
            free_var: [0.0, if active { 0.0 } else { var1 }, 1e-12, 0.0, 0.0],
            chi2: 1.0,
            dof: 3,
            iterations: 3,
            converged: true,
            floor: 0.0,
            error_floor: 0.0,
            n_points: 5,
            tau_used: (1.0, 100.0),
            weighting: crate::kernels::allan_fit::Weighting::ModelEdf,
            quality: None,
        }
    }

    #[test]
    fn removing_a_white_rate_part_subtracts_it_and_adds_its_variance() {
        let fit = fit_with(4e-3, 1e-7, true);
        let out = remove_white_rate_part(&fit, 1e-3, 4e-8);
        assert!((out.coeffs[1] - 3e-3).abs() < 1e-15);
        assert!((out.cov[1][1] - 1.4e-7).abs() < 1e-20);
        assert_eq!(out.cov[0][1], 1e-9, "cross terms stay");
        assert_eq!(out.coeffs[0], fit.coeffs[0]);
        // More than there is: clamped at 0 with the combined variance as a one-sided bound.
        let out = remove_white_rate_part(&fit, 5e-3, 4e-8);
        assert!(out.coeffs[1] == 0.0 && !out.active[1]);
        assert!((out.free_var[1] - 1.4e-7).abs() < 1e-20 && out.cov[1][1] == 0.0);
        assert_eq!(out.cov[0][1], 0.0);
        // Already clamped: only the bound widens.
        let clamped = fit_with(0.0, 2e-7, false);
        let out = remove_white_rate_part(&clamped, 1e-3, 1e-7);
        assert!(out.coeffs[1] == 0.0 && (out.free_var[1] - 3e-7).abs() < 1e-20);
        // Nothing removed: the fit itself.
        assert_eq!(remove_white_rate_part(&fit, 0.0, 0.0), fit);
    }
}
