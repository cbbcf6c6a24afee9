//! Amplitude spectra of whole revolutions in the angle domain (methods.md section 5).
//!
//! Each revolution is resampled onto `M` uniform angles, so harmonic `k` of the rotation is an
//! exact DFT bin whatever the rate or its wobble: bin `k` of one revolution, or bin `R k` of
//! `R` revolutions laid end to end.

use std::sync::Arc;

use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};

/// Linear interpolation of `values` (sampled at the angles `angle`, monotone in either
/// direction) at `M = out.len()` uniform angles `lo + 2 pi j / M`, `j = 0..M`. Grid points
/// outside the sampled range take the nearest sample's value (at most one sample step away
/// for a complete revolution).
pub fn resample_revolution(angle: &[f64], values: &[f64], lo: f64, out: &mut [f64]) {
    let m = out.len();
    let n = angle.len();
    assert_eq!(n, values.len());
    assert!(n > 0 && m > 0);
    let increasing = n < 2 || angle[n - 1] >= angle[0];
    // Index into the samples in increasing-angle order.
    let at = |i: usize| if increasing { i } else { n - 1 - i };
    let step = std::f64::consts::TAU / m as f64;
    let mut i = 0;
    for (j, o) in out.iter_mut().enumerate() {
        let x = lo + step * j as f64;
        while i + 1 < n && angle[at(i + 1)] <= x {
            i += 1;
        }
        let (a0, v0) = (angle[at(i)], values[at(i)]);
        if x <= a0 || i + 1 >= n {
            *o = v0;
            continue;
        }
        let (a1, v1) = (angle[at(i + 1)], values[at(i + 1)]);
        let f = if a1 > a0 { (x - a0) / (a1 - a0) } else { 0.0 };
        *o = v0 + f * (v1 - v0);
    }
}

/// A planned amplitude spectrum of a fixed length, with its scratch.
pub struct AmplitudeSpectrum {
    fft: Arc<dyn Fft<f64>>,
    buffer: Vec<Complex<f64>>,
    scratch: Vec<Complex<f64>>,
}

impl std::fmt::Debug for AmplitudeSpectrum {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "AmplitudeSpectrum({})", self.buffer.len())
    }
}

impl AmplitudeSpectrum {
    pub fn new(len: usize) -> Self {
        let fft = FftPlanner::new().plan_fft_forward(len);
        let scratch = vec![Complex::default(); fft.get_inplace_scratch_len()];
        Self {
            fft,
            buffer: vec![Complex::default(); len],
            scratch,
        }
    }

    /// `out[b] = (2 / L) |X[b]|` for bins `b = 0..out.len()` of the length-`L` DFT of `x`
    /// (the amplitude of a sinusoid that sits exactly on bin `b`).
    pub fn amplitudes(&mut self, x: &[f64], out: &mut [f64]) {
        let len = self.buffer.len();
        assert_eq!(x.len(), len);
        assert!(out.len() <= len);
        for (b, v) in self.buffer.iter_mut().zip(x) {
            *b = Complex::new(*v, 0.0);
        }
        self.fft
            .process_with_scratch(&mut self.buffer, &mut self.scratch);
        let scale = 2.0 / len as f64;
        for (o, b) in out.iter_mut().zip(&self.buffer) {
            *o = b.norm() * scale;
        }
    }
}

/// The median of `values` (which it reorders); `NaN` when empty.
pub fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mid = values.len() / 2;
    let (_, m, _) = values.select_nth_unstable_by(mid, f64::total_cmp);
    let upper = *m;
    if values.len() % 2 == 1 {
        upper
    } else {
        let lower = values[..mid]
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        0.5 * (lower + upper)
    }
}

/// Harmonic amplitudes and noise floors of `R` revolutions laid end to end
/// (`x.len() = R M`, `R >= 2`): harmonic `k` is bin `R k`.
#[derive(Debug, Clone, PartialEq)]
pub struct HarmonicSpectrum {
    /// Amplitude of harmonics `k = 1..=kmax`.
    pub amplitude: Vec<f64>,
    /// Per harmonic: the median amplitude of the non-harmonic bins within half a harmonic
    /// spacing of it. Quantisation noise is blue (it rises with frequency), so a floor taken
    /// where the harmonic is tests it against the noise it actually competes with.
    pub local_floor: Vec<f64>,
    /// The median amplitude of all non-harmonic bins `1..=R kmax` (the paper's one floor).
    pub global_floor: f64,
}

/// The spectrum of `R` concatenated revolutions, see [`HarmonicSpectrum`].
pub fn concatenated_harmonics(
    x: &[f64],
    revolutions: usize,
    kmax: usize,
    spectrum: &mut AmplitudeSpectrum,
    scratch: &mut Vec<f64>,
) -> HarmonicSpectrum {
    let r = revolutions;
    assert!(r >= 2, "a noise floor needs bins between the harmonics");
    let bins = (r * (kmax + 1)).min(x.len() / 2 + 1);
    scratch.clear();
    scratch.resize(bins, 0.0);
    spectrum.amplitudes(x, scratch);
    let amplitude: Vec<f64> = (1..=kmax).map(|k| scratch[r * k]).collect();
    let half = r / 2;
    let local_floor = (1..=kmax)
        .map(|k| {
            let lo = (r * k).saturating_sub(half).max(1);
            let hi = (r * k + half).min(bins - 1);
            let mut v: Vec<f64> = (lo..=hi)
                .filter(|b| b % r != 0)
                .map(|b| scratch[b])
                .collect();
            median(&mut v)
        })
        .collect();
    let mut noise: Vec<f64> = (1..=(r * kmax).min(bins - 1))
        .filter(|b| b % r != 0)
        .map(|b| scratch[b])
        .collect();
    HarmonicSpectrum {
        amplitude,
        local_floor,
        global_floor: median(&mut noise),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::TAU;

    #[test]
    fn resampling_a_smooth_function_is_accurate_in_both_directions() {
        let n = 1200;
        let angle: Vec<f64> = (0..n)
            .map(|i| TAU * (f64::from(i) + 0.5) / f64::from(n))
            .collect();
        let f = |a: f64| (3.0 * a).sin() + 0.5 * (a + 0.2).cos();
        let values: Vec<f64> = angle.iter().map(|&a| f(a)).collect();
        let mut out = vec![0.0; 1024];
        resample_revolution(&angle, &values, 0.0, &mut out);
        let step = TAU / 1024.0;
        // Linear interpolation error <= h^2/8 max|f''| = (2 pi/1200)^2/8 * 9.5
        let bound = (TAU / 1200.0_f64).powi(2) / 8.0 * 9.5 + 1e-12;
        for (j, o) in out.iter().enumerate().skip(1) {
            assert!((o - f(step * j as f64)).abs() <= bound, "{j}");
        }
        let rev_angle: Vec<f64> = angle.iter().rev().copied().collect();
        let rev_values: Vec<f64> = values.iter().rev().copied().collect();
        let mut back = vec![0.0; 1024];
        resample_revolution(&rev_angle, &rev_values, 0.0, &mut back);
        assert_eq!(out, back);
    }

    #[test]
    fn amplitudes_match_a_naive_dft() {
        let x: Vec<f64> = (0..96)
            .map(|i| (f64::from(i) * 0.37).sin() + 0.1 * f64::from(i % 7))
            .collect();
        let mut spec = AmplitudeSpectrum::new(96);
        let mut out = vec![0.0; 49];
        spec.amplitudes(&x, &mut out);
        for (b, o) in out.iter().enumerate() {
            let (mut re, mut im) = (0.0, 0.0);
            for (n, v) in x.iter().enumerate() {
                let w = -TAU * (b * n) as f64 / 96.0;
                re += v * w.cos();
                im += v * w.sin();
            }
            let naive = 2.0 / 96.0 * re.hypot(im);
            assert!((o - naive).abs() < 1e-12, "bin {b}");
        }
    }

    #[test]
    fn a_harmonic_sits_on_its_bin_of_concatenated_revolutions() {
        let (r, m) = (20, 64);
        let x: Vec<f64> = (0..r * m)
            .map(|i| {
                let a = TAU * (i % m) as f64 / m as f64;
                0.3 * (4.0 * a + 1.0).sin() + 0.05 * (9.0 * a).cos()
            })
            .collect();
        let mut spec = AmplitudeSpectrum::new(r * m);
        let h = concatenated_harmonics(&x, r, 10, &mut spec, &mut Vec::new());
        let a = &h.amplitude;
        assert!((a[3] - 0.3).abs() < 1e-12 && (a[8] - 0.05).abs() < 1e-12);
        assert!(a[0] < 1e-12 && h.global_floor < 1e-12);
        assert!(h.local_floor.iter().all(|f| *f < 1e-12));
    }

    #[test]
    fn white_noise_floor_matches_its_rayleigh_median() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let (r, m) = (20, 256);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let sigma = 0.7;
        let x: Vec<f64> = (0..r * m)
            .map(|_| {
                let v: f64 = StandardNormal.sample(&mut rng);
                sigma * v
            })
            .collect();
        let mut spec = AmplitudeSpectrum::new(r * m);
        let h = concatenated_harmonics(&x, r, 40, &mut spec, &mut Vec::new());
        // (2/L)|X| of white noise is Rayleigh with scale s = sigma sqrt(2/L): median
        // s sqrt(2 ln 2). 760 bins give the median to about 1.2/sqrt(760) ~ 4 % (1 sigma).
        let s = sigma * (2.0 / (r * m) as f64).sqrt();
        let expected = s * (2.0 * std::f64::consts::LN_2).sqrt();
        assert!(
            (h.global_floor / expected - 1.0).abs() < 0.15,
            "{}",
            h.global_floor / expected
        );
    }

    #[test]
    fn median_of_odd_and_even_lengths() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(&mut []).is_nan());
    }
}
