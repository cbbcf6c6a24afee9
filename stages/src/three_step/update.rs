//! `calibration_update`: one pass of the iterated three-step calibration (methods.md 3.4). The
//! calibration the pass compensated with, plus what the steps' `rls` estimated of what was
//! left, gives the next calibration: `value = current + increment`, one row per gyro b'
//! parameter, in a table `compensate` reads as it is.
//!
//! Which step a parameter comes from: every step estimates its states jointly, so each
//! estimate of a parameter is the residual given that step's other states, and the steps are
//! alternatives. The one with the smallest `std` among those that observe it is taken (the
//! reported std removes at least 1 % of the prior variance, `rls`'s threshold, and so does its
//! white-noise `information`): that is `gamma_xz, gamma_yz` from the rate domain of
//! step 2 when the initial tilt is not known (methods.md 3.1's table), `dK_z` from step 1, and
//! so on, decided by the data rather than fixed in the recipe. The estimates are not averaged:
//! steps 1 and 2 read one record, 3 and 3b another, so their errors are not independent.
//!
//! With no inputs the stage makes the starting table: the prior (the dithered-mode
//! calibration) with `updates = 0`.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, BooleanArray, Float64Array, Int64Array, StringArray};
use arrow::datatypes::{DataType, Field, Float64Type, Int64Type, Schema, SchemaRef};
use sagnac_engine::{
    CreateCtx, ExecCtx, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc, StageError,
    StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

// Below `rls`'s threshold of information a step does not observe a parameter, so its warning
// and this table agree.
use crate::estimation::rls::OBSERVABLE_INFORMATION;
use crate::io::common::is_unset;
use crate::turntable::calibration::{
    Calibration, PARAMETERS, canonical_unit, convert, table_schema_errors,
};
use crate::turntable::compensate::Source;

/// Step estimates one stage combines at most.
const MAX_STEPS: usize = 8;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepParams {
    pub name: String,
    pub domain: String,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UpdateParams {
    #[serde(default)]
    pub prior: Option<Source>,
    #[serde(default)]
    pub steps: Vec<StepParams>,
    #[serde(default)]
    pub parameters: Option<Vec<String>>,
}

pub fn factory() -> TypedFactory<UpdateParams> {
    let mut inputs = vec![PortDoc::new(
        "current",
        "optional: the calibration the steps' records were compensated with (this stage's output of the pass before, or any table of parameter, value, unit rows); none = start from the prior",
    )];
    for k in 1..=MAX_STEPS {
        inputs.push(PortDoc::new(
            &format!("step{k}"),
            "optional: the `estimate` of an `rls` run on a step compensated with `current` (parameter, value, std, unit, information)",
        ));
    }
    let doc = StageDoc {
        kind: "calibration_update".into(),
        summary: "One pass of the iterated three-step calibration (methods.md 3.4): the current calibration plus the steps' estimates of its residuals. Per gyro b' parameter (dK ppm, gamma arcsec, eps deg/h) the step with the smallest std among those that observe it (rls information >= 1 %) is taken: value = current + its estimate, std = its std. Without inputs: the prior as the starting table.".into(),
        params: vec![
            ParamDoc::optional("prior", "table | string", "none (0)", "the dithered-mode calibration, for the `prior` and `difference` columns and as the start: an inline table, a TOML/JSON/Parquet file (as `compensate` reads it) or \"none\""),
            ParamDoc::optional("steps", "[{ name, domain }]", "[]", "one entry per step input, in order: the step's name and its domain (`velocity`, `rate`), copied to the `step` and `domain` columns"),
            ParamDoc::optional("parameters", "[string]", "all eleven", "the parameters this update may change; the steps' other states are their nuisances (the others keep their current rows)"),
        ],
        inputs,
        optional_inputs: MAX_STEPS + 1,
        outputs: vec![PortDoc::new(
            "main",
            "one row per parameter (dK_x, dK_y, dK_z ppm; gamma_xz, gamma_yx, gamma_yz, gamma_zx, gamma_zy arcsec; eps_x, eps_y, eps_z deg/h): `parameter`, `value` (the calibration: prior + difference), `std` (null where no step ever estimated it), `unit`, `step`, `domain`, `observable`, `prior`, `difference` (value - prior), `increment` (this update's change), `updates` (how many estimates changed it so far)",
        )],
        example: "[stages.update]\ntype = \"calibration_update\"\ninputs = [\"current\", \"rls1.estimate\", \"rls2.estimate\"]\nparams = { prior = \"${dithered}\", steps = [{ name = \"step1\", domain = \"velocity\" }, { name = \"step2\", domain = \"rate\" }] }\n".into(),
    };
    TypedFactory::new(doc, |p: UpdateParams, ctx: &CreateCtx| {
        let mut errors = Vec::new();
        let prior = match &p.prior {
            None => Ok(Calibration::default()),
            Some(Source::Path(path)) if path == "none" => Ok(Calibration::default()),
            // Validating without `--set`: the file is not known yet.
            Some(Source::Path(path)) if ctx.offline && is_unset(path) => Ok(Calibration::default()),
            Some(Source::Path(path)) => Calibration::from_file(Path::new(path)),
            Some(Source::Inline(map)) => Calibration::from_flat(map),
        };
        let prior = match prior {
            Ok(c) => c,
            Err(es) => {
                errors.extend(es.into_iter().map(|e| ParamError::new("prior", e)));
                Calibration::default()
            }
        };
        if p.steps.len() > MAX_STEPS {
            errors.push(ParamError::new(
                "steps",
                format!("at most {MAX_STEPS} steps, not {}", p.steps.len()),
            ));
        }
        for (i, s) in p.steps.iter().enumerate() {
            if s.name.is_empty() || s.domain.is_empty() {
                errors.push(ParamError::new(
                    format!("steps[{i}]"),
                    "needs a non-empty name and domain",
                ));
            }
            if p.steps[..i].iter().any(|o| o.name == s.name) {
                errors.push(ParamError::new(
                    format!("steps[{i}]"),
                    format!("step `{}` is listed twice", s.name),
                ));
            }
        }
        let mut updated = [p.parameters.is_none(); 11];
        for (k, name) in p.parameters.iter().flatten().enumerate() {
            match PARAMETERS.iter().position(|q| q == name) {
                Some(i) => updated[i] = true,
                None => errors.push(ParamError::new(
                    format!("parameters[{k}]"),
                    format!("`{name}` is not one of {}", PARAMETERS.join(", ")),
                )),
            }
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(Update {
            prior: prior.values(),
            steps: p.steps,
            updated,
        }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct Update {
    prior: [f64; 11],
    steps: Vec<StepParams>,
    /// Per parameter of [`PARAMETERS`], whether this update may change it.
    updated: [bool; 11],
}

/// The output schema.
pub fn schema() -> SchemaRef {
    let f = |name: &str, ty: DataType, nullable: bool| Field::new(name, ty, nullable);
    Arc::new(Schema::new(vec![
        f("parameter", DataType::Utf8, false),
        f("value", DataType::Float64, false),
        f("std", DataType::Float64, true),
        f("unit", DataType::Utf8, false),
        f("step", DataType::Utf8, false),
        f("domain", DataType::Utf8, false),
        f("observable", DataType::Boolean, false),
        f("prior", DataType::Float64, false),
        f("difference", DataType::Float64, false),
        f("increment", DataType::Float64, false),
        f("updates", DataType::Int64, false),
    ]))
}

/// One parameter's row.
#[derive(Debug, Clone, PartialEq)]
struct Entry {
    value: f64,
    std: Option<f64>,
    step: String,
    domain: String,
    observable: bool,
    updates: i64,
}

/// One state of a step's estimate, in the parameter's canonical unit.
#[derive(Debug, Clone, Copy)]
struct StepEstimate {
    value: f64,
    std: f64,
    information: f64,
}

fn strings(t: &Table, name: &str) -> Result<Vec<Option<String>>, StageError> {
    let c = t.column(name)?;
    let Some(s) = c.as_string_opt::<i32>() else {
        return Err(StageError::data(format!("column `{name}` is not Utf8")));
    };
    Ok((0..s.len())
        .map(|i| (!s.is_null(i)).then(|| s.value(i).to_owned()))
        .collect())
}

fn floats(t: &Table, name: &str) -> Result<Vec<Option<f64>>, StageError> {
    let c = t.column(name)?;
    let Some(v) = c.as_primitive_opt::<Float64Type>() else {
        return Err(StageError::data(format!("column `{name}` is not Float64")));
    };
    Ok((0..v.len())
        .map(|i| (!v.is_null(i)).then(|| v.value(i)))
        .collect())
}

fn has(schema: &Schema, name: &str) -> bool {
    schema.field_with_name(name).is_ok()
}

impl Update {
    /// The current calibration's rows: the input's, or the prior's.
    fn current(&self, input: Option<&Table>) -> Result<[Entry; 11], StageError> {
        let start = |i: usize| Entry {
            value: self.prior[i],
            std: None,
            step: "prior".into(),
            domain: "none".into(),
            observable: false,
            updates: 0,
        };
        let mut out: [Entry; 11] = std::array::from_fn(start);
        let Some(t) = input else {
            return Ok(out);
        };
        // The values as `compensate` reads them (units converted, names and duplicates
        // checked), then what a previous pass of this stage adds.
        let cal = Calibration::from_table(t)
            .map_err(|e| StageError::data(format!("current calibration: {}", e.join("; "))))?;
        for (o, v) in out.iter_mut().zip(cal.values()) {
            o.value = v;
        }
        let schema = t.schema();
        if !(has(schema, "std") && has(schema, "step") && has(schema, "updates")) {
            return Ok(out);
        }
        let names = strings(t, "parameter")?;
        let units = strings(t, "unit")?;
        let stds = floats(t, "std")?;
        let steps = strings(t, "step")?;
        let domains = strings(t, "domain").unwrap_or_else(|_| vec![None; names.len()]);
        let observable = t.column("observable")?;
        let observable = observable.as_boolean_opt();
        let updates = t.column("updates")?;
        let updates = updates.as_primitive_opt::<Int64Type>();
        for r in 0..names.len() {
            let Some(i) = names[r]
                .as_deref()
                .and_then(|n| PARAMETERS.iter().position(|p| *p == n))
            else {
                continue;
            };
            let unit = units[r].as_deref().unwrap_or(canonical_unit(i));
            let k = convert(i, unit).map_err(StageError::data)?;
            let o = &mut out[i];
            o.std = stds[r].map(|s| s * k);
            o.step = steps[r].clone().unwrap_or_default();
            o.domain = domains[r].clone().unwrap_or_default();
            o.observable = observable.is_some_and(|b| !b.is_null(r) && b.value(r));
            o.updates = updates.map_or(0, |p| p.value(r));
        }
        Ok(out)
    }

    /// A step's estimates of the parameters it has, in canonical units.
    fn step_estimates(step: &str, t: &Table) -> Result<BTreeMap<usize, StepEstimate>, StageError> {
        let at = |m: String| StageError::data(format!("step `{step}`: {m}"));
        let names = strings(t, "parameter")?;
        let units = strings(t, "unit")?;
        let values = floats(t, "value")?;
        let stds = floats(t, "std")?;
        let info = floats(t, "information")?;
        // What the data removed of the prior variance by the reported std (the white-noise
        // information `rls` gives is optimistic by its noise_scale squared).
        let prior_std = if has(t.schema(), "prior_std") {
            floats(t, "prior_std")?
        } else {
            vec![None; names.len()]
        };
        let mut out = BTreeMap::new();
        for r in 0..names.len() {
            // Nuisance states (initial attitude, angle offset, harmonics) are the step's own.
            let Some(i) = names[r]
                .as_deref()
                .and_then(|n| PARAMETERS.iter().position(|p| *p == n))
            else {
                continue;
            };
            let unit = units[r].as_deref().unwrap_or("");
            let k = convert(i, unit).map_err(|m| at(format!("state `{}`: {m}", PARAMETERS[i])))?;
            let (Some(v), Some(s), Some(inf)) = (values[r], stds[r], info[r]) else {
                return Err(at(format!(
                    "state `{}` has no value, std or information",
                    PARAMETERS[i]
                )));
            };
            if !(v.is_finite() && s.is_finite()) {
                return Err(at(format!(
                    "state `{}`: estimate {v} +- {s} is not finite",
                    PARAMETERS[i]
                )));
            }
            if out
                .insert(
                    i,
                    StepEstimate {
                        value: v * k,
                        std: s * k,
                        information: match prior_std[r] {
                            Some(p) if p > 0.0 => inf.min(1.0 - (s / p).powi(2)),
                            _ => inf,
                        },
                    },
                )
                .is_some()
            {
                return Err(at(format!("state `{}` is given twice", PARAMETERS[i])));
            }
        }
        Ok(out)
    }
}

impl Stage for Update {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let mut errors = Vec::new();
        let steps = inputs.len().saturating_sub(1);
        if steps != self.steps.len() {
            errors.push(
                PlanError::invalid(format!(
                    "{} step estimate input{} but {} `steps` entr{}: give one {{ name, domain }} per input after the first (the current calibration)",
                    steps,
                    if steps == 1 { "" } else { "s" },
                    self.steps.len(),
                    if self.steps.len() == 1 { "y" } else { "ies" }
                ))
                .at_param(Some("steps")),
            );
        }
        if let Some(first) = inputs.first() {
            for e in table_schema_errors(first) {
                errors.push(PlanError::invalid(format!("current calibration: {e}")));
            }
        }
        for (k, s) in inputs.iter().skip(1).enumerate() {
            let name = self.steps.get(k).map_or("?", |p| p.name.as_str());
            for (col, ty) in [
                ("parameter", DataType::Utf8),
                ("unit", DataType::Utf8),
                ("value", DataType::Float64),
                ("std", DataType::Float64),
                ("information", DataType::Float64),
            ] {
                match s.field_with_name(col) {
                    Ok(f) if *f.data_type() == ty => {}
                    _ => errors.push(PlanError::invalid(format!(
                        "input {} (step `{name}`) needs a column `{col}` ({ty}): it should be the `estimate` port of an `rls` stage",
                        k + 2
                    ))),
                }
            }
        }
        PlanError::collect(errors)?;
        Ok(StagePlan::new(vec![schema()]))
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let current = self.current(inputs.first())?;
        let estimates = inputs
            .iter()
            .skip(1)
            .zip(&self.steps)
            .map(|(t, s)| Self::step_estimates(&s.name, t))
            .collect::<Result<Vec<_>, _>>()?;
        let updating = !estimates.is_empty();
        let mut rows = current.clone();
        let mut increments = [0.0; 11];
        let mut unobserved = Vec::new();
        let mut unconverged = Vec::new();
        for i in (0..11).filter(|&i| self.updated[i]) {
            let candidates: Vec<(usize, &StepEstimate)> = estimates
                .iter()
                .enumerate()
                .filter_map(|(k, e)| e.get(&i).map(|x| (k, x)))
                .collect();
            let best = candidates
                .iter()
                .filter(|(_, e)| e.information >= OBSERVABLE_INFORMATION)
                .min_by(|a, b| a.1.std.total_cmp(&b.1.std));
            let row = &mut rows[i];
            match best {
                Some(&(k, e)) => {
                    row.updates = current[i].updates + 1;
                    increments[i] = e.value;
                    row.value = current[i].value + e.value;
                    row.std = Some(e.std);
                    row.step.clone_from(&self.steps[k].name);
                    row.domain.clone_from(&self.steps[k].domain);
                    row.observable = true;
                    // An iteration that has converged changes a parameter by much less than
                    // its std; 3 std is far outside what noise between two estimates makes.
                    if row.updates >= 2 && e.value.abs() > 3.0 * e.std {
                        unconverged.push(format!(
                            "{} by {:.3e} {} (std {:.3e})",
                            PARAMETERS[i],
                            e.value,
                            canonical_unit(i),
                            e.std
                        ));
                    }
                }
                None if !candidates.is_empty() => {
                    // The data say nothing: the value stays, and its std is what the steps
                    // were told before the data (their prior), not a number they found.
                    let (k, e) = candidates
                        .iter()
                        .min_by(|a, b| a.1.std.total_cmp(&b.1.std))
                        .expect("not empty");
                    row.std = Some(e.std);
                    row.step.clone_from(&self.steps[*k].name);
                    row.domain.clone_from(&self.steps[*k].domain);
                    row.observable = false;
                    unobserved.push(PARAMETERS[i]);
                }
                None => {
                    if updating {
                        unobserved.push(PARAMETERS[i]);
                    }
                }
            }
        }
        if !unobserved.is_empty() {
            ctx.warn(format!(
                "not observable in any step, kept at their current values: {}",
                unobserved.join(", ")
            ));
        }
        if !unconverged.is_empty() {
            ctx.warn(format!(
                "estimates that still move by more than 3 std after an earlier estimate: {} (the iteration has not converged; more passes: `--set passes=...`)",
                unconverged.join(", ")
            ));
        }
        let col_f = |f: &dyn Fn(usize) -> f64| -> ArrayRef {
            Arc::new(Float64Array::from((0..11).map(f).collect::<Vec<_>>()))
        };
        let col_s = |f: &dyn Fn(usize) -> String| -> ArrayRef {
            Arc::new(StringArray::from((0..11).map(f).collect::<Vec<_>>()))
        };
        let arrays: Vec<ArrayRef> = vec![
            col_s(&|i| PARAMETERS[i].to_owned()),
            col_f(&|i| rows[i].value),
            Arc::new(Float64Array::from(
                (0..11).map(|i| rows[i].std).collect::<Vec<_>>(),
            )),
            col_s(&|i| canonical_unit(i).to_owned()),
            col_s(&|i| rows[i].step.clone()),
            col_s(&|i| rows[i].domain.clone()),
            Arc::new(BooleanArray::from(
                (0..11).map(|i| rows[i].observable).collect::<Vec<_>>(),
            )),
            col_f(&|i| self.prior[i]),
            col_f(&|i| rows[i].value - self.prior[i]),
            col_f(&|i| increments[i]),
            Arc::new(Int64Array::from(
                (0..11).map(|i| rows[i].updates).collect::<Vec<_>>(),
            )),
        ];
        Ok(vec![Table::from_columns(
            schema(),
            &arrays,
            ctx.batch_rows,
        )?])
    }
}
