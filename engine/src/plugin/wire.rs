//! The JSON texts that cross the plugin ABI next to the Arrow data: plan details, the run
//! context, and errors. Both sides of the ABI use these functions, so they agree by construction
//! for one ABI version.

use std::collections::BTreeSet;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::error::{ParamError, PlanError};
use crate::stage::{Needs, StagePlan};

/// [`Needs`] as JSON.
#[derive(Debug, Serialize, Deserialize)]
#[serde(untagged)]
enum NeedsWire {
    All(AllTag),
    Columns {
        columns: Vec<String>,
        passthrough: bool,
    },
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
enum AllTag {
    All,
}

/// The parts of a [`StagePlan`] besides the output schemas.
#[derive(Debug, Serialize, Deserialize)]
pub struct PlanInfo {
    needs: Vec<NeedsWire>,
    whole_series: bool,
    warnings: Vec<String>,
}

impl PlanInfo {
    pub fn of(plan: &StagePlan) -> Self {
        Self {
            needs: plan
                .needs
                .iter()
                .map(|n| match n {
                    Needs::All => NeedsWire::All(AllTag::All),
                    Needs::Columns {
                        columns,
                        passthrough,
                    } => NeedsWire::Columns {
                        columns: columns.clone(),
                        passthrough: *passthrough,
                    },
                })
                .collect(),
            whole_series: plan.whole_series,
            warnings: plan.warnings.clone(),
        }
    }

    /// Fills the non-schema parts of `plan`.
    pub fn apply(self, plan: &mut StagePlan) {
        plan.needs = self
            .needs
            .into_iter()
            .map(|n| match n {
                NeedsWire::All(_) => Needs::All,
                NeedsWire::Columns {
                    columns,
                    passthrough,
                } => Needs::Columns {
                    columns,
                    passthrough,
                },
            })
            .collect();
        plan.whole_series = self.whole_series;
        plan.warnings = self.warnings;
    }
}

/// The run context besides the callbacks.
#[derive(Debug, Serialize, Deserialize)]
pub struct RunInfo {
    pub stage_id: String,
    pub batch_rows: usize,
    pub demand: Vec<Option<BTreeSet<String>>>,
    pub protected: Vec<PathBuf>,
}

#[derive(Debug, Serialize, Deserialize)]
struct ParamErrorWire {
    path: String,
    message: String,
}

#[derive(Debug, Serialize, Deserialize)]
struct PlanErrorWire {
    param: Option<String>,
    message: String,
}

#[derive(Debug, Serialize, Deserialize)]
struct StageErrorWire {
    message: String,
}

pub fn encode_param_errors(errors: &[ParamError]) -> String {
    let wire: Vec<ParamErrorWire> = errors
        .iter()
        .map(|e| ParamErrorWire {
            path: e.path.clone(),
            message: e.message.clone(),
        })
        .collect();
    serde_json::to_string(&wire).expect("plain data serialises")
}

/// Parameter errors from JSON; text that is not such JSON becomes one error on the whole table.
pub fn decode_param_errors(text: &str) -> Vec<ParamError> {
    match serde_json::from_str::<Vec<ParamErrorWire>>(text) {
        Ok(v) if !v.is_empty() => v
            .into_iter()
            .map(|e| ParamError::new(e.path, e.message))
            .collect(),
        _ => vec![ParamError::new("", text)],
    }
}

pub fn encode_plan_error(error: PlanError) -> String {
    let wire: Vec<PlanErrorWire> = error
        .flatten()
        .into_iter()
        .map(|e| PlanErrorWire {
            param: e.param().map(str::to_owned),
            message: e.to_string(),
        })
        .collect();
    serde_json::to_string(&wire).expect("plain data serialises")
}

pub fn decode_plan_error(text: &str) -> PlanError {
    match serde_json::from_str::<Vec<PlanErrorWire>>(text) {
        Ok(v) if !v.is_empty() => PlanError::collect(
            v.into_iter()
                .map(|e| PlanError::invalid(e.message).at_param(e.param.as_deref()))
                .collect(),
        )
        .expect_err("non-empty"),
        _ => PlanError::invalid(text),
    }
}

pub fn encode_stage_error(message: String) -> String {
    serde_json::to_string(&StageErrorWire { message }).expect("plain data serialises")
}

pub fn decode_stage_error(text: &str) -> String {
    serde_json::from_str::<StageErrorWire>(text).map_or_else(|_| text.to_owned(), |e| e.message)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plans_and_errors_round_trip() {
        let plan = StagePlan::new(vec![])
            .needs(vec![
                Needs::All,
                Needs::Columns {
                    columns: vec!["a".into()],
                    passthrough: true,
                },
            ])
            .whole_series()
            .warn("careful");
        let json = serde_json::to_string(&PlanInfo::of(&plan)).unwrap();
        let mut back = StagePlan::default();
        serde_json::from_str::<PlanInfo>(&json)
            .unwrap()
            .apply(&mut back);
        assert_eq!(back.needs, plan.needs);
        assert!(back.whole_series);
        assert_eq!(back.warnings, ["careful"]);

        let e = PlanError::Many(vec![
            PlanError::invalid("bad window").at_param(Some("window")),
            PlanError::invalid("no rate"),
        ]);
        let back = decode_plan_error(&encode_plan_error(e)).flatten();
        assert_eq!(back[0].param(), Some("window"));
        assert_eq!(back[0].to_string(), "bad window");
        assert_eq!(back[1].param(), None);

        let p = decode_param_errors(&encode_param_errors(&[ParamError::new("k", "too big")]));
        assert_eq!(
            (p[0].path.as_str(), p[0].message.as_str()),
            ("k", "too big")
        );
        assert_eq!(decode_param_errors("plain")[0].message, "plain");
        assert_eq!(decode_stage_error(&encode_stage_error("x".into())), "x");
    }
}
