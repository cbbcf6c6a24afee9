//! Stage `coarse_align`: the attitude of an IMU that turns but does not move, by the
//! inertial-frame method (methods.md 10.2, [`crate::kernels::coarse_align`]), from a
//! compensated recording: one row with the attitude at the end of the window it used.

use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array};
use arrow::datatypes::{DataType, Schema, SchemaRef};
use sagnac_engine::schema::{field, sample_rate, with_fields};
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use super::setup::{self, Layout, NavInput};
use crate::kernels::coarse_align::align_i0;
use crate::kernels::simulate::geometry::normal_gravity;
use crate::kernels::strapdown::attitude::euler_from_dcm;

/// The record counts as moving when the integrated specific force's magnitude differs from
/// gravity's by more than this on average, m/s^2 (100 ug): twenty times the residual bias a
/// navigation-grade accelerometer is allowed (methods.md 9: 5 ug), so it is motion or
/// uncompensated accelerometers. The method assumes neither; a net 100 ug tilts the level by
/// 1e-4 rad.
const MOVING_M_S2: f64 = 100.0 * 9.806_65e-6;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CoarseAlignParams {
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
    #[serde(default)]
    pub duration_s: Option<f64>,
    #[serde(default)]
    pub at: AttitudeAt,
}

/// Which end of the window the attitude is given at.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttitudeAt {
    /// The window's last row: a fine alignment goes on from there.
    #[default]
    End,
    /// Before the window's first row: a fine alignment then uses the whole record, the
    /// window included, so its alignment time is the time since the record's start.
    Start,
}

pub fn factory() -> TypedFactory<CoarseAlignParams> {
    let doc = StageDoc {
        kind: "coarse_align".into(),
        summary: "Coarse alignment under arbitrary rotation and no linear motion (methods.md 10.2, PSINS aligni0): the gyros' attitude from the start's body frame, the specific force integrated there against gravity's integral in the inertial frame of the start's local level frame, matched at the middle and the end of the window (two vectors). One row: the attitude C_b^n at the window's end as roll, pitch, heading (deg), and how far the integrated specific force departs from gravity's (a moving record, or accelerometers not compensated, is a warning).".into(),
        params: [
            setup::increment_param_docs(),
            vec![
            ParamDoc::optional(
                "duration_s",
                "float",
                "the whole record",
                "align over the first this many seconds (methods.md 10.2: 60-120 s)",
            )
            .unit("s"),
            ParamDoc::optional(
                "at",
                "\"end\" | \"start\"",
                "\"end\"",
                "give the attitude at the window's last row (`time` is that row's), or before its first row (`time` one sample before the first row's): a `fine_align` fed this result starts after `time`, so with \"start\" its alignment time counts from the record's start",
            )],
        ]
        .concat(),
        inputs: vec![PortDoc::new(
            "in",
            "a compensated recording at rest (turning allowed): b-frame increments, time; schema metadata `sample_rate_hz`",
        )],
        optional_inputs: 0,
        outputs: vec![PortDoc::new(
            "main",
            "one row: `time` (s, the window's last row), `roll`, `pitch`, `heading` (deg, heading clockwise from North), `duration` (s), `specific_force_excess` (m/s^2: the integrated specific force's magnitude over the window minus gravity's, per second)",
        )],
        example: "[stages.coarse]\ntype = \"coarse_align\"\ninputs = [\"comp\"]\nparams = { duration_s = 120.0 }\n".into(),
    };
    TypedFactory::new(doc, |p: CoarseAlignParams, _ctx: &CreateCtx| {
        let mut errors = Vec::new();
        setup::check_increment_params(&p.columns, &p.acc_columns, p.latitude_deg, &mut errors);
        if p.duration_s.is_some_and(|d| !(d.is_finite() && d > 0.0)) {
            errors.push(ParamError::new("duration_s", "must be positive"));
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(CoarseAlign { p }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct CoarseAlign {
    p: CoarseAlignParams,
}

impl CoarseAlign {
    fn input(&self, fs: f64) -> NavInput<'_> {
        let p = &self.p;
        NavInput {
            columns: &p.columns,
            acc_columns: &p.acc_columns,
            time: &p.time,
            latitude_deg: p.latitude_deg,
            longitude_deg: Some(0.0),
            height_m: p.height_m,
            // The alignment needs no initial attitude.
            initial: Some(setup::LEVEL),
            inner_angle: None,
            outer_angle: None,
            output_rate_hz: fs,
            needs_longitude: false,
        }
    }

    fn layout(&self, schema: &Schema) -> Result<(Layout, f64), PlanError> {
        let fs = sample_rate(schema)
            .filter(|f| f.is_finite() && *f > 0.0)
            .unwrap_or(1.0);
        let (layout, errors) = setup::plan(&self.input(fs), schema);
        PlanError::collect(errors)?;
        Ok((layout, fs))
    }

    fn schema(input: &Schema) -> SchemaRef {
        let f = |n: &str, u: &str| field(n, DataType::Float64, Some(u));
        with_fields(
            input,
            vec![
                f("time", "s"),
                f("roll", "deg"),
                f("pitch", "deg"),
                f("heading", "deg"),
                f("duration", "s"),
                f("specific_force_excess", "m/s^2"),
            ],
        )
    }
}

impl Stage for CoarseAlign {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let (layout, fs) = self.layout(&inputs[0])?;
        let mut plan = StagePlan::new(vec![Self::schema(&inputs[0])])
            .needs(vec![Needs::Columns {
                columns: layout.needed_columns(&self.input(fs)),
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
        let (layout, fs) = self
            .layout(input.schema())
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let loaded = setup::load(&self.input(fs), &layout, input, ctx)?;
        let dt = 1.0 / layout.fs;
        let available = loaded.grid_time.len();
        let rows = match self.p.duration_s {
            Some(d) => {
                let want = (d * layout.fs).round() as usize;
                if want > available {
                    return Err(StageError::data(format!(
                        "duration_s = {d}: the record has {:.3} s",
                        available as f64 * dt
                    )));
                }
                want
            }
            None => available,
        };
        let vec3 = |c: &[Vec<f64>; 3]| -> Vec<[f64; 3]> {
            (0..rows).map(|k| [c[0][k], c[1][k], c[2][k]]).collect()
        };
        let (th, dv) = (vec3(&loaded.dtheta), vec3(&loaded.dv));
        let latitude = layout.latitude_deg.to_radians();
        let g = normal_gravity(layout.latitude_deg, layout.height_m);
        let a = align_i0(&th, &dv, dt, latitude, g).ok_or_else(|| {
            StageError::data(format!(
                "no alignment from {rows} rows: it needs at least four, and a specific force that is not zero"
            ))
        })?;
        // How far the record departs from rest, per second of it.
        let excess = a.excess_m_s / a.duration_s;
        if excess.abs() > MOVING_M_S2 {
            ctx.warn(format!(
                "the integrated specific force departs from gravity's by {excess:.3e} m/s^2 over the {:.1} s (more than {MOVING_M_S2:.1e}): the IMU moves, or its accelerometers are not compensated; the method assumes neither",
                a.duration_s
            ));
        }
        let (c_b_n, end) = match self.p.at {
            AttitudeAt::End => (
                a.c_b_n,
                loaded.recorded_times(&[loaded.grid_time[rows - 1]], layout.fs)[0],
            ),
            // A row holds the increments since the row before it.
            AttitudeAt::Start => (
                a.c_b_n_start,
                loaded.recorded_times(&[loaded.grid_time[0]], layout.fs)[0] - dt,
            ),
        };
        let (roll, pitch, heading) = euler_from_dcm(&c_b_n);
        let col = |v: f64| -> ArrayRef { Arc::new(Float64Array::from(vec![v])) };
        let arrays = vec![
            col(end),
            col(roll.to_degrees()),
            col(pitch.to_degrees()),
            col(heading.to_degrees()),
            col(a.duration_s),
            col(excess),
        ];
        Ok(vec![Table::from_columns(
            Self::schema(input.schema()),
            &arrays,
            ctx.batch_rows,
        )?])
    }
}
