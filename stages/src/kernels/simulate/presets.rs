//! Named parameter sets: the noise-test recordings and the dual-axis turntable schedules of
//! methods.md section 9 (trajectory table). Every value stays settable afterwards
//! (`sagnac simulate --preset NAME --set key=value`), the schedules included.

use super::trajectory::{Segment, schedule_length_s};
use super::{Mode, RampShape, SimParams};

/// Every preset, in the order the CLI lists them.
pub const PRESETS: &[&str] = &[
    "dithered",
    "dithered_5h",
    "rate_biased",
    "lab_rate_biased",
    "sf_sweep",
    "step1",
    "step3",
    "navigation",
    "alignment",
];

/// Table rates of the scale-factor sweep, deg/s (methods.md 2, suggested sweep).
pub const SF_SWEEP_RATES_DEG_S: [f64; 12] = [
    5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0,
];
/// Whole revolutions per direction of the sweep.
pub const SF_SWEEP_REVOLUTIONS: u32 = 10;
/// Repetitions (runs) per rate of the sweep.
pub const SF_SWEEP_RUNS: u32 = 5;
/// Rest at the start of every record and after every run of the sweep, s.
pub const REST_S: f64 = 5.0;
/// Hold beyond the whole revolutions of each sweep move, s: whatever finds the plateau in the
/// recorded angle trims its ends (a rate window, a settling margin), and the plateau must still
/// hold the whole revolutions after that.
pub const SWEEP_HOLD_MARGIN_S: f64 = 2.0;

/// Preset parameters by name.
pub fn preset(name: &str) -> Option<SimParams> {
    let mut p = SimParams::default();
    match name {
        "dithered" => {
            p.mode = Mode::Dithered;
            p.duration_s = 7200.0;
        }
        "dithered_5h" => {
            p.mode = Mode::Dithered;
            p.duration_s = 18_000.0;
        }
        "rate_biased" => {
            p.mode = Mode::RateBiased;
            p.duration_s = 18_000.0;
            p.inner_rate_deg_s = 60.0;
            // The headline case has no bias instability: methods.md 9's 0.002 deg/h is,
            // in rate-biased mode, larger than the ARW's Allan deviation beyond a minute (Gauss-
            // Markov with 600 s: white noise of 0.0012 deg/sqrt(h), four times N, in the same
            // octaves; flicker: 0.0013 deg/h flat against N's 0.0006 deg/h at 1000 s), so the
            // record then measures the sum, not N. `--set bias_instability_deg_h=[...]` adds it.
            p.bias_instability_deg_h = [0.0; 3];
        }
        "lab_rate_biased" => {
            // Issue 17's recordings from another simulator: 2 h at 200 Hz, 1.6" pulses,
            // ARW 0.001 deg/sqrt(h), a 3 ms delay, 2 s rest, an 8 s uniform spin-up to
            // 60 deg/s from 174 deg (so the first whole revolution after the spin-up begins
            // inside the ramp); the mode's harmonics, ripple and temperature trend.
            p.mode = Mode::RateBiased;
            p.duration_s = 7200.0;
            p.sample_rate_hz = 200.0;
            p.pulse_weight_arcsec = [1.6; 3];
            p.arw_deg_rth = Some([0.001; 3]);
            p.delay_s = 0.003;
            p.rest_s = 2.0;
            p.spin_up_s = Some(8.0);
            p.ramp_shape = RampShape::Uniform;
            p.inner_start_deg = 174.0;
            p.inner_rate_deg_s = 60.0;
            // No bias instability, as in `rate_biased`: 0.002 deg/h would outweigh the ARW's
            // Allan deviation beyond a few minutes (Gauss-Markov, 600 s: white noise of
            // 0.0012 deg/sqrt(h) in the same octaves as N) and the record would measure the
            // sum, not N. `--set bias_instability_deg_h=[...]` adds it.
            p.bias_instability_deg_h = [0.0; 3];
        }
        "sf_sweep" => {
            p = turntable_rate_biased();
            p.inner_schedule = sweep_schedule(
                &SF_SWEEP_RATES_DEG_S,
                SF_SWEEP_REVOLUTIONS,
                SF_SWEEP_RUNS,
                0.0,
            );
            p.duration_s =
                schedule_length_s(p.rest_s, &p.inner_schedule, p.max_accel_deg_s2, 200.0);
        }
        "step1" => {
            // methods.md 3.1: outer locked at -90 deg (z_b North), inner 10 revolutions
            // forward and back, 5 times, at 60 deg/s, reversals without rest.
            p = turntable_rate_biased();
            p.outer_angle_deg = -90.0;
            p.inner_schedule = reversal_cycles(60.0, 10, 5, 0.0);
            p.duration_s =
                schedule_length_s(p.rest_s, &p.inner_schedule, p.max_accel_deg_s2, 200.0);
        }
        "step3" | "navigation" => {
            // methods.md 3.3: inner 60 deg/s and outer 6 deg/s together from beta = 0 for
            // 15 min (navigation, Fig. 7: the same scheme for an hour), then both stop.
            p = turntable_rate_biased();
            let hold = if name == "step3" { 900.0 } else { 3600.0 };
            p.inner_schedule = vec![seg(60.0, hold), seg(0.0, REST_S)];
            p.outer_schedule = vec![seg(6.0, hold), seg(0.0, REST_S)];
            p.duration_s = [&p.inner_schedule, &p.outer_schedule]
                .map(|s| schedule_length_s(p.rest_s, s, p.max_accel_deg_s2, 200.0))
                .into_iter()
                .fold(0.0, f64::max);
        }
        "alignment" => {
            // methods.md 8: outer locked at 0 (z_b Up), inner 20 revolutions forward and back
            // at 60 deg/s for 40 min after the rest.
            p = turntable_rate_biased();
            p.inner_schedule = reversal_cycles(60.0, 20, 10, 0.0);
            p.duration_s = p.rest_s + 2400.0;
        }
        _ => return None,
    }
    Some(p)
}

/// The base of the turntable presets: rate-biased mode at 200 Hz with methods.md 9's mode
/// differences as the b' errors (what the three-step calibration is to find), the lock-in
/// law with its run-to-run scatter and thermal drift (section 2), and the mode's noise,
/// harmonics, ripple and temperature trend. In dithered mode (`--set mode=dithered`) the
/// lock-in and the run scatter switch off by themselves.
fn turntable_rate_biased() -> SimParams {
    SimParams {
        mode: Mode::RateBiased,
        sample_rate_hz: 200.0,
        rest_s: REST_S,
        sf_error_ppm: [9.0, 7.0, 3.5],
        misalignment_arcsec: [3.0, -2.0, 4.0, -3.0, 2.0],
        bprime_bias_deg_h: [0.017, 0.011, 0.020],
        lock_in_deg_s: 0.05,
        sf_run_scatter_ppm: [0.5, 2.5],
        sf_drift_ppm: 0.5,
        ..SimParams::default()
    }
}

fn seg(rate_deg_s: f64, duration_s: f64) -> Segment {
    Segment {
        rate_deg_s,
        duration_s,
    }
}

/// A scale-factor sweep: for every rate, `runs` times: `revolutions` whole revolutions
/// forward, the same backward (with `rest_at_reversal_s` at rest between them, 0 = a
/// reversal without rest), then [`REST_S`] at rest. Each move holds its rate for its whole
/// revolutions plus [`SWEEP_HOLD_MARGIN_S`].
pub fn sweep_schedule(
    rates_deg_s: &[f64],
    revolutions: u32,
    runs: u32,
    rest_at_reversal_s: f64,
) -> Vec<Segment> {
    let mut out = Vec::new();
    for &rate in rates_deg_s {
        let hold = 360.0 * f64::from(revolutions) / rate.abs() + SWEEP_HOLD_MARGIN_S;
        for _ in 0..runs {
            out.push(seg(rate, hold));
            if rest_at_reversal_s > 0.0 {
                out.push(seg(0.0, rest_at_reversal_s));
            }
            out.push(seg(-rate, hold));
            out.push(seg(0.0, REST_S));
        }
    }
    out
}

/// `cycles` times: `revolutions` forward and back at `rate_deg_s` (holds of exactly the whole
/// revolutions), with `rest_at_reversal_s` at each reversal (0 = none); then a stop and
/// [`REST_S`] at rest.
pub fn reversal_cycles(
    rate_deg_s: f64,
    revolutions: u32,
    cycles: u32,
    rest_at_reversal_s: f64,
) -> Vec<Segment> {
    let hold = 360.0 * f64::from(revolutions) / rate_deg_s.abs();
    let mut out = Vec::new();
    for c in 0..cycles {
        for (k, rate) in [rate_deg_s, -rate_deg_s].into_iter().enumerate() {
            out.push(seg(rate, hold));
            let last = c + 1 == cycles && k == 1;
            if rest_at_reversal_s > 0.0 && !last {
                out.push(seg(0.0, rest_at_reversal_s));
            }
        }
    }
    out.push(seg(0.0, REST_S));
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::simulate::simulate;

    #[test]
    fn every_listed_preset_exists_and_validates() {
        for name in PRESETS {
            let mut p = preset(name).unwrap_or_else(|| panic!("{name}"));
            // A few seconds are enough to run every check and build the schedule.
            p.duration_s = p.duration_s.min(12.0);
            simulate(&p).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
        assert!(preset("sf-sweep").is_none());
    }

    #[test]
    fn the_turntable_presets_follow_the_trajectory_table() {
        let sweep = preset("sf_sweep").unwrap();
        // 12 rates x 5 runs x (forward, back, rest).
        assert_eq!(sweep.inner_schedule.len(), 12 * 5 * 3);
        // About 6 h: 2 x 5 x 10 revolutions at each rate plus margins, ramps and rests.
        let moving: f64 = SF_SWEEP_RATES_DEG_S
            .iter()
            .map(|r| 2.0 * 5.0 * 3600.0 / r)
            .sum();
        assert!(
            sweep.duration_s > moving && sweep.duration_s < moving + 1200.0,
            "{} vs {moving}",
            sweep.duration_s
        );
        assert!(
            (sweep.duration_s / 3600.0 - 6.0).abs() < 0.25,
            "{}",
            sweep.duration_s
        );
        let step1 = preset("step1").unwrap();
        assert_eq!(step1.outer_angle_deg, -90.0);
        assert_eq!(step1.inner_schedule.len(), 11);
        assert_eq!(step1.inner_schedule[0], seg(60.0, 60.0));
        assert_eq!(step1.inner_schedule[1], seg(-60.0, 60.0));
        // 5 s rest, 2 s spin-up, 9 reversals of 4 s, 10 holds of 60 s, 2 s stop, 5 s rest.
        assert!((step1.duration_s - (5.0 + 2.0 + 36.0 + 600.0 + 2.0 + 5.0)).abs() < 1e-9);
        let step3 = preset("step3").unwrap();
        assert_eq!(step3.outer_schedule[0], seg(6.0, 900.0));
        assert!((step3.duration_s - (5.0 + 2.0 + 900.0 + 2.0 + 5.0)).abs() < 1e-9);
        let nav = preset("navigation").unwrap();
        assert!((nav.duration_s - (5.0 + 2.0 + 3600.0 + 2.0 + 5.0)).abs() < 1e-9);
        let align = preset("alignment").unwrap();
        assert_eq!(align.outer_angle_deg, 0.0);
        assert_eq!(align.inner_schedule[0], seg(60.0, 120.0));
        assert_eq!(align.duration_s, 2405.0);
        for p in [&sweep, &step1, &step3, &nav, &align] {
            assert_eq!(p.mode, Mode::RateBiased);
            assert_eq!(p.sf_error_ppm, [9.0, 7.0, 3.5]);
            assert_eq!(p.lock_in_deg_s, 0.05);
        }
        // With a rest at each reversal, the rest sits between the two moves of a run.
        let with_rest = sweep_schedule(&[30.0], 2, 1, 3.0);
        assert_eq!(
            with_rest,
            vec![
                seg(30.0, 24.0 + SWEEP_HOLD_MARGIN_S),
                seg(0.0, 3.0),
                seg(-30.0, 24.0 + SWEEP_HOLD_MARGIN_S),
                seg(0.0, REST_S)
            ]
        );
    }
}
