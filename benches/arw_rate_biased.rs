//! The rate-biased ARW recipe (`pipelines/arw_rate_biased.toml`, plots left out) on a 5-hour,
//! 200 Hz simulated recording read from Parquet, against merely reading the same columns of
//! the same file through the same engine. Both run in-process and keep their results in
//! memory; `benches/arw_rate_biased.sh` times the CLI end to end (process start and result
//! files included).
//!
//! `[[bench]] name = "arw_rate_biased", harness = false` (criterion 0.8).

mod common;

use std::path::Path;

use common::{BARE_READ, plan, recipe_without_plots, write_recording};
use criterion::{Criterion, criterion_group, criterion_main};
use sagnac_engine::exec::{NoProgress, execute};
use sagnac_stages::kernels::simulate::{Mode, SimParams};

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
    write_recording(
        &params,
        &["time", "gyro_x", "gyro_y", "gyro_z", "inner_angle"],
        path,
    );
}

fn bench(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("tempdir");
    let input = dir.path().join("rate_biased_5h.parquet");
    recording(&input);
    let full = plan(
        &recipe_without_plots("pipelines/arw_rate_biased.toml"),
        &input,
    );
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
