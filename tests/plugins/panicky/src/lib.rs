//! A plugin stage that panics where it is told to: the host must report the panic, naming plugin
//! and stage, and never crash.

use arrow::datatypes::SchemaRef;
use sagnac_engine::{
    CreateCtx, ExecCtx, ParamDoc, PlanError, PortDoc, Stage, StageDoc, StageError, StagePlan,
    Table, TypedFactory,
};
use serde::Deserialize;

/// Where to panic: `create`, `plan` or `run`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PanickyParams {
    pub at: String,
}

#[derive(Debug)]
struct Panicky {
    at: String,
}

impl Stage for Panicky {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        assert!(self.at != "plan", "deliberate panic in plan");
        Ok(StagePlan::new(vec![inputs[0].clone()]))
    }

    fn run(&self, inputs: &[Table], _: &ExecCtx) -> Result<Vec<Table>, StageError> {
        assert!(self.at != "run", "deliberate panic in run");
        Ok(vec![inputs[0].clone()])
    }
}

fn factory() -> TypedFactory<PanickyParams> {
    let doc = StageDoc {
        kind: "panicky".into(),
        summary: "Panics in create, plan or run (test plugin).".into(),
        params: vec![ParamDoc::required(
            "at",
            "string",
            "`create`, `plan` or `run`",
        )],
        inputs: vec![PortDoc::new("in", "any table")],
        optional_inputs: 0,
        outputs: vec![PortDoc::new("main", "the input")],
        example:
            "[stages.boom]\ntype = \"panicky\"\ninputs = [\"raw\"]\nparams = { at = \"run\" }\n"
                .into(),
    };
    TypedFactory::new(doc, |p: PanickyParams, _: &CreateCtx| {
        assert!(p.at != "create", "deliberate panic in create");
        Ok(Box::new(Panicky { at: p.at }) as Box<dyn Stage>)
    })
}

sagnac_engine::export_plugin!(factory());
