//! The covariance of a least-squares score `S = sum_k g_k n_k` when the measurement noise
//! `n` is not white but a random walk and an integrated random walk started at `t0`:
//!
//! ```text
//! n(t) = sigma_rw W1(t - t0) + sigma_irw int_t0^t W2(s - t0) ds      (W1, W2 Wiener processes)
//! ```
//!
//! Why: the velocity errors of a static-base navigation integrate the gyros' angle random
//! walk twice (`v = g int phi`, `phi` a random walk of intensity `N`) and the accelerometers'
//! velocity random walk once. A white-noise model of such residuals says nothing true about
//! the states whose regressors are slow (a bias: `t^2 / 2`), however it is scaled; with the
//! intensities known, the estimate's covariance is `P Cov(S) P` exactly (`S = H^T R^-1 n`).
//!
//! # Method
//! On the rows' grid, the walks advance by independent steps over each interval
//! `dt_j = t_j - t_{j-1}` (`t_{-1} = t0`): `n_rw,k = sum_{j<=k} zeta_j` with
//! `var zeta_j = sigma_rw^2 dt_j`, and `n_irw,k = sum_{i<=k} phi_i dt_i`,
//! `phi_i = sum_{j<=i} eta_j`, `var eta_j = sigma_irw^2 dt_j` (the inner walk held over each
//! interval at its value at the interval's end). Exchanging the sums,
//! `S = sum_j zeta_j a_j + sum_j eta_j c_j` with the reverse cumulative sums
//! `a_j = sum_{k>=j} g_k` and `c_j = sum_{i>=j} dt_i a_i`, so
//! `Cov(S) = sum_j dt_j (sigma_rw^2 a_j a_j^T + sigma_irw^2 c_j c_j^T)`, one backward pass,
//! `O(rows n^2)`. Tested against the double sum over the noise's covariance matrix.

/// The walks of the noise: `sigma_rw` (unit per sqrt(s)) and `sigma_irw` (unit per s^(3/2)).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Walk {
    pub random_walk: f64,
    pub integrated: f64,
}

/// The caller's scratch for `n` states: the two reverse cumulative sums.
#[derive(Debug, Clone)]
pub struct ScoreScratch {
    a: Vec<f64>,
    c: Vec<f64>,
}

impl ScoreScratch {
    pub fn new(n: usize) -> Self {
        Self {
            a: vec![0.0; n],
            c: vec![0.0; n],
        }
    }
}

/// Adds `Cov(S)` to `out` (`n x n`, row-major, `n` the scratch's). `g` holds one row of `n`
/// per time (`g.len() == time.len() * n`); `time` is increasing and not before `t0`.
pub fn add_score_covariance(
    time: &[f64],
    t0: f64,
    g: &[f64],
    walk: Walk,
    scratch: &mut ScoreScratch,
    out: &mut [f64],
) {
    let ScoreScratch { a, c } = scratch;
    let n = a.len();
    assert_eq!(g.len(), time.len() * n, "one row of g per time");
    assert_eq!(out.len(), n * n);
    a.fill(0.0);
    c.fill(0.0);
    let q_rw = walk.random_walk * walk.random_walk;
    let q_irw = walk.integrated * walk.integrated;
    for k in (0..time.len()).rev() {
        let before = if k == 0 { t0 } else { time[k - 1] };
        let dt = time[k] - before;
        for j in 0..n {
            a[j] += g[k * n + j];
            c[j] += dt * a[j];
        }
        for i in 0..n {
            for j in 0..n {
                out[i * n + j] += dt * (q_rw * a[i] * a[j] + q_irw * c[i] * c[j]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// The noise's covariance on the grid, written out: `Cov(n_k, n_l)`.
    fn covariance(time: &[f64], t0: f64, rw: f64, irw: f64) -> Vec<Vec<f64>> {
        let m = time.len();
        let dt: Vec<f64> = (0..m)
            .map(|i| time[i] - if i == 0 { t0 } else { time[i - 1] })
            .collect();
        let mut k = vec![vec![0.0; m]; m];
        for a in 0..m {
            for b in 0..m {
                let rw_part = rw * rw * (time[a.min(b)] - t0);
                // sum_{i<=a} sum_{i'<=b} dt_i dt_i' cov(phi_i, phi_i')
                let mut irw_part = 0.0;
                for i in 0..=a {
                    for j in 0..=b {
                        irw_part += dt[i] * dt[j] * irw * irw * (time[i.min(j)] - t0);
                    }
                }
                k[a][b] = rw_part + irw_part;
            }
        }
        k
    }

    #[test]
    fn equals_the_double_sum_over_the_noise_covariance() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for &(m, n) in &[(1, 1), (7, 2), (40, 3)] {
            let t0 = 0.3;
            let mut time = Vec::new();
            let mut t = t0;
            for _ in 0..m {
                t += 0.05 + rng.random::<f64>();
                time.push(t);
            }
            let g: Vec<f64> = (0..m * n).map(|_| rng.random::<f64>() - 0.5).collect();
            let (rw, irw) = (0.7, 1.3);
            let mut out = vec![0.0; n * n];
            let walk = Walk {
                random_walk: rw,
                integrated: irw,
            };
            add_score_covariance(&time, t0, &g, walk, &mut ScoreScratch::new(n), &mut out);
            let k = covariance(&time, t0, rw, irw);
            for i in 0..n {
                for j in 0..n {
                    let mut want = 0.0;
                    for p in 0..m {
                        for q in 0..m {
                            want += g[p * n + i] * k[p][q] * g[q * n + j];
                        }
                    }
                    let got = out[i * n + j];
                    assert!(
                        (got - want).abs() <= 1e-12 * want.abs().max(1.0),
                        "{m}x{n} [{i}{j}]: {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn matches_simulated_walks() {
        // The score of a slow regressor (t^2) and a fast one (cos) over simulated noise: the
        // sample variance over 4000 draws against the formula, within its 5-sigma scatter.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let m = 200;
        let time: Vec<f64> = (1..=m).map(|k| f64::from(k) * 0.1).collect();
        let g: Vec<f64> = time
            .iter()
            .flat_map(|&t| [t * t / 2.0, (3.0 * t).cos()])
            .collect();
        let (rw, irw) = (0.2, 0.05);
        let mut out = vec![0.0; 4];
        let walk = Walk {
            random_walk: rw,
            integrated: irw,
        };
        add_score_covariance(&time, 0.0, &g, walk, &mut ScoreScratch::new(2), &mut out);
        let draws = 4000;
        let mut sum = [0.0; 2];
        let mut sum2 = [0.0; 2];
        let gauss = |rng: &mut ChaCha8Rng| {
            let (u, v): (f64, f64) = (rng.random(), rng.random());
            (-2.0 * (1.0 - u).ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
        for _ in 0..draws {
            let (mut w1, mut w2, mut int2, mut last) = (0.0, 0.0, 0.0, 0.0);
            let mut s = [0.0; 2];
            for (k, &t) in time.iter().enumerate() {
                let dt: f64 = t - last;
                last = t;
                w1 += rw * dt.sqrt() * gauss(&mut rng);
                w2 += irw * dt.sqrt() * gauss(&mut rng);
                int2 += w2 * dt;
                let noise = w1 + int2;
                s[0] += g[2 * k] * noise;
                s[1] += g[2 * k + 1] * noise;
            }
            for j in 0..2 {
                sum[j] += s[j];
                sum2[j] += s[j] * s[j];
            }
        }
        for j in 0..2 {
            let d = f64::from(draws);
            let var = sum2[j] / d - (sum[j] / d).powi(2);
            let want = out[j * 2 + j];
            let se = want * (2.0 / d).sqrt();
            assert!(
                (var - want).abs() < 5.0 * se,
                "score {j}: {var} vs {want} (se {se})"
            );
        }
    }
}
