//! The `strapdown` navigation kernel on 1 M rows (83 min at 200 Hz) of the step-3 motion
//! (inner 60, outer 6 deg/s) on the rotating Earth, per mode and coning/sculling algorithm,
//! one core. The budget is 10 M samples/s; criterion's throughput line gives it.
//!
//! `[[bench]] name = "strapdown", harness = false` (criterion 0.8).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use sagnac_stages::kernels::simulate::geometry::{
    DEG, earth_rate_enu, mat_mul, mat_vec, normal_gravity, rot_x, rot_z, transpose,
};
use sagnac_stages::kernels::strapdown::{Algorithm, NavConfig, NavMode, NavOutput, navigate};

const ROWS: usize = 1_000_000;
const FS: f64 = 200.0;

/// Midpoint increments of `C_b^n = R_x(w2 t) R_z(w1 t)` with Earth rate and gravity: not exact
/// (the bench times the arithmetic, not the accuracy), but with the rates' real sizes.
fn record() -> (Vec<f64>, [Vec<f64>; 3], [Vec<f64>; 3]) {
    let (w1, w2) = (60.0 * DEG, 6.0 * DEG);
    let w_ie = earth_rate_enu(39.98);
    let g = normal_gravity(39.98, 50.0);
    let time: Vec<f64> = (1..=ROWS).map(|k| k as f64 / FS).collect();
    let mut dtheta: [Vec<f64>; 3] = std::array::from_fn(|_| Vec::with_capacity(ROWS));
    let mut dv: [Vec<f64>; 3] = std::array::from_fn(|_| Vec::with_capacity(ROWS));
    for k in 0..ROWS {
        let t = (k as f64 + 0.5) / FS;
        let c_nb = transpose(&mat_mul(&rot_x(w2 * t), &rot_z(w1 * t)));
        let e = mat_vec(&c_nb, w_ie);
        let th = [
            (w2 * (w1 * t).cos() + e[0]) / FS,
            (-w2 * (w1 * t).sin() + e[1]) / FS,
            (w1 + e[2]) / FS,
        ];
        let v = mat_vec(&c_nb, [0.0, 0.0, g / FS]);
        for i in 0..3 {
            dtheta[i].push(th[i]);
            dv[i].push(v[i]);
        }
    }
    (time, dtheta, dv)
}

fn bench(c: &mut Criterion) {
    let (time, dtheta, dv) = record();
    let eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let mut out = NavOutput::default();
    let mut group = c.benchmark_group("strapdown_1M_rows");
    group.sample_size(20);
    group.throughput(Throughput::Elements(ROWS as u64));
    for mode in [NavMode::Static, NavMode::Free] {
        for algorithm in [Algorithm::TwoSample, Algorithm::Higher] {
            let mut cfg = NavConfig::new(1.0 / FS, 39.98, 116.34, 50.0);
            cfg.mode = mode;
            cfg.algorithm = algorithm;
            group.bench_function(format!("{mode:?}_{algorithm:?}"), |b| {
                b.iter(|| {
                    navigate(
                        &cfg,
                        &eye,
                        [&dtheta[0], &dtheta[1], &dtheta[2]],
                        [&dv[0], &dv[1], &dv[2]],
                        &time,
                        200,
                        &mut out,
                    )
                    .expect("navigate")
                });
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
