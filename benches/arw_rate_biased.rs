//! The rate-biased ARW recipe (`pipelines/arw_rate_biased.toml`, plots left out) on a 5-hour,
//! 200 Hz simulated recording read from Parquet, against merely reading the same columns of
//! the same file through the same engine. Both run in-process and keep their results in
//! memory; `benches/arw_rate_biased.sh` times the CLI end to end (process start and result
//! files included).
//!
//! `[[bench]] name = "arw_rate_biased", harness = false` (criterion 0.8).

use std::path::Path;

use criterion::{Criterion, criterion_group, criterion_main};
use sagnac_engine::config::{UnsetVars, parse_pipeline};
use sagnac_engine::diagnostic::SourceFile;
use sagnac_engine::exec::{NoProgress, execute};
use sagnac_engine::plan::{PlannedPipeline, plan_pipeline};
use sagnac_engine::stage::CreateCtx;
use sagnac_stages::io::recording::recording_table;
use sagnac_stages::kernels::simulate::{Mode, SimParams, simulate};

/// Large buffers are kept for reuse instead of being mapped afresh each time (see
/// `sagnac_engine::memory`).
#[global_allocator]
static ALLOCATOR: sagnac_engine::memory::ReusingAllocator = sagnac_engine::memory::ReusingAllocator;

fn recording(path: &Path) {
    let params = SimParams {
        seed: 1,
        duration_s: 18_000.0,
        mode: Mode::RateBiased,
        inner_rate_deg_s: 60.0,
        accelerometers: false,
        ..SimParams::default()
    };
    let (table, _) = recording_table(simulate(&params).expect("simulate"), 65_536).expect("table");
    // Only the columns the recipe reads, so that reading the whole file is the floor.
    let batch = table.to_batch().expect("batch");
    let keep: Vec<usize> = ["time", "gyro_x", "gyro_y", "gyro_z", "inner_angle"]
        .iter()
        .map(|c| batch.schema().index_of(c).expect("column"))
        .collect();
    let batch = batch.project(&keep).expect("project");
    let file = std::fs::File::create(path).expect("create");
    let mut w = parquet::arrow::ArrowWriter::try_new(file, batch.schema(), None).expect("writer");
    w.write(&batch).expect("write");
    w.close().expect("close");
}

fn plan(text: &str, input: &Path) -> PlannedPipeline {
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

fn recipe_without_plots() -> String {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/pipelines/arw_rate_biased.toml"
    ))
    .expect("recipe");
    let cut = text.find("# ---- plots").unwrap_or(text.len());
    let results = text.find("\n[results]").expect("results table");
    format!("{}{}", &text[..cut], &text[results..])
}

/// Reading the file (which holds just the recipe's columns), decoded in parallel.
const BARE_READ: &str = r#"version = 1
[stages.read]
type = "read"
params = { path = "${input}" }
"#;

fn bench(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("tempdir");
    let input = dir.path().join("rate_biased_5h.parquet");
    recording(&input);
    let full = plan(&recipe_without_plots(), &input);
    let bare = plan(BARE_READ, &input);
    let inputs = vec![input.clone()];
    let mut group = c.benchmark_group("arw_rate_biased_5h");
    group.sample_size(10);
    group.bench_function("bare_read", |b| {
        b.iter(|| execute(&bare, &inputs, 65_536, &NoProgress).expect("read"));
    });
    group.bench_function("whole_recipe", |b| {
        b.iter(|| execute(&full, &inputs, 65_536, &NoProgress).expect("recipe"));
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
