//! `unpivot`: wide columns to long rows, for figures with one panel per column (a facet). A
//! table `time, a, a_std, b, b_std` becomes `time, column, value, lower, upper` with the rows of
//! `a` first, then those of `b`: `plot` with `facet = "column"` draws every column in its own
//! panel on its own scale, as the convergence curves of several estimated states (the paper's
//! Fig. 6) need.

use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, StringArray};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sagnac_engine::schema::{field, require_column, unit_of};
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnpivotParams {
    pub columns: Vec<String>,
    #[serde(default = "default_keep")]
    pub keep: Vec<String>,
    #[serde(default = "default_name")]
    pub name: String,
    #[serde(default)]
    pub std_suffix: Option<String>,
}

fn default_keep() -> Vec<String> {
    vec!["time".into()]
}
fn default_name() -> String {
    "column".into()
}

pub fn factory() -> TypedFactory<UnpivotParams> {
    let doc = StageDoc {
        kind: "unpivot".into(),
        summary: "Wide Float64 columns to long rows (one block of rows per column, in order): the `keep` columns repeated, the column's name, its `value`, and with `std_suffix` the band `lower`, `upper` = value -+ the column `<name><suffix>`; for figures with one panel per column (`plot` with `facet`).".into(),
        params: vec![
            ParamDoc::required("columns", "[string]", "the Float64 columns to stack"),
            ParamDoc::optional("keep", "[string]", "[\"time\"]", "Float64 columns copied to every row (the x of a figure)"),
            ParamDoc::optional("name", "string", "\"column\"", "the name of the output column that holds the stacked column's name"),
            ParamDoc::optional("std_suffix", "string", "none", "with it, the columns `lower` and `upper`: value -+ the column of the same name plus this suffix (e.g. `_std` of `rls`'s history)"),
        ],
        inputs: vec![PortDoc::new("in", "a table with the columns")],
        optional_inputs: 0,
        outputs: vec![PortDoc::new("main", "the `keep` columns, `<name>` (Utf8), `value` and optionally `lower`, `upper` (Float64, the columns' unit if they share one)")],
        example: "[stages.curves]\ntype = \"unpivot\"\ninputs = [\"rls.history\"]\nparams = { columns = [\"dK_z\", \"eps_z\"], std_suffix = \"_std\", name = \"state\" }\n".into(),
    };
    TypedFactory::new(doc, |p: UnpivotParams, _ctx: &CreateCtx| {
        let mut errors = Vec::new();
        if p.columns.is_empty() {
            errors.push(ParamError::new("columns", "needs at least one column"));
        }
        let out_names: Vec<&str> = p
            .keep
            .iter()
            .map(String::as_str)
            .chain([p.name.as_str(), "value", "lower", "upper"])
            .collect();
        for (i, n) in out_names.iter().enumerate() {
            if out_names[..i].contains(n) {
                errors.push(ParamError::new(
                    "keep",
                    format!("`{n}` would name two output columns"),
                ));
            }
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(Unpivot { p }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct Unpivot {
    p: UnpivotParams,
}

impl Unpivot {
    fn std_column(&self, c: &str) -> Option<String> {
        self.p.std_suffix.as_ref().map(|s| format!("{c}{s}"))
    }

    fn schema(&self, input: &Schema) -> SchemaRef {
        let units: Vec<Option<String>> = self
            .p
            .columns
            .iter()
            .map(|c| {
                input
                    .field_with_name(c)
                    .ok()
                    .and_then(|f| unit_of(f).map(str::to_owned))
            })
            .collect();
        let unit = units
            .iter()
            .all(|u| *u == units[0])
            .then(|| units[0].clone())
            .flatten();
        let mut fields: Vec<Field> = self
            .p
            .keep
            .iter()
            .map(|k| {
                input
                    .field_with_name(k)
                    .cloned()
                    .unwrap_or_else(|_| Field::new(k, DataType::Float64, false))
            })
            .collect();
        fields.push(Field::new(&self.p.name, DataType::Utf8, false));
        let mut names = vec!["value"];
        if self.p.std_suffix.is_some() {
            names.extend(["lower", "upper"]);
        }
        for n in names {
            fields.push(field(n, DataType::Float64, unit.as_deref()));
        }
        Arc::new(Schema::new(fields))
    }

    fn needed(&self) -> Vec<String> {
        let mut cols = self.p.keep.clone();
        for c in &self.p.columns {
            cols.push(c.clone());
            cols.extend(self.std_column(c));
        }
        cols
    }
}

impl Stage for Unpivot {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let schema = &inputs[0];
        let errors: Vec<PlanError> = self
            .needed()
            .iter()
            .filter_map(|c| require_column(schema, c, &[DataType::Float64], Some("columns")).err())
            .collect();
        PlanError::collect(errors)?;
        Ok(StagePlan::new(vec![self.schema(schema)])
            .needs(vec![Needs::Columns {
                columns: self.needed(),
                passthrough: false,
            }])
            .whole_series())
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = &inputs[0];
        let rows = input.num_rows();
        let total = rows * self.p.columns.len();
        let keep: Vec<Vec<f64>> = self
            .p
            .keep
            .iter()
            .map(|k| input.f64_values(k))
            .collect::<Result<_, _>>()?;
        let mut out_keep: Vec<Vec<f64>> = vec![Vec::with_capacity(total); keep.len()];
        let mut names = Vec::with_capacity(total);
        let (mut value, mut lower, mut upper) = (Vec::with_capacity(total), Vec::new(), Vec::new());
        for c in &self.p.columns {
            let v = input.f64_values(c)?;
            for (o, k) in out_keep.iter_mut().zip(&keep) {
                o.extend_from_slice(k);
            }
            names.extend(std::iter::repeat_n(c.as_str(), rows));
            if let Some(s) = self.std_column(c) {
                let s = input.f64_values(&s)?;
                lower.extend(v.iter().zip(&s).map(|(v, s)| v - s));
                upper.extend(v.iter().zip(&s).map(|(v, s)| v + s));
            }
            value.extend(v);
        }
        let col = |v: Vec<f64>| -> ArrayRef { Arc::new(Float64Array::from(v)) };
        let mut arrays: Vec<ArrayRef> = out_keep.into_iter().map(col).collect();
        arrays.push(Arc::new(StringArray::from(names)));
        arrays.push(col(value));
        if self.p.std_suffix.is_some() {
            arrays.push(col(lower));
            arrays.push(col(upper));
        }
        Ok(vec![Table::from_columns(
            self.schema(input.schema()),
            &arrays,
            ctx.batch_rows,
        )?])
    }
}

#[cfg(test)]
mod tests {
    use arrow::array::AsArray;

    use super::*;
    use crate::signal::test_stage::run_stage;

    fn wide() -> Table {
        let schema = Arc::new(Schema::new(vec![
            field("time", DataType::Float64, Some("s")),
            Field::new("a", DataType::Float64, false),
            Field::new("a_std", DataType::Float64, false),
            Field::new("b", DataType::Float64, false),
            Field::new("b_std", DataType::Float64, false),
        ]));
        let c = |v: &[f64]| Arc::new(Float64Array::from(v.to_vec())) as ArrayRef;
        Table::from_columns(
            schema,
            &[
                c(&[0.0, 1.0, 2.0]),
                c(&[1.0, 2.0, 3.0]),
                c(&[0.1, 0.2, 0.3]),
                c(&[10.0, 20.0, 30.0]),
                c(&[1.0, 1.0, 1.0]),
            ],
            2,
        )
        .unwrap()
    }

    #[test]
    fn columns_become_blocks_of_rows_with_their_band() {
        let (out, _) = run_stage(
            &factory(),
            "columns = [\"b\", \"a\"]\nstd_suffix = \"_std\"\nname = \"state\"",
            &[wide()],
        )
        .unwrap();
        let t = &out[0];
        assert_eq!(t.num_rows(), 6);
        assert_eq!(
            t.f64_values("time").unwrap(),
            [0.0, 1.0, 2.0, 0.0, 1.0, 2.0]
        );
        let names = t.column("state").unwrap();
        let names: Vec<&str> = names.as_string::<i32>().iter().flatten().collect();
        assert_eq!(names, ["b", "b", "b", "a", "a", "a"]);
        assert_eq!(
            t.f64_values("value").unwrap(),
            [10.0, 20.0, 30.0, 1.0, 2.0, 3.0]
        );
        let lower = t.f64_values("lower").unwrap();
        let upper = t.f64_values("upper").unwrap();
        assert!((lower[4] - 1.8).abs() < 1e-12 && (upper[4] - 2.2).abs() < 1e-12);
        assert_eq!(
            unit_of(t.schema().field_with_name("time").unwrap()),
            Some("s")
        );
    }

    #[test]
    fn missing_columns_and_clashing_names_are_named() {
        let e = run_stage(
            &factory(),
            "columns = [\"a\", \"c\"]\nstd_suffix = \"_sd\"",
            &[wide()],
        )
        .unwrap_err();
        assert!(e.contains("`c`") && e.contains("`a_sd`"), "{e}");
        let e = run_stage(&factory(), "columns = [\"a\"]\nname = \"time\"", &[wide()]).unwrap_err();
        assert!(e.contains("`time` would name two output columns"), "{e}");
    }
}
