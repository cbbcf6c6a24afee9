//! The Bartlett (Newey-West) long-run covariance of a series of score vectors, the "meat" of a
//! serial-correlation-robust sandwich.
//!
//! With `u_b` the score of block `b` (`p` values) and `L` lags, the estimate is
//! `M = sum_{|l| <= L} (1 - |l| / (L + 1)) G_l`, `G_l = sum_b u_b u_{b-l}^T` (`G_{-l} = G_l^T`).
//! Summed lag by lag that is `O(blocks L p^2)`: most of the 30 ms of a 5-hour record's final
//! delay fit, whose 20 000 thinned rows are blocks of one with 100 lags. The same number is `1 / (L + 1)` times the sum
//! over every window of `L + 1` consecutive blocks (the record padded with zeros at both ends)
//! of `S S^T`, `S` the window's sum: a pair of blocks `l` apart shares exactly `L + 1 - l`
//! windows. Each window's sum is the previous one's plus one block and minus another, so the
//! cost is `O(blocks p^2)`, and the result is positive semi-definite by construction.

/// `M` of the module documentation for `p`-vectors stored row-major in `scores` (block `b` is
/// `scores[b p .. (b + 1) p]`), row-major `p x p`. `lags` is clamped to the blocks present.
///
/// # Panics
/// If `p` is zero or `scores.len()` is not a multiple of `p`.
pub fn bartlett_meat(scores: &[f64], p: usize, lags: usize) -> Vec<f64> {
    assert!(p > 0 && scores.len().is_multiple_of(p));
    let nb = scores.len() / p;
    let mut meat = vec![0.0; p * p];
    if nb == 0 {
        return meat;
    }
    let lags = lags.min(nb - 1);
    // The window sum moves by one block at each end per window. Its running value is summed
    // afresh every `lags + 1` windows, so rounding cannot build up over the record: scores of
    // drifting residuals have partial sums far larger than any window's, and a difference of
    // prefix sums would cancel most of a window's digits.
    let mut window = vec![0.0; p];
    // Windows end at block `end - 1` (end = 1 ..= nb + lags) and cover blocks
    // `lo = end - (lags + 1)` (clamped to 0) up to `hi = end` (clamped to nb), exclusive.
    for end in 1..=nb + lags {
        let (hi, lo) = (end.min(nb), end.saturating_sub(lags + 1));
        if lags == 0 || end % (lags + 1) == 1 {
            window.fill(0.0);
            for b in lo..hi {
                for j in 0..p {
                    window[j] += scores[b * p + j];
                }
            }
        } else {
            if end <= nb {
                for j in 0..p {
                    window[j] += scores[(end - 1) * p + j];
                }
            }
            if end > lags + 1 {
                for j in 0..p {
                    window[j] -= scores[(lo - 1) * p + j];
                }
            }
        }
        for i in 0..p {
            for j in i..p {
                meat[i * p + j] += window[i] * window[j];
            }
        }
    }
    let scale = 1.0 / (lags + 1) as f64;
    for i in 0..p {
        for j in i..p {
            let m = meat[i * p + j] * scale;
            meat[i * p + j] = m;
            meat[j * p + i] = m;
        }
    }
    meat
}

#[cfg(test)]
mod tests {
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// The definition, lag by lag.
    fn meat_by_lags(scores: &[f64], p: usize, lags: usize) -> Vec<f64> {
        let nb = scores.len() / p;
        let lags = lags.min(nb.saturating_sub(1));
        let u = |b: usize, j: usize| scores[b * p + j];
        let mut meat = vec![0.0; p * p];
        for l in 0..=lags {
            let w = 1.0 - l as f64 / (lags + 1) as f64;
            for i in 0..p {
                for j in 0..p {
                    let g: f64 = (l..nb).map(|b| u(b, i) * u(b - l, j)).sum();
                    let gt: f64 = (l..nb).map(|b| u(b, j) * u(b - l, i)).sum();
                    meat[i * p + j] += w * if l == 0 { g } else { g + gt };
                }
            }
        }
        meat
    }

    #[test]
    fn window_sums_give_the_lag_by_lag_definition() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for (nb, p, lags) in [
            (1, 1, 0),
            (1, 3, 5),
            (2, 2, 1),
            (50, 3, 0),
            (50, 3, 7),
            (300, 4, 100),
            (40, 2, 60),
        ] {
            // Correlated scores with a non-zero mean, as a fit's block sums can have.
            let mut scores = Vec::with_capacity(nb * p);
            let mut state = vec![0.0; p];
            for _ in 0..nb {
                for s in &mut state {
                    *s = 0.8 * *s + rng.random_range(-1.0..1.0) + 0.1;
                    scores.push(*s);
                }
            }
            let got = bartlett_meat(&scores, p, lags);
            let want = meat_by_lags(&scores, p, lags);
            let size = want.iter().fold(0.0f64, |a, x| a.max(x.abs()));
            for (g, w) in got.iter().zip(&want) {
                // Both are sums of nb (L + 1) products of O(1) values: rounding stays near
                // 1e-16 relative to the largest entry times the number of terms' square root.
                assert!(
                    (g - w).abs() <= 1e-13 * size.max(1.0),
                    "nb {nb} p {p} L {lags}: {g} vs {w}"
                );
            }
        }
    }

    #[test]
    fn no_blocks_give_a_zero_meat() {
        assert_eq!(bartlett_meat(&[], 2, 10), vec![0.0; 4]);
    }
}
