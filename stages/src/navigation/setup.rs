//! What the navigation stages share: the increment columns, the site and the initial attitude
//! as planned from the input schema, and at run time the increments bridged over lost rows
//! and the initial `C_b^n` (see [`super::strapdown`] for what is checked and why).

use std::f64::consts::PI;

use arrow::datatypes::{DataType, Schema};
use sagnac_engine::schema::{require_column, sample_rate};
use sagnac_engine::{ExecCtx, ParamDoc, ParamError, PlanError, StageError, Table};
use serde::Deserialize;

use crate::columns::unit_in;
use crate::io::read::ASSUMED_SCHEMA_KEY;
use crate::kernels::gap_fill::{GridMap, bridge, grid_map};
use crate::kernels::simulate::geometry::{mat_mul, rot_x, rot_z};
use crate::kernels::strapdown::attitude::{Mat3, dcm_from_euler};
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

/// The initial attitude a stage that needs none asks the setup for.
pub const LEVEL: EulerDeg = EulerDeg {
    roll_deg: 0.0,
    pitch_deg: 0.0,
    heading_deg: 0.0,
};

/// The docs of the params the alignment stages share with the navigation: the increment
/// columns, the time and the site.
pub fn increment_param_docs() -> Vec<ParamDoc> {
    vec![
        ParamDoc::optional(
            "columns",
            "[string]",
            "[\"dtheta_x\", \"dtheta_y\", \"dtheta_z\"]",
            "the compensated b-frame angle increments (after `compensate`)",
        ),
        ParamDoc::optional(
            "acc_columns",
            "[string]",
            "[\"dv_x\", \"dv_y\", \"dv_z\"]",
            "the compensated b-frame velocity increments",
        ),
        ParamDoc::optional("time", "string", "\"time\"", "the time column"),
        ParamDoc::optional(
            "latitude_deg",
            "float",
            "file metadata `latitude_deg`",
            "site latitude",
        )
        .unit("deg"),
        ParamDoc::optional(
            "height_m",
            "float",
            "file metadata `height_m`, else 0 with a warning",
            "site height, for gravity",
        )
        .unit("m"),
    ]
}

/// The checks of those params that need no schema, pushed to `errors`.
pub fn check_increment_params(
    columns: &[String],
    acc_columns: &[String],
    latitude_deg: Option<f64>,
    errors: &mut Vec<ParamError>,
) {
    if columns.len() != 3 {
        errors.push(ParamError::new(
            "columns",
            "needs the three gyro increment columns",
        ));
    }
    if acc_columns.len() != 3 {
        errors.push(ParamError::new(
            "acc_columns",
            "needs the three velocity increment columns",
        ));
    }
    if let Some(l) = latitude_deg
        && !(l > -90.0 && l < 90.0)
    {
        errors.push(ParamError::new("latitude_deg", "must be in (-90, 90)"));
    }
}

/// Param defaults the navigation and calibration stages share: `compensate`'s output columns.
pub fn default_increment_columns() -> Vec<String> {
    ["dtheta_x", "dtheta_y", "dtheta_z"]
        .map(String::from)
        .to_vec()
}

pub fn default_velocity_columns() -> Vec<String> {
    ["dv_x", "dv_y", "dv_z"].map(String::from).to_vec()
}

pub fn default_time() -> String {
    "time".into()
}

pub fn default_initial() -> InitialAttitude {
    InitialAttitude::Named("table".into())
}

/// The navigation input parameters of a stage, borrowed from its own params.
#[derive(Debug, Clone, Copy)]
pub struct NavInput<'a> {
    pub columns: &'a [String],
    pub acc_columns: &'a [String],
    pub time: &'a str,
    pub latitude_deg: Option<f64>,
    pub longitude_deg: Option<f64>,
    pub height_m: Option<f64>,
    /// Given Euler angles; `None` for the table angles.
    pub initial: Option<EulerDeg>,
    pub inner_angle: Option<&'a AngleSource>,
    /// `None`: `outer_table_angle` if the input has it (sync's `outer_output`), else
    /// `outer_angle`.
    pub outer_angle: Option<&'a AngleSource>,
    pub output_rate_hz: f64,
    /// Whether the position moves (free inertial), so that a missing longitude matters.
    pub needs_longitude: bool,
}

/// The outer angle when none is given: `sync`'s delay-compensated `outer_table_angle` if the
/// input has it, else the recorded `outer_angle`.
pub fn default_outer(schema: &Schema) -> AngleSource {
    if schema.field_with_name(OUTER_TABLE_ANGLE).is_ok() {
        AngleSource::Column(OUTER_TABLE_ANGLE.into())
    } else {
        AngleSource::Column("outer_angle".into())
    }
}

/// The name recipes give `sync`'s `outer_output`.
pub const OUTER_TABLE_ANGLE: &str = "outer_table_angle";

/// `initial_attitude` of the params: `None` for `"table"`, the Euler angles, or why not.
pub fn parse_initial(initial: &InitialAttitude) -> Result<Option<EulerDeg>, String> {
    match initial {
        InitialAttitude::Named(s) if s == "table" => Ok(None),
        InitialAttitude::Named(s) => Err(format!(
            "`{s}`: use \"table\" or {{ roll_deg, pitch_deg, heading_deg }}"
        )),
        InitialAttitude::Euler(e) => {
            if [e.roll_deg, e.pitch_deg, e.heading_deg]
                .iter()
                .all(|x| x.is_finite())
                && e.pitch_deg.abs() <= 90.0
            {
                Ok(Some(*e))
            } else {
                Err("roll, pitch and heading must be finite, pitch within [-90, 90] deg".into())
            }
        }
    }
}

/// An angle of the initial attitude as planned: a column with its factor to rad and whether
/// it is delay-compensated, or a value in rad.
#[derive(Debug, Clone)]
pub enum PlannedAngle {
    Column {
        name: String,
        to_rad: f64,
        compensated: bool,
    },
    Fixed(f64),
}

/// What planning found.
#[derive(Debug, Clone)]
pub struct Layout {
    pub fs: f64,
    /// Input rows per output row.
    pub decimate: usize,
    pub gyro_factor: [f64; 3],
    pub acc_factor: [f64; 3],
    pub latitude_deg: f64,
    pub longitude_deg: f64,
    pub height_m: f64,
    /// Inner then outer, with `initial_attitude = "table"`.
    pub angles: Option<[PlannedAngle; 2]>,
    pub warnings: Vec<String>,
}

impl Layout {
    /// The input columns the stage reads.
    pub fn needed_columns(&self, p: &NavInput) -> Vec<String> {
        let mut cols: Vec<String> = p.columns.iter().chain(p.acc_columns).cloned().collect();
        cols.push(p.time.to_owned());
        for a in self.angles.iter().flatten() {
            if let PlannedAngle::Column { name, .. } = a {
                cols.push(name.clone());
            }
        }
        cols
    }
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

/// The site latitude of param `latitude_deg` or the file metadata, deg, with what is wrong
/// pushed to `errors` (0 then). `why` says what needs it.
pub fn plan_latitude(
    param: Option<f64>,
    schema: &Schema,
    why: &str,
    errors: &mut Vec<PlanError>,
) -> f64 {
    match site_value(param, schema, LATITUDE_KEY, "latitude_deg") {
        Ok(l) => checked_latitude(l, schema, why, errors),
        Err(e) => {
            errors.push(e);
            0.0
        }
    }
}

fn checked_latitude(
    latitude: Option<f64>,
    schema: &Schema,
    why: &str,
    errors: &mut Vec<PlanError>,
) -> f64 {
    match latitude {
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
                    "no latitude: set `latitude_deg` or give the file metadata `{LATITUDE_KEY}` ({why})"
                ))
                .at_param(Some("latitude_deg")),
            );
            0.0
        }
    }
}

/// Plans the navigation input against `schema`: the layout, and every problem found (the
/// caller adds its own before reporting them together).
pub fn plan(p: &NavInput, schema: &Schema) -> (Layout, Vec<PlanError>) {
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
    let gyro_factor = columns(p.columns, Kind::Angle, "columns");
    let acc_factor = columns(p.acc_columns, Kind::Velocity, "acc_columns");
    if let Err(e) = require_column(schema, p.time, &[DataType::Float64], Some("time")) {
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
    let latitude_deg = checked_latitude(
        latitude,
        schema,
        "the Earth rate and gravity depend on it",
        &mut errors,
    );
    let longitude_deg = longitude.unwrap_or_else(|| {
            // A static run holds the position: the longitude labels nothing that moves.
            if p.needs_longitude {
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
    let angles = if p.initial.is_some() {
        None
    } else {
        let inner = p.inner_angle.cloned().unwrap_or_else(|| {
            AngleSource::Column(crate::columns::default_inner_angle(schema).into())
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
        let outer = p
            .outer_angle
            .cloned()
            .unwrap_or_else(|| default_outer(schema));
        let o = plan_angle(&outer, "outer_angle", "outer-gimbal angle beta");
        i.zip(o).map(|(i, o)| [i, o])
    };
    (
        Layout {
            fs: fs.unwrap_or(1.0),
            decimate,
            gyro_factor,
            acc_factor,
            latitude_deg,
            longitude_deg,
            height_m,
            angles,
            warnings,
        },
        errors,
    )
}

/// The navigation input of a run: the increments on the nominal grid (lost rows bridged),
/// its times, the recorded times and the initial attitude.
#[derive(Debug, Clone)]
pub struct Loaded {
    /// Recorded time of each input row.
    pub time: Vec<f64>,
    /// Time of each grid row (bridged rows included).
    pub grid_time: Vec<f64>,
    pub dtheta: [Vec<f64>; 3],
    pub dv: [Vec<f64>; 3],
    /// `C_b^n` at `time[0] - dt`.
    pub c0: Mat3,
    pub map: GridMap,
}

impl Loaded {
    /// The recorded time of grid time `t` (a bridged row has none and keeps its grid time).
    pub fn recorded_times(&self, grid_times: &[f64], fs: f64) -> Vec<f64> {
        let rows = self.map.rows();
        let mut recorded = vec![f64::NAN; rows];
        for (k, &g) in self.map.grid.iter().enumerate() {
            recorded[g] = self.time[k];
        }
        grid_times
            .iter()
            .map(|t| {
                let g = ((t - self.time[0]) * fs).round() as usize;
                let r = recorded[g.min(rows - 1)];
                if r.is_nan() { *t } else { r }
            })
            .collect()
    }
}

/// Reads the planned input of `input`, bridging lost rows (with a warning) and taking the
/// initial attitude.
pub fn load(
    p: &NavInput,
    layout: &Layout,
    input: &Table,
    ctx: &ExecCtx,
) -> Result<Loaded, StageError> {
    let time = input.f64_values(p.time)?;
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
    let dtheta = read(p.columns, &layout.gyro_factor)?;
    let dv = read(p.acc_columns, &layout.acc_factor)?;
    let dt = 1.0 / layout.fs;
    let grid_time: Vec<f64> = (0..map.rows()).map(|g| time[0] + g as f64 * dt).collect();

    let c0 = match (&p.initial, &layout.angles) {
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

    Ok(Loaded {
        time,
        grid_time,
        dtheta,
        dv,
        c0,
        map,
    })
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
