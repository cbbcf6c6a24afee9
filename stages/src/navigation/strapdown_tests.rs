//! `strapdown` stage tests: the whole chain read -> scale -> compensate -> strapdown on
//! simulated turntable records against the simulator's truth (methods.md 9's sanity limits),
//! lost rows, the initial attitude's sources and the input errors.

use std::sync::Arc;

use arrow::datatypes::{Field, Schema};

use super::strapdown::factory;
use crate::io::recording::recording_table;
use crate::kernels::simulate::geometry::{ARCSEC, DEG};
use crate::kernels::simulate::{Recording, simulate};
use crate::kernels::strapdown::attitude::{attitude_error, dcm_from_euler, euler_from_dcm};
use crate::kernels::strapdown::tests::{noise_free, true_attitude};
use crate::signal::sync::SOURCE_COLUMN_KEY;
use crate::signal::test_stage::run_stage;
use sagnac_engine::Table;

/// The recording through `scale` (to rad) and `compensate` (no calibration).
fn compensated(rec: Recording) -> Table {
    let (t, _) = recording_table(rec, 8192).unwrap();
    let (mut out, _) = run_stage(
        &crate::signal::scale::factory(),
        "columns = [\"gyro_x\", \"gyro_y\", \"gyro_z\"]\nto = \"rad\"",
        &[t],
    )
    .unwrap();
    let (mut out, _) = run_stage(
        &crate::turntable::compensate::factory(),
        "",
        &[out.remove(0)],
    )
    .unwrap();
    out.remove(0)
}

fn strapdown(params: &str, input: &Table) -> Result<(Table, Vec<String>), String> {
    run_stage(&factory(), params, std::slice::from_ref(input)).map(|(mut t, w)| (t.remove(0), w))
}

/// Largest `|v_E|`, `|v_N|` (m/s) and attitude error (arcsec) of a static run over its rows.
fn errors(out: &Table, rec: &Recording) -> (f64, f64, f64) {
    let col = |c: &str| out.f64_values(c).unwrap();
    let (time, ve, vn) = (col("time"), col("v_e"), col("v_n"));
    let (roll, pitch, heading) = (col("roll"), col("pitch"), col("heading"));
    let mut worst = (0.0_f64, 0.0_f64, 0.0_f64);
    for i in 0..time.len() {
        let c = dcm_from_euler(roll[i] * DEG, pitch[i] * DEG, heading[i] * DEG);
        let phi = attitude_error(&c, &true_attitude(rec, time[i]));
        let a = phi.iter().map(|x| x * x).sum::<f64>().sqrt() / ARCSEC;
        worst = (
            worst.0.max(ve[i].abs()),
            worst.1.max(vn[i].abs()),
            worst.2.max(a),
        );
    }
    worst
}

#[test]
fn the_chain_meets_the_sanity_limits_on_step1_and_step3() {
    // methods.md 9: all errors zero, 1e-5" pulses, static mode, 600 s at 200 Hz: |v_E|,
    // |v_N| < 1e-6 m/s and attitude < 0.01". The initial attitude comes from the recorded
    // table angles at the start (the presets start at rest), through the stage's own
    // extrapolation to the start of the first row's interval.
    for name in ["step1", "step3"] {
        let rec = simulate(&noise_free(name, 600.0)).unwrap();
        let input = compensated(rec.clone());
        let (out, warnings) = strapdown("", &input).unwrap();
        assert_eq!(out.num_rows(), 600, "{name}: 1 Hz output");
        let (ve, vn, att) = errors(&out, &rec);
        eprintln!("{name}: |v_E| {ve:e} |v_N| {vn:e} m/s, attitude {att:e} arcsec; {warnings:?}");
        assert!(
            ve < 1e-6 && vn < 1e-6 && att < 0.01,
            "{name}: {ve} {vn} {att}"
        );
        // The presets carry latitude and height (a static run needs no longitude).
        assert!(warnings.is_empty(), "{warnings:?}");
        let lat = out.f64_values("latitude").unwrap();
        assert!(lat.iter().all(|&l| l == rec.truth.params.latitude_deg));
        // The two-sample algorithm on the same data leaves 19 times the limit on step 3 (and
        // passes on step 1, where the rate has no coning): the default matters.
        let (two, _) = strapdown("algorithm = \"two_sample\"", &input).unwrap();
        let (_, vn2, _) = errors(&two, &rec);
        if name == "step3" {
            assert!(vn2 > 1e-5, "two-sample on step3: {vn2}");
        } else {
            assert!(vn2 < 1e-6, "two-sample on step1: {vn2}");
        }
    }
}

/// `table` with rows `keep` only (the recording's own drop mechanism is the simulator's
/// `dropped_rows`; this is the same thing done to a table).
fn without_rows(table: &Table, lost: &[usize]) -> Table {
    let batch = table.to_batch().unwrap();
    let keep: Vec<u64> = (0..batch.num_rows() as u64)
        .filter(|k| !lost.contains(&(*k as usize)))
        .collect();
    let idx = arrow::array::UInt64Array::from(keep);
    let cols = batch
        .columns()
        .iter()
        .map(|c| arrow::compute::take(c, &idx, None).unwrap())
        .collect();
    Table::new(
        batch.schema(),
        vec![arrow::array::RecordBatch::try_new(batch.schema(), cols).unwrap()],
    )
    .unwrap()
}

#[test]
fn lost_rows_are_bridged_and_reported() {
    // Twelve rows lost under dual-axis rotation (one run of three). Each takes 0.3 deg of
    // rotation with it. The bridge's cubic misses (w dt)^4-order parts of the transverse
    // increments, which turn with the spin (a line would miss (1/2)(w1 dt)^2 of them, 7e-9 rad
    // per row, and leave 0.028" and 6.5e-5 m/s here; measured with the cubic: 5.8e-5" and
    // 7.8e-8 m/s).
    let rec = simulate(&noise_free("step3", 120.0)).unwrap();
    let input = compensated(rec.clone());
    let mut lost: Vec<usize> = (0..9).map(|k| 3000 + 2345 * k).collect();
    lost.extend([15_000, 15_001, 15_002]);
    let holed = without_rows(&input, &lost);
    let (out, warnings) = strapdown("", &holed).unwrap();
    assert_eq!(out.num_rows(), 120);
    let w = warnings
        .iter()
        .find(|w| w.contains("lost rows"))
        .expect("a warning");
    assert!(w.contains("12 lost rows in 10 gaps"), "{w}");
    assert!(w.contains("1 before row 3000 (t = 15.010 s)"), "{w}");
    let (ve, vn, att) = errors(&out, &rec);
    eprintln!("bridged: |v_E| {ve:e} |v_N| {vn:e} m/s, attitude {att:e} arcsec");
    assert!(ve < 1e-6 && vn < 1e-6 && att < 1e-3, "{ve} {vn} {att}");
    // Output times are the recorded times: the full record's rows.
    assert_eq!(
        out.f64_values("time").unwrap(),
        strapdown("", &input).unwrap().0.f64_values("time").unwrap()
    );
}

#[test]
fn the_initial_attitude_comes_from_the_angles_or_from_roll_pitch_heading() {
    // Step 3 starts level (beta = 0): Euler angles away from their singularity. (Step 1's
    // beta = -90 deg is pitch -90 deg, where roll and heading are only defined together.)
    let rec = simulate(&noise_free("step3", 30.0)).unwrap();
    let input = compensated(rec.clone());
    let (table, _) = strapdown("", &input).unwrap();
    // The same attitude as Euler angles (from the truth at the start of the first interval).
    let t0 = input.f64_values("time").unwrap()[0] - 1.0 / rec.truth.sample_rate_hz;
    let (r, p, h) = euler_from_dcm(&true_attitude(&rec, t0));
    let (euler, _) = strapdown(
        &format!(
            "initial_attitude = {{ roll_deg = {}, pitch_deg = {}, heading_deg = {} }}",
            r / DEG,
            p / DEG,
            h / DEG
        ),
        &input,
    )
    .unwrap();
    for c in ["v_e", "v_n", "v_u", "roll", "pitch", "heading"] {
        let (a, b) = (table.f64_values(c).unwrap(), euler.f64_values(c).unwrap());
        let d = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        assert!(d < 1e-9, "{c}: {d}");
    }
    // Step 1 locks the outer axis at -90 deg: a fixed outer angle gives the same.
    let rec = simulate(&noise_free("step1", 30.0)).unwrap();
    let input = compensated(rec);
    let (table, _) = strapdown("", &input).unwrap();
    let no_outer = Table::new(
        Arc::new(Schema::new_with_metadata(
            input
                .schema()
                .fields()
                .iter()
                .filter(|f| f.name() != "outer_angle")
                .map(|f| f.as_ref().clone())
                .collect::<Vec<Field>>(),
            input.schema().metadata().clone(),
        )),
        Vec::new(),
    )
    .unwrap();
    let err = strapdown("", &no_outer).unwrap_err();
    assert!(
        err.contains("needs the outer-gimbal angle beta: the input has no column `outer_angle`")
            && err.contains("outer_angle"),
        "{err}"
    );
    let projected = {
        let keep: Vec<usize> = (0..input.schema().fields().len())
            .filter(|&i| input.schema().field(i).name() != "outer_angle")
            .collect();
        input.project(&keep)
    };
    let (fixed, _) = strapdown("outer_angle = -90.0", &projected).unwrap();
    // The recorded angle is 270 deg (wrapped), the given one -90: the same rotation to
    // rounding.
    let (a, b) = (
        fixed.f64_values("v_n").unwrap(),
        table.f64_values("v_n").unwrap(),
    );
    let d = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    assert!(d < 1e-12, "{d}");
}

/// `table`'s columns under another schema of the same types.
fn renamed(table: &Table, schema: arrow::datatypes::SchemaRef) -> Table {
    let batches = table
        .batches()
        .iter()
        .map(|b| arrow::array::RecordBatch::try_new(schema.clone(), b.columns().to_vec()).unwrap())
        .collect();
    Table::new(schema, batches).unwrap()
}

#[test]
fn a_table_turning_at_the_start_is_flagged_unless_the_angle_is_compensated() {
    let rec = simulate(&noise_free("step1", 20.0)).unwrap();
    let input = compensated(rec);
    // Cut the 5 s rest and the ramp: the record starts at 60 deg/s.
    let batch = input.to_batch().unwrap();
    let moving = Table::new(batch.schema(), vec![batch.slice(2000, 1000)]).unwrap();
    let (_, warnings) = strapdown("", &moving).unwrap();
    let w = warnings
        .iter()
        .find(|w| w.contains("the table turns at"))
        .expect("warned");
    assert!(
        w.contains("60.000 deg/s about the inner axis") && w.contains("216.0 arcsec per ms"),
        "{w}"
    );
    // The same column marked as sync's output (delay-compensated) is trusted.
    let schema = moving.schema();
    let fields: Vec<Field> = schema
        .fields()
        .iter()
        .map(|f| {
            if f.name() == "inner_angle" {
                let mut md = f.metadata().clone();
                md.insert(SOURCE_COLUMN_KEY.to_owned(), "inner_angle".to_owned());
                Field::new("table_angle", f.data_type().clone(), true).with_metadata(md)
            } else {
                f.as_ref().clone()
            }
        })
        .collect();
    let marked = renamed(
        &moving,
        Arc::new(Schema::new_with_metadata(fields, schema.metadata().clone())),
    );
    let (_, warnings) = strapdown("", &marked).unwrap();
    assert!(
        !warnings.iter().any(|w| w.contains("the table turns at")),
        "{warnings:?}"
    );
}

#[test]
fn free_mode_holds_height_and_vertical_velocity() {
    let rec = simulate(&noise_free("step3", 60.0)).unwrap();
    let input = compensated(rec);
    let (out, warnings) = strapdown("mode = \"free\"\noutput_rate_hz = 10.0", &input).unwrap();
    // The recording format has no longitude: free mode says what it assumed.
    assert!(
        warnings.iter().any(|w| w.contains("no longitude")),
        "{warnings:?}"
    );
    let lon = out.f64_values("longitude").unwrap();
    assert!(lon.iter().all(|l| (l * DEG * 6.4e6).abs() < 1e-3));
    assert_eq!(out.num_rows(), 600);
    assert!(out.f64_values("v_u").unwrap().iter().all(|&v| v == 0.0));
    let h = out.f64_values("height").unwrap();
    assert!(h.iter().all(|&x| x == h[0]));
    // A perfect record on a fixed base stays put in free inertial too (60 s is well inside
    // a Schuler period): below a millimetre per second and a millimetre.
    let (ve, vn) = (
        out.f64_values("v_e").unwrap(),
        out.f64_values("v_n").unwrap(),
    );
    assert!(ve.iter().chain(&vn).all(|v| v.abs() < 1e-6));
    let lat = out.f64_values("latitude").unwrap();
    assert!(
        lat.iter()
            .all(|l| ((l - lat[0]) * DEG * 6.4e6).abs() < 1e-3)
    );
}

#[test]
fn bad_params_and_inputs_are_errors_naming_them() {
    let rec = simulate(&noise_free("step1", 10.0)).unwrap();
    let input = compensated(rec);
    let err = |params: &str| strapdown(params, &input).unwrap_err();
    assert!(err("mode = \"moving\"").contains("mode"));
    assert!(err("algorithm = \"fast\"").contains("algorithm"));
    let e = err("output_rate_hz = 3.0");
    assert!(e.contains("200 Hz is not a whole multiple"), "{e}");
    let e = err("initial_attitude = \"level\"");
    assert!(e.contains("initial_attitude"), "{e}");
    let e = err("initial_attitude = { roll_deg = 0.0, pitch_deg = 95.0, heading_deg = 0.0 }");
    assert!(e.contains("pitch"), "{e}");
    let e = err("columns = [\"gyro_x\", \"dtheta_y\", \"dtheta_z\"]");
    assert!(e.contains("gyro_x"), "{e}");
    // No latitude anywhere.
    let mut md = input.schema().metadata().clone();
    md.remove("latitude_deg");
    let bare = renamed(
        &input,
        Arc::new(Schema::new_with_metadata(
            input.schema().fields().clone(),
            md,
        )),
    );
    let e = strapdown("", &bare).unwrap_err();
    assert!(e.contains("no latitude"), "{e}");
    assert!(strapdown("latitude_deg = 39.98", &bare).is_ok());
}
