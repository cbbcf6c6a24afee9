//! Stage `fine_align`: the Kalman-filter alignment of a recording at rest (turning allowed)
//! from a coarse attitude (methods.md 10.3, [`crate::kernels::strapdown::fine_align`]), with
//! the heading history of the body and of the turntable's base and the filter's own std.

use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array};
use arrow::datatypes::{DataType, Schema, SchemaRef};
use sagnac_engine::schema::{field, require_column, with_fields};
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use super::setup::{self, EulerDeg, Layout, NavInput};
use crate::columns::unit_in;
use crate::kernels::simulate::geometry::{DEG_PER_RTH, MICRO_G};
use crate::kernels::strapdown::attitude::{dcm_from_euler, euler_from_dcm};
use crate::kernels::strapdown::fine_align::{FineAlignConfig, FineAlignOutput, fine_align};
use crate::units::Kind;

#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitialStd {
    #[serde(default = "default_level_std")]
    pub level_deg: f64,
    #[serde(default = "default_heading_std")]
    pub heading_deg: f64,
}

fn default_level_std() -> f64 {
    0.1
}
fn default_heading_std() -> f64 {
    1.0
}
fn default_initial_std() -> InitialStd {
    InitialStd {
        level_deg: default_level_std(),
        heading_deg: default_heading_std(),
    }
}
fn default_vrw() -> f64 {
    5.0
}
fn default_velocity_noise() -> f64 {
    1e-3
}
fn default_filter_rate() -> f64 {
    10.0
}
fn default_output_rate() -> f64 {
    1.0
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FineAlignParams {
    #[serde(default = "setup::default_increment_columns")]
    pub columns: Vec<String>,
    #[serde(default = "setup::default_velocity_columns")]
    pub acc_columns: Vec<String>,
    #[serde(default = "setup::default_time")]
    pub time: String,
    #[serde(default)]
    pub latitude_deg: Option<f64>,
    #[serde(default)]
    pub height_m: Option<f64>,
    /// The gyros' ARW, deg/sqrt(h): the filter's process noise.
    pub arw_deg_rth: f64,
    #[serde(default = "default_vrw")]
    pub vrw_ug_rthz: f64,
    #[serde(default = "default_velocity_noise")]
    pub velocity_noise_m_s: f64,
    #[serde(default = "default_filter_rate")]
    pub filter_rate_hz: f64,
    #[serde(default = "default_output_rate")]
    pub output_rate_hz: f64,
    #[serde(default)]
    pub initial_attitude: Option<EulerDeg>,
    #[serde(default = "default_initial_std")]
    pub initial_std: InitialStd,
    #[serde(default)]
    pub inner_angle: Option<String>,
}

pub fn factory() -> TypedFactory<FineAlignParams> {
    let doc = StageDoc {
        kind: "fine_align".into(),
        summary: "Fine alignment of a recording at rest, turning allowed (methods.md 10.3, PSINS alignvn): static mechanization from a coarse attitude, a Kalman filter on the attitude errors phi and the velocity errors with the zero-velocity measurement, phi and dv fed back after every filter step. The heading of the body and of the turntable's base (the body heading plus the inner angle, which turns the body about z_b: R_z(theta)), with the filter's std of the heading, against time. The coarse attitude is the second input (a `coarse_align` result; the filter starts after its time) or `initial_attitude`.".into(),
        params: [
            setup::increment_param_docs(),
            vec![
            ParamDoc::required("arw_deg_rth", "float", "the gyros' angle random walk per axis (process noise of phi); from `arw_rate_biased.toml`").unit("deg/sqrt(h)"),
            ParamDoc::optional("vrw_ug_rthz", "float", "5", "the accelerometers' velocity random walk").unit("ug/sqrt(Hz)"),
            ParamDoc::optional("velocity_noise_m_s", "float", "0.001", "std of the zero-velocity measurement (methods.md 10.3: 0.001-0.01)").unit("m/s"),
            ParamDoc::optional("filter_rate_hz", "float", "10", "filter steps per second; the sample rate must be a whole multiple of twice it").unit("Hz"),
            ParamDoc::optional("output_rate_hz", "float", "1", "output rows per second; the filter rate must be a whole multiple of it").unit("Hz"),
            ParamDoc::optional("initial_attitude", "{ roll_deg, pitch_deg, heading_deg }", "the second input", "the coarse attitude at the record's start, without a second input").unit("deg"),
            ParamDoc::optional("initial_std", "{ level_deg, heading_deg }", "{ level_deg = 0.1, heading_deg = 1 }", "prior std of the coarse attitude's errors").unit("deg"),
            ParamDoc::optional("inner_angle", "string", "`table_angle` if present, else `inner_angle`", "the inner angle for the base heading"),
            ],
        ]
        .concat(),
        inputs: vec![
            PortDoc::new("in", "a compensated recording at rest: b-frame increments, time, the inner angle; schema metadata `sample_rate_hz`"),
            PortDoc::new("coarse", "optional: a `coarse_align` result (`time`, `roll`, `pitch`, `heading`)"),
        ],
        optional_inputs: 1,
        outputs: vec![PortDoc::new(
            "main",
            "`time` (s), `elapsed` (s: the data the filter has used, from the coarse attitude's time on: the alignment time), `heading`, `base_heading`, `heading_std`, `roll`, `pitch` (deg; headings clockwise from North in [0, 360))",
        )],
        example: "[stages.fine]\ntype = \"fine_align\"\ninputs = [\"comp\", \"coarse\"]\nparams = { arw_deg_rth = 0.0003 }\n".into(),
    };
    TypedFactory::new(doc, |p: FineAlignParams, _ctx: &CreateCtx| {
        let mut errors = Vec::new();
        setup::check_increment_params(&p.columns, &p.acc_columns, p.latitude_deg, &mut errors);
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if !(p.arw_deg_rth.is_finite() && p.arw_deg_rth >= 0.0) {
            errors.push(ParamError::new(
                "arw_deg_rth",
                "must be a finite number >= 0",
            ));
        }
        if !(p.vrw_ug_rthz.is_finite() && p.vrw_ug_rthz >= 0.0) {
            errors.push(ParamError::new(
                "vrw_ug_rthz",
                "must be a finite number >= 0",
            ));
        }
        for (name, v) in [
            ("velocity_noise_m_s", p.velocity_noise_m_s),
            ("filter_rate_hz", p.filter_rate_hz),
            ("output_rate_hz", p.output_rate_hz),
            ("initial_std.level_deg", p.initial_std.level_deg),
            ("initial_std.heading_deg", p.initial_std.heading_deg),
        ] {
            if !positive(v) {
                errors.push(ParamError::new(name, "must be positive"));
            }
        }
        let ratio = p.filter_rate_hz / p.output_rate_hz;
        if positive(ratio) && (ratio.round() < 1.0 || (ratio - ratio.round()).abs() > 1e-9 * ratio)
        {
            errors.push(ParamError::new(
                "output_rate_hz",
                "the filter rate must be a whole multiple of it",
            ));
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(FineAlign { p }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct FineAlign {
    p: FineAlignParams,
}

impl FineAlign {
    fn input(&self) -> NavInput<'_> {
        let p = &self.p;
        NavInput {
            columns: &p.columns,
            acc_columns: &p.acc_columns,
            time: &p.time,
            latitude_deg: p.latitude_deg,
            longitude_deg: Some(0.0),
            height_m: p.height_m,
            // The setup's initial attitude is not used: the coarse one is.
            initial: Some(setup::LEVEL),
            inner_angle: None,
            outer_angle: None,
            output_rate_hz: 2.0 * p.filter_rate_hz,
            needs_longitude: false,
        }
    }

    fn inner(&self, schema: &Schema) -> String {
        self.p
            .inner_angle
            .clone()
            .unwrap_or_else(|| crate::columns::default_inner_angle(schema).into())
    }

    /// The layout, the inner angle's factor to deg.
    fn layout(&self, inputs: &[SchemaRef]) -> Result<(Layout, f64), PlanError> {
        let schema = &inputs[0];
        let (layout, mut errors) = setup::plan(&self.input(), schema);
        let inner = self.inner(schema);
        let mut inner_to_deg = f64::NAN;
        match require_column(schema, &inner, &[DataType::Float64], Some("inner_angle")) {
            Ok(f) => match unit_in(f, &[Kind::Angle], "inner_angle") {
                Ok(u) => inner_to_deg = u.si.to_degrees(),
                Err(e) => errors.push(e),
            },
            Err(e) => errors.push(e),
        }
        match inputs.get(1) {
            Some(coarse) => {
                for c in ["time", "roll", "pitch", "heading"] {
                    if let Err(e) =
                        require_column(coarse, c, &[DataType::Float64], Some("inputs[1]"))
                    {
                        errors.push(e);
                    }
                }
                if self.p.initial_attitude.is_some() {
                    errors.push(
                        PlanError::invalid(
                            "both a coarse input and `initial_attitude`: give one",
                        )
                        .at_param(Some("initial_attitude")),
                    );
                }
            }
            None if self.p.initial_attitude.is_none() => errors.push(
                PlanError::invalid(
                    "no coarse attitude: give a `coarse_align` result as the second input, or `initial_attitude`",
                )
                .at_param(Some("initial_attitude")),
            ),
            None => {}
        }
        PlanError::collect(errors)?;
        Ok((layout, inner_to_deg))
    }

    fn schema(input: &Schema) -> SchemaRef {
        let f = |n: &str, u: &str| field(n, DataType::Float64, Some(u));
        with_fields(
            input,
            vec![
                f("time", "s"),
                f("elapsed", "s"),
                f("heading", "deg"),
                f("base_heading", "deg"),
                f("heading_std", "deg"),
                f("roll", "deg"),
                f("pitch", "deg"),
            ],
        )
    }
}

impl Stage for FineAlign {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let (layout, _) = self.layout(inputs)?;
        let mut cols = layout.needed_columns(&self.input());
        cols.push(self.inner(&inputs[0]));
        let mut needs = vec![Needs::Columns {
            columns: cols,
            passthrough: false,
        }];
        if inputs.len() > 1 {
            needs.push(Needs::Columns {
                columns: ["time", "roll", "pitch", "heading"]
                    .map(String::from)
                    .to_vec(),
                passthrough: false,
            });
        }
        let mut plan = StagePlan::new(vec![Self::schema(&inputs[0])])
            .needs(needs)
            .whole_series();
        for w in layout.warnings {
            plan = plan.warn(w);
        }
        Ok(plan)
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = &inputs[0];
        let schemas: Vec<SchemaRef> = inputs.iter().map(|t| t.schema().clone()).collect();
        let (layout, inner_to_deg) = self
            .layout(&schemas)
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let p = &self.p;
        let loaded = setup::load(&self.input(), &layout, input, ctx)?;
        let dt = 1.0 / layout.fs;
        // The coarse attitude and the grid row the filter starts at.
        let (start, initial) = match (inputs.get(1), &p.initial_attitude) {
            (Some(coarse), _) => {
                if coarse.num_rows() != 1 {
                    return Err(StageError::data(format!(
                        "the coarse input has {} rows: it must be one attitude (a `coarse_align` result)",
                        coarse.num_rows()
                    )));
                }
                let get = |c: &str| -> Result<f64, StageError> { Ok(coarse.f64_values(c)?[0]) };
                let t = get("time")?;
                let start = loaded.grid_time.partition_point(|&g| g <= t + 0.5 * dt);
                (
                    start,
                    EulerDeg {
                        roll_deg: get("roll")?,
                        pitch_deg: get("pitch")?,
                        heading_deg: get("heading")?,
                    },
                )
            }
            (None, Some(e)) => (0, *e),
            (None, None) => {
                return Err(StageError::Internal(
                    "no coarse attitude: the plan checks for one".into(),
                ));
            }
        };
        let rows = loaded.grid_time.len();
        if start + 4 > rows {
            return Err(StageError::data(format!(
                "nothing left to align after the coarse attitude's time ({start} of {rows} rows used)"
            )));
        }
        let c0 = dcm_from_euler(
            initial.roll_deg.to_radians(),
            initial.pitch_deg.to_radians(),
            initial.heading_deg.to_radians(),
        );
        let per_step = (layout.fs / (2.0 * p.filter_rate_hz)).round() as usize;
        let cfg = FineAlignConfig {
            dt,
            latitude_deg: layout.latitude_deg,
            height_m: layout.height_m,
            arw_rad_rts: p.arw_deg_rth * DEG_PER_RTH,
            vrw_m_s_rts: p.vrw_ug_rthz * MICRO_G,
            velocity_noise_m_s: p.velocity_noise_m_s,
            updates_per_step: per_step.max(1),
            steps_per_output: (p.filter_rate_hz / p.output_rate_hz).round() as usize,
            level_std_rad: p.initial_std.level_deg.to_radians(),
            heading_std_rad: p.initial_std.heading_deg.to_radians(),
        };
        let th = &loaded.dtheta;
        let dv = &loaded.dv;
        let mut out = FineAlignOutput::default();
        fine_align(
            &cfg,
            &c0,
            [&th[0][start..], &th[1][start..], &th[2][start..]],
            [&dv[0][start..], &dv[1][start..], &dv[2][start..]],
            &mut out,
        )
        .map_err(StageError::data)?;
        // The inner angle on the grid (a bridged row takes its neighbour's recorded angle;
        // the base heading is sampled at recorded rows only).
        let inner = input.f64_values(&self.inner(input.schema()))?;
        let mut inner_at = vec![f64::NAN; rows];
        for (k, &g) in loaded.map.grid.iter().enumerate() {
            inner_at[g] = inner[k] * inner_to_deg;
        }
        let wrap = |d: f64| d.rem_euclid(360.0);
        let (mut time, mut elapsed, mut heading, mut base, mut std, mut roll, mut pitch) =
            (vec![], vec![], vec![], vec![], vec![], vec![], vec![]);
        for (j, &consumed) in out.rows.iter().enumerate() {
            let g = start + consumed - 1;
            let (r, pt, h) = euler_from_dcm(&out.c_b_n[j]);
            time.push(loaded.grid_time[g]);
            elapsed.push(consumed as f64 * dt);
            heading.push(wrap(h.to_degrees()));
            base.push(wrap(h.to_degrees() + inner_at[g]));
            std.push(out.heading_std_rad[j].to_degrees());
            roll.push(r.to_degrees());
            pitch.push(pt.to_degrees());
        }
        let time = loaded.recorded_times(&time, layout.fs);
        let col = |v: Vec<f64>| -> ArrayRef { Arc::new(Float64Array::from(v)) };
        let arrays = vec![
            col(time),
            col(elapsed),
            col(heading),
            col(base),
            col(std),
            col(roll),
            col(pitch),
        ];
        Ok(vec![Table::from_columns(
            Self::schema(input.schema()),
            &arrays,
            ctx.batch_rows,
        )?])
    }
}
