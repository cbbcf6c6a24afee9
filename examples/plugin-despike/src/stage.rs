//! `despike`: the Arrow side of the Hampel kernel, as a sagnac stage.

use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, RecordBatch, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sagnac_engine::schema::{NUMERIC, field, require_column, unit_of};
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use crate::hampel::{Rule, despike};

/// Parameters of `despike`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DespikeParams {
    /// The rate columns to clean.
    pub columns: Vec<String>,
    #[serde(default = "default_half_window")]
    pub half_window: usize,
    #[serde(default = "default_threshold")]
    pub threshold: f64,
    #[serde(default)]
    pub min_jump: f64,
    #[serde(default = "default_time")]
    pub time: String,
}

fn default_half_window() -> usize {
    5
}

/// 6 robust sigmas: on 3.6 M Gaussian samples (5 h at 200 Hz) about 0.007 clean samples are
/// expected above it, where 3 sigmas would flag ~10 000.
fn default_threshold() -> f64 {
    6.0
}

fn default_time() -> String {
    "time".into()
}

/// The `despike` stage type.
pub fn factory() -> TypedFactory<DespikeParams> {
    let doc = StageDoc {
        kind: "despike".into(),
        summary: "Replaces single-sample spikes (serial-link glitches) by the local median (Hampel rule); reports each one.".into(),
        params: vec![
            ParamDoc::required("columns", "[string]", "rate columns to clean (numeric; become Float64, same unit)"),
            ParamDoc::optional("half_window", "integer", "5", "samples on each side of the window centre (window 2h+1)"),
            ParamDoc::optional("threshold", "float", "6.0", "outlier threshold in robust standard deviations (series-wide MAD of the residual from the local median, at least the series' resolution)"),
            ParamDoc::optional("min_jump", "float", "0.0", "an outlier must also differ from its local median by more than this, in the column's unit"),
            ParamDoc::optional("time", "string", "\"time\"", "the time column (reported for each spike)"),
        ],
        inputs: vec![PortDoc::new("in", "a table with a time column and the rate columns")],
        optional_inputs: 0,
        outputs: vec![
            PortDoc::new("main", "the input with the chosen columns despiked; other columns unchanged (same buffers)"),
            PortDoc::new("events", "one row per replaced sample: `column`, `row`, `time` [s], `value`, `replacement`"),
        ],
        example: "[stages.clean]\ntype = \"despike\"\ninputs = [\"rate\"]\nparams = { columns = [\"gyro_x\", \"gyro_y\", \"gyro_z\"] }\n".into(),
    };
    TypedFactory::new(doc, |p: DespikeParams, _: &CreateCtx| {
        let mut errors = Vec::new();
        if p.columns.is_empty() {
            errors.push(ParamError::new("columns", "name at least one column"));
        }
        if p.half_window == 0 {
            errors.push(ParamError::new("half_window", "must be at least 1"));
        }
        if !(p.threshold.is_finite() && p.threshold > 0.0) {
            errors.push(ParamError::new("threshold", "must be a positive number"));
        }
        if !(p.min_jump.is_finite() && p.min_jump >= 0.0) {
            errors.push(ParamError::new("min_jump", "must be a number >= 0"));
        }
        if errors.is_empty() {
            Ok(Box::new(Despike { params: p }) as Box<dyn Stage>)
        } else {
            Err(errors)
        }
    })
}

#[derive(Debug)]
struct Despike {
    params: DespikeParams,
}

impl Despike {
    fn rule(&self) -> Rule {
        Rule {
            half_window: self.params.half_window,
            threshold: self.params.threshold,
            min_jump: self.params.min_jump,
        }
    }

    /// The events table's schema; `value` and `replacement` carry a unit when every cleaned
    /// column has the same one.
    fn events_schema(&self, input: &Schema) -> SchemaRef {
        let units: Vec<Option<&str>> = self
            .params
            .columns
            .iter()
            .map(|c| input.field_with_name(c).ok().and_then(|f| unit_of(f)))
            .collect();
        let unit = units
            .first()
            .copied()
            .flatten()
            .filter(|u| units.iter().all(|x| *x == Some(*u)));
        Arc::new(Schema::new(vec![
            field("column", DataType::Utf8, None),
            field("row", DataType::UInt64, None),
            field("time", DataType::Float64, Some("s")),
            field("value", DataType::Float64, unit),
            field("replacement", DataType::Float64, unit),
        ]))
    }
}

impl Stage for Despike {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let schema = &inputs[0];
        let mut errors = Vec::new();
        if let Err(e) = require_column(
            schema,
            &self.params.time,
            &[DataType::Float64],
            Some("time"),
        ) {
            errors.push(e);
        }
        for (i, c) in self.params.columns.iter().enumerate() {
            if let Err(e) = require_column(schema, c, NUMERIC, Some(&format!("columns[{i}]"))) {
                errors.push(e);
            }
        }
        PlanError::collect(errors)?;
        let fields: Vec<Field> = schema
            .fields()
            .iter()
            .map(|f| {
                if self.params.columns.contains(f.name()) {
                    field(f.name(), DataType::Float64, unit_of(f))
                } else {
                    f.as_ref().clone()
                }
            })
            .collect();
        let main = sagnac_engine::schema::with_fields(schema, fields);
        let mut needs = self.params.columns.clone();
        needs.push(self.params.time.clone());
        Ok(StagePlan::new(vec![main, self.events_schema(schema)])
            .needs(vec![Needs::Columns {
                columns: needs,
                passthrough: true,
            }])
            .whole_series())
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = &inputs[0];
        let mut plan = self
            .plan(std::slice::from_ref(input.schema()))
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let events_schema = plan.outputs.pop().expect("two ports");
        let main_schema = plan.outputs.pop().expect("two ports");
        let time = input.f64_values(&self.params.time)?;
        let rule = self.rule();

        let mut cleaned: Vec<(usize, ArrayRef)> = Vec::new();
        let (mut ev_col, mut ev_row, mut ev_time, mut ev_value, mut ev_repl) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for c in &self.params.columns {
            let mut x = input.f64_values(c)?;
            let report = despike(&mut x, &rule);
            if !report.spikes.is_empty() {
                ctx.warn(format!(
                    "replaced {} spikes in `{c}` (more than {} x {} off the local median)",
                    report.spikes.len(),
                    self.params.threshold,
                    report.sigma
                ));
            }
            if report.runs_kept > 0 {
                ctx.warn(format!(
                    "left {} runs of consecutive outliers in `{c}` unchanged (not single-sample spikes)",
                    report.runs_kept
                ));
            }
            for s in &report.spikes {
                ev_col.push(c.clone());
                ev_row.push(s.index as u64);
                ev_time.push(time[s.index]);
                ev_value.push(s.value);
                ev_repl.push(s.replacement);
            }
            let index = input.schema().index_of(c)?;
            cleaned.push((index, Arc::new(Float64Array::from(x)) as ArrayRef));
        }

        // Batches aligned with the input's: cleaned columns are sliced (no copy), the others are
        // the input's own arrays.
        let mut batches = Vec::with_capacity(input.batches().len());
        let mut offset = 0;
        for b in input.batches() {
            let mut columns: Vec<ArrayRef> = b.columns().to_vec();
            for (index, array) in &cleaned {
                columns[*index] = array.slice(offset, b.num_rows());
            }
            offset += b.num_rows();
            batches.push(RecordBatch::try_new(main_schema.clone(), columns)?);
        }
        let main = Table::new(main_schema, batches)?;
        let events: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(ev_col)),
            Arc::new(UInt64Array::from(ev_row)),
            Arc::new(Float64Array::from(ev_time)),
            Arc::new(Float64Array::from(ev_value)),
            Arc::new(Float64Array::from(ev_repl)),
        ];
        let events = Table::from_columns(events_schema, &events, ctx.batch_rows)?;
        Ok(vec![main, events])
    }
}
