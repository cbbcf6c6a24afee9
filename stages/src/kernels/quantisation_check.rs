//! Test of a held quantisation: do the short-tau Allan variances agree with a pulse counter's
//! `3 Q^2 / tau^2`, `Q = w / sqrt(12)`? (methods.md 12.2, 12.11)
//!
//! # What a counter can do at the short taus
//! A carried counter of weight `w` reports `floor(phi + theta / w)`. With its start fraction
//! uniform and independent of the angle `theta`, the reported angle is `theta + w e` with
//! `e = 1/2 - frac(phi + theta / w)`, `E[e | theta] = 0`, and for two block edges whose angle
//! increment is `D` pulses, `E[e_a e_b] = 1/12 - g(D) / 2` with `g(D) = frac(D) (1 - frac(D))`
//! (the sawtooth's autocorrelation). The quantisation part of the Allan variance at
//! `tau = m tau0` is then exactly
//!
//! `(w^2 / (2 tau^2)) (4 G_m - G_2m)`,  `G_k = E[g(D_k)]` in `[0, 1/4]`,
//!
//! which is the nominal `w^2 / (4 tau^2) = 3 Q^2 / tau^2` when the fractions are scrambled
//! (`G = 1/6`, uniform) and departs from it when the angle advances by nearly the same
//! fraction of a pulse every block: that is the deterministic pattern of methods.md 12.2 (the
//! same for every seed). The identity bounds the ratio to nominal at any one tau to
//! `[-1/2, 2]` and its mean over `K` octaves to `(3K + 1) / (2K)` (the sum telescopes to
//! `4 G_0 + 3 sum G_k - G_K`), reached only by fractions near 1/3 or 1/2 pulse per block;
//! for the rate-biased turntable records of methods.md 12.2 (1 arcsec pulses, 60 deg/s, the
//! Earth rate's first harmonic scrambling the per-second increments) the departures measured
//! were -30 to +20 % at 1-32 s.
//!
//! # The test
//! Extra white angle noise (turntable jitter, electronics) adds `3 sigma^2 / tau^2` at every
//! tau, raising every ratio by the same `p = 12 sigma^2 / w^2`. So the test is one-sided on the
//! mean ratio over the short taus (the points below the fit range where the quantisation is
//! at least half of the fitted model):
//!
//! `rho = mean_i (y_i - (mu_i - q_i)) / q_i > 1 + allowance + Z_TEST sd(rho)`
//!
//! with `mu` the fitted model (Q held), `q_i = 3 Q^2 / tau_i^2`, and `sd(rho)` from the spectral
//! covariance of those points under the fitted model. The allowance is the largest mean
//! ratio a counter at a constant rate produces at those taus, the most regular (least
//! scrambled) a counter can be: `max_c mean_i 2 (4 g(m_i c) - g(2 m_i c)) - 1` over the
//! fraction `c` of a pulse the angle advances per `tau0` beyond whole pulses ([`counter_allowance`],
//! by a scan of `c`). For the six octaves 1-32 s it is 0.406 (at `c = 21/64`; every ratio is
//! 4/3 at `c = 1/3`), twice the +20 % methods.md 12.2 saw on the turntable records, where the
//! Earth rate's first harmonic scrambles the per-second increments. A counter whose increments
//! are not a steady rotation could in principle exceed it (up to the identity's bound 0.58 for
//! six octaves); a false alarm costs precision only (Q is then fitted, and N's uncertainty grows
//! with it), while a miss would give a confident wrong N (a 1 % error in `A_-2` moves a
//! rate-biased N by several %). White angle noise above `sigma = w sqrt(0.406 / 12) = 0.18 w`
//! is caught (0.18 arcsec for 1 arcsec pulses); less is not, and goes into N when Q is held.
//!
//! # The second test: all octaves alike
//! Below the allowance a counter and white angle noise can still be told apart by how the
//! ratios vary between octaves. Over the unknown fraction `c`, a counter's departures
//! `d_m = 2 (4 G_m - G_2m) - 1` at different octaves are uncorrelated with mean 0: written with
//! `g(x) = 1/6 - sum_n cos(2 pi n x) / (pi^2 n^2)`, `d_m` holds only the harmonics `n m c` with
//! `n` odd (the even ones cancel between `G_m` and `G_2m`), and those of different octaves are
//! disjoint. So the departures alternate, while white noise raises every one by the same `p`.
//! The second test is a one-sided t-test of the mean departure against the spread of the
//! departures themselves (and never a smaller scatter than the statistical `sd(rho)`):
//!
//! `rho - 1 > t_{K-1}(1 - ALIKE_LEVEL) max(s / sqrt(K), sd(rho))`,  `K >= 3`,
//!
//! `s` the sample standard deviation of the `K` ratios. Its level is 1 %, looser than the
//! first test's, because a miss is a confident wrong N and a false alarm only fits Q. On 120
//! two-hour counters at fractions spread over [0, 1) without jitter (`jitter_monte_carlo`)
//! the two tests fired on 2; with 0.2 arcsec of white angle noise on 1 arcsec pulses (a mean
//! ratio of 1.48, under the first test's limit) the second caught 60 of 60, where the first
//! caught 9 and N was 69 % high. A counter at a fraction close to 1/3 (every ratio 4/3) is
//! taken for white noise: at these taus the two are then indistinguishable. On one of the
//! randomized study's table-jitter records (0.4 arcsec jitter on 1.2 to 2.1 arcsec pulses) it
//! caught mean ratios of 1.33 and 1.35 with every octave raised (by 0.19 to 0.47), which the
//! first test's limits of 1.47 and 1.48 let through.

use statrs::distribution::{ContinuousCDF, StudentsT};

use crate::kernels::allan_fit::{AllanFit, SpectralCache, model_avar};

/// One-sided level of the second test (all octaves alike).
pub const ALIKE_LEVEL: f64 = 0.01;

/// Standard deviations of the mean ratio's statistical scatter added to the allowance: a
/// one-sided 0.13 % level.
pub const Z_TEST: f64 = 3.0;

/// Outcome of the test.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CounterCheck {
    /// Smallest and largest tau tested, s.
    pub tau_range: (f64, f64),
    pub n_points: usize,
    /// Mean ratio of the measured quantisation part to the counter's `3 Q^2 / tau^2`.
    pub ratio: f64,
    /// Statistical standard deviation of `ratio`.
    pub ratio_std: f64,
    /// The counter's largest mean ratio at these taus less 1 ([`counter_allowance`]).
    pub allowance: f64,
    /// `1 + allowance + Z_TEST * ratio_std`.
    pub limit: f64,
    /// Standard error of `ratio` from the spread of the ratios between octaves, `s / sqrt(K)`
    /// (NaN below three points).
    pub spread_std: f64,
    /// The second test's limit, `1 + t max(spread_std, ratio_std)` (infinite below three points).
    pub alike_limit: f64,
}

impl CounterCheck {
    /// True when the short taus hold more white angle noise than the counter can make.
    pub fn exceeds(&self) -> bool {
        self.exceeds_allowance() || self.exceeds_alike()
    }

    /// The first test: more than any counter at a constant rate makes at these taus.
    pub fn exceeds_allowance(&self) -> bool {
        self.ratio > self.limit
    }

    /// The second test: raised at every octave alike, as white noise does and a counter's
    /// alternating departures do not.
    pub fn exceeds_alike(&self) -> bool {
        self.ratio > self.alike_limit
    }

    /// The white angle noise the short taus show, as a quantisation figure: `sqrt(ratio)` times
    /// the held one (arcsec when the held one is).
    pub fn measured_q(&self, held_q: f64) -> f64 {
        held_q * self.ratio.max(0.0).sqrt()
    }
}

/// Tests the held quantisation `fit.coeffs[0]` (`A_-2`) of a fit on the Allan points below the
/// fit range where it is at least half of the fitted model. `None` when no such point exists
/// (nothing to test) or `A_-2` is zero.
pub fn check_counter_quantisation(
    cache: &SpectralCache,
    taus: &[f64],
    ms: &[usize],
    avar: &[f64],
    n_samples: usize,
    tau0: f64,
    fit: &AllanFit,
) -> Option<CounterCheck> {
    let a2 = fit.coeffs[0];
    if a2.is_nan() || a2 <= 0.0 {
        return None;
    }
    let idx: Vec<usize> = (0..taus.len())
        .filter(|&i| {
            let t = taus[i];
            t < fit.tau_used.0 && a2 / (t * t) >= 0.5 * model_avar(&fit.coeffs, t)
        })
        .collect();
    if idx.is_empty() {
        return None;
    }
    let k = idx.len() as f64;
    let q: Vec<f64> = idx.iter().map(|&i| a2 / (taus[i] * taus[i])).collect();
    let ratios: Vec<f64> = idx
        .iter()
        .zip(&q)
        .map(|(&i, &qi)| (avar[i] - (model_avar(&fit.coeffs, taus[i]) - qi)) / qi)
        .collect();
    let ratio = ratios.iter().sum::<f64>() / k;
    let m: Vec<usize> = idx.iter().map(|&i| ms[i]).collect();
    let c = cache.get(&m, n_samples, tau0).cov_full(&fit.coeffs);
    let mut var = 0.0;
    for a in 0..idx.len() {
        for b in 0..idx.len() {
            var += c[(a, b)] / (q[a] * q[b]);
        }
    }
    let ratio_std = (var.max(0.0)).sqrt() / k;
    let tested: Vec<f64> = idx.iter().map(|&i| taus[i]).collect();
    let tau_range = (
        tested.iter().copied().fold(f64::INFINITY, f64::min),
        tested.iter().copied().fold(0.0, f64::max),
    );
    let allowance = counter_allowance(&m);
    let (spread_std, alike_limit) = if idx.len() >= 3 {
        let s2 = ratios.iter().map(|r| (r - ratio).powi(2)).sum::<f64>() / (k - 1.0);
        let se = (s2 / k).sqrt();
        let t = StudentsT::new(0.0, 1.0, k - 1.0)
            .map_or(f64::INFINITY, |d| d.inverse_cdf(1.0 - ALIKE_LEVEL));
        (se, 1.0 + t * se.max(ratio_std))
    } else {
        (f64::NAN, f64::INFINITY)
    };
    Some(CounterCheck {
        tau_range,
        n_points: idx.len(),
        ratio,
        ratio_std,
        allowance,
        limit: 1.0 + allowance + Z_TEST * ratio_std,
        spread_std,
        alike_limit,
    })
}

/// `g(x) = frac(x) (1 - frac(x))`.
fn g(x: f64) -> f64 {
    let f = x - x.floor();
    f * (1.0 - f)
}

/// The mean over the averaging factors `ms` of a constant-rate counter's ratio
/// `2 (4 g(m c) - g(2 m c))` to the nominal quantisation, for a fraction `c` per sample.
pub fn constant_rate_mean_ratio(ms: &[usize], c: f64) -> f64 {
    ms.iter()
        .map(|&m| {
            let x = m as f64 * c;
            2.0 * (4.0 * g(x) - g(2.0 * x))
        })
        .sum::<f64>()
        / ms.len().max(1) as f64
}

/// The largest excess over 1 of [`constant_rate_mean_ratio`] over `c` in `[0, 1)`: a scan with
/// 64 points per period of the fastest term (`1 / (2 m_max)`), at least 4096, refined by
/// golden-section search around the best grid point (the function is smooth between its kinks
/// at multiples of `1 / (2 m)`; the refinement moves the maximum by less than 1e-3).
pub fn counter_allowance(ms: &[usize]) -> f64 {
    let m_max = ms.iter().copied().max().unwrap_or(1).max(1);
    let n = (128 * m_max).clamp(4096, 1 << 22);
    let h = 1.0 / n as f64;
    let (mut best, mut at) = (f64::NEG_INFINITY, 0.0);
    for k in 0..n {
        let c = (k as f64 + 0.5) * h;
        let v = constant_rate_mean_ratio(ms, c);
        if v > best {
            (best, at) = (v, c);
        }
    }
    // Golden-section refinement on the grid cell around the best point.
    let (mut a, mut b) = (at - h, at + h);
    let r = 0.5 * (5f64.sqrt() - 1.0);
    for _ in 0..40 {
        let (x1, x2) = (b - r * (b - a), a + r * (b - a));
        if constant_rate_mean_ratio(ms, x1) > constant_rate_mean_ratio(ms, x2) {
            b = x2;
        } else {
            a = x1;
        }
    }
    best.max(constant_rate_mean_ratio(ms, 0.5 * (a + b))) - 1.0
}
