//! The sensitivity regressors against the closed forms of methods.md 3.1 and 3.3 (Earth-free,
//! constant rates from t = 0) and against the full nonlinear navigation of simulated records
//! with the paper's errors injected (methods.md 3.5, items 1 and 2).

use super::*;
use crate::kernels::simulate::geometry::{
    DEG, earth_rate_enu, mat_mul, mat_vec, rot_x, rot_z, transpose,
};
use crate::kernels::simulate::simulate;
use crate::kernels::strapdown::tests::{increments, noise_free, true_attitude};
use crate::kernels::strapdown::{NavConfig, NavOutput, navigate};

const G: f64 = 9.8;

/// Exact increments (3-node Gauss-Legendre per row, exact to 1e-12 here) of the attitude
/// `C(t) = R_x(b0 + w2 t) R_z(w1 t)` on a non-rotating Earth with `f^n = (0, 0, g)`.
fn motion(w1: f64, w2: f64, b0: f64, dt: f64, rows: usize) -> ([Vec<f64>; 3], [Vec<f64>; 3]) {
    let nodes = [
        (0.5 - 0.5 * (0.6f64).sqrt(), 5.0 / 18.0),
        (0.5, 8.0 / 18.0),
        (0.5 + 0.5 * (0.6f64).sqrt(), 5.0 / 18.0),
    ];
    let mut th: [Vec<f64>; 3] = Default::default();
    let mut v: [Vec<f64>; 3] = Default::default();
    for k in 0..rows {
        let (mut a, mut b) = ([0.0; 3], [0.0; 3]);
        for (u, wgt) in nodes {
            let t = (k as f64 + u) * dt;
            let (s, c) = (w1 * t).sin_cos();
            let rate = [w2 * c, -w2 * s, w1];
            let cbn = mat_mul(&rot_x(b0 + w2 * t), &rot_z(w1 * t));
            let f = mat_vec(&transpose(&cbn), [0.0, 0.0, G]);
            for i in 0..3 {
                a[i] += wgt * dt * rate[i];
                b[i] += wgt * dt * f[i];
            }
        }
        for i in 0..3 {
            th[i].push(a[i]);
            v[i].push(b[i]);
        }
    }
    (th, v)
}

fn names(list: &[&str]) -> Vec<Parameter> {
    list.iter().map(|n| parameter(n).unwrap().0).collect()
}

#[test]
fn step1_regressors_equal_the_closed_form_without_earth_rate() {
    // methods.md 3.1: beta = -90 deg, theta = W t, 60 deg/s for 600 s, at 200 Hz.
    let (w, dt, rows) = (60.0 * DEG, 0.005, 120_000);
    let (th, v) = motion(w, 0.0, -90.0 * DEG, dt, rows);
    let list = [
        "dK_z", "eps_z", "gamma_xz", "gamma_yz", "phi_E0", "phi_N0", "dK_x", "eps_x",
    ];
    let params = names(&list);
    let setting = Setting {
        dt,
        earth_rate: [0.0; 3],
        initial_c_b_n: rot_x(-90.0 * DEG),
    };
    let r = propagate(
        &setting,
        &params,
        [&th[0], &th[1], &th[2]],
        [&v[0], &v[1], &v[2]],
        2000,
    );
    assert_eq!(r.rows.len(), 60);
    let mut worst = 0.0_f64;
    for (i, &row) in r.rows.iter().enumerate() {
        let t = (row + 1) as f64 * dt;
        let (th1, c1, s1) = (
            w * t * t / 2.0,
            (w * t).sin() / w,
            (1.0 - (w * t).cos()) / w,
        );
        // H = g [[Theta1, t^2/2, 0, 0, 0, -t], [0, 0, -S1, t - C1, t, 0]] per SI unit.
        let east = [G * th1, G * t * t / 2.0, 0.0, 0.0, 0.0, -G * t];
        let north = [0.0, 0.0, -G * s1, G * (t - c1), G * t, 0.0];
        for j in 0..6 {
            let u = params[j].unit_si();
            let scale = east[0].abs().max(north[3].abs()) * u;
            for (got, want) in [(r.east[i][j], east[j] * u), (r.north[i][j], north[j] * u)] {
                // Relative to the column's size (a zero closed form is compared against the
                // largest regressor of the same unit).
                let size = want.abs().max(1e-3 * scale);
                worst = worst.max((got - want).abs() / size);
            }
        }
        // A constant-rate Earth-free step 1 does not see dK_x at all, and eps_x only through
        // the bounded CC: far below the dK_z column.
        assert!(
            r.east[i][6].abs() + r.north[i][6].abs() < 1e-9,
            "{}",
            r.north[i][6]
        );
    }
    assert!(worst < 1e-3, "relative difference {worst:e}");
}

#[test]
fn step3_regressors_follow_the_closed_form_without_earth_rate() {
    // methods.md 3.3: inner 60, outer 6 deg/s from beta = 0, 900 s. The closed forms hold to
    // O(g W2 x / W1^2): S_xy's column to 0.05 %, gamma_yx's to about 1 % (methods.md).
    let (w1, w2, dt, rows) = (60.0 * DEG, 6.0 * DEG, 0.005, 180_000);
    let (th, v) = motion(w1, w2, 0.0, dt, rows);
    let params = names(&["dK_x", "dK_y", "gamma_yx", "phi_E0", "phi_N0"]);
    let setting = Setting {
        dt,
        earth_rate: [0.0; 3],
        initial_c_b_n: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    };
    let r = propagate(
        &setting,
        &params,
        [&th[0], &th[1], &th[2]],
        [&v[0], &v[1], &v[2]],
        6000,
    );
    let last = r.rows.len() - 1;
    let t = (r.rows[last] + 1) as f64 * dt;
    let (u_ppm, u_as) = (1e-6, ARCSEC);
    // S_xy = (dK_x + dK_y) / 2: dv_N = -g S_xy W2 t^2 / 2, so each of dK_x and dK_y carries half
    // of S_xy's regressor.
    let s_xy = r.north[last][0] + r.north[last][1];
    let want = -G * w2 * t * t / 2.0 * u_ppm;
    assert!((s_xy / want - 1.0).abs() < 5e-4, "S_xy: {s_xy} vs {want}");
    // phi_E0 -> dv_N = g phi_E0 t and phi_N0 -> dv_E = -g phi_N0 t: exact for a static tilt
    // only to first order in the outer motion; the outer axis is East, so phi_E0 stays.
    let want = G * t * u_as;
    assert!(
        (r.north[last][3] / want - 1.0).abs() < 1e-3,
        "{}",
        r.north[last][3] / want
    );
    // gamma_yx: dv_E = (g gamma_yx / (2 W2)) (1 - cos W2 t) over the run.
    let mut worst = 0.0_f64;
    for (i, &row) in r.rows.iter().enumerate() {
        let t = (row + 1) as f64 * dt;
        let want = G / (2.0 * w2) * (1.0 - (w2 * t).cos()) * u_as;
        let size = G / w2 * u_as;
        worst = worst.max((r.east[i][2] - want).abs() / size);
    }
    assert!(worst < 0.02, "gamma_yx east: {worst}");
}

#[test]
fn the_regressors_predict_the_nonlinear_navigation_of_a_record_with_the_papers_errors() {
    // methods.md 3.5.1: a noise-free simulated record with the paper's mode differences as b'
    // errors, navigated in static mode from the true attitude, against H x from the same
    // increments: |v - H x| < 1e-4 m/s over each step, on the rotating Earth.
    let errors = crate::three_step::test_support::ERRORS;
    // What is left is of second order in the errors (attitude errors of 1e-4 rad acting on
    // each other through gravity): halving every error divides it by 4.
    for name in ["step1", "step3"] {
        let left = [1.0, 0.5].map(|s| model_residual(name, &errors, s));
        eprintln!(
            "{name}: |v - Hx| <= {:e} m/s (errors halved: {:e})",
            left[0], left[1]
        );
        assert!(left[0] < 1e-4, "{name}: {}", left[0]);
        let ratio = left[0] / left[1];
        // 4 for a purely quadratic remainder; third-order terms push it up a little.
        assert!((3.5..5.0).contains(&ratio), "{name}: ratio {ratio}");
    }
}

/// The largest `|v - H x|` (m/s) over 600 s of the preset `name` with `errors` times `scale`.
fn model_residual(name: &str, errors: &[(&str, f64); 11], scale: f64) -> f64 {
    {
        let mut p = noise_free(name, 600.0);
        p.sf_error_ppm = std::array::from_fn(|i| errors[i].1 * scale);
        p.misalignment_arcsec = std::array::from_fn(|i| errors[3 + i].1 * scale);
        p.bprime_bias_deg_h = std::array::from_fn(|i| errors[8 + i].1 * scale);
        let rec = simulate(&p).unwrap();
        let inc = increments(&rec, 1);
        let c0 = true_attitude(&rec, inc.time[0] - inc.dt);
        let lat = rec.truth.params.latitude_deg;
        let cfg = NavConfig::new(inc.dt, lat, 116.34, rec.truth.params.height_m);
        let mut out = NavOutput::default();
        let dth = [&inc.dtheta[0][..], &inc.dtheta[1][..], &inc.dtheta[2][..]];
        let dv = [&inc.dv[0][..], &inc.dv[1][..], &inc.dv[2][..]];
        navigate(&cfg, &c0, dth, dv, &inc.time, 200, &mut out).unwrap();
        let params: Vec<Parameter> = errors
            .iter()
            .map(|(n, _)| parameter(n).unwrap().0)
            .collect();
        let setting = Setting {
            dt: inc.dt,
            earth_rate: earth_rate_enu(lat),
            initial_c_b_n: c0,
        };
        let r = propagate(&setting, &params, dth, dv, 200);
        assert_eq!(r.rows.len(), out.len());
        let (mut worst, mut signal) = (0.0_f64, 0.0_f64);
        for i in 0..out.len() {
            let hx =
                |h: &[f64]| -> f64 { h.iter().zip(errors).map(|(a, (_, x))| a * x * scale).sum() };
            let (pe, pn) = (hx(&r.east[i]), hx(&r.north[i]));
            worst = worst
                .max((out.v_e[i] - pe).abs())
                .max((out.v_n[i] - pn).abs());
            signal = signal.max(out.v_e[i].abs()).max(out.v_n[i].abs());
        }
        assert!(signal > 0.02, "{name}: the errors must show ({signal})");
        worst
    }
}

#[test]
fn initial_attitude_columns_are_a_tilt_held_on_a_static_base() {
    // At rest, level, with Earth rate: an initial East tilt makes dv_N = g phi_E0 t (to the
    // Schuler-free first order over 60 s), and the regressors of a row count up from 0.
    let dt = 0.01;
    let rows = 6000;
    let g = 9.8;
    let w = earth_rate_enu(40.0);
    let th: [Vec<f64>; 3] = std::array::from_fn(|i| vec![w[i] * dt; rows]);
    let dv: [Vec<f64>; 3] = std::array::from_fn(|i| vec![if i == 2 { g * dt } else { 0.0 }; rows]);
    let params = names(&["phi_E0", "phi_N0", "eps_x"]);
    let setting = Setting {
        dt,
        earth_rate: w,
        initial_c_b_n: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    };
    let r = propagate(
        &setting,
        &params,
        [&th[0], &th[1], &th[2]],
        [&dv[0], &dv[1], &dv[2]],
        100,
    );
    let t = 60.0;
    let last = r.rows.len() - 1;
    assert!((r.north[last][0] / (g * t * ARCSEC) - 1.0).abs() < 1e-3);
    assert!((r.east[last][1] / (-g * t * ARCSEC) - 1.0).abs() < 1e-3);
    // eps_x: phi_E = -eps_x t, dv_N = -g eps_x t^2 / 2.
    let want = -g * DEG_PER_H * t * t / 2.0;
    assert!(
        (r.north[last][2] / want - 1.0).abs() < 1e-3,
        "{}",
        r.north[last][2] / want
    );
    assert_eq!(parameter("dK_q"), None);
    assert_eq!(parameter("eps_z"), Some((Parameter::Bias(2), "deg/h")));
}
