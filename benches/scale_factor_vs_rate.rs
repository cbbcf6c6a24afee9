//! `pipelines/scale_factor_vs_rate.toml` (plots left out) on the `sf_sweep` preset (12 rates,
//! 5 runs of +-10 revolutions: 6.2 h at 200 Hz, 4.5 M rows) read from Parquet, against merely
//! reading the same columns of the same file through the same engine. The budget is
//! the recipe within 3 times the read.
//!
//! `[[bench]] name = "scale_factor_vs_rate", harness = false` (criterion 0.8).

mod common;

use common::{BARE_READ, plan, recipe_without_plots, write_recording};
use criterion::{Criterion, criterion_group, criterion_main};
use sagnac_engine::exec::{NoProgress, execute};
use sagnac_stages::kernels::simulate::preset;

#[global_allocator]
static ALLOCATOR: sagnac_engine::memory::ReusingAllocator = sagnac_engine::memory::ReusingAllocator;

fn bench(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("tempdir");
    let input = dir.path().join("sf_sweep.parquet");
    let mut params = preset("sf_sweep").expect("preset");
    params.seed = 1;
    params.accelerometers = false;
    write_recording(
        &params,
        &["time", "gyro_x", "gyro_y", "gyro_z", "inner_angle"],
        &input,
    );
    let full = plan(
        &recipe_without_plots("pipelines/scale_factor_vs_rate.toml"),
        &input,
    );
    let bare = plan(BARE_READ, &input);
    let inputs = vec![input.clone()];
    let mut group = c.benchmark_group("scale_factor_vs_rate_6h");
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
