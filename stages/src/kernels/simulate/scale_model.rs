//! The rate-biased gyros' scale factor versus their input rate (methods.md section 2): lock-in,
//! run-to-run scatter and a thermal drift, on the real gyros' kinematic increments.
//!
//! * Lock-in: a biased RLG follows the Adler equation, whose mean beat frequency is
//!   `K sqrt(Omega_in^2 - Omega_L^2)`, so the apparent scale factor at input rate `Omega_in`
//!   is `sqrt(1 - (Omega_L / Omega_in)^2)`. It applies in rate-biased mode above the mode
//!   switch (`rate_bias_threshold_deg_s` of the gyro's input rate): below it the gyros are
//!   dithered (methods.md 9, mode switching), and the dither removes the lock-in.
//! * Run-to-run scatter: each time the table starts moving from rest the gyros enter
//!   rate-biased mode afresh and draw a new scale-factor offset per gyro, normal with
//!   `sigma_run(Omega) = a + b (30 deg/s / Omega)^2` ppm, `Omega` the largest table rate of
//!   that run. A run is the motion between two rests of the inner axis.
//! * Thermal drift: the scale factor of every gyro changes linearly by `sf_drift_ppm` over the
//!   record (any mode).

use serde::{Deserialize, Serialize};

use super::trajectory::Piece;

/// Table rate of the run-scatter law's reference, deg/s.
pub const RUN_SCATTER_REFERENCE_DEG_S: f64 = 30.0;

/// One run's scale-factor offsets, as the truth reports it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScaleFactorRun {
    /// First row of the run's motion.
    pub start_row: u64,
    /// Row after the run's motion (the first row of the next rest, or the record's end).
    pub end_row: u64,
    pub t_start_s: f64,
    pub t_end_s: f64,
    /// Largest inner table rate of the run, deg/s.
    pub max_rate_deg_s: f64,
    /// `sigma_run` at that rate, ppm.
    pub sigma_ppm: f64,
    /// Drawn offset per real gyro, ppm.
    pub offset_ppm: [f64; 3],
}

/// The runs of an inner-axis profile: maximal stretches of pieces that are not at rest, with
/// their largest rate (rad/s). `rows` is the record length.
pub(super) fn runs_of(pieces: &[Piece], rows: u64, dt: f64) -> Vec<(u64, u64, f64)> {
    let mut runs = Vec::new();
    let mut open: Option<(u64, f64)> = None;
    for (i, p) in pieces.iter().enumerate() {
        let end = pieces.get(i + 1).map_or(rows, |q| q.k0).min(rows);
        let at_rest = p.w0 == 0.0 && p.a == 0.0;
        if at_rest {
            if let Some((start, w)) = open.take() {
                runs.push((start, p.k0.min(rows), w));
            }
            continue;
        }
        if p.k0 >= rows {
            break;
        }
        let len = (end.saturating_sub(p.k0)) as f64 * dt;
        let w = p.w0.abs().max((p.w0 + p.a * len).abs());
        open = Some(match open {
            Some((start, m)) => (start, m.max(w)),
            None => (p.k0, w),
        });
    }
    if let Some((start, w)) = open {
        runs.push((start, rows, w));
    }
    runs.retain(|r| r.1 > r.0);
    runs
}

/// `sigma_run(Omega)` in ppm for the law's coefficients `(a, b)` ppm at table rate `rate_deg_s`.
pub fn run_sigma_ppm(coefficients: [f64; 2], rate_deg_s: f64) -> f64 {
    if rate_deg_s == 0.0 {
        return 0.0;
    }
    coefficients[0] + coefficients[1] * (RUN_SCATTER_REFERENCE_DEG_S / rate_deg_s).powi(2)
}

/// The lock-in factor `sqrt(1 - (Omega_L / Omega_in)^2)` at input rate `w` (rad/s), 1 below the
/// mode switch `threshold` (rad/s) or with no lock-in; 0 if the gyro would be locked.
#[inline]
pub fn lock_in_factor(w: f64, lock_in: f64, threshold: f64) -> f64 {
    if lock_in == 0.0 || w.abs() < threshold {
        return 1.0;
    }
    let r = lock_in / w;
    let x = 1.0 - r * r;
    if x > 0.0 { x.sqrt() } else { 0.0 }
}

/// Per-run constants of the kernel.
#[derive(Debug, Clone)]
pub(super) struct ScaleModel {
    /// Lock-in rate and mode switch, rad/s (0 = no lock-in).
    pub lock_in: f64,
    pub threshold: f64,
    /// Pulse weights, rad: the kernel's increments are in pulses/s.
    pub pulse_weight: [f64; 3],
    /// Relative scale-factor change per second (thermal drift).
    pub drift_per_s: f64,
    /// `(start_row, end_row, relative offsets)` sorted by row.
    pub runs: Vec<(u64, u64, [f64; 3])>,
}

impl ScaleModel {
    pub(super) fn is_identity(&self) -> bool {
        self.lock_in == 0.0 && self.drift_per_s == 0.0 && self.runs.is_empty()
    }

    /// Run offsets at `row`, advancing the caller's `hint` (rows come in increasing order).
    #[inline]
    pub(super) fn offsets(&self, row: u64, hint: &mut usize) -> [f64; 3] {
        while *hint < self.runs.len() && self.runs[*hint].1 <= row {
            *hint += 1;
        }
        match self.runs.get(*hint) {
            Some(r) if r.0 <= row => r.2,
            _ => [0.0; 3],
        }
    }

    /// Scales the kinematic increments `inc` (pulses/s) of the row at mid-time `t_mid`.
    #[inline]
    pub(super) fn apply(&self, inc: &mut [f64; 3], t_mid: f64, offsets: [f64; 3]) {
        let drift = self.drift_per_s * t_mid;
        for i in 0..3 {
            let lock = lock_in_factor(inc[i] * self.pulse_weight[i], self.lock_in, self.threshold);
            inc[i] *= lock * (1.0 + drift) * (1.0 + offsets[i]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn piece(k0: u64, w0: f64, a: f64) -> Piece {
        Piece {
            k0,
            t0: k0 as f64 * 0.005,
            th0: 0.0,
            w0,
            a,
        }
    }

    #[test]
    fn runs_are_the_motion_between_rests() {
        // rest, ramp up, hold, reversal ramp, hold, ramp down, rest, ramp, hold to the end.
        let p = [
            piece(0, 0.0, 0.0),
            piece(100, 0.0, 1.0),
            piece(200, 0.5, 0.0),
            piece(300, 0.5, -1.0),
            piece(500, -0.5, 0.0),
            piece(600, -0.5, 1.0),
            piece(700, 0.0, 0.0),
            piece(800, 0.0, 2.0),
            piece(900, 1.0, 0.0),
        ];
        let runs = runs_of(&p, 1000, 0.005);
        assert_eq!(runs.len(), 2);
        assert_eq!((runs[0].0, runs[0].1), (100, 700));
        assert!((runs[0].2 - 0.5).abs() < 1e-12);
        assert_eq!((runs[1].0, runs[1].1), (800, 1000));
        assert!((runs[1].2 - 1.0).abs() < 1e-12);
        // A record cut inside the first run ends the run there.
        let cut = runs_of(&p, 250, 0.005);
        assert_eq!(cut, vec![(100, 250, 0.5)]);
        // All at rest: no run.
        assert!(runs_of(&p[..1], 1000, 0.005).is_empty());
    }

    #[test]
    fn the_lock_in_law_is_the_adler_beat() {
        let deg = std::f64::consts::PI / 180.0;
        let (wl, thr) = (0.05 * deg, 1.0 * deg);
        // methods.md 2: -4.2 ppm at 30 deg/s table (17.3 deg/s input), -1.0 ppm at 60 deg/s.
        let at = |table: f64| (lock_in_factor(table / 3f64.sqrt() * deg, wl, thr) - 1.0) * 1e6;
        assert!((at(30.0) + 4.17).abs() < 0.01, "{}", at(30.0));
        assert!((at(60.0) + 1.04).abs() < 0.01, "{}", at(60.0));
        assert!((at(-60.0) - at(60.0)).abs() < 1e-9);
        // Below the mode switch the gyro is dithered; without lock-in nothing changes.
        assert_eq!(lock_in_factor(0.5 * deg, wl, thr), 1.0);
        assert_eq!(lock_in_factor(20.0 * deg, 0.0, thr), 1.0);
        assert_eq!(lock_in_factor(0.04 * deg, wl, 0.0), 0.0);
        // sigma_run: 0.5 + 2.5 (30 / Omega)^2 ppm.
        assert!((run_sigma_ppm([0.5, 2.5], 30.0) - 3.0).abs() < 1e-12);
        assert!((run_sigma_ppm([0.5, 2.5], 60.0) - 1.125).abs() < 1e-12);
        assert_eq!(run_sigma_ppm([0.5, 2.5], 0.0), 0.0);
    }
}
