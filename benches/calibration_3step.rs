//! `pipelines/calibration_3step.toml` on the `step1` (650 s) and `step3` (914 s) presets read
//! from Parquet, with 1 and 3 passes. The budget: 3 passes under 2 s wall on this
//! machine (2 cores).
//!
//! `[[bench]] name = "calibration_3step", harness = false` (criterion 0.8).

// This bench uses only the recording writer of the shared module.
#[allow(dead_code)]
mod common;

use common::write_recording;
use criterion::{Criterion, criterion_group, criterion_main};
use sagnac_engine::config::{UnsetVars, parse_pipeline};
use sagnac_engine::diagnostic::SourceFile;
use sagnac_engine::exec::{NoProgress, execute_into};
use sagnac_engine::plan::{PlannedPipeline, plan_pipeline};
use sagnac_engine::stage::CreateCtx;
use sagnac_stages::kernels::simulate::preset;

#[global_allocator]
static ALLOCATOR: sagnac_engine::memory::ReusingAllocator = sagnac_engine::memory::ReusingAllocator;

const COLUMNS: &[&str] = &[
    "time",
    "gyro_x",
    "gyro_y",
    "gyro_z",
    "acc_x",
    "acc_y",
    "acc_z",
    "inner_angle",
    "outer_angle",
];

fn planned(sets: &[(&str, String)]) -> PlannedPipeline {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/calibration_3step.toml");
    let text = std::fs::read_to_string(&path).expect("recipe");
    let sets: Vec<(String, String)> = sets
        .iter()
        .map(|(k, v)| ((*k).to_owned(), v.clone()))
        .collect();
    let config =
        parse_pipeline(&SourceFile::new(&path, text), &sets, UnsetVars::Error).expect("parse");
    plan_pipeline(
        config,
        &sagnac_stages::builtin_registry(),
        &CreateCtx::default(),
    )
    .expect("plan")
}

fn bench(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("tempdir");
    let (one, three) = (
        dir.path().join("step1.parquet"),
        dir.path().join("step3.parquet"),
    );
    for (name, path) in [("step1", &one), ("step3", &three)] {
        let mut p = preset(name).expect("preset");
        p.seed = 1;
        write_recording(&p, COLUMNS, path);
    }
    let files = [
        ("step1", one.display().to_string()),
        ("step3", three.display().to_string()),
    ];
    let mut group = c.benchmark_group("calibration_3step");
    group.sample_size(10);
    for passes in [1, 3] {
        let mut sets = files.to_vec();
        sets.push(("passes", passes.to_string()));
        let plan = planned(&sets);
        group.bench_function(format!("passes_{passes}"), |b| {
            // The recipe's convergence plots need a result directory.
            b.iter(|| {
                execute_into(&plan, &[], 65_536, Some(dir.path()), &NoProgress).expect("recipe")
            });
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
