//! One navigation update in the local-level ENU frame, PSINS `insupdate` style
//! (methods.md 3.0 for the static base, 10.1 for free inertial).
//!
//! Given the update's rotation vector `phi` and velocity increment `dv_sf` (start body
//! frame, from [`super::coning`]) over the interval `T`:
//!
//! ```text
//! v_mid  = v + a_prev T/2                       (extrapolated to mid-interval, as PSINS)
//! w_in   = w_ie + w_en(v_mid)                   (w_en = 0 on a static base)
//! v     += J(W)^-1 C_b^n dv_sf + (g^n - (2 w_ie + w_en) x v_mid) T,    g^n = (0, 0, -g)
//!          J(W)^-1 = I - [W x]/2 + [W x]^2/12,  W = w_in T  (PSINS: exp(-[W x]/2))
//! q      = q(-w_in T) q q(phi)                  (then renormalised)
//! ```
//!
//! Free inertial also moves the position with the mean velocity of the interval,
//! `L += v_N / (R_M + h) T`, `lambda += v_E / ((R_N + h) cos L) T`, and holds the vertical
//! channel: `h` stays at its initial value and `v_U` at zero. The vertical channel diverges by
//! itself through gravity's height gradient (time constant about 9 min), and a known height is
//! what a turntable or a vehicle with a barometer has; holding `v_U` too keeps a vertical
//! velocity that the fixed height contradicts out of the Coriolis term.

use super::attitude::{
    Quat, Vec3, add, axpy, cross, quat_mul, quat_normalize, quat_rotate, rotvec_to_quat, scale, sub,
};
use super::earth::EarthCache;

/// `q / |q|` for a quaternion whose norm is 1 to rounding (a product of unit quaternions):
/// one Newton step of `1 / sqrt(|q|^2)` from 1, whose error is `(|q|^2 - 1)^2`, so no square
/// root or division sits in the chain from one update's attitude to the next. Anything
/// further from unit norm is normalised exactly.
#[inline(always)]
fn renormalize(q: Quat) -> Quat {
    let n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
    if (n2 - 1.0).abs() < 1e-8 {
        let k = 1.5 - 0.5 * n2;
        [q[0] * k, q[1] * k, q[2] * k, q[3] * k]
    } else {
        quat_normalize(q)
    }
}

/// Position handling of the update.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum NavMode {
    /// Static-base calibration mechanization (methods.md 3.0): the position is held, the
    /// transport rate is zero (the Schuler loop is open), and the velocity integrates the
    /// specific-force error in all three axes; `v_E`, `v_N` are the velocity errors.
    #[default]
    Static,
    /// Free-inertial navigation (methods.md 10.1): latitude and longitude integrate the
    /// velocity and feed the transport rate back (Schuler loop closed); height and vertical
    /// velocity are held (see the module doc).
    Free,
}

/// The navigation state: attitude, velocity, position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavState {
    /// Unit quaternion of `C_b^n`, scalar first.
    pub q_bn: Quat,
    /// Velocity, ENU, m/s.
    pub v_enu: Vec3,
    /// Latitude, rad.
    pub lat: f64,
    /// Longitude, rad.
    pub lon: f64,
    /// Height, m.
    pub h: f64,
}

/// The moving part of the mechanization: the state plus what PSINS carries between updates.
#[derive(Debug, Clone, Copy)]
pub(super) struct Mechanization {
    pub state: NavState,
    mode: NavMode,
    earth: EarthCache,
    /// Acceleration of the previous update (`dv^n / T`), for the mid-interval extrapolation.
    accel: Vec3,
    /// The last n-frame turn `-w_in T` and its quaternion.
    turn: Vec3,
    q_turn: Quat,
}

impl Mechanization {
    pub fn new(state: NavState, mode: NavMode) -> Self {
        Self {
            state,
            mode,
            earth: EarthCache::new(state.lat, state.h),
            accel: [0.0; 3],
            turn: [0.0; 3],
            q_turn: [1.0, 0.0, 0.0, 0.0],
        }
    }

    /// One update over `t` seconds.
    #[inline(always)]
    pub fn update(&mut self, phi: Vec3, dv_sf: Vec3, t: f64) {
        let s = &mut self.state;
        let half = 0.5 * t;
        let v_mid = axpy(s.v_enu, half, self.accel);
        let (w_en, coriolis) = match self.mode {
            NavMode::Static => ([0.0; 3], scale(self.earth.w_ie, 2.0)),
            NavMode::Free => {
                // Earth quantities at the mid-interval latitude.
                let lat_mid = s.lat + v_mid[1] * self.earth.inv_rm_h * half;
                self.earth.follow(lat_mid, s.h);
                let w_en = self.earth.transport_rate(v_mid);
                (w_en, axpy(w_en, 2.0, self.earth.w_ie))
            }
        };
        let w_in = add(self.earth.w_ie, w_en);
        // The n-frame turns by W(t) = w_in t during the update. If the n-frame specific force
        // f^n is constant over it (a static base: gravity), C_b^n(0) dv_sf = int exp([W(t) x])
        // dt f^n = J(W) f^n T, J the left Jacobian of SO(3), so the increment is
        // J(W)^-1 C_b^n(0) dv_sf = (I - [W x]/2 + [W x]^2/12) C_b^n(0) dv_sf to second order,
        // W = w_in T. (PSINS rotates by the half-interval turn, exp(-[W x]/2), whose second-order
        // term is 1/8 instead of 1/12: a bias of (T^2 / 24) w x (w x g), 2e-10 m/s^2 North on
        // a static base with 4-s updates.)
        let f_n = quat_rotate(s.q_bn, dv_sf);
        let a = scale(w_in, half);
        let af = cross(a, f_n);
        let f_n = axpy(sub(f_n, af), 1.0 / 3.0, cross(a, af));
        let gravity = [0.0, 0.0, -self.earth.gravity];
        let dv_n = add(f_n, scale(sub(gravity, cross(coriolis, v_mid)), t));
        let mut v_new = add(s.v_enu, dv_n);
        if self.mode == NavMode::Free {
            v_new[2] = 0.0;
            let v_avg = scale(add(s.v_enu, v_new), 0.5);
            s.lat += v_avg[1] * self.earth.inv_rm_h * t;
            s.lon += v_avg[0] * self.earth.inv_rn_h * self.earth.sec_lat * t;
        }
        self.accel = scale(sub(v_new, s.v_enu), 1.0 / t);
        s.v_enu = v_new;
        // The n-frame turn, cached: on a static base it is the same every update.
        let turn = scale(w_in, -t);
        if turn != self.turn {
            self.turn = turn;
            self.q_turn = rotvec_to_quat(turn);
        }
        let qn = self.q_turn;
        s.q_bn = renormalize(quat_mul(qn, quat_mul(s.q_bn, rotvec_to_quat(phi))));
    }
}

#[cfg(test)]
mod tests {
    use super::super::attitude::{Mat3, attitude_error, quat_to_dcm};
    use super::super::earth::{
        earth_rate_enu, meridian_radius, normal_gravity, transport_rate, transverse_radius,
    };
    use super::super::{Algorithm, NavConfig, NavOutput, navigate};
    use super::*;

    const LAT: f64 = 39.98;
    const LON: f64 = 116.34;
    const H: f64 = 50.0;
    const EYE: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

    /// Constant body increments `w dt`, `f dt` for `n` rows at `dt`.
    fn constant_record(
        w: Vec3,
        f: Vec3,
        dt: f64,
        n: usize,
    ) -> (Vec<f64>, [Vec<f64>; 3], [Vec<f64>; 3]) {
        let time = (1..=n).map(|k| k as f64 * dt).collect();
        let th = std::array::from_fn(|i| vec![w[i] * dt; n]);
        let dv = std::array::from_fn(|i| vec![f[i] * dt; n]);
        (time, th, dv)
    }

    fn run(
        cfg: &NavConfig,
        c0: &Mat3,
        rec: &(Vec<f64>, [Vec<f64>; 3], [Vec<f64>; 3]),
        decimate: usize,
    ) -> (NavOutput, NavState) {
        let (time, th, dv) = rec;
        let mut out = NavOutput::default();
        let s = navigate(
            cfg,
            c0,
            [&th[0], &th[1], &th[2]],
            [&dv[0], &dv[1], &dv[2]],
            time,
            decimate,
            &mut out,
        )
        .expect("navigate");
        (out, s)
    }

    #[test]
    fn stationary_level_north_aligned_imu_stays_put() {
        // Perfect data of a level, North-aligned IMU on the rotating Earth, 600 s at 10 Hz:
        // body rate w_ie^n, specific force (0, 0, g).
        let l = LAT.to_radians();
        let rec = constant_record(
            earth_rate_enu(l),
            [0.0, 0.0, normal_gravity(LAT, H)],
            0.1,
            6000,
        );
        for mode in [NavMode::Free, NavMode::Static] {
            for algorithm in [Algorithm::Higher, Algorithm::TwoSample] {
                let mut cfg = NavConfig::new(0.1, LAT, LON, H);
                cfg.mode = mode;
                cfg.algorithm = algorithm;
                let (out, end) = run(&cfg, &EYE, &rec, 100);
                assert_eq!(out.len(), 60);
                for i in 0..out.len() {
                    let v = [out.v_e[i], out.v_n[i], out.v_u[i]];
                    assert!(
                        v.iter().all(|x| x.abs() < 1e-9),
                        "{mode:?} {algorithm:?}: {v:?}"
                    );
                }
                assert!((end.lat - l).abs() < 1e-14 && (end.lon - LON.to_radians()).abs() < 1e-14);
                assert_eq!(end.h, H);
                let phi = attitude_error(&quat_to_dcm(end.q_bn), &EYE);
                assert!(phi.iter().all(|x| x.abs() < 1e-12), "{phi:?}");
            }
        }
    }

    #[test]
    fn free_inertial_follows_a_parallel_at_constant_speed() {
        // A level IMU moving East at 50 m/s along the parallel, 1 h at 10 Hz, its axes
        // along ENU: the body turns with the n-frame at w_ie + w_en, and the specific force
        // is (2 w_ie + w_en) x v + (0, 0, g) (Coriolis and the centripetal part of the
        // transport). Everything is constant, so the increments are exact.
        let l = LAT.to_radians();
        let v = [50.0, 0.0, 0.0];
        let w_ie = earth_rate_enu(l);
        let w_en = transport_rate(l, H, v);
        let f = add(
            cross(axpy(w_en, 2.0, w_ie), v),
            [0.0, 0.0, normal_gravity(LAT, H)],
        );
        let rec = constant_record(add(w_ie, w_en), f, 0.1, 36_000);
        let mut cfg = NavConfig::new(0.1, LAT, LON, H);
        cfg.mode = NavMode::Free;
        cfg.initial_velocity_enu = v;
        let (out, end) = run(&cfg, &EYE, &rec, 600);
        let rn = transverse_radius(l) + H;
        for i in 0..out.len() {
            let t = out.time[i];
            assert!(
                (out.v_e[i] - 50.0).abs() < 1e-9 && out.v_n[i].abs() < 1e-9,
                "t {t}: {} {}",
                out.v_e[i],
                out.v_n[i]
            );
            assert!((out.lat_deg[i] - LAT).abs() < 1e-12);
            let lon = LON + (50.0 * t / (rn * l.cos())).to_degrees();
            assert!(
                (out.lon_deg[i] - lon).abs() < 1e-10,
                "t {t}: lon {} vs {lon}",
                out.lon_deg[i]
            );
        }
        let phi = attitude_error(&quat_to_dcm(end.q_bn), &EYE);
        assert!(phi.iter().all(|x| x.abs() < 1e-11), "{phi:?}");
        let _ = meridian_radius(l);
    }

    #[test]
    fn tilt_error_shows_the_schuler_oscillation() {
        // The same stationary IMU with a 10 arcsec tilt about East in the initial attitude,
        // free inertial for 3 h at 1 Hz: v_N = (g phi_E / w_s) sin(w_s t) with the Schuler
        // frequency w_s = sqrt(g / (R_M + h)), period 84.4 min.
        let l = LAT.to_radians();
        let g = normal_gravity(LAT, H);
        let rec = constant_record(earth_rate_enu(l), [0.0, 0.0, g], 1.0, 3 * 3600);
        let phi_e = 10.0 * std::f64::consts::PI / 180.0 / 3600.0;
        // C~ = exp(-[phi x]) C with C = I.
        let c0 = quat_to_dcm(super::super::attitude::rotvec_to_quat([-phi_e, 0.0, 0.0]));
        let mut cfg = NavConfig::new(1.0, LAT, LON, H);
        cfg.mode = NavMode::Free;
        let (out, _) = run(&cfg, &c0, &rec, 4);
        // Zero crossings of v_N (linear interpolation between rows).
        let mut crossings = Vec::new();
        for i in 1..out.len() {
            let (a, b) = (out.v_n[i - 1], out.v_n[i]);
            if a != 0.0 && a.signum() != b.signum() {
                crossings.push(out.time[i - 1] + (out.time[i] - out.time[i - 1]) * a / (a - b));
            }
        }
        assert!(crossings.len() >= 4, "{crossings:?}");
        let period =
            2.0 * (crossings[crossings.len() - 1] - crossings[0]) / (crossings.len() - 1) as f64;
        let want = std::f64::consts::TAU * ((meridian_radius(l) + H) / g).sqrt();
        eprintln!(
            "Schuler period {:.3} min (closed form {:.3} min)",
            period / 60.0,
            want / 60.0
        );
        assert!(
            (period / 60.0 / 84.4 - 1.0).abs() < 0.01,
            "period {} min",
            period / 60.0
        );
        assert!(
            (period / want - 1.0).abs() < 0.005,
            "period {period} s vs {want} s"
        );
        let amp = out.v_n.iter().fold(0.0_f64, |m, x| m.max(x.abs()));
        let want_amp = g * phi_e / (std::f64::consts::TAU / want);
        assert!(
            (amp / want_amp - 1.0).abs() < 0.02,
            "amplitude {amp} vs {want_amp}"
        );
    }
}
