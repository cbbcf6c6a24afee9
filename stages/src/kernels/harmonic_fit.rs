//! Least-squares fit of rotation harmonics, `y = a_0 + sum_k (a_k cos k phi + b_k sin k phi)`,
//! through sums that can be accumulated chunk by chunk and merged (methods.md section 5).
//!
//! Every entry of the normal matrix is a sum of `cos j phi` or `sin j phi` for some
//! `j = |k - l|` or `k + l` of two harmonics `k, l` of the set (product-to-sum identities),
//! and the right-hand side needs `sum y cos k phi`, `sum y sin k phi` for the harmonics `k`.
//! Those sums are all a stretch of data contributes: they are shared by every channel (same
//! angle) and by every subset of the harmonics, and they add, so revolutions can be summed in
//! any grouping (global fit, sliding windows, per-revolution fits, blocks for the standard
//! errors) from one pass over the samples. Only the sums the harmonics need are computed, so
//! a sparse set (say k = 1, 2, 42) costs what its few sums cost, not all those up to 84.

// The kernels are inlined into their AVX2 copies, where they are compiled for AVX2; without
// the inlining they would run the baseline code inside those copies.
#![allow(clippy::inline_always)]

use std::sync::Arc;

use nalgebra::{DMatrix, DVector};

use super::phasor::unit_phasors;

/// Samples per inner block: the phasor arrays stay in L1 cache and the loops vectorise.
const BLOCK: usize = 512;

/// A gap in the harmonic numbers up to which the phasors are advanced step by step (6 flops a
/// sample per step); across a wider gap they are computed afresh (about 25).
const MAX_STEPS: usize = 4;

/// The sums of one stretch of samples for `channels` channels and a set of harmonics.
#[derive(Debug, Clone, PartialEq)]
pub struct HarmonicSums {
    pub kmax: usize,
    pub channels: usize,
    pub count: usize,
    /// The harmonics the sums serve (sorted, each `1..=kmax`); any subset can be solved.
    /// Shared by all the sums of one fit (a 5-hour record has 3000 revolutions).
    harmonics: Arc<[u32]>,
    /// The `j >= 1` of the angle sums the harmonics need (sorted), shared likewise.
    trig_orders: Arc<[usize]>,
    /// `[sum cos j phi, sum sin j phi]` for `j = 0`, then for each of `trig_orders`: only
    /// the sums the harmonics need are kept (a sparse set up to `k = 84` needs 10 of 169).
    trig: Vec<f64>,
    /// Per channel: `sum y`, then `sum y cos k phi, sum y sin k phi` for each of `harmonics`.
    proj: Vec<f64>,
    /// Per channel: `sum y^2` (for the residual variance).
    square: Vec<f64>,
}

impl HarmonicSums {
    /// Sums for every harmonic `1..=kmax`.
    pub fn new(kmax: usize, channels: usize) -> Self {
        let all: Vec<u32> = (1..=kmax as u32).collect();
        Self::for_harmonics(&all, channels)
    }

    /// Sums for the harmonics `harmonics` (any order, repeats ignored; each at least 1) and
    /// the subsets of them.
    ///
    /// # Panics
    /// If a harmonic is 0.
    pub fn for_harmonics(harmonics: &[u32], channels: usize) -> Self {
        let mut ks = harmonics.to_vec();
        ks.sort_unstable();
        ks.dedup();
        assert!(
            ks.first() != Some(&0),
            "harmonic 0 is the constant, always fitted"
        );
        let kmax = ks.last().copied().unwrap_or(0) as usize;
        let mut orders: Vec<usize> = ks.iter().map(|&k| k as usize).collect();
        for &k in &ks {
            for &l in &ks {
                orders.push((k + l) as usize);
                if k != l {
                    orders.push(k.abs_diff(l) as usize);
                }
            }
        }
        orders.sort_unstable();
        orders.dedup();
        Self {
            kmax,
            channels,
            count: 0,
            trig: vec![0.0; 2 * (1 + orders.len())],
            proj: vec![0.0; channels * (1 + 2 * ks.len())],
            square: vec![0.0; channels],
            harmonics: ks.into(),
            trig_orders: orders.into(),
        }
    }

    /// Zero sums with the same harmonics and channels.
    #[must_use]
    pub fn empty_like(&self) -> Self {
        Self {
            kmax: self.kmax,
            channels: self.channels,
            count: 0,
            harmonics: self.harmonics.clone(),
            trig_orders: self.trig_orders.clone(),
            trig: vec![0.0; self.trig.len()],
            proj: vec![0.0; self.proj.len()],
            square: vec![0.0; self.square.len()],
        }
    }

    /// The harmonics these sums serve.
    pub fn harmonics(&self) -> &[u32] {
        &self.harmonics
    }

    /// Adds another stretch's sums (same harmonics and channel count).
    ///
    /// # Panics
    /// If the two were made for different harmonics or channel counts.
    pub fn merge(&mut self, other: &Self) {
        assert!(self.channels == other.channels && self.harmonics == other.harmonics);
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

    /// Where the sums of order `|j|` are in `trig`.
    fn trig_slot(&self, j: i64) -> usize {
        let j = j.unsigned_abs() as usize;
        if j == 0 {
            return 0;
        }
        let i = self
            .trig_orders
            .binary_search(&j)
            .expect("an order the harmonics need");
        2 * (1 + i)
    }

    fn cos_sum(&self, j: i64) -> f64 {
        self.trig[self.trig_slot(j)]
    }

    fn sin_sum(&self, j: i64) -> f64 {
        let s = self.trig[self.trig_slot(j) + 1];
        if j < 0 { -s } else { s }
    }

    /// The normal equations of channel `channel` for harmonics `ks` (each `1..=kmax`):
    /// unknowns `[a_0, a_k1, b_k1, a_k2, b_k2, ...]`.
    ///
    /// # Panics
    /// If `ks` has a harmonic the sums were not made for.
    pub fn normal_equations(&self, channel: usize, ks: &[u32]) -> (DMatrix<f64>, DVector<f64>) {
        assert!(
            ks.iter().all(|k| self.harmonics.binary_search(k).is_ok()),
            "harmonics {ks:?} are not all among those summed, {:?}",
            self.harmonics
        );
        let p = 1 + 2 * ks.len();
        let mut ata = DMatrix::zeros(p, p);
        let mut atb = DVector::zeros(p);
        ata[(0, 0)] = self.count as f64;
        let base = channel * (1 + 2 * self.harmonics.len());
        atb[0] = self.proj[base];
        for (i, &k) in ks.iter().enumerate() {
            let k = i64::from(k);
            let (ci, si) = (1 + 2 * i, 2 + 2 * i);
            ata[(0, ci)] = self.cos_sum(k);
            ata[(0, si)] = self.sin_sum(k);
            let h = self
                .harmonics
                .binary_search(&(k as u32))
                .expect("checked above");
            atb[ci] = self.proj[base + 1 + 2 * h];
            atb[si] = self.proj[base + 2 + 2 * h];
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
    arg: Vec<f64>,
    /// The harmonic `j` whose phasors `e^{i j phi}` are in `(cr, ci)`.
    order: usize,
}

impl HarmonicScratch {
    /// Starts a block: `(c1, s1) = e^{i phi}` and `(cr, ci) = e^{i 0 phi}`.
    #[inline(always)]
    fn start(&mut self, phi: &[f64]) {
        let n = phi.len();
        for v in [&mut self.c1, &mut self.s1, &mut self.cr, &mut self.ci] {
            v.clear();
            v.resize(n, 0.0);
        }
        unit_phasors(phi, &mut self.c1, &mut self.s1);
        self.cr.fill(1.0);
        self.order = 0;
    }

    /// Brings the phasors to `e^{i (j - 1) phi}` by steps when `j` is near, or straight to
    /// `e^{i j phi}` by a fresh evaluation; returns whether one step is still due.
    #[inline(always)]
    fn approach(&mut self, phi: &[f64], j: usize) -> bool {
        debug_assert!(j > self.order);
        if j - self.order > MAX_STEPS {
            self.arg.clear();
            let jf = j as f64;
            self.arg.extend(phi.iter().map(|p| jf * p));
            unit_phasors(&self.arg, &mut self.cr, &mut self.ci);
            self.order = j;
            return false;
        }
        while self.order + 1 < j {
            step(&self.c1, &self.s1, &mut self.cr, &mut self.ci);
            self.order += 1;
        }
        true
    }
}

/// Partial sums per lane: the loops over a block keep `LANES` independent sums so that they
/// vectorise without reordering a floating-point sum.
const LANES: usize = 4;

fn lane_total(x: [f64; LANES]) -> f64 {
    (x[0] + x[1]) + (x[2] + x[3])
}

/// Advances the phasors `(cr, ci)` from `e^{i j phi}` to `e^{i (j + 1) phi}`.
#[inline(always)]
fn step(c1: &[f64], s1: &[f64], cr: &mut [f64], ci: &mut [f64]) {
    for (((r, m), &a), &b) in cr.iter_mut().zip(ci.iter_mut()).zip(c1).zip(s1) {
        let (x, y) = (*r, *m);
        *r = x * a - y * b;
        *m = x * b + y * a;
    }
}

/// One pass over a block: when `STEP`, first advances the phasors `(cr, ci)` one harmonic
/// (exactly as [`step`] does); returns `[sum cr, sum ci]` of the phasors and, per channel,
/// `[sum y cr, sum y ci]`.
#[inline(always)]
fn phasor_sums<const STEP: bool, const C: usize>(
    c1: &[f64],
    s1: &[f64],
    cr: &mut [f64],
    ci: &mut [f64],
    ys: [&[f64]; C],
) -> ([f64; 2], [[f64; 2]; C]) {
    let n = cr.len();
    assert!(c1.len() == n && s1.len() == n && ci.len() == n && ys.iter().all(|y| y.len() == n));
    let mut tr = [0.0; LANES];
    let mut ti = [0.0; LANES];
    let mut pr = [[0.0; LANES]; C];
    let mut pi = [[0.0; LANES]; C];
    let full = n - n % LANES;
    for i in (0..full).step_by(LANES) {
        let lanes = |v: &[f64]| -> [f64; LANES] { v[i..i + LANES].try_into().expect("lanes") };
        let (x, y) = (lanes(cr), lanes(ci));
        let (re, im) = if STEP {
            let (a, b) = (lanes(c1), lanes(s1));
            let re: [f64; LANES] = std::array::from_fn(|l| x[l] * a[l] - y[l] * b[l]);
            let im: [f64; LANES] = std::array::from_fn(|l| x[l] * b[l] + y[l] * a[l]);
            cr[i..i + LANES].copy_from_slice(&re);
            ci[i..i + LANES].copy_from_slice(&im);
            (re, im)
        } else {
            (x, y)
        };
        for l in 0..LANES {
            tr[l] += re[l];
            ti[l] += im[l];
        }
        for c in 0..C {
            let v = lanes(ys[c]);
            for l in 0..LANES {
                pr[c][l] += v[l] * re[l];
                pi[c][l] += v[l] * im[l];
            }
        }
    }
    for i in full..n {
        let (mut re, mut im) = (cr[i], ci[i]);
        if STEP {
            (re, im) = (re * c1[i] - im * s1[i], re * s1[i] + im * c1[i]);
            cr[i] = re;
            ci[i] = im;
        }
        tr[0] += re;
        ti[0] += im;
        for c in 0..C {
            pr[c][0] += ys[c][i] * re;
            pi[c][0] += ys[c][i] * im;
        }
    }
    let per_channel = std::array::from_fn(|c| [lane_total(pr[c]), lane_total(pi[c])]);
    ([lane_total(tr), lane_total(ti)], per_channel)
}

/// `[sum y, sum y^2]` in lanes.
#[inline(always)]
fn sum_and_square(y: &[f64]) -> (f64, f64) {
    let mut s = [0.0; LANES];
    let mut q = [0.0; LANES];
    let mut chunks = y.chunks_exact(LANES);
    for chunk in &mut chunks {
        for l in 0..LANES {
            s[l] += chunk[l];
            q[l] += chunk[l] * chunk[l];
        }
    }
    for &v in chunks.remainder() {
        s[0] += v;
        q[0] += v * v;
    }
    (lane_total(s), lane_total(q))
}

/// Channels handled in one pass over a block (their sums stay in registers).
const GROUP: usize = 3;

/// [`phasor_sums`] for a group of up to [`GROUP`] channels, whose sums are appended to `out`.
#[inline(always)]
fn group_sums(
    step: bool,
    c1: &[f64],
    s1: &[f64],
    cr: &mut [f64],
    ci: &mut [f64],
    ys: &[&[f64]],
    out: &mut Vec<[f64; 2]>,
) -> [f64; 2] {
    macro_rules! run {
        ($c:literal) => {{
            let group: [&[f64]; $c] = std::array::from_fn(|c| ys[c]);
            let (t, p) = if step {
                phasor_sums::<true, $c>(c1, s1, cr, ci, group)
            } else {
                phasor_sums::<false, $c>(c1, s1, cr, ci, group)
            };
            out.extend(p);
            t
        }};
    }
    match ys.len() {
        0 => run!(0),
        1 => run!(1),
        2 => run!(2),
        _ => run!(3),
    }
}

/// Adds the samples `phi` (rad) with channel values `columns[c]` to `sums`.
///
/// # Panics
/// If the channel count differs from that of `sums`, or a column's length from `phi`'s.
pub fn accumulate(
    phi: &[f64],
    columns: &[&[f64]],
    sums: &mut HarmonicSums,
    scratch: &mut HarmonicScratch,
) {
    assert_eq!(columns.len(), sums.channels);
    assert!(columns.iter().all(|c| c.len() == phi.len()));
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        unsafe { accumulate_avx2(phi, columns, sums, scratch) };
        return;
    }
    accumulate_portable(phi, columns, sums, scratch);
}

/// [`accumulate_portable`] compiled for AVX2: twice the lanes of the SSE2 baseline. No FMA is
/// enabled, so the results are the same to the bit.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn accumulate_avx2(
    phi: &[f64],
    columns: &[&[f64]],
    sums: &mut HarmonicSums,
    scratch: &mut HarmonicScratch,
) {
    accumulate_portable(phi, columns, sums, scratch);
}

#[inline(always)]
fn accumulate_portable(
    phi: &[f64],
    columns: &[&[f64]],
    sums: &mut HarmonicSums,
    scratch: &mut HarmonicScratch,
) {
    let stride = 1 + 2 * sums.harmonics.len();
    let trig_orders = sums.trig_orders.clone();
    let mut per_channel = Vec::with_capacity(columns.len());
    let mut ys: Vec<&[f64]> = Vec::with_capacity(columns.len());
    for start in (0..phi.len()).step_by(BLOCK) {
        let end = (start + BLOCK).min(phi.len());
        let block = &phi[start..end];
        scratch.start(block);
        sums.count += end - start;
        sums.trig[0] += (end - start) as f64;
        ys.clear();
        ys.extend(columns.iter().map(|c| &c[start..end]));
        for (c, y) in ys.iter().enumerate() {
            let (s, q) = sum_and_square(y);
            sums.proj[c * stride] += s;
            sums.square[c] += q;
        }
        for (slot, &j) in trig_orders.iter().enumerate() {
            let stepping = scratch.approach(block, j);
            let harmonic = sums.harmonics.binary_search(&(j as u32)).ok();
            let with = if harmonic.is_some() {
                ys.as_slice()
            } else {
                &[]
            };
            per_channel.clear();
            let mut groups = with.chunks(GROUP);
            let first = groups.next().unwrap_or(&[]);
            let HarmonicScratch { c1, s1, cr, ci, .. } = scratch;
            let t = group_sums(stepping, c1, s1, cr, ci, first, &mut per_channel);
            for group in groups {
                group_sums(false, c1, s1, cr, ci, group, &mut per_channel);
            }
            scratch.order = j;
            sums.trig[2 * (1 + slot)] += t[0];
            sums.trig[2 * (1 + slot) + 1] += t[1];
            if let Some(h) = harmonic {
                for (c, p) in per_channel.iter().enumerate() {
                    sums.proj[c * stride + 1 + 2 * h] += p[0];
                    sums.proj[c * stride + 2 + 2 * h] += p[1];
                }
            }
        }
    }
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
/// `coeffs[c]` (as for [`subtract`]). The sines and cosines of each row's angle are computed
/// once for all channels instead of once per channel.
pub fn subtract_channels(
    phi: &[f64],
    ys: &mut [&mut [f64]],
    sets: &[&[u32]],
    coeffs: &[&[f64]],
    scratch: &mut HarmonicScratch,
) {
    assert!(ys.len() == sets.len() && sets.len() == coeffs.len());
    assert!(ys.iter().all(|y| y.len() == phi.len()));
    // Per harmonic of any channel, its (a, b) in every channel (zero where a channel lacks it).
    let mut ks: Vec<u32> = sets.iter().flat_map(|ks| ks.iter()).copied().collect();
    ks.sort_unstable();
    ks.dedup();
    let terms: Vec<(usize, Vec<(f64, f64)>)> = ks
        .iter()
        .map(|&k| {
            let per_channel = sets
                .iter()
                .zip(coeffs)
                .map(|(set, x)| {
                    set.iter()
                        .enumerate()
                        .filter(|&(_, &l)| l == k)
                        .fold((0.0, 0.0), |(a, b), (i, _)| {
                            (a + x[1 + 2 * i], b + x[2 + 2 * i])
                        })
                })
                .collect();
            (k as usize, per_channel)
        })
        .collect();
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        unsafe { subtract_terms_avx2(phi, ys, &terms, scratch) };
        return;
    }
    subtract_terms(phi, ys, &terms, scratch);
}

/// [`subtract_terms`] compiled for AVX2 (no FMA: the same results to the bit).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn subtract_terms_avx2(
    phi: &[f64],
    ys: &mut [&mut [f64]],
    terms: &[(usize, Vec<(f64, f64)>)],
    scratch: &mut HarmonicScratch,
) {
    subtract_terms(phi, ys, terms, scratch);
}

/// The loop of [`subtract_channels`], over its harmonics in increasing order.
#[inline(always)]
fn subtract_terms(
    phi: &[f64],
    ys: &mut [&mut [f64]],
    terms: &[(usize, Vec<(f64, f64)>)],
    scratch: &mut HarmonicScratch,
) {
    for start in (0..phi.len()).step_by(BLOCK) {
        let end = (start + BLOCK).min(phi.len());
        let block = &phi[start..end];
        scratch.start(block);
        for (k, per_channel) in terms {
            if scratch.approach(block, *k) {
                step(&scratch.c1, &scratch.s1, &mut scratch.cr, &mut scratch.ci);
            }
            scratch.order = *k;
            for (y, &(a, b)) in ys.iter_mut().zip(per_channel) {
                if a == 0.0 && b == 0.0 {
                    continue;
                }
                for ((v, c), s) in y[start..end].iter_mut().zip(&scratch.cr).zip(&scratch.ci) {
                    *v -= a * c + b * s;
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

    /// Subtracts harmonics `ks` from seeded data and checks every row against direct cos/sin.
    fn subtract_against_direct_evaluation(n: usize, seed: u64, ks: &[u32]) {
        let (phi, cols) = data(n, seed);
        let coeffs = [9.0, 0.1, -0.2, 0.3, 0.05, -0.01, 0.02];
        let mut y = cols[0].clone();
        subtract(&phi, &mut y, ks, &coeffs, &mut HarmonicScratch::default());
        for (i, p) in phi.iter().enumerate() {
            let mut fit = 0.0;
            for (j, &k) in ks.iter().enumerate() {
                let k = f64::from(k);
                fit += coeffs[1 + 2 * j] * (k * p).cos() + coeffs[2 + 2 * j] * (k * p).sin();
            }
            assert!((y[i] - (cols[0][i] - fit)).abs() < 1e-10, "{ks:?} row {i}");
        }
    }

    #[test]
    fn subtract_matches_direct_evaluation() {
        subtract_against_direct_evaluation(1500, 3, &[2, 3, 12]);
    }

    #[test]
    fn a_sparse_set_is_summed_and_solved_as_the_dense_one() {
        // k = 40 and 84 are reached by fresh evaluations, 1..4 and 41..44 by steps.
        let ks = [1, 2, 42];
        let (phi, mut cols) = data(5000, 4);
        for (c, y) in cols.iter_mut().enumerate() {
            for (v, p) in y.iter_mut().zip(&phi) {
                *v += 0.3 * (42.0 * p + f64::from(c as u32)).sin();
            }
        }
        let refs: Vec<&[f64]> = cols.iter().map(Vec::as_slice).collect();
        let mut sparse = HarmonicSums::for_harmonics(&[42, 2, 1, 2], 2);
        let mut dense = HarmonicSums::new(42, 2);
        let mut scratch = HarmonicScratch::default();
        accumulate(&phi, &refs, &mut sparse, &mut scratch);
        accumulate(&phi, &refs, &mut dense, &mut scratch);
        assert_eq!(sparse.harmonics(), &ks);
        let x = design(&phi, &ks);
        for (c, y) in cols.iter().enumerate() {
            let (a, rss_a) = sparse.solve(c, &ks).unwrap();
            let (b, rss_b) = dense.solve(c, &ks).unwrap();
            let oracle = x
                .clone()
                .svd(true, true)
                .solve(&DVector::from_column_slice(y), 1e-14)
                .unwrap();
            for ((u, v), w) in a.iter().zip(&b).zip(oracle.iter()) {
                assert!((u - v).abs() < 1e-10 && (u - w).abs() < 1e-9, "{u} {v} {w}");
            }
            assert!((rss_a - rss_b).abs() < 1e-8 * rss_b);
            // Any subset is served too.
            assert!(sparse.solve(c, &[42]).is_some());
        }
    }

    #[test]
    #[should_panic(expected = "not all among those summed")]
    fn a_harmonic_that_was_not_summed_is_refused() {
        let sums = HarmonicSums::for_harmonics(&[1, 5], 1);
        let _ = sums.normal_equations(0, &[1, 3]);
    }

    #[test]
    fn subtracting_a_sparse_set_matches_direct_evaluation() {
        // 40 is reached by a fresh evaluation, 41 by a step.
        subtract_against_direct_evaluation(2100, 5, &[3, 40, 41]);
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
