//! The recursive-least-squares kernel ([`sagnac_stages::kernels::rls`]) on 1e5 seeded updates
//! of 11 states with 2 measurements each (methods.md 3.0's calibration size: the velocity
//! errors East and North against up to 11 instrument parameters), one core, with and without
//! forgetting. The budget is 1 M updates/s; criterion's throughput line gives it (one element
//! = one update of both measurements).
//!
//! `[[bench]] name = "rls", harness = false` (criterion 0.8).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sagnac_stages::kernels::rls::{Rls, RlsScratch};

const UPDATES: usize = 100_000;
const N: usize = 11;
const M: usize = 2;

/// Regressors uniform in (-1, 1) times per-state scales spanning four orders (as sensitivity
/// regressors of ppm, deg/h and arcsec states do), measurements from a fixed truth plus
/// uniform noise: the bench times the arithmetic, whose cost does not depend on the values.
fn updates() -> (Vec<f64>, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let scale: Vec<f64> = (0..N).map(|j| 10f64.powf(-2.0 + 0.4 * j as f64)).collect();
    let truth: Vec<f64> = (0..N).map(|j| 1.0 / scale[j]).collect();
    let mut h = Vec::with_capacity(UPDATES * M * N);
    let mut z = Vec::with_capacity(UPDATES * M);
    for _ in 0..UPDATES {
        for _ in 0..M {
            let row: Vec<f64> = (0..N)
                .map(|j| scale[j] * rng.random_range(-1.0..1.0))
                .collect();
            let clean: f64 = row.iter().zip(&truth).map(|(a, b)| a * b).sum();
            z.push(clean + 1e-3 * rng.random_range(-1.0..1.0));
            h.extend(row);
        }
    }
    (h, z)
}

fn bench(c: &mut Criterion) {
    let (h, z) = updates();
    let r = [1e-6; M];
    let mut group = c.benchmark_group("rls_1e5_updates_11_states_2_measurements");
    group.sample_size(20);
    group.throughput(Throughput::Elements(UPDATES as u64));
    for lambda in [1.0, 0.999] {
        group.bench_function(format!("lambda_{lambda}"), |b| {
            let mut scratch = RlsScratch::new(N, M);
            b.iter(|| {
                let mut rls = Rls::new(&[0.0; N], &[100.0; N], lambda).expect("valid prior");
                for (hk, zk) in h.chunks_exact(M * N).zip(z.chunks_exact(M)) {
                    rls.update(hk, zk, &r, &mut scratch).expect("update");
                }
                std::hint::black_box(rls.x()[0])
            });
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
