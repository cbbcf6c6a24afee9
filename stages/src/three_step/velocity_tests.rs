//! `calib_step1` and `calib_step3` on simulated step records: the regressors reproduce the
//! navigation's velocity errors, least squares on them recovers the injected errors
//! (methods.md 3.5 items 1 and 3), and records of the wrong motion are refused.

use super::test_support::{least_squares, prepared, truth, truths, with_errors};
use super::velocity::{Step, factory};
use crate::kernels::simulate::SimParams;
use crate::kernels::strapdown::tests::noise_free;
use crate::signal::test_stage::run_stage;
use sagnac_engine::Table;

fn compensated_with(p: &SimParams, residual: &[(&str, f64)]) -> Table {
    prepared(p, false, residual)
}

fn compensated(p: &SimParams) -> Table {
    prepared(p, false, &[])
}

fn step(step: Step, params: &str, input: &Table) -> Result<(Table, Vec<String>), String> {
    run_stage(&factory(step), params, std::slice::from_ref(input))
        .map(|(mut t, w)| (t.remove(0), w))
}

/// Estimates `names` on `preset` with the errors injected, the record compensated first with
/// `known` (the earlier steps' values), in `passes` passes: each pass compensates with the
/// estimate so far and adds what it finds (methods.md 3.4's iteration).
fn estimate(s: Step, preset: &str, known: &[(&str, f64)], passes: usize) -> Vec<(String, f64)> {
    let whole = crate::kernels::simulate::preset(preset).unwrap().duration_s;
    let p = with_errors(noise_free(preset, whole));
    let names: Vec<&str> = super::velocity::default_parameters(s).to_vec();
    let mut total: Vec<(String, f64)> = names.iter().map(|n| ((*n).to_owned(), 0.0)).collect();
    for _ in 0..passes {
        // The initial attitude errors are nuisance states of each pass, not calibration.
        let mut cal: Vec<(&str, f64)> = known.to_vec();
        for (n, v) in &total {
            if !n.starts_with("phi_") {
                cal.push((n.as_str(), *v));
            }
        }
        let input = compensated_with(&p, &cal);
        let (out, warnings) = step(s, "", &input).unwrap();
        assert!(warnings.is_empty(), "{warnings:?}");
        let x = least_squares(&out, &["v_e", "v_n"], &names);
        for ((_, t), dx) in total.iter_mut().zip(x) {
            *t += dx;
        }
    }
    total
}

fn check(step: &str, got: &[(String, f64)], relative: f64) {
    for (n, x) in got {
        let want = truth(n);
        eprintln!("{step} {n}: {x:.6} (truth {want})");
        if n.starts_with("phi_") {
            // No initial attitude error was injected. The nuisance tilts take up what the
            // model leaves (measured 0.001" in step 1, 0.01" in step 3, where phi_E0 shares
            // gamma_yx's secular signature): bounded at a twentieth of an arcsec.
            assert!(x.abs() < 0.05, "{step} {n}: {x}");
        } else {
            assert!(
                (x / want - 1.0).abs() < relative,
                "{step} {n}: {x} vs {want}"
            );
        }
    }
}

#[test]
fn noise_free_step_records_give_back_the_injected_errors() {
    // methods.md 3.5.3: noise-free records with the paper's mode differences, least squares on
    // the stage's 10 Hz rows, two passes (the second on the record compensated with the
    // first's estimate, which removes the model's second order), and each step's record
    // compensated with the other steps' parameters, as the iterated procedure of methods.md
    // 3.4 ends up. Measured: step 1 within 2e-4 relative, step 3 within 1.5e-4.
    let three = ["dK_x", "dK_y", "gamma_yx", "gamma_zx", "gamma_zy"];
    let one = estimate(Step::One, "step1", &truths(&three), 2);
    check("step1", &one, 1e-3);
    let rest = ["dK_z", "gamma_xz", "gamma_yz", "eps_x", "eps_y", "eps_z"];
    let three = estimate(Step::Three, "step3", &truths(&rest), 2);
    check("step3", &three, 1e-3);
}

#[test]
fn step1_alone_leaks_the_later_steps_errors_into_the_weak_biases() {
    // Without the step-3 parameters compensated, their Earth-rate terms alias into step 1's
    // weakly observable eps_x and eps_y (4 and 8 % here) while dK_z, eps_z and the tilts stay
    // within 1e-3: why the steps are iterated (methods.md 3.4).
    let one = estimate(Step::One, "step1", &[], 2);
    let get = |n: &str| one.iter().find(|(m, _)| m == n).unwrap().1;
    for n in ["dK_z", "eps_z", "gamma_xz", "gamma_yz"] {
        assert!((get(n) / truth(n) - 1.0).abs() < 1e-3, "{n}: {}", get(n));
    }
    let leak = (get("eps_x") / truth("eps_x") - 1.0).abs();
    assert!(leak > 0.01, "eps_x {leak}");
}

#[test]
fn a_record_of_the_wrong_motion_is_refused() {
    let step3 = compensated(&noise_free("step3", 60.0));
    let e = step(Step::One, "", &step3).unwrap_err();
    assert!(
        e.contains("calib_step1 needs the outer axis locked") && e.contains("from t = "),
        "{e}"
    );
    let step1 = compensated(&noise_free("step1", 60.0));
    let e = step(Step::Three, "", &step1).unwrap_err();
    assert!(
        e.contains("calib_step3 needs the outer axis to turn"),
        "{e}"
    );
    let e = step(Step::Three, "outer_angle = 0.0", &step3).unwrap_err();
    assert!(e.contains("not a fixed angle"), "{e}");
    let e = step(Step::One, "parameters = [\"dK_z\", \"dK_q\"]", &step1).unwrap_err();
    assert!(e.contains("parameters[1] = `dK_q`"), "{e}");
    let e = step(Step::One, "parameters = [\"dK_z\", \"dK_z\"]", &step1).unwrap_err();
    assert!(e.contains("listed twice"), "{e}");
    // A tilted inner axis in step 1 is a warning: beta = 0 puts z_b vertical.
    let mut level = noise_free("step1", 60.0);
    level.outer_angle_deg = 0.0;
    let (_, w) = step(Step::One, "", &compensated(&level)).unwrap();
    assert!(w.iter().any(|w| w.contains("from horizontal")), "{w:?}");
}

#[test]
fn rls_on_the_step1_regressors_recovers_the_step1_errors() {
    // The chain the recipe runs: calib_step1 -> rls with methods.md 3.0's priors and
    // R = (1e-3 m/s)^2, on the noise-free step-1 record with the later steps' errors
    // compensated. One pass: the model's second order leaves about 1e-4 relative.
    let whole = crate::kernels::simulate::preset("step1")
        .unwrap()
        .duration_s;
    let p = with_errors(noise_free("step1", whole));
    let three = ["dK_x", "dK_y", "gamma_yx", "gamma_zx", "gamma_zy"];
    let (out, _) = step(Step::One, "", &compensated_with(&p, &truths(&three))).unwrap();
    let states: Vec<String> = super::velocity::default_parameters(Step::One)
        .iter()
        .map(|n| {
            let (_, unit) = crate::kernels::sensitivity::parameter(n).unwrap();
            // methods.md 3.0: (100 ppm)^2, (0.1 deg/h)^2, (100")^2.
            let prior = if unit == "deg/h" { 0.1 } else { 100.0 };
            format!("{{ name = \"{n}\", unit = \"{unit}\", prior = {prior} }}")
        })
        .collect();
    let params = format!(
        "states = [{}]\nmeasurements = [{{ column = \"v_e\", noise = 1e-3 }}, {{ column = \"v_n\", noise = 1e-3 }}]",
        states.join(", ")
    );
    let (tables, warnings) = run_stage(
        &crate::estimation::rls::factory(),
        &params,
        std::slice::from_ref(&out),
    )
    .unwrap();
    let est = &tables[0];
    let names = est.column("parameter").unwrap();
    let names = arrow::array::AsArray::as_string::<i32>(&names);
    let values = est.f64_values("value").unwrap();
    let info = est.f64_values("information").unwrap();
    eprintln!("rls warnings: {warnings:?}");
    for k in 0..values.len() {
        let n = names.value(k);
        eprintln!("rls {n}: {} (information {})", values[k], info[k]);
        if ["dK_z", "eps_z", "gamma_xz", "gamma_yz"].contains(&n) {
            assert!(
                (values[k] / truth(n) - 1.0).abs() < 1e-3,
                "{n}: {}",
                values[k]
            );
            assert!(info[k] > 0.99, "{n}: information {}", info[k]);
        }
    }
}
