//! Rate-domain residuals and regressors of the three-step calibration (methods.md 3.2 step 2
//! and 3.3 step 3b): the compensated b-frame increments against the increments the turntable's
//! motion explains, and the sensitivity of that residual to the gyro errors and to the
//! turntable nuisances.
//!
//! Kinematics (methods.md 1.5, `C_b^n = R_x(beta) R_z(theta)`, static base): the body rate is
//! `(beta' cos theta, -beta' sin theta, theta') + C_n^b w_ie`. Per row, with the angles at the
//! row's two ends and the rates taken constant over it (the table's are, to 1e-5), the
//! increments are integrated exactly:
//!
//! ```text
//! int beta' cos theta dt =  beta_dot (sin theta_1 - sin theta_0) / theta_dot
//! int -beta' sin theta dt = beta_dot (cos theta_1 - cos theta_0) / theta_dot
//! ```
//!
//! (the midpoint rule would be off by `(theta_dot dt)^2 / 24` of them, 1e-6 of 6 deg/s at 60
//! deg/s and 200 Hz: 0.02 deg/h, the size of the biases being estimated). The Earth-rate part
//! uses the midpoint attitude: its curvature error is `|w_ie| (theta_dot dt)^2 / 24`, 8e-11
//! rad/s (2e-5 deg/h) at 60 deg/s and 200 Hz.
//!
//! The residual `r = dtheta_hat - dtheta_kin` is, to first order (methods.md 1.2 and 3.3b),
//!
//! ```text
//! r_x = dK_x w_x            + gamma_xz w_z + d_theta0 w_y  + eps_x dt
//! r_y = dK_y w_y + gamma_yx w_x + gamma_yz w_z - d_theta0 w_x + eps_y dt
//! r_z = dK_z w_z + gamma_zx w_x + gamma_zy w_y + eta beta_dot dt + eps_z dt
//! ```
//!
//! with `w` the kinematic increment: `d_theta0` is an inner-angle zero offset or a residual
//! delay (rotating the body about `z_b` by `d_theta0` changes the kinematic increment by
//! `(w_y, -w_x, 0) d_theta0`), `eta` the outer axis's non-orthogonality to the inner one seen
//! by the z gyro. The first harmonics `c1_j cos theta dt`, `s1_j sin theta dt` of the inner angle
//! on the x and y rows absorb a base azimuth or level error (the Earth rate's horizontal
//! projection turns with the body, methods.md 3.2); the z row needs none, its projection does
//! not turn with the inner angle.
//!
//! Rows are averaged into blocks (the model is linear, so block means of the residual and of
//! the regressors keep it exact) and returned as rates, rad/s.

use crate::kernels::simulate::geometry::{ARCSEC, DEG_PER_H, earth_rate_body};

/// A rate-domain parameter.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RateParameter {
    /// Scale-factor error of b-frame axis 0, 1, 2, ppm.
    ScaleFactor(usize),
    /// `gamma_ij`, arcsec.
    Misalignment(usize, usize),
    /// Bias of b-frame axis 0, 1, 2, deg/h.
    Bias(usize),
    /// Inner-angle zero offset (or residual delay as an angle), arcsec.
    InnerAngleOffset,
    /// Non-orthogonality of the outer axis seen by the z gyro, arcsec.
    OuterAxisTilt,
    /// First harmonic of the inner angle on axis 0 or 1: cosine, deg/h.
    Cos1(usize),
    /// The sine.
    Sin1(usize),
}

/// Every rate-domain parameter, with its name and unit.
pub const RATE_PARAMETERS: [(&str, RateParameter, &str); 19] = [
    ("dK_x", RateParameter::ScaleFactor(0), "ppm"),
    ("dK_y", RateParameter::ScaleFactor(1), "ppm"),
    ("dK_z", RateParameter::ScaleFactor(2), "ppm"),
    ("gamma_xz", RateParameter::Misalignment(0, 2), "arcsec"),
    ("gamma_yx", RateParameter::Misalignment(1, 0), "arcsec"),
    ("gamma_yz", RateParameter::Misalignment(1, 2), "arcsec"),
    ("gamma_zx", RateParameter::Misalignment(2, 0), "arcsec"),
    ("gamma_zy", RateParameter::Misalignment(2, 1), "arcsec"),
    ("eps_x", RateParameter::Bias(0), "deg/h"),
    ("eps_y", RateParameter::Bias(1), "deg/h"),
    ("eps_z", RateParameter::Bias(2), "deg/h"),
    ("inner_offset", RateParameter::InnerAngleOffset, "arcsec"),
    ("outer_tilt", RateParameter::OuterAxisTilt, "arcsec"),
    ("c1_x", RateParameter::Cos1(0), "deg/h"),
    ("s1_x", RateParameter::Sin1(0), "deg/h"),
    ("c1_y", RateParameter::Cos1(1), "deg/h"),
    ("s1_y", RateParameter::Sin1(1), "deg/h"),
    ("c1_z", RateParameter::Cos1(2), "deg/h"),
    ("s1_z", RateParameter::Sin1(2), "deg/h"),
];

/// The parameter of a name in [`RATE_PARAMETERS`].
pub fn rate_parameter(name: &str) -> Option<(RateParameter, &'static str)> {
    RATE_PARAMETERS
        .iter()
        .find(|(n, _, _)| *n == name)
        .map(|(_, p, u)| (*p, *u))
}

impl RateParameter {
    /// The unit in SI.
    pub fn unit_si(self) -> f64 {
        match self {
            RateParameter::ScaleFactor(_) => 1e-6,
            RateParameter::Misalignment(..)
            | RateParameter::InnerAngleOffset
            | RateParameter::OuterAxisTilt => ARCSEC,
            RateParameter::Bias(_) | RateParameter::Cos1(_) | RateParameter::Sin1(_) => DEG_PER_H,
        }
    }

    /// The residual increment per unit of the parameter on one row.
    fn column(self, w: [f64; 3], theta_mid: f64, beta_dot_dt: f64, dt: f64) -> [f64; 3] {
        let s = self.unit_si();
        let mut g = [0.0; 3];
        match self {
            RateParameter::ScaleFactor(i) => g[i] = w[i] * s,
            RateParameter::Misalignment(i, j) => g[i] = w[j] * s,
            RateParameter::Bias(i) => g[i] = dt * s,
            RateParameter::InnerAngleOffset => {
                g[0] = w[1] * s;
                g[1] = -w[0] * s;
            }
            RateParameter::OuterAxisTilt => g[2] = beta_dot_dt * s,
            RateParameter::Cos1(i) => g[i] = theta_mid.cos() * dt * s,
            RateParameter::Sin1(i) => g[i] = theta_mid.sin() * dt * s,
        }
        g
    }
}

/// The kinematic increment of one row from the angles at its ends (rad), rad.
pub fn kinematic_increment(
    theta: [f64; 2],
    beta: [f64; 2],
    dt: f64,
    earth_rate: [f64; 3],
) -> [f64; 3] {
    let d_theta = theta[1] - theta[0];
    let d_beta = beta[1] - beta[0];
    // |d_theta| below 1e-6 rad per row (0.01 deg/s at 200 Hz): the series of the exact
    // integrals to second order, whose next term is d_theta^2 / 24 relative (4e-14).
    let (ix, iy) = if d_theta.abs() > 1e-6 {
        (
            d_beta * (theta[1].sin() - theta[0].sin()) / d_theta,
            d_beta * (theta[1].cos() - theta[0].cos()) / d_theta,
        )
    } else {
        let tm = 0.5 * (theta[0] + theta[1]);
        let k = 1.0 - d_theta * d_theta / 24.0;
        (d_beta * tm.cos() * k, -d_beta * tm.sin() * k)
    };
    let (tm, bm) = (0.5 * (theta[0] + theta[1]), 0.5 * (beta[0] + beta[1]));
    let e = earth_rate_body(earth_rate, bm, tm);
    [ix + e[0] * dt, iy + e[1] * dt, d_theta + e[2] * dt]
}

/// Block means of the rate residual and of its regressors.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RateRegressors {
    /// The last row of each block.
    pub rows: Vec<usize>,
    /// Rows averaged in each block.
    pub counts: Vec<usize>,
    /// `residual[b][axis]`, rad/s.
    pub residual: Vec<[f64; 3]>,
    /// `regressors[b][axis][j]`, rad/s per unit of parameter `j`.
    pub regressors: Vec<[Vec<f64>; 3]>,
    /// Mean table rates of each block, `(theta, beta)`, rad/s.
    pub rates: Vec<[f64; 2]>,
}

/// The residuals of the compensated increments `dtheta` (rad per row) against the table's
/// motion (`theta`, `beta`: unwrapped, delay-compensated angles at the rows' ends, rad),
/// averaged over blocks of `block` grid rows, with the regressors of `params`.
///
/// `grid[k]` is row `k`'s index on the nominal sample grid ([`crate::kernels::gap_fill`]):
/// a row after lost rows is left out, since its angles' step spans the lost rows while its
/// increment covers its own interval only. The first row's start is extrapolated from the
/// first two rows. Only whole blocks (every grid row inside the record) are returned.
///
/// # Panics
/// If the columns differ in length or `block` is 0 (the callers check both).
#[allow(clippy::too_many_arguments)] // the columns and the setting of one regression
pub fn rate_regressors(
    params: &[RateParameter],
    dtheta: [&[f64]; 3],
    theta: &[f64],
    beta: &[f64],
    grid: &[usize],
    dt: f64,
    earth_rate: [f64; 3],
    block: usize,
) -> RateRegressors {
    let n = theta.len();
    assert!(
        block > 0 && beta.len() == n && grid.len() == n && dtheta.iter().all(|c| c.len() == n),
        "checked by the caller"
    );
    let m = params.len();
    let mut out = RateRegressors::default();
    if n == 0 {
        return out;
    }
    let last_block = (grid[n - 1] + 1) / block;
    let mut sum_r = [0.0; 3];
    let mut sum_h: [Vec<f64>; 3] = std::array::from_fn(|_| vec![0.0; m]);
    let mut count = 0usize;
    let mut last_row = 0;
    // The angles (theta, beta) at the block's start and end, and their grid rows, for the
    // block's rates.
    let mut marks = [[0.0; 2]; 2];
    let mut mark_rows = [0usize; 2];
    let flush = |out: &mut RateRegressors,
                 sum_r: &mut [f64; 3],
                 sum_h: &mut [Vec<f64>; 3],
                 count: &mut usize,
                 row: usize,
                 marks: &[[f64; 2]; 2],
                 mark_rows: &[usize; 2]| {
        if *count > 0 {
            let scale = 1.0 / (*count as f64 * dt);
            out.rows.push(row);
            out.counts.push(*count);
            out.residual.push(sum_r.map(|x| x * scale));
            out.regressors.push(std::array::from_fn(|i| {
                sum_h[i].iter().map(|x| x * scale).collect()
            }));
            let span = (mark_rows[1] - mark_rows[0]).max(1) as f64 * dt;
            let rate = |i: usize| (marks[1][i] - marks[0][i]) / span;
            out.rates.push([rate(0), rate(1)]);
        }
        *sum_r = [0.0; 3];
        for h in sum_h.iter_mut() {
            h.fill(0.0);
        }
        *count = 0;
    };
    let start = |a: &[f64]| if n > 1 { 2.0 * a[0] - a[1] } else { a[0] };
    let (mut t_prev, mut b_prev) = (start(theta), start(beta));
    let mut current = grid[0] / block;
    for k in 0..n {
        let b = grid[k] / block;
        if b != current {
            flush(
                &mut out, &mut sum_r, &mut sum_h, &mut count, last_row, &marks, &mark_rows,
            );
            current = b;
        }
        if b >= last_block {
            break;
        }
        let contiguous = k == 0 || grid[k] == grid[k - 1] + 1;
        if contiguous {
            if count == 0 {
                marks[0] = [t_prev, b_prev];
                mark_rows[0] = grid[k];
            }
            marks[1] = [theta[k], beta[k]];
            mark_rows[1] = grid[k] + 1;
            let w = kinematic_increment([t_prev, theta[k]], [b_prev, beta[k]], dt, earth_rate);
            let tm = 0.5 * (t_prev + theta[k]);
            let bd = beta[k] - b_prev;
            for (i, s) in sum_r.iter_mut().enumerate() {
                *s += dtheta[i][k] - w[i];
            }
            for (j, p) in params.iter().enumerate() {
                let g = p.column(w, tm, bd, dt);
                for i in 0..3 {
                    sum_h[i][j] += g[i];
                }
            }
            count += 1;
            last_row = k;
        }
        t_prev = theta[k];
        b_prev = beta[k];
    }
    if current < last_block {
        flush(
            &mut out, &mut sum_r, &mut sum_h, &mut count, last_row, &marks, &mark_rows,
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::simulate::geometry::{
        DEG, earth_rate_enu, mat_mul, mat_vec, rot_x, rot_z, transpose,
    };

    /// The slow obvious oracle: the body rate integrated over the row by 200-point midpoint
    /// sums of the explicit kinematics.
    fn oracle(w1: f64, w2: f64, phase: f64, t0: f64, dt: f64, earth: [f64; 3]) -> [f64; 3] {
        let steps = 200;
        let h = dt / f64::from(steps);
        let mut s = [0.0; 3];
        for i in 0..steps {
            let t = t0 + (f64::from(i) + 0.5) * h;
            let (th, be) = (w1 * t + phase, w2 * t);
            let c_nb = transpose(&mat_mul(&rot_x(be), &rot_z(th)));
            let e = mat_vec(&c_nb, earth);
            let r = [w2 * th.cos() + e[0], -w2 * th.sin() + e[1], w1 + e[2]];
            for j in 0..3 {
                s[j] += r[j] * h;
            }
        }
        s
    }

    #[test]
    fn kinematic_increments_match_the_integrated_kinematics() {
        let earth = earth_rate_enu(39.98);
        for (w1, w2) in [
            (60.0 * DEG, 6.0 * DEG),
            (60.0 * DEG, 0.0),
            (1e-5, 6.0 * DEG),
        ] {
            let dt = 0.005;
            for k in [0usize, 1000, 77_777] {
                let t0 = k as f64 * dt;
                let got = kinematic_increment(
                    [w1 * t0, w1 * (t0 + dt)],
                    [w2 * t0, w2 * (t0 + dt)],
                    dt,
                    earth,
                );
                let want = oracle(w1, w2, 0.0, t0, dt, earth);
                for i in 0..3 {
                    // The Earth part's midpoint attitude: |w_ie| dt (w1 dt)^2 / 24 = 4e-13 rad
                    // per row at 60 deg/s (the oracle's own error is 1e-17).
                    assert!(
                        (got[i] - want[i]).abs() < 1e-12,
                        "{w1} {w2} {k} {i}: {} vs {}",
                        got[i],
                        want[i]
                    );
                }
            }
        }
    }

    #[test]
    fn the_residual_of_injected_errors_is_their_regression() {
        // Increments with known errors added to the exact kinematic ones: the block residuals
        // are the regressors times the errors, exactly (the model is linear by construction).
        let (w1, w2, dt) = (60.0 * DEG, 6.0 * DEG, 0.005);
        let earth = earth_rate_enu(39.98);
        let n = 20_000;
        let theta: Vec<f64> = (1..=n).map(|k| w1 * k as f64 * dt + 0.3).collect();
        let beta: Vec<f64> = (1..=n).map(|k| w2 * k as f64 * dt).collect();
        let names = [
            "dK_x",
            "gamma_yx",
            "gamma_zy",
            "eps_y",
            "inner_offset",
            "c1_x",
        ];
        let params: Vec<RateParameter> =
            names.iter().map(|n| rate_parameter(n).unwrap().0).collect();
        let x = [9.0, -2.0, 2.0, 0.011, 5.0, 0.3];
        // The truth made independently: each row's kinematic increment plus the errors'
        // columns computed from the oracle increments.
        let mut dtheta: [Vec<f64>; 3] = Default::default();
        for k in 0..n {
            let t0 = k as f64 * dt;
            let mut w = oracle(w1, w2, 0.3, t0, dt, earth);
            let base = w;
            let tm = w1 * (t0 + 0.5 * dt) + 0.3;
            for (p, xj) in params.iter().zip(x) {
                let g = p.column(base, tm, w2 * dt, dt);
                for i in 0..3 {
                    w[i] += g[i] * xj;
                }
            }
            for i in 0..3 {
                dtheta[i].push(w[i]);
            }
        }
        // theta starts at 0.3 at t = 0; the kernel extrapolates row 0's start to it.
        let grid: Vec<usize> = (0..n).collect();
        let r = rate_regressors(
            &params,
            [&dtheta[0], &dtheta[1], &dtheta[2]],
            &theta,
            &beta,
            &grid,
            dt,
            earth,
            200,
        );
        assert_eq!(r.rows.len(), 100);
        assert!(r.counts.iter().all(|&c| c == 200));
        // Constant rates: the block rates are the table's.
        for rate in &r.rates {
            assert!((rate[0] - w1).abs() < 1e-12 && (rate[1] - w2).abs() < 1e-12);
        }
        // Rows lost: the row after each gap is left out of its block, and the rest still obey
        // the model; a block cut by the record's end is not returned.
        let keep: Vec<usize> = (0..n - 50).filter(|k| k % 997 != 500).collect();
        let pick = |v: &[f64]| -> Vec<f64> { keep.iter().map(|&k| v[k]).collect() };
        let (d0, d1, d2) = (pick(&dtheta[0]), pick(&dtheta[1]), pick(&dtheta[2]));
        let holed = rate_regressors(
            &params,
            [&d0, &d1, &d2],
            &pick(&theta),
            &pick(&beta),
            &keep,
            dt,
            earth,
            200,
        );
        assert_eq!(holed.rows.len(), 99);
        let short: usize = holed.counts.iter().filter(|&&c| c < 200).count();
        assert!(short > 15, "{:?}", holed.counts);
        for b in 0..holed.rows.len() {
            for i in 0..3 {
                let hx: f64 = holed.regressors[b][i]
                    .iter()
                    .zip(x)
                    .map(|(h, xj)| h * xj)
                    .sum();
                assert!((holed.residual[b][i] - hx).abs() < 2e-10);
            }
        }
        for b in 0..r.rows.len() {
            for i in 0..3 {
                let hx: f64 = r.regressors[b][i].iter().zip(x).map(|(h, xj)| h * xj).sum();
                // Up to the Earth part's midpoint error of the kinematic increment, 8e-11
                // rad/s (see the module doc).
                assert!(
                    (r.residual[b][i] - hx).abs() < 2e-10,
                    "block {b} axis {i}: {} vs {hx}",
                    r.residual[b][i]
                );
            }
        }
        // The bias's regressor is 1 deg/h per deg/h.
        assert!((r.regressors[0][1][3] / DEG_PER_H - 1.0).abs() < 1e-12);
        assert_eq!(rate_parameter("eps_q"), None);
    }
}
