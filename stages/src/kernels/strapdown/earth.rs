//! Earth model (methods.md sections 0 and 10.4): WGS-84 radii of curvature, Somigliana normal
//! gravity (the simulator's [`normal_gravity`], so a perfect record navigates to zero), the
//! Earth rate and the transport rate in ENU.

pub use crate::kernels::simulate::geometry::normal_gravity;
use crate::kernels::simulate::geometry::{E2, EARTH_RATE_RAD_S};

use super::attitude::Vec3;

/// WGS-84 semi-major axis, m.
pub const SEMI_MAJOR_AXIS_M: f64 = 6_378_137.0;

/// The latitude (rad) changes by more than this before the cached trig, radii and gravity
/// of [`EarthCache`] are recomputed: 1e-10 rad is 0.6 mm North, over which gravity changes by
/// 5e-12 m/s^2 and the radii by 2e-6 m, far below anything a navigation error shows.
const LATITUDE_REFRESH_RAD: f64 = 1e-10;

/// Meridian radius of curvature `R_M = a (1 - e^2) / (1 - e^2 sin^2 L)^(3/2)`, m.
pub fn meridian_radius(latitude_rad: f64) -> f64 {
    let s2 = latitude_rad.sin().powi(2);
    let w = 1.0 - E2 * s2;
    SEMI_MAJOR_AXIS_M * (1.0 - E2) / (w * w.sqrt())
}

/// Prime-vertical (transverse) radius of curvature `R_N = a / (1 - e^2 sin^2 L)^(1/2)`, m.
pub fn transverse_radius(latitude_rad: f64) -> f64 {
    let s2 = latitude_rad.sin().powi(2);
    SEMI_MAJOR_AXIS_M / (1.0 - E2 * s2).sqrt()
}

/// Earth rate in ENU, rad/s: `w_ie (0, cos L, sin L)`.
pub fn earth_rate_enu(latitude_rad: f64) -> Vec3 {
    let (s, c) = latitude_rad.sin_cos();
    [0.0, EARTH_RATE_RAD_S * c, EARTH_RATE_RAD_S * s]
}

/// Transport rate `w_en = (-v_N / (R_M + h), v_E / (R_N + h), v_E tan L / (R_N + h))`, rad/s
/// (methods.md 10.1).
pub fn transport_rate(latitude_rad: f64, height_m: f64, v_enu: Vec3) -> Vec3 {
    let rm = meridian_radius(latitude_rad) + height_m;
    let rn = transverse_radius(latitude_rad) + height_m;
    [
        -v_enu[1] / rm,
        v_enu[0] / rn,
        v_enu[0] * latitude_rad.tan() / rn,
    ]
}

/// The Earth quantities of one latitude and height, kept between updates so that the
/// navigation loop needs no trig while the latitude stays put (a static base, or the slow
/// wander of free-inertial errors).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EarthCache {
    latitude_rad: f64,
    height_m: f64,
    /// `1 / (R_M + h)`, `1 / (R_N + h)`, 1/m.
    pub inv_rm_h: f64,
    pub inv_rn_h: f64,
    pub tan_lat: f64,
    pub sec_lat: f64,
    /// Earth rate in ENU, rad/s.
    pub w_ie: Vec3,
    /// Normal gravity magnitude, m/s^2.
    pub gravity: f64,
}

impl EarthCache {
    pub fn new(latitude_rad: f64, height_m: f64) -> Self {
        let (s, c) = latitude_rad.sin_cos();
        Self {
            latitude_rad,
            height_m,
            inv_rm_h: 1.0 / (meridian_radius(latitude_rad) + height_m),
            inv_rn_h: 1.0 / (transverse_radius(latitude_rad) + height_m),
            tan_lat: s / c,
            sec_lat: 1.0 / c,
            w_ie: [0.0, EARTH_RATE_RAD_S * c, EARTH_RATE_RAD_S * s],
            gravity: normal_gravity(latitude_rad.to_degrees(), height_m),
        }
    }

    /// Refreshes the cache if the position moved by more than the refresh threshold.
    #[inline]
    pub fn follow(&mut self, latitude_rad: f64, height_m: f64) {
        // A NaN latitude refreshes too, and then propagates instead of freezing the cache.
        let d = (latitude_rad - self.latitude_rad).abs();
        if d.is_nan() || d > LATITUDE_REFRESH_RAD || height_m != self.height_m {
            *self = Self::new(latitude_rad, height_m);
        }
    }

    /// Transport rate for the velocity `v_enu` (see [`transport_rate`]).
    #[inline(always)]
    pub fn transport_rate(&self, v_enu: Vec3) -> Vec3 {
        [
            -v_enu[1] * self.inv_rm_h,
            v_enu[0] * self.inv_rn_h,
            v_enu[0] * self.tan_lat * self.inv_rn_h,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::simulate::geometry::DEG;

    #[test]
    fn radii_and_gravity_at_the_default_site() {
        // methods.md 0 and 10.4 at L = 39.98 deg, h = 50 m. Reference values from the same
        // closed forms evaluated independently (Python, decimal arithmetic).
        let l = 39.98 * DEG;
        let rm = meridian_radius(l);
        let rn = transverse_radius(l);
        assert!((rm - 6_361_793.806_479).abs() < 1e-5, "R_M = {rm}");
        assert!((rn - 6_386_968.796_684).abs() < 1e-5, "R_N = {rn}");
        // Limits: R_M = a (1 - e^2) and R_N = a on the equator, R_M = R_N at the pole.
        assert!((meridian_radius(0.0) - 6_378_137.0 * (1.0 - E2)).abs() < 1e-6);
        assert_eq!(transverse_radius(0.0), 6_378_137.0);
        let p = 90.0 * DEG;
        assert!((meridian_radius(p) - transverse_radius(p)).abs() < 1e-6);
        let g = normal_gravity(39.98, 50.0);
        assert!((g - 9.801_524_750_315_577).abs() < 1e-13, "g = {g}");
        // Somigliana's equator and pole values.
        assert!((normal_gravity(0.0, 0.0) - 9.780_325_335_9).abs() < 1e-12);
        assert!((normal_gravity(90.0, 0.0) - 9.832_184_937_834_665).abs() < 1e-13);
    }

    #[test]
    fn earth_rate_matches_methods_numbers() {
        // Omega_N = 11.52 deg/h, Omega_U = 9.67 deg/h at 39.98 deg (methods.md 0, to its two
        // decimals: 15.04107 cos 39.98 deg = 11.5255).
        let w = earth_rate_enu(39.98 * DEG);
        let deg_h = DEG / 3600.0;
        assert_eq!(w[0], 0.0);
        assert!((w[1] / deg_h - 11.52).abs() < 0.01, "{}", w[1] / deg_h);
        assert!((w[2] / deg_h - 9.67).abs() < 0.01, "{}", w[2] / deg_h);
    }

    #[test]
    fn cache_matches_the_closed_forms_and_refreshes() {
        let l = 39.98 * DEG;
        let mut e = EarthCache::new(l, 50.0);
        let v = [3.0, -4.0, 0.5];
        let want = transport_rate(l, 50.0, v);
        let got = e.transport_rate(v);
        for i in 0..3 {
            assert!((got[i] - want[i]).abs() < 1e-20, "{got:?} vs {want:?}");
        }
        assert_eq!(e.w_ie, earth_rate_enu(l));
        e.follow(l + 0.5e-10, 50.0);
        assert_eq!(e, EarthCache::new(l, 50.0));
        e.follow(l + 1e-6, 50.0);
        assert_eq!(e, EarthCache::new(l + 1e-6, 50.0));
        e.follow(f64::NAN, 50.0);
        assert!(e.gravity.is_nan());
    }
}
