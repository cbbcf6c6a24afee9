//! `strapdown`: compensated b-frame increments to velocity, attitude and position with the
//! ENU mechanization of [`crate::kernels::strapdown`] (methods.md 3.0 static base, 10.1 free
//! inertial), from an initial attitude that the turntable angles give (`C_b^n = R_x(beta)
//! R_z(theta)`, methods.md 1.5) or that the user gives as roll, pitch and heading.
//!
//! What the stage checks of the data, because the kernel cannot:
//! * Lost rows: a row's increment covers its own interval, so a lost row's rotation is
//!   missing from the record (0.3 deg at 60 deg/s and 200 Hz). Each run of lost rows is bridged
//!   with increments interpolated between its neighbours ([`crate::kernels::gap_fill`]) and
//!   the stage warns with the count and the times; every row is otherwise taken as one
//!   nominal step `1 / sample_rate_hz` (the counters count sample intervals, not the
//!   logger's time stamps, which jitter).
//! * The initial attitude: the state starts at the beginning of the first row's interval,
//!   `time[0] - dt`; the angles there are extrapolated from the first two rows. An angle the
//!   turntable recorded lags the IMU by the turntable delay; if the table already turns at
//!   the start, that is an attitude error of rate x delay (216 arcsec at 60 deg/s and 1 ms),
//!   so the stage warns unless the angle is `sync`'s delay-compensated output.

use std::f64::consts::PI;
use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sagnac_engine::schema::{field, require_column, sample_rate};
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use crate::columns::unit_in;
use crate::io::read::ASSUMED_SCHEMA_KEY;
use crate::kernels::gap_fill::{GridMap, bridge, grid_map};
use crate::kernels::simulate::geometry::{mat_mul, rot_x};
use crate::kernels::strapdown::attitude::{Mat3, dcm_from_euler};
use crate::kernels::strapdown::{Algorithm, NavConfig, NavMode, NavOutput, navigate};
use crate::signal::sync::SOURCE_COLUMN_KEY;
use crate::units::Kind;

/// File metadata keys of the site (recording format; `longitude_deg` is sagnac's addition).
pub const LATITUDE_KEY: &str = "latitude_deg";
pub const LONGITUDE_KEY: &str = "longitude_deg";
pub const HEIGHT_KEY: &str = "height_m";

/// The table counts as turning at the start above this rate, deg/s: a turntable at rest
/// moves by its encoder noise only (0.0001 deg resolution at 200 Hz is 0.02 deg/s of
/// apparent rate from a single count), and at 0.05 deg/s a 1 ms delay is 0.18 arcsec.
const START_RATE_DEG_S: f64 = 0.05;

/// Where an angle of the initial attitude comes from: a column or a fixed value in degrees.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum AngleSource {
    Fixed(f64),
    Column(String),
}

/// `initial_attitude`: `"table"` or roll, pitch and heading.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum InitialAttitude {
    Named(String),
    Euler(EulerDeg),
}

#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EulerDeg {
    pub roll_deg: f64,
    pub pitch_deg: f64,
    pub heading_deg: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StrapdownParams {
    #[serde(default = "default_gyros")]
    pub columns: Vec<String>,
    #[serde(default = "default_accs")]
    pub acc_columns: Vec<String>,
    #[serde(default = "default_time")]
    pub time: String,
    #[serde(default = "default_mode")]
    pub mode: String,
    #[serde(default = "default_algorithm")]
    pub algorithm: String,
    #[serde(default)]
    pub latitude_deg: Option<f64>,
    #[serde(default)]
    pub longitude_deg: Option<f64>,
    #[serde(default)]
    pub height_m: Option<f64>,
    #[serde(default = "default_initial")]
    pub initial_attitude: InitialAttitude,
    #[serde(default)]
    pub inner_angle: Option<AngleSource>,
    #[serde(default = "default_outer")]
    pub outer_angle: AngleSource,
    #[serde(default)]
    pub initial_velocity_enu: [f64; 3],
    #[serde(default = "default_output_rate")]
    pub output_rate_hz: f64,
}

fn default_gyros() -> Vec<String> {
    ["dtheta_x", "dtheta_y", "dtheta_z"]
        .map(String::from)
        .to_vec()
}
fn default_accs() -> Vec<String> {
    ["dv_x", "dv_y", "dv_z"].map(String::from).to_vec()
}
fn default_time() -> String {
    "time".into()
}
fn default_mode() -> String {
    "static".into()
}
fn default_algorithm() -> String {
    "higher".into()
}
fn default_initial() -> InitialAttitude {
    InitialAttitude::Named("table".into())
}
fn default_outer() -> AngleSource {
    AngleSource::Column("outer_angle".into())
}
fn default_output_rate() -> f64 {
    1.0
}

pub fn factory() -> TypedFactory<StrapdownParams> {
    let doc = StageDoc {
        kind: "strapdown".into(),
        summary: "Strapdown navigation in ENU (methods.md 3.0 and 10.1) from compensated b-frame increments: a four-sample polynomial coning/sculling update (a two-sample one leaves 1.9e-5 m/s and 3.7e-4 arcsec in 600 s under dual-axis rotation at 200 Hz), the WGS-84 Earth model and Somigliana gravity. `static`: position held and the Schuler loop open, so the velocity is the velocity error of a fixed base; `free`: free inertial, latitude and longitude integrated, height and vertical velocity held. The initial attitude is C_b^n = R_x(beta) R_z(theta) of the turntable angles at the start, or a given roll, pitch and heading. Lost rows are bridged with interpolated increments, with a warning.".into(),
        params: vec![
            ParamDoc::optional("columns", "[string]", "[\"dtheta_x\", \"dtheta_y\", \"dtheta_z\"]", "the b-frame angle increments per row (any angle unit), as `compensate` writes them"),
            ParamDoc::optional("acc_columns", "[string]", "[\"dv_x\", \"dv_y\", \"dv_z\"]", "the b-frame velocity increments per row (m/s)"),
            ParamDoc::optional("time", "string", "\"time\"", "the time column (s)"),
            ParamDoc::optional("mode", "\"static\" | \"free\"", "\"static\"", "static base (velocity = velocity error) or free inertial"),
            ParamDoc::optional("algorithm", "\"higher\" | \"two_sample\"", "\"higher\"", "coning/sculling: four-sample polynomial, or methods.md 3.0's two-sample one (for comparison)"),
            ParamDoc::optional("latitude_deg", "float", "file metadata `latitude_deg` (required from one or the other)", "site latitude").unit("deg"),
            ParamDoc::optional("longitude_deg", "float", "file metadata `longitude_deg`, else 0 (with a warning in free mode)", "site longitude (labels the position; the mechanization does not depend on it)").unit("deg"),
            ParamDoc::optional("height_m", "float", "file metadata `height_m`, else 0 with a warning", "height above the WGS-84 ellipsoid, for gravity (3.1e-6 m/s^2 per m)").unit("m"),
            ParamDoc::optional("initial_attitude", "\"table\" | { roll_deg, pitch_deg, heading_deg }", "\"table\"", "C_b^n at the start: from the turntable angles (C_b^n = R_x(beta) R_z(theta)), or Euler angles (heading clockwise from North)"),
            ParamDoc::optional("inner_angle", "string | float", "`table_angle` if the input has it (sync's delay-compensated angle), else `inner_angle`", "theta, with initial_attitude = \"table\": a column (any angle unit) or a fixed angle").unit("deg"),
            ParamDoc::optional("outer_angle", "string | float", "\"outer_angle\"", "beta, with initial_attitude = \"table\": a column (any angle unit) or a fixed angle for a locked outer axis").unit("deg"),
            ParamDoc::optional("initial_velocity_enu", "[float]", "[0, 0, 0]", "velocity at the start, East, North, Up").unit("m/s"),
            ParamDoc::optional("output_rate_hz", "float", "1", "output rows per second; sample_rate_hz must be a whole multiple of it").unit("Hz"),
        ],
        inputs: vec![PortDoc::new("in", "compensated b-frame increments (after `compensate`), time, and with initial_attitude = \"table\" the turntable angles; schema metadata `sample_rate_hz`")],
        optional_inputs: 0,
        outputs: vec![PortDoc::new("main", "at output_rate_hz: `time` (s), `v_e, v_n, v_u` (m/s), `roll, pitch` (deg), `heading` (deg, clockwise from North), `latitude, longitude` (deg), `height` (m); the state after the last whole output interval")],
        example: "[stages.nav]\ntype = \"strapdown\"\ninputs = [\"comp\"]\nparams = { mode = \"static\", output_rate_hz = 1.0 }\n".into(),
    };
    TypedFactory::new(doc, |p: StrapdownParams, _ctx: &CreateCtx| {
        let mut errors = Vec::new();
        if p.columns.len() != 3 {
            errors.push(ParamError::new(
                "columns",
                "needs the three gyro increment columns",
            ));
        }
        if p.acc_columns.len() != 3 {
            errors.push(ParamError::new(
                "acc_columns",
                "needs the three velocity increment columns",
            ));
        }
        let mode = match p.mode.as_str() {
            "static" => Some(NavMode::Static),
            "free" => Some(NavMode::Free),
            _ => {
                errors.push(ParamError::new(
                    "mode",
                    format!("`{}`: use \"static\" or \"free\"", p.mode),
                ));
                None
            }
        };
        let algorithm = match p.algorithm.as_str() {
            "higher" => Some(Algorithm::Higher),
            "two_sample" => Some(Algorithm::TwoSample),
            _ => {
                errors.push(ParamError::new(
                    "algorithm",
                    format!("`{}`: use \"higher\" or \"two_sample\"", p.algorithm),
                ));
                None
            }
        };
        if let Some(l) = p.latitude_deg
            && !(l > -90.0 && l < 90.0)
        {
            errors.push(ParamError::new("latitude_deg", "must be in (-90, 90)"));
        }
        for (name, v) in [("longitude_deg", p.longitude_deg), ("height_m", p.height_m)] {
            if v.is_some_and(|x| !x.is_finite()) {
                errors.push(ParamError::new(name, "must be finite"));
            }
        }
        let initial = match &p.initial_attitude {
            InitialAttitude::Named(s) if s == "table" => None,
            InitialAttitude::Named(s) => {
                errors.push(ParamError::new(
                    "initial_attitude",
                    format!("`{s}`: use \"table\" or {{ roll_deg, pitch_deg, heading_deg }}"),
                ));
                None
            }
            InitialAttitude::Euler(e) => {
                if ![e.roll_deg, e.pitch_deg, e.heading_deg]
                    .iter()
                    .all(|x| x.is_finite())
                    || e.pitch_deg.abs() > 90.0
                {
                    errors.push(ParamError::new(
                        "initial_attitude",
                        "roll, pitch and heading must be finite, pitch within [-90, 90] deg",
                    ));
                }
                Some(*e)
            }
        };
        for (name, a) in [
            ("inner_angle", p.inner_angle.as_ref()),
            ("outer_angle", Some(&p.outer_angle)),
        ] {
            if let Some(AngleSource::Fixed(x)) = a
                && !x.is_finite()
            {
                errors.push(ParamError::new(name, "must be finite"));
            }
        }
        if p.initial_velocity_enu.iter().any(|v| !v.is_finite()) {
            errors.push(ParamError::new("initial_velocity_enu", "must be finite"));
        }
        if !(p.output_rate_hz.is_finite() && p.output_rate_hz > 0.0) {
            errors.push(ParamError::new("output_rate_hz", "must be positive"));
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(Strapdown {
            mode: mode.unwrap_or_default(),
            algorithm: algorithm.unwrap_or_default(),
            initial,
            params: p,
        }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct Strapdown {
    params: StrapdownParams,
    mode: NavMode,
    algorithm: Algorithm,
    /// Given Euler angles; `None` for the table angles.
    initial: Option<EulerDeg>,
}

/// An angle of the initial attitude as planned: a column with its factor to rad and whether
/// it is delay-compensated, or a value in rad.
#[derive(Debug, Clone)]
enum PlannedAngle {
    Column {
        name: String,
        to_rad: f64,
        compensated: bool,
    },
    Fixed(f64),
}

/// What planning found.
struct Layout {
    fs: f64,
    decimate: usize,
    gyro_factor: [f64; 3],
    acc_factor: [f64; 3],
    latitude_deg: f64,
    longitude_deg: f64,
    height_m: f64,
    /// Inner then outer, with `initial_attitude = "table"`.
    angles: Option<[PlannedAngle; 2]>,
    warnings: Vec<String>,
}

fn output_schema(input: &Schema, rate_hz: f64) -> SchemaRef {
    let f = |n: &str, u: &str| field(n, DataType::Float64, Some(u));
    let mut md = input.metadata().clone();
    md.insert("sample_rate_hz".to_owned(), format!("{rate_hz}"));
    let fields: Vec<Field> = vec![
        f("time", "s"),
        f("v_e", "m/s"),
        f("v_n", "m/s"),
        f("v_u", "m/s"),
        f("roll", "deg"),
        f("pitch", "deg"),
        f("heading", "deg"),
        f("latitude", "deg"),
        f("longitude", "deg"),
        f("height", "m"),
    ];
    Arc::new(Schema::new_with_metadata(fields, md))
}

/// A site value: the param, else the file metadata `key`.
fn site_value(
    param: Option<f64>,
    schema: &Schema,
    key: &str,
    name: &str,
) -> Result<Option<f64>, PlanError> {
    if param.is_some() {
        return Ok(param);
    }
    match schema.metadata().get(key) {
        None => Ok(None),
        Some(text) => match text.trim().parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(Some(v)),
            _ => Err(PlanError::invalid(format!(
                "file metadata `{key}` = `{text}` is not a number; set `{name}`"
            ))
            .at_param(Some(name))),
        },
    }
}

impl Strapdown {
    fn layout(&self, schema: &Schema) -> Result<Layout, PlanError> {
        let p = &self.params;
        let mut errors = Vec::new();
        let mut warnings = Vec::new();
        let fs = sample_rate(schema).filter(|f| f.is_finite() && *f > 0.0);
        if fs.is_none() {
            errors.push(PlanError::invalid(
                "the input has no sample rate (schema metadata `sample_rate_hz`): the increments' interval is needed",
            ));
        }
        let mut columns = |names: &[String], kind: Kind, what: &str| -> [f64; 3] {
            let mut out = [f64::NAN; 3];
            for (i, c) in names.iter().enumerate() {
                let param = format!("{what}[{i}]");
                match require_column(schema, c, &[DataType::Float64], Some(&param)) {
                    Ok(f) => match unit_in(f, &[kind], &param) {
                        Ok(u) => out[i] = u.si,
                        Err(e) => errors.push(e),
                    },
                    Err(e) => errors.push(e),
                }
            }
            out
        };
        let gyro_factor = columns(&p.columns, Kind::Angle, "columns");
        let acc_factor = columns(&p.acc_columns, Kind::Velocity, "acc_columns");
        if let Err(e) = require_column(schema, &p.time, &[DataType::Float64], Some("time")) {
            errors.push(e);
        }
        let mut decimate = 1;
        if let Some(fs) = fs {
            let ratio = fs / p.output_rate_hz;
            let r = ratio.round();
            if r < 1.0 || (ratio - r).abs() > 1e-6 * ratio {
                errors.push(
                    PlanError::invalid(format!(
                        "output_rate_hz = {}: the sample rate {fs} Hz is not a whole multiple of it",
                        p.output_rate_hz
                    ))
                    .at_param(Some("output_rate_hz")),
                );
            } else {
                decimate = r as usize;
            }
        }
        let mut site = |param, key, name| match site_value(param, schema, key, name) {
            Ok(v) => v,
            Err(e) => {
                errors.push(e);
                Some(0.0)
            }
        };
        let latitude = site(p.latitude_deg, LATITUDE_KEY, "latitude_deg");
        let longitude = site(p.longitude_deg, LONGITUDE_KEY, "longitude_deg");
        let height = site(p.height_m, HEIGHT_KEY, "height_m");
        let latitude_deg = match latitude {
            Some(l) if l > -90.0 && l < 90.0 => l,
            Some(l) => {
                errors.push(
                    PlanError::invalid(format!(
                        "latitude {l} deg (file metadata `{LATITUDE_KEY}`) is not in (-90, 90)"
                    ))
                    .at_param(Some("latitude_deg")),
                );
                0.0
            }
            // Validation without the file: its metadata is unknown, not absent.
            None if schema.metadata().contains_key(ASSUMED_SCHEMA_KEY) => 0.0,
            None => {
                errors.push(
                    PlanError::invalid(format!(
                        "no latitude: set `latitude_deg` or give the file metadata `{LATITUDE_KEY}` (the Earth rate and gravity depend on it)"
                    ))
                    .at_param(Some("latitude_deg")),
                );
                0.0
            }
        };
        let longitude_deg = longitude.unwrap_or_else(|| {
            // A static run holds the position: the longitude labels nothing that moves.
            if self.mode == NavMode::Free {
                warnings.push(format!(
                "no longitude (`longitude_deg` or file metadata `{LONGITUDE_KEY}`): 0 assumed; it only labels the position"
            ));
            }
            0.0
        });
        let assumed = schema.metadata().contains_key(ASSUMED_SCHEMA_KEY);
        let height_m = height.unwrap_or_else(|| {
            if !assumed {
                warnings.push(format!(
                "no height (`height_m` or file metadata `{HEIGHT_KEY}`): 0 m assumed; gravity is off by 3.1e-6 m/s^2 per metre of error, which a static run shows in v_u"
            ));
            }
            0.0
        });
        let angles = if self.initial.is_some() {
            None
        } else {
            let inner = p.inner_angle.clone().unwrap_or_else(|| {
                if schema.field_with_name("table_angle").is_ok() {
                    AngleSource::Column("table_angle".into())
                } else {
                    AngleSource::Column("inner_angle".into())
                }
            });
            let mut plan_angle = |src: &AngleSource, name: &str, what: &str| match src {
                AngleSource::Fixed(deg) => Some(PlannedAngle::Fixed(deg.to_radians())),
                AngleSource::Column(c) => match schema.field_with_name(c) {
                    Err(_) => {
                        errors.push(
                            PlanError::invalid(format!(
                                "initial_attitude = \"table\" needs the {what}: the input has no column `{c}`; give `{name}` as a column or a fixed angle in degrees (a locked axis), or give initial_attitude = {{ roll_deg, pitch_deg, heading_deg }}"
                            ))
                            .at_param(Some(name)),
                        );
                        None
                    }
                    Ok(f) => {
                        if !matches!(f.data_type(), DataType::Float64) {
                            errors.push(
                                PlanError::invalid(format!(
                                    "column `{c}` is {}, the angle must be Float64",
                                    f.data_type()
                                ))
                                .at_param(Some(name)),
                            );
                            return None;
                        }
                        match unit_in(f, &[Kind::Angle], name) {
                            Ok(u) => Some(PlannedAngle::Column {
                                name: c.clone(),
                                to_rad: u.si,
                                compensated: f.metadata().contains_key(SOURCE_COLUMN_KEY),
                            }),
                            Err(e) => {
                                errors.push(e);
                                None
                            }
                        }
                    }
                },
            };
            let i = plan_angle(&inner, "inner_angle", "inner-gimbal angle theta");
            let o = plan_angle(&p.outer_angle, "outer_angle", "outer-gimbal angle beta");
            i.zip(o).map(|(i, o)| [i, o])
        };
        PlanError::collect(errors)?;
        Ok(Layout {
            fs: fs.unwrap_or(1.0),
            decimate,
            gyro_factor,
            acc_factor,
            latitude_deg,
            longitude_deg,
            height_m,
            angles,
            warnings,
        })
    }

    fn needed_columns(&self, layout: &Layout) -> Vec<String> {
        let mut cols: Vec<String> = self
            .params
            .columns
            .iter()
            .chain(&self.params.acc_columns)
            .cloned()
            .collect();
        cols.push(self.params.time.clone());
        for a in layout.angles.iter().flatten() {
            if let PlannedAngle::Column { name, .. } = a {
                cols.push(name.clone());
            }
        }
        cols
    }
}

/// The angle at the start of the first row's interval, `time[0] - dt`, rad, extrapolated
/// linearly from the first two rows (the angle difference taken modulo a turn, as a recorded
/// angle wraps), and the rate there, rad/s.
fn start_angle(values: &[f64], to_rad: f64, fs: f64) -> (f64, f64) {
    let a0 = values[0] * to_rad;
    if values.len() < 2 {
        return (a0, 0.0);
    }
    let mut d = values[1] * to_rad - a0;
    d -= (d / (2.0 * PI)).round() * 2.0 * PI;
    (a0 - d, d * fs)
}

fn rot_z(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
}

fn gap_warning(map: &GridMap) -> Option<String> {
    if map.gaps.is_empty() {
        return None;
    }
    let shown: Vec<String> = map
        .gaps
        .iter()
        .take(5)
        .map(|g| format!("{} before row {} (t = {:.3} s)", g.lost, g.row, g.time))
        .collect();
    Some(format!(
        "{} lost rows in {} gaps ({}{}): bridged with increments interpolated between the rows around each gap; each adds about a pulse of attitude error and, under rotation, the rate's change across the gap",
        map.lost_rows(),
        map.gaps.len(),
        shown.join(", "),
        if map.gaps.len() > 5 { ", ..." } else { "" }
    ))
}

impl Stage for Strapdown {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let layout = self.layout(&inputs[0])?;
        let mut plan = StagePlan::new(vec![output_schema(&inputs[0], self.params.output_rate_hz)])
            .needs(vec![Needs::Columns {
                columns: self.needed_columns(&layout),
                passthrough: false,
            }])
            .whole_series();
        for w in layout.warnings {
            plan = plan.warn(w);
        }
        Ok(plan)
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = &inputs[0];
        let layout = self
            .layout(input.schema())
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let p = &self.params;
        let time = input.f64_values(&p.time)?;
        if time.is_empty() {
            return Err(StageError::data("the input has no rows"));
        }
        if let Some(k) = crate::kernels::scan::first_not_increasing(&time) {
            return Err(StageError::data(format!(
                "`{}` does not increase at row {k} ({} after {})",
                p.time,
                time[k],
                time[k - 1]
            )));
        }
        let map = grid_map(&time, layout.fs);
        if let Some(w) = gap_warning(&map) {
            ctx.warn(w);
        }
        if !map.short_steps.is_empty() {
            let (row, step) = map.short_steps[0];
            ctx.warn(format!(
                "{} time steps shorter than half a sample interval (first at row {row}, {step:.6} s): each row is taken as one interval",
                map.short_steps.len()
            ));
        }
        let read = |names: &[String], factor: &[f64; 3]| -> Result<[Vec<f64>; 3], StageError> {
            let mut out: [Vec<f64>; 3] = Default::default();
            for (i, c) in names.iter().enumerate() {
                let v: Vec<f64> = input.f64_values(c)?.iter().map(|x| x * factor[i]).collect();
                out[i] = bridge(&v, &map);
            }
            Ok(out)
        };
        let dtheta = read(&p.columns, &layout.gyro_factor)?;
        let dv = read(&p.acc_columns, &layout.acc_factor)?;
        let dt = 1.0 / layout.fs;
        let grid_time: Vec<f64> = (0..map.rows()).map(|g| time[0] + g as f64 * dt).collect();

        let c0 = match (&self.initial, &layout.angles) {
            (Some(e), _) => dcm_from_euler(
                e.roll_deg.to_radians(),
                e.pitch_deg.to_radians(),
                e.heading_deg.to_radians(),
            ),
            (None, Some([inner, outer])) => {
                let at_start = |a: &PlannedAngle, what: &str| -> Result<f64, StageError> {
                    match a {
                        PlannedAngle::Fixed(x) => Ok(*x),
                        PlannedAngle::Column {
                            name,
                            to_rad,
                            compensated,
                        } => {
                            let v = input.f64_values(name)?;
                            let head = &v[..v.len().min(2)];
                            if let Some(k) = head.iter().position(|x| !x.is_finite()) {
                                return Err(StageError::data(format!(
                                    "the {what} `{name}` is not finite at row {k}: the initial attitude needs it"
                                )));
                            }
                            let (angle, rate) = start_angle(head, *to_rad, layout.fs);
                            let rate_deg = rate.to_degrees();
                            if !compensated && rate_deg.abs() > START_RATE_DEG_S {
                                ctx.warn(format!(
                                    "the table turns at {rate_deg:.3} deg/s about the {what} at the start (t = {:.3} s) and `{name}` is not delay-compensated: the initial attitude is off by this rate times the turntable delay ({:.1} arcsec per ms); use sync's output or start the record at rest",
                                    time[0],
                                    rate_deg.abs() * 3.6
                                ));
                            }
                            Ok(angle)
                        }
                    }
                };
                let theta = at_start(inner, "inner axis")?;
                let beta = at_start(outer, "outer axis")?;
                mat_mul(&rot_x(beta), &rot_z(theta))
            }
            (None, None) => return Err(StageError::Internal("the angles are planned".into())),
        };

        let mut cfg = NavConfig::new(
            dt,
            layout.latitude_deg,
            layout.longitude_deg,
            layout.height_m,
        );
        cfg.mode = self.mode;
        cfg.algorithm = self.algorithm;
        cfg.initial_velocity_enu = p.initial_velocity_enu;
        let mut out = NavOutput::default();
        navigate(
            &cfg,
            &c0,
            [&dtheta[0], &dtheta[1], &dtheta[2]],
            [&dv[0], &dv[1], &dv[2]],
            &grid_time,
            layout.decimate,
            &mut out,
        )
        .map_err(|e| StageError::data(e.to_string()))?;
        // Output times: the recorded time of the row an output follows (a bridged row has
        // none and keeps its grid time).
        let mut recorded = vec![f64::NAN; map.rows()];
        for (k, &g) in map.grid.iter().enumerate() {
            recorded[g] = time[k];
        }
        let out_time: Vec<f64> = out
            .time
            .iter()
            .map(|t| {
                let g = ((t - time[0]) * layout.fs).round() as usize;
                let r = recorded[g.min(map.rows() - 1)];
                if r.is_nan() { *t } else { r }
            })
            .collect();
        let schema = output_schema(input.schema(), p.output_rate_hz);
        let col = |v: Vec<f64>| -> ArrayRef { Arc::new(Float64Array::from(v)) };
        let arrays = vec![
            col(out_time),
            col(out.v_e),
            col(out.v_n),
            col(out.v_u),
            col(out.roll_deg),
            col(out.pitch_deg),
            col(out.heading_deg),
            col(out.lat_deg),
            col(out.lon_deg),
            col(out.h_m),
        ];
        Ok(vec![Table::from_columns(schema, &arrays, ctx.batch_rows)?])
    }
}
