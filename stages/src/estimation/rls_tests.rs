//! `rls` stage tests: the stage on tables built here against the kernel run by hand and
//! against batch least squares, the default and explicit regressor names, row selection
//! (`decimate`, `where`), observability, and the errors (each named, all at once).

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, BooleanArray, Float64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use sagnac_engine::schema::{field, unit_of};
use sagnac_engine::{CreateCtx, PlanError, StageFactory, StageParams, Table};

use super::rls::factory;
use crate::kernels::rls::{Rls, RlsScratch};
use crate::signal::test_stage::{f64_bits, run_stage, with_schema};

const STATES: [(&str, &str, f64, f64); 4] = [
    ("dK_z", "ppm", 50.0, 0.0),
    ("eps_z", "deg/h", 0.5, 0.1),
    ("gamma_xz", "arcsec", 30.0, 0.0),
    ("phi_e0", "", 20.0, -5.0),
];
const TRUTH: [f64; 4] = [4.0, 0.03, -12.0, 7.0];
const NOISE: [f64; 2] = [0.05, 0.08];
const ROWS: usize = 600;

/// The `states` and `measurements` parameters of [`STATES`] and `v_e`, `v_n`.
fn params(extra: &str) -> String {
    let states: Vec<String> = STATES
        .iter()
        .map(|(n, u, p, i)| {
            format!("{{ name = \"{n}\", unit = \"{u}\", prior = {p:?}, initial = {i:?} }}")
        })
        .collect();
    format!(
        "states = [{}]\nmeasurements = [{{ column = \"v_e\", noise = {:?} }}, {{ column = \"v_n\", noise = {:?} }}]\n{extra}",
        states.join(", "),
        NOISE[0],
        NOISE[1]
    )
}

/// Seeded rows: `time` (s), `v_e`, `v_n` (m/s) = `H x_true` + noise, and the regressors
/// `<measurement>.<state>` (N(0,1) times a per-state scale, so the states' sizes differ).
struct Data {
    time: Vec<f64>,
    z: [Vec<f64>; 2],
    /// `[measurement][state]` columns.
    h: [[Vec<f64>; 4]; 2],
}

fn data(seed: u64) -> Data {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
    let scale = [0.02, 2.0, 0.05, 0.1];
    let mut d = Data {
        time: (0..ROWS).map(|k| 0.1 * k as f64).collect(),
        z: Default::default(),
        h: Default::default(),
    };
    for _ in 0..ROWS {
        for (a, noise) in NOISE.iter().enumerate() {
            let mut z = noise * normal();
            for j in 0..4 {
                let h = scale[j] * normal();
                z += h * TRUTH[j];
                d.h[a][j].push(h);
            }
            d.z[a].push(z);
        }
    }
    d
}

fn f64_col(values: &[f64]) -> ArrayRef {
    Arc::new(Float64Array::from(values.to_vec()))
}

/// The table of `d`, regressor columns named by `name(measurement, state)`, plus `extra`.
fn table(d: &Data, name: impl Fn(&str, &str) -> String, extra: Vec<(Field, ArrayRef)>) -> Table {
    let mut fields = vec![field("time", DataType::Float64, Some("s"))];
    let mut cols = vec![f64_col(&d.time)];
    for (a, m) in ["v_e", "v_n"].iter().enumerate() {
        fields.push(field(m, DataType::Float64, Some("m/s")));
        cols.push(f64_col(&d.z[a]));
        for (j, s) in STATES.iter().enumerate() {
            fields.push(field(&name(m, s.0), DataType::Float64, None));
            cols.push(f64_col(&d.h[a][j]));
        }
    }
    for (f, c) in extra {
        fields.push(f);
        cols.push(c);
    }
    Table::from_columns(Arc::new(Schema::new(fields)), &cols, 128).unwrap()
}

fn default_names(m: &str, s: &str) -> String {
    format!("{m}.{s}")
}

/// The kernel by hand on rows `rows` of `d`, with `lambda`.
fn kernel(d: &Data, rows: impl Iterator<Item = usize>, lambda: f64) -> Rls {
    let x0: Vec<f64> = STATES.iter().map(|s| s.3).collect();
    let prior: Vec<f64> = STATES.iter().map(|s| s.2).collect();
    let mut rls = Rls::new(&x0, &prior, lambda).unwrap();
    let mut sc = RlsScratch::new(4, 2);
    let r = NOISE.map(|n| n * n);
    for k in rows {
        let h: Vec<f64> = (0..8).map(|i| d.h[i / 4][i % 4][k]).collect();
        rls.update(&h, &[d.z[0][k], d.z[1][k]], &r, &mut sc)
            .unwrap();
    }
    rls
}

fn run(params: &str, input: &Table) -> Result<(Vec<Table>, Vec<String>), String> {
    run_stage(&factory(), params, std::slice::from_ref(input))
}

fn strings(t: &Table, c: &str) -> Vec<String> {
    let a = t.column(c).unwrap();
    let s = a.as_string::<i32>();
    (0..s.len()).map(|i| s.value(i).to_owned()).collect()
}

#[test]
fn the_stage_equals_the_kernel_and_batch_least_squares() {
    let d = data(1);
    let input = table(&d, default_names, vec![]);
    let (out, warnings) = run(&params(""), &input).unwrap();
    assert_eq!(out.len(), 3);
    let (est, hist, res) = (&out[0], &out[1], &out[2]);
    // The note counts the updates; nothing is unobservable.
    assert_eq!(
        warnings,
        vec!["note: s: 600 updates of 2 measurements from 600 rows (every row)"]
    );

    // Bit for bit the kernel on every row.
    let rls = kernel(&d, 0..ROWS, 1.0);
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(f64_bits(est, "value"), bits(rls.x()));
    let std: Vec<f64> = (0..4).map(|j| rls.std(j)).collect();
    assert_eq!(f64_bits(est, "std_model"), bits(&std));
    assert_eq!(
        strings(est, "parameter"),
        STATES.map(|s| s.0.to_owned()).to_vec()
    );
    assert_eq!(
        strings(est, "unit"),
        STATES.map(|s| s.1.to_owned()).to_vec()
    );
    let prior = est.f64_values("prior_std").unwrap();
    assert_eq!(prior, STATES.map(|s| s.2).to_vec());
    let info = est.f64_values("information").unwrap();
    for j in 0..4 {
        assert_eq!(info[j], 1.0 - (std[j] / prior[j]).powi(2));
        assert!(info[j] > 0.99, "{j}: {}", info[j]);
    }

    // Batch least squares in information form, the slow obvious way: equal to 1e-9 of each
    // value's own std and of each covariance's natural scale (measured 5e-13 and 8e-15).
    let mut a = DMatrix::<f64>::zeros(4, 4);
    let mut b = DVector::<f64>::zeros(4);
    for j in 0..4 {
        a[(j, j)] = STATES[j].2.powi(-2);
        b[j] = STATES[j].3 * a[(j, j)];
    }
    for k in 0..ROWS {
        for (m, noise) in NOISE.iter().enumerate() {
            let h = DVector::from_iterator(4, (0..4).map(|j| d.h[m][j][k]));
            let w = noise.powi(-2);
            a += &h * h.transpose() * w;
            b += &h * (d.z[m][k] * w);
        }
    }
    let p = a.cholesky().unwrap().inverse();
    let x = &p * b;
    let value = est.f64_values("value").unwrap();
    let worst = (0..4)
        .map(|j| (value[j] - x[j]).abs() / p[(j, j)].sqrt())
        .fold(0.0, f64::max);
    let worst_p = (0..4)
        .flat_map(|i| (0..4).map(move |j| (i, j)))
        .map(|(i, j)| (rls.p()[i * 4 + j] - p[(i, j)]).abs() / (p[(i, i)] * p[(j, j)]).sqrt())
        .fold(0.0, f64::max);
    eprintln!("stage vs batch LS: x {worst:e} std, P {worst_p:e}");
    assert!(worst < 1e-9 && worst_p < 1e-9, "{worst:e} {worst_p:e}");
    // And the estimate is the truth within 5 std (the data are what they claim).
    for j in 0..4 {
        assert!((value[j] - TRUTH[j]).abs() < 5.0 * std[j], "{j}");
    }

    // History: one row per update, the last one the estimate; units from the states.
    assert_eq!(hist.num_rows(), ROWS);
    assert_eq!(hist.f64_values("time").unwrap(), d.time);
    for (j, s) in STATES.iter().enumerate() {
        assert_eq!(*hist.f64_values(s.0).unwrap().last().unwrap(), value[j]);
        assert_eq!(
            *hist
                .f64_values(&format!("{}_std", s.0))
                .unwrap()
                .last()
                .unwrap(),
            std[j]
        );
        let f = hist.schema().field_with_name(s.0).unwrap().clone();
        assert_eq!(unit_of(&f), (!s.1.is_empty()).then_some(s.1));
    }
    let names: Vec<String> = hist
        .schema()
        .fields()
        .iter()
        .map(|f| f.name().clone())
        .collect();
    assert_eq!(names[..3], ["time", "dK_z", "dK_z_std"]);

    // Residuals: the first innovation is z_0 - H_0 x_0 with std sqrt(h P0 h^T + r).
    assert_eq!(res.num_rows(), ROWS);
    for (m, col) in ["v_e", "v_n"].iter().enumerate() {
        let e = res.f64_values(col).unwrap();
        let s = res.f64_values(&format!("{col}_std")).unwrap();
        let hx: f64 = (0..4).map(|j| d.h[m][j][0] * STATES[j].3).sum();
        let hph: f64 = (0..4).map(|j| (d.h[m][j][0] * STATES[j].2).powi(2)).sum();
        assert!((e[0] - (d.z[m][0] - hx)).abs() < 1e-12, "{col}");
        assert!(
            (s[0] - (hph + NOISE[m].powi(2)).sqrt()).abs() < 1e-12,
            "{col}"
        );
        // The innovations in units of their predicted std have unit rms (the predicted std
        // is right): over all 600 updates within 15 %, 5 std of an rms of 600 samples.
        let rms =
            (e.iter().zip(&s).map(|(v, s)| (v / s).powi(2)).sum::<f64>() / ROWS as f64).sqrt();
        eprintln!("{col}: normalised innovation rms {rms}");
        assert!((rms - 1.0).abs() < 0.15, "{col}: {rms}");
        let f = res.schema().field_with_name(col).unwrap().clone();
        assert_eq!(unit_of(&f), Some("m/s"));
    }
}

#[test]
fn regressors_default_to_column_dot_state_and_can_be_named() {
    // The same numbers under other names, given explicitly, give the same estimate bit for
    // bit; a `v_e.dK_z`-style table needs no `regressors` at all.
    let d = data(2);
    let by_default = run(&params(""), &table(&d, default_names, vec![]))
        .unwrap()
        .0;
    let named = table(&d, |m, s| format!("d{m}_d{s}"), vec![]);
    let regressors = |m: &str| {
        let cols: Vec<String> = STATES
            .iter()
            .map(|s| format!("\"d{m}_d{}\"", s.0))
            .collect();
        format!("[{}]", cols.join(", "))
    };
    let explicit = params("").replace(
        &format!("noise = {:?} }}", NOISE[0]),
        &format!(
            "noise = {:?}, regressors = {} }}",
            NOISE[0],
            regressors("v_e")
        ),
    );
    let explicit = explicit.replace(
        &format!("noise = {:?} }}", NOISE[1]),
        &format!(
            "noise = {:?}, regressors = {} }}",
            NOISE[1],
            regressors("v_n")
        ),
    );
    assert!(explicit.contains("\"dv_n_deps_z\""), "{explicit}");
    let given = run(&explicit, &named).unwrap().0;
    for c in ["value", "std", "information"] {
        assert_eq!(f64_bits(&by_default[0], c), f64_bits(&given[0], c), "{c}");
    }
    // Without `regressors` the renamed table lacks the default columns, and the error says
    // which column and where its name comes from.
    let e = run(&params(""), &named).unwrap_err();
    assert!(
        e.contains("missing column `v_e.dK_z`: the regressor of measurement `v_e` for state `dK_z` (default name `<column>.<state>`"),
        "{e}"
    );
}

#[test]
fn decimate_and_where_select_the_rows() {
    // Rows 0, 3, 6, ... where `use` is true (false on rows divisible by 4, null on row 9):
    // the same as the kernel on exactly those rows, and the history has their times.
    let d = data(3);
    let flags: Vec<Option<bool>> = (0..ROWS)
        .map(|k| if k == 9 { None } else { Some(k % 4 != 0) })
        .collect();
    let use_col: ArrayRef = Arc::new(BooleanArray::from(flags.clone()));
    let input = table(
        &d,
        default_names,
        vec![(Field::new("use", DataType::Boolean, true), use_col)],
    );
    let (out, warnings) = run(
        &params("decimate = 3\nwhere = \"use\"\nforgetting = 0.98"),
        &input,
    )
    .unwrap();
    let rows: Vec<usize> = (0..ROWS)
        .step_by(3)
        .filter(|&k| flags[k] == Some(true))
        .collect();
    assert_eq!(
        warnings,
        vec![format!(
            "note: s: {} updates of 2 measurements from 600 rows (one row in 3, where `use` is true)",
            rows.len()
        )]
    );
    let rls = kernel(&d, rows.iter().copied(), 0.98);
    assert_eq!(
        f64_bits(&out[0], "value"),
        rls.x().iter().map(|x| x.to_bits()).collect::<Vec<_>>()
    );
    let times: Vec<f64> = rows.iter().map(|&k| d.time[k]).collect();
    assert_eq!(out[1].f64_values("time").unwrap(), times);
    assert_eq!(out[2].f64_values("time").unwrap(), times);

    // `where` false everywhere: nothing to estimate from, said so.
    let none: ArrayRef = Arc::new(BooleanArray::from(vec![false; ROWS]));
    let input = table(
        &d,
        default_names,
        vec![(Field::new("use", DataType::Boolean, false), none)],
    );
    let e = run(&params("decimate = 3\nwhere = \"use\""), &input).unwrap_err();
    assert!(
        e.contains("no row to estimate from: `use` is false or null on all 200 rows taken"),
        "{e}"
    );
}

#[test]
fn a_state_the_data_do_not_excite_is_reported_as_not_observable() {
    // `phi_e0` with zero regressors: information exactly 0, value and std the prior's, and a
    // warning naming it (and no other state).
    // The data are made consistent: the state's part of the measurements goes with its
    // regressors (otherwise the innovations show the model error, and the stage says so).
    let mut d = data(4);
    for a in 0..2 {
        for k in 0..ROWS {
            d.z[a][k] -= d.h[a][3][k] * TRUTH[3];
        }
        d.h[a][3].fill(0.0);
    }
    let (out, warnings) = run(&params(""), &table(&d, default_names, vec![])).unwrap();
    let warned: Vec<&String> = warnings
        .iter()
        .filter(|w| !w.starts_with("note:"))
        .collect();
    assert_eq!(warned.len(), 1, "{warnings:?}");
    assert!(
        warned[0].contains("state `phi_e0` is not observable in these data"),
        "{warned:?}"
    );
    let info = out[0].f64_values("information").unwrap();
    assert_eq!(info[3], 0.0);
    assert_eq!(out[0].f64_values("value").unwrap()[3], STATES[3].3);
    assert_eq!(out[0].f64_values("std_model").unwrap()[3], STATES[3].2);
}

#[test]
fn a_non_finite_value_in_a_used_row_is_an_error_naming_column_and_row() {
    let mut d = data(5);
    d.h[1][2][7] = f64::NAN;
    d.z[0][11] = f64::INFINITY;
    let e = run(&params(""), &table(&d, default_names, vec![])).unwrap_err();
    assert!(e.contains("`v_n.gamma_xz` is NaN at row 7 (t = 0.7"), "{e}");
    // Left out with `where`, the rows no longer matter; the first one not left out is named.
    let keep: ArrayRef = Arc::new(BooleanArray::from(
        (0..ROWS).map(|k| k != 7).collect::<Vec<_>>(),
    ));
    let input = table(
        &d,
        default_names,
        vec![(Field::new("keep", DataType::Boolean, false), keep)],
    );
    let e = run(&params("where = \"keep\""), &input).unwrap_err();
    assert!(e.contains("`v_e` is inf at row 11"), "{e}");
}

/// The stage's plan errors on `schema`, flattened, as `(param, message)`.
fn plan_errors(params: &str, schema: SchemaRef) -> Vec<(Option<String>, String)> {
    let p = StageParams::from_table(params.parse().unwrap());
    let stage = factory().create(&p, &CreateCtx::default()).unwrap();
    let e: PlanError = stage.plan(&[schema]).unwrap_err();
    e.flatten()
        .into_iter()
        .map(|e| (e.param().map(str::to_owned), e.to_string()))
        .collect()
}

#[test]
fn plan_errors_name_every_column_at_once() {
    // One plan, four problems: a missing default regressor, a missing named regressor, a
    // measurement column that is not Float64 and a `where` column that is not Boolean.
    let d = data(6);
    let t = table(&d, default_names, vec![]);
    let schema = t.schema();
    let mut fields: Vec<Field> = schema
        .fields()
        .iter()
        .filter(|f| f.name() != "v_e.eps_z")
        .map(|f| {
            if f.name() == "v_n" {
                Field::new("v_n", DataType::Int64, false)
            } else {
                f.as_ref().clone()
            }
        })
        .collect();
    fields.push(Field::new("mask", DataType::Float64, false));
    let regs = "[\"v_n.dK_z\", \"nope\", \"v_n.gamma_xz\", \"v_n.phi_e0\"]";
    let params = params("where = \"mask\"").replace(
        &format!("noise = {:?} }}", NOISE[1]),
        &format!("noise = {:?}, regressors = {regs} }}", NOISE[1]),
    );
    let errors = plan_errors(&params, Arc::new(Schema::new(fields)));
    eprintln!("{errors:#?}");
    assert_eq!(errors.len(), 4, "{errors:#?}");
    let find = |param: &str| {
        errors
            .iter()
            .find(|(p, _)| p.as_deref() == Some(param))
            .unwrap_or_else(|| panic!("no error at {param}: {errors:#?}"))
            .1
            .clone()
    };
    assert!(find("measurements[0]").contains(
        "missing column `v_e.eps_z`: the regressor of measurement `v_e` for state `eps_z`"
    ));
    assert!(find("measurements[1].regressors[1]").contains("missing column `nope`"));
    assert!(
        find("measurements[1].column").contains("column `v_n` has type Int64, expected Float64")
    );
    assert!(find("where").contains("column `mask` has type Float64, expected Boolean"));
}

#[test]
fn parameter_errors_are_reported_at_once() {
    let bad = "states = [{ name = \"a\", prior = 0.0 }, { name = \"b\", prior = -1.0 }, { name = \"c\", prior = nan }, { name = \"a\", prior = 1.0, initial = inf }]\n\
               measurements = [{ column = \"z\", noise = 0.0 }, { column = \"y\", noise = 1.0, regressors = [\"y1\"] }]\n\
               forgetting = 1.5\ndecimate = 0";
    let e = run_stage(&factory(), bad, &[]).unwrap_err();
    eprintln!("{e}");
    for want in [
        "states[0].prior: 0: the prior std must be positive and finite",
        "states[1].prior: -1: the prior std must be positive and finite",
        "states[2].prior: NaN: the prior std must be positive and finite",
        "states[3].initial: must be finite",
        "states[3].name: `a` would name two columns of the history table",
        "measurements[0].noise: 0: the noise std must be positive and finite",
        "measurements[1].regressors: 1 columns for 4 states",
        "forgetting: 1.5: must be in (0, 1]",
        "decimate: must be at least 1",
    ] {
        assert!(e.contains(want), "missing `{want}` in: {e}");
    }
    for lambda in ["0.0", "-0.1", "nan"] {
        let e = run_stage(&factory(), &params(&format!("forgetting = {lambda}")), &[]).unwrap_err();
        assert!(
            e.contains("forgetting: ") && e.contains("must be in (0, 1]"),
            "{e}"
        );
    }
    // Names that would collide in the outputs, and unknown keys.
    let e = run_stage(
        &factory(),
        "states = [{ name = \"x\", prior = 1.0 }, { name = \"x_std\", prior = 1.0 }]\nmeasurements = [{ column = \"time\", noise = 1.0 }]",
        &[],
    )
    .unwrap_err();
    assert!(
        e.contains("states[1].name: `x_std` would name two columns"),
        "{e}"
    );
    assert!(
        e.contains("measurements[0].column: `time` would name two columns"),
        "{e}"
    );
    let e = run_stage(
        &factory(),
        &params("").replace("prior = 50.0", "prior = 50.0, std = 1.0"),
        &[],
    )
    .unwrap_err();
    assert!(e.contains("unknown field `std`"), "{e}");
    let e = run_stage(&factory(), "measurements = []", &[]).unwrap_err();
    assert!(e.contains("missing field `states`"), "{e}");
    let e = run_stage(&factory(), "states = []\nmeasurements = []", &[]).unwrap_err();
    assert!(
        e.contains("states: needs at least one state")
            && e.contains("measurements: needs at least one measurement"),
        "{e}"
    );
}

#[test]
fn the_std_covers_serially_correlated_noise() {
    // One state, a constant regressor (the mean) and AR(1) noise of lag-1 coefficient 0.95
    // whose std the params give correctly: the white-noise std understates the scatter of the
    // estimate over seeds by about sqrt((1 + rho) / (1 - rho)) = 6.2; the reported std covers
    // it. 300 seeds: the fraction of errors inside 2 std, for `std_model` and for `std`.
    let rho: f64 = 0.95;
    let rows = 2000;
    let (mut inside_model, mut inside) = (0, 0);
    let seeds = 300;
    let mut scales = Vec::new();
    for seed in 0..seeds {
        let mut rng = ChaCha8Rng::seed_from_u64(1000 + seed);
        let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
        let innovation_std = (1.0 - rho * rho).sqrt();
        let mut e = normal();
        let mut z = Vec::with_capacity(rows);
        for _ in 0..rows {
            z.push(2.0 + e);
            e = rho * e + innovation_std * normal();
        }
        let fields = vec![
            field("time", DataType::Float64, Some("s")),
            field("y", DataType::Float64, None),
            field("y.m", DataType::Float64, None),
        ];
        let time: Vec<f64> = (0..rows).map(|k| k as f64).collect();
        let cols = vec![f64_col(&time), f64_col(&z), f64_col(&vec![1.0; rows])];
        let t = Table::from_columns(Arc::new(Schema::new(fields)), &cols, 4096).unwrap();
        let (out, _) = run(
            "states = [{ name = \"m\", prior = 100.0 }]\nmeasurements = [{ column = \"y\", noise = 1.0 }]",
            &t,
        )
        .unwrap();
        let value = out[0].f64_values("value").unwrap()[0];
        let std = out[0].f64_values("std").unwrap()[0];
        let std_model = out[0].f64_values("std_model").unwrap()[0];
        scales.push(std / std_model);
        inside_model += usize::from((value - 2.0).abs() < 2.0 * std_model);
        inside += usize::from((value - 2.0).abs() < 2.0 * std);
    }
    let (fm, f) = (
        inside_model as f64 / seeds as f64,
        inside as f64 / seeds as f64,
    );
    let mean_scale = scales.iter().sum::<f64>() / scales.len() as f64;
    eprintln!("inside 2 std: std_model {fm:.3}, std {f:.3}; mean noise_scale {mean_scale:.2}");
    // 2 sigma holds 95.4 %; with 300 seeds the binomial std is 1.2 %. The white std holds
    // about 2 / 6.2 sigma: 25 %.
    assert!(fm < 0.4, "{fm}");
    assert!(f > 0.92, "{f}");
    assert!((mean_scale / 6.245 - 1.0).abs() < 0.1, "{mean_scale}");
}

#[test]
fn white_noise_of_the_stated_size_leaves_the_std_alone() {
    // The innovations of a correct model are white with unit variance: the scale stays near
    // 1 (within the scatter of a lag-1 estimate over 540 values, 1/sqrt(540) = 0.04, and of
    // their mean square, sqrt(2/540) = 0.06).
    let (out, warnings) = run(&params(""), &table(&data(5), default_names, vec![])).unwrap();
    let scale = out[0].f64_values("noise_scale").unwrap()[0];
    assert!((1.0..1.2).contains(&scale), "{scale}");
    assert!(
        !warnings.iter().any(|w| w.contains("innovations")),
        "{warnings:?}"
    );
}

/// One measurement `z = a t^2/2 + b cos(3 t) + n`, `n` white (std 0.01) plus an integrated
/// random walk of intensity `q`; the field metadata says so when `say` is true.
fn walking(seed: u64, q: f64, say: bool) -> Table {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
    let rows = 400;
    let dt = 0.5;
    let (mut w, mut int) = (0.0, 0.0);
    let (mut t_col, mut z, mut h_a, mut h_b) = (vec![], vec![], vec![], vec![]);
    for k in 1..=rows {
        let t = f64::from(k) * dt;
        w += q * dt.sqrt() * normal();
        int += w * dt;
        let (ra, rb) = (t * t / 2.0, (3.0 * t).cos());
        t_col.push(t);
        z.push(2.0 * ra + 0.5 * rb + int + 0.01 * normal());
        h_a.push(ra);
        h_b.push(rb);
    }
    let mut z_field = Field::new("z", DataType::Float64, false);
    if say {
        z_field = z_field.with_metadata(std::collections::HashMap::from([(
            super::rls::INTEGRATED_RANDOM_WALK_KEY.to_owned(),
            format!("{q:e}"),
        )]));
    }
    let schema: SchemaRef = Arc::new(Schema::new(vec![
        Field::new("time", DataType::Float64, false),
        z_field,
        Field::new("z.a", DataType::Float64, false),
        Field::new("z.b", DataType::Float64, false),
    ]));
    let cols: Vec<ArrayRef> = [t_col, z, h_a, h_b]
        .into_iter()
        .map(|v| Arc::new(Float64Array::from(v)) as ArrayRef)
        .collect();
    Table::from_columns(schema, &cols, 1024).unwrap()
}

#[test]
fn a_walking_noise_model_covers_a_slow_state_that_a_white_one_does_not() {
    // 300 seeds: the error of `a` (regressor t^2/2, the bias of a velocity step) inside
    // 2 reported std in about 95 % of them with the walk given (binomial 3-sigma band), where
    // the white model (with its innovation scaling) covers far less.
    let params = "states = [{ name = \"a\", prior = 100.0 }, { name = \"b\", prior = 100.0 }]\nmeasurements = [{ column = \"z\", noise = 0.01 }]";
    let q = 1e-3;
    let (mut walk_in, mut white_in, seeds) = (0u32, 0u32, 300u32);
    for seed in 0..seeds {
        for say in [true, false] {
            let (out, _) =
                run_stage(&factory(), params, &[walking(u64::from(seed), q, say)]).unwrap();
            let est = &out[0];
            let value = est.f64_values("value").unwrap()[0];
            let std = est.f64_values("std").unwrap()[0];
            let walk = est.column("std_walk").unwrap();
            assert_eq!(walk.is_null(0), !say, "std_walk only with a walk");
            let inside = (value - 2.0).abs() <= 2.0 * std;
            if say {
                walk_in += u32::from(inside);
            } else {
                white_in += u32::from(inside);
            }
        }
    }
    let f = f64::from(walk_in) / f64::from(seeds);
    let band = 3.0 * (0.95 * 0.05 / f64::from(seeds)).sqrt();
    eprintln!(
        "inside 2 std: {f:.3} with the walk, {:.3} white",
        f64::from(white_in) / f64::from(seeds)
    );
    assert!((f - 0.95).abs() < band, "{f}");
    assert!((f64::from(white_in) / f64::from(seeds)) < 0.8, "{white_in}");
    // The parameter names the walk directly, as the metadata does.
    let p2 = params.replace(
        "noise = 0.01 }",
        &format!("noise = 0.01, integrated_random_walk = {q:e} }}"),
    );
    let (a, _) = run_stage(&factory(), &p2, &[walking(1, q, false)]).unwrap();
    let (b, _) = run_stage(&factory(), params, &[walking(1, q, true)]).unwrap();
    assert_eq!(
        a[0].f64_values("std").unwrap(),
        b[0].f64_values("std").unwrap()
    );
}

#[test]
fn differenced_noise_is_whitened_into_generalised_least_squares() {
    // z = a cos(w t) + b + white (0.05) + q_k - q_{k-1} (q of std 0.3): the estimate equals
    // batch GLS with the tridiagonal covariance written out, and over 300 seeds `a` is inside
    // 2 std in about 95 % of them (plain RLS, its std scaled by the innovations, errs wide).
    let rows = 300;
    let (white, d) = (0.05, 0.3);
    let build = |seed: u64| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
        let mut q_prev = d * normal();
        let (mut t, mut z, mut ha, mut hb) = (vec![], vec![], vec![], vec![]);
        for k in 0..rows {
            let tk = f64::from(u32::try_from(k).unwrap());
            let q = d * normal();
            let (ra, rb) = ((1.1 * tk).cos(), 1.0);
            t.push(tk);
            z.push(0.7 * ra - 0.2 * rb + white * normal() + q - q_prev);
            q_prev = q;
            ha.push(ra);
            hb.push(rb);
        }
        (t, z, ha, hb)
    };
    let table = |(t, z, ha, hb): &(Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>)| {
        let schema: SchemaRef = Arc::new(Schema::new(vec![
            Field::new("time", DataType::Float64, false),
            Field::new("z", DataType::Float64, false),
            Field::new("z.a", DataType::Float64, false),
            Field::new("z.b", DataType::Float64, false),
        ]));
        let cols: Vec<ArrayRef> = [t, z, ha, hb]
            .into_iter()
            .map(|v| Arc::new(Float64Array::from(v.clone())) as ArrayRef)
            .collect();
        Table::from_columns(schema, &cols, 1024).unwrap()
    };
    let states = "states = [{ name = \"a\", prior = 1e3 }, { name = \"b\", prior = 1e3 }]\n";
    let gls = format!(
        "{states}measurements = [{{ column = \"z\", noise = {white}, differenced_noise = {d} }}]"
    );
    let plain = format!("{states}measurements = [{{ column = \"z\", noise = {white} }}]");
    // Against batch GLS.
    let data = build(3);
    let (out, _) = run_stage(&factory(), &gls, &[table(&data)]).unwrap();
    let got = out[0].f64_values("value").unwrap();
    let mut cov = DMatrix::<f64>::zeros(rows, rows);
    for k in 0..rows {
        cov[(k, k)] = white * white + 2.0 * d * d;
        if k > 0 {
            cov[(k, k - 1)] = -d * d;
            cov[(k - 1, k)] = -d * d;
        }
    }
    let h = DMatrix::from_fn(rows, 2, |k, j| if j == 0 { data.2[k] } else { data.3[k] });
    let zv = DVector::from_vec(data.1.clone());
    let ci = cov.try_inverse().unwrap();
    let prior_info = DMatrix::<f64>::identity(2, 2) * 1e-6;
    let info = h.transpose() * &ci * &h + prior_info;
    let x = info.clone().try_inverse().unwrap() * (h.transpose() * &ci * zv);
    for j in 0..2 {
        assert!(
            (got[j] - x[j]).abs() < 1e-9 * x[j].abs().max(1.0),
            "{j}: {} vs {}",
            got[j],
            x[j]
        );
    }
    let std_model = out[0].f64_values("std_model").unwrap();
    let want_std = info.try_inverse().unwrap()[(0, 0)].sqrt();
    assert!(
        (std_model[0] / want_std - 1.0).abs() < 1e-9,
        "{} vs {want_std}",
        std_model[0]
    );
    // Coverage.
    let (mut with, mut without) = (0u32, 0u32);
    let seeds = 300u32;
    for seed in 0..seeds {
        let t = table(&build(100 + u64::from(seed)));
        for (params, count) in [(&gls, &mut with), (&plain, &mut without)] {
            let (out, _) = run_stage(&factory(), params, std::slice::from_ref(&t)).unwrap();
            let v = out[0].f64_values("value").unwrap()[0];
            let s = out[0].f64_values("std").unwrap()[0];
            *count += u32::from((v - 0.7).abs() <= 2.0 * s);
        }
    }
    let f = f64::from(with) / f64::from(seeds);
    eprintln!(
        "inside 2 std: {f:.3} whitened, {:.3} white only",
        f64::from(without) / f64::from(seeds)
    );
    assert!(
        (f - 0.95).abs() < 3.0 * (0.95 * 0.05 / f64::from(seeds)).sqrt(),
        "{f}"
    );
}

#[test]
fn the_noise_can_come_from_the_measurement_columns_metadata() {
    use super::rls::{DIFFERENCED_NOISE_KEY, NOISE_KEY};
    let d = data(5);
    let plain = table(&d, default_names, vec![]);
    let with_md = |md: &[(&str, &str)]| {
        let schema = plain.schema();
        let fields: Vec<Field> = schema
            .fields()
            .iter()
            .map(|f| {
                if f.name() == "v_e" {
                    let mut m = f.metadata().clone();
                    m.extend(md.iter().map(|(k, v)| ((*k).to_owned(), (*v).to_owned())));
                    f.as_ref().clone().with_metadata(m)
                } else {
                    f.as_ref().clone()
                }
            })
            .collect();
        with_schema(&plain, Arc::new(Schema::new(fields)))
    };
    let states = "states = [{ name = \"dK_z\", prior = 1e3 }, { name = \"eps_z\", prior = 1e3 }]\n";
    let given = format!(
        "{states}measurements = [{{ column = \"v_e\", noise = 0.02, differenced_noise = 0.01 }}]"
    );
    let from_md = format!("{states}measurements = [{{ column = \"v_e\" }}]");
    let (a, _) = run(&given, &plain).unwrap();
    let t = with_md(&[(NOISE_KEY, "2e-2"), (DIFFERENCED_NOISE_KEY, "1e-2")]);
    let (b, _) = run(&from_md, &t).unwrap();
    for c in ["value", "std_model", "std"] {
        assert_eq!(
            a[0].f64_values(c).unwrap(),
            b[0].f64_values(c).unwrap(),
            "{c}"
        );
    }
    // A given noise wins over the metadata.
    let (c, _) = run(&given, &t).unwrap();
    assert_eq!(
        a[0].f64_values("value").unwrap(),
        c[0].f64_values("value").unwrap()
    );
    // Neither: a plan error naming the measurement; a bad metadata value likewise.
    let e = plan_errors(&from_md, plain.schema().clone());
    assert!(
        e.iter()
            .any(|(p, m)| p.as_deref() == Some("measurements[0].noise")
                && m.contains("no noise for `v_e`")),
        "{e:?}"
    );
    let e = plan_errors(&from_md, with_md(&[(NOISE_KEY, "-1")]).schema().clone());
    assert!(e.iter().any(|(_, m)| m.contains("is -1")), "{e:?}");
}

#[test]
fn the_std_of_a_wandering_mean_equals_the_double_sum_of_its_covariance() {
    // Var(mean over T) = (1/T^2) int int std^2 exp(-|s - t| / tau): the discrete double sum on
    // a fine grid against the closed form, from a span far shorter than tau to far longer.
    let w = super::rls::Instability {
        std: 0.7,
        tau_s: 10.0,
    };
    for &t in &[1e-4, 0.01, 1.0, 10.0, 100.0, 2000.0] {
        let n = 2000usize;
        let dt = t / n as f64;
        let rho = (-dt / w.tau_s).exp();
        // sum_{i,j} rho^|i-j| = n + 2 sum_{k=1}^{n-1} (n - k) rho^k, midpoints of the cells.
        let mut s = n as f64;
        let mut rk = 1.0;
        for k in 1..n {
            rk *= rho;
            s += 2.0 * (n - k) as f64 * rk;
        }
        let want = w.std * (s / (n * n) as f64).sqrt();
        let got = w.std_of_mean(t);
        assert!((got / want - 1.0).abs() < 2e-3, "T = {t}: {got} vs {want}");
    }
    assert!((w.std_of_mean(0.0) - 0.7).abs() < 1e-15);
}

#[test]
fn a_state_that_wanders_is_covered_when_its_instability_is_given() {
    // z = b + m_k + white, m first-order Gauss-Markov (std 0.3, tau 100 rows) over 1000 rows:
    // the white-noise std of b (0.03) misses m's mean (0.13); with `instability` given, b is
    // inside 2 std in about 95 % of 300 seeds.
    let rows = 1000usize;
    let (sigma, tau) = (0.3, 100.0);
    let build = |seed: u64| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
        let rho = (-1.0f64 / tau).exp();
        let mut m = sigma * normal();
        let (mut t, mut z, mut h) = (vec![], vec![], vec![]);
        for k in 0..rows {
            t.push(k as f64);
            z.push(0.5 + m + normal());
            h.push(1.0);
            m = rho * m + sigma * (1.0 - rho * rho).sqrt() * normal();
        }
        let schema: SchemaRef = Arc::new(Schema::new(vec![
            Field::new("time", DataType::Float64, false),
            Field::new("z", DataType::Float64, false),
            Field::new("z.b", DataType::Float64, false),
        ]));
        let cols: Vec<ArrayRef> = [t, z, h]
            .into_iter()
            .map(|v| Arc::new(Float64Array::from(v)) as ArrayRef)
            .collect();
        Table::from_columns(schema, &cols, 1024).unwrap()
    };
    let m = "measurements = [{ column = \"z\", noise = 1.0 }]";
    let with = format!(
        "states = [{{ name = \"b\", prior = 100.0, instability = {{ std = {sigma}, tau_s = {tau} }} }}]\n{m}"
    );
    let without = format!("states = [{{ name = \"b\", prior = 100.0 }}]\n{m}");
    let (out, _) = run(&with, &build(1)).unwrap();
    let wander = out[0].f64_values("std_instability").unwrap()[0];
    let want = super::rls::Instability {
        std: sigma,
        tau_s: tau,
    }
    .std_of_mean(rows as f64);
    assert!((wander / want - 1.0).abs() < 1e-12, "{wander} vs {want}");
    let (plain, _) = run(&without, &build(1)).unwrap();
    assert!(plain[0].column("std_instability").unwrap().is_null(0));
    let (mut inside_with, mut inside_without) = (0u32, 0u32);
    let seeds = 300u32;
    for seed in 0..seeds {
        let t = build(500 + u64::from(seed));
        for (params, count) in [(&with, &mut inside_with), (&without, &mut inside_without)] {
            let (out, _) = run(params, &t).unwrap();
            let v = out[0].f64_values("value").unwrap()[0];
            let s = out[0].f64_values("std").unwrap()[0];
            *count += u32::from((v - 0.5).abs() <= 2.0 * s);
        }
    }
    let f = f64::from(inside_with) / f64::from(seeds);
    let g = f64::from(inside_without) / f64::from(seeds);
    eprintln!("inside 2 std: {f:.3} with the instability, {g:.3} without");
    assert!(
        (f - 0.95).abs() < 3.0 * (0.95 * 0.05 / f64::from(seeds)).sqrt(),
        "{f}"
    );
    assert!(g < 0.7, "{g}");
    // A bad instability is a parameter error.
    let e = run(
        "states = [{ name = \"b\", prior = 1.0, instability = { std = 0.1, tau_s = 0 } }]\nmeasurements = [{ column = \"z\", noise = 1.0 }]",
        &build(1),
    )
    .unwrap_err();
    assert!(e.contains("states[0].instability"), "{e}");
}
