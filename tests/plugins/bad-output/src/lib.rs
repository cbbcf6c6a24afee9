//! A plugin stage whose output breaks its own plan: it plans its input's schema and returns the
//! first column renamed. The host must refuse the output, naming plugin and stage.

use std::sync::Arc;

use arrow::datatypes::{Field, Schema, SchemaRef};
use sagnac_engine::{
    CreateCtx, ExecCtx, PlanError, PortDoc, Stage, StageDoc, StageError, StagePlan, Table,
    TypedFactory,
};
use serde::Deserialize;

/// `bad_output` takes no parameters.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoParams {}

#[derive(Debug)]
struct BadOutput;

impl Stage for BadOutput {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        Ok(StagePlan::new(vec![inputs[0].clone()]))
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = &inputs[0];
        let first = input.schema().field(0);
        let renamed = Field::new(
            format!("{}_renamed", first.name()),
            first.data_type().clone(),
            first.is_nullable(),
        );
        let schema = Arc::new(Schema::new(vec![renamed]));
        let column = input.column(first.name())?;
        Ok(vec![Table::from_columns(
            schema,
            &[column],
            ctx.batch_rows,
        )?])
    }
}

fn factory() -> TypedFactory<NoParams> {
    let doc = StageDoc {
        kind: "bad_output".into(),
        summary: "Returns a column its plan did not promise (test plugin).".into(),
        params: vec![],
        inputs: vec![PortDoc::new("in", "any table")],
        optional_inputs: 0,
        outputs: vec![PortDoc::new("main", "not what was planned")],
        example: "[stages.bad]\ntype = \"bad_output\"\ninputs = [\"raw\"]\n".into(),
    };
    TypedFactory::new(doc, |_: NoParams, _: &CreateCtx| {
        Ok(Box::new(BadOutput) as Box<dyn Stage>)
    })
}

sagnac_engine::export_plugin!(factory());
