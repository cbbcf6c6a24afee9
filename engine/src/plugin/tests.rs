//! The host and the SDK against each other in one process: the same descriptor a `cdylib` would
//! return, without `dlopen` (the integration tests load real libraries through the binary).

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use arrow::array::ArrayRef;
use arrow::datatypes::{DataType, SchemaRef};
use serde::Deserialize;

use super::host::{LoadedPlugin, PluginLoadError, register_plugin};
use super::sdk::{Registration, register};
use crate::config::{UnsetVars, parse_pipeline};
use crate::diagnostic::SourceFile;
use crate::exec::{NoProgress, execute};
use crate::plan::plan_pipeline;
use crate::registry::{ParamDoc, PortDoc, Registry, StageDoc, StageFactory, TypedFactory};
use crate::schema::{field, require_column};
use crate::stage::{CreateCtx, ExecCtx, Stage, StagePlan};
use crate::table::{Table, f64_array};
use crate::{ParamError, PlanError, StageError};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TestParams {
    #[serde(default)]
    panic_at: String,
    #[serde(default)]
    column: Option<String>,
    #[serde(default)]
    lie: bool,
}

/// Passes its input on; can panic, lie about its output, or require a column.
#[derive(Debug)]
struct Probe(TestParams);

impl Stage for Probe {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        assert!(self.0.panic_at != "plan", "planned to panic in plan");
        if let Some(c) = &self.0.column {
            require_column(&inputs[0], c, &[DataType::Float64], Some("column"))?;
        }
        Ok(StagePlan::new(vec![inputs[0].clone()]).warn("planned"))
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        assert!(self.0.panic_at != "run", "planned to panic in run");
        ctx.warn("ran");
        if self.0.lie {
            let schema = Arc::new(arrow::datatypes::Schema::new(vec![field(
                "other",
                DataType::Float64,
                None,
            )]));
            let col = f64_array(vec![1.0]);
            return Ok(vec![Table::from_columns(schema, &[col], 8)?]);
        }
        Ok(vec![inputs[0].clone()])
    }
}

/// A source of `x = 0..n`.
#[derive(Debug)]
struct Source;

impl Stage for Source {
    fn plan(&self, _: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        Ok(StagePlan::new(vec![source_schema()]))
    }
    fn run(&self, _: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let col: ArrayRef = f64_array((0..100).map(f64::from).collect());
        Ok(vec![Table::from_columns(
            source_schema(),
            &[col],
            ctx.batch_rows,
        )?])
    }
}

fn source_schema() -> SchemaRef {
    let s = arrow::datatypes::Schema::new(vec![field("x", DataType::Float64, Some("deg/h"))]);
    crate::schema::with_metadata(&s, crate::schema::SAMPLE_RATE_KEY, "200")
}

fn doc(kind: &str, params: Vec<ParamDoc>, inputs: usize) -> StageDoc {
    StageDoc {
        kind: kind.into(),
        summary: format!("{kind} for tests"),
        params,
        inputs: (0..inputs).map(|_| PortDoc::new("in", "")).collect(),
        optional_inputs: 0,
        outputs: vec![PortDoc::new("main", "")],
        example: String::new(),
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct NoParams {}

fn factories() -> Vec<Box<dyn StageFactory>> {
    let probe = TypedFactory::new(
        doc(
            "probe",
            vec![
                ParamDoc::optional("panic_at", "string", "\"\"", ""),
                ParamDoc::optional("column", "string", "none", ""),
                ParamDoc::optional("lie", "bool", "false", ""),
            ],
            1,
        ),
        |p: TestParams, _: &CreateCtx| {
            assert!(p.panic_at != "create", "planned to panic in create");
            if p.column.as_deref() == Some("") {
                return Err(vec![ParamError::new("column", "must not be empty")]);
            }
            Ok(Box::new(Probe(p)) as Box<dyn Stage>)
        },
    );
    let source = TypedFactory::new(doc("source", vec![], 0), |_: NoParams, _: &CreateCtx| {
        Ok(Box::new(Source) as Box<dyn Stage>)
    });
    vec![Box::new(probe), Box::new(source)]
}

fn plugin() -> Arc<LoadedPlugin> {
    static REG: OnceLock<Registration> = OnceLock::new();
    static PLUGIN: OnceLock<Arc<LoadedPlugin>> = OnceLock::new();
    PLUGIN
        .get_or_init(|| {
            let desc = register(&REG, "test-plugin", "0.0.1", factories);
            // SAFETY: the descriptor lives in a static.
            Arc::new(
                unsafe { LoadedPlugin::from_descriptor(Path::new("in-process"), desc) }.unwrap(),
            )
        })
        .clone()
}

fn registry() -> Registry {
    let mut r = Registry::new();
    register_plugin(&mut r, &plugin()).unwrap();
    r
}

const PIPELINE: &str = "version = 1\n[stages.src]\ntype = \"source\"\n\
    [stages.p]\ntype = \"probe\"\ninputs = [\"src\"]\n";

fn pipeline(params: &str) -> String {
    format!("{PIPELINE}params = {{ {params} }}\n")
}

fn plan(text: &str) -> Result<crate::plan::PlannedPipeline, crate::Diagnostics> {
    let config = parse_pipeline(&SourceFile::new("t.toml", text), &[], UnsetVars::Error).unwrap();
    plan_pipeline(config, &registry(), &CreateCtx::default())
}

fn run(text: &str) -> Result<crate::exec::RunOutput, crate::RunError> {
    let planned = plan(text).unwrap();
    execute(&planned, &[], 16, &NoProgress)
}

#[test]
fn plugin_stages_register_with_their_docs_and_origin() {
    let r = registry();
    assert_eq!(r.origin("probe"), Some("in-process"));
    assert_eq!(r.get("probe").unwrap().doc().summary, "probe for tests");
    assert_eq!(plugin().kinds().collect::<Vec<_>>(), ["probe", "source"]);
    // The same library again is a no-op; a built-in of the same name is a clash.
    let mut again = r.clone();
    register_plugin(&mut again, &plugin()).unwrap();
    let mut clash = Registry::new();
    clash
        .register(TypedFactory::new(
            doc("probe", vec![], 1),
            |_: toml::Table, _: &CreateCtx| Err(vec![]),
        ))
        .unwrap();
    let e = register_plugin(&mut clash, &plugin()).unwrap_err();
    assert!(matches!(e, PluginLoadError::Duplicate { .. }), "{e}");
    assert!(
        e.to_string()
            .contains("`probe`, which is already registered by a built-in stage"),
        "{e}"
    );
    assert!(
        clash.get("source").is_none(),
        "nothing of a clashing plugin is registered"
    );
}

#[test]
fn tables_cross_the_abi_with_units_sample_rate_and_warnings() {
    let out = run(PIPELINE).unwrap();
    let (_, table) = &out.results[0];
    assert_eq!(table.num_rows(), 100);
    assert_eq!(table.batches().len(), 7);
    assert_eq!(table.schema().metadata()["sample_rate_hz"], "200");
    assert_eq!(
        crate::schema::unit_of(table.schema().field(0)),
        Some("deg/h")
    );
    assert_eq!(table.f64_values("x").unwrap()[99], 99.0);
    assert!(
        out.warnings.iter().any(|w| w == "p: planned"),
        "{:?}",
        out.warnings
    );
    assert!(
        out.warnings.iter().any(|w| w == "p: ran"),
        "{:?}",
        out.warnings
    );
}

#[test]
fn pass_through_shares_the_input_buffers() {
    let r = registry();
    let stage = r
        .get("probe")
        .unwrap()
        .create(&crate::StageParams::default(), &CreateCtx::default())
        .unwrap();
    let col: ArrayRef = f64_array((0..1000).map(f64::from).collect());
    let input = Table::from_columns(source_schema(), std::slice::from_ref(&col), 256).unwrap();
    let sinks = crate::stage::CtxSinks::default();
    let protected: Vec<PathBuf> = Vec::new();
    let ctx = ExecCtx::new("p", 256, vec![None], &protected, &sinks);
    let out = stage.run(std::slice::from_ref(&input), &ctx).unwrap();
    for (a, b) in input.batches().iter().zip(out[0].batches()) {
        assert_eq!(
            a.column(0).to_data().buffers()[0].as_ptr(),
            b.column(0).to_data().buffers()[0].as_ptr(),
            "column buffers are shared, not copied"
        );
    }
    assert_eq!(sinks.warnings(), ["p: ran"]);
}

#[test]
fn param_and_plan_errors_keep_their_parameter_location() {
    let text = pipeline("column = \"\"");
    let e = plan(&text).unwrap_err().to_string();
    assert!(
        e.contains("invalid parameter `column` for stage `p` (probe): must not be empty"),
        "{e}"
    );
    assert!(e.contains("t.toml:7:"), "{e}");
    let text = pipeline("column = \"nope\"");
    let e = plan(&text).unwrap_err().to_string();
    assert!(
        e.contains("stage `p` (probe): missing column `nope` (available: x)"),
        "{e}"
    );
    assert!(e.contains("t.toml:7:"), "{e}");
}

#[test]
fn panics_become_errors_naming_plugin_and_stage() {
    for (at, expect) in [
        (
            "create",
            "panicked in `create` of stage type `probe`: planned to panic in create",
        ),
        (
            "plan",
            "panicked in `plan` of stage type `probe`: planned to panic in plan",
        ),
    ] {
        let e = plan(&pipeline(&format!("panic_at = \"{at}\"")))
            .unwrap_err()
            .to_string();
        assert!(e.contains("plugin `test-plugin` 0.0.1 (in-process)"), "{e}");
        assert!(e.contains(expect), "{e}");
    }
    let e = run(&pipeline("panic_at = \"run\""))
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("stage `p` failed: internal error: plugin `test-plugin` 0.0.1"),
        "{e}"
    );
    assert!(
        e.contains("panicked in `run` of stage type `probe`: planned to panic in run"),
        "{e}"
    );
}

#[test]
fn an_output_that_breaks_the_plugins_plan_names_plugin_and_stage() {
    let e = run(&pipeline("lie = true")).unwrap_err().to_string();
    assert!(
        e.contains("plugin `test-plugin` 0.0.1 (in-process), stage type `probe`"),
        "{e}"
    );
    assert!(e.contains("the output breaks the plugin's own plan: output port `main` has columns [other: Float64], planned [x: Float64]"), "{e}");
}
