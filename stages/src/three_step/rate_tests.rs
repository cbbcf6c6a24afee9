//! `calib_step2` and `calib_step3b` on simulated step records through `sync` and
//! `compensate`: least squares on their output recovers the injected errors (methods.md 3.5
//! item 3 for the rate domain), the delay matters as methods.md says, and records of the wrong
//! motion are refused.

use super::rate::{RateStep, default_parameters, factory};
use super::test_support::{least_squares, prepared, truth, truths, with_errors};
use crate::kernels::simulate::preset;
use crate::kernels::strapdown::tests::noise_free;
use crate::signal::test_stage::{run_stage, with_schema};
use sagnac_engine::Table;

fn step(s: RateStep, params: &str, input: &Table) -> Result<(Table, Vec<String>), String> {
    run_stage(&factory(s), params, std::slice::from_ref(input)).map(|(mut t, w)| (t.remove(0), w))
}

fn axes(s: RateStep) -> &'static [&'static str] {
    match s {
        RateStep::Two => &["r_x", "r_y"],
        RateStep::ThreeB => &["r_x", "r_y", "r_z"],
    }
}

/// Least squares on the whole noise-free `name` record with the paper's errors, compensated
/// with `known` first.
fn estimate(s: RateStep, name: &str, known: &[(&str, f64)]) -> Vec<(String, f64)> {
    let p = with_errors(noise_free(name, preset(name).unwrap().duration_s));
    let input = prepared(&p, true, known);
    let (out, warnings) = step(s, "", &input).unwrap();
    // The spin-ups, reversals and stops are left out, and the rests, and said so; nothing
    // else is wrong.
    assert!(
        warnings.len() == 2
            && warnings[0].contains("blocks left out because a table rate changes")
            && warnings[1].contains("blocks at rest left out"),
        "{warnings:?}"
    );
    let names = default_parameters(s);
    let x = least_squares(&out, axes(s), names);
    names.iter().map(|n| (*n).to_owned()).zip(x).collect()
}

/// Step 2's noise-free estimates of `names`: the paper's errors, the harmonic nuisances zero
/// (no azimuth or level error is injected).
fn assert_step_2_gives_back_the_errors(names: &[&str], x: &[f64]) {
    for (n, x) in names.iter().zip(x) {
        let want = if n.starts_with("c1") || n.starts_with("s1") {
            0.0
        } else {
            truth(n)
        };
        let tolerance = if want == 0.0 { 1e-4 } else { 1e-3 * want.abs() };
        assert!((x - want).abs() < tolerance, "{n}: {x} vs {want}");
    }
}

#[test]
fn noise_free_records_give_back_the_injected_errors_in_the_rate_domain() {
    // Step 2 on the step-1 record as it comes (the rate domain does not need the other
    // steps' values: the x and y gyros see only the Earth rate besides the inner rate's
    // tilts), step 3b on the step-3 record compensated with the steps 1 and 2 parameters.
    let two = estimate(RateStep::Two, "step1", &[]);
    let rest = ["dK_z", "gamma_xz", "gamma_yz", "eps_x", "eps_y", "eps_z"];
    let three = estimate(RateStep::ThreeB, "step3", &truths(&rest));
    for (label, got) in [("step2", &two), ("step3b", &three)] {
        for (n, x) in got {
            let want = if label == "step3b" && n.starts_with("eps_") {
                // Already compensated: the residual is zero.
                0.0
            } else {
                truth(n)
            };
            eprintln!("{label} {n}: {x:.6} (truth {want})");
            let tolerance = match n.as_str() {
                // The nuisances: no azimuth or level error was injected; the inner offset takes
                // up what sync's delay estimate leaves (measured 0.38" = 60 deg/s x 1.7 us).
                "c1_x" | "s1_x" | "c1_y" | "s1_y" => 1e-4,
                "inner_offset" => 1.0,
                _ if want == 0.0 => 1e-4,
                _ => 1e-3 * want.abs(),
            };
            assert!((x - want).abs() < tolerance, "{label} {n}: {x} vs {want}");
        }
    }
}

#[test]
fn step_2_writes_the_z_axis_and_gives_back_the_z_gyros_errors_when_asked() {
    // The balanced +- inner rotation of the step-1 record separates the z gyro's scale factor
    // (odd in the rate) from its bias (even); without a z parameter there is no r_z.
    let p = with_errors(noise_free("step1", preset("step1").unwrap().duration_s));
    let input = prepared(&p, true, &[]);
    let names = [
        "eps_x", "eps_y", "gamma_xz", "gamma_yz", "dK_z", "eps_z", "c1_z", "s1_z",
    ];
    let params = format!("parameters = {names:?}");
    let (out, _) = step(RateStep::Two, &params, &input).unwrap();
    let x = least_squares(&out, &["r_x", "r_y", "r_z"], &names);
    for (n, x) in names.iter().zip(x) {
        eprintln!("{n}: {x:.6}");
        // The z harmonics are nuisances: even with every error off the z residual keeps a
        // first harmonic of 0.0026 deg/h (1.2e-8 of the inner rate; not yet explained), which
        // they take up, orthogonal to the rest over whole revolutions.
        if n.starts_with("c1") || n.starts_with("s1") {
            continue;
        }
        let want = truth(n);
        assert!((x - want).abs() < 1e-3 * want.abs(), "{n}: {x} vs {want}");
    }
    let (plain, _) = step(RateStep::Two, "", &input).unwrap();
    assert!(plain.schema().field_with_name("r_z").is_err());
}

#[test]
fn an_uncompensated_delay_is_flagged_and_biases_step_3b() {
    // Without sync the recorded angle lags by the simulator's 1 ms: the stage warns, and the
    // delay shows up in the inner offset (60 deg/s x 1 ms = 216 arcsec), not in the five.
    let p = with_errors(noise_free("step3", 300.0));
    let rest = ["dK_z", "gamma_xz", "gamma_yz", "eps_x", "eps_y", "eps_z"];
    let input = prepared(&p, false, &truths(&rest));
    let (out, warnings) = step(RateStep::ThreeB, "", &input).unwrap();
    assert!(
        warnings.iter().any(|w| w.contains("not delay-compensated")),
        "{warnings:?}"
    );
    let names = default_parameters(RateStep::ThreeB);
    let x = least_squares(&out, axes(RateStep::ThreeB), names);
    let get = |n: &str| x[names.iter().position(|m| *m == n).unwrap()];
    eprintln!("inner_offset without sync: {} arcsec", get("inner_offset"));
    assert!(
        (get("inner_offset").abs() - 216.0).abs() < 5.0,
        "{}",
        get("inner_offset")
    );
}

#[test]
fn a_record_of_the_wrong_motion_is_refused() {
    let step3 = prepared(&noise_free("step3", 60.0), true, &[]);
    let e = step(RateStep::Two, "", &step3).unwrap_err();
    assert!(e.contains("calib_step2 needs the outer axis locked"), "{e}");
    let step1 = prepared(&noise_free("step1", 60.0), true, &[]);
    let e = step(RateStep::ThreeB, "", &step1).unwrap_err();
    assert!(
        e.contains("calib_step3b needs the outer axis to turn"),
        "{e}"
    );
    let e = step(RateStep::ThreeB, "outer_angle = 0.0", &step3).unwrap_err();
    assert!(e.contains("outer_angle"), "{e}");
    let e = step(RateStep::Two, "block_s = 0.0123", &step1).unwrap_err();
    assert!(e.contains("not a whole number of samples"), "{e}");
    let e = step(RateStep::Two, "parameters = [\"eps_q\"]", &step1).unwrap_err();
    assert!(e.contains("parameters[0] = `eps_q`"), "{e}");
}

#[test]
fn the_running_sums_give_the_same_errors_and_walk_with_the_arw() {
    // `angle = true`: the running sums of 0.1-s blocks (arcsec) fitted by least squares give
    // back step 2's errors as the block means do, and the residual columns carry the ARW's
    // walk for `rls` (60 N arcsec/sqrt(s)).
    let p = with_errors(noise_free("step1", preset("step1").unwrap().duration_s));
    let input = prepared(&p, true, &[]);
    let (out, _) = step(
        RateStep::Two,
        "angle = true\nblock_s = 0.1\narw_deg_rth = 0.001",
        &input,
    )
    .unwrap();
    let field = out.schema().field_with_name("r_x").unwrap().clone();
    assert_eq!(sagnac_engine::schema::unit_of(&field), Some("arcsec"));
    assert_eq!(
        field
            .metadata()
            .get(crate::estimation::rls::RANDOM_WALK_KEY)
            .map(String::as_str),
        Some("6e-2")
    );
    let names = default_parameters(RateStep::Two);
    let x = least_squares(&out, axes(RateStep::Two), names);
    assert_step_2_gives_back_the_errors(names, &x);
}

#[test]
fn in_rate_the_arw_and_the_quantisation_are_written_for_rls() {
    use crate::estimation::rls::{DIFFERENCED_NOISE_KEY, NOISE_KEY};
    use crate::signal::scale::PULSE_WEIGHT_KEY;
    let input = prepared(&noise_free("step1", 60.0), true, &[]);
    let with_weight = |w: Option<&str>| {
        let mut md = input.schema().metadata().clone();
        match w {
            Some(w) => md.insert(PULSE_WEIGHT_KEY.to_owned(), w.to_owned()),
            None => md.remove(PULSE_WEIGHT_KEY),
        };
        let schema = std::sync::Arc::new(input.schema().as_ref().clone().with_metadata(md));
        with_schema(&input, schema)
    };
    let md = |out: &Table, key: &str| -> Option<f64> {
        out.schema()
            .field_with_name("r_y")
            .unwrap()
            .metadata()
            .get(key)
            .map(|v| v.parse().unwrap())
    };
    // 0.1-s blocks: 60 N / sqrt(0.1) deg/h white; the largest pulse (2") and the encoder's
    // 1e-4 deg (0.36") in quadrature, / sqrt(12) / 0.1 s per block end.
    let params = "block_s = 0.1\narw_deg_rth = 0.001\nencoder_resolution_deg = 1e-4";
    let (out, w) = step(RateStep::Two, params, &with_weight(Some("1.0, 2.0, 1.5"))).unwrap();
    let white = md(&out, NOISE_KEY).unwrap();
    let ends = md(&out, DIFFERENCED_NOISE_KEY).unwrap();
    assert!((white - 0.06 / 0.1f64.sqrt()).abs() < 1e-12, "{white}");
    let want = (4.0f64 + 0.36 * 0.36).sqrt() / 12f64.sqrt() / 0.1;
    assert!((ends - want).abs() < 1e-12, "{ends} vs {want}");
    assert!(!w.iter().any(|w| w.contains("no pulse weight")), "{w:?}");
    // Without a pulse weight: the white part, and a warning that the quantisation is missing.
    let (out, w) = step(RateStep::Two, params, &with_weight(None)).unwrap();
    assert!(md(&out, NOISE_KEY).is_some());
    assert!(md(&out, DIFFERENCED_NOISE_KEY).is_none());
    assert!(w.iter().any(|w| w.contains("no pulse weight")), "{w:?}");
    // The encoder's resolution is part of that noise only.
    let e = step(RateStep::Two, "encoder_resolution_deg = 1e-4", &input).unwrap_err();
    assert!(e.contains("needs `arw_deg_rth`"), "{e}");
    let e = step(
        RateStep::Two,
        "arw_deg_rth = 0.001\nencoder_resolution_deg = -1",
        &input,
    )
    .unwrap_err();
    assert!(e.contains("encoder_resolution_deg"), "{e}");
}

#[test]
fn harmonic_states_with_a_one_way_outer_axis_are_a_warning() {
    use crate::kernels::simulate::trajectory::Segment;
    let params = "parameters = [\"dK_x\", \"inner_offset\", \"eps_x\", \"c1_x\", \"s1_x\"]";
    let one_way = prepared(&noise_free("step3", 60.0), true, &[]);
    let (_, w) = step(RateStep::ThreeB, params, &one_way).unwrap();
    assert!(
        w.iter()
            .any(|w| w.contains("turns one way only") && w.contains("dK_x")),
        "{w:?}"
    );
    // Without harmonic states there is nothing to confuse.
    let (_, w) = step(RateStep::ThreeB, "", &one_way).unwrap();
    assert!(!w.iter().any(|w| w.contains("one way")), "{w:?}");
    let mut p = noise_free("step3", 60.0);
    p.outer_schedule = vec![
        Segment {
            rate_deg_s: 6.0,
            duration_s: 25.0,
        },
        Segment {
            rate_deg_s: -6.0,
            duration_s: 25.0,
        },
    ];
    let (_, w) = step(RateStep::ThreeB, params, &prepared(&p, true, &[])).unwrap();
    assert!(!w.iter().any(|w| w.contains("one way")), "{w:?}");
}

#[test]
fn a_block_with_lost_rows_is_left_out_and_the_rest_still_give_the_errors() {
    // Rows lost mid-rotation (their pulses with them): the blocks they fall in go, the
    // others are as before, and the noise-free estimates still come back.
    let mut p = with_errors(noise_free("step1", preset("step1").unwrap().duration_s));
    p.dropped_rows = vec![4_001, 4_002, 30_017, 90_555];
    let input = prepared(&p, true, &[]);
    let (out, w) = step(RateStep::Two, "", &input).unwrap();
    assert!(
        w.iter()
            .any(|w| w.contains("4 lost rows in 3 gaps") && w.contains("left out")),
        "{w:?}"
    );
    let full = prepared(
        &with_errors(noise_free("step1", preset("step1").unwrap().duration_s)),
        true,
        &[],
    );
    let (all, _) = step(RateStep::Two, "", &full).unwrap();
    // At most one block per gap (a gap in a spin-up or reversal falls in a block already out).
    let gone = all.num_rows() - out.num_rows();
    assert!((1..=3).contains(&gone), "{gone}");
    let names = default_parameters(RateStep::Two);
    let x = least_squares(&out, &["r_x", "r_y"], names);
    assert_step_2_gives_back_the_errors(names, &x);
}

#[test]
fn the_steadiness_test_sees_a_rate_step_and_not_a_constant_rate() {
    use super::rate::rate_change;
    // 200 Hz, 60 deg/s, then 66 deg/s from row 1000: the window's halves' rates.
    let dt = 0.005;
    let time: Vec<f64> = (0..2000).map(|k| f64::from(k) * dt).collect();
    let (w1, w2) = (60f64.to_radians(), 66f64.to_radians());
    let angle: Vec<f64> = time
        .iter()
        .map(|&t| {
            if t <= 5.0 {
                w1 * t
            } else {
                w1 * 5.0 + w2 * (t - 5.0)
            }
        })
        .collect();
    let constant = rate_change(&angle, &time, 400, 100).unwrap();
    assert!(constant.abs() < 1e-9, "{constant}");
    let step = rate_change(&angle, &time, 1000, 100).unwrap();
    assert!((step - (w2 - w1)).abs() < 1e-9, "{step}");
    // Where the record ends inside the window there is no verdict.
    assert!(rate_change(&angle, &time, 50, 100).is_none());
    assert!(rate_change(&angle, &time, 1950, 100).is_none());
}
