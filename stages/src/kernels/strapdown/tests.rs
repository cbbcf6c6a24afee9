//! Navigation tests on simulated turntable records (methods.md 9's sanity requirement), the
//! two-sample algorithm's order, free-inertial behaviour and input errors.

use super::attitude::{Mat3, attitude_error, quat_to_dcm};
use super::*;
use crate::kernels::simulate::geometry::{
    ARCSEC, C_B_A, DEG, mat_mul, mat_vec, rot_x, rot_z, transpose,
};
use crate::kernels::simulate::{Recording, SimParams, preset, simulate};

/// A preset with every error off, negligible quantisation and an exact encoder (methods.md 9's
/// sanity case), with accelerometers.
pub(crate) fn noise_free(name: &str, duration_s: f64) -> SimParams {
    let mut p = preset(name).expect("preset");
    p.seed = 7;
    p.duration_s = duration_s;
    p.pulse_weight_arcsec = [1e-5; 3];
    p.arw_deg_rth = Some([0.0; 3]);
    p.bias_deg_h = [0.0; 3];
    p.bias_instability_deg_h = [0.0; 3];
    p.rrw_deg_h_rth = [0.0; 3];
    p.temperature_trend = Some(false);
    p.harmonics = Some(Vec::new());
    p.rate_ripple = Some(Vec::new());
    p.sf_error_ppm = [0.0; 3];
    p.misalignment_arcsec = [0.0; 5];
    p.bprime_bias_deg_h = [0.0; 3];
    p.lock_in_deg_s = 0.0;
    p.sf_run_scatter_ppm = [0.0; 2];
    p.sf_drift_ppm = 0.0;
    p.accelerometers = true;
    p.acc_vrw_ug_rthz = 0.0;
    p.acc_quantum_m_s = 0.0;
    p.encoder_noise_deg = 0.0;
    p.encoder_resolution_deg = 0.0;
    p
}

/// Body-frame increments of a recording, summed over `group` rows (a record at `fs / group`).
pub(crate) struct Increments {
    pub time: Vec<f64>,
    pub dtheta: [Vec<f64>; 3],
    pub dv: [Vec<f64>; 3],
    pub dt: f64,
}

pub(crate) fn increments(rec: &Recording, group: usize) -> Increments {
    let cab = transpose(&C_B_A);
    let w = rec.truth.pulse_weight_arcsec;
    let acc = rec.acc.as_ref().expect("accelerometers");
    let rows = rec.time.len() / group;
    let mut out = Increments {
        time: Vec::with_capacity(rows),
        dtheta: std::array::from_fn(|_| Vec::with_capacity(rows)),
        dv: std::array::from_fn(|_| Vec::with_capacity(rows)),
        dt: group as f64 / rec.truth.sample_rate_hz,
    };
    for r in 0..rows {
        let (th, v) = (r * group..(r + 1) * group).fold(([0.0; 3], [0.0; 3]), |(th, v), k| {
            let a: [f64; 3] = std::array::from_fn(|i| rec.gyro[i][k] as f64 * w[i] * ARCSEC);
            let b = mat_vec(&cab, a);
            let va = mat_vec(&cab, std::array::from_fn(|i| acc[i][k]));
            (
                std::array::from_fn(|i| th[i] + b[i]),
                std::array::from_fn(|i| v[i] + va[i]),
            )
        });
        out.time.push(rec.time[(r + 1) * group - 1]);
        for (col, x) in out.dtheta.iter_mut().zip(th) {
            col.push(x);
        }
        for (col, x) in out.dv.iter_mut().zip(v) {
            col.push(x);
        }
    }
    out
}

pub(crate) fn true_attitude(rec: &Recording, t: f64) -> Mat3 {
    let beta = rec.truth.outer_angle_deg_at(t) * DEG;
    let theta = rec.inner_angle_deg_at(t) * DEG;
    mat_mul(&rot_x(beta), &rot_z(theta))
}

/// Largest errors of a static-mode run against the simulator's truth, over the output rows.
#[derive(Debug, Clone, Copy, Default)]
struct Errors {
    v_e: f64,
    v_n: f64,
    v_u: f64,
    /// Horizontal velocity at the end, m/s.
    v_h_end: f64,
    /// Attitude error norm, arcsec.
    attitude: f64,
}

fn static_run(rec: &Recording, inc: &Increments, algorithm: Algorithm, decimate: usize) -> Errors {
    let mut cfg = NavConfig::new(
        inc.dt,
        rec.truth.params.latitude_deg,
        116.34,
        rec.truth.params.height_m,
    );
    cfg.algorithm = algorithm;
    let c0 = true_attitude(rec, inc.time[0] - inc.dt);
    let mut out = NavOutput::default();
    let dth = [&inc.dtheta[0][..], &inc.dtheta[1][..], &inc.dtheta[2][..]];
    let dv = [&inc.dv[0][..], &inc.dv[1][..], &inc.dv[2][..]];
    navigate(&cfg, &c0, dth, dv, &inc.time, decimate, &mut out).expect("navigate");
    let mut e = Errors::default();
    for (i, &t) in out.time.iter().enumerate() {
        e.v_e = e.v_e.max(out.v_e[i].abs());
        e.v_n = e.v_n.max(out.v_n[i].abs());
        e.v_u = e.v_u.max(out.v_u[i].abs());
        let phi = attitude_error(&quat_to_dcm(out.q_bn[i]), &true_attitude(rec, t));
        let a = phi.iter().map(|x| x * x).sum::<f64>().sqrt() / ARCSEC;
        e.attitude = e.attitude.max(a);
    }
    let last = out.len() - 1;
    e.v_h_end = out.v_e[last].hypot(out.v_n[last]);
    e
}

/// methods.md 9's sanity requirement: all errors zero, 1e-5" pulses, static mechanization for
/// 600 s at 200 Hz: `|v_E|`, `|v_N|` < 1e-6 m/s and attitude error < 0.01" throughout.
fn sanity(name: &str) -> Errors {
    let rec = simulate(&noise_free(name, 600.0)).unwrap();
    assert_eq!(rec.time.len(), 120_000);
    let inc = increments(&rec, 1);
    let e = static_run(&rec, &inc, Algorithm::Higher, 200);
    eprintln!("{name}: {e:?}");
    assert!(e.v_e < 1e-6 && e.v_n < 1e-6, "{name}: {e:?}");
    assert!(e.attitude < 0.01, "{name}: {e:?}");
    e
}

#[test]
fn sanity_step1_600_s() {
    // Measured: |v_E| 2.7e-8, |v_N| 9.1e-8 m/s, attitude 1.4e-5" (the 1e-5" pulses' own
    // wander); the inner axis is the only one that turns, so the rate has no coning.
    let e = sanity("step1");
    assert!(e.v_e < 2e-7 && e.v_n < 2e-7 && e.attitude < 1e-4, "{e:?}");
}

#[test]
fn sanity_step3_600_s() {
    // Dual axis, 60 and 6 deg/s: the case that needs the higher-order algorithm. Measured:
    // |v_E| 1.9e-8, |v_N| 7.8e-8 m/s, attitude 1.4e-5".
    let e = sanity("step3");
    assert!(e.v_e < 2e-7 && e.v_n < 2e-7 && e.attitude < 1e-4, "{e:?}");
}

/// Least-squares slope of `ln y` against `ln x`.
fn log_slope(x: &[f64], y: &[f64]) -> f64 {
    let (lx, ly): (Vec<f64>, Vec<f64>) = x.iter().zip(y).map(|(a, b)| (a.ln(), b.ln())).unzip();
    let n = lx.len() as f64;
    let (mx, my) = (lx.iter().sum::<f64>() / n, ly.iter().sum::<f64>() / n);
    let sxy: f64 = lx.iter().zip(&ly).map(|(a, b)| (a - mx) * (b - my)).sum();
    let sxx: f64 = lx.iter().map(|a| (a - mx) * (a - mx)).sum();
    sxy / sxx
}

#[test]
fn two_sample_error_grows_as_the_fourth_power_of_the_update_interval() {
    // The same step-3 record at 200, 100 and 50 Hz (increments summed over 1, 2, 4 rows),
    // i.e. two-sample update intervals of 10, 20 and 40 ms (with output rows every second,
    // an even number of rows, so that no update is cut short; at 25 Hz the 5-s rest would
    // end inside an update). The attitude error
    // after 600 s is the drift about the outer axis, (7/2880) w1^4 w2 T^4 per second (see
    // `coning`): a per-update error of order T^5, so T^4 per unit time. The velocity error
    // mixes that tilt (through gravity, also T^4) with sculling terms of order T^4 per
    // update (T^3 per unit time), so its slope lies between 3 and 4.
    let rec = simulate(&noise_free("step3", 600.0)).unwrap();
    let mut t = Vec::new();
    let mut att = Vec::new();
    let mut vel = Vec::new();
    let mut higher = Vec::new();
    for group in [1, 2, 4] {
        let inc = increments(&rec, group);
        let e = static_run(&rec, &inc, Algorithm::TwoSample, 200 / group);
        t.push(2.0 * inc.dt);
        att.push(e.attitude);
        vel.push(e.v_n.max(e.v_e));
        if group == 1 {
            higher.push(static_run(&rec, &inc, Algorithm::Higher, 200));
        }
    }
    let p_att = log_slope(&t, &att);
    let p_vel = log_slope(&t, &vel);
    eprintln!(
        "two-sample attitude {att:?} arcsec, velocity {vel:?} m/s; exponents {p_att:.3}, {p_vel:.3}"
    );
    assert!((p_att - 4.0).abs() < 0.15, "attitude exponent {p_att}");
    assert!(p_vel > 3.0 && p_vel < 4.0, "velocity exponent {p_vel}");
    // At 200 Hz: 3.7e-4" and 1.9e-5 m/s (methods.md 3.0), against the higher-order update's
    // 1.4e-5" (the pulse floor) and 8e-8 m/s.
    let h = higher[0];
    let ratio_att = att[0] / h.attitude;
    let ratio_vel = vel[0] / h.v_n.max(h.v_e);
    eprintln!("two-sample / higher at 200 Hz: attitude {ratio_att:.1}, velocity {ratio_vel:.1}");
    assert!(
        vel[0] > 1e-5 && ratio_vel > 50.0 && ratio_att > 10.0,
        "{ratio_att} {ratio_vel}"
    );
}

fn eye() -> Mat3 {
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
}

/// A short valid record: a slow spin and gravity.
fn small_record(n: usize) -> (Vec<f64>, [Vec<f64>; 3], [Vec<f64>; 3]) {
    let time = (1..=n).map(|k| k as f64 * 0.005).collect();
    let th = [vec![1e-5; n], vec![-2e-5; n], vec![5e-3; n]];
    let dv = [vec![1e-4; n], vec![0.0; n], vec![0.049; n]];
    (time, th, dv)
}

fn nav(
    cfg: &NavConfig,
    c0: &Mat3,
    rec: &(Vec<f64>, [Vec<f64>; 3], [Vec<f64>; 3]),
    decimate: usize,
    out: &mut NavOutput,
) -> Result<NavState, NavError> {
    let (time, th, dv) = rec;
    navigate(
        cfg,
        c0,
        [&th[0], &th[1], &th[2]],
        [&dv[0], &dv[1], &dv[2]],
        time,
        decimate,
        out,
    )
}

#[test]
fn bad_inputs_are_errors_naming_the_row_or_parameter() {
    let cfg = NavConfig::new(0.005, 39.98, 116.34, 50.0);
    let good = small_record(50);
    let mut out = NavOutput::default();
    assert!(nav(&cfg, &eye(), &good, 10, &mut out).is_ok());
    assert_eq!(out.len(), 5);

    let mut r = good.clone();
    r.1[1].pop();
    assert_eq!(
        nav(&cfg, &eye(), &r, 10, &mut out),
        Err(NavError::LengthMismatch {
            column: "dtheta_y",
            len: 49,
            expected: 50
        })
    );
    assert!(out.is_empty(), "the output is cleared on error");
    let mut r = good.clone();
    r.2[2].push(0.0);
    assert!(matches!(
        nav(&cfg, &eye(), &r, 10, &mut out),
        Err(NavError::LengthMismatch {
            column: "dv_z",
            len: 51,
            ..
        })
    ));
    for (col, name) in [(0, "dtheta_x"), (2, "dtheta_z")] {
        let mut r = good.clone();
        r.1[col][17] = f64::NAN;
        assert_eq!(
            nav(&cfg, &eye(), &r, 10, &mut out),
            Err(NavError::NonFinite {
                column: name,
                row: 17
            })
        );
    }
    let mut r = good.clone();
    r.2[1][3] = f64::INFINITY;
    assert_eq!(
        nav(&cfg, &eye(), &r, 10, &mut out),
        Err(NavError::NonFinite {
            column: "dv_y",
            row: 3
        })
    );
    let mut r = good.clone();
    r.0[40] = f64::NAN;
    assert_eq!(
        nav(&cfg, &eye(), &r, 10, &mut out),
        Err(NavError::NonFinite {
            column: "time",
            row: 40
        })
    );
    // Decreasing and repeated time.
    let mut r = good.clone();
    r.0[20] = r.0[18];
    assert!(matches!(
        nav(&cfg, &eye(), &r, 10, &mut out),
        Err(NavError::TimeNotIncreasing { row: 20, .. })
    ));
    let mut r = good.clone();
    r.0[31] = r.0[30];
    assert!(matches!(
        nav(&cfg, &eye(), &r, 10, &mut out),
        Err(NavError::TimeNotIncreasing { row: 31, .. })
    ));
    // Parameters.
    for lat in [90.0, -90.0, 91.0, f64::NAN, f64::INFINITY] {
        let mut c = cfg;
        c.latitude_deg = lat;
        assert!(
            matches!(
                nav(&c, &eye(), &good, 10, &mut out),
                Err(NavError::InvalidParameter {
                    name: "latitude_deg",
                    ..
                })
            ),
            "latitude {lat}"
        );
    }
    for dt in [0.0, -0.005, f64::NAN] {
        let mut c = cfg;
        c.dt = dt;
        assert!(matches!(
            nav(&c, &eye(), &good, 10, &mut out),
            Err(NavError::InvalidParameter { name: "dt", .. })
        ));
    }
    let mut c = cfg;
    c.longitude_deg = f64::NAN;
    assert!(matches!(
        nav(&c, &eye(), &good, 10, &mut out),
        Err(NavError::InvalidParameter {
            name: "longitude_deg",
            ..
        })
    ));
    let mut c = cfg;
    c.height_m = f64::INFINITY;
    assert!(matches!(
        nav(&c, &eye(), &good, 10, &mut out),
        Err(NavError::InvalidParameter {
            name: "height_m",
            ..
        })
    ));
    let mut c = cfg;
    c.initial_velocity_enu[1] = f64::NAN;
    assert!(matches!(
        nav(&c, &eye(), &good, 10, &mut out),
        Err(NavError::InvalidParameter {
            name: "initial_velocity_n",
            ..
        })
    ));
    assert!(matches!(
        nav(&cfg, &eye(), &good, 0, &mut out),
        Err(NavError::InvalidParameter {
            name: "decimate",
            ..
        })
    ));
    // Not a rotation: scaled, reflected, NaN.
    let mut c0 = eye();
    c0[0][0] = 1.01;
    assert!(matches!(
        nav(&cfg, &c0, &good, 10, &mut out),
        Err(NavError::InitialAttitude { .. })
    ));
    let mut c0 = eye();
    c0[2][2] = -1.0;
    assert!(matches!(
        nav(&cfg, &c0, &good, 10, &mut out),
        Err(NavError::InitialAttitude { .. })
    ));
    let mut c0 = eye();
    c0[1][0] = f64::NAN;
    assert!(matches!(
        nav(&cfg, &c0, &good, 10, &mut out),
        Err(NavError::InitialAttitude { .. })
    ));
    // The messages name the culprit.
    let e = NavError::NonFinite {
        column: "dv_y",
        row: 3,
    };
    assert_eq!(e.to_string(), "dv_y[3] is not finite");
    // Empty input is fine: the initial state comes back.
    let empty = small_record(0);
    let s = nav(&cfg, &eye(), &empty, 10, &mut out).unwrap();
    assert!(out.is_empty() && s.q_bn == [1.0, 0.0, 0.0, 0.0] && s.v_enu == [0.0; 3]);
}

#[test]
fn extreme_inputs_do_not_panic() {
    // Huge increments, a latitude at the edge, a single row, a decimation beyond the record,
    // one-row updates: results may be meaningless but every call returns.
    let mut out = NavOutput::default();
    for algorithm in [Algorithm::Higher, Algorithm::TwoSample] {
        for mode in [NavMode::Static, NavMode::Free] {
            let mut cfg = NavConfig::new(1.0, 89.999_999, 0.0, 0.0);
            cfg.algorithm = algorithm;
            cfg.mode = mode;
            for n in [1, 2, 3, 5, 17, 33] {
                let mut r = small_record(n);
                for c in 0..3 {
                    r.1[c].iter_mut().for_each(|x| *x *= 1e200);
                    r.2[c].iter_mut().for_each(|x| *x *= 1e300);
                }
                for decimate in [1, 3, 4, 16, usize::MAX] {
                    let s = nav(&cfg, &eye(), &r, decimate, &mut out);
                    assert!(s.is_ok());
                }
            }
        }
    }
}

#[test]
fn output_rows_follow_the_decimation_and_batching_changes_no_bit() {
    // 1000 rows of the turntable motion. Decimations that are multiples of the four-row
    // update give the same updates whether they run one at a time (decimate 4) or four at
    // once (the lanes): the same state to the bit at every common row.
    let rec = simulate(&noise_free("step3", 10.0)).unwrap();
    let inc = increments(&rec, 1);
    let dth = [&inc.dtheta[0][..], &inc.dtheta[1][..], &inc.dtheta[2][..]];
    let dv = [&inc.dv[0][..], &inc.dv[1][..], &inc.dv[2][..]];
    let c0 = true_attitude(&rec, 0.0);
    let cfg = NavConfig::new(inc.dt, 39.98, 116.34, 50.0);
    let mut fine = NavOutput::default();
    let mut coarse = NavOutput::default();
    let end_fine = navigate(&cfg, &c0, dth, dv, &inc.time, 4, &mut fine).unwrap();
    let end_coarse = navigate(&cfg, &c0, dth, dv, &inc.time, 200, &mut coarse).unwrap();
    assert_eq!(fine.len(), 500);
    assert_eq!(coarse.len(), 10);
    assert_eq!(end_fine, end_coarse);
    for (i, t) in coarse.time.iter().enumerate() {
        let j = 50 * i + 49;
        assert_eq!(fine.time[j], *t);
        assert_eq!(fine.q_bn[j], coarse.q_bn[i]);
        assert_eq!(
            (fine.v_e[j], fine.v_n[j], fine.v_u[j]),
            (coarse.v_e[i], coarse.v_n[i], coarse.v_u[i])
        );
    }
    // Row times are those of the rows the output follows.
    for (i, t) in coarse.time.iter().enumerate() {
        assert_eq!(*t, inc.time[200 * i + 199]);
    }
    // A decimation of 7 (not a multiple of 4): a row after every 7 input rows, each after a
    // shortened three-row update, which is exact only for a quadratic rate (4e-12 rad per
    // update here); the state stays close to the four-row one.
    let mut odd = NavOutput::default();
    let end_odd = navigate(&cfg, &c0, dth, dv, &inc.time, 7, &mut odd).unwrap();
    assert_eq!(odd.len(), 2000 / 7);
    assert_eq!(odd.time[0], inc.time[6]);
    let phi = attitude_error(&quat_to_dcm(end_odd.q_bn), &quat_to_dcm(end_fine.q_bn));
    assert!(phi.iter().all(|x| x.abs() < 1e-8), "{phi:?}");
    // The quaternion stays normalised.
    for q in &fine.q_bn {
        let n: f64 = q.iter().map(|x| x * x).sum();
        assert!((n - 1.0).abs() < 1e-15, "{n}");
    }
}

#[test]
fn euler_outputs_describe_the_attitude() {
    // A level IMU heading 30 deg (y_b 30 deg East of North) at rest, pitched by 5 deg; the
    // outputs are the Euler angles of the attitude quaternion.
    let c0 =
        super::attitude::dcm_from_euler(2f64.to_radians(), 5f64.to_radians(), 30f64.to_radians());
    let n = 400;
    let cfg = NavConfig::new(0.005, 39.98, 116.34, 50.0);
    let w = mat_vec(&transpose(&c0), super::earth::earth_rate_enu(39.98 * DEG));
    let f = mat_vec(
        &transpose(&c0),
        [0.0, 0.0, super::earth::normal_gravity(39.98, 50.0)],
    );
    let time: Vec<f64> = (1..=n).map(|k| k as f64 * 0.005).collect();
    let th: [Vec<f64>; 3] = std::array::from_fn(|i| vec![w[i] * 0.005; n]);
    let dv: [Vec<f64>; 3] = std::array::from_fn(|i| vec![f[i] * 0.005; n]);
    let mut out = NavOutput::default();
    navigate(
        &cfg,
        &c0,
        [&th[0], &th[1], &th[2]],
        [&dv[0], &dv[1], &dv[2]],
        &time,
        100,
        &mut out,
    )
    .unwrap();
    for i in 0..out.len() {
        assert!((out.roll_deg[i] - 2.0).abs() < 1e-9, "{}", out.roll_deg[i]);
        assert!(
            (out.pitch_deg[i] - 5.0).abs() < 1e-9,
            "{}",
            out.pitch_deg[i]
        );
        assert!(
            (out.heading_deg[i] - 30.0).abs() < 1e-9,
            "{}",
            out.heading_deg[i]
        );
        assert!((out.lat_deg[i] - 39.98).abs() < 1e-12 && (out.lon_deg[i] - 116.34).abs() < 1e-12);
        assert_eq!(out.h_m[i], 50.0);
        assert!(out.v_e[i].abs() < 1e-12 && out.v_n[i].abs() < 1e-12 && out.v_u[i].abs() < 1e-12);
    }
}
