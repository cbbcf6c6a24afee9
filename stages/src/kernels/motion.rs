//! The turntable's motion as segments, from the sample times and the unwrapped angle: rest,
//! ramps (accelerating, decelerating, or reversing through zero rate without a stop) and
//! plateaus (a steady rate), with the changes of direction counted.
//!
//! Every threshold comes from the record's own noise; none is a tuned constant:
//!
//! * The rate `r` is the central difference over `h` rows on each side ([`rate_half_rows`],
//!   0.1 s; [`central_rate`], as `sync` computes it) and the acceleration `a` the same
//!   difference of `r`, a second difference of the angle over `2h` rows on each side.
//! * The rate noise `sigma_r` is the largest of three floors: the robust estimate
//!   [`rate_noise`] (1.4826 MAD of rate differences `2h` rows apart over sqrt 3, the one `sync`
//!   uses), which measures encoder noise and real jitter; the encoder's rounding,
//!   `q / (sqrt 6 * 2h dt)`, `q` the resolution seen in the data (the smallest second
//!   difference of the angle above float precision): a record resting on one encoder count
//!   most of the time has a MAD of zero, yet its moving parts carry that rounding; and the
//!   float precision of the angles (4 ulp of the largest one, at least of 1 deg, over the
//!   window `2h dt`). Then
//!   `sigma_a = sqrt 3 sigma_r / (2h dt)` (the acceleration's second difference has three
//!   times the variance of the rate's first difference, over a span `2h dt` longer).
//! * A row belongs to a ramp when `|a| > 5 sigma_a` ([`DETECTION_SIGMAS`]): for Gaussian noise
//!   a row in 1.7 million, and rounding alone can never get there (its `|a|` is at most
//!   `2q / (2h dt)^2`, the threshold `3.5 q / (2h dt)^2`). Runs shorter than `2h` rows (the
//!   rate window: nothing shorter is resolved) are given to their neighbours, shortest first.
//! * A steady stretch (no ramp) is at rest when its mean rate is within `5 sigma_r` of zero,
//!   a plateau otherwise: rest means the table moves less than a 0.2-s rate can tell.
//! * Each boundary is then placed by a change-point fit: the row that minimises the summed
//!   squared residuals of the angle to a line (steady) or a parabola (ramp) on each side,
//!   searched `3h` rows around the coarse boundary (the acceleration's window spreads a corner
//!   over `2h` rows each side) with `8h` rows of each model. For uniform ramps that is the
//!   corner to a sample or two.
//! * A ramp between two steady stretches is then placed from their lines, its tangents
//!   (see `ramps_between_steady_lines`): a uniform ramp's corners again, a jerk-limited
//!   ramp's those of the uniform ramp with the same lines and angle (its jerk phases'
//!   middles, to a twelfth of the jerk time), and a rate step within a sample no ramp at all,
//!   where the change-point fit, fitting a parabola to a kink, would make one of about `4h`
//!   rows.
//!
//! A rate change smaller than about `9 sigma_r` (`5 sigma_a` times `2h dt`) within 0.2 s
//! makes no boundary; it shows in the steadiness of the plateau it falls in.

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::ops::Range;

use nalgebra::{Matrix3, Vector3};

use super::delay::{central_rate, rate_half_rows, rate_noise};

/// Noise standard deviations beyond which an acceleration makes a ramp and a mean rate a
/// motion (see the module documentation).
pub const DETECTION_SIGMAS: f64 = 5.0;

/// What the table does over a segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MotionKind {
    /// Not moving: the mean rate is within the rest threshold of zero.
    Rest,
    /// Moving at a steady rate.
    Plateau,
    /// A ramp away from zero rate (in either direction).
    Accelerating,
    /// A ramp towards zero rate.
    Decelerating,
    /// A ramp through zero rate: the direction changes without a stop.
    Reversal,
}

impl MotionKind {
    /// The lower-case name (`rest`, `plateau`, `accelerating`, `decelerating`, `reversal`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Rest => "rest",
            Self::Plateau => "plateau",
            Self::Accelerating => "accelerating",
            Self::Decelerating => "decelerating",
            Self::Reversal => "reversal",
        }
    }

    /// True for the kinds whose rate changes.
    pub fn is_ramp(self) -> bool {
        matches!(
            self,
            Self::Accelerating | Self::Decelerating | Self::Reversal
        )
    }
}

/// One stretch of the record with one kind of motion.
#[derive(Debug, Clone, PartialEq)]
pub struct MotionSegment {
    pub kind: MotionKind,
    /// Rows `start_row..end_row` of the input.
    pub start_row: usize,
    pub end_row: usize,
    /// Time of the first row, s.
    pub start_s: f64,
    /// Time of the next segment's first row (of the last row, for the last segment), s: the
    /// segments tile the record.
    pub end_s: f64,
    /// Rate at the start and at the end, deg/s: the mean rate for rest and plateaus; for a
    /// ramp, the mean rate of the steady segment on that side, or (next to another ramp or at
    /// the record's end) the rate of the least-squares parabola through its angles.
    pub start_rate_deg_s: f64,
    pub end_rate_deg_s: f64,
    /// Rest and plateaus: the least-squares slope of the angle, leaving out `2h` rows at each
    /// end (a quarter of the segment, if shorter); ramps: the mean of start and end rates.
    pub mean_rate_deg_s: f64,
    /// Ramps: `(end rate - start rate) / (end_s - start_s)`; 0 for rest and plateaus.
    pub accel_deg_s2: f64,
    /// Steadiness: the rms of the smoothed rate about the segment's model (its mean rate, or
    /// the ramp's parabola), over the rows whose rate window lies inside the trimmed segment,
    /// deg/s; `None` when none does.
    pub rate_rms_deg_s: Option<f64>,
    /// The largest deviation over the same rows, deg/s.
    pub rate_max_dev_deg_s: Option<f64>,
}

impl MotionSegment {
    /// `end_s - start_s`, s.
    pub fn duration_s(&self) -> f64 {
        self.end_s - self.start_s
    }
}

/// The noise floor of a record and the thresholds derived from it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionNoise {
    /// `h`: rows on each side of the rate's central difference.
    pub half_rows: usize,
    /// [`rate_noise`] of the smoothed rate, deg/s.
    pub mad_rate_deg_s: f64,
    /// The encoder resolution seen in the data, deg (0 when the angles show none).
    pub resolution_deg: f64,
    /// `sigma_r`, deg/s.
    pub rate_deg_s: f64,
    /// `sigma_a`, deg/s^2.
    pub accel_deg_s2: f64,
    /// `5 sigma_r`, deg/s: a steady stretch with a smaller mean rate is at rest.
    pub rest_threshold_deg_s: f64,
    /// `5 sigma_a`, deg/s^2: a row with a larger acceleration is in a ramp.
    pub ramp_threshold_deg_s2: f64,
}

/// The motion of one turntable axis over a record.
#[derive(Debug, Clone, PartialEq)]
pub struct Motion {
    /// In time order, tiling the record.
    pub segments: Vec<MotionSegment>,
    pub noise: MotionNoise,
    /// Changes of direction (sign of the rate, rests skipped): through a reversal ramp, or a
    /// stop and a start the other way.
    pub reversals: usize,
}

/// The motion of a turntable axis: `time` s (increasing), `angle` deg (unwrapped, finite),
/// nominally `sample_rate_hz` rows per second (gaps are allowed).
///
/// # Panics
/// If `time` and `angle` differ in length.
pub fn table_motion(time: &[f64], angle: &[f64], sample_rate_hz: f64) -> Motion {
    assert_eq!(time.len(), angle.len(), "time and angle lengths differ");
    let h = rate_half_rows(sample_rate_hz);
    let span = 2.0 * h as f64 / sample_rate_hz;
    let mut rate = Vec::new();
    central_rate(time, angle, h, &mut rate);
    let mut accel = Vec::new();
    central_rate(time, &rate, h, &mut accel);
    let noise = noise_floor(angle, &rate, h, span);
    if angle.is_empty() {
        return Motion {
            segments: Vec::new(),
            noise,
            reversals: 0,
        };
    }
    let runs = coarse_runs(&accel, noise.ramp_threshold_deg_s2, 2 * h);
    let runs = refine_boundaries(time, angle, runs, h);
    let runs = ramps_between_steady_lines(time, angle, &runs, h);
    // A ramp's end rates are its steady neighbours' mean rates where it has them: far better
    // determined than its parabola's rate at a boundary known to a sample.
    let steady: Vec<Option<f64>> = runs
        .iter()
        .map(|r| (r.trend == Trend::Steady).then(|| steady_rate(time, angle, &rate, r, h)))
        .collect();
    let segments: Vec<MotionSegment> = runs
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let before = i.checked_sub(1).and_then(|j| steady[j]);
            let after = steady.get(i + 1).copied().flatten();
            describe(time, angle, &rate, r, (before, after), &noise)
        })
        .collect();
    let reversals = count_reversals(&segments, noise.rest_threshold_deg_s);
    Motion {
        segments,
        noise,
        reversals,
    }
}

/// The noise floor and thresholds (module documentation).
fn noise_floor(angle: &[f64], rate: &[f64], h: usize, span: f64) -> MotionNoise {
    let mad = rate_noise(rate, h);
    let ulp = angle_ulp(angle);
    let q = resolution(angle, 8.0 * ulp);
    let rounding = q / (6f64.sqrt() * span);
    let float = 4.0 * ulp / span;
    let rate_sigma = mad.max(rounding).max(float);
    let accel_sigma = 3f64.sqrt() * rate_sigma / span;
    MotionNoise {
        half_rows: h,
        mad_rate_deg_s: mad,
        resolution_deg: q,
        rate_deg_s: rate_sigma,
        accel_deg_s2: accel_sigma,
        rest_threshold_deg_s: DETECTION_SIGMAS * rate_sigma,
        ramp_threshold_deg_s2: DETECTION_SIGMAS * accel_sigma,
    }
}

/// The float precision of angles in deg: an ulp of the largest, taken as no finer than that
/// of 1 deg (an all-zero record).
fn angle_ulp(angle: &[f64]) -> f64 {
    f64::EPSILON * angle.iter().fold(1.0f64, |m, a| m.max(a.abs()))
}

/// The encoder's rounding step of angles in deg: [`resolution`] above their float precision
/// (a second difference of three angles is computed to about 4 ulp, so 8 ulp).
pub fn encoder_step(angle: &[f64]) -> f64 {
    resolution(angle, 8.0 * angle_ulp(angle))
}

/// The smallest second difference of the angle above `floor` (its float precision): the
/// encoder's step when the angles are rounded (a step of one count shows as a second
/// difference of one count; motion and noise only make multiples of it), near zero for
/// unrounded noisy angles, 0 when no second difference exceeds `floor` (an exactly still or
/// exactly linear record). A record whose only motion moves a whole number of counts per
/// sample shows no single count and gives a multiple of the step: a higher floor, never a
/// lower one.
fn resolution(angle: &[f64], floor: f64) -> f64 {
    let smallest = angle
        .windows(3)
        .map(|w| (w[2] - 2.0 * w[1] + w[0]).abs())
        .filter(|&d| d > floor)
        .fold(f64::INFINITY, f64::min);
    if smallest.is_finite() { smallest } else { 0.0 }
}

/// Whether the rate rises, falls or holds over a run of rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Trend {
    Steady,
    Rising,
    Falling,
}

impl Trend {
    /// Degree of the angle's polynomial over a run of this trend.
    fn degree(self) -> usize {
        match self {
            Self::Steady => 1,
            Self::Rising | Self::Falling => 2,
        }
    }
}

/// Consecutive rows `start..end` of one trend.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Run {
    trend: Trend,
    start: usize,
    end: usize,
}

impl Run {
    fn len(&self) -> usize {
        self.end - self.start
    }
}

/// Runs of rows by the acceleration against `threshold`, those shorter than `min_rows` given
/// to their neighbours.
fn coarse_runs(accel: &[f64], threshold: f64, min_rows: usize) -> Vec<Run> {
    let trend = |a: f64| {
        if a > threshold {
            Trend::Rising
        } else if a < -threshold {
            Trend::Falling
        } else {
            Trend::Steady
        }
    };
    let mut runs = Vec::new();
    let mut start = 0;
    for k in 1..=accel.len() {
        if k == accel.len() || trend(accel[k]) != trend(accel[start]) {
            runs.push(Run {
                trend: trend(accel[start]),
                start,
                end: k,
            });
            start = k;
        }
    }
    absorb_short_runs(runs, min_rows)
}

/// Gives each run shorter than `min_rows`, shortest first, to its neighbours (half to each,
/// all to the only one at an end) and joins neighbours of one trend, until every run is long
/// enough or one is left.
fn absorb_short_runs(mut runs: Vec<Run>, min_rows: usize) -> Vec<Run> {
    let m = runs.len();
    let mut prev: Vec<Option<usize>> = (0..m).map(|i| i.checked_sub(1)).collect();
    let mut next: Vec<Option<usize>> = (0..m).map(|i| (i + 1 < m).then_some(i + 1)).collect();
    let mut alive = vec![true; m];
    let mut count = m;
    // Every change of a run's length pushes its new length, so the freshest entry of each
    // living run is in the heap; older ones are skipped.
    let mut heap: BinaryHeap<Reverse<(usize, usize)>> = runs
        .iter()
        .enumerate()
        .map(|(i, r)| Reverse((r.len(), i)))
        .collect();
    while let Some(Reverse((len, i))) = heap.pop() {
        if !alive[i] || runs[i].len() != len {
            continue;
        }
        if len >= min_rows || count == 1 {
            break;
        }
        let (l, r) = (prev[i], next[i]);
        match (l, r) {
            (Some(l), Some(r)) => {
                let mid = runs[i].start + len / 2;
                runs[l].end = mid;
                runs[r].start = mid;
            }
            (Some(l), None) => runs[l].end = runs[i].end,
            (None, Some(r)) => runs[r].start = runs[i].start,
            (None, None) => unreachable!("a lone run is never absorbed"),
        }
        alive[i] = false;
        count -= 1;
        if let Some(l) = l {
            next[l] = r;
        }
        if let Some(r) = r {
            prev[r] = l;
        }
        if let (Some(l), Some(r)) = (l, r)
            && runs[l].trend == runs[r].trend
        {
            runs[l].end = runs[r].end;
            alive[r] = false;
            count -= 1;
            next[l] = next[r];
            if let Some(after) = next[r] {
                prev[after] = Some(l);
            }
        }
        for j in [l, r].into_iter().flatten() {
            if alive[j] {
                heap.push(Reverse((runs[j].len(), j)));
            }
        }
    }
    // The list keeps the runs in index order, so the living ones are in time order.
    runs.into_iter()
        .zip(alive)
        .filter_map(|(r, a)| a.then_some(r))
        .collect()
}

/// Places each boundary between runs by the change-point fit of the module documentation.
/// Each boundary's search stays between the middles of its two runs, so the runs keep at
/// least one row and their order.
fn refine_boundaries(time: &[f64], angle: &[f64], mut runs: Vec<Run>, h: usize) -> Vec<Run> {
    let (reach, search) = (8 * h, 3 * h);
    let mids: Vec<usize> = runs.iter().map(|r| r.start + r.len() / 2).collect();
    for i in 0..runs.len().saturating_sub(1) {
        let coarse = runs[i].end;
        let lo = mids[i].max(coarse.saturating_sub(reach));
        let hi = mids[i + 1].min(coarse + reach);
        let (left, right) = (runs[i].trend.degree(), runs[i + 1].trend.degree());
        // At least one degree of freedom on each side.
        let first = (lo + left + 2).max(coarse.saturating_sub(search));
        let last = hi.saturating_sub(right + 2).min(coarse + search);
        let best = (first..=last)
            .map(|b| {
                let cost =
                    residual_ss(time, angle, lo..b, left) + residual_ss(time, angle, b..hi, right);
                (b, cost)
            })
            .min_by(|x, y| x.1.total_cmp(&y.1));
        if let Some((b, _)) = best {
            runs[i].end = b;
            runs[i + 1].start = b;
        }
    }
    runs
}

/// Places each ramp between two steady runs from the steady runs' lines, which are far better
/// determined than the ramp's corners. For a uniform ramp the lines `L1`, `L2` (rates `R1`,
/// `R2`) are its tangents at the corners, so they cross at its middle `t_m`, where the angle
/// lies `(R2 - R1) D / 8` beyond them (`D` the ramp's duration): `D = 8 (theta(t_m) -
/// L(t_m)) / (R2 - R1)`, `theta(t_m)` interpolated between the rows around it. A
/// jerk-limited ramp gets the corners of the uniform ramp that joins the same lines with the
/// same angle; a rate step within a sample, a ramp of at most two samples (none if no row
/// falls inside it: the steady runs then meet). Where the result would not stay between the
/// middles of the steady runs (an asymmetric ramp, lines nearly parallel), the change-point
/// boundaries are kept.
fn ramps_between_steady_lines(time: &[f64], angle: &[f64], runs: &[Run], h: usize) -> Vec<Run> {
    let line = |r: &Run| {
        let margin = steady_margin(r, h);
        fit_poly(time, angle, r.start + margin..r.end - margin, 1)
    };
    // The new boundaries of each ramp, computed from the runs as they are (`None`: kept).
    let placed: Vec<Option<(usize, usize)>> = (0..runs.len())
        .map(|i| {
            let (before, ramp, after) = (runs.get(i.wrapping_sub(1))?, &runs[i], runs.get(i + 1)?);
            if ramp.trend == Trend::Steady
                || before.trend != Trend::Steady
                || after.trend != Trend::Steady
            {
                return None;
            }
            let (l1, l2) = (line(before)?, line(after)?);
            let at = |p: &Poly, t: f64| p.origin + p.relative_at(t);
            let t_ref = 0.5 * (time[ramp.start] + time[ramp.end - 1]);
            let (r1, r2) = (l1.rate_at(t_ref), l2.rate_at(t_ref));
            let t_m = t_ref + (at(&l2, t_ref) - at(&l1, t_ref)) / (r1 - r2);
            let (lo, hi) = (
                before.start + before.len() / 2,
                after.start + after.len() / 2,
            );
            if !(t_m > time[lo] && t_m < time[hi]) {
                return None;
            }
            let j = time.partition_point(|&t| t <= t_m).clamp(1, time.len() - 1) - 1;
            let w = (t_m - time[j]) / (time[j + 1] - time[j]);
            let theta = angle[j] + w * (angle[j + 1] - angle[j]);
            let d = (8.0 * (theta - at(&l1, t_m)) / (r2 - r1)).max(0.0);
            let first = time.partition_point(|&t| t < t_m - 0.5 * d);
            let last = time.partition_point(|&t| t < t_m + 0.5 * d);
            (first > lo && last < hi).then_some((first, last))
        })
        .collect();
    let mut out: Vec<Run> = Vec::with_capacity(runs.len());
    for (i, run) in runs.iter().enumerate() {
        let mut run = *run;
        if let Some((_, last)) = i.checked_sub(1).and_then(|j| placed[j]) {
            run.start = last;
        }
        if let Some((first, _)) = placed.get(i + 1).copied().flatten() {
            run.end = first;
        }
        if let Some((first, last)) = placed[i] {
            run.start = first;
            run.end = last;
        }
        // A ramp no row falls in is left out: the steady runs around it meet.
        if run.start < run.end {
            out.push(run);
        }
    }
    out
}

/// A least-squares polynomial of the angle in the scaled time `s = (t - centre) / half_span`.
#[derive(Debug, Clone, Copy)]
struct Poly {
    centre: f64,
    half_span: f64,
    /// The first row's angle, subtracted before the fit (keeps the sums small).
    origin: f64,
    c: [f64; 3],
}

impl Poly {
    /// Angle less `origin` at time `t`, deg.
    fn relative_at(&self, t: f64) -> f64 {
        let s = (t - self.centre) / self.half_span;
        self.c[0] + s * (self.c[1] + s * self.c[2])
    }

    /// Rate at time `t`, deg/s.
    fn rate_at(&self, t: f64) -> f64 {
        let s = (t - self.centre) / self.half_span;
        (self.c[1] + 2.0 * s * self.c[2]) / self.half_span
    }
}

/// The least-squares polynomial of `degree` (1 or 2) through the angles of `rows`; `None`
/// when the rows do not determine it.
fn fit_poly(time: &[f64], angle: &[f64], rows: Range<usize>, degree: usize) -> Option<Poly> {
    if rows.len() <= degree {
        return None;
    }
    let (a, b) = (rows.start, rows.end - 1);
    let centre = 0.5 * (time[a] + time[b]);
    let half_span = 0.5 * (time[b] - time[a]);
    if half_span.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
        return None;
    }
    let origin = angle[a];
    let mut m = Matrix3::<f64>::zeros();
    let mut v = Vector3::<f64>::zeros();
    for k in rows {
        let s = (time[k] - centre) / half_span;
        let x = [1.0, s, s * s];
        let y = angle[k] - origin;
        for i in 0..=degree {
            v[i] += x[i] * y;
            for j in 0..=degree {
                m[(i, j)] += x[i] * x[j];
            }
        }
    }
    // Unused coefficients are pinned to zero.
    for i in degree + 1..3 {
        m[(i, i)] = 1.0;
    }
    let c = m.lu().solve(&v)?;
    Some(Poly {
        centre,
        half_span,
        origin,
        c: [c[0], c[1], c[2]],
    })
}

/// Sum of squared residuals of [`fit_poly`] over `rows` (infinite when it cannot be fitted).
fn residual_ss(time: &[f64], angle: &[f64], rows: Range<usize>, degree: usize) -> f64 {
    match fit_poly(time, angle, rows.clone(), degree) {
        Some(p) => rows
            .map(|k| {
                let e = (angle[k] - p.origin) - p.relative_at(time[k]);
                e * e
            })
            .sum(),
        None => f64::INFINITY,
    }
}

/// Rows of a steady run left out of its mean rate at each end: `2h`, at most a quarter of it.
fn steady_margin(run: &Run, h: usize) -> usize {
    (2 * h).min(run.len() / 4)
}

/// The mean rate of a steady run: the least-squares slope of its angle less the margins (the
/// smoothed rate of its first row when it is too short for a slope), deg/s.
fn steady_rate(time: &[f64], angle: &[f64], rate: &[f64], run: &Run, h: usize) -> f64 {
    let margin = steady_margin(run, h);
    fit_poly(time, angle, run.start + margin..run.end - margin, 1)
        .map_or(rate[run.start], |p| p.rate_at(time[run.start]))
}

/// The segment of a refined run: its rates, kind and steadiness. `neighbours` are the mean
/// rates of the steady runs before and after it, if they are steady.
fn describe(
    time: &[f64],
    angle: &[f64],
    rate: &[f64],
    run: &Run,
    neighbours: (Option<f64>, Option<f64>),
    noise: &MotionNoise,
) -> MotionSegment {
    let n = time.len();
    let h = noise.half_rows;
    let (s, e) = (run.start, run.end);
    let start_s = time[s];
    let end_s = if e < n { time[e] } else { time[n - 1] };
    // Rms and largest deviation of the rate from `model` over `rows`.
    let steadiness = |rows: Range<usize>, model: &dyn Fn(usize) -> f64| {
        if rows.is_empty() {
            return (None, None);
        }
        let count = rows.len() as f64;
        let (mut sum2, mut max) = (0.0f64, 0.0f64);
        for k in rows {
            let d = rate[k] - model(k);
            sum2 += d * d;
            max = max.max(d.abs());
        }
        (Some((sum2 / count).sqrt()), Some(max))
    };
    let (kind, start_rate, end_rate, mean, accel, (rms, max_dev)) = match run.trend {
        Trend::Steady => {
            let margin = steady_margin(run, h);
            let mean = steady_rate(time, angle, rate, run, h);
            let kind = if mean.abs() <= noise.rest_threshold_deg_s {
                MotionKind::Rest
            } else {
                MotionKind::Plateau
            };
            let inner = (s + margin + h)..(e - margin).saturating_sub(h);
            (kind, mean, mean, mean, 0.0, steadiness(inner, &|_| mean))
        }
        Trend::Rising | Trend::Falling => {
            let model = fit_poly(time, angle, s..e, 2);
            let (own_start, own_end) = model.map_or((rate[s], rate[e - 1]), |p| {
                (p.rate_at(start_s), p.rate_at(end_s))
            });
            let start_rate = neighbours.0.unwrap_or(own_start);
            let end_rate = neighbours.1.unwrap_or(own_end);
            let duration = end_s - start_s;
            let accel = if duration > 0.0 {
                (end_rate - start_rate) / duration
            } else {
                0.0
            };
            let rest = noise.rest_threshold_deg_s;
            let kind = if start_rate * end_rate < 0.0
                && start_rate.abs() > rest
                && end_rate.abs() > rest
            {
                MotionKind::Reversal
            } else if end_rate.abs() > start_rate.abs() {
                MotionKind::Accelerating
            } else {
                MotionKind::Decelerating
            };
            let inner = (s + h)..e.saturating_sub(h);
            let quality = match model {
                Some(p) => steadiness(inner, &|k| p.rate_at(time[k])),
                None => (None, None),
            };
            (
                kind,
                start_rate,
                end_rate,
                0.5 * (start_rate + end_rate),
                accel,
                quality,
            )
        }
    };
    MotionSegment {
        kind,
        start_row: s,
        end_row: e,
        start_s,
        end_s,
        start_rate_deg_s: start_rate,
        end_rate_deg_s: end_rate,
        mean_rate_deg_s: mean,
        accel_deg_s2: accel,
        rate_rms_deg_s: rms,
        rate_max_dev_deg_s: max_dev,
    }
}

/// Changes of the sign of the rate along the segments, rates within `rest` of zero skipped.
fn count_reversals(segments: &[MotionSegment], rest: f64) -> usize {
    let mut last: Option<bool> = None;
    let mut count = 0;
    let mut see = |r: f64| {
        if r.abs() > rest {
            let positive = r > 0.0;
            if last.is_some_and(|l| l != positive) {
                count += 1;
            }
            last = Some(positive);
        }
    };
    for s in segments {
        match s.kind {
            MotionKind::Rest => {}
            MotionKind::Plateau => see(s.mean_rate_deg_s),
            _ => {
                see(s.start_rate_deg_s);
                see(s.end_rate_deg_s);
            }
        }
    }
    count
}

#[cfg(test)]
mod tests;
