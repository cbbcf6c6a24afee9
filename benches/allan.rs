//! Overlapping Allan deviation kernel: 3 channels x 3.6 M samples (5 h at
//! 200 Hz) of seeded white noise on a large mean rate (60 deg/s in deg/h),
//! `phase_from_rate` + `oadev_at` over the octave tau grid (20 taus).
//!
//! `[[bench]] name = "allan", harness = false` (criterion 0.8).

use criterion::{Criterion, criterion_group, criterion_main};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sagnac_stages::kernels::allan::{TauGrid, averaging_factors, oadev_at, phase_from_rate};
use std::hint::black_box;

const SAMPLES: usize = 3_600_000;
const CHANNELS: usize = 3;
const TAU0: f64 = 0.005;
const MEAN_RATE: f64 = 216_000.0; // 60 deg/s in deg/h

fn channels() -> Vec<Vec<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(0x5A6_AAC);
    (0..CHANNELS)
        .map(|_| {
            (0..SAMPLES)
                .map(|_| MEAN_RATE + (rng.random::<f64>() - 0.5))
                .collect()
        })
        .collect()
}

fn bench_allan(c: &mut Criterion) {
    let rates = channels();
    let ms = averaging_factors(&TauGrid::Octave, SAMPLES + 1, TAU0).expect("octave grid");
    let mut phase = Vec::with_capacity(SAMPLES + 1);
    let mut group = c.benchmark_group("allan");
    group.sample_size(20);
    group.bench_function("one_channel_3.6M_octave", |b| {
        b.iter(|| {
            phase_from_rate(black_box(&rates[0]), TAU0, &mut phase);
            black_box(oadev_at(&phase, &ms, TAU0))
        });
    });
    group.bench_function("three_channels_3.6M_octave", |b| {
        b.iter(|| {
            for rate in &rates {
                phase_from_rate(black_box(rate), TAU0, &mut phase);
                black_box(oadev_at(&phase, &ms, TAU0));
            }
        });
    });
    group.finish();
}

criterion_group!(benches, bench_allan);
criterion_main!(benches);
