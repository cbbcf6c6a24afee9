//! A plugin stage that hands its input on unchanged: the cost of the ABI itself (bench) and the
//! proof that column buffers cross without copying (tests).

use arrow::datatypes::SchemaRef;
use sagnac_engine::{
    CreateCtx, ExecCtx, PlanError, PortDoc, Stage, StageDoc, StageError, StagePlan, Table,
    TypedFactory,
};
use serde::Deserialize;

/// `passthrough` takes no parameters.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoParams {}

#[derive(Debug)]
struct Passthrough;

impl Stage for Passthrough {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        Ok(StagePlan::new(vec![inputs[0].clone()]))
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        ctx.warn(format!(
            "passed {} rows in {} batches",
            inputs[0].num_rows(),
            inputs[0].batches().len()
        ));
        Ok(vec![inputs[0].clone()])
    }
}

fn factory() -> TypedFactory<NoParams> {
    let doc = StageDoc {
        kind: "passthrough".into(),
        summary: "Hands its input on unchanged (test plugin).".into(),
        params: vec![],
        inputs: vec![PortDoc::new("in", "any table")],
        optional_inputs: 0,
        outputs: vec![PortDoc::new("main", "the input, same buffers")],
        example: "[stages.same]\ntype = \"passthrough\"\ninputs = [\"raw\"]\n".into(),
    };
    TypedFactory::new(doc, |_: NoParams, _: &CreateCtx| {
        Ok(Box::new(Passthrough) as Box<dyn Stage>)
    })
}

sagnac_engine::export_plugin!(factory());
