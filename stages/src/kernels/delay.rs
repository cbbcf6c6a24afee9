//! Time delay between the turntable angle record and the integrated gyro angle about the
//! rotation axis (methods.md section 4), and its compensation.
//!
//! Model: the turntable reports `theta_T(t_k) = theta(t_k - tau)` (`tau > 0`: the reported
//! angle is older than the IMU sample). With `Phi(t_k)` the gyro angle about the rotation axis
//! accumulated over `(t_0, t_k]` (Earth rate removed by the caller),
//!
//! ```text
//! d_k = Phi(t_k) - [theta_T(t_k) - theta_T(t_0)]
//!     = c + tau thetadot_k + kappa (theta_T,k - theta_T,0) + b (t_k - t_0) + e_k
//! ```
//!
//! `kappa` and `b` absorb a residual scale factor and bias, `c` the start. `tau` is separable
//! from `c` only when the rate changes during the record (a spin-up, a reversal): at constant
//! rate a delay is an angle offset (methods.md 12.5). Angles are compared at sample instants,
//! never rates (a rate comparison carries a half-sample offset).
//!
//! Functions here are plain slice kernels; the `sync` stage decides observability and builds
//! the axis increments from the gyro columns.

use rayon::prelude::*;

use crate::kernels::robust_ls::{FitError, RobustFit, RobustOptions, robust_fit, robust_fit_from};
use crate::kernels::stretch::split_by_stretch;

/// Half width of the central difference that gives the table rate, s (methods.md 4).
pub const RATE_HALF_WINDOW_S: f64 = 0.1;

/// Table rate at each row from the rows `half_rows` before and after (truncated at the ends):
/// the slope at `t_k` of the parabola through the three angles, in the actual times. With no
/// gap that is the plain central difference (the middle angle has weight zero); with a gap in
/// the window it stays exact for a constant acceleration, where a central difference would give
/// the rate at the window's midpoint instead. deg/s when the angle is in deg.
pub fn central_rate(time: &[f64], angle: &[f64], half_rows: usize, out: &mut Vec<f64>) {
    let n = angle.len();
    let h = half_rows.max(1);
    out.clear();
    out.resize(n, 0.0);
    // Rows whose window is whole take the branch-free formula, in parallel stretches; the
    // few rows near the ends, the truncated one.
    let (lo_end, hi_start) = (h.min(n), n.saturating_sub(h).max(h.min(n)));
    out[lo_end..hi_start]
        .par_chunks_mut(RATE_STRETCH)
        .enumerate()
        .for_each(|(c, part)| {
            let k0 = lo_end + c * RATE_STRETCH;
            for (j, r) in part.iter_mut().enumerate() {
                let k = k0 + j;
                *r = parabola_slope(time, angle, k - h, k, k + h);
            }
        });
    for k in (0..lo_end).chain(hi_start..n) {
        let lo = k.saturating_sub(h);
        let hi = (k + h).min(n - 1);
        out[k] = if lo == k && hi == k {
            0.0
        } else if lo == k {
            (angle[hi] - angle[k]) / (time[hi] - time[k])
        } else if hi == k {
            (angle[k] - angle[lo]) / (time[k] - time[lo])
        } else {
            parabola_slope(time, angle, lo, k, hi)
        };
    }
}

/// Rows per parallel task of [`central_rate`].
const RATE_STRETCH: usize = 1 << 16;

/// Slope at `time[k]` of the parabola through the angles at rows `lo < k < hi`.
#[inline]
fn parabola_slope(time: &[f64], angle: &[f64], lo: usize, k: usize, hi: usize) -> f64 {
    let (h1, h2) = (time[k] - time[lo], time[hi] - time[k]);
    (-angle[lo] * h2 * h2 + angle[k] * (h2 * h2 - h1 * h1) + angle[hi] * h1 * h1)
        / (h1 * h2 * (h1 + h2))
}

/// The angle difference `d_k` (deg; `d_0 = 0`) from the per-row gyro angle increments about
/// the axis (deg, each over the row's own nominal interval `(t_k - dt, t_k]`), the unwrapped
/// table angle and its rate. Returns the number of gaps (time steps longer than 1.5 `dt`).
///
/// `rate` serves only the interpolation at gaps: use rates over one row on each side (exact
/// for a constant acceleration right up to a ramp corner; a smoothed rate is wrong there).
///
/// A lost row's pulses are lost, so over a gap the gyro angle of the lost interval is unknown.
/// The comparison then uses the table only over the interval the next row covers: the table
/// angle at `t_k - dt` is interpolated between the rows around the gap by a cubic Hermite
/// polynomial in the angles and rates (exact for a constant acceleration, where a straight line
/// would leave a step of `a dt^2 / 2` per lost row in a spin-up). That bridges the gap with the
/// table's own angle, so a gap adds no step to `d`, whatever the delay.
pub fn angle_difference(
    time: &[f64],
    axis_increment: &[f64],
    table: &[f64],
    rate: &[f64],
    dt: f64,
    out: &mut Vec<f64>,
) -> usize {
    out.clear();
    out.reserve(table.len());
    table_walk(time, table, rate, dt, |k, table_inc, d| {
        if let Some(t) = table_inc {
            *d += axis_increment[k] - t;
        }
        out.push(*d);
    })
}

/// [`angle_difference`] written over the increments (`values[k]` becomes `d_k`), for a caller
/// that needs the increments no more: the same sums in the same order, so the same bits.
pub fn angle_difference_in_place(
    time: &[f64],
    values: &mut [f64],
    table: &[f64],
    rate: &[f64],
    dt: f64,
) -> usize {
    table_walk(time, table, rate, dt, |k, table_inc, d| {
        if let Some(t) = table_inc {
            *d += values[k] - t;
        }
        values[k] = *d;
    })
}

/// The rows whose time step exceeds 1.5 sample intervals: the gaps [`angle_difference`]
/// bridges (and counts), found without the angles.
#[must_use]
pub fn time_gaps(time: &[f64], dt: f64) -> usize {
    time.par_windows(2)
        .filter(|w| w[1] - w[0] > 1.5 * dt)
        .count()
}

/// The walk of [`angle_difference`]: `row(k, table_increment_k, &mut d)` at every row, with
/// no increment at row 0 (where `d` is 0), bridging gaps; returns their number.
fn table_walk(
    time: &[f64],
    table: &[f64],
    rate: &[f64],
    dt: f64,
    mut row: impl FnMut(usize, Option<f64>, &mut f64),
) -> usize {
    let mut gaps = 0;
    let mut d = 0.0;
    if !table.is_empty() {
        row(0, None, &mut d);
    }
    for k in 1..table.len() {
        let h = time[k] - time[k - 1];
        let table_inc = if h > 1.5 * dt {
            gaps += 1;
            let at = hermite(
                time[k - 1],
                table[k - 1],
                rate[k - 1],
                time[k],
                table[k],
                rate[k],
                time[k] - dt,
            );
            table[k] - at
        } else {
            table[k] - table[k - 1]
        };
        row(k, Some(table_inc), &mut d);
    }
    gaps
}

/// The [`angle_difference`] at row `k` against another table angle `other` (the compensated
/// one), from `d_k` against `table`, for a record without gaps. There each `d_k` telescopes to
/// the sum of the gyro increments less `table_k - table_0`, so the two differ by
/// `(table_k - other_k) - (table_0 - other_0)`, and no second pass over the increments is
/// needed. Each inner difference is of two nearly equal angles, so it is exact.
#[inline]
pub fn difference_against(d_k: f64, table: (f64, f64), other: (f64, f64)) -> f64 {
    let ((table_0, table_k), (other_0, other_k)) = (table, other);
    d_k + ((table_k - other_k) - (table_0 - other_0))
}

/// The delay regressor: the table rate less the rate changes over lost intervals.
///
/// Each present row contributes `tau (thetadot(t_k) - thetadot(t_k - dt))` to `d`; over a lost
/// interval nothing is compared (see [`angle_difference`]), so `d = c + tau (thetadot_k - G_k)`
/// with `G_k` the sum of the rate changes over the lost parts of the gaps before row `k` (the
/// rate interpolated linearly across each gap). At constant rate `G = 0`; in a spin-up a lost
/// row would otherwise bias the delay by about `a dt / Omega` of itself.
pub fn delay_regressor(time: &[f64], rate: &[f64], dt: f64, out: &mut Vec<f64>) {
    out.clear();
    out.reserve(rate.len());
    let mut lost_change = 0.0;
    for k in 0..rate.len() {
        if k > 0 {
            let h = time[k] - time[k - 1];
            if h > 1.5 * dt {
                lost_change += (rate[k] - rate[k - 1]) * (1.0 - dt / h);
            }
        }
        out.push(rate[k] - lost_change);
    }
}

/// Regressor columns of the delay fit, in order.
pub const OFFSET: usize = 0;
pub const KAPPA: usize = 1;
pub const BIAS: usize = 2;
pub const DELAY: usize = 3;

/// Result of [`fit_delay`].
#[derive(Debug, Clone, PartialEq)]
pub struct DelayFit {
    /// `c`, deg.
    pub offset_deg: f64,
    /// `kappa`, dimensionless (a scale-factor residual).
    pub kappa: f64,
    /// `b`, deg/s.
    pub bias_deg_s: f64,
    /// `tau`, s (the fixed value when the delay was given).
    pub delay_s: f64,
    /// Serial-correlation-robust standard error of `tau`, s; `None` when it was fixed.
    pub delay_std_s: Option<f64>,
    /// The iid standard error, s (diagnostic: too small for correlated residuals).
    pub delay_std_iid_s: Option<f64>,
    /// False when the table turned at one exact rate, so that `theta - theta_0` is `t - t_0`
    /// times a constant and `kappa` cannot be told from `b`: it is then held at 0 and `b` is
    /// the combination `kappa * rate + b`.
    pub kappa_fitted: bool,
    pub fit: RobustFit,
}

impl DelayFit {
    /// Sandwich standard error of `kappa`; `None` when it was not fitted.
    pub fn kappa_std(&self) -> Option<f64> {
        self.kappa_fitted.then(|| self.fit.std_err(KAPPA))
    }

    /// Sandwich standard error of `b`, deg/s.
    pub fn bias_std_deg_s(&self) -> f64 {
        self.fit
            .std_err(if self.kappa_fitted { BIAS } else { KAPPA })
    }

    /// The correlation of the `kappa` and `b` estimates (sandwich covariance): near -1 at
    /// constant rate, where `theta - theta_0` and `t - t_0` are nearly proportional and only
    /// `kappa * rate + b` is determined; `None` when `kappa` was not fitted.
    pub fn kappa_bias_correlation(&self) -> Option<f64> {
        let p = self.fit.coef.len();
        let kappa_std = self.kappa_std()?;
        Some(self.fit.cov[KAPPA * p + BIAS] / (kappa_std * self.bias_std_deg_s()))
    }
}

/// Options of the delay fit's robust least squares, tuned to the residuals of angle
/// comparisons: blocks of 0.1 s and Bartlett lags over 10 s (see the `sync` coverage study).
pub fn delay_fit_options(sample_rate_hz: f64) -> RobustOptions {
    let block = (0.1 * sample_rate_hz).round().max(1.0) as usize;
    RobustOptions {
        block_rows: block,
        lags: 100,
        ..RobustOptions::default()
    }
}

/// Robust least-squares fit of the module's model to `d` (deg), with the table angle `table`
/// (deg, unwrapped), the delay regressor `rate` (deg/s, from [`delay_regressor`]) and `time`
/// (s). With `fixed_delay = Some(tau)`
/// only `c`, `kappa`, `b` are fitted to `d - tau rate`.
pub fn fit_delay(
    time: &[f64],
    d: &[f64],
    table: &[f64],
    rate: &[f64],
    fixed_delay: Option<f64>,
    opts: &RobustOptions,
) -> Result<DelayFit, FitError> {
    let (t0, th0) = (time[0], table[0]);
    let linear = |k: usize, x: &mut [f64]| {
        x[OFFSET] = 1.0;
        x[KAPPA] = table[k] - th0;
        x[BIAS] = time[k] - t0;
    };
    match fixed_delay {
        None => {
            let fit = robust_fit(
                d,
                4,
                |k, x| {
                    linear(k, x);
                    x[DELAY] = rate[k];
                },
                opts,
            )?;
            Ok(DelayFit {
                offset_deg: fit.coef[OFFSET],
                kappa: fit.coef[KAPPA],
                bias_deg_s: fit.coef[BIAS],
                delay_s: fit.coef[DELAY],
                delay_std_s: Some(fit.std_err(DELAY)),
                delay_std_iid_s: Some(fit.std_err_iid(DELAY)),
                kappa_fitted: true,
                fit,
            })
        }
        Some(tau) => {
            let y: Vec<f64> = d.iter().zip(rate).map(|(d, r)| d - tau * r).collect();
            // At one exact rate the angle is proportional to time and `kappa` drops out.
            let (fit, kappa_fitted) = match robust_fit(&y, 3, linear, opts) {
                Ok(fit) => (fit, true),
                Err(FitError::Singular(_)) => (
                    robust_fit(
                        &y,
                        2,
                        |k, x| {
                            x[OFFSET] = 1.0;
                            x[1] = time[k] - t0;
                        },
                        opts,
                    )?,
                    false,
                ),
                Err(e) => return Err(e),
            };
            let (kappa, bias_deg_s) = if kappa_fitted {
                (fit.coef[KAPPA], fit.coef[BIAS])
            } else {
                (0.0, fit.coef[1])
            };
            Ok(DelayFit {
                offset_deg: fit.coef[OFFSET],
                kappa,
                bias_deg_s,
                delay_s: tau,
                delay_std_s: None,
                delay_std_iid_s: None,
                kappa_fitted,
                fit,
            })
        }
    }
}

/// The exact delay regressor for a delay guess `tau`: the secant
/// `(theta_T(t + tau) - theta_T(t)) / tau` (interpolated as in [`compensate`]), gap-corrected as
/// in [`delay_regressor`]. The model `d = tau thetadot` is first order; the secant holds to all
/// orders (`d = theta_T(t + tau) - theta_T(t)` exactly), which removes the `tau^2 thetaddot / 2`
/// bias of a spin-up (0.4 us for 1 ms at 30 deg/s^2). `local_rate` as for [`compensate`]; for a
/// guess of (nearly) zero the secant is the local rate.
pub fn secant_regressor(
    time: &[f64],
    table: &[f64],
    local_rate: &[f64],
    tau: f64,
    dt: f64,
    out: &mut Vec<f64>,
) {
    if tau.abs() < 1e-9 {
        delay_regressor(time, local_rate, dt, out);
        return;
    }
    let mut shifted = Vec::new();
    compensate(time, table, local_rate, tau, &mut shifted);
    let secant: Vec<f64> = shifted
        .iter()
        .zip(table)
        .map(|(c, t)| (c - t) / tau)
        .collect();
    delay_regressor(time, &secant, dt, out);
}

/// Extra variance of `tau` from quantisation frozen while the table stands still.
///
/// While the table (and so every gyro counter and the encoder) does not move, the rounding
/// errors of both angles are one constant per stretch: an offset the model cannot tell from
/// `c` plus a delay step, so it never shows in the residuals, yet it moves `tau` by up to a
/// quantum over the rate step. Its size is the quantisation noise seen while moving (where the
/// same errors are scrambled every sample): `sigma_q^2`, the variance of the residuals on
/// moving rows after removing their `block`-row means (`residuals[i]` of the fit row
/// `rows[i]`). Rows belong to one frozen stretch while
/// the table angle stays within `quantum_deg` of the stretch's first row. With `a_k` the
/// influence of row `k` on `tau` (weight times the `tau` row of `(X^T W X)^-1 x_k`), a
/// stretch adds `sigma_q^2 ((sum a)^2 - sum a^2)` (the white part is in the sandwich already).
/// Returns `(variance, sigma_q)`.
///
/// The influence is `influence[s]` on span `spans[s]` and zero elsewhere; `rows` and `spans`
/// are increasing, the spans disjoint, and every fit row in a span. Frozen stretches are found
/// by a walk from the record's start that skips ahead to each span: a row whose table angle is
/// two quanta or more from the row before certainly starts a stretch (the stretch before held
/// within one quantum of its first row), so the walk resumes at the last such row before the
/// span, or goes through the gap where there is none (a table at rest). Only stretches that
/// hold span rows contribute, so no array is as long as the record.
///
/// # Panics
/// If a span reaches beyond `table`, or the lengths of `rows` and `residuals`, or of `spans`
/// and `influence` (or a span and its influence), differ.
pub fn frozen_quantisation_variance(
    table: &[f64],
    (rows, residuals): (&[usize], &[f64]),
    (spans, influence): (&[(usize, usize)], &[Vec<f64>]),
    quantum_deg: f64,
    block: usize,
) -> (f64, f64) {
    let n = table.len();
    assert_eq!(rows.len(), residuals.len());
    assert_eq!(spans.len(), influence.len());
    assert!(
        spans
            .iter()
            .zip(influence)
            .all(|(&(a, b), inf)| a <= b && b <= n && inf.len() == b - a)
    );
    let mut frozen = vec![false; rows.len()];
    let mut extra = 0.0;
    // The walk: the open stretch starts at `start` and holds span rows when `touched`, with
    // those rows' influence summed; row `k` is the next to examine, `next` the first span not
    // yet passed.
    let (mut start, mut k, mut next) = (0, 0, 0);
    let (mut sum, mut sum2, mut touched) = (0.0, 0.0, false);
    let mut skipped_to = None;
    loop {
        while next < spans.len() && spans[next].1 <= k {
            next += 1;
        }
        if !touched {
            let Some(&(a, _)) = spans.get(next) else {
                break; // no stretch from here on holds a span row
            };
            // Skip to the last certain start up to the span, once per span.
            if k < a && skipped_to != Some(next) {
                skipped_to = Some(next);
                if let Some(r) = (k.max(1)..=a)
                    .rev()
                    .find(|&r| (table[r] - table[r - 1]).abs() >= 2.0 * quantum_deg)
                {
                    (start, k) = (r, r);
                }
            }
        }
        if k > start && (k == n || (table[k] - table[start]).abs() >= quantum_deg) {
            // The stretch start..k ends.
            if touched && k - start >= 2 {
                let first = rows.partition_point(|&j| j < start);
                let last = rows.partition_point(|&j| j < k);
                frozen[first..last].fill(true);
                extra += sum * sum - sum2;
            }
            (sum, sum2, touched) = (0.0, 0.0, false);
            start = k;
        }
        if k == n {
            break;
        }
        if let Some(&(a, _)) = spans.get(next).filter(|&&(a, _)| a <= k) {
            let x = influence[next][k - a];
            sum += x;
            sum2 += x * x;
            touched = true;
        }
        k += 1;
    }
    let block = block.max(2);
    let (mut ss, mut count) = (0.0, 0usize);
    let mut i0 = 0;
    while i0 < rows.len() {
        let b0 = rows[i0] / block;
        let i1 = i0 + rows[i0..].partition_point(|&k| k / block == b0);
        let members: Vec<usize> = (i0..i1)
            .filter(|&i| !frozen[i] && !residuals[i].is_nan())
            .collect();
        i0 = i1;
        if members.len() < 2 {
            continue;
        }
        let mean = members.iter().map(|&i| residuals[i]).sum::<f64>() / members.len() as f64;
        ss += members
            .iter()
            .map(|&i| (residuals[i] - mean).powi(2))
            .sum::<f64>();
        count += members.len() - 1;
    }
    if count == 0 {
        return (0.0, 0.0);
    }
    let sigma2 = ss / count as f64;
    (sigma2 * extra.max(0.0), sigma2.sqrt())
}

/// Running-mean high-pass: `out_k = v_k - mean(v[k-half ..= k+half])`, the window truncated
/// at the ends. The window sums are kept relative to a reference value that is renewed every
/// few thousand rows, so accumulated angles of 1e6 deg lose no precision.
pub fn highpass(v: &[f64], half: usize, out: &mut Vec<f64>) {
    let [filtered] = highpass_many([v], half);
    *out = filtered;
}

/// [`highpass`] of `M` series of one length at once, each the same to the bit as on its own.
/// One pass over the rows moves every window: the running sums are independent chains of
/// additions, which the processor overlaps.
///
/// # Panics
/// If the series differ in length.
pub fn highpass_many<const M: usize>(series: [&[f64]; M], half: usize) -> [Vec<f64>; M] {
    let n = series.first().map_or(0, |v| v.len());
    assert!(series.iter().all(|v| v.len() == n));
    let mut outs: [Vec<f64>; M] = std::array::from_fn(|_| vec![0.0; n]);
    // The sums restart from scratch every HIGHPASS_RESET rows, so those stretches are
    // independent and run in parallel with the same results.
    split_by_stretch(outs.iter_mut().map(Vec::as_mut_slice), n, HIGHPASS_RESET)
        .into_par_iter()
        .enumerate()
        .for_each(|(b, mut piece)| highpass_stretch(series, half, b * HIGHPASS_RESET, &mut piece));
    outs
}

/// Rows after which [`highpass_many`]'s window sums restart from a new reference.
const HIGHPASS_RESET: usize = 4096;

/// Rows `k0 .. k0 + piece[c].len()` of [`highpass_many`] of `series[c]` into `piece[c]`.
fn highpass_stretch<const M: usize>(
    series: [&[f64]; M],
    half: usize,
    k0: usize,
    piece: &mut [&mut [f64]],
) {
    let n = series.first().map_or(0, |v| v.len());
    let k1 = k0 + piece.first().map_or(0, |p| p.len());
    let (mut lo, mut hi) = (k0.saturating_sub(half), (k0 + half + 1).min(n));
    let reference: [f64; M] = std::array::from_fn(|c| series[c][k0]);
    let mut sum: [f64; M] =
        std::array::from_fn(|c| series[c][lo..hi].iter().map(|x| x - reference[c]).sum());
    let (mut len, mut per_len) = (0, 0.0);
    for k in k0..k1 {
        // The window moves by at most one row at each end.
        let (want_lo, want_hi) = (k.saturating_sub(half), (k + half + 1).min(n));
        if hi < want_hi {
            for c in 0..M {
                sum[c] += series[c][hi] - reference[c];
            }
            hi += 1;
        }
        if lo < want_lo {
            for c in 0..M {
                sum[c] -= series[c][lo] - reference[c];
            }
            lo += 1;
        }
        // One division per row for all the series (and only where the window changes).
        if hi - lo != len {
            len = hi - lo;
            per_len = 1.0 / len as f64;
        }
        for c in 0..M {
            piece[c][k - k0] = series[c][k] - (reference[c] + sum[c] * per_len);
        }
    }
}

/// [`informative_rows`] of the [`highpass_many`] of `series`, and the filtered values on those
/// rows only (per series, in row order): the same rows and bits as the two composed, without
/// storing a filtered series whole. Each stretch is filtered in a scratch buffer, once for the
/// largest magnitudes and once to mark its rows, and the few stretches that hold fit rows a
/// third time for their values; filtering is cheaper than writing three record-long arrays.
pub fn informative_highpassed<const M: usize>(
    series: [&[f64]; M],
    half: usize,
) -> (Vec<usize>, [Vec<f64>; M]) {
    let n = series.first().map_or(0, |v| v.len());
    assert!(series.iter().all(|v| v.len() == n));
    let stretches = n.div_ceil(HIGHPASS_RESET);
    let scratch = || vec![0.0; M * HIGHPASS_RESET];
    // Runs `f` on the filtered rows of stretch `b`, one slice per series.
    let filtered = |b: usize, buf: &mut Vec<f64>, f: &mut dyn FnMut(usize, &[&[f64]])| {
        let k0 = b * HIGHPASS_RESET;
        let rows = HIGHPASS_RESET.min(n - k0);
        let mut piece: Vec<&mut [f64]> = buf
            .chunks_mut(HIGHPASS_RESET)
            .map(|c| &mut c[..rows])
            .collect();
        highpass_stretch(series, half, k0, &mut piece);
        let view: Vec<&[f64]> = piece.iter().map(|p| &**p).collect();
        f(k0, &view);
    };
    let largest: Vec<[f64; M]> = (0..stretches)
        .into_par_iter()
        .map_init(scratch, |buf, b| {
            let mut m = [0.0; M];
            filtered(b, buf, &mut |_, v| {
                for c in 0..M {
                    m[c] = largest_magnitude(v[c]);
                }
            });
            m
        })
        .collect();
    let limits: [f64; M] =
        std::array::from_fn(|c| NEGLIGIBLE * largest.iter().fold(0.0f64, |a, m| a.max(m[c])));
    // A stretch whose largest magnitudes are all within the limits marks no row (a row marks
    // only above its series' limit), so only the others are filtered again: in a record at
    // constant rate these are the few around its rate changes.
    let marked: Vec<Vec<usize>> = (0..stretches)
        .into_par_iter()
        .map_init(scratch, |buf, b| {
            let mut rows = Vec::new();
            if (0..M).all(|c| largest[b][c] <= limits[c]) {
                return rows;
            }
            filtered(b, buf, &mut |k0, v| {
                rows.extend(
                    (0..v[0].len())
                        .filter(|&i| marks(v, &limits, i))
                        .map(|i| k0 + i),
                );
            });
            rows
        })
        .collect();
    let rows = neighbourhood(marked.iter().flatten().copied(), half, n);
    // The rows of each stretch, filtered once more where there are any.
    let mut values: [Vec<f64>; M] = std::array::from_fn(|_| Vec::with_capacity(rows.len()));
    let mut buf = scratch();
    let mut at = 0;
    while at < rows.len() {
        let b = rows[at] / HIGHPASS_RESET;
        let end = at + rows[at..].partition_point(|&k| k < (b + 1) * HIGHPASS_RESET);
        filtered(b, &mut buf, &mut |k0, v| {
            for &k in &rows[at..end] {
                for c in 0..M {
                    values[c].push(v[c][k - k0]);
                }
            }
        });
        at = end;
    }
    (rows, values)
}

/// The transpose of [`highpass`] applied to `a`: `out_j = a_j - sum_{k: j in window(k)} a_k /
/// len_k`. It maps an estimator's weights on filtered rows to its weights on the raw rows.
pub fn highpass_transpose(a: &[f64], half: usize, out: &mut Vec<f64>) {
    let n = a.len();
    let scaled: Vec<f64> = (0..n)
        .map(|k| {
            let len = (k + half + 1).min(n) - k.saturating_sub(half);
            a[k] / len as f64
        })
        .collect();
    // j is in window(k) exactly when k is in [j - half, j + half]: the same moving sum.
    let mut prefix = Vec::with_capacity(n + 1);
    prefix.push(0.0);
    let mut acc = 0.0;
    for x in &scaled {
        acc += x;
        prefix.push(acc);
    }
    out.clear();
    out.extend((0..n).map(|j| {
        let (lo, hi) = (j.saturating_sub(half), (j + half + 1).min(n));
        a[j] - (prefix[hi] - prefix[lo])
    }));
}

/// Relative size below which a high-passed regressor row carries no information worth a
/// row in the fit (see [`informative_rows`]).
const NEGLIGIBLE: f64 = 1e-3;

/// The rows of a high-passed fit that carry information, as sorted row indices.
///
/// After the running-mean high-pass every regressor is zero where the table turns at constant
/// rate (a constant or a straight line in time is its own running mean), up to encoder noise
/// and rate ripple; only rate changes, gaps and the record's ends leave anything. A row whose
/// every regressor is below `NEGLIGIBLE` of that regressor's largest magnitude adds at most
/// `NEGLIGIBLE^2` of the information of a row that matters, so the fit runs on the rows within
/// `half` of an informative one (the neighbourhood keeps the residual scale and the score
/// blocks of the sandwich honest) and its cost follows the rate changes, not the record length.
pub fn informative_rows(columns: &[&[f64]], half: usize) -> Vec<usize> {
    let n = columns.first().map_or(0, |c| c.len());
    let limits: Vec<f64> = columns
        .iter()
        .map(|c| NEGLIGIBLE * largest_magnitude(c))
        .collect();
    neighbourhood((0..n).filter(|&k| marks(columns, &limits, k)), half, n)
}

/// Whether row `k` of `columns` is above its column's limit in any column.
#[inline]
fn marks(columns: &[&[f64]], limits: &[f64], k: usize) -> bool {
    columns
        .iter()
        .zip(limits)
        .any(|(c, &lim)| c[k].abs() > lim && lim > 0.0)
}

/// Every row within `half` of one of the increasing `marked` rows, in order (clamped to
/// `0..n`): each marked row extends the current stretch or starts a new one.
fn neighbourhood(marked: impl Iterator<Item = usize>, half: usize, n: usize) -> Vec<usize> {
    let mut rows = Vec::new();
    let mut covered = 0; // rows below this are already in `rows`
    for k in marked {
        let (from, to) = (k.saturating_sub(half).max(covered), (k + half + 1).min(n));
        rows.extend(from..to);
        covered = covered.max(to);
    }
    rows
}

/// `max |v|` (0 for an empty slice; NaN is ignored), in lanes that vectorise.
fn largest_magnitude(v: &[f64]) -> f64 {
    let mut m = [0.0f64; 4];
    let mut chunks = v.chunks_exact(4);
    for c in &mut chunks {
        for l in 0..4 {
            let a = c[l].abs();
            m[l] = if a > m[l] { a } else { m[l] };
        }
    }
    let rest = chunks
        .remainder()
        .iter()
        .fold(0.0f64, |a, x| a.max(x.abs()));
    m.iter().fold(rest, |a, &x| a.max(x))
}

/// The runs of consecutive indices in the sorted `rows`, each widened by `reach` on both sides
/// (clamped to `0..n`) and merged where they touch, as half-open ranges.
fn widened_runs(rows: &[usize], reach: usize, n: usize) -> Vec<(usize, usize)> {
    let mut out: Vec<(usize, usize)> = Vec::new();
    for &k in rows {
        let (a, b) = (k.saturating_sub(reach), (k + reach + 1).min(n));
        match out.last_mut() {
            Some(last) if a <= last.1 => last.1 = last.1.max(b),
            _ => out.push((a, b)),
        }
    }
    out
}

/// Estimates the delay.
///
/// Over a long record the angle difference wanders by arcseconds (bias instability, rate
/// random walk, the temperature trend integrate to angle), far more than the delay step a
/// spin-up shows, and a global straight line cannot follow it: on a simulated 1 h record the
/// global fit was off by 47 us. So the fit is made on high-passed series: `d` and every
/// regressor minus its running mean over `+-highpass_rows` (a linear filter applied to both
/// sides keeps the model linear and exact; `c` drops out). The information on `tau` is local
/// (where the rate changes) and survives the filter; drift slower than the window does not.
/// `highpass_rows = 0` fits the unfiltered model.
///
/// Steps: a first fit with `regressor`, the [`delay_regressor`] of the smoothed rate, then
/// two refits with the exact [`secant_regressor`] at the current estimate, all on the
/// [`informative_rows`] of the filtered design. The standard error
/// is the sandwich one (Bartlett reach at least the filter's span) plus
/// [`frozen_quantisation_variance`] (rows frozen within `quantum_deg`, the quantum of the
/// angle comparison, e.g. the pulse weight). `c, kappa, b` and the residuals are then those of
/// a global fit with the delay fixed at the estimate ([`fixed_delay`]). Returns the fit and
/// the quantisation noise `sigma_q` (deg).
// The slices are the columns of one record; a struct for them would only rename them.
#[allow(clippy::too_many_arguments)]
pub fn estimate_delay(
    time: &[f64],
    d: &[f64],
    table: &[f64],
    regressor: &[f64],
    local_rate: &[f64],
    dt: f64,
    quantum_deg: f64,
    highpass_rows: usize,
    opts: &RobustOptions,
) -> Result<(DelayFit, f64), FitError> {
    estimate_delay_on(
        time,
        d,
        table,
        (regressor, local_rate),
        dt,
        quantum_deg,
        highpass_rows,
        opts,
        false,
    )
}

/// [`estimate_delay`], on every row when `every_row` (the reference its row selection is
/// tested against).
#[allow(clippy::too_many_arguments)]
fn estimate_delay_on(
    time: &[f64],
    d: &[f64],
    table: &[f64],
    (regressor, local_rate): (&[f64], &[f64]),
    dt: f64,
    quantum_deg: f64,
    highpass_rows: usize,
    opts: &RobustOptions,
    every_row: bool,
) -> Result<(DelayFit, f64), FitError> {
    let n = d.len();
    let h = highpass_rows;
    let mut opts = *opts;
    let reach = (2 * h).div_ceil(opts.block_rows.max(1));
    opts.lags = opts.lags.max(reach);
    let p = if h == 0 { 4 } else { 3 };

    // The fit's rows: all of them unfiltered, the informative ones after the high-pass, and
    // the runs they form widened by the filter's reach (plus the interpolation's neighbour),
    // so that every window the fit's rows need lies whole in a span. With them the design on
    // those rows: theta, t, regressor (+ the constant without filtering). The filter removes
    // the origins of theta and t, so they are filtered as they are.
    let every = || (0..n).collect::<Vec<usize>>();
    let (rows, spans, [theta_rows, t_rows, mut x_rows]) = if h == 0 {
        let theta = table.iter().map(|a| a - table[0]).collect();
        let t = time.iter().map(|x| x - time[0]).collect();
        (every(), vec![(0, n)], [theta, t, regressor.to_vec()])
    } else if every_row {
        (
            every(),
            vec![(0, n)],
            highpass_many([table, time, regressor], h),
        )
    } else {
        let (rows, design) = informative_highpassed([table, time, regressor], h);
        let spans = widened_runs(&rows, h + 2, n);
        (rows, spans, design)
    };
    // Row `i` of the fit (record row `rows[i]`), with the regressor `x_rows` of the iteration.
    let row = |x_rows: &[f64], i: usize, out: &mut [f64]| {
        if h == 0 {
            out[0] = 1.0;
            out[1] = theta_rows[i];
            out[2] = t_rows[i];
            out[3] = x_rows[i];
        } else {
            out[0] = theta_rows[i];
            out[1] = t_rows[i];
            out[2] = x_rows[i];
        }
    };
    // The fit's rows in each span, as a range of indices into `rows`.
    let span_rows: Vec<std::ops::Range<usize>> = spans
        .iter()
        .scan(0, |at, &(_, b)| {
            let from = *at;
            *at += rows[from..].partition_point(|&k| k < b);
            Some(from..*at)
        })
        .collect();
    // The filtered d on the spans only: a row's window is whole in its span, so the values
    // are those of the whole record's filter (to rounding).
    let mut y = Vec::with_capacity(rows.len());
    let mut part = Vec::new();
    for (&(a, b), fit_rows) in spans.iter().zip(&span_rows) {
        if h == 0 {
            part.clear();
            part.extend_from_slice(&d[a..b]);
        } else {
            highpass(&d[a..b], h, &mut part);
        }
        y.extend(rows[fit_rows.clone()].iter().map(|&k| part[k - a]));
    }
    let mut fit = robust_fit(&y, p, |i, o| row(&x_rows, i, o), &opts)?;
    // The refits need the filtered secant only on the fit's rows: compute it on the spans.
    let (mut xs, mut xs_f) = (Vec::new(), Vec::new());
    for _ in 0..2 {
        let guess = fit.coef[p - 1];
        for (&(a, b), fit_rows) in spans.iter().zip(&span_rows) {
            secant_regressor(
                &time[a..b],
                &table[a..b],
                &local_rate[a..b],
                guess,
                dt,
                &mut xs,
            );
            let values = if h == 0 {
                &xs
            } else {
                highpass(&xs, h, &mut xs_f);
                &xs_f
            };
            for i in fit_rows.clone() {
                x_rows[i] = values[rows[i] - a];
            }
        }
        // The regressor changes by a fraction of a percent: start from the last weights.
        fit = robust_fit_from(&y, p, |i, o| row(&x_rows, i, o), &opts, Some(&fit.weights))?;
    }
    let tau = fit.coef[p - 1];
    // Influence of each raw row on tau, for the frozen-quantisation term, on the spans: the
    // filtered influence is zero off the fit's rows, so its transpose through the filter is
    // zero farther than `h` from them, and the spans (widened by more than `h`, with whole
    // windows inside) give exactly the full record's transpose.
    let b = &fit.bread[(p - 1) * p..p * p];
    let mut xk = vec![0.0; p];
    let influence: Vec<Vec<f64>> = spans
        .iter()
        .zip(&span_rows)
        .map(|(&(a, b_end), fit_rows)| {
            let mut filtered = vec![0.0; b_end - a];
            for i in fit_rows.clone() {
                row(&x_rows, i, &mut xk);
                filtered[rows[i] - a] =
                    fit.weights[i] * xk.iter().zip(b).map(|(u, v)| u * v).sum::<f64>();
            }
            if h == 0 {
                filtered
            } else {
                highpass_transpose(&filtered, h, &mut part);
                std::mem::take(&mut part)
            }
        })
        .collect();
    drop(x_rows);
    let block = (1.0 / dt).round() as usize;
    let (extra, sigma_q) = frozen_quantisation_variance(
        table,
        (&rows, &fit.residuals),
        (&spans, &influence),
        quantum_deg,
        block,
    );
    drop(influence);
    let se = fit.std_err(p - 1);
    let mut global = fixed_delay(time, d, table, local_rate, dt, tau, &opts)?;
    global.delay_std_s = Some((se * se + extra).sqrt());
    global.delay_std_iid_s = Some(fit.std_err_iid(p - 1));
    Ok((global, sigma_q))
}

/// Rows a fit of the slow terms `c, kappa, b` needs at most: they are set by the whole record's
/// span, not by its sampling, and every `n / FIT_ROWS`-th row (0.9 s apart on 5 h at 200 Hz)
/// determines them as well, to `sqrt(stride)` of their statistical error, which is far below
/// anything they are used for (the reported scale-factor and bias residuals, the plot).
const FIT_ROWS: usize = 20_000;

/// Fits `c, kappa, b` with the delay fixed at `tau` (the exact secant regressor), on every
/// `ceil(n / FIT_ROWS)`-th row. The secant of the thinned record is its cubic Hermite one,
/// exact at constant rate and in a ramp, as on the full record.
pub fn fixed_delay(
    time: &[f64],
    d: &[f64],
    table: &[f64],
    local_rate: &[f64],
    dt: f64,
    tau: f64,
    opts: &RobustOptions,
) -> Result<DelayFit, FitError> {
    let stride = d.len().div_ceil(FIT_ROWS).max(1);
    let pick = |v: &[f64]| -> Vec<f64> { v.iter().step_by(stride).copied().collect() };
    let (time, d, table, local_rate) = (pick(time), pick(d), pick(table), pick(local_rate));
    let mut x = Vec::new();
    secant_regressor(&time, &table, &local_rate, tau, dt * stride as f64, &mut x);
    let opts = RobustOptions {
        block_rows: opts.block_rows.div_ceil(stride).max(1),
        ..*opts
    };
    fit_delay(&time, &d, &table, &x, Some(tau), &opts)
}

/// How much the table rate changes beyond what the linear terms absorb: the rms residual of
/// `rate` regressed (OLS) on `1, theta - theta_0, t - t_0`, deg/s. Zero at constant rate;
/// this is the signal that makes `tau` observable.
///
/// An rms needs no row-by-row fit: it is taken on every `ceil(n / RMS_ROWS)`-th row (at
/// 200 Hz and 5 h, every 36th, 0.18 s apart, which still samples a 2 s spin-up 11 times; the
/// rms is a detection statistic, compared with ten times the rate noise).
pub fn rate_change_rms(time: &[f64], table: &[f64], rate: &[f64]) -> Result<f64, FitError> {
    const RMS_ROWS: usize = 100_000;
    let stride = rate.len().div_ceil(RMS_ROWS).max(1);
    let rows: Vec<usize> = (0..rate.len()).step_by(stride).collect();
    let y: Vec<f64> = rows.iter().map(|&k| rate[k]).collect();
    let (t0, th0) = (time[0], table[0]);
    let ols = RobustOptions {
        huber_c: f64::INFINITY,
        ..RobustOptions::default()
    };
    let fit = robust_fit(
        &y,
        3,
        |i, x| {
            let k = rows[i];
            x[0] = 1.0;
            x[1] = table[k] - th0;
            x[2] = time[k] - t0;
        },
        &ols,
    );
    match fit {
        Ok(fit) => Ok(fit.residual_rms),
        // At one exact rate the angle is proportional to time: the same span with one column.
        Err(FitError::Singular(_)) => Ok(robust_fit(
            &y,
            2,
            |i, x| {
                x[0] = 1.0;
                x[1] = time[rows[i]] - t0;
            },
            &ols,
        )?
        .residual_rms),
        Err(e) => Err(e),
    }
}

/// Noise of the central-difference rate, deg/s: `1.4826 MAD` of the difference of rates
/// `2 half_rows` apart, over `sqrt(3)` (the two rates share one angle sample, so their
/// difference is a second difference of the angle with variance three times a rate's). The
/// median ignores the few rows in a spin-up or reversal.
pub fn rate_noise(rate: &[f64], half_rows: usize) -> f64 {
    // A median of 400 000 differences is known to 0.2 %; more rows only cost time.
    const MEDIAN_ROWS: usize = 400_000;
    let lag = 2 * half_rows.max(1);
    if rate.len() <= lag {
        return 0.0;
    }
    let stride = (rate.len() - lag).div_ceil(MEDIAN_ROWS).max(1);
    let mut diff: Vec<f64> = (lag..rate.len())
        .step_by(stride)
        .map(|k| (rate[k] - rate[k - lag]).abs())
        .collect();
    let mid = diff.len() / 2;
    let (_, m, _) = diff.select_nth_unstable_by(mid, f64::total_cmp);
    1.482_6 * *m / 3f64.sqrt()
}

/// Rows on each side of the smoothed table rate at `sample_rate_hz`: [`RATE_HALF_WINDOW_S`] in
/// whole rows, at least one.
pub fn rate_half_rows(sample_rate_hz: f64) -> usize {
    (RATE_HALF_WINDOW_S * sample_rate_hz).round().max(1.0) as usize
}

/// Default of the smallest rms rate change that makes the delay observable, deg/s (`sync`'s
/// `min_rate_change_deg_s`).
pub const MIN_RATE_CHANGE_DEG_S: f64 = 0.01;

/// The rate change must also be this many times the rate noise to make the delay observable.
pub const RATE_CHANGE_NOISE_FACTOR: f64 = 10.0;

/// Whether a record's table motion makes the delay observable: the criterion `sync` applies,
/// shared so that every caller (`sync`, `sagnac inspect`) decides alike.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observability {
    /// [`rate_change_rms`] of the delay regressor, deg/s.
    pub rate_change_deg_s: f64,
    /// [`rate_noise`] of the smoothed rate, deg/s.
    pub rate_noise_deg_s: f64,
    /// The rate change needed: the larger of the minimum and [`RATE_CHANGE_NOISE_FACTOR`]
    /// times the rate noise, deg/s.
    pub threshold_deg_s: f64,
    pub observable: bool,
}

impl Observability {
    /// The decision from the two measures and the minimum rate change (deg/s).
    pub fn new(rate_change_deg_s: f64, rate_noise_deg_s: f64, min_rate_change_deg_s: f64) -> Self {
        let threshold_deg_s =
            min_rate_change_deg_s.max(RATE_CHANGE_NOISE_FACTOR * rate_noise_deg_s);
        Self {
            rate_change_deg_s,
            rate_noise_deg_s,
            threshold_deg_s,
            observable: rate_change_deg_s >= threshold_deg_s,
        }
    }
}

/// [`Observability`] of a table record (`table` unwrapped, deg; `time` s) at `sample_rate_hz`,
/// measured as `sync` measures it: the rate over [`rate_half_rows`] rows each side, the
/// regressor corrected for gaps ([`delay_regressor`]) when the record has any.
pub fn delay_observability(
    time: &[f64],
    table: &[f64],
    sample_rate_hz: f64,
    min_rate_change_deg_s: f64,
) -> Result<Observability, FitError> {
    let dt = 1.0 / sample_rate_hz;
    let half_rows = rate_half_rows(sample_rate_hz);
    let mut rate = Vec::new();
    central_rate(time, table, half_rows, &mut rate);
    let mut with_gaps = Vec::new();
    let regressor: &[f64] = if time_gaps(time, dt) > 0 {
        delay_regressor(time, &rate, dt, &mut with_gaps);
        &with_gaps
    } else {
        &rate
    };
    let (rate_change, noise) = rayon::join(
        || rate_change_rms(time, table, regressor),
        || rate_noise(&rate, half_rows),
    );
    Ok(Observability::new(
        rate_change?,
        noise,
        min_rate_change_deg_s,
    ))
}

/// Cubic Hermite interpolation between `(t0, a0, r0)` and `(t1, a1, r1)` at `t`.
fn hermite(t0: f64, a0: f64, r0: f64, t1: f64, a1: f64, r1: f64, t: f64) -> f64 {
    let h = t1 - t0;
    let s = (t - t0) / h;
    let (s2, s3) = (s * s, s * s * s);
    (2.0 * s3 - 3.0 * s2 + 1.0) * a0
        + (s3 - 2.0 * s2 + s) * h * r0
        + (-2.0 * s3 + 3.0 * s2) * a1
        + (s3 - s2) * h * r1
}

/// Delay compensation (methods.md 4, Eq. 16 analogue): `theta_c(t_k) = theta_T(t_k + tau)`,
/// interpolated in the actual times of the unwrapped record (so gaps are honoured) and
/// extrapolated beyond either end with the end's rate. `rate` should be the one-row rate (see
/// [`angle_difference`]). The interpolation is cubic Hermite in
/// the angles and rates rather than the straight line of methods.md: identical at constant
/// rate, and exact in a spin-up, where a line misses by up to `a h^2 / 8` (4e-6 deg per sample
/// at 30 deg/s^2, 8e-4 deg across three lost rows).
pub fn compensate(time: &[f64], table: &[f64], rate: &[f64], tau: f64, out: &mut Vec<f64>) {
    // Rows per parallel task; each finds its starting interval by bisection.
    const CHUNK: usize = 1 << 16;
    let n = table.len();
    out.clear();
    if n == 0 {
        return;
    }
    out.resize(n, 0.0);
    out.par_chunks_mut(CHUNK)
        .zip(time.par_chunks(CHUNK))
        .for_each(|(out, times)| {
            let mut j = time
                .partition_point(|&t| t < times[0] + tau)
                .saturating_sub(1)
                .min(n.saturating_sub(2));
            for (slot, &tk) in out.iter_mut().zip(times) {
                let target = tk + tau;
                *slot = if target <= time[0] {
                    table[0] + rate[0] * (target - time[0])
                } else if target >= time[n - 1] {
                    table[n - 1] + rate[n - 1] * (target - time[n - 1])
                } else {
                    while time[j + 1] < target {
                        j += 1;
                    }
                    while j > 0 && time[j] > target {
                        j -= 1;
                    }
                    hermite(
                        time[j],
                        table[j],
                        rate[j],
                        time[j + 1],
                        table[j + 1],
                        rate[j + 1],
                        target,
                    )
                };
            }
        });
}

#[cfg(test)]
mod tests {
    use nalgebra::{DMatrix, DVector};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    #[test]
    fn central_rate_is_exact_on_quadratics() {
        let time: Vec<f64> = (0..100).map(|k| f64::from(k) * 0.01).collect();
        let angle: Vec<f64> = time.iter().map(|t| 3.0 + 2.0 * t + 5.0 * t * t).collect();
        let mut rate = Vec::new();
        central_rate(&time, &angle, 10, &mut rate);
        for k in 10..90 {
            assert!((rate[k] - (2.0 + 10.0 * time[k])).abs() < 1e-9);
        }
    }

    #[test]
    fn central_rate_is_the_row_by_row_definition_in_every_stretch_and_at_the_ends() {
        // The definition, one row at a time: the slope of the parabola through the rows
        // `half` before and after (truncated at the ends), one-sided at the first and last row.
        let naive = |time: &[f64], angle: &[f64], h: usize| -> Vec<f64> {
            let n = angle.len();
            (0..n)
                .map(|k| {
                    let (lo, hi) = (k.saturating_sub(h), (k + h).min(n.saturating_sub(1)));
                    let (h1, h2) = (time[k] - time[lo], time[hi] - time[k]);
                    if lo == k && hi == k {
                        0.0
                    } else if lo == k {
                        (angle[hi] - angle[k]) / h2
                    } else if hi == k {
                        (angle[k] - angle[lo]) / h1
                    } else {
                        (-angle[lo] * h2 * h2
                            + angle[k] * (h2 * h2 - h1 * h1)
                            + angle[hi] * h1 * h1)
                            / (h1 * h2 * (h1 + h2))
                    }
                })
                .collect()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        for (n, h) in [
            (0, 1),
            (1, 1),
            (2, 1),
            (3, 1),
            (5, 3),
            (6, 3),
            (7, 3),
            (140_001, 20),
            (70_000, 1),
        ] {
            // Irregular times (lost rows) and a wandering angle.
            let mut t = 0.0;
            let time: Vec<f64> = (0..n)
                .map(|_| {
                    t += if rng.random::<f64>() < 0.01 {
                        0.01
                    } else {
                        0.005
                    };
                    t
                })
                .collect();
            let angle: Vec<f64> = time
                .iter()
                .map(|&t| 60.0 * t + (3.0 * t).sin() + 1e-3 * rng.random::<f64>())
                .collect();
            let mut fast = vec![f64::NAN; 3];
            central_rate(&time, &angle, h, &mut fast);
            assert_eq!(fast, naive(&time, &angle, h), "{n} {h}");
        }
    }

    /// Dense reference: the same four regressors solved by nalgebra SVD (no scaling, no IRLS).
    fn dense_ols(time: &[f64], d: &[f64], table: &[f64], rate: &[f64]) -> DVector<f64> {
        let n = d.len();
        let a = DMatrix::from_fn(n, 4, |k, j| match j {
            0 => 1.0,
            1 => table[k] - table[0],
            2 => time[k] - time[0],
            _ => rate[k],
        });
        a.svd(true, true)
            .solve(&DVector::from_column_slice(d), 1e-300)
            .unwrap()
    }

    /// A synthetic record: rest, a 2 s ramp to 60 deg/s, constant; table lagging by `tau`,
    /// gyro with scale residual and bias, white angle noise `sigma` deg.
    fn synthetic(tau: f64, sigma: f64, seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let fs = 200.0;
        let dt = 1.0 / fs;
        let angle = |t: f64| {
            if t < 2.0 {
                0.0
            } else if t < 4.0 {
                15.0 * (t - 2.0).powi(2)
            } else {
                60.0 + 60.0 * (t - 4.0)
            }
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let time: Vec<f64> = (1..=4000).map(|k| f64::from(k) * dt).collect();
        let table: Vec<f64> = time
            .iter()
            .map(|&t| angle(t - tau) + sigma * (rng.random::<f64>() - 0.5) * 12f64.sqrt())
            .collect();
        let kappa = 3e-6;
        let bias = 2e-4;
        let inc: Vec<f64> = time
            .iter()
            .map(|&t| (angle(t) - angle(t - dt)) * (1.0 + kappa) + bias * dt)
            .collect();
        (time, inc, table)
    }

    #[test]
    fn fit_matches_the_dense_reference_and_recovers_the_delay() {
        let (time, inc, table) = synthetic(1e-3, 1e-5, 1);
        let mut rate = Vec::new();
        central_rate(&time, &table, 20, &mut rate);
        let mut d = Vec::new();
        assert_eq!(
            angle_difference(&time, &inc, &table, &rate, 0.005, &mut d),
            0
        );
        let ols = RobustOptions {
            huber_c: f64::INFINITY,
            ..delay_fit_options(200.0)
        };
        let fit = fit_delay(&time, &d, &table, &rate, None, &ols).unwrap();
        let want = dense_ols(&time, &d, &table, &rate);
        let got = [fit.offset_deg, fit.kappa, fit.bias_deg_s, fit.delay_s];
        for j in 0..4 {
            assert!(
                (got[j] - want[j]).abs() <= 1e-7 * want[j].abs().max(1e-9),
                "{j}: {} vs {}",
                got[j],
                want[j]
            );
        }
        // The smoothed rate is wrong within 0.1 s of the ramp corners (by up to a quarter of
        // the acceleration times 0.1 s): plain least squares follows those rows (a few us off),
        // the Huber fit downweights them. The remaining 0.4 us is the second-order term
        // tau^2 thetaddot / 2 during the ramp, which the first-order model leaves out.
        assert!((fit.delay_s - 1e-3).abs() < 5e-6, "{}", fit.delay_s);
        let robust = fit_delay(&time, &d, &table, &rate, None, &delay_fit_options(200.0)).unwrap();
        assert!((robust.delay_s - 1e-3).abs() < 1e-6, "{}", robust.delay_s);
        let mut local = Vec::new();
        central_rate(&time, &table, 1, &mut local);
        let mut regressor = Vec::new();
        delay_regressor(&time, &rate, 0.005, &mut regressor);
        let (exact, _) = estimate_delay(
            &time,
            &d,
            &table,
            &regressor,
            &local,
            0.005,
            1e-5,
            0,
            &delay_fit_options(200.0),
        )
        .unwrap();
        // The secant regressor is exact to all orders: what is left is the noise.
        assert!((exact.delay_s - 1e-3).abs() < 1e-7, "{}", exact.delay_s);
        // kappa and b are told apart only by the 2 s rest; the same model error moves kappa.
        assert!((robust.kappa - 3e-6).abs() < 3e-7, "{}", robust.kappa);
        assert!(rate_change_rms(&time, &table, &rate).unwrap() > 1.0);
    }

    #[test]
    fn a_fixed_delay_fits_only_the_linear_terms() {
        let (time, inc, table) = synthetic(2e-3, 0.0, 2);
        let mut rate = Vec::new();
        central_rate(&time, &table, 20, &mut rate);
        let mut d = Vec::new();
        angle_difference(&time, &inc, &table, &rate, 0.005, &mut d);
        let fit = fit_delay(
            &time,
            &d,
            &table,
            &rate,
            Some(2e-3),
            &delay_fit_options(200.0),
        )
        .unwrap();
        assert_eq!(fit.delay_s, 2e-3);
        assert!(fit.delay_std_s.is_none());
        assert!((fit.kappa - 3e-6).abs() < 1e-8, "{}", fit.kappa);
    }

    #[test]
    fn a_gap_is_bridged_without_a_step_even_while_accelerating() {
        // Constant acceleration, gyro exact: d stays zero across lost rows.
        let dt = 0.005;
        let time: Vec<f64> = (1..=400)
            .filter(|k| !(100..103).contains(k) && *k != 200)
            .map(|k| f64::from(k) * dt)
            .collect();
        let angle = |t: f64| 15.0 * t * t;
        let table: Vec<f64> = time.iter().map(|&t| angle(t - 0.001)).collect();
        let mut rate = Vec::new();
        central_rate(&time, &table, 20, &mut rate);
        let inc: Vec<f64> = time.iter().map(|&t| angle(t) - angle(t - dt)).collect();
        let mut d = Vec::new();
        assert_eq!(angle_difference(&time, &inc, &table, &rate, dt, &mut d), 2);
        // d = tau (regressor_k - regressor_0): the delay only, no steps at the gaps.
        let mut x = Vec::new();
        delay_regressor(&time, &rate, dt, &mut x);
        // (From row 20 on: the first rates are one-sided.)
        for k in 21..d.len() - 20 {
            let want = d[20] + 0.001 * (x[k] - x[20]);
            assert!((d[k] - want).abs() < 1e-10, "{k}: {} vs {want}", d[k]);
        }
        // The rate itself is exact across the gaps (a parabola through three rows).
        for k in 20..time.len() - 20 {
            assert!((rate[k] - 30.0 * (time[k] - 0.001)).abs() < 1e-9, "{k}");
        }
    }

    #[test]
    fn the_difference_in_place_and_the_gap_count_are_those_of_the_row_by_row_sum() {
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        let dt = 0.005;
        for lost in [vec![], vec![7, 8, 9, 300], vec![0, 999]] {
            let time: Vec<f64> = (0..1000)
                .filter(|k| !lost.contains(k))
                .map(|k| f64::from(k) * dt)
                .collect();
            let n = time.len();
            let table: Vec<f64> = time
                .iter()
                .map(|&t| 20.0 * t * t + rng.random::<f64>() * 1e-4)
                .collect();
            let rate: Vec<f64> = time.iter().map(|&t| 40.0 * t).collect();
            let inc: Vec<f64> = (0..n).map(|_| 0.3 + rng.random::<f64>() * 1e-3).collect();
            // The definition, row by row: d_k = sum over j <= k of inc_j minus the table's
            // increment over the interval row j covers (bridged by `hermite` after a gap).
            let mut want = vec![0.0; n];
            for k in 1..n {
                let table_inc = if time[k] - time[k - 1] > 1.5 * dt {
                    let (a, b) = (k - 1, k);
                    table[b]
                        - hermite(
                            time[a],
                            table[a],
                            rate[a],
                            time[b],
                            table[b],
                            rate[b],
                            time[b] - dt,
                        )
                } else {
                    table[k] - table[k - 1]
                };
                want[k] = want[k - 1] + (inc[k] - table_inc);
            }
            let mut d = Vec::new();
            let gaps = angle_difference(&time, &inc, &table, &rate, dt, &mut d);
            let mut in_place = inc.clone();
            assert_eq!(
                angle_difference_in_place(&time, &mut in_place, &table, &rate, dt),
                gaps
            );
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&d), bits(&want), "lost {lost:?}");
            assert_eq!(bits(&in_place), bits(&want), "lost {lost:?}");
            // Rows 7..=9 are one gap; a lost first or last row leaves no gap inside the record.
            let expected = match lost.len() {
                4 => 2,
                _ => 0,
            };
            assert_eq!((gaps, time_gaps(&time, dt)), (expected, expected));
        }
    }

    #[test]
    fn compensation_interpolates_in_time_and_extrapolates_the_ends() {
        let time: Vec<f64> = [0.0, 1.0, 2.0, 4.0, 5.0].to_vec();
        let table: Vec<f64> = time.iter().map(|t| 10.0 * t).collect();
        let rate = vec![10.0; 5];
        let mut out = Vec::new();
        compensate(&time, &table, &rate, 0.5, &mut out);
        assert_eq!(out, vec![5.0, 15.0, 25.0, 45.0, 55.0]);
        compensate(&time, &table, &rate, -0.5, &mut out);
        assert_eq!(out, vec![-5.0, 5.0, 15.0, 35.0, 45.0]);
    }

    #[test]
    fn rate_noise_measures_encoder_noise_and_ignores_a_spin_up() {
        // Gaussian noise: for it 1.4826 MAD is the std (uniform rounding noise reads ~10 % high).
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let normal = rand_distr::Normal::new(0.0, 1.0).unwrap();
        let dt = 0.005;
        let sigma = 1e-3;
        let time: Vec<f64> = (0..40_000).map(|k| f64::from(k) * dt).collect();
        let table: Vec<f64> = time
            .iter()
            .map(|&t| {
                let a = if t < 1.0 {
                    0.0
                } else if t < 3.0 {
                    15.0 * (t - 1.0).powi(2)
                } else {
                    60.0 + 60.0 * (t - 3.0)
                };
                a + sigma * rand_distr::Distribution::sample(&normal, &mut rng)
            })
            .collect();
        let mut rate = Vec::new();
        central_rate(&time, &table, 20, &mut rate);
        // Rate noise of a difference over 0.2 s: sqrt(2) sigma / 0.2.
        let want = 2f64.sqrt() * sigma / 0.2;
        let got = rate_noise(&rate, 20);
        // 40000 rows: the MAD's sampling error is ~1 % (neighbouring differences overlap).
        assert!((got / want - 1.0).abs() < 0.05, "{got} vs {want}");
    }

    #[test]
    fn highpass_and_its_transpose_match_the_explicit_matrix() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        // Large offset: the filter must not lose the small variations.
        let v: Vec<f64> = (0..9000)
            .map(|k| 1e6 + 0.3 * f64::from(k) + 1e-6 * rng.random::<f64>())
            .collect();
        let half = 7;
        let n = v.len();
        let window = |k: usize| (k.saturating_sub(half), (k + half + 1).min(n));
        let mut got = Vec::new();
        highpass(&v, half, &mut got);
        for k in (0..n).step_by(37).chain([n - 1]) {
            let (lo, hi) = window(k);
            let mean = v[lo..hi].iter().map(|x| x - v[k]).sum::<f64>() / (hi - lo) as f64;
            assert!((got[k] + mean).abs() < 1e-9, "{k}: {} vs {}", got[k], -mean);
        }
        // Transpose: <F^T a, y> = <a, F y> for random a, y.
        let a: Vec<f64> = (0..n).map(|_| rng.random::<f64>() - 0.5).collect();
        let y: Vec<f64> = (0..n).map(|_| rng.random::<f64>() - 0.5).collect();
        let (mut fy, mut fta) = (Vec::new(), Vec::new());
        highpass(&y, half, &mut fy);
        highpass_transpose(&a, half, &mut fta);
        let lhs: f64 = fta.iter().zip(&y).map(|(u, v)| u * v).sum();
        let rhs: f64 = a.iter().zip(&fy).map(|(u, v)| u * v).sum();
        assert!((lhs - rhs).abs() < 1e-10, "{lhs} vs {rhs}");
    }

    #[test]
    fn compensation_in_parallel_chunks_matches_a_row_by_row_search() {
        // Three chunks and more, lost rows (one gap across a chunk boundary), both ends
        // extrapolated.
        let time: Vec<f64> = (1..=200_000u32)
            .filter(|k| !(65_530..65_540).contains(k) && k % 977 != 0)
            .map(|k| f64::from(k) * 0.005)
            .collect();
        let table: Vec<f64> = time.iter().map(|t| 3.0 * t + 0.01 * t * t).collect();
        let rate: Vec<f64> = time.iter().map(|t| 3.0 + 0.02 * t).collect();
        let n = time.len();
        for tau in [1e-3, -0.02, 0.0] {
            let mut got = Vec::new();
            compensate(&time, &table, &rate, tau, &mut got);
            for (k, &tk) in time.iter().enumerate() {
                let target = tk + tau;
                let want = if target <= time[0] {
                    table[0] + rate[0] * (target - time[0])
                } else if target >= time[n - 1] {
                    table[n - 1] + rate[n - 1] * (target - time[n - 1])
                } else {
                    let j = time.partition_point(|&t| t <= target) - 1;
                    let j = j.min(n - 2);
                    let (a, b) = (j, j + 1);
                    hermite(
                        time[a], table[a], rate[a], time[b], table[b], rate[b], target,
                    )
                };
                assert!(
                    (got[k] - want).abs() < 1e-9,
                    "tau {tau}, row {k}: {} vs {want}",
                    got[k]
                );
            }
        }
    }

    #[test]
    fn filtering_series_together_is_filtering_each_alone() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        // Longer than a reset period, windows truncated at both ends.
        let n = 10_000;
        let series: Vec<Vec<f64>> = (0..3)
            .map(|c| {
                (0..n)
                    .map(|k| 1e5 * f64::from(c) + 0.3 * f64::from(k) + rng.random::<f64>())
                    .collect()
            })
            .collect();
        let together = highpass_many([&series[0], &series[1], &series[2]], 1500);
        for (v, got) in series.iter().zip(&together) {
            let mut alone = Vec::new();
            highpass(v, 1500, &mut alone);
            assert_eq!(&alone, got);
        }
        let [none] = highpass_many([&[]], 3);
        assert!(none.is_empty());
    }

    #[test]
    fn the_largest_magnitude_is_that_of_a_plain_fold() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for n in [0, 1, 3, 4, 5, 1001] {
            let v: Vec<f64> = (0..n).map(|_| rng.random::<f64>() - 0.5).collect();
            let want = v.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            assert_eq!(largest_magnitude(&v), want, "{n}");
        }
    }

    #[test]
    fn informative_rows_are_the_changes_and_their_neighbourhood() {
        let n = 1000;
        let mut a = vec![0.0; n];
        let mut b = vec![0.0; n];
        a[300..310].fill(2.0);
        a[600] = 1e-3; // 5e-4 of the largest value: negligible
        b[990] = -4.0;
        let rows = informative_rows(&[&a, &b], 20);
        let want: Vec<usize> = (280..330).chain(970..1000).collect();
        assert_eq!(rows, want);
        assert!(informative_rows(&[&[0.0; 5]], 2).is_empty());
        assert_eq!(widened_runs(&want, 5, n), vec![(275, 335), (965, 1000)]);
    }

    #[test]
    fn the_difference_against_another_angle_is_that_of_summing_the_increments_again() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let n = 100_000;
        let dt = 0.005;
        let time: Vec<f64> = (1..=n).map(|k| k as f64 * dt).collect();
        // A spin-up to 60 deg/s with encoder-like noise; the gyro increments follow it with a
        // scale error and noise; the other angle is the table shifted by 1 ms of its rate.
        let rate = |t: f64| 60.0 * (t / 20.0).min(1.0);
        let mut table = vec![0.0; n];
        for k in 1..n {
            table[k] = table[k - 1] + rate(time[k]) * dt + 1e-5 * (rng.random::<f64>() - 0.5);
        }
        let inc: Vec<f64> = time
            .iter()
            .map(|&t| (1.0 + 3e-6) * rate(t) * dt + 1e-4 * (rng.random::<f64>() - 0.5))
            .collect();
        let local: Vec<f64> = time.iter().map(|&t| rate(t)).collect();
        let other: Vec<f64> = table
            .iter()
            .zip(&local)
            .map(|(a, r)| a + r * 1e-3)
            .collect();
        let (mut d, mut want) = (Vec::new(), Vec::new());
        assert_eq!(angle_difference(&time, &inc, &table, &local, dt, &mut d), 0);
        angle_difference(&time, &inc, &other, &local, dt, &mut want);
        // Summing the increments again rounds each table increment, a difference of angles
        // up to the last one, by at most half an ulp of that angle.
        let bound = n as f64 * 0.5 * f64::EPSILON * other[n - 1].abs();
        for k in 0..n {
            let got = difference_against(d[k], (table[0], table[k]), (other[0], other[k]));
            assert!(
                (got - want[k]).abs() <= bound,
                "row {k}: {got} vs {}",
                want[k]
            );
        }
    }

    #[test]
    fn informative_highpassed_rows_and_values_are_those_of_the_whole_filtered_series() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for (n, half) in [
            (0, 3),
            (1, 3),
            (4095, 10),
            (4097, 2000),
            (30_000, 1000),
            (30_000, 5000),
        ] {
            // Ramps with steps (rate changes) near stretch edges and noise: marked rows in
            // some stretches, neighbourhoods that cross edges.
            let steps = [100, 4090, 4100, 12_288, 20_000];
            let series: Vec<Vec<f64>> = (0..3)
                .map(|c| {
                    let mut a = 1e5 * f64::from(c);
                    (0..n)
                        .map(|k| {
                            let rate = 0.3 + steps.iter().filter(|&&s| k >= s).count() as f64;
                            a += rate + 1e-4 * (rng.random::<f64>() - 0.5);
                            a
                        })
                        .collect()
                })
                .collect();
            let refs = [series[0].as_slice(), &series[1], &series[2]];
            let whole = highpass_many(refs, half);
            let want_rows = informative_rows(&[&whole[0], &whole[1], &whole[2]], half);
            let (rows, values) = informative_highpassed(refs, half);
            assert_eq!(rows, want_rows, "n {n} half {half}");
            for c in 0..3 {
                let want: Vec<u64> = rows.iter().map(|&k| whole[c][k].to_bits()).collect();
                let got: Vec<u64> = values[c].iter().map(|x| x.to_bits()).collect();
                assert_eq!(got, want, "n {n} half {half} series {c}");
            }
            if (n, half) == (30_000, 1000) {
                assert!(
                    !rows.is_empty() && rows.len() < n,
                    "n {n} half {half}: {} rows",
                    rows.len()
                );
            }
        }
    }

    /// The definition on record-long arrays: residuals NaN off the fit rows, influence zero
    /// off the spans.
    fn frozen_term_of_whole_record(
        table: &[f64],
        residuals: &[f64],
        influence: &[f64],
        quantum_deg: f64,
        block: usize,
    ) -> (f64, f64) {
        let n = table.len();
        // Frozen stretches as row ranges (only those of two rows or more matter).
        let mut runs = Vec::new();
        let mut start = 0;
        for k in 1..=n {
            if k == n || (table[k] - table[start]).abs() >= quantum_deg {
                if k - start >= 2 {
                    runs.push((start, k));
                }
                start = k;
            }
        }
        let mut frozen = vec![false; n];
        for &(a, b) in &runs {
            frozen[a..b].fill(true);
        }
        let block = block.max(2);
        let (mut ss, mut count) = (0.0, 0usize);
        for b0 in (0..n).step_by(block) {
            let rows: Vec<usize> = (b0..(b0 + block).min(n))
                .filter(|&k| !frozen[k] && !residuals[k].is_nan())
                .collect();
            if rows.len() < 2 {
                continue;
            }
            let mean = rows.iter().map(|&k| residuals[k]).sum::<f64>() / rows.len() as f64;
            ss += rows
                .iter()
                .map(|&k| (residuals[k] - mean).powi(2))
                .sum::<f64>();
            count += rows.len() - 1;
        }
        if count == 0 {
            return (0.0, 0.0);
        }
        let sigma2 = ss / count as f64;
        let mut extra = 0.0;
        for &(a, b) in &runs {
            let s: f64 = influence[a..b].iter().sum();
            let s2: f64 = influence[a..b].iter().map(|x| x * x).sum();
            extra += s * s - s2;
        }
        (sigma2 * extra.max(0.0), sigma2.sqrt())
    }

    #[test]
    fn the_frozen_term_on_spans_is_that_of_the_record_long_arrays() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let q = 1e-3;
        for case in 0..40 {
            // A quantised table angle: at rest, creeping (frozen for a few rows at a time),
            // then moving, in a random order of phases, so that spans start at rest, in a
            // creep and while moving, and frozen stretches cross span edges.
            let n = 200 + case * 53;
            let mut a: f64 = 0.0;
            let mut phase_rate = 0.0;
            let table: Vec<f64> = (0..n)
                .map(|k| {
                    if k % 97 == 0 {
                        phase_rate = [0.0, 0.3 * q, 5.0 * q][rng.random_range(0..3)];
                    }
                    a += phase_rate;
                    (a / q).round() * q
                })
                .collect();
            // Fit rows: a few runs; spans: the runs widened, merged where they touch.
            let mut rows = Vec::new();
            let mut k = rng.random_range(0..20);
            while k < n {
                let len = rng.random_range(1..30);
                rows.extend(k..(k + len).min(n));
                k += len + rng.random_range(1..120);
            }
            let spans = widened_runs(&rows, rng.random_range(0..6), n);
            let residuals: Vec<f64> = rows.iter().map(|_| rng.random::<f64>() - 0.5).collect();
            let influence: Vec<Vec<f64>> = spans
                .iter()
                .map(|&(a, b)| (a..b).map(|_| rng.random::<f64>() - 0.3).collect())
                .collect();
            let mut full_residuals = vec![f64::NAN; n];
            for (&k, &r) in rows.iter().zip(&residuals) {
                full_residuals[k] = r;
            }
            let mut full_influence = vec![0.0; n];
            for (&(a, b), inf) in spans.iter().zip(&influence) {
                full_influence[a..b].copy_from_slice(inf);
            }
            for quantum in [q, 0.0] {
                let want = frozen_term_of_whole_record(
                    &table,
                    &full_residuals,
                    &full_influence,
                    quantum,
                    7,
                );
                let got = frozen_quantisation_variance(
                    &table,
                    (&rows, &residuals),
                    (&spans, &influence),
                    quantum,
                    7,
                );
                assert_eq!(
                    (got.0.to_bits(), got.1.to_bits()),
                    (want.0.to_bits(), want.1.to_bits()),
                    "case {case}, quantum {quantum}: {got:?} vs {want:?}"
                );
            }
        }
    }

    /// The fit on the informative rows against the same fit on every row: a spin-up, then
    /// two minutes at constant rate with rate ripple and angle noise everywhere.
    #[test]
    fn the_fit_on_informative_rows_matches_the_fit_on_every_row() {
        let fs = 200.0;
        let dt = 1.0 / fs;
        let tau = 1e-3;
        let angle = |t: f64| {
            let steady = if t < 2.0 {
                0.0
            } else if t < 4.0 {
                15.0 * (t - 2.0).powi(2)
            } else {
                60.0 + 60.0 * (t - 4.0)
            };
            steady + 1e-3 * (t * 1.047).sin()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let time: Vec<f64> = (1..=(130 * 200)).map(|k| f64::from(k) * dt).collect();
        let table: Vec<f64> = time
            .iter()
            .map(|&t| angle(t - tau) + 1e-4 * (rng.random::<f64>() - 0.5))
            .collect();
        let inc: Vec<f64> = time
            .iter()
            .map(|&t| angle(t) - angle(t - dt) + 2e-4 * (rng.random::<f64>() - 0.5))
            .collect();
        let (mut rate, mut local, mut d) = (Vec::new(), Vec::new(), Vec::new());
        central_rate(&time, &table, 20, &mut rate);
        central_rate(&time, &table, 1, &mut local);
        angle_difference(&time, &inc, &table, &local, dt, &mut d);
        let mut regressor = Vec::new();
        delay_regressor(&time, &rate, dt, &mut regressor);
        let fit = |every: bool| {
            estimate_delay_on(
                &time,
                &d,
                &table,
                (&regressor, &local),
                dt,
                1e-4,
                400,
                &delay_fit_options(fs),
                every,
            )
            .unwrap()
            .0
        };
        let (some, all) = (fit(false), fit(true));
        let se = all.delay_std_s.unwrap();
        assert!(
            (some.delay_s - tau).abs() < 4.0 * se,
            "{} +- {se}",
            some.delay_s
        );
        // The rows left out carry noise, not information on tau; they still shift the robust
        // scale and so the Huber weights a little: the two estimates differ by a small part
        // of the standard error (on the 5 h simulation by less than 0.001 of it).
        assert!(
            (some.delay_s - all.delay_s).abs() < 0.25 * se,
            "{} vs {} (SE {se})",
            some.delay_s,
            all.delay_s
        );
        let se_some = some.delay_std_s.unwrap();
        assert!((se_some / se - 1.0).abs() < 0.05, "SE {se_some} vs {se}");
    }

    #[test]
    fn the_high_passed_fit_ignores_slow_angle_drift() {
        // The synthetic spin-up plus a slow 5 arcsec wander of the gyro angle: the global fit
        // is pulled off, the high-passed one is not.
        let (time, mut inc, table) = synthetic(1e-3, 1e-5, 3);
        for (k, x) in inc.iter_mut().enumerate().skip(1) {
            let w = |t: f64| 5.0 / 3600.0 * (t / 7.0).sin();
            *x += w(time[k]) - w(time[k - 1]);
        }
        let mut rate = Vec::new();
        central_rate(&time, &table, 20, &mut rate);
        let mut local = Vec::new();
        central_rate(&time, &table, 1, &mut local);
        let mut d = Vec::new();
        angle_difference(&time, &inc, &table, &local, 0.005, &mut d);
        let mut regressor = Vec::new();
        delay_regressor(&time, &rate, 0.005, &mut regressor);
        let est = |h: usize| {
            estimate_delay(
                &time,
                &d,
                &table,
                &regressor,
                &local,
                0.005,
                1e-5,
                h,
                &delay_fit_options(200.0),
            )
            .unwrap()
            .0
        };
        let global = est(0);
        let local_fit = est(200);
        assert!((global.delay_s - 1e-3).abs() > 5e-6, "{}", global.delay_s);
        // A 1 s window holds the wander to a curvature of 5" / 49 s^2 x 1 s^2 / 6 ~ 0.02".
        assert!(
            (local_fit.delay_s - 1e-3).abs() < 1e-6,
            "{}",
            local_fit.delay_s
        );
    }
}
