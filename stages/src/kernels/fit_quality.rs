//! Goodness of fit of an Allan-variance model fit: the generalised chi-square of the fitted
//! points under their modelled covariance, its degrees of freedom and its p-value.
//!
//! # Which chi-square
//! Overlapping Allan variances at neighbouring octaves share most of their data: their
//! estimates are strongly correlated (typically 0.5 to 0.9 between neighbours), so the sum of
//! squared standardised residuals of the points taken one by one does not follow a chi-square
//! distribution, and neither does the weighted sum `sum w_i r_i^2` of a fit that uses diagonal
//! weights. What does, for Gaussian estimates with covariance `C`, is the generalised
//! chi-square of the generalised-least-squares fit of the same terms:
//!
//! `chi2 = min_a (y - f - X a)^T C^-1 (y - f - X a)  ~  chi2(n - p)`,
//!
//! where `f` is the part of the model held fixed (a known quantisation), `X` the columns
//! `tau^j` of the `p` estimated terms and `n` the number of points. `C` is the spectral
//! covariance of the fitted model (the same one the fit's sandwich errors use), including the
//! quantisation model-error floor. Allan estimates are chi-square-like rather than Gaussian
//! (skewed at the long taus, where they have few degrees of freedom), the active terms were
//! selected by the data and `C` is evaluated at the fitted model, so the distribution is only
//! approximately `chi2(n - p)`; the tests show by simulation that the p-value is close to
//! uniform on data that follow the model (over 400 five-hour records of white angle noise and
//! ARW, 4.0 to 5.0 % of the p-values fall below 0.05, the binomial band being 5 +- 3.3 %).
//! When the fit's automatic quantisation floor is active (a counter's deterministic pattern at
//! the quantisation-dominated taus), those points carry their own excess misfit as model
//! error, so the chi-square tests the rest of the model and is small on counter data (mean p
//! 0.95 to 0.99 over 400 records): the quality flags what the model cannot absorb, not the
//! counter's known pattern. With the quantisation held (a counter's pulse weight), the
//! caller also drops the quantisation part's correlations between points (the Gaussian
//! white-PM model correlates neighbouring octaves by 0.4 to 0.5 through their shared squared
//! samples; a counter's departures at different octaves live on disjoint harmonics of its
//! fraction of a pulse per sample and are uncorrelated) and gives the pattern its pooled
//! floor (see `allan_fit`): on 48 five-hour rate-biased records none is then poor, where a
//! third of the channels were (p down to 1e-10).

use nalgebra::{DMatrix, DVector};
use statrs::distribution::{ChiSquared, ContinuousCDF};

/// Exponents of tau of the five Allan terms (as in `allan_fit::POWERS`).
const POWERS: [i32; 5] = [-2, -1, 0, 1, 2];

/// The goodness of fit of one Allan fit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FitQuality {
    /// Generalised chi-square (see module docs).
    pub chi2: f64,
    /// Points minus estimated terms.
    pub dof: usize,
    /// `P(chi2(dof) >= chi2)`; NaN when `dof = 0` (nothing left to test).
    pub p_value: f64,
}

impl FitQuality {
    /// `chi2 / dof`, NaN when `dof = 0`.
    pub fn chi2_per_dof(&self) -> f64 {
        if self.dof == 0 {
            f64::NAN
        } else {
            self.chi2 / self.dof as f64
        }
    }
}

/// The upper tail `P(chi2(dof) >= x)`; NaN for `dof = 0`.
pub fn chi2_sf(x: f64, dof: usize) -> f64 {
    if dof == 0 || x.is_nan() {
        return f64::NAN;
    }
    ChiSquared::new(dof as f64).map_or(f64::NAN, |d| d.sf(x.max(0.0)))
}

/// Generalised chi-square of the GLS fit of the `estimated` terms to `y - fixed_part` under
/// the covariance `c` (symmetric positive definite, `n x n`), with its dof and p-value.
///
/// The problem is scaled to unit diagonal before the Cholesky factorisation (the variances of
/// Allan points span many decades); a covariance that is not numerically positive definite
/// gets the smallest diagonal loading (relative 1e-12 to 1e-6) that makes it so. `None` if
/// even that fails or the inputs are not finite.
pub fn generalised_chi2(
    c: &DMatrix<f64>,
    taus: &[f64],
    y: &[f64],
    fixed_part: &[f64],
    estimated: &[bool; 5],
) -> Option<FitQuality> {
    let n = taus.len();
    if c.nrows() != n || c.ncols() != n || y.len() != n || fixed_part.len() != n {
        return None;
    }
    let s: Vec<f64> = (0..n).map(|i| c[(i, i)].sqrt()).collect();
    if s.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
        return None;
    }
    let r = DMatrix::from_fn(n, n, |i, j| c[(i, j)] / (s[i] * s[j]));
    let chol = [0.0, 1e-12, 1e-9, 1e-6].iter().find_map(|&ridge| {
        let mut m = r.clone();
        for i in 0..n {
            m[(i, i)] += ridge;
        }
        m.cholesky()
    })?;
    let l = chol.l();
    let z0 = DVector::from_iterator(n, (0..n).map(|i| (y[i] - fixed_part[i]) / s[i]));
    let z = l.solve_lower_triangular(&z0)?;
    let cols: Vec<usize> = (0..5).filter(|&j| estimated[j]).collect();
    let p = cols.len();
    let dof = n.saturating_sub(p);
    let chi2 = if p == 0 {
        z.norm_squared()
    } else {
        // Whitened design, column-normalised for the least-squares solve.
        let x0 = DMatrix::from_fn(n, p, |i, k| taus[i].powi(POWERS[cols[k]]) / s[i]);
        let mut x = l.solve_lower_triangular(&x0)?;
        for k in 0..p {
            let norm = x.column(k).norm();
            if !(norm.is_finite() && norm > 0.0) {
                return None;
            }
            x.column_mut(k).unscale_mut(norm);
        }
        let svd = x.clone().svd(true, true);
        let a = svd.solve(&z, 1e-13).ok()?;
        (&z - &x * a).norm_squared()
    };
    if !chi2.is_finite() {
        return None;
    }
    Some(FitQuality {
        chi2,
        dof,
        p_value: chi2_sf(chi2, dof),
    })
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    use super::*;

    /// The survival function against values from tables (and the obvious limits).
    #[test]
    fn chi2_tail_matches_tables() {
        // chi2(1) at 3.841459 and chi2(10) at 18.307038: the 5 % points.
        assert!((chi2_sf(3.841_459, 1) - 0.05).abs() < 1e-6);
        assert!((chi2_sf(18.307_038, 10) - 0.05).abs() < 1e-6);
        // chi2(2) has the tail exp(-x/2).
        for x in [0.1, 1.0, 7.0, 30.0] {
            assert!((chi2_sf(x, 2) / (-x / 2.0f64).exp() - 1.0).abs() < 1e-10);
        }
        assert_eq!(chi2_sf(0.0, 4), 1.0);
        assert!(chi2_sf(1.0, 0).is_nan());
    }

    /// The slow obvious reference: `r^T C^-1 r` at the GLS solution computed by the normal
    /// equations `a = (X^T C^-1 X)^-1 X^T C^-1 y` with an explicit inverse.
    fn reference(c: &DMatrix<f64>, taus: &[f64], y: &[f64], est: [bool; 5]) -> f64 {
        let n = taus.len();
        let ci = c.clone().try_inverse().unwrap();
        let cols: Vec<usize> = (0..5).filter(|&j| est[j]).collect();
        let x = DMatrix::from_fn(n, cols.len(), |i, k| taus[i].powi(POWERS[cols[k]]));
        let yv = DVector::from_column_slice(y);
        let a = (x.transpose() * &ci * &x).try_inverse().unwrap() * x.transpose() * &ci * &yv;
        let r = &yv - &x * a;
        (r.transpose() * &ci * &r)[(0, 0)]
    }

    fn correlated_cov(taus: &[f64], rho: f64) -> DMatrix<f64> {
        let n = taus.len();
        DMatrix::from_fn(n, n, |i, j| {
            let si = 0.1 / taus[i];
            let sj = 0.1 / taus[j];
            si * sj * rho.powi((i as i32 - j as i32).abs())
        })
    }

    #[test]
    fn matches_the_normal_equations_reference() {
        let taus: Vec<f64> = (0..9).map(|k| 2f64.powi(k)).collect();
        let c = correlated_cov(&taus, 0.7);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let est = [true, true, false, false, false];
        let y: Vec<f64> = taus
            .iter()
            .map(|&t| {
                let e: f64 = StandardNormal.sample(&mut rng);
                0.25 / (t * t) + 3.6e-3 / t + 1e-4 * e
            })
            .collect();
        let zero = vec![0.0; taus.len()];
        let q = generalised_chi2(&c, &taus, &y, &zero, &est).unwrap();
        let want = reference(&c, &taus, &y, est);
        assert!((q.chi2 / want - 1.0).abs() < 1e-8, "{} vs {want}", q.chi2);
        assert_eq!(q.dof, 7);
        assert!((q.p_value - chi2_sf(want, 7)).abs() < 1e-8);
        // A fixed part is moved to the left-hand side: the same as fitting it out.
        let fixed: Vec<f64> = taus.iter().map(|&t| 0.25 / (t * t)).collect();
        let held =
            generalised_chi2(&c, &taus, &y, &fixed, &[false, true, false, false, false]).unwrap();
        let y_free: Vec<f64> = y.iter().zip(&fixed).map(|(a, b)| a - b).collect();
        let want = reference(&c, &taus, &y_free, [false, true, false, false, false]);
        assert!((held.chi2 / want - 1.0).abs() < 1e-8);
        assert_eq!(held.dof, 8);
        // Nothing estimated: the whole residual counts.
        let none = generalised_chi2(&c, &taus, &y_free, &zero, &[false; 5]).unwrap();
        let ci = c.clone().try_inverse().unwrap();
        let r = DVector::from_column_slice(&y_free);
        assert!((none.chi2 / (r.transpose() * ci * &r)[(0, 0)] - 1.0).abs() < 1e-8);
        assert_eq!(none.dof, 9);
    }

    /// Gaussian data drawn with the covariance `C` and the model: the chi-square has the mean
    /// `n - p` and its p-values are uniform (fraction below 0.05 within its binomial band).
    #[test]
    fn is_chi2_distributed_on_gaussian_data_with_that_covariance() {
        let taus: Vec<f64> = (0..10).map(|k| 2f64.powi(k)).collect();
        let c = correlated_cov(&taus, 0.85);
        let l = c.clone().cholesky().unwrap().l();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let est = [true, true, true, false, false];
        let zero = vec![0.0; taus.len()];
        let runs = 2000;
        let (mut sum, mut below) = (0.0, 0usize);
        for _ in 0..runs {
            let e = DVector::from_fn(taus.len(), |_, _| {
                let v: f64 = StandardNormal.sample(&mut rng);
                v
            });
            let noise = &l * e;
            let y: Vec<f64> = taus
                .iter()
                .enumerate()
                .map(|(i, &t)| 0.25 / (t * t) + 3.6e-3 / t + 1e-5 + noise[i])
                .collect();
            let q = generalised_chi2(&c, &taus, &y, &zero, &est).unwrap();
            sum += q.chi2;
            below += usize::from(q.p_value < 0.05);
        }
        let mean = sum / f64::from(runs);
        // chi2(7): mean 7, std of the mean sqrt(14 / 2000) = 0.084; 4 of them.
        assert!((mean - 7.0).abs() < 4.0 * 0.084, "mean chi2 {mean}");
        // Binomial(2000, 0.05): 100 +- 9.7; 4 sigma.
        assert!(
            (below as f64 - 100.0).abs() < 4.0 * 9.75,
            "{below} below 0.05"
        );
    }

    #[test]
    fn bad_covariance_is_none_not_a_panic() {
        let taus = [1.0, 2.0, 4.0];
        let y = [1.0, 0.5, 0.25];
        let zero = [0.0; 3];
        let est = [false, true, false, false, false];
        let neg = DMatrix::from_diagonal(&DVector::from_vec(vec![1.0, -1.0, 1.0]));
        assert!(generalised_chi2(&neg, &taus, &y, &zero, &est).is_none());
        let wrong = DMatrix::<f64>::identity(2, 2);
        assert!(generalised_chi2(&wrong, &taus, &y, &zero, &est).is_none());
    }
}
