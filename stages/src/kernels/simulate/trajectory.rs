//! Turntable axis profiles: rest, then trapezoidal rate segments whose breakpoints fall on
//! sample boundaries (methods.md sections 1.5 and 9).

use serde::{Deserialize, Serialize};

use super::geometry::DEG;

/// One entry of a rate schedule: ramp (at most `max_accel_deg_s2`, a whole number of
/// samples long) from the previous rate to `rate_deg_s`, then hold it for `duration_s`
/// (rounded to whole samples; the ramp is not part of `duration_s`). After the last segment
/// the axis keeps its rate to the end of the record, so the last `duration_s` only matters
/// for later segments (0 is fine).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Segment {
    pub rate_deg_s: f64,
    pub duration_s: f64,
}

/// One polynomial piece of an axis angle: `angle(t) = angle0 + rate0 u + accel u^2 / 2`,
/// `u = t - t_start`, valid on `[t_start, t_end)`. The first piece also holds for `t < 0`
/// (the axis is at rest before the record), the last one beyond `t_end`.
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

#[derive(Debug, Clone)]
pub(crate) struct Profile {
    pub pieces: Vec<Piece>,
    /// True when the axis never moves.
    pub is_static: bool,
}

impl Profile {
    /// Builds the profile: `rest_s` at rest at `start_deg`, then `segments`.
    pub fn build(
        start_deg: f64,
        rest_s: f64,
        segments: &[Segment],
        max_accel_deg_s2: f64,
        fs: f64,
    ) -> Self {
        let dt = 1.0 / fs;
        let a_max = max_accel_deg_s2 * DEG;
        let mut pieces: Vec<Piece> = Vec::new();
        let mut k: u64 = 0;
        let mut th = start_deg * DEG;
        let mut w = 0.0;
        let push = |pieces: &mut Vec<Piece>, k0: u64, th0: f64, w0: f64, a: f64| {
            if let Some(last) = pieces.last_mut()
                && last.k0 == k0
            {
                *last = Piece {
                    k0,
                    t0: k0 as f64 * dt,
                    th0,
                    w0,
                    a,
                };
                return;
            }
            pieces.push(Piece {
                k0,
                t0: k0 as f64 * dt,
                th0,
                w0,
                a,
            });
        };
        push(&mut pieces, 0, th, 0.0, 0.0);
        k += (rest_s * fs).round() as u64;
        for seg in segments {
            let target = seg.rate_deg_s * DEG;
            let dw = target - w;
            if dw != 0.0 {
                let n = ((dw.abs() / a_max * fs) - 1e-9).ceil().max(1.0) as u64;
                let tr = n as f64 * dt;
                let a = dw / tr;
                push(&mut pieces, k, th, w, a);
                th += w * tr + 0.5 * a * tr * tr;
                w = target;
                k += n;
            }
            push(&mut pieces, k, th, w, 0.0);
            let hold = (seg.duration_s * fs).round().max(0.0) as u64;
            th += w * hold as f64 * dt;
            k += hold;
        }
        let is_static = pieces.iter().all(|p| p.w0 == 0.0 && p.a == 0.0);
        Self { pieces, is_static }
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
            // At rest before the record starts (the first piece is the rest piece).
            return (p.th0, 0.0);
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
