//! `cos phi` and `sin phi` of long runs of angles, several times faster than `f64::sin_cos`.
//!
//! The harmonic fit needs the unit phasor of every row's table angle twice (to accumulate its
//! sums, then to subtract the fit), and of a multiple of it wherever the harmonics skip ahead;
//! through the C library's `sincos` that was 4 % of a whole rate-biased recipe. Here the angle
//! is reduced to `r = phi - q pi/2` with `|r| <= pi/4` (a two-part constant keeps the reduction
//! exact far beyond a turn), the sine and cosine of `r` are the minimax polynomials of fdlibm's
//! `__kernel_sin` and `__kernel_cos` (under an ulp on that range), and the quadrant `q mod 4`
//! swaps and negates them by arithmetic with exact 0/1 and +-1 factors. The loop has no branch
//! and no table, so it vectorises; the result is within a few units in the last place of
//! `sin_cos`.

// `unit_phasors` is inlined on purpose (see its documentation); the constants are written as
// fdlibm publishes them.
#![allow(clippy::inline_always, clippy::excessive_precision)]

use std::f64::consts::FRAC_2_PI;

/// `pi/2` in two parts: the first 33 bits, so that `q * PIO2_HI` is exact for `|q| < 2^20`,
/// and the rest (fdlibm's `pio2_1`, `pio2_1t`).
const PIO2_HI: f64 = 1.570_796_326_734_125_614_17;
const PIO2_LO: f64 = 6.077_100_506_506_192_249_32e-11;

/// Beyond this many quarter turns the two-part reduction is no longer exact; such angles take
/// the library's path.
const QUARTERS_LIMIT: f64 = 1_048_576.0; // 2^20

/// Adding and subtracting `1.5 * 2^52` rounds a float of magnitude below `2^51` to an integer
/// (ties to even), and leaves that integer in the low bits of the sum.
const ROUNDER: f64 = 6_755_399_441_055_744.0;

// fdlibm `__kernel_sin` and `__kernel_cos`.
const S1: f64 = -1.666_666_666_666_663_243_48e-01;
const S2: f64 = 8.333_333_333_322_489_461_24e-03;
const S3: f64 = -1.984_126_982_985_794_931_34e-04;
const S4: f64 = 2.755_731_370_707_006_767_89e-06;
const S5: f64 = -2.505_076_025_340_686_341_95e-08;
const S6: f64 = 1.589_690_995_211_550_102_21e-10;
const C1: f64 = 4.166_666_666_666_660_190_37e-02;
const C2: f64 = -1.388_888_888_887_410_957_49e-03;
const C3: f64 = 2.480_158_728_947_672_941_78e-05;
const C4: f64 = -2.755_731_435_139_066_330_35e-07;
const C5: f64 = 2.087_572_321_298_174_827_90e-09;
const C6: f64 = -1.135_964_755_778_819_482_65e-11;

/// `(cos phi, sin phi)` for every angle of `phi` (rad) into `cos` and `sin` (same length).
/// Non-finite angles give NaN, as `sin_cos` does.
///
/// Inlined, so that callers compiled for wider vectors (the harmonic fit's AVX2 copies) get
/// this loop compiled for them too.
///
/// # Panics
/// If the three slices differ in length.
#[inline(always)]
pub fn unit_phasors(phi: &[f64], cos: &mut [f64], sin: &mut [f64]) {
    const ONE: u64 = 0x3ff0_0000_0000_0000; // 1.0
    assert!(phi.len() == cos.len() && phi.len() == sin.len());
    for ((&p, c), s) in phi.iter().zip(cos.iter_mut()).zip(sin.iter_mut()) {
        let shifted = p * FRAC_2_PI + ROUNDER;
        let q = shifted - ROUNDER;
        let quadrant = shifted.to_bits();
        let r = (p - q * PIO2_HI) - q * PIO2_LO;
        let z = r * r;
        let sr = r + r * z * (S1 + z * (S2 + z * (S3 + z * (S4 + z * (S5 + z * S6)))));
        let cr = 1.0 - 0.5 * z + z * z * (C1 + z * (C2 + z * (C3 + z * (C4 + z * (C5 + z * C6)))));
        // Odd quadrants swap the two (cos = -sin r, sin = cos r); quadrants 2 and 3 negate.
        let odd = f64::from_bits(0u64.wrapping_sub(quadrant & 1) & ONE);
        let even = 1.0 - odd;
        let sign = f64::from_bits(((quadrant & 2) << 62) | ONE);
        *c = (cr * even - sr * odd) * sign;
        *s = (sr * even + cr * odd) * sign;
    }
    // Angles too large for the exact reduction (NaN and infinities are NaN already); the
    // scan for them is a branch-free fold.
    let limit = QUARTERS_LIMIT / FRAC_2_PI;
    let large = |p: f64| p.abs() >= limit && p.is_finite();
    if phi.iter().fold(false, |any, &p| any | large(p)) {
        for ((&p, c), s) in phi.iter().zip(cos.iter_mut()).zip(sin.iter_mut()) {
            if large(p) {
                (*s, *c) = p.sin_cos();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, TAU};

    #[test]
    fn the_constant_split_is_exact_enough() {
        // PIO2_HI * q exact: its low 20 mantissa bits are zero.
        assert_eq!(PIO2_HI.to_bits() & ((1 << 20) - 1), 0);
        assert!((PIO2_HI + PIO2_LO - FRAC_PI_2).abs() < 1e-17);
    }

    #[test]
    fn agrees_with_sin_cos_to_a_few_ulp() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut phi: Vec<f64> = (0..100_000).map(|_| rng.random::<f64>() * TAU).collect();
        // Around quadrant boundaries and their middles, negative angles, many turns.
        for j in -40..=40 {
            let x = FRAC_PI_2 * f64::from(j);
            phi.extend([
                x,
                x + 1e-17,
                x - 1e-15,
                x + FRAC_PI_4,
                x - FRAC_PI_4 + 1e-16,
            ]);
        }
        phi.extend((0..10_000).map(|_| (rng.random::<f64>() - 0.5) * 2e4));
        phi.extend([0.0, -0.0, 1e-300, -1e-300]);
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
