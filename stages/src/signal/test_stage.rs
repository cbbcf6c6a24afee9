//! Test helper: run one stage from its factory outside a pipeline.

use arrow::datatypes::SchemaRef;
use sagnac_engine::stage::CtxSinks;
use sagnac_engine::{CreateCtx, ExecCtx, StageFactory, StageParams, Table, TypedFactory};

/// The bits of a `Float64` column's values, to compare two outputs exactly.
pub fn f64_bits(table: &Table, column: &str) -> Vec<u64> {
    table
        .f64_values(column)
        .unwrap()
        .iter()
        .map(|v| v.to_bits())
        .collect()
}

/// `table`'s columns under `schema` (same fields; other metadata), as a test makes an input
/// whose metadata differs from what a stage wrote.
pub fn with_schema(table: &Table, schema: SchemaRef) -> Table {
    let batches = table
        .batches()
        .iter()
        .map(|b| {
            arrow::record_batch::RecordBatch::try_new(schema.clone(), b.columns().to_vec())
                .expect("same fields")
        })
        .collect();
    Table::new(schema, batches).expect("same fields")
}

/// Runs a stage from its factory on `inputs`; returns the outputs and the warnings, then the
/// notes prefixed `note: `.
pub fn run_stage<P: serde::de::DeserializeOwned + 'static>(
    factory: &TypedFactory<P>,
    params: &str,
    inputs: &[Table],
) -> Result<(Vec<Table>, Vec<String>), String> {
    run_stage_with(factory, params, inputs.to_vec(), false)
}

/// [`run_stage`] through `Stage::run_owned`, with the inputs moved in as the engine does for
/// their last reader.
pub fn run_stage_owned<P: serde::de::DeserializeOwned + 'static>(
    factory: &TypedFactory<P>,
    params: &str,
    inputs: Vec<Table>,
) -> Result<(Vec<Table>, Vec<String>), String> {
    run_stage_with(factory, params, inputs, true)
}

fn run_stage_with<P: serde::de::DeserializeOwned + 'static>(
    factory: &TypedFactory<P>,
    params: &str,
    inputs: Vec<Table>,
    owned: bool,
) -> Result<(Vec<Table>, Vec<String>), String> {
    let p = StageParams::from_table(params.parse().map_err(|e| format!("{e}"))?);
    let stage = factory.create(&p, &CreateCtx::default()).map_err(|e| {
        e.iter()
            .map(|e| format!("{}: {}", e.path, e.message))
            .collect::<Vec<_>>()
            .join("; ")
    })?;
    let schemas: Vec<SchemaRef> = inputs.iter().map(|t| t.schema().clone()).collect();
    let plan = stage.plan(&schemas).map_err(|e| {
        let at = e.param().map(str::to_owned);
        format!("{e} (at {at:?})")
    })?;
    let sinks = CtxSinks::default();
    let ctx = ExecCtx::new("s", 4096, vec![None; plan.outputs.len()], &[], &sinks);
    let out = if owned {
        stage.run_owned(inputs, &ctx)
    } else {
        stage.run(&inputs, &ctx)
    }
    .map_err(|e| e.to_string())?;
    for (t, s) in out.iter().zip(&plan.outputs) {
        assert_eq!(
            t.schema().fields(),
            s.fields(),
            "output schema differs from the plan"
        );
    }
    let mut warnings = plan.warnings;
    warnings.extend(sinks.warnings());
    warnings.extend(sinks.notes().into_iter().map(|n| format!("note: {n}")));
    Ok((out, warnings))
}
