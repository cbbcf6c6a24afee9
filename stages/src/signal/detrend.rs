//! `detrend`: a polynomial trend of block means (default 6 s, or whole revolutions), fitted in
//! Legendre polynomials of the scaled time by QR and subtracted at every sample
//! (methods.md 6; pitfall 12.4: it lowers the Allan variance at long taus).

use rayon::prelude::*;
use std::collections::BTreeMap;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, StringArray, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sagnac_engine::owned_column::OwnedValues;
use sagnac_engine::schema::{NUMERIC, field, require_column, sample_rate, unit_of, with_unit};
use sagnac_engine::table::f64_array;
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use crate::columns::numeric_columns;
use crate::kernels::block_mean::{GridError, block_layout, grid_index};
use crate::kernels::polynomial_trend::{Trend, fit_trend, subtract_trends};
use crate::kernels::scan::{first_non_finite, first_not_increasing};
use crate::kernels::stretch::split_by_stretch;

/// Name of the revolution-index column the `revolution` stage adds.
pub const REVOLUTION_COLUMN: &str = "revolution";

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetrendParams {
    #[serde(default)]
    pub columns: Option<Vec<String>>,
    #[serde(default = "default_time")]
    pub time: String,
    #[serde(default)]
    pub period_s: Option<f64>,
    #[serde(default)]
    pub revolutions: Option<u32>,
    #[serde(default = "default_order")]
    pub order: usize,
}

fn default_time() -> String {
    "time".into()
}
fn default_order() -> usize {
    5
}

/// Default block duration, s: one revolution at 60 deg/s (methods.md 6).
pub const DEFAULT_PERIOD_S: f64 = 6.0;

pub fn factory() -> TypedFactory<DetrendParams> {
    let doc = StageDoc {
        kind: "detrend".into(),
        summary: "Polynomial trend (Legendre, scaled time, QR) of block means, subtracted at every sample. Lowers the Allan variance at long taus (2 % at 512 s, 5 % at 1024 s, 17 % at 2048 s for order 5 over 5 h): fit tau <= T/10 and report no RRW or ramp from detrended data.".into(),
        params: vec![
            ParamDoc::optional("columns", "[string]", "every numeric column but `time` and `revolution`", "columns to detrend; the others pass through"),
            ParamDoc::optional("time", "string", "\"time\"", "the time column"),
            ParamDoc::optional("period_s", "float", "6.0 (when `revolutions` is not set)", "block duration on the sample grid; a whole number of samples").unit("s"),
            ParamDoc::optional("revolutions", "integer", "none", "blocks of this many whole revolutions instead, from the `revolution` column (UInt32); rows outside complete blocks are detrended but not fitted"),
            ParamDoc::optional("order", "integer", "5", "polynomial order"),
        ],
        inputs: vec![PortDoc::new("in", "a regularly sampled table (gaps allowed: lost rows shorten their block); schema metadata `sample_rate_hz`")],
        optional_inputs: 0,
        outputs: vec![
            PortDoc::new("residual", "the input with the trend subtracted from the chosen columns (Float64, same units); other columns unchanged"),
            PortDoc::new("trend", "long format `channel, time, block_mean, fitted`: block times (s, the mean sample time of each block), block means and the polynomial there"),
            PortDoc::new("coefficients", "`channel, order, coefficient, t_min, t_max`: Legendre coefficients of P_order(s), s = (2t - t_max - t_min)/(t_max - t_min), t_min/t_max the first and last sample time (s)"),
        ],
        example: "[stages.detrend]\ntype = \"detrend\"\ninputs = [\"harmonics\"]\nparams = { columns = [\"gyro_x\", \"gyro_y\", \"gyro_z\"], period_s = 6.0, order = 5 }\n".into(),
    };
    TypedFactory::new(doc, |p: DetrendParams, _ctx: &CreateCtx| {
        let mut errors = Vec::new();
        if p.period_s.is_some() && p.revolutions.is_some() {
            errors.push(ParamError::new(
                "revolutions",
                "give either `period_s` or `revolutions`, not both",
            ));
        }
        if let Some(t) = p.period_s
            && !(t.is_finite() && t > 0.0)
        {
            errors.push(ParamError::new(
                "period_s",
                "must be a positive number of seconds",
            ));
        }
        if p.revolutions == Some(0) {
            errors.push(ParamError::new("revolutions", "must be at least 1"));
        }
        if p.order > 20 {
            errors.push(ParamError::new(
                "order",
                "orders above 20 are not supported",
            ));
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(Detrend { params: p }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct Detrend {
    params: DetrendParams,
}

struct Layout {
    columns: Vec<String>,
    fs: f64,
    /// Block length in samples (period mode).
    block_len: Option<usize>,
    unit: Option<String>,
}

impl Detrend {
    fn layout(&self, schema: &Schema) -> Result<Layout, PlanError> {
        let p = &self.params;
        let mut errors = Vec::new();
        if let Err(e) = require_column(schema, &p.time, &[DataType::Float64], Some("time")) {
            errors.push(e);
        }
        let columns: Vec<String> = match &p.columns {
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
                    f.name() != &p.time
                        && f.name() != REVOLUTION_COLUMN
                        && NUMERIC.contains(f.data_type())
                })
                .map(|f| f.name().clone())
                .collect(),
        };
        if columns.is_empty() {
            errors
                .push(PlanError::invalid("no numeric column to detrend").at_param(Some("columns")));
        }
        if p.revolutions.is_some()
            && let Err(e) = require_column(
                schema,
                REVOLUTION_COLUMN,
                &[DataType::UInt32],
                Some("revolutions"),
            )
        {
            errors.push(e);
        }
        let fs = sample_rate(schema);
        if fs.is_none() {
            errors.push(PlanError::invalid(
                "the input has no sample rate (schema metadata `sample_rate_hz`); give it in `read`",
            ));
        }
        PlanError::collect(errors)?;
        let fs = fs.expect("checked");
        let block_len = if p.revolutions.is_some() {
            None
        } else {
            let period = p.period_s.unwrap_or(DEFAULT_PERIOD_S);
            let samples = period * fs;
            let len = samples.round();
            if len < 1.0 || (samples - len).abs() > 1e-6 * samples.max(1.0) {
                return Err(PlanError::invalid(format!(
                    "{period} s at {fs} Hz is {samples} samples; the period must be a whole number of samples"
                ))
                .at_param(Some("period_s")));
            }
            Some(len as usize)
        };
        // The trend table has one value column for all channels: it keeps a unit only if the
        // channels share it.
        let units: Vec<Option<&str>> = columns
            .iter()
            .map(|c| schema.field_with_name(c).ok().and_then(|f| unit_of(f)))
            .collect();
        let unit = units
            .first()
            .copied()
            .flatten()
            .filter(|u| units.iter().all(|v| *v == Some(u)))
            .map(str::to_owned);
        Ok(Layout {
            columns,
            fs,
            block_len,
            unit,
        })
    }

    fn residual_schema(schema: &Schema, columns: &[String]) -> SchemaRef {
        let fields: Vec<Field> = schema
            .fields()
            .iter()
            .map(|f| {
                if columns.contains(f.name()) {
                    let g = f.as_ref().clone().with_data_type(DataType::Float64);
                    match unit_of(f) {
                        Some(u) => with_unit(&g, u),
                        None => g,
                    }
                } else {
                    f.as_ref().clone()
                }
            })
            .collect();
        Arc::new(Schema::new_with_metadata(fields, schema.metadata().clone()))
    }
}

fn trend_schema(unit: Option<&str>) -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("channel", DataType::Utf8, false),
        field("time", DataType::Float64, Some("s")),
        field("block_mean", DataType::Float64, unit),
        field("fitted", DataType::Float64, unit),
    ]))
}

fn coefficients_schema(unit: Option<&str>) -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("channel", DataType::Utf8, false),
        Field::new("order", DataType::UInt32, false),
        field("coefficient", DataType::Float64, unit),
        field("t_min", DataType::Float64, Some("s")),
        field("t_max", DataType::Float64, Some("s")),
    ]))
}

/// The rows of one block, as ascending half-open ranges.
type BlockRows = Vec<(usize, usize)>;

/// Rows in a block.
fn row_count(block: &[(usize, usize)]) -> usize {
    block.iter().map(|&(s, e)| e - s).sum()
}

/// The mean of `v` over a block's rows (summed in row order).
fn block_mean(v: &[f64], block: &[(usize, usize)]) -> f64 {
    let sum = block
        .iter()
        .flat_map(|&(s, e)| &v[s..e])
        .fold(0.0, |a, x| a + x);
    sum / row_count(block) as f64
}

/// Blocks of `n` whole revolutions: row ranges of complete blocks. A revolution is complete
/// when it has at least 90 % of the median row count of all revolutions (a few lost rows
/// allowed; the cut first and last revolutions are not); a block needs `n` consecutive
/// complete revolutions, counted from the first complete one.
fn revolution_blocks(rev: &UInt32Array, n: u32) -> Vec<BlockRows> {
    // A revolution is normally one run of rows; runs are what is collected.
    let mut runs_of: BTreeMap<u32, BlockRows> = BTreeMap::new();
    let values = rev.values();
    let mut i = 0;
    while i < rev.len() {
        if rev.is_null(i) {
            i += 1;
            continue;
        }
        let r = values[i];
        let mut j = i + 1;
        while j < rev.len() && values[j] == r && rev.is_valid(j) {
            j += 1;
        }
        runs_of.entry(r).or_default().push((i, j));
        i = j;
    }
    if runs_of.is_empty() {
        return Vec::new();
    }
    let mut counts: Vec<usize> = runs_of.values().map(|v| row_count(v)).collect();
    counts.sort_unstable();
    let median = counts[counts.len() / 2];
    let complete = |r: u32| {
        runs_of
            .get(&r)
            .is_some_and(|v| row_count(v) as f64 >= 0.9 * median as f64)
    };
    let Some(&first) = runs_of.keys().find(|&&r| complete(r)) else {
        return Vec::new();
    };
    let last = *runs_of.keys().next_back().expect("non-empty");
    let mut blocks = Vec::new();
    let mut start = first;
    while u64::from(start) + u64::from(n) - 1 <= u64::from(last) {
        let revs = start..start + n;
        if revs.clone().all(complete) {
            let mut block: BlockRows = Vec::new();
            for &(s, e) in revs.flat_map(|r| runs_of[&r].iter()) {
                match block.last_mut() {
                    Some(last) if last.1 == s => last.1 = e,
                    _ => block.push((s, e)),
                }
            }
            blocks.push(block);
        }
        start += n;
    }
    blocks
}

impl Stage for Detrend {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let schema = &inputs[0];
        let l = self.layout(schema)?;
        let mut needs = l.columns.clone();
        needs.push(self.params.time.clone());
        if self.params.revolutions.is_some() {
            needs.push(REVOLUTION_COLUMN.to_owned());
        }
        Ok(StagePlan::new(vec![
            Self::residual_schema(schema, &l.columns),
            trend_schema(l.unit.as_deref()),
            coefficients_schema(l.unit.as_deref()),
        ])
        .needs(vec![Needs::Columns {
            columns: needs,
            passthrough: true,
        }])
        .whole_series())
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        self.run_owned(inputs.to_vec(), ctx)
    }

    /// The residuals are written over the columns they come from when this stage is their
    /// last reader (no fresh 29 MB buffers at the recipe's peak of memory).
    fn run_owned(&self, inputs: Vec<Table>, ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = inputs
            .into_iter()
            .next()
            .ok_or_else(|| StageError::Internal("detrend has one input".into()))?;
        let l = self
            .layout(input.schema())
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let time = input.f64_column(&self.params.time)?;
        let (Some(&t_min), Some(&t_max)) = (time.first(), time.last()) else {
            return Err(StageError::data("the input has no rows"));
        };
        if let Some(k) = first_not_increasing(&time) {
            return Err(StageError::data(format!(
                "time does not increase at row {k} (time {} s)",
                time[k]
            )));
        }

        // Row sets of the blocks.
        let block_rows: Vec<BlockRows> = if let Some(len) = l.block_len {
            // Time increases (checked above), so a grid index that does not is a second row
            // in one sample of the grid.
            let index = grid_index(&[&time], t_min, l.fs).map_err(|e| match e {
                GridError::OffGrid { row, time } => StageError::data(format!(
                    "row {row} (time {time} s) is off the {} Hz sample grid",
                    l.fs
                )),
                GridError::NotIncreasing { row, time } => StageError::data(format!(
                    "row {row} (time {time} s) is in the same sample of the {} Hz grid as row {}",
                    l.fs,
                    row - 1
                )),
            })?;
            let layout = block_layout(&index, len);
            if layout.dropped_rows > 0 {
                ctx.note(format!(
                    "{} rows after the last complete block are detrended but not fitted",
                    layout.dropped_rows
                ));
            }
            layout.ranges.iter().map(|&range| vec![range]).collect()
        } else {
            let n = self.params.revolutions.expect("revolution mode");
            let rev = input.column(REVOLUTION_COLUMN)?;
            let rev = rev
                .as_any()
                .downcast_ref::<UInt32Array>()
                .ok_or_else(|| StageError::Internal("revolution column is not UInt32".into()))?;
            let blocks = revolution_blocks(rev, n);
            let fitted_rows: usize = blocks.iter().map(|b| row_count(b)).sum();
            if fitted_rows < time.len() {
                ctx.note(format!(
                    "{} rows outside complete blocks of {n} revolutions are detrended but not fitted",
                    time.len() - fitted_rows
                ));
            }
            blocks
        };
        // Block time: the mean of the sample times present. A block's mean value is the
        // average over its present rows, whose centre is the mean of their times (not the
        // nominal block centre when rows were lost); for a linear trend the two agree exactly.
        let block_time: Vec<f64> = block_rows.iter().map(|b| block_mean(&time, b)).collect();

        // The fits: columns are independent, one task each.
        let fitted: Vec<Result<FittedColumn, StageError>> = l
            .columns
            .par_iter()
            .map(|c| {
                let v = input.f64_column(c)?;
                if let Some(k) = first_non_finite(&v) {
                    return Err(StageError::data(format!(
                        "column `{c}` is not finite at row {k}"
                    )));
                }
                let means: Vec<f64> = block_rows.iter().map(|b| block_mean(&v, b)).collect();
                let trend = fit_trend(&block_time, &means, self.params.order, t_min, t_max)
                    .map_err(|e| StageError::data(format!("column `{c}`: {e}")))?;
                Ok((c.clone(), trend, means))
            })
            .collect();
        let trends: Vec<(String, Trend, Vec<f64>)> =
            fitted.into_iter().collect::<Result<_, _>>()?;
        // The residuals of every column at once, in parallel stretches of rows (the columns
        // share the Legendre values of each time), over the signal's own buffer where no one
        // else holds it, else over a copy.
        let n = time.len();
        let residual_schema = Self::residual_schema(input.schema(), &l.columns);
        let mut parts = input.into_column_chunks();
        let mut values: Vec<OwnedValues> = l
            .columns
            .iter()
            .map(|c| parts.take_f64(c))
            .collect::<Result<_, _>>()?;
        {
            let refs: Vec<&Trend> = trends.iter().map(|(_, t, _)| t).collect();
            let pieces = split_by_stretch(
                values.iter_mut().map(OwnedValues::values_mut::<f64>),
                n,
                RESIDUAL_STRETCH,
            );
            pieces
                .into_par_iter()
                .enumerate()
                .for_each(|(i, mut piece)| {
                    let rows = i * RESIDUAL_STRETCH..((i + 1) * RESIDUAL_STRETCH).min(n);
                    subtract_trends(&refs, &time[rows], &mut piece);
                });
        }
        for (c, v) in l.columns.iter().zip(values) {
            parts.put_f64(c, v)?;
        }
        let residual = parts.into_table(residual_schema)?;

        let unit = l.unit.as_deref();
        let mut ch = Vec::new();
        let (mut tt, mut bm, mut fv) = (Vec::new(), Vec::new(), Vec::new());
        for (c, trend, means) in &trends {
            for (t, m) in block_time.iter().zip(means) {
                ch.push(c.as_str());
                tt.push(*t);
                bm.push(*m);
                fv.push(trend.eval(*t));
            }
        }
        let trend_cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(ch)),
            f64_array(tt),
            f64_array(bm),
            f64_array(fv),
        ];
        let trend_table = Table::from_columns(trend_schema(unit), &trend_cols, ctx.batch_rows)?;

        let mut ch = Vec::new();
        let (mut ord, mut co, mut lo, mut hi) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (c, trend, _) in &trends {
            for (j, &x) in trend.coefficients.iter().enumerate() {
                ch.push(c.as_str());
                ord.push(j as u32);
                co.push(x);
                lo.push(trend.t_min);
                hi.push(trend.t_max);
            }
        }
        let coef_cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(ch)),
            Arc::new(UInt32Array::from(ord)),
            f64_array(co),
            f64_array(lo),
            f64_array(hi),
        ];
        let coef_table =
            Table::from_columns(coefficients_schema(unit), &coef_cols, ctx.batch_rows)?;
        Ok(vec![residual, trend_table, coef_table])
    }
}

/// A column's name, fitted trend and block means.
type FittedColumn = (String, Trend, Vec<f64>);

/// Rows per parallel task of the trend subtraction.
const RESIDUAL_STRETCH: usize = 1 << 16;

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use nalgebra::{DMatrix, DVector};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};
    use sagnac_engine::schema::SAMPLE_RATE_KEY;

    use super::*;
    use crate::kernels::allan::{oavar, phase_from_rate};
    use crate::signal::test_stage::{f64_bits, run_stage, run_stage_owned};

    /// A table `time, g, other` at `fs` Hz (rows at `time[k]`), `g` in deg/h.
    fn table(time: &[f64], g: &[f64], fs: f64, revolution: Option<&[u32]>) -> Table {
        let mut fields = vec![
            field("time", DataType::Float64, Some("s")),
            field("g", DataType::Float64, Some("deg/h")),
            field("other", DataType::Float64, Some("degC")),
        ];
        let mut cols: Vec<ArrayRef> = vec![
            f64_array(time.to_vec()),
            f64_array(g.to_vec()),
            f64_array(vec![1.5; time.len()]),
        ];
        if let Some(r) = revolution {
            fields.push(Field::new(REVOLUTION_COLUMN, DataType::UInt32, false));
            cols.push(Arc::new(UInt32Array::from(r.to_vec())));
        }
        let schema = Arc::new(Schema::new_with_metadata(
            fields,
            HashMap::from([(SAMPLE_RATE_KEY.to_owned(), fs.to_string())]),
        ));
        Table::from_columns(schema, &cols, 1000).unwrap()
    }

    #[test]
    fn a_row_off_the_grid_or_two_rows_in_one_sample_are_named() {
        let fs = 10.0;
        let mut time: Vec<f64> = (1..=2000).map(|k| f64::from(k) / fs).collect();
        let g = vec![1.0; time.len()];
        time[700] += 0.4 / fs;
        let err = run_stage(
            &factory(),
            "columns = [\"g\"]",
            &[table(&time, &g, fs, None)],
        )
        .unwrap_err();
        assert!(err.contains("row 700 (time 70.14"), "{err}");
        assert!(err.contains("s) is off the 10 Hz sample grid"), "{err}");
        time[700] = time[699] + 0.2 / fs;
        let err = run_stage(
            &factory(),
            "columns = [\"g\"]",
            &[table(&time, &g, fs, None)],
        )
        .unwrap_err();
        assert!(err.contains("row 700 (time 70.02"), "{err}");
        assert!(
            err.contains("s) is in the same sample of the 10 Hz grid as row 699"),
            "{err}"
        );
    }

    #[test]
    fn a_degree_five_polynomial_leaves_only_the_block_smoothing() {
        let fs = 10.0;
        let time: Vec<f64> = (1..=20_000).map(|k| f64::from(k) / fs).collect();
        let poly = |t: f64| {
            let x = t / 1000.0;
            0.5 + 0.1 * x - 0.03 * x * x + 2e-3 * x.powi(3) - 5e-5 * x.powi(4) + 4e-7 * x.powi(5)
        };
        let g: Vec<f64> = time.iter().map(|&t| poly(t)).collect();
        let (out, warnings) = run_stage(
            &factory(),
            "columns = [\"g\"]",
            &[table(&time, &g, fs, None)],
        )
        .unwrap();
        // 20000 rows = 333 blocks of 60 and 20 left over.
        assert_eq!(
            warnings,
            vec!["note: s: 20 rows after the last complete block are detrended but not fitted"]
        );
        // Block means of p are the block-smoothed polynomial p + var p2 / 2 + mu4 p4 / 24
        // (a degree-5 polynomial again, which the fit recovers exactly); var of 60 samples
        // 0.1 s apart is (60^2 - 1)/12 0.01 s^2, and the p4 term is ~1e-15.
        let p2 = |t: f64| {
            let x = t / 1000.0;
            (-0.06 + 0.012 * x - 6e-4 * x * x + 8e-6 * x.powi(3)) / 1e6
        };
        let var = (3600.0 - 1.0) / 12.0 * 0.01;
        let r = out[0].f64_values("g").unwrap();
        for (&t, &x) in time.iter().zip(&r) {
            assert!((x + 0.5 * var * p2(t)).abs() < 1e-12, "t {t}: {x}");
        }
        assert_eq!(out[0].f64_values("other").unwrap()[7], 1.5);
        // 2000 s / 6 s = 333 complete blocks; 6 coefficients.
        assert_eq!(out[1].num_rows(), 333);
        assert_eq!(out[2].num_rows(), 6);
        let bm = out[1].f64_values("block_mean").unwrap();
        let fit = out[1].f64_values("fitted").unwrap();
        for (a, b) in bm.iter().zip(&fit) {
            assert!((a - b).abs() < 1e-12);
        }
        assert_eq!(
            unit_of(out[1].schema().field_with_name("fitted").unwrap()),
            Some("deg/h")
        );
    }

    #[test]
    fn the_residual_matches_a_slow_reference_with_lost_rows() {
        // Slow oracle: blocks by grid index / block length, block time = mean time, monomial
        // Vandermonde in (t - t_mid) / 1000 s solved by SVD, evaluated at every sample.
        let fs = 5.0;
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let noise = Normal::new(0.0, 1.0).unwrap();
        let lost = [7usize, 8, 100, 101, 102, 555, 1999];
        let grid: Vec<usize> = (0..3000).filter(|k| !lost.contains(k)).collect();
        let time: Vec<f64> = grid.iter().map(|&k| 2.0 + k as f64 / fs).collect();
        let g: Vec<f64> = time
            .iter()
            .map(|t| (t / 150.0).cos() + 0.1 * noise.sample(&mut rng))
            .collect();
        let (out, _) = run_stage(
            &factory(),
            "columns = [\"g\"]\nperiod_s = 4.0\norder = 3",
            &[table(&time, &g, fs, None)],
        )
        .unwrap();
        let got = out[0].f64_values("g").unwrap();
        let mut groups: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
        for (row, &k) in grid.iter().enumerate() {
            if k / 20 < 3000 / 20 {
                groups.entry(k / 20).or_default().push(row);
            }
        }
        let bt: Vec<f64> = groups
            .values()
            .map(|r| r.iter().map(|&i| time[i]).sum::<f64>() / r.len() as f64)
            .collect();
        let bm: Vec<f64> = groups
            .values()
            .map(|r| r.iter().map(|&i| g[i]).sum::<f64>() / r.len() as f64)
            .collect();
        let mid = 300.0;
        let a = DMatrix::from_fn(bt.len(), 4, |i, j| ((bt[i] - mid) / 1000.0).powi(j as i32));
        let c = a
            .svd(true, true)
            .solve(&DVector::from_vec(bm), 1e-300)
            .unwrap();
        for (row, &t) in time.iter().enumerate() {
            let x = (t - mid) / 1000.0;
            let trend = c[0] + c[1] * x + c[2] * x * x + c[3] * x.powi(3);
            assert!((got[row] - (g[row] - trend)).abs() < 1e-10, "row {row}");
        }
    }

    /// The simulator's temperature bias trend (methods.md 6, 9), deg/h.
    fn temperature_trend(t: f64, run: f64) -> f64 {
        0.02 * (1.0 - (-t / 5400.0).exp()) + 0.005 * t / run
    }

    #[test]
    fn the_temperature_trend_is_removed_to_below_a_thousandth_deg_per_hour() {
        // 5 h of white rate noise at the rate-biased ARW (0.00033 deg/sqrt(h)) plus the trend.
        // At 10 Hz the per-sample std is N 60 sqrt(fs) deg/h, so 6 s block means carry the
        // same noise as at 200 Hz (0.0083 deg/h). With 3000 blocks and 6 coefficients the
        // fitted curve's error is ~0.0083 sqrt(6 / 3000) = 4e-4 deg/h rms; the degree-5
        // approximation of the exponential over 3.3 time constants is ~2e-5 deg/h.
        let fs: f64 = 10.0;
        let run = 18_000.0;
        let sigma = 0.00033 * 60.0 * fs.sqrt();
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let noise = Normal::new(0.0, sigma).unwrap();
        let time: Vec<f64> = (1..=180_000).map(|k| f64::from(k) / fs).collect();
        let g: Vec<f64> = time
            .iter()
            .map(|&t| temperature_trend(t, run) + noise.sample(&mut rng))
            .collect();
        let (out, _) = run_stage(
            &factory(),
            "columns = [\"g\"]",
            &[table(&time, &g, fs, None)],
        )
        .unwrap();
        let r = out[0].f64_values("g").unwrap();
        // Residual trend = fitted - true = (g - r) - trend.
        let worst = time
            .iter()
            .zip(g.iter().zip(&r))
            .map(|(&t, (g, r))| ((g - r) - temperature_trend(t, run)).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-3, "residual trend {worst} deg/h");
    }

    /// Allan variance at `m` (tau0 = 1 s) of a rate series.
    fn avar(rate: &[f64], m: usize) -> f64 {
        let mut phase = Vec::new();
        phase_from_rate(rate, 1.0, &mut phase);
        oavar(&phase, m, 1.0)
    }

    /// Mean over seeds of the ratio of the Allan variance after/before the default detrend,
    /// white noise over 18000 s at 1 Hz, at m = 1024 and 2048; with the standard errors.
    fn detrend_avar_ratio(seeds: u64) -> [(f64, f64); 2] {
        let time: Vec<f64> = (1..=18_000).map(f64::from).collect();
        let normal = Normal::new(0.0, 1.0).unwrap();
        let mut ratios = [Vec::new(), Vec::new()];
        for seed in 0..seeds {
            let mut rng = ChaCha8Rng::seed_from_u64(1000 + seed);
            let g: Vec<f64> = time.iter().map(|_| normal.sample(&mut rng)).collect();
            let (out, _) = run_stage(
                &factory(),
                "columns = [\"g\"]",
                &[table(&time, &g, 1.0, None)],
            )
            .unwrap();
            let r = out[0].f64_values("g").unwrap();
            for (i, m) in [1024, 2048].into_iter().enumerate() {
                ratios[i].push(avar(&r, m) / avar(&g, m));
            }
        }
        ratios.map(|v| {
            let n = v.len() as f64;
            let mean = v.iter().sum::<f64>() / n;
            let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
            (mean, (var / n).sqrt())
        })
    }

    #[test]
    fn the_detrend_lowers_long_tau_allan_variance_as_documented() {
        // methods.md 12.4: -5 % at 1024 s, -17 % at 2048 s (independent Python check); 100
        // seeds here gave 0.949 +- 0.006 and 0.823 +- 0.018. The
        // per-seed ratio scatters by ~3 % / ~10 %; 8 seeds give ~1 % / ~4 % standard errors.
        let [(r1, e1), (r2, e2)] = detrend_avar_ratio(8);
        assert!(r1 < 1.0 && r2 < r1, "{r1} {r2}");
        assert!((r1 - 0.95).abs() < 4.0 * e1 + 0.02, "1024 s: {r1} +- {e1}");
        assert!((r2 - 0.83).abs() < 4.0 * e2 + 0.03, "2048 s: {r2} +- {e2}");
    }

    #[test]
    #[ignore = "pitfall 12.4 over 100 seeds (fast in release)"]
    fn the_detrend_lowers_long_tau_allan_variance_as_documented_over_many_seeds() {
        let [(r1, e1), (r2, e2)] = detrend_avar_ratio(100);
        eprintln!("1024 s: {r1} +- {e1}; 2048 s: {r2} +- {e2}");
        assert!((r1 - 0.95).abs() < 3.0 * e1 + 0.01, "1024 s: {r1} +- {e1}");
        assert!((r2 - 0.83).abs() < 3.0 * e2 + 0.02, "2048 s: {r2} +- {e2}");
    }

    #[test]
    fn the_last_reader_writes_the_residual_over_the_signal_with_the_same_bits() {
        let fs = 10.0;
        let time: Vec<f64> = (1..=5_000).map(|k| f64::from(k) / fs).collect();
        let g: Vec<f64> = time
            .iter()
            .map(|&t| 0.3 + 1e-3 * t + (0.37 * t).sin())
            .collect();
        let params = "columns = [\"g\"]\norder = 3";
        let (copied, _) = run_stage(&factory(), params, &[table(&time, &g, fs, None)]).unwrap();
        let input = table(&time, &g, fs, None);
        let signal = input.f64_column("g").unwrap().as_ptr();
        let (owned, _) = run_stage_owned(&factory(), params, vec![input]).unwrap();
        let residual = owned[0].f64_column("g").unwrap();
        assert!(std::ptr::eq(residual.as_ptr(), signal), "written in place");
        let bits = |t: &Table| f64_bits(t, "g");
        assert_eq!(bits(&owned[0]), bits(&copied[0]));
        assert_eq!(owned[0].schema(), copied[0].schema());
        assert_eq!(owned[0].f64_values("other").unwrap(), vec![1.5; time.len()]);
        // A signal someone else still holds is left as it was.
        let input = table(&time, &g, fs, None);
        let held = input.clone();
        let (owned, _) = run_stage_owned(&factory(), params, vec![input]).unwrap();
        assert_eq!(bits(&owned[0]), bits(&copied[0]));
        assert_eq!(held.f64_values("g").unwrap(), g);
    }

    #[test]
    fn revolution_blocks_skip_incomplete_revolutions_but_detrend_every_row() {
        // 100 rows per revolution, the first revolution cut to 40 rows, 2 rows lost in rev 5.
        let fs = 100.0;
        let mut time = Vec::new();
        let mut rev = Vec::new();
        for k in 60..3000u32 {
            if k == 520 || k == 521 {
                continue;
            }
            time.push(f64::from(k) / fs);
            rev.push(k / 100);
        }
        let g: Vec<f64> = time.iter().map(|t| 2.0 + 0.5 * t).collect();
        let (out, warnings) = run_stage(
            &factory(),
            "columns = [\"g\"]\nrevolutions = 2\norder = 1",
            &[table(&time, &g, fs, Some(&rev))],
        )
        .unwrap();
        // Revolutions 1..29 complete; blocks (1,2), (3,4), ... (27,28); 29 is left over.
        assert_eq!(out[1].num_rows(), 14);
        assert!(
            warnings
                .iter()
                .any(|w| w.contains("outside complete blocks")),
            "{warnings:?}"
        );
        let r = out[0].f64_values("g").unwrap();
        assert!(r.iter().all(|x| x.abs() < 1e-10));
        let bt = out[1].f64_values("time").unwrap();
        assert!((bt[0] - 1.995).abs() < 1e-9, "{}", bt[0]);
    }

    #[test]
    fn bad_parameters_and_inputs_are_errors() {
        let time: Vec<f64> = (1..=100).map(f64::from).collect();
        let t = table(&time, &time, 1.0, None);
        let e = run_stage(
            &factory(),
            "period_s = 6.0\nrevolutions = 2",
            std::slice::from_ref(&t),
        )
        .unwrap_err();
        assert!(e.contains("revolutions"), "{e}");
        let e = run_stage(&factory(), "period_s = 2.5", std::slice::from_ref(&t)).unwrap_err();
        assert!(e.contains("whole number of samples"), "{e}");
        let e = run_stage(&factory(), "revolutions = 3", std::slice::from_ref(&t)).unwrap_err();
        assert!(e.contains("missing column `revolution`"), "{e}");
        let e =
            run_stage(&factory(), "columns = [\"nope\"]", std::slice::from_ref(&t)).unwrap_err();
        assert!(e.contains("nope"), "{e}");
        // 100 s in 6 s blocks: 16 blocks; order 20 needs 22.
        let e = run_stage(&factory(), "order = 20", &[t]).unwrap_err();
        assert!(e.contains("too few"), "{e}");
    }
}
