//! Recursive least squares with a forgetting factor (methods.md 3.0, paper Eq. 12), for
//! parameter estimation from a stream of small linear measurements `z_k = H_k x + v_k`,
//! `v_k ~ N(0, R_k)`, `R_k` diagonal.
//!
//! # Method
//! With `P` the covariance before the update and `lambda` in (0, 1]:
//! ```text
//! U = P H^T                  (n x m)
//! S = H P H^T + lambda R     (m x m)
//! K = U S^-1
//! x' = x + K (z - H x)
//! P' = (P - K U^T - U K^T + K S K^T) / lambda
//! ```
//! The covariance update is the Joseph form `(I - K H) P (I - K H)^T + K lambda R K^T`
//! multiplied out, divided by `lambda`. Why this form: it holds for any gain, so the rounding
//! error `dK` of the computed gain enters `P'` only at second order (in the short form
//! `P - K U^T` it enters as `dK U^T`, and `U` is as large as the prior), and it costs
//! `O(n^2 m)` where the product of the Joseph factors costs `O(n^3)`. It is evaluated as `P - U K^T - K D^T` with `D = U - K S` (which rounding leaves
//! near, not at, zero): the same four terms, `2m` products per element instead of `3m`. Only
//! the upper triangle is computed and mirrored, so `P` is symmetric to the bit.
//!
//! `S` is factored by Cholesky; a pivot that is not above `m eps S_jj` is an error rather than
//! a gain built on rounding (the measurements of one update linearly dependent with too
//! little noise, or `P` already broken). Every input is checked before anything is changed,
//! so an update that fails leaves the estimator as it was.
//!
//! With forgetting, the estimate is the exponentially weighted least-squares solution: the
//! information obeys `P_k^-1 = lambda P_{k-1}^-1 + H^T R^-1 H`, i.e. the update is the Kalman
//! update from the prior covariance `P / lambda`, over an effective window of
//! `1 / (1 - lambda)` updates. The predicted innovation covariance is therefore `S / lambda`.
//! A direction the data do not excite has its variance grow by `1 / lambda` per update.
//!
//! A prior std far wider than the data need costs digits: the first updates bring `P` down
//! from `prior^2` by many orders, and the rounding of that subtraction (`eps prior^2`) stays in
//! the information. In the test against plain least squares (11 states, final std 2e-3) the
//! relative error in `P` was 7e-11 for a prior of 300, 1.7e-7 for 1e4 and 1e-3 for 1e5. A
//! prior of a few hundred to a few thousand times the expected size is "no prior" already.
//!
//! `m` (measurements per update) is small, 1 to 3 in use, any size works; the scratch space
//! is the caller's, so an update allocates nothing.

/// Why an estimator could not be made or an update applied.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RlsError {
    #[error("{what} has {found} values, {expected} are needed")]
    Dimensions {
        what: &'static str,
        expected: usize,
        found: usize,
    },
    #[error("an update needs at least one measurement")]
    NoMeasurements,
    #[error("{what}[{index}] is not finite ({value})")]
    NotFinite {
        what: &'static str,
        index: usize,
        value: f64,
    },
    #[error("the prior std of state {index} is {value}; it must be positive and finite")]
    BadPrior { index: usize, value: f64 },
    #[error("the measurement variance r[{index}] = {value} is negative")]
    NegativeVariance { index: usize, value: f64 },
    #[error("the forgetting factor {0} is not in (0, 1]")]
    BadForgetting(f64),
    #[error(
        "the innovation covariance H P H^T + lambda R is not positive definite (Cholesky pivot {index} is {pivot:e}): the measurements of this update are linearly dependent with too little noise"
    )]
    NotPositiveDefinite { index: usize, pivot: f64 },
}

/// The estimator: state, covariance and forgetting factor.
#[derive(Debug, Clone, PartialEq)]
pub struct Rls {
    n: usize,
    x: Vec<f64>,
    /// Covariance, row-major `n x n`, symmetric to the bit.
    p: Vec<f64>,
    lambda: f64,
}

/// Working space of [`Rls::update`], owned by the caller so that updates do not allocate;
/// after an update it holds that update's innovation and its predicted variance.
#[derive(Debug, Clone, Default)]
pub struct RlsScratch {
    n: usize,
    m: usize,
    /// `U^T = H P`, `K^T` and `D^T = (U - K S)^T`, each row-major `m x n`: their rows are
    /// contiguous over the states, so the loops over a row of `P` vectorise.
    ut: Vec<f64>,
    kt: Vec<f64>,
    dt: Vec<f64>,
    /// `S`, `m x m`.
    s: Vec<f64>,
    /// Cholesky factor of `S`, lower, `m x m`; then its inverse.
    l: Vec<f64>,
    /// `S^-1`, `m x m`.
    s_inv: Vec<f64>,
    innovation: Vec<f64>,
    innovation_var: Vec<f64>,
}

impl RlsScratch {
    /// Space for updates of `n` states with up to `m` measurements (more grow it once).
    pub fn new(n: usize, m: usize) -> Self {
        let mut s = Self::default();
        s.ensure(n, m);
        s
    }

    /// Sizes the buffers for `m` measurements of `n` states; allocates only when they grow.
    fn ensure(&mut self, n: usize, m: usize) {
        self.n = n;
        self.m = m;
        for (v, len) in [
            (&mut self.ut, m * n),
            (&mut self.kt, m * n),
            (&mut self.dt, m * n),
            (&mut self.s, m * m),
            (&mut self.l, m * m),
            (&mut self.s_inv, m * m),
            (&mut self.innovation, m),
            (&mut self.innovation_var, m),
        ] {
            v.resize(len, 0.0);
        }
    }

    /// `z - H x` of the last update, with `x` the state before it.
    pub fn innovation(&self) -> &[f64] {
        &self.innovation[..self.m]
    }

    /// The predicted variance of each innovation of the last update, the diagonal of
    /// `H P H^T / lambda + R` (see the module doc for the `1 / lambda`).
    pub fn innovation_variance(&self) -> &[f64] {
        &self.innovation_var[..self.m]
    }
}

/// The first non-finite value of `v`, as an error naming `what`.
fn check_finite(v: &[f64], what: &'static str) -> Result<(), RlsError> {
    match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(index) => Err(RlsError::NotFinite {
            what,
            index,
            value: v[index],
        }),
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

// The row loops below run over 1 to 20 states. Written over fixed blocks of 4 on slices that
// are separate arguments (so the compiler knows they do not overlap), they compile to plain
// vector code without the run-time overlap checks and loop versions that short loops over
// pieces of one scratch buffer get, which cost more than the arithmetic at these lengths.

/// `y += a x`.
#[inline]
fn axpy(y: &mut [f64], a: f64, x: &[f64]) {
    let mut yb = y.chunks_exact_mut(4);
    let mut xb = x.chunks_exact(4);
    for (y4, x4) in (&mut yb).zip(&mut xb) {
        for (y, x) in y4.iter_mut().zip(x4) {
            *y += a * x;
        }
    }
    for (y, x) in yb.into_remainder().iter_mut().zip(xb.remainder()) {
        *y += a * x;
    }
}

/// `y -= a x + b w`.
#[inline]
fn sub_axpy2(y: &mut [f64], a: f64, x: &[f64], b: f64, w: &[f64]) {
    let mut yb = y.chunks_exact_mut(4);
    let mut xb = x.chunks_exact(4);
    let mut wb = w.chunks_exact(4);
    for ((y4, x4), w4) in (&mut yb).zip(&mut xb).zip(&mut wb) {
        for ((y, x), w) in y4.iter_mut().zip(x4).zip(w4) {
            *y -= a * x + b * w;
        }
    }
    for ((y, x), w) in yb
        .into_remainder()
        .iter_mut()
        .zip(xb.remainder())
        .zip(wb.remainder())
    {
        *y -= a * x + b * w;
    }
}

impl Rls {
    /// An estimator at `x0` with `P0 = diag(prior_std^2)` and forgetting factor `lambda`.
    pub fn new(x0: &[f64], prior_std: &[f64], lambda: f64) -> Result<Self, RlsError> {
        let n = x0.len();
        if prior_std.len() != n {
            return Err(RlsError::Dimensions {
                what: "prior_std",
                expected: n,
                found: prior_std.len(),
            });
        }
        check_finite(x0, "x0")?;
        if let Some(index) = prior_std.iter().position(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(RlsError::BadPrior {
                index,
                value: prior_std[index],
            });
        }
        if !(lambda > 0.0 && lambda <= 1.0) {
            return Err(RlsError::BadForgetting(lambda));
        }
        let mut p = vec![0.0; n * n];
        for (i, s) in prior_std.iter().enumerate() {
            p[i * n + i] = s * s;
        }
        Ok(Self {
            n,
            x: x0.to_vec(),
            p,
            lambda,
        })
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn lambda(&self) -> f64 {
        self.lambda
    }

    /// The state estimate.
    pub fn x(&self) -> &[f64] {
        &self.x
    }

    /// The covariance, row-major `n x n`.
    pub fn p(&self) -> &[f64] {
        &self.p
    }

    /// The standard deviation of state `i`, `sqrt(P_ii)`.
    pub fn std(&self, i: usize) -> f64 {
        self.p[i * self.n + i].sqrt()
    }

    /// One update with `m = z.len()` measurements: `h` is `H`, row-major `m x n`, `r_diag`
    /// the measurement variances. On error nothing is changed.
    pub fn update(
        &mut self,
        h: &[f64],
        z: &[f64],
        r_diag: &[f64],
        scratch: &mut RlsScratch,
    ) -> Result<(), RlsError> {
        let n = self.n;
        let m = z.len();
        if m == 0 {
            return Err(RlsError::NoMeasurements);
        }
        if h.len() != m * n {
            return Err(RlsError::Dimensions {
                what: "h",
                expected: m * n,
                found: h.len(),
            });
        }
        if r_diag.len() != m {
            return Err(RlsError::Dimensions {
                what: "r_diag",
                expected: m,
                found: r_diag.len(),
            });
        }
        check_finite(h, "h")?;
        check_finite(z, "z")?;
        check_finite(r_diag, "r_diag")?;
        if let Some(index) = r_diag.iter().position(|r| *r < 0.0) {
            return Err(RlsError::NegativeVariance {
                index,
                value: r_diag[index],
            });
        }
        scratch.ensure(n, m);
        // The loops over measurements are short; with `m` a constant they unroll, and the
        // covariance loop's dot products of 2m terms vectorise. 1 to 3 cover the use.
        match m {
            1 => self.apply(1, h, z, r_diag, scratch),
            2 => self.apply(2, h, z, r_diag, scratch),
            3 => self.apply(3, h, z, r_diag, scratch),
            _ => self.apply(m, h, z, r_diag, scratch),
        }
    }

    /// The update on checked inputs; inlined into each arm of [`Rls::update`]'s dispatch so
    /// that `m` is a constant there.
    #[allow(clippy::inline_always)]
    #[inline(always)]
    fn apply(
        &mut self,
        m: usize,
        h: &[f64],
        z: &[f64],
        r_diag: &[f64],
        sc: &mut RlsScratch,
    ) -> Result<(), RlsError> {
        let n = self.n;
        let lambda = self.lambda;
        // U^T = H P (P symmetric to the bit, so this is (P H^T)^T exactly): row b is the sum
        // of the rows of P weighted by row b of H, element-wise, which vectorises (a dot
        // product per element would be a chain of dependent additions).
        for (ut_b, h_b) in sc.ut.chunks_exact_mut(n).zip(h.chunks_exact(n)) {
            ut_b.fill(0.0);
            for (&h_bj, p_j) in h_b.iter().zip(self.p.chunks_exact(n)) {
                axpy(ut_b, h_bj, p_j);
            }
        }
        // S = H U + lambda R, upper triangle mirrored; the innovation z - H x.
        for b in 0..m {
            let h_b = &h[b * n..(b + 1) * n];
            for c in b..m {
                let mut v = dot(h_b, &sc.ut[c * n..(c + 1) * n]);
                if b == c {
                    v += lambda * r_diag[b];
                }
                sc.s[b * m + c] = v;
                sc.s[c * m + b] = v;
            }
            sc.innovation[b] = z[b] - dot(h_b, &self.x);
            sc.innovation_var[b] = sc.s[b * m + b] / lambda;
        }
        // Cholesky S = L L^T, then L^-1 in place, then S^-1 = L^-T L^-1.
        let l = &mut sc.l;
        for j in 0..m {
            let mut d = sc.s[j * m + j];
            for k in 0..j {
                d -= l[j * m + k] * l[j * m + k];
            }
            if !(d.is_finite() && d > m as f64 * f64::EPSILON * sc.s[j * m + j]) {
                return Err(RlsError::NotPositiveDefinite { index: j, pivot: d });
            }
            let ljj = d.sqrt();
            l[j * m + j] = ljj;
            for i in j + 1..m {
                let mut v = sc.s[i * m + j];
                for k in 0..j {
                    v -= l[i * m + k] * l[j * m + k];
                }
                l[i * m + j] = v / ljj;
            }
            for k in j + 1..m {
                l[j * m + k] = 0.0;
            }
        }
        // Row i of the inverse needs rows < i of the inverse, which have replaced those of L,
        // and row i of L, still intact to the right of the entry being written.
        for i in 0..m {
            let lii = l[i * m + i];
            for j in 0..i {
                let mut v = 0.0;
                for k in j..i {
                    v += l[i * m + k] * l[k * m + j];
                }
                l[i * m + j] = -v / lii;
            }
            l[i * m + i] = 1.0 / lii;
        }
        for b in 0..m {
            for c in b..m {
                let mut v = 0.0;
                for k in c..m {
                    v += l[k * m + b] * l[k * m + c];
                }
                sc.s_inv[b * m + c] = v;
                sc.s_inv[c * m + b] = v;
            }
        }
        // K^T = S^-1 U^T, then D^T = U^T - S K^T (S and S^-1 symmetric).
        for b in 0..m {
            let kt_b = &mut sc.kt[b * n..(b + 1) * n];
            kt_b.fill(0.0);
            for c in 0..m {
                axpy(kt_b, sc.s_inv[b * m + c], &sc.ut[c * n..(c + 1) * n]);
            }
        }
        check_finite(&sc.kt[..m * n], "gain")?;
        for b in 0..m {
            let dt_b = &mut sc.dt[b * n..(b + 1) * n];
            dt_b.copy_from_slice(&sc.ut[b * n..(b + 1) * n]);
            for c in 0..m {
                axpy(dt_b, -sc.s[b * m + c], &sc.kt[c * n..(c + 1) * n]);
            }
        }
        // Nothing can fail from here on.
        for (b, &e) in sc.innovation[..m].iter().enumerate() {
            axpy(&mut self.x, e, &sc.kt[b * n..(b + 1) * n]);
        }
        // P' = (P - U K^T - K D^T) / lambda: the upper triangle row by row, one pass per
        // measurement over the row; then mirrored.
        for i in 0..n {
            let row = &mut self.p[i * n + i..(i + 1) * n];
            for b in 0..m {
                let (u, k) = (sc.ut[b * n + i], sc.kt[b * n + i]);
                let kt_b = &sc.kt[b * n + i..(b + 1) * n];
                let dt_b = &sc.dt[b * n + i..(b + 1) * n];
                sub_axpy2(row, u, kt_b, k, dt_b);
            }
            if lambda != 1.0 {
                let inv_lambda = 1.0 / lambda;
                for p in row.iter_mut() {
                    *p *= inv_lambda;
                }
            }
        }
        for i in 1..n {
            let (upper, lower) = self.p.split_at_mut(i * n);
            let row_i = &mut lower[..i];
            for (j, p) in row_i.iter_mut().enumerate() {
                *p = upper[j * n + i];
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    /// A seeded stream of updates: `H` (N(0,1) entries times the column scales), `z` from
    /// `x_true` plus noise of variance `r`, `r` drawn per update.
    struct Data {
        h: Vec<Vec<f64>>,
        z: Vec<Vec<f64>>,
        r: Vec<Vec<f64>>,
    }

    fn normal(rng: &mut ChaCha8Rng) -> f64 {
        StandardNormal.sample(rng)
    }

    fn data(seed: u64, updates: usize, m: usize, x_true: &[f64], scales: &[f64]) -> Data {
        let n = x_true.len();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut d = Data {
            h: Vec::new(),
            z: Vec::new(),
            r: Vec::new(),
        };
        for _ in 0..updates {
            let h: Vec<f64> = (0..m * n)
                .map(|i| normal(&mut rng) * scales[i % n])
                .collect();
            let r: Vec<f64> = (0..m)
                .map(|_| (0.1 * rng.random_range(0.5..2.0_f64)).powi(2))
                .collect();
            let z: Vec<f64> = (0..m)
                .map(|a| dot(&h[a * n..(a + 1) * n], x_true) + r[a].sqrt() * normal(&mut rng))
                .collect();
            d.h.push(h);
            d.z.push(z);
            d.r.push(r);
        }
        d
    }

    fn run(rls: &mut Rls, d: &Data) {
        let mut scratch = RlsScratch::new(rls.n(), 1);
        for k in 0..d.h.len() {
            rls.update(&d.h[k], &d.z[k], &d.r[k], &mut scratch).unwrap();
        }
    }

    /// The exponentially weighted batch solution in information form, the slow obvious way:
    /// `A = lambda^N P0^-1 + sum lambda^(N-k) H_k^T R_k^-1 H_k`, `b` likewise with `x0` and
    /// `z_k`; returns `A^-1 b` and `A^-1`. `prior_std = None` is plain least squares.
    fn batch(
        d: &Data,
        x0: &[f64],
        prior_std: Option<&[f64]>,
        lambda: f64,
    ) -> (DVector<f64>, DMatrix<f64>) {
        let n = x0.len();
        let mut a = DMatrix::<f64>::zeros(n, n);
        let mut b = DVector::<f64>::zeros(n);
        if let Some(s) = prior_std {
            for i in 0..n {
                a[(i, i)] = 1.0 / (s[i] * s[i]);
                b[i] = x0[i] / (s[i] * s[i]);
            }
        }
        for k in 0..d.h.len() {
            a *= lambda;
            b *= lambda;
            let m = d.z[k].len();
            let h = DMatrix::from_row_slice(m, n, &d.h[k]);
            let r_inv =
                DMatrix::from_diagonal(&DVector::from_iterator(m, d.r[k].iter().map(|r| 1.0 / r)));
            a += h.transpose() * &r_inv * &h;
            b += h.transpose() * &r_inv * DVector::from_column_slice(&d.z[k]);
        }
        let p = a
            .cholesky()
            .expect("information matrix positive definite")
            .inverse();
        (&p * b, p)
    }

    /// Largest state error relative to the largest state, and largest covariance error
    /// relative to `sqrt(P_ii P_jj)` (each element against its own natural scale).
    fn differences(rls: &Rls, x: &DVector<f64>, p: &DMatrix<f64>) -> (f64, f64) {
        let n = rls.n();
        let x_scale = x.amax();
        let dx = (0..n)
            .map(|i| (rls.x()[i] - x[i]).abs() / x_scale)
            .fold(0.0, f64::max);
        let mut dp = 0.0_f64;
        for i in 0..n {
            for j in 0..n {
                let scale = (p[(i, i)] * p[(j, j)]).sqrt();
                dp = dp.max((rls.p()[i * n + j] - p[(i, j)]).abs() / scale);
            }
        }
        (dx, dp)
    }

    #[test]
    fn equals_batch_least_squares_with_and_without_forgetting() {
        // 11 states, 2 measurements per update, 2000 updates, a prior that is not at the
        // truth and per-update noise variances: the recursion must reproduce the batch
        // information-form solution to rounding (1e-9 relative asked; measured about 1e-14).
        let n = 11;
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let x_true: Vec<f64> = (0..n).map(|_| normal(&mut rng)).collect();
        let x0: Vec<f64> = (0..n).map(|_| 0.5 * normal(&mut rng)).collect();
        let prior: Vec<f64> = (0..n).map(|_| rng.random_range(0.5..2.0)).collect();
        let d = data(12, 2000, 2, &x_true, &vec![1.0; n]);
        for lambda in [1.0, 0.995] {
            let mut rls = Rls::new(&x0, &prior, lambda).unwrap();
            run(&mut rls, &d);
            let (x, p) = batch(&d, &x0, Some(&prior), lambda);
            let (dx, dp) = differences(&rls, &x, &p);
            eprintln!("lambda {lambda}: x {dx:e}, P {dp:e}");
            assert!(
                dx < 1e-9 && dp < 1e-9,
                "lambda {lambda}: x {dx:e}, P {dp:e}"
            );
        }
    }

    #[test]
    fn a_huge_prior_gives_plain_least_squares() {
        // Plain least squares (no prior term at all) against a prior std of 300, 1.4e5 times
        // the final std (about 2.1e-3: 2000 updates of two unit-variance regressor rows with
        // noise variances near 0.0175). Two effects set how close they can be:
        // * the prior's pull, (std / prior)^2 = 5e-11 of the offset from the prior mean;
        // * the covariance form's cancellation in the first updates, P falling from prior^2
        //   to about 1e-3 in the measured directions: eps prior^2 of absolute error there,
        //   which stays in the information for good. It grows faster than prior^2.
        // Measured on these data (x, P relative): prior 10: 2.7e-8, 2.7e-8 (pull); 100:
        // 2.7e-10, 2.7e-10; 300: 3.0e-11, 7.4e-11; 1e3: 1.8e-11, 4.5e-10; 1e4: 1.9e-9,
        // 1.7e-7; 1e5: 1.4e-5, 1.2e-3 (cancellation). 300 is near the best of both.
        let n = 11;
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let x_true: Vec<f64> = (0..n).map(|_| normal(&mut rng)).collect();
        let d = data(22, 2000, 2, &x_true, &vec![1.0; n]);
        let (x, p) = batch(&d, &vec![0.0; n], None, 1.0);
        let mut rls = Rls::new(&vec![0.0; n], &vec![300.0; n], 1.0).unwrap();
        run(&mut rls, &d);
        let (dx, dp) = differences(&rls, &x, &p);
        eprintln!("prior 300: x {dx:e}, P {dp:e}");
        assert!(dx < 1e-9 && dp < 1e-9, "x {dx:e}, P {dp:e}");
    }

    #[test]
    fn forgetting_tracks_a_step_in_one_state() {
        // Three states, two measurements per update: z_1 = x_0 + c_k x_1, z_2 = x_2 + c_k x_1
        // with c_k = +-1 alternating, so each pair of updates brings the information
        // diag(2, 4, 2) / sigma^2 (no coupling) and both halves bring exactly the same.
        // x_1 steps from 1 to 2 halfway through 4000 updates.
        // * lambda = 1: least squares of a piecewise-constant state over equal information is
        //   the average, 1.5, with std sigma / sqrt(2 N).
        // * lambda = 0.99: weights lambda^j over an effective window of 1 / (1 - lambda) = 100
        //   updates; the weighted mean's variance is (sigma^2 / 2) (1 - lambda) / (1 + lambda),
        //   and the old value keeps a weight lambda^2000 = 2e-9.
        // Tolerance 5 std each; and each must miss the other's target by far more.
        let sigma = 0.1_f64;
        let updates = 4000_usize;
        let mut rng = ChaCha8Rng::seed_from_u64(31);
        let mut run_with = |lambda: f64| {
            let mut rls = Rls::new(&[0.0; 3], &[10.0; 3], lambda).unwrap();
            let mut scratch = RlsScratch::new(3, 2);
            for k in 0..updates {
                let c = if k % 2 == 0 { 1.0 } else { -1.0 };
                let x = [0.3, if k < updates / 2 { 1.0 } else { 2.0 }, -0.7];
                let h = [1.0, c, 0.0, 0.0, c, 1.0];
                let z = [
                    x[0] + c * x[1] + sigma * normal(&mut rng),
                    x[2] + c * x[1] + sigma * normal(&mut rng),
                ];
                rls.update(&h, &z, &[sigma * sigma; 2], &mut scratch)
                    .unwrap();
            }
            rls
        };
        let all = run_with(1.0);
        let std_all = sigma / (2.0 * updates as f64).sqrt();
        let lambda = 0.99;
        let tracked = run_with(lambda);
        let std_window = sigma * ((1.0 - lambda) / (2.0 * (1.0 + lambda))).sqrt();
        let (a, t) = (all.x()[1], tracked.x()[1]);
        eprintln!(
            "lambda 1: {a} (average 1.5, std {std_all:e}); lambda {lambda}: {t} (new 2, std {std_window:e})"
        );
        assert!((a - 1.5).abs() < 5.0 * std_all, "{a}");
        assert!((t - 2.0).abs() < 5.0 * std_window, "{t}");
        assert!((a - 2.0).abs() > 0.4 && (t - 1.5).abs() > 0.4);
        // The states that did not move stay put in both.
        for r in [&all, &tracked] {
            assert!((r.x()[0] - 0.3).abs() < 5.0 * std_window, "{:?}", r.x());
            assert!((r.x()[2] + 0.7).abs() < 5.0 * std_window, "{:?}", r.x());
        }
    }

    /// The correlation matrix of `p` (row-major `n x n`).
    fn correlation(p: &[f64], n: usize) -> DMatrix<f64> {
        DMatrix::from_fn(n, n, |i, j| {
            p[i * n + j] / (p[i * n + i] * p[j * n + j]).sqrt()
        })
    }

    #[test]
    fn the_covariance_stays_symmetric_positive_definite_with_badly_scaled_regressors() {
        // 1e5 updates, 11 states, regressor columns scaled from 1e-4 to 1e4 and priors from
        // 1e-2 to 1e2 crossed with them, two columns nearly collinear (they differ by 1e-3 of
        // one): P spans about 20 orders of magnitude and one correlation is near 1. P must
        // stay exactly symmetric and positive definite (Cholesky of its correlation matrix,
        // every 1000 updates), with and without forgetting; and with lambda = 1 it must stay
        // consistent with the estimate's actual error, (x - x_true)^T P^-1 (x - x_true)
        // below the 99.9 % point of chi^2(11), 31.3.
        let n = 11;
        let scales: Vec<f64> = (0..n).map(|j| 10f64.powf(-4.0 + 0.8 * j as f64)).collect();
        let prior: Vec<f64> = (0..n).map(|j| 10f64.powf(2.0 - 0.4 * j as f64)).collect();
        let x_true: Vec<f64> = prior.iter().map(|p| 0.3 * p).collect();
        for lambda in [1.0, 0.999] {
            let mut rng = ChaCha8Rng::seed_from_u64(41);
            let mut rls = Rls::new(&vec![0.0; n], &prior, lambda).unwrap();
            let mut scratch = RlsScratch::new(n, 2);
            let mut min_eig = f64::INFINITY;
            for k in 0..100_000 {
                let mut h: Vec<f64> = (0..2 * n)
                    .map(|i| normal(&mut rng) * scales[i % n])
                    .collect();
                for a in 0..2 {
                    h[a * n + 6] =
                        h[a * n + 5] * (scales[6] / scales[5]) * (1.0 + 1e-3 * normal(&mut rng));
                }
                let r = [1e-2_f64, 4e-2];
                let z: Vec<f64> = (0..2)
                    .map(|a| dot(&h[a * n..(a + 1) * n], &x_true) + r[a].sqrt() * normal(&mut rng))
                    .collect();
                rls.update(&h, &z, &r, &mut scratch).unwrap();
                if k % 1000 == 999 {
                    let p = rls.p();
                    for i in 0..n {
                        for j in 0..n {
                            assert_eq!(p[i * n + j].to_bits(), p[j * n + i].to_bits());
                        }
                    }
                    let c = correlation(p, n);
                    assert!(
                        c.clone().cholesky().is_some(),
                        "update {k}: not positive definite"
                    );
                    min_eig = min_eig.min(c.symmetric_eigenvalues().min());
                }
            }
            let p = DMatrix::from_row_slice(n, n, rls.p());
            let e = DVector::from_iterator(n, (0..n).map(|i| rls.x()[i] - x_true[i]));
            let nees = (e.transpose() * p.cholesky().unwrap().inverse() * &e)[(0, 0)];
            let diag: Vec<f64> = (0..n).map(|i| rls.p()[i * n + i]).collect();
            let span = diag.iter().copied().fold(0.0, f64::max)
                / diag.iter().copied().fold(f64::INFINITY, f64::min);
            eprintln!(
                "lambda {lambda}: smallest eigenvalue of the correlation {min_eig:e}, P diagonal spans {span:e}, NEES {nees}"
            );
            assert!(min_eig > 0.0);
            if lambda == 1.0 {
                assert!(nees < 31.3, "NEES {nees}");
            }
        }
    }

    /// An update's `h`, `z`, `r` and the error it must give.
    type Case = (Vec<f64>, Vec<f64>, Vec<f64>, RlsError);

    #[test]
    fn bad_input_is_an_error_and_changes_nothing() {
        use RlsError as E;
        assert_eq!(
            Rls::new(&[0.0; 2], &[1.0], 1.0),
            Err(E::Dimensions {
                what: "prior_std",
                expected: 2,
                found: 1
            })
        );
        for (prior, index) in [([1.0, 0.0], 1), ([-1.0, 1.0], 0), ([1.0, f64::INFINITY], 1)] {
            assert!(
                matches!(Rls::new(&[0.0; 2], &prior, 1.0), Err(E::BadPrior { index: i, .. }) if i == index),
                "{prior:?}"
            );
        }
        assert!(matches!(
            Rls::new(&[0.0; 2], &[f64::NAN, 1.0], 1.0),
            Err(E::BadPrior { index: 0, .. })
        ));
        for lambda in [0.0, -0.5, 1.0 + 1e-12, f64::NAN] {
            assert!(
                matches!(Rls::new(&[0.0], &[1.0], lambda), Err(E::BadForgetting(_))),
                "{lambda}"
            );
        }
        assert!(matches!(
            Rls::new(&[0.0, f64::NAN], &[1.0; 2], 1.0),
            Err(E::NotFinite {
                what: "x0",
                index: 1,
                ..
            })
        ));

        let mut rls = Rls::new(&[1.0, 2.0], &[1.0, 3.0], 0.9).unwrap();
        let before = rls.clone();
        let mut sc = RlsScratch::new(2, 1);
        let h = [1.0, 0.5, -1.0, 2.0];
        let cases: Vec<Case> = vec![
            (h.to_vec(), vec![], vec![], E::NoMeasurements),
            (
                h[..3].to_vec(),
                vec![0.0; 2],
                vec![1.0; 2],
                E::Dimensions {
                    what: "h",
                    expected: 4,
                    found: 3,
                },
            ),
            (
                h.to_vec(),
                vec![0.0; 2],
                vec![1.0],
                E::Dimensions {
                    what: "r_diag",
                    expected: 2,
                    found: 1,
                },
            ),
            (
                vec![1.0, 0.5, f64::NAN, 2.0],
                vec![0.0; 2],
                vec![1.0; 2],
                E::NotFinite {
                    what: "h",
                    index: 2,
                    value: f64::NAN,
                },
            ),
            (
                h.to_vec(),
                vec![0.0, f64::INFINITY],
                vec![1.0; 2],
                E::NotFinite {
                    what: "z",
                    index: 1,
                    value: f64::INFINITY,
                },
            ),
            (
                h.to_vec(),
                vec![0.0; 2],
                vec![f64::NEG_INFINITY, 1.0],
                E::NotFinite {
                    what: "r_diag",
                    index: 0,
                    value: f64::NEG_INFINITY,
                },
            ),
            (
                h.to_vec(),
                vec![0.0; 2],
                vec![1.0, -1e-3],
                E::NegativeVariance {
                    index: 1,
                    value: -1e-3,
                },
            ),
        ];
        for (h, z, r, want) in cases {
            let got = rls.update(&h, &z, &r, &mut sc).unwrap_err();
            // NaN != NaN: compare the messages.
            assert_eq!(got.to_string(), want.to_string());
            assert_eq!(rls, before);
        }
        // Two identical measurements without noise: S is singular.
        let e = rls
            .update(&[1.0, 0.5, 1.0, 0.5], &[0.0; 2], &[0.0; 2], &mut sc)
            .unwrap_err();
        assert!(matches!(e, E::NotPositiveDefinite { index: 1, .. }), "{e}");
        // A regressor of zeros without noise: S = 0.
        let e = rls
            .update(&[0.0, 0.0], &[1.0], &[0.0], &mut sc)
            .unwrap_err();
        assert!(matches!(e, E::NotPositiveDefinite { index: 0, .. }), "{e}");
        assert_eq!(rls, before);
        // A good update after the failures works, and matches a fresh estimator's.
        rls.update(&h, &[0.3, -0.2], &[0.5, 0.5], &mut sc).unwrap();
        let mut fresh = before.clone();
        fresh
            .update(&h, &[0.3, -0.2], &[0.5, 0.5], &mut RlsScratch::new(2, 2))
            .unwrap();
        assert_eq!(rls, fresh);
    }

    #[test]
    fn one_scalar_update_matches_the_textbook_formulas() {
        // n = 2, m = 1 by hand: S = h P h^T + lambda r, K = P h^T / S, P' = (P - K h P) / lambda,
        // and the innovation variance S / lambda.
        let (lambda, r) = (0.8, 0.25);
        let mut rls = Rls::new(&[1.0, -1.0], &[2.0, 0.5], lambda).unwrap();
        let mut sc = RlsScratch::new(2, 1);
        let h = [0.6, 1.5];
        rls.update(&h, &[2.0], &[r], &mut sc).unwrap();
        let p = [4.0, 0.0, 0.0, 0.25];
        let ph = [p[0] * h[0], p[3] * h[1]];
        let s = h[0] * ph[0] + h[1] * ph[1] + lambda * r;
        let k = [ph[0] / s, ph[1] / s];
        let e = 2.0 - (h[0] - h[1]);
        assert!((sc.innovation()[0] - e).abs() < 1e-15);
        assert!((sc.innovation_variance()[0] - s / lambda).abs() < 1e-14);
        let want_x = [1.0 + k[0] * e, -1.0 + k[1] * e];
        let want_p = [
            (p[0] - k[0] * ph[0]) / lambda,
            -k[0] * ph[1] / lambda,
            -k[1] * ph[0] / lambda,
            (p[3] - k[1] * ph[1]) / lambda,
        ];
        for (got, want) in rls.x().iter().zip(want_x) {
            assert!((got - want).abs() < 1e-14, "{:?}", rls.x());
        }
        for (got, want) in rls.p().iter().zip(want_p) {
            assert!((got - want).abs() < 1e-14, "{:?}", rls.p());
        }
        assert!((rls.std(1) - want_p[3].sqrt()).abs() < 1e-15);
    }
}
