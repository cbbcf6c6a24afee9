//! Overlapping Allan variance kernels on plain slices.
//!
//! * [`phase_from_rate`]: rate (fractional frequency, deg/h, ...) to "phase"
//!   (angle), mean removed, compensated summation.
//! * [`oavar`], [`oadev_at`]: overlapping Allan variance / deviation from phase
//!   data (IEEE 1139, NIST SP 1065 eq. 14), `N - 2m` terms, as Stable32 and
//!   allantools `oadev`.
//! * [`TauGrid`], [`averaging_factors`]: Stable32-style tau grids.
//! * [`edf_greenhall`], [`edf_white_fm_overlapping`], [`confidence_interval`]:
//!   equivalent degrees of freedom (Greenhall & Riley, PTTI 2003) and
//!   chi-square confidence intervals, as Stable32's Min/Max Sigma.
//!
//! No I/O, no allocation except the caller-visible outputs.

use rayon::prelude::*;
use statrs::distribution::{ChiSquared, ContinuousCDF};
use std::fmt;

/// One point of an Allan deviation curve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AllanPoint {
    /// Averaging factor, `tau = m * tau0`.
    pub m: usize,
    /// Averaging time in the unit of `tau0`.
    pub tau: f64,
    /// Number of second differences in the estimator (`N - 2m`; 0 when none).
    pub n_terms: usize,
    /// Overlapping Allan variance (NaN when `n_terms == 0` or `m == 0`).
    pub avar: f64,
    /// Overlapping Allan deviation, `sqrt(avar)`.
    pub adev: f64,
}

// ---------------------------------------------------------------------------
// Compensated summation helpers

/// Neumaier (improved Kahan-Babuska) accumulator, branch-free `TwoSum` form.
#[derive(Debug, Clone, Copy, Default)]
struct Neumaier {
    sum: f64,
    comp: f64,
}

impl Neumaier {
    #[inline]
    fn add(&mut self, x: f64) {
        let t = self.sum + x;
        // Knuth's TwoSum: exact rounding error of `sum + x`, no branch.
        let bp = t - self.sum;
        let err = (self.sum - (t - bp)) + (x - bp);
        self.sum = t;
        self.comp += err;
    }

    #[inline]
    fn value(self) -> f64 {
        self.sum + self.comp
    }
}

/// Number of lanes used by the blocked sums; 8 f64 fill two AVX registers
/// (or four SSE2 registers) so the loop vectorises and hides add latency.
const LANES: usize = 8;
/// Elements summed naively (per lane) before the block result goes into a
/// compensated accumulator: 4096 / 8 = 512 terms per lane.
const BLOCK: usize = 4096;

/// Accurate sum of a slice: lanes of plain sums in blocks, blocks summed with
/// a Neumaier accumulator.
fn compensated_sum(x: &[f64]) -> f64 {
    let mut total = Neumaier::default();
    let mut blocks = x.chunks_exact(BLOCK);
    for block in &mut blocks {
        let mut acc = [0.0_f64; LANES];
        for c in block.chunks_exact(LANES) {
            for j in 0..LANES {
                acc[j] += c[j];
            }
        }
        total.add(tree_sum(&acc));
    }
    // Tail: plain Neumaier, at most BLOCK - 1 elements.
    for &v in blocks.remainder() {
        total.add(v);
    }
    total.value()
}

#[inline]
fn tree_sum(acc: &[f64; LANES]) -> f64 {
    // Vertical halves first (vector friendly), then a short horizontal sum.
    let mut half = [0.0_f64; LANES / 2];
    for j in 0..LANES / 2 {
        half[j] = acc[j] + acc[j + LANES / 2];
    }
    half.iter().sum()
}

// ---------------------------------------------------------------------------
// Phase from rate

/// Samples per segment of the running sum; segments are summed four at a
/// time (interleaved, for instruction-level parallelism) and groups of four
/// in parallel.
const SEGMENT: usize = 1 << 16;

/// Sum of `x_i - mean`, blocked as [`compensated_sum`].
fn centered_sum(x: &[f64], mean: f64) -> f64 {
    let mut total = Neumaier::default();
    let mut blocks = x.chunks_exact(BLOCK);
    for block in &mut blocks {
        let mut acc = [0.0_f64; LANES];
        for c in block.chunks_exact(LANES) {
            for j in 0..LANES {
                acc[j] += c[j] - mean;
            }
        }
        total.add(tree_sum(&acc));
    }
    for &v in blocks.remainder() {
        total.add(v - mean);
    }
    total.value()
}

/// One segment of the running sum: input, output, compensated start value.
type Segment<'a> = (&'a [f64], &'a mut [std::mem::MaybeUninit<f64>], Neumaier);

/// Running compensated sums of up to four segments, interleaved.
fn running_sums(group: &mut [Segment<'_>], mean: f64, tau0: f64) {
    let common = group.iter().map(|g| g.0.len()).min().unwrap_or(0);
    if group.len() == 4 {
        let [(r0, o0, a0), (r1, o1, a1), (r2, o2, a2), (r3, o3, a3)] = group else {
            unreachable!()
        };
        let (r0, r1, r2, r3) = (&r0[..common], &r1[..common], &r2[..common], &r3[..common]);
        let (o0, o1, o2, o3) = (
            &mut o0[..common],
            &mut o1[..common],
            &mut o2[..common],
            &mut o3[..common],
        );
        for i in 0..common {
            a0.add(r0[i] - mean);
            a1.add(r1[i] - mean);
            a2.add(r2[i] - mean);
            a3.add(r3[i] - mean);
            o0[i].write(tau0 * a0.value());
            o1[i].write(tau0 * a1.value());
            o2[i].write(tau0 * a2.value());
            o3[i].write(tau0 * a3.value());
        }
    }
    let done = if group.len() == 4 { common } else { 0 };
    for (r, o, a) in group.iter_mut() {
        for (y, out) in r[done..].iter().zip(o[done..].iter_mut()) {
            a.add(y - mean);
            out.write(tau0 * a.value());
        }
    }
}

/// The mean of `rate` (as used by [`phase_from_rate`]) and, per segment of
/// `SEGMENT` samples, the compensated sum of `y - mean`.
///
/// One read pass: per-segment sums of `y - p` around a pilot mean `p` of the
/// first segment, so every partial sum is of small numbers even when the
/// mean is large; the mean and the segment totals follow from them.
fn mean_and_segment_totals(rate: &[f64]) -> (f64, Vec<f64>) {
    let n = rate.len();
    if n == 0 {
        return (f64::NAN, Vec::new());
    }
    let head = &rate[..n.min(SEGMENT)];
    let pilot = compensated_sum(head) / head.len() as f64;
    let seg_sums: Vec<f64> = rate
        .par_chunks(SEGMENT)
        .map(|seg| centered_sum(seg, pilot))
        .collect();
    let mut total = Neumaier::default();
    for &b in &seg_sums {
        total.add(b);
    }
    let mean = pilot + total.value() / n as f64;
    // Exact when mean and pilot are within a factor 2 (Sterbenz).
    let shift = mean - pilot;
    let seg_totals = rate
        .chunks(SEGMENT)
        .zip(&seg_sums)
        .map(|(seg, &s)| s - seg.len() as f64 * shift)
        .collect();
    (mean, seg_totals)
}

/// Phase (angle) from a rate series: `theta_0 = 0`,
/// `theta_n = tau0 * sum_{i<n} (y_i - mean(y))` for `n = 1..=len`.
///
/// `phase` is cleared and filled with `rate.len() + 1` points (an empty rate
/// gives the single point `0`); its capacity is reused. The mean is removed
/// so that theta stays small and second differences keep full precision
/// even when the mean rate is large (e.g. a 60 deg/s bias in deg/h); the
/// second difference, and hence the Allan variance, is invariant to it (the
/// rounding of the mean leaves a tiny ramp, also invisible to it).
///
/// The running sum is compensated (Neumaier, branch-free `TwoSum`). For
/// speed it runs on fixed segments of `2^16` samples whose start values are
/// compensated sums of the segments before; the result does not depend on
/// the number of threads.
pub fn phase_from_rate(rate: &[f64], tau0: f64, phase: &mut Vec<f64>) {
    let n = rate.len();
    phase.clear();
    phase.reserve(n + 1);
    if n == 0 {
        phase.push(0.0);
        return;
    }
    let (mean, seg_totals) = mean_and_segment_totals(rate);
    let spare = &mut phase.spare_capacity_mut()[..=n];
    let (first, rest) = spare.split_at_mut(1);
    first[0].write(0.0);
    let mut start = Neumaier::default();
    let mut segments: Vec<Segment<'_>> = Vec::with_capacity(seg_totals.len());
    for ((r, o), &t) in rate
        .chunks(SEGMENT)
        .zip(rest.chunks_mut(SEGMENT))
        .zip(&seg_totals)
    {
        segments.push((r, o, start));
        start.add(t);
    }
    segments
        .par_chunks_mut(4)
        .with_max_len(1)
        .for_each(|group| running_sums(group, mean, tau0));
    // SAFETY: element 0 and every element of every segment (the segments
    // tile 1..=n exactly) were written above; capacity is >= n + 1.
    unsafe { phase.set_len(n + 1) };
}

// ---------------------------------------------------------------------------
// Overlapping Allan variance

/// Sum over `n` of `(c_n - b_n) - (b_n - a_n)` squared, blocked for
/// vectorisation and accuracy (lanes of plain sums per block, blocks summed
/// with a compensated accumulator).
fn sum_sq_second_diff_generic(a: &[f64], b: &[f64], c: &[f64]) -> f64 {
    let len = a.len().min(b.len()).min(c.len());
    let (a, b, c) = (&a[..len], &b[..len], &c[..len]);
    let mut total = Neumaier::default();
    let full = len - len % BLOCK;
    let mut start = 0;
    while start < full {
        let (ab, bb, cb) = (
            &a[start..start + BLOCK],
            &b[start..start + BLOCK],
            &c[start..start + BLOCK],
        );
        let mut acc = [0.0_f64; LANES];
        for ((ac, bc), cc) in ab
            .chunks_exact(LANES)
            .zip(bb.chunks_exact(LANES))
            .zip(cb.chunks_exact(LANES))
        {
            for j in 0..LANES {
                let d = (cc[j] - bc[j]) - (bc[j] - ac[j]);
                acc[j] += d * d;
            }
        }
        total.add(tree_sum(&acc));
        start += BLOCK;
    }
    // Tail (< BLOCK elements): lanes again, then a scalar remainder.
    let (at, bt, ct) = (&a[full..], &b[full..], &c[full..]);
    let mut acc = [0.0_f64; LANES];
    let tail_full = at.len() - at.len() % LANES;
    for ((ac, bc), cc) in at[..tail_full]
        .chunks_exact(LANES)
        .zip(bt[..tail_full].chunks_exact(LANES))
        .zip(ct[..tail_full].chunks_exact(LANES))
    {
        for j in 0..LANES {
            let d = (cc[j] - bc[j]) - (bc[j] - ac[j]);
            acc[j] += d * d;
        }
    }
    for i in tail_full..at.len() {
        let d = (ct[i] - bt[i]) - (bt[i] - at[i]);
        acc[i % LANES] += d * d;
    }
    total.add(tree_sum(&acc));
    total.value()
}

/// AVX2/FMA version of [`sum_sq_second_diff_generic`] with explicit vectors
/// (4 x 4 lanes), same blocking; differs only by FMA rounding.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn sum_sq_second_diff_avx2(a: &[f64], b: &[f64], c: &[f64]) -> f64 {
    use std::arch::x86_64::{
        _mm256_add_pd, _mm256_fmadd_pd, _mm256_loadu_pd, _mm256_setzero_pd, _mm256_storeu_pd,
        _mm256_sub_pd,
    };
    const STEP: usize = 16;
    let len = a.len().min(b.len()).min(c.len());
    let (a, b, c) = (&a[..len], &b[..len], &c[..len]);
    let mut total = Neumaier::default();
    let mut start = 0;
    while start < len {
        let end = (start + BLOCK).min(len);
        let vec_end = start + (end - start) / STEP * STEP;
        let mut acc = [_mm256_setzero_pd(); 4];
        let mut i = start;
        while i < vec_end {
            for (k, acc_k) in acc.iter_mut().enumerate() {
                let o = i + 4 * k;
                // SAFETY: o + 4 <= vec_end <= len, the length of all three slices.
                let (va, vb, vc) = unsafe {
                    (
                        _mm256_loadu_pd(a.as_ptr().add(o)),
                        _mm256_loadu_pd(b.as_ptr().add(o)),
                        _mm256_loadu_pd(c.as_ptr().add(o)),
                    )
                };
                let d = _mm256_sub_pd(_mm256_sub_pd(vc, vb), _mm256_sub_pd(vb, va));
                *acc_k = _mm256_fmadd_pd(d, d, *acc_k);
            }
            i += STEP;
        }
        let v = _mm256_add_pd(_mm256_add_pd(acc[0], acc[1]), _mm256_add_pd(acc[2], acc[3]));
        let mut lanes = [0.0_f64; 4];
        // SAFETY: `lanes` holds 4 f64.
        unsafe { _mm256_storeu_pd(lanes.as_mut_ptr(), v) };
        let mut s = (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]);
        for j in vec_end..end {
            let d = (c[j] - b[j]) - (b[j] - a[j]);
            s += d * d;
        }
        total.add(s);
        start = end;
    }
    total.value()
}

/// Four octave-spaced averaging factors `m, 2m, 4m, 8m` on one tile
/// `[lo, hi)` of start points, AVX2/FMA: the loads of `x[n]` and of the
/// shared offsets are done once, and each second difference is formed from
/// lag differences, `d = (x[n+2m] - x[n]) - 2 (x[n+m] - x[n])` (one FMA), so
/// the loop needs a third of the loads and half the subtractions of four
/// separate passes. Returns the four sums of `d^2`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn octave_chain4_avx2(x: &[f64], lo: usize, hi: usize, m: [usize; 4]) -> [f64; 4] {
    use std::arch::x86_64::{
        _mm256_add_pd, _mm256_fmadd_pd, _mm256_loadu_pd, _mm256_set1_pd, _mm256_setzero_pd,
        _mm256_storeu_pd, _mm256_sub_pd,
    };
    // Lags in increasing order: m0, 2 m0 = m1, 2 m1 = m2, 2 m2 = m3, 2 m3.
    let lags = [m[0], m[1], m[2], m[3], 2 * m[3]];
    assert!(lo <= hi && hi + lags[4] <= x.len());
    let vec_end = lo + (hi - lo) / 8 * 8;
    let minus2 = _mm256_set1_pd(-2.0);
    let mut acc = [_mm256_setzero_pd(); 8];
    let p = x.as_ptr();
    let mut i = lo;
    while i < vec_end {
        for half in 0..2 {
            let o = i + 4 * half;
            // SAFETY: o + 4 <= hi and hi + lags[4] <= x.len().
            unsafe {
                let v0 = _mm256_loadu_pd(p.add(o));
                let mut f_prev = _mm256_sub_pd(_mm256_loadu_pd(p.add(o + lags[0])), v0);
                for j in 0..4 {
                    let f_next = _mm256_sub_pd(_mm256_loadu_pd(p.add(o + lags[j + 1])), v0);
                    let d = _mm256_fmadd_pd(minus2, f_prev, f_next);
                    acc[4 * half + j] = _mm256_fmadd_pd(d, d, acc[4 * half + j]);
                    f_prev = f_next;
                }
            }
        }
        i += 8;
    }
    let mut out = [0.0_f64; 4];
    for (j, o) in out.iter_mut().enumerate() {
        let v = _mm256_add_pd(acc[j], acc[4 + j]);
        let mut lanes = [0.0_f64; 4];
        // SAFETY: `lanes` holds 4 f64.
        unsafe { _mm256_storeu_pd(lanes.as_mut_ptr(), v) };
        *o = (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]);
    }
    for n in vec_end..hi {
        let mut f_prev = x[n + lags[0]] - x[n];
        for (j, o) in out.iter_mut().enumerate() {
            let f_next = x[n + lags[j + 1]] - x[n];
            let d = (-2.0_f64).mul_add(f_prev, f_next);
            *o += d * d;
            f_prev = f_next;
        }
    }
    out
}

type BlockKernel = fn(&[f64], &[f64], &[f64]) -> f64;

/// The block kernel for this CPU: an AVX2/FMA build of the same loop where
/// the CPU has it, else the baseline build.
fn block_kernel() -> BlockKernel {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports the features enabled on the callee.
            return |a, b, c| unsafe { sum_sq_second_diff_avx2(a, b, c) };
        }
    }
    sum_sq_second_diff_generic
}

/// Second differences handled per (tile, m) kernel call; equal to the
/// compensated block length so every tile is one compensated addition.
const TILE: usize = BLOCK;
/// Tiles per parallel work item (256 Ki samples = 2 MiB of phase).
const TILES_PER_CHUNK: usize = 64;

/// Sums of squared second differences `x[n+2m] - 2 x[n+m] + x[n]`,
/// `n = 0..N-2m`, for every `m` of `ms` (0 for an `m` with no term).
///
/// Cache-blocked over `n`: each tile of `TILE` start points is visited once
/// and all `m` are evaluated on it, so the phase series streams from memory
/// about once per distinct offset (`0, m, 2m`) instead of once per `m`.
/// Runs of four octave-spaced factors use [`octave_chain4_avx2`] (shared
/// loads); the others, and CPUs without AVX2/FMA, the per-`m` block kernel.
/// Parallel (rayon) over fixed chunks of tiles; the per-chunk partial sums
/// are combined in chunk order, so the result does not depend on the number
/// of threads.
fn sums_sq_second_diff(x: &[f64], ms: &[usize]) -> Vec<f64> {
    let n = x.len();
    let terms: Vec<usize> = ms.iter().map(|&m| n_terms(n, m)).collect();
    let max_terms = terms.iter().copied().max().unwrap_or(0);
    if max_terms == 0 {
        return vec![0.0; ms.len()];
    }
    let kernel = block_kernel();
    // Groups of four octave-spaced factors (m, 2m, 4m, 8m, consecutive in
    // `ms`) take the shared-load kernel where the CPU has AVX2/FMA.
    let mut chains: Vec<usize> = Vec::new(); // index of the first of four
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        let mut k = 0;
        while k + 4 <= ms.len() {
            let w = &ms[k..k + 4];
            if terms[k + 3] > 0 && (0..3).all(|j| w[j].checked_mul(2) == Some(w[j + 1])) {
                chains.push(k);
                k += 4;
            } else {
                k += 1;
            }
        }
    }
    let mut in_chain = vec![false; ms.len()];
    for &k in &chains {
        in_chain[k..k + 4].fill(true);
    }
    let n_tiles = max_terms.div_ceil(TILE);
    let n_chunks = n_tiles.div_ceil(TILES_PER_CHUNK);
    let partials: Vec<Vec<Neumaier>> = (0..n_chunks)
        .into_par_iter()
        .with_max_len(1)
        .map(|chunk| {
            let mut acc = vec![Neumaier::default(); ms.len()];
            let t_end = ((chunk + 1) * TILES_PER_CHUNK).min(n_tiles);
            for tile in chunk * TILES_PER_CHUNK..t_end {
                let lo = tile * TILE;
                let single = |k: usize, from: usize| {
                    let (m, t) = (ms[k], terms[k]);
                    let hi = (lo + TILE).min(t);
                    if from >= hi {
                        return 0.0;
                    }
                    kernel(
                        &x[from..hi],
                        &x[from + m..hi + m],
                        &x[from + 2 * m..hi + 2 * m],
                    )
                };
                #[cfg(target_arch = "x86_64")]
                for &k in &chains {
                    // The largest factor (k + 3) has the fewest terms.
                    let (part, hi) = if lo < terms[k + 3] {
                        let hi = (lo + TILE).min(terms[k + 3]);
                        let m = [ms[k], ms[k + 1], ms[k + 2], ms[k + 3]];
                        // SAFETY: the chain was only built when the CPU has
                        // AVX2 and FMA.
                        (unsafe { octave_chain4_avx2(x, lo, hi, m) }, hi)
                    } else {
                        ([0.0; 4], lo)
                    };
                    for j in 0..4 {
                        if lo < terms[k + j] {
                            acc[k + j].add(part[j] + single(k + j, hi));
                        }
                    }
                }
                for k in 0..ms.len() {
                    if !in_chain[k] && lo < terms[k] {
                        acc[k].add(single(k, lo));
                    }
                }
            }
            acc
        })
        .collect();
    let mut total = vec![Neumaier::default(); ms.len()];
    for part in &partials {
        for (t, p) in total.iter_mut().zip(part) {
            t.add(p.sum);
            t.comp += p.comp;
        }
    }
    total.into_iter().map(Neumaier::value).collect()
}

/// Number of second differences `N - 2m` (0 when `m == 0` or `N <= 2m`).
fn n_terms(n_phase: usize, m: usize) -> usize {
    match m.checked_mul(2) {
        Some(two_m) if m > 0 && two_m < n_phase => n_phase - two_m,
        _ => 0,
    }
}

fn point_from_sum(n_phase: usize, m: usize, tau0: f64, sum: f64) -> AllanPoint {
    let n_terms = n_terms(n_phase, m);
    let avar = if n_terms == 0 {
        f64::NAN
    } else {
        let mt = m as f64 * tau0;
        sum / (2.0 * mt * mt * n_terms as f64)
    };
    AllanPoint {
        m,
        tau: m as f64 * tau0,
        n_terms,
        avar,
        adev: avar.sqrt(),
    }
}

/// Overlapping Allan variance at averaging factor `m` from `N` phase points
/// sampled every `tau0`:
///
/// `sigma^2(m tau0) = sum_{n=0}^{N-2m-1} (x_{n+2m} - 2 x_{n+m} + x_n)^2 / (2 m^2 tau0^2 (N - 2m))`.
///
/// O(N). Returns NaN when `m == 0` or `N <= 2m` (no term). Equal to the
/// same `m` in [`oadev_at`] up to rounding (~1e-15 relative).
pub fn oavar(phase: &[f64], m: usize, tau0: f64) -> f64 {
    let s = sums_sq_second_diff(phase, &[m])[0];
    point_from_sum(phase.len(), m, tau0, s).avar
}

/// Overlapping Allan deviation at each averaging factor of `ms`; the result
/// is in the order of `ms`. An `m` with no term (`m == 0` or `N <= 2m`)
/// gives `n_terms = 0` and NaN.
///
/// All `m` are evaluated in one cache-blocked sweep over the series, in
/// parallel with rayon (`par_iter` over fixed chunks of the series, partial
/// sums combined in order, so the result does not depend on the thread
/// count; a `par_iter` over the `m` alone would stream the whole series
/// from memory once per `m`). Octave-spaced runs `m, 2m, 4m, 8m` share their
/// loads (AVX2/FMA). Each tile's sum of squares is formed in 16 lanes and
/// added to a compensated (Neumaier) accumulator per `m`.
pub fn oadev_at(phase: &[f64], ms: &[usize], tau0: f64) -> Vec<AllanPoint> {
    let sums = sums_sq_second_diff(phase, ms);
    ms.iter()
        .zip(sums)
        .map(|(&m, s)| point_from_sum(phase.len(), m, tau0, s))
        .collect()
}

/// Overlapping Allan deviation of a series broken into runs of phase by missing data (the
/// gap-robust estimator of Sesia, Cantoni & Tavella, Metrologia 45 (2008) S108): a second
/// difference is used only when all its three points lie in one run, and the variance is the
/// sum of those squared differences over `2 m^2 tau0^2` times their number. One run gives
/// exactly [`oadev_at`]. `n_terms` is the number of differences used (0, NaN variance, when
/// no run is longer than `2m`).
pub fn oadev_runs_at(runs: &[&[f64]], ms: &[usize], tau0: f64) -> Vec<AllanPoint> {
    if let [one] = runs {
        return oadev_at(one, ms, tau0);
    }
    let mut sums = vec![Neumaier::default(); ms.len()];
    let mut terms = vec![0usize; ms.len()];
    for run in runs {
        for (k, s) in sums_sq_second_diff(run, ms).into_iter().enumerate() {
            let n = n_terms(run.len(), ms[k]);
            if n > 0 {
                sums[k].add(s);
                terms[k] += n;
            }
        }
    }
    ms.iter()
        .zip(sums.iter().zip(&terms))
        .map(|(&m, (s, &n))| {
            // `point_from_sum` counts `N - 2m` terms of one run of N points; `n + 2m` is the
            // run length that gives the `n` terms used here.
            let n_phase = if n == 0 { 0 } else { n + 2 * m };
            point_from_sum(n_phase, m, tau0, s.value())
        })
        .collect()
}

// ---------------------------------------------------------------------------
// Tau grids

/// Which averaging factors to evaluate.
#[derive(Debug, Clone, PartialEq)]
pub enum TauGrid {
    /// `m = 1, 2, 4, 8, ...` up to `(N-1)/4` (Stable32 "octave").
    Octave,
    /// `m = 1, 2, 4, 10, 20, 40, 100, ...` up to `(N-1)/4` (Stable32 "decade").
    Decade,
    /// `n` log-spaced unique integers per decade, `round(10^(k/n))`, up to
    /// `(N-1)/4`.
    PerDecade(u32),
    /// Every `m = 1 ..= (N-1)/2`.
    All,
    /// Explicit taus in the unit of `tau0`: each must be a positive whole
    /// multiple of `tau0` (relative 1e-9) with `m <= (N-1)/2`. Kept in the
    /// order given.
    Explicit(Vec<f64>),
}

/// Why a tau grid could not be built.
#[derive(Debug, Clone, PartialEq)]
pub enum TauError {
    /// `tau0` is not finite and positive.
    BadTau0(f64),
    /// The series is too short for any averaging factor of this grid.
    TooShort { n_phase: usize },
    /// `PerDecade(0)`.
    ZeroPerDecade,
    /// An explicit tau is not finite and positive.
    NonPositiveTau(f64),
    /// An explicit tau is not a whole multiple of `tau0`.
    NotMultiple { tau: f64, tau0: f64 },
    /// An explicit tau needs more than `(N-1)/2` samples.
    TooLarge { tau: f64, m: usize, max_m: usize },
}

impl fmt::Display for TauError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BadTau0(t) => write!(f, "tau0 = {t} is not a finite positive number"),
            Self::TooShort { n_phase } => write!(
                f,
                "{n_phase} phase points are too few for any averaging factor of this tau grid"
            ),
            Self::ZeroPerDecade => write!(f, "PerDecade(0): need at least one tau per decade"),
            Self::NonPositiveTau(t) => write!(f, "tau = {t} is not a finite positive number"),
            Self::NotMultiple { tau, tau0 } => {
                write!(f, "tau = {tau} is not a whole multiple of tau0 = {tau0}")
            }
            Self::TooLarge { tau, m, max_m } => write!(
                f,
                "tau = {tau} needs averaging factor {m}, more than the largest usable {max_m} = (N-1)/2"
            ),
        }
    }
}

impl std::error::Error for TauError {}

/// Averaging factors `m` for a tau grid on `n_phase` phase points.
///
/// Upper limits: `Octave`, `Decade` and `PerDecade` stop at `m <= (N-1)/4`,
/// which reproduces the last AF of every Stable32 octave/decade file in the
/// allantools conformance set (PHASE.DAT 1001 -> 128, GPS 241218 -> 32768,
/// TIC 55688 -> 8192, OCXO 19983 -> 4096, `Cs5071A` 556990 -> 100000); `All`
/// and `Explicit` allow `m <= (N-1)/2`, where `N - 2m >= 1` term remains.
pub fn averaging_factors(
    grid: &TauGrid,
    n_phase: usize,
    tau0: f64,
) -> Result<Vec<usize>, TauError> {
    if !(tau0.is_finite() && tau0 > 0.0) {
        return Err(TauError::BadTau0(tau0));
    }
    let max_all = n_phase.saturating_sub(1) / 2;
    let max_log = n_phase.saturating_sub(1) / 4;
    let ms: Vec<usize> = match grid {
        TauGrid::Octave => std::iter::successors(Some(1_usize), |&m| m.checked_mul(2))
            .take_while(|&m| m <= max_log)
            .collect(),
        TauGrid::Decade => {
            let mut v = Vec::new();
            let mut decade = 1_usize;
            'outer: loop {
                for k in [1, 2, 4] {
                    let m = decade * k;
                    if m > max_log {
                        break 'outer;
                    }
                    v.push(m);
                }
                match decade.checked_mul(10) {
                    Some(d) => decade = d,
                    None => break,
                }
            }
            v
        }
        TauGrid::PerDecade(per) => {
            if *per == 0 {
                return Err(TauError::ZeroPerDecade);
            }
            let mut v: Vec<usize> = Vec::new();
            for k in 0_u32.. {
                let m = 10_f64.powf(f64::from(k) / f64::from(*per)).round();
                if m > max_log as f64 {
                    break;
                }
                let m = m as usize;
                if v.last() != Some(&m) {
                    v.push(m);
                }
            }
            v
        }
        TauGrid::All => (1..=max_all).collect(),
        TauGrid::Explicit(taus) => {
            let mut v = Vec::with_capacity(taus.len());
            for &tau in taus {
                if !(tau.is_finite() && tau > 0.0) {
                    return Err(TauError::NonPositiveTau(tau));
                }
                let ratio = tau / tau0;
                let m = ratio.round();
                if m < 1.0 || (ratio - m).abs() > 1e-9 * ratio {
                    return Err(TauError::NotMultiple { tau, tau0 });
                }
                let m = m as usize;
                if m > max_all {
                    return Err(TauError::TooLarge {
                        tau,
                        m,
                        max_m: max_all,
                    });
                }
                v.push(m);
            }
            v
        }
    };
    if ms.is_empty() {
        return Err(TauError::TooShort { n_phase });
    }
    Ok(ms)
}

// ---------------------------------------------------------------------------
// Equivalent degrees of freedom (Greenhall & Riley 2003)

/// `sw(t)` of Greenhall & Riley (eq. 7): the generalised autocovariance of
/// the phase for power-law noise `S_y ~ f^alpha`, up to a constant.
fn gr_sw(t: f64, alpha: i32) -> f64 {
    let at = t.abs();
    let tlog = |p: i32| {
        if t == 0.0 { 0.0 } else { at.powi(p) * at.ln() }
    };
    match alpha {
        2 => -at,
        1 => tlog(2),
        0 => at.powi(3),
        -1 => tlog(4),
        -2 => at.powi(5),
        -3 => tlog(6),
        -4 => at.powi(7),
        _ => f64::NAN,
    }
}

/// `sx(t)` (eq. 8): the autocovariance after the frequency-averaging filter
/// of factor `f`; `f = None` is the limit `F -> infinity`.
fn gr_sx(t: f64, f: Option<f64>, alpha: i32) -> f64 {
    match f {
        None => gr_sw(t, alpha + 2),
        Some(f) => {
            f * f * (2.0 * gr_sw(t, alpha) - gr_sw(t - 1.0 / f, alpha) - gr_sw(t + 1.0 / f, alpha))
        }
    }
}

/// `sz(t)` (eq. 9): autocovariance of the d-th difference,
/// `sum_{k=-d}^{d} (-1)^k C(2d, d+k) sx(t + k)`.
fn gr_sz(t: f64, f: Option<f64>, alpha: i32, d: u32) -> f64 {
    let d = i32::try_from(d).unwrap_or(i32::MAX);
    let mut s = 0.0;
    for k in -d..=d {
        let c = binomial(2 * d as u32, (d + k) as u32);
        let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
        s += sign * c * gr_sx(t + f64::from(k), f, alpha);
    }
    s
}

fn binomial(n: u32, k: u32) -> f64 {
    let k = k.min(n - k);
    let mut c = 1.0;
    for i in 0..k {
        c = c * f64::from(n - i) / f64::from(i + 1);
    }
    c
}

/// The basic sum (eq. 10):
/// `sz(0)^2 + (1 - J/M) sz(J/S)^2 + 2 sum_{j=1}^{J-1} (1 - j/M) sz(j/S)^2`.
fn gr_basic_sum(j: f64, mm: f64, s: f64, f: Option<f64>, alpha: i32, d: u32) -> f64 {
    let z0 = gr_sz(0.0, f, alpha, d);
    let zj = gr_sz(j / s, f, alpha, d);
    let mut sum = z0 * z0 + (1.0 - j / mm) * zj * zj;
    let jn = j as u64;
    for i in 1..jn {
        let fi = i as f64;
        let z = gr_sz(fi / s, f, alpha, d);
        sum += 2.0 * (1.0 - fi / mm) * z * z;
    }
    sum
}

/// `1/edf` from the basic sum (eq. 13).
fn gr_inv_edf_sum(j: f64, mm: f64, s: f64, f: Option<f64>, alpha: i32, d: u32) -> f64 {
    let z0 = gr_sz(0.0, f, alpha, d);
    gr_basic_sum(j, mm, s, f, alpha, d) / (z0 * z0 * mm)
}

/// Greenhall & Riley Table 1 `(a0, a1)`: modified variances (F = 1),
/// large-`J` approximation `1/edf = (a0 - a1/r)/r`.
fn gr_table1(alpha: i32, d: u32) -> Option<(f64, f64)> {
    let row: [Option<(f64, f64)>; 3] = match alpha {
        2 => [
            Some((2.0 / 3.0, 1.0 / 3.0)),
            Some((7.0 / 9.0, 1.0 / 2.0)),
            Some((22.0 / 25.0, 2.0 / 3.0)),
        ],
        1 => [
            Some((0.840, 0.345)),
            Some((0.997, 0.616)),
            Some((1.141, 0.843)),
        ],
        0 => [
            Some((1.079, 0.368)),
            Some((1.033, 0.607)),
            Some((1.184, 0.848)),
        ],
        -1 => [None, Some((1.048, 0.534)), Some((1.180, 0.816))],
        -2 => [None, Some((1.302, 0.535)), Some((1.175, 0.777))],
        -3 => [None, None, Some((1.194, 0.703))],
        -4 => [None, None, Some((1.489, 0.702))],
        _ => [None, None, None],
    };
    row.get(d.checked_sub(1)? as usize).copied().flatten()
}

/// Greenhall & Riley Table 2 `(a0, a1)`: unmodified variances (F = m),
/// large-`J` approximation.
fn gr_table2(alpha: i32, d: u32) -> Option<(f64, f64)> {
    let row: [Option<(f64, f64)>; 3] = match alpha {
        2 => [
            Some((3.0 / 2.0, 1.0 / 2.0)),
            Some((35.0 / 18.0, 1.0)),
            Some((231.0 / 100.0, 3.0 / 2.0)),
        ],
        1 => [
            Some((78.6, 25.2)),
            Some((790.0, 410.0)),
            Some((9950.0, 6520.0)),
        ],
        0 => [
            Some((2.0 / 3.0, 1.0 / 6.0)),
            Some((2.0 / 3.0, 1.0 / 3.0)),
            Some((7.0 / 9.0, 1.0 / 2.0)),
        ],
        -1 => [None, Some((0.852, 0.375)), Some((0.997, 0.617))],
        -2 => [None, Some((1.079, 0.368)), Some((1.033, 0.607))],
        -3 => [None, None, Some((1.053, 0.553))],
        -4 => [None, None, Some((1.302, 0.535))],
        _ => [None, None, None],
    };
    row.get(d.checked_sub(1)? as usize).copied().flatten()
}

/// Greenhall & Riley Table 3 `(b0, b1)`: flicker PM (alpha = 1), unmodified,
/// `sz(0) ~ b0 + b1 ln m`.
fn gr_table3(d: u32) -> Option<(f64, f64)> {
    match d {
        1 => Some((6.0, 4.0)),
        2 => Some((15.23, 12.0)),
        3 => Some((47.8, 40.0)),
        _ => None,
    }
}

/// Equivalent degrees of freedom of a finite-difference variance estimator,
/// after C. A. Greenhall and W. J. Riley, "Uncertainty of stability variances
/// based on finite differences", 35th PTTI (2003); the algorithm Stable32
/// uses for its Min/Max Sigma (and allantools `edf_greenhall`).
///
/// * `alpha`: power-law exponent of `S_y(f) ~ f^alpha`, +2 ..= -4, with
///   `alpha + 2d > 1`.
/// * `d`: order of the phase difference, 1 ..= 3 (2 = Allan, 3 = Hadamard).
/// * `m`: averaging factor; `n_phase`: number of phase points.
/// * `overlapping`: stride 1 sample (`S = m`) rather than `m` (`S = 1`).
/// * `modified`: modified variance (`F = 1`) rather than unmodified (`F = m`).
///
/// Returns NaN for arguments outside the algorithm's domain (no term,
/// invalid alpha/d).
pub fn edf_greenhall(
    alpha: i32,
    d: u32,
    m: usize,
    n_phase: usize,
    overlapping: bool,
    modified: bool,
) -> f64 {
    const J_MAX: f64 = 100.0;
    if !(1..=3).contains(&d) || !(-4..=2).contains(&alpha) || alpha + 2 * d as i32 <= 1 || m == 0 {
        return f64::NAN;
    }
    let mf = m as f64;
    let df = f64::from(d);
    let n = n_phase as f64;
    let f = if modified { 1.0 } else { mf };
    let s = if overlapping { mf } else { 1.0 };
    // Filter length on the phase samples, number of estimator terms.
    let l = mf / f + mf * df;
    let mm = 1.0 + (s * (n - l) / mf).floor();
    if mm < 1.0 {
        return f64::NAN;
    }
    let j = mm.min((df + 1.0) * s);
    let r = mm / s;
    let inv_edf = if modified {
        // Case 1: modified variances, all alpha.
        if j <= J_MAX {
            gr_inv_edf_sum(j, mm, s, Some(1.0), alpha, d)
        } else if r > df + 1.0 {
            let Some((a0, a1)) = gr_table1(alpha, d) else {
                return f64::NAN;
            };
            (a0 - a1 / r) / r
        } else {
            gr_inv_edf_sum(J_MAX, J_MAX, J_MAX / r, Some(1.0), alpha, d)
        }
    } else if alpha <= 0 {
        // Case 2: unmodified variances, alpha <= 0.
        if j <= J_MAX {
            let fp = if mf * (df + 1.0) <= J_MAX {
                Some(mf)
            } else {
                None
            };
            gr_inv_edf_sum(j, mm, s, fp, alpha, d)
        } else if r > df + 1.0 {
            let Some((a0, a1)) = gr_table2(alpha, d) else {
                return f64::NAN;
            };
            (a0 - a1 / r) / r
        } else {
            gr_inv_edf_sum(J_MAX, J_MAX, J_MAX / r, None, alpha, d)
        }
    } else if alpha == 1 {
        // Case 3: unmodified variances, flicker PM.
        if j <= J_MAX {
            gr_inv_edf_sum(j, mm, s, Some(mf), 1, d)
        } else {
            let Some((b0, b1)) = gr_table3(d) else {
                return f64::NAN;
            };
            let z0 = b0 + b1 * mf.ln();
            if r > df + 1.0 {
                let Some((a0, a1)) = gr_table2(1, d) else {
                    return f64::NAN;
                };
                (a0 - a1 / r) / (z0 * z0 * r)
            } else {
                let mp = J_MAX / r;
                gr_basic_sum(J_MAX, J_MAX, mp, Some(mp), 1, d) / (z0 * z0 * J_MAX)
            }
        }
    } else {
        // Case 4: unmodified variances, white PM.
        let k = r.ceil();
        if k > df {
            let a0 = binomial(4 * d, 2 * d) / binomial(2 * d, d).powi(2);
            let a1 = df / 2.0;
            (a0 - a1 / r) / mm
        } else {
            // Few terms: the basic sum itself (eq. 13), exact for this case.
            gr_inv_edf_sum(j, mm, s, Some(mf), 2, d)
        }
    };
    1.0 / inv_edf
}

/// Simple closed-form EDF of the overlapping Allan variance for white FM
/// (alpha = 0), NIST SP 1065 Table 5 (after Howe, Allan and Barnes):
/// `edf = (3(N-1)/(2m) - 2(N-2)/N) * 4m^2/(4m^2 + 5)`.
pub fn edf_white_fm_overlapping(n_phase: usize, m: usize) -> f64 {
    let n = n_phase as f64;
    let m = m as f64;
    (3.0 * (n - 1.0) / (2.0 * m) - 2.0 * (n - 2.0) / n) * (4.0 * m * m / (4.0 * m * m + 5.0))
}

/// Chi-square confidence interval of a deviation with `edf` degrees of
/// freedom at two-sided confidence `ci` (e.g. 0.683, Stable32's
/// "Confidence Factor"):
/// `lo = dev sqrt(edf / chi2_inv((1+ci)/2))`, `hi = dev sqrt(edf / chi2_inv((1-ci)/2))`.
///
/// Returns `(NaN, NaN)` when `edf` is not finite and positive or `ci` is
/// outside `(0, 1)`.
pub fn confidence_interval(dev: f64, edf: f64, ci: f64) -> (f64, f64) {
    if !(edf.is_finite() && edf > 0.0 && ci > 0.0 && ci < 1.0) {
        return (f64::NAN, f64::NAN);
    }
    let Ok(chi2) = ChiSquared::new(edf) else {
        return (f64::NAN, f64::NAN);
    };
    let hi_q = chi2.inverse_cdf(0.5 * (1.0 + ci));
    let lo_q = chi2.inverse_cdf(0.5 * (1.0 - ci));
    (dev * (edf / hi_q).sqrt(), dev * (edf / lo_q).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::io::Read;
    use std::path::{Path, PathBuf};

    fn rel(a: f64, b: f64) -> f64 {
        ((a - b) / b).abs()
    }

    // ---------------------------------------------------------------- oracles

    /// Overlapping AVAR straight from the rate series: window means over m,
    /// differences of adjacent overlapping windows, O(M m). Differences of
    /// rate values are formed first (exact for values of similar size), so
    /// the oracle stays accurate with a large mean.
    fn oavar_oracle_rate(y: &[f64], m: usize) -> (f64, usize) {
        let count = y.len() + 1 - 2 * m;
        let mut s = 0.0;
        for k in 0..count {
            let mut d = 0.0;
            for i in 0..m {
                d += y[k + m + i] - y[k + i];
            }
            let d = d / m as f64;
            s += d * d;
        }
        (s / (2.0 * count as f64), count)
    }

    /// Direct phase formula, naive double loop.
    fn oavar_oracle_phase(x: &[f64], m: usize, tau0: f64) -> f64 {
        let count = x.len() - 2 * m;
        let mut s = 0.0;
        for n in 0..count {
            let d = x[n + 2 * m] - 2.0 * x[n + m] + x[n];
            s += d * d;
        }
        s / (2.0 * (m as f64 * tau0).powi(2) * count as f64)
    }

    fn white(n: usize, seed: u64, mean: f64) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| mean + rng.random::<f64>() - 0.5 + 0.3 * rng.random::<f64>())
            .collect()
    }

    /// The gap-robust oracle: every overlapping pair of rate windows that holds no missing
    /// (NaN) value, O(M m).
    fn oavar_oracle_rate_with_missing(y: &[f64], m: usize) -> (f64, usize) {
        let (mut s, mut count) = (0.0, 0);
        for k in 0..(y.len() + 1).saturating_sub(2 * m) {
            if y[k..k + 2 * m].iter().any(|v| v.is_nan()) {
                continue;
            }
            let d: f64 = (0..m).map(|i| y[k + m + i] - y[k + i]).sum::<f64>() / m as f64;
            s += d * d;
            count += 1;
        }
        (s / (2.0 * count as f64), count)
    }

    #[test]
    fn runs_between_missing_values_match_the_gap_robust_oracle() {
        let tau0 = 0.5;
        let mut y = white(3000, 5, 40.0);
        // One missing value, a hole of 300, a hole of 2 next to it, and one near the end.
        for k in [17].into_iter().chain(900..1200).chain([1203, 1204, 2990]) {
            y[k] = f64::NAN;
        }
        let mut runs: Vec<Vec<f64>> = Vec::new();
        let mut start = 0;
        for k in 0..=y.len() {
            if k == y.len() || y[k].is_nan() {
                if k > start {
                    let mut x = Vec::new();
                    phase_from_rate(&y[start..k], tau0, &mut x);
                    runs.push(x);
                }
                start = k + 1;
            }
        }
        let slices: Vec<&[f64]> = runs.iter().map(Vec::as_slice).collect();
        let ms = [1, 2, 4, 7, 16, 64, 256, 600, 894, 895, 1000];
        for (p, &m) in oadev_runs_at(&slices, &ms, tau0).iter().zip(&ms) {
            let (want, count) = oavar_oracle_rate_with_missing(&y, m);
            assert_eq!(p.n_terms, count, "m {m}");
            if count == 0 {
                assert!(p.avar.is_nan(), "m {m}");
            } else {
                let e = rel(p.avar, want);
                assert!(e < 1e-12, "m {m}: {} vs {want}", p.avar);
            }
        }
        // One run is the plain estimator, bit for bit.
        let mut x = Vec::new();
        phase_from_rate(&white(500, 6, 1.0), tau0, &mut x);
        // (Compared as text: the points without a term hold NaN, which is not equal to itself.)
        assert_eq!(
            format!("{:?}", oadev_runs_at(&[&x], &ms, tau0)),
            format!("{:?}", oadev_at(&x, &ms, tau0))
        );
    }

    #[test]
    fn matches_rate_oracle_with_large_mean() {
        let tau0 = 1.0;
        for (seed, n, mean) in [
            (7_u64, 3001_usize, 2.16e5),
            (11, 4000, 0.0),
            (3, 2500, -7.0e6),
        ] {
            let y = white(n, seed, mean);
            let mut x = Vec::new();
            phase_from_rate(&y, tau0, &mut x);
            assert_eq!(x.len(), n + 1);
            // 1, 2, 4, 8 and 10, 20, 40, 80 run through the octave chain.
            let ms = [
                1,
                2,
                4,
                8,
                16,
                3,
                7,
                10,
                20,
                40,
                80,
                64,
                100,
                333,
                n / 2 - 1,
                n / 2,
            ];
            let pts = oadev_at(&x, &ms, tau0);
            for (p, &m) in pts.iter().zip(&ms) {
                let (want, count) = oavar_oracle_rate(&y, m);
                assert_eq!(p.m, m);
                assert_eq!(p.n_terms, count);
                assert_eq!(p.tau, m as f64 * tau0);
                let e = rel(p.avar, want);
                assert!(e < 1e-12, "seed {seed} m {m}: {} vs {want} ({e:e})", p.avar);
                assert!(rel(p.avar, oavar(&x, m, tau0)) < 1e-13);
                assert!((p.adev - p.avar.sqrt()).abs() == 0.0);
            }
        }
    }

    #[test]
    fn kernels_agree() {
        // Baseline, AVX2 and octave-chain kernels on the same tiles.
        let y = white(30_000, 42, 100.0);
        let mut x = Vec::new();
        phase_from_rate(&y, 1.0, &mut x);
        let generic = |m: usize, lo: usize, hi: usize| {
            sum_sq_second_diff_generic(&x[lo..hi], &x[lo + m..hi + m], &x[lo + 2 * m..hi + 2 * m])
        };
        for (m, lo, hi) in [(1, 0, 4096), (3, 5, 4000), (100, 17, 18), (1000, 0, 27_000)] {
            let want = generic(m, lo, hi);
            let got = block_kernel()(&x[lo..hi], &x[lo + m..hi + m], &x[lo + 2 * m..hi + 2 * m]);
            assert!(rel(got, want) < 1e-13, "m {m}: {got} vs {want}");
        }
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            for (m0, lo, hi) in [(1, 0, 4096), (3, 1, 4000), (25, 7, 8), (1000, 0, 13_000)] {
                let m = [m0, 2 * m0, 4 * m0, 8 * m0];
                // SAFETY: AVX2 and FMA detected above.
                let got = unsafe { octave_chain4_avx2(&x, lo, hi, m) };
                for j in 0..4 {
                    let want = generic(m[j], lo, hi);
                    assert!(
                        rel(got[j], want) < 1e-13,
                        "m {}: {} vs {want}",
                        m[j],
                        got[j]
                    );
                }
            }
        }
        // Huge m: no overflow, no term.
        let p = oadev_at(&x, &[usize::MAX, usize::MAX / 2 + 1], 1.0);
        assert!(p.iter().all(|p| p.n_terms == 0 && p.avar.is_nan()));
    }

    #[test]
    fn oavar_matches_phase_formula() {
        let tau0 = 0.005;
        let y = white(20_000, 99, 3.0);
        let mut x = Vec::new();
        phase_from_rate(&y, tau0, &mut x);
        // Phase built independently (mean-free, naive running sum).
        let mean = y.iter().sum::<f64>() / y.len() as f64;
        let mut naive = vec![0.0];
        let mut run = 0.0;
        for &v in &y {
            run += v - mean;
            naive.push(tau0 * run);
        }
        for (a, b) in x.iter().zip(&naive) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        for m in [1, 2, 5, 16, 17, 4095, 4096, 4097, 9999] {
            let got = oavar(&x, m, tau0);
            let want = oavar_oracle_phase(&x, m, tau0);
            assert!(rel(got, want) < 1e-11, "m {m}: {got} vs {want}");
        }
    }

    #[test]
    fn phase_from_rate_compensated_on_long_biased_series() {
        // y_i = M + k_i / 1024 with a large M: all values and the mean lie in
        // [2^17, 2^18), so everything is a multiple of 2^-35 and the exact
        // phase sum_{i<n} (y_i - mean) is an integer times 2^-35 (i128).
        const SCALE: f64 = 34_359_738_368.0; // 2^35
        let n = 1_000_000;
        let big = 216_000.0;
        let mut rng = ChaCha8Rng::seed_from_u64(2024);
        let y: Vec<f64> = (0..n)
            .map(|_| big + f64::from(rng.random_range(-512_i32..=512)) / 1024.0)
            .collect();
        let mut x = Vec::new();
        phase_from_rate(&y, 1.0, &mut x);
        assert_eq!(x.len(), n + 1);
        assert_eq!(x[0], 0.0);
        let mean = mean_and_segment_totals(&y).0;
        assert!((mean - big).abs() < 0.01);
        let mean_i = (mean * SCALE) as i128;
        assert_eq!(mean_i as f64, mean * SCALE);
        let mut exact: i128 = 0;
        let mut worst: f64 = 0.0;
        let mut largest: f64 = 0.0;
        for (i, &v) in y.iter().enumerate() {
            exact += (v * SCALE) as i128 - mean_i;
            let want = exact as f64 / SCALE;
            worst = worst.max((x[i + 1] - want).abs());
            largest = largest.max(want.abs());
        }
        // A few ulps of the largest phase value (~300 here).
        assert!(
            worst <= 4.0 * f64::EPSILON * largest,
            "max error {worst:e} for |phase| up to {largest}"
        );
        let mut e = Vec::new();
        phase_from_rate(&[], 1.0, &mut e);
        assert_eq!(e, vec![0.0]);
    }

    #[test]
    fn degenerate_inputs() {
        let x = [0.0, 1.0, 3.0];
        assert!(oavar(&x, 0, 1.0).is_nan());
        assert!(oavar(&x, 2, 1.0).is_nan());
        assert_eq!(oavar(&x, 1, 1.0), 0.5);
        let p = oadev_at(&x, &[1, 2, 0], 1.0);
        assert_eq!(p[0].n_terms, 1);
        assert_eq!(p[1].n_terms, 0);
        assert!(p[1].adev.is_nan());
        assert_eq!(p[2].n_terms, 0);
        assert!(oadev_at(&[], &[1], 1.0)[0].avar.is_nan());
    }

    // ---------------------------------------------------------------- tau grids

    #[test]
    fn tau_grids() {
        use TauGrid::{All, Decade, Explicit, Octave, PerDecade};
        assert_eq!(
            averaging_factors(&Octave, 1001, 1.0).unwrap(),
            vec![1, 2, 4, 8, 16, 32, 64, 128]
        );
        assert_eq!(
            averaging_factors(&Decade, 556_990, 1.0).unwrap(),
            vec![
                1, 2, 4, 10, 20, 40, 100, 200, 400, 1000, 2000, 4000, 10_000, 20_000, 40_000,
                100_000
            ]
        );
        assert_eq!(
            *averaging_factors(&Octave, 241_218, 1.0)
                .unwrap()
                .last()
                .unwrap(),
            32_768
        );
        assert_eq!(
            *averaging_factors(&Octave, 55_688, 1.0)
                .unwrap()
                .last()
                .unwrap(),
            8192
        );
        assert_eq!(
            *averaging_factors(&Octave, 19_983, 1.0)
                .unwrap()
                .last()
                .unwrap(),
            4096
        );
        assert_eq!(
            *averaging_factors(&Decade, 241_218, 1.0)
                .unwrap()
                .last()
                .unwrap(),
            40_000
        );
        assert_eq!(
            averaging_factors(&Octave, 3_600_001, 0.005).unwrap().len(),
            20
        );
        assert_eq!(
            averaging_factors(&PerDecade(3), 10_001, 1.0).unwrap(),
            vec![1, 2, 5, 10, 22, 46, 100, 215, 464, 1000, 2154]
        );
        let p10 = averaging_factors(&PerDecade(10), 100_001, 1.0).unwrap();
        assert_eq!(&p10[..8], &[1, 2, 3, 4, 5, 6, 8, 10]);
        assert!(p10.windows(2).all(|w| w[0] < w[1]));
        let all = averaging_factors(&All, 11, 1.0).unwrap();
        assert_eq!(all, vec![1, 2, 3, 4, 5]);
        assert_eq!(
            averaging_factors(&Explicit(vec![0.01, 0.5, 2.5]), 1001, 0.01).unwrap(),
            vec![1, 50, 250]
        );
        assert_eq!(
            averaging_factors(&Explicit(vec![0.015]), 1001, 0.01),
            Err(TauError::NotMultiple {
                tau: 0.015,
                tau0: 0.01
            })
        );
        let e = averaging_factors(&Explicit(vec![6.0]), 11, 1.0).unwrap_err();
        assert_eq!(
            e,
            TauError::TooLarge {
                tau: 6.0,
                m: 6,
                max_m: 5
            }
        );
        assert!(e.to_string().contains("tau = 6"));
        assert!(averaging_factors(&Explicit(vec![-1.0]), 11, 1.0).is_err());
        assert!(averaging_factors(&Explicit(vec![0.004]), 11, 0.01).is_err());
        assert!(averaging_factors(&Octave, 4, 1.0).is_err());
        assert!(averaging_factors(&Octave, 100, 0.0).is_err());
        assert!(averaging_factors(&PerDecade(0), 100, 1.0).is_err());
    }

    // ---------------------------------------------------------------- conformance

    fn data_dir() -> Option<PathBuf> {
        let dir = Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../shared/conformance/allantools"
        ));
        if dir.is_dir() {
            Some(dir.to_path_buf())
        } else {
            eprintln!(
                "SKIP: conformance data not found at {} (needs shared/conformance/allantools)",
                dir.display()
            );
            None
        }
    }

    fn read_text(path: &Path) -> String {
        let raw = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        if path.extension().is_some_and(|e| e == "gz") {
            let mut s = String::new();
            flate2::read::GzDecoder::new(&raw[..])
                .read_to_string(&mut s)
                .unwrap();
            s
        } else {
            String::from_utf8(raw).unwrap()
        }
    }

    /// One float per line; `#` comments, blank lines and CR skipped.
    fn read_series(path: &Path) -> Vec<f64> {
        read_text(path)
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty() && !l.starts_with('#'))
            .map(|l| l.parse::<f64>().unwrap_or_else(|e| panic!("{l:?}: {e}")))
            .collect()
    }

    #[derive(Debug)]
    struct Row {
        af: usize,
        n: usize,
        alpha: i32,
        lo: f64,
        sigma: f64,
        hi: f64,
    }

    fn read_rows(path: &Path) -> Vec<Row> {
        let rows: Vec<Row> = read_text(path)
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty() && !l.starts_with('#'))
            .map(|l| {
                let t: Vec<&str> = l.split_whitespace().collect();
                assert_eq!(t.len(), 7, "{l:?}");
                Row {
                    af: t[0].parse().unwrap(),
                    n: t[2].parse().unwrap(),
                    alpha: t[3].parse().unwrap(),
                    lo: t[4].parse().unwrap(),
                    sigma: t[5].parse().unwrap(),
                    hi: t[6].parse().unwrap(),
                }
            })
            .collect();
        assert!(!rows.is_empty(), "{}", path.display());
        rows
    }

    /// Phase from a fractional-frequency series (`phase_from_rate`: the mean
    /// it removes does not change the second differences).
    fn freq_to_phase(y: &[f64], tau0: f64) -> Vec<f64> {
        let mut x = Vec::new();
        phase_from_rate(y, tau0, &mut x);
        x
    }

    /// Checks Sigma (relative `tol`), `#` (exact) and, where the file has a
    /// CI, Min/Max Sigma from `edf_greenhall` (relative `ci_tol`). Returns the
    /// number of rows checked.
    fn check_oadev_file(phase: &[f64], tau0: f64, result: &Path, tol: f64, ci_tol: f64) -> usize {
        let rows = read_rows(result);
        let ms: Vec<usize> = rows.iter().map(|r| r.af).collect();
        let pts = oadev_at(phase, &ms, tau0);
        let name = result.display();
        let (mut worst_dev, mut worst_ci) = (0.0_f64, 0.0_f64);
        for (r, p) in rows.iter().zip(&pts) {
            assert_eq!(p.n_terms, r.n, "{name} AF {}: #", r.af);
            assert_eq!(p.tau, r.af as f64 * tau0);
            let e = rel(p.adev, r.sigma);
            assert!(
                e < tol,
                "{name} AF {}: {} vs {} ({e:e})",
                r.af,
                p.adev,
                r.sigma
            );
            worst_dev = worst_dev.max(e);
            if r.lo != 0.0 || r.hi != 0.0 {
                let edf = edf_greenhall(r.alpha, 2, r.af, phase.len(), true, false);
                let (lo, hi) = confidence_interval(r.sigma, edf, 0.683);
                let (el, eh) = (rel(lo, r.lo), rel(hi, r.hi));
                assert!(
                    el < ci_tol && eh < ci_tol,
                    "{name} AF {} alpha {} edf {edf}: ({lo}, {hi}) vs ({}, {}) ({el:e}, {eh:e})",
                    r.af,
                    r.alpha,
                    r.lo,
                    r.hi
                );
                worst_ci = worst_ci.max(el).max(eh);
            }
        }
        eprintln!(
            "{name}: {} rows, worst relative error sigma {worst_dev:.2e}, CI {worst_ci:.2e}",
            rows.len()
        );
        rows.len()
    }

    #[test]
    fn conformance_phasedat() {
        let Some(dir) = data_dir() else { return };
        let x = read_series(&dir.join("phasedat/PHASE.DAT"));
        assert_eq!(x.len(), 1001);
        assert_eq!(
            check_oadev_file(
                &x,
                1.0,
                &dir.join("phasedat/phase_dat_oadev_octave.txt"),
                1e-4,
                1e-3
            ),
            8
        );
        check_oadev_file(
            &x,
            1.0,
            &dir.join("phasedat/phase_dat_oadev.txt"),
            1e-4,
            1e-3,
        );
    }

    /// The NBS14 1000-point set (NIST SP 1065 section 12.4 / Riley):
    /// `n_{i+1} = 16807 n_i mod (2^31 - 1)`, `n_0 = 1234567890`,
    /// `y_i = n_i / (2^31 - 1)`, i = 0..999.
    fn nbs14_1000() -> Vec<f64> {
        const MODULUS: u64 = 2_147_483_647;
        let mut n: u64 = 1_234_567_890;
        (0..1000)
            .map(|_| {
                let y = n as f64 / MODULUS as f64;
                n = (16_807 * n) % MODULUS;
                y
            })
            .collect()
    }

    #[test]
    fn nbs14_1000_point() {
        let y = nbs14_1000();
        let x = freq_to_phase(&y, 1.0);
        // NIST SP 1065 Table 31 (W. J. Riley), overlapping ADEV, 7 digits.
        for (m, want) in [(1, 2.922_319e-1), (10, 9.159_953e-2), (100, 3.241_343e-2)] {
            let got = oavar(&x, m, 1.0).sqrt();
            assert!(rel(got, want) < 2e-7, "m {m}: {got} vs {want}");
        }
        let Some(dir) = data_dir() else { return };
        let dat = read_series(&dir.join("phasedat/PHASE.DAT"));
        assert_eq!(dat.len(), x.len());
        let worst = |v: &[f64]| {
            dat.iter()
                .zip(v)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max)
        };
        // The raw difference is a ramp n * (mean difference) from a mean
        // that differs by ~1 ulp (~1e-13 at the end of the series); the
        // second difference is blind to a ramp. Without the ramp the two
        // agree to print precision.
        let last = dat.len() - 1;
        let slope = (dat[last] - x[last]) / last as f64;
        let detrended: Vec<f64> = x
            .iter()
            .enumerate()
            .map(|(i, v)| v + slope * i as f64)
            .collect();
        let (raw, flat) = (worst(&x), worst(&detrended));
        eprintln!("PHASE.DAT vs NBS14 phase: {raw:e} raw, {flat:e} without the mean ramp");
        assert!(raw < 2e-13, "raw {raw:e}");
        assert!(flat < 1e-14, "detrended {flat:e}");
        assert!(
            slope.abs() < 4.0 * f64::EPSILON,
            "mean differs by {slope:e}"
        );
    }

    #[test]
    fn conformance_gps() {
        let Some(dir) = data_dir() else { return };
        let x = read_series(&dir.join("gps/gps_1pps_phase_data.txt.gz"));
        assert_eq!(x.len(), 241_218);
        check_oadev_file(
            &x,
            1.0,
            &dir.join("gps/stable32_OADEV_octave.txt"),
            1e-4,
            1e-3,
        );
    }

    #[test]
    fn conformance_keysight_tic() {
        let Some(dir) = data_dir() else { return };
        let x = read_series(&dir.join("Keysight53230A_ti_noise_floor/tic_phase.txt"));
        assert_eq!(x.len(), 55_688);
        check_oadev_file(
            &x,
            1.0,
            &dir.join("Keysight53230A_ti_noise_floor/tic_oadev.txt"),
            1e-4,
            1e-3,
        );
    }

    #[test]
    fn conformance_ocxo() {
        let Some(dir) = data_dir() else { return };
        let f = read_series(&dir.join("ocxo/ocxo_frequency.txt"));
        assert_eq!(f.len(), 19_982);
        let y: Vec<f64> = f.iter().map(|v| (v - 1e7) / 1e7).collect();
        let x = freq_to_phase(&y, 1.0);
        check_oadev_file(&x, 1.0, &dir.join("ocxo/oadev_octave.txt"), 2e-3, 2e-3);
    }

    #[test]
    fn conformance_pink_frequency() {
        let Some(dir) = data_dir() else { return };
        let y = read_series(&dir.join("pink_frequency/pink_frequency.txt"));
        assert_eq!(y.len(), 10_000);
        let x = freq_to_phase(&y, 42.0);
        check_oadev_file(&x, 42.0, &dir.join("pink_frequency/oadev.txt"), 1e-4, 1e-3);
    }

    #[test]
    fn conformance_cs5071a_decade() {
        let Some(dir) = data_dir() else { return };
        let x = read_series(&dir.join("Cs5071A/5071A_phase.txt.gz"));
        assert_eq!(x.len(), 556_990);
        let ms = averaging_factors(&TauGrid::Decade, x.len(), 1.0).unwrap();
        let rows = read_rows(&dir.join("Cs5071A/oadev_decade.txt"));
        assert_eq!(ms, rows.iter().map(|r| r.af).collect::<Vec<_>>());
        check_oadev_file(&x, 1.0, &dir.join("Cs5071A/oadev_decade.txt"), 1e-4, 1e-3);
    }

    // ---------------------------------------------------------------- EDF

    #[test]
    fn edf_sanity() {
        // White FM, overlapping: for m > 33 the algorithm uses the
        // continuous-time limit (variant b / table 2), which agrees with the
        // simple closed form of NIST SP 1065 Table 5 to < 2%; for m <= 33
        // it sums the exact discrete filter (as Stable32 does; the
        // conformance CIs check that), up to 15% from the simple fit.
        for n in [1001, 100_001] {
            for m in [34, 50, 64, 100, 128] {
                let g = edf_greenhall(0, 2, m, n, true, false);
                let s = edf_white_fm_overlapping(n, m);
                assert!(rel(g, s) < 0.02, "N {n} m {m}: {g} vs {s}");
            }
        }
        // At m = 1 overlapping and non-overlapping are the same estimator;
        // the adjacent white-FM second differences are correlated, so the
        // EDF is below the N - 2 terms (782 of 999 here).
        let a = edf_greenhall(0, 2, 1, 1001, false, false);
        let b = edf_greenhall(0, 2, 1, 1001, true, false);
        assert_eq!(a, b);
        assert!(a > 700.0 && a < 999.0, "{a}");
        assert!(edf_greenhall(-3, 2, 4, 1000, true, false).is_nan());
        assert!(edf_greenhall(0, 2, 600, 1000, true, false).is_nan());
        // The CI brackets the estimate and shrinks with edf.
        let (lo, hi) = confidence_interval(1.0, 10.0, 0.683);
        let (lo2, hi2) = confidence_interval(1.0, 1000.0, 0.683);
        assert!(lo < lo2 && lo2 < 1.0 && 1.0 < hi2 && hi2 < hi);
        assert!(confidence_interval(1.0, f64::NAN, 0.683).0.is_nan());
    }
}
