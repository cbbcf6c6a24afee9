//! Least-squares fit of rotation harmonics, `y = a_0 + sum_k (a_k cos k phi + b_k sin k phi)`,
//! through sums that can be accumulated chunk by chunk and merged (methods.md section 5).
//!
//! Every entry of the normal matrix is a sum of `cos j phi` or `sin j phi` for some
//! `0 <= j <= 2 k_max` (product-to-sum identities), and the right-hand side needs
//! `sum y cos k phi`, `sum y sin k phi` for `k <= k_max`. Those sums are all a stretch of data
//! contributes: they are shared by every channel (same angle) and by every harmonic set, and
//! they add, so revolutions can be summed in any grouping (global fit, sliding windows,
//! per-revolution fits, blocks for the standard errors) from one pass over the samples.

use nalgebra::{DMatrix, DVector};

/// Samples per inner block: the recurrence arrays stay in L1 cache and the loops vectorise.
const BLOCK: usize = 512;

/// The sums of one stretch of samples for `channels` channels and harmonics up to `kmax`.
#[derive(Debug, Clone, PartialEq)]
pub struct HarmonicSums {
    pub kmax: usize,
    pub channels: usize,
    pub count: usize,
    /// `[sum cos j phi, sum sin j phi]` for `j = 0..=2 kmax`.
    trig: Vec<f64>,
    /// Per channel: `sum y`, then `sum y cos k phi, sum y sin k phi` for `k = 1..=kmax`.
    proj: Vec<f64>,
    /// Per channel: `sum y^2` (for the residual variance).
    square: Vec<f64>,
}

impl HarmonicSums {
    pub fn new(kmax: usize, channels: usize) -> Self {
        Self {
            kmax,
            channels,
            count: 0,
            trig: vec![0.0; 2 * (2 * kmax + 1)],
            proj: vec![0.0; channels * (1 + 2 * kmax)],
            square: vec![0.0; channels],
        }
    }

    /// Adds another stretch's sums (same `kmax` and channel count).
    pub fn merge(&mut self, other: &Self) {
        assert_eq!((self.kmax, self.channels), (other.kmax, other.channels));
        self.count += other.count;
        for (a, b) in self.trig.iter_mut().zip(&other.trig) {
            *a += b;
        }
        for (a, b) in self.proj.iter_mut().zip(&other.proj) {
            *a += b;
        }
        for (a, b) in self.square.iter_mut().zip(&other.square) {
            *a += b;
        }
    }

    fn cos_sum(&self, j: i64) -> f64 {
        self.trig[2 * j.unsigned_abs() as usize]
    }

    fn sin_sum(&self, j: i64) -> f64 {
        let s = self.trig[2 * j.unsigned_abs() as usize + 1];
        if j < 0 { -s } else { s }
    }

    /// The normal equations of channel `channel` for harmonics `ks` (each `1..=kmax`):
    /// unknowns `[a_0, a_k1, b_k1, a_k2, b_k2, ...]`.
    pub fn normal_equations(&self, channel: usize, ks: &[u32]) -> (DMatrix<f64>, DVector<f64>) {
        let p = 1 + 2 * ks.len();
        let mut ata = DMatrix::zeros(p, p);
        let mut atb = DVector::zeros(p);
        ata[(0, 0)] = self.count as f64;
        let base = channel * (1 + 2 * self.kmax);
        atb[0] = self.proj[base];
        for (i, &k) in ks.iter().enumerate() {
            let k = i64::from(k);
            let (ci, si) = (1 + 2 * i, 2 + 2 * i);
            ata[(0, ci)] = self.cos_sum(k);
            ata[(0, si)] = self.sin_sum(k);
            let ku = k as usize;
            atb[ci] = self.proj[base + 2 * ku - 1];
            atb[si] = self.proj[base + 2 * ku];
            for (j, &l) in ks.iter().enumerate().skip(i) {
                let l = i64::from(l);
                let (cj, sj) = (1 + 2 * j, 2 + 2 * j);
                ata[(ci, cj)] = 0.5 * (self.cos_sum(k - l) + self.cos_sum(k + l));
                ata[(si, sj)] = 0.5 * (self.cos_sum(k - l) - self.cos_sum(k + l));
                // cos k * sin l and sin k * cos l
                ata[(ci, sj)] = 0.5 * (self.sin_sum(k + l) - self.sin_sum(k - l));
                ata[(si, cj)] = 0.5 * (self.sin_sum(k + l) + self.sin_sum(k - l));
            }
        }
        for r in 0..p {
            for c in 0..r {
                ata[(r, c)] = ata[(c, r)];
            }
        }
        (ata, atb)
    }

    /// Least-squares coefficients `[a_0, a_k1, b_k1, ...]` of one channel and the residual sum
    /// of squares; `None` when the stretch does not determine them (too few or degenerate
    /// angles).
    pub fn solve(&self, channel: usize, ks: &[u32]) -> Option<(Vec<f64>, f64)> {
        let (ata, atb) = self.normal_equations(channel, ks);
        if self.count < ata.nrows() {
            return None;
        }
        // Column scaling keeps the Cholesky test meaningful whatever the record length.
        let scale: Vec<f64> = (0..ata.nrows()).map(|i| ata[(i, i)].sqrt()).collect();
        if scale.iter().any(|&s| s <= 0.0 || !s.is_finite()) {
            return None;
        }
        let scaled = DMatrix::from_fn(ata.nrows(), ata.ncols(), |r, c| {
            ata[(r, c)] / (scale[r] * scale[c])
        });
        let chol = scaled.cholesky()?;
        // A nearly singular design (angles that barely move) is not a fit.
        let diag_min = chol.l_dirty().diagonal().min();
        if diag_min < 1e-6 {
            return None;
        }
        let rhs = DVector::from_fn(atb.len(), |i, _| atb[i] / scale[i]);
        let x = chol.solve(&rhs);
        let coeffs: Vec<f64> = x.iter().zip(&scale).map(|(v, s)| v / s).collect();
        let fitted: f64 = coeffs.iter().zip(atb.iter()).map(|(c, b)| c * b).sum();
        let rss = (self.square[channel] - fitted).max(0.0);
        Some((coeffs, rss))
    }
}

/// Scratch arrays for [`accumulate`] and [`subtract`], reused across calls.
#[derive(Debug, Default, Clone)]
pub struct HarmonicScratch {
    c1: Vec<f64>,
    s1: Vec<f64>,
    cr: Vec<f64>,
    ci: Vec<f64>,
}

impl HarmonicScratch {
    fn start(&mut self, phi: &[f64]) {
        let n = phi.len();
        for v in [&mut self.c1, &mut self.s1, &mut self.cr, &mut self.ci] {
            v.clear();
            v.resize(n, 0.0);
        }
        for (i, &p) in phi.iter().enumerate() {
            let (s, c) = p.sin_cos();
            self.c1[i] = c;
            self.s1[i] = s;
            self.cr[i] = 1.0;
            self.ci[i] = 0.0;
        }
    }

    /// Advances `(cr, ci)` from `e^{i j phi}` to `e^{i (j + 1) phi}`.
    fn step(&mut self) {
        for i in 0..self.cr.len() {
            let (r, im) = (self.cr[i], self.ci[i]);
            self.cr[i] = r * self.c1[i] - im * self.s1[i];
            self.ci[i] = r * self.s1[i] + im * self.c1[i];
        }
    }
}

/// Adds the samples `phi` (rad) with channel values `columns[c]` to `sums`.
pub fn accumulate(
    phi: &[f64],
    columns: &[&[f64]],
    sums: &mut HarmonicSums,
    scratch: &mut HarmonicScratch,
) {
    assert_eq!(columns.len(), sums.channels);
    let kmax = sums.kmax;
    let stride = 1 + 2 * kmax;
    for start in (0..phi.len()).step_by(BLOCK) {
        let end = (start + BLOCK).min(phi.len());
        let block = &phi[start..end];
        scratch.start(block);
        sums.count += block.len();
        sums.trig[0] += block.len() as f64;
        for (c, col) in columns.iter().enumerate() {
            let y = &col[start..end];
            sums.proj[c * stride] += y.iter().sum::<f64>();
            sums.square[c] += y.iter().map(|v| v * v).sum::<f64>();
        }
        for j in 1..=2 * kmax {
            scratch.step();
            let (cs, ss) = dot_pair(&scratch.cr, &scratch.ci, None);
            sums.trig[2 * j] += cs;
            sums.trig[2 * j + 1] += ss;
            if j <= kmax {
                for (c, col) in columns.iter().enumerate() {
                    let (yc, ys) = dot_pair(&scratch.cr, &scratch.ci, Some(&col[start..end]));
                    sums.proj[c * stride + 2 * j - 1] += yc;
                    sums.proj[c * stride + 2 * j] += ys;
                }
            }
        }
    }
}

/// `(sum w cr, sum w ci)` with `w = 1` when `weights` is `None`; four partial sums so the loop
/// vectorises.
fn dot_pair(cr: &[f64], ci: &[f64], weights: Option<&[f64]>) -> (f64, f64) {
    let mut a = [0.0_f64; 4];
    let mut b = [0.0_f64; 4];
    let n = cr.len();
    let full = n / 4 * 4;
    match weights {
        None => {
            for i in (0..full).step_by(4) {
                for l in 0..4 {
                    a[l] += cr[i + l];
                    b[l] += ci[i + l];
                }
            }
            for i in full..n {
                a[0] += cr[i];
                b[0] += ci[i];
            }
        }
        Some(w) => {
            for i in (0..full).step_by(4) {
                for l in 0..4 {
                    a[l] += w[i + l] * cr[i + l];
                    b[l] += w[i + l] * ci[i + l];
                }
            }
            for i in full..n {
                a[0] += w[i] * cr[i];
                b[0] += w[i] * ci[i];
            }
        }
    }
    (a.iter().sum(), b.iter().sum())
}

/// Subtracts `sum_k (a_k cos k phi + b_k sin k phi)` (not the constant) from `y`, with
/// `coeffs = [a_0, a_k1, b_k1, ...]` for harmonics `ks`.
pub fn subtract(
    phi: &[f64],
    y: &mut [f64],
    ks: &[u32],
    coeffs: &[f64],
    scratch: &mut HarmonicScratch,
) {
    subtract_channels(phi, &mut [y], &[ks], &[coeffs], scratch);
}

/// [`subtract`] for several channels over the same samples `phi`: `ys[c]` loses
/// `sum_k (a_k cos k phi + b_k sin k phi)` with channel `c`'s harmonics `sets[c]` and
/// `coeffs[c]` (as for [`subtract`]). The sines and cosines of each row's angle and their
/// recurrence are computed once for all channels instead of once per channel.
pub fn subtract_channels(
    phi: &[f64],
    ys: &mut [&mut [f64]],
    sets: &[&[u32]],
    coeffs: &[&[f64]],
    scratch: &mut HarmonicScratch,
) {
    assert!(ys.len() == sets.len() && sets.len() == coeffs.len());
    let kmax = sets
        .iter()
        .flat_map(|ks| ks.iter())
        .copied()
        .max()
        .unwrap_or(0) as usize;
    if kmax == 0 {
        return;
    }
    // Dense coefficient tables over 1..=kmax, per channel.
    let tables: Vec<(Vec<f64>, Vec<f64>)> = sets
        .iter()
        .zip(coeffs)
        .map(|(ks, x)| {
            let (mut a, mut b) = (vec![0.0; kmax + 1], vec![0.0; kmax + 1]);
            for (i, &k) in ks.iter().enumerate() {
                a[k as usize] += x[1 + 2 * i];
                b[k as usize] += x[2 + 2 * i];
            }
            (a, b)
        })
        .collect();
    for start in (0..phi.len()).step_by(BLOCK) {
        let end = (start + BLOCK).min(phi.len());
        scratch.start(&phi[start..end]);
        for k in 1..=kmax {
            scratch.step();
            for (y, (a, b)) in ys.iter_mut().zip(&tables) {
                let (ak, bk) = (a[k], b[k]);
                if ak == 0.0 && bk == 0.0 {
                    continue;
                }
                for ((v, c), s) in y[start..end].iter_mut().zip(&scratch.cr).zip(&scratch.ci) {
                    *v -= ak * c + bk * s;
                }
            }
        }
    }
}

/// Amplitude and phase of `a cos + b sin` written as `A sin(k theta + phase)`
/// (recording-format v1 convention), with first-order standard errors from those of `a`, `b`
/// (taken as uncorrelated).
pub fn amplitude_phase(a: f64, b: f64, a_err: f64, b_err: f64) -> (f64, f64, f64, f64) {
    let amp = a.hypot(b);
    let phase = a.atan2(b);
    if amp == 0.0 {
        return (0.0, 0.0, a_err.hypot(b_err), std::f64::consts::PI);
    }
    let amp_err = ((a * a_err).powi(2) + (b * b_err).powi(2)).sqrt() / amp;
    let phase_err = ((b * a_err).powi(2) + (a * b_err).powi(2)).sqrt() / (amp * amp);
    (amp, phase, amp_err, phase_err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subtracting_channels_together_equals_one_at_a_time() {
        let phi: Vec<f64> = (0..3000).map(|i| 0.0123 * f64::from(i) + 0.3).collect();
        let base: Vec<f64> = (0..3000).map(|i| (f64::from(i) * 0.7).sin()).collect();
        let sets: [&[u32]; 3] = [&[1, 3], &[], &[2, 9, 4]];
        let coeffs: [&[f64]; 3] = [
            &[5.0, 0.1, -0.2, 0.05, 0.3],
            &[1.0],
            &[0.0, 0.4, 0.1, -0.03, 0.02, 0.2, -0.1],
        ];
        let mut scratch = HarmonicScratch::default();
        let mut one: Vec<Vec<f64>> = vec![base.clone(); 3];
        for c in 0..3 {
            subtract(&phi, &mut one[c], sets[c], coeffs[c], &mut scratch);
        }
        let mut all: Vec<Vec<f64>> = vec![base.clone(); 3];
        let mut views: Vec<&mut [f64]> = all.iter_mut().map(Vec::as_mut_slice).collect();
        subtract_channels(&phi, &mut views, &sets, &coeffs, &mut scratch);
        for c in 0..3 {
            for (x, y) in all[c].iter().zip(&one[c]) {
                assert!((x - y).abs() < 1e-12, "channel {c}: {x} vs {y}");
            }
        }
        assert_eq!(all[1], base, "a channel without harmonics is untouched");
    }
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn design(phi: &[f64], ks: &[u32]) -> DMatrix<f64> {
        DMatrix::from_fn(phi.len(), 1 + 2 * ks.len(), |r, c| {
            if c == 0 {
                1.0
            } else {
                let k = f64::from(ks[(c - 1) / 2]);
                if c % 2 == 1 {
                    (k * phi[r]).cos()
                } else {
                    (k * phi[r]).sin()
                }
            }
        })
    }

    fn data(n: usize, seed: u64) -> (Vec<f64>, Vec<Vec<f64>>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let phi: Vec<f64> = (0..n)
            .map(|i| 0.011 * i as f64 + rng.random::<f64>() * 0.01)
            .collect();
        let cols = (0..2)
            .map(|c| {
                phi.iter()
                    .map(|p| {
                        3.0 + f64::from(c) + 0.5 * (2.0 * p).sin() - 0.2 * (7.0 * p + 1.0).cos()
                            + rng.random::<f64>()
                            - 0.5
                    })
                    .collect()
            })
            .collect();
        (phi, cols)
    }

    #[test]
    fn matches_a_dense_least_squares_fit() {
        let (phi, cols) = data(3000, 1);
        let refs: Vec<&[f64]> = cols.iter().map(Vec::as_slice).collect();
        let mut sums = HarmonicSums::new(9, 2);
        let mut scratch = HarmonicScratch::default();
        accumulate(&phi, &refs, &mut sums, &mut scratch);
        let ks = [1, 2, 7, 9];
        let x = design(&phi, &ks);
        for (c, y) in cols.iter().enumerate() {
            let (coeffs, rss) = sums.solve(c, &ks).unwrap();
            let yv = DVector::from_column_slice(y);
            let dense = x.clone().svd(true, true).solve(&yv, 1e-14).unwrap();
            for (a, b) in coeffs.iter().zip(dense.iter()) {
                assert!((a - b).abs() < 1e-9, "{a} vs {b}");
            }
            let r = &yv - &x * &dense;
            let dense_rss = r.dot(&r);
            assert!(
                (rss - dense_rss).abs() < 1e-7 * dense_rss,
                "{rss} {dense_rss}"
            );
        }
    }

    #[test]
    fn sums_merge_in_any_grouping() {
        let (phi, cols) = data(2000, 2);
        let refs: Vec<&[f64]> = cols.iter().map(Vec::as_slice).collect();
        let mut whole = HarmonicSums::new(5, 2);
        let mut scratch = HarmonicScratch::default();
        accumulate(&phi, &refs, &mut whole, &mut scratch);
        let mut parts = HarmonicSums::new(5, 2);
        for (s, e) in [(0, 700), (700, 701), (701, 2000)] {
            let mut part = HarmonicSums::new(5, 2);
            let r: Vec<&[f64]> = cols.iter().map(|c| &c[s..e]).collect();
            accumulate(&phi[s..e], &r, &mut part, &mut scratch);
            parts.merge(&part);
        }
        assert_eq!(whole.count, parts.count);
        for (a, b) in whole.trig.iter().zip(&parts.trig) {
            assert!((a - b).abs() < 1e-9);
        }
        for (a, b) in whole.proj.iter().zip(&parts.proj) {
            assert!((a - b).abs() < 1e-9);
        }
    }

    #[test]
    fn subtract_matches_direct_evaluation() {
        let (phi, cols) = data(1500, 3);
        let ks = [2, 3, 12];
        let coeffs = [9.0, 0.1, -0.2, 0.3, 0.05, -0.01, 0.02];
        let mut y = cols[0].clone();
        subtract(&phi, &mut y, &ks, &coeffs, &mut HarmonicScratch::default());
        for (i, p) in phi.iter().enumerate() {
            let mut fit = 0.0;
            for (j, &k) in ks.iter().enumerate() {
                let k = f64::from(k);
                fit += coeffs[1 + 2 * j] * (k * p).cos() + coeffs[2 + 2 * j] * (k * p).sin();
            }
            assert!((y[i] - (cols[0][i] - fit)).abs() < 1e-10);
        }
    }

    #[test]
    fn a_stretch_that_does_not_turn_determines_nothing() {
        let phi = vec![0.5; 100];
        let y = vec![1.0; 100];
        let mut sums = HarmonicSums::new(3, 1);
        accumulate(&phi, &[&y], &mut sums, &mut HarmonicScratch::default());
        assert!(sums.solve(0, &[1, 2]).is_none());
        assert!(sums.solve(0, &[]).is_some());
    }

    #[test]
    fn amplitude_and_phase_follow_the_sine_convention() {
        // A sin(k t + p) = A sin p cos(k t) + A cos p sin(k t)
        let (amp, p) = (0.7_f64, -2.1_f64);
        let (a, b) = (amp * p.sin(), amp * p.cos());
        let (ra, rp, _, _) = amplitude_phase(a, b, 0.0, 0.0);
        assert!((ra - amp).abs() < 1e-12 && (rp - p).abs() < 1e-12);
    }
}
