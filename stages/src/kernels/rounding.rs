//! `nearest` and `floor` with exactly the results of `f64::round_ties_even` and `f64::floor`,
//! for the per-row loops.
//!
//! On the baseline x86-64 target (SSE2, no SSE4.1 `roundsd`) the standard rounding functions
//! are calls into the C library; in the unwrapping and block-index loops over 3.6 M rows they
//! were 2 % of a whole recipe's time, and a call in a loop also keeps it from vectorising.
//! Magnitudes from `2^52` up are already integers, and NaN and infinities come back as they
//! are, as from the standard functions.

/// Below this magnitude an `f64` may have a fractional part.
const INTEGRAL_FROM: f64 = 4_503_599_627_370_496.0; // 2^52

/// `x.round_ties_even()`: the nearest integer, halfway cases to the even one. Branch-free, so
/// the loops that use it vectorise: adding and subtracting `2^52` leaves the nearest integer
/// of any magnitude below `2^52` (the sum has no fraction bits left).
#[inline]
#[must_use]
pub fn nearest(x: f64) -> f64 {
    let a = x.abs();
    let r = ((a + INTEGRAL_FROM) - INTEGRAL_FROM).copysign(x);
    if a < INTEGRAL_FROM { r } else { x }
}

/// `x.floor()`: the largest integer not above `x`.
#[inline]
#[must_use]
pub fn floor(x: f64) -> f64 {
    if x.abs() < INTEGRAL_FROM {
        let t = x as i64 as f64;
        if t > x { t - 1.0 } else { t.copysign(x) }
    } else {
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn same(a: f64, b: f64) -> bool {
        a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())
    }

    #[test]
    fn agrees_bit_for_bit_with_the_standard_functions() {
        let mut cases = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.5,
            -1.5,
            2.5,
            -2.5,
            0.499_999_999_999_999_94,
            -0.499_999_999_999_999_94,
            1.0 - f64::EPSILON / 2.0,
            -1.0 + f64::EPSILON / 2.0,
            f64::MIN_POSITIVE,
            -f64::MIN_POSITIVE,
            INTEGRAL_FROM - 0.5,
            -(INTEGRAL_FROM - 0.5),
            INTEGRAL_FROM,
            2.0 * INTEGRAL_FROM + 2.0,
            1e300,
            -1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
            f64::MAX,
            f64::MIN,
        ];
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..200_000 {
            let scale = 10f64.powi(rng.random_range(-3..17));
            cases.push((rng.random::<f64>() - 0.5) * scale);
            // Values near half-integers and integers, where rounding decides.
            let k = f64::from(rng.random_range(-1000..1000));
            let ulp = f64::EPSILON * k.abs().max(1.0);
            let off = f64::from(rng.random_range(-3..=3)) * ulp;
            cases.push(k + 0.5 + off);
            cases.push(k + off);
        }
        for x in cases {
            assert!(
                same(floor(x), x.floor()),
                "floor({x:e}): {} vs {}",
                floor(x),
                x.floor()
            );
            let want = x.round_ties_even();
            assert!(
                same(nearest(x), want),
                "nearest({x:e}): {} vs {want}",
                nearest(x)
            );
        }
    }
}
