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
use crate::kernels::motion::encoder_step;
use crate::kernels::revolution::{Revolution, RevolutionCut, cut_revolutions};
use crate::kernels::rounding;
use crate::kernels::scan::first_non_finite;
use crate::kernels::steady::{SteadyCut, SteadyOptions, Stretch, steady_revolutions};
use crate::signal::sync::SOURCE_COLUMN_KEY;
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
    #[serde(default)]
    pub rate_tolerance: RateTolerance,
    #[serde(default = "default_steady_sigmas")]
    pub steady_sigmas: f64,
    #[serde(default = "default_min_revolutions")]
    pub min_revolutions: usize,
    #[serde(default)]
    pub stretches: Stretches,
}

/// Which steady stretches are kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stretches {
    /// Those at the rate (and direction) of the stretch with the most revolutions.
    #[default]
    OneRate,
    /// Every steady stretch, whatever its rate.
    All,
}

/// `rate_tolerance`: measured from the record (`"auto"`) or a fixed fraction.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum RateTolerance {
    Named(String),
    Fixed(f64),
}

impl Default for RateTolerance {
    fn default() -> Self {
        Self::Named("auto".into())
    }
}

fn default_steady_sigmas() -> f64 {
    5.0
}

fn default_min_revolutions() -> usize {
    3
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
/// Column of `segments`: the steady stretch a revolution belongs to.
pub const STRETCH: &str = "stretch";

pub fn factory() -> TypedFactory<RevolutionParams> {
    let doc = StageDoc {
        kind: "revolution".into(),
        summary: "Cuts the record into whole turntable revolutions: adds `revolution` (UInt32) and `theta` (the table angle in rad, [0, 2 pi)); a revolution runs from one crossing of the table's zero to the next in the same direction without turning back. Rows in no complete revolution (rest, the partial first and last turns, the turns around a reversal) are dropped or kept, and counted.".into(),
        params: vec![
            ParamDoc::optional("angle", "string", "\"table_angle\"", "table angle column (deg or rad; wrapped or unwrapped), normally the delay-compensated angle from `sync`"),
            ParamDoc::optional("time", "string", "\"time\"", "time column"),
            ParamDoc::optional("tolerance_deg", "float", "0.01", "backward step tolerated inside a revolution (encoder noise); a larger one is a turn back and makes the revolution incomplete").unit("deg"),
            ParamDoc::optional("incomplete", "\"drop\" | \"keep\"", "\"drop\"", "rows in no complete revolution: left out, or kept with a null `revolution`"),
            ParamDoc::optional("rate_tolerance", "\"auto\" | float", "\"auto\"", "a whole revolution is kept only when the table turned it at its steady rate: its period within this fraction of the median period of its stretch of adjacent revolutions. auto: `steady_sigmas` robust standard deviations of the record's own revolution-to-revolution period scatter (1.4826 MAD of consecutive relative period differences over sqrt 2: encoder noise, table jitter and rate instability together), at least the period error that moves one turn's angle by a hundredth of a pulse (0.01 w / 360 deg, w the smallest pulse weight of the file metadata, 1 arcsec without one), and at least the two encoder steps by which rounding can move a period (2 q / 360 deg, q the smallest step of the recorded angle: of the column `sync` compensated when the angle is its output). Each tilted gyro carries the table rate (124 713 deg/h at 60 deg/s), so a turn 1e-5 slow is a 1.2 deg/h step in its block mean: a revolution that overlaps a spin-up, slow-down or rate change by more than a sample or two is dropped, for any start angle"),
            ParamDoc::optional("steady_sigmas", "float", "5", "with `rate_tolerance = \"auto\"`: the tolerance in robust standard deviations of the period (5: a plateau revolution of Gaussian scatter is lost with probability 6e-7)"),
            ParamDoc::optional("stretches", "\"one_rate\" | \"all\"", "\"one_rate\"", "one_rate: only the steady stretches at the signed rate of the longest one are kept (the others are dropped and named with their times and rates): each tilted gyro's table-rate part differs between rates and directions, and a later stage that fits one constant (harmonic_fit, detrend) would see a step; all: every steady stretch (for procedures that compare rates)"),
            ParamDoc::optional("min_revolutions", "integer", "3", "a steady stretch (adjacent revolutions, one direction, consecutive periods within the tolerance) needs this many steady revolutions; on a ramp every revolution has a new rate and none is kept. Plateau changes, pauses and reversals make separate stretches (column `stretch` of `segments`)"),
        ],
        inputs: vec![PortDoc::new("in", "a record with a time and a table-angle column")],
        optional_inputs: 0,
        outputs: vec![
            PortDoc::new("main", "the input rows (all columns unchanged) plus `revolution` and `theta`"),
            PortDoc::new("segments", "one row per complete revolution: `revolution, start_row, end_row (exclusive), start_time, duration, mean_rate (deg/s, signed), rows, missing_rows, reversed, stretch` (rows of the input; times interpolated at the zero crossings; `stretch` is the index of its steady stretch among all the stretches found, in time order, so a dropped stretch leaves its number unused)"),
        ],
        example: "[stages.revolution]\ntype = \"revolution\"\ninputs = [\"sync\"]\nparams = { angle = \"table_angle\" }\n".into(),
    };
    TypedFactory::new(doc, |p: RevolutionParams, _ctx: &CreateCtx| {
        let mut errors = Vec::new();
        let fixed = match &p.rate_tolerance {
            RateTolerance::Named(s) if s == "auto" => None,
            RateTolerance::Fixed(f) if f.is_finite() && *f > 0.0 => Some(*f),
            _ => {
                errors.push(ParamError::new(
                    "rate_tolerance",
                    "use \"auto\" or a positive fraction (e.g. 1e-5)",
                ));
                None
            }
        };
        if !(p.steady_sigmas.is_finite() && p.steady_sigmas > 0.0) {
            errors.push(ParamError::new("steady_sigmas", "must be > 0"));
        }
        if p.min_revolutions == 0 {
            errors.push(ParamError::new("min_revolutions", "must be at least 1"));
        }
        if !(p.tolerance_deg.is_finite() && p.tolerance_deg >= 0.0) {
            errors.push(ParamError::new(
                "tolerance_deg",
                "must be a non-negative number of degrees",
            ));
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(RevolutionStage {
            params: p,
            fixed_tolerance: fixed,
        }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct RevolutionStage {
    params: RevolutionParams,
    fixed_tolerance: Option<f64>,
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
        Field::new(STRETCH, DataType::UInt32, false),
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

    /// The column whose rounding the angle carries: the recorded angle that `sync`
    /// interpolated into it (its field metadata names it), when the input has it as a Float64
    /// angle, or the angle itself.
    fn rounding_column(&self, schema: &Schema) -> String {
        schema
            .field_with_name(&self.params.angle)
            .ok()
            .and_then(|f| f.metadata().get(SOURCE_COLUMN_KEY))
            .filter(|source| {
                schema.field_with_name(source).is_ok_and(|f| {
                    f.data_type() == &DataType::Float64
                        && unit_in(f, &[Kind::Angle], "angle").is_ok()
                })
            })
            .cloned()
            .unwrap_or_else(|| self.params.angle.clone())
    }

    /// The encoder's rounding step in deg, as seen in the recorded angle (0 when it shows
    /// none): see [`SteadyOptions::floor_for_encoder`].
    fn encoder_step_deg(&self, input: &Table) -> Result<f64, StageError> {
        let name = self.rounding_column(input.schema());
        let field = input.schema().field_with_name(&name).expect("planned");
        let unit = unit_in(field, &[Kind::Angle], "angle")
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let to_deg = unit.si.to_degrees();
        let deg: Vec<f64> = input
            .f64_column(&name)?
            .iter()
            .map(|a| a * to_deg)
            .collect();
        Ok(encoder_step(&deg))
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
                    columns: {
                        let mut c = vec![self.params.angle.clone(), self.params.time.clone()];
                        let rounding = self.rounding_column(&inputs[0]);
                        if rounding != self.params.angle {
                            c.push(rounding);
                        }
                        c
                    },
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
        let whole = cut_revolutions(&theta, &time, self.params.tolerance_deg.to_radians());
        let options = SteadyOptions {
            sigmas: self.params.steady_sigmas,
            floor: SteadyOptions::floor_for_pulse(smallest_pulse_arcsec(input.schema())).max(
                SteadyOptions::floor_for_encoder(self.encoder_step_deg(input)?),
            ),
            fixed: self.fixed_tolerance,
            min_revolutions: self.params.min_revolutions,
        };
        let verdict = steady_revolutions(&whole.revolutions, &options);
        let kept = kept_stretches(&verdict, self.params.stretches);
        let steady = SteadyRevolutions::new(&whole.revolutions, &verdict, &kept, time.len());
        if steady.cut.revolutions.is_empty() {
            return Err(StageError::data(if whole.revolutions.is_empty() {
                format!(
                    "no complete revolution in {} rows: the table angle `{}` never turns a whole revolution between two crossings of zero",
                    time.len(),
                    self.params.angle
                )
            } else {
                format!(
                    "none of the {} whole revolutions of `{}` belongs to a steady stretch of at least {} revolutions at one rate (periods within {:.2e} of each other): the table never held its rate",
                    whole.revolutions.len(),
                    self.params.angle,
                    self.params.min_revolutions,
                    verdict.tolerance
                )
            }));
        }
        report(
            &whole.revolutions,
            &verdict,
            &steady,
            &time,
            ctx,
            &self.params,
        );
        let cut = steady.cut;
        let fs = sample_rate(input.schema());
        let main = self.main_table(input, &cut, &theta, ctx.batch_rows)?;
        let segments = segments_table(&cut, &steady.stretch, &time, fs, ctx.batch_rows)?;
        Ok(vec![main, segments])
    }
}

/// The steady revolutions as a cut, with the rows left out recounted.
struct SteadyRevolutions {
    cut: RevolutionCut,
    /// Per kept revolution: its steady stretch.
    stretch: Vec<u32>,
    /// Row ranges in no kept revolution.
    left_out: Vec<(usize, usize)>,
    /// Per stretch of the verdict: kept.
    kept: Vec<bool>,
}

impl SteadyRevolutions {
    fn new(revs: &[Revolution], verdict: &SteadyCut, kept: &[bool], rows: usize) -> Self {
        let mut cut = RevolutionCut::default();
        let mut stretch = Vec::new();
        for (r, s) in revs.iter().zip(&verdict.stretch_of) {
            if let Some(s) = s.filter(|&s| kept[s]) {
                cut.revolutions.push(*r);
                stretch.push(u32::try_from(s).unwrap_or(u32::MAX));
            }
        }
        let mut left_out = Vec::new();
        let mut next = 0;
        for r in &cut.revolutions {
            if r.start_row > next {
                left_out.push((next, r.start_row));
            }
            next = r.end_row;
        }
        if rows > next {
            left_out.push((next, rows));
        }
        cut.incomplete_rows = left_out.iter().map(|(s, e)| e - s).sum();
        cut.incomplete_runs = left_out.len();
        cut.reversals = cut
            .revolutions
            .windows(2)
            .filter(|w| w[0].direction != w[1].direction)
            .count();
        Self {
            cut,
            stretch,
            left_out,
            kept: kept.to_vec(),
        }
    }
}

/// Signed rate of a stretch, turns/s.
fn stretch_rate(s: &Stretch) -> f64 {
    f64::from(s.direction) / s.period
}

/// Two stretches turn at one rate when their rates agree within three revolution tolerances.
fn same_rate(a: &Stretch, b: &Stretch, tolerance: f64) -> bool {
    (stretch_rate(a) / stretch_rate(b) - 1.0).abs() <= 3.0 * tolerance
}

/// Which of the verdict's stretches are kept.
fn kept_stretches(verdict: &SteadyCut, rule: Stretches) -> Vec<bool> {
    let stretches = &verdict.stretches;
    match rule {
        Stretches::All => vec![true; stretches.len()],
        Stretches::OneRate => {
            let size = |i: usize| verdict.stretch_of.iter().filter(|&&s| s == Some(i)).count();
            let Some(longest) = (0..stretches.len()).max_by_key(|&i| size(i)) else {
                return Vec::new();
            };
            stretches
                .iter()
                .map(|s| same_rate(s, &stretches[longest], verdict.tolerance))
                .collect()
        }
    }
}

/// The smallest pulse weight of the file metadata (kept by `scale`), arcsec; 1 without one.
fn smallest_pulse_arcsec(schema: &Schema) -> f64 {
    schema
        .metadata()
        .get(crate::signal::scale::PULSE_WEIGHT_KEY)
        .and_then(|t| crate::columns::PerColumn::parse_text(t))
        .and_then(|w| w.resolve(1).ok().or_else(|| w.resolve(3).ok()))
        .map(|w| {
            w.into_iter()
                .filter(|x| x.is_finite() && *x > 0.0)
                .fold(f64::INFINITY, f64::min)
        })
        .filter(|w| w.is_finite())
        .unwrap_or(1.0)
}

/// How many time ranges a warning lists before it counts the rest.
const RANGES_SHOWN: usize = 5;

fn list_ranges(ranges: &[String]) -> String {
    let text = ranges[..ranges.len().min(RANGES_SHOWN)].join(", ");
    if ranges.len() > RANGES_SHOWN {
        format!("{text} and {} more", ranges.len() - RANGES_SHOWN)
    } else {
        text
    }
}

fn signed_rate(r: &Revolution) -> f64 {
    f64::from(r.direction) * 360.0 / r.duration()
}

fn report(
    whole: &[Revolution],
    verdict: &SteadyCut,
    steady: &SteadyRevolutions,
    time: &[f64],
    ctx: &ExecCtx,
    p: &RevolutionParams,
) {
    // Whole revolutions that were not steady, by runs of consecutive ones.
    let mut runs: Vec<String> = Vec::new();
    let mut unsteady = 0;
    let mut i = 0;
    while i < whole.len() {
        if verdict.stretch_of[i].is_some() {
            i += 1;
            continue;
        }
        let first = i;
        while i < whole.len() && verdict.stretch_of[i].is_none() {
            i += 1;
        }
        unsteady += i - first;
        let (lo, hi) = whole[first..i]
            .iter()
            .map(signed_rate)
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), r| {
                (a.min(r), b.max(r))
            });
        let turns = if i - first == 1 { "turn" } else { "turns" };
        let rates = if i - first == 1 {
            format!("at {lo:.4} deg/s")
        } else {
            format!("at {lo:.4} to {hi:.4} deg/s")
        };
        runs.push(format!(
            "{:.2}-{:.2} s ({} {turns} {rates})",
            whole[first].start_time,
            whole[i - 1].end_time,
            i - first
        ));
    }
    if unsteady > 0 {
        let how = match p.rate_tolerance {
            RateTolerance::Fixed(_) => "`rate_tolerance`".to_owned(),
            RateTolerance::Named(_) => format!(
                "{} x the measured period scatter {:.2e}, or the floor",
                p.steady_sigmas, verdict.scatter
            ),
        };
        let (what, were) = if unsteady == 1 {
            ("whole revolution was", "was")
        } else {
            ("whole revolutions were", "were")
        };
        ctx.warn(format!(
            "{unsteady} {what} not turned at a steady rate (period off its stretch's median by more than {:.2e}: {how}) and {were} dropped: {}",
            verdict.tolerance,
            list_ranges(&runs)
        ));
    }
    let cut = &steady.cut;
    if cut.incomplete_rows > 0 {
        let what = match p.incomplete {
            Incomplete::Drop => "dropped",
            Incomplete::Keep => "kept with a null revolution",
        };
        let at = |row: usize| time[row.min(time.len() - 1)];
        let ranges: Vec<String> = steady
            .left_out
            .iter()
            .map(|&(s, e)| format!("{:.2}-{:.2} s", at(s), at(e - 1)))
            .collect();
        ctx.warn(format!(
            "{} rows in {} stretch{} are in no steady whole revolution (rest, ramps, partial first/last turn, reversals) and were {what}: {}",
            cut.incomplete_rows,
            cut.incomplete_runs,
            if cut.incomplete_runs == 1 { "" } else { "es" },
            list_ranges(&ranges)
        ));
    }
    if verdict.stretches.len() > 1 {
        let describe = |i: usize| {
            let s = &verdict.stretches[i];
            let turns: Vec<&Revolution> = (s.first..s.end)
                .filter(|&r| verdict.stretch_of[r] == Some(i))
                .map(|r| &whole[r])
                .collect();
            format!(
                "{:.4} deg/s over {:.2}-{:.2} s ({} turns)",
                360.0 * stretch_rate(s),
                turns.first().map_or(f64::NAN, |r| r.start_time),
                turns.last().map_or(f64::NAN, |r| r.end_time),
                turns.len()
            )
        };
        let (kept, dropped): (Vec<usize>, Vec<usize>) =
            (0..verdict.stretches.len()).partition(|&i| steady.kept[i]);
        let kept_text: Vec<String> = kept.iter().map(|&i| describe(i)).collect();
        let text = format!(
            "{} steady stretch{} kept: {}",
            kept.len(),
            if kept.len() == 1 { "" } else { "es" },
            list_ranges(&kept_text)
        );
        let one_rate = kept.iter().all(|&i| {
            same_rate(
                &verdict.stretches[i],
                &verdict.stretches[kept[0]],
                verdict.tolerance,
            )
        });
        if one_rate {
            ctx.note(text);
        } else {
            ctx.warn(format!(
                "{text}; they turn at different rates, so each gyro's table-rate part differs between them: a later stage that fits one constant to all of them sees a step"
            ));
        }
        if !dropped.is_empty() {
            let dropped_text: Vec<String> = dropped.iter().map(|&i| describe(i)).collect();
            ctx.warn(format!(
                "{} steady stretch{} at another rate or direction than the longest one {} dropped (`stretches = \"one_rate\"`): {}",
                dropped.len(),
                if dropped.len() == 1 { "" } else { "es" },
                if dropped.len() == 1 { "was" } else { "were" },
                list_ranges(&dropped_text)
            ));
        }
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
    stretch: &[u32],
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
        Arc::new(UInt32Array::from(stretch.to_vec())),
    ];
    Ok(Table::from_columns(
        segments_schema(),
        &columns,
        batch_rows,
    )?)
}
