//! `rls`: recursive least squares of named states from measurement columns and their
//! regressor columns ([`crate::kernels::rls`], methods.md 3.0), one update per used row:
//! `z_k = H_k x + v_k` with `z_k` the row's measurement columns, row `a` of `H_k` the row's
//! regressor columns of measurement `a`, and `v_k` independent with the given noise std.
//!
//! What the stage decides that the kernel cannot:
//! * Which rows: every `decimate`-th row by row index (rows 0, k, 2k, ...), of those only the
//!   ones where the `where` column is true (null counts as false). Counting by row index keeps
//!   the used rows on a regular grid whatever `where` selects.
//! * Non-finite values in a used row (time, a measurement or a regressor) are a run-time error
//!   naming the column and the row, not a skip: a NaN regressor means something upstream
//!   failed, and an estimate that silently left rows out would not say so. Rows that are
//!   expected to be bad are left out with `where`.
//! * Observability: a state whose information (`1 - (std / prior)^2`, the fraction of its
//!   prior variance the data removed) is below 0.01 is reported in a warning: its estimate is
//!   the prior's. With forgetting, a state the recent data do not excite has its variance grow
//!   by `1 / lambda` per update, and its information can fall below zero.
//! * Whether the noise model holds: the reported `std` is the kernel's (`std_model`, which
//!   assumes the measurement noise is white with the given std) scaled by what the
//!   innovations show ([`noise_scale`]). Measurements of a physical system rarely have white
//!   noise of a known size: velocity errors integrate the gyros' angle random walk, and what the
//!   model leaves out lingers. Normalised innovations that are `v` times too large in mean
//!   square and serially correlated with lag-1 coefficient `rho` make the white-noise std too
//!   small by about `sqrt(v (1 + rho) / (1 - rho))` (the variance of a mean of AR(1) noise
//!   against white noise of the same variance). The stage reports `std` with that factor and
//!   warns when it exceeds 2; the factor never lowers the std. It is a first-order correction
//!   for noise that is correlated but stationary; what a model leaves out systematically is a
//!   bias no noise figure covers, which only repeated records or a Monte Carlo show.

use std::collections::BTreeSet;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, BooleanArray, Float64Array, StringArray};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sagnac_engine::column::F64Column;
use sagnac_engine::schema::{field, require_column, unit_of};
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use crate::kernels::random_walk_score::{ScoreScratch, Walk, add_score_covariance};
use crate::kernels::rls::{Rls, RlsScratch};
use crate::kernels::spectrum::median;

/// Below this information a state counts as not observable (the data removed less than 1 %
/// of its prior variance).
pub const OBSERVABLE_INFORMATION: f64 = 0.01;

/// The innovations' statistics are taken after this fraction of the updates: the first ones
/// carry the prior's large predicted variance and say little about the noise.
const BURN_IN: f64 = 0.1;

/// Mean square and lag-1 autocorrelation of one measurement's normalised innovations
/// `innovation / predicted std` after the burn-in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InnovationStats {
    pub mean_square: f64,
    pub lag1: f64,
    pub count: usize,
}

/// The statistics of `normalised` after the burn-in (`None` with fewer than 10 values left).
pub fn innovation_stats(normalised: &[f64]) -> Option<InnovationStats> {
    let start = (normalised.len() as f64 * BURN_IN).ceil() as usize;
    let z = &normalised[start.min(normalised.len())..];
    if z.len() < 10 {
        return None;
    }
    let n = z.len() as f64;
    let mean_square = z.iter().map(|x| x * x).sum::<f64>() / n;
    let mean = z.iter().sum::<f64>() / n;
    let var: f64 = z.iter().map(|x| (x - mean) * (x - mean)).sum();
    let cov: f64 = z.windows(2).map(|w| (w[0] - mean) * (w[1] - mean)).sum();
    let lag1 = if var > 0.0 { cov / var } else { 0.0 };
    Some(InnovationStats {
        mean_square,
        lag1,
        count: z.len(),
    })
}

/// The factor (at least 1) by which the white-noise std understates the uncertainty, from one
/// measurement's innovation statistics: `sqrt(max(1, v (1 + rho) / (1 - rho)))` with `rho`
/// clipped to `[0, 1 - 2 / count]` (negative correlation is not taken as a reason to shrink,
/// and a correlation of 1 means at most one independent value). Innovations far below their
/// predicted size (a `noise` set generously) may be correlated without harm: what counts is
/// the variance of their mean against the model's, the product.
pub fn noise_scale(stats: &InnovationStats) -> f64 {
    let rho = stats
        .lag1
        .clamp(0.0, 1.0 - 2.0 / stats.count as f64)
        .max(0.0);
    (stats.mean_square * (1.0 + rho) / (1.0 - rho))
        .max(1.0)
        .sqrt()
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateParams {
    pub name: String,
    #[serde(default)]
    pub unit: String,
    /// Prior std, in `unit`.
    pub prior: f64,
    #[serde(default)]
    pub initial: f64,
    /// The state's own wander over the record (a bias instability): see [`Instability`].
    #[serde(default)]
    pub instability: Option<Instability>,
}

/// A state that wanders as a first-order Gauss-Markov process about a constant (a gyro's bias
/// instability): the data see its mean over the record, not the constant a calibration is
/// for, so the std adds that mean's scatter, `std^2 g(T / tau_s)` with
/// `g(u) = 2 (u - 1 + e^-u) / u^2` (1 for a record much shorter than `tau_s`, `2 tau_s / T`
/// for a much longer one), `T` the time the used rows span. From an Allan deviation: a
/// Gauss-Markov process's peaks at about 0.62 `std` near an averaging time of 1.9 `tau_s`.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Instability {
    /// Steady-state std, in the state's unit.
    pub std: f64,
    /// Correlation time, in the time column's unit.
    pub tau_s: f64,
}

impl Instability {
    /// The std of the process's mean over a span `t` about its constant.
    pub fn std_of_mean(&self, t: f64) -> f64 {
        let u = t.max(0.0) / self.tau_s;
        // 2 (u - 1 + e^-u) / u^2, by its series where the difference cancels.
        let g = if u < 1e-3 {
            1.0 - u / 3.0 + u * u / 12.0
        } else {
            2.0 * (u + (-u).exp_m1()) / (u * u)
        };
        self.std * g.sqrt()
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeasurementParams {
    pub column: String,
    /// Noise std, in the column's unit; default: the column's field metadata `noise` (the
    /// stage that made the column knows its noise), else an error.
    #[serde(default)]
    pub noise: Option<f64>,
    /// One column per state; default `"{column}.{state}"`.
    #[serde(default)]
    pub regressors: Option<Vec<String>>,
    /// Random-walk part of the noise, column unit per sqrt(s); default: the column's field
    /// metadata `random_walk`, else none.
    #[serde(default)]
    pub random_walk: Option<f64>,
    /// Integrated-random-walk part, column unit per s^(3/2); default: the field metadata
    /// `integrated_random_walk`, else none.
    #[serde(default)]
    pub integrated_random_walk: Option<f64>,
    /// Std of a white error whose successive differences the column carries (a counter's
    /// quantisation in a rate from angle increments), column unit; the rows are then whitened
    /// exactly (generalised least squares), adjacent used rows being correlated by `-d^2`.
    /// Default: the field metadata `differenced_noise`, else none.
    #[serde(default)]
    pub differenced_noise: Option<f64>,
}

/// The exact whitening of noise `w_k + q_k - q_{k-1}` (`w` white with variance `g0 - 2 d2`,
/// `q` white with variance `d2`): the LDL^T recursion of its tridiagonal covariance
/// (`gamma0 = g0`, `gamma1 = -d2`). Each used row is filtered as `x~_k = x_k - l_k x~_{k-1}`
/// (measurement and regressors alike) and has variance `d_k`; a run of adjacent rows restarts
/// after a gap, where the differences no longer share an error.
#[derive(Debug, Clone, Copy)]
struct Differenced {
    g0: f64,
    g1: f64,
    /// `d_{k-1}` of the run so far, `None` at a run's start.
    last: Option<f64>,
}

impl Differenced {
    fn new(white: f64, d: f64) -> Self {
        Self {
            g0: white * white + 2.0 * d * d,
            g1: -d * d,
            last: None,
        }
    }

    /// `(l_k, d_k)` of the next row of the run.
    fn step(&mut self) -> (f64, f64) {
        let (l, dk) = match self.last {
            None => (0.0, self.g0),
            Some(prev) => {
                let l = self.g1 / prev;
                (l, self.g0 - l * self.g1)
            }
        };
        self.last = Some(dk);
        (l, dk)
    }
}

/// Field metadata keys a stage that makes a measurement column uses to say how its noise
/// walks (see [`MeasurementParams::random_walk`]).
pub const RANDOM_WALK_KEY: &str = "random_walk";
pub const INTEGRATED_RANDOM_WALK_KEY: &str = "integrated_random_walk";
/// Field metadata keys for a measurement column's white noise std and its differenced white
/// error (see [`MeasurementParams::noise`] and [`MeasurementParams::differenced_noise`]).
pub const NOISE_KEY: &str = "noise";
pub const DIFFERENCED_NOISE_KEY: &str = "differenced_noise";

/// A number a column's field metadata holds under `key`.
fn field_number(schema: &Schema, column: &str, key: &str) -> Option<f64> {
    schema
        .field_with_name(column)
        .ok()
        .and_then(|f| f.metadata().get(key))
        .and_then(|v| v.parse::<f64>().ok())
}

/// A measurement's white noise std and differenced-error std: its params, else the column's
/// field metadata.
fn resolved_noise(schema: &Schema, m: &MeasurementParams) -> (Option<f64>, Option<f64>) {
    (
        m.noise
            .or_else(|| field_number(schema, &m.column, NOISE_KEY)),
        m.differenced_noise
            .or_else(|| field_number(schema, &m.column, DIFFERENCED_NOISE_KEY)),
    )
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RlsParams {
    pub states: Vec<StateParams>,
    pub measurements: Vec<MeasurementParams>,
    #[serde(default = "default_forgetting")]
    pub forgetting: f64,
    #[serde(default = "default_time")]
    pub time: String,
    #[serde(default = "default_decimate")]
    pub decimate: usize,
    #[serde(default, rename = "where")]
    pub filter: Option<String>,
}

fn default_forgetting() -> f64 {
    1.0
}
fn default_time() -> String {
    "time".into()
}
fn default_decimate() -> usize {
    1
}

/// The default regressor column of measurement `column` for state `state`.
pub fn default_regressor(column: &str, state: &str) -> String {
    format!("{column}.{state}")
}

pub fn factory() -> TypedFactory<RlsParams> {
    let doc = StageDoc {
        kind: "rls".into(),
        summary: "Recursive least squares (methods.md 3.0, paper Eq. 12) of named states from measurement columns and their regressor columns: one update per used row with the row's measurements z, regressors H (one column per measurement and state) and the given noise; prior x0 = initial, P0 = diag(prior^2); forgetting factor lambda (an effective window of 1/(1-lambda) rows); Joseph-form covariance update. Non-finite values in a used row are an error (leave such rows out with `where`); a state the data leave with less than 1 % of its prior variance removed is reported as not observable.".into(),
        params: vec![
            ParamDoc::required("states", "[{ name, unit, prior, initial, instability }]", "the unknowns: `name`, `unit` (text for the outputs, default \"\"), `prior` (prior std in that unit, > 0; a generous bound, not a huge number: the covariance form loses digits to a prior far wider than the data, 7e-11 of relative precision at 1.4e5 times the final std and 1e-7 at 5e6 in the kernel's test), `initial` (prior mean, default 0), `instability = { std, tau_s }` (the state wanders as a first-order Gauss-Markov process about its constant, as a gyro bias does: the data see its mean over the record, so `std` adds that mean's scatter, std sqrt(g(T/tau_s)), g(u) = 2 (u - 1 + e^-u)/u^2, T the used rows' span; from an Allan deviation, such a process peaks at about 0.62 std near 1.9 tau_s)"),
            ParamDoc::required("measurements", "[{ column, noise, regressors, random_walk, integrated_random_walk, differenced_noise }]", "the measured columns (Float64): `column`, `noise` (std in the column's unit, > 0; default the column's field metadata `noise`, which the rate step stages write from the ARW they are given), `regressors` (one Float64 column per state, in the order of `states`; default `\"<column>.<state>\"`, e.g. `v_e.dK_z`), `random_walk` (column unit per sqrt(s)) and `integrated_random_walk` (per s^(3/2)): noise that walks, as a navigation's velocity errors integrate the gyros' angle random walk; default the column's field metadata of those names (the step stages set it), else none; `differenced_noise` (column unit): the std of a white error whose successive differences the column also carries (a counter's quantisation in a rate from angle increments), on top of the white `noise`: adjacent rows are then whitened exactly (generalised least squares); default the field metadata `differenced_noise`"),
            ParamDoc::optional("forgetting", "float", "1", "forgetting factor lambda in (0, 1]; 1 = ordinary least squares over all used rows"),
            ParamDoc::optional("time", "string", "\"time\"", "the time column (Float64), copied to the history and residuals"),
            ParamDoc::optional("decimate", "integer", "1", "use rows 0, k, 2k, ... (by row index)"),
            ParamDoc::optional("where", "string", "(all rows)", "a Boolean column: use only rows where it is true (null = false)"),
        ],
        inputs: vec![PortDoc::new("in", "a table with the time, the measurement and the regressor columns (Float64)")],
        optional_inputs: 0,
        outputs: vec![
            PortDoc::new("estimate", "one row per state: `parameter`, `value`, `std` (`std_model` times `noise_scale`), `std_model` (the white-noise std of the given `noise`), `prior_std` (in the state's unit), `unit`, `information` (1 - (std_model/prior_std)^2: the fraction of the prior variance the data removed; 0 = the data say nothing, negative = forgetting let the variance grow past the prior), `noise_scale` (>= 1: how much the innovations' size and serial correlation say the white-noise std understates), `std_walk` (the std the measurements' given random-walk noise makes, white part included; null without one), `std_instability` (the std of the mean of the state's given `instability` over the span of the used rows; null without one); `std` is the larger of `std_model` times `noise_scale` and `std_walk`, with `std_instability` added in quadrature"),
            PortDoc::new("history", "one row per update: `time`, then for every state `<name>` and `<name>_std` (state's unit) after the update (the convergence curves)"),
            PortDoc::new("residuals", "one row per update: `time`, then for every measurement the innovation z - H x before the update (named like the measurement column, same unit) and its predicted std `<column>_std`, sqrt of the diagonal of H P H^T / lambda + R"),
        ],
        example: "[stages.fit]\ntype = \"rls\"\ninputs = [\"sens\"]\nparams = { states = [{ name = \"dK_z\", unit = \"ppm\", prior = 100.0 }, { name = \"eps_z\", unit = \"deg/h\", prior = 0.1 }], measurements = [{ column = \"v_e\", noise = 1e-3 }, { column = \"v_n\", noise = 1e-3 }], decimate = 20 }\n".into(),
    };
    TypedFactory::new(doc, |p: RlsParams, _ctx: &CreateCtx| {
        RlsStage::new(p).map(|s| Box::new(s) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct RlsStage {
    params: RlsParams,
    /// Regressor columns, `[measurement][state]`.
    regressors: Vec<Vec<String>>,
}

/// The names of `names` already used before them, as `(index, name)`.
fn duplicates(names: &[String]) -> Vec<(usize, String)> {
    let mut seen = BTreeSet::new();
    names
        .iter()
        .enumerate()
        .filter(|(_, n)| !seen.insert(n.as_str()))
        .map(|(i, n)| (i, n.clone()))
        .collect()
}

impl RlsStage {
    fn new(p: RlsParams) -> Result<Self, Vec<ParamError>> {
        let mut errors = Vec::new();
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if p.states.is_empty() {
            errors.push(ParamError::new("states", "needs at least one state"));
        }
        for (i, s) in p.states.iter().enumerate() {
            if s.name.is_empty() {
                errors.push(ParamError::new(
                    format!("states[{i}].name"),
                    "must not be empty",
                ));
            }
            if let Some(w) = s.instability
                && !(w.std.is_finite() && w.std >= 0.0 && positive(w.tau_s))
            {
                errors.push(ParamError::new(
                    format!("states[{i}].instability"),
                    format!(
                        "std = {}, tau_s = {}: the std must be finite and >= 0 (in the state's unit), tau_s positive and finite",
                        w.std, w.tau_s
                    ),
                ));
            }
            if !positive(s.prior) {
                errors.push(ParamError::new(
                    format!("states[{i}].prior"),
                    format!(
                        "{}: the prior std must be positive and finite (in the state's unit)",
                        s.prior
                    ),
                ));
            }
            if !s.initial.is_finite() {
                errors.push(ParamError::new(
                    format!("states[{i}].initial"),
                    "must be finite",
                ));
            }
        }
        // The history holds `time`, every state and its `_std`: those names must differ.
        let mut history = vec!["time".to_owned()];
        for s in &p.states {
            history.push(s.name.clone());
            history.push(format!("{}_std", s.name));
        }
        let mut reported = BTreeSet::new();
        for (k, name) in duplicates(&history) {
            if !reported.insert((k - 1) / 2) {
                continue;
            }
            errors.push(ParamError::new(
                format!("states[{}].name", (k - 1) / 2),
                format!(
                    "`{name}` would name two columns of the history table (`time`, then each state and `<state>_std`)"
                ),
            ));
        }
        if p.measurements.is_empty() {
            errors.push(ParamError::new(
                "measurements",
                "needs at least one measurement",
            ));
        }
        let mut regressors = Vec::new();
        for (a, m) in p.measurements.iter().enumerate() {
            if let Some(noise) = m.noise
                && !positive(noise)
            {
                errors.push(ParamError::new(
                    format!("measurements[{a}].noise"),
                    format!(
                        "{noise}: the noise std must be positive and finite (in the column's unit)"
                    ),
                ));
            }
            if let Some(d) = m.differenced_noise
                && !(d.is_finite() && d >= 0.0)
            {
                errors.push(ParamError::new(
                    format!("measurements[{a}].differenced_noise"),
                    format!("{d}: must be finite and >= 0 (in the column's unit)"),
                ));
            }
            match &m.regressors {
                Some(r) if r.len() != p.states.len() => errors.push(ParamError::new(
                    format!("measurements[{a}].regressors"),
                    format!(
                        "{} columns for {} states: give one per state, in the order of `states`",
                        r.len(),
                        p.states.len()
                    ),
                )),
                Some(r) => regressors.push(r.clone()),
                None => regressors.push(
                    p.states
                        .iter()
                        .map(|s| default_regressor(&m.column, &s.name))
                        .collect(),
                ),
            }
        }
        let mut residuals = vec!["time".to_owned()];
        for m in &p.measurements {
            residuals.push(m.column.clone());
            residuals.push(format!("{}_std", m.column));
        }
        let mut reported = BTreeSet::new();
        for (k, name) in duplicates(&residuals) {
            if !reported.insert((k - 1) / 2) {
                continue;
            }
            errors.push(ParamError::new(
                format!("measurements[{}].column", (k - 1) / 2),
                format!(
                    "`{name}` would name two columns of the residuals table (`time`, then each measurement and `<column>_std`)"
                ),
            ));
        }
        if !(p.forgetting > 0.0 && p.forgetting <= 1.0) {
            errors.push(ParamError::new(
                "forgetting",
                format!("{}: must be in (0, 1]", p.forgetting),
            ));
        }
        if p.decimate == 0 {
            errors.push(ParamError::new("decimate", "must be at least 1"));
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Self {
            params: p,
            regressors,
        })
    }

    /// Checks the input schema, every problem at once; returns the units of the time and
    /// measurement columns.
    fn layout(&self, schema: &Schema) -> Result<Units, PlanError> {
        let p = &self.params;
        let mut errors = Vec::new();
        let f64_only = &[DataType::Float64];
        let unit = |name: &str, param: &str, errors: &mut Vec<PlanError>| match require_column(
            schema,
            name,
            f64_only,
            Some(param),
        ) {
            Ok(f) => unit_of(f).map(str::to_owned),
            Err(e) => {
                errors.push(e);
                None
            }
        };
        let time = unit(&p.time, "time", &mut errors);
        let mut measurements = Vec::new();
        for (a, m) in p.measurements.iter().enumerate() {
            measurements.push(unit(
                &m.column,
                &format!("measurements[{a}].column"),
                &mut errors,
            ));
            for (j, c) in self.regressors[a].iter().enumerate() {
                if m.regressors.is_some() {
                    unit(
                        c,
                        &format!("measurements[{a}].regressors[{j}]"),
                        &mut errors,
                    );
                } else if schema.field_with_name(c).is_err() {
                    // The name was never written in the recipe: say where it comes from.
                    errors.push(
                        PlanError::invalid(format!(
                            "missing column `{c}`: the regressor of measurement `{}` for state `{}` (default name `<column>.<state>`; `regressors` names other columns); available: {}",
                            m.column,
                            p.states[j].name,
                            schema
                                .fields()
                                .iter()
                                .map(|f| f.name().as_str())
                                .collect::<Vec<_>>()
                                .join(", ")
                        ))
                        .at_param(Some(&format!("measurements[{a}]"))),
                    );
                } else {
                    unit(c, &format!("measurements[{a}]"), &mut errors);
                }
            }
        }
        for (a, m) in p.measurements.iter().enumerate() {
            if schema.field_with_name(&m.column).is_err() {
                continue;
            }
            let (noise, differenced) = resolved_noise(schema, m);
            match noise {
                None => errors.push(
                    PlanError::invalid(format!(
                        "no noise for `{}`: give `noise` (std in the column's unit), or make the column with a stage that writes its field metadata `{NOISE_KEY}`",
                        m.column
                    ))
                    .at_param(Some(&format!("measurements[{a}].noise"))),
                ),
                Some(n) if !(n.is_finite() && n > 0.0) => errors.push(
                    PlanError::invalid(format!(
                        "`{}`'s field metadata `{NOISE_KEY}` is {n}: the noise std must be positive and finite",
                        m.column
                    ))
                    .at_param(Some(&format!("measurements[{a}].noise"))),
                ),
                Some(_) => {}
            }
            if let Some(d) = differenced
                && !(d.is_finite() && d >= 0.0)
            {
                errors.push(
                    PlanError::invalid(format!(
                        "`{}`'s field metadata `{DIFFERENCED_NOISE_KEY}` is {d}: must be finite and >= 0",
                        m.column
                    ))
                    .at_param(Some(&format!("measurements[{a}].differenced_noise"))),
                );
            }
        }
        if let Some(w) = &p.filter
            && let Err(e) = require_column(schema, w, &[DataType::Boolean], Some("where"))
        {
            errors.push(e);
        }
        PlanError::collect(errors)?;
        Ok(Units { time, measurements })
    }

    fn needed_columns(&self) -> Vec<String> {
        let p = &self.params;
        let mut cols = vec![p.time.clone()];
        cols.extend(p.measurements.iter().map(|m| m.column.clone()));
        cols.extend(self.regressors.iter().flatten().cloned());
        cols.extend(p.filter.iter().cloned());
        let mut seen = BTreeSet::new();
        cols.retain(|c| seen.insert(c.clone()));
        cols
    }

    fn schemas(&self, units: &Units) -> Vec<SchemaRef> {
        let p = &self.params;
        let f64_field = |name: &str, unit: Option<&str>| field(name, DataType::Float64, unit);
        let estimate = Schema::new(vec![
            Field::new("parameter", DataType::Utf8, false),
            f64_field("value", None),
            f64_field("std", None),
            f64_field("std_model", None),
            f64_field("prior_std", None),
            Field::new("unit", DataType::Utf8, false),
            f64_field("information", None),
            f64_field("noise_scale", None),
            Field::new("std_walk", DataType::Float64, true),
            Field::new("std_instability", DataType::Float64, true),
        ]);
        let time = f64_field("time", units.time.as_deref());
        let mut history = vec![time.clone()];
        for s in &p.states {
            let unit = (!s.unit.is_empty()).then_some(s.unit.as_str());
            history.push(f64_field(&s.name, unit));
            history.push(f64_field(&format!("{}_std", s.name), unit));
        }
        let mut residuals = vec![time];
        for (m, unit) in p.measurements.iter().zip(&units.measurements) {
            residuals.push(f64_field(&m.column, unit.as_deref()));
            residuals.push(f64_field(&format!("{}_std", m.column), unit.as_deref()));
        }
        vec![
            Arc::new(estimate),
            Arc::new(Schema::new(history)),
            Arc::new(Schema::new(residuals)),
        ]
    }
}

/// Units of the input columns the outputs copy.
struct Units {
    time: Option<String>,
    measurements: Vec<Option<String>>,
}

/// The first non-finite value of a used row, as the error naming its column and row.
fn not_finite(column: &str, row: usize, value: f64, time: f64) -> StageError {
    let at = if time.is_finite() {
        format!(" (t = {time})")
    } else {
        String::new()
    };
    StageError::data(format!(
        "`{column}` is {value} at row {row}{at}: every used row must be finite; leave such rows out with `where`"
    ))
}

impl Stage for RlsStage {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let units = self.layout(&inputs[0])?;
        Ok(StagePlan::new(self.schemas(&units))
            .needs(vec![Needs::Columns {
                columns: self.needed_columns(),
                passthrough: false,
            }])
            .whole_series())
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = &inputs[0];
        let p = &self.params;
        let units = self
            .layout(input.schema())
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let (n, m) = (p.states.len(), p.measurements.len());
        let time = input.f64_column(&p.time)?;
        let z_cols: Vec<F64Column> = p
            .measurements
            .iter()
            .map(|c| input.f64_column(&c.column))
            .collect::<Result<_, _>>()?;
        // Row-major like H: measurement a, state j at a * n + j.
        let h_cols: Vec<F64Column> = self
            .regressors
            .iter()
            .flatten()
            .map(|c| input.f64_column(c))
            .collect::<Result<_, _>>()?;
        let h_names: Vec<&String> = self.regressors.iter().flatten().collect();
        let mask: Option<BooleanArray> = match &p.filter {
            Some(w) => Some(input.column(w)?.as_boolean().clone()),
            None => None,
        };
        let initial: Vec<f64> = p.states.iter().map(|s| s.initial).collect();
        let prior: Vec<f64> = p.states.iter().map(|s| s.prior).collect();
        // Every measurement has a noise here: `layout` checked it.
        let (noise, differenced): (Vec<f64>, Vec<Option<f64>>) = p
            .measurements
            .iter()
            .map(|mp| {
                let (n, d) = resolved_noise(input.schema(), mp);
                (n.unwrap_or(f64::NAN), d.filter(|&d| d > 0.0))
            })
            .unzip();
        let r: Vec<f64> = noise.iter().map(|n| n * n).collect();
        // The measurements' random-walk noise, from the params or the columns' metadata.
        let walks: Vec<(f64, f64)> = p
            .measurements
            .iter()
            .map(|mp| {
                let md = input
                    .schema()
                    .field_with_name(&mp.column)
                    .map(|f| f.metadata().clone())
                    .unwrap_or_default();
                let from_md = |key: &str| md.get(key).and_then(|v| v.parse::<f64>().ok());
                (
                    mp.random_walk
                        .or_else(|| from_md(RANDOM_WALK_KEY))
                        .unwrap_or(0.0),
                    mp.integrated_random_walk
                        .or_else(|| from_md(INTEGRATED_RANDOM_WALK_KEY))
                        .unwrap_or(0.0),
                )
            })
            .collect();
        let walking = walks.iter().any(|&(a, b)| a > 0.0 || b > 0.0);
        if walking && differenced.iter().any(Option::is_some) {
            return Err(StageError::data(
                "a measurement noise cannot both walk and be differenced here: give `random_walk`/`integrated_random_walk` or `differenced_noise`, not both",
            ));
        }
        // Per measurement, per used row, H^T R^-1 (n values): the score's weights.
        let mut scores: Vec<Vec<f64>> = vec![Vec::new(); if walking { m } else { 0 }];
        let mut rls = Rls::new(&initial, &prior, p.forgetting)
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let mut scratch = RlsScratch::new(n, m);
        let (mut h, mut z) = (vec![0.0; m * n], vec![0.0; m]);
        // Differenced noise: the rows whitened on the fly (see `Differenced`).
        let mut whiten: Vec<Option<Differenced>> = differenced
            .iter()
            .zip(&noise)
            .map(|(d, &n)| d.map(|d| Differenced::new(n, d)))
            .collect();
        if whiten.iter().all(Option::is_none) {
            whiten.clear();
        }
        let (mut z_prev, mut h_prev, mut r_row) = (vec![0.0; m], vec![0.0; m * n], r.clone());
        let (mut last_used, mut last_t): (Option<usize>, f64) = (None, f64::NAN);
        // The input's nominal row step: the whitening tells adjacent used rows from a gap by
        // it, the walks start one step before the first row, and the span a wandering state
        // is averaged over is one step longer than first to last row.
        let row_step =
            if whiten.is_empty() && !walking && p.states.iter().all(|s| s.instability.is_none()) {
                0.0
            } else {
                let mut d: Vec<f64> = time.windows(2).map(|w| w[1] - w[0]).collect();
                if d.is_empty() { 0.0 } else { median(&mut d) }
            };
        let step_t = row_step * p.decimate as f64;

        let rows = input.num_rows();
        let mut hist_time = Vec::new();
        let mut hist: Vec<Vec<f64>> = vec![Vec::new(); 2 * n];
        let mut res: Vec<Vec<f64>> = vec![Vec::new(); 2 * m];
        for k in (0..rows).step_by(p.decimate) {
            if let Some(mask) = &mask
                && !(mask.is_valid(k) && mask.value(k))
            {
                continue;
            }
            let t = time[k];
            if !t.is_finite() {
                return Err(not_finite(&p.time, k, t, t));
            }
            for (a, col) in z_cols.iter().enumerate() {
                z[a] = col[k];
                if !z[a].is_finite() {
                    return Err(not_finite(&p.measurements[a].column, k, z[a], t));
                }
            }
            for (i, col) in h_cols.iter().enumerate() {
                h[i] = col[k];
                if !h[i].is_finite() {
                    return Err(not_finite(h_names[i], k, h[i], t));
                }
            }
            if !whiten.is_empty() {
                // A row that does not follow the last used one by one step starts a new run.
                let adjacent =
                    last_used.is_some_and(|j| k - j == p.decimate && t - last_t < 1.5 * step_t);
                for (a, w) in whiten.iter_mut().enumerate() {
                    let Some(w) = w else { continue };
                    if !adjacent {
                        w.last = None;
                    }
                    let (l, dk) = w.step();
                    z[a] -= l * z_prev[a];
                    for j in 0..n {
                        h[a * n + j] -= l * h_prev[a * n + j];
                    }
                    r_row[a] = dk;
                }
                z_prev.copy_from_slice(&z);
                h_prev.copy_from_slice(&h);
            }
            last_used = Some(k);
            last_t = t;
            let r_now = if whiten.is_empty() { &r } else { &r_row };
            rls.update(&h, &z, r_now, &mut scratch)
                .map_err(|e| StageError::data(format!("row {k} (t = {t}): {e}")))?;
            for (a, g) in scores.iter_mut().enumerate() {
                g.extend(h[a * n..(a + 1) * n].iter().map(|x| x / r[a]));
            }
            hist_time.push(t);
            for j in 0..n {
                hist[2 * j].push(rls.x()[j]);
                hist[2 * j + 1].push(rls.std(j));
            }
            for a in 0..m {
                res[2 * a].push(scratch.innovation()[a]);
                res[2 * a + 1].push(scratch.innovation_variance()[a].sqrt());
            }
        }
        let used = hist_time.len();
        let taken = if p.decimate == 1 {
            "every row".to_owned()
        } else {
            format!("one row in {}", p.decimate)
        };
        if used == 0 {
            return Err(StageError::data(match &p.filter {
                Some(w) => format!(
                    "no row to estimate from: `{w}` is false or null on all {} rows taken ({taken} of {rows})",
                    rows.div_ceil(p.decimate)
                ),
                None => "the input has no rows".to_owned(),
            }));
        }
        ctx.note(format!(
            "{used} updates of {m} measurement{} from {rows} rows ({taken}{})",
            if m == 1 { "" } else { "s" },
            p.filter
                .as_ref()
                .map_or_else(String::new, |w| format!(", where `{w}` is true")),
        ));

        let std_model: Vec<f64> = (0..n).map(|j| rls.std(j)).collect();
        // What the innovations say of the noise model (see the module doc): the largest
        // factor over the measurements.
        let mut scale: f64 = 1.0;
        for (a, mp) in p.measurements.iter().enumerate() {
            let normalised: Vec<f64> = res[2 * a]
                .iter()
                .zip(&res[2 * a + 1])
                .map(|(e, s)| e / s)
                .collect();
            if let Some(st) = innovation_stats(&normalised) {
                let f = noise_scale(&st);
                if f > 2.0 {
                    ctx.warn(format!(
                        "the innovations of `{}` are {:.3} times their predicted size (rms) with lag-1 autocorrelation {:.4}: the noise is not white with std {}, so `std` is `std_model` times {f:.3} to cover it; judge the precision by repeated records as well",
                        mp.column,
                        st.mean_square.sqrt(),
                        st.lag1,
                        noise[a]
                    ));
                }
                scale = scale.max(f);
            }
        }
        // With the noise's walks given: the estimate's covariance P Cov(H^T R^-1 n) P
        // (kernels::random_walk_score) on top of the white part. Only for lambda = 1, where
        // the estimate is the least-squares one; the std is the larger of the two readings.
        let std_walk: Option<Vec<f64>> = (walking && p.forgetting == 1.0).then(|| {
            let mut cov_s = vec![0.0; n * n];
            let mut sc = ScoreScratch::new(n);
            let t0 = time.first().map_or(hist_time[0], |t| t - row_step);
            for (g, &(rw, irw)) in scores.iter().zip(&walks) {
                let walk = Walk {
                    random_walk: rw,
                    integrated: irw,
                };
                add_score_covariance(
                    &hist_time,
                    t0.min(hist_time[0]),
                    g,
                    walk,
                    &mut sc,
                    &mut cov_s,
                );
            }
            let pm = rls.p();
            (0..n)
                .map(|j| {
                    let mut v = 0.0;
                    for i in 0..n {
                        for l in 0..n {
                            v += pm[j * n + i] * cov_s[i * n + l] * pm[l * n + j];
                        }
                    }
                    (std_model[j].powi(2) + v).sqrt()
                })
                .collect()
        });
        if walking && p.forgetting != 1.0 {
            ctx.warn("the measurements' random-walk noise is used only without forgetting (forgetting = 1): `std` is the innovations' reading alone");
        }
        // The states' own wander: the std of its mean over the span of the used rows.
        let span = match (hist_time.first(), hist_time.last()) {
            (Some(a), Some(b)) => b - a + step_t,
            _ => 0.0,
        };
        let std_instability: Vec<Option<f64>> = p
            .states
            .iter()
            .map(|s| s.instability.map(|w| w.std_of_mean(span)))
            .collect();
        let std: Vec<f64> = std_model
            .iter()
            .enumerate()
            .map(|(j, s)| {
                let white = s * scale;
                let noise = std_walk.as_ref().map_or(white, |w| white.max(w[j]));
                std_instability[j].map_or(noise, |w| noise.hypot(w))
            })
            .collect();
        let information: Vec<f64> = std_model
            .iter()
            .zip(&prior)
            .map(|(s, p0)| 1.0 - (s / p0).powi(2))
            .collect();
        for (s, info) in p.states.iter().zip(&information) {
            if *info < OBSERVABLE_INFORMATION {
                ctx.warn(format!(
                    "state `{}` is not observable in these data: information {info:.4} (the data removed {:.2} % of its prior variance), so its estimate is its prior's",
                    s.name,
                    100.0 * info
                ));
            }
        }

        let schemas = self.schemas(&units);
        let col = |v: Vec<f64>| -> ArrayRef { Arc::new(Float64Array::from(v)) };
        let estimate: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(
                p.states.iter().map(|s| s.name.as_str()),
            )),
            col(rls.x().to_vec()),
            col(std),
            col(std_model),
            col(prior.clone()),
            Arc::new(StringArray::from_iter_values(
                p.states.iter().map(|s| s.unit.as_str()),
            )),
            col(information),
            col(vec![scale; n]),
            Arc::new(Float64Array::from(
                (0..n)
                    .map(|j| std_walk.as_ref().map(|w| w[j]))
                    .collect::<Vec<_>>(),
            )),
            Arc::new(Float64Array::from(std_instability)),
        ];
        let history: Vec<ArrayRef> = std::iter::once(hist_time.clone())
            .chain(hist)
            .map(col)
            .collect();
        let residuals: Vec<ArrayRef> = std::iter::once(hist_time).chain(res).map(col).collect();
        Ok(vec![
            Table::from_columns(schemas[0].clone(), &estimate, ctx.batch_rows)?,
            Table::from_columns(schemas[1].clone(), &history, ctx.batch_rows)?,
            Table::from_columns(schemas[2].clone(), &residuals, ctx.batch_rows)?,
        ])
    }
}
