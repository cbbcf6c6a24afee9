//! Weighted sums of several columns, row by row, in one pass over the output.

/// Rows summed per block: small enough that a block of the output stays in the first-level
/// cache while each column is added to it.
const BLOCK: usize = 512;

/// `out[k] = ((0 + w_0 x_0[k]) + w_1 x_1[k] + ...) - minus`, the terms added in column order,
/// so every row has the bits of adding the columns one after another into a zeroed buffer
/// (and `- 0.0` changes no value). The output is written block by block with every column
/// added to a block before the next, instead of one pass over the whole output per column.
///
/// # Panics
/// If the numbers of columns and weights differ, or a column's length differs from `out`'s.
pub fn weighted_sum(columns: &[&[f64]], weights: &[f64], minus: f64, out: &mut [f64]) {
    assert_eq!(columns.len(), weights.len());
    assert!(columns.iter().all(|c| c.len() == out.len()));
    for (b, o) in out.chunks_mut(BLOCK).enumerate() {
        let rows = b * BLOCK..b * BLOCK + o.len();
        o.fill(0.0);
        for (c, &w) in columns.iter().zip(weights) {
            for (s, &x) in o.iter_mut().zip(&c[rows.clone()]) {
                *s += w * x;
            }
        }
        for s in o.iter_mut() {
            *s -= minus;
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    #[test]
    fn the_bits_of_adding_one_column_after_another() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for (n, m, minus) in [
            (0, 3, 0.0),
            (1, 1, 0.0),
            (511, 3, 1.5e-3),
            (513, 2, 0.0),
            (2000, 4, -7.25),
        ] {
            let columns: Vec<Vec<f64>> = (0..m)
                .map(|_| (0..n).map(|_| rng.random_range(-1e3..1e3)).collect())
                .collect();
            let weights: Vec<f64> = (0..m).map(|_| rng.random_range(-2.0..2.0)).collect();
            let mut want = vec![0.0; n];
            for (c, &w) in columns.iter().zip(&weights) {
                for (s, &x) in want.iter_mut().zip(c) {
                    *s += w * x;
                }
            }
            for s in &mut want {
                *s -= minus;
            }
            let refs: Vec<&[f64]> = columns.iter().map(Vec::as_slice).collect();
            let mut got = vec![f64::NAN; n];
            weighted_sum(&refs, &weights, minus, &mut got);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want), "n {n} m {m}");
        }
    }

    #[test]
    fn negative_zero_terms_and_non_finite_values_behave_as_added_one_by_one() {
        let columns: [&[f64]; 2] = [
            &[-0.0, f64::NAN, 1.0, f64::INFINITY],
            &[-0.0, 1.0, -1.0, 1.0],
        ];
        let mut got = vec![0.0; 4];
        weighted_sum(&columns, &[1.0, 1.0], 0.0, &mut got);
        // 0 + -0 = +0, as in a zeroed buffer.
        assert_eq!(got[0].to_bits(), 0.0f64.to_bits());
        assert!(got[1].is_nan());
        assert_eq!(got[2], 0.0);
        assert_eq!(got[3], f64::INFINITY);
    }
}
