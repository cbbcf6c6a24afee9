//! The cost of the plugin ABI: a pass-through stage on 3.6 M rows x 4 Float64 columns (5 h at
//! 200 Hz, 65 536-row batches = 55 batches), built in versus the same stage loaded from the
//! `sagnac-test-plugin-passthrough` library (export to Arrow C streams, the call, import of the
//! output, and the host's check of the output against the plugin's plan). No buffer is copied
//! either way, so the difference is per-batch and per-call bookkeeping.
//!
//! Measured on the shared 2-core build machine (criterion medians): built in 5.7 us, plugin
//! 634 us, so the ABI costs about 0.63 ms per call here (about 11 us per 4-column batch).
//!
//! `[[bench]] name = "plugin", harness = false` (criterion 0.8). The bench builds the plugin
//! with cargo into its own target directory first.

use std::path::PathBuf;
use std::process::Command;
use std::sync::Arc;

use arrow::array::ArrayRef;
use arrow::datatypes::{DataType, Schema, SchemaRef};
use criterion::{Criterion, criterion_group, criterion_main};
use sagnac_engine::schema::field;
use sagnac_engine::stage::CtxSinks;
use sagnac_engine::table::f64_array;
use sagnac_engine::{
    CreateCtx, ExecCtx, PlanError, Registry, Stage, StageError, StageParams, StagePlan, Table,
};
use std::hint::black_box;

const ROWS: usize = 3_600_000;
const BATCH_ROWS: usize = 65_536;

/// The built-in twin of the plugin's `passthrough`.
#[derive(Debug)]
struct Passthrough;

impl Stage for Passthrough {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        Ok(StagePlan::new(vec![inputs[0].clone()]))
    }
    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        ctx.warn(format!("passed {} rows", inputs[0].num_rows()));
        Ok(vec![inputs[0].clone()])
    }
}

fn table() -> Table {
    let names = ["gyro_x", "gyro_y", "gyro_z", "temperature"];
    let schema = Arc::new(Schema::new(
        names
            .iter()
            .map(|n| field(n, DataType::Float64, Some("deg/h")))
            .collect::<Vec<_>>(),
    ));
    let columns: Vec<ArrayRef> = (0..names.len())
        .map(|c| f64_array((0..ROWS).map(|i| (i * (c + 1)) as f64).collect()))
        .collect();
    Table::from_columns(schema, &columns, BATCH_ROWS).unwrap()
}

/// Builds the pass-through plugin with the bench's profile and target directory.
fn plugin_library() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let profile_dir = exe.parent().unwrap().parent().unwrap().to_path_buf();
    let target = profile_dir.parent().unwrap();
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut cmd = Command::new(cargo);
    cmd.args(["build", "-p", "sagnac-test-plugin-passthrough"])
        .arg("--manifest-path")
        .arg(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml"))
        .env("CARGO_TARGET_DIR", target);
    if profile_dir.file_name().is_some_and(|n| n == "release") {
        cmd.arg("--release");
    }
    assert!(
        cmd.status().unwrap().success(),
        "building the plugin failed"
    );
    profile_dir.join(format!(
        "{}sagnac_test_plugin_passthrough{}",
        std::env::consts::DLL_PREFIX,
        std::env::consts::DLL_SUFFIX
    ))
}

fn bench_plugin(c: &mut Criterion) {
    let input = table();
    let mut registry = Registry::new();
    sagnac_engine::plugin::load_into(&mut registry, &plugin_library()).unwrap();
    let plugin_stage = registry
        .get("passthrough")
        .unwrap()
        .create(&StageParams::default(), &CreateCtx::default())
        .unwrap();
    let builtin: Box<dyn Stage> = Box::new(Passthrough);
    let protected: Vec<PathBuf> = Vec::new();
    let mut group = c.benchmark_group("passthrough_3.6M_rows_x4_f64");
    for (name, stage) in [("built_in", &builtin), ("plugin", &plugin_stage)] {
        group.bench_function(name, |b| {
            b.iter(|| {
                let sinks = CtxSinks::default();
                let ctx = ExecCtx::new("same", BATCH_ROWS, vec![None], &protected, &sinks);
                black_box(stage.run(std::slice::from_ref(&input), &ctx).unwrap())
            });
        });
    }
    group.finish();
}

criterion_group!(benches, bench_plugin);
criterion_main!(benches);
