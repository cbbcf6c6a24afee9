//! `calib_step2` and `calib_step3b`: the rate-domain steps of the three-step calibration
//! (methods.md 3.2 and 3.3, step 3b). The compensated increments against the increments the
//! turntable's delay-compensated angles explain ([`crate::kernels::rate_regressors`]), block
//! means as rates in deg/h: columns `r_x`, `r_y` (and `r_z` in step 3b) and
//! `r_<axis>.<parameter>` (deg/h per unit), `rls`'s default regressor names.
//!
//! Why the rate domain: the x and y biases are modulated by the inner rotation and stay
//! invisible in velocity (their attitude effect is `eps / Omega`, 1e-7 rad); the scale factors
//! and misalignments the outer motion excites reach the velocity only at the inner rate's
//! frequencies, below the noise there (methods.md 3.2, 3.3). In rate they are plain regressions.
//! The price is the turntable: its angles must be right, and a residual delay is an angle
//! error of rate x delay (22 deg/h at 60 and 6 deg/s for 1 ms), so the inner angle should be
//! `sync`'s output; `inner_offset` takes up what is left of the delay and the encoder's zero.
//!
//! The checks of the step's motion are those of the velocity steps: step 2 reuses the step-1
//! record (outer axis locked), step 3b the step-3 one (outer axis turning).

use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sagnac_engine::schema::{field, require_column, sample_rate};
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use super::motion::{
    INNER_TURN_DEG, LOCKED_DEG, OUTER_TURN_DEG, first_departure, turn_deg, unwrapped_angle,
};
use super::parameter_list;
use crate::columns::{PerColumn, unit_in};
use crate::estimation::rls::{DIFFERENCED_NOISE_KEY, NOISE_KEY, RANDOM_WALK_KEY};
use crate::kernels::gap_fill::grid_map;
use crate::kernels::rate_regressors::{
    RATE_PARAMETERS, RateParameter, rate_parameter, rate_regressors,
};
use crate::kernels::simulate::geometry::{DEG_PER_H, earth_rate_enu};
use crate::navigation::setup::{self, AngleSource, default_outer, plan_latitude};
use crate::signal::scale::PULSE_WEIGHT_KEY;
use crate::signal::sync::SOURCE_COLUMN_KEY;
use crate::units::Kind;

/// Which step a stage is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RateStep {
    Two,
    ThreeB,
}

/// A block is used only if neither table rate changes by more than this, deg/s, across the
/// window of [`STEADY_WINDOW_S`] centred on it (the second half's mean rate against the first
/// half's). Why: while a rate changes at `alpha`, a residual delay `d_tau` of the angles is a
/// rate error `alpha d_tau`; `sync` leaves microseconds, so keeping that below 0.001 deg/h needs
/// `alpha` below about 0.03 deg/s^2, a change of 0.015 deg/s over 1 s. The threshold sits
/// there, 30 times above what the encoder's 1e-4 deg resolution makes of half-second rates and
/// 15 times above a precision table's rate stability (1e-5 of 60 deg/s, methods.md 12.10).
/// Spin-ups, reversals and stops are left out; what they would add is only what the delay and
/// the in-row rate change distort.
const STEADY_DEG_S: f64 = 0.01;

/// The window [`STEADY_DEG_S`] is judged over, s (a block's own length if longer). Why not the
/// block: the encoder's quantisation makes the half-block rates of a short block noisy (1e-4
/// deg over 10 ms is 0.01 deg/s), and a test on them would drop steady blocks at random.
const STEADY_WINDOW_S: f64 = 1.0;

/// A block whose inner table rate is below this, deg/s, is a rest and is left out. Why: the
/// model being fitted is the rate-biased one, and at rest a rate-biased RLG is either locked
/// (its input, the Earth rate, is far below a lock-in of 0.01-0.1 deg/s, so it counts
/// nothing) or switched to dither (methods.md 9, mode switching); in neither are its errors the
/// rate-biased ones. The threshold sits at the usual mode switch, ten times above the largest
/// lock-in and still below any test procedure's inner rate (tens of deg/s). With the outer
/// axis turning one way, rests are also the only blocks that would tell a first harmonic from
/// the outer-rate terms, so what they told would be the wrong model's.
const REST_DEG_S: f64 = 1.0;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RateStepParams {
    #[serde(default)]
    pub parameters: Option<Vec<String>>,
    #[serde(default = "setup::default_increment_columns")]
    pub columns: Vec<String>,
    #[serde(default = "setup::default_time")]
    pub time: String,
    #[serde(default)]
    pub inner_angle: Option<String>,
    #[serde(default)]
    pub outer_angle: Option<AngleSource>,
    #[serde(default)]
    pub latitude_deg: Option<f64>,
    #[serde(default = "default_block")]
    pub block_s: f64,
    #[serde(default)]
    pub angle: bool,
    #[serde(default)]
    pub arw_deg_rth: Option<f64>,
    #[serde(default)]
    pub encoder_resolution_deg: Option<f64>,
}

fn default_block() -> f64 {
    1.0
}

/// The parameters a step estimates by default.
pub fn default_parameters(step: RateStep) -> &'static [&'static str] {
    match step {
        // methods.md 3.2, b-frame form: the biases, the residual tilts toward z (whose balanced
        // +- rotation keeps them orthogonal to the biases), and the first harmonics for a base
        // azimuth or level error.
        RateStep::Two => &[
            "eps_x", "eps_y", "gamma_xz", "gamma_yz", "c1_x", "s1_x", "c1_y", "s1_y",
        ],
        // methods.md 3.3b: the five, the inner-angle offset fixed by the x gyro (gamma_xy = 0
        // defines the frame), and the bias residuals.
        RateStep::ThreeB => &[
            "dK_x",
            "dK_y",
            "gamma_yx",
            "gamma_zx",
            "gamma_zy",
            "inner_offset",
            "eps_x",
            "eps_y",
            "eps_z",
        ],
    }
}

fn kind(step: RateStep) -> &'static str {
    match step {
        RateStep::Two => "calib_step2",
        RateStep::ThreeB => "calib_step3b",
    }
}

/// The residual axes a step writes: step 3b all three, step 2 x and y, and z as well when a
/// parameter acts on it (the z gyro's scale factor and bias, separated there by the balanced
/// +- inner rotation).
fn axes(step: RateStep, params: &[RateParameter]) -> &'static [&'static str] {
    let on_z = |p: &RateParameter| {
        matches!(
            p,
            RateParameter::ScaleFactor(2)
                | RateParameter::Misalignment(2, _)
                | RateParameter::Bias(2)
                | RateParameter::OuterAxisTilt
                | RateParameter::Cos1(2)
                | RateParameter::Sin1(2)
        )
    };
    match step {
        RateStep::Two if !params.iter().any(on_z) => &["r_x", "r_y"],
        _ => &["r_x", "r_y", "r_z"],
    }
}

pub fn factory(step: RateStep) -> TypedFactory<RateStepParams> {
    let what = match step {
        RateStep::Two => {
            "Step 2 of the three-step calibration (methods.md 3.2) on the step-1 record: the x and y biases and the residual tilts toward z in the rate domain"
        }
        RateStep::ThreeB => {
            "Step 3b (methods.md 3.3, rate domain) on the step-3 record: the x and y scale factors and the misalignments gamma_yx, gamma_zx, gamma_zy, which the velocity domain cannot separate"
        }
    };
    let names: Vec<&str> = RATE_PARAMETERS.iter().map(|(n, _, _)| *n).collect();
    let defaults = default_parameters(step);
    let doc = StageDoc {
        kind: kind(step).into(),
        summary: format!(
            "{what}. Measurements and regressors for `rls`: block means of the compensated b-frame rates minus the rates the turntable's angles explain (body rate of C_b^n = R_x(beta) R_z(theta) plus the Earth rate), {} (deg/h), and r_<axis>.<parameter> (deg/h per ppm, arcsec or deg/h). Rows after lost rows are left out.",
            match step {
                RateStep::Two => "r_x, r_y (and r_z when a parameter acts on the z gyro)",
                RateStep::ThreeB => "r_x, r_y, r_z",
            }
        ),
        params: vec![
            ParamDoc::optional(
                "parameters",
                "[string]",
                &format!("{defaults:?}"),
                &format!("any of {}", names.join(", ")),
            ),
            ParamDoc::optional(
                "columns",
                "[string]",
                "[\"dtheta_x\", \"dtheta_y\", \"dtheta_z\"]",
                "the compensated b-frame angle increments (after `compensate`)",
            ),
            ParamDoc::optional("time", "string", "\"time\"", "the time column"),
            ParamDoc::optional(
                "inner_angle",
                "string",
                "`table_angle` if present (sync's delay-compensated angle), else `inner_angle` with a warning",
                "theta (any angle unit, wrapped or not)",
            ),
            ParamDoc::optional(
                "outer_angle",
                "string | float",
                "`outer_table_angle` if present (sync's `outer_output`), else `outer_angle`",
                "beta: a column (any angle unit) or a fixed angle for a locked axis (step 2 only)",
            )
            .unit("deg"),
            ParamDoc::optional(
                "latitude_deg",
                "float",
                "file metadata `latitude_deg`",
                "site latitude, for the Earth rate",
            )
            .unit("deg"),
            ParamDoc::optional(
                "block_s",
                "float",
                "1",
                "block length of the means; a whole number of samples",
            )
            .unit("s"),
            ParamDoc::optional(
                "angle",
                "bool",
                "false",
                "the running sums of the residuals and regressors over the kept blocks instead (arcsec, arcsec per unit): the counters' quantisation does not accumulate, so in angle it is white, where a block mean keeps only its two ends; the gyros' angle random walk then walks (`arw_deg_rth`)",
            ),
            ParamDoc::optional(
                "arw_deg_rth",
                "float",
                "none",
                "the gyros' angle random walk N, for `rls`'s noise, written to the residual columns' field metadata: in rate, `noise` = 60 N / sqrt(block_s) deg/h (the white part of a block mean) and `differenced_noise` = the counters' and encoders' quantisation (w / sqrt(12) / block_s deg/h per block end, w the largest pulse weight of the file metadata `pulse_weight_arcsec`, with `encoder_resolution_deg` added in quadrature), which `rls` whitens exactly; with `angle`, `random_walk` (60 N arcsec/sqrt(s))",
            )
            .unit("deg/sqrt(h)"),
            ParamDoc::optional(
                "encoder_resolution_deg",
                "float",
                "0",
                "with `arw_deg_rth` in rate: the turntable encoders' resolution, whose quantisation at the block ends is part of `differenced_noise`",
            )
            .unit("deg"),
        ],
        inputs: vec![PortDoc::new(
            "in",
            "a step recording after `sync` and `compensate`: b-frame increments, time, the turntable angles; schema metadata `sample_rate_hz`",
        )],
        optional_inputs: 0,
        outputs: vec![PortDoc::new(
            "main",
            "one row per block: `time` (s, the block's last row), the residual rates and their regressors, `rows` (rows averaged)",
        )],
        example: format!(
            "[stages.rate]\ntype = \"{}\"\ninputs = [\"comp\"]\n",
            kind(step)
        ),
    };
    TypedFactory::new(doc, move |p: RateStepParams, _ctx: &CreateCtx| {
        let mut errors = Vec::new();
        let (list, params) = parameter_list::parse(
            p.parameters.as_deref(),
            defaults,
            &names,
            |n| rate_parameter(n).map(|(q, _)| q),
            &mut errors,
        );
        if p.columns.len() != 3 {
            errors.push(ParamError::new(
                "columns",
                "needs the three gyro increment columns",
            ));
        }
        if step == RateStep::ThreeB && matches!(p.outer_angle, Some(AngleSource::Fixed(_))) {
            errors.push(ParamError::new(
                "outer_angle",
                "step 3b needs the outer axis to turn: give the outer angle as a column",
            ));
        }
        if let Some(AngleSource::Fixed(b)) = p.outer_angle
            && !b.is_finite()
        {
            errors.push(ParamError::new("outer_angle", "must be finite"));
        }
        if let Some(l) = p.latitude_deg
            && !(l > -90.0 && l < 90.0)
        {
            errors.push(ParamError::new("latitude_deg", "must be in (-90, 90)"));
        }
        if p.arw_deg_rth.is_some_and(|n| !(n.is_finite() && n >= 0.0)) {
            errors.push(ParamError::new(
                "arw_deg_rth",
                "must be a finite number >= 0",
            ));
        }
        if p.encoder_resolution_deg
            .is_some_and(|r| !(r.is_finite() && r >= 0.0))
        {
            errors.push(ParamError::new(
                "encoder_resolution_deg",
                "must be a finite number >= 0",
            ));
        }
        if p.encoder_resolution_deg.is_some() && (p.angle || p.arw_deg_rth.is_none()) {
            errors.push(ParamError::new(
                "encoder_resolution_deg",
                "is part of the rate-domain noise the stage writes: it needs `arw_deg_rth` and not `angle`",
            ));
        }
        if !(p.block_s.is_finite() && p.block_s > 0.0) {
            errors.push(ParamError::new("block_s", "must be positive"));
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(RateStepStage {
            step,
            names: list,
            params,
            p,
        }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct RateStepStage {
    step: RateStep,
    names: Vec<String>,
    params: Vec<RateParameter>,
    p: RateStepParams,
}

/// What planning found.
struct Layout {
    fs: f64,
    block: usize,
    gyro_factor: [f64; 3],
    inner: String,
    inner_to_rad: f64,
    /// The outer angle column and its factor to rad, or the fixed angle in rad.
    outer: Result<(String, f64), f64>,
    latitude_deg: f64,
    warnings: Vec<String>,
}

impl RateStepStage {
    fn layout(&self, schema: &Schema) -> Result<Layout, PlanError> {
        let p = &self.p;
        let mut errors = Vec::new();
        let mut warnings = Vec::new();
        let fs = sample_rate(schema).filter(|f| f.is_finite() && *f > 0.0);
        if fs.is_none() {
            errors.push(PlanError::invalid(
                "the input has no sample rate (schema metadata `sample_rate_hz`)",
            ));
        }
        let mut block = 1;
        if let Some(fs) = fs {
            let rows = p.block_s * fs;
            if rows.round() < 1.0 || (rows - rows.round()).abs() > 1e-6 * rows {
                errors.push(
                    PlanError::invalid(format!(
                        "block_s = {}: not a whole number of samples at {fs} Hz",
                        p.block_s
                    ))
                    .at_param(Some("block_s")),
                );
            } else {
                block = rows.round() as usize;
            }
        }
        let mut gyro_factor = [f64::NAN; 3];
        for (i, c) in p.columns.iter().enumerate() {
            let param = format!("columns[{i}]");
            match require_column(schema, c, &[DataType::Float64], Some(&param)) {
                Ok(f) => match unit_in(f, &[Kind::Angle], &param) {
                    Ok(u) => gyro_factor[i] = u.si,
                    Err(e) => errors.push(e),
                },
                Err(e) => errors.push(e),
            }
        }
        if let Err(e) = require_column(schema, &p.time, &[DataType::Float64], Some("time")) {
            errors.push(e);
        }
        let inner = p
            .inner_angle
            .clone()
            .unwrap_or_else(|| crate::columns::default_inner_angle(schema).into());
        let mut inner_to_rad = f64::NAN;
        match require_column(schema, &inner, &[DataType::Float64], Some("inner_angle")) {
            Ok(f) => {
                if !f.metadata().contains_key(SOURCE_COLUMN_KEY) {
                    warnings.push(format!(
                        "`{inner}` is not delay-compensated (not sync's output): a turntable delay tau leaves a residual of rate x tau in the x and y rates (22 deg/h at 60 and 6 deg/s for 1 ms); `inner_offset` takes up only its constant part"
                    ));
                }
                match unit_in(f, &[Kind::Angle], "inner_angle") {
                    Ok(u) => inner_to_rad = u.si,
                    Err(e) => errors.push(e),
                }
            }
            Err(e) => errors.push(e),
        }
        let outer = match &p
            .outer_angle
            .clone()
            .unwrap_or_else(|| default_outer(schema))
        {
            AngleSource::Fixed(b) => Err(b.to_radians()),
            AngleSource::Column(c) => {
                match require_column(schema, c, &[DataType::Float64], Some("outer_angle")) {
                    Ok(f) => match unit_in(f, &[Kind::Angle], "outer_angle") {
                        Ok(u) => Ok((c.clone(), u.si)),
                        Err(e) => {
                            errors.push(e);
                            Ok((c.clone(), f64::NAN))
                        }
                    },
                    Err(_) => {
                        errors.push(
                            PlanError::invalid(format!(
                                "{} needs the outer-gimbal angle: the input has no column `{c}`; give `outer_angle` as a column{}",
                                kind(self.step),
                                if self.step == RateStep::Two {
                                    " or a fixed angle in degrees (a locked axis)"
                                } else {
                                    ""
                                }
                            ))
                            .at_param(Some("outer_angle")),
                        );
                        Ok((c.clone(), f64::NAN))
                    }
                }
            }
        };
        let latitude_deg = plan_latitude(
            p.latitude_deg,
            schema,
            "the Earth rate is part of the kinematic rate",
            &mut errors,
        );
        PlanError::collect(errors)?;
        Ok(Layout {
            fs: fs.unwrap_or(1.0),
            block,
            gyro_factor,
            inner,
            inner_to_rad,
            outer,
            latitude_deg,
            warnings,
        })
    }

    /// The noise of a block mean in rate, deg/h, from the ARW and the quantisation: the white
    /// part and the std of the error at each block end (`None` without a known pulse weight).
    /// `None` in angle mode or without `arw_deg_rth`.
    fn rate_noise(&self, input: &Schema) -> Option<(f64, Option<f64>)> {
        let n = self.p.arw_deg_rth.filter(|_| !self.p.angle)?;
        // N deg/sqrt(h) over a block of T s: 60 N / sqrt(T) deg/h.
        let white = 60.0 * n / self.p.block_s.sqrt();
        // A counter reads its angle to a uniform error of one pulse w, std w / sqrt(12), at
        // each block end; a b-frame axis is a unit combination of the three counters, so the
        // largest weight bounds it (exact for equal weights). The encoders' error adds the same
        // way (exactly on z, as a bound on x and y). arcsec over the block in s is deg/h.
        let e = self.p.encoder_resolution_deg.unwrap_or(0.0) * 3600.0;
        let ends = pulse_weights(input)
            .map(|w| w.into_iter().fold(0.0f64, f64::max))
            .map(|w| (w * w + e * e).sqrt() / 12f64.sqrt() / self.p.block_s);
        Some((white, ends))
    }

    fn schema(&self, input: &Schema) -> SchemaRef {
        let measured = if self.p.angle { "arcsec" } else { "deg/h" };
        let mut fields: Vec<Field> = vec![field("time", DataType::Float64, Some("s"))];
        // Without a pulse weight, the white part only (the plan warns).
        let rate_noise = self.rate_noise(input);
        for axis in axes(self.step, &self.params) {
            let f = field(axis, DataType::Float64, Some(measured));
            let mut md = f.metadata().clone();
            if let (true, Some(n)) = (self.p.angle, self.p.arw_deg_rth) {
                // N deg/sqrt(h) = 3600 N arcsec / 60 sqrt(s).
                md.insert(RANDOM_WALK_KEY.to_owned(), format!("{:e}", 60.0 * n));
            }
            if let Some((white, differenced)) = rate_noise {
                md.insert(NOISE_KEY.to_owned(), format!("{white:e}"));
                if let Some(d) = differenced {
                    md.insert(DIFFERENCED_NOISE_KEY.to_owned(), format!("{d:e}"));
                }
            }
            fields.push(f.with_metadata(md));
        }
        for axis in axes(self.step, &self.params) {
            for name in &self.names {
                let unit = rate_parameter(name).map_or("", |(_, u)| u);
                fields.push(field(
                    &format!("{axis}.{name}"),
                    DataType::Float64,
                    Some(&format!("{measured} per {unit}")),
                ));
            }
        }
        fields.push(Field::new("rows", DataType::UInt64, false));
        let mut md = input.metadata().clone();
        md.insert(
            "sample_rate_hz".to_owned(),
            format!("{}", 1.0 / self.p.block_s),
        );
        Arc::new(Schema::new_with_metadata(fields, md))
    }
}

impl RateStepStage {
    /// With the outer rate of one sign only, a first harmonic of the inner angle on an axis,
    /// `A cos(theta)`, has the shape of that axis's outer-rate terms (`dK_x beta_dot cos theta`
    /// on x): the two are told apart only by how the outer rate changes. Say so when both are
    /// estimated, since their std alone then shows it.
    fn check_outer_reversal(&self, beta: &[f64], ctx: &ExecCtx) {
        let harmonics = self
            .names
            .iter()
            .any(|n| n.starts_with("c1_") || n.starts_with("s1_"));
        let outer_terms: Vec<&str> = self
            .names
            .iter()
            .map(String::as_str)
            .filter(|n| ["dK_x", "dK_y", "gamma_yx", "gamma_zx", "gamma_zy"].contains(n))
            .collect();
        if !harmonics || outer_terms.is_empty() {
            return;
        }
        let locked = LOCKED_DEG.to_radians();
        let (lo, hi) = beta
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                (a.min(x), b.max(x))
            });
        let first = beta[0];
        let last = beta[beta.len() - 1];
        // One way: the angle never comes back from its extreme by more than the locked
        // threshold.
        let reverses = if last >= first {
            hi - last > locked || first - lo > locked
        } else {
            last - lo > locked || hi - first > locked
        };
        if !reverses {
            ctx.warn(format!(
                "the outer axis turns one way only: a first harmonic of the inner angle (the c1_/s1_ states) has the shape of {} times the outer rate: this record cannot tell them apart, so they come out with the std of the harmonic states' prior; a step-3 record whose outer axis reverses separates them",
                outer_terms.join(", ")
            ));
        }
    }
}

impl Stage for RateStepStage {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let layout = self.layout(&inputs[0])?;
        let mut cols = self.p.columns.clone();
        cols.push(self.p.time.clone());
        cols.push(layout.inner.clone());
        if let Ok((c, _)) = &layout.outer {
            cols.push(c.clone());
        }
        let mut plan = StagePlan::new(vec![self.schema(&inputs[0])])
            .needs(vec![Needs::Columns {
                columns: cols,
                passthrough: false,
            }])
            .whole_series();
        for w in layout.warnings {
            plan = plan.warn(w);
        }
        if matches!(self.rate_noise(&inputs[0]), Some((_, None))) {
            plan = plan.warn(format!(
                "the input has no pulse weight (file metadata `{PULSE_WEIGHT_KEY}`): the noise written for `rls` is the angle random walk alone, without the counters' quantisation, which at 1\" pulses is most of a short block's noise; `rls`'s noise_scale will show it"
            ));
        }
        Ok(plan)
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = &inputs[0];
        let layout = self
            .layout(input.schema())
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let p = &self.p;
        let time = input.f64_values(&p.time)?;
        if time.len() < 2 {
            return Err(StageError::data("the input has fewer than two rows"));
        }
        if let Some(k) = crate::kernels::scan::first_not_increasing(&time) {
            return Err(StageError::data(format!(
                "`{}` does not increase at row {k}",
                p.time
            )));
        }
        let theta = unwrapped_angle(input, &layout.inner, layout.inner_to_rad, &time)?;
        let beta = match &layout.outer {
            Ok((c, f)) => unwrapped_angle(input, c, *f, &time)?,
            Err(b) => vec![*b; time.len()],
        };
        // The step's motion.
        let inner_turn = turn_deg(&theta);
        if inner_turn < INNER_TURN_DEG {
            return Err(StageError::data(format!(
                "{}: the inner axis turns by {:.1} deg in all; the step needs it to turn",
                kind(self.step),
                inner_turn
            )));
        }
        let outer_turn = turn_deg(&beta);
        match self.step {
            RateStep::Two if outer_turn > LOCKED_DEG => {
                let t = first_departure(&beta, &time).unwrap_or(time[0]);
                return Err(StageError::data(format!(
                    "calib_step2 needs the outer axis locked (the step-1 record), but it moves by {outer_turn:.2} deg (from t = {t:.3} s)"
                )));
            }
            RateStep::ThreeB if outer_turn < OUTER_TURN_DEG => {
                return Err(StageError::data(format!(
                    "calib_step3b needs the outer axis to turn (the step-3 record), but it turns by {outer_turn:.2} deg in all (at least {OUTER_TURN_DEG} deg)"
                )));
            }
            _ => {}
        }
        if self.step == RateStep::ThreeB {
            self.check_outer_reversal(&beta, ctx);
        }
        let map = grid_map(&time, layout.fs);
        if !map.gaps.is_empty() {
            ctx.warn(format!(
                "{} lost rows in {} gaps (first before row {}, t = {:.3} s): the blocks they fall in are left out",
                map.lost_rows(),
                map.gaps.len(),
                map.gaps[0].row,
                map.gaps[0].time
            ));
        }
        let dtheta: Vec<Vec<f64>> = p
            .columns
            .iter()
            .zip(layout.gyro_factor)
            .map(|(c, f)| Ok(input.f64_values(c)?.iter().map(|x| x * f).collect()))
            .collect::<Result<_, StageError>>()?;
        if let Some((c, k)) = dtheta
            .iter()
            .enumerate()
            .find_map(|(c, v)| v.iter().position(|x| !x.is_finite()).map(|k| (c, k)))
        {
            return Err(StageError::data(format!(
                "`{}` is not finite at row {k}",
                p.columns[c]
            )));
        }
        let r = rate_regressors(
            &self.params,
            [&dtheta[0], &dtheta[1], &dtheta[2]],
            &theta,
            &beta,
            &map.grid,
            1.0 / layout.fs,
            earth_rate_enu(layout.latitude_deg),
            layout.block,
        );
        if r.rows.is_empty() {
            return Err(StageError::data(format!(
                "the record is shorter than one block of {} s",
                p.block_s
            )));
        }
        let steady_rad_s = STEADY_DEG_S.to_radians();
        let half = (layout
            .block
            .max((STEADY_WINDOW_S * layout.fs).round() as usize)
            / 2)
        .max(1);
        let steady: Vec<usize> = (0..r.rows.len())
            .filter(|&b| {
                let centre = r.rows[b] + 1 - layout.block.div_ceil(2);
                [&theta, &beta].iter().all(|a| {
                    rate_change(a, &time, centre, half).is_some_and(|c| c.abs() <= steady_rad_s)
                })
            })
            .collect();
        let dropped = r.rows.len() - steady.len();
        if dropped > 0 {
            let first = (0..r.rows.len())
                .find(|b| steady.binary_search(b).is_err())
                .map_or(0.0, |b| time[r.rows[b]]);
            ctx.warn(format!(
                "{dropped} of {} blocks left out because a table rate changes by more than {STEADY_DEG_S} deg/s across the {STEADY_WINDOW_S} s around them (spin-ups, reversals, stops; the first ends at t = {first:.3} s): there a residual delay and the rate change within a row distort the kinematic rate",
                r.rows.len()
            ));
        }
        // A block with lost rows is left out whole: its quantisation error is no longer the
        // difference of its two ends, which it shares with its neighbours (the whitening of
        // `rls` then starts afresh after it), and the lost rows' angle is unknown.
        let steady: Vec<usize> = steady
            .into_iter()
            .filter(|&b| r.counts[b] == layout.block)
            .collect();
        let rest_rad_s = REST_DEG_S.to_radians();
        let (keep, rests): (Vec<usize>, Vec<usize>) = steady
            .into_iter()
            .partition(|&b| r.rates[b][0].abs() >= rest_rad_s);
        if let Some(&first) = rests.first() {
            ctx.warn(format!(
                "{} blocks at rest left out (inner rate below {REST_DEG_S} deg/s; the first ends at t = {:.3} s): a rate-biased gyro at rest is locked or dithered, so its errors there are not the ones the step fits",
                rests.len(),
                time[r.rows[first]]
            ));
        }
        if keep.is_empty() {
            return Err(StageError::data(
                "no block with a steady, turning inner axis: the step needs stretches of constant rotation",
            ));
        }
        let col = |v: Vec<f64>| -> ArrayRef { Arc::new(Float64Array::from(v)) };
        // A block's mean rate in deg/h times its length in s is its angle in arcsec.
        let block_s = layout.block as f64 / layout.fs;
        let out = |values: Vec<f64>| -> ArrayRef {
            if self.p.angle {
                let mut sum = 0.0;
                col(values
                    .into_iter()
                    .map(|v| {
                        sum += v * block_s;
                        sum
                    })
                    .collect())
            } else {
                col(values)
            }
        };
        let axes_used = axes(self.step, &self.params).len();
        let mut arrays = vec![col(keep.iter().map(|&b| time[r.rows[b]]).collect())];
        for i in 0..axes_used {
            arrays.push(out(keep
                .iter()
                .map(|&b| r.residual[b][i] / DEG_PER_H)
                .collect()));
        }
        for i in 0..axes_used {
            for j in 0..self.params.len() {
                arrays.push(out(keep
                    .iter()
                    .map(|&b| r.regressors[b][i][j] / DEG_PER_H)
                    .collect()));
            }
        }
        arrays.push(Arc::new(arrow::array::UInt64Array::from(
            keep.iter().map(|&b| r.counts[b] as u64).collect::<Vec<_>>(),
        )));
        Ok(vec![Table::from_columns(
            self.schema(input.schema()),
            &arrays,
            ctx.batch_rows,
        )?])
    }
}

/// The file's pulse weights, arcsec (one or three values of the schema metadata, read as
/// `scale` reads them).
fn pulse_weights(schema: &Schema) -> Option<Vec<f64>> {
    let w = match PerColumn::parse_text(schema.metadata().get(PULSE_WEIGHT_KEY)?)? {
        PerColumn::One(w) => vec![w],
        PerColumn::Each(w) => w,
    };
    w.iter().all(|x| x.is_finite() && *x > 0.0).then_some(w)
}

/// The mean rate of `angle` over the `half` rows after `centre` minus that over the `half` rows
/// before it, per s of `time`; `None` where the record ends within the window.
pub(super) fn rate_change(angle: &[f64], time: &[f64], centre: usize, half: usize) -> Option<f64> {
    let (lo, hi) = (centre.checked_sub(half)?, centre + half);
    if hi >= angle.len() {
        return None;
    }
    let rate = |a: usize, b: usize| (angle[b] - angle[a]) / (time[b] - time[a]);
    Some(rate(centre, hi) - rate(lo, centre))
}
