//! Test-data simulator: ring-laser-gyro turntable recordings with ground truth
//! (methods.md section 9, recording-format.md).
//!
//! Conventions:
//! * Counters are latched at `t = 0`; row `n` (0-based) has `time = (n + 1) / fs` and holds the
//!   counts over `(n / fs, (n + 1) / fs]`. There is no row at `t = 0`.
//! * Each counter starts at a random fraction `phase_i` in `[0, 1)` of a pulse (from the seed):
//!   `N_cum,i(t_k) = floor(phase_i + theta_acc,i(t_k) / S_i)`, `N_cum,i(0) = 0`.
//! * Turntable angles of row `n` are the true table angles at `time[n] - delay_s` (plus encoder
//!   noise), rounded to the encoder resolution and wrapped to `[0, 360)`. The true inner angle
//!   is the nominal profile plus the rate ripple plus the table jitter (a real motion, see
//!   [`jitter`]); before `t = 0` the axes keep their first rate (at rest unless the record
//!   starts at speed).
//! * Periodic errors are `amp * sin(k theta + phase)` with `theta` the true table angle.
//! * The output is bit-identical for a given seed whatever the thread count.
//!
//! Signal chain per sample interval (methods.md 9, truth generation):
//! 1. Body rate `omega_ib^b = (beta_dot cos theta, -beta_dot sin theta, theta_dot) + C_n^b omega_ie^n`
//!    (`C_b^n = R_x(beta) R_z(theta)`, ENU), specific force `C_n^b (0, 0, g)`, both integrated by
//!    3-point Gauss-Legendre; table profiles are piecewise quadratic with breakpoints on sample
//!    boundaries, so the table-rate part is exact. The rate ripple and the table jitter enter
//!    as the exact angle differences `delta(t1) - delta(t0)` and `j(t1) - j(t0)`.
//! 2. b' errors `K M dtheta^b + eps dt`, then the real gyros `C_b^a`.
//! 3. Per real gyro: bias, temperature trend, periodic errors (midpoint value times
//!    `sinc(k theta_dot dt / 2)`, exact at constant rate), bias instability and rate random walk
//!    (exact discrete processes on a 0.1 s grid, linear in between: their sample-to-sample part
//!    is far below the ARW), white angle noise `N sqrt(dt)`, then carried quantisation.
//! 4. Accelerometers: `C_b^a f^b dt` + bias + VRW `sqrt(dt)` white noise, carried quantisation.
//! 5. Rows listed in `dropped_rows` (and random drops) are removed last: their pulses are lost.

pub mod geometry;
pub mod jitter;
mod kernel;
pub mod noise;
pub mod presets;
pub mod scale_model;
pub mod table_errors;
pub mod trajectory;

#[cfg(test)]
mod motion_tests;
#[cfg(test)]
mod tests;
#[cfg(test)]
mod turntable_tests;

use std::f64::consts::TAU;
use std::fmt;

use rand::RngExt;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

pub use geometry::{
    ARCSEC, C_B_A, DEG, DEG_PER_H, DEG_PER_H_RTH, DEG_PER_RTH, EARTH_RATE_RAD_S, MICRO_G,
    earth_rate_on_gyros_deg_h, earth_rate_on_gyros_rotating_mean_deg_h, normal_gravity,
};
pub use jitter::TableJitter;
pub use presets::{PRESETS, preset};
pub use scale_model::ScaleFactorRun;
pub use table_errors::Wobble;
pub use trajectory::{ProfilePiece, RampShape, Ripple, STAIR_STEPS, Segment};

use geometry::{earth_rate_enu, km_matrix, mat_mul, mat_vec, rot_x, rot_y, transpose};
use kernel::{AccCtx, ChunkOut, Ctx, SLOW_STEP};
use noise::{Quantiser, normal, purpose, stream};
use scale_model::ScaleModel;
use table_errors::{EncoderError, TableErrors};
use trajectory::{Profile, RampSpec, RippleModel};

/// Rows per parallel work unit. Fixed (not derived from the thread count) so that the random
/// streams, and therefore the output, do not depend on the thread count.
const CHUNK: usize = 16_000;

/// Gyro operating mode. Only recorded in the metadata and used to pick mode defaults
/// (ARW, harmonics, rate ripple, temperature trend).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    #[default]
    Dithered,
    RateBiased,
}

impl Mode {
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Dithered => "dithered",
            Mode::RateBiased => "rate_biased",
        }
    }

    /// Default ARW per real gyro, deg/sqrt(h) (methods.md 9).
    pub fn default_arw_deg_rth(self) -> f64 {
        match self {
            Mode::Dithered => 0.0010,
            Mode::RateBiased => 0.00033,
        }
    }
}

/// Bias-instability process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InstabilityModel {
    /// First-order Gauss-Markov with steady-state std `bias_instability_deg_h` and correlation
    /// time `bias_instability_tau_s` (its Allan deviation peaks at about 0.62 x the std, near
    /// 1.9 tau).
    #[default]
    GaussMarkov,
    /// Flicker (1/f) approximated by a sum of Gauss-Markov processes, one per decade of
    /// correlation time from 1 s to 1e5 s, scaled so the Allan deviation is flat at about
    /// `0.66 * bias_instability_deg_h` from 10 s to 3e4 s (IEEE 952 flicker floor 0.664 B).
    Flicker,
}

/// A periodic gyro error at harmonic `k` of the table angle:
/// `amplitude_deg_h[i] * sin(k theta + phase_rad[i])` on real gyro `i`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Harmonic {
    pub k: u32,
    pub amplitude_deg_h: [f64; 3],
    pub phase_rad: [f64; 3],
}

/// Simulator parameters. Every field has a default (methods.md section 9); mode-dependent
/// defaults are `Option`s whose `None` means "the mode's default".
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimParams {
    /// Seed of every random draw. Default 0.
    pub seed: u64,
    /// Record length, s (rounded to whole samples). Default 7200.
    pub duration_s: f64,
    /// IMU sample rate, Hz. Default 200.
    pub sample_rate_hz: f64,
    /// Site latitude, deg. Default 39.98.
    pub latitude_deg: f64,
    /// Site height, m (gravity only). Default 50.
    pub height_m: f64,
    /// `dithered` (default) or `rate_biased`.
    pub mode: Mode,
    /// Metadata description; empty (default) = generated from the parameters.
    pub description: String,
    /// Pulse weight per real gyro, arcsec/pulse. Default 1.0 each.
    pub pulse_weight_arcsec: [f64; 3],
    /// Angle random walk per real gyro, deg/sqrt(h). Default `None`: 0.0010 dithered,
    /// 0.00033 rate-biased.
    pub arw_deg_rth: Option<[f64; 3]>,
    /// Constant bias per real gyro, deg/h. Default (0.01, -0.02, 0.015).
    pub bias_deg_h: [f64; 3],
    /// Bias instability per real gyro, deg/h. Default 0.002 each.
    pub bias_instability_deg_h: [f64; 3],
    /// Gauss-Markov correlation time, s. Default 600.
    pub bias_instability_tau_s: f64,
    /// Bias-instability process. Default Gauss-Markov.
    pub bias_instability_model: InstabilityModel,
    /// Rate random walk per real gyro, deg/h/sqrt(h). Default 1e-4 each.
    pub rrw_deg_h_rth: [f64; 3],
    /// Temperature trend switch. Default `None`: on for rate-biased, off for dithered (a
    /// thermally settled run). When off the temperature column is constant.
    pub temperature_trend: Option<bool>,
    /// Exponential part of the bias trend `A (1 - exp(-t / thermal_tau_s))`, deg/h. Default 0.02 each.
    pub trend_amplitude_deg_h: [f64; 3],
    /// Linear part of the bias trend `S t / T_run` (`T_run = duration_s`), deg/h. Default 0.005 each.
    pub trend_slope_deg_h: [f64; 3],
    /// Temperature at t = 0, degC. Default 25.
    pub temperature_start_degc: f64,
    /// Temperature rise `R (1 - exp(-t / thermal_tau_s))`, degC. Default 10.
    pub temperature_rise_degc: f64,
    /// Thermal time constant of temperature and bias trend, s. Default 5400 (1.5 h).
    pub thermal_tau_s: f64,
    /// Periodic errors. Default `None`: none for dithered; for rate-biased k = 1,2,3,4,5,6,8,10,12
    /// with `A_k = 0.1 / k` deg/h on every gyro and uniform random phases from the seed.
    pub harmonics: Option<Vec<Harmonic>>,
    /// Turntable rate ripple. Default `None`: none for dithered; for rate-biased
    /// `rho_1 = 2e-5`, `rho_2 = 1e-5` with random phases from the seed.
    pub rate_ripple: Option<Vec<Ripple>>,
    /// b'-frame scale-factor errors `(dK_x, dK_y, dK_z)`, ppm. Default 0.
    pub sf_error_ppm: [f64; 3],
    /// b'-frame misalignments `(g_xz, g_yx, g_yz, g_zx, g_zy)`, arcsec. Default 0.
    pub misalignment_arcsec: [f64; 5],
    /// b'-frame biases `(eps_x, eps_y, eps_z)`, deg/h. Default 0.
    pub bprime_bias_deg_h: [f64; 3],
    /// Real-gyro scale-factor errors `k_i` (a-frame, on top of the b' errors), ppm. Default 0.
    pub gyro_sf_error_ppm: [f64; 3],
    /// Rigid tilt of the IMU against the table's rotation axis, about `x_b` then `y_b`, arcsec:
    /// vectors reach the gyros as `R_y(-t_y) R_x(-t_x) v^b`. Default 0. (A 1" tilt about
    /// `y_b` changes gyro x's apparent scale factor by about -6.9 ppm and the b-frame z virtual
    /// gyro's only to second order; methods.md 2.)
    pub mount_tilt_arcsec: [f64; 2],
    /// Lock-in rate of every gyro, deg/s of input rate; rate-biased mode only (the dither
    /// removes it). Default 0 (off); methods.md 2 suggests 0.05.
    pub lock_in_deg_s: f64,
    /// A gyro is rate-biased (and sees the lock-in and the run scatter) while the magnitude
    /// of its input rate is at least this, deg/s; below it is dithered. Default 1.
    pub rate_bias_threshold_deg_s: f64,
    /// Run-to-run scale-factor scatter `sigma_run(Omega) = a + b (30 deg/s / Omega)^2` ppm as
    /// `[a, b]`, a fresh offset per gyro each time the inner axis starts from rest (a run);
    /// rate-biased mode only. Default `[0, 0]`; methods.md 2 suggests `[0.5, 2.5]`.
    pub sf_run_scatter_ppm: [f64; 2],
    /// Thermal scale-factor drift of every gyro, linear over the record, ppm. Default 0.
    pub sf_drift_ppm: f64,
    /// Rest at the start of the record before any motion, s (whole samples). Default 5.
    pub rest_s: f64,
    /// Maximum (mean, for trapezoidal ramps) table acceleration of the ramps, deg/s^2: a ramp
    /// lasts the rate change over it, rounded up to whole samples. Default 30.
    pub max_accel_deg_s2: f64,
    /// Duration of the inner axis's first ramp (the spin-up from rest to the first non-zero
    /// rate), s, rounded to whole samples: its mean acceleration is that rate over it. Default
    /// `None`: from `max_accel_deg_s2` like every other ramp. `Some(0)` is a rate step; with
    /// `rest_s = 0` the table is at speed from the first row and before it.
    pub spin_up_s: Option<f64>,
    /// Shape of every ramp of both axes: `uniform` (default, constant acceleration) or
    /// `trapezoidal` (jerk-limited staircase, see [`RampShape`]).
    pub ramp_shape: RampShape,
    /// Inner angle at t = 0, deg. Default 0.
    pub inner_start_deg: f64,
    /// Unidirectional inner rate after the rest and a spin-up, deg/s; 0 (default) = at rest.
    /// Ignored when `inner_schedule` is not empty.
    pub inner_rate_deg_s: f64,
    /// Inner-axis rate schedule after the rest (see [`Segment`]). Default empty.
    pub inner_schedule: Vec<Segment>,
    /// Outer angle at t = 0 (and lock angle), deg. Default 0 (inner axis vertical).
    pub outer_angle_deg: f64,
    /// Outer-axis rate schedule after the rest. Default empty (locked).
    pub outer_schedule: Vec<Segment>,
    /// Turntable record lag: angle of row n is the angle at `time[n] - delay_s`. Default 0.001.
    pub delay_s: f64,
    /// Encoder resolution (reported angles are rounded to it), deg; 0 = none. Default 1e-4.
    pub encoder_resolution_deg: f64,
    /// White encoder noise std, deg. Default 0.
    pub encoder_noise_deg: f64,
    /// Encoder accuracy: amplitudes of a once- and a twice-per-revolution error of both
    /// axes' reported angles (independent random phases from the seed), arcsec. Default 0.
    pub encoder_error_arcsec: [f64; 2],
    /// Non-orthogonality of the inner axis to the outer axis (a tilt about the outer gimbal's
    /// y axis), arcsec. Default 0.
    pub axis_nonorthogonality_arcsec: f64,
    /// Wobble of the inner axis in the outer gimbal frame, arcsec (random phase). Default 0.
    pub wobble_arcsec: f64,
    /// Harmonic of the inner angle at which the wobble cones (1 is a constant tilt of the
    /// rotation axis in the body). Default 2.
    pub wobble_harmonic: u32,
    /// Lever arm from the axes' intersection to the accelerometers, b-frame, m. Default 0.
    pub lever_arm_m: [f64; 3],
    /// Turntable angle jitter, a real inner-axis motion seen by the gyros and the encoder:
    /// steady-state rms of a first-order Gauss-Markov angle over the whole record (rest
    /// included), arcsec. Default 0 (off).
    pub table_jitter_arcsec: f64,
    /// Correlation time of the table jitter, s. Default 0.02.
    pub table_jitter_tau_s: f64,
    /// The dither's scrambling of the gyro counters: each reading is taken at an independent,
    /// uniformly distributed fraction of a pulse (a mechanical dither of many pulses, sampled
    /// at phases incommensurate with it and stripped in whole pulses), so the quantisation
    /// error is independent from row to row, as in a dithered RLG. Default false: a plain
    /// counter, whose error at a steady rate follows the angle deterministically.
    pub dither_scramble: bool,
    /// Write accelerometer columns. Default true.
    pub accelerometers: bool,
    /// Velocity random walk per accelerometer, micro-g/sqrt(Hz). Default 5.
    pub acc_vrw_ug_rthz: f64,
    /// Accelerometer velocity quantum, m/s (carried fraction); 0 = none. Default 1e-5.
    pub acc_quantum_m_s: f64,
    /// Accelerometer bias per a-frame axis, micro-g. Default 0.
    pub acc_bias_ug: [f64; 3],
    /// Accelerometer scale-factor error per a-frame axis, ppm. Default 0.
    pub acc_sf_error_ppm: [f64; 3],
    /// Accelerometer misalignments (a-frame, sensitivity of axis i to axis j) ordered
    /// `xy, xz, yx, yz, zx, zy`, arcsec. Default 0.
    pub acc_misalignment_arcsec: [f64; 6],
    /// Rows (0-based indices into the generated record) removed from the output. Default empty.
    pub dropped_rows: Vec<usize>,
    /// Additional random row losses, expected number per hour. Default 0.
    pub drop_rate_per_hour: f64,
}

impl Default for SimParams {
    fn default() -> Self {
        Self {
            seed: 0,
            duration_s: 7200.0,
            sample_rate_hz: 200.0,
            latitude_deg: 39.98,
            height_m: 50.0,
            mode: Mode::Dithered,
            description: String::new(),
            pulse_weight_arcsec: [1.0; 3],
            arw_deg_rth: None,
            bias_deg_h: [0.01, -0.02, 0.015],
            bias_instability_deg_h: [0.002; 3],
            bias_instability_tau_s: 600.0,
            bias_instability_model: InstabilityModel::GaussMarkov,
            rrw_deg_h_rth: [1e-4; 3],
            temperature_trend: None,
            trend_amplitude_deg_h: [0.02; 3],
            trend_slope_deg_h: [0.005; 3],
            temperature_start_degc: 25.0,
            temperature_rise_degc: 10.0,
            thermal_tau_s: 5400.0,
            harmonics: None,
            rate_ripple: None,
            sf_error_ppm: [0.0; 3],
            misalignment_arcsec: [0.0; 5],
            bprime_bias_deg_h: [0.0; 3],
            gyro_sf_error_ppm: [0.0; 3],
            mount_tilt_arcsec: [0.0; 2],
            lock_in_deg_s: 0.0,
            rate_bias_threshold_deg_s: 1.0,
            sf_run_scatter_ppm: [0.0; 2],
            sf_drift_ppm: 0.0,
            rest_s: 5.0,
            max_accel_deg_s2: 30.0,
            spin_up_s: None,
            ramp_shape: RampShape::Uniform,
            inner_start_deg: 0.0,
            inner_rate_deg_s: 0.0,
            inner_schedule: Vec::new(),
            outer_angle_deg: 0.0,
            outer_schedule: Vec::new(),
            delay_s: 0.001,
            encoder_resolution_deg: 1e-4,
            encoder_noise_deg: 0.0,
            encoder_error_arcsec: [0.0; 2],
            axis_nonorthogonality_arcsec: 0.0,
            wobble_arcsec: 0.0,
            wobble_harmonic: 2,
            lever_arm_m: [0.0; 3],
            table_jitter_arcsec: 0.0,
            table_jitter_tau_s: 0.02,
            dither_scramble: false,
            accelerometers: true,
            acc_vrw_ug_rthz: 5.0,
            acc_quantum_m_s: 1e-5,
            acc_bias_ug: [0.0; 3],
            acc_sf_error_ppm: [0.0; 3],
            acc_misalignment_arcsec: [0.0; 6],
            dropped_rows: Vec::new(),
            drop_rate_per_hour: 0.0,
        }
    }
}

/// Every injected value, resolved (mode defaults applied, random phases drawn).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    /// The parameters as given.
    pub params: SimParams,
    pub mode: Mode,
    pub sample_rate_hz: f64,
    /// Rows generated before drops.
    pub rows_generated: usize,
    /// Rows in the output.
    pub rows_written: usize,
    pub latitude_deg: f64,
    pub gravity_m_s2: f64,
    pub pulse_weight_arcsec: [f64; 3],
    /// Initial counter fraction per gyro, pulses in `[0, 1)`.
    pub initial_counter_phase: [f64; 3],
    pub arw_deg_rth: [f64; 3],
    pub bias_deg_h: [f64; 3],
    pub bias_instability_deg_h: [f64; 3],
    pub bias_instability_tau_s: f64,
    pub bias_instability_model: InstabilityModel,
    pub rrw_deg_h_rth: [f64; 3],
    pub temperature_trend: bool,
    pub trend_amplitude_deg_h: [f64; 3],
    pub trend_slope_deg_h: [f64; 3],
    pub trend_run_s: f64,
    pub thermal_tau_s: f64,
    pub temperature_start_degc: f64,
    pub temperature_rise_degc: f64,
    pub harmonics: Vec<Harmonic>,
    pub rate_ripple: Vec<Ripple>,
    pub sf_error_ppm: [f64; 3],
    pub misalignment_arcsec: [f64; 5],
    pub bprime_bias_deg_h: [f64; 3],
    /// b'-bias seen by the real gyros, `C_b^a eps`, deg/h.
    pub bprime_bias_on_gyros_deg_h: [f64; 3],
    pub delay_s: f64,
    pub encoder_resolution_deg: f64,
    pub encoder_noise_deg: f64,
    /// Table jitter rms, arcsec (0 = none); its series is [`Recording::table_jitter`].
    #[serde(default)]
    pub table_jitter_arcsec: f64,
    /// Table jitter correlation time, s.
    #[serde(default)]
    pub table_jitter_tau_s: f64,
    /// Whether the gyro counters' readings are scrambled by the dither.
    #[serde(default)]
    pub dither_scramble: bool,
    /// Inner-axis first-ramp duration as given (`None` = from the acceleration); the ramp
    /// actually built is in `inner_profile`.
    #[serde(default)]
    pub spin_up_s: Option<f64>,
    #[serde(default)]
    pub ramp_shape: RampShape,
    /// Nominal inner-axis profile (before rate ripple and jitter).
    pub inner_profile: Vec<ProfilePiece>,
    pub outer_profile: Vec<ProfilePiece>,
    /// Earth-rate projection per gyro at rest at the start angles, deg/h.
    pub earth_rate_at_rest_deg_h: [f64; 3],
    /// Mean Earth-rate projection per gyro over whole inner revolutions (outer locked), deg/h.
    pub earth_rate_rotating_mean_deg_h: [f64; 3],
    pub accelerometers: bool,
    pub acc_vrw_ug_rthz: f64,
    pub acc_quantum_m_s: f64,
    pub acc_bias_ug: [f64; 3],
    /// Initial accelerometer quantiser fraction per axis, quanta in `[0, 1)`.
    pub acc_initial_phase: [f64; 3],
    /// Sorted 0-based indices (into the generated record) of the removed rows.
    pub dropped_rows: Vec<usize>,
    /// Lock-in rate in effect, deg/s (0 in dithered mode whatever the parameter says).
    #[serde(default)]
    pub lock_in_deg_s: f64,
    /// The runs of the inner axis and their scale-factor offsets (empty without run scatter).
    #[serde(default)]
    pub sf_runs: Vec<ScaleFactorRun>,
    /// The inner axis's wobble, if any.
    #[serde(default)]
    pub wobble: Option<Wobble>,
    /// Encoder error phases, rad: `[inner, outer]`, each `[once, twice]` per revolution.
    #[serde(default)]
    pub encoder_error_phase_rad: [[f64; 2]; 2],
}

impl Truth {
    /// Nominal plus ripple (not delayed, not quantised, unwrapped) inner angle at `t`, deg:
    /// the true angle when the table jitter is off. The jitter is a random series too long for
    /// the truth metadata; [`Recording::inner_angle_deg_at`] adds it.
    pub fn inner_angle_deg_at(&self, t: f64) -> f64 {
        let (nom, rate) = profile_at(&self.inner_profile, t);
        let (nom, rate) = (nom * DEG, rate * DEG);
        let rip = RippleModel::new(&self.rate_ripple, self.params.inner_start_deg * DEG);
        (nom + rip.eval(nom, rate).0) / DEG
    }

    /// True (not delayed, unwrapped) outer angle at `t`, deg.
    pub fn outer_angle_deg_at(&self, t: f64) -> f64 {
        profile_at(&self.outer_profile, t).0
    }
}

/// Angle (deg) and rate (deg/s) of a profile at `t`; before the record the first piece's start
/// rate holds without acceleration (see [`ProfilePiece`]).
fn profile_at(pieces: &[ProfilePiece], t: f64) -> (f64, f64) {
    let i = pieces
        .partition_point(|p| p.t_start_s <= t)
        .saturating_sub(1);
    let p = pieces[i];
    let u = t - p.t_start_s;
    let a = if t < 0.0 && i == 0 {
        0.0
    } else {
        p.accel_deg_s2
    };
    (
        p.angle0_deg + u * (p.rate0_deg_s + 0.5 * a * u),
        p.rate0_deg_s + a * u,
    )
}

/// A simulated recording: plain columns in the recording-format units.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    /// s; `time[n] = (generated row index + 1) / fs`, gaps where rows were dropped.
    pub time: Vec<f64>,
    /// Pulses per sample interval, real gyros x, y, z (a-frame).
    pub gyro: [Vec<i64>; 3],
    /// Velocity increments, m/s, a-frame, if enabled.
    pub acc: Option<[Vec<f64>; 3]>,
    /// Reported inner angle, deg in `[0, 360)`.
    pub inner_angle_deg: Vec<f64>,
    /// Reported outer angle, deg in `[0, 360)`.
    pub outer_angle_deg: Vec<f64>,
    pub temperature_degc: Vec<f64>,
    /// Recording-format file metadata: `sample_rate_hz`, `pulse_weight_arcsec`, `mode`,
    /// `latitude_deg`, `description`.
    pub metadata: Vec<(String, String)>,
    pub truth: Truth,
    /// The injected table jitter (inner axis), if on.
    pub table_jitter: Option<TableJitter>,
}

impl Recording {
    /// True (ripple and jitter included, not delayed, not quantised, unwrapped) inner angle at
    /// `t`, deg.
    pub fn inner_angle_deg_at(&self, t: f64) -> f64 {
        let base = self.truth.inner_angle_deg_at(t);
        self.table_jitter
            .as_ref()
            .map_or(base, |j| base + j.angle_deg_at(t))
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SimError {
    /// A parameter is out of range; the message names it.
    InvalidParam(String),
}

impl fmt::Display for SimError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SimError::InvalidParam(m) => write!(f, "invalid simulator parameter: {m}"),
        }
    }
}

impl std::error::Error for SimError {}

fn invalid(msg: impl Into<String>) -> SimError {
    SimError::InvalidParam(msg.into())
}

/// Default rate-biased harmonic list (methods.md 9).
const DEFAULT_HARMONICS: [u32; 9] = [1, 2, 3, 4, 5, 6, 8, 10, 12];

fn validate(p: &SimParams) -> Result<(), SimError> {
    let finite = |name: &str, v: &[f64]| -> Result<(), SimError> {
        if v.iter().all(|x| x.is_finite()) {
            Ok(())
        } else {
            Err(invalid(format!("{name} must be finite")))
        }
    };
    let nonneg = |name: &str, v: &[f64]| -> Result<(), SimError> {
        if v.iter().all(|x| x.is_finite() && *x >= 0.0) {
            Ok(())
        } else {
            Err(invalid(format!("{name} must be finite and >= 0")))
        }
    };
    if !(p.sample_rate_hz.is_finite() && p.sample_rate_hz > 0.0) {
        return Err(invalid("sample_rate_hz must be > 0"));
    }
    if !(p.duration_s.is_finite() && p.duration_s > 0.0) {
        return Err(invalid("duration_s must be > 0"));
    }
    let rows = (p.duration_s * p.sample_rate_hz).round();
    if !(1.0..=1e9).contains(&rows) {
        return Err(invalid(
            "duration_s * sample_rate_hz must give 1 ..= 1e9 rows",
        ));
    }
    if !(-90.0..=90.0).contains(&p.latitude_deg) {
        return Err(invalid("latitude_deg must be in [-90, 90]"));
    }
    finite("height_m", &[p.height_m])?;
    if !p
        .pulse_weight_arcsec
        .iter()
        .all(|x| x.is_finite() && *x > 0.0)
    {
        return Err(invalid("pulse_weight_arcsec must be > 0"));
    }
    if let Some(a) = p.arw_deg_rth {
        nonneg("arw_deg_rth", &a)?;
    }
    finite("bias_deg_h", &p.bias_deg_h)?;
    nonneg("bias_instability_deg_h", &p.bias_instability_deg_h)?;
    if !(p.bias_instability_tau_s.is_finite() && p.bias_instability_tau_s > 0.0) {
        return Err(invalid("bias_instability_tau_s must be > 0"));
    }
    nonneg("rrw_deg_h_rth", &p.rrw_deg_h_rth)?;
    finite("trend_amplitude_deg_h", &p.trend_amplitude_deg_h)?;
    finite("trend_slope_deg_h", &p.trend_slope_deg_h)?;
    finite(
        "temperature",
        &[p.temperature_start_degc, p.temperature_rise_degc],
    )?;
    if !(p.thermal_tau_s.is_finite() && p.thermal_tau_s > 0.0) {
        return Err(invalid("thermal_tau_s must be > 0"));
    }
    if let Some(h) = &p.harmonics {
        for x in h {
            if x.k == 0 {
                return Err(invalid("harmonics: k must be >= 1"));
            }
            finite("harmonics amplitude/phase", &x.amplitude_deg_h)?;
            finite("harmonics amplitude/phase", &x.phase_rad)?;
        }
    }
    if let Some(r) = &p.rate_ripple {
        for x in r {
            if x.k == 0 {
                return Err(invalid("rate_ripple: k must be >= 1"));
            }
            finite("rate_ripple rho/phase", &[x.rho, x.phase_rad])?;
        }
    }
    finite("sf_error_ppm", &p.sf_error_ppm)?;
    finite("misalignment_arcsec", &p.misalignment_arcsec)?;
    finite("bprime_bias_deg_h", &p.bprime_bias_deg_h)?;
    nonneg("rest_s", &[p.rest_s])?;
    finite(
        "inner_start_deg/inner_rate_deg_s/outer_angle_deg",
        &[p.inner_start_deg, p.inner_rate_deg_s, p.outer_angle_deg],
    )?;
    for s in p.inner_schedule.iter().chain(&p.outer_schedule) {
        finite("schedule rate_deg_s", &[s.rate_deg_s])?;
        nonneg("schedule duration_s", &[s.duration_s])?;
    }
    let moving = p.inner_rate_deg_s != 0.0
        || p.inner_schedule
            .iter()
            .chain(&p.outer_schedule)
            .any(|s| s.rate_deg_s != 0.0);
    if moving && !(p.max_accel_deg_s2.is_finite() && p.max_accel_deg_s2 > 0.0) {
        return Err(invalid("max_accel_deg_s2 must be > 0 when the table moves"));
    }
    if let Some(s) = p.spin_up_s {
        nonneg("spin_up_s", &[s])?;
    }
    finite("delay_s", &[p.delay_s])?;
    nonneg("encoder_resolution_deg", &[p.encoder_resolution_deg])?;
    nonneg("encoder_noise_deg", &[p.encoder_noise_deg])?;
    nonneg("table_jitter_arcsec", &[p.table_jitter_arcsec])?;
    if !(p.table_jitter_tau_s.is_finite() && p.table_jitter_tau_s > 0.0) {
        return Err(invalid("table_jitter_tau_s must be > 0"));
    }
    if p.table_jitter_arcsec > 0.0 && p.delay_s.abs() > p.duration_s {
        return Err(invalid(
            "delay_s must not exceed duration_s in magnitude when table_jitter_arcsec > 0",
        ));
    }
    finite("gyro_sf_error_ppm", &p.gyro_sf_error_ppm)?;
    finite("mount_tilt_arcsec", &p.mount_tilt_arcsec)?;
    nonneg("lock_in_deg_s", &[p.lock_in_deg_s])?;
    nonneg("rate_bias_threshold_deg_s", &[p.rate_bias_threshold_deg_s])?;
    if p.lock_in_deg_s > 0.0 && p.rate_bias_threshold_deg_s <= p.lock_in_deg_s {
        return Err(invalid(
            "rate_bias_threshold_deg_s must exceed lock_in_deg_s: below the lock-in a rate-biased gyro is locked and counts nothing",
        ));
    }
    nonneg("sf_run_scatter_ppm", &p.sf_run_scatter_ppm)?;
    finite("sf_drift_ppm", &[p.sf_drift_ppm])?;
    nonneg("encoder_error_arcsec", &p.encoder_error_arcsec)?;
    finite(
        "axis_nonorthogonality_arcsec",
        &[p.axis_nonorthogonality_arcsec],
    )?;
    nonneg("wobble_arcsec", &[p.wobble_arcsec])?;
    if p.wobble_harmonic == 0 {
        return Err(invalid("wobble_harmonic must be >= 1"));
    }
    finite("lever_arm_m", &p.lever_arm_m)?;
    finite("acc_sf_error_ppm", &p.acc_sf_error_ppm)?;
    finite("acc_misalignment_arcsec", &p.acc_misalignment_arcsec)?;
    nonneg("acc_vrw_ug_rthz", &[p.acc_vrw_ug_rthz])?;
    nonneg("acc_quantum_m_s", &[p.acc_quantum_m_s])?;
    finite("acc_bias_ug", &p.acc_bias_ug)?;
    if let Some(&r) = p.dropped_rows.iter().find(|&&r| r as f64 >= rows) {
        return Err(invalid(format!(
            "dropped_rows: row {r} is beyond the {rows} generated rows"
        )));
    }
    nonneg("drop_rate_per_hour", &[p.drop_rate_per_hour])?;
    if p.drop_rate_per_hour / 3600.0 / p.sample_rate_hz > 0.5 {
        return Err(invalid("drop_rate_per_hour drops more than half the rows"));
    }
    Ok(())
}

/// Bias-instability processes: `(phi, innovation std, initial std)` per component, pulses/s.
fn instability_terms(
    model: InstabilityModel,
    sigma: f64,
    tau: f64,
    dt: f64,
) -> Vec<(f64, f64, f64)> {
    if sigma == 0.0 {
        return Vec::new();
    }
    let gm = |s: f64, tau: f64| {
        let phi = (-dt / tau).exp();
        (phi, s * (-(-2.0 * dt / tau).exp_m1()).sqrt(), s)
    };
    match model {
        InstabilityModel::GaussMarkov => vec![gm(sigma, tau)],
        InstabilityModel::Flicker => {
            // One GM per decade of correlation time (1 s .. 1e5 s), equal std s each: the
            // summed PSD is about proportional to 1/f between the corners. The Allan deviation
            // of the sum is flat at 0.660 B from about 10 s to 3e4 s for s = B sqrt(ln 10 / pi)
            // (evaluated from the closed-form GM Allan variance), the flicker floor 0.664 B.
            (0..6)
                .map(|d| gm(sigma * FLICKER_SCALE, 10f64.powi(d)))
                .collect()
        }
    }
}

/// Per-decade Gauss-Markov std of the flicker approximation, in units of B: `sqrt(ln 10 / pi)`.
const FLICKER_SCALE: f64 = 0.856_116_580_191_873_1;

/// Simulates a recording (pure function; no I/O).
pub fn simulate(params: &SimParams) -> Result<Recording, SimError> {
    validate(params)?;
    let p = params;
    let fs = p.sample_rate_hz;
    let dt = 1.0 / fs;
    let rows = (p.duration_s * fs).round() as usize;
    let run_s = rows as f64 * dt;
    let mode = p.mode;

    // Parameter draws, always in the same order.
    let mut prng = stream(p.seed, purpose::PARAMS, 0);
    let counter_phase: [f64; 3] = std::array::from_fn(|_| prng.random::<f64>());
    let acc_phase: [f64; 3] = std::array::from_fn(|_| prng.random::<f64>());
    let harm_phases: Vec<[f64; 3]> = DEFAULT_HARMONICS
        .iter()
        .map(|_| std::array::from_fn(|_| TAU * prng.random::<f64>()))
        .collect();
    let ripple_phases: [f64; 2] = std::array::from_fn(|_| TAU * prng.random::<f64>());

    let rate_biased = mode == Mode::RateBiased;
    let arw = p.arw_deg_rth.unwrap_or([mode.default_arw_deg_rth(); 3]);
    let trend_on = p.temperature_trend.unwrap_or(rate_biased);
    let harmonics: Vec<Harmonic> = match &p.harmonics {
        Some(h) => h.clone(),
        None if rate_biased => DEFAULT_HARMONICS
            .iter()
            .zip(&harm_phases)
            .map(|(&k, ph)| Harmonic {
                k,
                amplitude_deg_h: [0.1 / f64::from(k); 3],
                phase_rad: *ph,
            })
            .collect(),
        None => Vec::new(),
    };
    let ripple: Vec<Ripple> = match &p.rate_ripple {
        Some(r) => r.clone(),
        None if rate_biased => vec![
            Ripple {
                k: 1,
                rho: 2e-5,
                phase_rad: ripple_phases[0],
            },
            Ripple {
                k: 2,
                rho: 1e-5,
                phase_rad: ripple_phases[1],
            },
        ],
        None => Vec::new(),
    };

    let inner_segments: Vec<Segment> = if p.inner_schedule.is_empty() {
        if p.inner_rate_deg_s == 0.0 {
            Vec::new()
        } else {
            vec![Segment {
                rate_deg_s: p.inner_rate_deg_s,
                duration_s: 0.0,
            }]
        }
    } else {
        p.inner_schedule.clone()
    };
    let outer_ramps = RampSpec {
        max_accel_deg_s2: p.max_accel_deg_s2,
        shape: p.ramp_shape,
        first_ramp_s: None,
    };
    let inner_ramps = RampSpec {
        first_ramp_s: p.spin_up_s,
        ..outer_ramps
    };
    let inner = Profile::build(
        p.inner_start_deg,
        p.rest_s,
        &inner_segments,
        &inner_ramps,
        fs,
    );
    let outer = Profile::build(
        p.outer_angle_deg,
        p.rest_s,
        &p.outer_schedule,
        &outer_ramps,
        fs,
    );
    // Sequential, before the chunk-parallel kernel: independent of the thread count.
    let jitter = (p.table_jitter_arcsec > 0.0).then(|| {
        TableJitter::generate(
            p.table_jitter_arcsec * ARCSEC,
            p.table_jitter_tau_s,
            fs,
            rows,
            p.delay_s,
            p.seed,
        )
    });

    let s_rad = p.pulse_weight_arcsec.map(|s| s * ARCSEC);
    let gamma = p.misalignment_arcsec.map(|g| g * ARCSEC);
    let km = km_matrix(p.sf_error_ppm.map(|k| k * 1e-6), gamma);
    // The IMU's tilt against the rotation axis turns body vectors before anything else.
    let mount = (p.mount_tilt_arcsec != [0.0; 2]).then(|| {
        let [tx, ty] = p.mount_tilt_arcsec.map(|t| t * ARCSEC);
        transpose(&mat_mul(&rot_x(tx), &rot_y(ty)))
    });
    let mut gyro_map = mat_mul(&C_B_A, &km);
    if let Some(m) = &mount {
        gyro_map = mat_mul(&gyro_map, m);
    }
    for (i, row) in gyro_map.iter_mut().enumerate() {
        for x in row.iter_mut() {
            *x *= 1.0 + p.gyro_sf_error_ppm[i] * 1e-6;
            *x /= s_rad[i];
        }
    }
    let mut acc_map = C_B_A;
    if p.acc_sf_error_ppm != [0.0; 3] || p.acc_misalignment_arcsec != [0.0; 6] {
        let m = p.acc_misalignment_arcsec.map(|x| x * ARCSEC);
        let k = p.acc_sf_error_ppm.map(|x| x * 1e-6);
        let e = [
            [1.0 + k[0], m[0], m[1]],
            [m[2], 1.0 + k[1], m[3]],
            [m[4], m[5], 1.0 + k[2]],
        ];
        acc_map = mat_mul(&e, &acc_map);
    }
    if let Some(m) = &mount {
        acc_map = mat_mul(&acc_map, m);
    }
    // Turntable errors: phases drawn from their own stream, so every other draw is unchanged.
    let mut trng = stream(p.seed, purpose::TABLE_ERRORS, 0);
    let enc_phase: [[f64; 2]; 2] =
        std::array::from_fn(|_| std::array::from_fn(|_| TAU * trng.random::<f64>()));
    let wobble_phase = TAU * trng.random::<f64>();
    let encoder_error = enc_phase.map(|ph| EncoderError {
        terms: std::array::from_fn(|k| (p.encoder_error_arcsec[k] * ARCSEC, ph[k])),
    });
    let wobble = (p.wobble_arcsec > 0.0).then_some(Wobble {
        amplitude_rad: p.wobble_arcsec * ARCSEC,
        harmonic: p.wobble_harmonic,
        phase_rad: wobble_phase,
    });
    let table_errors = TableErrors::new(
        p.axis_nonorthogonality_arcsec * ARCSEC,
        wobble,
        p.lever_arm_m,
    );
    // Scale factor versus rate: lock-in and run scatter in rate-biased mode only.
    let lock_in_deg_s = if rate_biased { p.lock_in_deg_s } else { 0.0 };
    let mut sf_runs: Vec<ScaleFactorRun> = Vec::new();
    if rate_biased && p.sf_run_scatter_ppm != [0.0; 2] {
        let mut rrng = stream(p.seed, purpose::SF_RUNS, 0);
        for (start, end, w) in scale_model::runs_of(&inner.pieces, rows as u64, dt) {
            let rate = w / DEG;
            let sigma = scale_model::run_sigma_ppm(p.sf_run_scatter_ppm, rate);
            sf_runs.push(ScaleFactorRun {
                start_row: start,
                end_row: end,
                t_start_s: start as f64 * dt,
                t_end_s: end as f64 * dt,
                max_rate_deg_s: rate,
                sigma_ppm: sigma,
                offset_ppm: std::array::from_fn(|_| sigma * normal(&mut rrng)),
            });
        }
    }
    let scale = ScaleModel {
        lock_in: lock_in_deg_s * DEG,
        threshold: p.rate_bias_threshold_deg_s * DEG,
        pulse_weight: s_rad,
        drift_per_s: p.sf_drift_ppm * 1e-6 / run_s,
        runs: sf_runs
            .iter()
            .map(|r| (r.start_row, r.end_row, r.offset_ppm.map(|x| x * 1e-6)))
            .collect(),
    };
    let eps_a = mat_vec(&C_B_A, p.bprime_bias_deg_h.map(|e| e * DEG_PER_H));
    let const_rate: [f64; 3] =
        std::array::from_fn(|i| (eps_a[i] + p.bias_deg_h[i] * DEG_PER_H) / s_rad[i]);
    let trend = trend_on.then(|| {
        (
            std::array::from_fn(|i| p.trend_amplitude_deg_h[i] * DEG_PER_H / s_rad[i]),
            std::array::from_fn(|i| p.trend_slope_deg_h[i] * DEG_PER_H / s_rad[i]),
        )
    });
    let ctx_harm: Vec<(usize, [f64; 3], [f64; 3])> = harmonics
        .iter()
        .map(|h| {
            let ac = std::array::from_fn(|i| {
                h.amplitude_deg_h[i] * DEG_PER_H * h.phase_rad[i].cos() / s_rad[i]
            });
            let asn = std::array::from_fn(|i| {
                h.amplitude_deg_h[i] * DEG_PER_H * h.phase_rad[i].sin() / s_rad[i]
            });
            (h.k as usize, ac, asn)
        })
        .collect();
    let hkmax = harmonics.iter().map(|h| h.k as usize).max().unwrap_or(0);
    let g = normal_gravity(p.latitude_deg, p.height_m);
    let grid_len = (rows - 1) / SLOW_STEP + 2;
    let grid_dt = SLOW_STEP as f64 * dt;
    let mut slow: [Vec<f64>; 3] = Default::default();
    slow.par_iter_mut().enumerate().for_each(|(i, v)| {
        let terms = instability_terms(
            p.bias_instability_model,
            p.bias_instability_deg_h[i] * DEG_PER_H / s_rad[i],
            p.bias_instability_tau_s,
            grid_dt,
        );
        let rrw_step = p.rrw_deg_h_rth[i] * DEG_PER_H_RTH * grid_dt.sqrt() / s_rad[i];
        *v = slow_grid(&terms, rrw_step, grid_len, p.seed, i);
    });
    let ctx = Ctx {
        dt,
        inner,
        outer,
        ripple: RippleModel::new(&ripple, p.inner_start_deg * DEG),
        jitter,
        w_enu: earth_rate_enu(p.latitude_deg),
        g,
        gyro_map,
        const_rate,
        trend,
        thermal_tau: p.thermal_tau_s,
        run_s,
        harmonics: ctx_harm,
        hkmax,
        arw_std: std::array::from_fn(|i| arw[i] * DEG_PER_RTH * dt.sqrt() / s_rad[i]),
        slow,
        acc_map,
        table_errors,
        scale: (!scale.is_identity()).then_some(scale),
        encoder_error: encoder_error
            .iter()
            .any(|e| !e.is_zero())
            .then_some(encoder_error),
        acc: p.accelerometers.then(|| AccCtx {
            vrw_std: p.acc_vrw_ug_rthz * MICRO_G * dt.sqrt(),
            bias: p.acc_bias_ug.map(|b| b * MICRO_G),
        }),
        delay: p.delay_s,
        enc_res: p.encoder_resolution_deg,
        enc_noise: p.encoder_noise_deg,
        temp: (
            p.temperature_start_degc,
            if trend_on {
                p.temperature_rise_degc
            } else {
                0.0
            },
        ),
        seed: p.seed,
    };

    // Pass 1: chunk-parallel deterministic signals + white noise.
    let mut gyro: [Vec<i64>; 3] = std::array::from_fn(|_| vec![0i64; rows]);
    let mut acc: Option<[Vec<f64>; 3]> = p
        .accelerometers
        .then(|| std::array::from_fn(|_| vec![0.0; rows]));
    let mut inner_deg = vec![0.0; rows];
    let mut outer_deg = vec![0.0; rows];
    let mut temp = vec![0.0; rows];
    {
        let [ga, gb, gc] = &mut gyro;
        let mut it_g0 = ga.chunks_mut(CHUNK);
        let mut it_g1 = gb.chunks_mut(CHUNK);
        let mut it_g2 = gc.chunks_mut(CHUNK);
        let mut it_acc = acc.as_mut().map(|[a, b, c]| {
            (
                a.chunks_mut(CHUNK),
                b.chunks_mut(CHUNK),
                c.chunks_mut(CHUNK),
            )
        });
        let mut it_in = inner_deg.chunks_mut(CHUNK);
        let mut it_out = outer_deg.chunks_mut(CHUNK);
        let mut it_t = temp.chunks_mut(CHUNK);
        let mut outs = Vec::with_capacity(rows.div_ceil(CHUNK));
        for index in 0..rows.div_ceil(CHUNK) {
            outs.push(ChunkOut {
                index,
                start: index * CHUNK,
                gyro: [
                    it_g0.next().unwrap(),
                    it_g1.next().unwrap(),
                    it_g2.next().unwrap(),
                ],
                acc: it_acc
                    .as_mut()
                    .map(|(a, b, c)| [a.next().unwrap(), b.next().unwrap(), c.next().unwrap()]),
                inner: it_in.next().unwrap(),
                outer: it_out.next().unwrap(),
                temp: it_t.next().unwrap(),
            });
        }
        outs.into_par_iter().for_each(|o| ctx.fill(o));
    }

    // Pass 2: per-sensor carried quantisation (sequential per sensor, parallel across sensors).
    let seed = p.seed;
    let quantum = p.acc_quantum_m_s;
    rayon::join(
        || {
            gyro.par_iter_mut().enumerate().for_each(|(i, v)| {
                if p.dither_scramble {
                    let mut rng = stream(seed, purpose::DITHER, i as u64);
                    quantise_gyro_dithered(v, counter_phase[i], &mut rng);
                } else {
                    quantise_gyro(v, counter_phase[i]);
                }
            });
        },
        || {
            if let Some(a) = acc.as_mut() {
                a.par_iter_mut()
                    .enumerate()
                    .for_each(|(i, v)| quantise_acc(v, quantum, acc_phase[i]));
            }
        },
    );

    // Drops.
    let mut dropped: Vec<usize> = p.dropped_rows.clone();
    if p.drop_rate_per_hour > 0.0 {
        let prob = p.drop_rate_per_hour / 3600.0 * dt;
        let mut rng = stream(seed, purpose::DROPS, 0);
        dropped.extend((0..rows).filter(|_| rng.random::<f64>() < prob));
    }
    dropped.sort_unstable();
    dropped.dedup();

    let mut time = vec![0.0; rows];
    time.par_chunks_mut(CHUNK).enumerate().for_each(|(c, ch)| {
        for (j, t) in ch.iter_mut().enumerate() {
            *t = (c * CHUNK + j + 1) as f64 / fs;
        }
    });
    if !dropped.is_empty() {
        remove_rows(&mut time, &dropped);
        for v in &mut gyro {
            remove_rows(v, &dropped);
        }
        if let Some(a) = acc.as_mut() {
            for v in a {
                remove_rows(v, &dropped);
            }
        }
        remove_rows(&mut inner_deg, &dropped);
        remove_rows(&mut outer_deg, &dropped);
        remove_rows(&mut temp, &dropped);
    }

    let fmt_f = |x: f64| format!("{x}");
    let description = if p.description.is_empty() {
        format!(
            "sagnac simulator: seed {}, {} mode, {} s at {} Hz, inner rate {} deg/s, outer angle {} deg",
            p.seed,
            mode.as_str(),
            run_s,
            fs,
            inner_segments.first().map_or(0.0, |s| s.rate_deg_s),
            p.outer_angle_deg
        )
    } else {
        p.description.clone()
    };
    let metadata = vec![
        ("sample_rate_hz".to_string(), fmt_f(fs)),
        (
            "pulse_weight_arcsec".to_string(),
            p.pulse_weight_arcsec
                .iter()
                .map(|x| fmt_f(*x))
                .collect::<Vec<_>>()
                .join(","),
        ),
        ("mode".to_string(), mode.as_str().to_string()),
        ("latitude_deg".to_string(), fmt_f(p.latitude_deg)),
        ("height_m".to_string(), fmt_f(p.height_m)),
        ("description".to_string(), description),
    ];

    let truth = Truth {
        params: p.clone(),
        mode,
        sample_rate_hz: fs,
        rows_generated: rows,
        rows_written: time.len(),
        latitude_deg: p.latitude_deg,
        gravity_m_s2: g,
        pulse_weight_arcsec: p.pulse_weight_arcsec,
        initial_counter_phase: counter_phase,
        arw_deg_rth: arw,
        bias_deg_h: p.bias_deg_h,
        bias_instability_deg_h: p.bias_instability_deg_h,
        bias_instability_tau_s: p.bias_instability_tau_s,
        bias_instability_model: p.bias_instability_model,
        rrw_deg_h_rth: p.rrw_deg_h_rth,
        temperature_trend: trend_on,
        trend_amplitude_deg_h: if trend_on {
            p.trend_amplitude_deg_h
        } else {
            [0.0; 3]
        },
        trend_slope_deg_h: if trend_on {
            p.trend_slope_deg_h
        } else {
            [0.0; 3]
        },
        trend_run_s: run_s,
        thermal_tau_s: p.thermal_tau_s,
        temperature_start_degc: p.temperature_start_degc,
        temperature_rise_degc: ctx.temp.1,
        harmonics,
        rate_ripple: ripple,
        sf_error_ppm: p.sf_error_ppm,
        misalignment_arcsec: p.misalignment_arcsec,
        bprime_bias_deg_h: p.bprime_bias_deg_h,
        bprime_bias_on_gyros_deg_h: eps_a.map(|x| x / DEG_PER_H),
        delay_s: p.delay_s,
        encoder_resolution_deg: p.encoder_resolution_deg,
        encoder_noise_deg: p.encoder_noise_deg,
        table_jitter_arcsec: p.table_jitter_arcsec,
        table_jitter_tau_s: p.table_jitter_tau_s,
        dither_scramble: p.dither_scramble,
        spin_up_s: p.spin_up_s,
        ramp_shape: p.ramp_shape,
        inner_profile: ctx.inner.truth(fs, run_s),
        outer_profile: ctx.outer.truth(fs, run_s),
        earth_rate_at_rest_deg_h: earth_rate_on_gyros_deg_h(
            p.latitude_deg,
            p.outer_angle_deg,
            p.inner_start_deg,
        ),
        earth_rate_rotating_mean_deg_h: earth_rate_on_gyros_rotating_mean_deg_h(
            p.latitude_deg,
            p.outer_angle_deg,
        ),
        accelerometers: p.accelerometers,
        acc_vrw_ug_rthz: p.acc_vrw_ug_rthz,
        acc_quantum_m_s: p.acc_quantum_m_s,
        acc_bias_ug: p.acc_bias_ug,
        acc_initial_phase: acc_phase,
        dropped_rows: dropped,
        lock_in_deg_s,
        sf_runs,
        wobble,
        encoder_error_phase_rad: enc_phase,
    };

    Ok(Recording {
        time,
        gyro,
        acc,
        inner_angle_deg: inner_deg,
        outer_angle_deg: outer_deg,
        temperature_degc: temp,
        metadata,
        truth,
        table_jitter: ctx.jitter,
    })
}

/// Bias instability plus rate random walk (pulses/s) at the grid instants `m * SLOW_STEP / fs`:
/// exact discrete Gauss-Markov / random-walk steps on the grid, linearly interpolated by the
/// kernel. Empty when both are off.
fn slow_grid(
    gm: &[(f64, f64, f64)],
    rrw_step: f64,
    len: usize,
    seed: u64,
    gyro: usize,
) -> Vec<f64> {
    if gm.is_empty() && rrw_step == 0.0 {
        return Vec::new();
    }
    let mut rng = stream(seed, purpose::GYRO_SLOW, gyro as u64);
    let mut x: Vec<f64> = gm.iter().map(|&(_, _, s0)| s0 * normal(&mut rng)).collect();
    let mut r = 0.0;
    let mut out = Vec::with_capacity(len);
    out.push(x.iter().sum());
    for _ in 1..len {
        let mut s = 0.0;
        for (xi, &(phi, q, _)) in x.iter_mut().zip(gm) {
            *xi = phi * *xi + q * normal(&mut rng);
            s += *xi;
        }
        if rrw_step > 0.0 {
            r += rrw_step * normal(&mut rng);
        }
        out.push(s + r);
    }
    out
}

/// Converts continuous increments (pulses, stored as f64 bits) into pulse counts by carried
/// quantisation, starting from the counter fraction `phase`.
fn quantise_gyro(v: &mut [i64], phase: f64) {
    let mut q = Quantiser::new(phase);
    for slot in v.iter_mut() {
        *slot = q.step(f64::from_bits(*slot as u64));
    }
}

/// [`quantise_gyro`] with every reading, the latch at `t = 0` included, taken at an
/// independent uniform offset `u` of a pulse: reading `floor(angle + u)`, which is unbiased for
/// the angle, with an error independent from reading to reading. The row's count is the
/// difference of consecutive readings.
fn quantise_gyro_dithered(v: &mut [i64], phase: f64, rng: &mut rand_chacha::ChaCha8Rng) {
    let mut q = Quantiser::new(phase);
    let mut whole = 0i64;
    let read = |whole: i64, frac: f64, u: f64| whole + kernel::fast_floor(frac + u) as i64;
    let mut previous = read(0, phase, rng.random::<f64>());
    for slot in v.iter_mut() {
        whole += q.step(f64::from_bits(*slot as u64));
        let reading = read(whole, q.fraction(), rng.random::<f64>());
        *slot = reading - previous;
        previous = reading;
    }
}

/// Carried quantisation of velocity increments (in place, m/s).
fn quantise_acc(v: &mut [f64], quantum: f64, phase: f64) {
    if quantum == 0.0 {
        return;
    }
    let inv = 1.0 / quantum;
    let mut q = Quantiser::new(phase);
    for x in v.iter_mut() {
        *x = q.step(*x * inv) as f64 * quantum;
    }
}

/// Removes the rows at the sorted, unique indices `drops`.
fn remove_rows<T: Copy>(v: &mut Vec<T>, drops: &[usize]) {
    let mut d = 0;
    let mut w = 0;
    for r in 0..v.len() {
        if d < drops.len() && drops[d] == r {
            d += 1;
            continue;
        }
        v[w] = v[r];
        w += 1;
    }
    v.truncate(w);
}
