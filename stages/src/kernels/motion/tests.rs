//! The motion kernel against an oracle that classifies every row from the exact profile, on
//! synthetic profiles (rest, uniform and jerk-limited ramps, plateaus at several rates, a
//! pause, reversals, rate changes without a stop) with encoder rounding, noise and lost rows,
//! and on the simulator's records.
//!
//! Tolerances (each from the noise, not tuned):
//! * Boundaries: `2 + m` samples for uniform ramps. Moving the change point `m` rows off the
//!   corner puts rows that deviate from the other model by `d_j = a (j dt)^2 / 2` on the
//!   wrong side, which adds `sum d_j^2 ~ (a dt^2 / 2)^2 m^5 / 5` to the squared residuals;
//!   the noise (`sigma^2` = white noise plus rounding `q^2 / 12`) can offset that only by
//!   `2 z sigma sqrt(sum d_j^2)`, so at `z = 3` the shift stays below
//!   `m = (180 sigma^2 / (a dt^2 / 2)^2)^(1/5)` rows. The row at a corner fits both sides
//!   (one sample), and a lost row there moves the first row after it (one more). Jerk-limited
//!   ramps add their jerk time: the boundary lands inside the jerk.
//! * Mean rates: the least-squares slope over `n` rows spanning `T` has the standard error
//!   `sigma sqrt(12 / n) / T` for white noise `sigma` (5 of them allowed), and rounding to
//!   `q` (an error bounded by `q / 2`) moves it by at most `1.5 q / T`.
//! * Ramp end rates: a boundary off by `tol_t` moves the rate there by `a tol_t`.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::kernels::angle::unwrap;
use crate::kernels::simulate::Segment;
use crate::kernels::simulate::{Mode, SimParams, Truth, simulate};

const FS: f64 = 200.0;
const DT: f64 = 1.0 / FS;

/// One piece of a test profile: constant jerk from `t0`.
#[derive(Debug, Clone, Copy)]
struct Piece {
    t0: f64,
    angle0: f64,
    rate0: f64,
    accel0: f64,
    jerk: f64,
}

/// An exact table profile made of pieces of constant jerk.
#[derive(Debug, Clone)]
struct Profile {
    pieces: Vec<Piece>,
    t: f64,
    angle: f64,
    rate: f64,
    /// The longest jerk phase, s (0 for uniform ramps).
    jerk_time: f64,
}

impl Profile {
    fn start(angle: f64, rate: f64) -> Self {
        Self {
            pieces: Vec::new(),
            t: 0.0,
            angle,
            rate,
            jerk_time: 0.0,
        }
    }

    fn push(&mut self, duration: f64, accel0: f64, jerk: f64) {
        self.pieces.push(Piece {
            t0: self.t,
            angle0: self.angle,
            rate0: self.rate,
            accel0,
            jerk,
        });
        let u = duration;
        self.angle += self.rate * u + accel0 * u * u / 2.0 + jerk * u * u * u / 6.0;
        self.rate += accel0 * u + jerk * u * u / 2.0;
        self.t += u;
    }

    fn hold(mut self, duration: f64) -> Self {
        self.push(duration, 0.0, 0.0);
        self
    }

    /// A uniform ramp to `to` at `accel` (> 0).
    fn ramp(mut self, to: f64, accel: f64) -> Self {
        let sign = (to - self.rate).signum();
        let duration = (to - self.rate).abs() / accel;
        self.push(duration, sign * accel, 0.0);
        self.rate = to;
        self
    }

    /// A jerk-limited ramp to `to`: the acceleration rises to `accel` in `jerk_time`, holds,
    /// and falls to zero in `jerk_time`.
    fn s_ramp(mut self, to: f64, accel: f64, jerk_time: f64) -> Self {
        let change = to - self.rate;
        let sign = change.signum();
        let hold = change.abs() / accel - jerk_time;
        assert!(hold >= 0.0, "ramp too short for its jerk");
        self.push(jerk_time, 0.0, sign * accel / jerk_time);
        self.push(hold, sign * accel, 0.0);
        self.push(jerk_time, sign * accel, -sign * accel / jerk_time);
        self.rate = to;
        self.jerk_time = self.jerk_time.max(jerk_time);
        self
    }

    /// Angle, rate and acceleration at `t`.
    fn eval(&self, t: f64) -> (f64, f64, f64) {
        let i = self.pieces.partition_point(|p| p.t0 <= t).saturating_sub(1);
        let p = &self.pieces[i];
        let u = (t - p.t0).max(0.0);
        (
            p.angle0 + p.rate0 * u + p.accel0 * u * u / 2.0 + p.jerk * u * u * u / 6.0,
            p.rate0 + p.accel0 * u + p.jerk * u * u / 2.0,
            p.accel0 + p.jerk * u,
        )
    }

    /// The simulator's nominal inner profile.
    fn of_truth(truth: &Truth) -> Self {
        let pieces = truth
            .inner_profile
            .iter()
            .map(|p| Piece {
                t0: p.t_start_s,
                angle0: p.angle0_deg,
                rate0: p.rate0_deg_s,
                accel0: p.accel_deg_s2,
                jerk: 0.0,
            })
            .collect();
        Self {
            pieces,
            t: 0.0,
            angle: 0.0,
            rate: 0.0,
            jerk_time: 0.0,
        }
    }
}

/// How a test record is measured.
#[derive(Debug, Clone, Copy)]
struct Encoder {
    /// Rounding step, deg (0: none).
    q: f64,
    /// White noise std, deg.
    sigma: f64,
    /// Rows lost per thousand.
    lost_per_mille: u32,
}

/// The profile sampled at `(k + 1) / FS` for `duration` s (the simulator's times), measured
/// by `enc`, with its lost rows left out.
fn record(p: &Profile, duration: f64, enc: Encoder, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let normal = rand_distr::Normal::new(0.0, 1.0).unwrap();
    let rows = (duration * FS).round() as usize;
    let (mut time, mut angle) = (Vec::new(), Vec::new());
    for k in 0..rows {
        let t = (k + 1) as f64 * DT;
        let noise = enc.sigma * rand_distr::Distribution::sample(&normal, &mut rng);
        let lost = rng.random_range(0..1000) < enc.lost_per_mille;
        if lost && k > 0 && k + 1 < rows {
            continue;
        }
        let a = p.eval(t).0 + noise;
        time.push(t);
        angle.push(if enc.q > 0.0 {
            (a / enc.q).round() * enc.q
        } else {
            a
        });
    }
    (time, angle)
}

/// A segment as the oracle sees it.
#[derive(Debug, Clone, PartialEq)]
struct Expected {
    kind: MotionKind,
    start_s: f64,
    start_rate: f64,
    end_rate: f64,
    /// Largest |acceleration| over its rows, deg/s^2.
    accel: f64,
}

/// The segments by definition: each row's class from the exact acceleration and rate at its
/// time less `lag` (the angle's delay): a ramp where the acceleration is not zero (rising or
/// falling), rest where the rate is zero, a plateau otherwise; runs of one class joined, and
/// each ramp named by its first and last rows' rates.
fn oracle(p: &Profile, time: &[f64], lag: f64) -> Vec<Expected> {
    #[derive(PartialEq, Clone, Copy)]
    enum Class {
        Rest,
        Plateau,
        Rising,
        Falling,
    }
    let class = |t: f64| {
        let (_, r, a) = p.eval(t - lag);
        if a > 0.0 {
            Class::Rising
        } else if a < 0.0 {
            Class::Falling
        } else if r == 0.0 {
            Class::Rest
        } else {
            Class::Plateau
        }
    };
    let mut runs: Vec<(Class, usize, usize)> = Vec::new();
    for (k, &t) in time.iter().enumerate() {
        let c = class(t);
        match runs.last_mut() {
            Some(last) if last.0 == c => last.2 = k + 1,
            _ => runs.push((c, k, k + 1)),
        }
    }
    runs.iter()
        .map(|&(c, s, e)| {
            let rate = |k: usize| p.eval(time[k] - lag).1;
            let (r0, r1) = (rate(s), rate(e - 1));
            let accel = (s..e)
                .map(|k| p.eval(time[k] - lag).2.abs())
                .fold(0.0, f64::max);
            let kind = match c {
                Class::Rest => MotionKind::Rest,
                Class::Plateau => MotionKind::Plateau,
                _ if r0 * r1 < 0.0 => MotionKind::Reversal,
                _ if r1.abs() > r0.abs() => MotionKind::Accelerating,
                _ => MotionKind::Decelerating,
            };
            Expected {
                kind,
                start_s: time[s],
                start_rate: r0,
                end_rate: r1,
                accel,
            }
        })
        .collect()
}

/// Checks `motion` against the oracle with the module's tolerances.
fn check(motion: &Motion, expected: &[Expected], enc: Encoder, jerk_time: f64, what: &str) {
    let kinds: Vec<MotionKind> = motion.segments.iter().map(|s| s.kind).collect();
    let want: Vec<MotionKind> = expected.iter().map(|e| e.kind).collect();
    assert_eq!(kinds, want, "{what}: {:#?}", motion.segments);
    let sigma2 = enc.sigma * enc.sigma + enc.q * enc.q / 12.0;
    let boundary_tol = |accel: f64| {
        let curvature = accel * DT * DT / 2.0;
        (2.0 + (180.0 * sigma2 / (curvature * curvature)).powf(0.2)) * DT + jerk_time
    };
    let margin = 4 * motion.noise.half_rows;
    for (i, (s, e)) in motion.segments.iter().zip(expected).enumerate() {
        let tol_t = boundary_tol(if i > 0 {
            e.accel.max(expected[i - 1].accel)
        } else {
            e.accel
        });
        if i > 0 {
            assert!(
                (s.start_s - e.start_s).abs() <= tol_t + 1e-9,
                "{what}: segment {i} starts at {} s, the oracle's at {} s (tolerance {tol_t} s)",
                s.start_s,
                e.start_s
            );
        }
        if s.kind.is_ramp() {
            let tol = e.accel * tol_t + 5.0 * motion.noise.rate_deg_s;
            assert!(
                (s.start_rate_deg_s - e.start_rate).abs() <= tol
                    && (s.end_rate_deg_s - e.end_rate).abs() <= tol,
                "{what}: ramp {i} from {} to {} deg/s, the oracle's {} to {} (tolerance {tol})",
                s.start_rate_deg_s,
                s.end_rate_deg_s,
                e.start_rate,
                e.end_rate
            );
        } else {
            let n = (s.end_row - s.start_row).saturating_sub(margin).max(2) as f64;
            let span = n * DT;
            let tol = 5.0 * enc.sigma * (12.0 / n).sqrt() / span + 1.5 * enc.q / span + 1e-9;
            assert!(
                (s.mean_rate_deg_s - e.start_rate).abs() <= tol,
                "{what}: segment {i} at {} deg/s, the oracle's {} (tolerance {tol})",
                s.mean_rate_deg_s,
                e.start_rate
            );
        }
    }
}

fn profiles() -> Vec<(&'static str, Profile, f64)> {
    vec![
        (
            "rest, uniform spin-up, plateau",
            Profile::start(174.0, 0.0)
                .hold(3.0)
                .ramp(60.0, 30.0)
                .hold(10.0),
            15.0,
        ),
        (
            "jerk-limited ramps up and down",
            Profile::start(10.0, 0.0)
                .hold(2.0)
                .s_ramp(40.0, 20.0, 0.15)
                .hold(5.0)
                .s_ramp(10.0, 20.0, 0.15)
                .hold(5.0),
            15.0,
        ),
        (
            "plateaus at several rates without a stop",
            Profile::start(0.0, 0.0)
                .hold(1.0)
                .ramp(5.0, 10.0)
                .hold(4.0)
                .ramp(20.0, 10.0)
                .hold(4.0)
                .ramp(90.0, 30.0)
                .hold(4.0)
                .ramp(1.0, 30.0)
                .hold(4.0),
            25.0,
        ),
        (
            "pause, reversal after it, reversal through zero",
            Profile::start(300.0, 0.0)
                .hold(1.0)
                .ramp(30.0, 30.0)
                .hold(5.0)
                .ramp(0.0, 30.0)
                .hold(2.0)
                .ramp(-30.0, 30.0)
                .hold(5.0)
                .ramp(45.0, 30.0)
                .hold(5.0),
            22.0,
        ),
        (
            "at speed from the first row",
            Profile::start(0.0, 60.0).hold(12.0),
            12.0,
        ),
    ]
}

fn encoders() -> Vec<Encoder> {
    vec![
        Encoder {
            q: 1e-4,
            sigma: 0.0,
            lost_per_mille: 0,
        },
        Encoder {
            q: 1e-4,
            sigma: 2e-4,
            lost_per_mille: 0,
        },
        Encoder {
            q: 0.0,
            sigma: 3e-4,
            lost_per_mille: 2,
        },
        Encoder {
            q: 1e-4,
            sigma: 5e-5,
            lost_per_mille: 5,
        },
    ]
}

#[test]
fn segments_match_the_oracle_on_synthetic_profiles() {
    for (name, profile, duration) in profiles() {
        for (e, enc) in encoders().into_iter().enumerate() {
            for seed in 0..3 {
                let (time, angle) = record(&profile, duration, enc, 100 * e as u64 + seed);
                let motion = table_motion(&time, &angle, FS);
                let want = oracle(&profile, &time, 0.0);
                let what = format!("{name}, encoder {enc:?}, seed {seed}");
                check(&motion, &want, enc, profile.jerk_time, &what);
            }
        }
    }
}

#[test]
fn reversals_are_counted_through_zero_and_across_a_pause() {
    let (_, profile, duration) = profiles().swap_remove(3);
    let enc = encoders()[1];
    let (time, angle) = record(&profile, duration, enc, 5);
    let motion = table_motion(&time, &angle, FS);
    assert_eq!(motion.reversals, 2, "{:#?}", motion.segments);
    let (_, profile, duration) = profiles().swap_remove(2);
    let (time, angle) = record(&profile, duration, enc, 5);
    assert_eq!(table_motion(&time, &angle, FS).reversals, 0);
}

#[test]
fn noise_floor_is_the_encoder_noise_or_its_rounding() {
    let h = rate_half_rows(FS);
    let span = 2.0 * h as f64 * DT;
    // Gaussian noise on a plateau: the rate noise of a difference over 2h rows,
    // sqrt(2) sigma / span; 12 000 rows give the MAD to a few per cent.
    let plateau = Profile::start(0.0, 20.0).hold(60.0);
    for seed in 0..3 {
        let sigma = 1e-3;
        let enc = Encoder {
            q: 0.0,
            sigma,
            lost_per_mille: 0,
        };
        let (time, angle) = record(&plateau, 60.0, enc, seed);
        let noise = table_motion(&time, &angle, FS).noise;
        let want = 2f64.sqrt() * sigma / span;
        assert!(
            (noise.rate_deg_s / want - 1.0).abs() < 0.05,
            "{} vs {want}",
            noise.rate_deg_s
        );
        assert_eq!(noise.rate_deg_s, noise.mad_rate_deg_s);
        assert!((noise.accel_deg_s2 - 3f64.sqrt() * noise.rate_deg_s / span).abs() < 1e-15);
        assert_eq!(
            noise.rest_threshold_deg_s,
            DETECTION_SIGMAS * noise.rate_deg_s
        );
    }
    // Rounding only, the table mostly still: the MAD is zero, the floor is the rounding's.
    // (The plateau's step, 0.050 062 deg, is no whole number of counts, so single counts
    // show in its second differences.)
    let q = 1e-4;
    let profile = Profile::start(12.0, 0.0)
        .hold(40.0)
        .ramp(10.012_34, 20.0)
        .hold(5.0);
    let enc = Encoder {
        q,
        sigma: 0.0,
        lost_per_mille: 0,
    };
    let (time, angle) = record(&profile, 45.5, enc, 0);
    let noise = table_motion(&time, &angle, FS).noise;
    // (Float dust of the rounded angles only.)
    assert!(noise.mad_rate_deg_s < 1e-9, "{noise:?}");
    assert!((noise.resolution_deg / q - 1.0).abs() < 1e-6, "{noise:?}");
    assert!((noise.rate_deg_s - q / (6f64.sqrt() * span)).abs() < 1e-12);
    // An exactly still table: one rest segment, no resolution seen.
    let time: Vec<f64> = (1..=2000).map(|k| f64::from(k) * DT).collect();
    let still = vec![123.4; time.len()];
    let motion = table_motion(&time, &still, FS);
    assert_eq!(motion.noise.resolution_deg, 0.0);
    assert_eq!(motion.segments.len(), 1);
    assert_eq!(motion.segments[0].kind, MotionKind::Rest);
    assert_eq!(motion.segments[0].mean_rate_deg_s, 0.0);
}

#[test]
fn noise_alone_makes_no_segment_at_any_scale() {
    // Thresholds follow the noise: the same record with 100 times the noise is still one
    // segment, at rest or on a plateau.
    for seed in 0..5 {
        for sigma in [1e-5, 1e-3, 1e-1] {
            for rate in [0.0, 45.0] {
                let profile = Profile::start(0.0, rate).hold(120.0);
                let enc = Encoder {
                    q: 0.0,
                    sigma,
                    lost_per_mille: 1,
                };
                let (time, angle) = record(&profile, 120.0, enc, seed);
                let motion = table_motion(&time, &angle, FS);
                assert_eq!(
                    motion.segments.len(),
                    1,
                    "{sigma} {rate}: {:#?}",
                    motion.segments
                );
                let s = &motion.segments[0];
                let kind = if rate == 0.0 {
                    MotionKind::Rest
                } else {
                    MotionKind::Plateau
                };
                assert_eq!(s.kind, kind);
                // The steadiness of pure noise is the noise floor: the rms of the rate over
                // ~100 independent windows scatters by ~7 %, the floor by ~1 %.
                let rms = s.rate_rms_deg_s.unwrap();
                assert!(
                    (rms / motion.noise.rate_deg_s - 1.0).abs() < 0.3,
                    "{rms} vs {}",
                    motion.noise.rate_deg_s
                );
            }
        }
    }
}

#[test]
fn short_runs_are_absorbed_as_a_row_by_row_merge_does() {
    /// Slow oracle: find the shortest run (first of equals) below `min`, hand it to its
    /// neighbours, merge equal neighbours, repeat.
    fn slow(mut runs: Vec<Run>, min: usize) -> Vec<Run> {
        loop {
            if runs.len() <= 1 {
                return runs;
            }
            let (i, len) = runs
                .iter()
                .enumerate()
                .map(|(i, r)| (i, r.len()))
                .min_by_key(|&(i, l)| (l, i))
                .unwrap();
            if len >= min {
                return runs;
            }
            let r = runs.remove(i);
            if i == 0 {
                runs[0].start = r.start;
            } else if i == runs.len() {
                runs[i - 1].end = r.end;
            } else {
                let mid = r.start + len / 2;
                runs[i - 1].end = mid;
                runs[i].start = mid;
                if runs[i - 1].trend == runs[i].trend {
                    let next = runs.remove(i);
                    runs[i - 1].end = next.end;
                }
            }
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let trends = [Trend::Steady, Trend::Rising, Trend::Falling];
    for _ in 0..300 {
        let count = rng.random_range(1..40);
        let mut runs = Vec::new();
        let mut start = 0;
        let mut last: Option<Trend> = None;
        for _ in 0..count {
            let trend = loop {
                let t = trends[rng.random_range(0..3)];
                if Some(t) != last {
                    break t;
                }
            };
            let len = rng.random_range(1..30);
            runs.push(Run {
                trend,
                start,
                end: start + len,
            });
            start += len;
            last = Some(trend);
        }
        let min = rng.random_range(1..25);
        let got = absorb_short_runs(runs.clone(), min);
        assert_eq!(got, slow(runs, min));
        // The runs still tile the rows, alternate in trend, and are long enough.
        assert_eq!(got[0].start, 0);
        assert_eq!(got.last().unwrap().end, start);
        for w in got.windows(2) {
            assert_eq!(w[0].end, w[1].start);
            assert_ne!(w[0].trend, w[1].trend);
        }
        assert!(got.len() == 1 || got.iter().all(|r| r.len() >= min));
    }
}

#[test]
fn polynomial_fits_are_exact_on_their_own_degree() {
    let time: Vec<f64> = (0..50).map(|k| 7000.0 + f64::from(k) * DT).collect();
    let angle: Vec<f64> = time
        .iter()
        .map(|t| {
            let u = t - 7000.0;
            1e5 + 60.0 * u + 15.0 * u * u
        })
        .collect();
    let p = fit_poly(&time, &angle, 10..40, 2).unwrap();
    for &t in &time[10..40] {
        let u = t - 7000.0;
        assert!((p.rate_at(t) - (60.0 + 30.0 * u)).abs() < 1e-6);
    }
    assert!(residual_ss(&time, &angle, 0..50, 2) < 1e-16);
    assert!(residual_ss(&time, &angle, 0..50, 1) > 1e-6);
    assert!(fit_poly(&time, &angle, 3..5, 2).is_none());
    assert_eq!(residual_ss(&time, &angle, 3..4, 1), f64::INFINITY);
}

/// A simulated record's unwrapped inner angle.
fn simulated(params: &SimParams) -> (Vec<f64>, Vec<f64>, Truth) {
    let rec = simulate(params).unwrap();
    let mut angle = Vec::new();
    unwrap(&rec.time, &rec.inner_angle_deg, 360.0, &mut angle);
    (rec.time, angle, rec.truth)
}

fn quiet(duration_s: f64) -> SimParams {
    SimParams {
        mode: Mode::RateBiased,
        duration_s,
        accelerometers: false,
        rate_ripple: Some(Vec::new()),
        ..SimParams::default()
    }
}

#[test]
fn simulated_spin_up_at_any_start_angle() {
    // The profile (2 s rest, 8 s uniform spin-up to 60 deg/s) and the default one.
    for (start, rest, accel) in [(174.0, 2.0, 7.5), (0.0, 5.0, 30.0), (359.9, 0.0, 30.0)] {
        let params = SimParams {
            inner_start_deg: start,
            rest_s: rest,
            max_accel_deg_s2: accel,
            inner_rate_deg_s: 60.0,
            ..quiet(40.0)
        };
        let (time, angle, truth) = simulated(&params);
        let motion = table_motion(&time, &angle, FS);
        let profile = Profile::of_truth(&truth);
        let want = oracle(&profile, &time, truth.delay_s);
        let enc = Encoder {
            q: truth.encoder_resolution_deg,
            sigma: 0.0,
            lost_per_mille: 0,
        };
        check(
            &motion,
            &want,
            enc,
            0.0,
            &format!("start {start}, rest {rest}"),
        );
    }
}

#[test]
fn simulated_pause_reversal_rate_change_and_lost_rows() {
    let schedule = vec![
        Segment {
            rate_deg_s: 30.0,
            duration_s: 10.0,
        },
        Segment {
            rate_deg_s: 0.0,
            duration_s: 3.0,
        },
        Segment {
            rate_deg_s: -20.0,
            duration_s: 8.0,
        },
        Segment {
            rate_deg_s: 40.0,
            duration_s: 8.0,
        },
        Segment {
            rate_deg_s: 10.0,
            duration_s: 0.0,
        },
    ];
    for seed in 0..2 {
        let params = SimParams {
            seed,
            rest_s: 3.0,
            inner_start_deg: 250.0,
            inner_schedule: schedule.clone(),
            encoder_noise_deg: 2e-4,
            dropped_rows: vec![700, 2601, 2602, 5000, 9000, 9001, 9002],
            drop_rate_per_hour: 360.0,
            ..quiet(50.0)
        };
        let (time, angle, truth) = simulated(&params);
        assert!(truth.dropped_rows.len() >= 7);
        let motion = table_motion(&time, &angle, FS);
        let want = oracle(&Profile::of_truth(&truth), &time, truth.delay_s);
        let enc = Encoder {
            q: truth.encoder_resolution_deg,
            sigma: truth.encoder_noise_deg,
            lost_per_mille: 0,
        };
        check(&motion, &want, enc, 0.0, &format!("schedule, seed {seed}"));
        assert_eq!(motion.reversals, 2);
        let kinds: Vec<&str> = motion.segments.iter().map(|s| s.kind.as_str()).collect();
        assert_eq!(
            kinds,
            [
                "rest",
                "accelerating",
                "plateau",
                "decelerating",
                "rest",
                "accelerating",
                "plateau",
                "reversal",
                "plateau",
                "decelerating",
                "plateau"
            ]
        );
    }
}

#[test]
fn simulated_dithered_rest_is_one_rest_segment() {
    for noise in [0.0, 1e-3] {
        let params = SimParams {
            mode: Mode::Dithered,
            duration_s: 60.0,
            accelerometers: false,
            inner_start_deg: 90.0,
            encoder_noise_deg: noise,
            ..SimParams::default()
        };
        let (time, angle, _) = simulated(&params);
        let motion = table_motion(&time, &angle, FS);
        assert_eq!(motion.segments.len(), 1, "{:#?}", motion.segments);
        assert_eq!(motion.segments[0].kind, MotionKind::Rest);
        assert_eq!(motion.reversals, 0);
    }
}

#[test]
fn a_rate_step_within_a_sample_is_no_ramp() {
    // A ramp of a few ms (0.05 deg/s at 30 deg/s^2, 2 deg/s at 1000 deg/s^2) is a kink at
    // 200 Hz: the tangents meet at it, and the angle there, interpolated between two rows, is
    // on them to within `step dt / 4` plus its noise. The ramp found, `8 (angle - line) /
    // step` long, spans at most `2 dt + 24 sigma / step` at 3 sigma (a row more, rounded to
    // rows), or nothing.
    for (step, accel) in [(0.05, 30.0), (2.0, 1000.0)] {
        let profile = Profile::start(33.0, 0.0)
            .hold(5.002)
            .ramp(step, accel)
            .hold(30.0);
        for enc in encoders() {
            let (time, angle) = record(&profile, 35.0, enc, 11);
            let motion = table_motion(&time, &angle, FS);
            let segs = &motion.segments;
            let kinds: Vec<&str> = segs.iter().map(|s| s.kind.as_str()).collect();
            let sigma = (enc.sigma * enc.sigma + enc.q * enc.q / 12.0).sqrt();
            let longest = 2.0 * DT + 24.0 * sigma / step + DT;
            match kinds.as_slice() {
                ["rest", "plateau"] => {}
                ["rest", "accelerating", "plateau"] => {
                    assert!(segs[1].duration_s() <= longest, "{enc:?}: {segs:#?}");
                }
                _ => panic!("{step} deg/s, {enc:?}: {segs:#?}"),
            }
            // Its middle is the step, at 5.002 s (a lost row there moves a boundary by one).
            let plateau = segs.last().unwrap();
            let middle = 0.5 * (segs[1].start_s + plateau.start_s);
            assert!(
                (middle - 5.002).abs() <= 0.5 * longest + DT,
                "{step} deg/s, {enc:?}: {segs:#?}"
            );
            let tol = 5.0 * sigma * (12.0 / 5800.0f64).sqrt() / 29.0 + 1.5 * enc.q / 29.0;
            assert!((plateau.mean_rate_deg_s - step).abs() <= tol);
        }
    }
}
