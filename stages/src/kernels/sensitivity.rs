//! Velocity-error sensitivities of a static-base navigation to the rate-biased gyro errors
//! (methods.md 3.0, "Sensitivity regressors"): the matrix `Psi = d(phi, dv) / dx` propagated
//! with the same compensated increments and the same computed attitude the navigation uses,
//! so that the navigation's velocity error is `dv(t) = Psi^v(t) x` to first order in `x`.
//!
//! ```text
//! G_k columns (d dtheta_k / dx):  dK_x:(dth_x,0,0)  dK_y:(0,dth_y,0)  dK_z:(0,0,dth_z)
//!                                 gamma_xz:(dth_z,0,0) gamma_yx:(0,dth_x,0) gamma_yz:(0,dth_z,0)
//!                                 gamma_zx:(0,0,dth_x) gamma_zy:(0,0,dth_y)
//!                                 eps_j: dt e_j;   phi_0 columns: Psi^phi_0 = I
//! Psi^phi_k = Psi^phi_{k-1} - [w_ie x] Psi^phi_{k-1} dt - C_bar_k G_k     (C_bar = (C_{k-1} + C_k) / 2)
//! Psi^v_k   = Psi^v_{k-1} + ([f^n_k x] (Psi^phi_{k-1} + Psi^phi_k) / 2 - 2 [w_ie x] Psi^v_{k-1}) dt
//! ```
//!
//! Sign conventions: the data carry the errors `x` as `dtheta_hat = dtheta + G x` (methods.md
//! 1.2 to first order: `K M ~ I + diag(dK) + Gamma`, plus `eps dt`); the attitude error is the
//! phi-angle of methods.md 0 (`C~ = (I - [phi x]) C`, so `phi' = -C dtheta_error`); the
//! specific force error in n is `[f^n x] phi`. An estimate of `x` from these regressors is a
//! correction to add to the calibration the data were compensated with.
//!
//! Why a numeric propagation and not the closed forms of methods.md 3.1 and 3.3: those neglect
//! the Earth rate, which moves `dK_z`'s large signal into North (12.8: `eps_z` off by 1.5 %),
//! and they assume constant rates from `t = 0`; the propagation covers rest, ramps, reversals
//! and Earth coupling. The closed forms are this module's test oracle.
//!
//! The attitude: `C_k` by the two-sample update of methods.md 3.0 over pairs of rows (the
//! row inside a pair by its own single-sample step), with the Earth-rate turn of the n-frame.
//! Its error (3.7e-4 arcsec in 600 s on the dual-axis turntable) changes the regressors by a
//! relative 2e-9: nothing. `f^n_k = C_bar_k dv_k / dt`, the row's mean specific force.

use crate::kernels::simulate::geometry::{ARCSEC, DEG_PER_H, mat_vec};
use crate::kernels::strapdown::attitude::{
    Mat3, Quat, Vec3, cross, quat_mul, quat_normalize, quat_to_dcm, rotvec_to_quat,
};

/// A parameter the regressors are for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Parameter {
    /// Scale-factor error of b-frame axis 0, 1, 2, ppm.
    ScaleFactor(usize),
    /// Misalignment `gamma_ij` (sensitivity of virtual gyro `i` to rate about `j`), arcsec.
    Misalignment(usize, usize),
    /// Bias of b-frame axis 0, 1, 2, deg/h.
    Bias(usize),
    /// Initial attitude error about n-frame axis 0 (E), 1 (N), 2 (U), arcsec.
    InitialAttitude(usize),
}

/// Every parameter, in the order of methods.md's tables, with its name and unit.
pub const PARAMETERS: [(&str, Parameter, &str); 14] = [
    ("dK_x", Parameter::ScaleFactor(0), "ppm"),
    ("dK_y", Parameter::ScaleFactor(1), "ppm"),
    ("dK_z", Parameter::ScaleFactor(2), "ppm"),
    ("gamma_xz", Parameter::Misalignment(0, 2), "arcsec"),
    ("gamma_yx", Parameter::Misalignment(1, 0), "arcsec"),
    ("gamma_yz", Parameter::Misalignment(1, 2), "arcsec"),
    ("gamma_zx", Parameter::Misalignment(2, 0), "arcsec"),
    ("gamma_zy", Parameter::Misalignment(2, 1), "arcsec"),
    ("eps_x", Parameter::Bias(0), "deg/h"),
    ("eps_y", Parameter::Bias(1), "deg/h"),
    ("eps_z", Parameter::Bias(2), "deg/h"),
    ("phi_E0", Parameter::InitialAttitude(0), "arcsec"),
    ("phi_N0", Parameter::InitialAttitude(1), "arcsec"),
    ("phi_U0", Parameter::InitialAttitude(2), "arcsec"),
];

/// The parameter of a name in [`PARAMETERS`].
pub fn parameter(name: &str) -> Option<(Parameter, &'static str)> {
    PARAMETERS
        .iter()
        .find(|(n, _, _)| *n == name)
        .map(|(_, p, u)| (*p, *u))
}

impl Parameter {
    /// The parameter's unit in SI (rad, rad/s or 1).
    pub fn unit_si(self) -> f64 {
        match self {
            Parameter::ScaleFactor(_) => 1e-6,
            Parameter::Misalignment(..) | Parameter::InitialAttitude(_) => ARCSEC,
            Parameter::Bias(_) => DEG_PER_H,
        }
    }

    /// `d dtheta / dx` of one row per unit of the parameter, or `None` for an initial attitude.
    fn g_column(self, dtheta: Vec3, dt: f64) -> Option<Vec3> {
        let s = self.unit_si();
        let mut g = [0.0; 3];
        match self {
            Parameter::ScaleFactor(i) => g[i] = dtheta[i] * s,
            Parameter::Misalignment(i, j) => g[i] = dtheta[j] * s,
            Parameter::Bias(i) => g[i] = dt * s,
            Parameter::InitialAttitude(_) => return None,
        }
        Some(g)
    }
}

/// The static-base setting of the propagation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setting {
    /// Row interval, s.
    pub dt: f64,
    /// Earth rate in ENU, rad/s (zero for an Earth-free oracle).
    pub earth_rate: Vec3,
    /// `C_b^n` at the start of the first row.
    pub initial_c_b_n: Mat3,
}

/// Regressors at the output rows: `east[r][j]`, `north[r][j]`, `up[r][j]` are `d v / d x_j`
/// (m/s per unit of parameter `j`) after input row `rows[r]`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Regressors {
    pub rows: Vec<usize>,
    pub east: Vec<Vec<f64>>,
    pub north: Vec<Vec<f64>>,
    pub up: Vec<Vec<f64>>,
}

fn mean(a: &Mat3, b: &Mat3) -> Mat3 {
    std::array::from_fn(|i| std::array::from_fn(|j| 0.5 * (a[i][j] + b[i][j])))
}

/// Propagates the sensitivities of `params` through the compensated b-frame increments
/// (`dtheta` rad, `dv` m/s per row), writing the regressors after every `decimate` rows.
///
/// # Panics
/// If the columns differ in length or `decimate` is 0 (the callers check both).
pub fn propagate(
    setting: &Setting,
    params: &[Parameter],
    dtheta: [&[f64]; 3],
    dv: [&[f64]; 3],
    decimate: usize,
) -> Regressors {
    let n = dtheta[0].len();
    assert!(
        decimate > 0 && dtheta.iter().chain(&dv).all(|c| c.len() == n),
        "checked by the caller"
    );
    let m = params.len();
    let dt = setting.dt;
    let w = setting.earth_rate;
    // Psi^phi and Psi^v, one 3-vector per parameter.
    let mut psi_phi: Vec<Vec3> = params
        .iter()
        .map(|p| match p {
            Parameter::InitialAttitude(i) => {
                let mut e = [0.0; 3];
                e[*i] = p.unit_si();
                e
            }
            _ => [0.0; 3],
        })
        .collect();
    let mut psi_v: Vec<Vec3> = vec![[0.0; 3]; m];
    let mut out = Regressors::default();
    let q_turn = |rows: f64| rotvec_to_quat(w.map(|x| -x * rows * dt));
    let (turn1, turn2) = (q_turn(1.0), q_turn(2.0));
    let mut q_prev: Quat = crate::kernels::strapdown::attitude::dcm_to_quat(&setting.initial_c_b_n);
    let mut c_prev = quat_to_dcm(q_prev);
    // The attitude at the end of each row: pairs by the two-sample update, the first row of a
    // pair by its single-sample step from the pair's start.
    let row_inc = |k: usize| -> Vec3 { [dtheta[0][k], dtheta[1][k], dtheta[2][k]] };
    let mut k = 0;
    while k < n {
        let pair = k + 1 < n;
        let th1 = row_inc(k);
        let (c_mid, q_end) = if pair {
            let th2 = row_inc(k + 1);
            let c1 = cross(th1, th2);
            let phi = std::array::from_fn(|i| th1[i] + th2[i] + 2.0 / 3.0 * c1[i]);
            let q_mid = quat_mul(turn1, quat_mul(q_prev, rotvec_to_quat(th1)));
            let q_end = quat_normalize(quat_mul(turn2, quat_mul(q_prev, rotvec_to_quat(phi))));
            (quat_to_dcm(q_mid), q_end)
        } else {
            let q_end = quat_normalize(quat_mul(turn1, quat_mul(q_prev, rotvec_to_quat(th1))));
            (quat_to_dcm(q_end), q_end)
        };
        let c_end = quat_to_dcm(q_end);
        let rows: &[(usize, &Mat3, &Mat3)] = if pair {
            &[(k, &c_prev, &c_mid), (k + 1, &c_mid, &c_end)]
        } else {
            &[(k, &c_prev, &c_end)]
        };
        for &(row, c0, c1) in rows {
            let c_bar = mean(c0, c1);
            let th = row_inc(row);
            let f_n = mat_vec(&c_bar, [dv[0][row] / dt, dv[1][row] / dt, dv[2][row] / dt]);
            for (j, p) in params.iter().enumerate() {
                let before = psi_phi[j];
                let earth = cross(w, before);
                let mut after: Vec3 = std::array::from_fn(|i| before[i] - earth[i] * dt);
                if let Some(g) = p.g_column(th, dt) {
                    let cg = mat_vec(&c_bar, g);
                    for i in 0..3 {
                        after[i] -= cg[i];
                    }
                }
                let avg: Vec3 = std::array::from_fn(|i| 0.5 * (before[i] + after[i]));
                let fphi = cross(f_n, avg);
                let cor = cross(w, psi_v[j]);
                for i in 0..3 {
                    psi_v[j][i] += (fphi[i] - 2.0 * cor[i]) * dt;
                }
                psi_phi[j] = after;
            }
            if (row + 1) % decimate == 0 {
                out.rows.push(row);
                out.east.push(psi_v.iter().map(|v| v[0]).collect());
                out.north.push(psi_v.iter().map(|v| v[1]).collect());
                out.up.push(psi_v.iter().map(|v| v[2]).collect());
            }
        }
        q_prev = q_end;
        c_prev = c_end;
        k += if pair { 2 } else { 1 };
    }
    out
}

#[cfg(test)]
#[path = "sensitivity_tests.rs"]
mod tests;
