//! What the three-step tests share: the paper's errors, records with them, and least squares
//! on a step stage's output.

use nalgebra::{DMatrix, DVector};

use crate::io::recording::recording_table;
use crate::kernels::simulate::{SimParams, simulate};
use crate::signal::test_stage::run_stage;
use sagnac_engine::Table;

/// The paper's mode differences (methods.md 9) as b' errors.
pub const ERRORS: [(&str, f64); 11] = [
    ("dK_x", 9.0),
    ("dK_y", 7.0),
    ("dK_z", 3.5),
    ("gamma_xz", 3.0),
    ("gamma_yx", -2.0),
    ("gamma_yz", 4.0),
    ("gamma_zx", -3.0),
    ("gamma_zy", 2.0),
    ("eps_x", 0.017),
    ("eps_y", 0.011),
    ("eps_z", 0.020),
];

/// `p` with [`ERRORS`] as its b' errors (they are in the simulator's order: dK, gamma, eps).
pub fn with_errors(mut p: SimParams) -> SimParams {
    let e = |i: usize| ERRORS[i].1;
    p.sf_error_ppm = [e(0), e(1), e(2)];
    p.misalignment_arcsec = [e(3), e(4), e(5), e(6), e(7)];
    p.bprime_bias_deg_h = [e(8), e(9), e(10)];
    p
}

/// Least squares on the stage's output for `names`: the estimate per name.
pub fn least_squares(out: &Table, axes: &[&str], names: &[&str]) -> Vec<f64> {
    let col = |c: &str| out.f64_values(c).unwrap();
    let rows = out.num_rows();
    let na = axes.len();
    let mut h = DMatrix::<f64>::zeros(na * rows, names.len());
    let mut z = DVector::<f64>::zeros(na * rows);
    for (a, axis) in axes.iter().enumerate() {
        let v = col(axis);
        for r in 0..rows {
            z[na * r + a] = v[r];
        }
        for (j, n) in names.iter().enumerate() {
            let hj = col(&format!("{axis}.{n}"));
            for r in 0..rows {
                h[(na * r + a, j)] = hj[r];
            }
        }
    }
    let x = h.clone().svd(true, true).solve(&z, 1e-12).unwrap();
    x.iter().copied().collect()
}

pub fn truth(name: &str) -> f64 {
    ERRORS
        .iter()
        .find(|(n, _)| *n == name)
        .map_or(0.0, |(_, v)| *v)
}

pub fn truths(names: &[&str]) -> Vec<(&'static str, f64)> {
    ERRORS
        .iter()
        .copied()
        .filter(|(n, _)| names.contains(n))
        .collect()
}

/// The record through `scale` (rad/s), optionally `sync` (both angles delay-compensated:
/// `table_angle`, `outer_table_angle`), and `compensate` with the inline residual calibration
/// `residual`.
pub fn prepared(p: &SimParams, sync: bool, residual: &[(&str, f64)]) -> Table {
    let (t, _) = recording_table(simulate(p).unwrap(), 8192).unwrap();
    let (mut out, _) = run_stage(
        &crate::signal::scale::factory(),
        "columns = [\"gyro_x\", \"gyro_y\", \"gyro_z\"]\nto = \"rad/s\"",
        &[t],
    )
    .unwrap();
    let mut table = out.remove(0);
    if sync {
        let (mut out, _) = run_stage(
            &crate::signal::sync::factory(),
            "outer_output = \"outer_table_angle\"",
            &[table],
        )
        .unwrap();
        table = out.remove(0);
    }
    let params = if residual.is_empty() {
        String::new()
    } else {
        let items: Vec<String> = residual
            .iter()
            .map(|(n, v)| format!("{n} = {v:e}"))
            .collect();
        format!("residual = {{ {} }}", items.join(", "))
    };
    let (mut out, _) =
        run_stage(&crate::turntable::compensate::factory(), &params, &[table]).unwrap();
    out.remove(0)
}
