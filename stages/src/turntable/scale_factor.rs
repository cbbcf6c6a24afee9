//! `scale_factor`: scale factor versus rotation rate from a turntable sweep (methods.md 2).
//! The stage finds the schedule in the table angle itself ([`detect_schedule`]), takes each
//! pair of + and - moves of whole revolutions at one rate, and reports `K_rel` per pair for
//! every gyro and for the b-frame z virtual gyro, their mean and scatter per rate, and a fit
//! of the lock-in law per gyro.

use std::sync::Arc;

use arrow::array::{ArrayRef, AsArray, Float64Array, StringArray, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use rayon::prelude::*;
use sagnac_engine::schema::{field, require_column};
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;
use std::f64::consts::TAU;

use crate::columns::unit_in;
use crate::kernels::angle::unwrap_in_place;
use crate::kernels::motion::encoder_step;
use crate::kernels::scale_factor::{
    MoveRates, PairScale, correct_for_bias_drift, fit_lock_in, move_rates, pair_scale,
};
use crate::kernels::scan::first_non_finite;
use crate::kernels::schedule::{Schedule, ScheduleOptions, detect_schedule};
use crate::signal::sync::SOURCE_COLUMN_KEY;
use crate::units::Kind;

/// Name of the b-frame z virtual gyro's channel.
pub const VIRTUAL_Z: &str = "z_b";

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScaleFactorParams {
    #[serde(default = "default_columns")]
    pub columns: Vec<String>,
    #[serde(default = "default_time")]
    pub time: String,
    #[serde(default = "default_angle")]
    pub angle: String,
    #[serde(default = "default_tilt")]
    pub tilt_deg: f64,
    #[serde(default = "default_azimuths")]
    pub azimuths_deg: Vec<f64>,
    #[serde(default = "default_true")]
    pub virtual_z: bool,
    #[serde(default)]
    pub reference: Reference,
    #[serde(default = "default_min_plateau")]
    pub min_plateau_s: f64,
    #[serde(default = "default_pair_tolerance")]
    pub pair_tolerance: f64,
    #[serde(default = "default_rest_floor")]
    pub rest_floor_deg_s: f64,
}

/// What `ppm` is relative to.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum Reference {
    /// `"nominal"` (the pulse weight: `ppm = k_rel_ppm`) or `"input"` (the second input).
    Named(String),
    /// A reference `k_rel_ppm` per channel, in the order of the output channels.
    PerChannel(Vec<f64>),
}

impl Default for Reference {
    fn default() -> Self {
        Self::Named("nominal".into())
    }
}

fn default_columns() -> Vec<String> {
    ["gyro_x", "gyro_y", "gyro_z"].map(String::from).to_vec()
}
fn default_time() -> String {
    "time".into()
}
fn default_angle() -> String {
    "table_angle".into()
}
fn default_tilt() -> f64 {
    (1.0 / 3f64.sqrt()).acos().to_degrees()
}
fn default_azimuths() -> Vec<f64> {
    vec![0.0, 120.0, 240.0]
}
fn default_true() -> bool {
    true
}
fn default_min_plateau() -> f64 {
    ScheduleOptions::default().min_plateau_s
}
fn default_pair_tolerance() -> f64 {
    ScheduleOptions::default().pair_rel_tol
}
fn default_rest_floor() -> f64 {
    ScheduleOptions::default().rest_floor_deg_s
}

pub fn factory() -> TypedFactory<ScaleFactorParams> {
    let doc = StageDoc {
        kind: "scale_factor".into(),
        summary: "Scale factor versus rotation rate (methods.md 2): finds rest, ramps, plateaus, the whole revolutions of each move and the pairs of + and - moves at one rate in the table angle, then K_rel = (w+ - w-) / (cos(alpha) (W+ - W-)) per pair for each gyro and the b-frame z virtual gyro (bias and Earth rate cancel), with an uncertainty from the record itself (the per-revolution scatter within each move, and the bias's drift between the moves from the pairs' bias estimates), the mean and scatter per rate, and the lock-in law fitted per gyro. Moves it cannot pair are named with their times.".into(),
        params: vec![
            ParamDoc::optional("columns", "[string]", "[\"gyro_x\", \"gyro_y\", \"gyro_z\"]", "the three gyro columns (a rate or an angle increment per row: `scale` them from pulses), in the order of `azimuths_deg`"),
            ParamDoc::optional("time", "string", "\"time\"", "time column"),
            ParamDoc::optional("angle", "string", "\"table_angle\"", "the inner angle, any angle unit, wrapped (a recorded angle, unwrapped here) or not (`sync`'s delay-compensated `table_angle`); a constant delay cancels over whole revolutions at constant rate"),
            ParamDoc::optional("tilt_deg", "float", "54.7356", "tilt of each gyro input axis from the rotation axis (cos of it divides K_rel)").unit("deg"),
            ParamDoc::optional("azimuths_deg", "[float]", "[0, 120, 240]", "azimuth of each gyro axis about the rotation axis (for the virtual gyro)").unit("deg"),
            ParamDoc::optional("virtual_z", "bool", "true", "also the b-frame z virtual gyro (channel `z_b`): the mean of the three gyros along the axis, free of the tilt sensitivity (methods.md 2)"),
            ParamDoc::optional("reference", "\"nominal\" | \"input\" | [float]", "\"nominal\"", "what `ppm` is relative to: the nominal pulse weight (ppm = k_rel_ppm), the second input (a `scale_factor` result of the dithered mode, its `runs` or `rates`: per channel the mean of its k_rel_ppm or mean_ppm), or one reference k_rel_ppm per output channel"),
            ParamDoc::optional("min_plateau_s", "float", "2", "shortest steady rate that counts as a move").unit("s"),
            ParamDoc::optional("pair_tolerance", "float", "1e-3", "relative agreement of the rates of a pair's two moves and of the pairs at one rate"),
            ParamDoc::optional("rest_floor_deg_s", "float", "0.05", "rates within this (plus the angle noise's rate error) of zero are rest").unit("deg/s"),
        ],
        inputs: vec![
            PortDoc::new("in", "a recording after `sync`: time, the gyro columns and the compensated table angle"),
            PortDoc::new("reference", "optional: a `scale_factor` result (runs or rates) of the same gyros in dithered mode, with `reference = \"input\"`"),
        ],
        optional_inputs: 1,
        outputs: vec![
            PortDoc::new("runs", "one row per pair and channel: `channel, rate_dps` (measured mean table rate of the pair, deg/s), `run` (1-based repetition at that rate), `revolutions`, `k_rel, k_rel_std, k_rel_ppm = (k_rel - 1) 1e6, k_rel_ppm_std, ppm` (against the reference) `, ppm_std, start_time, end_time` (s), `bias_deg_h` (the pair's bias estimate: bias plus Earth rate on the channel), `drift_correction_ppm` (the bias drift between its moves, taken out)"),
            PortDoc::new("rates", "one row per rate and channel: `channel, rate_dps, runs, mean_ppm, std_ppm` (sample std over the runs; null with one run), `se_ppm` (std over sqrt(runs), and at least the runs' own sigmas' combination), `lo_ppm, hi_ppm` (mean -+ the run scatter std, or -+ se_ppm with one run: for a plot)"),
            PortDoc::new("lock_in", "one row per channel: the fit ppm = c - 1e6 W_L^2 / (2 W_in^2) over the rates (W_in = table rate times cos(tilt)), weighted by se_ppm: `channel, lock_in_dps, lock_in_std_dps, offset_ppm, offset_std_ppm, chi2, dof` (W_L = 0 with a one-sigma upper bound as std when the fitted square is not positive; no row with fewer than 3 rates)"),
            PortDoc::new("curve", "the fitted law for a plot: `channel, rate_dps, ppm_fit`, 100 rates from the lowest to the highest measured"),
        ],
        example: "[stages.sf]\ntype = \"scale_factor\"\ninputs = [\"sync\"]\n".into(),
    };
    TypedFactory::new(doc, |p: ScaleFactorParams, _ctx: &CreateCtx| {
        let mut errors = Vec::new();
        if p.columns.len() != 3 {
            errors.push(ParamError::new("columns", "needs the three gyro columns"));
        }
        if p.azimuths_deg.len() != p.columns.len() {
            errors.push(ParamError::new(
                "azimuths_deg",
                "needs one azimuth per column",
            ));
        }
        if !(p.tilt_deg.is_finite() && p.tilt_deg > 0.0 && p.tilt_deg < 90.0) {
            errors.push(ParamError::new("tilt_deg", "must be in (0, 90) degrees"));
        }
        let opts = ScheduleOptions {
            min_plateau_s: p.min_plateau_s,
            pair_rel_tol: p.pair_tolerance,
            rest_floor_deg_s: p.rest_floor_deg_s,
            ..ScheduleOptions::default()
        };
        if !(p.min_plateau_s.is_finite() && p.min_plateau_s >= 0.0) {
            errors.push(ParamError::new("min_plateau_s", "must be >= 0"));
        }
        if !(p.pair_tolerance.is_finite() && p.pair_tolerance > 0.0 && p.pair_tolerance < 1.0) {
            errors.push(ParamError::new("pair_tolerance", "must be in (0, 1)"));
        }
        if !(p.rest_floor_deg_s.is_finite() && p.rest_floor_deg_s >= 0.0) {
            errors.push(ParamError::new("rest_floor_deg_s", "must be >= 0"));
        }
        let channels = p.columns.len() + usize::from(p.virtual_z);
        match &p.reference {
            Reference::Named(s) if s == "nominal" || s == "input" => {}
            Reference::PerChannel(v) if v.len() == channels && v.iter().all(|x| x.is_finite()) => {}
            Reference::PerChannel(v) => errors.push(ParamError::new(
                "reference",
                format!(
                    "needs one finite k_rel_ppm per output channel ({channels}: the gyros{}), got {}",
                    if p.virtual_z { " and z_b" } else { "" },
                    v.len()
                ),
            )),
            Reference::Named(s) => errors.push(ParamError::new(
                "reference",
                format!("`{s}`: use \"nominal\", \"input\" or one number per channel"),
            )),
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(ScaleFactorStage { params: p, opts }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct ScaleFactorStage {
    params: ScaleFactorParams,
    opts: ScheduleOptions,
}

fn runs_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("channel", DataType::Utf8, false),
        field("rate_dps", DataType::Float64, Some("deg/s")),
        Field::new("run", DataType::UInt32, false),
        Field::new("revolutions", DataType::UInt32, false),
        Field::new("k_rel", DataType::Float64, false),
        Field::new("k_rel_std", DataType::Float64, false),
        field("k_rel_ppm", DataType::Float64, Some("ppm")),
        field("k_rel_ppm_std", DataType::Float64, Some("ppm")),
        field("ppm", DataType::Float64, Some("ppm")),
        field("ppm_std", DataType::Float64, Some("ppm")),
        field("start_time", DataType::Float64, Some("s")),
        field("end_time", DataType::Float64, Some("s")),
        field("bias_deg_h", DataType::Float64, Some("deg/h")),
        field("drift_correction_ppm", DataType::Float64, Some("ppm")),
    ]))
}

fn rates_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("channel", DataType::Utf8, false),
        field("rate_dps", DataType::Float64, Some("deg/s")),
        Field::new("runs", DataType::UInt32, false),
        field("mean_ppm", DataType::Float64, Some("ppm")),
        field("std_ppm", DataType::Float64, Some("ppm")).with_nullable(true),
        field("se_ppm", DataType::Float64, Some("ppm")),
        field("lo_ppm", DataType::Float64, Some("ppm")),
        field("hi_ppm", DataType::Float64, Some("ppm")),
    ]))
}

fn curve_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("channel", DataType::Utf8, false),
        field("rate_dps", DataType::Float64, Some("deg/s")),
        field("ppm_fit", DataType::Float64, Some("ppm")),
    ]))
}

fn lock_in_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("channel", DataType::Utf8, false),
        field("lock_in_dps", DataType::Float64, Some("deg/s")),
        field("lock_in_std_dps", DataType::Float64, Some("deg/s")),
        field("offset_ppm", DataType::Float64, Some("ppm")),
        field("offset_std_ppm", DataType::Float64, Some("ppm")),
        Field::new("chi2", DataType::Float64, false),
        Field::new("dof", DataType::UInt32, false),
    ]))
}

impl ScaleFactorStage {
    fn check(&self, inputs: &[SchemaRef]) -> Result<(), PlanError> {
        let schema = &inputs[0];
        let mut errors = Vec::new();
        for c in &self.params.columns {
            match require_column(schema, c, &[DataType::Float64], Some("columns")) {
                Ok(f) => {
                    if let Err(e) = unit_in(f, &[Kind::Rate, Kind::Angle], "columns") {
                        errors.push(e);
                    }
                }
                Err(e) => errors.push(e),
            }
        }
        match require_column(
            schema,
            &self.params.angle,
            &[DataType::Float64],
            Some("angle"),
        ) {
            Ok(f) => {
                if let Err(e) = unit_in(f, &[Kind::Angle], "angle") {
                    errors.push(e);
                }
            }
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
        let wants_input = self.params.reference == Reference::Named("input".into());
        match (wants_input, inputs.len()) {
            (true, 1) => errors.push(
                PlanError::invalid(
                    "reference = \"input\" needs a second input: a scale_factor result of the dithered mode",
                )
                .at_param(Some("reference")),
            ),
            (true, _) => {
                let r = &inputs[1];
                let value = ["k_rel_ppm", "mean_ppm"]
                    .into_iter()
                    .find(|c| r.field_with_name(c).is_ok());
                if r.field_with_name("channel").is_err() || value.is_none() {
                    errors.push(PlanError::invalid(
                        "the reference input needs `channel` and `k_rel_ppm` (runs) or `mean_ppm` (rates): a scale_factor result",
                    ));
                }
            }
            (false, 2) => errors.push(
                PlanError::invalid("a second input is only read with reference = \"input\"")
                    .at_param(Some("reference")),
            ),
            _ => {}
        }
        PlanError::collect(errors)
    }

    fn channels(&self) -> Vec<String> {
        let mut c: Vec<String> = self.params.columns.clone();
        if self.params.virtual_z {
            c.push(VIRTUAL_Z.to_owned());
        }
        c
    }

    /// Per gyro: its input axis in the b-frame.
    fn axes(&self) -> Vec<[f64; 3]> {
        let t = self.params.tilt_deg.to_radians();
        self.params
            .azimuths_deg
            .iter()
            .map(|a| {
                let a = a.to_radians();
                [t.sin() * a.cos(), t.sin() * a.sin(), t.cos()]
            })
            .collect()
    }

    /// Reference `k_rel_ppm` per channel.
    fn reference(&self, inputs: &[Table]) -> Result<Vec<f64>, StageError> {
        let channels = self.channels();
        match &self.params.reference {
            Reference::PerChannel(v) => Ok(v.clone()),
            Reference::Named(s) if s == "input" => {
                let r = &inputs[1];
                let value = if r.schema().field_with_name("k_rel_ppm").is_ok() {
                    "k_rel_ppm"
                } else {
                    "mean_ppm"
                };
                let col = r.column("channel")?;
                let Some(col) = col.as_string_opt::<i32>() else {
                    return Err(StageError::data(
                        "the reference input's `channel` is not a string column",
                    ));
                };
                let names: Vec<Option<&str>> = col.iter().collect();
                let vals = r.f64_values(value)?;
                channels
                    .iter()
                    .map(|c| {
                        let v: Vec<f64> = names
                            .iter()
                            .zip(&vals)
                            .filter(|(n, v)| **n == Some(c.as_str()) && v.is_finite())
                            .map(|(_, v)| *v)
                            .collect();
                        if v.is_empty() {
                            Err(StageError::data(format!(
                                "the reference input has no `{value}` for channel `{c}`"
                            )))
                        } else {
                            Ok(v.iter().sum::<f64>() / v.len() as f64)
                        }
                    })
                    .collect()
            }
            Reference::Named(_) => Ok(vec![0.0; channels.len()]),
        }
    }

    /// The angle column the encoder's rounding shows in: `sync`'s source column if present.
    fn encoder_step_rad(&self, input: &Table) -> Result<f64, StageError> {
        let schema = input.schema();
        let name = schema
            .field_with_name(&self.params.angle)
            .ok()
            .and_then(|f| f.metadata().get(SOURCE_COLUMN_KEY))
            .filter(|s| {
                schema
                    .field_with_name(s)
                    .is_ok_and(|f| f.data_type() == &DataType::Float64)
            })
            .cloned()
            .unwrap_or_else(|| self.params.angle.clone());
        let f = schema
            .field_with_name(&name)
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let Ok(unit) = unit_in(f, &[Kind::Angle], "angle") else {
            return Ok(0.0);
        };
        let deg: Vec<f64> = input
            .f64_values(&name)?
            .iter()
            .map(|a| a * unit.si.to_degrees())
            .collect();
        Ok(encoder_step(&deg).to_radians())
    }
}

impl Stage for ScaleFactorStage {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        self.check(inputs)?;
        let mut cols = self.params.columns.clone();
        cols.push(self.params.angle.clone());
        cols.push(self.params.time.clone());
        Ok(StagePlan::new(vec![
            runs_schema(),
            rates_schema(),
            lock_in_schema(),
            curve_schema(),
        ])
        .needs(vec![Needs::Columns {
            columns: cols,
            passthrough: false,
        }])
        .whole_series())
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = &inputs[0];
        let schema = input.schema().clone();
        let time = input.f64_values(&self.params.time)?;
        let angle_unit = unit_in(
            schema
                .field_with_name(&self.params.angle)
                .map_err(|e| StageError::Internal(e.to_string()))?,
            &[Kind::Angle],
            "angle",
        )
        .map_err(|e| StageError::Internal(e.to_string()))?;
        let mut angle: Vec<f64> = input
            .f64_values(&self.params.angle)?
            .iter()
            .map(|a| a * angle_unit.si)
            .collect();
        if let Some(i) = first_non_finite(&angle) {
            return Err(StageError::data(format!(
                "`{}` is not finite at row {i}",
                self.params.angle
            )));
        }
        // A recorded angle wraps at 360 deg; `sync`'s output is already unwrapped and stays
        // as it is.
        unwrap_in_place(&time, &mut angle, TAU);
        let step_rad = self.encoder_step_rad(input)?;
        let opts = ScheduleOptions {
            resolution_deg: step_rad.to_degrees(),
            ..self.opts
        };
        let angle_deg: Vec<f64> = angle.iter().map(|a| a.to_degrees()).collect();
        let schedule = detect_schedule(&time, &angle_deg, &opts)
            .map_err(|e| StageError::data(format!("schedule of `{}`: {e}", self.params.angle)))?;
        report_schedule(&schedule, ctx);
        if schedule.pairs.is_empty() {
            return Err(StageError::data(format!(
                "no pair of + and - moves of equal whole revolutions at one rate in `{}` ({} moves found{})",
                self.params.angle,
                schedule.moves.len(),
                if schedule.has_rest { "" } else { ", no rest" }
            )));
        }
        let nominal = schedule.noise.nominal_step_s;
        // Per gyro: increments in rad per row.
        let mut inc: Vec<Vec<f64>> = self
            .params
            .columns
            .par_iter()
            .map(|c| {
                let f = schema
                    .field_with_name(c)
                    .map_err(|e| StageError::Internal(e.to_string()))?;
                let unit = unit_in(f, &[Kind::Rate, Kind::Angle], "columns")
                    .map_err(|e| StageError::Internal(e.to_string()))?;
                let per_row = if unit.kind == Kind::Rate {
                    unit.si * nominal
                } else {
                    unit.si
                };
                let mut v = input.f64_values(c)?;
                for x in &mut v {
                    *x *= per_row;
                }
                if let Some(i) = first_non_finite(&v) {
                    return Err(StageError::data(format!("`{c}` is not finite at row {i}")));
                }
                Ok(v)
            })
            .collect::<Result<_, StageError>>()?;
        let axes = self.axes();
        let mut cos: Vec<f64> = axes.iter().map(|a| a[2]).collect();
        if self.params.virtual_z {
            // The b-frame z: the gyros' angles projected back on the axis (C_a^b's third row).
            let z: Vec<f64> = inc[0]
                .par_iter()
                .zip(&inc[1])
                .zip(&inc[2])
                .map(|((a, b), c)| axes[0][2] * a + axes[1][2] * b + axes[2][2] * c)
                .collect();
            inc.push(z);
            cos.push(1.0);
        }
        let channels = self.channels();
        let reference = self.reference(inputs)?;
        let angle_var = step_rad * step_rad / 12.0;

        // Per channel, per pair.
        let per_channel: Vec<(Vec<(PairScale, usize)>, bool)> = inc
            .par_iter()
            .enumerate()
            .map(|(c, inc_c)| {
                let mut pairs = Vec::with_capacity(schedule.pairs.len());
                let mut moves: Vec<(MoveRates, MoveRates)> =
                    Vec::with_capacity(schedule.pairs.len());
                for (k, pair) in schedule.pairs.iter().enumerate() {
                    let rates = |m: usize| {
                        let mv = &schedule.moves[m];
                        move_rates(
                            &time,
                            &angle,
                            inc_c,
                            (mv.span_start_row, mv.span_end_row),
                            mv.revolutions,
                            nominal,
                            angle_var,
                        )
                    };
                    let (p, m) = (rates(pair.plus), rates(pair.minus));
                    pairs.push((pair_scale(&p, &m, cos[c]), k));
                    moves.push((p, m));
                }
                let mut scales: Vec<PairScale> = pairs.iter().map(|p| p.0).collect();
                let drift_measured = correct_for_bias_drift(&mut scales, &moves, cos[c]).is_some();
                (
                    scales.into_iter().zip(pairs.iter().map(|p| p.1)).collect(),
                    drift_measured,
                )
            })
            .collect();
        if per_channel.iter().any(|(_, measured)| !measured) {
            ctx.warn(format!(
                "{} pair(s) only: the bias's change between a pair's two moves cannot be measured and is not in k_rel_std",
                schedule.pairs.len()
            ));
        }
        let results: Vec<Vec<(PairScale, usize)>> =
            per_channel.into_iter().map(|(r, _)| r).collect();
        let lost: usize = schedule
            .pairs
            .iter()
            .map(|p| {
                schedule.moves[p.plus].lost_rows_in_span + schedule.moves[p.minus].lost_rows_in_span
            })
            .sum();
        if lost > 0 {
            ctx.warn(format!(
                "{lost} lost row(s) inside the moves' whole revolutions: their pulses were restored at each revolution's mean rate"
            ));
        }
        let runs = runs_table(&schedule, &channels, &results, &reference, ctx.batch_rows)?;
        let (rates, per_rate) = rates_table(
            &schedule,
            3.0 * self.opts.pair_rel_tol,
            &channels,
            &results,
            &reference,
            ctx.batch_rows,
        )?;
        let (lock, curve) = lock_in_table(&channels, &per_rate, &cos, ctx.batch_rows)?;
        Ok(vec![runs, rates, lock, curve])
    }
}

fn report_schedule(s: &Schedule, ctx: &ExecCtx) {
    for w in &s.warnings {
        ctx.warn(w.clone());
    }
    if !s.has_rest {
        ctx.warn("the schedule has no rest: the table never stops".to_owned());
    }
    ctx.note(format!(
        "schedule: {} phases, {} moves, {} pairs, {} unpaired",
        s.phases.len(),
        s.moves.len(),
        s.pairs.len(),
        s.unpaired.len()
    ));
}

fn ppm_against(k_rel: f64, reference_ppm: f64) -> f64 {
    (k_rel / (1.0 + reference_ppm * 1e-6) - 1.0) * 1e6
}

fn f64_col(v: Vec<f64>) -> ArrayRef {
    Arc::new(Float64Array::from(v))
}

fn runs_table(
    schedule: &Schedule,
    channels: &[String],
    results: &[Vec<(PairScale, usize)>],
    reference: &[f64],
    batch_rows: usize,
) -> Result<Table, StageError> {
    let mut ch = Vec::new();
    let mut cols: [Vec<f64>; 11] = Default::default();
    let (mut run, mut revs) = (Vec::new(), Vec::new());
    for (c, rows) in results.iter().enumerate() {
        for (p, k) in rows {
            let pair = &schedule.pairs[*k];
            let (mp, mm) = (&schedule.moves[pair.plus], &schedule.moves[pair.minus]);
            ch.push(channels[c].clone());
            run.push(pair.run);
            revs.push(mp.revolutions);
            let scale = 1.0 / (1.0 + reference[c] * 1e-6);
            let vals = [
                pair.rate_deg_s,
                p.k_rel,
                p.k_rel_std,
                (p.k_rel - 1.0) * 1e6,
                p.k_rel_std * 1e6,
                ppm_against(p.k_rel, reference[c]),
                p.k_rel_std * 1e6 * scale,
                schedule.phases[mp.plateau]
                    .start_time
                    .min(schedule.phases[mm.plateau].start_time),
                schedule.phases[mp.plateau]
                    .end_time
                    .max(schedule.phases[mm.plateau].end_time),
                p.bias.to_degrees() * 3600.0,
                p.drift_correction * 1e6,
            ];
            for (col, v) in cols.iter_mut().zip(vals) {
                col.push(v);
            }
        }
    }
    let [rate, k, ks, kp, kps, ppm, ppms, t0, t1, bias, drift] = cols;
    let arrays: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(ch)),
        f64_col(rate),
        Arc::new(UInt32Array::from(run)),
        Arc::new(UInt32Array::from(revs)),
        f64_col(k),
        f64_col(ks),
        f64_col(kp),
        f64_col(kps),
        f64_col(ppm),
        f64_col(ppms),
        f64_col(t0),
        f64_col(t1),
        f64_col(bias),
        f64_col(drift),
    ];
    Ok(Table::from_columns(runs_schema(), &arrays, batch_rows)?)
}

/// Per channel: `(rate deg/s, mean ppm, se ppm)` per rate, for the lock-in fit.
type PerRate = Vec<Vec<(f64, f64, f64)>>;

fn rates_table(
    schedule: &Schedule,
    tolerance: f64,
    channels: &[String],
    results: &[Vec<(PairScale, usize)>],
    reference: &[f64],
    batch_rows: usize,
) -> Result<(Table, PerRate), StageError> {
    // Rate groups: pairs whose rates agree within the pairing tolerance share a run count.
    let mut groups: Vec<(f64, Vec<usize>)> = Vec::new();
    for (k, pair) in schedule.pairs.iter().enumerate() {
        match groups
            .iter_mut()
            .find(|g| (g.0 / pair.rate_deg_s - 1.0).abs() <= tolerance)
        {
            Some(g) => g.1.push(k),
            None => groups.push((pair.rate_deg_s, vec![k])),
        }
    }
    groups.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut ch = Vec::new();
    let (mut rate, mut n, mut mean, mut sd, mut se) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut lo, mut hi) = (Vec::new(), Vec::new());
    let mut per_rate: PerRate = vec![Vec::new(); channels.len()];
    for (c, rows) in results.iter().enumerate() {
        for (_, members) in &groups {
            let vals: Vec<(f64, f64)> = members
                .iter()
                .map(|&k| {
                    let p = &rows[k].0;
                    (ppm_against(p.k_rel, reference[c]), p.k_rel_std * 1e6)
                })
                .collect();
            let m = vals.len() as f64;
            let mu = vals.iter().map(|v| v.0).sum::<f64>() / m;
            let r = members
                .iter()
                .map(|&k| schedule.pairs[k].rate_deg_s)
                .sum::<f64>()
                / m;
            let std = (vals.len() > 1)
                .then(|| (vals.iter().map(|v| (v.0 - mu).powi(2)).sum::<f64>() / (m - 1.0)).sqrt());
            let own = (vals.iter().map(|v| v.1 * v.1).sum::<f64>()).sqrt() / m;
            let s_e = std.map_or(own, |s| (s / m.sqrt()).max(own));
            // As a weight, 1/se^2 from n runs overstates the precision on average by
            // E[sigma^2 / s^2] = (n - 1) / (n - 3) (a chi-square with n - 1 degrees of
            // freedom); with three runs or fewer that mean is infinite and the factor of four
            // runs is used.
            let runs_n = m.max(4.0);
            let weight_se = s_e * ((runs_n - 1.0) / (runs_n - 3.0)).sqrt();
            ch.push(channels[c].clone());
            rate.push(r);
            n.push(vals.len() as u32);
            mean.push(mu);
            let half = std.unwrap_or(s_e);
            lo.push(mu - half);
            hi.push(mu + half);
            sd.push(std);
            se.push(s_e);
            per_rate[c].push((r, mu, weight_se));
        }
    }
    let arrays: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(ch)),
        f64_col(rate),
        Arc::new(UInt32Array::from(n)),
        f64_col(mean),
        Arc::new(Float64Array::from(sd)),
        f64_col(se),
        f64_col(lo),
        f64_col(hi),
    ];
    Ok((
        Table::from_columns(rates_schema(), &arrays, batch_rows)?,
        per_rate,
    ))
}

fn lock_in_table(
    channels: &[String],
    per_rate: &PerRate,
    cos: &[f64],
    batch_rows: usize,
) -> Result<(Table, Table), StageError> {
    let mut ch = Vec::new();
    let mut cols: [Vec<f64>; 5] = Default::default();
    let mut dof = Vec::new();
    let (mut curve_ch, mut curve_rate, mut curve_ppm) = (Vec::new(), Vec::new(), Vec::new());
    for (c, pts) in per_rate.iter().enumerate() {
        // The virtual z's gyros each see the table rate times their own cos(tilt): the mean of
        // the real gyros' (equal for the nominal geometry).
        let cos_in = if cos[c] == 1.0 {
            cos[..c].iter().sum::<f64>() / c.max(1) as f64
        } else {
            cos[c]
        };
        let points: Vec<(f64, f64, f64)> = pts
            .iter()
            .map(|(r, m, s)| (r.to_radians() * cos_in, *m, *s))
            .collect();
        if let Some(f) = fit_lock_in(&points) {
            ch.push(channels[c].clone());
            for (col, v) in cols.iter_mut().zip([
                f.lock_in.to_degrees(),
                f.lock_in_std.to_degrees(),
                f.offset_ppm,
                f.offset_std_ppm,
                f.chi2,
            ]) {
                col.push(v);
            }
            dof.push(f.dof as u32);
            let (lo, hi) = pts.iter().fold((f64::INFINITY, 0.0f64), |(a, b), p| {
                (a.min(p.0), b.max(p.0))
            });
            for j in 0..100 {
                let r = lo + (hi - lo) * f64::from(j) / 99.0;
                let w_in = r.to_radians() * cos_in;
                curve_ch.push(channels[c].clone());
                curve_rate.push(r);
                curve_ppm.push(
                    f.offset_ppm + ((1.0 - (f.lock_in / w_in).powi(2)).max(0.0).sqrt() - 1.0) * 1e6,
                );
            }
        }
    }
    let [l, ls, o, os, chi] = cols;
    let arrays: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(ch)),
        f64_col(l),
        f64_col(ls),
        f64_col(o),
        f64_col(os),
        f64_col(chi),
        Arc::new(UInt32Array::from(dof)),
    ];
    let curve: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(curve_ch)),
        f64_col(curve_rate),
        f64_col(curve_ppm),
    ];
    Ok((
        Table::from_columns(lock_in_schema(), &arrays, batch_rows)?,
        Table::from_columns(curve_schema(), &curve, batch_rows)?,
    ))
}
