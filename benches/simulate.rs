//! The simulator on the two recordings the studies use most: 5 h at 200 Hz (3.6 M rows, three
//! gyros, pulses, turntable angles, accelerometers), rate-biased at 60 deg/s (9 harmonics,
//! ripple, temperature trend) and dithered at rest. Studies simulate hundreds of these, so the
//! simulator's time is part of every study's.
//!
//! `[[bench]] name = "simulate", harness = false` (criterion 0.8).

use criterion::{Criterion, criterion_group, criterion_main};
use sagnac_stages::kernels::simulate::{Mode, SimParams, simulate};
use std::hint::black_box;

fn bench_simulate(c: &mut Criterion) {
    let rate_biased = SimParams {
        duration_s: 5.0 * 3600.0,
        mode: Mode::RateBiased,
        inner_rate_deg_s: 60.0,
        ..SimParams::default()
    };
    let dithered = SimParams {
        duration_s: 5.0 * 3600.0,
        ..SimParams::default()
    };
    let mut group = c.benchmark_group("simulate");
    group.sample_size(10);
    group.bench_function("rate_biased_5h_200hz", |b| {
        b.iter(|| black_box(simulate(black_box(&rate_biased)).expect("simulates")));
    });
    group.bench_function("dithered_5h_200hz", |b| {
        b.iter(|| black_box(simulate(black_box(&dithered)).expect("simulates")));
    });
    group.finish();
}

criterion_group!(benches, bench_simulate);
criterion_main!(benches);
