//! Robust linear least squares over millions of rows with few unknowns: Huber IRLS solved by a
//! streaming QR (Givens row updates, never normal equations), with a standard error that
//! survives serially correlated residuals (block-sum Newey-West sandwich).
//!
//! # Method
//! * **Design by callback.** Row `k` of the design is written by `design(k, &mut x)`, so no
//!   `n x p` matrix is stored. Columns are scaled by their largest magnitude before the QR, so
//!   a column in seconds since the start and one in accumulated degrees are equally
//!   conditioned; coefficients and covariances are reported in the caller's units.
//! * **QR.** The weighted rows `sqrt(w_k) [x_k, y_k]` are rotated one by one into a
//!   `(p+1) x (p+1)` upper-triangular `R` (Givens). `R[p][p]^2` is the weighted residual sum of
//!   squares. Chunks are reduced in parallel and merged in a fixed order (deterministic).
//! * **Huber IRLS.** Start from OLS; each iteration takes the residual scale
//!   `s = 1.4826 MAD(e)`, weights `w = min(1, c s / |e|)` (`c = 1.345`: 95 % efficiency for
//!   Gaussian noise), and re-solves; it stops when no coefficient moves by more than a
//!   thousandth of its standard error.
//! * **Standard error.** Residuals of angle comparisons are not white (bounded but correlated
//!   quantisation, random walks), so the iid formula `s^2 (X^T W X)^-1` is too optimistic. The
//!   reported covariance is the sandwich `B M B`, `B = (X^T W X)^-1`, with `M` the Bartlett
//!   (Newey-West) long-run covariance of the scores `x_k w_k e_k`, computed on their sums over
//!   blocks of `block_rows` consecutive rows with `lags` block lags
//!   ([`bartlett_meat`]). The iid covariance is returned too,
//!   for comparison.
//! * **Whitened sandwich.** `B M B` is formed as `R^-1 (R^-T M R^-1) R^-T`, with `R^-T` applied
//!   to each block's score sum before the long-run covariance is taken. Multiplying a computed
//!   `M` by `B` on both sides instead loses digits to the square of the design's condition: in
//!   the delay fit at constant rate (`theta - theta_0` and `t - t_0` nearly proportional) it
//!   moved the `kappa` standard error by 0.15 % and put the `kappa`, `b` correlation at
//!   -0.99977 where it is -0.99999998.

// Row loops index several parallel slices (rows, weights, residuals) by the same k.
#![allow(clippy::needless_range_loop)]

use rayon::prelude::*;

use super::bartlett::bartlett_meat;

/// Score blocks summed per parallel task.
const SCORE_BLOCKS_PER_TASK: usize = 1024;

/// Options of [`robust_fit`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobustOptions {
    /// Huber tuning constant in units of the residual scale (`f64::INFINITY` = plain OLS).
    pub huber_c: f64,
    /// Iteration limit of the IRLS.
    pub max_iter: usize,
    /// Rows per score block of the sandwich.
    pub block_rows: usize,
    /// Bartlett lags, in blocks.
    pub lags: usize,
}

impl Default for RobustOptions {
    fn default() -> Self {
        Self {
            huber_c: 1.345,
            max_iter: 50,
            block_rows: 200,
            lags: 10,
        }
    }
}

/// Result of [`robust_fit`], in the caller's units.
#[derive(Debug, Clone, PartialEq)]
pub struct RobustFit {
    pub coef: Vec<f64>,
    /// Sandwich (HAC) covariance, row-major `p x p`.
    pub cov: Vec<f64>,
    /// Covariance under iid residuals, row-major `p x p`.
    pub cov_iid: Vec<f64>,
    /// Root mean square of the (unweighted) residuals.
    pub residual_rms: f64,
    /// Robust residual scale `1.4826 MAD`.
    pub scale: f64,
    /// Residuals `y - X b` per row.
    pub residuals: Vec<f64>,
    /// Final IRLS weight per row (all 1 for OLS).
    pub weights: Vec<f64>,
    /// `(X^T W X)^-1` in the caller's units, row-major `p x p`: the influence of row `k` on the
    /// coefficients is `bread x_k w_k e_k`.
    pub bread: Vec<f64>,
    /// Rows with weight below 1 in the final iteration.
    pub downweighted: usize,
    pub iterations: usize,
    pub converged: bool,
}

impl RobustFit {
    /// Standard error of coefficient `j` (sandwich).
    pub fn std_err(&self, j: usize) -> f64 {
        let p = self.coef.len();
        self.cov[j * p + j].max(0.0).sqrt()
    }

    /// Standard error of coefficient `j` under iid residuals.
    pub fn std_err_iid(&self, j: usize) -> f64 {
        let p = self.coef.len();
        self.cov_iid[j * p + j].max(0.0).sqrt()
    }
}

/// Why a fit could not be made.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FitError {
    #[error("{rows} rows are too few for {unknowns} unknowns")]
    TooFewRows { rows: usize, unknowns: usize },
    #[error("a regressor or the data is not finite at row {0}")]
    NotFinite(usize),
    #[error("the regressors are linearly dependent (column {0})")]
    Singular(usize),
}

/// Upper-triangular `(p+1) x (p+1)` factor, row-major, rows added by Givens rotations.
#[derive(Debug, Clone)]
struct Triangle {
    m: usize,
    r: Vec<f64>,
}

impl Triangle {
    fn new(m: usize) -> Self {
        Self {
            m,
            r: vec![0.0; m * m],
        }
    }

    /// Rotates `row` (length `m`, consumed) into the factor.
    fn add_row(&mut self, row: &mut [f64]) {
        // The common sizes with the loop bounds known at compile time (unrolled).
        match self.m {
            3 => rotate_in::<3>(&mut self.r, row),
            4 => rotate_in::<4>(&mut self.r, row),
            5 => rotate_in::<5>(&mut self.r, row),
            m => rotate_in_dyn(m, &mut self.r, row),
        }
    }

    fn merge(&mut self, other: &Triangle) {
        let m = self.m;
        let mut row = vec![0.0; m];
        for i in 0..m {
            row.copy_from_slice(&other.r[i * m..(i + 1) * m]);
            self.add_row(&mut row);
        }
    }
}

/// Givens rotations of `row` into the upper triangle `r` (row-major `M x M`).
fn rotate_in<const M: usize>(r: &mut [f64], row: &mut [f64]) {
    rotate_rows(M, &mut r[..M * M], &mut row[..M]);
}

/// [`rotate_in`] for any size.
fn rotate_in_dyn(m: usize, r: &mut [f64], row: &mut [f64]) {
    rotate_rows(m, r, row);
}

#[inline]
fn rotate_rows(m: usize, r: &mut [f64], row: &mut [f64]) {
    for j in 0..m {
        let b = row[j];
        if b == 0.0 {
            continue;
        }
        let a = r[j * m + j];
        // Not `hypot`: its overflow guard costs more than the whole rotation, and the entries
        // are bounded (columns scaled to magnitude <= 1, weights <= 1, a diagonal of at most
        // sqrt(rows)), far from overflow.
        let h = (a * a + b * b).sqrt();
        let (c, s) = (a / h, b / h);
        r[j * m + j] = h;
        for l in j + 1..m {
            let rj = r[j * m + l];
            let xl = row[l];
            r[j * m + l] = c * rj + s * xl;
            row[l] = c * xl - s * rj;
        }
    }
}

/// Rows per parallel chunk (fixed: the result must not depend on the thread count).
const CHUNK: usize = 8192;

/// Inverse of the leading `p x p` upper triangle of `r` (row-major `m x m`), row-major `p x p`.
fn invert_upper(r: &[f64], m: usize, p: usize) -> Result<Vec<f64>, FitError> {
    let mut inv = vec![0.0; p * p];
    // Columns are scaled to magnitude <= 1, so a diagonal this small relative to the largest
    // one means the column is (numerically) a combination of the earlier ones.
    let largest = (0..p).map(|j| r[j * m + j].abs()).fold(0.0, f64::max);
    for j in 0..p {
        let d = r[j * m + j].abs();
        if !d.is_finite() || d <= 1e-10 * largest {
            return Err(FitError::Singular(j));
        }
    }
    for col in 0..p {
        for i in (0..=col).rev() {
            let mut s = if i == col { 1.0 } else { 0.0 };
            for l in i + 1..=col {
                s -= r[i * m + l] * inv[l * p + col];
            }
            inv[i * p + col] = s / r[i * m + i];
        }
    }
    Ok(inv)
}

/// `R^-1 R^-T` from `R^-1` (row-major `p x p`).
fn gram_inverse(rinv: &[f64], p: usize) -> Vec<f64> {
    let mut out = vec![0.0; p * p];
    for i in 0..p {
        for j in 0..p {
            out[i * p + j] = (0..p).map(|l| rinv[i * p + l] * rinv[j * p + l]).sum();
        }
    }
    out
}

/// `a m a^T` for `p x p` row-major matrices.
fn sandwich(a: &[f64], meat: &[f64], p: usize) -> Vec<f64> {
    let mut am = vec![0.0; p * p];
    for i in 0..p {
        for j in 0..p {
            am[i * p + j] = (0..p).map(|l| a[i * p + l] * meat[l * p + j]).sum();
        }
    }
    let mut out = vec![0.0; p * p];
    for i in 0..p {
        for j in 0..p {
            out[i * p + j] = (0..p).map(|l| am[i * p + l] * a[j * p + l]).sum();
        }
    }
    out
}

/// `1.4826 * median(|v|)` (v is reordered).
fn mad_scale(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    for x in v.iter_mut() {
        *x = x.abs();
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
    1.482_6 * *m
}

/// Robust (Huber) least squares `y ~ X b` with a serial-correlation-robust covariance; see the
/// module docs. `design(k, x)` writes the `p` regressors of row `k`.
pub fn robust_fit<F>(
    y: &[f64],
    p: usize,
    design: F,
    opts: &RobustOptions,
) -> Result<RobustFit, FitError>
where
    F: Fn(usize, &mut [f64]) + Sync,
{
    robust_fit_from(y, p, design, opts, None)
}

/// [`robust_fit`] with the IRLS started from `start_weights` (one per row, e.g. the final
/// weights of a fit of a nearly identical model) instead of from OLS. The iteration converges
/// to the same fixed point, in fewer iterations when the start is close to it.
pub fn robust_fit_from<F>(
    y: &[f64],
    p: usize,
    design: F,
    opts: &RobustOptions,
    start_weights: Option<&[f64]>,
) -> Result<RobustFit, FitError>
where
    F: Fn(usize, &mut [f64]) + Sync,
{
    let n = y.len();
    if n <= p || p == 0 {
        return Err(FitError::TooFewRows {
            rows: n,
            unknowns: p,
        });
    }
    // Column scales (largest magnitude), and a finiteness check.
    let chunk_scales: Vec<(Vec<f64>, Option<usize>)> = (0..n.div_ceil(CHUNK))
        .into_par_iter()
        .map(|c| {
            let mut s = vec![0.0f64; p];
            let mut x = vec![0.0; p];
            for k in c * CHUNK..((c + 1) * CHUNK).min(n) {
                design(k, &mut x);
                if !y[k].is_finite() || x.iter().any(|v| !v.is_finite()) {
                    return (s, Some(k));
                }
                for (sj, xj) in s.iter_mut().zip(&x) {
                    *sj = sj.max(xj.abs());
                }
            }
            (s, None)
        })
        .collect();
    let mut scales = vec![0.0f64; p];
    for (s, bad) in chunk_scales {
        if let Some(k) = bad {
            return Err(FitError::NotFinite(k));
        }
        for (a, b) in scales.iter_mut().zip(&s) {
            *a = a.max(*b);
        }
    }
    let scales: Vec<f64> = scales
        .into_iter()
        .map(|s| if s > 0.0 { s } else { 1.0 })
        .collect();
    let scaled_row = |k: usize, x: &mut [f64]| {
        design(k, x);
        for (xj, s) in x.iter_mut().zip(&scales) {
            *xj /= s;
        }
    };

    let m = p + 1;
    let mut weights: Option<Vec<f64>> = match start_weights {
        Some(w) if opts.huber_c.is_finite() && w.len() == n => Some(w.to_vec()),
        _ => None,
    };
    let mut first = true;
    let mut coef_s = vec![0.0; p];
    let mut residual = vec![0.0; n];
    let mut iterations = 0;
    let mut converged = false;
    let mut bread = vec![0.0; p * p];
    let mut rinv = vec![0.0; p * p];
    let mut final_scale;
    loop {
        iterations += 1;
        let tri = (0..n.div_ceil(CHUNK))
            .into_par_iter()
            .map(|c| {
                let mut t = Triangle::new(m);
                let mut row = vec![0.0; m];
                for k in c * CHUNK..((c + 1) * CHUNK).min(n) {
                    let w = weights.as_ref().map_or(1.0, |w| w[k]);
                    if w == 0.0 {
                        continue;
                    }
                    let sw = w.sqrt();
                    scaled_row(k, &mut row[..p]);
                    row[p] = y[k];
                    for v in &mut row {
                        *v *= sw;
                    }
                    t.add_row(&mut row);
                }
                t
            })
            .collect::<Vec<_>>();
        let mut r = Triangle::new(m);
        for t in &tri {
            r.merge(t);
        }
        rinv = invert_upper(&r.r, m, p)?;
        let new: Vec<f64> = (0..p)
            .map(|i| (i..p).map(|l| rinv[i * p + l] * r.r[l * m + p]).sum())
            .collect();
        bread = gram_inverse(&rinv, p);
        residual
            .par_chunks_mut(CHUNK)
            .enumerate()
            .for_each(|(c, chunk)| {
                let mut x = vec![0.0; p];
                for (i, e) in chunk.iter_mut().enumerate() {
                    let k = c * CHUNK + i;
                    scaled_row(k, &mut x);
                    *e = y[k] - x.iter().zip(&new).map(|(a, b)| a * b).sum::<f64>();
                }
            });
        let mut abs = residual.clone();
        let scale = mad_scale(&mut abs);
        final_scale = scale;
        // Convergence in units of the coefficient's iid standard error.
        let s2 = (r.r[p * m + p].powi(2) / (n - p) as f64).max(f64::MIN_POSITIVE);
        let moved = (0..p).all(|j| {
            let se = (s2 * bread[j * p + j]).sqrt();
            (new[j] - coef_s[j]).abs() <= 1e-3 * se
        });
        let was_first = first;
        first = false;
        coef_s = new;
        if !opts.huber_c.is_finite() || scale == 0.0 || (!was_first && moved) {
            converged = true;
            break;
        }
        if iterations >= opts.max_iter {
            break;
        }
        let cs = opts.huber_c * scale;
        weights = Some(
            residual
                .par_iter()
                .map(|e| if e.abs() <= cs { 1.0 } else { cs / e.abs() })
                .collect(),
        );
    }
    let w_at = |k: usize| weights.as_ref().map_or(1.0, |w| w[k]);
    let downweighted = (0..n).filter(|&k| w_at(k) < 1.0).count();

    // iid covariance: s^2 (X^T W X)^-1 with the weighted residual variance.
    let wss: f64 = (0..n).map(|k| w_at(k) * residual[k] * residual[k]).sum();
    let s2 = wss / (n - p) as f64;
    let cov_iid_s: Vec<f64> = bread.iter().map(|b| b * s2).collect();

    // Block sums of the scores (row-major, block by block), then their Bartlett long-run
    // covariance.
    let block = opts.block_rows.max(1);
    let mut sums = vec![0.0; n.div_ceil(block) * p];
    sums.par_chunks_mut(SCORE_BLOCKS_PER_TASK * p)
        .enumerate()
        .for_each(|(task, part)| {
            let mut x = vec![0.0; p];
            for (i, s) in part.chunks_mut(p).enumerate() {
                let b = task * SCORE_BLOCKS_PER_TASK + i;
                for k in b * block..((b + 1) * block).min(n) {
                    scaled_row(k, &mut x);
                    let g = w_at(k) * residual[k];
                    for j in 0..p {
                        s[j] += x[j] * g;
                    }
                }
                // Whitened: R^-T s (R^-1 is upper triangular).
                for i in (0..p).rev() {
                    s[i] = (0..=i).map(|l| rinv[l * p + i] * s[l]).sum();
                }
            }
        });
    let meat = bartlett_meat(&sums, p, opts.lags);
    // Small-sample correction n/(n-p), as for the iid formula.
    let dof = n as f64 / (n - p) as f64;
    let cov_s: Vec<f64> = sandwich(&rinv, &meat, p)
        .into_iter()
        .map(|c| c * dof)
        .collect();

    let unscale = |c: &[f64]| -> Vec<f64> {
        let mut out = vec![0.0; p * p];
        for i in 0..p {
            for j in 0..p {
                out[i * p + j] = c[i * p + j] / (scales[i] * scales[j]);
            }
        }
        out
    };
    let residual_rms = (residual.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt();
    let bread_unscaled = unscale(&bread);
    let weights = weights.unwrap_or_else(|| vec![1.0; n]);
    Ok(RobustFit {
        residuals: residual,
        weights,
        bread: bread_unscaled,
        coef: coef_s.iter().zip(&scales).map(|(c, s)| c / s).collect(),
        cov: unscale(&cov_s),
        cov_iid: unscale(&cov_iid_s),
        residual_rms,
        scale: final_scale,
        downweighted,
        iterations,
        converged,
    })
}

#[cfg(test)]
mod tests {
    use nalgebra::{DMatrix, DVector};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn ols() -> RobustOptions {
        RobustOptions {
            huber_c: f64::INFINITY,
            ..RobustOptions::default()
        }
    }

    #[test]
    fn ols_matches_a_dense_qr_on_badly_scaled_columns() {
        // Columns like the delay fit: 1, seconds since start, accumulated degrees, deg/s.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = 3000;
        let rows: Vec<[f64; 4]> = (0..n)
            .map(|k| {
                let t = k as f64 * 0.005;
                let rate = if t < 2.0 {
                    0.0
                } else {
                    60.0 + rng.random::<f64>()
                };
                [1.0, t, 60.0 * (t - 2.0).max(0.0), rate]
            })
            .collect();
        let y: Vec<f64> = rows
            .iter()
            .map(|r| 0.3 + 1e-4 * r[1] - 2e-6 * r[2] + 1e-3 * r[3] + 1e-3 * rng.random::<f64>())
            .collect();
        let fit = robust_fit(&y, 4, |k, x| x.copy_from_slice(&rows[k]), &ols()).unwrap();
        // Slow oracle: nalgebra's dense Householder QR least squares.
        let a = DMatrix::from_fn(n, 4, |i, j| rows[i][j]);
        let b = DVector::from_vec(y.clone());
        let want = a.clone().svd(true, true).solve(&b, 1e-300).unwrap();
        for j in 0..4 {
            let rel = (fit.coef[j] - want[j]).abs() / want[j].abs();
            assert!(rel < 1e-9, "coef {j}: {} vs {}", fit.coef[j], want[j]);
        }
        // iid covariance s^2 (A^T A)^-1.
        let resid = &b - &a * &want;
        let s2 = resid.norm_squared() / (n - 4) as f64;
        let cov = (a.transpose() * &a).try_inverse().unwrap() * s2;
        for j in 0..4 {
            let rel = (fit.cov_iid[j * 4 + j] - cov[(j, j)]).abs() / cov[(j, j)];
            assert!(
                rel < 1e-6,
                "var {j}: {} vs {}",
                fit.cov_iid[j * 4 + j],
                cov[(j, j)]
            );
        }
    }

    #[test]
    fn huber_ignores_gross_outliers_that_bend_ols() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let n = 2000;
        let xs: Vec<f64> = (0..n).map(|k| k as f64 / n as f64).collect();
        let mut y: Vec<f64> = xs
            .iter()
            .map(|x| 1.0 + 2.0 * x + 0.01 * (rng.random::<f64>() - 0.5) * 12f64.sqrt())
            .collect();
        for k in (0..n).step_by(50) {
            y[k] += 5.0;
        }
        let design = |k: usize, x: &mut [f64]| {
            x[0] = 1.0;
            x[1] = xs[k];
        };
        let plain = robust_fit(&y, 2, design, &ols()).unwrap();
        let robust = robust_fit(&y, 2, design, &RobustOptions::default()).unwrap();
        assert!((plain.coef[0] - 1.0).abs() > 0.05, "{:?}", plain.coef);
        // 2 % outliers at 500 sigma: Huber's bias is of order c s * 2 % = 3e-4.
        assert!((robust.coef[0] - 1.0).abs() < 1e-3, "{:?}", robust.coef);
        assert!((robust.coef[1] - 2.0).abs() < 2e-3, "{:?}", robust.coef);
        assert!(robust.converged);
        assert!(robust.downweighted >= n / 50);
    }

    #[test]
    fn sandwich_error_covers_ar1_noise_where_the_iid_error_does_not() {
        // y = a + b t + AR(1) noise with phi = 0.99 (correlation time 100 rows). The true
        // variance of the mean is ~ (1+phi)/(1-phi) = 199 times the iid one. Over 40 seeds
        // the sandwich z-scores must have a spread near 1; the iid ones near 14.
        let n = 20_000;
        let opts = RobustOptions {
            huber_c: f64::INFINITY,
            block_rows: 200,
            lags: 10,
            ..RobustOptions::default()
        };
        let mut z_hac = Vec::new();
        let mut z_iid = Vec::new();
        for seed in 0..40 {
            let mut rng = ChaCha8Rng::seed_from_u64(100 + seed);
            let mut e = 0.0;
            let y: Vec<f64> = (0..n)
                .map(|_| {
                    e = 0.99 * e + (rng.random::<f64>() - 0.5);
                    e
                })
                .collect();
            let fit = robust_fit(
                &y,
                2,
                |k, x| {
                    x[0] = 1.0;
                    x[1] = k as f64;
                },
                &opts,
            )
            .unwrap();
            z_hac.push(fit.coef[0] / fit.std_err(0));
            z_iid.push(fit.coef[0] / fit.std_err_iid(0));
        }
        let rms = |v: &[f64]| (v.iter().map(|z| z * z).sum::<f64>() / v.len() as f64).sqrt();
        // 40 seeds: the rms of standard normals has a 1-sigma spread of ~11 %; Bartlett with
        // 2000-row reach slightly underestimates a 100-row correlation (bias ~ 5 %).
        let (h, i) = (rms(&z_hac), rms(&z_iid));
        assert!((0.7..1.4).contains(&h), "sandwich z rms {h}");
        assert!(i > 5.0, "iid z rms {i}");
    }

    #[test]
    fn the_sandwich_of_nearly_collinear_columns_is_that_of_an_equivalent_design() {
        // Columns t and t + eps t^2 (condition ~ 1e8) against the well-conditioned t, eps t^2
        // of the same model: beta_a = T^-1 beta_b, so cov_a = T^-1 cov_b T^-T. The whitened
        // sandwich keeps to the rounding times the condition (1e-8; it measured 3e-11); the
        // plain `B M B` product, which loses the square of the condition, missed by 1e-5.
        let n: usize = 20_000;
        let eps = 1e-4;
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut e = 0.0;
        let y: Vec<f64> = (0..n)
            .map(|k| {
                e = 0.95 * e + (rng.random::<f64>() - 0.5);
                let t = k as f64 / n as f64;
                1.0 + 2.0 * t + 3.0 * (t + eps * t * t) + e
            })
            .collect();
        let opts = RobustOptions {
            huber_c: f64::INFINITY,
            block_rows: 1,
            lags: 100,
            ..RobustOptions::default()
        };
        let t = |k: usize| k as f64 / n as f64;
        let a = robust_fit(
            &y,
            3,
            |k, x| {
                x[0] = 1.0;
                x[1] = t(k);
                x[2] = t(k) + eps * t(k) * t(k);
            },
            &opts,
        )
        .unwrap();
        let b = robust_fit(
            &y,
            3,
            |k, x| {
                x[0] = 1.0;
                x[1] = t(k);
                x[2] = eps * t(k) * t(k);
            },
            &opts,
        )
        .unwrap();
        // T^-1 maps (a, b + c, c) back to (a, b, c): row 1 is (0, 1, -1).
        let cb = |i: usize, j: usize| b.cov[i * 3 + j];
        let var_b1 = cb(1, 1) + cb(2, 2) - 2.0 * cb(1, 2);
        let cov_b1_c = cb(1, 2) - cb(2, 2);
        let want = [(1, 1, var_b1), (2, 2, cb(2, 2)), (1, 2, cov_b1_c)];
        for (i, j, w) in want {
            let got = a.cov[i * 3 + j];
            assert!(
                (got - w).abs() <= 1e-8 * w.abs(),
                "cov[{i}][{j}] {got} vs {w}"
            );
        }
        let corr = a.cov[5] / (a.cov[4] * a.cov[8]).sqrt();
        assert!(corr.abs() <= 1.0, "correlation {corr}");
    }

    #[test]
    fn bad_inputs_are_errors_not_panics() {
        let y = vec![1.0, 2.0, f64::NAN, 4.0];
        let e = robust_fit(&y, 1, |_, x| x[0] = 1.0, &ols()).unwrap_err();
        assert_eq!(e, FitError::NotFinite(2));
        let y = vec![1.0, 2.0, 3.0];
        let e = robust_fit(&y, 2, |_, x| x.fill(1.0), &ols()).unwrap_err();
        assert!(matches!(e, FitError::Singular(_)), "{e}");
        let e = robust_fit(&y[..1], 2, |_, x| x.fill(1.0), &ols()).unwrap_err();
        assert!(matches!(e, FitError::TooFewRows { .. }));
    }
}
