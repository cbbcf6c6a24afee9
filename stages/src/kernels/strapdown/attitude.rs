//! Attitude algebra: 3-vectors, quaternions, direction cosine matrices, rotation vectors and
//! Euler angles (methods.md section 0 conventions).
//!
//! * A quaternion `q = [w, x, y, z]` (scalar first) of `C_b^n` maps b-vectors to n-vectors:
//!   `v^n = q v^b q*`. Composition is `q_a^c = q_b^c q_a^b`, as for the matrices.
//! * The rotation vector `phi` of a rotation is its axis times its angle; its quaternion is
//!   `[cos(|phi|/2), sin(|phi|/2) phi/|phi|]` and its matrix `exp([phi x])`.
//! * Attitude error (phi-angle model): `C~ = (I - [phi x]) C`, see [`attitude_error`].
//! * Euler angles (PSINS `m2att`): `C_b^n = R_z(yaw) R_x(pitch) R_y(roll)` with body axes
//!   x right, y forward, z up. `pitch` is the elevation of `y_b`, `roll` the right-wing-down
//!   rotation about `y_b`; the reported **heading is the azimuth of `y_b` clockwise from North**
//!   (`heading = -yaw`, in `[0, 360)` degrees), the navigator's convention rather than PSINS's
//!   counter-clockwise yaw.

/// A 3-vector.
pub type Vec3 = [f64; 3];
/// A 3x3 matrix, row-major.
pub type Mat3 = [[f64; 3]; 3];
/// A quaternion, scalar first.
pub type Quat = [f64; 4];

/// Rotation vectors shorter than this (rad) are turned into quaternions by a truncated series
/// (no trig): its first dropped term is `|phi|^10 / 3.7e9` relative, below 3e-20 here.
const SERIES_LIMIT: f64 = 0.1;

#[inline(always)]
pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline(always)]
pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline(always)]
pub fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[inline(always)]
pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline(always)]
pub fn scale(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// `a + s b`.
#[inline(always)]
pub fn axpy(a: Vec3, s: f64, b: Vec3) -> Vec3 {
    [a[0] + s * b[0], a[1] + s * b[1], a[2] + s * b[2]]
}

/// Hamilton product `p q`.
#[inline(always)]
pub fn quat_mul(p: Quat, q: Quat) -> Quat {
    [
        p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3],
        p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2],
        p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1],
        p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0],
    ]
}

/// `q v q*` for a unit quaternion: the vector rotated by `q` (PSINS `qmulv`), through
/// `v + 2 w (u x v) + 2 u x (u x v)` with `q = [w, u]`, which is cheaper than the matrix.
#[inline(always)]
pub fn quat_rotate(q: Quat, v: Vec3) -> Vec3 {
    let u = [q[1], q[2], q[3]];
    let t = scale(cross(u, v), 2.0);
    add(axpy(v, q[0], t), cross(u, t))
}

/// `q / |q|`. The update renormalises every step, so the norm never drifts beyond rounding.
#[inline(always)]
pub fn quat_normalize(q: Quat) -> Quat {
    let n = 1.0 / (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    [q[0] * n, q[1] * n, q[2] * n, q[3] * n]
}

/// Conjugate (the inverse of a unit quaternion).
#[inline(always)]
pub fn quat_conj(q: Quat) -> Quat {
    [q[0], -q[1], -q[2], -q[3]]
}

/// The quaternion of a rotation vector (PSINS `rv2q`). Short vectors (every update at the
/// turntable's rates) take the Taylor series of `cos(a/2)` and `sin(a/2)/a` in `a^2`, which
/// needs no square root and no trig; long ones the closed form.
#[inline(always)]
pub fn rotvec_to_quat(phi: Vec3) -> Quat {
    let s = dot(phi, phi);
    let (c, k) = if s < SERIES_LIMIT * SERIES_LIMIT {
        // cos(a/2) = sum (-1)^n a^2n / (4^n (2n)!),  sin(a/2)/a = sum (-1)^n a^2n / (2^(2n+1) (2n+1)!).
        let c = 1.0
            + s * (-1.0 / 8.0
                + s * (1.0 / 384.0 + s * (-1.0 / 46_080.0 + s * (1.0 / 10_321_920.0))));
        let k = 0.5
            + s * (-1.0 / 48.0
                + s * (1.0 / 3840.0 + s * (-1.0 / 645_120.0 + s * (1.0 / 185_794_560.0))));
        (c, k)
    } else {
        let a = s.sqrt();
        let (sh, ch) = (0.5 * a).sin_cos();
        (ch, sh / a)
    };
    [c, k * phi[0], k * phi[1], k * phi[2]]
}

/// The rotation vector of a unit quaternion (PSINS `q2rv`), angle in `[0, pi]`.
pub fn quat_to_rotvec(q: Quat) -> Vec3 {
    let q = if q[0] < 0.0 {
        [-q[0], -q[1], -q[2], -q[3]]
    } else {
        q
    };
    let u = [q[1], q[2], q[3]];
    let sn = dot(u, u).sqrt();
    if sn == 0.0 {
        return [0.0; 3];
    }
    // atan2 keeps full precision for small and large angles alike.
    let a = 2.0 * sn.atan2(q[0]);
    scale(u, a / sn)
}

/// The direction cosine matrix of a unit quaternion.
pub fn quat_to_dcm(q: Quat) -> Mat3 {
    let [w, x, y, z] = q;
    [
        [
            w * w + x * x - y * y - z * z,
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            w * w - x * x + y * y - z * z,
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            w * w - x * x - y * y + z * z,
        ],
    ]
}

/// The unit quaternion of a rotation matrix (Shepperd's method: the largest of the four
/// squared components is taken from the diagonal, so no division by a small number). The
/// matrix is not checked for orthogonality; a slightly non-orthogonal one gives the quaternion
/// of a nearby rotation, normalised.
pub fn dcm_to_quat(c: &Mat3) -> Quat {
    let tr = c[0][0] + c[1][1] + c[2][2];
    let cand = [tr, c[0][0], c[1][1], c[2][2]];
    let mut i = 0;
    for (k, v) in cand.iter().enumerate() {
        if *v > cand[i] {
            i = k;
        }
    }
    let q = match i {
        0 => {
            let r = (1.0 + tr).sqrt();
            let s = 0.5 / r;
            [
                0.5 * r,
                (c[2][1] - c[1][2]) * s,
                (c[0][2] - c[2][0]) * s,
                (c[1][0] - c[0][1]) * s,
            ]
        }
        1 => {
            let r = (1.0 + c[0][0] - c[1][1] - c[2][2]).sqrt();
            let s = 0.5 / r;
            [
                (c[2][1] - c[1][2]) * s,
                0.5 * r,
                (c[0][1] + c[1][0]) * s,
                (c[0][2] + c[2][0]) * s,
            ]
        }
        2 => {
            let r = (1.0 - c[0][0] + c[1][1] - c[2][2]).sqrt();
            let s = 0.5 / r;
            [
                (c[0][2] - c[2][0]) * s,
                (c[0][1] + c[1][0]) * s,
                0.5 * r,
                (c[1][2] + c[2][1]) * s,
            ]
        }
        _ => {
            let r = (1.0 - c[0][0] - c[1][1] + c[2][2]).sqrt();
            let s = 0.5 / r;
            [
                (c[1][0] - c[0][1]) * s,
                (c[0][2] + c[2][0]) * s,
                (c[1][2] + c[2][1]) * s,
                0.5 * r,
            ]
        }
    };
    let q = quat_normalize(q);
    if q[0] < 0.0 {
        [-q[0], -q[1], -q[2], -q[3]]
    } else {
        q
    }
}

/// Roll, pitch and heading (rad) of `C_b^n` (see the module doc): roll in `(-pi, pi]`, pitch
/// in `[-pi/2, pi/2]`, heading clockwise from North in `[0, 2 pi)`. Pitch is taken by `atan2`
/// rather than `asin`, which keeps its precision near +-90 deg; there roll and heading are
/// individually undefined (only their combination is), as with any Euler set.
pub fn euler_from_dcm(c: &Mat3) -> (f64, f64, f64) {
    let pitch = c[2][1].atan2(c[2][0].hypot(c[2][2]));
    let roll = (-c[2][0]).atan2(c[2][2]);
    let heading = c[0][1].atan2(c[1][1]).rem_euclid(std::f64::consts::TAU);
    // rem_euclid can round up to exactly 2 pi for a tiny negative angle.
    let heading = if heading >= std::f64::consts::TAU {
        0.0
    } else {
        heading
    };
    (roll, pitch, heading)
}

/// `C_b^n = R_z(-heading) R_x(pitch) R_y(roll)` (rad), the inverse of [`euler_from_dcm`].
pub fn dcm_from_euler(roll: f64, pitch: f64, heading: f64) -> Mat3 {
    let (sr, cr) = roll.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    // yaw = -heading: sin(yaw) = -sin(heading).
    let (sh, ch) = heading.sin_cos();
    let (sy, cy) = (-sh, ch);
    [
        [cy * cr - sy * sp * sr, -sy * cp, cy * sr + sy * sp * cr],
        [sy * cr + cy * sp * sr, cy * cp, sy * sr - cy * sp * cr],
        [-cp * sr, sp, cp * cr],
    ]
}

/// The attitude error `phi` (rad, n-frame) of a computed `C~_b^n` against the true `C_b^n`
/// in the phi-angle model `C~ = (I - [phi x]) C` (methods.md 0): `phi` is minus the rotation
/// vector of `C~ C^T`, exact at any angle (the small-angle form is its first order).
pub fn attitude_error(computed: &Mat3, truth: &Mat3) -> Vec3 {
    let mut e = [[0.0; 3]; 3];
    for (i, row) in e.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = (0..3).map(|k| computed[i][k] * truth[j][k]).sum();
        }
    }
    scale(quat_to_rotvec(dcm_to_quat(&e)), -1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::simulate::geometry::{mat_mul, rot_x, rot_y, rot_z, transpose};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn max_diff(a: &Mat3, b: &Mat3) -> f64 {
        let mut m: f64 = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                m = m.max((a[i][j] - b[i][j]).abs());
            }
        }
        m
    }

    fn skew(v: Vec3) -> Mat3 {
        [[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]]
    }

    /// `exp([phi x])` by its power series, summed to convergence: the slow, obvious oracle.
    fn expm(phi: Vec3) -> Mat3 {
        let k = skew(phi);
        let mut out = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let mut term = out;
        for n in 1..60 {
            term = mat_mul(&term, &k);
            for row in &mut term {
                for x in row.iter_mut() {
                    *x /= f64::from(n);
                }
            }
            for i in 0..3 {
                for j in 0..3 {
                    out[i][j] += term[i][j];
                }
            }
        }
        out
    }

    fn random_vec(rng: &mut ChaCha8Rng, size: f64) -> Vec3 {
        [
            rng.random_range(-size..size),
            rng.random_range(-size..size),
            rng.random_range(-size..size),
        ]
    }

    #[test]
    fn rotvec_quaternion_matches_matrix_exponential_on_both_branches() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for size in [1e-9, 1e-3, 0.05, 0.0577, 0.2, 1.5] {
            for _ in 0..50 {
                let phi = random_vec(&mut rng, size);
                let q = rotvec_to_quat(phi);
                let norm = q.iter().map(|x| x * x).sum::<f64>().sqrt();
                assert!((norm - 1.0).abs() < 4e-16, "|q| - 1 = {}", norm - 1.0);
                let d = max_diff(&quat_to_dcm(q), &expm(phi));
                assert!(d < 1e-15, "size {size}: {d}");
                let back = quat_to_rotvec(q);
                for i in 0..3 {
                    assert!(
                        (back[i] - phi[i]).abs() < 1e-15 * (1.0 + size),
                        "{back:?} {phi:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn quaternion_product_composes_like_matrices_and_rotates_vectors() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        for _ in 0..100 {
            let p = rotvec_to_quat(random_vec(&mut rng, 2.0));
            let q = rotvec_to_quat(random_vec(&mut rng, 2.0));
            let pq = quat_to_dcm(quat_mul(p, q));
            let want = mat_mul(&quat_to_dcm(p), &quat_to_dcm(q));
            assert!(max_diff(&pq, &want) < 1e-15);
            let v = random_vec(&mut rng, 10.0);
            let r = quat_rotate(p, v);
            let c = quat_to_dcm(p);
            for i in 0..3 {
                let w: f64 = (0..3).map(|k| c[i][k] * v[k]).sum();
                assert!((r[i] - w).abs() < 1e-14, "{r:?}");
            }
            let back = quat_to_dcm(quat_mul(quat_conj(p), p));
            assert!(max_diff(&back, &expm([0.0; 3])) < 1e-15);
        }
    }

    #[test]
    fn dcm_to_quat_round_trips_on_every_branch() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // Angles near pi exercise the three off-trace branches.
        for size in [0.1, 1.0, 3.0, std::f64::consts::PI - 1e-4] {
            for _ in 0..100 {
                let mut phi = random_vec(&mut rng, 1.0);
                let n = dot(phi, phi).sqrt();
                phi = scale(phi, size / n);
                let c = expm(phi);
                let q = dcm_to_quat(&c);
                assert!(q[0] >= 0.0);
                assert!(max_diff(&quat_to_dcm(q), &c) < 2e-15, "{phi:?}");
            }
        }
    }

    #[test]
    fn euler_angles_follow_the_documented_convention() {
        // y_b (forward) pointing East: heading 90 deg clockwise from North.
        let c = dcm_from_euler(0.0, 0.0, 90f64.to_radians());
        let y_b = [c[0][1], c[1][1], c[2][1]];
        assert!(
            (y_b[0] - 1.0).abs() < 1e-15 && y_b[1].abs() < 1e-15,
            "{y_b:?}"
        );
        // Nose up 10 deg: y_b has an Up component sin 10.
        let c = dcm_from_euler(0.0, 10f64.to_radians(), 0.0);
        assert!((c[2][1] - 10f64.to_radians().sin()).abs() < 1e-15);
        // Roll 20 deg right wing down: x_b (right) points down by sin 20.
        let c = dcm_from_euler(20f64.to_radians(), 0.0, 0.0);
        assert!((c[2][0] + 20f64.to_radians().sin()).abs() < 1e-15);
        // The definition: C = R_z(-heading) R_x(pitch) R_y(roll).
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for _ in 0..200 {
            let r = rng.random_range(-3.1..3.1);
            let p = rng.random_range(-1.5..1.5);
            let h = rng.random_range(0.0..std::f64::consts::TAU);
            let c = dcm_from_euler(r, p, h);
            let want = mat_mul(&mat_mul(&rot_z(-h), &rot_x(p)), &rot_y(r));
            assert!(max_diff(&c, &want) < 1e-15);
            let (r2, p2, h2) = euler_from_dcm(&c);
            assert!((r2 - r).abs() < 1e-13 && (p2 - p).abs() < 1e-13 && (h2 - h).abs() < 1e-13);
        }
    }

    #[test]
    fn attitude_error_is_the_phi_angle_of_the_model() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..50 {
            let c = expm(random_vec(&mut rng, 3.0));
            let phi = random_vec(&mut rng, 1e-4);
            // C~ = exp(-[phi x]) C, whose first order is (I - [phi x]) C.
            let computed = mat_mul(&expm(scale(phi, -1.0)), &c);
            let got = attitude_error(&computed, &c);
            for i in 0..3 {
                assert!((got[i] - phi[i]).abs() < 1e-15, "{got:?} vs {phi:?}");
            }
        }
        let c = rot_x(0.3);
        assert_eq!(attitude_error(&c, &c), [0.0; 3]);
        let t = transpose(&c);
        let e = attitude_error(&t, &c);
        assert!((e[0] - 0.6).abs() < 1e-15, "{e:?}");
    }
}
