//! Fine alignment by a Kalman filter on a static base (methods.md 10.3, PSINS `alignvn`): the
//! static mechanization from a coarse attitude, states `x = (phi_E, phi_N, phi_U, dv_E, dv_N,
//! dv_U)`, the computed velocity as the measurement of `dv` (the base does not move), and the
//! estimated `phi` and `dv` fed back into the attitude and velocity after every update.
//!
//! Error model (PSINS convention, `C_b^n' = (I - [phi x]) C_b^n`):
//!
//! ```text
//! phi' = -w_ie x phi - C_b^n eps        (eps: the gyros' white rate noise, N)
//! dv'  =  f^n x phi  + C_b^n nabla      (nabla: the accelerometers' white noise, VRW)
//! ```
//!
//! Why no bias states by default: under rotation modulation the horizontal gyros' biases are
//! modulated away (methods.md 8), and the heading then rests on the east channel's white
//! rate noise, the `N / (W_ie cos L sqrt(T))` of Eq. 19, which this filter's own `P` follows.

use nalgebra::{SMatrix, SVector};

use super::attitude::{
    Mat3, Vec3, add, dcm_to_quat, quat_mul, quat_rotate, quat_to_dcm, rotvec_to_quat,
};
use super::coning::two_sample;
use super::mechanization::{Mechanization, NavMode, NavState};

type M6 = SMatrix<f64, 6, 6>;
type V6 = SVector<f64, 6>;

/// The filter's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FineAlignConfig {
    /// Row interval, s.
    pub dt: f64,
    pub latitude_deg: f64,
    pub height_m: f64,
    /// The gyros' angle random walk per axis, rad/sqrt(s).
    pub arw_rad_rts: f64,
    /// The accelerometers' velocity random walk per axis, m/s/sqrt(s).
    pub vrw_m_s_rts: f64,
    /// Std of the zero-velocity measurement, m/s.
    pub velocity_noise_m_s: f64,
    /// Mechanization updates (two rows each) per filter step.
    pub updates_per_step: usize,
    /// Filter steps per output row.
    pub steps_per_output: usize,
    /// Prior std of the level errors and of the heading error, rad.
    pub level_std_rad: f64,
    pub heading_std_rad: f64,
}

/// The alignment's history, one entry per output row.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FineAlignOutput {
    /// Rows consumed up to the entry (its last row is `rows - 1`).
    pub rows: Vec<usize>,
    /// `C_b^n` after the entry's feedback.
    pub c_b_n: Vec<Mat3>,
    /// The filter's std of `phi_U`, rad (the heading's std).
    pub heading_std_rad: Vec<f64>,
    /// The filter's std of `phi_E`, `phi_N`, rad.
    pub level_std_rad: Vec<[f64; 2]>,
}

/// `[a x]`.
fn skew(a: Vec3) -> SMatrix<f64, 3, 3> {
    SVector::<f64, 3>::from(a).cross_matrix()
}

/// Runs the filter over the increments from the attitude `c0` (at rest, zero velocity).
///
/// # Errors
/// If the settings are not positive and finite.
pub fn fine_align(
    cfg: &FineAlignConfig,
    c0: &Mat3,
    dtheta: [&[f64]; 3],
    dv: [&[f64]; 3],
    out: &mut FineAlignOutput,
) -> Result<(), String> {
    let positive = |x: f64| x.is_finite() && x > 0.0;
    if !(positive(cfg.dt)
        && positive(cfg.velocity_noise_m_s)
        && positive(cfg.level_std_rad)
        && positive(cfg.heading_std_rad)
        && cfg.arw_rad_rts.is_finite()
        && cfg.arw_rad_rts >= 0.0
        && cfg.vrw_m_s_rts.is_finite()
        && cfg.vrw_m_s_rts >= 0.0
        && cfg.updates_per_step > 0
        && cfg.steps_per_output > 0)
    {
        return Err(format!("fine alignment settings out of range: {cfg:?}"));
    }
    let n = dtheta[0].len();
    let lat = cfg.latitude_deg.to_radians();
    let mut mech = Mechanization::new(
        NavState {
            q_bn: dcm_to_quat(c0),
            v_enu: [0.0; 3],
            lat,
            lon: 0.0,
            h: cfg.height_m,
        },
        NavMode::Static,
    );
    let w_ie = super::earth::earth_rate_enu(lat);
    let step_t = 2.0 * cfg.dt * cfg.updates_per_step as f64;
    let mut p = M6::zeros();
    for i in 0..2 {
        p[(i, i)] = cfg.level_std_rad.powi(2);
    }
    p[(2, 2)] = cfg.heading_std_rad.powi(2);
    // The velocity starts known: the base is at rest.
    for i in 3..6 {
        p[(i, i)] = cfg.velocity_noise_m_s.powi(2);
    }
    let mut q = M6::zeros();
    for i in 0..3 {
        q[(i, i)] = cfg.arw_rad_rts.powi(2) * step_t;
        q[(i + 3, i + 3)] = cfg.vrw_m_s_rts.powi(2) * step_t;
    }
    let r = cfg.velocity_noise_m_s.powi(2);
    let (mut updates, mut steps) = (0usize, 0usize);
    let mut dv_n_sum = [0.0; 3];
    let mut k = 0;
    while k + 2 <= n {
        let th = [
            [dtheta[0][k], dtheta[1][k], dtheta[2][k]],
            [dtheta[0][k + 1], dtheta[1][k + 1], dtheta[2][k + 1]],
        ];
        let v = [
            [dv[0][k], dv[1][k], dv[2][k]],
            [dv[0][k + 1], dv[1][k + 1], dv[2][k + 1]],
        ];
        let (phi, dv_sf) = two_sample(&th, &v);
        dv_n_sum = add(dv_n_sum, quat_rotate(mech.state.q_bn, dv_sf));
        mech.update(phi, dv_sf, 2.0 * cfg.dt);
        k += 2;
        updates += 1;
        if updates < cfg.updates_per_step {
            continue;
        }
        updates = 0;
        // Propagate over the step with the step's mean specific force.
        let f_n = dv_n_sum.map(|x| x / step_t);
        dv_n_sum = [0.0; 3];
        let mut f = M6::zeros();
        f.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-skew(w_ie)));
        f.fixed_view_mut::<3, 3>(3, 0).copy_from(&skew(f_n));
        let ft = f * step_t;
        let phi_m = M6::identity() + ft + ft * ft * 0.5;
        p = phi_m * p * phi_m.transpose() + q;
        // Zero-velocity measurement of dv: H = [0 I].
        let z = mech.state.v_enu;
        let s = p.fixed_view::<3, 3>(3, 3) + SMatrix::<f64, 3, 3>::identity() * r;
        let s_inv = s
            .try_inverse()
            .ok_or("the innovation covariance is singular")?;
        let k_gain: SMatrix<f64, 6, 3> = p.fixed_view::<6, 3>(0, 3) * s_inv;
        let x: V6 = k_gain * SVector::<f64, 3>::new(z[0], z[1], z[2]);
        // Joseph form.
        let mut kh = M6::zeros();
        kh.fixed_view_mut::<6, 3>(0, 3).copy_from(&k_gain);
        let ikh = M6::identity() - kh;
        p = ikh * p * ikh.transpose() + k_gain * k_gain.transpose() * r;
        p = (p + p.transpose()) * 0.5;
        // Feedback: C_b^n = (I + [phi x]) C_b^n', v = v' - dv.
        let correction = rotvec_to_quat([x[0], x[1], x[2]]);
        mech.state.q_bn = quat_mul(correction, mech.state.q_bn);
        for i in 0..3 {
            mech.state.v_enu[i] -= x[3 + i];
        }
        steps += 1;
        if steps == cfg.steps_per_output {
            steps = 0;
            out.rows.push(k);
            out.c_b_n.push(quat_to_dcm(mech.state.q_bn));
            out.heading_std_rad.push(p[(2, 2)].sqrt());
            out.level_std_rad.push([p[(0, 0)].sqrt(), p[(1, 1)].sqrt()]);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::earth::normal_gravity;
    use super::*;
    use crate::kernels::simulate::geometry::{DEG, DEG_PER_RTH, EARTH_RATE_RAD_S, MICRO_G};
    use crate::kernels::strapdown::attitude::{attitude_error, dcm_from_euler};

    const LAT: f64 = 39.98;

    fn config(arw_deg_rth: f64) -> FineAlignConfig {
        FineAlignConfig {
            dt: 0.005,
            latitude_deg: LAT,
            height_m: 50.0,
            arw_rad_rts: arw_deg_rth * DEG_PER_RTH,
            vrw_m_s_rts: 5.0 * MICRO_G,
            velocity_noise_m_s: 1e-3,
            updates_per_step: 10,
            steps_per_output: 10,
            level_std_rad: 0.1 * DEG,
            heading_std_rad: 1.0 * DEG,
        }
    }

    /// Exact increments of a body at rest on the Earth with attitude `c` (no rotation of its
    /// own): the Earth rate and gravity's reaction in the body frame, constant.
    fn at_rest(c: &Mat3, rows: usize, dt: f64) -> ([Vec<f64>; 3], [Vec<f64>; 3]) {
        let cq = dcm_to_quat(c);
        let conj = [cq[0], -cq[1], -cq[2], -cq[3]];
        let w = quat_rotate(conj, super::super::earth::earth_rate_enu(LAT.to_radians()));
        let g = normal_gravity(LAT, 50.0);
        let f = quat_rotate(conj, [0.0, 0.0, g]);
        (
            std::array::from_fn(|i| vec![w[i] * dt; rows]),
            std::array::from_fn(|i| vec![f[i] * dt; rows]),
        )
    }

    /// The filter over three-column increments.
    fn run(
        cfg: &FineAlignConfig,
        start: &Mat3,
        th: &[Vec<f64>; 3],
        dv: &[Vec<f64>; 3],
    ) -> FineAlignOutput {
        let mut out = FineAlignOutput::default();
        fine_align(
            cfg,
            start,
            [&th[0], &th[1], &th[2]],
            [&dv[0], &dv[1], &dv[2]],
            &mut out,
        )
        .unwrap();
        out
    }

    #[test]
    fn a_heading_error_is_taken_out_and_the_std_follows_eq_19() {
        // A body at rest, the filter started 0.5 deg off in heading and 0.05 deg in level:
        // after 40 min the heading is back to within 3 of its std, and the std is within 15 %
        // of N / (W_ie cos L sqrt(T)) (methods.md 8: 3 % above it in an independent check).
        let truth = dcm_from_euler(0.01, -0.02, 1.2);
        let start = dcm_from_euler(0.01 + 0.05 * DEG, -0.02, 1.2 + 0.5 * DEG);
        let cfg = config(0.001);
        let rows = 2400 * 200;
        let (th, dv) = at_rest(&truth, rows, cfg.dt);
        let out = run(&cfg, &start, &th, &dv);
        let last = out.c_b_n.len() - 1;
        let e = attitude_error(out.c_b_n.last().unwrap(), &truth);
        let std = out.heading_std_rad[last];
        let formula =
            cfg.arw_rad_rts / (EARTH_RATE_RAD_S * LAT.to_radians().cos() * 2400f64.sqrt());
        eprintln!("error {e:?}, heading std {std:.3e}, formula {formula:.3e}");
        assert!(e[2].abs() < 3.0 * std, "{e:?} vs {std}");
        assert!((std / formula - 1.0).abs() < 0.15, "{std} vs {formula}");
        // Noise-free data: the level comes back far inside its std.
        assert!(e[0].abs() < 1e-6 && e[1].abs() < 1e-6, "{e:?}");
    }

    #[test]
    fn with_white_noise_the_heading_is_inside_3_of_its_std_in_95_percent_of_seeds() {
        // 40 seeds of 40 min at rest with the ARW and VRW the filter assumes, started 0.5 deg
        // off in heading: the error after 40 min against the filter's std.
        use rand::SeedableRng;
        use rand_chacha::ChaCha8Rng;
        use rand_distr::{Distribution, StandardNormal};
        let truth = dcm_from_euler(0.003, 0.002, 4.0);
        let start = dcm_from_euler(0.003, 0.002, 4.0 - 0.5 * DEG);
        let cfg = config(0.001);
        let rows = 2400 * 200;
        let (th0, dv0) = at_rest(&truth, rows, cfg.dt);
        let (sa, sv) = (
            cfg.arw_rad_rts * cfg.dt.sqrt(),
            cfg.vrw_m_s_rts * cfg.dt.sqrt(),
        );
        let seeds = 40u32;
        let mut inside = 0u32;
        let mut z2 = 0.0;
        for seed in 0..seeds {
            let mut rng = ChaCha8Rng::seed_from_u64(u64::from(seed) + 17);
            let mut noisy = |v: &[f64], s: f64| -> Vec<f64> {
                v.iter()
                    .map(|x| {
                        let n: f64 = StandardNormal.sample(&mut rng);
                        x + s * n
                    })
                    .collect()
            };
            let th: [Vec<f64>; 3] = std::array::from_fn(|i| noisy(&th0[i], sa));
            let dv: [Vec<f64>; 3] = std::array::from_fn(|i| noisy(&dv0[i], sv));
            let out = run(&cfg, &start, &th, &dv);
            let e = attitude_error(out.c_b_n.last().unwrap(), &truth)[2];
            let z = e / out.heading_std_rad.last().unwrap();
            z2 += z * z;
            inside += u32::from(z.abs() <= 3.0);
        }
        let rms_z = (z2 / f64::from(seeds)).sqrt();
        eprintln!("inside 3 std: {inside} of {seeds}, rms z {rms_z:.2}");
        assert!(f64::from(inside) >= 0.95 * f64::from(seeds), "{inside}");
        // Nor is the std far too wide: the rms z of 40 draws is 1 to within 0.35 (3 of its
        // standard errors, 1 / sqrt(2 x 40) each).
        assert!((rms_z - 1.0).abs() < 0.35, "{rms_z}");
    }

    #[test]
    fn bad_settings_are_an_error() {
        let mut cfg = config(0.001);
        cfg.velocity_noise_m_s = 0.0;
        let mut out = FineAlignOutput::default();
        let e = fine_align(
            &cfg,
            &dcm_from_euler(0.0, 0.0, 0.0),
            [&[], &[], &[]],
            [&[], &[], &[]],
            &mut out,
        )
        .unwrap_err();
        assert!(e.contains("out of range"), "{e}");
    }
}
