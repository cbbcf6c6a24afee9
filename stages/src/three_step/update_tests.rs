//! `calibration_update` against hand-made step estimates: which step each parameter comes
//! from, the arithmetic of the pass, units, and the table `compensate` reads back.

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, Float64Array, StringArray};
use arrow::datatypes::{DataType, Field, Float64Type, Int64Type, Schema};
use sagnac_engine::Table;

use super::update::factory;
use crate::signal::test_stage::run_stage;
use crate::turntable::calibration::{Calibration, PARAMETERS};

/// An `rls` estimate table: (state, value, std, unit, information).
fn estimate(rows: &[(&str, f64, f64, &str, f64)]) -> Table {
    let schema = Arc::new(Schema::new(vec![
        Field::new("parameter", DataType::Utf8, false),
        Field::new("value", DataType::Float64, false),
        Field::new("std", DataType::Float64, false),
        Field::new("unit", DataType::Utf8, false),
        Field::new("information", DataType::Float64, false),
    ]));
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(
            rows.iter().map(|r| r.0).collect::<Vec<_>>(),
        )),
        Arc::new(Float64Array::from(
            rows.iter().map(|r| r.1).collect::<Vec<_>>(),
        )),
        Arc::new(Float64Array::from(
            rows.iter().map(|r| r.2).collect::<Vec<_>>(),
        )),
        Arc::new(StringArray::from(
            rows.iter().map(|r| r.3).collect::<Vec<_>>(),
        )),
        Arc::new(Float64Array::from(
            rows.iter().map(|r| r.4).collect::<Vec<_>>(),
        )),
    ];
    Table::from_columns(schema, &cols, 1024).unwrap()
}

const PRIOR: &str = "prior = { dK_z = 1.0, eps_x = 0.5 }\n";
const STEPS: &str =
    "steps = [{ name = \"one\", domain = \"velocity\" }, { name = \"two\", domain = \"rate\" }]\n";

fn row(t: &Table, name: &str) -> (f64, Option<f64>, String, bool, f64, f64, f64, i64) {
    let names = t.column("parameter").unwrap();
    let names = names.as_string::<i32>();
    let r = (0..names.len()).find(|&i| names.value(i) == name).unwrap();
    let f = |c: &str| t.column(c).unwrap().as_primitive::<Float64Type>().value(r);
    let std = t.column("std").unwrap();
    let std = std.as_primitive::<Float64Type>();
    (
        f("value"),
        (!std.is_null(r)).then(|| std.value(r)),
        t.column("step")
            .unwrap()
            .as_string::<i32>()
            .value(r)
            .to_owned(),
        t.column("observable").unwrap().as_boolean().value(r),
        f("prior"),
        f("difference"),
        f("increment"),
        t.column("updates")
            .unwrap()
            .as_primitive::<Int64Type>()
            .value(r),
    )
}

fn start() -> Table {
    let (out, warnings) = run_stage(&factory(), PRIOR, &[]).unwrap();
    assert!(warnings.is_empty(), "{warnings:?}");
    out.into_iter().next().unwrap()
}

#[test]
fn without_inputs_the_table_is_the_prior() {
    let t = start();
    assert_eq!(t.num_rows(), 11);
    let (v, std, step, obs, prior, diff, inc, passes) = row(&t, "dK_z");
    assert_eq!(
        (v, std, step.as_str(), obs, prior, diff, inc, passes),
        (1.0, None, "prior", false, 1.0, 0.0, 0.0, 0)
    );
    let cal = Calibration::from_table(&t).unwrap();
    assert_eq!(cal.dk_ppm, [0.0, 0.0, 1.0]);
    assert_eq!(cal.eps_deg_h, [0.5, 0.0, 0.0]);
}

#[test]
fn each_parameter_comes_from_the_step_that_observes_it_best() {
    let one = estimate(&[
        ("dK_z", 2.0, 0.01, "ppm", 0.99),
        ("gamma_xz", 3.0, 1.0, "arcsec", 0.9),
        // eps_x is in the state but the data say nothing of it.
        ("eps_x", 0.3, 0.1, "deg/h", 0.001),
        ("phi_E0", 7.0, 1.0, "arcsec", 0.9),
    ]);
    let two = estimate(&[
        // in another unit: 2.9 arcsec as rad, std 0.001 arcsec
        (
            "gamma_xz",
            2.9 / 206_264.806_247_096_36,
            0.001 / 206_264.806_247_096_36,
            "rad",
            0.999,
        ),
        ("eps_x", 0.02, 0.0006, "deg/h", 0.99),
    ]);
    let (out, warnings) =
        run_stage(&factory(), &format!("{PRIOR}{STEPS}"), &[start(), one, two]).unwrap();
    let t = &out[0];
    let (v, std, step, obs, prior, diff, inc, passes) = row(t, "dK_z");
    assert_eq!((step.as_str(), obs, passes), ("one", true, 1));
    assert!((v - 3.0).abs() < 1e-12 && (diff - 2.0).abs() < 1e-12 && inc == 2.0 && prior == 1.0);
    assert_eq!(std, Some(0.01));
    let (v, std, step, ..) = row(t, "gamma_xz");
    assert_eq!(step, "two", "the rate domain's smaller std wins");
    assert!(
        (v - 2.9).abs() < 1e-9 && (std.unwrap() - 0.001).abs() < 1e-12,
        "{v} {std:?}"
    );
    // eps_x: step one does not observe it; step two does.
    let (v, _, step, ..) = row(t, "eps_x");
    assert_eq!(step, "two");
    assert!((v - 0.52).abs() < 1e-12);
    // Never estimated: stays at the prior, no std, not observable, named in a warning.
    let (v, std, step, obs, ..) = row(t, "dK_x");
    assert_eq!((v, std, step.as_str(), obs), (0.0, None, "prior", false));
    assert!(
        warnings
            .iter()
            .any(|w| w.contains("not observable in any step")
                && w.contains("dK_x")
                && !w.contains("dK_z")),
        "{warnings:?}"
    );
    // What compensate reads back is the values column.
    let cal = Calibration::from_table(t).unwrap();
    assert!((cal.dk_ppm[2] - 3.0).abs() < 1e-12);
    assert!((cal.gamma_arcsec[0] - 2.9).abs() < 1e-9);
}

#[test]
fn an_unobservable_parameter_keeps_its_value_and_reports_the_prior_std() {
    let one = estimate(&[("dK_x", 40.0, 95.0, "ppm", 0.002)]);
    let (out, warnings) = run_stage(
        &factory(),
        "steps = [{ name = \"one\", domain = \"rate\" }]",
        &[start(), one],
    )
    .unwrap();
    let (v, std, step, obs, ..) = row(&out[0], "dK_x");
    assert_eq!(
        (v, std, step.as_str(), obs),
        (0.0, Some(95.0), "one", false)
    );
    assert!(warnings.iter().any(|w| w.contains("dK_x")), "{warnings:?}");
}

#[test]
fn later_updates_add_up_and_warn_while_they_still_move() {
    let pass = |current: Table, inc: f64| {
        let one = estimate(&[("dK_z", inc, 0.01, "ppm", 0.99)]);
        run_stage(
            &factory(),
            &format!("{PRIOR}steps = [{{ name = \"one\", domain = \"velocity\" }}]"),
            &[current, one],
        )
        .unwrap()
    };
    let (p1, w1) = pass(start(), 2.0);
    assert!(
        !w1.iter().any(|w| w.contains("still move")),
        "pass 1 always moves: {w1:?}"
    );
    let (p2, w2) = pass(p1[0].clone(), 0.05);
    assert!(
        w2.iter()
            .any(|w| w.contains("still move by more than 3 std") && w.contains("dK_z")),
        "{w2:?}"
    );
    let (p3, w3) = pass(p2[0].clone(), 0.004);
    assert!(!w3.iter().any(|w| w.contains("still move")), "{w3:?}");
    let (v, std, _, _, _, diff, inc, passes) = row(&p3[0], "dK_z");
    assert!(
        (v - 3.054).abs() < 1e-12 && (diff - 2.054).abs() < 1e-12,
        "{v}"
    );
    assert_eq!((std, inc, passes), (Some(0.01), 0.004, 3));
    // Parameters no step touched keep the prior through the passes.
    assert_eq!(row(&p3[0], "eps_x").0, 0.5);
    assert_eq!(PARAMETERS.len(), p3[0].num_rows());
}

#[test]
fn inputs_that_do_not_fit_are_named() {
    let one = estimate(&[("dK_z", 2.0, 0.01, "ppm", 0.99)]);
    let e = run_stage(&factory(), STEPS, &[start(), one.clone()]).unwrap_err();
    assert!(
        e.contains("1 step estimate input but 2 `steps` entries"),
        "{e}"
    );
    let e = run_stage(
        &factory(),
        "steps = [{ name = \"one\", domain = \"velocity\" }]",
        &[start(), start()],
    )
    .unwrap_err();
    assert!(
        e.contains("input 2 (step `one`) needs a column `information`"),
        "{e}"
    );
    let bad = estimate(&[("dK_z", 2.0, 0.01, "arcsec", 0.99)]);
    let e = run_stage(
        &factory(),
        "steps = [{ name = \"one\", domain = \"velocity\" }]",
        &[start(), bad],
    )
    .unwrap_err();
    assert!(
        e.contains("step `one`: state `dK_z`") && e.contains("ppm"),
        "{e}"
    );
    let e = run_stage(&factory(), "prior = { dK_q = 1.0 }", &[]).unwrap_err();
    assert!(e.contains("dK_q"), "{e}");
    let e = run_stage(
        &factory(),
        "steps = [{ name = \"a\", domain = \"rate\" }, { name = \"a\", domain = \"rate\" }]",
        &[],
    )
    .unwrap_err();
    assert!(e.contains("listed twice"), "{e}");
}
