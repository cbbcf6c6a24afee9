//! Turntable imperfections and the lever arm (methods.md sections 1.5 and 9): the kinematics
//! of one Gauss-Legendre node when the table is not the ideal one of the fast path.
//!
//! * Axis non-orthogonality `delta`: the inner axis is tilted by `delta` about the outer
//!   gimbal's y axis, so `C_b^n = R_x(beta) R_y(delta) R_z(theta)` and the body rate of the
//!   table is `(beta_dot cos(delta) cos(theta), -beta_dot cos(delta) sin(theta),
//!   theta_dot + beta_dot sin(delta))`.
//! * Wobble: the inner axis's direction in the outer gimbal frame cones with the inner angle,
//!   `rho_o = w (cos(m theta + phi), sin(m theta + phi), 0)` at harmonic `m` of the inner
//!   angle (a bearing error). In the body frame that is `rho_b = R_z(-theta) rho_o =
//!   w (cos((m-1) theta + phi), sin((m-1) theta + phi), 0)`, so `m = 1` is a constant tilt of
//!   the rotation axis in the body (indistinguishable from a mounting tilt) and `m = 2`, the
//!   default, is the first harmonic that moves the axis in the body. To first order in `w`
//!   (`w ~ 1e-5` rad: the second order is 1e-10 relative) the true attitude is
//!   `C_b^n = C_nominal (I + [rho_b x])`, hence `omega = (I - [rho_b x]) omega_nominal +
//!   rho_b_dot` and `f = (I - [rho_b x]) f_nominal`.
//! * Lever arm `r` (b-frame, from the axes' intersection to the accelerometers' reference
//!   point): `f += omega_pb_dot x r + omega_pb x (omega_pb x r) + 2 omega_ie^b x (omega_pb x r)`
//!   (the Coriolis term of the point's velocity relative to the Earth). The wobble's effect on
//!   the lever-arm terms (about `4 w |omega|^2 |r|`: 0.05 micro-g for 2" at 1 rad/s and 5 cm) is
//!   left out.
//! * Encoder accuracy: the reported angle of each axis carries `sum_k a_k sin(k angle +
//!   phase_k)` for `k = 1, 2` (a once- and twice-per-revolution error of the encoder disc); the
//!   motion itself is not affected.

use std::f64::consts::TAU;

use serde::{Deserialize, Serialize};

/// One node's table state: the inner angle `theta` (its `cos`, `sin` and value, rad), rate and
/// acceleration, and the outer angle's `cos`, `sin`, rate and acceleration.
#[derive(Debug, Clone, Copy)]
pub(super) struct NodeState {
    pub c: f64,
    pub s: f64,
    pub theta: f64,
    pub w_in: f64,
    pub a_in: f64,
    pub cb: f64,
    pub sb: f64,
    pub w_out: f64,
    pub a_out: f64,
}

/// The inner axis's wobble in the outer gimbal frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Wobble {
    /// Amplitude, rad.
    pub amplitude_rad: f64,
    /// Harmonic of the inner angle in the outer gimbal frame.
    pub harmonic: u32,
    pub phase_rad: f64,
}

/// Everything that sends the kernel down its general path.
#[derive(Debug, Clone)]
pub(super) struct TableErrors {
    /// `(sin delta, cos delta)` of the axis non-orthogonality.
    nonorth: (f64, f64),
    wobble: Option<Wobble>,
    lever_arm_m: [f64; 3],
}

impl TableErrors {
    /// `None` when the table is ideal and there is no lever arm (the fast path).
    pub(super) fn new(
        nonorthogonality_rad: f64,
        wobble: Option<Wobble>,
        lever_arm_m: [f64; 3],
    ) -> Option<Self> {
        let wobble = wobble.filter(|w| w.amplitude_rad != 0.0);
        if nonorthogonality_rad == 0.0 && wobble.is_none() && lever_arm_m == [0.0; 3] {
            return None;
        }
        Some(Self {
            nonorth: nonorthogonality_rad.sin_cos(),
            wobble,
            lever_arm_m,
        })
    }

    /// Body rate `omega_ib^b` (rad/s) and specific force `f^b` (m/s^2) at one node, given the
    /// ENU Earth rate and gravity.
    #[inline]
    pub(super) fn node(&self, n: &NodeState, w_enu: [f64; 3], g: f64) -> ([f64; 3], [f64; 3]) {
        let (sd, cd) = self.nonorth;
        // C_n^b v = R_z(-theta) R_y(-delta) R_x(-beta) v.
        let to_body = |v: [f64; 3]| {
            let x = v[0];
            let y = n.cb * v[1] + n.sb * v[2];
            let z = -n.sb * v[1] + n.cb * v[2];
            let (x, z) = (cd * x - sd * z, sd * x + cd * z);
            [n.c * x + n.s * y, -n.s * x + n.c * y, z]
        };
        let wie = to_body(w_enu);
        let mut f = to_body([0.0, 0.0, g]);
        let wpb = [
            n.w_out * cd * n.c,
            -n.w_out * cd * n.s,
            n.w_in + n.w_out * sd,
        ];
        if self.lever_arm_m != [0.0; 3] {
            let r = self.lever_arm_m;
            let wpb_dot = [
                cd * (n.a_out * n.c - n.w_out * n.w_in * n.s),
                -cd * (n.a_out * n.s + n.w_out * n.w_in * n.c),
                n.a_in + n.a_out * sd,
            ];
            let v_rel = cross(wpb, r);
            let centripetal = cross(wpb, v_rel);
            let tangential = cross(wpb_dot, r);
            let coriolis = cross(wie, v_rel);
            for k in 0..3 {
                f[k] += tangential[k] + centripetal[k] + 2.0 * coriolis[k];
            }
        }
        let mut w = [wpb[0] + wie[0], wpb[1] + wie[1], wpb[2] + wie[2]];
        if let Some(wb) = &self.wobble {
            let mu = f64::from(wb.harmonic) - 1.0;
            let (sa, ca) = (mu * n.theta + wb.phase_rad).sin_cos();
            let rho = [wb.amplitude_rad * ca, wb.amplitude_rad * sa, 0.0];
            let rho_dot = [
                -wb.amplitude_rad * mu * n.w_in * sa,
                wb.amplitude_rad * mu * n.w_in * ca,
                0.0,
            ];
            let dw = cross(rho, w);
            let df = cross(rho, f);
            for k in 0..3 {
                w[k] += rho_dot[k] - dw[k];
                f[k] -= df[k];
            }
        }
        (w, f)
    }
}

/// Once- and twice-per-revolution encoder errors of one axis: `(amplitude rad, phase rad)`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(super) struct EncoderError {
    pub terms: [(f64, f64); 2],
}

impl EncoderError {
    pub(super) fn is_zero(&self) -> bool {
        self.terms.iter().all(|t| t.0 == 0.0)
    }

    /// Error (rad) of the reported angle at the true angle `theta` (rad).
    #[inline]
    pub(super) fn at(&self, theta: f64) -> f64 {
        if self.is_zero() {
            return 0.0;
        }
        self.terms
            .iter()
            .enumerate()
            .map(|(i, &(a, ph))| a * ((i + 1) as f64 * theta.rem_euclid(TAU) + ph).sin())
            .sum()
    }
}

#[inline]
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::simulate::geometry::{ARCSEC, earth_rate_enu};

    fn rx(a: f64) -> [[f64; 3]; 3] {
        let (s, c) = a.sin_cos();
        [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]
    }
    fn ry(a: f64) -> [[f64; 3]; 3] {
        let (s, c) = a.sin_cos();
        [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    }
    fn rz(a: f64) -> [[f64; 3]; 3] {
        let (s, c) = a.sin_cos();
        [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    }
    fn mm(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
        let mut o = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                o[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
            }
        }
        o
    }
    fn tr(a: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
        let mut o = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                o[i][j] = a[j][i];
            }
        }
        o
    }
    fn mv(a: &[[f64; 3]; 3], v: [f64; 3]) -> [f64; 3] {
        std::array::from_fn(|i| (0..3).map(|k| a[i][k] * v[k]).sum())
    }
    /// Rotation by the vector `v` (Rodrigues), exact.
    fn rot(v: [f64; 3]) -> [[f64; 3]; 3] {
        let a = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        if a == 0.0 {
            return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        }
        let k = v.map(|x| x / a);
        let kx = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]];
        let kk = mm(&kx, &kx);
        let (s, c) = a.sin_cos();
        std::array::from_fn(|i| {
            std::array::from_fn(|j| {
                f64::from(u8::from(i == j)) + s * kx[i][j] + (1.0 - c) * kk[i][j]
            })
        })
    }

    /// Oracle: the attitude `C_b^n(t) = R_x(beta) R_y(delta) Rot(rho_o) R_z(theta)` as an
    /// explicit matrix, the body rate from its numerical derivative (`[w x] = C^T dC/dt`) and
    /// the specific force from the numerical second derivative of the accelerometer point's
    /// position, with the Earth's rotation added as a rotating frame.
    #[test]
    fn the_node_kinematics_match_finite_differences_of_the_explicit_attitude() {
        let delta = 3.0 * ARCSEC * 1e3; // exaggerated so the check has something to see
        let wob = Wobble {
            amplitude_rad: 2.0 * ARCSEC * 3e2,
            harmonic: 2,
            phase_rad: 0.7,
        };
        let r = [0.03, -0.02, 0.05];
        // The wobble's effect on the lever-arm terms is left out by the model (about
        // 4 w |omega|^2 |r|: 0.05 micro-g for 2" at 1 rad/s and 5 cm), so the wobble is checked
        // without a lever arm and the lever arm without a wobble.
        let lever = r;
        let r = [0.0; 3];
        let errs = TableErrors::new(delta, Some(wob), r).unwrap();
        let lat = 39.98;
        let w_enu = earth_rate_enu(lat);
        let g = 9.8;
        // theta(t), beta(t): quadratic.
        let (th0, w0, a0) = (0.4, 1.0, 0.3);
        let (be0, wb0, ab0) = (-0.2, 0.1, -0.05);
        let theta = |t: f64| th0 + w0 * t + 0.5 * a0 * t * t;
        let beta = |t: f64| be0 + wb0 * t + 0.5 * ab0 * t * t;
        let att = |t: f64| {
            let th = theta(t);
            let ph = f64::from(wob.harmonic) * th + wob.phase_rad;
            let rho_o = [
                wob.amplitude_rad * ph.cos(),
                wob.amplitude_rad * ph.sin(),
                0.0,
            ];
            mm(&mm(&mm(&rx(beta(t)), &ry(delta)), &rot(rho_o)), &rz(th))
        };
        let t = 0.8;
        let h = 1e-4;
        let (cm, c0, cp) = (att(t - h), att(t), att(t + h));
        let dc: [[f64; 3]; 3] =
            std::array::from_fn(|i| std::array::from_fn(|j| (cp[i][j] - cm[i][j]) / (2.0 * h)));
        let wx = mm(&tr(&c0), &dc);
        let w_table = [wx[2][1], wx[0][2], wx[1][0]];
        let w_ref: [f64; 3] = {
            let e = mv(&tr(&c0), w_enu);
            std::array::from_fn(|k| w_table[k] + e[k])
        };
        // Position of the accelerometer point in n (table-fixed base), its acceleration in n,
        // plus the Coriolis of the Earth's rotation: f = a_rel + 2 w_ie x v_rel + g_up.
        let pos = |t: f64| mv(&att(t), r);
        let (pm, p0, pp) = (pos(t - h), pos(t), pos(t + h));
        let acc: [f64; 3] = std::array::from_fn(|k| (pp[k] - 2.0 * p0[k] + pm[k]) / (h * h));
        let vel: [f64; 3] = std::array::from_fn(|k| (pp[k] - pm[k]) / (2.0 * h));
        let cor = cross(w_enu, vel);
        let f_n: [f64; 3] =
            std::array::from_fn(|k| acc[k] + 2.0 * cor[k] + if k == 2 { g } else { 0.0 });
        let f_ref = mv(&tr(&c0), f_n);

        let th = theta(t);
        let (s, c) = th.sin_cos();
        let (sb, cb) = beta(t).sin_cos();
        let node = NodeState {
            c,
            s,
            theta: th,
            w_in: w0 + a0 * t,
            a_in: a0,
            cb,
            sb,
            w_out: wb0 + ab0 * t,
            a_out: ab0,
        };
        let (w, f) = errs.node(&node, w_enu, g);
        // First order in the (exaggerated, 3e-3 rad) wobble: what is left is its second order,
        // w^2 times the rate or gravity; the finite differences are good to ~1e-8.
        let w2 = wob.amplitude_rad.powi(2);
        let tol_w = 2.0 * w2 * (w0.abs() + a0.abs() + 1.0);
        let tol_f = 2.0 * w2 * g;
        for k in 0..3 {
            assert!(
                (w[k] - w_ref[k]).abs() < tol_w,
                "w[{k}] {} vs {}",
                w[k],
                w_ref[k]
            );
            assert!(
                (f[k] - f_ref[k]).abs() < tol_f,
                "f[{k}] {} vs {}",
                f[k],
                f_ref[k]
            );
        }
        // Without the wobble the model is exact in delta and the lever arm.
        let r = lever;
        let exact = TableErrors::new(delta, None, r).unwrap();
        let att0 = |t: f64| mm(&mm(&rx(beta(t)), &ry(delta)), &rz(theta(t)));
        let (cm, c0, cp) = (att0(t - h), att0(t), att0(t + h));
        let dc: [[f64; 3]; 3] =
            std::array::from_fn(|i| std::array::from_fn(|j| (cp[i][j] - cm[i][j]) / (2.0 * h)));
        let wx = mm(&tr(&c0), &dc);
        let e = mv(&tr(&c0), w_enu);
        let w_ref = [wx[2][1] + e[0], wx[0][2] + e[1], wx[1][0] + e[2]];
        let pos = |t: f64| mv(&att0(t), r);
        let (pm, p0, pp) = (pos(t - h), pos(t), pos(t + h));
        let f_n: [f64; 3] = std::array::from_fn(|k| {
            let acc = (pp[k] - 2.0 * p0[k] + pm[k]) / (h * h);
            let vel: [f64; 3] = std::array::from_fn(|j| (pp[j] - pm[j]) / (2.0 * h));
            acc + 2.0 * cross(w_enu, vel)[k] + if k == 2 { g } else { 0.0 }
        });
        let f_ref = mv(&tr(&c0), f_n);
        let (w, f) = exact.node(&node, w_enu, g);
        for k in 0..3 {
            assert!(
                (w[k] - w_ref[k]).abs() < 1e-8,
                "w[{k}] {} vs {}",
                w[k],
                w_ref[k]
            );
            assert!(
                (f[k] - f_ref[k]).abs() < 1e-5,
                "f[{k}] {} vs {}",
                f[k],
                f_ref[k]
            );
        }
    }

    #[test]
    fn an_ideal_table_takes_the_fast_path_and_encoder_errors_are_harmonics() {
        assert!(TableErrors::new(0.0, None, [0.0; 3]).is_none());
        let zero_wobble = Wobble {
            amplitude_rad: 0.0,
            harmonic: 2,
            phase_rad: 1.0,
        };
        assert!(TableErrors::new(0.0, Some(zero_wobble), [0.0; 3]).is_none());
        let e = EncoderError {
            terms: [(2.0 * ARCSEC, 0.3), (1.0 * ARCSEC, -1.2)],
        };
        for th in [0.0, 1.0, 7.5, -3.0] {
            let want = 2.0 * ARCSEC * (th + 0.3_f64).sin() + ARCSEC * (2.0 * th - 1.2_f64).sin();
            assert!((e.at(th) - want).abs() < 1e-18);
        }
        assert_eq!(EncoderError::default().at(1.0), 0.0);
    }
}
