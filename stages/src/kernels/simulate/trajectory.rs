//! Turntable axis profiles: rest, then trapezoidal rate segments whose breakpoints fall on
//! sample boundaries (methods.md sections 1.5 and 9). Every piece has a constant
//! acceleration, so the angle is piecewise quadratic and the kernel integrates it exactly.

use serde::{Deserialize, Serialize};

use super::geometry::DEG;

/// One entry of a rate schedule: ramp (mean acceleration at most `max_accel_deg_s2`, a whole
/// number of samples long, shaped by [`RampShape`]) from the previous rate to `rate_deg_s`,
/// then hold it for `duration_s` (rounded to whole samples; the ramp is not part of
/// `duration_s`). After the last segment the axis keeps its rate to the end of the record, so
/// the last `duration_s` only matters for later segments (0 is fine). A segment of rate 0 is
/// a pause, a negative rate a reversal.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Segment {
    pub rate_deg_s: f64,
    pub duration_s: f64,
}

/// One polynomial piece of an axis angle: `angle(t) = angle0 + rate0 u + accel u^2 / 2`,
/// `u = t - t_start`, valid on `[t_start, t_end)`. The last piece also holds beyond `t_end`.
/// Before the record (`t < 0`) the axis keeps the first piece's `rate0_deg_s` without
/// acceleration: at rest when the record starts at rest or with a ramp, at constant rate when
/// it starts at speed (`rest_s = 0`, `spin_up_s = 0`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ProfilePiece {
    /// Sample index of the piece start (`t_start = start_row / fs`).
    pub start_row: u64,
    pub t_start_s: f64,
    pub t_end_s: f64,
    pub angle0_deg: f64,
    pub rate0_deg_s: f64,
    pub accel_deg_s2: f64,
}

/// Internal SI piece.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Piece {
    pub k0: u64,
    pub t0: f64,
    pub th0: f64,
    pub w0: f64,
    pub a: f64,
}

/// How a ramp changes the rate between two schedule rates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RampShape {
    /// Constant acceleration over the whole ramp.
    #[default]
    Uniform,
    /// Jerk-limited: the acceleration rises linearly over the first third of the ramp, holds
    /// its peak over the middle third and falls linearly over the last third (peak 1.5 times
    /// the uniform ramp's acceleration, same duration, same end rate). The linear rise and
    /// fall are staircases of at most [`STAIR_STEPS`] constant-acceleration pieces on sample
    /// boundaries, each at the mean of the linear acceleration over its samples, so the rate
    /// gained on each third is exactly that of the linear edge. Ramps shorter than 3 samples
    /// are uniform.
    Trapezoidal,
}

/// Constant-acceleration steps per rising or falling edge of a trapezoidal ramp (fewer when
/// the edge is shorter than this many samples). Ten steps keep the acceleration within 5 % of
/// the peak of the linear edge while keeping the profile a few dozen pieces long.
pub const STAIR_STEPS: u64 = 10;

/// How an axis ramps between schedule rates.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RampSpec {
    /// Mean acceleration of a ramp, deg/s^2: its duration is the rate change over this,
    /// rounded up to whole samples.
    pub max_accel_deg_s2: f64,
    pub shape: RampShape,
    /// Duration of the first ramp (from rest), s, rounded to whole samples; `None` = from
    /// `max_accel_deg_s2`. 0 is a rate step (with no rest: at speed from before the record).
    pub first_ramp_s: Option<f64>,
}

#[derive(Debug, Clone)]
pub(crate) struct Profile {
    pub pieces: Vec<Piece>,
    /// True when the axis never moves.
    pub is_static: bool,
    /// Sample index at which the schedule's last hold ends (the last rate holds beyond it).
    pub end_row: u64,
}

impl Profile {
    /// Builds the profile: `rest_s` at rest at `start_deg`, then `segments`.
    pub fn build(
        start_deg: f64,
        rest_s: f64,
        segments: &[Segment],
        ramp: &RampSpec,
        fs: f64,
    ) -> Self {
        let dt = 1.0 / fs;
        let a_max = ramp.max_accel_deg_s2 * DEG;
        let mut pieces: Vec<Piece> = Vec::new();
        let mut k: u64 = 0;
        let mut th = start_deg * DEG;
        let mut w = 0.0;
        push_piece(&mut pieces, dt, 0, th, 0.0, 0.0);
        k += (rest_s * fs).round() as u64;
        let mut first_ramp = ramp.first_ramp_s;
        for seg in segments {
            let target = seg.rate_deg_s * DEG;
            let dw = target - w;
            if dw != 0.0 {
                // The first ramp starts from rest: every earlier segment had rate 0.
                let n = match first_ramp.take() {
                    Some(s) => (s * fs).round() as u64,
                    None => ((dw.abs() / a_max * fs) - 1e-9).ceil().max(1.0) as u64,
                };
                th = push_ramp(&mut pieces, dt, k, th, w, target, n, ramp.shape);
                w = target;
                k += n;
            }
            push_piece(&mut pieces, dt, k, th, w, 0.0);
            let hold = (seg.duration_s * fs).round().max(0.0) as u64;
            th += w * hold as f64 * dt;
            k += hold;
        }
        let is_static = pieces.iter().all(|p| p.w0 == 0.0 && p.a == 0.0);
        Self {
            pieces,
            is_static,
            end_row: k,
        }
    }

    /// Index of the piece holding sample interval `(row, row + 1]` in units of `dt`.
    pub fn piece_for_row(&self, row: u64, hint: usize) -> usize {
        let mut i = hint.min(self.pieces.len() - 1);
        while i + 1 < self.pieces.len() && self.pieces[i + 1].k0 <= row {
            i += 1;
        }
        while i > 0 && self.pieces[i].k0 > row {
            i -= 1;
        }
        i
    }

    /// Index of the piece holding time `t`.
    pub fn piece_for_time(&self, t: f64, hint: usize) -> usize {
        let mut i = hint.min(self.pieces.len() - 1);
        while i + 1 < self.pieces.len() && self.pieces[i + 1].t0 <= t {
            i += 1;
        }
        while i > 0 && self.pieces[i].t0 > t {
            i -= 1;
        }
        i
    }

    /// Angle (rad) and rate (rad/s) at local time `u` of piece `i`.
    #[inline]
    pub fn eval_local(&self, i: usize, u: f64) -> (f64, f64) {
        let p = &self.pieces[i];
        if i == 0 && u < 0.0 {
            // Before the record the axis keeps the first piece's start rate: 0 (at rest) unless
            // the record starts at speed.
            return (p.th0 + p.w0 * u, p.w0);
        }
        (p.th0 + u * (p.w0 + 0.5 * p.a * u), p.w0 + p.a * u)
    }

    /// Angle (rad) and rate (rad/s) at absolute time `t`.
    pub fn eval(&self, t: f64, hint: usize) -> (f64, f64) {
        let i = self.piece_for_time(t, hint);
        self.eval_local(i, t - self.pieces[i].t0)
    }

    pub fn truth(&self, fs: f64, t_end: f64) -> Vec<ProfilePiece> {
        let n = self.pieces.len();
        (0..n)
            .map(|i| {
                let p = &self.pieces[i];
                ProfilePiece {
                    start_row: p.k0,
                    t_start_s: p.t0,
                    t_end_s: if i + 1 < n {
                        self.pieces[i + 1].k0 as f64 / fs
                    } else {
                        t_end.max(p.t0)
                    },
                    angle0_deg: p.th0 / DEG,
                    rate0_deg_s: p.w0 / DEG,
                    accel_deg_s2: p.a / DEG,
                }
            })
            .collect()
    }
}

/// Length of a schedule, s: `rest_s`, then every segment's ramp and hold, at `fs` with the
/// ramps of `max_accel_deg_s2` (uniform and trapezoidal ramps last the same).
pub fn schedule_length_s(rest_s: f64, segments: &[Segment], max_accel_deg_s2: f64, fs: f64) -> f64 {
    let ramp = RampSpec {
        max_accel_deg_s2,
        shape: RampShape::Uniform,
        first_ramp_s: None,
    };
    Profile::build(0.0, rest_s, segments, &ramp, fs).end_row as f64 / fs
}

/// Appends a constant-acceleration piece starting at sample `k0`; a piece at the same sample
/// as the last one replaces it (a zero-length rest or hold).
fn push_piece(pieces: &mut Vec<Piece>, dt: f64, k0: u64, th0: f64, w0: f64, a: f64) {
    let piece = Piece {
        k0,
        t0: k0 as f64 * dt,
        th0,
        w0,
        a,
    };
    match pieces.last_mut() {
        Some(last) if last.k0 == k0 => *last = piece,
        _ => pieces.push(piece),
    }
}

/// Appends the pieces of an `n`-sample ramp from rate `w` to `target` (rad/s) starting at
/// sample `k` and angle `th`; returns the angle at its end. `n = 0` is a rate step (no piece).
#[allow(clippy::too_many_arguments)]
fn push_ramp(
    pieces: &mut Vec<Piece>,
    dt: f64,
    k: u64,
    th: f64,
    w: f64,
    target: f64,
    n: u64,
    shape: RampShape,
) -> f64 {
    if n == 0 {
        return th;
    }
    let dw = target - w;
    if shape == RampShape::Uniform || n < 3 {
        let tr = n as f64 * dt;
        let a = dw / tr;
        push_piece(pieces, dt, k, th, w, a);
        // Same association as the hold: th += (increment).
        return th + (w * tr + 0.5 * a * tr * tr);
    }
    let steps = trapezoid_steps(n);
    // Rate gained: A dt (n1 / 2 + n2 + n1 / 2) with the edge steps at the mean of the linear
    // edge (see `trapezoid_steps`), hence the peak acceleration A.
    let n1 = (n as f64 / 3.0).round() as u64;
    let peak = dw / ((n - n1) as f64 * dt);
    let (mut k, mut th, mut w) = (k, th, w);
    let last = steps.len() - 1;
    for (i, &(len, frac)) in steps.iter().enumerate() {
        let tr = len as f64 * dt;
        // The last step lands on the target rate exactly (to rounding of one division).
        let a = if i == last {
            (target - w) / tr
        } else {
            peak * frac
        };
        push_piece(pieces, dt, k, th, w, a);
        th += w * tr + 0.5 * a * tr * tr;
        w += a * tr;
        k += len;
    }
    th
}

/// Steps `(samples, acceleration / peak)` of an `n`-sample trapezoidal ramp (`n >= 3`):
/// edges of `n1 = round(n / 3)` samples, a hold of `n - 2 n1`. An edge is cut at the sample
/// boundaries `b_i = round(i n1 / m)`, `m = min(n1, STAIR_STEPS)`, and each step takes the
/// mean of the linear edge over it, `(b_i + b_(i+1)) / (2 n1)` rising, one minus that falling,
/// so an edge gains `peak * n1 / 2` samples' worth of rate whatever the staircase.
pub(crate) fn trapezoid_steps(n: u64) -> Vec<(u64, f64)> {
    let n1 = (n as f64 / 3.0).round() as u64;
    let n2 = n - 2 * n1;
    let m = n1.min(STAIR_STEPS);
    let bounds: Vec<u64> = (0..=m).map(|i| (2 * i * n1 + m) / (2 * m)).collect();
    let mean = |i: usize| (bounds[i] + bounds[i + 1]) as f64 / (2 * n1) as f64;
    let edge = |i: usize| bounds[i + 1] - bounds[i];
    let mut steps: Vec<(u64, f64)> = (0..m as usize).map(|i| (edge(i), mean(i))).collect();
    if n2 > 0 {
        steps.push((n2, 1.0));
    }
    steps.extend((0..m as usize).map(|i| (edge(i), 1.0 - mean(i))));
    steps
}

/// Turntable rate ripple (a real input rate seen by all gyros):
/// `d(theta)/dt = theta_nom_dot (1 + sum_k rho_k sin(k theta_nom + phase_k))`, hence
/// `theta = theta_nom - sum_k rho_k / k (cos(k theta_nom + phase_k) - cos(k theta_start + phase_k))`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ripple {
    pub k: u32,
    /// Relative rate amplitude (dimensionless, e.g. 2e-5).
    pub rho: f64,
    pub phase_rad: f64,
}

/// Ripple evaluator (phases pre-split so that one `sin_cos` of the nominal angle serves all
/// harmonics).
#[derive(Debug, Clone)]
pub(crate) struct RippleModel {
    /// `(k, rho, rho / k, cos phase, sin phase)`.
    terms: Vec<(usize, f64, f64, f64, f64)>,
    kmax: usize,
    offset: f64,
}

impl RippleModel {
    pub fn new(terms: &[Ripple], theta_start_rad: f64) -> Self {
        let offset = terms
            .iter()
            .map(|r| {
                r.rho / f64::from(r.k) * (f64::from(r.k) * theta_start_rad + r.phase_rad).cos()
            })
            .sum();
        let kmax = terms.iter().map(|r| r.k as usize).max().unwrap_or(0);
        let terms = terms
            .iter()
            .map(|r| {
                let (s, c) = r.phase_rad.sin_cos();
                (r.k as usize, r.rho, r.rho / f64::from(r.k), c, s)
            })
            .collect();
        Self {
            terms,
            kmax,
            offset,
        }
        .sorted()
    }

    pub fn is_empty(&self) -> bool {
        self.terms.is_empty()
    }

    /// `(delta_theta, delta_theta_dot)` from `(cos, sin)` of the nominal angle and the nominal rate.
    #[inline]
    pub fn eval_cs(&self, c1: f64, s1: f64, w_nom: f64) -> (f64, f64) {
        if self.terms.is_empty() {
            return (0.0, 0.0);
        }
        let mut d = self.offset;
        let mut dd = 0.0;
        let (mut ck, mut sk) = (c1, s1);
        let mut next = 0;
        for k in 1..=self.kmax {
            while next < self.terms.len() && self.terms[next].0 == k {
                let (_, rho, rho_k, cp, sp) = self.terms[next];
                d -= rho_k * (ck * cp - sk * sp);
                dd += rho * (sk * cp + ck * sp);
                next += 1;
            }
            let c = ck * c1 - sk * s1;
            sk = sk * c1 + ck * s1;
            ck = c;
        }
        (d, w_nom * dd)
    }

    /// Sorts terms by harmonic (needed by `eval_cs`).
    fn sorted(mut self) -> Self {
        self.terms.sort_by_key(|t| t.0);
        self
    }

    /// `(delta_theta, delta_theta_dot)` for a nominal angle (slow path).
    pub fn eval(&self, th_nom: f64, w_nom: f64) -> (f64, f64) {
        let (s, c) = th_nom.sin_cos();
        self.eval_cs(c, s, w_nom)
    }
}
