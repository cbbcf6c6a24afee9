//! `sync`: the delay between the turntable angle record and the IMU, estimated from the gyro
//! angle about the rotation axis, and the turntable angle compensated for it (methods.md 4).
//!
//! Conventions (recording-format.md): row `k`'s gyro value is the mean rate over
//! `(t_{k-1}, t_k]`; `scale` converts pulses with the nominal interval `1/fs`, so the angle
//! increment of a row is `rate / fs` whatever the actual time step (after a lost row the next
//! row still covers one sample; the lost interval is bridged, see
//! [`crate::kernels::delay::angle_difference`]). The gyro angle of the first row lies before
//! `t_0` and is not used: both angles are accumulated from `t_0`.
//!
//! Gyro angle about the rotation axis: `Delta theta^b = (C_b^a)^-1 Delta theta^a`, the rows of
//! `C_b^a` being the input axes `(sin a cos az_i, sin a sin az_i, cos a)` (tilt `a`, azimuths
//! `az_i`, in the order of the gyro columns); for the ideal triad the z component is
//! `(Delta theta_1 + Delta theta_2 + Delta theta_3) / sqrt(3)`. Earth rate about that axis,
//! `w_ie (-cos L sin beta + sin L cos beta)` (`C_b^n = R_x(beta) R_z(theta)`), is removed.

use std::borrow::Cow;
use std::sync::Arc;

use arrow::array::{ArrayRef, BooleanArray, Float64Array, RecordBatch, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use nalgebra::Matrix3;
use sagnac_engine::schema::{field, require_column, sample_rate};
use sagnac_engine::table::f64_array;
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use crate::columns::{numeric_columns, unit_in};
use crate::kernels::angle::unwrap;
use crate::kernels::delay::{
    MIN_RATE_CHANGE_DEG_S, Observability, angle_difference, angle_difference_in_place,
    central_rate, compensate, delay_fit_options, delay_regressor, difference_against,
    estimate_delay, fixed_delay, rate_change_rms, rate_half_rows, rate_noise, time_gaps,
};
use crate::kernels::scan::{first_non_finite, first_not_increasing};
use crate::kernels::simulate::{DEG, EARTH_RATE_RAD_S};
use crate::kernels::weighted_sum::weighted_sum;
use crate::units::{Kind, Unit, factor};

/// Schema metadata key with the site latitude (recording format).
pub const LATITUDE_KEY: &str = "latitude_deg";
/// Name of the outer-gimbal angle column used for the Earth term when present.
pub const OUTER_ANGLE_COLUMN: &str = "outer_angle";
/// Pulse weight assumed for the frozen-quantisation part of the standard error when the
/// schema has no `pulse_weight_arcsec`, arcsec.
pub const DEFAULT_QUANTUM_ARCSEC: f64 = 1.0;
/// Tilt of every gyro axis from the rotation axis in the ideal triad, deg (arccos(1/sqrt 3)).
pub const IDEAL_TILT_DEG: f64 = 54.735_610_317_245_35;

/// `delay`: estimate it, or a fixed number of seconds.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum DelayParam {
    Fixed(f64),
    Named(String),
}

impl Default for DelayParam {
    fn default() -> Self {
        Self::Named("estimate".into())
    }
}

/// `fallback_delay_s`: a number of seconds, or `"metadata"` (the file's [`DELAY_KEY`]).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum FallbackDelay {
    Given(f64),
    Named(String),
}

/// File metadata key with a turntable delay measured elsewhere, s (what `fallback_delay_s =
/// "metadata"` applies when the record cannot show its own).
pub const DELAY_KEY: &str = "turntable_delay_s";

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SyncParams {
    #[serde(default = "default_gyros")]
    pub columns: Vec<String>,
    #[serde(default = "default_time")]
    pub time: String,
    #[serde(default = "default_angle")]
    pub angle: String,
    #[serde(default = "default_output")]
    pub output: String,
    #[serde(default = "default_tilt")]
    pub tilt_deg: f64,
    #[serde(default = "default_azimuths")]
    pub azimuths_deg: Vec<f64>,
    #[serde(default)]
    pub latitude_deg: Option<f64>,
    #[serde(default)]
    pub outer_angle_deg: Option<f64>,
    #[serde(default)]
    pub outer_output: Option<String>,
    #[serde(default)]
    pub delay: DelayParam,
    #[serde(default)]
    pub fallback_delay_s: Option<FallbackDelay>,
    #[serde(default = "default_min_rate_change")]
    pub min_rate_change_deg_s: f64,
    #[serde(default = "default_window")]
    pub window_s: f64,
}

fn default_gyros() -> Vec<String> {
    ["gyro_x", "gyro_y", "gyro_z"].map(str::to_owned).to_vec()
}
fn default_time() -> String {
    "time".into()
}
fn default_angle() -> String {
    "inner_angle".into()
}
fn default_output() -> String {
    "table_angle".into()
}
fn default_tilt() -> f64 {
    IDEAL_TILT_DEG
}
fn default_azimuths() -> Vec<f64> {
    vec![0.0, 120.0, 240.0]
}
fn default_min_rate_change() -> f64 {
    MIN_RATE_CHANGE_DEG_S
}
fn default_window() -> f64 {
    20.0
}

pub fn factory() -> TypedFactory<SyncParams> {
    let doc = StageDoc {
        kind: "sync".into(),
        summary: "Delay between the turntable angle and the integrated gyro angle about the rotation axis (robust least squares with a serial-correlation-robust standard error, methods.md 4), and the turntable angle unwrapped and compensated for it. Says so instead of giving a number when the record has no change of rate.".into(),
        params: vec![
            ParamDoc::optional("columns", "[string]", "[\"gyro_x\", \"gyro_y\", \"gyro_z\"]", "the three gyro rate columns (any rate unit), in the order of `azimuths_deg`"),
            ParamDoc::optional("time", "string", "\"time\"", "the time column"),
            ParamDoc::optional("angle", "string", "\"inner_angle\"", "the turntable angle about the rotation axis (any angle unit, wrapped or not)"),
            ParamDoc::optional("output", "string", "\"table_angle\"", "name of the new column: the unwrapped, delay-compensated angle"),
            ParamDoc::optional("tilt_deg", "float", "54.7356 (arccos(1/sqrt 3))", "tilt of each gyro input axis from the rotation axis").unit("deg"),
            ParamDoc::optional("azimuths_deg", "[float]", "[0, 120, 240]", "azimuth of each gyro axis about the rotation axis, one per column").unit("deg"),
            ParamDoc::optional("latitude_deg", "float", "file metadata `latitude_deg`; without either no Earth rate is removed (the bias term absorbs it)", "site latitude, for the Earth rate about the axis").unit("deg"),
            ParamDoc::optional("outer_output", "string", "none", "also compensate the `outer_angle` column with the same delay (both encoders are sampled together) into a column of this name, unwrapped, in deg; for dual-axis motion, where the outer rate changes"),
            ParamDoc::optional("outer_angle_deg", "float", "the `outer_angle` column if present, else 0", "outer-gimbal angle beta, for the Earth rate about the axis").unit("deg"),
            ParamDoc::optional("delay", "\"estimate\" | float", "\"estimate\"", "estimate the delay, or apply this one (seconds; positive: the angle record lags)").unit("s"),
            ParamDoc::optional("fallback_delay_s", "float | \"metadata\"", "none: an unobservable delay is an error", "the delay to apply when the record cannot show it (the table rate never changes: a delay at constant rate is an encoder angle offset), in seconds, or \"metadata\" for the file metadata `turntable_delay_s`; the `delay` result then says `source = given`. At constant rate the delay only shifts the phases of the rotation harmonics, which `harmonic_fit` absorbs, so 0 is a fair choice for noise figures (methods.md 12.5)").unit("s"),
            ParamDoc::optional("window_s", "float", "20", "the fit compares the angles after removing their running mean over this window, so slow drift (bias instability, temperature trend) cannot bias the delay; 0 = one global fit").unit("s"),
            ParamDoc::optional("min_rate_change_deg_s", "float", "0.01", "the delay counts as observable only if the rms change of the table rate (beyond constant rate and the linear terms) is at least this and 10 times the rate noise").unit("deg/s"),
        ],
        inputs: vec![PortDoc::new("in", "a recording with gyro rates (after `scale`), time and the turntable angle; schema metadata `sample_rate_hz`")],
        optional_inputs: 0,
        outputs: vec![
            PortDoc::new("main", "the input unchanged plus `table_angle` (Float64, deg): unwrapped and compensated, theta_T(t + delay) by interpolation"),
            PortDoc::new("delay", "one row: `delay_s, delay_std_s` (s; null when not estimated), `observable`, `applied_delay_s` (s), `applied_from` (estimated | fixed | given: where `applied_delay_s` came from), `residual_rms` (arcsec), `rate_change_deg_s, rate_noise_deg_s` (deg/s), `delay_std_iid_s` (s, the iid standard error, too small for these residuals: a diagnostic), `kappa_ppm`, `bias_deg_h` (of a global fit with the delay fixed) with their standard errors `kappa_std_ppm`, `bias_std_deg_h` and `kappa_bias_correlation` (at constant rate they are nearly collinear, the correlation near -1: only `kappa * rate + bias` is well determined; at one exact rate kappa is held at 0, its std and the correlation are null and bias is the combination), `rows, gaps, downweighted`"),
            PortDoc::new("difference", "for a plot, about 10 Hz: `time` (s), `before`, `after` (arcsec): the angle difference gyro - table with the fitted scale and bias terms and the mean removed, before and after compensation"),
        ],
        example: "[stages.sync]\ntype = \"sync\"\ninputs = [\"rate\"]\nparams = { columns = [\"gyro_x\", \"gyro_y\", \"gyro_z\"], angle = \"inner_angle\" }\n".into(),
    };
    TypedFactory::new(doc, |p: SyncParams, _ctx: &CreateCtx| {
        let mut errors = Vec::new();
        let fixed = match &p.delay {
            DelayParam::Named(s) if s == "estimate" => None,
            DelayParam::Fixed(x) if x.is_finite() => Some(*x),
            _ => {
                errors.push(ParamError::new(
                    "delay",
                    "use \"estimate\" or a finite number of seconds",
                ));
                None
            }
        };
        if p.columns.len() != 3 {
            errors.push(ParamError::new(
                "columns",
                format!(
                    "{} columns given; the axis angle needs the three gyros",
                    p.columns.len()
                ),
            ));
        }
        if p.azimuths_deg.len() != p.columns.len() || p.azimuths_deg.iter().any(|a| !a.is_finite())
        {
            errors.push(ParamError::new(
                "azimuths_deg",
                format!(
                    "{} finite azimuths needed, one per gyro column",
                    p.columns.len()
                ),
            ));
        }
        if !p.tilt_deg.is_finite() {
            errors.push(ParamError::new("tilt_deg", "must be finite"));
        }
        if let Some(l) = p.latitude_deg
            && !(-90.0..=90.0).contains(&l)
        {
            errors.push(ParamError::new("latitude_deg", "must be in [-90, 90]"));
        }
        if p.outer_angle_deg.is_some_and(|b| !b.is_finite()) {
            errors.push(ParamError::new("outer_angle_deg", "must be finite"));
        }
        match &p.fallback_delay_s {
            None => {}
            Some(FallbackDelay::Given(d)) if d.is_finite() => {}
            Some(FallbackDelay::Named(s)) if s == "metadata" => {}
            Some(_) => errors.push(ParamError::new(
                "fallback_delay_s",
                format!("use a finite number of seconds or \"metadata\" (the file metadata `{DELAY_KEY}`)"),
            )),
        }
        if !(p.window_s.is_finite() && p.window_s >= 0.0) {
            errors.push(ParamError::new("window_s", "must be >= 0 seconds"));
        }
        if !(p.min_rate_change_deg_s.is_finite() && p.min_rate_change_deg_s >= 0.0) {
            errors.push(ParamError::new("min_rate_change_deg_s", "must be >= 0"));
        }
        let weights = if errors.is_empty() {
            match axis_weights(p.tilt_deg, &p.azimuths_deg) {
                Some(w) => w,
                None => {
                    errors.push(ParamError::new(
                        "tilt_deg",
                        "the gyro axes are linearly dependent (tilt 0 or 90 deg, or equal azimuths): no axis angle can be formed",
                    ));
                    [0.0; 3]
                }
            }
        } else {
            [0.0; 3]
        };
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(SyncStage {
            params: p,
            fixed,
            weights,
        }) as Box<dyn Stage>)
    })
}

/// The delay of the file metadata [`DELAY_KEY`], s.
fn given_delay(schema: &Schema) -> Result<f64, String> {
    let text = schema.metadata().get(DELAY_KEY).ok_or_else(|| {
        format!("the delay is not observable and `fallback_delay_s = \"metadata\"`, but the file has no metadata `{DELAY_KEY}`; give the delay in seconds instead")
    })?;
    text.trim()
        .parse::<f64>()
        .ok()
        .filter(|t| t.is_finite())
        .ok_or_else(|| format!("file metadata `{DELAY_KEY}` = `{text}` is not a delay in seconds"))
}

/// The z row of `(C_b^a)^-1`: weights of the gyro angles in the angle about the axis.
pub fn axis_weights(tilt_deg: f64, azimuths_deg: &[f64]) -> Option<[f64; 3]> {
    let (st, ct) = (tilt_deg * DEG).sin_cos();
    let c = Matrix3::from_fn(|i, j| {
        let (sa, ca) = (azimuths_deg[i] * DEG).sin_cos();
        [st * ca, st * sa, ct][j]
    });
    // Conditioning guard: a nearly singular triad would amplify noise without bound.
    let svd = c.svd(false, false);
    let (smax, smin) = (svd.singular_values.max(), svd.singular_values.min());
    if smin <= 1e-6 * smax {
        return None;
    }
    let inv = c.try_inverse()?;
    Some([inv[(2, 0)], inv[(2, 1)], inv[(2, 2)]])
}

#[derive(Debug)]
pub struct SyncStage {
    params: SyncParams,
    fixed: Option<f64>,
    weights: [f64; 3],
}

/// What planning resolved.
struct Resolved {
    /// Per gyro: factor to deg/s.
    gyro_to_deg_s: Vec<f64>,
    angle_to_deg: f64,
    time_to_s: f64,
    fs: f64,
    latitude_deg: Option<f64>,
    /// Use the `outer_angle` column (factor to deg) for the Earth term.
    outer_column: Option<f64>,
    /// Quantum of the angle comparison (the largest pulse weight), deg.
    quantum_deg: f64,
}

/// Field metadata of the compensated angle: the name of the recorded angle column it was made
/// from.
pub const SOURCE_COLUMN_KEY: &str = "source_column";

fn nullable(name: &str, dt: DataType, unit: Option<&str>) -> Field {
    let f = field(name, dt, unit);
    let md = f.metadata().clone();
    Field::new(name, f.data_type().clone(), true).with_metadata(md)
}

fn delay_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        nullable("delay_s", DataType::Float64, Some("s")),
        nullable("delay_std_s", DataType::Float64, Some("s")),
        Field::new("observable", DataType::Boolean, false),
        field("applied_delay_s", DataType::Float64, Some("s")),
        Field::new("applied_from", DataType::Utf8, false),
        field("residual_rms", DataType::Float64, Some("arcsec")),
        field("rate_change_deg_s", DataType::Float64, Some("deg/s")),
        field("rate_noise_deg_s", DataType::Float64, Some("deg/s")),
        nullable("delay_std_iid_s", DataType::Float64, Some("s")),
        field("kappa_ppm", DataType::Float64, Some("ppm")),
        field("bias_deg_h", DataType::Float64, Some("deg/h")),
        nullable("kappa_std_ppm", DataType::Float64, Some("ppm")),
        field("bias_std_deg_h", DataType::Float64, Some("deg/h")),
        nullable("kappa_bias_correlation", DataType::Float64, None),
        Field::new("rows", DataType::UInt64, false),
        Field::new("gaps", DataType::UInt64, false),
        Field::new("downweighted", DataType::UInt64, false),
    ]))
}

fn difference_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        field("time", DataType::Float64, Some("s")),
        field("before", DataType::Float64, Some("arcsec")),
        field("after", DataType::Float64, Some("arcsec")),
    ]))
}

impl SyncStage {
    fn resolve(&self, schema: &Schema) -> Result<(Resolved, Vec<String>), PlanError> {
        let p = &self.params;
        let mut errors = Vec::new();
        let mut warnings = Vec::new();
        let time_to_s = match require_column(schema, &p.time, &[DataType::Float64], Some("time")) {
            Ok(f) => match sagnac_engine::schema::unit_of(f) {
                None => 1.0,
                Some(_) => match unit_in(f, &[Kind::Time], "time") {
                    Ok(u) => u.si,
                    Err(e) => {
                        errors.push(e);
                        1.0
                    }
                },
            },
            Err(e) => {
                errors.push(e);
                1.0
            }
        };
        let mut gyro_to_deg_s = Vec::new();
        match numeric_columns(schema, &p.columns, "columns") {
            Ok(fields) => {
                for (i, f) in fields.iter().enumerate() {
                    match unit_in(f, &[Kind::Rate], &format!("columns[{i}]")) {
                        Ok(u) => gyro_to_deg_s.push(factor(u.name, "deg/s").expect("rate")),
                        Err(e) => errors.push(e),
                    }
                }
            }
            Err(e) => errors.push(e),
        }
        let angle_to_deg = match numeric_columns(schema, std::slice::from_ref(&p.angle), "angle") {
            Ok(f) => match unit_in(f[0], &[Kind::Angle], "angle") {
                Ok(u) => factor(u.name, "deg").expect("angle"),
                Err(e) => {
                    errors.push(e);
                    1.0
                }
            },
            Err(e) => {
                errors.push(e.at_param(Some("angle")));
                1.0
            }
        };
        if schema.field_with_name(&p.output).is_ok() {
            errors.push(
                PlanError::invalid(format!(
                    "the input already has a column `{}`; choose another `output`",
                    p.output
                ))
                .at_param(Some("output")),
            );
        }
        let fs = sample_rate(schema);
        if fs.is_none() {
            errors.push(PlanError::invalid(
                "the input has no sample rate (schema metadata `sample_rate_hz`); give it in `read`",
            ));
        }
        let latitude_deg = match p.latitude_deg {
            Some(l) => Some(l),
            None => match schema.metadata().get(LATITUDE_KEY) {
                Some(text) => match text.trim().parse::<f64>() {
                    Ok(l) if (-90.0..=90.0).contains(&l) => Some(l),
                    _ => {
                        errors.push(
                            PlanError::invalid(format!(
                                "file metadata `{LATITUDE_KEY}` = `{text}` is not a latitude in [-90, 90]; set `latitude_deg`"
                            ))
                            .at_param(Some("latitude_deg")),
                        );
                        None
                    }
                },
                None => {
                    warnings.push(format!(
                        "no latitude (param `latitude_deg` or file metadata `{LATITUDE_KEY}`): Earth rate is not removed; the bias term absorbs it and the delay is unaffected"
                    ));
                    None
                }
            },
        };
        if let Some(name) = &p.outer_output {
            let usable = schema
                .field_with_name(OUTER_ANGLE_COLUMN)
                .ok()
                .is_some_and(|f| {
                    sagnac_engine::schema::unit_of(f)
                        .and_then(Unit::parse)
                        .is_some_and(|u| u.kind == Kind::Angle)
                        && sagnac_engine::schema::NUMERIC.contains(f.data_type())
                });
            if !usable {
                errors.push(
                    PlanError::invalid(format!(
                        "outer_output = `{name}` compensates the column `{OUTER_ANGLE_COLUMN}`, but the input has no numeric angle column of that name"
                    ))
                    .at_param(Some("outer_output")),
                );
            }
            if p.outer_angle_deg.is_some() {
                errors.push(
                    PlanError::invalid(
                        "outer_output needs the outer angle column; outer_angle_deg replaces it with a fixed angle",
                    )
                    .at_param(Some("outer_output")),
                );
            }
            if schema.field_with_name(name).is_ok() || *name == p.output {
                errors.push(
                    PlanError::invalid(format!(
                        "the output already has a column `{name}`; choose another `outer_output`"
                    ))
                    .at_param(Some("outer_output")),
                );
            }
        }
        let outer_column = if p.outer_angle_deg.is_some() {
            None
        } else {
            schema
                .field_with_name(OUTER_ANGLE_COLUMN)
                .ok()
                .and_then(|f| {
                    let u = sagnac_engine::schema::unit_of(f).and_then(Unit::parse)?;
                    (u.kind == Kind::Angle
                        && sagnac_engine::schema::NUMERIC.contains(f.data_type()))
                    .then(|| factor(u.name, "deg").expect("angle"))
                })
        };
        // The counters' quantum: the file's pulse weights (kept in the schema by `scale`).
        let quantum_deg = schema
            .metadata()
            .get(crate::signal::scale::PULSE_WEIGHT_KEY)
            .and_then(|t| crate::columns::PerColumn::parse_text(t))
            .and_then(|w| w.resolve(1).ok().or_else(|| w.resolve(3).ok()))
            .map_or(DEFAULT_QUANTUM_ARCSEC, |w| {
                w.iter().copied().fold(0.0, f64::max)
            })
            / 3600.0;
        PlanError::collect(errors)?;
        Ok((
            Resolved {
                quantum_deg,
                gyro_to_deg_s,
                angle_to_deg,
                time_to_s,
                fs: fs.expect("checked"),
                latitude_deg,
                outer_column,
            },
            warnings,
        ))
    }

    fn main_schema(&self, schema: &Schema) -> SchemaRef {
        let mut fields: Vec<Field> = schema.fields().iter().map(|f| f.as_ref().clone()).collect();
        // The compensated angle is interpolated, so the encoder's rounding no longer shows in
        // it; the column it came from is named for stages that need that rounding.
        let out = field(&self.params.output, DataType::Float64, Some("deg"));
        let mut md = out.metadata().clone();
        md.insert(SOURCE_COLUMN_KEY.to_owned(), self.params.angle.clone());
        fields.push(out.with_metadata(md));
        if let Some(name) = &self.params.outer_output {
            let out = field(name, DataType::Float64, Some("deg"));
            let mut md = out.metadata().clone();
            md.insert(SOURCE_COLUMN_KEY.to_owned(), OUTER_ANGLE_COLUMN.to_owned());
            fields.push(out.with_metadata(md));
        }
        Arc::new(Schema::new_with_metadata(fields, schema.metadata().clone()))
    }
}

impl Stage for SyncStage {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let schema = &inputs[0];
        let (r, warnings) = self.resolve(schema)?;
        let mut needs = self.params.columns.clone();
        needs.push(self.params.time.clone());
        needs.push(self.params.angle.clone());
        if r.outer_column.is_some() || self.params.outer_output.is_some() {
            needs.push(OUTER_ANGLE_COLUMN.to_owned());
        }
        let mut plan = StagePlan::new(vec![
            self.main_schema(schema),
            delay_schema(),
            difference_schema(),
        ])
        .needs(vec![Needs::Columns {
            columns: needs,
            passthrough: true,
        }])
        .whole_series();
        for w in warnings {
            plan = plan.warn(w);
        }
        Ok(plan)
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = &inputs[0];
        let (r, _) = self
            .resolve(input.schema())
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let p = &self.params;
        let time_column = input.f64_column(&p.time)?;
        let load_time = || -> Result<Cow<'_, [f64]>, StageError> {
            // Seconds already (the usual case): borrowed, not copied.
            let time = if r.time_to_s == 1.0 {
                Cow::Borrowed(&*time_column)
            } else {
                let mut v = time_column.to_vec();
                scale_in_place(&mut v, r.time_to_s);
                Cow::Owned(v)
            };
            if let Some(k) = first_not_increasing(&time) {
                return Err(StageError::data(format!(
                    "time does not increase at row {k} (time {} s)",
                    time[k]
                )));
            }
            Ok(time)
        };
        let angle_column = input.f64_column(&p.angle)?;
        let load_angle = || -> Result<Cow<'_, [f64]>, StageError> {
            // Degrees already (the usual case): borrowed, not copied.
            let wrapped = if r.angle_to_deg == 1.0 {
                Cow::Borrowed(&*angle_column)
            } else {
                let mut v = angle_column.to_vec();
                scale_in_place(&mut v, r.angle_to_deg);
                Cow::Owned(v)
            };
            if let Some(k) = first_non_finite(&wrapped) {
                return Err(StageError::data(format!(
                    "column `{}` is not finite at row {k}",
                    p.angle
                )));
            }
            Ok(wrapped)
        };
        let (time, wrapped) = rayon::join(load_time, load_angle);
        let (time, wrapped) = (time?, wrapped?);
        let n = time.len();
        if n < 10 {
            return Err(StageError::data(format!(
                "{n} rows are too few to estimate a delay"
            )));
        }
        let dt = 1.0 / r.fs;

        // Gyro angle about the axis per row, Earth rate removed.
        let earth = r.latitude_deg.map(|l| {
            let w = EARTH_RATE_RAD_S / DEG; // deg/s
            let lr = l * DEG;
            (w * lr.cos(), w * lr.sin())
        });
        // The outer angle, borrowed, with its factor to degrees (applied where it is read).
        let outer = match r.outer_column {
            Some(f) => Some((input.f64_column(OUTER_ANGLE_COLUMN)?, f)),
            None => None,
        };
        let beta_const = p.outer_angle_deg.unwrap_or(0.0);
        let half_rows = rate_half_rows(r.fs);
        // The gyro side and the table side are independent until they are compared.
        let gyro_angle = || -> Result<Vec<f64>, StageError> {
            let weights: Vec<f64> = (0..p.columns.len())
                .map(|i| self.weights[i] * r.gyro_to_deg_s[i] * dt)
                .collect();
            let chunks: Vec<Vec<Float64Array>> = p
                .columns
                .iter()
                .map(|c| input.f64_chunks(c))
                .collect::<Result<_, _>>()?;
            let earth_along = |beta_deg: f64| {
                earth.map_or(0.0, |(wn, wu)| {
                    let beta = beta_deg * DEG;
                    (-wn * beta.sin() + wu * beta.cos()) * dt
                })
            };
            // A locked outer angle makes the Earth term one constant, subtracted in the sum.
            let minus = if outer.is_none() {
                earth_along(beta_const)
            } else {
                0.0
            };
            // Batch by batch from the table (the columns of one table share their batches),
            // all the columns at once: nothing is copied whole.
            let mut inc = vec![0.0; n];
            let mut offset = 0;
            for b in 0..chunks.first().map_or(0, Vec::len) {
                let cols: Vec<&[f64]> = chunks.iter().map(|c| c[b].values().as_ref()).collect();
                let len = cols[0].len();
                weighted_sum(&cols, &weights, minus, &mut inc[offset..offset + len]);
                offset += len;
            }
            // A non-finite input makes its row's sum non-finite: only then is each column
            // searched, to name the first bad value of the first column that has one.
            if let Some(row) = first_non_finite(&inc) {
                for (c, col) in p.columns.iter().zip(&chunks) {
                    let mut start = 0;
                    for chunk in col {
                        if let Some(k) = first_non_finite(chunk.values()) {
                            let k = start + k;
                            return Err(StageError::data(format!(
                                "column `{c}` is not finite at row {k}"
                            )));
                        }
                        start += chunk.len();
                    }
                }
                return Err(StageError::data(format!(
                    "the weighted sum of the gyro columns overflows at row {row}"
                )));
            }
            if let (Some((outer, f)), Some(_)) = (&outer, earth) {
                // The outer angle is locked for most records: the term changes only with it.
                let (mut last, mut term) = (beta_const, earth_along(beta_const));
                for (s, &b) in inc.iter_mut().zip(outer.iter()) {
                    let beta = b * f;
                    if beta.to_bits() != last.to_bits() {
                        (last, term) = (beta, earth_along(beta));
                    }
                    *s -= term;
                }
            }
            Ok(inc)
        };
        // One-row rates for interpolation (exact to a ramp corner), smoothed ones as regressor.
        let table_angle = || {
            let mut table = Vec::new();
            unwrap(&time, &wrapped, 360.0, &mut table);
            let rate_over = |half: usize| {
                let mut rate = Vec::new();
                central_rate(&time, &table, half, &mut rate);
                rate
            };
            let (rate, local_rate) = rayon::join(|| rate_over(half_rows), || rate_over(1));
            (table, rate, local_rate)
        };
        let (inc, (table, rate, local_rate)) = rayon::join(gyro_angle, table_angle);
        // Freed buffers are reused by the allocator: dropping what is done with keeps the
        // stage from mapping (and zeroing) fresh memory for its later 29 MB vectors.
        drop(wrapped);
        let inc = inc?;
        // Without gaps `d` telescopes (`d_k = sum of the gyro increments - (table_k - table_0)`),
        // so the difference after compensation follows from it and `d` is summed over the gyro
        // increments in their own buffer (one 29 MB vector fewer at the stage's peak); across
        // gaps the bridging depends on the table angle, and the difference after is summed
        // afresh from the increments, which are kept.
        let gaps = time_gaps(&time, dt);
        let (d, inc) = if gaps > 0 {
            ctx.warn(format!(
                "{gaps} gaps in time (lost rows): each lost row's gyro angle is bridged with the turntable's"
            ));
            let mut d = Vec::new();
            angle_difference(&time, &inc, &table, &local_rate, dt, &mut d);
            (d, Some(inc))
        } else {
            let mut d = inc;
            angle_difference_in_place(&time, &mut d, &table, &local_rate, dt);
            (d, None)
        };

        let fit_err = |e: crate::kernels::robust_ls::FitError| {
            StageError::data(format!("the delay fit failed: {e}"))
        };
        // With no gap the regressor is the rate itself (no rate change was lost, so
        // `delay_regressor` would subtract 0 at every row): no copy of it is made.
        let mut with_gaps = Vec::new();
        if gaps > 0 {
            delay_regressor(&time, &rate, dt, &mut with_gaps);
        }
        let regressor: &[f64] = if gaps > 0 { &with_gaps } else { &rate };
        let (rate_change, noise) = rayon::join(
            || rate_change_rms(&time, &table, regressor),
            || rate_noise(&rate, half_rows),
        );
        let rate_change = rate_change.map_err(fit_err)?;
        let observability = Observability::new(rate_change, noise, p.min_rate_change_deg_s);
        let observable = observability.observable;
        let opts = delay_fit_options(r.fs);
        let (fit, estimated, source) = match self.fixed {
            Some(tau) => (
                fixed_delay(&time, &d, &table, &local_rate, dt, tau, &opts).map_err(fit_err)?,
                false,
                "fixed",
            ),
            None if observable => (
                estimate_delay(
                    &time,
                    &d,
                    &table,
                    regressor,
                    &local_rate,
                    dt,
                    r.quantum_deg,
                    (0.5 * p.window_s * r.fs).round() as usize,
                    &opts,
                )
                .map_err(fit_err)?
                .0,
                true,
                "estimated",
            ),
            None => {
                let why = format!(
                    "the delay is not observable: the table rate never changes (by {rate_change:.3e} deg/s rms beyond constant rate, below the {:.3e} deg/s needed), and at one rate a delay is indistinguishable from an encoder angle offset",
                    observability.threshold_deg_s,
                );
                let tau = match &p.fallback_delay_s {
                    Some(FallbackDelay::Given(t)) => {
                        ctx.warn(format!(
                            "{why}; applying the given `fallback_delay_s` = {t} s"
                        ));
                        *t
                    }
                    Some(FallbackDelay::Named(_)) => {
                        let t = given_delay(input.schema()).map_err(StageError::data)?;
                        ctx.warn(format!(
                            "{why}; applying the file metadata `{DELAY_KEY}` = {t} s"
                        ));
                        t
                    }
                    None => {
                        return Err(StageError::data(format!(
                            "{why}. Record a spin-up from rest or a reversal, or give the delay: param `fallback_delay_s` (seconds, or \"metadata\" for the file metadata `{DELAY_KEY}`); for noise figures 0 is fair, since the harmonic fit absorbs the phase shift it causes"
                        )));
                    }
                };
                (
                    fixed_delay(&time, &d, &table, &local_rate, dt, tau, &opts).map_err(fit_err)?,
                    false,
                    "given",
                )
            }
        };
        if estimated && !fit.fit.converged {
            ctx.warn("the robust delay fit did not converge in its iteration limit");
        }
        drop(with_gaps);
        drop(rate);
        let applied = fit.delay_s;
        let mut compensated = Vec::new();
        compensate(&time, &table, &local_rate, applied, &mut compensated);

        // The outer angle with the same delay: both encoders are sampled together.
        let outer_col = match &p.outer_output {
            None => None,
            Some(_) => {
                let f = input.schema().field_with_name(OUTER_ANGLE_COLUMN)?;
                let to_deg = sagnac_engine::schema::unit_of(f)
                    .and_then(|u| factor(u, "deg").ok())
                    .ok_or_else(|| StageError::Internal("outer angle unit checked".into()))?;
                let raw: Vec<f64> = input
                    .f64_values(OUTER_ANGLE_COLUMN)?
                    .iter()
                    .map(|b| b * to_deg)
                    .collect();
                if let Some(k) = raw.iter().position(|b| !b.is_finite()) {
                    return Err(StageError::data(format!(
                        "`{OUTER_ANGLE_COLUMN}` is not finite at row {k}"
                    )));
                }
                let mut unwrapped = Vec::new();
                unwrap(&time, &raw, 360.0, &mut unwrapped);
                let mut outer_rate = Vec::new();
                central_rate(&time, &unwrapped, 1, &mut outer_rate);
                let mut out = Vec::new();
                compensate(&time, &unwrapped, &outer_rate, applied, &mut out);
                Some(Float64Array::from(out))
            }
        };

        // Main: the input columns untouched plus the new ones, sliced along the input batches.
        let main_schema = self.main_schema(input.schema());
        let new_col = Float64Array::from(compensated);
        let compensated: &[f64] = new_col.values();
        let mut start = 0;
        let mut batches = Vec::with_capacity(input.batches().len());
        for b in input.batches() {
            let mut cols = b.columns().to_vec();
            cols.push(Arc::new(new_col.slice(start, b.num_rows())) as ArrayRef);
            if let Some(o) = &outer_col {
                cols.push(Arc::new(o.slice(start, b.num_rows())) as ArrayRef);
            }
            start += b.num_rows();
            batches.push(RecordBatch::try_new(main_schema.clone(), cols)?);
        }
        let main = Table::new(main_schema, batches)?;

        let to_arcsec = 3600.0;
        let delay_cols: Vec<ArrayRef> = vec![
            Arc::new(Float64Array::from(vec![estimated.then_some(fit.delay_s)])),
            Arc::new(Float64Array::from(vec![if estimated {
                fit.delay_std_s
            } else {
                None
            }])),
            Arc::new(BooleanArray::from(vec![observable])),
            f64_array(vec![applied]),
            Arc::new(StringArray::from(vec![source])),
            f64_array(vec![fit.fit.residual_rms * to_arcsec]),
            f64_array(vec![rate_change]),
            f64_array(vec![noise]),
            Arc::new(Float64Array::from(vec![if estimated {
                fit.delay_std_iid_s
            } else {
                None
            }])),
            f64_array(vec![fit.kappa * 1e6]),
            f64_array(vec![fit.bias_deg_s * 3600.0]),
            Arc::new(Float64Array::from(vec![fit.kappa_std().map(|k| k * 1e6)])),
            f64_array(vec![fit.bias_std_deg_s() * 3600.0]),
            Arc::new(Float64Array::from(vec![fit.kappa_bias_correlation()])),
            Arc::new(UInt64Array::from(vec![n as u64])),
            Arc::new(UInt64Array::from(vec![gaps as u64])),
            Arc::new(UInt64Array::from(vec![fit.fit.downweighted as u64])),
        ];
        let delay = Table::from_columns(delay_schema(), &delay_cols, ctx.batch_rows)?;

        // Before / after: d with the fitted linear terms and the mean removed.
        let mut d_after = Vec::new();
        if let Some(inc) = &inc {
            angle_difference(&time, inc, compensated, &local_rate, dt, &mut d_after);
        }
        let after_at = |k: usize| {
            if inc.is_some() {
                d_after[k]
            } else {
                difference_against(d[k], (table[0], table[k]), (compensated[0], compensated[k]))
            }
        };
        let linear =
            |k: usize| fit.kappa * (table[k] - table[0]) + fit.bias_deg_s * (time[k] - time[0]);
        let step = (r.fs / 10.0).round().max(1.0) as usize;
        let (before, after) = rayon::join(
            || centred(n, step, |k| d[k] - linear(k), to_arcsec),
            || centred(n, step, |k| after_at(k) - linear(k), to_arcsec),
        );
        let pick = |v: &[f64]| f64_array(v.iter().step_by(step).copied().collect());
        let diff_cols: Vec<ArrayRef> = vec![pick(&time), before, after];
        let difference = Table::from_columns(difference_schema(), &diff_cols, ctx.batch_rows)?;
        Ok(vec![main, delay, difference])
    }
}

/// `value` less its mean over rows `0..n`, times `scale`, on every `step`-th row (a generic,
/// so that `value` is inlined into both loops).
fn centred(n: usize, step: usize, value: impl Fn(usize) -> f64, scale: f64) -> ArrayRef {
    let mean = (0..n).map(&value).sum::<f64>() / n as f64;
    f64_array(
        (0..n)
            .step_by(step)
            .map(|k| (value(k) - mean) * scale)
            .collect(),
    )
}

/// `v *= factor`, skipped for the common factor 1.
fn scale_in_place(v: &mut [f64], factor: f64) {
    if factor != 1.0 {
        for x in v {
            *x *= factor;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::recording::recording_table;
    use crate::kernels::simulate::{Mode, SimParams, Truth, simulate};
    use crate::signal::test_stage::run_stage;

    /// A simulated rate-biased record scaled to deg/h (rest, spin-up to 60 deg/s, constant).
    fn scaled(params: &SimParams) -> (Table, Truth) {
        let (raw, truth) = recording_table(simulate(params).unwrap(), 4096).unwrap();
        let (mut out, _) = run_stage(
            &crate::signal::scale::factory(),
            "columns = [\"gyro_x\", \"gyro_y\", \"gyro_z\"]\nto = \"deg/h\"",
            &[raw],
        )
        .unwrap();
        (out.remove(0), truth)
    }

    fn sim(seed: u64, duration_s: f64) -> SimParams {
        SimParams {
            seed,
            duration_s,
            mode: Mode::RateBiased,
            inner_rate_deg_s: 60.0,
            delay_s: 1e-3,
            accelerometers: false,
            ..SimParams::default()
        }
    }

    fn value(t: &Table, c: &str) -> Option<f64> {
        let col = t.column(c).unwrap();
        let a = col.as_any().downcast_ref::<Float64Array>().unwrap();
        (!arrow::array::Array::is_null(a, 0)).then(|| a.value(0))
    }

    fn flag(t: &Table, c: &str) -> bool {
        let col = t.column(c).unwrap();
        col.as_any()
            .downcast_ref::<BooleanArray>()
            .unwrap()
            .value(0)
    }

    fn source(t: &Table) -> String {
        let col = t.column("applied_from").unwrap();
        col.as_any()
            .downcast_ref::<StringArray>()
            .unwrap()
            .value(0)
            .to_owned()
    }

    fn with_metadata(t: &Table, metadata: arrow::datatypes::Metadata) -> Table {
        let schema = Arc::new(t.schema().as_ref().clone().with_metadata(metadata));
        let batches = t
            .batches()
            .iter()
            .map(|b| b.clone().with_schema(schema.clone()).unwrap())
            .collect();
        Table::new(schema, batches).unwrap()
    }

    fn rows(t: &Table, from: usize) -> Table {
        let b = t.to_batch().unwrap();
        let b = b.slice(from, b.num_rows() - from);
        Table::new(t.schema().clone(), vec![b]).unwrap()
    }

    /// `t` with rows `rows` of column `name` set to `value`, in batches of 1000 rows.
    fn with_values(t: &Table, name: &str, rows: &[usize], value: f64) -> Table {
        let b = t.to_batch().unwrap();
        let idx = t.schema().index_of(name).unwrap();
        let mut v = t.f64_values(name).unwrap();
        for &k in rows {
            v[k] = value;
        }
        let mut cols = b.columns().to_vec();
        cols[idx] = f64_array(v);
        Table::from_columns(t.schema().clone(), &cols, 1000).unwrap()
    }

    #[test]
    fn a_non_finite_gyro_or_angle_value_is_named_with_its_first_row() {
        let (rec, _) = scaled(&sim(3, 60.0));
        // The first bad row of the first bad column, as a column-by-column pass finds it.
        let bad = with_values(&rec, "gyro_z", &[1500], f64::NAN);
        let bad = with_values(&bad, "gyro_y", &[9000, 2500], f64::INFINITY);
        let err = run_stage(&factory(), "", &[bad]).unwrap_err();
        assert!(
            err.contains("column `gyro_y` is not finite at row 2500"),
            "{err}"
        );
        let bad = with_values(&rec, "inner_angle", &[7000, 4200], f64::NAN);
        let err = run_stage(&factory(), "", &[bad]).unwrap_err();
        assert!(
            err.contains("column `inner_angle` is not finite at row 4200"),
            "{err}"
        );
    }

    #[test]
    fn ideal_triad_weights_are_the_mean_over_sqrt3() {
        let w = axis_weights(IDEAL_TILT_DEG, &[0.0, 120.0, 240.0]).unwrap();
        for x in w {
            assert!((x - 1.0 / 3f64.sqrt()).abs() < 1e-12, "{w:?}");
        }
        // A non-ideal triad: the weights invert C_b^a (slow oracle: solve C^T w = e_z).
        let az = [3.0, 118.0, 245.0];
        let w = axis_weights(50.0, &az).unwrap();
        for j in 0..3 {
            let s: f64 = (0..3)
                .map(|i| {
                    let u = [
                        (50.0 * DEG).sin() * (az[i] * DEG).cos(),
                        (50.0 * DEG).sin() * (az[i] * DEG).sin(),
                        (50.0 * DEG).cos(),
                    ];
                    w[i] * u[j]
                })
                .sum();
            assert!((s - if j == 2 { 1.0 } else { 0.0 }).abs() < 1e-12);
        }
        assert!(axis_weights(0.0, &[0.0, 120.0, 240.0]).is_none());
    }

    #[test]
    fn a_one_ms_delay_is_recovered_within_ten_microseconds() {
        let (rec, truth) = scaled(&sim(1, 120.0));
        let (out, warnings) = run_stage(&factory(), "", std::slice::from_ref(&rec)).unwrap();
        let delay = &out[1];
        assert!(flag(delay, "observable"));
        let tau = value(delay, "delay_s").unwrap();
        let se = value(delay, "delay_std_s").unwrap();
        assert!((tau - truth.delay_s).abs() < 1e-5, "tau {tau}");
        assert!(se > 0.0 && se < 1e-5, "se {se}");
        assert!(warnings.is_empty(), "{warnings:?}");
        // After a short spin-up the table turns at constant rate: kappa and the bias are told
        // apart only by the first seconds, and their estimates are almost fully anticorrelated.
        let (ks, bs) = (
            value(delay, "kappa_std_ppm").unwrap(),
            value(delay, "bias_std_deg_h").unwrap(),
        );
        let corr = value(delay, "kappa_bias_correlation").unwrap();
        assert!(
            ks > 0.0 && bs > 0.0 && ks.is_finite() && bs.is_finite(),
            "{ks} {bs}"
        );
        assert!((-1.0..-0.9).contains(&corr), "correlation {corr}");
        // The combination kappa * rate + bias is known far better than either term: its
        // standard error, from the covariance, is a small fraction of the bias's.
        let rate_deg_h = 60.0 * 3600.0;
        let combined =
            ((ks * 1e-6 * rate_deg_h).powi(2) + bs * bs + 2.0 * corr * ks * 1e-6 * rate_deg_h * bs)
                .max(0.0)
                .sqrt();
        assert!(combined < 0.5 * bs, "combined {combined} vs bias {bs}");
        // The compensated angle is the true (undelayed) table angle to the encoder resolution.
        let main = &out[0];
        assert_eq!(main.num_rows(), rec.num_rows());
        let time = main.f64_values("time").unwrap();
        let angle = main.f64_values("table_angle").unwrap();
        let worst = time
            .iter()
            .zip(&angle)
            .skip(1)
            .take(time.len() - 2)
            .map(|(&t, &a)| (a - truth.inner_angle_deg_at(t)).abs())
            .fold(0.0, f64::max);
        // Encoder rounding (5e-5 deg at most), the rate times the delay estimate's error, and
        // next to a ramp corner the interpolation across the kink (a dt^2 / 8).
        let bound = 5.1e-5 + 60.0 * (tau - truth.delay_s).abs() + 30.0 * 0.005f64.powi(2) / 8.0;
        assert!(worst < bound, "worst {worst} deg");
        // Passthrough columns keep their buffers.
        let a = rec.batches()[0].column(1).to_data();
        let b = main.batches()[0].column(1).to_data();
        assert_eq!(a.buffers()[0].as_ptr(), b.buffers()[0].as_ptr());
        // After compensation the angle difference is at the noise level, before it shows the
        // 60 deg/s x 1 ms = 216 arcsec step of the spin-up.
        let diff = &out[2];
        let before = diff.f64_values("before").unwrap();
        let after = diff.f64_values("after").unwrap();
        let span = |v: &[f64]| {
            v.iter().copied().fold(f64::MIN, f64::max) - v.iter().copied().fold(f64::MAX, f64::min)
        };
        assert!(span(&before) > 150.0, "{}", span(&before));
        assert!(span(&after) < 10.0, "{}", span(&after));
        assert!((diff.num_rows() as f64 - 1200.0).abs() < 2.0);
    }

    #[test]
    fn a_record_without_a_change_of_rate_says_why_and_goes_on_only_with_a_given_delay() {
        let (rec, _) = scaled(&sim(2, 60.0));
        // Rows after the spin-up (5 s rest + 2 s ramp): the record starts mid-rotation.
        let cropped = rows(&rec, 1600);
        let err = run_stage(&factory(), "", std::slice::from_ref(&cropped)).unwrap_err();
        assert!(
            err.contains("not observable")
                && err.contains("never changes")
                && err.contains("fallback_delay_s"),
            "{err}"
        );
        // The given delay is applied instead, and marked as given.
        let (out, warnings) = run_stage(
            &factory(),
            "fallback_delay_s = 0.002",
            std::slice::from_ref(&cropped),
        )
        .unwrap();
        let delay = &out[1];
        assert!(!flag(delay, "observable"));
        assert_eq!(value(delay, "delay_s"), None);
        assert_eq!(value(delay, "delay_std_s"), None);
        assert!(value(delay, "rate_change_deg_s").unwrap() < 0.01);
        assert_eq!(source(delay), "given");
        assert!(
            warnings.iter().any(|w| w.contains("not observable")),
            "{warnings:?}"
        );
        assert_eq!(value(&out[1], "applied_delay_s"), Some(0.002));
        let time = out[0].f64_values("time").unwrap();
        let raw = out[0].f64_values("inner_angle").unwrap();
        let comp = out[0].f64_values("table_angle").unwrap();
        // 60 deg/s x 2 ms = 0.12 deg ahead (modulo the unwrap).
        let k = time.len() / 2;
        let shift = (comp[k] - raw[k]).rem_euclid(360.0);
        assert!((shift - 0.12).abs() < 2e-4, "{shift}");
        // From the file metadata, or an error naming the key when it is missing.
        let err = run_stage(
            &factory(),
            "fallback_delay_s = \"metadata\"",
            std::slice::from_ref(&cropped),
        )
        .unwrap_err();
        assert!(err.contains(DELAY_KEY), "{err}");
        let mut md = cropped.schema().metadata().clone();
        md.insert(DELAY_KEY.to_owned(), "0.0015".to_owned());
        let tagged = with_metadata(&cropped, md);
        let (out, _) = run_stage(&factory(), "fallback_delay_s = \"metadata\"", &[tagged]).unwrap();
        assert_eq!(value(&out[1], "applied_delay_s"), Some(0.0015));
        assert_eq!(source(&out[1]), "given");
    }

    #[test]
    fn one_exact_rate_from_the_first_row_is_not_a_singular_fit() {
        // No rest, no spin-up, no ripple, no encoder rounding: the table angle is exactly
        // proportional to time, so the scale term cannot be told from the bias.
        let mut p = sim(5, 60.0);
        p.rate_ripple = Some(Vec::new());
        p.encoder_resolution_deg = 0.0;
        let (rec, _) = scaled(&p);
        let cropped = rows(&rec, 1600);
        let (out, _) = run_stage(&factory(), "fallback_delay_s = 0.0", &[cropped]).unwrap();
        let delay = &out[1];
        assert!(!flag(delay, "observable"));
        assert_eq!(value(delay, "applied_delay_s"), Some(0.0));
        assert!(value(delay, "bias_std_deg_h").unwrap().is_finite());
    }

    #[test]
    fn the_outer_angle_is_compensated_with_the_same_delay() {
        // Dual-axis motion (step 3: inner 60, outer 6 deg/s after the rest) with a 1 ms delay
        // on both encoders: `outer_output` is the true outer angle at the IMU's times, as
        // `table_angle` is the inner one.
        let mut p = crate::kernels::simulate::preset("step3").unwrap();
        p.duration_s = 40.0;
        p.encoder_resolution_deg = 0.0;
        p.accelerometers = false;
        let rec = simulate(&p).unwrap();
        let truth_outer: Vec<f64> = rec
            .time
            .iter()
            .map(|&t| rec.truth.outer_angle_deg_at(t))
            .collect();
        let (raw, _) = recording_table(rec, 4096).unwrap();
        let (mut scaled, _) = run_stage(
            &crate::signal::scale::factory(),
            "columns = [\"gyro_x\", \"gyro_y\", \"gyro_z\"]\nto = \"deg/h\"",
            &[raw],
        )
        .unwrap();
        let scaled = scaled.remove(0);
        let (out, _) = run_stage(
            &factory(),
            "outer_output = \"outer_table_angle\"",
            std::slice::from_ref(&scaled),
        )
        .unwrap();
        let f = out[0]
            .schema()
            .field_with_name("outer_table_angle")
            .unwrap()
            .clone();
        assert_eq!(
            f.metadata().get(SOURCE_COLUMN_KEY).map(String::as_str),
            Some(OUTER_ANGLE_COLUMN)
        );
        let got = out[0].f64_values("outer_table_angle").unwrap();
        let recorded = out[0].f64_values(OUTER_ANGLE_COLUMN).unwrap();
        // Where the outer axis turns at 6 deg/s the recorded angle lags by 6e-3 deg; the
        // compensated one is within what the estimated delay's error leaves (microseconds).
        let (mut worst, mut lag) = (0.0_f64, 0.0_f64);
        for k in 2000..got.len() - 1 {
            worst = worst.max((got[k] - truth_outer[k]).abs());
            let mut d = recorded[k] - truth_outer[k];
            d -= (d / 360.0).round() * 360.0;
            lag = lag.max(d.abs());
        }
        assert!(lag > 5e-3, "the recorded angle lags: {lag}");
        assert!(worst < 1e-4, "compensated outer angle off by {worst} deg");
        // Errors: no outer angle column, a fixed outer angle, a name taken.
        let keep: Vec<usize> = (0..scaled.schema().fields().len())
            .filter(|&i| scaled.schema().field(i).name() != OUTER_ANGLE_COLUMN)
            .collect();
        let e =
            run_stage(&factory(), "outer_output = \"b\"", &[scaled.project(&keep)]).unwrap_err();
        assert!(e.contains("no numeric angle column"), "{e}");
        let e = run_stage(
            &factory(),
            "outer_output = \"b\"\nouter_angle_deg = 0.0",
            std::slice::from_ref(&scaled),
        )
        .unwrap_err();
        assert!(e.contains("outer_angle_deg replaces it"), "{e}");
        let e = run_stage(&factory(), "outer_output = \"time\"", &[scaled]).unwrap_err();
        assert!(e.contains("choose another `outer_output`"), "{e}");
    }

    #[test]
    fn a_fixed_delay_is_applied_and_not_estimated() {
        let (rec, _) = scaled(&sim(3, 30.0));
        let (out, _) = run_stage(&factory(), "delay = 0.0015", &[rec]).unwrap();
        let delay = &out[1];
        assert_eq!(value(delay, "delay_s"), None);
        assert_eq!(value(delay, "applied_delay_s"), Some(0.0015));
        let src = delay.column("applied_from").unwrap();
        assert_eq!(
            src.as_any().downcast_ref::<StringArray>().unwrap().value(0),
            "fixed"
        );
    }

    #[test]
    fn lost_rows_and_wraps_do_not_disturb_the_estimate() {
        let mut p = sim(4, 60.0);
        // 60 deg/s: the angle wraps every 6 s; lose rows in the rest, the ramp and the run.
        p.dropped_rows = vec![300, 1100, 1101, 1250, 4000, 4001, 4002, 9000];
        let (rec, truth) = scaled(&p);
        let (out, warnings) = run_stage(&factory(), "", &[rec]).unwrap();
        let tau = value(&out[1], "delay_s").unwrap();
        assert!((tau - truth.delay_s).abs() < 1e-5, "tau {tau}");
        let gaps = out[1].column("gaps").unwrap();
        assert_eq!(
            gaps.as_any()
                .downcast_ref::<UInt64Array>()
                .unwrap()
                .value(0),
            5
        );
        assert!(
            warnings.iter().any(|w| w.contains("5 gaps")),
            "{warnings:?}"
        );
        let time = out[0].f64_values("time").unwrap();
        let angle = out[0].f64_values("table_angle").unwrap();
        for (&t, &a) in time.iter().zip(&angle).skip(1).take(time.len() - 2) {
            // Encoder rounding (5e-5 deg), the rate times the delay estimate's error, and
            // next to a ramp corner the interpolation across the kink (a dt^2 / 8).
            let bound = 5.1e-5 + 60.0 * (tau - truth.delay_s).abs() + 30.0 * 0.005f64.powi(2) / 8.0;
            assert!((a - truth.inner_angle_deg_at(t)).abs() < bound, "t {t}");
        }
    }

    #[test]
    fn bad_inputs_are_plan_errors_naming_the_parameter() {
        let (rec, _) = scaled(&sim(5, 2.0));
        let e = run_stage(&factory(), "angle = \"nope\"", std::slice::from_ref(&rec)).unwrap_err();
        assert!(
            e.contains("missing column `nope`") && e.contains("angle"),
            "{e}"
        );
        let e = run_stage(
            &factory(),
            "angle = \"temperature\"",
            std::slice::from_ref(&rec),
        )
        .unwrap_err();
        assert!(e.contains("unit `degC`"), "{e}");
        let e = run_stage(
            &factory(),
            "columns = [\"gyro_x\", \"gyro_y\", \"inner_angle\"]",
            std::slice::from_ref(&rec),
        )
        .unwrap_err();
        assert!(e.contains("inner_angle") && e.contains("columns[2]"), "{e}");
        let (raw, _) = recording_table(simulate(&sim(5, 2.0)).unwrap(), 4096).unwrap();
        let e = run_stage(&factory(), "", &[raw]).unwrap_err();
        assert!(e.contains("unit `pulse`"), "{e}");
        let e = run_stage(
            &factory(),
            "columns = [\"gyro_x\"]",
            std::slice::from_ref(&rec),
        )
        .unwrap_err();
        assert!(e.contains("columns"), "{e}");
        let e = run_stage(&factory(), "delay = \"guess\"", std::slice::from_ref(&rec)).unwrap_err();
        assert!(e.contains("delay"), "{e}");
        let e = run_stage(&factory(), "output = \"inner_angle\"", &[rec]).unwrap_err();
        assert!(e.contains("already has a column"), "{e}");
    }

    /// Delay error and reported standard error over seeds of the 120 s spin-up record.
    fn coverage(seeds: std::ops::Range<u64>) -> Vec<(f64, f64)> {
        seeds
            .map(|seed| {
                let (rec, truth) = scaled(&sim(100 + seed, 120.0));
                let (out, _) = run_stage(&factory(), "", &[rec]).unwrap();
                let tau = value(&out[1], "delay_s").unwrap();
                let se = value(&out[1], "delay_std_s").unwrap();
                (tau - truth.delay_s, se)
            })
            .collect()
    }

    #[test]
    fn the_standard_error_covers_the_error_on_a_few_seeds() {
        for (err, se) in coverage(0..3) {
            assert!(err.abs() < 1e-5, "error {err}");
            // Three draws: |z| < 3.5 fails by chance with probability ~1e-3.
            assert!((err / se).abs() < 3.5, "error {err} se {se}");
        }
    }

    #[test]
    #[ignore = "coverage study over 20 simulated records (fast in release)"]
    fn the_standard_error_matches_the_scatter_over_seeds() {
        // Measured (seeds 100..120, 20 s high-pass window): worst error 1.2 us, z rms 0.75
        // (the SE is somewhat conservative). Without the window (one global fit): mean error
        // -0.57 us from the simulator's steep bias trend, z rms 1.09; iid SE 0.09 us, z ~ 5.
        let runs = coverage(0..20);
        let n = runs.len() as f64;
        let z_rms = (runs.iter().map(|(e, s)| (e / s).powi(2)).sum::<f64>() / n).sqrt();
        let worst = runs.iter().map(|(e, _)| e.abs()).fold(0.0, f64::max);
        eprintln!("z rms {z_rms}, worst error {worst}");
        assert!(worst < 1e-5, "worst error {worst}");
        // 20 seeds: the rms of 20 standard normals is 1 +- 0.16 (1 sigma).
        assert!((0.6..1.6).contains(&z_rms), "z rms {z_rms}");
    }

    #[test]
    fn delay_observability_decides_as_the_stage_does() {
        // With a spin-up, without one, and with lost rows: the shared kernel function gives
        // the stage's numbers bit for bit (`sagnac inspect` relies on it).
        let (rec, _) = scaled(&SimParams {
            dropped_rows: vec![3000, 3001, 7000],
            ..sim(4, 40.0)
        });
        for table in [rec.clone(), rows(&rec, 1600), rows(&rec, 500)] {
            let (out, _) = run_stage(
                &factory(),
                "fallback_delay_s = 0.0",
                std::slice::from_ref(&table),
            )
            .unwrap();
            let delay = &out[1];
            let time = table.f64_values("time").unwrap();
            let mut angle = Vec::new();
            unwrap(
                &time,
                &table.f64_values("inner_angle").unwrap(),
                360.0,
                &mut angle,
            );
            let fs = sample_rate(table.schema()).unwrap();
            let o = crate::kernels::delay::delay_observability(
                &time,
                &angle,
                fs,
                MIN_RATE_CHANGE_DEG_S,
            )
            .unwrap();
            assert_eq!(o.observable, flag(delay, "observable"));
            assert_eq!(Some(o.rate_change_deg_s), value(delay, "rate_change_deg_s"));
            assert_eq!(Some(o.rate_noise_deg_s), value(delay, "rate_noise_deg_s"));
        }
    }
}
