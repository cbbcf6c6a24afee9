//! `calib_step1` and `calib_step3`: the velocity-domain steps of the three-step calibration
//! (methods.md 3.1 and 3.3). A static-base navigation of the compensated record gives the
//! velocity errors `v_E, v_N` (the measurements), and the sensitivity propagation of
//! [`crate::kernels::sensitivity`] their regressors `d v / d x` for the chosen parameters, with
//! the same increments and attitude. The output feeds `rls`: columns `v_e`, `v_n` and
//! `v_e.<parameter>`, `v_n.<parameter>` (m/s per unit of the parameter), `rls`'s default
//! regressor names.
//!
//! What the stages check, because the physics of each step depends on it:
//! * Step 1 needs the outer axis locked (only the inner rotation may excite the errors) and
//!   the inner axis horizontal: with `z_b` vertical, `dK_z` and `eps_z` are seen only through
//!   `Omega_N phi_U`, 10 to 50 times weaker (methods.md 3.1). A moving outer axis is an error,
//!   a tilted one a warning with the weakening factor.
//! * Step 3 needs the outer axis to turn: only then do the x and y gyros see a large rate
//!   (methods.md 3.4). No outer motion is an error.
//! * Both need the inner axis to turn.

use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sagnac_engine::schema::field;
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use super::motion::{INNER_TURN_DEG, OUTER_TURN_DEG, first_departure, turn_deg, unwrapped_angle};
use super::parameter_list;
use crate::estimation::rls::{INTEGRATED_RANDOM_WALK_KEY, RANDOM_WALK_KEY};
use crate::kernels::sensitivity::{Parameter, Setting, parameter, propagate};
use crate::kernels::simulate::geometry::earth_rate_enu;
use crate::kernels::strapdown::{NavConfig, NavOutput, navigate};
use crate::navigation::setup::{
    self, AngleSource, EulerDeg, InitialAttitude, Layout, NavInput, PlannedAngle, parse_initial,
};

/// Which step a stage is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    One,
    Three,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VelocityStepParams {
    #[serde(default)]
    pub parameters: Option<Vec<String>>,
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
    #[serde(default = "setup::default_initial")]
    pub initial_attitude: InitialAttitude,
    #[serde(default)]
    pub inner_angle: Option<AngleSource>,
    #[serde(default)]
    pub outer_angle: Option<AngleSource>,
    #[serde(default = "default_output_rate")]
    pub output_rate_hz: f64,
    #[serde(default)]
    pub arw_deg_rth: Option<f64>,
    #[serde(default)]
    pub vrw_ug_rthz: Option<f64>,
}

/// Standard gravity, m/s^2: the walks' intensities need only its size.
const G0: f64 = 9.806_65;

fn default_output_rate() -> f64 {
    10.0
}

/// The parameters a step estimates by default (methods.md 3.1 and 3.3, with the initial
/// attitude errors as nuisance states: the counters' starting phase and the table's level act
/// as one, methods.md 9).
pub fn default_parameters(step: Step) -> &'static [&'static str] {
    match step {
        Step::One => &[
            "dK_z", "eps_z", "gamma_xz", "gamma_yz", "eps_x", "eps_y", "phi_E0", "phi_N0",
        ],
        Step::Three => &[
            "dK_x", "dK_y", "gamma_yx", "gamma_zx", "gamma_zy", "phi_E0", "phi_N0",
        ],
    }
}

fn kind(step: Step) -> &'static str {
    match step {
        Step::One => "calib_step1",
        Step::Three => "calib_step3",
    }
}

pub fn factory(step: Step) -> TypedFactory<VelocityStepParams> {
    let (what, defaults) = match step {
        Step::One => (
            "Step 1 of the three-step calibration (methods.md 3.1): outer axis locked with z_b horizontal (beta = -90 deg), the inner axis turning back and forth",
            default_parameters(Step::One),
        ),
        Step::Three => (
            "Step 3 of the three-step calibration (methods.md 3.3): inner and outer axes turning together",
            default_parameters(Step::Three),
        ),
    };
    let names: Vec<&str> = crate::kernels::sensitivity::PARAMETERS
        .iter()
        .map(|(n, _, _)| *n)
        .collect();
    let doc = StageDoc {
        kind: kind(step).into(),
        summary: format!(
            "{what}. Velocity-domain measurements and regressors for `rls`: the static-base navigation's velocity errors v_e, v_n (m/s) at output_rate_hz and, for every parameter, v_e.<parameter> and v_n.<parameter> (m/s per ppm, arcsec or deg/h), propagated with the record's own increments and attitude, Earth rate and Coriolis included (methods.md 3.0). Checks that the record's motion is the step's."
        ),
        params: [
            vec![ParamDoc::optional(
                "parameters",
                "[string]",
                &format!("{defaults:?}"),
                &format!(
                    "the parameters to make regressors for: any of {}",
                    names.join(", ")
                ),
            )],
            setup::increment_param_docs(),
            vec![
            ParamDoc::optional(
                "initial_attitude",
                "\"table\" | { roll_deg, pitch_deg, heading_deg }",
                "\"table\"",
                "C_b^n at the start, as in `strapdown`",
            ),
            ParamDoc::optional(
                "inner_angle",
                "string | float",
                "`table_angle` if present, else `inner_angle`",
                "theta: a column or a fixed angle",
            )
            .unit("deg"),
            ParamDoc::optional(
                "outer_angle",
                "string | float",
                "`outer_table_angle` if present (sync's `outer_output`), else `outer_angle`",
                "beta: a column or a fixed angle; a column is needed for the schedule check",
            )
            .unit("deg"),
            ParamDoc::optional(
                "output_rate_hz",
                "float",
                "10",
                "measurement rows per second (methods.md 3.0: 1 to 10 Hz)",
            )
            .unit("Hz"),
            ParamDoc::optional(
                "arw_deg_rth",
                "float",
                "none",
                "the gyros' angle random walk N (b-frame, per axis; from an Allan analysis such as `arw_rate_biased.toml`): the velocity errors integrate the attitude's random walk, an integrated random walk of g N, written to v_e's and v_n's field metadata `integrated_random_walk` (m/s^1.5) for `rls`'s std",
            )
            .unit("deg/sqrt(h)"),
            ParamDoc::optional(
                "vrw_ug_rthz",
                "float",
                "none",
                "the accelerometers' velocity random walk: a random walk of the velocity errors, field metadata `random_walk` (m/s/sqrt(s))",
            )
            .unit("ug/sqrt(Hz)"),
            ],
        ]
        .concat(),
        inputs: vec![PortDoc::new(
            "in",
            "a step recording after `compensate`: b-frame increments, time and the turntable angles; schema metadata `sample_rate_hz`",
        )],
        optional_inputs: 0,
        outputs: vec![PortDoc::new(
            "main",
            "at output_rate_hz: `time` (s), `v_e`, `v_n` (m/s), and `v_e.<parameter>`, `v_n.<parameter>` for every parameter",
        )],
        example: format!(
            "[stages.step]\ntype = \"{}\"\ninputs = [\"comp\"]\nparams = {{ output_rate_hz = 10.0 }}\n",
            kind(step)
        ),
    };
    TypedFactory::new(doc, move |p: VelocityStepParams, _ctx: &CreateCtx| {
        let mut errors = Vec::new();
        let (list, params) = parameter_list::parse(
            p.parameters.as_deref(),
            default_parameters(step),
            &names,
            |n| parameter(n).map(|(q, _)| q),
            &mut errors,
        );
        setup::check_increment_params(&p.columns, &p.acc_columns, p.latitude_deg, &mut errors);
        let initial = match parse_initial(&p.initial_attitude) {
            Ok(e) => e,
            Err(e) => {
                errors.push(ParamError::new("initial_attitude", e));
                None
            }
        };
        for (name, v) in [
            ("arw_deg_rth", p.arw_deg_rth),
            ("vrw_ug_rthz", p.vrw_ug_rthz),
        ] {
            if v.is_some_and(|v| !(v.is_finite() && v >= 0.0)) {
                errors.push(ParamError::new(name, "must be a finite number >= 0"));
            }
        }
        if !(p.output_rate_hz.is_finite() && p.output_rate_hz > 0.0) {
            errors.push(ParamError::new("output_rate_hz", "must be positive"));
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(VelocityStep {
            step,
            names: list,
            params,
            initial,
            p,
        }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct VelocityStep {
    step: Step,
    names: Vec<String>,
    params: Vec<Parameter>,
    initial: Option<EulerDeg>,
    p: VelocityStepParams,
}

impl VelocityStep {
    fn input(&self) -> NavInput<'_> {
        let p = &self.p;
        NavInput {
            columns: &p.columns,
            acc_columns: &p.acc_columns,
            time: &p.time,
            latitude_deg: p.latitude_deg,
            longitude_deg: Some(0.0),
            height_m: p.height_m,
            initial: self.initial,
            inner_angle: p.inner_angle.as_ref(),
            outer_angle: p.outer_angle.as_ref(),
            output_rate_hz: p.output_rate_hz,
            needs_longitude: false,
        }
    }

    fn layout(&self, schema: &Schema) -> Result<Layout, PlanError> {
        let (layout, mut errors) = setup::plan(&self.input(), schema);
        // The schedule check reads the outer angle: a fixed one is a locked axis, which
        // step 3 cannot have.
        if self.step == Step::Three && matches!(self.p.outer_angle, Some(AngleSource::Fixed(_))) {
            errors.push(
                PlanError::invalid(
                    "step 3 needs the outer axis to turn: give the outer angle as a column, not a fixed angle",
                )
                .at_param(Some("outer_angle")),
            );
        }
        PlanError::collect(errors)?;
        Ok(layout)
    }

    fn schema(&self, input: &Schema) -> SchemaRef {
        // How the velocity errors' noise walks (kernels::random_walk_score): the attitude's
        // random walk N enters as g N integrated once more, the accelerometers' as it is.
        let mut walk = std::collections::HashMap::new();
        if let Some(n) = self.p.arw_deg_rth {
            let n_rad = n.to_radians() / 60.0;
            walk.insert(
                INTEGRATED_RANDOM_WALK_KEY.to_owned(),
                format!("{:e}", G0 * n_rad),
            );
        }
        if let Some(v) = self.p.vrw_ug_rthz {
            walk.insert(RANDOM_WALK_KEY.to_owned(), format!("{:e}", v * 1e-6 * G0));
        }
        let velocity = |name: &str| {
            let f = field(name, DataType::Float64, Some("m/s"));
            let mut md = f.metadata().clone();
            md.extend(walk.clone());
            f.with_metadata(md)
        };
        let mut fields: Vec<Field> = vec![
            field("time", DataType::Float64, Some("s")),
            velocity("v_e"),
            velocity("v_n"),
        ];
        for axis in ["v_e", "v_n"] {
            for (name, par) in self.names.iter().zip(&self.params) {
                let unit = parameter(name).map_or("", |(_, u)| u);
                debug_assert!(parameter(name).is_some_and(|(q, _)| q == *par));
                fields.push(field(
                    &format!("{axis}.{name}"),
                    DataType::Float64,
                    Some(&format!("m/s per {unit}")),
                ));
            }
        }
        let mut md = input.metadata().clone();
        md.insert(
            "sample_rate_hz".to_owned(),
            format!("{}", self.p.output_rate_hz),
        );
        Arc::new(Schema::new_with_metadata(fields, md))
    }

    /// The total turn (deg) of a planned angle over the record, and the time it first leaves
    /// its start by `LOCKED_DEG`.
    fn turn(
        angle: &PlannedAngle,
        input: &Table,
        time: &[f64],
    ) -> Result<(f64, Option<f64>), StageError> {
        let PlannedAngle::Column { name, to_rad, .. } = angle else {
            return Ok((0.0, None));
        };
        let a = unwrapped_angle(input, name, *to_rad, time)?;
        Ok((turn_deg(&a), first_departure(&a, time)))
    }

    fn check_schedule(
        &self,
        layout: &Layout,
        input: &Table,
        time: &[f64],
        beta0: f64,
        ctx: &ExecCtx,
    ) -> Result<(), StageError> {
        let Some([inner, outer]) = &layout.angles else {
            ctx.warn(
                "the initial attitude was given, so the table's motion is not checked against the step",
            );
            return Ok(());
        };
        let (inner_turn, _) = Self::turn(inner, input, time)?;
        if inner_turn < INNER_TURN_DEG && matches!(inner, PlannedAngle::Column { .. }) {
            return Err(StageError::data(format!(
                "{}: the inner axis turns by {inner_turn:.1} deg in all; the step needs it to turn (at least a revolution)",
                kind(self.step)
            )));
        }
        let (outer_turn, first_move) = Self::turn(outer, input, time)?;
        match self.step {
            Step::One => {
                if let Some(t) = first_move {
                    return Err(StageError::data(format!(
                        "calib_step1 needs the outer axis locked, but it moves by {outer_turn:.2} deg (from t = {t:.3} s): that is not a step-1 record (use calib_step3 for dual-axis motion)"
                    )));
                }
                let vertical = beta0.cos().abs();
                if vertical > 0.5 {
                    ctx.warn(format!(
                        "the inner axis is {:.1} deg from horizontal (beta = {:.1} deg): dK_z and eps_z are seen only through the Earth rate's coupling, 10 to 50 times weaker than with beta = -90 deg (methods.md 3.1)",
                        90.0 - beta0.cos().abs().acos().to_degrees(),
                        beta0.to_degrees()
                    ));
                }
            }
            Step::Three => {
                if outer_turn < OUTER_TURN_DEG {
                    return Err(StageError::data(format!(
                        "calib_step3 needs the outer axis to turn, but it turns by {outer_turn:.2} deg in all (at least {OUTER_TURN_DEG} deg): that is not a step-3 record"
                    )));
                }
            }
        }
        Ok(())
    }
}

impl Stage for VelocityStep {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let layout = self.layout(&inputs[0])?;
        let mut plan = StagePlan::new(vec![self.schema(&inputs[0])])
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
        let loaded = setup::load(&self.input(), &layout, input, ctx)?;
        // beta at the start, from C_b^n = R_x(beta) R_z(theta): C[2][2] = cos beta,
        // C[1][2] = -sin beta.
        let beta0 = (-loaded.c0[1][2]).atan2(loaded.c0[2][2]);
        self.check_schedule(&layout, input, &loaded.time, beta0, ctx)?;
        let dt = 1.0 / layout.fs;
        let cfg = NavConfig::new(dt, layout.latitude_deg, 0.0, layout.height_m);
        let (th, dv) = (&loaded.dtheta, &loaded.dv);
        let th = [&th[0][..], &th[1][..], &th[2][..]];
        let dv = [&dv[0][..], &dv[1][..], &dv[2][..]];
        let mut nav = NavOutput::default();
        navigate(
            &cfg,
            &loaded.c0,
            th,
            dv,
            &loaded.grid_time,
            layout.decimate,
            &mut nav,
        )
        .map_err(|e| StageError::data(e.to_string()))?;
        let setting = Setting {
            dt,
            earth_rate: earth_rate_enu(layout.latitude_deg),
            initial_c_b_n: loaded.c0,
        };
        let reg = propagate(&setting, &self.params, th, dv, layout.decimate);
        debug_assert_eq!(reg.rows.len(), nav.len());
        let col = |v: Vec<f64>| -> ArrayRef { Arc::new(Float64Array::from(v)) };
        let mut arrays = vec![
            col(loaded.recorded_times(&nav.time, layout.fs)),
            col(nav.v_e),
            col(nav.v_n),
        ];
        for h in [&reg.east, &reg.north] {
            for j in 0..self.params.len() {
                arrays.push(col(h.iter().map(|row| row[j]).collect()));
            }
        }
        Ok(vec![Table::from_columns(
            self.schema(input.schema()),
            &arrays,
            ctx.batch_rows,
        )?])
    }
}
