//! `average`: non-overlapping block means over a fixed duration (e.g. 1 s) on the sample grid.

use arrow::array::ArrayRef;
use arrow::datatypes::{DataType, Field, SchemaRef};
use rayon::prelude::*;
use sagnac_engine::schema::{
    SAMPLE_RATE_KEY, field, require_column, sample_rate, unit_of, with_fields,
};
use sagnac_engine::table::f64_array;
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use crate::columns::numeric_columns;
use crate::kernels::block_mean::{block_layout, block_means};
use crate::kernels::rounding;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AverageParams {
    pub period_s: f64,
    #[serde(default)]
    pub columns: Option<Vec<String>>,
    #[serde(default = "default_time")]
    pub time: String,
}

fn default_time() -> String {
    "time".into()
}

pub fn factory() -> TypedFactory<AverageParams> {
    let doc = StageDoc {
        kind: "average".into(),
        summary: "Non-overlapping block means over a duration; the incomplete last block is dropped and counted.".into(),
        params: vec![
            ParamDoc::required("period_s", "float", "block duration; a whole number of samples").unit("s"),
            ParamDoc::optional("columns", "[string]", "every numeric column but `time`", "columns to average"),
            ParamDoc::optional("time", "string", "\"time\"", "the time column"),
        ],
        inputs: vec![PortDoc::new("in", "a regularly sampled table (gaps allowed: lost rows shorten their block)")],
        optional_inputs: 0,
        outputs: vec![PortDoc::new(
            "main",
            "`time` (end of each block) and the block means as Float64, same units; sample rate 1/period",
        )],
        example: "[stages.avg]\ntype = \"average\"\ninputs = [\"rate\"]\nparams = { period_s = 1.0, columns = [\"gyro_x\", \"gyro_y\", \"gyro_z\"] }\n".into(),
    };
    TypedFactory::new(doc, |p: AverageParams, _ctx: &CreateCtx| {
        if !(p.period_s.is_finite() && p.period_s > 0.0) {
            return Err(vec![ParamError::new(
                "period_s",
                "must be a positive number of seconds",
            )]);
        }
        Ok(Box::new(Average { params: p }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct Average {
    params: AverageParams,
}

struct Layout {
    columns: Vec<String>,
    fs: f64,
    block_len: usize,
}

impl Average {
    fn layout(&self, schema: &SchemaRef) -> Result<Layout, PlanError> {
        let mut errors = Vec::new();
        if let Err(e) = require_column(
            schema,
            &self.params.time,
            &[DataType::Float64],
            Some("time"),
        ) {
            errors.push(e);
        }
        let columns: Vec<String> = match &self.params.columns {
            Some(c) => {
                if let Err(e) = numeric_columns(schema, c, "columns") {
                    errors.push(e);
                }
                c.clone()
            }
            None => schema
                .fields()
                .iter()
                .filter(|f| {
                    f.name() != &self.params.time
                        && sagnac_engine::schema::NUMERIC.contains(f.data_type())
                })
                .map(|f| f.name().clone())
                .collect(),
        };
        let fs = sample_rate(schema);
        if fs.is_none() {
            errors.push(PlanError::invalid(
                "the input has no sample rate (schema metadata `sample_rate_hz`); give it in `read`",
            ));
        }
        PlanError::collect(errors)?;
        let fs = fs.expect("checked");
        let samples = self.params.period_s * fs;
        let block_len = samples.round();
        if block_len < 1.0 || (samples - block_len).abs() > 1e-6 * samples.max(1.0) {
            return Err(PlanError::invalid(format!(
                "{} s at {fs} Hz is {samples} samples; the period must be a whole number of samples",
                self.params.period_s
            ))
            .at_param(Some("period_s")));
        }
        Ok(Layout {
            columns,
            fs,
            block_len: block_len as usize,
        })
    }
}

impl Stage for Average {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let schema = &inputs[0];
        let l = self.layout(schema)?;
        let mut fields: Vec<Field> = vec![field(&self.params.time, DataType::Float64, Some("s"))];
        for c in &l.columns {
            let f = schema.field_with_name(c).expect("checked");
            fields.push(field(c, DataType::Float64, unit_of(f)));
        }
        let out = with_fields(schema, fields);
        let out = sagnac_engine::schema::with_metadata(
            &out,
            SAMPLE_RATE_KEY,
            &sagnac_engine::schema::format_rate(1.0 / self.params.period_s),
        );
        let mut needs = l.columns.clone();
        needs.push(self.params.time.clone());
        Ok(StagePlan::new(vec![out])
            .needs(vec![Needs::Columns {
                columns: needs,
                passthrough: false,
            }])
            .whole_series())
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = &inputs[0];
        let l = self
            .layout(input.schema())
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let out_schema = self
            .plan(&[input.schema().clone()])
            .map_err(|e| StageError::Internal(e.to_string()))?
            .outputs
            .remove(0);
        let time = input.f64_values(&self.params.time)?;
        let Some(&t0) = time.first() else {
            return Err(StageError::data("the input has no rows"));
        };
        // Sample index on the nominal grid; a row more than a quarter sample off the grid
        // means the time column is not regular, which block means cannot honour.
        let mut index = Vec::with_capacity(time.len());
        let mut prev: Option<u64> = None;
        for (row, &t) in time.iter().enumerate() {
            let x = (t - t0) * l.fs;
            let k = rounding::nearest(x);
            if !x.is_finite() || (x - k).abs() > 0.25 || k < 0.0 {
                return Err(StageError::data(format!(
                    "row {row} (time {t} s) is off the {} Hz sample grid",
                    l.fs
                )));
            }
            let k = k as u64;
            if prev.is_some_and(|p| k <= p) {
                return Err(StageError::data(format!(
                    "time does not increase at row {row} (time {t} s)"
                )));
            }
            prev = Some(k);
            index.push(k);
        }
        let blocks = block_layout(&index, l.block_len);
        if blocks.ranges.is_empty() {
            return Err(StageError::data(format!(
                "{} rows are less than one {} s block",
                time.len(),
                self.params.period_s
            )));
        }
        if blocks.empty_blocks > 0 {
            return Err(StageError::data(format!(
                "{} blocks of {} s have no sample at all (a gap longer than the period); the averaged series would not be regular",
                blocks.empty_blocks, self.params.period_s
            )));
        }
        if blocks.dropped_rows > 0 {
            ctx.warn(format!(
                "dropped {} rows after the last complete {} s block",
                blocks.dropped_rows, self.params.period_s
            ));
        }
        if blocks.short_blocks > 0 {
            ctx.warn(format!(
                "{} blocks are short of samples (rows lost in the input); their means use the rows present",
                blocks.short_blocks
            ));
        }
        let n_blocks = blocks.ranges.len();
        let block_time: Vec<f64> = (0..n_blocks)
            .map(|k| t0 + ((k + 1) * l.block_len - 1) as f64 / l.fs)
            .collect();
        let mut columns: Vec<ArrayRef> = vec![f64_array(block_time)];
        let means: Vec<Result<ArrayRef, StageError>> = l
            .columns
            .par_iter()
            .map(|c| {
                let v = input.f64_values(c)?;
                let mut out = Vec::new();
                block_means(&v, &blocks, &mut out);
                Ok(f64_array(out))
            })
            .collect();
        for m in means {
            columns.push(m?);
        }
        Ok(vec![Table::from_columns(
            out_schema,
            &columns,
            ctx.batch_rows,
        )?])
    }
}
