//! Polynomial trend of block means (methods.md 6): `p(s) = sum_j c_j P_j(s)` in Legendre
//! polynomials of the scaled time `s = (2t - t_max - t_min) / (t_max - t_min)`, fitted by
//! least squares solved with a Householder QR (never normal equations in raw seconds:
//! `t^5` of a 5 h record is 2e21).

use nalgebra::{DMatrix, DVector};

/// Why a trend cannot be fitted.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TrendError {
    #[error("{points} block means are too few for a polynomial of order {order} (need at least {})", order + 2)]
    TooFewPoints { points: usize, order: usize },
    #[error("the time span is empty (t_min = t_max)")]
    EmptySpan,
    #[error("a block time or mean is not finite")]
    NotFinite,
    #[error("the block times do not determine a polynomial of order {0} (too few distinct times)")]
    Singular(usize),
}

/// The scaled time `s` of `t` on `[t_min, t_max]` (in `[-1, 1]` inside it).
pub fn scaled_time(t: f64, t_min: f64, t_max: f64) -> f64 {
    (2.0 * t - t_max - t_min) / (t_max - t_min)
}

/// `P_0(s) .. P_order(s)` into `out` (Bonnet's recurrence
/// `(j + 1) P_{j+1} = (2j + 1) s P_j - j P_{j-1}`).
pub fn legendre(s: f64, order: usize, out: &mut [f64]) {
    out[0] = 1.0;
    if order >= 1 {
        out[1] = s;
    }
    for j in 1..order {
        let jf = j as f64;
        out[j + 1] = ((2.0 * jf + 1.0) * s * out[j] - jf * out[j - 1]) / (jf + 1.0);
    }
}

/// A fitted trend.
#[derive(Debug, Clone, PartialEq)]
pub struct Trend {
    /// Legendre coefficients `c_0 .. c_order`, in the unit of the values.
    pub coefficients: Vec<f64>,
    pub t_min: f64,
    pub t_max: f64,
}

/// `((2j + 1) / (j + 1), j / (j + 1))` of the Legendre recurrence.
const fn legendre_ratios(j: usize) -> (f64, f64) {
    let jf = j as f64;
    ((2.0 * jf + 1.0) / (jf + 1.0), jf / (jf + 1.0))
}

/// [`legendre_ratios`] for the orders a trend uses in practice.
const RECURRENCE: [(f64, f64); 12] = {
    let mut t = [(0.0, 0.0); 12];
    let mut j = 0;
    while j < 12 {
        t[j] = legendre_ratios(j);
        j += 1;
    }
    t
};

/// [`legendre_ratios`] for `j = 1 .. order - 1`, the steps from `P_1` up to `P_order`.
fn recurrence_up_to(order: usize) -> Vec<(f64, f64)> {
    (1..order)
        .map(|j| {
            RECURRENCE
                .get(j)
                .copied()
                .unwrap_or_else(|| legendre_ratios(j))
        })
        .collect()
}

impl Trend {
    /// The trend at time `t`.
    pub fn eval(&self, t: f64) -> f64 {
        let order = self.coefficients.len() - 1;
        let s = scaled_time(t, self.t_min, self.t_max);
        // Clenshaw-free: the recurrence is stable on [-1, 1] and orders are small.
        let (mut p_prev, mut p) = (1.0, s);
        let mut sum = self.coefficients[0];
        if order >= 1 {
            sum += self.coefficients[1] * s;
        }
        for j in 1..order {
            // (j + 1) P_{j+1} = (2j + 1) s P_j - j P_{j-1}, with the ratios precomputed: this
            // runs at every sample of every column.
            let (a, b) = RECURRENCE
                .get(j)
                .copied()
                .unwrap_or_else(|| legendre_ratios(j));
            let next = a * s * p - b * p_prev;
            sum += self.coefficients[j + 1] * next;
            p_prev = p;
            p = next;
        }
        sum
    }

    /// [`Trend::eval`] at every time of `times` into `out`, the same to the bit. Four rows go
    /// through the recurrence side by side: each row's recurrence is a chain of dependent
    /// multiplications, and interleaving independent rows lets them overlap (and vectorise),
    /// where one row at a time waits on each step.
    ///
    /// # Panics
    /// If the slices differ in length.
    pub fn eval_many(&self, times: &[f64], out: &mut [f64]) {
        const LANES: usize = 4;
        assert_eq!(times.len(), out.len());
        let c = &self.coefficients;
        let order = c.len() - 1;
        let ratios = recurrence_up_to(order);
        let mut t_chunks = times.chunks_exact(LANES);
        let mut o_chunks = out.chunks_exact_mut(LANES);
        for (t, o) in (&mut t_chunks).zip(&mut o_chunks) {
            let s: [f64; LANES] =
                std::array::from_fn(|l| scaled_time(t[l], self.t_min, self.t_max));
            let mut sum = [c[0]; LANES];
            if order >= 1 {
                for l in 0..LANES {
                    sum[l] += c[1] * s[l];
                }
            }
            let (mut p_prev, mut p) = ([1.0; LANES], s);
            for (j, &(a, b)) in ratios.iter().enumerate() {
                for l in 0..LANES {
                    let next = a * s[l] * p[l] - b * p_prev[l];
                    sum[l] += c[j + 2] * next;
                    p_prev[l] = p[l];
                    p[l] = next;
                }
            }
            o.copy_from_slice(&sum);
        }
        for (t, o) in t_chunks.remainder().iter().zip(o_chunks.into_remainder()) {
            *o = self.eval(*t);
        }
    }
}

/// `values[c][k] -= trends[c].eval(times[k])` for every column `c`, in place (a residual is
/// written over its signal), the same to the bit as that expression. Trends of one span and order share their Legendre values at each time, so the
/// recurrence runs once per row for all columns (four rows side by side, as in
/// [`Trend::eval_many`]); trends that differ in span or order are evaluated one by one.
///
/// # Panics
/// If the numbers of trends and columns differ, or any column differs in length from `times`.
pub fn subtract_trends(trends: &[&Trend], times: &[f64], values: &mut [&mut [f64]]) {
    const LANES: usize = 4;
    assert!(trends.len() == values.len());
    assert!(values.iter().all(|v| v.len() == times.len()));
    let Some(first) = trends.first() else {
        return;
    };
    let shared = trends.iter().all(|t| {
        t.t_min.to_bits() == first.t_min.to_bits()
            && t.t_max.to_bits() == first.t_max.to_bits()
            && t.coefficients.len() == first.coefficients.len()
    });
    if !shared {
        let mut fitted = vec![0.0; times.len()];
        for (t, v) in trends.iter().zip(values.iter_mut()) {
            t.eval_many(times, &mut fitted);
            for (v, f) in v.iter_mut().zip(&fitted) {
                *v -= f;
            }
        }
        return;
    }
    let order = first.coefficients.len() - 1;
    let ratios = recurrence_up_to(order);
    let full = times.len() / LANES * LANES;
    let mut basis = vec![[0.0; LANES]; order + 1];
    for k0 in (0..full).step_by(LANES) {
        let s: [f64; LANES] =
            std::array::from_fn(|l| scaled_time(times[k0 + l], first.t_min, first.t_max));
        basis[0] = [1.0; LANES];
        if order >= 1 {
            basis[1] = s;
        }
        for (j, &(a, b)) in ratios.iter().enumerate() {
            basis[j + 2] = std::array::from_fn(|l| a * s[l] * basis[j + 1][l] - b * basis[j][l]);
        }
        for (t, v) in trends.iter().zip(values.iter_mut()) {
            let c = &t.coefficients;
            // The sum in `eval`'s order: c0, then c1 s, then each higher term.
            let mut sum = [c[0]; LANES];
            for (j, p) in basis.iter().enumerate().skip(1) {
                for l in 0..LANES {
                    sum[l] += c[j] * p[l];
                }
            }
            for l in 0..LANES {
                v[k0 + l] -= sum[l];
            }
        }
    }
    for k in full..times.len() {
        for (t, v) in trends.iter().zip(values.iter_mut()) {
            v[k] -= t.eval(times[k]);
        }
    }
}

/// Least-squares Legendre polynomial of `order` through `(times, values)`, scaled on
/// `[t_min, t_max]` (the caller's span, e.g. the whole record, so that evaluating at every
/// sample never extrapolates). At least `order + 2` points are required, so the fit has one
/// degree of freedom left.
pub fn fit_trend(
    times: &[f64],
    values: &[f64],
    order: usize,
    t_min: f64,
    t_max: f64,
) -> Result<Trend, TrendError> {
    let n = times.len();
    if n < order + 2 {
        return Err(TrendError::TooFewPoints { points: n, order });
    }
    if t_max.partial_cmp(&t_min) != Some(std::cmp::Ordering::Greater) {
        return Err(TrendError::EmptySpan);
    }
    if times.iter().chain(values).any(|x| !x.is_finite()) {
        return Err(TrendError::NotFinite);
    }
    let p = order + 1;
    let mut row = vec![0.0; p];
    let mut a = DMatrix::zeros(n, p);
    for (i, &t) in times.iter().enumerate() {
        legendre(scaled_time(t, t_min, t_max), order, &mut row);
        for (j, &x) in row.iter().enumerate() {
            a[(i, j)] = x;
        }
    }
    let qr = a.qr();
    let r = qr.r();
    let largest = (0..p).map(|j| r[(j, j)].abs()).fold(0.0, f64::max);
    if (0..p).any(|j| r[(j, j)].abs() <= 1e-12 * largest) {
        return Err(TrendError::Singular(order));
    }
    let qtb = qr.q().transpose() * DVector::from_column_slice(values);
    let c = r
        .solve_upper_triangular(&qtb)
        .ok_or(TrendError::Singular(order))?;
    Ok(Trend {
        coefficients: c.iter().copied().collect(),
        t_min,
        t_max,
    })
}

#[cfg(test)]
mod tests {
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    #[test]
    fn evaluating_many_times_is_evaluating_each() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        for order in [0, 1, 2, 5, 13] {
            let coefficients: Vec<f64> = (0..=order).map(|_| rng.random::<f64>() - 0.5).collect();
            let trend = Trend {
                coefficients,
                t_min: 3.0,
                t_max: 1803.0,
            };
            let times: Vec<f64> = (0..1003)
                .map(|_| 3.0 + 1800.0 * rng.random::<f64>())
                .collect();
            let mut out = vec![0.0; times.len()];
            trend.eval_many(&times, &mut out);
            for (t, o) in times.iter().zip(&out) {
                assert_eq!(
                    o.to_bits(),
                    trend.eval(*t).to_bits(),
                    "order {order}, t {t}"
                );
            }
        }
    }

    #[test]
    fn subtracting_several_trends_is_subtracting_each_evaluated_alone() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut trend = |order: usize, t_max: f64| Trend {
            coefficients: (0..=order).map(|_| rng.random::<f64>() - 0.5).collect(),
            t_min: 3.0,
            t_max,
        };
        // One span and order (the shared basis), and mixed spans or orders (one by one).
        let sets: Vec<Vec<Trend>> = vec![
            vec![trend(5, 1803.0), trend(5, 1803.0), trend(5, 1803.0)],
            vec![trend(0, 1803.0), trend(0, 1803.0)],
            vec![trend(1, 1803.0)],
            vec![trend(13, 1803.0), trend(13, 1803.0)],
            vec![trend(5, 1803.0), trend(4, 1803.0)],
            vec![trend(5, 1803.0), trend(5, 1700.0)],
            vec![],
        ];
        for (i, set) in sets.iter().enumerate() {
            for n in [0, 1, 3, 4, 1003] {
                let times: Vec<f64> = (0..n).map(|_| 3.0 + 1800.0 * rng.random::<f64>()).collect();
                let values: Vec<Vec<f64>> = set
                    .iter()
                    .map(|_| (0..n).map(|_| 100.0 * rng.random::<f64>()).collect())
                    .collect();
                let mut outs = values.clone();
                let refs: Vec<&Trend> = set.iter().collect();
                let mut slots: Vec<&mut [f64]> = outs.iter_mut().map(Vec::as_mut_slice).collect();
                subtract_trends(&refs, &times, &mut slots);
                for ((t, v), o) in set.iter().zip(&values).zip(&outs) {
                    for k in 0..n {
                        let want = v[k] - t.eval(times[k]);
                        assert_eq!(o[k].to_bits(), want.to_bits(), "set {i}, n {n}, row {k}");
                    }
                }
            }
        }
    }

    #[test]
    fn legendre_matches_closed_forms() {
        let mut p = [0.0; 6];
        for &s in &[-1.0, -0.3, 0.0, 0.7, 1.0] {
            legendre(s, 5, &mut p);
            let s2: f64 = s * s;
            let want = [
                1.0,
                s,
                (3.0 * s2 - 1.0) / 2.0,
                (5.0 * s2 * s - 3.0 * s) / 2.0,
                (35.0 * s2 * s2 - 30.0 * s2 + 3.0) / 8.0,
                (63.0 * s2 * s2 * s - 70.0 * s2 * s + 15.0 * s) / 8.0,
            ];
            for j in 0..6 {
                assert!((p[j] - want[j]).abs() < 1e-14, "P{j}({s})");
            }
        }
    }

    #[test]
    fn a_degree_five_polynomial_is_recovered_exactly() {
        // In raw seconds of a 5 h record; the oracle evaluates the monomials of (t / 1000).
        let times: Vec<f64> = (0..3000).map(|k| 3.0 + 6.0 * f64::from(k)).collect();
        let poly = |t: f64| {
            let x = t / 1000.0;
            0.3 - 0.02 * x + 4e-3 * x * x - 3e-4 * x.powi(3) + 1e-5 * x.powi(4) - 1e-7 * x.powi(5)
        };
        let values: Vec<f64> = times.iter().map(|&t| poly(t)).collect();
        let trend = fit_trend(&times, &values, 5, 0.0, 18000.0).unwrap();
        for t in [0.0, 1.0, 4000.0, 9999.0, 17999.0, 18000.0] {
            assert!((trend.eval(t) - poly(t)).abs() < 1e-12, "t {t}");
        }
    }

    #[test]
    fn the_fit_matches_a_slow_monomial_least_squares() {
        // Slow oracle: monomials in a well-scaled variable (t / T), normal equations in f64
        // solved by nalgebra LU; fine at order 3 on [0, 1].
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let times: Vec<f64> = (0..500)
            .map(|k| f64::from(k) * 2.0 + rng.random::<f64>())
            .collect();
        let values: Vec<f64> = times
            .iter()
            .map(|t| (t / 300.0).sin() + rng.random::<f64>())
            .collect();
        let span = 1000.0;
        let trend = fit_trend(&times, &values, 3, 0.0, span).unwrap();
        let a = DMatrix::from_fn(times.len(), 4, |i, j| (times[i] / span).powi(j as i32));
        let b = DVector::from_column_slice(&values);
        let ata = a.transpose() * &a;
        let c = ata.lu().solve(&(a.transpose() * b)).unwrap();
        for &t in &times {
            let x = t / span;
            let want = c[0] + c[1] * x + c[2] * x * x + c[3] * x * x * x;
            assert!((trend.eval(t) - want).abs() < 1e-9, "t {t}");
        }
    }

    #[test]
    fn too_few_points_or_a_degenerate_span_are_errors() {
        assert!(matches!(
            fit_trend(&[1.0, 2.0, 3.0], &[1.0, 2.0, 3.0], 5, 0.0, 4.0),
            Err(TrendError::TooFewPoints { .. })
        ));
        assert_eq!(
            fit_trend(&[1.0; 8], &[1.0; 8], 2, 1.0, 1.0),
            Err(TrendError::EmptySpan)
        );
        assert_eq!(
            fit_trend(&[1.0; 8], &[1.0; 8], 2, 0.0, 2.0),
            Err(TrendError::Singular(2))
        );
        assert_eq!(
            fit_trend(&[1.0, 2.0, 3.0, f64::NAN], &[1.0; 4], 1, 0.0, 4.0),
            Err(TrendError::NotFinite)
        );
    }
}
