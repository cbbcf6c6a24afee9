//! Coarse alignment in the inertial frame (methods.md 10.2, PSINS `aligni0`): the attitude of a
//! body that turns arbitrarily but does not move, from gravity's apparent rotation in inertial
//! space.
//!
//! Two inertially fixed frames: `ib0`, the body frame at the start, and `i0`, the local ENU
//! frame at the start. The gyros give `C_b^ib0(t)`; the accelerometers' specific force
//! integrated in `ib0` is `V_ib0(t) = int C_b^ib0 f^b`. In `i0` the same integral is known in
//! closed form, `V_i0(t) = int C_n^i0(tau) (0, 0, g) dtau`, since the local frame turns with the
//! Earth about its axis `u = (0, cos L, sin L)`. The constant `C_ib0^i0` maps one set onto the
//! other (from their values at the middle and the end of the record, the two-vector method), and
//! `C_b^n(T) = C_n^i0(T)^T C_ib0^i0 C_b^ib0(T)`.
//!
//! Why integrals rather than the specific force itself: any body rotation modulates `f^b`, but
//! the integral in `ib0` only accumulates gravity. Heading comes from gravity's turn about the
//! Earth axis, `Omega_ie cos L T` (6.7 mrad in 120 s at 40 deg): a horizontal gyro bias that
//! rotation does not modulate away tilts that turn, and a heading error of about
//! `eps_E / (Omega_ie cos L)` follows.

use crate::kernels::simulate::geometry::{EARTH_RATE_RAD_S, mat_mul, mat_vec, transpose};
use crate::kernels::strapdown::attitude::{
    Mat3, Vec3, add, cross, dot, quat_mul, quat_normalize, quat_to_dcm, rotvec_to_quat, scale,
};
use crate::kernels::strapdown::coning::two_sample;

/// The specific force integrated in `i0` from 0 to `t`: `int_0^t R(u, W tau) f dtau` with
/// `f = (0, 0, g)`, `u` the Earth axis in ENU and `W` the Earth rate (Rodrigues' formula,
/// integrated term by term).
pub fn inertial_velocity(latitude_rad: f64, gravity: f64, t: f64) -> Vec3 {
    let w = EARTH_RATE_RAD_S;
    let u = [0.0, latitude_rad.cos(), latitude_rad.sin()];
    let f = [0.0, 0.0, gravity];
    let a = w * t;
    // int cos = sin(a)/w, int sin = (1 - cos a)/w, int (1 - cos) = t - sin(a)/w; the last two
    // by their series where they cancel.
    let (s, one_minus_c, t_minus_s) = if a.abs() < 1e-4 {
        (
            t * (1.0 - a * a / 6.0),
            t * a / 2.0 * (1.0 - a * a / 12.0),
            t * a * a / 6.0 * (1.0 - a * a / 20.0),
        )
    } else {
        (a.sin() / w, (1.0 - a.cos()) / w, t - a.sin() / w)
    };
    let uf = dot(u, f);
    add(
        add(scale(f, s), scale(cross(u, f), one_minus_c)),
        scale(u, uf * t_minus_s),
    )
}

/// `C_n^i0(t)`: the local frame at time `t` in the local frame at 0, a turn by `W t` about the
/// Earth axis.
pub fn local_to_inertial(latitude_rad: f64, t: f64) -> Mat3 {
    let u = [0.0, latitude_rad.cos(), latitude_rad.sin()];
    quat_to_dcm(rotvec_to_quat(scale(u, EARTH_RATE_RAD_S * t)))
}

/// The rotation `C` with `C from[0] || to[0]` that turns the plane of `from` onto that of `to`
/// (the two-vector method, TRIAD): orthonormal triads `(v1, v1 x v2, v1 x (v1 x v2))` of each
/// pair, and `C = T_to T_from^T`. `None` if a pair is (nearly) collinear.
///
/// Why not a least-squares fit over many points (Wahba's problem by SVD): the integrated
/// specific force points up to within 3e-3 rad over two minutes, so the fit's matrix has
/// singular values 1e-5 and 1e-9 of its largest, and the rotation about the dominant vector,
/// which is the heading, came out 1e-4 rad wrong on exact data; the cross product of two
/// vectors keeps the 3e-3 rad between them to 1e-13.
pub fn two_vector(to: [Vec3; 2], from: [Vec3; 2]) -> Option<Mat3> {
    let triad = |v: [Vec3; 2]| -> Option<Mat3> {
        let n1 = dot(v[0], v[0]).sqrt();
        let c = cross(v[0], v[1]);
        let n2 = dot(c, c).sqrt();
        if !(n1 > 0.0 && n2 > 1e-12 * n1 * dot(v[1], v[1]).sqrt()) {
            return None;
        }
        let t1 = scale(v[0], 1.0 / n1);
        let t2 = scale(c, 1.0 / n2);
        let t3 = cross(t1, t2);
        // Columns t1, t2, t3.
        Some(std::array::from_fn(|i| [t1[i], t2[i], t3[i]]))
    };
    let (a, b) = (triad(to)?, triad(from)?);
    Some(mat_mul(&a, &transpose(&b)))
}

/// What the alignment found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    /// `C_b^n` at the end of the last increment.
    pub c_b_n: Mat3,
    /// `C_b^n` at the start of the first increment: the same solution without the gyros'
    /// attitude over the window, which starts there as the identity.
    pub c_b_n_start: Mat3,
    /// The time the increments span, s.
    pub duration_s: f64,
    /// `|V_ib0(T)| - |V_i0(T)|`, m/s: zero at rest, since a rotation keeps lengths; motion or
    /// an uncompensated accelerometer shows here.
    pub excess_m_s: f64,
}

/// Coarse alignment over the increments `dtheta` (rad) and `dv` (m/s) of one row each, `dt`
/// apart, at latitude `latitude_rad` with gravity `gravity` (m/s^2): the integrals at the
/// middle and the end of the record are the two vectors (PSINS `aligni0`). `None` if the
/// record has fewer than four rows.
///
/// # Panics
/// If the slices differ in length (the caller checks).
pub fn align_i0(
    dtheta: &[Vec3],
    dv: &[Vec3],
    dt: f64,
    latitude_rad: f64,
    gravity: f64,
) -> Option<Alignment> {
    assert!(dtheta.len() == dv.len(), "checked by the caller");
    let updates = dtheta.len() / 2;
    if updates < 2 {
        return None;
    }
    let middle = updates / 2;
    let mut q = [1.0, 0.0, 0.0, 0.0];
    let mut v_ib0 = [0.0; 3];
    let (mut to, mut from) = ([[0.0; 3]; 2], [[0.0; 3]; 2]);
    let mut t = 0.0;
    // Pairs of rows (two-sample coning and sculling); an odd last row is left out.
    for (k, (th, v)) in dtheta.chunks_exact(2).zip(dv.chunks_exact(2)).enumerate() {
        let (phi, dv_b) = two_sample(th, v);
        // The velocity increment is in the body frame at the update's start.
        v_ib0 = add(v_ib0, mat_vec(&quat_to_dcm(q), dv_b));
        q = quat_normalize(quat_mul(q, rotvec_to_quat(phi)));
        t += 2.0 * dt;
        if k + 1 == middle {
            to[0] = inertial_velocity(latitude_rad, gravity, t);
            from[0] = v_ib0;
        }
    }
    to[1] = inertial_velocity(latitude_rad, gravity, t);
    from[1] = v_ib0;
    let c_ib0_i0 = two_vector(to, from)?;
    let c_n_i0 = local_to_inertial(latitude_rad, t);
    let c_b_n = mat_mul(&transpose(&c_n_i0), &mat_mul(&c_ib0_i0, &quat_to_dcm(q)));
    let c_b_n_start = mat_mul(&transpose(&local_to_inertial(latitude_rad, 0.0)), &c_ib0_i0);
    let norm = |v: Vec3| dot(v, v).sqrt();
    Some(Alignment {
        c_b_n,
        c_b_n_start,
        duration_s: t,
        excess_m_s: norm(from[1]) - norm(to[1]),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::simulate::geometry::{rot_x, rot_z};
    use crate::kernels::strapdown::attitude::attitude_error;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const LAT: f64 = 0.697_8; // 39.98 deg

    #[test]
    fn the_inertial_velocity_equals_a_fine_sum_of_the_turning_gravity() {
        for &t in &[1e-3, 10.0, 120.0, 3600.0, 86_164.0] {
            let n: u32 = 200_000;
            let h = t / f64::from(n);
            let mut sum = [0.0; 3];
            for k in 0..n {
                let c = local_to_inertial(LAT, (f64::from(k) + 0.5) * h);
                sum = add(sum, scale(mat_vec(&c, [0.0, 0.0, 9.8]), h));
            }
            let got = inertial_velocity(LAT, 9.8, t);
            for i in 0..3 {
                assert!(
                    (got[i] - sum[i]).abs() < 1e-9 * (9.8 * t),
                    "t = {t}, {i}: {} vs {}",
                    got[i],
                    sum[i]
                );
            }
        }
    }

    #[test]
    fn two_vectors_give_back_a_rotation_and_collinear_ones_are_refused() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let c = mat_mul(&rot_x(0.3), &rot_z(-2.1));
        for _ in 0..20 {
            let from: [Vec3; 2] =
                std::array::from_fn(|_| std::array::from_fn(|_| rng.random::<f64>() - 0.5));
            let to = from.map(|f| mat_vec(&c, f));
            let got = two_vector(to, from).unwrap();
            let e = attitude_error(&got, &c);
            assert!(e.iter().all(|x| x.abs() < 1e-12), "{e:?}");
        }
        let line = [[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]];
        assert!(two_vector(line, line).is_none());
    }

    /// Increments of a body at rest on the Earth whose attitude is `C_b^n(t) = c0 R_z(w t)`
    /// (turning about its own z at `w`), summed over fine sub-steps: the slow, obvious
    /// reference.
    fn turning_body(c0: Mat3, w: f64, rows: usize, dt: f64) -> (Vec<Vec3>, Vec<Vec3>, Mat3) {
        let g = 9.8;
        let sub = 50;
        let h = dt / sub as f64;
        let earth_n = [
            0.0,
            EARTH_RATE_RAD_S * LAT.cos(),
            EARTH_RATE_RAD_S * LAT.sin(),
        ];
        let c_b_n = |t: f64| mat_mul(&c0, &rot_z(w * t));
        let (mut dth, mut dv) = (Vec::new(), Vec::new());
        for k in 0..rows {
            let (mut a, mut b) = ([0.0; 3], [0.0; 3]);
            for s in 0..sub {
                let t = (k * sub + s) as f64 * h + h / 2.0;
                let cbn = c_b_n(t);
                let w_b = add(mat_vec(&transpose(&cbn), earth_n), [0.0, 0.0, w]);
                let f_b = mat_vec(&transpose(&cbn), [0.0, 0.0, g]);
                // What the sensors integrate: rate and specific force in the body frame.
                a = add(a, scale(w_b, h));
                b = add(b, scale(f_b, h));
            }
            dth.push(a);
            dv.push(b);
        }
        (dth, dv, c_b_n(rows as f64 * dt))
    }

    #[test]
    fn a_turning_body_at_rest_is_aligned_to_its_true_attitude() {
        for (roll, pitch, heading, w) in [
            (0.01, -0.02, 0.7, 0.0),
            (0.003, 0.001, 4.0, 60f64.to_radians()),
            (-0.2, 0.1, 2.5, -20f64.to_radians()),
        ] {
            let c0 = crate::kernels::strapdown::attitude::dcm_from_euler(roll, pitch, heading);
            let (dth, dv, truth) = turning_body(c0, w, 12_000, 0.01);
            let got = align_i0(&dth, &dv, 0.01, LAT, 9.8).unwrap();
            let e = attitude_error(&got.c_b_n, &truth);
            // Level to 1e-9 rad, heading to 1e-7 rad (the integrals' gravity turns by 6 mrad).
            assert!(e[0].abs() < 1e-9 && e[1].abs() < 1e-9, "{e:?}");
            assert!(e[2].abs() < 1e-7, "{e:?}");
            assert!((got.duration_s - 120.0).abs() < 1e-9);
        }
        assert!(align_i0(&[[0.0; 3]; 3], &[[0.0; 3]; 3], 0.01, LAT, 9.8).is_none());
    }
}
