//! `revolution`: cuts a rotating record into whole revolutions of the turntable.

use std::sync::Arc;

use arrow::array::{ArrayRef, BooleanArray, Float64Array, RecordBatch, UInt32Array, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sagnac_engine::schema::{field, require_column, sample_rate};
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use crate::columns::unit_in;
use crate::kernels::angle::{unwrap_in_place, winding, wrap_in_turn, wrap_tau};
use crate::kernels::revolution::{Revolution, RevolutionCut, cut_revolutions};
use crate::kernels::rounding;
use crate::kernels::scan::first_non_finite;
use crate::units::{Kind, Unit};

/// What happens to rows that are in no complete revolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Incomplete {
    /// Left out of the output (rest, spin-up to the first boundary, the end, reversals).
    #[default]
    Drop,
    /// Kept with a null `revolution`.
    Keep,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RevolutionParams {
    #[serde(default = "default_angle")]
    pub angle: String,
    #[serde(default = "default_time")]
    pub time: String,
    #[serde(default = "default_tolerance")]
    pub tolerance_deg: f64,
    #[serde(default)]
    pub incomplete: Incomplete,
    #[serde(default = "default_rate_tolerance")]
    pub rate_tolerance: f64,
}

fn default_rate_tolerance() -> f64 {
    0.01
}

fn default_angle() -> String {
    "table_angle".into()
}

fn default_time() -> String {
    "time".into()
}

fn default_tolerance() -> f64 {
    0.01
}

/// Output column names.
pub const REVOLUTION: &str = "revolution";
pub const THETA: &str = "theta";

pub fn factory() -> TypedFactory<RevolutionParams> {
    let doc = StageDoc {
        kind: "revolution".into(),
        summary: "Cuts the record into whole turntable revolutions: adds `revolution` (UInt32) and `theta` (the table angle in rad, [0, 2 pi)); a revolution runs from one crossing of the table's zero to the next in the same direction without turning back. Rows in no complete revolution (rest, the partial first and last turns, the turns around a reversal) are dropped or kept, and counted.".into(),
        params: vec![
            ParamDoc::optional("angle", "string", "\"table_angle\"", "table angle column (deg or rad; wrapped or unwrapped), normally the delay-compensated angle from `sync`"),
            ParamDoc::optional("time", "string", "\"time\"", "time column"),
            ParamDoc::optional("tolerance_deg", "float", "0.01", "backward step tolerated inside a revolution (encoder noise); a larger one is a turn back and makes the revolution incomplete").unit("deg"),
            ParamDoc::optional("incomplete", "\"drop\" | \"keep\"", "\"drop\"", "rows in no complete revolution: left out, or kept with a null `revolution`"),
            ParamDoc::optional("rate_tolerance", "float", "0.01", "a whole revolution whose mean rate differs from the median revolution rate (absolute) by more than this fraction is unsteady (spin-up, slow-down) and treated like an incomplete one: the gyro outputs carry the table rate, so such a turn would be a step in every later stage; a large value keeps them"),
        ],
        inputs: vec![PortDoc::new("in", "a record with a time and a table-angle column")],
        optional_inputs: 0,
        outputs: vec![
            PortDoc::new("main", "the input rows (all columns unchanged) plus `revolution` and `theta`"),
            PortDoc::new("segments", "one row per complete revolution: `revolution, start_row, end_row (exclusive), start_time, duration, mean_rate (deg/s, signed), rows, missing_rows, reversed` (rows of the input; times interpolated at the zero crossings)"),
        ],
        example: "[stages.revolution]\ntype = \"revolution\"\ninputs = [\"sync\"]\nparams = { angle = \"table_angle\" }\n".into(),
    };
    TypedFactory::new(doc, |p: RevolutionParams, _ctx: &CreateCtx| {
        if !(p.rate_tolerance.is_finite() && p.rate_tolerance > 0.0) {
            return Err(vec![ParamError::new(
                "rate_tolerance",
                "must be a positive fraction (e.g. 0.01)",
            )]);
        }
        if !(p.tolerance_deg.is_finite() && p.tolerance_deg >= 0.0) {
            return Err(vec![ParamError::new(
                "tolerance_deg",
                "must be a non-negative number of degrees",
            )]);
        }
        Ok(Box::new(RevolutionStage { params: p }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct RevolutionStage {
    params: RevolutionParams,
}

fn segments_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new(REVOLUTION, DataType::UInt32, false),
        Field::new("start_row", DataType::UInt64, false),
        Field::new("end_row", DataType::UInt64, false),
        field("start_time", DataType::Float64, Some("s")),
        field("duration", DataType::Float64, Some("s")),
        field("mean_rate", DataType::Float64, Some("deg/s")),
        Field::new("rows", DataType::UInt64, false),
        Field::new("missing_rows", DataType::UInt64, false),
        Field::new("reversed", DataType::Boolean, false),
    ]))
}

impl RevolutionStage {
    fn check(&self, schema: &Schema) -> Result<Unit, PlanError> {
        let mut errors = Vec::new();
        let mut unit = None;
        match require_column(
            schema,
            &self.params.angle,
            &[DataType::Float64],
            Some("angle"),
        ) {
            Ok(f) => match unit_in(f, &[Kind::Angle], "angle") {
                Ok(u) => unit = Some(u),
                Err(e) => errors.push(e),
            },
            Err(e) => errors.push(e),
        }
        if let Err(e) = require_column(
            schema,
            &self.params.time,
            &[DataType::Float64],
            Some("time"),
        ) {
            errors.push(e);
        }
        for name in [REVOLUTION, THETA] {
            if schema.field_with_name(name).is_ok() {
                errors.push(PlanError::invalid(format!(
                    "the input already has a `{name}` column; `revolution` would add a second one"
                )));
            }
        }
        PlanError::collect(errors)?;
        Ok(unit.expect("checked"))
    }

    fn main_schema(&self, input: &Schema) -> SchemaRef {
        let mut fields: Vec<Field> = input.fields().iter().map(|f| f.as_ref().clone()).collect();
        fields.push(Field::new(
            REVOLUTION,
            DataType::UInt32,
            self.params.incomplete == Incomplete::Keep,
        ));
        fields.push(field(THETA, DataType::Float64, Some("rad")));
        Arc::new(Schema::new_with_metadata(fields, input.metadata().clone()))
    }
}

impl Stage for RevolutionStage {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        self.check(&inputs[0])?;
        Ok(
            StagePlan::new(vec![self.main_schema(&inputs[0]), segments_schema()])
                .needs(vec![Needs::Columns {
                    columns: vec![self.params.angle.clone(), self.params.time.clone()],
                    passthrough: true,
                }])
                .whole_series(),
        )
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = &inputs[0];
        let unit = self
            .check(input.schema())
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let time = input.f64_column(&self.params.time)?;
        let mut theta: Vec<f64> = input
            .f64_column(&self.params.angle)?
            .iter()
            .map(|a| a * unit.si)
            .collect();
        if let Some(i) = first_non_finite(&theta) {
            return Err(StageError::data(format!(
                "`{}` is not finite at row {i}",
                self.params.angle
            )));
        }
        unwrap_in_place(&time, &mut theta, std::f64::consts::TAU);
        let mut cut = cut_revolutions(&theta, &time, self.params.tolerance_deg.to_radians());
        let unsteady = drop_unsteady(&mut cut, self.params.rate_tolerance);
        if cut.revolutions.is_empty() {
            return Err(StageError::data(format!(
                "no complete revolution in {} rows: the table angle `{}` never turns a whole revolution between two crossings of zero",
                time.len(),
                self.params.angle
            )));
        }
        report(&cut, ctx, &self.params);
        if unsteady > 0 {
            let (what, were) = if unsteady == 1 {
                ("whole revolution was", "it was")
            } else {
                ("whole revolutions were", "they were")
            };
            ctx.warn(format!(
                "{unsteady} {what} more than {} % off the median rate (spin-up, slow-down); {were} treated as incomplete",
                100.0 * self.params.rate_tolerance
            ));
        }
        let fs = sample_rate(input.schema());
        let main = self.main_table(input, &cut, &theta, ctx.batch_rows)?;
        let segments = segments_table(&cut, &time, fs, ctx.batch_rows)?;
        Ok(vec![main, segments])
    }
}

fn report(cut: &RevolutionCut, ctx: &ExecCtx, p: &RevolutionParams) {
    if cut.incomplete_rows > 0 {
        let what = match p.incomplete {
            Incomplete::Drop => "dropped",
            Incomplete::Keep => "kept with a null revolution",
        };
        ctx.warn(format!(
            "{} rows in {} stretches are in no complete revolution (rest, partial first/last turn, reversals) and were {what}",
            cut.incomplete_rows, cut.incomplete_runs
        ));
    }
    if cut.reversals > 0 {
        ctx.warn(format!(
            "the rotation reverses {} times; the revolutions around each reversal are incomplete",
            cut.reversals
        ));
    }
}

impl RevolutionStage {
    /// The output rows as zero-copy slices of the input batches, plus the two new columns.
    fn main_table(
        &self,
        input: &Table,
        cut: &RevolutionCut,
        theta: &[f64],
        batch_rows: usize,
    ) -> Result<Table, StageError> {
        const NONE: u32 = u32::MAX;
        let schema = self.main_schema(input.schema());
        let n = theta.len();
        let index = |i: usize| {
            u32::try_from(i)
                .ok()
                .filter(|&i| i != NONE)
                .ok_or_else(|| StageError::data("more than 4e9 revolutions"))
        };
        // The wrapped angle and the revolution of every kept row, each in one buffer sliced
        // along the output batches, so that later stages read them whole without a copy.
        // Kept revolutions (the usual case) are wrapped in their own turn, known for all their
        // rows; kept incomplete rows have their turns found row by row and a null revolution.
        let (ranges, kept, revolution) = match self.params.incomplete {
            Incomplete::Drop => {
                let ranges: Vec<(usize, usize)> = cut
                    .revolutions
                    .iter()
                    .map(|r| (r.start_row, r.end_row))
                    .collect();
                let rows = cut.revolutions.iter().map(Revolution::rows).sum();
                let (mut kept, mut revolution) =
                    (Vec::with_capacity(rows), Vec::with_capacity(rows));
                for (i, r) in cut.revolutions.iter().enumerate() {
                    let turn = winding(theta[r.start_row]);
                    kept.extend(
                        theta[r.start_row..r.end_row]
                            .iter()
                            .map(|&a| wrap_in_turn(a, turn)),
                    );
                    revolution.extend(std::iter::repeat_n(index(i)?, r.rows()));
                }
                (merge_adjacent(&ranges), kept, UInt32Array::from(revolution))
            }
            Incomplete::Keep => {
                let mut revolution: Vec<Option<u32>> = vec![None; n];
                for (i, r) in cut.revolutions.iter().enumerate() {
                    revolution[r.start_row..r.end_row].fill(Some(index(i)?));
                }
                let kept = theta.iter().map(|&a| wrap_tau(a)).collect();
                (vec![(0, n)], kept, UInt32Array::from(revolution))
            }
        };
        let kept = Float64Array::from(kept);
        let mut kept_offset = 0;
        let mut batches = Vec::new();
        let mut offset = 0;
        for batch in input.batches() {
            let (b0, b1) = (offset, offset + batch.num_rows());
            offset = b1;
            for &(s, e) in &ranges {
                let (s, e) = (s.max(b0), e.min(b1));
                if s >= e {
                    continue;
                }
                for start in (s..e).step_by(batch_rows.max(1)) {
                    let end = (start + batch_rows.max(1)).min(e);
                    let slice = batch.slice(start - b0, end - start);
                    let mut columns: Vec<ArrayRef> = slice.columns().to_vec();
                    columns.push(Arc::new(revolution.slice(kept_offset, end - start)));
                    columns.push(Arc::new(kept.slice(kept_offset, end - start)));
                    kept_offset += end - start;
                    batches.push(RecordBatch::try_new(schema.clone(), columns)?);
                }
            }
        }
        Ok(Table::new(schema, batches)?)
    }
}

/// Moves revolutions whose rate is off the median by more than `tolerance` (relative) to the
/// incomplete rows; returns how many.
fn drop_unsteady(cut: &mut RevolutionCut, tolerance: f64) -> usize {
    let mut periods: Vec<f64> = cut.revolutions.iter().map(Revolution::duration).collect();
    if periods.is_empty() {
        return 0;
    }
    let typical = crate::kernels::spectrum::median(&mut periods);
    let before = cut.revolutions.len();
    let mut kept = Vec::with_capacity(before);
    let mut previous_dropped_end: Option<usize> = None;
    for r in cut.revolutions.drain(..) {
        if (typical / r.duration() - 1.0).abs() <= tolerance {
            kept.push(r);
        } else {
            cut.incomplete_rows += r.rows();
            // A run of incomplete rows grows unless this turn touches one already counted.
            let touches = previous_dropped_end == Some(r.start_row)
                || kept
                    .last()
                    .is_none_or(|k: &Revolution| k.end_row != r.start_row);
            if !touches {
                cut.incomplete_runs += 1;
            }
            previous_dropped_end = Some(r.end_row);
        }
    }
    cut.revolutions = kept;
    before - cut.revolutions.len()
}

fn merge_adjacent(ranges: &[(usize, usize)]) -> Vec<(usize, usize)> {
    let mut out: Vec<(usize, usize)> = Vec::new();
    for &(s, e) in ranges {
        match out.last_mut() {
            Some(last) if last.1 == s => last.1 = e,
            _ => out.push((s, e)),
        }
    }
    out
}

fn segments_table(
    cut: &RevolutionCut,
    time: &[f64],
    fs: Option<f64>,
    batch_rows: usize,
) -> Result<Table, StageError> {
    let revs = &cut.revolutions;
    let missing = |r: &Revolution| -> u64 {
        let Some(fs) = fs else { return 0 };
        (r.start_row + 1..r.end_row)
            .map(|i| rounding::nearest((time[i] - time[i - 1]) * fs) as u64)
            .map(|steps| steps.saturating_sub(1))
            .sum()
    };
    let first_dir = revs.first().map_or(1, |r| r.direction);
    let columns: Vec<ArrayRef> = vec![
        Arc::new(UInt32Array::from_iter_values(
            (0..revs.len()).map(|i| u32::try_from(i).unwrap_or(u32::MAX)),
        )),
        Arc::new(UInt64Array::from_iter_values(
            revs.iter().map(|r| r.start_row as u64),
        )),
        Arc::new(UInt64Array::from_iter_values(
            revs.iter().map(|r| r.end_row as u64),
        )),
        Arc::new(Float64Array::from_iter_values(
            revs.iter().map(|r| r.start_time),
        )),
        Arc::new(Float64Array::from_iter_values(
            revs.iter().map(Revolution::duration),
        )),
        Arc::new(Float64Array::from_iter_values(
            revs.iter()
                .map(|r| f64::from(r.direction) * 360.0 / r.duration()),
        )),
        Arc::new(UInt64Array::from_iter_values(
            revs.iter().map(|r| r.rows() as u64),
        )),
        Arc::new(UInt64Array::from_iter_values(revs.iter().map(missing))),
        Arc::new(BooleanArray::from(
            revs.iter()
                .map(|r| r.direction != first_dir)
                .collect::<Vec<_>>(),
        )),
    ];
    Ok(Table::from_columns(
        segments_schema(),
        &columns,
        batch_rows,
    )?)
}
