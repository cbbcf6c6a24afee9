//! Strapdown inertial navigation from body-frame angle and velocity increments: the
//! static-base calibration mechanization of methods.md 3.0 and the free-inertial ENU
//! mechanization of 10.1, PSINS `insupdate` style.
//!
//! Conventions (methods.md 0): n-frame ENU; `C_b^n` maps b to n; attitude error
//! `C~ = (I - [phi x]) C` ([`attitude::attitude_error`]); gravity `g^n = (0, 0, -g)` with the
//! Somigliana `g(L, h)`; Euler angles and heading as in [`attitude`] (heading clockwise from
//! North).
//!
//! Input rows: row `k` holds the increments over `(time[k-1], time[k]]`; row 0's interval
//! starts at `time[0] - cfg.dt`, where the initial state is. Each update takes the samples
//! of [`Algorithm::samples_per_update`] rows (a PSINS "subsample" group) and advances the state
//! by the update's whole interval (the sum of the row intervals, from `time`). Updates never
//! straddle an output row: with a `decimate` that is not a multiple of the update length the
//! update before each output row is shortened to the rows left, which lowers its order. The
//! coning and sculling weights assume equal row intervals within an update.
//!
//! Why the default algorithm is not the two-sample one: see [`coning`]. At 200 Hz on the
//! dual-axis turntable (60 and 6 deg/s, step 3) the two-sample update drifts about the outer
//! axis (3.7e-4 arcsec in 600 s, as `T^4`) and leaves 1.9e-5 m/s North, 19 times the sanity
//! limit of methods.md 9; the four-sample polynomial update leaves 8e-8 m/s and the
//! 1e-5-arcsec pulses' own 1.4e-5 arcsec (the tests measure both).
//!
//! Speed: the four-sample update of four updates at once runs in SIMD lanes (AVX2 where the
//! CPU has it, chosen at run time, with bit-identical results); 14 M rows/s (static) and 11 M (free) on one core
//! in release (`benches/strapdown.rs`), the per-update mechanization included.

// The update kernels are inlined into the AVX2 copy of the navigation loop, where they are
// compiled for AVX2; without the inlining they would run the baseline code inside it.
#![allow(clippy::inline_always)]

pub mod attitude;
pub mod coning;
pub mod earth;
pub mod fine_align;
pub mod mechanization;

#[cfg(test)]
pub(crate) mod tests;

use std::fmt;

use attitude::{Mat3, Vec3, dcm_to_quat, euler_from_dcm, quat_to_dcm};
pub use coning::Poly;
use coning::{LANES, Lanes};
use mechanization::Mechanization;
pub use mechanization::{NavMode, NavState};

/// Coning and sculling algorithm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Algorithm {
    /// Two samples per update: methods.md 3.0's two-sample coning and sculling with the
    /// second-order rotation term ([`coning::two_sample`]).
    TwoSample,
    /// Four samples per update, polynomial rate and specific force (exact for cubics) with
    /// the higher-order terms of the mean rate ([`coning::Poly`]).
    #[default]
    Higher,
}

impl Algorithm {
    /// Rows per update.
    pub fn samples_per_update(self) -> usize {
        match self {
            Algorithm::TwoSample => 2,
            Algorithm::Higher => coning::MAX_SAMPLES,
        }
    }
}

/// Navigation parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavConfig {
    /// Interval of the first row, s: the initial state is at `time[0] - dt`.
    pub dt: f64,
    /// Initial latitude, deg, in `(-90, 90)`.
    pub latitude_deg: f64,
    /// Initial longitude, deg.
    pub longitude_deg: f64,
    /// Height, m (held in both modes).
    pub height_m: f64,
    /// Initial velocity, ENU, m/s (in `Free` mode the vertical component is held at zero).
    pub initial_velocity_enu: Vec3,
    pub mode: NavMode,
    pub algorithm: Algorithm,
}

impl NavConfig {
    /// Static mode, the default algorithm, zero initial velocity.
    pub fn new(dt: f64, latitude_deg: f64, longitude_deg: f64, height_m: f64) -> Self {
        Self {
            dt,
            latitude_deg,
            longitude_deg,
            height_m,
            initial_velocity_enu: [0.0; 3],
            mode: NavMode::Static,
            algorithm: Algorithm::Higher,
        }
    }
}

/// Decimated navigation output: one row at the end of every `decimate` input rows.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NavOutput {
    /// `time` of the row the output follows, s.
    pub time: Vec<f64>,
    /// Velocity, m/s.
    pub v_e: Vec<f64>,
    pub v_n: Vec<f64>,
    pub v_u: Vec<f64>,
    /// Euler angles of `C_b^n`, deg (see [`attitude`]): roll in `(-180, 180]`, pitch in
    /// `[-90, 90]`, heading clockwise from North in `[0, 360)`.
    pub roll_deg: Vec<f64>,
    pub pitch_deg: Vec<f64>,
    pub heading_deg: Vec<f64>,
    pub lat_deg: Vec<f64>,
    pub lon_deg: Vec<f64>,
    pub h_m: Vec<f64>,
    /// The attitude quaternion of `C_b^n` (scalar first), which unlike the Euler angles keeps
    /// full precision at any attitude.
    pub q_bn: Vec<[f64; 4]>,
}

impl NavOutput {
    /// Empties every column, keeping the allocations.
    pub fn clear(&mut self) {
        for c in self.scalar_columns() {
            c.clear();
        }
        self.q_bn.clear();
    }

    /// Every column but the quaternions.
    fn scalar_columns(&mut self) -> [&mut Vec<f64>; 10] {
        [
            &mut self.time,
            &mut self.v_e,
            &mut self.v_n,
            &mut self.v_u,
            &mut self.roll_deg,
            &mut self.pitch_deg,
            &mut self.heading_deg,
            &mut self.lat_deg,
            &mut self.lon_deg,
            &mut self.h_m,
        ]
    }

    pub fn len(&self) -> usize {
        self.time.len()
    }

    pub fn is_empty(&self) -> bool {
        self.time.is_empty()
    }

    fn reserve(&mut self, rows: usize) {
        for c in self.scalar_columns() {
            c.reserve(rows);
        }
        self.q_bn.reserve(rows);
    }

    fn push(&mut self, time: f64, s: &NavState) {
        let c = quat_to_dcm(s.q_bn);
        let (roll, pitch, heading) = euler_from_dcm(&c);
        self.time.push(time);
        self.v_e.push(s.v_enu[0]);
        self.v_n.push(s.v_enu[1]);
        self.v_u.push(s.v_enu[2]);
        self.roll_deg.push(roll.to_degrees());
        self.pitch_deg.push(pitch.to_degrees());
        self.heading_deg.push(heading.to_degrees());
        self.lat_deg.push(s.lat.to_degrees());
        self.lon_deg.push(s.lon.to_degrees());
        self.h_m.push(s.h);
        self.q_bn.push(s.q_bn);
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum NavError {
    /// An input column's length differs from `time`'s.
    LengthMismatch {
        column: &'static str,
        len: usize,
        expected: usize,
    },
    /// A value is NaN or infinite.
    NonFinite { column: &'static str, row: usize },
    /// `time[row]` is not after `time[row - 1]`.
    TimeNotIncreasing {
        row: usize,
        time: f64,
        previous: f64,
    },
    /// A configuration value is out of range.
    InvalidParameter {
        name: &'static str,
        value: f64,
        expected: &'static str,
    },
    /// The initial attitude is not a rotation matrix: `max |C C^T - I|` or `|det C - 1|`.
    InitialAttitude { deviation: f64 },
}

impl fmt::Display for NavError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::LengthMismatch {
                column,
                len,
                expected,
            } => write!(f, "column {column} has {len} rows, time has {expected}"),
            Self::NonFinite { column, row } => write!(f, "{column}[{row}] is not finite"),
            Self::TimeNotIncreasing {
                row,
                time,
                previous,
            } => write!(
                f,
                "time[{row}] = {time} is not after the previous row's {previous}"
            ),
            Self::InvalidParameter {
                name,
                value,
                expected,
            } => write!(f, "{name} = {value}: expected {expected}"),
            Self::InitialAttitude { deviation } => write!(
                f,
                "the initial attitude is not a rotation matrix (deviation {deviation:e})"
            ),
        }
    }
}

impl std::error::Error for NavError {}

/// The initial attitude may deviate from a rotation by this much (entries of `C C^T - I` and
/// `det C - 1`); its quaternion (Shepperd's method) is normalised.
const ROTATION_TOLERANCE: f64 = 1e-6;

const DTHETA: [&str; 3] = ["dtheta_x", "dtheta_y", "dtheta_z"];
const DV: [&str; 3] = ["dv_x", "dv_y", "dv_z"];

#[allow(clippy::needless_bitwise_bool)] // `&` keeps the row loop free of branches
fn check_inputs(
    cfg: &NavConfig,
    initial_c_b_n: &Mat3,
    dtheta: [&[f64]; 3],
    dv: [&[f64]; 3],
    time: &[f64],
    decimate: usize,
) -> Result<(), NavError> {
    let param = |name, value: f64, ok: bool, expected| {
        if ok {
            Ok(())
        } else {
            Err(NavError::InvalidParameter {
                name,
                value,
                expected,
            })
        }
    };
    param(
        "dt",
        cfg.dt,
        cfg.dt.is_finite() && cfg.dt > 0.0,
        "a finite positive interval",
    )?;
    param(
        "latitude_deg",
        cfg.latitude_deg,
        cfg.latitude_deg > -90.0 && cfg.latitude_deg < 90.0,
        "a latitude in (-90, 90)",
    )?;
    param(
        "longitude_deg",
        cfg.longitude_deg,
        cfg.longitude_deg.is_finite(),
        "a finite longitude",
    )?;
    param(
        "height_m",
        cfg.height_m,
        cfg.height_m.is_finite() && cfg.height_m > -1e6 && cfg.height_m < 1e8,
        "a height between -1e6 and 1e8 m",
    )?;
    for (i, v) in cfg.initial_velocity_enu.iter().enumerate() {
        param(
            [
                "initial_velocity_e",
                "initial_velocity_n",
                "initial_velocity_u",
            ][i],
            *v,
            v.is_finite(),
            "a finite velocity",
        )?;
    }
    param(
        "decimate",
        decimate as f64,
        decimate > 0,
        "at least one row per output row",
    )?;
    let c = initial_c_b_n;
    let mut deviation: f64 = 0.0;
    for i in 0..3 {
        for j in 0..3 {
            let x: f64 = (0..3).map(|k| c[i][k] * c[j][k]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            // NaN-safe: a non-finite matrix gives a NaN deviation, refused below.
            deviation = if (x - want).abs() > deviation || x.is_nan() {
                (x - want).abs()
            } else {
                deviation
            };
        }
    }
    let det = c[0][0] * (c[1][1] * c[2][2] - c[1][2] * c[2][1])
        - c[0][1] * (c[1][0] * c[2][2] - c[1][2] * c[2][0])
        + c[0][2] * (c[1][0] * c[2][1] - c[1][1] * c[2][0]);
    let deviation = deviation.max((det - 1.0).abs());
    if deviation.is_nan() || deviation > ROTATION_TOLERANCE {
        return Err(NavError::InitialAttitude { deviation });
    }
    let n = time.len();
    for (cols, names) in [(dtheta, DTHETA), (dv, DV)] {
        for (col, name) in cols.iter().zip(names) {
            if col.len() != n {
                return Err(NavError::LengthMismatch {
                    column: name,
                    len: col.len(),
                    expected: n,
                });
            }
        }
    }
    for (cols, names) in [(dtheta, DTHETA), (dv, DV)] {
        for (col, name) in cols.iter().zip(names) {
            if let Some(row) = first_non_finite(col) {
                return Err(NavError::NonFinite { column: name, row });
            }
        }
    }
    if let Some(row) = first_non_finite(time) {
        return Err(NavError::NonFinite {
            column: "time",
            row,
        });
    }
    // Branch-free first (the usual increasing case), then the search.
    if !time.windows(2).fold(true, |ok, w| ok & (w[1] > w[0]))
        && let Some(row) = (1..n).find(|&k| time[k] <= time[k - 1])
    {
        return Err(NavError::TimeNotIncreasing {
            row,
            time: time[row],
            previous: time[row - 1],
        });
    }
    Ok(())
}

#[allow(clippy::needless_bitwise_bool)] // `&` keeps the row loop free of branches
fn first_non_finite(x: &[f64]) -> Option<usize> {
    // A branch-free pass first (the usual all-finite case), then the search.
    if x.iter().fold(true, |ok, v| ok & v.is_finite()) {
        None
    } else {
        x.iter().position(|v| !v.is_finite())
    }
}

/// Navigates from `initial_c_b_n` (`C_b^n` at `time[0] - cfg.dt`) through the body-frame
/// angle increments `dtheta` (rad) and velocity increments `dv` (m/s) of the rows of `time`
/// (see the module doc), writing one output row after every `decimate` input rows into `out`
/// (cleared first). Returns the state after the last row (which is output only if the row
/// count is a multiple of `decimate`).
pub fn navigate(
    cfg: &NavConfig,
    initial_c_b_n: &Mat3,
    dtheta: [&[f64]; 3],
    dv: [&[f64]; 3],
    time: &[f64],
    decimate: usize,
    out: &mut NavOutput,
) -> Result<NavState, NavError> {
    out.clear();
    check_inputs(cfg, initial_c_b_n, dtheta, dv, time, decimate)?;
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return Ok(unsafe { run_avx2(cfg, initial_c_b_n, dtheta, dv, time, decimate, out) });
    }
    Ok(run(cfg, initial_c_b_n, dtheta, dv, time, decimate, out))
}

/// [`run`] compiled for AVX2: the [`Lanes`] of four updates fill one register instead of two.
/// No FMA is enabled, so the results are the same to the bit.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn run_avx2(
    cfg: &NavConfig,
    initial_c_b_n: &Mat3,
    dtheta: [&[f64]; 3],
    dv: [&[f64]; 3],
    time: &[f64],
    decimate: usize,
    out: &mut NavOutput,
) -> NavState {
    run(cfg, initial_c_b_n, dtheta, dv, time, decimate, out)
}

/// The navigation loop on checked inputs.
#[inline(always)]
fn run(
    cfg: &NavConfig,
    initial_c_b_n: &Mat3,
    dtheta: [&[f64]; 3],
    dv: [&[f64]; 3],
    time: &[f64],
    decimate: usize,
    out: &mut NavOutput,
) -> NavState {
    let mut v0 = cfg.initial_velocity_enu;
    if cfg.mode == NavMode::Free {
        v0[2] = 0.0;
    }
    let state = NavState {
        q_bn: dcm_to_quat(initial_c_b_n),
        v_enu: v0,
        lat: cfg.latitude_deg.to_radians(),
        lon: cfg.longitude_deg.to_radians(),
        h: cfg.height_m,
    };
    let n = time.len();
    out.reserve(n / decimate);
    let mut mech = Mechanization::new(state, cfg.mode);
    let per_update = cfg.algorithm.samples_per_update();
    let polys: Vec<Poly> = match cfg.algorithm {
        Algorithm::Higher => (1..=per_update).map(Poly::new).collect(),
        Algorithm::TwoSample => Vec::new(),
    };
    let mut t_prev = time.first().map_or(0.0, |t| t - cfg.dt);
    let mut k = 0;
    let mut th = [[0.0; 3]; coning::MAX_SAMPLES];
    let mut vv = [[0.0; 3]; coning::MAX_SAMPLES];
    while k < n {
        let left = (decimate - k % decimate).min(n - k);
        if cfg.algorithm == Algorithm::Higher && left >= LANES * coning::MAX_SAMPLES {
            // LANES full updates at once (independent until the mechanization).
            const M: usize = coning::MAX_SAMPLES;
            let lanes = |x: [&[f64]; 3], j: usize| -> [Lanes; 3] {
                std::array::from_fn(|c| Lanes(std::array::from_fn(|l| x[c][k + M * l + j])))
            };
            let th: [[Lanes; 3]; M] = std::array::from_fn(|j| lanes(dtheta, j));
            let vv: [[Lanes; 3]; M] = std::array::from_fn(|j| lanes(dv, j));
            let (phi, dv_sf) = polys[M - 1].update_n::<M, Lanes>(&th, &vv);
            for l in 0..LANES {
                let t_end = time[k + M * l + M - 1];
                mech.update(
                    [phi[0].0[l], phi[1].0[l], phi[2].0[l]],
                    [dv_sf[0].0[l], dv_sf[1].0[l], dv_sf[2].0[l]],
                    t_end - t_prev,
                );
                t_prev = t_end;
            }
            k += LANES * M;
        } else {
            let m = per_update.min(left);
            for j in 0..m {
                th[j] = [dtheta[0][k + j], dtheta[1][k + j], dtheta[2][k + j]];
                vv[j] = [dv[0][k + j], dv[1][k + j], dv[2][k + j]];
            }
            let (phi, dv_sf) = match cfg.algorithm {
                Algorithm::TwoSample => coning::two_sample(&th[..m], &vv[..m]),
                Algorithm::Higher => polys[m - 1].update(&th[..m], &vv[..m]),
            };
            let t_end = time[k + m - 1];
            mech.update(phi, dv_sf, t_end - t_prev);
            t_prev = t_end;
            k += m;
        }
        if k % decimate == 0 {
            out.push(t_prev, &mech.state);
        }
    }
    mech.state
}
