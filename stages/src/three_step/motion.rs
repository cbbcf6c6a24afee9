//! What the step stages check of the table's motion: the angles read and unwrapped, how far
//! each axis turns, and the thresholds that tell one step's schedule from another's.

use std::f64::consts::TAU;

use sagnac_engine::{StageError, Table};

use crate::kernels::angle::unwrap_in_place;

/// The outer axis counts as locked while it moves by less than this, deg: a locked table holds
/// its angle to the encoder's resolution (1e-4 deg), and a degree of outer motion is no longer
/// step 1's motion: it moves `z_b` by 3600 times the arcsec tilts step 1 calibrates.
pub const LOCKED_DEG: f64 = 1.0;
/// Step 3's outer axis must turn by at least this, deg: `S_xy`'s signal grows as the square of
/// the outer turn, and a quarter turn is where its velocity error passes the others'; in the
/// rate domain the x and y rates from the outer motion change sign with `cos theta` only if
/// `theta` turns, and the outer motion must make `omega_x` large for the regression to be
/// conditioned.
pub const OUTER_TURN_DEG: f64 = 90.0;
/// The inner axis must turn by at least one revolution for every step, deg.
pub const INNER_TURN_DEG: f64 = 360.0;

/// The angle column `name` in rad (`to_rad` per unit), unwrapped; a non-finite value is an
/// error naming its row.
pub fn unwrapped_angle(
    input: &Table,
    name: &str,
    to_rad: f64,
    time: &[f64],
) -> Result<Vec<f64>, StageError> {
    let mut a: Vec<f64> = input.f64_values(name)?.iter().map(|x| x * to_rad).collect();
    if let Some(k) = a.iter().position(|x| !x.is_finite()) {
        return Err(StageError::data(format!(
            "`{name}` is not finite at row {k}"
        )));
    }
    unwrap_in_place(time, &mut a, TAU);
    Ok(a)
}

/// The total turn of an unwrapped angle (rad) over the record, deg: its range.
pub fn turn_deg(angle: &[f64]) -> f64 {
    let (lo, hi) = angle
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), x| {
            (l.min(*x), h.max(*x))
        });
    (hi - lo).to_degrees()
}

/// The time the angle (rad) first leaves its start by more than [`LOCKED_DEG`].
pub fn first_departure(angle: &[f64], time: &[f64]) -> Option<f64> {
    angle
        .iter()
        .position(|x| (x - angle[0]).abs().to_degrees() > LOCKED_DEG)
        .map(|k| time[k])
}
