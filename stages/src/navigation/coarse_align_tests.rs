//! `coarse_align` on simulated records whose attitude is known: the turntable's angles give
//! `C_b^n = R_x(beta) R_z(theta)` at every row.

use super::coarse_align::factory;
use crate::kernels::simulate::geometry::{mat_mul, rot_x, rot_z};
use crate::kernels::strapdown::attitude::{attitude_error, dcm_from_euler};
use crate::kernels::strapdown::tests::noise_free;
use crate::signal::test_stage::run_stage;
use crate::three_step::test_support::prepared;
use sagnac_engine::Table;

/// The stage's attitude error at the window's end against the table's angles there (rad:
/// the small-angle rotation vector, its z the heading error) and the warnings.
fn align(input: &Table, params: &str) -> ([f64; 3], Vec<String>) {
    let (out, w) = run_stage(&factory(), params, std::slice::from_ref(input)).unwrap();
    let get = |c: &str| out[0].f64_values(c).unwrap()[0];
    let got = dcm_from_euler(
        get("roll").to_radians(),
        get("pitch").to_radians(),
        get("heading").to_radians(),
    );
    let end = get("time");
    let time = input.f64_values("time").unwrap();
    let row = time.iter().position(|t| (t - end).abs() < 1e-9).unwrap();
    let theta = input.f64_values("table_angle").unwrap()[row].to_radians();
    let beta = input.f64_values("outer_table_angle").unwrap()[row].to_radians();
    let truth = mat_mul(&rot_x(beta), &rot_z(theta));
    (attitude_error(&got, &truth), w)
}

#[test]
fn a_noise_free_turning_record_is_aligned_to_the_tables_attitude() {
    // The alignment preset (inner +-20 revolutions at 60 deg/s, outer locked), every error
    // off; 120 s, rest and spin-up included, and the whole first 10 minutes.
    let p = noise_free("alignment", 605.0);
    let input = prepared(&p, true, &[]);
    for params in ["duration_s = 120.0", ""] {
        let (e, w) = align(&input, params);
        eprintln!("{params:?}: {e:?}");
        // The kernel is exact to 1e-10 rad on exact increments; here the table angles are
        // sync's delay-compensated ones (microseconds of residual delay at 60 deg/s).
        assert!(e[0].abs() < 1e-6 && e[1].abs() < 1e-6, "{e:?}");
        assert!(e[2].abs() < 1e-5, "{e:?}");
        assert!(!w.iter().any(|w| w.contains("departs")), "{w:?}");
    }
}

#[test]
fn a_record_that_is_too_short_or_moves_is_said_so() {
    let p = noise_free("alignment", 30.0);
    let input = prepared(&p, true, &[]);
    let e = run_stage(
        &factory(),
        "duration_s = 60.0",
        std::slice::from_ref(&input),
    )
    .unwrap_err();
    assert!(e.contains("duration_s = 60") && e.contains("30."), "{e}");
    let e = run_stage(
        &factory(),
        "duration_s = -1.0",
        std::slice::from_ref(&input),
    )
    .unwrap_err();
    assert!(e.contains("duration_s"), "{e}");
    // Uncompensated accelerometers: a 1 mg bias on every axis.
    let mut p = noise_free("alignment", 60.0);
    p.acc_bias_ug = [1000.0; 3];
    let input = prepared(&p, true, &[]);
    let (_, w) = align(&input, "");
    assert!(
        w.iter().any(|w| w.contains("departs from gravity's")),
        "{w:?}"
    );
}

#[test]
fn at_start_gives_the_attitude_before_the_first_row() {
    let p = noise_free("alignment", 130.0);
    let input = prepared(&p, true, &[]);
    let (out, _) = run_stage(
        &factory(),
        "duration_s = 120.0\nat = \"start\"",
        std::slice::from_ref(&input),
    )
    .unwrap();
    let get = |c: &str| out[0].f64_values(c).unwrap()[0];
    let time = input.f64_values("time").unwrap();
    let dt = time[1] - time[0];
    assert!(
        (get("time") - (time[0] - dt)).abs() < 1e-9,
        "{}",
        get("time")
    );
    let got = dcm_from_euler(
        get("roll").to_radians(),
        get("pitch").to_radians(),
        get("heading").to_radians(),
    );
    // The table's angles one sample before the first row, extrapolated.
    let back = |c: &str| {
        let a = input.f64_values(c).unwrap();
        (2.0 * a[0] - a[1]).to_radians()
    };
    let truth = mat_mul(
        &rot_x(back("outer_table_angle")),
        &rot_z(back("table_angle")),
    );
    let e = attitude_error(&got, &truth);
    assert!(e.iter().all(|x| x.abs() < 1e-5), "{e:?}");
    // Refused words are a parameter error.
    let e = run_stage(&factory(), "at = \"middle\"", std::slice::from_ref(&input)).unwrap_err();
    assert!(e.contains("at"), "{e}");
}
