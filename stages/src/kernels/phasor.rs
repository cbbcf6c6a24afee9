//! `cos phi` and `sin phi` of long runs of angles, several times faster than `f64::sin_cos`.
//!
//! The harmonic fit needs the unit phasor of every row's table angle twice (to accumulate its
//! sums, then to subtract the fit); through the C library's `sincos` that was 4 % of a whole
//! rate-biased recipe. Here the angle is split as `phi = j (2 pi / M) + e` with `|e| <= pi / M`
//! (a two-part constant keeps the split exact far beyond a turn), the phasor of `j 2 pi / M` is
//! read from a table and that of `e` is a short Taylor series (for `M = 256` the first omitted
//! terms are below 2e-20), and the two are multiplied: the result is within a few units in the
//! last place of `sin_cos`.

use std::f64::consts::TAU;
use std::sync::OnceLock;

/// Points of the unit circle in the table.
const TABLE_POINTS: usize = 256;

/// `2 pi / M` in two parts: `STEP_HI` has trailing zero bits, so `j * STEP_HI` is exact for
/// `|j| < 2^26`, and `STEP_HI + STEP_LO` is `2 pi / M` to twice the precision of an `f64`.
const STEP_HI: f64 = {
    let bits = (TAU / TABLE_POINTS as f64).to_bits() & !((1u64 << 27) - 1);
    f64::from_bits(bits)
};
const STEP_LO: f64 = {
    // `TAU` itself is `2 pi` rounded; its rounding error (2.4e-16) is added back so that
    // angles of many turns keep their phase.
    const TAU_LO: f64 = 2.449_293_598_294_706_4e-16;
    (TAU / TABLE_POINTS as f64 - STEP_HI) + TAU_LO / TABLE_POINTS as f64
};

/// Beyond this many table steps the two-part split is no longer exact; such angles take the
/// library's path (also far below the range of [`ROUNDER`]).
const SPLIT_LIMIT: f64 = 67_108_864.0; // 2^26

fn table() -> &'static [(f64, f64)] {
    static TABLE: OnceLock<Vec<(f64, f64)>> = OnceLock::new();
    TABLE.get_or_init(|| {
        (0..TABLE_POINTS)
            .map(|j| {
                let (s, c) = (TAU * j as f64 / TABLE_POINTS as f64).sin_cos();
                (c, s)
            })
            .collect()
    })
}

/// Adding and subtracting `1.5 * 2^52` rounds a float of magnitude below `2^51` to an integer
/// (ties to even), and leaves that integer in the low bits of the sum.
const ROUNDER: f64 = 6_755_399_441_055_744.0;

/// `(cos phi, sin phi)` for every angle of `phi` (rad) into `cos` and `sin` (same length).
/// Non-finite angles give NaN, as `sin_cos` does.
///
/// # Panics
/// If the three slices differ in length.
pub fn unit_phasors(phi: &[f64], cos: &mut [f64], sin: &mut [f64]) {
    assert!(phi.len() == cos.len() && phi.len() == sin.len());
    let table = table();
    let per_step = TABLE_POINTS as f64 / TAU;
    // No branch in this loop, so that everything but the table lookup vectorises.
    for ((&p, c), s) in phi.iter().zip(cos.iter_mut()).zip(sin.iter_mut()) {
        let shifted = p * per_step + ROUNDER;
        let steps = shifted - ROUNDER;
        let j = (shifted.to_bits() as usize) & (TABLE_POINTS - 1);
        let e = (p - steps * STEP_HI) - steps * STEP_LO;
        let (tc, ts) = table[j];
        let e2 = e * e;
        let ce = 1.0 - e2 * (0.5 - e2 * (1.0 / 24.0 - e2 * (1.0 / 720.0)));
        let se = e * (1.0 - e2 * (1.0 / 6.0 - e2 * (1.0 / 120.0 - e2 * (1.0 / 5040.0))));
        *c = tc * ce - ts * se;
        *s = ts * ce + tc * se;
    }
    // Angles too large for the exact split (NaN and infinities are NaN already).
    let limit = SPLIT_LIMIT / per_step;
    for ((&p, c), s) in phi.iter().zip(cos.iter_mut()).zip(sin.iter_mut()) {
        if p.abs() >= limit && p.is_finite() {
            (*s, *c) = p.sin_cos();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn the_constant_split_is_exact_enough() {
        // STEP_HI * j exact: its low 27 mantissa bits are zero.
        assert_eq!(STEP_HI.to_bits() & ((1 << 27) - 1), 0);
        assert!((STEP_HI + STEP_LO - TAU / TABLE_POINTS as f64).abs() < 1e-17);
    }

    #[test]
    fn agrees_with_sin_cos_to_a_few_ulp() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut phi: Vec<f64> = (0..100_000).map(|_| rng.random::<f64>() * TAU).collect();
        // Around table points and turn boundaries, negative angles, many turns.
        for j in 0..=2 * TABLE_POINTS {
            let x = TAU * j as f64 / TABLE_POINTS as f64;
            phi.extend([
                x,
                x + 1e-17,
                x - 1e-15,
                -x,
                x + TAU / (2.0 * TABLE_POINTS as f64),
            ]);
        }
        phi.extend((0..10_000).map(|_| (rng.random::<f64>() - 0.5) * 2e4));
        let mut c = vec![0.0; phi.len()];
        let mut s = vec![0.0; phi.len()];
        unit_phasors(&phi, &mut c, &mut s);
        for ((p, c), s) in phi.iter().zip(&c).zip(&s) {
            let (ws, wc) = p.sin_cos();
            // 4 ulp of 1 plus the library's own error in reducing a large angle.
            let tol = 4.0 * f64::EPSILON + p.abs() * f64::EPSILON * 0.5;
            assert!((c - wc).abs() <= tol, "cos {p}: {c} vs {wc}");
            assert!((s - ws).abs() <= tol, "sin {p}: {s} vs {ws}");
        }
    }

    #[test]
    fn huge_and_non_finite_angles_take_the_library_path() {
        let phi = [1e12, -3e15, f64::NAN, f64::INFINITY];
        let mut c = [0.0; 4];
        let mut s = [0.0; 4];
        unit_phasors(&phi, &mut c, &mut s);
        for i in 0..2 {
            let (ws, wc) = phi[i].sin_cos();
            assert_eq!((c[i], s[i]), (wc, ws));
        }
        assert!(c[2].is_nan() && s[2].is_nan() && c[3].is_nan() && s[3].is_nan());
    }
}
