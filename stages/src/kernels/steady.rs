//! Which whole revolutions were turned at the table's steady rate.
//!
//! Every tilted gyro carries the table-rate part of its input (124 713 deg/h at 60 deg/s for
//! the ideal triad), so a revolution whose mean rate is off the plateau's by a fraction `f`
//! shifts its block mean by `f` times that: 1 % is ten thousand times the quantisation floor of
//! a block (methods.md 12.10). A revolution that overlaps a spin-up by one sample is already
//! about 1e-6 slow, so steadiness is judged against what the record itself shows of its rate
//! scatter, not against a fixed percentage.
//!
//! The test: over a whole revolution (one crossing of the table's zero to the next) the gyro
//! integrates exactly one turn whatever the rate did inside it, and a periodic rate ripple
//! averages out, so the revolution's period is what a steadiness test needs. Consecutive
//! periods of a plateau differ only by the crossing-time errors (encoder noise and resolution,
//! real jitter of the table) and the table's rate instability. Their robust scatter is measured
//! on the record's own consecutive revolutions (1.4826 MAD of the relative period differences,
//! which stands up to as many ramp revolutions as plateau ones), and a revolution is steady when
//! its period is within `sigmas` of those standard deviations of its stretch's median period.
//! The relative period difference of two revolutions has variance `2 s^2` for independent rate
//! changes per revolution and `6 e^2` for white crossing-time errors `e` (whose period error is
//! `sqrt(2) e`); taking the per-revolution scatter as `MAD / sqrt(2)` is the larger (safer) of
//! the two readings. With 5 sigmas a Gaussian plateau loses a revolution with probability 6e-7,
//! one in a thousand 5-hour records.
//!
//! A floor keeps a perfectly clean record (no encoder noise, scatter near rounding) from
//! dropping revolutions over digits no figure can see: a period error `f` moves the angle
//! integrated over the revolution by `f` x 360 deg, and below a hundredth of the counter's
//! pulse it is invisible.

use super::revolution::Revolution;
use super::spectrum::median;

/// One maximal run of adjacent revolutions (each starting where the last ended, same
/// direction) at one steady rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stretch {
    /// Indices into the revolution list, `first..end`.
    pub first: usize,
    pub end: usize,
    /// Median period of its revolutions, s.
    pub period: f64,
    /// `+1` or `-1`.
    pub direction: i8,
}

/// The verdict on a list of revolutions.
#[derive(Debug, Clone, PartialEq)]
pub struct SteadyCut {
    /// Per revolution: turned at its stretch's steady rate.
    pub steady: Vec<bool>,
    /// Steady stretches (only those with at least `min_revolutions` steady revolutions).
    pub stretches: Vec<Stretch>,
    /// Per revolution: index of its stretch in `stretches`, if it is steady.
    pub stretch_of: Vec<Option<usize>>,
    /// Robust relative scatter of one revolution's period (NaN with fewer than two adjacent
    /// revolutions).
    pub scatter: f64,
    /// The relative tolerance applied.
    pub tolerance: f64,
}

/// How steadiness is judged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SteadyOptions {
    /// A revolution is steady within this many robust standard deviations of the period.
    pub sigmas: f64,
    /// Smallest relative tolerance (see the module docs), dimensionless.
    pub floor: f64,
    /// A fixed relative tolerance instead of the measured one.
    pub fixed: Option<f64>,
    /// A steady stretch needs this many revolutions; shorter runs (a ramp turns each
    /// revolution at a new rate) are not steady.
    pub min_revolutions: usize,
}

impl SteadyOptions {
    /// The floor for a counter of `pulse_arcsec`: a hundredth of a pulse over one turn.
    pub fn floor_for_pulse(pulse_arcsec: f64) -> f64 {
        0.01 * pulse_arcsec / (360.0 * 3600.0)
    }

    /// The floor for an encoder that rounds to `step_deg`: its rounding moves each zero
    /// crossing by up to a step over the rate, so a period can read up to two steps of angle
    /// off, `2 q / 360 deg`, on a table that turned at one rate. A table whose jitter is far
    /// below the step repeats its periods exactly until the jitter tips one sample over a
    /// step; without this floor those turns would be judged unsteady.
    pub fn floor_for_encoder(step_deg: f64) -> f64 {
        2.0 * step_deg / 360.0
    }
}

fn adjacent(a: &Revolution, b: &Revolution) -> bool {
    a.end_row == b.start_row && a.direction == b.direction
}

/// Relative differences of consecutive adjacent periods.
fn period_differences(revs: &[Revolution]) -> Vec<f64> {
    revs.windows(2)
        .filter(|w| adjacent(&w[0], &w[1]))
        .map(|w| w[1].duration() / w[0].duration() - 1.0)
        .collect()
}

/// Robust per-revolution relative scatter of the period: 1.4826 MAD of the consecutive
/// differences over sqrt(2).
pub fn period_scatter(revs: &[Revolution]) -> f64 {
    let mut d = period_differences(revs);
    if d.is_empty() {
        return f64::NAN;
    }
    let centre = median(&mut d.clone());
    for x in &mut d {
        *x = (*x - centre).abs();
    }
    1.4826 * median(&mut d) / std::f64::consts::SQRT_2
}

/// Judges every revolution (see the module docs).
pub fn steady_revolutions(revs: &[Revolution], options: &SteadyOptions) -> SteadyCut {
    let n = revs.len();
    let scatter = period_scatter(revs);
    let tolerance = options.fixed.unwrap_or_else(|| {
        let measured = if scatter.is_finite() {
            options.sigmas * scatter
        } else {
            0.0
        };
        measured.max(options.floor)
    });
    // Candidate stretches: runs of adjacent revolutions whose consecutive periods agree within
    // the tolerance of a difference (two periods' scatter).
    let pair_tolerance = tolerance * std::f64::consts::SQRT_2;
    let mut runs: Vec<(usize, usize)> = Vec::new();
    let mut start = 0;
    for i in 1..=n {
        let joins = i < n
            && adjacent(&revs[i - 1], &revs[i])
            && (revs[i].duration() / revs[i - 1].duration() - 1.0).abs() <= pair_tolerance;
        if !joins {
            runs.push((start, i));
            start = i;
        }
    }
    let mut steady = vec![false; n];
    let mut stretch_of = vec![None; n];
    let mut stretches = Vec::new();
    for (first, end) in runs {
        if end - first < options.min_revolutions.max(1) {
            continue;
        }
        let mut periods: Vec<f64> = revs[first..end].iter().map(Revolution::duration).collect();
        let period = median(&mut periods);
        let ok: Vec<bool> = revs[first..end]
            .iter()
            .map(|r| (r.duration() / period - 1.0).abs() <= tolerance)
            .collect();
        if ok.iter().filter(|&&b| b).count() < options.min_revolutions.max(1) {
            continue;
        }
        let index = stretches.len();
        for (i, good) in ok.into_iter().enumerate() {
            if good {
                steady[first + i] = true;
                stretch_of[first + i] = Some(index);
            }
        }
        stretches.push(Stretch {
            first,
            end,
            period,
            direction: revs[first].direction,
        });
    }
    SteadyCut {
        steady,
        stretches,
        stretch_of,
        scatter,
        tolerance,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::TAU;

    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    /// Revolutions of a table following `rate(t)` (rad/s), found the slow obvious way: the
    /// angle integrated on a fine grid, crossing times of multiples of 2 pi by bisection.
    fn revolutions_of(
        rate: impl Fn(f64) -> f64,
        theta0: f64,
        t_end: f64,
        dt: f64,
    ) -> Vec<Revolution> {
        let steps = (t_end / dt) as usize;
        let mut theta = vec![theta0];
        for k in 0..steps {
            let t = k as f64 * dt;
            // Simpson's rule over the step.
            let inc = dt / 6.0 * (rate(t) + 4.0 * rate(t + dt / 2.0) + rate(t + dt));
            theta.push(theta[k] + inc);
        }
        let mut crossings = Vec::new();
        for k in 1..theta.len() {
            let (a, b) = (theta[k - 1] / TAU, theta[k] / TAU);
            if b.floor() > a.floor() {
                let f = (b.floor() - a) / (b - a);
                crossings.push(((k - 1) as f64 + f) * dt);
            }
        }
        crossings
            .windows(2)
            .enumerate()
            .map(|(i, w)| Revolution {
                start_row: i * 1000,
                end_row: (i + 1) * 1000,
                direction: 1,
                start_time: w[0],
                end_time: w[1],
            })
            .collect()
    }

    fn options() -> SteadyOptions {
        SteadyOptions {
            sigmas: 5.0,
            floor: SteadyOptions::floor_for_pulse(1.0),
            fixed: None,
            min_revolutions: 3,
        }
    }

    /// Adds white crossing-time noise of `sigma` s (each crossing shared by two revolutions).
    fn jitter(revs: &mut [Revolution], sigma: f64, seed: u64) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let normal = Normal::new(0.0, sigma).unwrap();
        let mut e_prev = normal.sample(&mut rng);
        for r in revs {
            let e = normal.sample(&mut rng);
            r.start_time += e_prev;
            r.end_time += e;
            e_prev = e;
        }
    }

    #[test]
    fn a_revolution_overlapping_the_spin_up_is_not_steady_for_any_start_angle() {
        // 2 s rest, 8 s uniform spin-up to 60 deg/s, then the plateau; the first crossing
        // depends on the start angle, simulated here as a shifted zero.
        let w = 60f64.to_radians();
        for start_deg in [0.0, 90.0, 174.0, 200.0, 359.0] {
            let offset = f64::to_radians(start_deg);
            let rate = |t: f64| {
                if t < 2.0 {
                    0.0
                } else if t < 10.0 {
                    w * (t - 2.0) / 8.0
                } else {
                    w
                }
            };
            let mut revs = revolutions_of(rate, offset, 200.0, 1e-3);
            jitter(&mut revs, 5e-7, 1);
            let cut = steady_revolutions(&revs, &options());
            for (r, ok) in revs.iter().zip(&cut.steady) {
                // Overlapping the ramp by 50 ms makes the period ~3e-5 long, far beyond the
                // tolerance (~7e-7 for this noise); within a few ms it is inside it.
                if r.start_time < 9.95 {
                    assert!(
                        !ok,
                        "start {start_deg}: ramp revolution at {}",
                        r.start_time
                    );
                } else if r.start_time >= 10.0 {
                    assert!(
                        ok,
                        "start {start_deg}: plateau revolution at {}",
                        r.start_time
                    );
                }
            }
            assert_eq!(cut.stretches.len(), 1);
        }
    }

    #[test]
    fn the_tolerance_follows_the_measured_scatter() {
        let w = 60f64.to_radians();
        let mut revs = revolutions_of(|_| w, 0.0, 6000.0, 1e-2);
        let sigma_t = 2e-6;
        jitter(&mut revs, sigma_t, 7);
        let cut = steady_revolutions(&revs, &options());
        // White crossing errors: relative period scatter sqrt(2) sigma_t / P; the estimator
        // reads MAD/sqrt(2) of differences with sd sqrt(6) sigma_t / P, i.e. sqrt(3) sigma_t / P.
        let expected = 3f64.sqrt() * sigma_t / 6.0;
        // ~1000 differences: the MAD's relative standard error is about 1.1/sqrt(1000) = 4 %;
        // neighbouring differences are correlated, so allow 5 standard errors of 6 %.
        assert!(
            (cut.scatter / expected - 1.0).abs() < 0.3,
            "{} vs {expected}",
            cut.scatter
        );
        assert!(
            cut.steady.iter().all(|&s| s),
            "a plateau revolution was dropped"
        );
    }

    #[test]
    fn plateau_changes_pauses_and_reversals_give_separate_stretches() {
        let w = 60f64.to_radians();
        // 60 deg/s for 120 s, ramp in 2 s to 30 deg/s for 120 s.
        let rate = |t: f64| {
            if t < 120.0 {
                w
            } else if t < 122.0 {
                w * (1.0 - 0.5 * (t - 120.0) / 2.0)
            } else {
                w / 2.0
            }
        };
        let mut revs = revolutions_of(rate, 0.0, 242.0, 1e-3);
        jitter(&mut revs, 1e-6, 3);
        // A reversal: the second half mirrored (new direction, not adjacent).
        let half = revs.len();
        let mut back: Vec<Revolution> = revs
            .iter()
            .map(|r| Revolution {
                start_row: r.start_row + 10_000_000,
                end_row: r.end_row + 10_000_000,
                direction: -1,
                start_time: r.start_time + 300.0,
                end_time: r.end_time + 300.0,
            })
            .collect();
        revs.append(&mut back);
        let cut = steady_revolutions(&revs, &options());
        assert_eq!(cut.stretches.len(), 4, "{:?}", cut.stretches);
        let rates: Vec<f64> = cut
            .stretches
            .iter()
            .map(|s| f64::from(s.direction) * 360.0 / s.period)
            .collect();
        for (got, want) in rates.iter().zip([60.0, 30.0, -60.0, -30.0]) {
            assert!((got - want).abs() < 1e-4, "{rates:?}");
        }
        for (i, r) in revs.iter().enumerate() {
            let t = r.start_time.rem_euclid(300.0);
            // Overlapping the 2 s ramp by 50 ms or more (a period error of 1e-4 or more).
            let crosses_ramp = t < 121.95 && r.end_time.rem_euclid(300.0) > 120.05;
            if crosses_ramp {
                assert!(!cut.steady[i], "revolution {i} at {t} s spans the ramp");
            }
        }
        assert!(cut.steady[..half].iter().filter(|&&s| s).count() > 25);
    }

    #[test]
    fn a_clean_record_is_judged_against_the_floor() {
        let w = 60f64.to_radians();
        let revs = revolutions_of(|_| w, 0.0, 600.0, 1e-3);
        let cut = steady_revolutions(&revs, &options());
        assert_eq!(cut.tolerance, options().floor);
        assert!(cut.steady.iter().all(|&s| s));
    }

    #[test]
    fn too_few_revolutions_make_no_stretch() {
        let w = 60f64.to_radians();
        let revs = revolutions_of(|_| w, 0.0, 14.0, 1e-3);
        assert_eq!(revs.len(), 1);
        let cut = steady_revolutions(&revs, &options());
        assert!(cut.stretches.is_empty());
        assert!(cut.scatter.is_nan());
    }
}
