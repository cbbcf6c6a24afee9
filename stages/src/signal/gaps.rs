//! `gaps`: the lost rows of a regularly sampled table, counted and timed, and for counter
//! columns the quantisation step each gap leaves (methods.md 12.7), for `allan_fit`.

use std::sync::Arc;

use arrow::array::{ArrayRef, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use rayon::prelude::*;
use sagnac_engine::schema::{field, require_column, sample_rate, unit_of};
use sagnac_engine::table::f64_array;
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use crate::columns::numeric_columns;
use crate::kernels::block_mean::{GridError, walk_grid};
use crate::kernels::lost_samples::{StepMoments, WINDOW_ROWS, gap_step};
use crate::noise::allan_fit::QUANTUM_KEY_PREFIX;
use crate::units::{Kind, Unit, factor};

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GapsParams {
    #[serde(default = "default_time")]
    pub time: String,
    #[serde(default)]
    pub columns: Vec<String>,
    #[serde(default = "default_list")]
    pub list: usize,
    #[serde(default)]
    pub block_s: Option<f64>,
}

fn default_time() -> String {
    "time".into()
}
fn default_list() -> usize {
    5
}

pub fn factory() -> TypedFactory<GapsParams> {
    let doc = StageDoc {
        kind: "gaps".into(),
        summary: "Lost rows of a regularly sampled table: how many gaps, how many rows, when; for pulse-counter columns the quantisation step each gap leaves in the angle, which `allan_fit` removes from N (methods.md 12.7).".into(),
        params: vec![
            ParamDoc::optional("time", "string", "\"time\"", "the time column"),
            ParamDoc::optional(
                "columns",
                "[string]",
                "[] (none)",
                "counter columns for the `steps` output: pulse counts (unit `pulse`), or rates that `scale` converted from pulses (it records their pulse weight); the lost increment of each gap is read from the 200 rows on either side",
            ),
            ParamDoc::optional("list", "integer", "5", "how many gaps the warning lists with their times"),
            ParamDoc::optional(
                "block_s",
                "float",
                "none",
                "the period of the `average` between this stage and the Allan variance: a gap that empties a whole block of it (on the block grid from the first row, as `average` lays it) leaves a missing block, which the gap-robust Allan variance never differences across, so its step is left out of `steps` (it is still counted and listed); a whole number of samples",
            )
            .unit("s"),
        ],
        inputs: vec![PortDoc::new("in", "a table with a time column and the sample rate (schema metadata `sample_rate_hz`)")],
        optional_inputs: 0,
        outputs: vec![
            PortDoc::new(
                "main",
                "one row `rows, gaps, lost_rows, duration_s, gaps_per_hour`: a gap is a run of lost rows on the sample grid; the duration is the grid's span from the first row to the last",
            ),
            PortDoc::new(
                "steps",
                "per counter column `channel, gaps, duration_s, step_var_sum, step_var_sum_std, step_var_mean` over the gaps whose step reaches the Allan variance (all, or with `block_s` those that empty no block; `duration_s` is then the span less the gaps left out): the expected sum over the gaps of the squared quantisation step s (pulse^2; 1/6 per gap for independent uniform counter fractions, f (1 - f) for a steady rate advancing f pulse per row beyond whole pulses), the standard deviation of the realised sum about it, and the mean per gap. Empty without `columns`",
            ),
        ],
        example: "[stages.gaps]\ntype = \"gaps\"\ninputs = [\"read\"]\nparams = { columns = [\"gyro_x\", \"gyro_y\", \"gyro_z\"] }\n".into(),
    };
    TypedFactory::new(doc, |p: GapsParams, _ctx: &CreateCtx| {
        let mut seen = std::collections::BTreeSet::new();
        let mut errors: Vec<ParamError> = p
            .columns
            .iter()
            .enumerate()
            .filter(|(_, c)| !seen.insert(c.as_str()))
            .map(|(i, c)| {
                ParamError::new(format!("columns[{i}]"), format!("`{c}` is listed twice"))
            })
            .collect();
        if let Some(b) = p.block_s
            && !(b.is_finite() && b > 0.0)
        {
            errors.push(ParamError::new(
                "block_s",
                "must be a positive number of seconds",
            ));
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(Gaps { params: p }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct Gaps {
    params: GapsParams,
}

fn main_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("rows", DataType::UInt64, false),
        Field::new("gaps", DataType::UInt64, false),
        Field::new("lost_rows", DataType::UInt64, false),
        field("duration_s", DataType::Float64, Some("s")),
        field("gaps_per_hour", DataType::Float64, Some("1/h")),
    ]))
}

/// The schema of the `steps` output (shared with `allan_fit`, which reads it).
pub fn steps_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("channel", DataType::Utf8, false),
        Field::new("gaps", DataType::UInt64, false),
        field("duration_s", DataType::Float64, Some("s")),
        field("step_var_sum", DataType::Float64, Some("pulse^2")),
        field("step_var_sum_std", DataType::Float64, Some("pulse^2")),
        field("step_var_mean", DataType::Float64, Some("pulse^2")),
    ]))
}

/// One gap: the last row before it and the number of rows lost.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Gap {
    row_before: usize,
    /// The grid index (samples from the first row) of the row before the gap.
    index_before: u64,
    lost: u64,
}

impl Gap {
    /// Whether the gap's lost samples cover a whole block of `len` samples on the block grid
    /// that starts at the first row.
    fn empties_a_block(&self, len: u64) -> bool {
        let first_lost = self.index_before + 1;
        let first_block_start = first_lost.div_ceil(len) * len;
        first_block_start + len <= first_lost + self.lost
    }
}

/// The gaps of a time column on the `fs` sample grid started by its first row, and the grid
/// span (first to last row, in samples). One pass over the chunks, without the grid index of
/// every row (a 5 h record at 200 Hz would need 29 MB for it); a row off the grid or not
/// after its predecessor is reported as `grid_index` would.
fn gaps_of(chunks: &[&[f64]], t0: f64, fs: f64) -> Result<(Vec<Gap>, u64), GridError> {
    let mut gaps = Vec::new();
    let mut prev: Option<u64> = None;
    walk_grid(chunks, t0, fs, |row, k| {
        if let Some(p) = prev
            && k - p > 1
        {
            gaps.push(Gap {
                row_before: row - 1,
                index_before: p,
                lost: k - p - 1,
            });
        }
        prev = Some(k);
    })?;
    Ok((gaps, prev.map_or(0, |p| p + 1)))
}

impl Gaps {
    /// The sample rate and, per counter column, the factor from its values to pulses per row.
    fn check(&self, schema: &Schema) -> Result<(f64, Vec<f64>, Option<u64>), PlanError> {
        let mut errors = Vec::new();
        if let Err(e) = require_column(
            schema,
            &self.params.time,
            &[DataType::Float64],
            Some("time"),
        ) {
            errors.push(e);
        }
        let fs = sample_rate(schema);
        if fs.is_none() {
            errors.push(PlanError::invalid(
                "the input has no sample rate (schema metadata `sample_rate_hz`); give it in `read`",
            ));
        }
        let mut factors = Vec::new();
        if !self.params.columns.is_empty() {
            match numeric_columns(schema, &self.params.columns, "columns") {
                Err(e) => errors.push(e),
                Ok(fields) => {
                    for (i, f) in fields.iter().enumerate() {
                        match Self::to_pulses(schema, f, fs.unwrap_or(f64::NAN)) {
                            Ok(k) => factors.push(k),
                            Err(m) => errors.push(
                                PlanError::invalid(m).at_param(Some(&format!("columns[{i}]"))),
                            ),
                        }
                    }
                }
            }
        }
        let mut block_len = None;
        if let (Some(b), Some(fs)) = (self.params.block_s, fs) {
            let samples = b * fs;
            let len = samples.round();
            if len < 1.0 || (samples - len).abs() > 1e-6 * samples.max(1.0) {
                errors.push(
                    PlanError::invalid(format!(
                        "{b} s at {fs} Hz is {samples} samples; the block must be a whole number of samples"
                    ))
                    .at_param(Some("block_s")),
                );
            } else {
                block_len = Some(len as u64);
            }
        }
        PlanError::collect(errors)?;
        Ok((fs.expect("checked"), factors, block_len))
    }

    /// The factor from a column's values to pulses per row.
    fn to_pulses(schema: &Schema, f: &Field, fs: f64) -> Result<f64, String> {
        let name = f.name();
        let unit = unit_of(f).and_then(Unit::parse);
        match unit {
            Some(u) if u.kind == Kind::Pulse => Ok(1.0),
            Some(u) if u.kind == Kind::Rate => {
                let w = schema
                    .metadata()
                    .get(&format!("{QUANTUM_KEY_PREFIX}{name}"))
                    .and_then(|v| v.trim().parse::<f64>().ok())
                    .filter(|w| w.is_finite() && *w > 0.0)
                    .ok_or_else(|| {
                        format!(
                            "column `{name}` is a rate without a pulse weight (schema metadata `{QUANTUM_KEY_PREFIX}{name}`, written by `scale` when it converts pulses); give the pulse counts, or the rate `scale` made of them"
                        )
                    })?;
                // deg/h times s is arcsec: pulses per row = rate [deg/h] / fs / w.
                let to_deg_h = factor(u.name, "deg/h").map_err(|e| e.to_string())?;
                Ok(to_deg_h / fs / w)
            }
            _ => Err(format!(
                "column `{name}` must be pulse counts (unit `pulse`) or a rate converted from them by `scale`, found unit `{}`",
                unit_of(f).unwrap_or("(none)")
            )),
        }
    }
}

impl Stage for Gaps {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        self.check(&inputs[0])?;
        let mut needs = self.params.columns.clone();
        needs.push(self.params.time.clone());
        Ok(StagePlan::new(vec![main_schema(), steps_schema()])
            .needs(vec![Needs::Columns {
                columns: needs,
                passthrough: false,
            }])
            .whole_series())
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = &inputs[0];
        let (fs, factors, block_len) = self
            .check(input.schema())
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let time_chunks = input.f64_chunks(&self.params.time)?;
        let time: Vec<&[f64]> = time_chunks.iter().map(|a| a.values().as_ref()).collect();
        let Some(&t0) = time.iter().find_map(|c| c.first()) else {
            return Err(StageError::data("the input has no rows"));
        };
        let (gaps, span) = gaps_of(&time, t0, fs).map_err(|e| StageError::data(e.message(fs)))?;
        let rows = input.num_rows();
        let duration = span as f64 / fs;
        let lost: u64 = gaps.iter().map(|g| g.lost).sum();
        let per_hour = gaps.len() as f64 / duration * 3600.0;
        if !gaps.is_empty() {
            let mut listed = Vec::new();
            for g in gaps.iter().take(self.params.list) {
                let t = input.f64_range(&self.params.time, g.row_before..g.row_before + 1)?[0];
                let rows = if g.lost == 1 { "row" } else { "rows" };
                listed.push(format!("{:.3} s ({} {rows})", t + 1.0 / fs, g.lost));
            }
            let more = if gaps.len() > listed.len() {
                format!(", and {} more", gaps.len() - listed.len())
            } else {
                String::new()
            };
            ctx.warn(format!(
                "{} gaps ({lost} rows lost) in {duration:.1} s, {per_hour:.1} per hour: at {}{more}",
                gaps.len(),
                listed.join(", ")
            ));
        }
        let main = Table::from_columns(
            main_schema(),
            &[
                Arc::new(UInt64Array::from_iter_values([rows as u64])),
                Arc::new(UInt64Array::from_iter_values([gaps.len() as u64])),
                Arc::new(UInt64Array::from_iter_values([lost])),
                f64_array(vec![duration]),
                f64_array(vec![per_hour]),
            ],
            ctx.batch_rows,
        )?;

        // The gaps whose step reaches the Allan variance.
        let counted: Vec<Gap> = gaps
            .iter()
            .copied()
            .filter(|g| block_len.is_none_or(|len| !g.empties_a_block(len)))
            .collect();
        // The time the counted steps are spread over: the span less the gaps left out (the
        // Allan variance has no term there), so that `allan_fit` gets their rate right.
        let left_out: u64 =
            gaps.iter().map(|g| g.lost).sum::<u64>() - counted.iter().map(|g| g.lost).sum::<u64>();
        let steps_duration = (span - left_out) as f64 / fs;
        let steps: Vec<Result<(f64, f64), StageError>> = self
            .params
            .columns
            .par_iter()
            .zip(&factors)
            .map(|(c, &k)| {
                // Only the rows around each gap are read (and converted to pulses).
                let (mut sum, mut var) = (0.0, 0.0);
                for g in &counted {
                    let r = g.row_before;
                    let lo = (r + 1).saturating_sub(WINDOW_ROWS);
                    let hi = (r + 1 + WINDOW_ROWS).min(rows);
                    let counts: Vec<f64> =
                        input.f64_range(c, lo..hi)?.iter().map(|v| v * k).collect();
                    let (before, after) = counts.split_at(r + 1 - lo);
                    let lost = usize::try_from(g.lost).unwrap_or(usize::MAX);
                    let StepMoments { mean_sq, var_sq } = gap_step(before, after, lost);
                    sum += mean_sq;
                    var += var_sq;
                }
                Ok((sum, var.sqrt()))
            })
            .collect();
        let mut sums = Vec::new();
        for s in steps {
            sums.push(s?);
        }
        let n_gaps = counted.len() as u64;
        let cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(
                self.params.columns.iter().map(String::as_str),
            )),
            Arc::new(UInt64Array::from_iter_values(
                self.params.columns.iter().map(|_| n_gaps),
            )),
            f64_array(vec![steps_duration; sums.len()]),
            f64_array(sums.iter().map(|s| s.0).collect()),
            f64_array(sums.iter().map(|s| s.1).collect()),
            f64_array(
                sums.iter()
                    .map(|s| {
                        if n_gaps == 0 {
                            0.0
                        } else {
                            s.0 / n_gaps as f64
                        }
                    })
                    .collect(),
            ),
        ];
        let steps = Table::from_columns(steps_schema(), &cols, ctx.batch_rows)?;
        Ok(vec![main, steps])
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use arrow::array::Int64Array;
    use sagnac_engine::schema::SAMPLE_RATE_KEY;

    use super::*;
    use crate::kernels::lost_samples::{UNIFORM_STEP, steady_step};
    use crate::signal::test_stage::run_stage;

    /// A 200 Hz counter record at a steady rate of `rate` pulses per row, `rows` rows
    /// generated, with the rows `dropped` removed; as pulses, with its time column.
    fn counter(rows: usize, rate: f64, dropped: &[usize]) -> Table {
        let fs = 200.0;
        let phi0 = 0.37;
        let mut time = Vec::new();
        let mut pulses = Vec::new();
        for k in 0..rows {
            if dropped.contains(&k) {
                continue;
            }
            let a = (phi0 + rate * k as f64).floor();
            let b = (phi0 + rate * (k + 1) as f64).floor();
            time.push((k + 1) as f64 / fs);
            pulses.push((b - a) as i64);
        }
        let schema = Arc::new(Schema::new_with_metadata(
            vec![
                field("time", DataType::Float64, Some("s")),
                field("gyro_x", DataType::Int64, Some("pulse")),
            ],
            HashMap::from([(SAMPLE_RATE_KEY.to_owned(), "200".to_owned())]),
        ));
        Table::from_columns(
            schema,
            &[f64_array(time), Arc::new(Int64Array::from(pulses))],
            1000,
        )
        .unwrap()
    }

    #[test]
    fn counts_and_times_the_gaps() {
        let t = counter(10_000, 0.05, &[1000, 1001, 1002, 5000]);
        let (out, warnings) = run_stage(&factory(), "list = 1", &[t]).unwrap();
        let main = &out[0];
        let u = |c: &str| {
            main.column(c)
                .unwrap()
                .as_any()
                .downcast_ref::<UInt64Array>()
                .unwrap()
                .value(0)
        };
        assert_eq!((u("rows"), u("gaps"), u("lost_rows")), (9_996, 2, 4));
        assert_eq!(main.f64_values("duration_s").unwrap()[0], 50.0);
        assert!((main.f64_values("gaps_per_hour").unwrap()[0] - 144.0).abs() < 1e-9);
        // Row 1000 holds (5.000, 5.005]: the first lost row's time is 5.005 s.
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(
            warnings[0].contains("2 gaps (4 rows lost)")
                && warnings[0].contains("5.005 s (3 rows)")
                && warnings[0].contains("and 1 more"),
            "{warnings:?}"
        );
        assert_eq!(out[1].num_rows(), 0, "no columns, no steps");
    }

    /// A time column off the grid, or going back, is an error naming the row.
    #[test]
    fn an_irregular_time_column_is_an_error_naming_the_row() {
        let schema = Arc::new(Schema::new_with_metadata(
            vec![field("time", DataType::Float64, Some("s"))],
            HashMap::from([(SAMPLE_RATE_KEY.to_owned(), "200".to_owned())]),
        ));
        for (times, want) in [
            (
                vec![0.005, 0.010, 0.0166, 0.020],
                "row 2 (time 0.0166 s) is off the 200 Hz",
            ),
            (
                vec![0.005, 0.010, 0.010, 0.020],
                "time does not increase at row 2",
            ),
        ] {
            let t = Table::from_columns(schema.clone(), &[f64_array(times)], 2).unwrap();
            let e = run_stage(&factory(), "", &[t]).unwrap_err();
            assert!(e.contains(want), "{e}");
        }
    }

    #[test]
    fn a_record_without_gaps_has_no_warning_and_zero_steps() {
        let t = counter(4000, 0.3, &[]);
        let (out, warnings) = run_stage(&factory(), "columns = [\"gyro_x\"]", &[t]).unwrap();
        assert!(warnings.is_empty(), "{warnings:?}");
        assert_eq!(out[1].f64_values("step_var_sum").unwrap(), vec![0.0]);
        assert_eq!(out[1].f64_values("step_var_mean").unwrap(), vec![0.0]);
    }

    /// A steady counter: each gap's step has the steady moments of the lost increment's
    /// fraction (here 1 row at 0.05 pulse per row: f = 0.05), not the uniform 1/6.
    #[test]
    fn steady_counter_gaps_have_the_steady_step() {
        let dropped: Vec<usize> = (1..20).map(|k| k * 1000).collect();
        let t = counter(20_000, 0.05, &dropped);
        let (out, _) = run_stage(&factory(), "columns = [\"gyro_x\"]", &[t]).unwrap();
        let steps = &out[1];
        let mean = steps.f64_values("step_var_mean").unwrap()[0];
        let want = steady_step(0.05).mean_sq;
        // The lost increment is read to about 1/200 pulse: g(f) to 0.005.
        assert!((mean - want).abs() < 0.005, "{mean} vs {want}");
        assert!(mean < 0.5 * UNIFORM_STEP.mean_sq);
        let sum = steps.f64_values("step_var_sum").unwrap()[0];
        assert!((sum - 19.0 * mean).abs() < 1e-9);
    }

    /// With `block_s`, a gap that covers a whole block of the block grid from the first row is
    /// counted and listed but left out of the steps; one that only shortens blocks stays in,
    /// wherever it falls.
    #[test]
    fn gaps_that_empty_a_block_leave_the_steps() {
        // 200 rows per 1-s block, block k = grid samples 200k..200k+199 (row k at sample k).
        // Lost: 1 row; 250 rows within blocks 4 and 5 (samples 850..1100, no whole block);
        // 200 rows exactly block 8 (1600..1800); 399 rows 2001..2400 (block 11 whole);
        // 199 rows 2601..2800 (no whole block).
        let lost: Vec<usize> = [300]
            .into_iter()
            .chain(850..1100)
            .chain(1600..1800)
            .chain(2001..2400)
            .chain(2601..2800)
            .collect();
        let t = counter(4000, 0.05, &lost);
        let (all, warnings) = run_stage(
            &factory(),
            "columns = [\"gyro_x\"]",
            std::slice::from_ref(&t),
        )
        .unwrap();
        let (blocked, same) = run_stage(
            &factory(),
            "columns = [\"gyro_x\"]\nblock_s = 1.0",
            std::slice::from_ref(&t),
        )
        .unwrap();
        assert_eq!(warnings, same, "the gaps are listed alike");
        let gaps = |t: &Table| {
            t.column("gaps")
                .unwrap()
                .as_any()
                .downcast_ref::<UInt64Array>()
                .unwrap()
                .value(0)
        };
        assert_eq!(gaps(&all[0]), 5);
        assert_eq!(gaps(&blocked[0]), 5);
        assert_eq!(gaps(&all[1]), 5);
        assert_eq!(gaps(&blocked[1]), 3);
        // The steps' duration leaves out the 200 + 399 rows of the two gaps left out.
        assert_eq!(all[1].f64_values("duration_s").unwrap(), vec![20.0]);
        assert_eq!(
            blocked[1].f64_values("duration_s").unwrap(),
            vec![(4000.0 - 599.0) / 200.0]
        );
        assert_eq!(blocked[0].f64_values("duration_s").unwrap(), vec![20.0]);
        let oracle =
            |first: u64, n: u64| (first..first + n).any(|s| s % 200 == 0 && s + 200 <= first + n);
        let kept = [(300, 1), (850, 250), (1600, 200), (2001, 399), (2601, 199)]
            .iter()
            .filter(|&&(f, n)| !oracle(f, n))
            .count();
        assert_eq!(kept, 3);
        let err = run_stage(&factory(), "block_s = 0.0025", &[t]).unwrap_err();
        assert!(err.contains("whole number of samples"), "{err}");
    }

    /// A rate that `scale` made of pulses is turned back into pulses per row with the
    /// recorded pulse weight; a rate without one, or an angle, is an error naming the column.
    #[test]
    fn rates_from_scale_are_read_as_pulses_and_other_columns_are_refused() {
        let dropped: Vec<usize> = (1..20).map(|k| k * 1000).collect();
        let pulses = counter(20_000, 0.05, &dropped);
        let rate = run_stage(
            &crate::signal::scale::factory(),
            "columns = [\"gyro_x\"]\nto = \"deg/h\"\npulse_weight_arcsec = 1.5",
            std::slice::from_ref(&pulses),
        )
        .unwrap()
        .0
        .remove(0);
        let a = run_stage(&factory(), "columns = [\"gyro_x\"]", &[pulses])
            .unwrap()
            .0;
        let b = run_stage(
            &factory(),
            "columns = [\"gyro_x\"]",
            std::slice::from_ref(&rate),
        )
        .unwrap()
        .0;
        let (va, vb) = (
            a[1].f64_values("step_var_sum").unwrap()[0],
            b[1].f64_values("step_var_sum").unwrap()[0],
        );
        assert!((va - vb).abs() < 1e-9 * va, "{va} vs {vb}");
        // Without the pulse weight.
        let bare = Table::from_columns(
            Arc::new(Schema::new_with_metadata(
                rate.schema().fields().clone(),
                HashMap::from([(SAMPLE_RATE_KEY.to_owned(), "200".to_owned())]),
            )),
            &[
                f64_array(rate.f64_values("time").unwrap()),
                f64_array(rate.f64_values("gyro_x").unwrap()),
            ],
            1000,
        )
        .unwrap();
        let e = run_stage(&factory(), "columns = [\"gyro_x\"]", &[bare]).unwrap_err();
        assert!(e.contains("gyro_x") && e.contains("pulse weight"), "{e}");
        let e = run_stage(&factory(), "columns = [\"time\"]", &[rate]).unwrap_err();
        assert!(e.contains("must be pulse counts"), "{e}");
        let e = run_stage(&factory(), "columns = [\"gyro_x\", \"gyro_x\"]", &[]).unwrap_err();
        assert!(e.contains("listed twice"), "{e}");
    }
}
