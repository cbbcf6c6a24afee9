//! Coning and sculling: from the body-frame increments of the samples of one update interval
//! to its rotation vector `phi` (body at the end relative to the body at the start) and its
//! velocity increment `dv_sf = int C_{b(t)}^{b(0)} f^b dt` in the start body frame
//! (PSINS `cnscl`, methods.md 3.0).
//!
//! * [`two_sample`]: methods.md 3.0 exactly: the polynomial two-sample coning and sculling
//!   plus the second-order rotation term `(1/6) dtheta x (dtheta x dv)`.
//! * [`Poly`] (the default, four samples per update): the rate and the specific force are
//!   taken as the polynomials of degree `N - 1` through the `N` sample increments (cubics at
//!   `N = 4`), and the attitude and velocity of that model are integrated in closed form.
//!
//! # Why the two-sample update is not enough at 200 Hz
//!
//! On the dual-axis turntable (inner rate `w1` about `z_b`, outer `w2` about the outer axis,
//! which is fixed in the n-frame) the body rate is a large spin plus a transverse rate of size
//! `w2` that turns with the spin. Write the update's rate as its mean `A = sum dtheta` plus a
//! variation `delta(u) = B (u - 1/2) + C ((u - 1/2)^2 - 1/12) + D (u - 1/2)^3 + ...` over the
//! normalised time `u` in `[0, 1]` of the update interval `T`. The two-sample update is exact
//! to second order, but misses three terms of order `w1^4 w2 T^5`: the third-order terms
//! `|A|^2 A x B / 720` and `A x (A x C) / 360`, and the coning error of the cubic part,
//! `A x D / 480`. All three lie along the outer axis and sum, `(4 + 4 - 1) / 2880`, to a tilt
//! drift of `(7/2880) w1^4 w2 T^4` per second about it: 3.1e-12 rad/s at 60 and 6 deg/s and
//! T = 10 ms, 3.7e-4 arcsec in 600 s, and through gravity a North velocity that grows as
//! `t^2`. Sculling terms of the same family (`A B f`, order `T^4` per update) add a velocity
//! error growing as `T^3`: 1.9e-5 m/s after 600 s in all (methods.md 3.0), 19 times the
//! sanity limit of methods.md 9. The tests check the drift formula and the `T^4` law.
//!
//! # The polynomial update
//!
//! With `E(u) = exp([A u x])` (the mean rotation) the body attitude relative to the start
//! is `C(u) = C'(u) E(u)` with `C'` the rotation left by the variation:
//!
//! ```text
//! C'(u) = I + [psi x] + [psi x]^2/2,  psi = eps + Q/2,  eps(u) = int_0^u E(s) delta(s) ds,
//! Q(u) = int_0^u dalpha x delta ds,  dalpha(u) = int_0^u delta
//! phi  = A + J^-1(A) eps(1) + (1/2) int dalpha x delta du + [third order, A delta delta]
//! dv   = int E f du + int eps x (E f) du + (1/2) int dalpha x (dalpha x V) du + (1/2) int Q du x V
//! J^-1(A) = I - [A x]/2 + b [A x]^2,  b = 1/12 + |A|^2/720 + |A|^4/30240
//! ```
//!
//! (`J` the left Jacobian of SO(3), `f` the specific force, `V` its sum). With polynomial
//! `delta` and `f` every integral is a finite sum of moments `int u^k x du` of the sample
//! increments, and `eps(1) = sum_k [A x]^k m_k / k!`. Kept: every power of `[A x]` to the
//! fifth (to `|A|^5` relative in every series, the first dropped term being `|A|^6 / 720`,
//! 1e-13 at 0.021 rad per 20-ms update), all terms of second order in the variation, and in
//! the attitude the third-order `A delta delta` terms (Bortz's equation by Picard iteration),
//! whose part along the transverse mean rate is secular on the turntable. Dropped: terms of
//! third order in the variation and, in the velocity, those of order `A delta^2`. On the
//! turntable the update is then exact to 1e-14 rad and 1e-13 m/s per update (tests: against
//! Runge-Kutta on the same polynomial model, and on exact increments of the turntable motion
//! and of classic coning, whose drift falls as `(w T)^6` instead of the two-sample
//! `(w T)^4`).
//!
//! Both algorithms assume equal sample intervals within an update.

use std::ops::{Add, Mul, Sub};

use super::attitude::Vec3;

/// The arithmetic the polynomial update is written in: `f64`, or [`Lanes`] of independent
/// updates.
pub(super) trait Real:
    Copy + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + Mul<f64, Output = Self>
{
    fn splat(x: f64) -> Self;
}

impl Real for f64 {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        x
    }
}

/// Updates computed together by [`Poly::update_n`]: four `f64`, two SSE2 or one AVX register.
pub(super) const LANES: usize = 4;

/// One value per lane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Lanes(pub [f64; LANES]);

impl Real for Lanes {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        Lanes([x; LANES])
    }
}

impl Add for Lanes {
    type Output = Self;
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        Lanes(std::array::from_fn(|i| self.0[i] + o.0[i]))
    }
}

impl Sub for Lanes {
    type Output = Self;
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        Lanes(std::array::from_fn(|i| self.0[i] - o.0[i]))
    }
}

impl Mul for Lanes {
    type Output = Self;
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        Lanes(std::array::from_fn(|i| self.0[i] * o.0[i]))
    }
}

impl Mul<f64> for Lanes {
    type Output = Self;
    #[inline(always)]
    fn mul(self, o: f64) -> Self {
        Lanes(std::array::from_fn(|i| self.0[i] * o))
    }
}

#[inline(always)]
fn add<T: Real>(a: [T; 3], b: [T; 3]) -> [T; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[inline(always)]
fn sub<T: Real>(a: [T; 3], b: [T; 3]) -> [T; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline(always)]
fn scale<T: Real>(a: [T; 3], s: f64) -> [T; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// `a * s` with a per-lane factor.
#[inline(always)]
fn mul<T: Real>(s: T, a: [T; 3]) -> [T; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// `a + s b`.
#[inline(always)]
fn axpy<T: Real>(a: [T; 3], s: f64, b: [T; 3]) -> [T; 3] {
    [a[0] + b[0] * s, a[1] + b[1] * s, a[2] + b[2] * s]
}

#[inline(always)]
fn cross<T: Real>(a: [T; 3], b: [T; 3]) -> [T; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline(always)]
fn dot<T: Real>(a: [T; 3], b: [T; 3]) -> T {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The highest number of samples per update of [`Poly`].
pub const MAX_SAMPLES: usize = 4;

/// Powers of `[A x]` kept in the series of the attitude and of the velocity's first term
/// (the first dropped term is `|A|^6 / 6!` relative, 1e-13 at 0.021 rad per update).
const ORDER: usize = 5;

/// Highest moment of the velocity's second term, whose `r`-th piece starts at `|A|^(r-2)`
/// relative: `r + k <= SCULL` cuts it at the same `|A|^5` relative order.
const SCULL: usize = 5;

/// `1 / n!` for `n = 0..=7`.
const INV_FACT: [f64; 8] = [
    1.0,
    1.0,
    0.5,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5040.0,
];

/// Two-sample coning and sculling (methods.md 3.0, PSINS `cnscl` with two subsamples, plus
/// the second-order rotation term). One sample (a remainder) gives the single-sample update,
/// which is exact for a constant rate and specific force.
///
/// ```text
/// phi   = dth1 + dth2 + (2/3) dth1 x dth2
/// dv_sf = dv + (1/2) dth x dv + (2/3)(dth1 x dv2 + dv1 x dth2) + (1/6) dth x (dth x dv)
/// ```
pub fn two_sample(dtheta: &[Vec3], dv: &[Vec3]) -> (Vec3, Vec3) {
    debug_assert!(matches!(dtheta.len(), 1 | 2) && dv.len() == dtheta.len());
    let (th, v, cone, scull) = if let ([t1, t2], [v1, v2]) = (dtheta, dv) {
        (
            add(*t1, *t2),
            add(*v1, *v2),
            scale(cross(*t1, *t2), 2.0 / 3.0),
            scale(add(cross(*t1, *v2), cross(*v1, *t2)), 2.0 / 3.0),
        )
    } else {
        (dtheta[0], dv[0], [0.0; 3], [0.0; 3])
    };
    let rot = scale(cross(th, v), 0.5);
    let second = scale(cross(th, cross(th, v)), 1.0 / 6.0);
    (add(th, cone), add(add(v, rot), add(scull, second)))
}

/// The polynomial algorithm for one number `n` of samples per update: the map from the
/// sample increments to the polynomial coefficients (on `u` in `[0, 1]`) and their moments.
/// Built once per navigation run.
#[derive(Debug, Clone, PartialEq)]
pub struct Poly {
    n: usize,
    /// `c_p = sum_j fit[p][j] x_j`: the polynomial `sum_p c_p u^p` whose integral over cell
    /// `j` (`[j/n, (j+1)/n]`) is the increment `x_j`.
    fit: [[f64; MAX_SAMPLES]; MAX_SAMPLES],
    /// `int u^k (sum_p c_p u^p) du = sum_j moment[k][j] x_j`.
    moment: [[f64; MAX_SAMPLES]; SCULL + 1],
}

impl Poly {
    /// # Panics
    /// If `n` is 0 or more than [`MAX_SAMPLES`].
    pub fn new(n: usize) -> Self {
        assert!((1..=MAX_SAMPLES).contains(&n), "{n} samples per update");
        // Cell integrals of the monomials: P[j][p] = ((j+1)^(p+1) - j^(p+1)) / ((p+1) n^(p+1)),
        // inverted by Gauss-Jordan elimination with partial pivoting (at most 4 x 4 and well
        // conditioned: the inverse is exact to a few units of rounding).
        let nf = n as f64;
        let mut a = [[0.0; 2 * MAX_SAMPLES]; MAX_SAMPLES];
        for (j, row) in a.iter_mut().enumerate().take(n) {
            let (j0, j1) = (j as f64, j as f64 + 1.0);
            for (p, x) in row.iter_mut().enumerate().take(n) {
                let e = p as i32 + 1;
                *x = (j1.powi(e) - j0.powi(e)) / (f64::from(e) * nf.powi(e));
            }
            row[n + j] = 1.0;
        }
        for c in 0..n {
            let pivot = (c..n)
                .max_by(|&x, &y| a[x][c].abs().total_cmp(&a[y][c].abs()))
                .unwrap_or(c);
            a.swap(c, pivot);
            let d = a[c][c];
            for x in &mut a[c] {
                *x /= d;
            }
            let pivot_row = a[c];
            for (r, row) in a.iter_mut().enumerate().take(n) {
                if r != c {
                    let f = row[c];
                    for (x, y) in row.iter_mut().zip(pivot_row) {
                        *x -= f * y;
                    }
                }
            }
        }
        let mut fit = [[0.0; MAX_SAMPLES]; MAX_SAMPLES];
        for (p, row) in fit.iter_mut().enumerate().take(n) {
            row[..n].copy_from_slice(&a[p][n..2 * n]);
        }
        let mut moment = [[0.0; MAX_SAMPLES]; SCULL + 1];
        for (k, row) in moment.iter_mut().enumerate() {
            for (j, x) in row.iter_mut().enumerate().take(n) {
                *x = (0..n).map(|p| fit[p][j] / (k + p + 1) as f64).sum();
            }
        }
        Self { n, fit, moment }
    }

    /// Samples per update.
    pub fn samples(&self) -> usize {
        self.n
    }

    /// The classical polynomial coning weights: `(1/2) int alpha x omega du =
    /// sum_{i<j} w_ij dth_i x dth_j` (PSINS's polynomial, not its optimal, coefficients:
    /// 2/3 for two samples; 33/80, 57/80 for three; 736/945, 334/945, 526/945, 654/945 for
    /// four). For tests and documentation; the update uses the coefficient form.
    pub fn coning_weights(&self) -> Vec<(usize, usize, f64)> {
        let n = self.n;
        let mut out = Vec::new();
        for i in 0..n {
            for j in i + 1..n {
                let mut w = 0.0;
                for p in 0..n {
                    for q in 0..n {
                        let s = coning_coefficient(p, q) - coning_coefficient(q, p);
                        w += self.fit[p][i] * s * self.fit[q][j];
                    }
                }
                out.push((i, j, w));
            }
        }
        out
    }

    /// Rotation vector and velocity increment of one update from its [`Poly::samples`]
    /// samples (see the module doc for the expansion).
    ///
    /// # Panics
    /// If a slice's length is not [`Poly::samples`].
    #[inline]
    pub fn update(&self, dtheta: &[Vec3], dv: &[Vec3]) -> (Vec3, Vec3) {
        assert!(dtheta.len() == self.n && dv.len() == self.n);
        match self.n {
            1 => self.update_n::<1, f64>(&[dtheta[0]], &[dv[0]]),
            2 => self.update_n::<2, f64>(&[dtheta[0], dtheta[1]], &[dv[0], dv[1]]),
            3 => {
                self.update_n::<3, f64>(&[dtheta[0], dtheta[1], dtheta[2]], &[dv[0], dv[1], dv[2]])
            }
            _ => self.update_n::<4, f64>(
                &[dtheta[0], dtheta[1], dtheta[2], dtheta[3]],
                &[dv[0], dv[1], dv[2], dv[3]],
            ),
        }
    }

    /// [`Poly::update`] for `N = self.n` samples, with every loop bound known to the
    /// compiler (straight-line code), in `f64` for one update or in [`Lanes`] for several
    /// independent updates at once (the same operations on every lane, which the compiler
    /// turns into SIMD instructions).
    #[inline(always)]
    pub(super) fn update_n<const N: usize, T: Real>(
        &self,
        dtheta: &[[T; 3]; N],
        dv: &[[T; 3]; N],
    ) -> ([T; 3], [T; 3]) {
        debug_assert_eq!(N, self.n);
        let zero = [T::splat(0.0); 3];
        let a = dtheta[1..].iter().fold(dtheta[0], |s, x| add(s, *x));
        let v = dv[1..].iter().fold(dv[0], |s, x| add(s, *x));
        // Rate variation delta(u) = sum_p d_p u^p, fitted to the deviations of the
        // increments from their mean (a constant rate then has exactly d = 0).
        let mean = scale(a, 1.0 / N as f64);
        let dev: [[T; 3]; N] = std::array::from_fn(|j| sub(dtheta[j], mean));
        let lin = |w: &[f64; MAX_SAMPLES], x: &[[T; 3]; N]| {
            let mut s = scale(x[0], w[0]);
            for j in 1..N {
                s = axpy(s, w[j], x[j]);
            }
            s
        };
        let d: [[T; 3]; N] = std::array::from_fn(|p| lin(&self.fit[p], &dev));
        // Moments m_k = int u^k delta du (m_0 = 0) and F_k = int u^k f du (F_0 = v).
        let m: [[T; 3]; ORDER + 1] = std::array::from_fn(|k| {
            if k == 0 {
                zero
            } else {
                lin(&self.moment[k], &dev)
            }
        });
        let fm: [[T; 3]; SCULL + 1] =
            std::array::from_fn(|k| if k == 0 { v } else { lin(&self.moment[k], dv) });

        // Attitude, first order in delta: eps(1) = sum_k [A x]^k m_k / k! (Horner, to k = 5).
        let mut x = scale(m[ORDER], INV_FACT[ORDER]);
        for k in (1..ORDER).rev() {
            x = axpy(cross(a, x), INV_FACT[k], m[k]);
        }
        let eps = cross(a, x);
        let s = dot(a, a);
        let b = T::splat(1.0 / 12.0) + s * (T::splat(1.0 / 720.0) + s * (1.0 / 30_240.0));
        let a_eps = cross(a, eps);
        let first = add(eps, add(scale(a_eps, -0.5), mul(b, cross(a, a_eps))));
        // Second order in delta, (1/2) int dalpha x delta, and third order, A delta delta.
        let mut cone = zero;
        let mut u_acc = zero;
        let mut third = zero;
        let mut q_int = zero; // int Q du, for the velocity
        for p in 0..N {
            // V_COEFFICIENT[p][0] = 0.
            let mut y = zero;
            for q in 1..N {
                y = axpy(y, V_COEFFICIENT[p][q], d[q]);
            }
            for q in p + 1..N {
                let dd = cross(d[p], d[q]);
                cone = axpy(cone, CONING[p][q], dd);
                u_acc = axpy(u_acc, U_COEFFICIENT[p][q], dd);
                q_int = axpy(q_int, Q_COEFFICIENT[p][q], dd);
            }
            if N > 1 {
                third = add(third, cross(d[p], cross(a, y)));
            }
        }
        let third = add(third, cross(a, u_acc));
        let phi = add(add(a, first), add(cone, third));

        // Velocity, first term: int E f du = sum_k [A x]^k F_k / k! (Horner, to k = 5).
        let mut y = scale(fm[ORDER], INV_FACT[ORDER]);
        for k in (1..ORDER).rev() {
            y = axpy(cross(a, y), INV_FACT[k], fm[k]);
        }
        let term1 = add(v, cross(a, y));

        // Second term: int eps(u) x g(u) du with eps(u) = sum_r e_r u^r / r and
        // g(u) = E(u) f(u):
        //   e_r = sum_{k+p+1=r} [A x]^k d_p / k!,
        //   int eps x g du = sum_r e_r x G_r / r,   G_r = int u^r g du = sum_k [A x]^k F_{r+k} / k!.
        // Each d_p is of order p + 1 in the update interval (d_0 of order 2), so e_r is of
        // order r, and the k-th term of G_r of order k + 1: terms to order 6 are kept
        // (r <= 5, k <= 5 - r); the first dropped ones are below 1e-14 of |dv| at the
        // turntable's rates.
        let mut e = [zero; SCULL];
        for p in 0..N {
            let mut x = d[p];
            for k in 0..SCULL - p {
                e[k + p] = axpy(e[k + p], INV_FACT[k], x);
                if k + 1 < SCULL - p {
                    x = cross(a, x);
                }
            }
        }
        let mut term2 = zero;
        for r in 1..=SCULL {
            let mut g = scale(fm[SCULL], INV_FACT[SCULL - r]);
            for k in (0..SCULL - r).rev() {
                g = axpy(cross(a, g), INV_FACT[k], fm[r + k]);
            }
            term2 = axpy(term2, 1.0 / r as f64, cross(e[r - 1], g));
        }
        // Second order in delta (first order in A dropped, and f taken as its mean):
        // C'(u) = I + [(dalpha + Q/2) x] + [dalpha x]^2 / 2 with Q(u) = int_0^u dalpha x delta,
        // so dv gains (1/2) int dalpha x (dalpha x V) du + (1/2) (int Q du) x V.
        let mut quad = zero;
        if N > 1 {
            let dxv: [[T; 3]; N] = std::array::from_fn(|q| cross(d[q], v));
            for p in 0..N {
                let mut y = zero;
                for q in 0..N {
                    y = axpy(y, SQUARE[p][q], dxv[q]);
                }
                quad = add(quad, cross(d[p], y));
            }
            quad = axpy(scale(quad, 0.5), 0.5, cross(q_int, v));
        }
        (phi, add(add(term1, term2), quad))
    }
}

/// `int_0^1 (u^(p+1) / (p+1)) u^q du / 2`: the weight of `c_p x c_q` in
/// `(1/2) int alpha x omega du` with `omega = sum c_p u^p`, `alpha = sum c_p u^(p+1)/(p+1)`.
const fn coning_coefficient(p: usize, q: usize) -> f64 {
    1.0 / (2 * (p + 1) * (p + q + 2)) as f64
}

/// Weight of `A x (d_p x d_q)` in the third-order rotation-vector term (Bortz's equation by
/// Picard iteration, `int [beta x omega / 4 + alpha x (alpha x omega) / 12] du` with
/// `beta = int alpha x omega`): its part linear in `A` and quadratic in `delta`.
const fn u_coefficient(p: usize, q: usize) -> f64 {
    let (p1, s2, s3) = ((p + 1) as f64, (p + q + 2) as f64, (p + q + 3) as f64);
    -1.0 / (4.0 * p1 * s2 * s3) + 1.0 / (12.0 * p1 * s3)
}

/// Weight of `d_p x (A x d_q)` in the same term.
const fn v_coefficient(p: usize, q: usize) -> f64 {
    let (p1, qf, q1, q2, s3) = (
        (p + 1) as f64,
        q as f64,
        (q + 1) as f64,
        (q + 2) as f64,
        (p + q + 3) as f64,
    );
    qf / (12.0 * p1 * q1 * s3) - qf / (4.0 * q1 * q2 * s3)
}

/// Weight of `d_p x d_q` in `int_0^1 Q du`, `Q(u) = int_0^u dalpha x delta ds`.
const fn q_coefficient(p: usize, q: usize) -> f64 {
    1.0 / ((p + 1) * (p + q + 2) * (p + q + 3)) as f64
}

/// Weight of `d_p x (d_q x V)` in `int_0^1 dalpha x (dalpha x V) du`.
const fn square_coefficient(p: usize, q: usize) -> f64 {
    1.0 / ((p + 1) * (q + 1) * (p + q + 3)) as f64
}

/// The weight tables of the update: `f(p, q) - f(q, p)` for `p < q` (the antisymmetric
/// weight of `x_p x x_q`, 0 elsewhere), or `f(p, q)` everywhere.
macro_rules! weight_table {
    ($f:ident, $antisymmetric:expr) => {{
        let mut out = [[0.0; MAX_SAMPLES]; MAX_SAMPLES];
        let mut p = 0;
        while p < MAX_SAMPLES {
            let mut q = 0;
            while q < MAX_SAMPLES {
                out[p][q] = if !$antisymmetric {
                    $f(p, q)
                } else if q > p {
                    $f(p, q) - $f(q, p)
                } else {
                    0.0
                };
                q += 1;
            }
            p += 1;
        }
        out
    }};
}

const CONING: [[f64; MAX_SAMPLES]; MAX_SAMPLES] = weight_table!(coning_coefficient, true);
const U_COEFFICIENT: [[f64; MAX_SAMPLES]; MAX_SAMPLES] = weight_table!(u_coefficient, true);
const V_COEFFICIENT: [[f64; MAX_SAMPLES]; MAX_SAMPLES] = weight_table!(v_coefficient, false);
const Q_COEFFICIENT: [[f64; MAX_SAMPLES]; MAX_SAMPLES] = weight_table!(q_coefficient, true);
const SQUARE: [[f64; MAX_SAMPLES]; MAX_SAMPLES] = weight_table!(square_coefficient, false);

#[cfg(test)]
mod tests {
    use super::super::attitude::{
        Quat, attitude_error, quat_mul, quat_normalize, quat_rotate, quat_to_dcm, quat_to_rotvec,
        rotvec_to_quat,
    };
    use super::*;
    use crate::kernels::simulate::geometry::{mat_mul, rot_x, rot_z};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn norm(v: Vec3) -> f64 {
        dot(v, v).sqrt()
    }

    /// Polynomial coefficients of the increments (the same fit the update uses).
    fn coefficients(poly: &Poly, x: &[Vec3]) -> Vec<Vec3> {
        (0..poly.n)
            .map(|p| {
                x.iter()
                    .zip(&poly.fit[p])
                    .fold([0.0; 3], |s, (xj, w)| axpy(s, *w, *xj))
            })
            .collect()
    }

    /// The slow, obvious oracle: the same polynomial model of rate and specific force,
    /// integrated by classical Runge-Kutta in `steps` substeps (`q' = q omega / 2`,
    /// `v' = C(q) f`).
    fn reference(poly: &Poly, dtheta: &[Vec3], dv: &[Vec3], steps: usize) -> (Vec3, Vec3) {
        let c = coefficients(poly, dtheta);
        let f = coefficients(poly, dv);
        let eval = |cs: &[Vec3], u: f64| cs.iter().rev().fold([0.0; 3], |s, cp| axpy(*cp, u, s));
        let deriv = |q: Quat, u: f64| -> (Quat, Vec3) {
            let w = eval(&c, u);
            let dq = quat_mul(q, [0.0, w[0], w[1], w[2]]);
            (
                dq.map(|x| 0.5 * x),
                quat_rotate(quat_normalize(q), eval(&f, u)),
            )
        };
        let qadd = |q: Quat, s: f64, d: Quat| -> Quat { std::array::from_fn(|i| q[i] + s * d[i]) };
        let vadd = |v: Vec3, s: f64, d: Vec3| axpy(v, s, d);
        let mut q: Quat = [1.0, 0.0, 0.0, 0.0];
        let mut v = [0.0; 3];
        let h = 1.0 / steps as f64;
        for i in 0..steps {
            let u = i as f64 * h;
            let (k1, l1) = deriv(q, u);
            let (k2, l2) = deriv(qadd(q, 0.5 * h, k1), u + 0.5 * h);
            let (k3, l3) = deriv(qadd(q, 0.5 * h, k2), u + 0.5 * h);
            let (k4, l4) = deriv(qadd(q, h, k3), u + h);
            q = std::array::from_fn(|j| q[j] + h / 6.0 * (k1[j] + 2.0 * (k2[j] + k3[j]) + k4[j]));
            let l = vadd(vadd(l1, 2.0, add(l2, l3)), 1.0, l4);
            v = vadd(v, h / 6.0, l);
        }
        (quat_to_rotvec(quat_normalize(q)), v)
    }

    fn random_vec(rng: &mut ChaCha8Rng, size: f64) -> Vec3 {
        std::array::from_fn(|_| rng.random_range(-size..size))
    }

    #[test]
    fn fit_reproduces_cell_integrals_and_the_known_coning_weights() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for n in 1..=MAX_SAMPLES {
            let poly = Poly::new(n);
            assert_eq!(poly.samples(), n);
            let x: Vec<Vec3> = (0..n).map(|_| random_vec(&mut rng, 1.0)).collect();
            let c = coefficients(&poly, &x);
            for (j, xj) in x.iter().enumerate() {
                // Integral of sum c_p u^p over [j/n, (j+1)/n].
                let (u0, u1) = (j as f64 / n as f64, (j + 1) as f64 / n as f64);
                let mut got = [0.0; 3];
                for (p, cp) in c.iter().enumerate() {
                    let e = p as i32 + 1;
                    got = axpy(got, (u1.powi(e) - u0.powi(e)) / f64::from(e), *cp);
                }
                assert!(norm(sub(got, *xj)) < 1e-14, "n {n} cell {j}");
                // The moments are those of the polynomial.
                for k in 0..=ORDER {
                    let want = c.iter().enumerate().fold([0.0; 3], |s, (p, cp)| {
                        axpy(s, 1.0 / (k + p + 1) as f64, *cp)
                    });
                    let got = x
                        .iter()
                        .zip(&poly.moment[k])
                        .fold([0.0; 3], |s, (xj, w)| axpy(s, *w, *xj));
                    assert!(norm(sub(got, want)) < 1e-14);
                }
            }
        }
        // PSINS / Ignagni polynomial coning weights.
        let close = |w: f64, want: f64| (w - want).abs() < 1e-13;
        let w2 = Poly::new(2).coning_weights();
        assert!(w2.len() == 1 && close(w2[0].2, 2.0 / 3.0), "{w2:?}");
        let w3 = Poly::new(3).coning_weights();
        let want3 = [
            (0, 1, 57.0 / 80.0),
            (0, 2, 33.0 / 80.0),
            (1, 2, 57.0 / 80.0),
        ];
        for (got, want) in w3.iter().zip(want3) {
            assert!(
                got.0 == want.0 && got.1 == want.1 && close(got.2, want.2),
                "{w3:?}"
            );
        }
        let w4 = Poly::new(4).coning_weights();
        let want4 = [736.0, 334.0, 526.0, 654.0, 334.0, 736.0].map(|x| x / 945.0);
        for (got, want) in w4.iter().zip(want4) {
            assert!(close(got.2, want), "{w4:?}");
        }
    }

    #[test]
    fn two_sample_is_its_formula_and_agrees_with_the_polynomial_to_second_order() {
        // The formula, on hand-checkable increments.
        let (p, v) = two_sample(
            &[[1e-3, 0.0, 0.0], [0.0, 2e-3, 0.0]],
            &[[0.0, 0.1, 0.0], [0.0, 0.0, 0.2]],
        );
        // phi = (1e-3, 2e-3, 0) + (2/3)(2e-6 z).
        assert_eq!(p, [1e-3, 2e-3, 2.0 / 3.0 * 2e-6]);
        // dth = (1e-3, 2e-3, 0), dv = (0, 0.1, 0.2): rotation (1/2) dth x dv = (2e-4, -1e-4, 5e-5);
        // sculling (2/3)(dth1 x dv2 + dv1 x dth2) = (2/3)(-2e-4 y + 0) = (0, -1.333e-4, 0);
        // second order (1/6) dth x (dth x dv).
        let th = [1e-3, 2e-3, 0.0];
        let dvt = [0.0, 0.1, 0.2];
        let want = add(
            add(dvt, add([2e-4, -1e-4, 5e-5], [0.0, -2.0 / 3.0 * 2e-4, 0.0])),
            scale(cross(th, cross(th, dvt)), 1.0 / 6.0),
        );
        assert!(norm(sub(v, want)) < 1e-18, "{v:?} vs {want:?}");
        let (p1, v1) = two_sample(&[[1e-3, 0.0, 0.0]], &[[0.0, 0.1, 0.0]]);
        assert_eq!(p1, [1e-3, 0.0, 0.0]);
        assert!((v1[1] - 0.1 * (1.0 - 1e-6 / 6.0)).abs() < 1e-18 && (v1[2] - 0.5e-4).abs() < 1e-18);
        // Against the two-sample polynomial update: the same terms to second order, so the
        // differences shrink as the cube of the increments (halving them divides the
        // difference by 8).
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let poly = Poly::new(2);
        for _ in 0..20 {
            let t: Vec<Vec3> = (0..2).map(|_| random_vec(&mut rng, 1e-2)).collect();
            let v: Vec<Vec3> = (0..2).map(|_| random_vec(&mut rng, 1e-2)).collect();
            let diff = |s: f64| {
                let ts: Vec<Vec3> = t.iter().map(|x| scale(*x, s)).collect();
                let vs: Vec<Vec3> = v.iter().map(|x| scale(*x, s)).collect();
                let (pa, va) = two_sample(&ts, &vs);
                let (pb, vb) = poly.update(&ts, &vs);
                (norm(sub(pa, pb)), norm(sub(va, vb)))
            };
            let (p1, v1) = diff(1.0);
            let (p2, v2) = diff(0.5);
            assert!(p1 < 1e-6 && v1 < 1e-6, "{p1:e} {v1:e}");
            assert!((p1 / p2 - 8.0).abs() < 0.2, "phi ratio {}", p1 / p2);
            assert!((v1 / v2 - 8.0).abs() < 0.2, "dv ratio {}", v1 / v2);
        }
    }

    #[test]
    fn constant_rate_is_exact() {
        // Constant rate A and a body-fixed specific force: phi = A, and
        // dv = (I + (1 - cos a)/a^2 [A x] + (a - sin a)/a^3 [A x]^2) V.
        let mut rng = ChaCha8Rng::seed_from_u64(14);
        for n in 1..=MAX_SAMPLES {
            let poly = Poly::new(n);
            for _ in 0..20 {
                let a = random_vec(&mut rng, 0.006);
                let vv = random_vec(&mut rng, 0.2);
                let t = vec![scale(a, 1.0 / n as f64); n];
                let dv = vec![scale(vv, 1.0 / n as f64); n];
                let (p, d) = poly.update(&t, &dv);
                assert!(norm(sub(p, a)) <= 1e-17, "{p:?} {a:?}");
                let an = norm(a);
                let c1 = 2.0 * (0.5 * an).sin().powi(2) / (an * an);
                let c2 = (an - an.sin()) / (an * an * an);
                let want = add(
                    add(vv, scale(cross(a, vv), c1)),
                    scale(cross(a, cross(a, vv)), c2),
                );
                // Exact but for the series cut after |A|^5 (first dropped term |A|^6 / 7!) and
                // the rounding of the closed form (a - sin a loses 11 digits).
                let tol = norm(vv) * (an.powi(6) / 720.0 + 2e-15);
                assert!(norm(sub(d, want)) < tol, "n {n}: {:e}", norm(sub(d, want)));
            }
        }
    }

    /// Increments of a seeded smooth motion over one update (u in [0, 1]): a spin of `spin`
    /// rad per update about a random axis plus variations of `wobble` rad per update at
    /// frequencies of 0.5 to 2 times the spin (as on the turntable, where the transverse rate
    /// turns with the spin), and a specific force of 0.2 m/s per update with variations.
    /// The frequencies must scale with the spin: the update's series cut counts the variation's
    /// `p`-th polynomial coefficient as of order `p + 1` in the update interval, which a
    /// variation much faster than the spin breaks (at 0.1 to 0.5 rad per update and a spin of
    /// 0.02 rad the dropped `[A x]^2 d_3` terms reach 2e-12 of the velocity increment).
    fn smooth_update(
        rng: &mut ChaCha8Rng,
        n: usize,
        spin: f64,
        wobble: f64,
    ) -> (Vec<Vec3>, Vec<Vec3>) {
        let axis = random_vec(rng, 1.0);
        let axis = scale(axis, spin / norm(axis));
        let amp = random_vec(rng, wobble);
        let freq: Vec3 = std::array::from_fn(|_| spin * rng.random_range(0.5..2.0));
        let phase: Vec3 = std::array::from_fn(|_| rng.random_range(0.0..6.0));
        let g = random_vec(rng, 0.2);
        let ga = random_vec(rng, 0.02);
        let h = 1.0 / n as f64;
        let cell = |j: usize, base: &Vec3, amp: &Vec3, sine: bool| -> Vec3 {
            let (u0, u1) = (j as f64 * h, (j + 1) as f64 * h);
            std::array::from_fn(|i| {
                let (w, ph) = (freq[i], phase[i]);
                // Exact integrals of sin(w u + ph) or cos(w u + ph) over the cell.
                let int = if sine {
                    -((w * u1 + ph).cos() - (w * u0 + ph).cos()) / w
                } else {
                    ((w * u1 + ph).sin() - (w * u0 + ph).sin()) / w
                };
                base[i] * h + amp[i] * int
            })
        };
        let dth = (0..n).map(|j| cell(j, &axis, &amp, true)).collect();
        let dv = (0..n).map(|j| cell(j, &g, &ga, false)).collect();
        (dth, dv)
    }

    #[test]
    fn polynomial_update_matches_the_integrated_polynomial_model() {
        // The update against Runge-Kutta on the same polynomial model, for spins of 0.005 to
        // 0.05 rad per update (the turntable's 60 deg/s is 0.021 rad per 20-ms update).
        // With a variation of 1e-3 of the spin (the turntable's is 1e-4 to 1e-3) the update
        // is exact to rounding; with one of 0.1 the terms left out (of fourth order in the
        // attitude, third in the velocity: (variation)^2 x spin and beyond) show, shrinking
        // as the cube of the spin.
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        for n in 1..=MAX_SAMPLES {
            let poly = Poly::new(n);
            for spin in [0.005, 0.02, 0.05] {
                for ratio in [1e-3, 0.1] {
                    let mut worst = (0.0_f64, 0.0_f64);
                    for _ in 0..10 {
                        let (t, v) = smooth_update(&mut rng, n, spin, ratio * spin);
                        let (p, dv) = poly.update(&t, &v);
                        let (pr, dvr) = reference(&poly, &t, &v, 300);
                        worst.0 = worst.0.max(norm(sub(p, pr)) / norm(pr));
                        worst.1 = worst.1.max(norm(sub(dv, dvr)) / norm(dvr));
                    }
                    let (tol_phi, tol_dv) = if ratio < 0.01 {
                        (1e-14, 1e-13 + spin.powi(6) / 360.0)
                    } else {
                        (2e-14 + 2e-7 * spin.powi(3), 5e-5 * spin.powi(3))
                    };
                    assert!(
                        worst.0 < tol_phi && worst.1 < tol_dv,
                        "n {n} spin {spin} ratio {ratio}: relative phi {:e}, dv {:e}",
                        worst.0,
                        worst.1
                    );
                }
            }
        }
    }

    /// Exact increments of the dual-axis turntable motion `C(t) = R_x(w2 t) R_z(w1 t)` on a
    /// non-rotating Earth: rate `(w2 cos w1 t, -w2 sin w1 t, w1)`, specific force
    /// `C^T (0, 0, g)`, over `[t0, t0 + h]`.
    fn turntable_increments(w1: f64, w2: f64, g: f64, t0: f64, h: f64) -> (Vec3, Vec3) {
        let tm = t0 + 0.5 * h;
        // int cos(w t) = 2 cos(w tm) sin(w h/2) / w, int sin(w t) = 2 sin(w tm) sin(w h/2) / w:
        // differences of sines and cosines would lose digits.
        let ic = |w: f64| 2.0 * (w * tm).cos() * (0.5 * w * h).sin() / w;
        let is = |w: f64| 2.0 * (w * tm).sin() * (0.5 * w * h).sin() / w;
        let th = [w2 * ic(w1), -w2 * is(w1), w1 * h];
        // f = (g sin w2t sin w1t, g sin w2t cos w1t, g cos w2t), by product-to-sum.
        let (dm, dp) = (w2 - w1, w2 + w1);
        let v = [
            0.5 * g * (ic(dm) - ic(dp)),
            0.5 * g * (is(dp) + is(dm)),
            g * ic(w2),
        ];
        (th, v)
    }

    /// Attitude error (rad) and velocity (m/s) after `seconds` of the turntable motion at
    /// `h` per sample, `n` samples per update, integrated without Earth rate.
    fn turntable_run(n: usize, two: bool, h: f64, seconds: f64) -> (Vec3, Vec3) {
        let (w1, w2, g) = (60f64.to_radians(), 6f64.to_radians(), 9.8);
        let poly = Poly::new(n);
        let mut q: Quat = [1.0, 0.0, 0.0, 0.0];
        let mut v = [0.0; 3];
        let updates = (seconds / (h * n as f64)).round() as usize;
        for k in 0..updates {
            let (th, dv): (Vec<Vec3>, Vec<Vec3>) = (0..n)
                .map(|j| turntable_increments(w1, w2, g, (k * n + j) as f64 * h, h))
                .unzip();
            let (p, d) = if two {
                two_sample(&th, &dv)
            } else {
                poly.update(&th, &dv)
            };
            v = add(v, quat_rotate(q, d));
            v[2] -= g * h * n as f64;
            q = quat_normalize(quat_mul(q, rotvec_to_quat(p)));
        }
        let t = (updates * n) as f64 * h;
        let truth = mat_mul(&rot_x(w2 * t), &rot_z(w1 * t));
        (attitude_error(&quat_to_dcm(q), &truth), v)
    }

    #[test]
    fn turntable_motion_oracle() {
        // 600 s of the dual-axis motion (60 and 6 deg/s) at 200 Hz with exact increments.
        let (w1, w2) = (60f64.to_radians(), 6f64.to_radians());
        let (phi4, v4) = turntable_run(4, false, 0.005, 600.0);
        assert!(norm(phi4) < 1e-12, "higher: attitude error {phi4:?} rad");
        assert!(
            v4[0].hypot(v4[1]) < 1e-9 && v4[2].abs() < 1e-9,
            "higher: velocity {v4:?}"
        );
        // The two-sample update drifts about the outer (East) axis at (7/2880) w1^4 w2 T^4
        // (see the module doc), T = 10 ms: 1.84e-9 rad in 600 s, and the tilt drives a
        // North velocity.
        let (phi2, v2) = turntable_run(2, true, 0.005, 600.0);
        let t: f64 = 0.01;
        let want = 7.0 / 2880.0 * w1.powi(4) * w2 * t.powi(4) * 600.0;
        assert!(
            (phi2[0] / want - 1.0).abs() < 0.03 && phi2[1].abs() < 1e-3 * want,
            "two-sample: attitude error {phi2:?}, want East {want:e}"
        );
        assert!(v2[1].abs() > 1e-5, "two-sample: velocity {v2:?}");
        assert!(norm(phi2) > 1000.0 * norm(phi4));
    }

    /// Classic coning (Savage): attitude `q(t) = (cos(a/2), sin(a/2) cos wt, sin(a/2) sin wt, 0)`,
    /// body rate `(-w sin a sin wt, w sin a cos wt, -2 w sin^2(a/2))`; the algorithm's drift is
    /// the attitude error after `seconds` (rad).
    fn coning_run(n: usize, two: bool, a: f64, w: f64, h: f64, seconds: f64) -> Vec3 {
        let poly = Poly::new(n);
        let (sa, s2) = (a.sin(), (0.5 * a).sin().powi(2));
        let q_at = |t: f64| -> Quat {
            let (s, c) = (0.5 * a).sin_cos();
            [c, s * (w * t).cos(), s * (w * t).sin(), 0.0]
        };
        let mut q = q_at(0.0);
        let updates = (seconds / (h * n as f64)).round() as usize;
        for k in 0..updates {
            let th: Vec<Vec3> = (0..n)
                .map(|j| {
                    let t0 = (k * n + j) as f64 * h;
                    let tm = t0 + 0.5 * h;
                    let sh = 2.0 * (0.5 * w * h).sin();
                    // int -w sa sin(wt) = sa (cos wt1 - cos wt0) = -sa sh sin(w tm), etc.
                    [
                        -sa * sh * (w * tm).sin(),
                        sa * sh * (w * tm).cos(),
                        -2.0 * w * s2 * h,
                    ]
                })
                .collect();
            let dv = vec![[0.0; 3]; n];
            let (p, _) = if two {
                two_sample(&th, &dv)
            } else {
                poly.update(&th, &dv)
            };
            q = quat_normalize(quat_mul(q, rotvec_to_quat(p)));
        }
        let t = (updates * n) as f64 * h;
        attitude_error(&quat_to_dcm(q), &quat_to_dcm(q_at(t)))
    }

    #[test]
    fn classic_coning_oracle() {
        // Classic coning at 200 Hz, 60 s. The two-sample drift is the textbook
        // w a^2 (w T)^4 / 960 per second about the cone axis (T = 10 ms, the update
        // interval); the four-sample polynomial update's falls two orders faster, as
        // (w T)^6, so its advantage grows as 1/f^2 (62 times at 5 Hz, 390 at 2 Hz).
        let mut ratios = Vec::new();
        for (a_deg, f) in [(1.0, 5.0), (1.0, 2.0), (0.5, 1.0)] {
            let (a, w) = (f64::to_radians(a_deg), std::f64::consts::TAU * f);
            let e2 = coning_run(2, true, a, w, 0.005, 60.0);
            let e4 = coning_run(4, false, a, w, 0.005, 60.0);
            let want = w * a * a * (w * 0.01).powi(4) / 960.0 * 60.0;
            assert!(
                (e2[2].abs() / want - 1.0).abs() < 0.02 && e2[0].hypot(e2[1]) < 1e-6 * want,
                "a {a_deg} deg f {f} Hz: two-sample {e2:?}, want {want:e} about z"
            );
            let ratio = norm(e2) / norm(e4);
            assert!(
                ratio > 50.0,
                "a {a_deg} deg f {f} Hz: higher {e4:?} vs {e2:?}"
            );
            ratios.push(ratio);
        }
        for (r, f2) in [(ratios[1] / ratios[0], 6.25), (ratios[2] / ratios[1], 4.0)] {
            assert!(
                (r / f2 - 1.0).abs() < 0.05,
                "ratio of ratios {r}, want {f2}"
            );
        }
    }
}
