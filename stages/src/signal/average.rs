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
use crate::kernels::block_mean::{Blocks, block_layout, block_means_chunked, grid_index};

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
            "`time` (end of each block) and the block means as Float64, same units; sample rate 1/period. A block that a gap left without any row is a row with NaN means (missing), with a warning naming the times",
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
        let time_chunks = input.f64_chunks(&self.params.time)?;
        let time: Vec<&[f64]> = time_chunks.iter().map(|a| a.values().as_ref()).collect();
        let Some(&t0) = time.iter().find_map(|c| c.first()) else {
            return Err(StageError::data("the input has no rows"));
        };
        // Sample index on the nominal grid; a row more than a quarter sample off the grid
        // means the time column is not regular, which block means cannot honour.
        let index = grid_index(&time, t0, l.fs).map_err(|e| StageError::data(e.message(l.fs)))?;
        let blocks = block_layout(&index, l.block_len);
        if blocks.ranges.is_empty() {
            return Err(StageError::data(format!(
                "{} rows are less than one {} s block",
                index.len(),
                self.params.period_s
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
        // A gap longer than the period empties whole blocks. They stay in the output, so its
        // rows remain a regular series, with NaN means: `allan` then uses only the
        // differences clear of them (the gap-robust estimator), and no value is invented.
        let n_blocks = blocks.grid_blocks;
        let block_end = |k: usize| t0 + ((k + 1) * l.block_len - 1) as f64 / l.fs;
        if blocks.empty_blocks > 0 {
            ctx.warn(empty_blocks_warning(
                &blocks,
                self.params.period_s,
                t0,
                l.fs,
            ));
        }
        let block_time: Vec<f64> = (0..n_blocks).map(block_end).collect();
        let mut columns: Vec<ArrayRef> = vec![f64_array(block_time)];
        let means: Vec<Result<ArrayRef, StageError>> = l
            .columns
            .par_iter()
            .map(|c| {
                let chunks = input.f64_chunks(c)?;
                let slices: Vec<&[f64]> = chunks.iter().map(|a| a.values().as_ref()).collect();
                let mut means = Vec::new();
                block_means_chunked(&slices, &blocks, &mut means);
                if means.len() == n_blocks {
                    return Ok(f64_array(means));
                }
                let mut out = vec![f64::NAN; n_blocks];
                for (&k, m) in blocks.block.iter().zip(means) {
                    out[k] = m;
                }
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

/// How many blocks are empty and where: the first few runs of them with their times.
fn empty_blocks_warning(blocks: &Blocks, period: f64, t0: f64, fs: f64) -> String {
    const SHOWN: usize = 5;
    let len = blocks.block_len;
    let first = |k: usize| t0 + (k * len) as f64 / fs;
    let last = |k: usize| t0 + ((k + 1) * len - 1) as f64 / fs;
    let mut runs = Vec::new();
    let mut expected = 0;
    for &k in blocks
        .block
        .iter()
        .chain(std::iter::once(&blocks.grid_blocks))
    {
        if k > expected {
            runs.push((expected, k));
        }
        expected = k + 1;
    }
    let listed: Vec<String> = runs
        .iter()
        .take(SHOWN)
        .map(|&(a, b)| format!("{:.3}-{:.3} s ({} blocks)", first(a), last(b - 1), b - a))
        .collect();
    let more = if runs.len() > SHOWN {
        format!(", and {} more", runs.len() - SHOWN)
    } else {
        String::new()
    };
    format!(
        "{} blocks of {period} s have no sample at all (gaps longer than the period): they are kept as missing (NaN), at {}{more}",
        blocks.empty_blocks,
        listed.join(", ")
    )
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;
    use std::sync::Arc;

    use arrow::datatypes::Schema;

    use super::*;
    use crate::signal::test_stage::run_stage;

    /// `time, g` at `fs` Hz in batches of `batch_rows`.
    fn table(time: &[f64], g: &[f64], fs: f64, batch_rows: usize) -> Table {
        let schema = Arc::new(Schema::new_with_metadata(
            vec![
                field("time", DataType::Float64, Some("s")),
                field("g", DataType::Float64, Some("deg/h")),
            ],
            HashMap::from([(SAMPLE_RATE_KEY.to_owned(), fs.to_string())]),
        ));
        let cols = [f64_array(time.to_vec()), f64_array(g.to_vec())];
        Table::from_columns(schema, &cols, batch_rows).unwrap()
    }

    fn column(t: &Table, name: &str) -> Vec<f64> {
        t.f64_values(name).unwrap()
    }

    #[test]
    fn block_means_with_lost_rows_and_batches_that_cut_blocks_match_a_plain_loop() {
        let fs = 10.0;
        // Samples 0..1000 on the grid, with rows 13, 14 and 500 lost and 5 % timing jitter.
        let samples: Vec<u32> = (0..1000).filter(|&i| ![13, 14, 500].contains(&i)).collect();
        let time: Vec<f64> = samples
            .iter()
            .map(|&i| 2.0 + (f64::from(i) + 0.05 * (f64::from(i) * 0.9).sin()) / fs)
            .collect();
        let g: Vec<f64> = samples
            .iter()
            .map(|&i| 100.0 + (f64::from(i) * 0.37).cos())
            .collect();
        // Oracle: block of sample i is i / 30 (3 s at 10 Hz); 33 complete blocks.
        let mut want = vec![Vec::new(); 33];
        for (&i, &v) in samples.iter().zip(&g) {
            if let Some(b) = want.get_mut((i / 30) as usize) {
                b.push(v);
            }
        }
        for batch_rows in [7, 30, 4096] {
            let (out, warnings) = run_stage(
                &factory(),
                "period_s = 3.0",
                &[table(&time, &g, fs, batch_rows)],
            )
            .unwrap();
            let means = column(&out[0], "g");
            assert_eq!(means.len(), 33);
            for (k, (m, members)) in means.iter().zip(&want).enumerate() {
                let oracle = members.iter().sum::<f64>() / members.len() as f64;
                assert!(
                    (m - oracle).abs() <= 1e-12 * oracle.abs(),
                    "{k}: {m} {oracle}"
                );
            }
            let times = column(&out[0], "time");
            assert_eq!(times[0], 2.0 + 29.0 / fs);
            assert_eq!(
                warnings,
                vec![
                    "s: dropped 10 rows after the last complete 3 s block",
                    "s: 2 blocks are short of samples (rows lost in the input); their means use the rows present",
                ]
            );
        }
    }

    /// A gap of 2.5 s at 10 Hz with 1-s blocks: the two blocks it empties are NaN rows, the
    /// block on either side uses the rows present, the time column stays regular, and the
    /// warning names the empty stretch.
    #[test]
    fn blocks_a_gap_empties_are_missing_rows_named_in_the_warning() {
        let fs = 10.0;
        let samples: Vec<u32> = (0..60).filter(|&i| !(18..43).contains(&i)).collect();
        let time: Vec<f64> = samples.iter().map(|&i| f64::from(i) / fs).collect();
        let g: Vec<f64> = samples.iter().map(|&i| f64::from(i)).collect();
        let (out, warnings) =
            run_stage(&factory(), "period_s = 1.0", &[table(&time, &g, fs, 7)]).unwrap();
        let means = column(&out[0], "g");
        assert_eq!(means.len(), 6);
        assert_eq!(means[0], 4.5);
        assert_eq!(means[1], 13.5); // samples 10..18
        assert!(means[2].is_nan() && means[3].is_nan());
        assert_eq!(means[4], 46.0); // samples 43..50
        assert_eq!(means[5], 54.5);
        let times = column(&out[0], "time");
        for (k, t) in times.iter().enumerate() {
            assert!((t - (k as f64 + 0.9)).abs() < 1e-12, "{times:?}");
        }
        assert!(
            warnings.iter().any(|w| w.contains(
                "2 blocks of 1 s have no sample at all (gaps longer than the period): they are kept as missing (NaN), at 2.000-3.900 s (2 blocks)"
            )),
            "{warnings:?}"
        );
    }

    #[test]
    fn a_row_off_the_grid_or_out_of_order_is_named() {
        let fs = 10.0;
        let mut time: Vec<f64> = (0..100).map(|i| f64::from(i) / fs).collect();
        let g = vec![1.0; time.len()];
        time[41] += 0.4 / fs;
        let err = run_stage(&factory(), "period_s = 1.0", &[table(&time, &g, fs, 16)]).unwrap_err();
        assert!(
            err.contains("row 41 (time 4.14 s) is off the 10 Hz sample grid"),
            "{err}"
        );
        time[41] = time[40];
        time[60] = f64::NAN;
        let err = run_stage(&factory(), "period_s = 1.0", &[table(&time, &g, fs, 16)]).unwrap_err();
        assert!(err.contains("time does not increase at row 41"), "{err}");
        let none = table(&[], &[], fs, 16);
        let err = run_stage(&factory(), "period_s = 1.0", &[none]).unwrap_err();
        assert!(err.contains("no rows"), "{err}");
    }
}
