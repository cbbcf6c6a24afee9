//! Eq. 19 fitted to the heading spread across runs (methods.md 8): the angle random walk of
//! the horizontal gyros, `N_h`, and the "other factors" term `sigma_0` from the standard
//! deviation of the heading across runs at several alignment times T.
//!
//! * **Forms.** With the regressor `x(T) = 1 / (Omega_ie cos L sqrt(T))` (T in h,
//!   `Omega_ie` in deg/h, so `N x` is in rad for N in deg/sqrt(h); here scaled to arcsec):
//!   `additive` `sigma = N x + sigma_0`; `rss` `sigma^2 = N^2 x^2 + sigma_0^2`; `one_term`
//!   `sigma = N x`.
//! * **Equal relative weights, iterated from the model.** Each point's residual is divided by
//!   the model at that point (`rss`: the squared spread's residual by the modelled variance),
//!   the weights re-computed from the new model and the fit repeated to a fixed point, starting
//!   from the observed spreads. The fixed point solves `sum (s_i - m_i) dm_i / m_i^2 = 0`: a
//!   spread's standard deviation is proportional to its expectation, and weights from the
//!   model treat a point that scattered low like one that scattered high. Fixed weights
//!   `1 / s_i^2` from the observed spreads would favour the points that scattered low and pull
//!   N low (methods.md 8 measured up to 25 % between the two readings). It is not the direct
//!   minimum of `sum ((s_i - m_i) / m_i)^2`, which prefers a model above the data (a relative
//!   residual cannot fall below -1).
//! * **Non-negative.** `N >= 0` and `sigma_0 >= 0`; each weighted step is an exact two-term
//!   NNLS (every face of the orthant solved, the feasible one with the smallest weighted sum
//!   of squares kept). When `sigma_0` is held at 0 the additive fit is the one-term fit
//!   (`N = mean(s / x)` at the fixed point), the rss fit the one-term fit of the variances
//!   (`N^2 = mean(s^2 / x^2)`).
//! * **Uncertainty.** The spreads at different T come from the same runs, so they are far from
//!   independent (the ideal estimator's headings correlate as `sqrt(T1/T2)`). [`bootstrap`]
//!   resamples the runs with replacement, recomputes every spread from the same resampled runs
//!   and refits. [`delta_covariance`] is the slow independent reference: the normal-theory
//!   covariance of the sample variances, `Cov(s_i^2, s_j^2) = 2 C_ij^2 / (n - 1)` with `C` the
//!   runs' covariance between the headings at `T_i` and `T_j`, through the fit's numerical
//!   Jacobian.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Earth rate, deg/h (7.292115e-5 rad/s, methods.md 0).
pub const EARTH_RATE_DEG_H: f64 = 7.292_115e-5 * 3600.0 * 180.0 / std::f64::consts::PI;
/// Arcsec per rad.
pub const ARCSEC_PER_RAD: f64 = 180.0 * 3600.0 / std::f64::consts::PI;

/// Most reweighting passes; the fixed point is reached in a few dozen.
const MAX_ITERATIONS: usize = 200;
/// Relative change of the coefficients that ends the iteration.
const TOLERANCE: f64 = 1e-13;

/// The form of Eq. 19.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Form {
    Additive,
    Rss,
    OneTerm,
}

impl Form {
    pub const ALL: [Form; 3] = [Form::Additive, Form::Rss, Form::OneTerm];

    pub fn name(self) -> &'static str {
        match self {
            Form::Additive => "additive",
            Form::Rss => "rss",
            Form::OneTerm => "one_term",
        }
    }
}

/// The regressor `x(T)`: the heading std, arcsec, that `N = 1 deg/sqrt(h)` gives after `t_h`
/// hours at latitude `latitude_rad`.
pub fn regressor(t_h: f64, latitude_rad: f64) -> f64 {
    ARCSEC_PER_RAD / (EARTH_RATE_DEG_H * latitude_rad.cos() * t_h.sqrt())
}

/// One fitted form.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    /// deg/sqrt(h).
    pub n: f64,
    /// arcsec.
    pub sigma0: f64,
    /// `sigma_0` was held at 0 by the bound (additive and rss only).
    pub sigma0_bound: bool,
    /// The reweighting reached its fixed point.
    pub converged: bool,
    /// The weights of the last pass, `1 / model^2` of the fitted quantity (`rss`: of the
    /// variance) at the fixed point.
    pub weights: Vec<f64>,
}

/// The model spread, arcsec, at regressor `x`.
pub fn model(form: Form, n: f64, sigma0: f64, x: f64) -> f64 {
    match form {
        Form::Additive => n * x + sigma0,
        Form::Rss => (n * n * x * x + sigma0 * sigma0).sqrt(),
        Form::OneTerm => n * x,
    }
}

/// Minimises `sum w_i (y_i - p f_i - q g_i)^2` over `p, q >= 0` (`g = None`: one term).
/// Returns `(p, q, q_held)`: `q_held` when the bound took `q` to 0 while the free solution
/// had it negative.
pub fn nnls2(f: &[f64], g: Option<&[f64]>, y: &[f64], w: &[f64]) -> (f64, f64, bool) {
    let dot = |a: &dyn Fn(usize) -> f64, b: &dyn Fn(usize) -> f64| -> f64 {
        (0..y.len()).map(|i| w[i] * a(i) * b(i)).sum()
    };
    let sse = |p: f64, q: f64| -> f64 {
        (0..y.len())
            .map(|i| {
                let r = y[i] - p * f[i] - q * g.map_or(0.0, |g| g[i]);
                w[i] * r * r
            })
            .sum()
    };
    let ff = dot(&|i| f[i], &|i| f[i]);
    let fy = dot(&|i| f[i], &|i| y[i]);
    let p_only = if ff > 0.0 { (fy / ff).max(0.0) } else { 0.0 };
    let Some(g) = g else {
        return (p_only, 0.0, false);
    };
    let gg = dot(&|i| g[i], &|i| g[i]);
    let fg = dot(&|i| f[i], &|i| g[i]);
    let gy = dot(&|i| g[i], &|i| y[i]);
    let q_only = if gg > 0.0 { (gy / gg).max(0.0) } else { 0.0 };
    let det = ff * gg - fg * fg;
    let mut best = (p_only, 0.0, sse(p_only, 0.0));
    let q_sse = sse(0.0, q_only);
    if q_sse < best.2 {
        best = (0.0, q_only, q_sse);
    }
    let mut free_q_negative = false;
    if det > 1e-14 * ff * gg {
        let p = (gg * fy - fg * gy) / det;
        let q = (ff * gy - fg * fy) / det;
        free_q_negative = q < 0.0;
        if p >= 0.0 && q >= 0.0 {
            return (p, q, false);
        }
    }
    (best.0, best.1, free_q_negative && best.1 == 0.0)
}

/// One form fitted to the spreads `s` (arcsec) at regressors `x`; `None` when a spread is not
/// positive and finite.
pub fn fit(form: Form, x: &[f64], s: &[f64]) -> Option<Fit> {
    if s.is_empty() || s.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
        return None;
    }
    let ones = vec![1.0; x.len()];
    let x2: Vec<f64> = x.iter().map(|v| v * v).collect();
    let s2: Vec<f64> = s.iter().map(|v| v * v).collect();
    // The fitted quantity and its model's terms: the spread (additive, one_term) or the
    // variance (rss, linear in N^2 and sigma_0^2).
    let (f, g, y): (&[f64], Option<&[f64]>, &[f64]) = match form {
        Form::Additive => (x, Some(&ones), s),
        Form::Rss => (&x2, Some(&ones), &s2),
        Form::OneTerm => (x, None, s),
    };
    let mut w: Vec<f64> = y.iter().map(|v| 1.0 / (v * v)).collect();
    let (mut p, mut q, mut held) = (0.0, 0.0, false);
    let mut converged = false;
    for it in 0..MAX_ITERATIONS {
        let (np, nq, nh) = nnls2(f, g, y, &w);
        let change = (np - p).abs() + (nq - q).abs();
        let scale = np.abs() * f.iter().fold(0.0f64, |m, v| m.max(*v)) + nq.abs();
        (p, q, held) = (np, nq, nh);
        if it > 0 && change <= TOLERANCE * scale {
            converged = true;
            break;
        }
        let mut ok = true;
        for i in 0..y.len() {
            let m = p * f[i] + q * g.map_or(0.0, |g| g[i]);
            if m > 0.0 {
                w[i] = 1.0 / (m * m);
            } else {
                ok = false;
            }
        }
        if !ok {
            // A model of zero somewhere (both coefficients 0): no relative weight exists.
            break;
        }
    }
    let (n, sigma0) = match form {
        Form::Rss => (p.sqrt(), q.sqrt()),
        _ => (p, q),
    };
    Some(Fit {
        n,
        sigma0,
        sigma0_bound: held,
        converged,
        weights: w,
    })
}

/// The sample standard deviation (n - 1) at every T of the runs `rows` of `samples`
/// (`samples[run][k]`).
pub fn stds(samples: &[Vec<f64>], rows: &[usize]) -> Vec<f64> {
    let k = samples.first().map_or(0, Vec::len);
    let n = rows.len() as f64;
    (0..k)
        .map(|j| {
            let mean = rows.iter().map(|&r| samples[r][j]).sum::<f64>() / n;
            let ss: f64 = rows.iter().map(|&r| (samples[r][j] - mean).powi(2)).sum();
            (ss / (n - 1.0)).sqrt()
        })
        .collect()
}

/// Bootstrap replicates of every form: `(N, sigma_0)` per replicate, in `Form::ALL` order,
/// and how many replicates were left out (a resample whose spread is 0 at some T: all its
/// runs the same one).
#[derive(Debug, Clone)]
pub struct Bootstrap {
    pub replicates: [Vec<(f64, f64)>; 3],
    pub skipped: usize,
}

/// Moments of a form's replicates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scatter {
    pub n_std: f64,
    pub sigma0_std: f64,
    /// Correlation of N and `sigma_0` (NaN when one of them does not vary).
    pub correlation: f64,
}

impl Bootstrap {
    pub fn scatter(&self, form: usize) -> Scatter {
        let r = &self.replicates[form];
        let m = r.len() as f64;
        let (mn, ms) = r
            .iter()
            .fold((0.0, 0.0), |(a, b), (n, s)| (a + n / m, b + s / m));
        let (mut vn, mut vs, mut c) = (0.0, 0.0, 0.0);
        for (n, s) in r {
            vn += (n - mn).powi(2);
            vs += (s - ms).powi(2);
            c += (n - mn) * (s - ms);
        }
        let d = (m - 1.0).max(1.0);
        Scatter {
            n_std: (vn / d).sqrt(),
            sigma0_std: (vs / d).sqrt(),
            correlation: c / (vn * vs).sqrt(),
        }
    }
}

/// `replicates` resamplings of the runs (with replacement, all T from the same runs), each
/// fitted in every form; seeded, so a run repeats exactly.
pub fn bootstrap(x: &[f64], samples: &[Vec<f64>], replicates: usize, seed: u64) -> Bootstrap {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = samples.len();
    let mut out: [Vec<(f64, f64)>; 3] = std::array::from_fn(|_| Vec::with_capacity(replicates));
    let mut skipped = 0;
    let mut rows = vec![0usize; n];
    for _ in 0..replicates {
        for r in &mut rows {
            *r = rng.random_range(0..n);
        }
        let s = stds(samples, &rows);
        let fits: Vec<Option<Fit>> = Form::ALL.iter().map(|&f| fit(f, x, &s)).collect();
        if fits.iter().any(Option::is_none) {
            skipped += 1;
            continue;
        }
        for (o, f) in out.iter_mut().zip(fits.into_iter().flatten()) {
            o.push((f.n, f.sigma0));
        }
    }
    Bootstrap {
        replicates: out,
        skipped,
    }
}

/// The delta-method covariance of `(N, sigma_0)` of one form: the normal-theory covariance of
/// the spreads, `Cov(s_i, s_j) = 2 C_ij^2 / ((n - 1) 4 s_i s_j)`, through the fit's Jacobian
/// by central differences. Slow and independent of [`bootstrap`]; a reference for it.
pub fn delta_covariance(form: Form, x: &[f64], samples: &[Vec<f64>]) -> Option<[[f64; 2]; 2]> {
    let n = samples.len();
    let k = x.len();
    let means: Vec<f64> = (0..k)
        .map(|j| samples.iter().map(|r| r[j]).sum::<f64>() / n as f64)
        .collect();
    let c = |i: usize, j: usize| -> f64 {
        samples
            .iter()
            .map(|r| (r[i] - means[i]) * (r[j] - means[j]))
            .sum::<f64>()
            / (n as f64 - 1.0)
    };
    let cov: Vec<Vec<f64>> = (0..k).map(|i| (0..k).map(|j| c(i, j)).collect()).collect();
    let s: Vec<f64> = (0..k).map(|i| cov[i][i].sqrt()).collect();
    let cov_s =
        |i: usize, j: usize| 2.0 * cov[i][j].powi(2) / (n as f64 - 1.0) / (4.0 * s[i] * s[j]);
    let mut jac = vec![[0.0; 2]; k];
    for i in 0..k {
        let h = 1e-5 * s[i];
        let mut up = s.clone();
        up[i] += h;
        let mut dn = s.clone();
        dn[i] -= h;
        let (a, b) = (fit(form, x, &up)?, fit(form, x, &dn)?);
        jac[i] = [(a.n - b.n) / (2.0 * h), (a.sigma0 - b.sigma0) / (2.0 * h)];
    }
    let mut out = [[0.0; 2]; 2];
    for (p, row) in out.iter_mut().enumerate() {
        for (q, v) in row.iter_mut().enumerate() {
            for i in 0..k {
                for j in 0..k {
                    *v += jac[i][p] * cov_s(i, j) * jac[j][q];
                }
            }
        }
    }
    Some(out)
}

#[cfg(test)]
pub(crate) mod tests {
    use rand_distr::{Distribution, StandardNormal};

    use super::*;

    /// Latitude of the default site (methods.md 0), rad.
    pub(crate) const LATITUDE_RAD: f64 = 39.98 * std::f64::consts::PI / 180.0;

    /// T = 12, 16, ..., 40 min, in h.
    pub(crate) fn paper_times_h() -> Vec<f64> {
        (0..8).map(|k| (12.0 + 4.0 * f64::from(k)) / 60.0).collect()
    }

    /// One set of `runs` ideal-estimator heading errors (arcsec) at `t_h`, `samples[run][k]`:
    /// `psi(T) = N / (Omega cos L) W(T) / T` with W a Brownian motion in hours, so that
    /// `Var psi(T) = (N x(T))^2` and `psi(T1), psi(T2)` correlate as `sqrt(T1 / T2)`, as the
    /// running average of the east gyro's white noise does.
    pub(crate) fn ideal_set(
        rng: &mut ChaCha8Rng,
        runs: usize,
        t_h: &[f64],
        n: f64,
    ) -> Vec<Vec<f64>> {
        (0..runs)
            .map(|_| {
                let (mut w, mut t) = (0.0, 0.0);
                t_h.iter()
                    .map(|&tk| {
                        let z: f64 = StandardNormal.sample(rng);
                        w += z * (tk - t).sqrt();
                        t = tk;
                        n * regressor(1.0, LATITUDE_RAD) * w / tk
                    })
                    .collect()
            })
            .collect()
    }

    /// The minimum of `sum w (y - p f - q g)^2` over `p, q >= 0` by nested grids, the slow
    /// obvious reference of `nnls2`. The grid is over the model at the first and the last
    /// point (`p`, `q` follow linearly; outside the orthant the objective is infinite), which
    /// are far less correlated than `p` and `q`, so that each 21 x 21 grid, half as wide as
    /// the last around its minimum, keeps the minimum inside.
    fn grid_minimum(f: &[f64], g: Option<&[f64]>, y: &[f64], w: &[f64]) -> (f64, f64) {
        let k = y.len() - 1;
        let sse = |p: f64, q: f64| -> f64 {
            if p < 0.0 || q < 0.0 {
                return f64::INFINITY;
            }
            (0..y.len())
                .map(|i| {
                    let r = y[i] - p * f[i] - q * g.map_or(0.0, |g| g[i]);
                    w[i] * r * r
                })
                .sum()
        };
        // (m_first, m_last) -> (p, q); one term: p from m_first alone.
        let coefficients = |m0: f64, m1: f64| -> (f64, f64) {
            match g {
                Some(g) => {
                    let det = f[0] * g[k] - f[k] * g[0];
                    ((m0 * g[k] - m1 * g[0]) / det, (f[0] * m1 - f[k] * m0) / det)
                }
                None => (m0 / f[0], 0.0),
            }
        };
        let mut centre = [y[0], y[k]];
        let mut half = [y[0], y[k]];
        let mut best = (0.0, 0.0, f64::INFINITY);
        for _ in 0..80 {
            let mut next = centre;
            for a in -10..=10 {
                for b in -10..=10 {
                    let m0 = centre[0] + half[0] * f64::from(a) / 10.0;
                    let m1 = if g.is_some() {
                        centre[1] + half[1] * f64::from(b) / 10.0
                    } else {
                        0.0
                    };
                    let (p, q) = coefficients(m0, m1);
                    let v = sse(p, q);
                    if v < best.2 {
                        best = (p, q, v);
                        next = [m0, m1];
                    }
                }
            }
            centre = next;
            half = [half[0] / 2.0, half[1] / 2.0];
        }
        // The orthant's edges, where the diagonal grid above cannot follow a minimum that
        // lies on one: each a 1-D grid of the same kind.
        let edge = |along_q: bool| -> (f64, f64, f64) {
            let (mut c, mut h) = (y[0], y[0]);
            let mut b = (0.0, 0.0, f64::INFINITY);
            for _ in 0..80 {
                let mut next = c;
                for a in -10..=10 {
                    let m0 = c + h * f64::from(a) / 10.0;
                    let (p, q) = match g {
                        Some(g) if along_q => (0.0, m0 / g[0]),
                        _ => (m0 / f[0], 0.0),
                    };
                    let v = sse(p, q);
                    if v < b.2 {
                        b = (p, q, v);
                        next = m0;
                    }
                }
                c = next;
                h /= 2.0;
            }
            b
        };
        for e in [edge(false), edge(true)] {
            if e.2 < best.2 {
                best = e;
            }
        }
        (best.0, best.1)
    }

    #[test]
    fn each_fit_is_the_grid_minimum_of_its_weighted_objective_at_its_fixed_point() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let t = paper_times_h();
        let x: Vec<f64> = t.iter().map(|&t| regressor(t, LATITUDE_RAD)).collect();
        for trial in 0..6 {
            // N = 0.001 deg/sqrt(h) (22 to 40 arcsec) plus 4 arcsec, 10 % noise per point.
            let s: Vec<f64> = x
                .iter()
                .map(|&x| {
                    let z: f64 = StandardNormal.sample(&mut rng);
                    (0.001 * x + 4.0) * (1.0 + 0.1 * z)
                })
                .collect();
            for form in Form::ALL {
                let fit = fit(form, &x, &s).unwrap();
                assert!(fit.converged, "{form:?} trial {trial}");
                let ones = vec![1.0; x.len()];
                let x2: Vec<f64> = x.iter().map(|v| v * v).collect();
                let s2: Vec<f64> = s.iter().map(|v| v * v).collect();
                let (f, g, y, p, q) = match form {
                    Form::Additive => (&x, Some(&ones[..]), &s, fit.n, fit.sigma0),
                    Form::Rss => (&x2, Some(&ones[..]), &s2, fit.n * fit.n, fit.sigma0.powi(2)),
                    Form::OneTerm => (&x, None, &s, fit.n, 0.0),
                };
                let (gp, gq) = grid_minimum(f, g, y, &fit.weights);
                // The objective is flat to rounding within sqrt(eps) = 1.5e-8 (relative) of its
                // minimum, times the valley's condition, so a grid locates it to about 1e-7.
                assert!((gp - p).abs() <= 1e-6 * p, "{form:?}: grid {gp} fit {p}");
                assert!((gq - q).abs() <= 1e-6 * y[0], "{form:?}: grid {gq} fit {q}");
                // The fixed point: the last weights are the model's.
                for (i, w) in fit.weights.iter().enumerate() {
                    let m = p * f[i] + q * g.map_or(0.0, |g| g[i]);
                    assert!((w * m * m - 1.0).abs() < 1e-9, "{form:?} point {i}");
                }
            }
        }
    }

    #[test]
    fn a_negative_sigma0_is_held_at_zero_and_the_fit_is_one_term() {
        let x: Vec<f64> = paper_times_h()
            .iter()
            .map(|&t| regressor(t, LATITUDE_RAD))
            .collect();
        // Falling faster than 1 / sqrt(T): the free additive fit wants sigma_0 = -5 arcsec.
        let s: Vec<f64> = x.iter().map(|x| 0.0012 * x - 5.0).collect();
        let one = fit(Form::OneTerm, &x, &s).unwrap();
        // Held at the bound, each form is its own one-term fit: additive the one-term fit of
        // the spreads, rss that of the variances (the fixed point N^2 = mean(s^2 / x^2)).
        let rss_one =
            (s.iter().zip(&x).map(|(s, x)| (s / x).powi(2)).sum::<f64>() / s.len() as f64).sqrt();
        for (form, want) in [(Form::Additive, one.n), (Form::Rss, rss_one)] {
            let f = fit(form, &x, &s).unwrap();
            assert!(f.sigma0_bound && f.sigma0 == 0.0, "{form:?}: {f:?}");
            assert!(
                (f.n - want).abs() < 1e-12 * want,
                "{form:?}: {} vs {want}",
                f.n
            );
        }
        // The one-term fixed point is the mean of s / x.
        let want = s.iter().zip(&x).map(|(s, x)| s / x).sum::<f64>() / s.len() as f64;
        assert!((one.n - want).abs() < 1e-14, "{} vs {want}", one.n);
        // Exact data of each form come back exactly.
        for form in Form::ALL {
            let sigma0 = if form == Form::OneTerm { 0.0 } else { 3.0 };
            let s: Vec<f64> = x.iter().map(|&x| model(form, 0.0008, sigma0, x)).collect();
            let f = fit(form, &x, &s).unwrap();
            assert!(
                (f.n - 0.0008).abs() < 1e-12 && (f.sigma0 - sigma0).abs() < 1e-9,
                "{form:?} {f:?}"
            );
            assert!(!f.sigma0_bound);
        }
        assert!(fit(Form::Additive, &x, &vec![0.0; x.len()]).is_none());
    }

    #[test]
    fn the_regressor_is_the_methods_table() {
        // methods.md 8: N = 0.001 deg/sqrt(h) at L = 40 deg gives 40" at 12 min, 22" at 40 min.
        let l = 40f64.to_radians();
        assert!((0.001 * regressor(0.2, l) - 40.0).abs() < 0.5);
        assert!((0.001 * regressor(40.0 / 60.0, l) - 22.0).abs() < 0.5);
        assert!((EARTH_RATE_DEG_H - 15.041_067).abs() < 1e-6);
    }

    #[test]
    fn bootstrap_and_delta_method_agree_on_many_runs() {
        // Many runs, so that the normal-theory delta method and the bootstrap (which uses the
        // runs' own fourth moments) differ by less than the bootstrap's Monte Carlo scatter
        // plus the scatter of the fourth-moment estimate (sample kurtosis: sd sqrt(24 / n),
        // a relative variance error of half that, a relative std error of a quarter).
        let runs = 1500;
        let reps = 1000;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let t = paper_times_h();
        let x: Vec<f64> = t.iter().map(|&t| regressor(t, LATITUDE_RAD)).collect();
        let ideal = ideal_set(&mut rng, runs, &t, 0.001);
        let tol = 3.0 * (1.0 / (2.0 * reps as f64) + (24.0 / runs as f64) / 16.0).sqrt();
        for form in Form::ALL {
            // Runs that follow the form, with sigma_0 well above its bound: additive, 6 arcsec
            // of error fully correlated with the ARW one (each run's ideal error scaled by
            // 1 + sigma_0 / (N x)); rss, 20 arcsec of an independent one (so that sigma_0^2
            // is not small against the ARW part's 500 to 1600 arcsec^2, where sqrt would make
            // the delta method's linearisation poor).
            let samples: Vec<Vec<f64>> = ideal
                .iter()
                .map(|r| {
                    r.iter()
                        .zip(&x)
                        .map(|(v, x)| match form {
                            Form::Additive => v * (1.0 + 6.0 / (0.001 * x)),
                            Form::Rss => {
                                let z: f64 = StandardNormal.sample(&mut rng);
                                v + 20.0 * z
                            }
                            Form::OneTerm => *v,
                        })
                        .collect()
                })
                .collect();
            let i = Form::ALL.iter().position(|f| *f == form).unwrap();
            let b = bootstrap(&x, &samples, reps, 7);
            assert_eq!(b.skipped, 0);
            let boot = b.scatter(i);
            let d = delta_covariance(form, &x, &samples).unwrap();
            let (dn, ds) = (d[0][0].sqrt(), d[1][1].sqrt());
            println!(
                "{:>9}: N_std bootstrap {:.3e} delta {:.3e}; sigma0_std {:.3} {:.3} (tolerance {:.1} %)",
                form.name(),
                boot.n_std,
                dn,
                boot.sigma0_std,
                ds,
                100.0 * tol
            );
            assert!((boot.n_std / dn - 1.0).abs() < tol, "{form:?} N");
            if form != Form::OneTerm {
                assert!((boot.sigma0_std / ds - 1.0).abs() < tol, "{form:?} sigma0");
            }
        }
    }
}
