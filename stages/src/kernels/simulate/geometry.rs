//! Frames, constants and Earth model (methods.md sections 0, 1.1, 1.5).
//!
//! n-frame is local-level ENU, `C_b^n = R_x(beta) R_z(theta)` (`C_p^n = I`, `C_b^t = I`).

use std::f64::consts::{FRAC_1_SQRT_2, PI};

/// Degree in radians.
pub const DEG: f64 = PI / 180.0;
/// Arc second in radians.
pub const ARCSEC: f64 = DEG / 3600.0;
/// 1 deg/h in rad/s.
pub const DEG_PER_H: f64 = DEG / 3600.0;
/// 1 deg/sqrt(h) in rad/sqrt(s) (angle random walk).
pub const DEG_PER_RTH: f64 = DEG / 60.0;
/// 1 deg/h/sqrt(h) in rad/s/sqrt(s) (rate random walk).
pub const DEG_PER_H_RTH: f64 = DEG_PER_H / 60.0;
/// 1 micro-g in m/s^2 (standard gravity 9.80665).
pub const MICRO_G: f64 = 9.806_65e-6;
/// WGS-84 Earth rotation rate, rad/s.
pub const EARTH_RATE_RAD_S: f64 = 7.292_115e-5;
/// WGS-84 first eccentricity squared.
pub const E2: f64 = 0.006_694_379_99;

const SQRT_2_3: f64 = 0.816_496_580_927_726;
const INV_SQRT_6: f64 = 0.408_248_290_463_863;
const INV_SQRT_3: f64 = 0.577_350_269_189_625_8;

/// Nominal a<-b geometry: the rows are the gyro input axes expressed in the b-frame
/// (tilt arccos(1/sqrt 3) = 54.7356 deg from `z_b`, azimuths 0/120/240 deg).
/// `C_a^b` is its transpose.
pub const C_B_A: [[f64; 3]; 3] = [
    [SQRT_2_3, 0.0, INV_SQRT_3],
    [-INV_SQRT_6, FRAC_1_SQRT_2, INV_SQRT_3],
    [-INV_SQRT_6, -FRAC_1_SQRT_2, INV_SQRT_3],
];

/// `m * v`.
pub fn mat_vec(m: &[[f64; 3]; 3], v: [f64; 3]) -> [f64; 3] {
    [
        m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
        m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
        m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
    ]
}

/// `a * b`.
pub fn mat_mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut out = [[0.0; 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    out
}

/// Transpose.
pub fn transpose(m: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut out = [[0.0; 3]; 3];
    for (i, row) in m.iter().enumerate() {
        for (j, x) in row.iter().enumerate() {
            out[j][i] = *x;
        }
    }
    out
}

/// `R_x(a)`: active rotation about x (methods.md 0).
pub fn rot_x(a: f64) -> [[f64; 3]; 3] {
    let (s, c) = a.sin_cos();
    [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]
}

/// `R_y(a)`: active rotation about y.
pub fn rot_y(a: f64) -> [[f64; 3]; 3] {
    let (s, c) = a.sin_cos();
    [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
}

/// `R_z(a)`: active rotation about z.
pub fn rot_z(a: f64) -> [[f64; 3]; 3] {
    let (s, c) = a.sin_cos();
    [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
}

/// Somigliana normal gravity (methods.md section 0), m/s^2.
pub fn normal_gravity(latitude_deg: f64, height_m: f64) -> f64 {
    let s2 = (latitude_deg * DEG).sin().powi(2);
    9.780_325_335_9 * (1.0 + 0.001_931_852_65 * s2) / (1.0 - E2 * s2).sqrt() - 3.086e-6 * height_m
}

/// Earth rate in ENU, rad/s: `w_ie (0, cos L, sin L)`.
pub fn earth_rate_enu(latitude_deg: f64) -> [f64; 3] {
    let l = latitude_deg * DEG;
    [0.0, EARTH_RATE_RAD_S * l.cos(), EARTH_RATE_RAD_S * l.sin()]
}

/// `C_n^b omega_ie^n` for `C_b^n = R_x(beta) R_z(theta)`, given the ENU Earth rate.
pub fn earth_rate_body(w_enu: [f64; 3], outer_rad: f64, inner_rad: f64) -> [f64; 3] {
    let (sb, cb) = outer_rad.sin_cos();
    let (s, c) = inner_rad.sin_cos();
    // R_x(-beta) w, then R_z(-theta).
    let vx = w_enu[0];
    let vy = cb * w_enu[1] + sb * w_enu[2];
    let vz = -sb * w_enu[1] + cb * w_enu[2];
    [c * vx + s * vy, -s * vx + c * vy, vz]
}

/// Earth-rate projection on the three real gyro input axes (deg/h) for a static table at
/// the given outer (beta) and inner (theta) angles.
pub fn earth_rate_on_gyros_deg_h(
    latitude_deg: f64,
    outer_angle_deg: f64,
    inner_angle_deg: f64,
) -> [f64; 3] {
    let wb = earth_rate_body(
        earth_rate_enu(latitude_deg),
        outer_angle_deg * DEG,
        inner_angle_deg * DEG,
    );
    mat_vec(&C_B_A, wb).map(|x| x / DEG_PER_H)
}

/// Mean Earth-rate projection on the gyros (deg/h) while the inner axis spins at constant rate
/// with the outer axis locked at `outer_angle_deg` (the inner-angle average removes `x_b`, `y_b`).
pub fn earth_rate_on_gyros_rotating_mean_deg_h(
    latitude_deg: f64,
    outer_angle_deg: f64,
) -> [f64; 3] {
    let wb = earth_rate_body(earth_rate_enu(latitude_deg), outer_angle_deg * DEG, 0.0);
    mat_vec(&C_B_A, [0.0, 0.0, wb[2]]).map(|x| x / DEG_PER_H)
}

/// b'-frame systematic error matrix `K M` (methods.md 1.2): `K = diag(1 + dK)`,
/// `M = I + Gamma`, misalignments ordered `(g_xz, g_yx, g_yz, g_zx, g_zy)` in rad.
pub fn km_matrix(sf_error: [f64; 3], gamma: [f64; 5]) -> [[f64; 3]; 3] {
    let m = [
        [1.0, 0.0, gamma[0]],
        [gamma[1], 1.0, gamma[2]],
        [gamma[3], gamma[4], 1.0],
    ];
    let mut out = m;
    for (i, row) in out.iter_mut().enumerate() {
        for x in row.iter_mut() {
            *x *= 1.0 + sf_error[i];
        }
    }
    out
}
