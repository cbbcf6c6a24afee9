//! A turntable's rate schedule found from its delay-compensated, unwrapped inner angle alone.
//!
//! A lab's log carries no schedule table, yet the scale-factor sweep (methods.md 2: for each
//! table rate, repetitions of +M whole revolutions, a reversal with or without a rest, -M whole
//! revolutions, then a rest) needs to know where the table rested, ramped and turned at a
//! steady rate, which way and through how many whole revolutions each steady move went, which
//! moves up and down belong together, and which repetition each pair is. This kernel finds all of
//! that from `time` and `angle` alone: one pass checks the input, one tests steadiness on
//! every `W / 8`-th row, one fits the steady lines, plus local work at each corner; 4.5 M
//! rows (a 6-h sweep at 200 Hz) take about 35 ms on one core.
//!
//! **Steadiness.** The rate is the difference of the angle over a window of `W` s
//! ([`ScheduleOptions::window_s`]); a row is steady when the forward rate over `[t, t + W]` and
//! the backward rate over `[t - W, t]` agree:
//! `|Delta| <= k sigma_Delta + rel |rate| + float`, with `Delta` their difference. Rows are
//! picked by time, never by count, so lost rows only lengthen a window. With an angle error of
//! standard deviation `sigma_theta` per row (encoder rounding to `r` is uniform, `r / sqrt 12`;
//! white encoder noise and table jitter add in quadrature), `Delta = (theta(t+W) - 2 theta(t) +
//! theta(t-W)) / W` has `sigma_Delta = sqrt 6 sigma_theta / W`, and a rate over one window
//! `sigma_rate = sqrt 2 sigma_theta / W` (the rest threshold's; the rate over both windows has
//! half that, so this is the safer reading).
//! * `k = 5` ([`ScheduleOptions::sigmas`]): Gaussian noise breaks steadiness at a tested row
//!   with probability 5.7e-7, a few times in a 6-h record at 200 Hz; those blips are healed
//!   (below). Rounding alone can never get there: its `|Delta|` is at most `2 r / W`, the
//!   threshold `5 r / (sqrt 2 W) = 3.5 r / W`.
//! * `rel = 1e-3` ([`ScheduleOptions::steady_rel_tol`]) covers what a real plateau does to the
//!   rate: the rate ripple of a rate-biased table (`rho_1 = 2e-5`, `rho_2 = 1e-5`, methods.md
//!   9) and the encoder's 2" accuracy at twice per turn change the rate over one window by
//!   `rho k omega W` (omega in rad/s), together under 3e-5 of it at 90 deg/s, thirty times
//!   below `rel`; while a ramp of acceleration `a` gives `Delta = a W`, 2 deg/s for the
//!   gentlest 10 deg/s^2 ramp, twenty times the tolerance at 90 deg/s (0.09 deg/s +
//!   `k sigma_Delta`). Any acceleration above `(rel |Omega| + k sigma_Delta) / W`,
//!   0.5 deg/s^2 at 90 deg/s, makes a ramp.
//! * `W = 0.2 s` ([`ScheduleOptions::window_s`]): 40 samples at 200 Hz; `sigma_Delta` =
//!   1.2e-3 deg/s for `sigma_theta` = 1e-4 deg, so `k sigma_Delta` is 0.12 % of the lowest sweep
//!   rate (5 deg/s). A longer window lowers the noise but blurs more: a rest is resolved only
//!   when it lasts more than `2W` (0.4 s); a shorter one is seen as part of a reversal ramp.
//!   The window does not limit where the corners are placed (below).
//!
//! Every `m = floor(W / (8 step))`-th row is tested (5 at 200 Hz) and its verdict holds up to
//! the next tested row: the steady edges are then known to `W / 8`, a quarter of the corner
//! search's slack, at a fifth of the cost.
//!
//! The noise model is the caller's (`resolution_deg`, `noise_deg`); the record's own noise at
//! rest (1.4826 times the median `|Delta|` of rows whose rate is within the rest threshold,
//! out of up to 100 000 rows spread over the record, times `W / sqrt 6`) can only raise it,
//! and a warning says so when it is more than 1.5 times the model: three standard errors of
//! that estimate (relative error `1.17 / sqrt N` for a median absolute deviation) at the 50
//! rows it needs at least. Rounding-only rests repeat one count, measure zero and leave the
//! model alone.
//!
//! **Blips.** A noise spike breaks steadiness at three isolated rows (its own and the two rows
//! a window away); a non-steady stretch shorter than `W` between two steady stretches whose
//! rates agree (within `k` combined standard errors of their slopes plus `rel`, each slope
//! fitted from 1.25 W to 3 W away from the stretch, clear of the disturbance) is such a blip
//! and is healed. A real rate change breaks steadiness for about `2W` plus its duration.
//! Steady stretches of fewer than 3 rows say nothing about steadiness and go to the ramps.
//!
//! **Corners.** A steady stretch ends about `W` before the true corner (its forward window
//! reaches into the ramp). Each corner is then placed by a change-point fit: the row `b` that
//! minimises the squared residuals of a line (steady side) and a parabola (ramp side, up to
//! the ramp's middle), both through row `b`, searched from `W / 2` on the steady side to
//! `1.5 W` on the ramp side of the coarse edge, with up to `2W` of rows beyond (prefix sums on
//! every fourth row, then its neighbours, then direct fits at the best). The turntable's
//! profile is piecewise quadratic with corners on sample boundaries, so on a clean record both
//! fits are exact only at the corner row and it is found exactly; noise moves it by a sample
//! or two. Steady phases own their corner rows (both lie on the steady line); a ramp is the
//! rows strictly between two corners. A rate step within a sample leaves a ramp of no rows,
//! which is dropped.
//!
//! **Kinds.** A steady phase is at rest when its least-squares rate is within
//! `k sqrt 2 sigma_theta / W + floor` of zero; `floor` ([`ScheduleOptions::rest_floor_deg_s`],
//! 0.05 deg/s) is 1 % of the lowest sweep rate: a held table drifts far less, the slowest
//! plateau is 100 times more. Other steady phases are plateaus when they last at least
//! [`ScheduleOptions::min_plateau_s`] (2 s: one revolution takes 2 s at 180 deg/s, twice the
//! highest sweep rate, so no plateau that holds a whole revolution of a sweep is shorter; it
//! is also ten windows, enough for its rate to mean something); shorter ones are part of a
//! ramp, like everything else between rests and plateaus.
//!
//! **Moves and pairs.** Every plateau is a move, its direction the sign of its rate, its whole
//! revolutions `M = floor((|angle advance| + tol) / 360)` over the plateau's rows, `tol = r +
//! k sqrt 2 sigma_theta` (the most that rounding and noise take off the difference of two
//! angles). Its span starts at the plateau's first row and ends at the row whose advance is
//! closest to `360 M`. Consecutive moves of opposite direction whose rates agree within
//! [`ScheduleOptions::pair_rel_tol`] (1e-3: the + and - plateaus of one set rate differ by the
//! table's rate stability, 1e-5, and a slope error below 1e-6; the closest rates of the sweep,
//! 80 and 90 deg/s, differ by 12 %: the tolerance is a hundred times above the one and below
//! the other) and turn the same whole revolutions are a pair; pairs at one rate are numbered
//! 1, 2, 3... in time order. Moves of unequal revolutions at one rate, moves without a
//! partner and moves without a whole revolution are left unpaired, each with a warning that
//! names their times.
//!
//! Limits: ramps gentler than 0.5 deg/s^2 (see above) are not told from plateaus, rests
//! shorter than about `2W` from reversals, and a stop shorter than that between two moves of
//! one direction and rate makes them one move.

use std::f64::consts::SQRT_2;
use std::ops::Range;

use rayon::prelude::*;

/// What the table does over a phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PhaseKind {
    /// Not turning: the mean rate is within the rest threshold of zero.
    Rest,
    /// Changing rate (including a reversal through zero without a rest, a plateau too short
    /// to count, and whatever else lies between rests and plateaus).
    Ramp,
    /// Turning at a steady rate for at least the minimum plateau duration.
    Plateau,
}

impl PhaseKind {
    /// The lower-case name (`rest`, `ramp`, `plateau`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Rest => "rest",
            Self::Ramp => "ramp",
            Self::Plateau => "plateau",
        }
    }
}

/// One phase of the record. The phases tile the rows and, by their times, the record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Phase {
    pub kind: PhaseKind,
    /// Rows `start_row..end_row` of the input. Rest and plateaus own their corner rows (the
    /// first and last row on the steady line); a ramp is the rows strictly between corners.
    pub start_row: usize,
    pub end_row: usize,
    /// Time of the corner that starts the phase, s: a steady phase's first row, a ramp's
    /// preceding corner (its steady neighbour's last row; the record's first row if none).
    pub start_time: f64,
    /// Time of the corner that ends it: a steady phase's last row, a ramp's following corner
    /// (the next steady phase's first row; the record's last row if none).
    pub end_time: f64,
    /// Mean rate, deg/s: the least-squares slope of the angle over the rows for rest and
    /// plateaus, the angle change between the corners over their time for ramps.
    pub rate_deg_s: f64,
}

impl Phase {
    pub fn rows(&self) -> usize {
        self.end_row - self.start_row
    }

    pub fn duration_s(&self) -> f64 {
        self.end_time - self.start_time
    }
}

/// A plateau turned in one direction, with its whole revolutions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Move {
    /// Index of the plateau in [`Schedule::phases`].
    pub plateau: usize,
    /// `+1` for increasing angle, `-1` for decreasing.
    pub direction: i8,
    /// Measured (signed) plateau rate, deg/s.
    pub rate_deg_s: f64,
    /// Whole revolutions inside the plateau.
    pub revolutions: u32,
    /// Rows `span_start_row < span_end_row` inside the plateau whose angle difference is the
    /// closest the rows allow to `direction * 360 * revolutions`; the plateau's first row to
    /// itself when `revolutions` is 0.
    pub span_start_row: usize,
    pub span_end_row: usize,
    /// `angle[span_end_row] - angle[span_start_row]`, deg.
    pub span_angle_deg: f64,
    /// `time[span_end_row] - time[span_start_row]`, s.
    pub span_time_s: f64,
    /// Rows the nominal step says are missing between the span's rows (their gyro pulses are
    /// lost with them).
    pub lost_rows_in_span: usize,
}

/// A + and a - move at one rate with equal whole revolutions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pair {
    /// Indices into [`Schedule::moves`].
    pub plus: usize,
    pub minus: usize,
    /// Mean of the two moves' absolute rates, deg/s.
    pub rate_deg_s: f64,
    /// Repetition at this rate, 1-based, in time order.
    pub run: u32,
}

/// The noise model applied and the thresholds that follow from it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScheduleNoise {
    /// Median time step of the record, s.
    pub nominal_step_s: f64,
    /// Angle error per row from the options, deg: `sqrt(r^2 / 12 + noise^2)`.
    pub model_angle_sigma_deg: f64,
    /// The same measured at rest, deg (`None` with fewer than 50 rows at rest to measure).
    pub measured_angle_sigma_deg: Option<f64>,
    /// The larger of the two, deg: what every threshold uses.
    pub angle_sigma_deg: f64,
    /// `sqrt 6 sigma_theta / W`, deg/s: noise of the steadiness statistic.
    pub steady_sigma_deg_s: f64,
    /// `k sqrt 2 sigma_theta / W + floor`, deg/s.
    pub rest_threshold_deg_s: f64,
    /// `r + k sqrt 2 sigma_theta`, deg: allowance when counting whole revolutions.
    pub revolution_tolerance_deg: f64,
}

/// The schedule of a record.
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule {
    /// In time order, tiling the record.
    pub phases: Vec<Phase>,
    /// One per plateau, in time order.
    pub moves: Vec<Move>,
    /// In time order of their first move.
    pub pairs: Vec<Pair>,
    /// Indices into `moves` of the moves in no pair, in time order.
    pub unpaired: Vec<usize>,
    /// Human-readable remarks, each naming times in s.
    pub warnings: Vec<String>,
    /// Whether any phase is a rest (a schedule without rest is allowed, but worth saying).
    pub has_rest: bool,
    pub noise: ScheduleNoise,
}

/// Thresholds of [`detect_schedule`] (module documentation for the defaults).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScheduleOptions {
    /// `W`, the rate window, s. Default 0.2.
    pub window_s: f64,
    /// `r`, the encoder resolution the angles are rounded to, deg (0: none). Default 1e-4
    /// (methods.md 9).
    pub resolution_deg: f64,
    /// White angle noise per row (encoder noise and table jitter), deg. Default 0.
    pub noise_deg: f64,
    /// `k`, noise standard deviations of every statistical test. Default 5.
    pub sigmas: f64,
    /// Rates within this (plus `k` rate sigmas) of zero are rest, deg/s. Default 0.05.
    pub rest_floor_deg_s: f64,
    /// Relative rate change over a window that still counts as steady. Default 1e-3.
    pub steady_rel_tol: f64,
    /// Shortest plateau, s. Default 2.
    pub min_plateau_s: f64,
    /// Relative agreement of the rates of a pair's moves and of pairs at one rate. Default 1e-3.
    pub pair_rel_tol: f64,
}

impl Default for ScheduleOptions {
    fn default() -> Self {
        Self {
            window_s: 0.2,
            resolution_deg: 1e-4,
            noise_deg: 0.0,
            sigmas: 5.0,
            rest_floor_deg_s: 0.05,
            steady_rel_tol: 1e-3,
            min_plateau_s: 2.0,
            pair_rel_tol: 1e-3,
        }
    }
}

impl ScheduleOptions {
    fn validate(&self) -> Result<(), ScheduleError> {
        let checks: [(&'static str, f64, bool); 8] = [
            ("window_s", self.window_s, self.window_s > 0.0),
            (
                "resolution_deg",
                self.resolution_deg,
                self.resolution_deg >= 0.0,
            ),
            ("noise_deg", self.noise_deg, self.noise_deg >= 0.0),
            ("sigmas", self.sigmas, self.sigmas > 0.0),
            (
                "rest_floor_deg_s",
                self.rest_floor_deg_s,
                self.rest_floor_deg_s >= 0.0,
            ),
            (
                "steady_rel_tol",
                self.steady_rel_tol,
                (0.0..1.0).contains(&self.steady_rel_tol),
            ),
            (
                "min_plateau_s",
                self.min_plateau_s,
                self.min_plateau_s >= 0.0,
            ),
            (
                "pair_rel_tol",
                self.pair_rel_tol,
                (0.0..1.0).contains(&self.pair_rel_tol),
            ),
        ];
        for (name, value, ok) in checks {
            if !(ok && value.is_finite()) {
                return Err(ScheduleError::InvalidOption { name, value });
            }
        }
        Ok(())
    }
}

/// Why no schedule could be found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScheduleError {
    #[error("the record has no rows")]
    Empty,
    #[error("time has {time} rows but angle has {angle}")]
    LengthMismatch { time: usize, angle: usize },
    #[error("{column} is not finite at row {row}")]
    NonFinite { column: &'static str, row: usize },
    #[error("time is not strictly increasing at row {row}: {time} s after {previous} s")]
    NotIncreasing {
        row: usize,
        previous: f64,
        time: f64,
    },
    #[error(
        "the record lasts {duration_s} s; the rate window needs at least {needed_s} s (twice window_s)"
    )]
    TooShort { duration_s: f64, needed_s: f64 },
    #[error("option {name} = {value} is out of range")]
    InvalidOption { name: &'static str, value: f64 },
}

/// Fewest rows at rest whose noise is trusted (see the module documentation).
const MIN_NOISE_ROWS: usize = 50;
/// Most rows the noise at rest is measured on: the median is then known to 0.4 %.
const MAX_NOISE_ROWS: usize = 100_000;
/// Intervals the nominal step is the median of.
const STEP_SAMPLES: usize = 4097;

/// Finds the schedule of a record: `time` s, strictly increasing (gaps allowed);
/// `angle_deg` the unwrapped, delay-compensated table angle. See the module documentation.
pub fn detect_schedule(
    time: &[f64],
    angle_deg: &[f64],
    opts: &ScheduleOptions,
) -> Result<Schedule, ScheduleError> {
    opts.validate()?;
    let max_abs_angle = check_record(time, angle_deg)?;
    let angle = angle_deg;
    let n = time.len();
    let w = opts.window_s;
    let full = full_window_rows(time, w);
    if full.is_empty() {
        return Err(ScheduleError::TooShort {
            duration_s: time[n - 1] - time[0],
            needed_s: 2.0 * w,
        });
    }
    let k = opts.sigmas;
    // A few ulps of the largest angle in each difference, over the window.
    let ulp = f64::EPSILON * max_abs_angle.max(1.0);
    let float_rate = 8.0 * ulp / w;
    let model = (opts.resolution_deg.powi(2) / 12.0 + opts.noise_deg.powi(2)).sqrt();
    let rest_of = |sigma: f64| k * SQRT_2 * sigma / w + opts.rest_floor_deg_s;
    let measured = noise_at_rest(time, angle, full.clone(), w, rest_of(model) + float_rate);
    let sigma = measured.map_or(model, |m| m.max(model));
    let noise = ScheduleNoise {
        nominal_step_s: nominal_step(time),
        model_angle_sigma_deg: model,
        measured_angle_sigma_deg: measured,
        angle_sigma_deg: sigma,
        steady_sigma_deg_s: 6f64.sqrt() * sigma / w,
        rest_threshold_deg_s: rest_of(sigma),
        revolution_tolerance_deg: opts.resolution_deg + k * SQRT_2 * sigma + 8.0 * ulp,
    };
    let mut warnings = Vec::new();
    if let Some(m) = measured
        && m > 1.5 * model
    {
        warnings.push(format!(
            "the angle noise measured at rest, {m:.3e} deg per row, exceeds the configured \
             model's {model:.3e} deg (resolution {:e} deg, noise {:e} deg) by more than half: \
             the thresholds use the measured value",
            opts.resolution_deg, opts.noise_deg,
        ));
    }
    let steady_tol = k * noise.steady_sigma_deg_s + float_rate;
    // Every eighth of a window is tested: the steady edges are then known to W / 8, a
    // quarter of the slack of the corner search (W / 2 on the steady side).
    let stride = if noise.nominal_step_s > 0.0 {
        (w / (8.0 * noise.nominal_step_s)).floor().max(1.0) as usize
    } else {
        1
    };
    let runs = coarse_runs(
        time,
        angle,
        full,
        (w, stride),
        steady_tol,
        opts.steady_rel_tol,
    );
    let merge = MergeRule {
        sigma,
        k,
        rel: opts.steady_rel_tol,
        float_rate,
        max_gap_s: w,
        near_s: 1.25 * w,
        far_s: 3.0 * w,
    };
    let runs = heal_blips(time, angle, runs, &merge);
    let steady = corners(time, angle, &runs, w);
    let phases = phases_of(time, angle, &steady, &noise, opts.min_plateau_s);
    let moves: Vec<Move> = phases
        .iter()
        .enumerate()
        .filter(|(_, p)| p.kind == PhaseKind::Plateau)
        .map(|(i, p)| move_of(time, angle, i, p, &noise))
        .collect();
    for m in &moves {
        if m.lost_rows_in_span > 0 {
            warnings.push(format!(
                "the move at {:.3}..{:.3} s lost {} rows inside its whole-revolution span \
                 ({:.3}..{:.3} s): their pulses are missing",
                phases[m.plateau].start_time,
                phases[m.plateau].end_time,
                m.lost_rows_in_span,
                time[m.span_start_row],
                time[m.span_end_row],
            ));
        }
    }
    let (pairs, unpaired) = pair_moves(&phases, &moves, opts.pair_rel_tol, &mut warnings);
    let has_rest = phases.iter().any(|p| p.kind == PhaseKind::Rest);
    if !has_rest {
        warnings.push(format!(
            "schedule without rest: the table never rests in {:.3}..{:.3} s",
            time[0],
            time[n - 1]
        ));
    }
    Ok(Schedule {
        phases,
        moves,
        pairs,
        unpaired,
        warnings,
        has_rest,
        noise,
    })
}

/// Checks lengths, finiteness and increasing time; returns the largest `|angle|`.
fn check_record(time: &[f64], angle: &[f64]) -> Result<f64, ScheduleError> {
    if time.len() != angle.len() {
        return Err(ScheduleError::LengthMismatch {
            time: time.len(),
            angle: angle.len(),
        });
    }
    if time.is_empty() {
        return Err(ScheduleError::Empty);
    }
    // One pass in parallel stretches (each also checks the step into it); the first bad row
    // is reported.
    let checked: Vec<Result<f64, ScheduleError>> = (0..time.len())
        .step_by(CHECK_STRETCH)
        .collect::<Vec<_>>()
        .par_iter()
        .map(|&first| {
            let end = (first + CHECK_STRETCH).min(time.len());
            let previous = if first == 0 {
                f64::NEG_INFINITY
            } else {
                time[first - 1]
            };
            check_rows(&time[first..end], &angle[first..end], first, previous)
        })
        .collect();
    let mut max_abs = 0.0f64;
    for part in checked {
        max_abs = max_abs.max(part?);
    }
    Ok(max_abs)
}

/// Rows checked per parallel task.
const CHECK_STRETCH: usize = 1 << 18;

/// [`check_record`] on rows `first..` of the record, `previous` the time before them.
fn check_rows(
    time: &[f64],
    angle: &[f64],
    first: usize,
    mut previous: f64,
) -> Result<f64, ScheduleError> {
    let mut max_abs = 0.0f64;
    for (j, (&t, &a)) in time.iter().zip(angle).enumerate() {
        if !(t.is_finite() && a.is_finite() && t > previous) {
            let row = first + j;
            return Err(if !t.is_finite() {
                ScheduleError::NonFinite {
                    column: "time",
                    row,
                }
            } else if !a.is_finite() {
                ScheduleError::NonFinite {
                    column: "angle",
                    row,
                }
            } else {
                ScheduleError::NotIncreasing {
                    row,
                    previous,
                    time: t,
                }
            });
        }
        previous = t;
        max_abs = max_abs.max(a.abs());
    }
    Ok(max_abs)
}

/// Rows whose whole window `[t - w, t + w]` lies inside the record.
fn full_window_rows(time: &[f64], w: f64) -> Range<usize> {
    let (first, last) = (time[0], time[time.len() - 1]);
    let start = time.partition_point(|&t| t - w < first);
    let end = time.partition_point(|&t| t + w <= last);
    start..end.max(start)
}

/// Median of up to [`STEP_SAMPLES`] evenly spread time steps (a median: lost rows are rare
/// long steps).
fn nominal_step(time: &[f64]) -> f64 {
    let steps = time.len().saturating_sub(1);
    if steps == 0 {
        return f64::NAN;
    }
    let m = steps.min(STEP_SAMPLES);
    let mut dt: Vec<f64> = (0..m)
        .map(|j| {
            let i = if m == 1 { 0 } else { j * (steps - 1) / (m - 1) };
            time[i + 1] - time[i]
        })
        .collect();
    let mid = dt.len() / 2;
    *dt.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// The rows a window away on each side of each row, moved along the rows in order.
struct Cursor<'a> {
    time: &'a [f64],
    w: f64,
    a: usize,
    b: usize,
}

impl<'a> Cursor<'a> {
    /// A cursor placed for row `i` of [`full_window_rows`] by binary search.
    fn new(time: &'a [f64], w: f64, i: usize) -> Self {
        let (a, b) = window_rows(time, w, i);
        Self { time, w, a, b }
    }

    /// For a row `i` of [`full_window_rows`] (called with increasing `i`): the last row at or
    /// before `t_i - w` and the first at or after `t_i + w`.
    fn at(&mut self, i: usize) -> (usize, usize) {
        let t = self.time[i];
        let (before, after) = (t - self.w, t + self.w);
        self.a = gallop(self.time, self.a, i - 1, |x| x <= before);
        // The last row before `t + w`, then the next one.
        let last_before = gallop(self.time, self.b.max(i + 1) - 1, self.time.len() - 2, |x| {
            x < after
        });
        self.b = last_before + 1;
        (self.a, self.b)
    }
}

/// The largest `j` in `from..=limit` with `inside(time[k])` for every `k` in `from + 1..=j`
/// (`inside` true then false along the rows): steps of 1, 2, 4... then halving, so a short
/// move costs a few reads and a long one a logarithm, with the reads close together.
fn gallop(time: &[f64], from: usize, limit: usize, inside: impl Fn(f64) -> bool) -> usize {
    let mut j = from;
    let mut step = 1;
    while j + step <= limit && inside(time[j + step]) {
        j += step;
        step *= 2;
    }
    while step > 1 {
        step /= 2;
        if j + step <= limit && inside(time[j + step]) {
            j += step;
        }
    }
    j
}

/// The window rows of [`Cursor::at`] for row `i`, by binary search.
fn window_rows(time: &[f64], w: f64, i: usize) -> (usize, usize) {
    let t = time[i];
    let a = time
        .partition_point(|&x| x <= t - w)
        .saturating_sub(1)
        .min(i.saturating_sub(1));
    let b = time
        .partition_point(|&x| x < t + w)
        .clamp(i + 1, time.len() - 1);
    (a, b)
}

/// `(forward rate - backward rate, rate over both)` at row `i` with window rows `a`, `b`.
fn window_rates(time: &[f64], angle: &[f64], a: usize, i: usize, b: usize) -> (f64, f64) {
    let (ta, tb) = (time[i] - time[a], time[b] - time[i]);
    let back = (angle[i] - angle[a]) / ta;
    let fwd = (angle[b] - angle[i]) / tb;
    (fwd - back, (angle[b] - angle[a]) / (ta + tb))
}

/// Angle noise per row measured at rest: 1.4826 median `|Delta|` over up to
/// [`MAX_NOISE_ROWS`] rows whose rate is within `rest` of zero, times `W / sqrt 6`.
fn noise_at_rest(
    time: &[f64],
    angle: &[f64],
    full: Range<usize>,
    w: f64,
    rest: f64,
) -> Option<f64> {
    let stride = full.len().div_ceil(MAX_NOISE_ROWS).max(1);
    let mut cursor = Cursor::new(time, w, full.start);
    let mut deltas: Vec<f64> = full
        .step_by(stride)
        .filter_map(|i| {
            let (a, b) = cursor.at(i);
            let (delta, rate) = window_rates(time, angle, a, i, b);
            (rate.abs() <= rest).then_some(delta.abs())
        })
        .collect();
    if deltas.len() < MIN_NOISE_ROWS {
        return None;
    }
    let mid = deltas.len() / 2;
    let median = *deltas.select_nth_unstable_by(mid, f64::total_cmp).1;
    Some(1.4826 * median * w / 6f64.sqrt())
}

/// A stretch of rows judged steady or not.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Run {
    start: usize,
    end: usize,
    steady: bool,
}

/// Rows tested per parallel task, in tested rows (the result does not depend on the split).
const CLASSIFY_STRETCH: usize = 1 << 14;

/// Maximal runs of steady and non-steady rows. Every `stride`-th row is tested and its
/// verdict holds up to the next tested row; rows without a whole window join the nearest
/// run.
fn coarse_runs(
    time: &[f64],
    angle: &[f64],
    full: Range<usize>,
    (w, stride): (f64, usize),
    tol: f64,
    rel: f64,
) -> Vec<Run> {
    let n = time.len();
    let stride = stride.max(1);
    let starts: Vec<usize> = full.clone().step_by(CLASSIFY_STRETCH * stride).collect();
    let parts: Vec<Vec<Run>> = starts
        .par_iter()
        .map(|&first| {
            let rows = first..(first + CLASSIFY_STRETCH * stride).min(full.end);
            let mut cursor = Cursor::new(time, w, first);
            let mut runs: Vec<Run> = Vec::new();
            for i in rows.step_by(stride) {
                let (a, b) = cursor.at(i);
                // `|Delta| <= tol + rel |rate|` times `ta tb (ta + tb) > 0`, without a division.
                let (ta, tb) = (time[i] - time[a], time[b] - time[i]);
                let (back, fwd) = (angle[i] - angle[a], angle[b] - angle[i]);
                let span = ta + tb;
                let lhs = (fwd * ta - back * tb).abs() * span;
                let rhs = ta * tb * (tol * span + rel * (fwd + back).abs());
                let steady = lhs <= rhs;
                let end = (i + stride).min(full.end);
                match runs.last_mut() {
                    Some(r) if r.steady == steady => r.end = end,
                    _ => runs.push(Run {
                        start: i,
                        end,
                        steady,
                    }),
                }
            }
            runs
        })
        .collect();
    let mut runs: Vec<Run> = Vec::with_capacity(parts.iter().map(Vec::len).sum());
    for run in parts.into_iter().flatten() {
        match runs.last_mut() {
            Some(r) if r.steady == run.steady => r.end = run.end,
            _ => runs.push(run),
        }
    }
    if let Some(first) = runs.first_mut() {
        first.start = 0;
    }
    if let Some(last) = runs.last_mut() {
        last.end = n;
    }
    runs
}

/// When two steady runs' rates agree (module documentation, blips).
struct MergeRule {
    sigma: f64,
    k: f64,
    rel: f64,
    float_rate: f64,
    max_gap_s: f64,
    /// Each side's line is fitted on its rows between these times from the gap, s.
    near_s: f64,
    far_s: f64,
}

impl MergeRule {
    fn agree(&self, x: &Line, y: &Line) -> bool {
        let var = self.sigma * self.sigma * (1.0 / x.sxx + 1.0 / y.sxx);
        let tol =
            self.k * var.sqrt() + self.rel * x.slope.abs().max(y.slope.abs()) + self.float_rate;
        (x.slope - y.slope).abs() <= tol
    }
}

/// Heals blips and hands steady runs of fewer than 3 rows to the ramps; the result
/// alternates steady and non-steady runs.
/// The line through the rows of `run` from `near` to `far` s before its end (`at_end`) or
/// after its start.
fn local_line(
    time: &[f64],
    angle: &[f64],
    run: &Run,
    at_end: bool,
    (near, far): (f64, f64),
) -> Option<Line> {
    let rows = &time[run.start..run.end];
    let (lo, hi) = if at_end {
        let t = time[run.end - 1];
        (t - far, t - near)
    } else {
        let t = time[run.start];
        (t + near, t + far)
    };
    let start = run.start + rows.partition_point(|&x| x < lo);
    let end = run.start + rows.partition_point(|&x| x <= hi);
    fit_line(time, angle, start, end.max(start))
}

/// Heals blips and hands steady runs of fewer than 3 rows to the ramps; the result
/// alternates steady and non-steady runs. Each side's rate is that of its rows from 1.25 W to
/// 3 W from the gap: a blip is local (a long plateau's far end says nothing about it), and
/// the rows within `W` plus a tested-row stride of the gap may hold the disturbance itself
/// (untested rows inside a steady verdict), which would bias the line.
fn heal_blips(time: &[f64], angle: &[f64], runs: Vec<Run>, rule: &MergeRule) -> Vec<Run> {
    let mut out: Vec<Run> = Vec::with_capacity(runs.len());
    for run in runs {
        if run.steady
            && let [.., before, gap] = out.as_slice()
            && before.steady
            && !gap.steady
            && time[run.start] - time[before.end - 1] < rule.max_gap_s
        {
            let reach = (rule.near_s, rule.far_s);
            let x = local_line(time, angle, before, true, reach);
            let y = local_line(time, angle, &run, false, reach);
            // A side too short for a line there (flicker at a corner) agrees with anything.
            let agree = match (x, y) {
                (Some(x), Some(y)) => rule.agree(&x, &y),
                _ => true,
            };
            if agree {
                out.pop();
                if let Some(before) = out.last_mut() {
                    before.end = run.end;
                }
                continue;
            }
        }
        out.push(run);
    }
    // Short steady runs become ramp rows; neighbours of one kind join (only non-steady runs
    // can meet: steady ones are separated by the others).
    let mut joined: Vec<Run> = Vec::with_capacity(out.len());
    for mut run in out {
        if run.steady && run.end - run.start < 3 {
            run.steady = false;
        }
        match joined.last_mut() {
            Some(last) if last.steady == run.steady => last.end = run.end,
            _ => joined.push(run),
        }
    }
    joined
}

/// A least-squares line of angle against time.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Line {
    slope: f64,
    /// `sum (t - mean t)^2`, s^2.
    sxx: f64,
    rows: usize,
}

/// The line through rows `start..end` (`None` for fewer than two rows). The sums are taken
/// about the middle row, which keeps them small and the slope exact to rounding.
fn fit_line(time: &[f64], angle: &[f64], start: usize, end: usize) -> Option<Line> {
    if end < start + 2 {
        return None;
    }
    let mid = start + (end - start) / 2;
    let (t0, y0) = (time[mid], angle[mid]);
    let sums = |t: &[f64], a: &[f64]| {
        let mut s = [0.0f64; 4];
        for (&t, &a) in t.iter().zip(a) {
            let (u, y) = (t - t0, a - y0);
            s[0] += u;
            s[1] += y;
            s[2] += u * u;
            s[3] += u * y;
        }
        s
    };
    let (t, a) = (&time[start..end], &angle[start..end]);
    // Long lines in parallel stretches, added in order (the same bits whatever the threads).
    let parts: Vec<[f64; 4]> = if t.len() > FIT_STRETCH {
        t.par_chunks(FIT_STRETCH)
            .zip(a.par_chunks(FIT_STRETCH))
            .map(|(t, a)| sums(t, a))
            .collect()
    } else {
        vec![sums(t, a)]
    };
    let [su, sy, suu, suy] = parts.iter().fold([0.0; 4], |acc, p| {
        [acc[0] + p[0], acc[1] + p[1], acc[2] + p[2], acc[3] + p[3]]
    });
    let count = (end - start) as f64;
    let sxx = suu - su * su / count;
    let sxy = suy - su * sy / count;
    (sxx > 0.0).then(|| Line {
        slope: sxy / sxx,
        sxx,
        rows: end - start,
    })
}

/// Rows of a line's sums per parallel task.
const FIT_STRETCH: usize = 1 << 16;

/// A steady stretch with its corner rows placed: rows `first..=last`.
#[derive(Debug, Clone, Copy)]
struct SteadyRows {
    first: usize,
    last: usize,
}

/// Places the corners of every steady run (module documentation): returns the steady rows
/// in time order, disjoint.
fn corners(time: &[f64], angle: &[f64], runs: &[Run], w: f64) -> Vec<SteadyRows> {
    let n = time.len();
    let row_at_or_after = |t: f64| time.partition_point(|&x| x < t).min(n - 1);
    let row_at_or_before = |t: f64| time.partition_point(|&x| x <= t).saturating_sub(1);
    // Middle of a non-steady run between two steady ones; the record's end on an open side.
    let middle = |j: usize| {
        let r = &runs[j];
        match (j > 0, j + 1 < runs.len()) {
            (true, true) => 0.5 * (time[r.start] + time[r.end - 1]),
            (false, _) => time[0],
            (true, false) => time[n - 1],
        }
    };
    let reach = 2.0 * w;
    let mut out: Vec<SteadyRows> = Vec::new();
    for (j, run) in runs.iter().enumerate() {
        if !run.steady {
            continue;
        }
        let (sa, sb) = (run.start, run.end - 1);
        // The steady side's rate near each corner, to take out before the fits.
        let hint = |at_end: bool| {
            local_line(time, angle, run, at_end, (0.0, reach)).map_or(0.0, |l| l.slope)
        };
        let first = if j == 0 {
            0
        } else {
            // A ramp ends here: the corner lies about a window before the coarse start.
            let t_m = middle(j - 1);
            let t_c = time[sa];
            let (lo_t, hi_t) = ((t_c - 1.5 * w).max(t_m), t_c + 0.5 * w);
            let r0 = row_at_or_after((lo_t - reach).max(t_m));
            let r1 = row_at_or_before((hi_t + reach).min(time[sb]));
            let c0 = row_at_or_after(lo_t).max(r0 + 3);
            let c1 = row_at_or_before(hi_t).min(r1.saturating_sub(2));
            let fallback = row_at_or_after((t_c - w).max(t_m)).min(sa);
            if c0 <= c1 {
                change_point(
                    time,
                    angle,
                    (r0, r1),
                    (c0, c1),
                    Order::RampFirst,
                    hint(false),
                )
                .unwrap_or(fallback)
            } else {
                fallback
            }
        };
        let last = if j + 1 == runs.len() {
            n - 1
        } else {
            let t_m = middle(j + 1);
            let t_c = time[sb];
            let (lo_t, hi_t) = (t_c - 0.5 * w, (t_c + 1.5 * w).min(t_m));
            let r0 = row_at_or_after((lo_t - reach).max(time[sa]));
            let r1 = row_at_or_before((hi_t + reach).min(t_m));
            let c0 = row_at_or_after(lo_t).max(r0 + 2);
            let c1 = row_at_or_before(hi_t).min(r1.saturating_sub(3));
            let fallback = row_at_or_before((t_c + w).min(t_m)).max(sb);
            if c0 <= c1 {
                change_point(
                    time,
                    angle,
                    (r0, r1),
                    (c0, c1),
                    Order::SteadyFirst,
                    hint(true),
                )
                .unwrap_or(fallback)
            } else {
                fallback
            }
        };
        // Keep the stretches disjoint and in order.
        let first = match out.last() {
            Some(prev) => first.max(prev.last + 1),
            None => first,
        };
        if first >= n {
            break;
        }
        out.push(SteadyRows {
            first,
            last: last.max(first).min(n - 1),
        });
    }
    out
}

/// Which side of a corner is steady.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Order {
    /// Steady rows before the corner, ramp after.
    SteadyFirst,
    /// Ramp before, steady after.
    RampFirst,
}

/// The corner row `b` in `c0..=c1` minimising the residuals of a line and a parabola through
/// `b` over `r0..=b` and `b..=r1` (in `order`). The angle is taken less the steady line of
/// slope `slope` (which keeps the sums small), the time scaled to about `[-1, 1]`. Prefix
/// sums find the minimum; the rows around it are fitted again directly, centred, so that
/// the exact corner of a clean record wins by far more than rounding.
fn change_point(
    time: &[f64],
    angle: &[f64],
    (r0, r1): (usize, usize),
    (c0, c1): (usize, usize),
    order: Order,
    slope: f64,
) -> Option<usize> {
    if !(r0 < c0 && c0 <= c1 && c1 < r1) {
        return None;
    }
    let mid = c0 + (c1 - c0) / 2;
    let (t_ref, y_ref) = (time[mid], angle[mid]);
    let half = 0.5 * (time[r1] - time[r0]);
    let mut prefix = vec![[0.0f64; 9]; r1 - r0 + 2];
    for (j, kk) in (r0..=r1).enumerate() {
        let s = (time[kk] - t_ref) / half;
        let y = angle[kk] - y_ref - slope * (time[kk] - t_ref);
        let s2 = s * s;
        let row = [1.0, s, s2, s2 * s, s2 * s2, y, y * s, y * s2, y * y];
        let (done, rest) = prefix.split_at_mut(j + 1);
        for ((next, prev), x) in rest[0].iter_mut().zip(&done[j]).zip(row) {
            *next = prev + x;
        }
    }
    let sums = |a: usize, b: usize| -> [f64; 9] {
        let (hi, lo) = (&prefix[b - r0 + 1], &prefix[a - r0]);
        std::array::from_fn(|m| hi[m] - lo[m])
    };
    let (left, right) = match order {
        Order::SteadyFirst => (1, 2),
        Order::RampFirst => (2, 1),
    };
    let coarse = |b: usize| ssr_from_sums(left, &sums(r0, b)) + ssr_from_sums(right, &sums(b, r1));
    // Every fourth row, then the rows around the best of them (the residuals grow smoothly
    // away from a corner), then the direct fits around the best row.
    let grid = argmin_of((c0..=c1).step_by(4), coarse)?;
    let best = argmin_of(grid.saturating_sub(4).max(c0)..=(grid + 4).min(c1), coarse)?;
    let direct =
        |b: usize| ssr_direct(time, angle, r0, b, left) + ssr_direct(time, angle, b, r1, right);
    argmin_of(best.saturating_sub(2).max(c0)..=(best + 2).min(c1), direct)
}

/// The first row of `rows` with the least finite `cost`.
fn argmin_of(rows: impl Iterator<Item = usize>, cost: impl Fn(usize) -> f64) -> Option<usize> {
    let mut best: Option<(usize, f64)> = None;
    for b in rows {
        let c = cost(b);
        if c.is_finite() && best.is_none_or(|(_, x)| c < x) {
            best = Some((b, c));
        }
    }
    best.map(|(b, _)| b)
}

/// Residual sum of squares of the least-squares polynomial of `degree` (1 or 2) from the
/// sums `[n, s, s^2, s^3, s^4, y, y s, y s^2, y^2]`; infinite when it is not determined.
fn ssr_from_sums(degree: usize, m: &[f64; 9]) -> f64 {
    let d = degree + 1;
    let mut g = [[0.0f64; 3]; 3];
    let mut v = [0.0f64; 3];
    for i in 0..d {
        for (j, gij) in g[i].iter_mut().enumerate().take(d) {
            *gij = m[i + j];
        }
        v[i] = m[5 + i];
    }
    match solve(g, v, d) {
        Some(c) => (m[8] - (0..d).map(|i| c[i] * v[i]).sum::<f64>()).max(0.0),
        None => f64::INFINITY,
    }
}

/// The same for rows `a..=b` fitted directly: time centred and scaled on the rows, the
/// residuals summed after the fit.
fn ssr_direct(time: &[f64], angle: &[f64], a: usize, b: usize, degree: usize) -> f64 {
    if b < a + degree {
        return f64::INFINITY;
    }
    let centre = 0.5 * (time[a] + time[b]);
    let half = 0.5 * (time[b] - time[a]);
    if half <= 0.0 {
        return f64::INFINITY;
    }
    let y0 = angle[a + (b - a) / 2];
    let point = |kk: usize| ((time[kk] - centre) / half, angle[kk] - y0);
    let mut m = [0.0f64; 9];
    for kk in a..=b {
        let (s, y) = point(kk);
        let s2 = s * s;
        for (acc, x) in m
            .iter_mut()
            .zip([1.0, s, s2, s2 * s, s2 * s2, y, y * s, y * s2, 0.0])
        {
            *acc += x;
        }
    }
    let d = degree + 1;
    let mut g = [[0.0f64; 3]; 3];
    let mut v = [0.0f64; 3];
    for i in 0..d {
        for (j, gij) in g[i].iter_mut().enumerate().take(d) {
            *gij = m[i + j];
        }
        v[i] = m[5 + i];
    }
    let Some(c) = solve(g, v, d) else {
        return f64::INFINITY;
    };
    (a..=b)
        .map(|kk| {
            let (s, y) = point(kk);
            let e = y - (c[0] + s * (c[1] + s * c[2]));
            e * e
        })
        .sum()
}

/// Solves the leading `d x d` system by Gaussian elimination with partial pivoting; `None`
/// when it is singular to rounding. Unused coefficients are 0.
fn solve(mut g: [[f64; 3]; 3], mut v: [f64; 3], d: usize) -> Option<[f64; 3]> {
    let scale = (0..d).map(|i| g[i][i].abs()).fold(0.0f64, f64::max);
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    for col in 0..d {
        let pivot = (col..d).max_by(|&x, &y| g[x][col].abs().total_cmp(&g[y][col].abs()))?;
        if g[pivot][col].abs() <= 1e-13 * scale {
            return None;
        }
        g.swap(col, pivot);
        v.swap(col, pivot);
        let (top, below) = g.split_at_mut(col + 1);
        let pivot_row = &top[col];
        for (r, row) in below.iter_mut().enumerate().take(d - col - 1) {
            let f = row[col] / pivot_row[col];
            for (x, p) in row[col..d].iter_mut().zip(&pivot_row[col..d]) {
                *x -= f * p;
            }
            v[col + 1 + r] -= f * v[col];
        }
    }
    let mut x = [0.0f64; 3];
    for r in (0..d).rev() {
        let tail: f64 = (r + 1..d).map(|c| g[r][c] * x[c]).sum();
        x[r] = (v[r] - tail) / g[r][r];
    }
    x.iter().all(|c| c.is_finite()).then_some(x)
}

/// Phases from the steady rows: each steady stretch is rest, a plateau or (too short) part of
/// a ramp; the rows between are ramps; neighbouring ramps join.
fn phases_of(
    time: &[f64],
    angle: &[f64],
    steady: &[SteadyRows],
    noise: &ScheduleNoise,
    min_plateau_s: f64,
) -> Vec<Phase> {
    let n = time.len();
    // (kind, rows, corner rows, rate) before ramps are joined.
    let mut draft: Vec<(PhaseKind, usize, usize, usize, usize, f64)> = Vec::new();
    let mut previous_last: Option<usize> = None;
    for s in steady {
        let ramp_start = previous_last.map_or(0, |l| l + 1);
        if s.first > ramp_start {
            let corner = previous_last.unwrap_or(0);
            draft.push((PhaseKind::Ramp, ramp_start, s.first, corner, s.first, 0.0));
        }
        let line = fit_line(time, angle, s.first, s.last + 1);
        let rate = line.map_or(0.0, |l| l.slope);
        let kind = match line {
            Some(l) if l.rows >= 3 && rate.abs() <= noise.rest_threshold_deg_s => PhaseKind::Rest,
            Some(l) if l.rows >= 3 && time[s.last] - time[s.first] >= min_plateau_s => {
                PhaseKind::Plateau
            }
            _ => PhaseKind::Ramp,
        };
        draft.push((kind, s.first, s.last + 1, s.first, s.last, rate));
        previous_last = Some(s.last);
    }
    let ramp_start = previous_last.map_or(0, |l| l + 1);
    if ramp_start < n {
        draft.push((
            PhaseKind::Ramp,
            ramp_start,
            n,
            previous_last.unwrap_or(0),
            n - 1,
            0.0,
        ));
    }
    let mut phases: Vec<Phase> = Vec::with_capacity(draft.len());
    let mut corners: Vec<(usize, usize)> = Vec::with_capacity(draft.len());
    for (kind, start_row, end_row, c0, c1, rate) in draft {
        if kind == PhaseKind::Ramp
            && let (Some(last), Some(lc)) = (phases.last_mut(), corners.last_mut())
            && last.kind == PhaseKind::Ramp
        {
            last.end_row = end_row;
            last.end_time = time[c1];
            lc.1 = c1;
            continue;
        }
        phases.push(Phase {
            kind,
            start_row,
            end_row,
            start_time: time[c0],
            end_time: time[c1],
            rate_deg_s: rate,
        });
        corners.push((c0, c1));
    }
    for (p, &(c0, c1)) in phases.iter_mut().zip(&corners) {
        if p.kind == PhaseKind::Ramp {
            let dt = time[c1] - time[c0];
            p.rate_deg_s = if dt > 0.0 {
                (angle[c1] - angle[c0]) / dt
            } else {
                0.0
            };
        }
    }
    phases
}

/// The move of plateau `index`.
fn move_of(time: &[f64], angle: &[f64], index: usize, p: &Phase, noise: &ScheduleNoise) -> Move {
    let (r0, last) = (p.start_row, p.end_row - 1);
    let dir = if p.rate_deg_s < 0.0 { -1.0 } else { 1.0 };
    let advance = (angle[last] - angle[r0]).abs();
    let revolutions = ((advance + noise.revolution_tolerance_deg) / 360.0)
        .floor()
        .clamp(0.0, f64::from(u32::MAX)) as u32;
    let r1 = if revolutions == 0 {
        r0
    } else {
        let target = angle[r0] + dir * 360.0 * f64::from(revolutions);
        let rows = &angle[r0..=last];
        // The angle is monotone on a plateau to far better than a row's rotation.
        let p = rows.partition_point(|&a| dir * (a - target) < 0.0);
        let (lo, hi) = (p.saturating_sub(3), (p + 3).min(rows.len() - 1));
        let closest = (lo..=hi).min_by(|&x, &y| {
            (rows[x] - target)
                .abs()
                .total_cmp(&(rows[y] - target).abs())
        });
        r0 + closest.unwrap_or(rows.len() - 1)
    };
    let span_time_s = time[r1] - time[r0];
    let expected = if noise.nominal_step_s > 0.0 {
        (span_time_s / noise.nominal_step_s).round().max(0.0) as usize
    } else {
        0
    };
    Move {
        plateau: index,
        direction: if dir < 0.0 { -1 } else { 1 },
        rate_deg_s: p.rate_deg_s,
        revolutions,
        span_start_row: r0,
        span_end_row: r1,
        span_angle_deg: angle[r1] - angle[r0],
        span_time_s,
        lost_rows_in_span: expected.saturating_sub(r1 - r0),
    }
}

/// Pairs consecutive moves (module documentation) and numbers the runs; warns about the rest.
fn pair_moves(
    phases: &[Phase],
    moves: &[Move],
    rel: f64,
    warnings: &mut Vec<String>,
) -> (Vec<Pair>, Vec<usize>) {
    let agree = |x: f64, y: f64| (x - y).abs() <= rel * x.abs().max(y.abs());
    let describe = |m: &Move| {
        let p = &phases[m.plateau];
        format!(
            "{:.3}..{:.3} s ({} {:.4} deg/s, {} whole revolutions)",
            p.start_time,
            p.end_time,
            if m.direction > 0 { "+" } else { "-" },
            m.rate_deg_s.abs(),
            m.revolutions
        )
    };
    let mut pairs: Vec<Pair> = Vec::new();
    let mut unpaired = Vec::new();
    let mut i = 0;
    while i < moves.len() {
        let m = &moves[i];
        if m.revolutions == 0 {
            warnings.push(format!(
                "the move at {} turned no whole revolution: unpaired",
                describe(m)
            ));
            unpaired.push(i);
            i += 1;
            continue;
        }
        if let Some(next) = moves.get(i + 1)
            && next.direction != m.direction
            && next.revolutions > 0
            && agree(m.rate_deg_s.abs(), next.rate_deg_s.abs())
        {
            if next.revolutions == m.revolutions {
                let (plus, minus) = if m.direction > 0 {
                    (i, i + 1)
                } else {
                    (i + 1, i)
                };
                pairs.push(Pair {
                    plus,
                    minus,
                    rate_deg_s: 0.5 * (m.rate_deg_s.abs() + next.rate_deg_s.abs()),
                    run: 0,
                });
            } else {
                warnings.push(format!(
                    "the moves at {} and {} turned unequal whole revolutions at one rate: \
                     not paired",
                    describe(m),
                    describe(next)
                ));
                unpaired.extend([i, i + 1]);
            }
            i += 2;
            continue;
        }
        warnings.push(format!(
            "the move at {} has no partner (the next move is not the opposite direction at the \
             same rate): unpaired",
            describe(m)
        ));
        unpaired.push(i);
        i += 1;
    }
    // Runs: pairs at one rate (the first pair's rate of each group) in time order.
    let mut groups: Vec<(f64, u32)> = Vec::new();
    for pair in &mut pairs {
        match groups.iter_mut().find(|(r, _)| agree(*r, pair.rate_deg_s)) {
            Some((_, count)) => {
                *count += 1;
                pair.run = *count;
            }
            None => {
                groups.push((pair.rate_deg_s, 1));
                pair.run = 1;
            }
        }
    }
    (pairs, unpaired)
}

#[cfg(test)]
mod tests {
    use super::*;

    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    const DT: f64 = 0.005;

    /// One constant-acceleration piece of a profile, from row `k0`.
    #[derive(Debug, Clone, Copy)]
    struct Piece {
        k0: usize,
        theta0: f64,
        w0: f64,
        a: f64,
    }

    /// A trapezoidal table profile at 200 Hz: piecewise quadratic, corners on sample
    /// boundaries, row `k` at `time = (k + 1) DT` (no row at t = 0, as the simulator).
    #[derive(Debug, Clone)]
    struct Profile {
        pieces: Vec<Piece>,
        k: usize,
        theta: f64,
        w: f64,
    }

    impl Profile {
        fn new(theta0: f64, w0: f64) -> Self {
            Self {
                pieces: Vec::new(),
                k: 0,
                theta: theta0,
                w: w0,
            }
        }

        fn piece(&mut self, a: f64, samples: usize) {
            if samples == 0 {
                return;
            }
            self.pieces.push(Piece {
                k0: self.k,
                theta0: self.theta,
                w0: self.w,
                a,
            });
            let u = samples as f64 * DT;
            self.theta += self.w * u + 0.5 * a * u * u;
            self.w += a * u;
            self.k += samples;
        }

        /// Keeps the rate for `seconds` (whole samples).
        fn hold(&mut self, seconds: f64) -> &mut Self {
            self.piece(0.0, (seconds / DT).round() as usize);
            self
        }

        /// Keeps the rate for `turns` revolutions (whole samples).
        fn turn(&mut self, turns: f64) -> &mut Self {
            let samples = (turns * 360.0 / self.w.abs() / DT).round();
            self.piece(0.0, samples as usize);
            self
        }

        /// Uniform ramp to `target` at no more than `accel`, a whole number of samples long.
        fn ramp_to(&mut self, target: f64, accel: f64) -> &mut Self {
            let samples = ((target - self.w).abs() / accel / DT - 1e-9)
                .ceil()
                .max(1.0) as usize;
            let a = (target - self.w) / (samples as f64 * DT);
            self.piece(a, samples);
            self.w = target;
            self
        }

        fn rows(&self) -> usize {
            self.k + 1
        }

        fn sample(&self) -> (Vec<f64>, Vec<f64>) {
            let n = self.rows();
            let mut time = Vec::with_capacity(n);
            let mut angle = Vec::with_capacity(n);
            for (j, p) in self.pieces.iter().enumerate() {
                let end = self.pieces.get(j + 1).map_or(n, |q| q.k0);
                for k in p.k0..end {
                    let u = (k - p.k0) as f64 * DT;
                    time.push((k + 1) as f64 * DT);
                    angle.push(p.theta0 + p.w0 * u + 0.5 * p.a * u * u);
                }
            }
            if self.pieces.is_empty() {
                time.push(DT);
                angle.push(self.theta);
            }
            (time, angle)
        }

        /// The phases the kernel must find: steady pieces own their corner rows, ramps are
        /// the rows strictly between, neighbouring ramp pieces are one ramp.
        fn truth(&self) -> Vec<(PhaseKind, usize, usize)> {
            let n = self.rows();
            let last = self.pieces.len().saturating_sub(1);
            let mut out: Vec<(PhaseKind, usize, usize)> = Vec::new();
            for (j, p) in self.pieces.iter().enumerate() {
                let corner = self.pieces.get(j + 1).map_or(n - 1, |q| q.k0);
                if p.a == 0.0 {
                    let kind = if p.w0 == 0.0 {
                        PhaseKind::Rest
                    } else {
                        PhaseKind::Plateau
                    };
                    out.push((kind, p.k0, corner + 1));
                } else {
                    let start = if j == 0 { 0 } else { p.k0 + 1 };
                    let stop = if j == last { n } else { corner };
                    match out.last_mut() {
                        Some(prev) if prev.0 == PhaseKind::Ramp => prev.2 = stop,
                        _ => out.push((PhaseKind::Ramp, start, stop)),
                    }
                }
            }
            out
        }

        /// The true rate of each plateau piece, in order.
        fn plateau_rates(&self) -> Vec<f64> {
            self.pieces
                .iter()
                .filter(|p| p.a == 0.0 && p.w0 != 0.0)
                .map(|p| p.w0)
                .collect()
        }
    }

    /// The sweep of methods.md 2: 5 s rest, then per rate `runs` repetitions of +`turns`,
    /// a reversal (with a rest of `reversal_rest(run)` s, none for 0), -`turns`, 4 s rest.
    fn sweep(
        rates: &[f64],
        runs: usize,
        turns: f64,
        accel: f64,
        reversal_rest: impl Fn(usize) -> f64,
    ) -> Profile {
        let mut p = Profile::new(12.5, 0.0);
        p.hold(5.0);
        for &rate in rates {
            for run in 0..runs {
                p.ramp_to(rate, accel).turn(turns);
                let rest = reversal_rest(run);
                if rest > 0.0 {
                    p.ramp_to(0.0, accel).hold(rest);
                }
                p.ramp_to(-rate, accel).turn(turns);
                p.ramp_to(0.0, accel).hold(4.0);
            }
        }
        p
    }

    /// The oracle move of plateau rows `start..end`: direction, whole revolutions, and the
    /// row whose advance from `start` is closest to them (first of equals), by brute force.
    fn oracle_move(angle: &[f64], start: usize, end: usize, tol: f64) -> (i8, u32, usize) {
        let advance = angle[end - 1] - angle[start];
        let m = ((advance.abs() + tol) / 360.0).floor() as u32;
        let target = 360.0 * f64::from(m);
        let mut best = start;
        for r in start..end {
            let d = |x: usize| ((angle[x] - angle[start]).abs() - target).abs();
            if d(r) < d(best) {
                best = r;
            }
        }
        (if advance < 0.0 { -1 } else { 1 }, m, best)
    }

    fn exact() -> ScheduleOptions {
        ScheduleOptions {
            resolution_deg: 0.0,
            ..ScheduleOptions::default()
        }
    }

    fn kinds(s: &Schedule) -> Vec<PhaseKind> {
        s.phases.iter().map(|p| p.kind).collect()
    }

    fn rows(s: &Schedule) -> Vec<(PhaseKind, usize, usize)> {
        s.phases
            .iter()
            .map(|p| (p.kind, p.start_row, p.end_row))
            .collect()
    }

    /// Rounds to `resolution` after adding white noise of `sigma` (seeded).
    fn encoder(angle: &[f64], resolution: f64, sigma: f64, seed: u64) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let normal = Normal::new(0.0, sigma.max(1e-300)).unwrap();
        angle
            .iter()
            .map(|&a| {
                let x = if sigma > 0.0 {
                    a + normal.sample(&mut rng)
                } else {
                    a
                };
                if resolution > 0.0 {
                    (x / resolution).round() * resolution
                } else {
                    x
                }
            })
            .collect()
    }

    /// Checks every move against the oracle on the rows the kernel found, and the span's
    /// angle against its rows and `360 M` (within `slack` deg beyond one row's rotation).
    fn check_spans(s: &Schedule, time: &[f64], angle: &[f64], slack: f64) {
        for m in &s.moves {
            let p = &s.phases[m.plateau];
            let (dir, revs, r1) = oracle_move(
                angle,
                p.start_row,
                p.end_row,
                s.noise.revolution_tolerance_deg,
            );
            assert_eq!((m.direction, m.revolutions), (dir, revs), "{m:?}");
            assert_eq!(m.span_start_row, p.start_row);
            assert_eq!(m.span_end_row, r1, "{m:?}");
            assert_eq!(
                m.span_angle_deg,
                angle[m.span_end_row] - angle[m.span_start_row]
            );
            assert_eq!(m.span_time_s, time[m.span_end_row] - time[m.span_start_row]);
            // One row's rotation: the longer of the steps next to the end row (across lost
            // rows the closest row can be a long step away).
            let r1 = m.span_end_row;
            let after = time.get(r1 + 1).map_or(0.0, |t| t - time[r1]);
            let step = (time[r1] - time[r1 - 1]).max(after);
            let target = f64::from(m.direction) * 360.0 * f64::from(m.revolutions);
            assert!(
                (m.span_angle_deg - target).abs() <= m.rate_deg_s.abs() * step + slack,
                "{m:?}"
            );
        }
    }

    #[test]
    fn a_sweep_with_and_without_rest_at_reversal_gives_the_exact_schedule() {
        use PhaseKind::{Plateau as P, Ramp as U, Rest as R};
        // Run 1 reverses with a 3 s rest, run 2 through zero without one.
        let p = sweep(&[20.0, 45.0, 90.0], 2, 2.3, 20.0, |run| {
            if run == 0 { 3.0 } else { 0.0 }
        });
        let (time, angle) = p.sample();
        let s = detect_schedule(&time, &angle, &exact()).unwrap();
        assert_eq!(rows(&s), p.truth());
        let one_rate = [U, P, U, R, U, P, U, R, U, P, U, P, U, R];
        let mut expected = vec![R];
        for _ in 0..3 {
            expected.extend(one_rate);
        }
        assert_eq!(kinds(&s), expected);
        // Phase times tile the record at the corners.
        assert_eq!(s.phases[0].start_time, time[0]);
        for w in s.phases.windows(2) {
            assert_eq!(w[0].end_time, w[1].start_time);
        }
        assert_eq!(s.phases.last().unwrap().end_time, time[time.len() - 1]);
        assert_eq!(s.moves.len(), 12);
        for (i, m) in s.moves.iter().enumerate() {
            assert_eq!(m.direction, if i % 2 == 0 { 1 } else { -1 });
            assert_eq!(m.revolutions, 2);
            assert_eq!(m.lost_rows_in_span, 0);
        }
        check_spans(&s, &time, &angle, 0.0);
        let got: Vec<(usize, usize, u32)> =
            s.pairs.iter().map(|q| (q.plus, q.minus, q.run)).collect();
        let want: Vec<(usize, usize, u32)> = (0..6)
            .map(|i| (2 * i, 2 * i + 1, 1 + (i % 2) as u32))
            .collect();
        assert_eq!(got, want);
        for (q, rate) in s.pairs.iter().zip([20.0, 20.0, 45.0, 45.0, 90.0, 90.0]) {
            assert!((q.rate_deg_s / rate - 1.0).abs() < 1e-9);
        }
        assert!(s.unpaired.is_empty());
        assert!(s.warnings.is_empty(), "{:?}", s.warnings);
        assert!(s.has_rest);
    }

    #[test]
    fn plateau_rates_are_exact_without_encoder_rounding() {
        let mut p = Profile::new(123_456.789, 0.0);
        p.hold(3.0)
            .ramp_to(5.0, 10.0)
            .turn(1.2)
            .ramp_to(-37.5, 25.0)
            .turn(2.4)
            .ramp_to(90.0, 30.0)
            .turn(3.3)
            .ramp_to(0.0, 30.0)
            .hold(3.0);
        let (time, angle) = p.sample();
        let s = detect_schedule(&time, &angle, &exact()).unwrap();
        assert_eq!(rows(&s), p.truth());
        let truth = p.plateau_rates();
        assert_eq!(s.moves.len(), truth.len());
        for (m, rate) in s.moves.iter().zip(truth) {
            assert!(
                (m.rate_deg_s / rate - 1.0).abs() < 1e-9,
                "{} vs {rate}",
                m.rate_deg_s
            );
        }
        for r in s.phases.iter().filter(|q| q.kind == PhaseKind::Rest) {
            assert!(r.rate_deg_s.abs() < 1e-9, "{r:?}");
        }
    }

    #[test]
    fn unequal_revolutions_at_one_rate_are_not_paired() {
        let mut p = Profile::new(0.0, 0.0);
        p.hold(2.0).ramp_to(30.0, 20.0).turn(3.4).ramp_to(0.0, 20.0);
        p.hold(2.0)
            .ramp_to(-30.0, 20.0)
            .turn(2.4)
            .ramp_to(0.0, 20.0);
        p.hold(2.0)
            .ramp_to(30.0, 20.0)
            .turn(1.5)
            .ramp_to(-30.0, 20.0);
        p.turn(1.5).ramp_to(0.0, 20.0).hold(2.0);
        let (time, angle) = p.sample();
        let s = detect_schedule(&time, &angle, &exact()).unwrap();
        let revs: Vec<u32> = s.moves.iter().map(|m| m.revolutions).collect();
        assert_eq!(revs, [3, 2, 1, 1]);
        assert_eq!(s.unpaired, [0, 1]);
        assert_eq!(s.pairs.len(), 1);
        assert_eq!(
            (s.pairs[0].plus, s.pairs[0].minus, s.pairs[0].run),
            (2, 3, 1)
        );
        assert_eq!(s.warnings.len(), 1, "{:?}", s.warnings);
        let w = &s.warnings[0];
        for m in &s.moves[..2] {
            let ph = &s.phases[m.plateau];
            let named = format!("{:.3}..{:.3} s", ph.start_time, ph.end_time);
            assert!(w.contains(&named), "{w} lacks {named}");
        }
        assert!(w.contains("3 whole revolutions") && w.contains("2 whole revolutions"));
        assert!(w.contains("unequal"));
    }

    #[test]
    fn a_lone_move_is_unpaired_with_a_warning_naming_its_times() {
        let mut p = Profile::new(0.0, 0.0);
        p.hold(2.0)
            .ramp_to(45.0, 20.0)
            .turn(2.5)
            .ramp_to(-45.0, 20.0)
            .turn(2.5);
        // A lone +60, then +20 (same direction: no partner for the +60) and its -20.
        p.ramp_to(0.0, 20.0).hold(2.0).ramp_to(60.0, 20.0).turn(2.2);
        p.ramp_to(20.0, 20.0)
            .turn(1.2)
            .ramp_to(-20.0, 20.0)
            .turn(1.2);
        // And a lone move at the end of the record.
        p.ramp_to(0.0, 20.0)
            .hold(2.0)
            .ramp_to(-90.0, 30.0)
            .turn(1.5);
        let (time, angle) = p.sample();
        let s = detect_schedule(&time, &angle, &exact()).unwrap();
        assert_eq!(s.moves.len(), 6);
        assert_eq!(s.unpaired, [2, 5]);
        let got: Vec<(usize, usize, u32)> =
            s.pairs.iter().map(|q| (q.plus, q.minus, q.run)).collect();
        assert_eq!(got, [(0, 1, 1), (3, 4, 1)]);
        assert_eq!(s.warnings.len(), 2, "{:?}", s.warnings);
        for (w, &i) in s.warnings.iter().zip(&s.unpaired) {
            let ph = &s.phases[s.moves[i].plateau];
            let named = format!("{:.3}..{:.3} s", ph.start_time, ph.end_time);
            assert!(w.contains(&named) && w.contains("no partner"), "{w}");
        }
        // The last plateau runs to the record's end.
        assert_eq!(s.phases.last().unwrap().kind, PhaseKind::Plateau);
        assert_eq!(s.phases.last().unwrap().end_row, time.len());
    }

    #[test]
    fn a_record_without_rest_is_flagged() {
        let mut p = Profile::new(10.0, 30.0);
        p.turn(2.5).ramp_to(-30.0, 20.0).turn(2.5);
        p.ramp_to(30.0, 20.0)
            .turn(2.5)
            .ramp_to(-30.0, 20.0)
            .turn(2.5);
        let (time, angle) = p.sample();
        let s = detect_schedule(&time, &angle, &exact()).unwrap();
        assert_eq!(rows(&s), p.truth());
        assert!(!s.has_rest);
        assert_eq!(s.warnings.len(), 1);
        assert!(s.warnings[0].contains("without rest"), "{:?}", s.warnings);
        let got: Vec<(usize, usize, u32)> =
            s.pairs.iter().map(|q| (q.plus, q.minus, q.run)).collect();
        assert_eq!(got, [(0, 1, 1), (2, 3, 2)]);
        check_spans(&s, &time, &angle, 0.0);
    }

    #[test]
    fn lost_rows_do_not_break_the_detection() {
        let p = sweep(&[30.0, 75.0], 2, 2.4, 15.0, |run| {
            if run == 0 { 2.0 } else { 0.0 }
        });
        let (time, angle) = p.sample();
        let truth = p.truth();
        let first_plateau = truth
            .iter()
            .find(|t| t.0 == PhaseKind::Plateau)
            .copied()
            .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mid = first_plateau.1.midpoint(first_plateau.2);
        let corner = first_plateau.2 - 1;
        let lost = |k: usize, r: f64| {
            (mid..mid + 100).contains(&k) || (corner - 2..=corner + 2).contains(&k) || r < 0.01
        };
        let kept: Vec<usize> = (0..time.len())
            .filter(|&k| !lost(k, rng.random::<f64>()))
            .collect();
        let t: Vec<f64> = kept.iter().map(|&k| time[k]).collect();
        let a: Vec<f64> = kept.iter().map(|&k| angle[k]).collect();
        let s = detect_schedule(&t, &a, &exact()).unwrap();
        let want: Vec<PhaseKind> = truth.iter().map(|x| x.0).collect();
        assert_eq!(kinds(&s), want);
        for (ph, tr) in s.phases.iter().zip(&truth) {
            // In original rows; a lost corner moves the boundary to a row next to it.
            let start = kept[ph.start_row] as i64;
            assert!((start - tr.1 as i64).abs() <= 3, "{ph:?} vs {tr:?}");
        }
        assert!((s.noise.nominal_step_s - DT).abs() < 1e-12);
        check_spans(&s, &t, &a, 0.0);
        for m in &s.moves {
            let (o0, o1) = (kept[m.span_start_row], kept[m.span_end_row]);
            assert_eq!(
                m.lost_rows_in_span,
                (o1 - o0) - (m.span_end_row - m.span_start_row)
            );
            assert_eq!(m.revolutions, 2);
        }
        let got: Vec<(usize, usize, u32)> =
            s.pairs.iter().map(|q| (q.plus, q.minus, q.run)).collect();
        assert_eq!(got, [(0, 1, 1), (2, 3, 2), (4, 5, 1), (6, 7, 2)]);
        let with_loss = s.moves.iter().filter(|m| m.lost_rows_in_span > 0).count();
        assert!(with_loss == s.moves.len());
        assert_eq!(s.warnings.len(), with_loss, "{:?}", s.warnings);
        assert!(s.warnings.iter().all(|w| w.contains("lost")));
    }

    #[test]
    fn encoder_rounding_and_noise_keep_the_exact_structure() {
        let p = sweep(&[20.0, 45.0, 90.0], 2, 2.3, 20.0, |run| {
            if run == 0 { 3.0 } else { 0.0 }
        });
        let (time, clean) = p.sample();
        let truth = p.truth();
        for (sigma, seed, max_off) in [(0.0, 1, 1), (1e-4, 2, 3), (1e-4, 3, 3)] {
            let angle = encoder(&clean, 1e-4, sigma, seed);
            let opts = ScheduleOptions {
                noise_deg: sigma,
                ..ScheduleOptions::default()
            };
            let s = detect_schedule(&time, &angle, &opts).unwrap();
            let want: Vec<PhaseKind> = truth.iter().map(|x| x.0).collect();
            assert_eq!(kinds(&s), want, "noise {sigma}");
            for (ph, tr) in s.phases.iter().zip(&truth) {
                let off = (ph.start_row as i64 - tr.1 as i64).abs();
                assert!(off <= max_off, "noise {sigma}: {ph:?} vs {tr:?}");
            }
            for (m, rate) in s.moves.iter().zip(p.plateau_rates()) {
                assert!((m.rate_deg_s / rate - 1.0).abs() < 1e-5, "{m:?}");
                assert_eq!(m.revolutions, 2);
            }
            check_spans(&s, &time, &angle, 1e-4 + 10.0 * sigma);
            let got: Vec<(usize, usize, u32)> =
                s.pairs.iter().map(|q| (q.plus, q.minus, q.run)).collect();
            let want: Vec<(usize, usize, u32)> = (0..6)
                .map(|i| (2 * i, 2 * i + 1, 1 + (i % 2) as u32))
                .collect();
            assert_eq!(got, want, "noise {sigma}");
            assert!(s.warnings.is_empty(), "{:?}", s.warnings);
        }
    }

    #[test]
    fn underestimated_encoder_noise_is_measured_at_rest() {
        let p = sweep(&[10.0, 60.0], 1, 1.4, 20.0, |_| 2.0);
        let (time, clean) = p.sample();
        let angle = encoder(&clean, 1e-4, 3e-4, 5);
        let s = detect_schedule(&time, &angle, &ScheduleOptions::default()).unwrap();
        let want: Vec<PhaseKind> = p.truth().iter().map(|x| x.0).collect();
        assert_eq!(kinds(&s), want);
        let measured = s.noise.measured_angle_sigma_deg.unwrap();
        assert!((measured / 3e-4 - 1.0).abs() < 0.2, "{measured}");
        assert_eq!(s.noise.angle_sigma_deg, measured);
        assert_eq!(s.warnings.len(), 1, "{:?}", s.warnings);
        assert!(s.warnings[0].contains("measured at rest"));
        assert_eq!(s.pairs.len(), 2);
    }

    #[test]
    fn random_trapezoidal_schedules_recover_every_move() {
        const RATES: [f64; 12] = [
            5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0,
        ];
        let mut rng = ChaCha8Rng::seed_from_u64(20_240_601);
        for trial in 0..16 {
            // A rest of 0 s, or one long enough to resolve (more than 2 W).
            let rest = |rng: &mut ChaCha8Rng| {
                if rng.random::<f64>() < 0.3 {
                    0.0
                } else {
                    rng.random_range(1.0..10.0)
                }
            };
            let mut p = Profile::new(rng.random_range(-720.0..720.0), 0.0);
            p.hold(rest(&mut rng));
            let pairs = rng.random_range(2..=4);
            let mut expected: Vec<(i8, u32)> = Vec::new();
            let mut rates = Vec::new();
            for _ in 0..pairs {
                let rate = RATES[rng.random_range(0..RATES.len())];
                let m = rng.random_range(1..=20_u32);
                let first: f64 = if rng.random::<bool>() { 1.0 } else { -1.0 };
                if p.w == first * rate {
                    // Already turning this way at this rate: without a stop it is one move.
                    p.ramp_to(0.0, 20.0).hold(1.0);
                }
                for (j, dir) in [first, -first].into_iter().enumerate() {
                    p.ramp_to(dir * rate, rng.random_range(10.0..30.0));
                    p.turn(f64::from(m) + rng.random_range(0.05..0.95));
                    expected.push((dir as i8, m));
                    let r = rest(&mut rng);
                    if r > 0.0 || j == 1 && rng.random::<bool>() {
                        p.ramp_to(0.0, rng.random_range(10.0..30.0))
                            .hold(r.max(1.0));
                    }
                }
                rates.push(rate);
            }
            let (time, clean) = p.sample();
            let noisy = trial % 4 == 3;
            let (angle, opts, slack) = if noisy {
                let opts = ScheduleOptions {
                    noise_deg: 1e-4,
                    ..ScheduleOptions::default()
                };
                (encoder(&clean, 1e-4, 1e-4, trial), opts, 1.1e-3)
            } else {
                (clean.clone(), exact(), 0.0)
            };
            let s = detect_schedule(&time, &angle, &opts).unwrap();
            let got: Vec<(i8, u32)> = s
                .moves
                .iter()
                .map(|m| (m.direction, m.revolutions))
                .collect();
            assert_eq!(got, expected, "trial {trial}");
            check_spans(&s, &time, &angle, slack);
            let truth: Vec<(PhaseKind, usize, usize)> = p
                .truth()
                .into_iter()
                .filter(|t| t.0 == PhaseKind::Plateau)
                .collect();
            for (m, t) in s.moves.iter().zip(&truth) {
                let ph = &s.phases[m.plateau];
                if noisy {
                    assert!(
                        (ph.start_row as i64 - t.1 as i64).abs() <= 3,
                        "trial {trial}"
                    );
                    assert!((ph.end_row as i64 - t.2 as i64).abs() <= 3, "trial {trial}");
                } else {
                    assert_eq!((ph.start_row, ph.end_row), (t.1, t.2), "trial {trial}");
                }
            }
            // Pairs in order; runs count the earlier pairs at the same rate.
            assert_eq!(s.pairs.len(), pairs, "trial {trial}");
            assert!(s.unpaired.is_empty(), "trial {trial}: {:?}", s.warnings);
            for (i, q) in s.pairs.iter().enumerate() {
                assert_eq!(
                    (q.plus.min(q.minus), q.plus.max(q.minus)),
                    (2 * i, 2 * i + 1)
                );
                assert!(s.moves[q.plus].direction > 0 && s.moves[q.minus].direction < 0);
                let before = rates[..i].iter().filter(|&&r| r == rates[i]).count();
                assert_eq!(q.run as usize, before + 1, "trial {trial}");
                assert!((q.rate_deg_s / rates[i] - 1.0).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn an_encoder_glitch_does_not_split_a_plateau_or_a_rest() {
        let p = sweep(&[20.0], 1, 2.3, 20.0, |_| 5.0);
        let (time, clean) = p.sample();
        let truth = p.truth();
        let mut angle = encoder(&clean, 1e-4, 0.0, 0);
        // 0.01 deg for three rows (100 counts: `Delta` = 0.1 deg/s, thirty times the
        // tolerance) in the middle of the first plateau and of the rest at the reversal, and
        // for one row in the second plateau.
        let middle = |i: usize| truth[i].1.midpoint(truth[i].2);
        assert_eq!(
            [truth[2].0, truth[4].0, truth[6].0],
            [PhaseKind::Plateau, PhaseKind::Rest, PhaseKind::Plateau]
        );
        for (row, rows, size) in [
            (middle(2), 3, 0.01),
            (middle(4), 3, -0.01),
            (middle(6), 1, 0.01),
        ] {
            for a in &mut angle[row..row + rows] {
                *a += size;
            }
        }
        let s = detect_schedule(&time, &angle, &ScheduleOptions::default()).unwrap();
        let want: Vec<PhaseKind> = truth.iter().map(|x| x.0).collect();
        assert_eq!(kinds(&s), want);
        for (ph, tr) in s.phases.iter().zip(&truth) {
            assert!(
                (ph.start_row as i64 - tr.1 as i64).abs() <= 1,
                "{ph:?} vs {tr:?}"
            );
        }
        assert_eq!(s.pairs.len(), 1);
        assert!(s.warnings.is_empty(), "{:?}", s.warnings);
    }

    #[test]
    fn the_rest_floor_separates_a_creep_from_a_slow_plateau() {
        use PhaseKind::{Plateau as P, Ramp as U, Rest as R};
        // 0.04 deg/s is within the 0.05 deg/s floor: rest; 0.07 deg/s is a plateau (without
        // a whole revolution).
        let mut p = Profile::new(0.0, 0.0);
        p.hold(3.0)
            .ramp_to(0.04, 1.0)
            .hold(5.0)
            .ramp_to(0.07, 1.0)
            .hold(5.0);
        p.ramp_to(0.0, 1.0).hold(3.0);
        let (time, clean) = p.sample();
        let angle = encoder(&clean, 1e-4, 0.0, 0);
        let s = detect_schedule(&time, &angle, &ScheduleOptions::default()).unwrap();
        assert_eq!(kinds(&s), [R, U, R, U, P, U, R]);
        assert!((s.phases[2].rate_deg_s - 0.04).abs() < 1e-3);
        assert!((s.phases[4].rate_deg_s - 0.07).abs() < 1e-3);
        assert_eq!(s.moves.len(), 1);
        assert_eq!(s.moves[0].revolutions, 0);
        assert_eq!(s.unpaired, [0]);
    }

    #[test]
    fn opposite_moves_pair_only_within_the_rate_tolerance() {
        let mut p = Profile::new(0.0, 0.0);
        p.hold(2.0);
        // Rates 6.7e-4 apart (paired), then 2e-3 apart (not), then 50 deg/s, then 30 again.
        for (plus, minus) in [(30.0, 30.02), (30.0, 30.06), (50.0, 50.0), (30.0, 30.0)] {
            p.ramp_to(plus, 20.0)
                .turn(2.3)
                .ramp_to(-minus, 20.0)
                .turn(2.3);
            p.ramp_to(0.0, 20.0).hold(2.0);
        }
        let (time, angle) = p.sample();
        let s = detect_schedule(&time, &angle, &exact()).unwrap();
        assert_eq!(s.moves.len(), 8);
        let got: Vec<(usize, usize, u32)> =
            s.pairs.iter().map(|q| (q.plus, q.minus, q.run)).collect();
        assert_eq!(got, [(0, 1, 1), (4, 5, 1), (6, 7, 2)]);
        assert_eq!(s.unpaired, [2, 3]);
        assert_eq!(s.warnings.len(), 2, "{:?}", s.warnings);
        assert!((s.pairs[0].rate_deg_s - 30.01).abs() < 1e-9);
    }

    #[test]
    fn a_move_without_a_whole_revolution_is_unpaired() {
        let mut p = Profile::new(0.0, 0.0);
        p.hold(2.0)
            .ramp_to(30.0, 20.0)
            .turn(0.6)
            .ramp_to(-30.0, 20.0)
            .turn(0.6);
        p.ramp_to(0.0, 20.0).hold(2.0);
        let (time, angle) = p.sample();
        let s = detect_schedule(&time, &angle, &exact()).unwrap();
        assert_eq!(s.moves.len(), 2);
        assert!(s.moves.iter().all(|m| m.revolutions == 0));
        assert!(s.moves.iter().all(|m| m.span_end_row == m.span_start_row));
        assert_eq!(s.unpaired, [0, 1]);
        assert!(s.pairs.is_empty());
        assert_eq!(s.warnings.len(), 2);
        assert!(s.warnings.iter().all(|w| w.contains("no whole revolution")));
    }

    #[test]
    fn records_without_moves_or_rest() {
        // All rest.
        let mut p = Profile::new(3.0, 0.0);
        p.hold(10.0);
        let (time, angle) = p.sample();
        let s = detect_schedule(&time, &angle, &exact()).unwrap();
        assert_eq!(rows(&s), [(PhaseKind::Rest, 0, time.len())]);
        assert!(s.moves.is_empty() && s.warnings.is_empty() && s.has_rest);
        // A single long ramp.
        let mut p = Profile::new(0.0, 0.0);
        p.ramp_to(60.0, 10.0);
        let (time, angle) = p.sample();
        let s = detect_schedule(&time, &angle, &exact()).unwrap();
        assert_eq!(rows(&s), [(PhaseKind::Ramp, 0, time.len())]);
        assert!(!s.has_rest);
        assert!((s.phases[0].rate_deg_s - 30.0).abs() < 0.1);
        // At speed throughout: one plateau, one lone move.
        let mut p = Profile::new(0.0, -50.0);
        p.turn(3.2);
        let (time, angle) = p.sample();
        let s = detect_schedule(&time, &angle, &exact()).unwrap();
        assert_eq!(rows(&s), [(PhaseKind::Plateau, 0, time.len())]);
        assert_eq!((s.moves[0].direction, s.moves[0].revolutions), (-1, 3));
        assert_eq!(s.unpaired, [0]);
        assert_eq!(s.warnings.len(), 2, "{:?}", s.warnings);
        // A plateau shorter than the minimum is part of the ramp.
        let mut p = Profile::new(0.0, 0.0);
        p.hold(2.0)
            .ramp_to(40.0, 20.0)
            .hold(1.0)
            .ramp_to(0.0, 20.0)
            .hold(2.0);
        let (time, angle) = p.sample();
        let s = detect_schedule(&time, &angle, &exact()).unwrap();
        assert_eq!(
            kinds(&s),
            [PhaseKind::Rest, PhaseKind::Ramp, PhaseKind::Rest]
        );
        assert!(s.moves.is_empty());
        // Pure noise at rest.
        let time: Vec<f64> = (0..4000).map(|k| f64::from(k) * DT).collect();
        let angle = encoder(&vec![0.0; 4000], 1e-4, 1e-4, 9);
        let opts = ScheduleOptions {
            noise_deg: 1e-4,
            ..ScheduleOptions::default()
        };
        let s = detect_schedule(&time, &angle, &opts).unwrap();
        assert_eq!(kinds(&s), [PhaseKind::Rest]);
    }

    #[test]
    fn bad_input_gives_errors_not_panics() {
        let o = ScheduleOptions::default();
        assert_eq!(detect_schedule(&[], &[], &o), Err(ScheduleError::Empty));
        assert_eq!(
            detect_schedule(&[0.0, 1.0], &[0.0], &o),
            Err(ScheduleError::LengthMismatch { time: 2, angle: 1 })
        );
        let time: Vec<f64> = (0..1000).map(|k| f64::from(k) * DT).collect();
        let angle = vec![0.0; 1000];
        let mut bad = angle.clone();
        bad[17] = f64::NAN;
        assert_eq!(
            detect_schedule(&time, &bad, &o),
            Err(ScheduleError::NonFinite {
                column: "angle",
                row: 17
            })
        );
        let mut bad_t = time.clone();
        bad_t[3] = f64::INFINITY;
        assert_eq!(
            detect_schedule(&bad_t, &angle, &o),
            Err(ScheduleError::NonFinite {
                column: "time",
                row: 3
            })
        );
        let mut same = time.clone();
        same[500] = same[499];
        let err = detect_schedule(&same, &angle, &o).unwrap_err();
        assert!(matches!(err, ScheduleError::NotIncreasing { row: 500, .. }));
        assert!(err.to_string().contains("row 500"));
        let mut back = time.clone();
        back[900] -= 1.0;
        assert!(matches!(
            detect_schedule(&back, &angle, &o),
            Err(ScheduleError::NotIncreasing { row: 900, .. })
        ));
        assert!(matches!(
            detect_schedule(&[1.0], &[5.0], &o),
            Err(ScheduleError::TooShort { .. })
        ));
        assert!(matches!(
            detect_schedule(&time[..60], &angle[..60], &o),
            Err(ScheduleError::TooShort { .. })
        ));
        for opts in [
            ScheduleOptions { window_s: 0.0, ..o },
            ScheduleOptions {
                sigmas: f64::NAN,
                ..o
            },
            ScheduleOptions {
                pair_rel_tol: -1e-3,
                ..o
            },
            ScheduleOptions {
                noise_deg: f64::INFINITY,
                ..o
            },
        ] {
            assert!(matches!(
                detect_schedule(&time, &angle, &opts),
                Err(ScheduleError::InvalidOption { .. })
            ));
        }
        // Odd but valid records: a few rows, huge steps, a jump.
        for (t, a) in [
            (vec![0.0, 1.0, 2.0], vec![0.0, 0.0, 0.0]),
            (vec![0.0, 100.0, 200.0, 300.0], vec![0.0, 1e9, -1e9, 0.0]),
            (
                (0..200).map(|k| f64::from(k) * 0.01).collect(),
                (0..200).map(|k| if k < 100 { 0.0 } else { 1e6 }).collect(),
            ),
        ] {
            let _ = detect_schedule(&t, &a, &o);
        }
    }

    /// The 6-h sweep of methods.md 2 (12 rates, 5 runs, M = 10) at 200 Hz, 4.3 M rows:
    /// `cargo test --release -p sagnac-stages --lib schedule -- --ignored --nocapture`.
    #[test]
    #[ignore = "timing on 4.3 M rows; run in release"]
    fn six_hour_sweep_timing() {
        let rates = [
            5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0,
        ];
        let p = sweep(
            &rates,
            5,
            10.2,
            30.0,
            |run| if run % 2 == 0 { 2.0 } else { 0.0 },
        );
        let (time, clean) = p.sample();
        let angle = encoder(&clean, 1e-4, 0.0, 1);
        let start = std::time::Instant::now();
        let s = detect_schedule(&time, &angle, &ScheduleOptions::default()).unwrap();
        let elapsed = start.elapsed();
        println!(
            "{} rows ({:.2} h): {} phases, {} pairs in {:.1} ms",
            time.len(),
            time[time.len() - 1] / 3600.0,
            s.phases.len(),
            s.pairs.len(),
            elapsed.as_secs_f64() * 1e3
        );
        assert_eq!(s.pairs.len(), 60);
        assert!(s.unpaired.is_empty());
        for (i, q) in s.pairs.iter().enumerate() {
            assert_eq!(q.run as usize, i % 5 + 1);
        }
    }
}
