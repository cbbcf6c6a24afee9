//! `allan_fit` on synthetic pulse-counter records with known truth: fit quality on data that
//! follow the model, the held quantisation tested against turntable jitter, and the part of N
//! that lost samples add (with `gaps`).
//!
//! The generator is this file's own (no simulator features): the angle at the row edges is a
//! constant rate, an angle random walk and a first-order Gauss-Markov jitter (real motion,
//! so the counter sees it), quantised by a carried counter `floor(phi + angle / w)` and
//! differenced to pulses per row. Summed over a 1-s block the pulses telescope to the counter
//! difference across the block, so a record at `fs = 1` Hz is the 1-s block means of the same
//! record at 200 Hz exactly in distribution (the jitter's 20 ms correlation leaves
//! `exp(-50)` between block edges); the long Monte Carlo runs use that, the lost-sample
//! tests (which need the rows) run at 200 Hz through `scale` and `average`.

use std::collections::HashMap;
use std::sync::Arc;

use arrow::array::{Array, Int64Array, StringArray};
use arrow::datatypes::{DataType, Schema};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use sagnac_engine::Table;
use sagnac_engine::schema::{SAMPLE_RATE_KEY, field};
use sagnac_engine::table::f64_array;

use crate::kernels::allan_fit::{FitOptions, SpectralCache, fit_allan_cached};
use crate::kernels::quantisation_check::counter_allowance;
use crate::noise::allan_fit::QUANTUM_KEY_PREFIX;
use crate::signal::test_stage::{f64_bits, run_stage};

/// A synthetic counter record.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Counter {
    pub seed: u64,
    pub duration_s: f64,
    pub fs: f64,
    /// Constant angle rate, arcsec/s (= deg/h).
    pub rate_arcsec_s: f64,
    /// A sinusoidal rate of this amplitude (arcsec/s) and period (s) on top: what the Earth
    /// rate's first harmonic does to a tilted gyro on a turning table (9.4 deg/h at 6 s for
    /// 60 deg/s, methods.md 12.6), which scrambles the counter's fraction between the 1-s
    /// blocks of a revolution but repeats every revolution.
    pub wobble_arcsec_s: f64,
    pub wobble_period_s: f64,
    /// Angle random walk, deg/sqrt(h).
    pub arw: f64,
    /// Gauss-Markov angle jitter: rms (arcsec) and correlation time (s).
    pub jitter_arcsec: f64,
    pub jitter_tau_s: f64,
    pub pulse_arcsec: f64,
    /// Expected lost rows per hour (each row lost independently).
    pub drops_per_hour: f64,
}

impl Counter {
    pub(crate) fn rate_biased(seed: u64) -> Self {
        Self {
            seed,
            duration_s: 7200.0,
            fs: 1.0,
            // A gyro tilted from a 60 deg/s axis: 124713 deg/h of table rate (methods.md 12.10).
            rate_arcsec_s: 124_713.37,
            wobble_arcsec_s: 9.4,
            wobble_period_s: 6.0,
            arw: 0.00033,
            jitter_arcsec: 0.0,
            jitter_tau_s: 0.02,
            pulse_arcsec: 1.0,
            drops_per_hour: 0.0,
        }
    }

    /// The wobble's angle at `t`, arcsec.
    pub(crate) fn wobble_angle(&self, t: f64) -> f64 {
        let w = std::f64::consts::TAU / self.wobble_period_s;
        self.wobble_arcsec_s / w * (1.0 - (w * t).cos())
    }

    /// Row times and pulses (rows lost removed, with their pulses).
    pub(crate) fn record(&self) -> (Vec<f64>, Vec<i64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        let rows = (self.duration_s * self.fs).round() as usize;
        let dt = 1.0 / self.fs;
        let walk = 60.0 * self.arw * dt.sqrt();
        let a = (-dt / self.jitter_tau_s).exp();
        let kick = self.jitter_arcsec * (1.0 - a * a).sqrt();
        let p_drop = self.drops_per_hour / 3600.0 * dt;
        let phi0: f64 = rng.random();
        let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
        let mut walk_angle = 0.0;
        let mut jitter = self.jitter_arcsec * normal();
        let count = |angle: f64| (phi0 + angle / self.pulse_arcsec).floor() as i64;
        let mut prev = count(jitter);
        let mut drop_rng = ChaCha8Rng::seed_from_u64(self.seed ^ 0x005e_edd0_u64);
        let (mut time, mut pulses) = (Vec::with_capacity(rows), Vec::with_capacity(rows));
        for k in 1..=rows {
            walk_angle += walk * normal();
            jitter = a * jitter + kick * normal();
            let t = k as f64 * dt;
            let c = count(self.rate_arcsec_s * t + self.wobble_angle(t) + walk_angle + jitter);
            if p_drop == 0.0 || drop_rng.random::<f64>() >= p_drop {
                time.push(t);
                pulses.push(c - prev);
            }
            prev = c;
        }
        (time, pulses)
    }

    /// The record as a recording-like table: `time` (s) and `g` (pulse), with the sample rate
    /// and the pulse weight in the metadata.
    pub(crate) fn table(&self) -> Table {
        let (time, pulses) = self.record();
        let schema = Arc::new(Schema::new_with_metadata(
            vec![
                field("time", DataType::Float64, Some("s")),
                field("g", DataType::Int64, Some("pulse")),
            ],
            HashMap::from([
                (SAMPLE_RATE_KEY.to_owned(), format!("{}", self.fs)),
                (
                    "pulse_weight_arcsec".to_owned(),
                    format!("{}", self.pulse_arcsec),
                ),
            ]),
        ));
        Table::from_columns(
            schema,
            &[f64_array(time), Arc::new(Int64Array::from(pulses))],
            1 << 16,
        )
        .unwrap()
    }
}

/// The `allan` table (octaves) of 1-s rates in deg/h of a 1 Hz record without losses, the
/// wobble's block means removed exactly (what `harmonic_fit` does in the rate-biased recipe;
/// the counter's pattern stays).
pub(crate) fn adev_of_1hz(c: &Counter) -> Table {
    assert!(c.fs == 1.0 && c.drops_per_hour == 0.0);
    let (time, pulses) = c.record();
    let rate: Vec<f64> = pulses
        .iter()
        .zip(&time)
        .map(|(&p, &t)| p as f64 * c.pulse_arcsec - (c.wobble_angle(t) - c.wobble_angle(t - 1.0)))
        .collect();
    let schema = Arc::new(Schema::new_with_metadata(
        vec![field("g", DataType::Float64, Some("deg/h"))],
        HashMap::from([
            (SAMPLE_RATE_KEY.to_owned(), "1".to_owned()),
            (
                format!("{QUANTUM_KEY_PREFIX}g"),
                format!("{}", c.pulse_arcsec),
            ),
        ]),
    ));
    let t = Table::from_columns(schema, &[f64_array(rate)], 1 << 16).unwrap();
    run_stage(
        &crate::noise::allan::factory(),
        "columns = [\"g\"]\ntaus = \"octave\"",
        &[t],
    )
    .unwrap()
    .0
    .remove(0)
}

/// The rate-biased recipe's fit (methods.md 12.2 and the recipe's comment).
pub(crate) const RATE_BIASED_FIT: &str =
    "terms = [\"Q\", \"N\", \"B\"]\nquantisation = \"pulse_weight\"\ntau_min = 64.0";

pub(crate) fn string(t: &Table, c: &str) -> String {
    let a = t.column(c).unwrap();
    a.as_any()
        .downcast_ref::<StringArray>()
        .unwrap()
        .value(0)
        .to_owned()
}

pub(crate) fn one(t: &Table, c: &str) -> f64 {
    t.f64_values(c).unwrap()[0]
}

// ------------------------------------------------------------------------------------------
// The counter's short-tau pattern and the allowance
// ------------------------------------------------------------------------------------------

/// The identity behind the allowance: the quantisation Allan variance of a counter whose
/// fraction advances by `c` per sample is `(w^2 / (2 tau^2)) (4 g(m c) - g(2 m c))`, checked on
/// the overlapping Allan variance of the counter error itself, averaged over start fractions.
#[test]
fn a_constant_rate_counter_has_the_derived_short_tau_pattern() {
    let g = |x: f64| {
        let f = x - x.floor();
        f * (1.0 - f)
    };
    for c in [0.05, 0.328_125, 1.0 / 3.0, 0.5, 0.61] {
        for m in [1usize, 2, 4, 8] {
            // Mean over 400 start fractions of the AVAR of the counter error e_n.
            let n = 2000;
            let mut acc = 0.0;
            for s in 0..400 {
                let phi = (f64::from(s) + 0.5) / 400.0;
                let e: Vec<f64> = (0..n)
                    .map(|k| {
                        let x = phi + c * k as f64;
                        x - x.floor()
                    })
                    .collect();
                let terms = n - 2 * m;
                let sum: f64 = (0..terms)
                    .map(|k| (e[k + 2 * m] - 2.0 * e[k + m] + e[k]).powi(2))
                    .sum();
                acc += sum / (2.0 * (m * m) as f64 * terms as f64);
            }
            let measured = acc / 400.0;
            let mf = m as f64;
            let want = (4.0 * g(mf * c) - g(2.0 * mf * c)) / (2.0 * mf * mf);
            // 400 start fractions spaced 1/400: the average is a quadrature of a function
            // with kinks; 1e-3 of the nominal 1/(4 m^2) is far below the pattern's size.
            assert!(
                (measured - want).abs() < 1e-3 / (4.0 * mf * mf),
                "c {c} m {m}: {measured} vs {want}"
            );
        }
    }
}

#[test]
fn the_allowance_is_the_largest_constant_rate_pattern() {
    let octaves = [1usize, 2, 4, 8, 16, 32];
    // An independent brute-force scan over 2e5 fractions gave 1.40625 at c = 21/64.
    let a = counter_allowance(&octaves);
    assert!((a - 0.406_25).abs() < 1e-6, "{a}");
    // One octave: the ratio 2 (4 g(c) - g(2c)) peaks at 2 (c = 1/2).
    assert!((counter_allowance(&[1]) - 1.0).abs() < 1e-6);
    // Every allowance lies below the identity's bound (3K + 1)/(2K) - 1 for K octaves.
    for k in 1..=8 {
        let ms: Vec<usize> = (0..k).map(|j| 1 << j).collect();
        let bound = (3.0 * f64::from(k) + 1.0) / (2.0 * f64::from(k)) - 1.0;
        assert!(counter_allowance(&ms) <= bound + 1e-12, "{k}");
    }
}

// ------------------------------------------------------------------------------------------
// Held quantisation, tested
// ------------------------------------------------------------------------------------------

/// What a run of the rate-biased fit on one synthetic record gives.
#[derive(Debug, Clone)]
pub(crate) struct Outcome {
    pub n: f64,
    pub n_err: f64,
    pub source: String,
    pub quality: String,
    pub p_value: f64,
    pub warnings: Vec<String>,
}

pub(crate) fn rate_biased_fit(c: &Counter) -> Outcome {
    let adev = adev_of_1hz(c);
    let (out, warnings) =
        run_stage(&super::allan_fit::factory(), RATE_BIASED_FIT, &[adev]).unwrap();
    let fit = &out[0];
    Outcome {
        n: one(fit, "N"),
        n_err: one(fit, "N_err"),
        source: string(fit, "quantisation_source"),
        quality: string(fit, "quality"),
        p_value: one(fit, "p_value"),
        warnings,
    }
}

/// Without jitter, a counter at a constant rate keeps its held Q (neither test fires, for
/// fractions per second all over [0, 1)), and N is exactly what the kernel fit with Q held
/// gives: today's figure. The counters near 1/3 pulse per second (21/64 and 1/3), whose every
/// ratio is close to 4/3, look like white angle noise to the second test: if it fires there,
/// the warning says so and the fitted Q's N covers the truth.
#[test]
fn without_jitter_the_held_q_passes_and_n_is_todays() {
    let base = 124_713.0;
    let q = 1.0 / 12f64.sqrt();
    let spectra = SpectralCache::default();
    for (k, frac) in [0.0, 0.1, 0.25, 21.0 / 64.0, 1.0 / 3.0, 0.5, 0.77]
        .into_iter()
        .enumerate()
    {
        let c = Counter {
            rate_arcsec_s: base + frac,
            wobble_arcsec_s: 0.0,
            ..Counter::rate_biased(40 + k as u64)
        };
        let o = rate_biased_fit(&c);
        if (frac - 1.0 / 3.0).abs() < 0.01 && o.source == "estimated" {
            let w = o.warnings.join("\n");
            assert!(w.contains("alike at every octave"), "{w}");
            assert!(
                (o.n - c.arw).abs() <= 3.0 * o.n_err,
                "fraction {frac}: {o:?}"
            );
            continue;
        }
        assert_eq!(
            o.source, "pulse_weight",
            "fraction {frac}: {:?}",
            o.warnings
        );
        assert!(
            !o.warnings.iter().any(|w| w.contains("Q is fitted")),
            "{:?}",
            o.warnings
        );
        // The same fit by the kernel, Q held at w / sqrt(12) (w = 1 arcsec, deg/h) as the
        // stage computes it, 3 Q^2.
        let adev = adev_of_1hz(&c);
        let taus = adev.f64_values("tau").unwrap();
        let ms: Vec<usize> = adev
            .f64_values("m")
            .unwrap()
            .iter()
            .map(|&m| m as usize)
            .collect();
        let avar: Vec<f64> = adev
            .f64_values("adev")
            .unwrap()
            .iter()
            .map(|a| a * a)
            .collect();
        let opts = FitOptions {
            terms: [true, true, true, false, false],
            tau_min: 64.0,
            fixed: [Some(3.0 * q * q), None, None, None, None],
            ..FitOptions::default()
        };
        let fit = fit_allan_cached(&spectra, &taus, &ms, &avar, 7200, 1.0, &opts).unwrap();
        let nt = crate::kernels::allan_fit::noise_terms(&fit, 1.0);
        eprintln!(
            "fraction {frac:.4}: N = {:.6} +- {:.6}, quality {} (p = {:.2e})",
            o.n, o.n_err, o.quality, o.p_value
        );
        assert_eq!(o.n.to_bits(), nt.n.to_bits(), "fraction {frac}");
        // A poor fit is today's fit with its errors widened by the Birge ratio.
        if o.quality == "good" {
            assert_eq!(o.n_err.to_bits(), nt.n_err.to_bits());
        } else {
            assert!(o.n_err > nt.n_err, "{o:?}");
        }
    }
}

/// Jitter of 0.5 and 2 arcsec (against Q = 0.29 arcsec): the test fires, Q is fitted, the
/// summary says so with the measured Q, and N is inside its (now honest) 3 sigma.
#[test]
fn table_jitter_is_caught_and_n_stays_inside_its_uncertainty() {
    for (seed, jitter) in [(1, 0.5), (2, 2.0), (3, 0.5), (4, 2.0)] {
        let c = Counter {
            jitter_arcsec: jitter,
            ..Counter::rate_biased(seed)
        };
        let o = rate_biased_fit(&c);
        assert_eq!(o.source, "estimated", "jitter {jitter}: {:?}", o.warnings);
        let w = o.warnings.join("\n");
        eprintln!("{w}");
        assert!(
            w.contains("channel `g`") && w.contains("measured Q") && w.contains("Q is fitted"),
            "{w}"
        );
        assert!(
            (o.n - c.arw).abs() <= 3.0 * o.n_err,
            "jitter {jitter} seed {seed}: N = {} +- {}",
            o.n,
            o.n_err
        );
    }
}

/// The Monte Carlo behind the numbers in the report: over seeds and jitter levels 0, 0.1,
/// 0.2, 0.5, 2 arcsec (1 arcsec pulses, rate-biased N, 2 h, the Earth rate's wobble), how
/// often the test fires, the bias of N and the coverage of its 3 sigma; then the same
/// without the wobble (a steady counter, the harshest case for a held Q).
#[test]
#[ignore = "Monte Carlo over 5 jitter levels x 60 seeds: run with --release -- --ignored"]
fn jitter_monte_carlo() {
    for (wobble, jitter) in [0.0, 0.1, 0.2, 0.5, 2.0]
        .map(|j| (9.4, j))
        .into_iter()
        .chain([(0.0, 0.0), (0.0, 0.5)])
    {
        let (mut fired, mut inside, mut errs, mut poor, mut p_sum) = (0, 0, Vec::new(), 0, 0.0);
        let (mut inside1, mut sigma_sum) = (0, 0.0);
        let runs = 60;
        for seed in 0..runs {
            let c = Counter {
                jitter_arcsec: jitter,
                wobble_arcsec_s: wobble,
                rate_arcsec_s: 124_713.0 + (seed as f64 * 0.618_034).fract(),
                ..Counter::rate_biased(1000 + seed)
            };
            let o = rate_biased_fit(&c);
            fired += usize::from(o.source == "estimated");
            poor += usize::from(o.quality == "poor");
            p_sum += o.p_value;
            inside += usize::from((o.n - c.arw).abs() <= 3.0 * o.n_err);
            inside1 += usize::from((o.n - c.arw).abs() <= o.n_err);
            sigma_sum += o.n_err / c.arw;
            errs.push((o.n - c.arw) / c.arw);
        }
        let mean = errs.iter().sum::<f64>() / errs.len() as f64;
        let sd =
            (errs.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (errs.len() - 1) as f64).sqrt();
        eprintln!(
            "wobble {wobble} deg/h, jitter {jitter} arcsec: fired {fired}/{runs}, N bias {:+.1} % (SE {:.1} %), scatter {:.1} %, inside 3 sigma {inside}/{runs} (1 sigma {inside1}), mean sigma {:.1} %, poor {poor}, mean p {:.2}",
            100.0 * mean,
            100.0 * sd / (runs as f64).sqrt(),
            100.0 * sd,
            100.0 * sigma_sum / runs as f64,
            p_sum / runs as f64
        );
        // Without jitter the tests fire at their false-alarm rate (about 1 %, the second
        // test's level: 4 of 60 has probability 3e-3); from 0.2 arcsec (p = 0.48 against the
        // 1 arcsec counter) the second test catches nearly every record.
        if jitter == 0.0 {
            assert!(fired <= 4, "jitter 0: fired {fired}/{runs}");
        } else if jitter >= 0.2 {
            assert!(
                fired as u64 >= runs - 3,
                "jitter {jitter}: fired {fired}/{runs}"
            );
        }
        // 3 sigma misses 0.27 %: three or more of 60 outside has probability 7e-4.
        assert!(
            inside as u64 >= runs - 2,
            "jitter {jitter}: {inside}/{runs} inside 3 sigma"
        );
    }
}

// ------------------------------------------------------------------------------------------
// Lost samples
// ------------------------------------------------------------------------------------------

/// A dithered-like record at 200 Hz: a gyro at rest sees the Earth rate (here 9.6317 deg/h,
/// 0.048 arcsec per row; not a whole number of pulses per second, which would leave the
/// counter unscrambled at the 1-s blocks), ARW 0.001 deg/sqrt(h).
pub(crate) fn at_rest(seed: u64, pulse: f64, drops_per_hour: f64, duration_s: f64) -> Counter {
    Counter {
        seed,
        duration_s,
        fs: 200.0,
        rate_arcsec_s: 9.631_7,
        wobble_arcsec_s: 0.0,
        wobble_period_s: 1.0,
        arw: 0.001,
        jitter_arcsec: 0.0,
        jitter_tau_s: 0.02,
        pulse_arcsec: pulse,
        drops_per_hour,
    }
}

/// The dithered recipe's chain on a record, with `gaps` on the pulses: the fit's main table.
pub(crate) fn dithered_chain(c: &Counter, gaps_port: Option<usize>, fit: &str) -> Table {
    let pulses = c.table();
    let rate = run_stage(
        &crate::signal::scale::factory(),
        "columns = [\"g\"]\nto = \"deg/h\"",
        std::slice::from_ref(&pulses),
    )
    .unwrap()
    .0
    .remove(0);
    let avg = run_stage(
        &crate::signal::average::factory(),
        "period_s = 1.0\ncolumns = [\"g\"]",
        std::slice::from_ref(&rate),
    )
    .unwrap()
    .0
    .remove(0);
    let adev = run_stage(
        &crate::noise::allan::factory(),
        "columns = [\"g\"]\ntaus = \"octave\"",
        &[avg],
    )
    .unwrap()
    .0
    .remove(0);
    let mut inputs = vec![adev];
    if let Some(port) = gaps_port {
        let gaps = run_stage(
            &crate::signal::gaps::factory(),
            "columns = [\"g\"]",
            std::slice::from_ref(&pulses),
        )
        .unwrap()
        .0;
        inputs.push(gaps[port].clone());
    }
    run_stage(&super::allan_fit::factory(), fit, &inputs)
        .unwrap()
        .0
        .remove(0)
}

/// Without gaps, connecting the gaps table changes nothing: N bit for bit, `N_gap` 0.
#[test]
fn without_gaps_the_gaps_input_changes_nothing() {
    let c = at_rest(5, 1.0, 0.0, 2400.0);
    let plain = dithered_chain(&c, None, "");
    let with = dithered_chain(&c, Some(1), "");
    for col in ["N", "N_err", "Q", "B"] {
        assert_eq!(f64_bits(&plain, col), f64_bits(&with, col), "{col}");
    }
    assert_eq!(with.f64_values("N_gap").unwrap(), vec![0.0]);
    assert_eq!(
        f64_bits(&with, "N_measured"),
        f64_bits(&plain, "N"),
        "N_measured is N"
    );
}

/// One lost row per 50 s on average (72 per hour) in 2 h at rest: the measured N is high,
/// the corrected N is inside its uncertainty; `report` keeps the measured N and covers the
/// truth with the widened uncertainty.
#[test]
fn lost_samples_are_removed_from_n() {
    for (seed, pulse) in [(11, 1.0), (12, 3.0)] {
        let c = at_rest(seed, pulse, 72.0, 7200.0);
        let fit = dithered_chain(&c, Some(1), "");
        let (n, n_err) = (one(&fit, "N"), one(&fit, "N_err"));
        let (n_meas, n_gap) = (one(&fit, "N_measured"), one(&fit, "N_gap"));
        assert!(n_gap > 0.0 && n_meas > n, "{n_meas} {n} {n_gap}");
        assert!(
            (n - c.arw).abs() <= 3.0 * n_err,
            "pulse {pulse}: N = {n} +- {n_err} (measured {n_meas}, gap part {n_gap})"
        );
        let report = dithered_chain(&c, Some(1), "lost_samples = \"report\"");
        assert_eq!(f64_bits(&report, "N"), f64_bits(&fit, "N_measured"));
        let r_err = one(&report, "N_err");
        assert!((one(&report, "N") - c.arw).abs() <= 3.0 * r_err);
        assert_eq!(string(&report, "lost_samples"), "reported");
    }
}

/// The Monte Carlo behind the report's lost-sample numbers: over seeds, pulse weights 1 and
/// 3 arcsec, one lost row per 50 s at rest: bias and coverage of the corrected N, and of the
/// correction with every step taken as uniform (the `main` table).
#[test]
#[ignore = "Monte Carlo, 2 x 3 x 24 two-hour 200 Hz records: run with --release -- --ignored"]
fn lost_samples_monte_carlo() {
    for pulse in [1.0, 3.0] {
        for (label, port) in [("steps", Some(1)), ("uniform", Some(0)), ("none", None)] {
            let (mut errs, mut inside) = (Vec::new(), 0);
            let runs = 24;
            for seed in 0..runs {
                let c = at_rest(2000 + seed, pulse, 72.0, 7200.0);
                let fit = dithered_chain(&c, port, "");
                let (n, n_err) = (one(&fit, "N"), one(&fit, "N_err"));
                inside += usize::from((n - c.arw).abs() <= 3.0 * n_err);
                errs.push((n - c.arw) / c.arw);
            }
            let mean = errs.iter().sum::<f64>() / errs.len() as f64;
            let sd = (errs.iter().map(|e| (e - mean).powi(2)).sum::<f64>()
                / (errs.len() - 1) as f64)
                .sqrt();
            eprintln!(
                "pulse {pulse} arcsec, {label}: N bias {:+.1} % (SE {:.1} %), scatter {:.1} %, inside 3 sigma {inside}/{runs}",
                100.0 * mean,
                100.0 * sd / (runs as f64).sqrt(),
                100.0 * sd
            );
            // With the steps read from the counts the corrected N is covered (two or more of
            // 24 outside 3 sigma has probability 0.2 %); the other two are for comparison.
            if label == "steps" {
                assert!(
                    inside as u64 >= runs - 1,
                    "pulse {pulse}: {inside}/{runs} inside 3 sigma"
                );
            }
        }
    }
}

// ------------------------------------------------------------------------------------------
// The recipes on the simulator, with `gaps` wired in
// ------------------------------------------------------------------------------------------

/// A shipped recipe with the simulator (`sim`, TOML inline-table body) as its source stage
/// `source`, and, unless `gaps` is set, without its `gaps` stage (the fit then reads the Allan
/// table alone, as before the recipes had one).
fn recipe_on_sim(file: &str, source: &str, sim: &str, gaps: bool) -> String {
    let recipe = std::fs::read_to_string(format!(
        "{}/../pipelines/{file}",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap();
    let head = format!("[stages.{source}]");
    let start = recipe.find(&head).unwrap();
    let end = start + recipe[start..].find("\n\n").unwrap() + 1;
    let mut text = format!(
        "{}{head}\ntype = \"simulate\"\nparams = {{ {sim} }}\n{}",
        &recipe[..start],
        &recipe[end..]
    )
    .replace("[results]\nkeep = [", "[results]\nkeep = [\"fit\", ");
    if !gaps {
        let start = text
            .find("[stages.gaps]")
            .expect("the recipe has a gaps stage");
        let end = start + text[start..].find("\n\n").unwrap() + 2;
        text.replace_range(start..end, "");
        let wired = "inputs = [\"adev\", \"gaps.steps\"]";
        assert!(text.contains(wired), "the fit reads gaps.steps");
        text = text.replace(wired, "inputs = [\"adev\"]");
    }
    text
}

/// Runs a recipe text; the `fit` table, the warnings and the notes.
fn run_recipe(text: &str) -> (Table, Vec<String>, Vec<String>) {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("recipe.toml");
    std::fs::write(&file, text).unwrap();
    let planned = sagnac_engine::runner::prepare(&file, &[], &crate::builtin_registry(), false)
        .unwrap_or_else(|d| panic!("{d}"));
    let out = sagnac_engine::exec::execute_into(
        &planned,
        &[],
        65_536,
        Some(dir.path()),
        &sagnac_engine::exec::NoProgress,
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let fit = out
        .results
        .iter()
        .find(|(n, _)| n == "fit")
        .unwrap()
        .1
        .clone();
    (fit, out.warnings.clone(), out.notes.clone())
}

fn dithered_sim(seed: u64, pulse: f64, drops_per_hour: f64) -> String {
    format!(
        "seed = {seed}, duration_s = 7200.0, mode = \"dithered\", accelerometers = false, pulse_weight_arcsec = [{pulse}, {pulse}, {pulse}], drop_rate_per_hour = {drops_per_hour}"
    )
}

fn rate_biased_sim(seed: u64, pulse: f64, drops_per_hour: f64, duration_s: f64) -> String {
    format!(
        "seed = {seed}, duration_s = {duration_s}, mode = \"rate_biased\", inner_rate_deg_s = 60.0, accelerometers = false, bias_instability_deg_h = [0.0, 0.0, 0.0], pulse_weight_arcsec = [{pulse}, {pulse}, {pulse}], drop_rate_per_hour = {drops_per_hour}"
    )
}

/// The dithered recipe on a 2-hour simulated record losing one row per 50 s on average
/// (72 per hour, 1 arcsec pulses): the gaps' part is removed and every gyro's N is inside its
/// 3 sigma; on the same record without losses, wiring `gaps` in changes no N.
#[test]
fn the_dithered_recipe_removes_what_lost_samples_add() {
    let sim = dithered_sim(21, 1.0, 72.0);
    let (fit, warnings, _) = run_recipe(&recipe_on_sim("arw_dithered.toml", "raw", &sim, true));
    assert!(
        warnings
            .iter()
            .any(|w| w.starts_with("gaps: ") && w.contains("per hour")),
        "{warnings:?}"
    );
    let n = fit.f64_values("N").unwrap();
    let e = fit.f64_values("N_err").unwrap();
    let measured = fit.f64_values("N_measured").unwrap();
    for g in 0..3 {
        assert!(
            measured[g] > n[g],
            "gyro {g}: the gaps raise the measured N"
        );
        assert!(
            (n[g] - 0.001).abs() <= 3.0 * e[g],
            "gyro {g}: N = {} +- {} (measured {})",
            n[g],
            e[g],
            measured[g]
        );
    }
    let clean = dithered_sim(21, 1.0, 0.0);
    let (plain, _, _) = run_recipe(&recipe_on_sim("arw_dithered.toml", "raw", &clean, false));
    let (wired, warnings, _) = run_recipe(&recipe_on_sim("arw_dithered.toml", "raw", &clean, true));
    assert!(
        !warnings.iter().any(|w| w.starts_with("gaps: ")),
        "{warnings:?}"
    );
    assert_eq!(f64_bits(&plain, "N"), f64_bits(&wired, "N"));
    assert_eq!(f64_bits(&plain, "N_err"), f64_bits(&wired, "N_err"));
    assert_eq!(wired.f64_values("N_gap").unwrap(), vec![0.0; 3]);
}

/// The recipes over seeds with one lost row per 50 s on average: bias, scatter and coverage
/// of N (corrected, and as measured), per mode and pulse weight, for the report.
#[test]
#[ignore = "study: 2 modes x 2 pulse weights x 12 two-hour simulated records"]
fn lost_samples_study_on_the_recipes() {
    let runs = 12u64;
    for (mode, pulse) in [
        ("dithered", 1.0),
        ("dithered", 3.0),
        ("rate_biased", 1.0),
        ("rate_biased", 3.0),
    ] {
        let (mut z, mut err, mut raw_err, mut sig, mut poor) = (vec![], vec![], vec![], vec![], 0);
        for seed in 0..runs {
            let (text, truth) = if mode == "dithered" {
                (
                    recipe_on_sim(
                        "arw_dithered.toml",
                        "raw",
                        &dithered_sim(300 + seed, pulse, 72.0),
                        true,
                    ),
                    0.001,
                )
            } else {
                (
                    recipe_on_sim(
                        "arw_rate_biased.toml",
                        "read",
                        &rate_biased_sim(300 + seed, pulse, 72.0, 7200.0),
                        true,
                    ),
                    0.00033,
                )
            };
            let (fit, _, _) = run_recipe(&text);
            let n = fit.f64_values("N").unwrap();
            let e = fit.f64_values("N_err").unwrap();
            let m = fit.f64_values("N_measured").unwrap();
            for g in 0..3 {
                z.push((n[g] - truth) / e[g]);
                err.push((n[g] - truth) / truth);
                raw_err.push((m[g] - truth) / truth);
                sig.push(e[g] / truth);
            }
            poor += (0..3)
                .filter(|&g| string_at(&fit, "quality", g) == "poor")
                .count();
        }
        let k = z.len() as f64;
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let sd = |v: &[f64]| {
            let m = mean(v);
            (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
        };
        eprintln!(
            "{mode}, {pulse} arcsec: N {:+.1} % (SE {:.1} %, scatter {:.1} %), measured {:+.1} %; mean sigma {:.1} %; inside 1 sigma {:.0} %, 3 sigma {}/{}; poor fits {poor}",
            100.0 * mean(&err),
            100.0 * sd(&err) / k.sqrt(),
            100.0 * sd(&err),
            100.0 * mean(&raw_err),
            100.0 * mean(&sig),
            100.0 * z.iter().filter(|v| v.abs() <= 1.0).count() as f64 / k,
            z.iter().filter(|v| v.abs() <= 3.0).count(),
            z.len(),
        );
        // Three or more of 36 outside 3 sigma has probability 1.4e-4.
        let outside = z.iter().filter(|v| v.abs() > 3.0).count();
        assert!(
            outside <= 2,
            "{mode}, {pulse} arcsec: {outside} of 36 outside 3 sigma"
        );
    }
}

fn string_at(t: &Table, c: &str, row: usize) -> String {
    let a = t.column(c).unwrap();
    a.as_any()
        .downcast_ref::<StringArray>()
        .unwrap()
        .value(row)
        .to_owned()
}

/// What is left of N after removing a gaps' part close to all of it is flagged with the
/// interval of N that N^2's 3-sigma interval maps to, and that interval holds the truth;
/// a small part removed says nothing.
#[test]
fn a_weak_remainder_after_the_gaps_part_is_flagged_with_its_interval() {
    // 5 h of 1-s points: Q and N exactly on the model, N = 0.0003 deg/sqrt(h) (A_-1 in
    // (deg/h)^2 s = (60 N)^2).
    let n_true = 0.0003_f64;
    let a1 = (60.0 * n_true).powi(2);
    let a1_meas = 9.0 * a1;
    let taus: Vec<f64> = (6..=10).map(|k| f64::from(1 << k)).collect();
    let ms: Vec<usize> = taus.iter().map(|&t| t as usize).collect();
    let avar: Vec<f64> = taus.iter().map(|&t| 0.25 / (t * t) + a1_meas / t).collect();
    let opts = FitOptions {
        terms: [true, true, false, false, false],
        fixed: [Some(0.25), None, None, None, None],
        ..FitOptions::default()
    };
    let fit = fit_allan_cached(
        &SpectralCache::default(),
        &taus,
        &ms,
        &avar,
        18_000,
        1.0,
        &opts,
    )
    .unwrap();
    let n_of = |a: f64| a.sqrt() / 60.0;
    // The gaps' part: all but the truth, known to 10 % of the measured A_-1.
    let part = a1_meas - a1;
    let part_var = (0.1 * a1_meas).powi(2);
    let left = crate::kernels::lost_samples::remove_white_rate_part(&fit, part, part_var);
    let w = super::allan_fit::weak_remainder("g", &left, n_of(a1_meas), n_of(part), 1.0)
        .expect("a weak remainder is flagged");
    assert!(
        w.contains("channel `g`") && w.contains("at 3 sigma N lies in"),
        "{w}"
    );
    let sd = left.cov[1][1].sqrt();
    let (lo, hi) = (
        n_of((left.coeffs[1] - 3.0 * sd).max(0.0)),
        n_of(left.coeffs[1] + 3.0 * sd),
    );
    assert!(lo <= n_true && n_true <= hi, "{lo} {hi}");
    // A part of 10 % of the measured A_-1, known well, leaves a strong figure.
    let left =
        crate::kernels::lost_samples::remove_white_rate_part(&fit, 0.1 * a1_meas, 1e-6 * part_var);
    assert_eq!(
        super::allan_fit::weak_remainder("g", &left, 0.0, 0.0, 1.0),
        None
    );
}
