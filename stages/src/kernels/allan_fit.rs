//! Five-term Allan-variance model fit (methods.md section 7, pitfalls in section 12).
//!
//! Model: `sigma^2(tau) = A_-2 tau^-2 + A_-1 tau^-1 + A_0 + A_1 tau + A_2 tau^2`, fitted to
//! measured overlapping Allan variances.
//!
//! # Method
//! * **NNLS, exact.** Every non-empty subset of the allowed terms (at most 31) is solved as an
//!   unconstrained weighted least-squares problem by Householder QR on the weighted,
//!   column-normalised design (never normal equations in raw tau powers). The feasible solution
//!   (all coefficients `>= 0`) with the smallest weighted SSE is the NNLS optimum: the NNLS
//!   solution is the unconstrained solution on its own support, and every feasible subset
//!   solution is a feasible point, so nothing smaller exists.
//! * **Model-based weights, iterated** (pitfall 3). `w_i = 1 / (V_i + (f A_-2 tau_i^-2)^2)` where
//!   `V_i` is the variance of the overlapping Allan estimate at `tau_i` computed from the *current
//!   model* (not the measured value) through the spectral formula below. The first pass uses the
//!   Lv et al. weights `(N/m - 1)/sigma_hat^4`; the iteration (re-weight, re-solve) runs until the
//!   coefficients and the floor change by less than `tol` (relative). The fixed point solves the
//!   quasi-likelihood equation `sum (y_i - mu_i) x_i / Var_i(mu) = 0`, which is unbiased.
//! * **Statistical variance of the Allan estimates.** For a Gaussian stationary rate series with
//!   two-sided PSD `S(f)` (f in cycles/sample) and the overlapping Allan filter
//!   `|G_m(f)|^2 = 2 sin^4(pi f m) / (m^2 sin^2(pi f))`,
//!   `Cov(s_i, s_j) ~ 2 min(M_i, M_j)/(M_i M_j) * int_{-1/2}^{1/2} S^2 |G_i|^2 |G_j|^2 df`,
//!   `M = N - 2m + 1` (Isserlis plus Parseval; only `|G|` enters, the filter phase cancels in
//!   `|S G_i G_j^*|^2`). `S` is the sum of the discrete PSD shapes of the four stochastic terms
//!   (white PM `4 sin^2(pi f)`, white FM constant, flicker FM `1/|2 sin(pi f)|`, random-walk FM
//!   `1/(4 sin^2(pi f))`), each scaled so its Allan variance is the `A_j tau^j` term (white PM and
//!   white FM analytically exact, flicker and random walk calibrated numerically at the geometric
//!   mid m of the fitted points). The rate ramp is deterministic and adds no variance. The
//!   integral uses a midpoint rule with at least 64 points per period of `sin^4(pi f m_max)`.
//! * **Quantisation model-error floor** (pitfall 2, `Floor::Auto`). Let `D` be the points where
//!   the quantisation term is at least half of the model. If `|D| >= 3` and their statistical
//!   misfit `chi2_D = sum_D r_i^2 / V_i` exceeds `|D| + 3 sqrt(2 |D|)` (white counter noise would
//!   not do that), then `f^2 = sum_D (r_i^2 - V_i) / (A_-2 tau_i^-2)^2 / (|D| - 1)` (one degree of
//!   freedom spent on `A_-2`), else `f = 0`. Each point of `D` then carries the model-error
//!   variance `max((f A_-2 tau_i^-2)^2, 10 (r_i^2 - V_i))`: a single strongly departing point
//!   (the counter's deterministic pattern is concentrated at a few small taus) is deweighted by
//!   its own misfit instead of dragging `A_-2` (a 1 % error in `A_-2` moves `N` by several % when
//!   quantisation dominates to ~600 s). Everything is re-estimated every iteration, jointly with
//!   the weights, so those points still pin down `Q` but cannot bend `A_-1`. The gate keeps the
//!   white-counter case floor-free (`f = 0` in all white Monte Carlo runs).
//! * **The floor of the errors and the quality.** The weights' variances are guarded (below),
//!   which can hide a counter's pattern from the floor's gate: on a 5 h rate-biased record
//!   with Q held, departures of 4 to 8 % at 64-256 s are under 2 guarded sigmas but 2 to 4
//!   honest ones. The covariance behind the errors and the quality therefore takes the floor
//!   the same gate gives on the honest variances, its `f` solving
//!   `sum_D r_i^2 / (V_i + f^2 q_i^2) = |D| - p` (Paule-Mandel; `p = 1` when `A_-2` is
//!   estimated), which spends one of the quality's degrees of freedom. The weights keep their
//!   own floor, so the estimate does not change, except where the significance gate, which
//!   reads these errors, now drops a term it kept (no N of the 5 h studies moved). On 48
//!   five-hour rate-biased records at random biases N's sigma is 7.0 % for a scatter of
//!   7.1 %, and no fit is poor; before, a third were, and their Birge widening made the mean
//!   sigma 11 %.
//! * **Significance gate** (`FitOptions::min_z_extra`, default 2): B, K, R terms below 2 sandwich
//!   sigmas are dropped and the fit redone; a truly absent term otherwise biases `N` low through
//!   the non-negativity clamp. `min_z_extra = 0` is the plain exact NNLS.
//! * **Weight guard**: the variance used for a weight is never below `2 mu^2 / (4 N / m)`, so a
//!   deterministic ramp (no variance) cannot take infinite weight and collapse the iteration.
//! * **Uncertainty: sandwich.** With `B = (X^T W X)^-1 X^T W` of the final active set,
//!   `Cov(a) = B (C + diag((f A_-2 tau_i^-2)^2)) B^T`, where `C` is the full correlated covariance
//!   of the measured Allan variances under the fitted model (formula above). For an allowed term
//!   that the NNLS clamped to 0, `free_var` holds the sandwich variance it would have if it were
//!   freed (active set plus that term), used to report a one-sided bound.

#![allow(clippy::trivially_copy_pass_by_ref)]

use std::fmt;
use std::sync::{Arc, Mutex, PoisonError};

use nalgebra::{DMatrix, DVector};

use crate::kernels::fit_quality::{FitQuality, chi2_sf, generalised_chi2};

/// Exponents of tau for the five model terms `A_-2 .. A_2`.
pub const POWERS: [i32; 5] = [-2, -1, 0, 1, 2];

/// Weighting scheme of the fit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Weighting {
    /// Iterated model-based inverse variance (spectral EDF) weights. The default.
    #[default]
    ModelEdf,
    /// DIAGNOSTIC ONLY: unweighted OLS (as `XinLiGH/GyroAllan` `nihe.m`). Known to be badly biased
    /// when quantisation dominates (methods.md 7). The covariance is still the honest sandwich.
    Unweighted,
}

/// Quantisation model-error floor: extra variance `(f A_-2 tau^-2)^2` per point.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum Floor {
    /// Estimate `f` from the misfit of the quantisation-dominated points (see module docs).
    #[default]
    Auto,
    /// Use this fraction `f` (e.g. `0.2` for a 20 % deterministic departure).
    Fixed(f64),
    /// No floor.
    Off,
}

/// Options of [`fit_allan`].
#[derive(Clone, Debug, PartialEq)]
pub struct FitOptions {
    /// Which of `A_-2, A_-1, A_0, A_1, A_2` may be non-zero.
    pub terms: [bool; 5],
    /// Smallest tau used (s). Default 0.
    pub tau_min: f64,
    /// Largest tau used (s). `None` (default): `n_samples * tau0 / 10`.
    pub tau_max: Option<f64>,
    pub weighting: Weighting,
    pub quantisation_floor: Floor,
    /// Cap on re-weighting iterations (default 100).
    pub max_iterations: usize,
    /// Relative convergence tolerance on coefficients and floor (default 1e-9).
    pub tol: f64,
    /// Significance gate for B, K, R (`A_0, A_1, A_2`): after the NNLS fit, an active one of
    /// these whose coefficient is below `min_z_extra` sandwich sigmas is dropped (reported as
    /// `pruned`, with a one-sided bound) and the fit is redone. Default 2. `0.0` gives the plain
    /// exact NNLS. Without the gate a term that is truly 0 is clamped half the time and positive
    /// the other half, which biases `A_-1` low (about -4 % for white noise, 5 h at 1 s).
    pub min_z_extra: f64,
    /// Coefficients held at a known value instead of fitted (fit units), e.g. `A_-2 = w^2 / 4`
    /// for a pulse counter of weight `w` (quantisation `Q = w / sqrt(12)`). A fixed term enters
    /// the model, the weights and the floor like a fitted one but is not estimated: it has no
    /// variance and spends no degree of freedom.
    pub fixed: [Option<f64>; 5],
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            terms: [true; 5],
            tau_min: 0.0,
            tau_max: None,
            weighting: Weighting::ModelEdf,
            quantisation_floor: Floor::Auto,
            max_iterations: 100,
            tol: 1e-9,
            min_z_extra: 2.0,
            fixed: [None; 5],
        }
    }
}

/// Result of [`fit_allan`]. Units: the caller's rate unit squared times `s^j` for `A_j`.
#[derive(Clone, Debug, PartialEq)]
pub struct AllanFit {
    /// `A_-2, A_-1, A_0, A_1, A_2`, all `>= 0`.
    pub coeffs: [f64; 5],
    /// Sandwich covariance of the coefficients; rows/columns of inactive terms are 0.
    pub cov: [[f64; 5]; 5],
    /// Terms with a non-zero coefficient in the selected subset.
    pub active: [bool; 5],
    /// Terms that were allowed (copy of `FitOptions::terms`).
    pub allowed: [bool; 5],
    /// Allowed terms dropped by the significance gate (`FitOptions::min_z_extra`).
    pub pruned: [bool; 5],
    /// For allowed terms clamped at 0: the variance the coefficient would have if freed
    /// (sandwich on the active set plus that term). 0 for active or disallowed terms.
    pub free_var: [f64; 5],
    /// `sum w_i r_i^2` with the final weights (floor included).
    pub chi2: f64,
    /// `n_points - number of active terms`.
    pub dof: usize,
    pub iterations: usize,
    pub converged: bool,
    /// Pooled quantisation floor fraction `f` (see module docs; with `Floor::Auto` single points
    /// of the quantisation-dominated set may carry more, their own excess misfit).
    pub floor: f64,
    /// Pooled floor fraction of the errors' covariance and the quality: the Auto floor's gate
    /// on the honest (unguarded) variances (see module docs). When it is above `floor` it was
    /// estimated from the residuals and spent one of the quality's degrees of freedom.
    pub error_floor: f64,
    /// Number of Allan points inside the tau range.
    pub n_points: usize,
    /// Tau range actually used (smallest, largest fitted tau).
    pub tau_used: (f64, f64),
    pub weighting: Weighting,
    /// Generalised chi-square of the fitted points under their modelled covariance, its
    /// degrees of freedom and p-value ([`crate::kernels::fit_quality`]); `None` if that
    /// covariance could not be factorised.
    pub quality: Option<FitQuality>,
}

/// Errors of [`fit_allan`].
#[derive(Clone, Debug, PartialEq)]
pub enum FitError {
    LengthMismatch {
        taus: usize,
        ms: usize,
        avar: usize,
    },
    NonFinite {
        what: &'static str,
        index: usize,
    },
    InvalidInput(String),
    NoTermsAllowed,
    TooFewPoints {
        in_range: usize,
        needed: usize,
        tau_min: f64,
        tau_max: f64,
    },
    AllSubsetsInfeasible,
}

impl fmt::Display for FitError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::LengthMismatch { taus, ms, avar } => write!(
                f,
                "allan fit: input lengths differ (taus {taus}, ms {ms}, avar {avar})"
            ),
            Self::NonFinite { what, index } => {
                write!(
                    f,
                    "allan fit: non-finite or invalid {what} at index {index}"
                )
            }
            Self::InvalidInput(s) => write!(f, "allan fit: invalid input: {s}"),
            Self::NoTermsAllowed => write!(f, "allan fit: no model term allowed"),
            Self::TooFewPoints {
                in_range,
                needed,
                tau_min,
                tau_max,
            } => write!(
                f,
                "allan fit: too few Allan points in tau range [{tau_min}, {tau_max}] s: \
                 {in_range} found, at least {needed} needed"
            ),
            Self::AllSubsetsInfeasible => write!(
                f,
                "allan fit: no subset of the allowed terms gives non-negative coefficients"
            ),
        }
    }
}

impl std::error::Error for FitError {}

/// Model Allan variance at `tau`.
pub fn model_avar(coeffs: &[f64; 5], tau: f64) -> f64 {
    coeffs
        .iter()
        .zip(POWERS)
        .map(|(&a, p)| if a == 0.0 { 0.0 } else { a * tau.powi(p) })
        .sum()
}

/// Converted noise figures, rate in deg/h, tau in s (methods.md 7).
///
/// Errors are 1-sigma by the delta method, `err = c sigma_A / (2 sqrt(A))` for `X = c sqrt(A)`,
/// capped at `c sqrt(sigma_A)` (the value at `A = sigma_A`), which takes over when
/// `A < sigma_A / 4` where the linearisation of the square root fails. For an allowed term
/// clamped at 0 the value is 0 and the error is the one-sided 1-sigma bound
/// `c sqrt(sigma_free)` with `sigma_free^2 = free_var`. Disallowed terms: value 0, error NaN
/// (not estimated).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NoiseTerms {
    /// Quantisation noise, arcsec.
    pub q: f64,
    /// Angle random walk, deg/sqrt(h).
    pub n: f64,
    /// Bias instability, deg/h.
    pub b: f64,
    /// Rate random walk, deg/h/sqrt(h).
    pub k: f64,
    /// Rate ramp, deg/h^2.
    pub r: f64,
    pub q_err: f64,
    pub n_err: f64,
    pub b_err: f64,
    pub k_err: f64,
    pub r_err: f64,
}

/// Factors `c` in `X = c sqrt(A_j)` for Q, N, B, K, R.
const CONV: [f64; 5] = [
    0.577_350_269_189_625_8, // 1/sqrt(3)
    1.0 / 60.0,
    1.0 / 0.6643,
    103.923_048_454_132_64, // 60 sqrt(3)
    5_091.168_824_543_142,  // 3600 sqrt(2)
];

/// Convert a fit to noise figures. `to_deg_per_h` is the factor from the caller's rate unit to
/// deg/h (1.0 if the Allan variances were computed from a rate in deg/h).
pub fn noise_terms(fit: &AllanFit, to_deg_per_h: f64) -> NoiseTerms {
    let s2 = to_deg_per_h * to_deg_per_h;
    let mut val = [0.0; 5];
    let mut err = [f64::NAN; 5];
    for j in 0..5 {
        let c = CONV[j];
        if !fit.allowed[j] {
            continue;
        }
        if fit.active[j] {
            let a = fit.coeffs[j] * s2;
            let sa = fit.cov[j][j].max(0.0).sqrt() * s2;
            val[j] = c * a.sqrt();
            let delta = if a > 0.0 {
                c * sa / (2.0 * a.sqrt())
            } else {
                f64::INFINITY
            };
            err[j] = delta.min(c * sa.sqrt());
        } else {
            let sa = fit.free_var[j].max(0.0).sqrt() * s2;
            err[j] = c * sa.sqrt();
        }
    }
    NoiseTerms {
        q: val[0],
        n: val[1],
        b: val[2],
        k: val[3],
        r: val[4],
        q_err: err[0],
        n_err: err[1],
        b_err: err[2],
        k_err: err[3],
        r_err: err[4],
    }
}

// ------------------------------------------------------------------------------------------
// NNLS by subset enumeration
// ------------------------------------------------------------------------------------------

/// Result of one NNLS solve.
#[derive(Clone, Copy, Debug)]
pub(crate) struct NnlsSolution {
    pub coeffs: [f64; 5],
    pub active: [bool; 5],
    pub wsse: f64,
}

fn mask_terms(mask: usize) -> ([bool; 5], usize) {
    let mut t = [false; 5];
    let mut k = 0;
    for (j, tj) in t.iter_mut().enumerate() {
        if mask & (1 << j) != 0 {
            *tj = true;
            k += 1;
        }
    }
    (t, k)
}

/// Weighted, column-normalised design for the given terms: returns (A, column norms, columns).
fn weighted_design(
    taus: &[f64],
    sw: &[f64],
    terms: &[bool; 5],
) -> Option<(DMatrix<f64>, Vec<f64>, Vec<usize>)> {
    let cols: Vec<usize> = (0..5).filter(|&j| terms[j]).collect();
    let n = taus.len();
    let mut a = DMatrix::<f64>::zeros(n, cols.len());
    let mut norms = Vec::with_capacity(cols.len());
    for (c, &j) in cols.iter().enumerate() {
        let mut s = 0.0;
        for i in 0..n {
            let v = sw[i] * taus[i].powi(POWERS[j]);
            a[(i, c)] = v;
            s += v * v;
        }
        let nrm = s.sqrt();
        if !(nrm > 0.0 && nrm.is_finite()) {
            return None;
        }
        for i in 0..n {
            a[(i, c)] /= nrm;
        }
        norms.push(nrm);
    }
    Some((a, norms, cols))
}

/// Thin QR `A = Q R`; `None` if numerically rank deficient.
fn thin_qr(a: DMatrix<f64>) -> Option<(DMatrix<f64>, DMatrix<f64>)> {
    let qr = a.qr();
    let r = qr.r();
    let q = qr.q();
    let dmax = (0..r.ncols()).map(|k| r[(k, k)].abs()).fold(0.0, f64::max);
    if (0..r.ncols()).any(|k| r[(k, k)].abs() <= 1e-13 * dmax) {
        return None;
    }
    Some((q, r))
}

/// Exact NNLS for fixed weights by enumerating the non-empty subsets of `allowed`.
pub(crate) fn nnls_subsets(
    taus: &[f64],
    y: &[f64],
    w: &[f64],
    allowed: &[bool; 5],
) -> Option<NnlsSolution> {
    let n = taus.len();
    let sw: Vec<f64> = w.iter().map(|v| v.sqrt()).collect();
    let b = DVector::from_iterator(n, (0..n).map(|i| sw[i] * y[i]));
    let mut best: Option<NnlsSolution> = None;
    for mask in 1usize..32 {
        let (terms, k) = mask_terms(mask);
        if (0..5).any(|j| terms[j] && !allowed[j]) || k > n {
            continue;
        }
        let Some((a, norms, cols)) = weighted_design(taus, &sw, &terms) else {
            continue;
        };
        let Some((q, r)) = thin_qr(a) else {
            continue;
        };
        let qtb = q.transpose() * &b;
        let Some(z) = r.solve_upper_triangular(&qtb) else {
            continue;
        };
        let mut coeffs = [0.0; 5];
        let mut feasible = true;
        for (c, &j) in cols.iter().enumerate() {
            let v = z[c] / norms[c];
            if v.is_nan() || v < 0.0 || !v.is_finite() {
                feasible = false;
                break;
            }
            coeffs[j] = v;
        }
        if !feasible {
            continue;
        }
        let wsse: f64 = (0..n)
            .map(|i| {
                let r = y[i] - model_avar(&coeffs, taus[i]);
                w[i] * r * r
            })
            .sum();
        let active = std::array::from_fn(|j| coeffs[j] > 0.0);
        let better = match &best {
            None => true,
            Some(bst) => {
                let nk = active.iter().filter(|&&t| t).count();
                let bk = bst.active.iter().filter(|&&t| t).count();
                let scale = bst.wsse.abs().max(f64::MIN_POSITIVE);
                wsse < bst.wsse - 1e-12 * scale || (wsse <= bst.wsse + 1e-12 * scale && nk < bk)
            }
        };
        if better {
            best = Some(NnlsSolution {
                coeffs,
                active,
                wsse,
            });
        }
    }
    best
}

/// The solution with every free term at zero.
const NONE_FREE: NnlsSolution = NnlsSolution {
    coeffs: [0.0; 5],
    active: [false; 5],
    wsse: 0.0,
};

/// NNLS of the free terms with the `fixed` ones held at their values: the fixed part of the
/// model is moved to the left-hand side, solved for the rest, and put back (marked active).
fn solve_with_fixed(
    taus: &[f64],
    y: &[f64],
    w: &[f64],
    allowed: &[bool; 5],
    fixed: &[Option<f64>; 5],
) -> Option<NnlsSolution> {
    if fixed.iter().all(Option::is_none) {
        return nnls_subsets(taus, y, w, allowed);
    }
    let known: [f64; 5] = std::array::from_fn(|j| fixed[j].unwrap_or(0.0));
    let free: [bool; 5] = std::array::from_fn(|j| allowed[j] && fixed[j].is_none());
    let mut sol = if free.iter().any(|&f| f) {
        let y_free: Vec<f64> = taus
            .iter()
            .zip(y)
            .map(|(&t, &v)| v - model_avar(&known, t))
            .collect();
        // Every free subset may go negative (the fixed part alone over-explains the data):
        // then the free terms are all zero.
        nnls_subsets(taus, &y_free, w, &free).unwrap_or(NONE_FREE)
    } else {
        NONE_FREE
    };
    for (j, f) in fixed.iter().enumerate() {
        if let Some(v) = *f {
            sol.coeffs[j] = v;
            sol.active[j] = v > 0.0;
        }
    }
    sol.wsse = (0..taus.len())
        .map(|i| {
            let r = y[i] - model_avar(&sol.coeffs, taus[i]);
            w[i] * r * r
        })
        .sum();
    Some(sol)
}

/// The terms a fit estimates: active and not fixed.
fn estimated(active: &[bool; 5], fixed: &[Option<f64>; 5]) -> [bool; 5] {
    std::array::from_fn(|j| active[j] && fixed[j].is_none())
}

/// Linear map `B = (X^T W X)^-1 X^T W` (k x n) of the subset `terms` (raw, un-normalised units).
fn estimator_map(taus: &[f64], w: &[f64], terms: &[bool; 5]) -> Option<(DMatrix<f64>, Vec<usize>)> {
    let sw: Vec<f64> = w.iter().map(|v| v.sqrt()).collect();
    let (a, norms, cols) = weighted_design(taus, &sw, terms)?;
    let (q, r) = thin_qr(a)?;
    let mut bm = r.solve_upper_triangular(&q.transpose())?;
    for c in 0..cols.len() {
        for i in 0..taus.len() {
            bm[(c, i)] *= sw[i] / norms[c];
        }
    }
    Some((bm, cols))
}

// ------------------------------------------------------------------------------------------
// Spectral covariance of overlapping Allan estimates
// ------------------------------------------------------------------------------------------

/// Spectral model of the covariance of overlapping Allan variance estimates.
pub(crate) struct SpectralCov {
    /// Grid spacing (cycles/sample) of the midpoint grid on (0, 1/2).
    df: f64,
    /// Unit-coefficient PSD shapes of the terms `A_-2 .. A_1` on the grid.
    shapes: [Vec<f64>; 4],
    /// `|G_m|^2` per point on the grid.
    g2: Vec<Vec<f64>>,
    /// Number of terms of each overlapping estimate, N - 2m + 1.
    mcount: Vec<f64>,
    /// Upper bound on the EDF used for weights, 4 N / m (see `point_vars`).
    edf_cap: Vec<f64>,
    /// `int S_j S_k |G_i|^4 df` over (-1/2, 1/2), per point, for the 4 stochastic terms.
    pdiag: Vec<[[f64; 4]; 4]>,
}

fn allan_filter2(sin_pf2: f64, f: f64, m: usize) -> f64 {
    let mf = m as f64;
    let s = (std::f64::consts::PI * f * mf).sin();
    let s2 = s * s;
    2.0 * s2 * s2 / (mf * mf * sin_pf2)
}

impl SpectralCov {
    pub(crate) fn new(ms: &[usize], n_samples: usize, tau0: f64) -> Self {
        let m_max = ms.iter().copied().max().unwrap_or(1);
        let kgrid = (64 * m_max).clamp(8192, 1 << 18);
        let df = 0.5 / kgrid as f64;
        let pi = std::f64::consts::PI;
        let freqs: Vec<f64> = (0..kgrid).map(|k| (k as f64 + 0.5) * df).collect();
        let sin2: Vec<f64> = freqs
            .iter()
            .map(|&f| {
                let s = (pi * f).sin();
                s * s
            })
            .collect();
        let g2: Vec<Vec<f64>> = ms
            .iter()
            .map(|&m| {
                freqs
                    .iter()
                    .zip(&sin2)
                    .map(|(&f, &s2)| allan_filter2(s2, f, m))
                    .collect()
            })
            .collect();
        // Shapes: white PM (A_-2 = 3 sigma_x^2, rate PSD 4 sin^2 sigma_x^2 / tau0^2),
        // white FM (A_-1 = S tau0), flicker FM and RW FM calibrated at m_ref.
        let s_wpm: Vec<f64> = sin2
            .iter()
            .map(|&s2| 4.0 * s2 / (3.0 * tau0 * tau0))
            .collect();
        let s_wfm: Vec<f64> = vec![1.0 / tau0; kgrid];
        let mut s_ffm: Vec<f64> = sin2.iter().map(|&s2| 1.0 / (2.0 * s2.sqrt())).collect();
        let mut s_rw: Vec<f64> = sin2.iter().map(|&s2| 1.0 / (4.0 * s2)).collect();
        let (lo, hi) = (ms.iter().copied().min().unwrap_or(1) as f64, m_max as f64);
        let m_ref = ((lo * hi).sqrt().round() as usize).max(1);
        let gref: Vec<f64> = freqs
            .iter()
            .zip(&sin2)
            .map(|(&f, &s2)| allan_filter2(s2, f, m_ref))
            .collect();
        let avar_of = |s: &[f64]| 2.0 * df * s.iter().zip(&gref).map(|(a, b)| a * b).sum::<f64>();
        let c_ffm = 1.0 / avar_of(&s_ffm);
        let c_rw = (m_ref as f64 * tau0) / avar_of(&s_rw);
        for v in &mut s_ffm {
            *v *= c_ffm;
        }
        for v in &mut s_rw {
            *v *= c_rw;
        }
        let shapes = [s_wpm, s_wfm, s_ffm, s_rw];
        let mcount: Vec<f64> = ms
            .iter()
            .map(|&m| (n_samples as f64 - 2.0 * m as f64 + 1.0).max(1.0))
            .collect();
        let pdiag = g2
            .iter()
            .map(|g| {
                let mut p = [[0.0; 4]; 4];
                for j in 0..4 {
                    for k in j..4 {
                        let v: f64 = (0..kgrid)
                            .map(|t| {
                                let gg = g[t] * g[t];
                                shapes[j][t] * shapes[k][t] * gg
                            })
                            .sum::<f64>()
                            * 2.0
                            * df;
                        p[j][k] = v;
                        p[k][j] = v;
                    }
                }
                p
            })
            .collect();
        let edf_cap = ms
            .iter()
            .map(|&m| 4.0 * n_samples as f64 / m as f64)
            .collect();
        Self {
            df,
            shapes,
            g2,
            mcount,
            edf_cap,
            pdiag,
        }
    }

    /// Variance of each point's Allan estimate under `coeffs`.
    pub(crate) fn var_diag(&self, coeffs: &[f64; 5]) -> Vec<f64> {
        self.pdiag
            .iter()
            .zip(&self.mcount)
            .map(|(p, &mc)| {
                let mut s = 0.0;
                for j in 0..4 {
                    for k in 0..4 {
                        s += coeffs[j] * coeffs[k] * p[j][k];
                    }
                }
                2.0 / mc * s
            })
            .collect()
    }

    /// Full covariance matrix of the Allan estimates under `coeffs`.
    pub(crate) fn cov_full(&self, coeffs: &[f64; 5]) -> DMatrix<f64> {
        let kgrid = self.shapes[0].len();
        let s2: Vec<f64> = (0..kgrid)
            .map(|t| {
                let s: f64 = (0..4).map(|j| coeffs[j] * self.shapes[j][t]).sum();
                s * s
            })
            .collect();
        let n = self.g2.len();
        let mut c = DMatrix::<f64>::zeros(n, n);
        for i in 0..n {
            let gi: Vec<f64> = self.g2[i].iter().zip(&s2).map(|(a, b)| a * b).collect();
            for l in i..n {
                let integral: f64 =
                    gi.iter().zip(&self.g2[l]).map(|(a, b)| a * b).sum::<f64>() * 2.0 * self.df;
                let (mi, ml) = (self.mcount[i], self.mcount[l]);
                let v = 2.0 * mi.min(ml) / (mi * ml) * integral;
                c[(i, l)] = v;
                c[(l, i)] = v;
            }
        }
        c
    }
}

// ------------------------------------------------------------------------------------------
// The fit
// ------------------------------------------------------------------------------------------

fn validate(
    taus: &[f64],
    ms: &[usize],
    avar: &[f64],
    n_samples: usize,
    tau0: f64,
    opts: &FitOptions,
) -> Result<(), FitError> {
    if taus.len() != ms.len() || taus.len() != avar.len() {
        return Err(FitError::LengthMismatch {
            taus: taus.len(),
            ms: ms.len(),
            avar: avar.len(),
        });
    }
    if !(tau0.is_finite() && tau0 > 0.0) {
        return Err(FitError::InvalidInput(format!(
            "tau0 must be finite and > 0, got {tau0}"
        )));
    }
    if n_samples < 3 {
        return Err(FitError::InvalidInput(format!(
            "n_samples must be >= 3, got {n_samples}"
        )));
    }
    if !opts.terms.iter().any(|&t| t) {
        return Err(FitError::NoTermsAllowed);
    }
    for (j, f) in opts.fixed.iter().enumerate() {
        if let Some(v) = *f
            && !(v.is_finite() && v >= 0.0)
        {
            return Err(FitError::InvalidInput(format!(
                "fixed coefficient A_{} must be finite and >= 0, got {v}",
                POWERS[j]
            )));
        }
    }
    if opts.min_z_extra.is_nan() || opts.min_z_extra < 0.0 {
        return Err(FitError::InvalidInput("min_z_extra must be >= 0".into()));
    }
    if opts.tau_min.is_nan() || opts.tau_max.is_some_and(f64::is_nan) {
        return Err(FitError::InvalidInput("tau range is NaN".into()));
    }
    if let Floor::Fixed(f) = opts.quantisation_floor
        && !(f.is_finite() && f >= 0.0)
    {
        return Err(FitError::InvalidInput(format!(
            "fixed floor fraction must be finite and >= 0, got {f}"
        )));
    }
    for i in 0..taus.len() {
        if !(taus[i].is_finite() && taus[i] > 0.0) {
            return Err(FitError::NonFinite {
                what: "tau",
                index: i,
            });
        }
        if !(avar[i].is_finite() && avar[i] >= 0.0) {
            return Err(FitError::NonFinite {
                what: "Allan variance",
                index: i,
            });
        }
        if ms[i] == 0 || 2 * ms[i] >= n_samples {
            return Err(FitError::InvalidInput(format!(
                "m[{i}] = {} out of range 1..{} for n_samples = {n_samples}",
                ms[i],
                n_samples.div_ceil(2)
            )));
        }
        let t = ms[i] as f64 * tau0;
        if (taus[i] - t).abs() > 1e-6 * t {
            return Err(FitError::InvalidInput(format!(
                "tau[{i}] = {} is not m*tau0 = {t}",
                taus[i]
            )));
        }
    }
    Ok(())
}

/// Inflation of a quantisation-dominated point's own excess misfit when the floor is active.
const FLOOR_KAPPA: f64 = 10.0;

/// Quantisation floor: pooled fraction `f` and the extra (model-error) variance of every point.
///
/// Auto rule (see module docs): pooled `f` from the quantisation-dominated set `D`, zero unless
/// their misfit is significant; when it is, each point of `D` gets at least its own excess
/// misfit `r_i^2 - V_i` as model-error variance (so one strongly departing point cannot drag
/// `A_-2`, and through it `A_-1`), and never less than `(f q_i)^2`.
fn floor_variances(
    mode: Floor,
    coeffs: &[f64; 5],
    taus: &[f64],
    y: &[f64],
    v: &[f64],
) -> (f64, Vec<f64>) {
    let n = taus.len();
    let q: Vec<f64> = taus.iter().map(|&t| coeffs[0] / (t * t)).collect();
    let fixed = |f: f64| (f, q.iter().map(|&qi| (f * qi).powi(2)).collect());
    match mode {
        Floor::Off => return fixed(0.0),
        Floor::Fixed(f) => return fixed(f),
        Floor::Auto => {}
    }
    if coeffs[0] <= 0.0 {
        return fixed(0.0);
    }
    let mut d = vec![];
    let mut chi2 = 0.0;
    let mut acc = 0.0;
    for i in 0..n {
        let mu = model_avar(coeffs, taus[i]);
        if q[i] >= 0.5 * mu && v[i] > 0.0 {
            let r = y[i] - mu;
            d.push(i);
            chi2 += r * r / v[i];
            acc += (r * r - v[i]) / (q[i] * q[i]);
        }
    }
    let nd = d.len() as f64;
    if d.len() < 3 || chi2 <= nd + 3.0 * (2.0 * nd).sqrt() {
        return fixed(0.0);
    }
    let f = (acc / (nd - 1.0)).max(0.0).sqrt();
    let (_, mut extra) = fixed(f);
    for &i in &d {
        let r = y[i] - model_avar(coeffs, taus[i]);
        extra[i] = extra[i].max(FLOOR_KAPPA * (r * r - v[i]));
    }
    (f, extra)
}

/// The Auto floor's pooled fraction `f` under the points' honest variances `v` (no EDF cap),
/// for the errors and the quality (see `fit_allan_cached`); 0 when its gate does not open.
/// When it opens, `f` makes the misfit of the quantisation-dominated set `D` its expectation,
/// `sum_D r_i^2 / (V_i + f^2 q_i^2) = |D| - p` (`p = 1` when `A_-2` is estimated; the
/// Paule-Mandel estimator of a between-point variance), solved by bisection: the moment
/// estimator `sum (r^2 - V) / q^2` is swamped by the long-tau points of `D`, whose variance is
/// large and whose `q` is small, and can come out negative beside a 4-sigma point at 64 s.
fn honest_floor(
    mode: Floor,
    coeffs: &[f64; 5],
    taus: &[f64],
    y: &[f64],
    v: &[f64],
    q_estimated: bool,
) -> f64 {
    match mode {
        Floor::Off => return 0.0,
        Floor::Fixed(f) => return f,
        Floor::Auto => {}
    }
    if coeffs[0] <= 0.0 {
        return 0.0;
    }
    let d: Vec<(f64, f64, f64)> = taus
        .iter()
        .enumerate()
        .filter_map(|(i, &t)| {
            let (mu, q) = (model_avar(coeffs, t), coeffs[0] / (t * t));
            (q >= 0.5 * mu && v[i] > 0.0).then(|| ((y[i] - mu).powi(2), v[i], q * q))
        })
        .collect();
    let free = d.len().saturating_sub(usize::from(q_estimated)) as f64;
    let nd = d.len() as f64;
    let misfit = |f2: f64| d.iter().map(|&(r2, v, q2)| r2 / (v + f2 * q2)).sum::<f64>();
    if d.len() < 2 || free < 1.0 || misfit(0.0) <= nd + 3.0 * (2.0 * nd).sqrt() {
        return 0.0;
    }
    // The misfit falls monotonically in f^2; at f = 1 (a departure the size of the
    // quantisation term) it is below any |D| for the departures a counter makes.
    let (mut lo, mut hi) = (0.0, 1.0);
    while misfit(hi) > free && hi < 1e6 {
        hi *= 4.0;
    }
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if misfit(mid) > free {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    (0.5 * (lo + hi)).sqrt()
}

/// Statistical variance of each point under the model, bounded below (see comment).
fn stat_vars(spec: &SpectralCov, coeffs: &[f64; 5], taus: &[f64], y: &[f64]) -> Vec<f64> {
    let v = spec.var_diag(coeffs);
    let ymax = y.iter().copied().fold(0.0, f64::max);
    v.iter()
        .enumerate()
        .map(|(i, &vi)| {
            // Never trust a point beyond EDF 4N/m (above every noise type's EDF): otherwise a
            // deterministic (ramp) or vanishing model part gets infinite weight.
            let mu = model_avar(coeffs, taus[i]);
            let lo = (2.0 * mu * mu / spec.edf_cap[i])
                .max((1e-150 * ymax).powi(2))
                .max(f64::MIN_POSITIVE);
            if vi.is_finite() { vi.max(lo) } else { lo }
        })
        .collect()
}

struct Converged {
    sol: NnlsSolution,
    floor: f64,
    extra: Vec<f64>,
    w: Vec<f64>,
    iterations: usize,
    done: bool,
}

/// Iterated model-weighted NNLS (or one unweighted pass) on the fixed point set.
fn iterate_fit(
    spec: &SpectralCov,
    t: &[f64],
    y: &[f64],
    start: &NnlsSolution,
    allowed: &[bool; 5],
    opts: &FitOptions,
) -> Result<Converged, FitError> {
    let n = t.len();
    let mut sol = *start;
    let mut iterations = 0;
    if opts.weighting == Weighting::Unweighted {
        let w = vec![1.0; n];
        let sol = solve_with_fixed(t, y, &w, allowed, &opts.fixed)
            .ok_or(FitError::AllSubsetsInfeasible)?;
        let vstat = stat_vars(spec, &sol.coeffs, t, y);
        let (floor, extra) = floor_variances(opts.quantisation_floor, &sol.coeffs, t, y, &vstat);
        return Ok(Converged {
            sol,
            floor,
            extra,
            w,
            iterations: 1,
            done: true,
        });
    }
    let mut converged = false;
    let mut floor = 0.0;
    let mut extra = vec![0.0; n];
    let mut prev_floor = f64::NAN;
    for it in 0..opts.max_iterations.max(1) {
        let vstat = stat_vars(spec, &sol.coeffs, t, y);
        // The first re-weighting uses no Auto floor: the start may be far off.
        let mode = match opts.quantisation_floor {
            Floor::Auto if it == 0 => Floor::Off,
            m => m,
        };
        (floor, extra) = floor_variances(mode, &sol.coeffs, t, y, &vstat);
        let w: Vec<f64> = (0..n).map(|i| 1.0 / (vstat[i] + extra[i])).collect();
        let new = solve_with_fixed(t, y, &w, allowed, &opts.fixed)
            .ok_or(FitError::AllSubsetsInfeasible)?;
        iterations += 1;
        let dc = (0..5).all(|j| {
            (new.coeffs[j] - sol.coeffs[j]).abs()
                <= opts.tol * new.coeffs[j].abs().max(sol.coeffs[j].abs())
        });
        let dfl = (floor - prev_floor).abs() <= opts.tol * floor.max(prev_floor).max(1e-6);
        let same_set = new.active == sol.active;
        sol = new;
        prev_floor = floor;
        if it > 0 && dc && dfl && same_set {
            converged = true;
            break;
        }
    }
    // Final weights consistent with the final model.
    let vstat = stat_vars(spec, &sol.coeffs, t, y);
    if converged || opts.quantisation_floor != Floor::Auto {
        (floor, extra) = floor_variances(opts.quantisation_floor, &sol.coeffs, t, y, &vstat);
    }
    let w = (0..n).map(|i| 1.0 / (vstat[i] + extra[i])).collect();
    Ok(Converged {
        sol,
        floor,
        extra,
        w,
        iterations,
        done: converged,
    })
}

/// Spectral covariance models already built, by the fit points they serve. The model depends
/// only on the averaging factors, the series length and `tau0`, not on the data, so channels
/// fitted at the same points share one: it is most of a fit's work (11 of 14 ms per channel
/// of a 5 h rate-biased record).
#[derive(Default)]
pub struct SpectralCache {
    built: Mutex<Vec<(SpectralKey, Arc<SpectralCov>)>>,
}

#[derive(PartialEq)]
struct SpectralKey {
    ms: Vec<usize>,
    n_samples: usize,
    tau0_bits: u64,
}

impl fmt::Debug for SpectralCache {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let built = self.built.lock().map_or(0, |b| b.len());
        f.debug_struct("SpectralCache")
            .field("models", &built)
            .finish()
    }
}

impl SpectralCache {
    /// The model for these points, built on first use. Callers that ask for the same points at
    /// once wait for the one that builds it (they could do nothing else).
    pub(crate) fn get(&self, ms: &[usize], n_samples: usize, tau0: f64) -> Arc<SpectralCov> {
        let key = SpectralKey {
            ms: ms.to_vec(),
            n_samples,
            tau0_bits: tau0.to_bits(),
        };
        // The critical section cannot panic part-way; a poisoned cache is still consistent.
        let mut built = self.built.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some((_, spec)) = built.iter().find(|(k, _)| *k == key) {
            return spec.clone();
        }
        let spec = Arc::new(SpectralCov::new(ms, n_samples, tau0));
        built.push((key, spec.clone()));
        spec
    }
}

/// Fit the 5-term Allan model. `taus = ms * tau0` (s), `avar` in (rate unit)^2, `n_samples` is
/// the length of the rate series the Allan variances were computed from.
pub fn fit_allan(
    taus: &[f64],
    ms: &[usize],
    avar: &[f64],
    n_samples: usize,
    tau0: f64,
    opts: &FitOptions,
) -> Result<AllanFit, FitError> {
    fit_allan_cached(
        &SpectralCache::default(),
        taus,
        ms,
        avar,
        n_samples,
        tau0,
        opts,
    )
}

/// [`fit_allan`] with the spectral covariance model taken from (or added to) `cache`: the
/// same result, without building the model again for channels fitted at the same points.
pub fn fit_allan_cached(
    cache: &SpectralCache,
    taus: &[f64],
    ms: &[usize],
    avar: &[f64],
    n_samples: usize,
    tau0: f64,
    opts: &FitOptions,
) -> Result<AllanFit, FitError> {
    validate(taus, ms, avar, n_samples, tau0, opts)?;
    let tau_max = opts.tau_max.unwrap_or(n_samples as f64 * tau0 / 10.0);
    let idx: Vec<usize> = (0..taus.len())
        .filter(|&i| taus[i] >= opts.tau_min && taus[i] <= tau_max)
        .collect();
    // Points needed: one per estimated term (fixed ones cost none), and two at least.
    let needed = (0..5)
        .filter(|&j| opts.terms[j] && opts.fixed[j].is_none())
        .count()
        .max(2);
    if idx.len() < needed {
        return Err(FitError::TooFewPoints {
            in_range: idx.len(),
            needed,
            tau_min: opts.tau_min,
            tau_max,
        });
    }
    let t: Vec<f64> = idx.iter().map(|&i| taus[i]).collect();
    let m: Vec<usize> = idx.iter().map(|&i| ms[i]).collect();
    let y: Vec<f64> = idx.iter().map(|&i| avar[i]).collect();
    let n = t.len();
    let spec = cache.get(&m, n_samples, tau0);
    let spec = &*spec;
    let mut allowed: [bool; 5] = std::array::from_fn(|j| opts.terms[j] || opts.fixed[j].is_some());

    // Robust first pass: Lv et al. weights (N/m - 1)/sigma_hat^4 (biased, only a start).
    let ypos = y
        .iter()
        .copied()
        .filter(|&v| v > 0.0)
        .fold(f64::NAN, f64::min);
    let ypos = if ypos.is_nan() { 1.0 } else { ypos };
    let w0: Vec<f64> = (0..n)
        .map(|i| {
            let edf = (n_samples as f64 / m[i] as f64 - 1.0).max(1.0);
            let yi = if y[i] > 0.0 { y[i] } else { ypos };
            edf / (yi * yi)
        })
        .collect();
    let mut start = solve_with_fixed(&t, &y, &w0, &allowed, &opts.fixed)
        .ok_or(FitError::AllSubsetsInfeasible)?;
    let mut pruned = [false; 5];
    let mut iterations = 1;
    loop {
        let cv = iterate_fit(spec, &t, &y, &start, &allowed, opts)?;
        iterations += cv.iterations;
        // The weights' variances are capped at EDF 4N/m, which hides a counter's pattern at
        // the quantisation-dominated points from the floor's gate: on a 5 h rate-biased record
        // with Q held, departures of 4 to 8 % at 64-256 s are under 2 capped sigmas but 2 to 4
        // honest ones, and the quality, which uses the honest covariance, called the fit poor
        // (p < 1e-7 on a third of the channels). The errors and the quality take the floor
        // the honest variances give (pooled, one parameter); the weights keep theirs, so the
        // estimate is the same unless the significance gate below drops a term on these
        // errors.
        let honest = spec.var_diag(&cv.sol.coeffs);
        let q_estimated = opts.fixed[0].is_none();
        let f_err = honest_floor(
            opts.quantisation_floor,
            &cv.sol.coeffs,
            &t,
            &y,
            &honest,
            q_estimated,
        );
        let err_extra: Vec<f64> = (0..n)
            .map(|i| cv.extra[i].max((f_err * cv.sol.coeffs[0] / (t[i] * t[i])).powi(2)))
            .collect();
        let mut ctot = spec.cov_full(&cv.sol.coeffs);
        for i in 0..n {
            ctot[(i, i)] += err_extra[i];
        }
        let sandwich = |terms: &[bool; 5]| -> Option<(DMatrix<f64>, Vec<usize>)> {
            let (bm, cols) = estimator_map(&t, &cv.w, terms)?;
            Some((&bm * &ctot * bm.transpose(), cols))
        };
        let mut cov = [[0.0; 5]; 5];
        if let Some((cm, cols)) = sandwich(&estimated(&cv.sol.active, &opts.fixed)) {
            for (a, &ja) in cols.iter().enumerate() {
                for (b, &jb) in cols.iter().enumerate() {
                    cov[ja][jb] = cm[(a, b)];
                }
            }
        }
        // Significance gate on B, K, R (see `FitOptions::min_z_extra`).
        let weakest = (2..5)
            .filter(|&j| cv.sol.active[j])
            .map(|j| (j, cv.sol.coeffs[j] / cov[j][j].max(0.0).sqrt()))
            .filter(|&(_, z)| z < opts.min_z_extra)
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((j, _)) = weakest {
            allowed[j] = false;
            pruned[j] = true;
            start = solve_with_fixed(&t, &y, &cv.w, &allowed, &opts.fixed)
                .ok_or(FitError::AllSubsetsInfeasible)?;
            continue;
        }
        let mut free_var = [0.0; 5];
        for j in 0..5 {
            if opts.terms[j] && !cv.sol.active[j] && opts.fixed[j].is_none() {
                let mut terms = estimated(&cv.sol.active, &opts.fixed);
                terms[j] = true;
                free_var[j] = f64::INFINITY;
                if terms.iter().filter(|&&x| x).count() <= n
                    && let Some((cm, cols)) = sandwich(&terms)
                    && let Some(c) = cols.iter().position(|&x| x == j)
                {
                    free_var[j] = cm[(c, c)].max(0.0);
                }
            }
        }
        let chi2: f64 = (0..n)
            .map(|i| {
                let r = y[i] - model_avar(&cv.sol.coeffs, t[i]);
                cv.w[i] * r * r
            })
            .sum();
        let n_active = estimated(&cv.sol.active, &opts.fixed)
            .iter()
            .filter(|&&x| x)
            .count();
        // The quality uses the honest covariance (the weights' guard at EDF 4N/m is below
        // the EDF of white phase noise, about N/2, beyond m = 8, and would shrink the chi2).
        // Only a point whose modelled variance vanishes (a deterministic ramp) is bounded, at
        // the EDF 2N no overlapping estimate of N samples reaches.
        for i in 0..n {
            let mu = model_avar(&cv.sol.coeffs, t[i]);
            let lo = mu * mu / n_samples as f64;
            ctot[(i, i)] = ctot[(i, i)].max(lo + err_extra[i]);
        }
        let known: [f64; 5] = std::array::from_fn(|j| {
            if opts.fixed[j].is_some() {
                cv.sol.coeffs[j]
            } else {
                0.0
            }
        });
        let fixed_part: Vec<f64> = t.iter().map(|&ti| model_avar(&known, ti)).collect();
        // A held Q is a counter's (or a known white noise): the Gaussian white-PM model
        // correlates the quantisation parts of neighbouring octaves through their shared
        // squared samples (0.4 to 0.5), but a counter's departures at different octaves live
        // on disjoint harmonics of its fraction per sample and are uncorrelated, so against
        // that model an alternating departure scores as a gross misfit. The quality keeps the
        // quantisation part's variance and drops its correlations.
        if let Some(a2) = opts.fixed[0].filter(|&a2| a2 > 0.0) {
            let cq = spec.cov_full(&[a2, 0.0, 0.0, 0.0, 0.0]);
            for i in 0..n {
                for k in (0..n).filter(|&k| k != i) {
                    ctot[(i, k)] -= cq[(i, k)];
                }
            }
        }
        let mut quality = generalised_chi2(
            &ctot,
            &t,
            &y,
            &fixed_part,
            &estimated(&cv.sol.active, &opts.fixed),
        );
        // A floor the gate opened on these residuals spent one degree of freedom.
        if opts.quantisation_floor == Floor::Auto
            && f_err > cv.floor
            && let Some(q) = quality.as_mut()
        {
            q.dof = q.dof.saturating_sub(1);
            q.p_value = chi2_sf(q.chi2, q.dof);
        }
        return Ok(AllanFit {
            coeffs: cv.sol.coeffs,
            cov,
            active: cv.sol.active,
            allowed: std::array::from_fn(|j| opts.terms[j] || opts.fixed[j].is_some()),
            pruned,
            free_var,
            chi2,
            dof: n.saturating_sub(n_active),
            iterations,
            converged: cv.done,
            floor: cv.floor,
            error_floor: f_err.max(cv.floor),
            n_points: n,
            tau_used: (
                t.iter().copied().fold(f64::INFINITY, f64::min),
                t.iter().copied().fold(0.0, f64::max),
            ),
            weighting: opts.weighting,
            quality,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    // Overlapping Allan variance, O(N), methods.md 7.
    fn oavar(y: &[f64], tau0: f64, m: usize) -> f64 {
        let mut x = Vec::with_capacity(y.len() + 1);
        x.push(0.0);
        let mut s = 0.0;
        for &v in y {
            s += v * tau0;
            x.push(s);
        }
        let n = y.len();
        let cnt = n - 2 * m + 1;
        let mut acc = 0.0;
        for k in 0..cnt {
            let d = x[k + 2 * m] - 2.0 * x[k + m] + x[k];
            acc += d * d;
        }
        let mf = m as f64;
        acc / (2.0 * mf * mf * tau0 * tau0 * cnt as f64)
    }

    fn octaves(n: usize) -> Vec<usize> {
        let mut v = vec![];
        let mut m = 1;
        while 2 * m < n {
            v.push(m);
            m *= 2;
        }
        v
    }

    fn allan_of(y: &[f64], tau0: f64) -> (Vec<f64>, Vec<usize>, Vec<f64>) {
        let ms = octaves(y.len());
        let taus = ms.iter().map(|&m| m as f64 * tau0).collect();
        let av = ms.iter().map(|&m| oavar(y, tau0, m)).collect();
        (taus, ms, av)
    }

    #[derive(Clone, Copy)]
    enum Quant {
        // White PM with this std (arcsec).
        White(f64),
        // Counter-like: S * (frac(c n + random walk) - 0.5).
        Counter { s: f64, c: f64, rw: f64 },
    }

    // Rate series in deg/h at tau0 = 1 s.
    fn simulate(seed: u64, n: usize, arw: f64, quant: Quant) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let g = Normal::new(0.0, 1.0).unwrap();
        let sd = 60.0 * arw;
        let mut y: Vec<f64> = (0..n).map(|_| sd * g.sample(&mut rng)).collect();
        let mut qprev;
        match quant {
            Quant::White(qs) => {
                qprev = qs * g.sample(&mut rng);
                for v in &mut y {
                    let q = qs * g.sample(&mut rng);
                    *v += q - qprev;
                    qprev = q;
                }
            }
            Quant::Counter { s, c, rw } => {
                let mut phase: f64 = rng.random::<f64>();
                let e = |p: f64| s * (p.rem_euclid(1.0) - 0.5);
                qprev = e(phase);
                for v in &mut y {
                    phase += c + rw * g.sample(&mut rng);
                    let q = e(phase);
                    *v += q - qprev;
                    qprev = q;
                }
            }
        }
        y
    }

    #[test]
    #[allow(clippy::needless_range_loop)]
    fn spectral_variance_matches_monte_carlo() {
        // White FM plus white PM; compare Var and neighbour correlation of the estimates.
        let n = 2000;
        let ms = [1usize, 4, 16, 64, 200];
        let coeffs = [3.0 * 0.3f64.powi(2), 0.06f64.powi(2), 0.0, 0.0, 0.0];
        let spec = SpectralCov::new(&ms, n, 1.0);
        let c = spec.cov_full(&coeffs);
        let seeds = 400;
        let mut samples = vec![vec![0.0; seeds]; ms.len()];
        for s in 0..seeds {
            let y = simulate(1000 + s as u64, n, 0.001, Quant::White(0.3));
            for (k, &m) in ms.iter().enumerate() {
                samples[k][s] = oavar(&y, 1.0, m);
            }
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        for k in 0..ms.len() {
            let mu = mean(&samples[k]);
            let model = model_avar(&coeffs, ms[k] as f64);
            assert!((mu / model - 1.0).abs() < 0.05, "mean at m={}", ms[k]);
            let var = samples[k].iter().map(|v| (v - mu).powi(2)).sum::<f64>() / (seeds - 1) as f64;
            let ratio = var / c[(k, k)];
            eprintln!("m={} var ratio mc/model {ratio:.3}", ms[k]);
            assert!(
                (0.75..1.3).contains(&ratio),
                "m={} var ratio {ratio}",
                ms[k]
            );
        }
        for k in 0..ms.len() - 1 {
            let (a, b) = (&samples[k], &samples[k + 1]);
            let (ma, mb) = (mean(a), mean(b));
            let cab = a
                .iter()
                .zip(b)
                .map(|(x, y)| (x - ma) * (y - mb))
                .sum::<f64>()
                / (seeds - 1) as f64;
            let va = a.iter().map(|x| (x - ma).powi(2)).sum::<f64>() / (seeds - 1) as f64;
            let vb = b.iter().map(|x| (x - mb).powi(2)).sum::<f64>() / (seeds - 1) as f64;
            let rho_mc = cab / (va * vb).sqrt();
            let rho = c[(k, k + 1)] / (c[(k, k)] * c[(k + 1, k + 1)]).sqrt();
            assert!(
                (rho_mc - rho).abs() < 0.15,
                "rho m={} mc {rho_mc} model {rho}",
                ms[k]
            );
        }
    }

    fn log_taus(n_pts: usize, lo: f64, hi: f64) -> (Vec<f64>, Vec<usize>) {
        let mut ms: Vec<usize> = (0..n_pts)
            .map(|k| (lo * (hi / lo).powf(k as f64 / (n_pts - 1) as f64)).round() as usize)
            .collect();
        ms.dedup();
        (ms.iter().map(|&m| m as f64).collect(), ms)
    }

    #[test]
    fn fits_sharing_a_cache_are_those_made_alone_and_build_one_model_per_set_of_points() {
        let (taus, ms) = log_taus(12, 1.0, 2000.0);
        let n_samples = 40_000;
        let opts = FitOptions {
            tau_max: Some(f64::INFINITY),
            ..FitOptions::default()
        };
        let cache = SpectralCache::default();
        for (k, truth) in [[0.25, 3.6e-3, 1e-5, 0.0, 0.0], [0.0, 1e-3, 0.0, 1e-8, 0.0]]
            .iter()
            .enumerate()
        {
            // Measured-like scatter, so that the fits iterate.
            let av: Vec<f64> = taus
                .iter()
                .enumerate()
                .map(|(i, &t)| model_avar(truth, t) * (1.0 + 0.05 * ((i * 7 + k) % 5) as f64))
                .collect();
            let alone = fit_allan(&taus, &ms, &av, n_samples, 1.0, &opts).unwrap();
            let shared = fit_allan_cached(&cache, &taus, &ms, &av, n_samples, 1.0, &opts).unwrap();
            assert_eq!(format!("{alone:?}"), format!("{shared:?}"), "to the bit");
        }
        assert_eq!(cache.built.lock().unwrap().len(), 1);
        let other = [1.0; 11];
        fit_allan_cached(
            &cache,
            &taus[..11],
            &ms[..11],
            &other,
            n_samples,
            1.0,
            &opts,
        )
        .unwrap();
        assert_eq!(
            cache.built.lock().unwrap().len(),
            2,
            "other points, another model"
        );
    }

    #[test]
    fn noise_free_recovery() {
        let (taus, ms) = log_taus(25, 1.0, 2000.0);
        let n_samples = 40_000;
        let sets: [[f64; 5]; 5] = [
            [0.25, 3.6e-3, 1e-5, 1e-8, 1e-12],
            [0.25, 3.6e-3, 0.0, 0.0, 0.0],
            [0.0, 3.6e-3, 4e-6, 0.0, 2e-12],
            [1.0, 0.0, 0.0, 5e-8, 0.0],
            [0.0, 0.0, 1e-4, 0.0, 0.0],
        ];
        for truth in sets {
            let av: Vec<f64> = taus.iter().map(|&t| model_avar(&truth, t)).collect();
            let opts = FitOptions {
                tau_max: Some(f64::INFINITY),
                min_z_extra: 0.0,
                ..FitOptions::default()
            };
            let fit = fit_allan(&taus, &ms, &av, n_samples, 1.0, &opts).unwrap();
            for j in 0..5 {
                if truth[j] > 0.0 {
                    let tol = 1e-9 * truth[j];
                    assert!(
                        (fit.coeffs[j] - truth[j]).abs() <= tol,
                        "truth {truth:?} got {:?}",
                        fit.coeffs
                    );
                } else {
                    // A zero term may come back as round-off: negligible against the model.
                    for &t in &taus {
                        let part = fit.coeffs[j] * t.powi(POWERS[j]);
                        assert!(part <= 1e-12 * model_avar(&truth, t), "{:?}", fit.coeffs);
                    }
                }
                assert!(fit.coeffs[j] >= 0.0);
            }
            assert_eq!(fit.floor, 0.0);
        }
    }

    #[test]
    fn never_negative() {
        let (taus, ms) = log_taus(20, 1.0, 2000.0);
        for neg in [-1e-5, -1e-4, -3e-3] {
            let truth = [0.25, 3.6e-3, 0.0, 1e-7, 0.0];
            let av: Vec<f64> = taus
                .iter()
                .map(|&t| (model_avar(&truth, t) + neg).max(1e-9))
                .collect();
            for w in [Weighting::ModelEdf, Weighting::Unweighted] {
                let opts = FitOptions {
                    tau_max: Some(f64::INFINITY),
                    weighting: w,
                    ..FitOptions::default()
                };
                let fit = fit_allan(&taus, &ms, &av, 40_000, 1.0, &opts).unwrap();
                assert!(fit.coeffs.iter().all(|&c| c >= 0.0), "{:?}", fit.coeffs);
                assert_eq!(fit.coeffs[2], 0.0);
                let nt = noise_terms(&fit, 1.0);
                assert!(
                    nt.b == 0.0 && nt.b_err.is_finite() && nt.b_err > 0.0,
                    "{w:?} {neg} {fit:?} {nt:?}"
                );
            }
        }
    }

    // Projected gradient on the normalised problem (slow but simple) as an independent NNLS.
    fn pg_nnls(taus: &[f64], y: &[f64], w: &[f64], allowed: &[bool; 5]) -> [f64; 5] {
        let sw: Vec<f64> = w.iter().map(|v| v.sqrt()).collect();
        let (a, norms, cols) = weighted_design(taus, &sw, allowed).unwrap();
        let b = DVector::from_iterator(y.len(), (0..y.len()).map(|i| sw[i] * y[i]));
        let ata = a.transpose() * &a;
        let atb = a.transpose() * &b;
        let lmax = ata.symmetric_eigenvalues().max();
        let mut z = DVector::<f64>::zeros(cols.len());
        for _ in 0..200_000 {
            let g = &ata * &z - &atb;
            z -= g / lmax;
            z.iter_mut().for_each(|v| *v = v.max(0.0));
        }
        let mut c = [0.0; 5];
        for (k, &j) in cols.iter().enumerate() {
            c[j] = z[k] / norms[k];
        }
        c
    }

    #[test]
    fn subset_enumeration_matches_bruteforce() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (taus, _) = log_taus(9, 1.0, 30.0);
        for case in 0..20 {
            let allowed: [bool; 5] = if case % 2 == 0 {
                [true, true, true, false, false]
            } else {
                [true, true, true, true, false]
            };
            let truth = [
                rng.random::<f64>(),
                rng.random::<f64>() - 0.3,
                0.2 * (rng.random::<f64>() - 0.5),
                0.01 * (rng.random::<f64>() - 0.5),
                0.0,
            ];
            let y: Vec<f64> = taus
                .iter()
                .map(|&t| model_avar(&truth, t) * (1.0 + 0.3 * (rng.random::<f64>() - 0.5)))
                .collect();
            let w: Vec<f64> = taus.iter().map(|&t| t.powf(rng.random::<f64>())).collect();
            let sol = nnls_subsets(&taus, &y, &w, &allowed).unwrap();
            let wsse = |c: &[f64; 5]| -> f64 {
                (0..taus.len())
                    .map(|i| w[i] * (y[i] - model_avar(c, taus[i])).powi(2))
                    .sum()
            };
            let pg = pg_nnls(&taus, &y, &w, &allowed);
            assert!(sol.coeffs.iter().all(|&c| c >= 0.0));
            assert!((sol.wsse - wsse(&sol.coeffs)).abs() <= 1e-12 * sol.wsse.max(1e-300));
            assert!(
                sol.wsse <= wsse(&pg) * (1.0 + 1e-9),
                "case {case}: subsets {} > pg {}",
                sol.wsse,
                wsse(&pg)
            );
            // KKT: gradient zero on the support, non-negative off it.
            let x = |i: usize, j: usize| taus[i].powi(POWERS[j]);
            for j in (0..5).filter(|&j| allowed[j]) {
                let g: f64 = (0..taus.len())
                    .map(|i| -2.0 * w[i] * x(i, j) * (y[i] - model_avar(&sol.coeffs, taus[i])))
                    .sum();
                let gs: f64 = (0..taus.len())
                    .map(|i| 2.0 * w[i] * x(i, j).abs() * y[i].abs())
                    .sum();
                if sol.active[j] {
                    assert!(g.abs() <= 1e-9 * gs, "case {case} term {j}: g {g}");
                } else {
                    assert!(g >= -1e-9 * gs, "case {case} term {j}: g {g}");
                }
            }
        }
    }

    #[derive(Debug)]
    struct McStats {
        runs: usize,
        // mean(N_hat - N) / N.
        bias: f64,
        // Standard error of the mean, relative to N.
        se: f64,
        // std(N_hat) / N.
        scatter: f64,
        // Fraction with |N_hat - N| <= 3 N_err.
        coverage3: f64,
        // Fraction with |N_hat - N| <= N_err.
        coverage1: f64,
        // mean(N_err) / std(N_hat).
        sigma_ratio: f64,
        // mean(Q_hat).
        q_mean: f64,
        floor_mean: f64,
        converged: f64,
    }

    fn run_mc(seeds: std::ops::Range<u64>, arw: f64, quant: Quant, opts: &FitOptions) -> McStats {
        let (st, _) = run_mc_with(seeds, arw, |_| quant, opts);
        eprintln!("N={arw} {st:?}");
        st
    }

    /// The Monte Carlo over seeds with the quantisation drawn per seed: its statistics and the
    /// fits' p-values.
    fn run_mc_with(
        seeds: std::ops::Range<u64>,
        arw: f64,
        quant_of: impl Fn(u64) -> Quant,
        opts: &FitOptions,
    ) -> (McStats, Vec<f64>) {
        let n = 18_000;
        let mut nh = vec![];
        let mut ne = vec![];
        let mut qh = vec![];
        let mut fl = vec![];
        let mut p = vec![];
        let mut conv = 0usize;
        for seed in seeds {
            let y = simulate(seed, n, arw, quant_of(seed));
            let (taus, ms, av) = allan_of(&y, 1.0);
            let fit = fit_allan(&taus, &ms, &av, n, 1.0, opts).unwrap();
            assert!(fit.coeffs.iter().all(|&c| c >= 0.0));
            let nt = noise_terms(&fit, 1.0);
            nh.push(nt.n);
            ne.push(nt.n_err);
            qh.push(nt.q);
            fl.push(fit.floor);
            p.push(fit.quality.map_or(f64::NAN, |q| q.p_value));
            conv += usize::from(fit.converged);
        }
        let k = nh.len() as f64;
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let mn = mean(&nh);
        let sd = (nh.iter().map(|v| (v - mn).powi(2)).sum::<f64>() / (k - 1.0)).sqrt();
        let cov = |z: f64| {
            nh.iter()
                .zip(&ne)
                .filter(|(h, e)| (*h - arw).abs() <= z * **e)
                .count() as f64
                / k
        };
        let st = McStats {
            runs: nh.len(),
            bias: (mn - arw) / arw,
            se: sd / k.sqrt() / arw,
            scatter: sd / arw,
            coverage3: cov(3.0),
            coverage1: cov(1.0),
            sigma_ratio: mean(&ne) / sd,
            q_mean: mean(&qh),
            floor_mean: mean(&fl),
            converged: conv as f64 / k,
        };
        (st, p)
    }

    // Acceptance of a Monte Carlo run. `full`: the >= 100-seed criteria of the brief.
    fn check_mc(st: &McStats, full: bool, q_true: Option<f64>) {
        let (zb, cov_min, lo, hi) = if full {
            (2.0, 0.98, 0.7, 1.5)
        } else {
            (3.0, 0.9, 0.5, 2.0)
        };
        assert!(st.runs > 1 && st.scatter > 0.0 && st.floor_mean >= 0.0);
        assert!(st.converged >= 0.9 && st.coverage1 > 0.0, "{st:?}");
        assert!(st.bias.abs() <= zb * st.se + 0.01, "bias {st:?}");
        assert!(st.coverage3 >= cov_min, "coverage {st:?}");
        assert!((lo..=hi).contains(&st.sigma_ratio), "sigma ratio {st:?}");
        if let Some(q) = q_true {
            assert!((st.q_mean / q - 1.0).abs() <= 0.25, "Q {st:?}");
        }
    }

    const Q_WHITE: f64 = 0.29;
    // Counter-like quantisation: mean Allan ratio to 3Q^2/tau^2 is about
    // 1.09, 1.30, 0.93, 1.01, 1.00 at tau = 1, 2, 4, 8, 16 s (explore_counter).
    const COUNTER: Quant = Quant::Counter {
        s: 1.0,
        c: 0.29,
        rw: 0.15,
    };
    // Harsher: 1.12, 1.50, 0.79, 1.07, 1.02 (reported, not asserted).
    const COUNTER_HARSH: Quant = Quant::Counter {
        s: 1.0,
        c: 0.29,
        rw: 0.1,
    };

    /// p-values of the generalised chi-square over seeds (white PM + white FM, which the
    /// model describes exactly), with the fraction below 0.05 and the mean.
    fn p_values(
        seeds: std::ops::Range<u64>,
        arw: f64,
        quant: Quant,
        opts: &FitOptions,
    ) -> Vec<f64> {
        let n = 18_000;
        let cache = SpectralCache::default();
        seeds
            .map(|seed| {
                let y = simulate(seed, n, arw, quant);
                let (taus, ms, av) = allan_of(&y, 1.0);
                let fit = fit_allan_cached(&cache, &taus, &ms, &av, n, 1.0, opts).unwrap();
                let q = fit.quality.expect("quality");
                assert_eq!(
                    q.dof,
                    fit.n_points
                        - estimated(&fit.active, &opts.fixed)
                            .iter()
                            .filter(|&&x| x)
                            .count()
                        - usize::from(fit.error_floor > fit.floor)
                );
                q.p_value
            })
            .collect()
    }

    fn p_summary(p: &[f64]) -> (f64, f64) {
        let k = p.len() as f64;
        (
            p.iter().filter(|&&v| v < 0.05).count() as f64 / k,
            p.iter().sum::<f64>() / k,
        )
    }

    /// On data the model describes (white angle noise and ARW, 5 h at 1 s), the p-value of the
    /// generalised chi-square is close to uniform: over 60 seeds the fraction below 0.05 is
    /// within its binomial 3-sigma band (at most 8 of 60: 3 + 3 sqrt(60 0.05 0.95) = 8.1)
    /// and the mean within 3 sigma of 1/2 (sigma = 0.289 / sqrt(60) = 0.037).
    #[test]
    fn p_values_are_uniform_on_data_that_follow_the_model() {
        for (arw, s0) in [(0.001, 500), (0.00033, 600)] {
            let p = p_values(
                s0..s0 + 60,
                arw,
                Quant::White(Q_WHITE),
                &FitOptions::default(),
            );
            let (below, mean) = p_summary(&p);
            eprintln!("N = {arw}: fraction p < 0.05 {below:.3}, mean p {mean:.3}");
            assert!(below * 60.0 <= 8.1, "{below}");
            assert!((mean - 0.5).abs() <= 3.0 * 0.289 / 60f64.sqrt(), "{mean}");
        }
    }

    /// The same over 400 seeds per case, with the counter-like quantisation too (not the
    /// model: its deterministic pattern is what the floor absorbs), for the report.
    #[test]
    #[ignore = "Monte Carlo, 400 seeds per case: run with --release -- --ignored"]
    fn p_value_monte_carlo() {
        let qnb = FitOptions {
            terms: [true, true, true, false, false],
            ..FitOptions::default()
        };
        let held = FitOptions {
            terms: [true, true, true, false, false],
            tau_min: 64.0,
            fixed: [Some(3.0 / 12.0), None, None, None, None],
            ..FitOptions::default()
        };
        for (name, arw, quant, opts) in [
            (
                "white dithered, all terms",
                0.001,
                Quant::White(Q_WHITE),
                FitOptions::default(),
            ),
            (
                "white rate-biased, all terms",
                0.00033,
                Quant::White(Q_WHITE),
                FitOptions::default(),
            ),
            (
                "white rate-biased, Q N B",
                0.00033,
                Quant::White(Q_WHITE),
                qnb.clone(),
            ),
            (
                "counter dithered, all terms",
                0.001,
                COUNTER,
                FitOptions::default(),
            ),
            ("counter rate-biased, Q N B", 0.00033, COUNTER, qnb),
            (
                "counter rate-biased, Q held, from 64 s",
                0.00033,
                COUNTER,
                held,
            ),
        ] {
            let p = p_values(7000..7400, arw, quant, &opts);
            let (below, mean) = p_summary(&p);
            let poor = p
                .iter()
                .filter(|&&v| v < 1.0 - 0.99f64.powf(1.0 / 3.0))
                .count();
            let band = 3.0 * (0.05f64 * 0.95 / 400.0).sqrt();
            eprintln!(
                "{name}: fraction p < 0.05 {below:.3} (binomial band 0.05 +- {band:.3}), mean p {mean:.3}, poor (p < 0.0033) {poor}/400"
            );
            // On data the model describes the p-value is uniform; the counter's deterministic
            // pattern is not the model (the floor absorbs it, so its p-values run high).
            if name.starts_with("white") {
                assert!((below - 0.05).abs() <= band, "{name}: {below}");
            }
        }
    }

    #[test]
    fn mc20_white_dithered() {
        let st = run_mc(0..20, 0.001, Quant::White(Q_WHITE), &FitOptions::default());
        check_mc(&st, false, Some(Q_WHITE));
    }

    #[test]
    fn mc20_white_rate_biased() {
        let st = run_mc(
            100..120,
            0.00033,
            Quant::White(Q_WHITE),
            &FitOptions::default(),
        );
        check_mc(&st, false, Some(Q_WHITE));
    }

    #[test]
    fn mc20_counter_rate_biased() {
        let st = run_mc(200..220, 0.00033, COUNTER, &FitOptions::default());
        check_mc(&st, false, None);
    }

    /// A fixed coefficient is returned as given, the others are recovered exactly around it,
    /// and it spends no degree of freedom and has no variance.
    #[test]
    fn a_fixed_coefficient_is_held_and_costs_no_freedom() {
        let (taus, ms) = log_taus(25, 1.0, 2000.0);
        let truth = [0.25, 3.6e-3, 1e-5, 0.0, 0.0];
        let av: Vec<f64> = taus.iter().map(|&t| model_avar(&truth, t)).collect();
        let base = FitOptions {
            terms: [true, true, true, false, false],
            tau_max: Some(f64::INFINITY),
            min_z_extra: 0.0,
            ..FitOptions::default()
        };
        let free = fit_allan(&taus, &ms, &av, 40_000, 1.0, &base).unwrap();
        let held = FitOptions {
            fixed: [Some(0.25), None, None, None, None],
            ..base.clone()
        };
        let fit = fit_allan(&taus, &ms, &av, 40_000, 1.0, &held).unwrap();
        assert_eq!(fit.coeffs[0], 0.25);
        for (got, want) in fit.coeffs.iter().zip(&truth).take(3).skip(1) {
            assert!((got / want - 1.0).abs() < 1e-9, "{:?}", fit.coeffs);
        }
        assert_eq!(fit.cov[0], [0.0; 5]);
        assert_eq!(fit.dof, free.dof + 1);
        let nt = noise_terms(&fit, 1.0);
        assert!((nt.q - (0.25f64 / 3.0).sqrt()).abs() < 1e-12 && nt.q_err == 0.0);
        // Held at a wrong value, the free terms absorb what they can: not the truth.
        let wrong = FitOptions {
            fixed: [Some(0.3), None, None, None, None],
            ..base.clone()
        };
        let off = fit_allan(&taus, &ms, &av, 40_000, 1.0, &wrong).unwrap();
        assert_eq!(off.coeffs[0], 0.3);
        assert!((off.coeffs[1] / truth[1] - 1.0).abs() > 1e-3);
        // Only a term may be fixed that can be fitted; a bad value is an error.
        let bad = FitOptions {
            fixed: [Some(f64::NAN), None, None, None, None],
            ..base
        };
        assert!(matches!(
            fit_allan(&taus, &ms, &av, 40_000, 1.0, &bad),
            Err(FitError::InvalidInput(_))
        ));
    }

    /// The rate-biased case with the counter's own quantisation: Q held at `w / sqrt(12)` (the
    /// counter here has `s = 1`, uniform errors) and the fit from 64 s, where the counter's
    /// pattern has decayed: unbiased and covered over 20 seeds.
    #[test]
    fn mc20_counter_rate_biased_known_q() {
        let opts = FitOptions {
            terms: [true, true, true, false, false],
            tau_min: 64.0,
            fixed: [Some(3.0 / 12.0), None, None, None, None],
            ..FitOptions::default()
        };
        let st = run_mc(300..320, 0.00033, COUNTER, &opts);
        check_mc(&st, false, Some(1.0 / 12f64.sqrt()));
    }

    /// A steady counter at a fraction of a pulse per second drawn afresh per record, its
    /// increments scrambled by the ARW only (0.02 pulse per second: a steady table, a gyro
    /// along the rotation axis), by nothing, or by 0.1: the departures at the fitted taus are a
    /// pattern that differs between records. Q held, fit from 64 s. Measured over 400 records
    /// (scramble 0 / 0.02 / 0.1): N bias -25 / -1.1 / -0.9 %, scatter 41 / 12 / 6.5 %, sigma
    /// over scatter 1.04 / 1.03 / 1.05, 1-sigma coverage 72 / 73 / 72 %, no poor fit.
    fn steady_counter_mc(seeds: std::ops::Range<u64>, rw: f64) -> (McStats, Vec<f64>) {
        let opts = FitOptions {
            terms: [true, true, true, false, false],
            tau_min: 64.0,
            fixed: [Some(3.0 / 12.0), None, None, None, None],
            ..FitOptions::default()
        };
        let quant_of = |seed: u64| Quant::Counter {
            s: 1.0,
            c: ChaCha8Rng::seed_from_u64(seed ^ 0x5eed).random::<f64>(),
            rw,
        };
        let (st, p) = run_mc_with(seeds, 0.00033, quant_of, &opts);
        let (below, mean_p) = p_summary(&p);
        eprintln!(
            "steady counter, random fraction, scramble {rw}: {st:?}; p < 0.05 {below:.3}, mean p {mean_p:.3}, poor {}",
            p.iter().filter(|&&v| v < 0.0033).count()
        );
        (st, p)
    }

    #[test]
    #[ignore = "Monte Carlo, 400 seeds: run with --release -- --ignored"]
    fn steady_counter_at_random_fractions_is_covered() {
        // 1-sigma coverage within 3 binomial sigmas of 68.3 % (400 records: +-7 %); poor fits
        // (p < 0.0033) no more often than chance allows (1.3 expected, 6 is 3 sigma).
        for rw in [0.0, 0.02, 0.1] {
            let (st, p) = steady_counter_mc(9000..9400, rw);
            let poor = p.iter().filter(|&&v| v < 0.0033).count();
            assert!(st.coverage3 >= 0.98, "{rw}: {st:?}");
            assert!((0.8..=1.3).contains(&st.sigma_ratio), "{rw}: {st:?}");
            assert!((st.coverage1 - 0.683).abs() <= 0.07, "{rw}: {st:?}");
            assert!(poor <= 6, "{rw}: {poor} poor");
            if rw > 0.0 {
                assert!(st.bias.abs() <= 2.0 * st.se + 0.02, "{rw}: {st:?}");
            } else {
                // Unscrambled, N is 25 % low on average, with a 40 % scatter that its sigma
                // reports: the bias is well inside the one record's uncertainty.
                assert!(st.bias.abs() <= 0.75 * st.scatter, "{rw}: {st:?}");
            }
        }
    }

    /// The honest floor solves `sum_D r^2 / (V + f^2 q^2) = |D| - p` exactly: residuals
    /// built as `sqrt(V + f0^2 q^2)` return `f0`, with Q held (p = 0) and estimated (p = 1, so
    /// `f` is larger), and the gate stays shut for residuals at their variance.
    #[test]
    fn the_honest_floor_is_the_paule_mandel_solution() {
        let coeffs = [0.25, 1e-4, 0.0, 0.0, 0.0];
        let taus = [64.0, 128.0, 256.0, 512.0, 1024.0];
        let v: Vec<f64> = taus
            .iter()
            .map(|&t| (0.02 * model_avar(&coeffs, t)).powi(2))
            .collect();
        let f0: f64 = 0.06;
        let q: Vec<f64> = taus.iter().map(|&t| coeffs[0] / (t * t)).collect();
        let d: Vec<usize> = (0..5)
            .filter(|&i| q[i] >= 0.5 * model_avar(&coeffs, taus[i]))
            .collect();
        assert!(d.len() >= 3, "{d:?}");
        let y: Vec<f64> = (0..5)
            .map(|i| {
                let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
                model_avar(&coeffs, taus[i]) + sign * (v[i] + (f0 * q[i]).powi(2)).sqrt()
            })
            .collect();
        let held = honest_floor(Floor::Auto, &coeffs, &taus, &y, &v, false);
        assert!((held - f0).abs() < 1e-9, "{held}");
        let free = honest_floor(Floor::Auto, &coeffs, &taus, &y, &v, true);
        let k = d.len() as f64;
        let misfit = |f: f64| {
            d.iter()
                .map(|&i| {
                    (y[i] - model_avar(&coeffs, taus[i])).powi(2) / (v[i] + (f * q[i]).powi(2))
                })
                .sum::<f64>()
        };
        assert!(
            free > held && (misfit(free) - (k - 1.0)).abs() < 1e-9,
            "{free}"
        );
        let at_variance: Vec<f64> = (0..5)
            .map(|i| model_avar(&coeffs, taus[i]) + v[i].sqrt())
            .collect();
        assert_eq!(
            honest_floor(Floor::Auto, &coeffs, &taus, &at_variance, &v, false),
            0.0
        );
        assert_eq!(honest_floor(Floor::Off, &coeffs, &taus, &y, &v, false), 0.0);
        assert_eq!(
            honest_floor(Floor::Fixed(0.3), &coeffs, &taus, &y, &v, false),
            0.3
        );
    }

    type Case<'a> = (&'a str, f64, Quant, &'a FitOptions, Option<f64>, bool);

    #[test]
    #[ignore = "Monte Carlo, 200 seeds: run with --release -- --ignored"]
    fn mc_full() {
        let qnb = FitOptions {
            terms: [true, true, true, false, false],
            ..FitOptions::default()
        };
        let all = FitOptions::default();
        let nogate = FitOptions {
            min_z_extra: 0.0,
            ..FitOptions::default()
        };
        let cases: [Case; 10] = [
            (
                "white dithered, all terms",
                0.001,
                Quant::White(Q_WHITE),
                &all,
                Some(Q_WHITE),
                true,
            ),
            (
                "white dithered, Q N B",
                0.001,
                Quant::White(Q_WHITE),
                &qnb,
                Some(Q_WHITE),
                true,
            ),
            (
                "white rate-biased, all",
                0.00033,
                Quant::White(Q_WHITE),
                &all,
                Some(Q_WHITE),
                true,
            ),
            (
                "white rate-biased, Q N B",
                0.00033,
                Quant::White(Q_WHITE),
                &qnb,
                Some(Q_WHITE),
                true,
            ),
            (
                "counter dithered, all terms",
                0.001,
                COUNTER,
                &all,
                None,
                true,
            ),
            (
                "counter rate-biased, all",
                0.00033,
                COUNTER,
                &all,
                None,
                true,
            ),
            (
                "counter rate-biased, Q N B",
                0.00033,
                COUNTER,
                &qnb,
                None,
                true,
            ),
            (
                "harsh counter dithered, all",
                0.001,
                COUNTER_HARSH,
                &all,
                None,
                false,
            ),
            (
                "harsh counter rate-biased, all",
                0.00033,
                COUNTER_HARSH,
                &all,
                None,
                false,
            ),
            (
                "white rate-biased, no gate",
                0.00033,
                Quant::White(Q_WHITE),
                &nogate,
                None,
                false,
            ),
        ];
        let mut results = vec![];
        for (k, (name, arw, quant, opts, q, assert)) in cases.into_iter().enumerate() {
            eprintln!("{name}");
            let s0 = 10_000 * (k as u64 + 1);
            let st = run_mc(s0..s0 + 200, arw, quant, opts);
            results.push((st, q, assert));
        }
        for (st, q, assert) in &results {
            if *assert {
                check_mc(st, true, *q);
            }
        }
    }

    #[test]
    fn unweighted_is_a_worse_diagnostic() {
        let n = 18_000;
        let (mut err_w, mut err_u) = (0.0, 0.0);
        for seed in 300..310 {
            let y = simulate(seed, n, 0.00033, Quant::White(Q_WHITE));
            let (taus, ms, av) = allan_of(&y, 1.0);
            let fw = fit_allan(&taus, &ms, &av, n, 1.0, &FitOptions::default()).unwrap();
            let o = FitOptions {
                weighting: Weighting::Unweighted,
                ..FitOptions::default()
            };
            let fu = fit_allan(&taus, &ms, &av, n, 1.0, &o).unwrap();
            assert_eq!(fu.weighting, Weighting::Unweighted);
            assert!(fu.coeffs.iter().all(|&c| c >= 0.0));
            let (nw, nu) = (noise_terms(&fw, 1.0), noise_terms(&fu, 1.0));
            assert!(nu.n_err.is_finite() || nu.n == 0.0);
            err_w += (nw.n / 0.00033 - 1.0).abs();
            err_u += (nu.n / 0.00033 - 1.0).abs();
        }
        eprintln!(
            "mean |rel err| of N: weighted {} unweighted {}",
            err_w / 10.0,
            err_u / 10.0
        );
        assert!(err_u > err_w, "unweighted {err_u} vs weighted {err_w}");
    }

    #[test]
    fn errors_are_reported() {
        let (taus, ms) = log_taus(10, 1.0, 100.0);
        let av: Vec<f64> = taus.iter().map(|&t| 1.0 / t).collect();
        let o = FitOptions::default();
        let e = fit_allan(&taus, &ms, &av, 20_000, 1.0, &o);
        assert!(e.is_ok());
        let mut bad = av.clone();
        bad[3] = f64::NAN;
        let e = fit_allan(&taus, &ms, &bad, 20_000, 1.0, &o).unwrap_err();
        assert!(matches!(e, FitError::NonFinite { index: 3, .. }), "{e}");
        let narrow = FitOptions {
            tau_max: Some(2.5),
            ..FitOptions::default()
        };
        let e = fit_allan(&taus, &ms, &av, 20_000, 1.0, &narrow).unwrap_err();
        assert!(matches!(e, FitError::TooFewPoints { .. }), "{e}");
        assert!(e.to_string().contains("too few"));
        let e = fit_allan(&taus[..3], &ms, &av, 20_000, 1.0, &o).unwrap_err();
        assert!(matches!(e, FitError::LengthMismatch { .. }));
        let none = FitOptions {
            terms: [false; 5],
            ..FitOptions::default()
        };
        assert_eq!(
            fit_allan(&taus, &ms, &av, 20_000, 1.0, &none).unwrap_err(),
            FitError::NoTermsAllowed
        );
    }

    #[test]
    fn unit_scale_of_noise_terms() {
        // Same data in rad/s: N must agree after passing the factor to deg/h.
        let k = 180.0 / std::f64::consts::PI * 3600.0;
        let (taus, ms) = log_taus(12, 1.0, 1000.0);
        let truth = [0.25, 3.6e-3, 1e-6, 0.0, 0.0];
        let av: Vec<f64> = taus.iter().map(|&t| model_avar(&truth, t)).collect();
        let av_si: Vec<f64> = av.iter().map(|v| v / (k * k)).collect();
        let o = FitOptions {
            tau_max: Some(f64::INFINITY),
            min_z_extra: 0.0,
            ..FitOptions::default()
        };
        let a = noise_terms(&fit_allan(&taus, &ms, &av, 40_000, 1.0, &o).unwrap(), 1.0);
        let b = noise_terms(&fit_allan(&taus, &ms, &av_si, 40_000, 1.0, &o).unwrap(), k);
        assert!((a.n / 0.001 - 1.0).abs() < 1e-9 && (b.n / a.n - 1.0).abs() < 1e-9);
        assert!((a.q / 0.25f64.sqrt() * 3f64.sqrt() - 1.0).abs() < 1e-9);
        assert!((b.q / a.q - 1.0).abs() < 1e-9 && (b.b / a.b - 1.0).abs() < 1e-9);
    }
}
