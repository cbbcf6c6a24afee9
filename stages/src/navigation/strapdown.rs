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

use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sagnac_engine::schema::field;
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use super::setup::{self, AngleSource, EulerDeg, InitialAttitude, Layout, NavInput, parse_initial};
use crate::kernels::strapdown::{Algorithm, NavConfig, NavMode, NavOutput, navigate};

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StrapdownParams {
    #[serde(default = "setup::default_increment_columns")]
    pub columns: Vec<String>,
    #[serde(default = "setup::default_velocity_columns")]
    pub acc_columns: Vec<String>,
    #[serde(default = "setup::default_time")]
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
    #[serde(default = "setup::default_initial")]
    pub initial_attitude: InitialAttitude,
    #[serde(default)]
    pub inner_angle: Option<AngleSource>,
    #[serde(default)]
    pub outer_angle: Option<AngleSource>,
    #[serde(default)]
    pub initial_velocity_enu: [f64; 3],
    #[serde(default = "default_output_rate")]
    pub output_rate_hz: f64,
}

fn default_mode() -> String {
    "static".into()
}
fn default_algorithm() -> String {
    "higher".into()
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
            ParamDoc::optional("outer_angle", "string | float", "`outer_table_angle` if the input has it (sync's `outer_output`), else `outer_angle`", "beta, with initial_attitude = \"table\": a column (any angle unit) or a fixed angle for a locked outer axis").unit("deg"),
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
        setup::check_increment_params(&p.columns, &p.acc_columns, p.latitude_deg, &mut errors);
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
        for (name, v) in [("longitude_deg", p.longitude_deg), ("height_m", p.height_m)] {
            if v.is_some_and(|x| !x.is_finite()) {
                errors.push(ParamError::new(name, "must be finite"));
            }
        }
        let initial = match parse_initial(&p.initial_attitude) {
            Ok(e) => e,
            Err(e) => {
                errors.push(ParamError::new("initial_attitude", e));
                None
            }
        };
        for (name, a) in [
            ("inner_angle", p.inner_angle.as_ref()),
            ("outer_angle", p.outer_angle.as_ref()),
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

impl Strapdown {
    fn input(&self) -> NavInput<'_> {
        let p = &self.params;
        NavInput {
            columns: &p.columns,
            acc_columns: &p.acc_columns,
            time: &p.time,
            latitude_deg: p.latitude_deg,
            longitude_deg: p.longitude_deg,
            height_m: p.height_m,
            initial: self.initial,
            inner_angle: p.inner_angle.as_ref(),
            outer_angle: p.outer_angle.as_ref(),
            output_rate_hz: p.output_rate_hz,
            needs_longitude: self.mode == NavMode::Free,
        }
    }

    fn layout(&self, schema: &Schema) -> Result<Layout, PlanError> {
        let (layout, errors) = setup::plan(&self.input(), schema);
        PlanError::collect(errors)?;
        Ok(layout)
    }
}

impl Stage for Strapdown {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let layout = self.layout(&inputs[0])?;
        let mut plan = StagePlan::new(vec![output_schema(&inputs[0], self.params.output_rate_hz)])
            .needs(vec![Needs::Columns {
                columns: layout.needed_columns(&self.input()),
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
        let loaded = setup::load(&self.input(), &layout, input, ctx)?;
        let dt = 1.0 / layout.fs;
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
        let (th, dv) = (&loaded.dtheta, &loaded.dv);
        navigate(
            &cfg,
            &loaded.c0,
            [&th[0], &th[1], &th[2]],
            [&dv[0], &dv[1], &dv[2]],
            &loaded.grid_time,
            layout.decimate,
            &mut out,
        )
        .map_err(|e| StageError::data(e.to_string()))?;
        let out_time = loaded.recorded_times(&out.time, layout.fs);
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
