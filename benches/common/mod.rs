//! What the recipe benches share: a simulated recording written with just the columns a recipe
//! reads (so reading the whole file is the floor), and a recipe planned against it.

use std::path::Path;

use sagnac_engine::config::{UnsetVars, parse_pipeline};
use sagnac_engine::diagnostic::SourceFile;
use sagnac_engine::plan::{PlannedPipeline, plan_pipeline};
use sagnac_engine::stage::CreateCtx;
use sagnac_stages::io::recording::recording_table;
use sagnac_stages::kernels::simulate::{SimParams, simulate};

/// Reading the file (which holds just the recipe's columns), decoded in parallel.
pub const BARE_READ: &str = r#"version = 1
[stages.read]
type = "read"
params = { path = "${input}" }
"#;

/// Simulates `params` and writes the columns `keep` to Parquet at `path`.
pub fn write_recording(params: &SimParams, keep: &[&str], path: &Path) {
    let (table, _) = recording_table(simulate(params).expect("simulate"), 65_536).expect("table");
    let batch = table.to_batch().expect("batch");
    let keep: Vec<usize> = keep
        .iter()
        .map(|c| batch.schema().index_of(c).expect("column"))
        .collect();
    let batch = batch.project(&keep).expect("project");
    let file = std::fs::File::create(path).expect("create");
    let mut w = parquet::arrow::ArrowWriter::try_new(file, batch.schema(), None).expect("writer");
    w.write(&batch).expect("write");
    w.close().expect("close");
}

/// Plans `text` with `${input}` set to `input`.
pub fn plan(text: &str, input: &Path) -> PlannedPipeline {
    let sets = vec![("input".to_owned(), input.display().to_string())];
    let config = parse_pipeline(
        &SourceFile::new("bench.toml", text.to_owned()),
        &sets,
        UnsetVars::Error,
    )
    .expect("parse");
    plan_pipeline(
        config,
        &sagnac_stages::builtin_registry(),
        &CreateCtx::default(),
    )
    .expect("plan")
}

/// A shipped recipe with its plot stages (after the `# ---- plots` line) left out.
pub fn recipe_without_plots(name: &str) -> String {
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join(name)).expect("recipe");
    let cut = text.find("# ---- plots").unwrap_or(text.len());
    let results = text.find("\n[results]").expect("results table");
    format!("{}{}", &text[..cut], &text[results..])
}
