//! `compare`: joins two result tables on a key column (default `channel`) and reports the
//! ratio and difference of chosen columns with propagated uncertainties, e.g. the ARW of the
//! rate-biased mode over the dithered one.
//!
//! Propagation is first order for independent estimates `a +- sa`, `b +- sb`:
//! `ratio = a / b`, `s_ratio = |a / b| sqrt((sa / a)^2 + (sb / b)^2)`;
//! `difference = a - b`, `s_difference = sqrt(sa^2 + sb^2)`. First order means the ratio's
//! error is good while `sb / b` is small (at 10 % the true spread is ~1.5 % larger); the
//! estimates must come from different data (two runs), or the correlation is ignored.

use std::collections::HashMap;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, Float64Array, StringArray};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sagnac_engine::schema::{NUMERIC, require_column, unit_of};
use sagnac_engine::{
    CreateCtx, ExecCtx, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc, StageError,
    StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CompareParams {
    pub columns: Vec<String>,
    #[serde(default)]
    pub errors: Option<Vec<String>>,
    #[serde(default = "default_key")]
    pub key: String,
}

fn default_key() -> String {
    "channel".into()
}

pub fn factory() -> TypedFactory<CompareParams> {
    let doc = StageDoc {
        kind: "compare".into(),
        summary: "Joins two result tables on a key and reports ratio and difference of chosen columns with first-order propagated 1-sigma errors (independent estimates), e.g. ARW rate-biased over dithered.".into(),
        params: vec![
            ParamDoc::required("columns", "[string]", "columns to compare (numeric, in both tables)"),
            ParamDoc::optional("errors", "[string]", "`<column>_err` where present", "1-sigma error column of each compared column, one per column, looked up in both tables"),
            ParamDoc::optional("key", "string", "\"channel\"", "the text column to join on; a key in only one table is left out with a warning"),
        ],
        inputs: vec![
            PortDoc::new("numerator", "a result table, e.g. `allan_fit` of the rate-biased run (a)"),
            PortDoc::new("denominator", "a result table with the same key, e.g. `allan_fit` of the dithered run (b)"),
        ],
        optional_inputs: 0,
        outputs: vec![PortDoc::new(
            "main",
            "one row per key and column: `<key>, column, a, a_err, b, b_err, ratio, ratio_err, difference, difference_err` (a, b, difference in the column's unit; errors null where a table has no error column)",
        )],
        example: "[stages.ratio]\ntype = \"compare\"\ninputs = [\"fit_rb\", \"fit_dither\"]\nparams = { columns = [\"N\"] }\n".into(),
    };
    TypedFactory::new(doc, |p: CompareParams, _ctx: &CreateCtx| {
        let mut errors = Vec::new();
        if p.columns.is_empty() {
            errors.push(ParamError::new("columns", "no columns given"));
        }
        if let Some(e) = &p.errors
            && e.len() != p.columns.len()
        {
            errors.push(ParamError::new(
                "errors",
                format!("{} error columns for {} columns", e.len(), p.columns.len()),
            ));
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(Compare { params: p }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct Compare {
    params: CompareParams,
}

/// Per compared column: its error column in each input, if any.
struct Resolved {
    errors: Vec<[Option<String>; 2]>,
    unit: Option<String>,
    warnings: Vec<String>,
}

const SIDES: [&str; 2] = ["numerator", "denominator"];

impl Compare {
    fn resolve(&self, inputs: &[SchemaRef]) -> Result<Resolved, PlanError> {
        let p = &self.params;
        let mut problems = Vec::new();
        let mut warnings = Vec::new();
        for s in inputs {
            if let Err(e) = require_column(s, &p.key, &[DataType::Utf8], Some("key")) {
                problems.push(e);
            }
        }
        let mut errors = Vec::new();
        let mut units: Vec<Option<String>> = Vec::new();
        for (i, c) in p.columns.iter().enumerate() {
            let param = format!("columns[{i}]");
            let mut col_units = [None, None];
            for (side, s) in inputs.iter().enumerate() {
                match require_column(s, c, NUMERIC, Some(&param)) {
                    Ok(f) => col_units[side] = unit_of(f).map(str::to_owned),
                    Err(e) => problems.push(e),
                }
            }
            if let [Some(ua), Some(ub)] = &col_units
                && ua != ub
            {
                problems.push(
                    PlanError::invalid(format!(
                        "column `{c}` is in `{ua}` in the numerator but `{ub}` in the denominator; convert one with `scale` first"
                    ))
                    .at_param(Some(&param)),
                );
            }
            units.push(col_units[0].clone().or_else(|| col_units[1].clone()));
            let explicit = p.errors.as_ref().map(|e| e[i].clone());
            let name = explicit.clone().unwrap_or_else(|| format!("{c}_err"));
            let mut pair = [None, None];
            for (side, s) in inputs.iter().enumerate() {
                match s.field_with_name(&name) {
                    Ok(f) if NUMERIC.contains(f.data_type()) => pair[side] = Some(name.clone()),
                    Ok(_) | Err(_) if explicit.is_some() => problems.push(
                        PlanError::invalid(format!(
                            "the {} has no numeric error column `{name}`",
                            SIDES[side]
                        ))
                        .at_param(Some(&format!("errors[{i}]"))),
                    ),
                    _ => {}
                }
            }
            if explicit.is_none() && pair.iter().any(Option::is_none) {
                warnings.push(format!(
                    "no `{name}` in the {}: the errors of `{c}` are left null",
                    SIDES
                        .iter()
                        .zip(&pair)
                        .filter(|(_, e)| e.is_none())
                        .map(|(s, _)| *s)
                        .collect::<Vec<_>>()
                        .join(" and ")
                ));
            }
            errors.push(pair);
        }
        PlanError::collect(problems)?;
        let unit = units
            .first()
            .cloned()
            .flatten()
            .filter(|u| units.iter().all(|v| v.as_ref() == Some(u)));
        Ok(Resolved {
            errors,
            unit,
            warnings,
        })
    }

    fn schema(&self, unit: Option<&str>) -> SchemaRef {
        let f = |name: &str, unit: Option<&str>| {
            let f = Field::new(name, DataType::Float64, true);
            match unit {
                Some(u) => f.with_metadata(HashMap::from([("unit".to_owned(), u.to_owned())])),
                None => f,
            }
        };
        Arc::new(Schema::new(vec![
            Field::new(&self.params.key, DataType::Utf8, false),
            Field::new("column", DataType::Utf8, false),
            f("a", unit),
            f("a_err", unit),
            f("b", unit),
            f("b_err", unit),
            f("ratio", None),
            f("ratio_err", None),
            f("difference", unit),
            f("difference_err", unit),
        ]))
    }
}

/// Ratio and difference with first-order errors (module docs); errors `None` when either
/// input error is missing.
pub fn propagate(
    a: f64,
    sa: Option<f64>,
    b: f64,
    sb: Option<f64>,
) -> (f64, Option<f64>, f64, Option<f64>) {
    let ratio = a / b;
    let (ratio_err, diff_err) = match (sa, sb) {
        (Some(sa), Some(sb)) => (
            Some(ratio.abs() * ((sa / a).powi(2) + (sb / b).powi(2)).sqrt()),
            Some(sa.hypot(sb)),
        ),
        _ => (None, None),
    };
    (ratio, ratio_err, a - b, diff_err)
}

/// A table's rows by key; duplicate keys are an error.
fn by_key(
    t: &Table,
    key: &str,
    side: &str,
) -> Result<(Vec<String>, HashMap<String, usize>), StageError> {
    let col = t.column(key)?;
    let col = col.as_string::<i32>();
    let mut order = Vec::new();
    let mut index = HashMap::new();
    for i in 0..col.len() {
        if col.is_null(i) {
            return Err(StageError::data(format!(
                "the {side} has a null `{key}` at row {i}"
            )));
        }
        let k = col.value(i).to_owned();
        if index.insert(k.clone(), i).is_some() {
            return Err(StageError::data(format!(
                "the {side} has `{key}` = `{k}` twice; the join needs one row per key"
            )));
        }
        order.push(k);
    }
    Ok((order, index))
}

fn values(t: &Table, c: &str) -> Result<Float64Array, StageError> {
    let v = arrow::compute::cast(&t.column(c)?, &DataType::Float64)?;
    Ok(v.as_primitive::<arrow::datatypes::Float64Type>().clone())
}

impl Stage for Compare {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let r = self.resolve(inputs)?;
        let mut plan = StagePlan::new(vec![self.schema(r.unit.as_deref())]).whole_series();
        for w in r.warnings {
            plan = plan.warn(w);
        }
        Ok(plan)
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let schemas: Vec<SchemaRef> = inputs.iter().map(|t| t.schema().clone()).collect();
        let r = self
            .resolve(&schemas)
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let key = &self.params.key;
        let (order_a, _) = by_key(&inputs[0], key, SIDES[0])?;
        let (order_b, index_b) = by_key(&inputs[1], key, SIDES[1])?;
        let only_a: Vec<&str> = order_a
            .iter()
            .filter(|k| !index_b.contains_key(*k))
            .map(String::as_str)
            .collect();
        let only_b: Vec<&str> = order_b
            .iter()
            .filter(|k| !order_a.contains(k))
            .map(String::as_str)
            .collect();
        for (side, keys) in [(SIDES[0], &only_a), (SIDES[1], &only_b)] {
            if !keys.is_empty() {
                ctx.warn(format!(
                    "`{key}` {} only in the {side}: left out",
                    keys.iter()
                        .map(|k| format!("`{k}`"))
                        .collect::<Vec<_>>()
                        .join(", ")
                ));
            }
        }
        let mut cols: [Vec<Option<f64>>; 8] = Default::default();
        let (mut keys, mut names) = (Vec::new(), Vec::new());
        let data: Vec<[Float64Array; 2]> = self
            .params
            .columns
            .iter()
            .map(|c| Ok([values(&inputs[0], c)?, values(&inputs[1], c)?]))
            .collect::<Result<_, StageError>>()?;
        let errs: Vec<[Option<Float64Array>; 2]> = r
            .errors
            .iter()
            .map(|pair| {
                let get = |side: usize| -> Result<Option<Float64Array>, StageError> {
                    pair[side]
                        .as_ref()
                        .map(|e| values(&inputs[side], e))
                        .transpose()
                };
                Ok([get(0)?, get(1)?])
            })
            .collect::<Result<_, StageError>>()?;
        for (ia, k) in order_a.iter().enumerate() {
            let Some(&ib) = index_b.get(k) else { continue };
            for (j, c) in self.params.columns.iter().enumerate() {
                let get = |arr: &Float64Array, i: usize| arr.is_valid(i).then(|| arr.value(i));
                let a = get(&data[j][0], ia);
                let b = get(&data[j][1], ib);
                let sa = errs[j][0].as_ref().and_then(|e| get(e, ia));
                let sb = errs[j][1].as_ref().and_then(|e| get(e, ib));
                let (ratio, ratio_err, diff, diff_err) = match (a, b) {
                    (Some(a), Some(b)) => {
                        let (r, re, d, de) = propagate(a, sa, b, sb);
                        (Some(r), re, Some(d), de)
                    }
                    _ => (None, None, None, None),
                };
                keys.push(k.clone());
                names.push(c.clone());
                for (slot, v) in cols
                    .iter_mut()
                    .zip([a, sa, b, sb, ratio, ratio_err, diff, diff_err])
                {
                    slot.push(v);
                }
            }
        }
        let mut arrays: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(keys)),
            Arc::new(StringArray::from(names)),
        ];
        for c in cols {
            arrays.push(Arc::new(Float64Array::from(c)));
        }
        Ok(vec![Table::from_columns(
            self.schema(r.unit.as_deref()),
            &arrays,
            ctx.batch_rows,
        )?])
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};
    use sagnac_engine::schema::field;

    use super::*;
    use crate::signal::test_stage::run_stage;

    fn fit_table(channels: &[&str], n: &[f64], n_err: Option<&[f64]>) -> Table {
        let mut fields = vec![
            Field::new("channel", DataType::Utf8, false),
            field("N", DataType::Float64, Some("deg/sqrt(h)")),
        ];
        let mut cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(channels.to_vec())),
            Arc::new(Float64Array::from(n.to_vec())),
        ];
        if let Some(e) = n_err {
            fields.push(field("N_err", DataType::Float64, Some("deg/sqrt(h)")));
            cols.push(Arc::new(Float64Array::from(e.to_vec())));
        }
        Table::from_columns(Arc::new(Schema::new(fields)), &cols, 16).unwrap()
    }

    fn f64s(t: &Table, c: &str) -> Vec<Option<f64>> {
        let col = t.column(c).unwrap();
        let a = col.as_primitive::<arrow::datatypes::Float64Type>();
        (0..a.len())
            .map(|i| a.is_valid(i).then(|| a.value(i)))
            .collect()
    }

    #[test]
    fn the_propagated_errors_match_a_monte_carlo() {
        // a = 0.00035 +- 3 %, b = 0.0010 +- 4 % (independent Gaussians), 200000 draws: the
        // sampling error of a std is 0.16 %; the first-order ratio error is low by about
        // (sb/b)^2 + ... ~ 0.3 % here.
        let (a, sa, b, sb) = (3.5e-4, 1.05e-5, 1e-3, 4e-5);
        let (ratio, ratio_err, diff, diff_err) = propagate(a, Some(sa), b, Some(sb));
        assert!((ratio - 0.35).abs() < 1e-12 && (diff + 0.00065).abs() < 1e-15);
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let na = Normal::new(a, sa).unwrap();
        let nb = Normal::new(b, sb).unwrap();
        let draws = 200_000;
        let (mut rs, mut ds) = (Vec::with_capacity(draws), Vec::with_capacity(draws));
        for _ in 0..draws {
            let (x, y) = (na.sample(&mut rng), nb.sample(&mut rng));
            rs.push(x / y);
            ds.push(x - y);
        }
        let std = |v: &[f64]| {
            let m = v.iter().sum::<f64>() / v.len() as f64;
            (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
        };
        let (mc_r, mc_d) = (std(&rs), std(&ds));
        assert!(
            (ratio_err.unwrap() / mc_r - 1.0).abs() < 0.01,
            "{ratio_err:?} vs {mc_r}"
        );
        assert!(
            (diff_err.unwrap() / mc_d - 1.0).abs() < 0.006,
            "{diff_err:?} vs {mc_d}"
        );
    }

    #[test]
    fn the_tables_are_joined_on_the_key_and_strays_are_reported() {
        let rb = fit_table(
            &["gyro_x", "gyro_y", "gyro_z"],
            &[3.3e-4, 3.4e-4, 3.2e-4],
            Some(&[1e-5, 1e-5, 2e-5]),
        );
        let di = fit_table(
            &["gyro_z", "gyro_x", "gyro_w"],
            &[1e-3, 1.1e-3, 9e-4],
            Some(&[3e-5, 4e-5, 3e-5]),
        );
        let (out, warnings) = run_stage(&factory(), "columns = [\"N\"]", &[rb, di]).unwrap();
        let t = &out[0];
        assert_eq!(t.num_rows(), 2);
        let ch = t.column("channel").unwrap();
        let ch = ch.as_string::<i32>();
        assert_eq!((ch.value(0), ch.value(1)), ("gyro_x", "gyro_z"));
        let ratio = f64s(t, "ratio");
        assert!((ratio[0].unwrap() - 3.3e-4 / 1.1e-3).abs() < 1e-12);
        assert!((ratio[1].unwrap() - 0.32).abs() < 1e-12);
        let (_, re, _, de) = propagate(3.2e-4, Some(2e-5), 1e-3, Some(3e-5));
        assert_eq!(f64s(t, "ratio_err")[1], re);
        assert_eq!(f64s(t, "difference_err")[1], de);
        assert_eq!(
            unit_of(t.schema().field_with_name("difference").unwrap()),
            Some("deg/sqrt(h)")
        );
        assert!(unit_of(t.schema().field_with_name("ratio").unwrap()).is_none());
        assert!(
            warnings
                .iter()
                .any(|w| w.contains("`gyro_y` only in the numerator")),
            "{warnings:?}"
        );
        assert!(
            warnings
                .iter()
                .any(|w| w.contains("`gyro_w` only in the denominator")),
            "{warnings:?}"
        );
    }

    #[test]
    fn without_error_columns_the_errors_are_null_with_a_warning() {
        let a = fit_table(&["g"], &[2.0], None);
        let b = fit_table(&["g"], &[4.0], Some(&[0.1]));
        let (out, warnings) = run_stage(&factory(), "columns = [\"N\"]", &[a, b]).unwrap();
        assert_eq!(f64s(&out[0], "ratio"), vec![Some(0.5)]);
        assert_eq!(f64s(&out[0], "ratio_err"), vec![None]);
        assert_eq!(f64s(&out[0], "b_err"), vec![Some(0.1)]);
        assert!(
            warnings
                .iter()
                .any(|w| w.contains("no `N_err` in the numerator")),
            "{warnings:?}"
        );
    }

    #[test]
    fn bad_inputs_are_plan_errors() {
        let a = fit_table(&["g"], &[2.0], Some(&[0.1]));
        let e = run_stage(&factory(), "columns = [\"Q\"]", &[a.clone(), a.clone()]).unwrap_err();
        assert!(e.contains("missing column `Q`"), "{e}");
        let e = run_stage(
            &factory(),
            "columns = [\"N\"]\nerrors = [\"sigma\"]",
            &[a.clone(), a.clone()],
        )
        .unwrap_err();
        assert!(e.contains("no numeric error column `sigma`"), "{e}");
        let e = run_stage(
            &factory(),
            "columns = [\"N\"]\nkey = \"gyro\"",
            &[a.clone(), a.clone()],
        )
        .unwrap_err();
        assert!(e.contains("missing column `gyro`"), "{e}");
        let e = run_stage(
            &factory(),
            "columns = [\"N\"]\nerrors = []",
            &[a.clone(), a.clone()],
        )
        .unwrap_err();
        assert!(e.contains("0 error columns for 1 columns"), "{e}");
        let dup = fit_table(&["g", "g"], &[1.0, 2.0], None);
        let e = run_stage(&factory(), "columns = [\"N\"]", &[dup, a]).unwrap_err();
        assert!(e.contains("twice"), "{e}");
    }
}
