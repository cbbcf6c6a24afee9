//! `velocity_errors`: the horizontal velocity errors of navigation runs side by side, one row
//! per run (the paper's Fig. 7 comparison of calibrations: methods.md 10.1). On a fixed base
//! every velocity is an error, so the figures are plain statistics of `v_e` and `v_n`: RMS
//! over the run, the largest horizontal speed and when it happened.

use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, StringArray};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sagnac_engine::schema::{field, require_column};
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use crate::columns::unit_in;
use crate::units::Kind;

/// Runs a stage compares at most.
const MAX_RUNS: usize = 8;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VelocityErrorsParams {
    pub labels: Vec<String>,
    #[serde(default = "default_label_column")]
    pub label_column: String,
    #[serde(default = "default_time")]
    pub time: String,
    #[serde(default = "default_east")]
    pub east: String,
    #[serde(default = "default_north")]
    pub north: String,
}

fn default_label_column() -> String {
    "run".into()
}
fn default_time() -> String {
    "time".into()
}
fn default_east() -> String {
    "v_e".into()
}
fn default_north() -> String {
    "v_n".into()
}

pub fn factory() -> TypedFactory<VelocityErrorsParams> {
    let mut inputs = vec![
        PortDoc::new(
            "run1",
            "a navigation output (`strapdown`): time and the East and North velocities",
        ),
        PortDoc::new("run2", "another run to compare"),
    ];
    for k in 3..=MAX_RUNS {
        inputs.push(PortDoc::new(&format!("run{k}"), "optional, another run"));
    }
    let doc = StageDoc {
        kind: "velocity_errors".into(),
        summary: "Horizontal velocity errors of navigation runs on a fixed base side by side (methods.md 10.1, the paper's Fig. 7), one row per input: RMS of v_e, v_n and of the horizontal speed over the run, the largest horizontal speed and its time.".into(),
        params: vec![
            ParamDoc::required("labels", "[string]", "one label per input, in order (e.g. [\"dithered\", \"rate_biased\"])"),
            ParamDoc::optional("label_column", "string", "\"run\"", "name of the output's label column"),
            ParamDoc::optional("time", "string", "\"time\"", "the time column of the inputs"),
            ParamDoc::optional("east", "string", "\"v_e\"", "the East velocity column (any velocity unit)"),
            ParamDoc::optional("north", "string", "\"v_n\"", "the North velocity column"),
        ],
        inputs,
        optional_inputs: MAX_RUNS - 2,
        outputs: vec![PortDoc::new("main", "one row per input: the label, `rms_v_e`, `rms_v_n`, `rms_v_horizontal`, `max_v_horizontal` (m/s), `time_of_max`, `duration` (s)")],
        example: "[stages.errors]\ntype = \"velocity_errors\"\ninputs = [\"nav_dithered\", \"nav_rate_biased\"]\nparams = { labels = [\"dithered\", \"rate_biased\"], label_column = \"calibration\" }\n".into(),
    };
    TypedFactory::new(doc, |p: VelocityErrorsParams, _ctx: &CreateCtx| {
        let mut errors = Vec::new();
        if p.labels.len() < 2 || p.labels.len() > MAX_RUNS {
            errors.push(ParamError::new(
                "labels",
                format!("needs 2 to {MAX_RUNS} labels, one per input"),
            ));
        }
        let mut seen = std::collections::BTreeSet::new();
        for l in &p.labels {
            if !seen.insert(l) {
                errors.push(ParamError::new("labels", format!("`{l}` is given twice")));
            }
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(VelocityErrors { p }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct VelocityErrors {
    p: VelocityErrorsParams,
}

impl VelocityErrors {
    fn schema(&self) -> SchemaRef {
        let f = |n: &str, u: &str| field(n, DataType::Float64, Some(u));
        Arc::new(Schema::new(vec![
            Field::new(&self.p.label_column, DataType::Utf8, false),
            f("rms_v_e", "m/s"),
            f("rms_v_n", "m/s"),
            f("rms_v_horizontal", "m/s"),
            f("max_v_horizontal", "m/s"),
            f("time_of_max", "s"),
            f("duration", "s"),
        ]))
    }

    /// Per input: the factors of the East and North columns to m/s.
    fn check(&self, inputs: &[SchemaRef]) -> Result<Vec<[f64; 2]>, PlanError> {
        let mut errors = Vec::new();
        if inputs.len() != self.p.labels.len() {
            errors.push(
                PlanError::invalid(format!(
                    "{} inputs but {} labels: give one label per input",
                    inputs.len(),
                    self.p.labels.len()
                ))
                .at_param(Some("labels")),
            );
        }
        let mut factors = Vec::new();
        for (k, s) in inputs.iter().enumerate() {
            let mut f = [f64::NAN; 2];
            for (i, (c, param)) in [(&self.p.east, "east"), (&self.p.north, "north")]
                .into_iter()
                .enumerate()
            {
                match require_column(s, c, &[DataType::Float64], Some(param)) {
                    Ok(field) => match unit_in(field, &[Kind::Velocity], param) {
                        Ok(u) => f[i] = u.si,
                        Err(e) => errors.push(e),
                    },
                    Err(e) => errors.push(PlanError::invalid(format!("input {}: {e}", k + 1))),
                }
            }
            if let Err(e) = require_column(s, &self.p.time, &[DataType::Float64], Some("time")) {
                errors.push(PlanError::invalid(format!("input {}: {e}", k + 1)));
            }
            factors.push(f);
        }
        PlanError::collect(errors)?;
        Ok(factors)
    }
}

/// RMS of East, North and horizontal speed, the largest horizontal speed and its index.
pub fn velocity_statistics(east: &[f64], north: &[f64]) -> ([f64; 4], usize) {
    let n = east.len().max(1) as f64;
    let (mut se, mut sn, mut max, mut at) = (0.0, 0.0, 0.0_f64, 0);
    for (k, (e, v)) in east.iter().zip(north).enumerate() {
        se += e * e;
        sn += v * v;
        let h = e.hypot(*v);
        if h > max {
            (max, at) = (h, k);
        }
    }
    (
        [
            (se / n).sqrt(),
            (sn / n).sqrt(),
            ((se + sn) / n).sqrt(),
            max,
        ],
        at,
    )
}

impl Stage for VelocityErrors {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        self.check(inputs)?;
        let cols = vec![
            self.p.time.clone(),
            self.p.east.clone(),
            self.p.north.clone(),
        ];
        Ok(StagePlan::new(vec![self.schema()]).needs(
            inputs
                .iter()
                .map(|_| Needs::Columns {
                    columns: cols.clone(),
                    passthrough: false,
                })
                .collect(),
        ))
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let schemas: Vec<SchemaRef> = inputs.iter().map(|t| t.schema().clone()).collect();
        let factors = self
            .check(&schemas)
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let mut cols: [Vec<f64>; 6] = Default::default();
        for (k, (t, f)) in inputs.iter().zip(&factors).enumerate() {
            let label = &self.p.labels[k];
            let time = t.f64_values(&self.p.time)?;
            let east: Vec<f64> = t
                .f64_values(&self.p.east)?
                .iter()
                .map(|x| x * f[0])
                .collect();
            let north: Vec<f64> = t
                .f64_values(&self.p.north)?
                .iter()
                .map(|x| x * f[1])
                .collect();
            if time.is_empty() {
                return Err(StageError::data(format!("run `{label}` has no rows")));
            }
            if let Some(r) = east.iter().chain(&north).position(|x| !x.is_finite()) {
                return Err(StageError::data(format!(
                    "run `{label}`: a velocity is not finite at row {}",
                    r % time.len()
                )));
            }
            let (s, at) = velocity_statistics(&east, &north);
            for (c, v) in cols.iter_mut().zip([
                s[0],
                s[1],
                s[2],
                s[3],
                time[at],
                time[time.len() - 1] - time[0],
            ]) {
                c.push(v);
            }
        }
        let mut arrays: Vec<ArrayRef> = vec![Arc::new(StringArray::from(self.p.labels.clone()))];
        arrays.extend(
            cols.into_iter()
                .map(|c| Arc::new(Float64Array::from(c)) as ArrayRef),
        );
        Ok(vec![Table::from_columns(
            self.schema(),
            &arrays,
            ctx.batch_rows,
        )?])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::signal::test_stage::run_stage;

    fn run_table(time: &[f64], e: &[f64], n: &[f64]) -> Table {
        let fields = vec![
            field("time", DataType::Float64, Some("s")),
            field("v_e", DataType::Float64, Some("m/s")),
            field("v_n", DataType::Float64, Some("mm/s")),
        ];
        let cols: Vec<ArrayRef> = [time, e, n]
            .iter()
            .map(|c| Arc::new(Float64Array::from(c.to_vec())) as ArrayRef)
            .collect();
        Table::from_columns(Arc::new(Schema::new(fields)), &cols, 64).unwrap()
    }

    #[test]
    fn statistics_are_the_plain_formulas() {
        // East 3, North 4 mm/s (given in mm/s) -> horizontal 5; the second run half of it
        // with a peak.
        let time: Vec<f64> = (0..100).map(f64::from).collect();
        let a = run_table(&time, &[3.0; 100], &[4000.0; 100]);
        let mut e = vec![1.5; 100];
        e[37] = 10.0;
        let b = run_table(&time, &e, &[2000.0; 100]);
        let (out, _) = run_stage(
            &factory(),
            "labels = [\"dithered\", \"rate_biased\"]\nlabel_column = \"calibration\"",
            &[a, b],
        )
        .unwrap();
        let t = &out[0];
        let get = |c: &str| t.f64_values(c).unwrap();
        assert!((get("rms_v_e")[0] - 3.0).abs() < 1e-12);
        assert!((get("rms_v_n")[0] - 4.0).abs() < 1e-12);
        assert!((get("rms_v_horizontal")[0] - 5.0).abs() < 1e-12);
        assert!((get("max_v_horizontal")[0] - 5.0).abs() < 1e-12);
        let want_rms_e = ((99.0 * 2.25 + 100.0) / 100.0_f64).sqrt();
        assert!((get("rms_v_e")[1] - want_rms_e).abs() < 1e-12);
        assert!((get("max_v_horizontal")[1] - 10.0_f64.hypot(2.0)).abs() < 1e-12);
        assert_eq!(get("time_of_max")[1], 37.0);
        assert_eq!(get("duration"), vec![99.0, 99.0]);
        assert!(t.schema().field_with_name("calibration").is_ok());
    }

    #[test]
    fn bad_inputs_are_named() {
        let time = [0.0, 1.0];
        let a = run_table(&time, &[0.0; 2], &[0.0; 2]);
        let e = run_stage(
            &factory(),
            "labels = [\"a\", \"b\", \"c\"]",
            &[a.clone(), a.clone()],
        )
        .unwrap_err();
        assert!(e.contains("2 inputs but 3 labels"), "{e}");
        let e = run_stage(
            &factory(),
            "labels = [\"a\", \"a\"]",
            &[a.clone(), a.clone()],
        )
        .unwrap_err();
        assert!(e.contains("given twice"), "{e}");
        let e = run_stage(
            &factory(),
            "labels = [\"a\", \"b\"]\neast = \"v_x\"",
            &[a.clone(), a],
        )
        .unwrap_err();
        assert!(e.contains("v_x"), "{e}");
    }
}
