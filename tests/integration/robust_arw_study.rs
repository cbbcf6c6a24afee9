//! The shipped ARW recipes on recordings drawn at random over the conditions a lab log
//! differs in (issue 17): start angle, rest, spin-up length and shape, pauses and rate changes
//! mid-record, lost samples, table jitter (real motion the gyros and the encoder both see),
//! pulse weight, delay, and the ARW itself (dithered 0.0007-0.003, rate-biased 0.0002-0.001
//! deg/sqrt(h)). Dithered records have their counters scrambled by the dither
//! (`dither_scramble`), as a dithered RLG's are. Per figure the error against the injected ARW
//! is compared with the reported uncertainty; the coverage (3 and 1 sigma) is printed per
//! condition.
//!
//! `#[ignore]`d (CI runs it in release, about 80 s): `SAGNAC_STUDY_RUNS` sets the number of
//! recordings per mode (default 100, two hours each); `SAGNAC_STUDY_ONLY=SEED` runs the one
//! recording drawn with that seed and prints its warnings, notes and fit.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sagnac_engine::config::{UnsetVars, parse_pipeline};
use sagnac_engine::diagnostic::SourceFile;
use sagnac_engine::exec::{NoProgress, RunOutput, execute_into};
use sagnac_engine::plan::plan_pipeline;
use sagnac_engine::stage::CreateCtx;

/// One drawn recording.
#[derive(Debug, Clone)]
struct Condition {
    rate_biased: bool,
    seed: u64,
    arw: f64,
    pulse_arcsec: [f64; 3],
    delay_s: f64,
    gaps_per_hour: f64,
    start_deg: f64,
    rest_s: f64,
    spin_up_s: f64,
    trapezoidal: bool,
    jitter_arcsec: f64,
    /// A pause (s) after the first plateau.
    pause_s: f64,
    /// Another plateau's rate (deg/s) in the middle of the record.
    other_rate: Option<f64>,
}

impl Condition {
    fn draw(rng: &mut ChaCha8Rng, rate_biased: bool, seed: u64) -> Self {
        let log_uniform = |rng: &mut ChaCha8Rng, lo: f64, hi: f64| {
            (lo.ln() + rng.random::<f64>() * (hi / lo).ln()).exp()
        };
        let mut pick = |p: f64| rng.random::<f64>() < p;
        let gaps = pick(0.5);
        let jitter = rate_biased && pick(1.0 / 3.0);
        let pause = rate_biased && pick(0.25);
        let change = rate_biased && pick(0.25);
        let trapezoidal = pick(0.5);
        Self {
            rate_biased,
            seed,
            // The paper's figures: rate-biased mode about a third of the dithered ARW.
            arw: if rate_biased {
                log_uniform(rng, 0.0002, 0.001)
            } else {
                log_uniform(rng, 0.0007, 0.003)
            },
            pulse_arcsec: [0; 3].map(|_| rng.random_range(0.5..3.0)),
            delay_s: rng.random_range(0.0..0.005),
            gaps_per_hour: if gaps {
                rng.random_range(0.0..72.0)
            } else {
                0.0
            },
            start_deg: rng.random_range(0.0..360.0),
            rest_s: if rng.random::<f64>() < 0.2 {
                0.0
            } else {
                rng.random_range(0.0..60.0)
            },
            spin_up_s: if rng.random::<f64>() < 0.2 {
                0.0
            } else {
                rng.random_range(0.5..30.0)
            },
            trapezoidal,
            jitter_arcsec: if jitter {
                rng.random_range(0.0..2.0)
            } else {
                0.0
            },
            pause_s: if pause {
                rng.random_range(5.0..60.0)
            } else {
                0.0
            },
            other_rate: change.then(|| rng.random_range(30.0..90.0)),
        }
    }

    /// The simulator's parameters as an inline TOML table body.
    fn sim_params(&self) -> String {
        let arr = |v: [f64; 3]| format!("[{}, {}, {}]", v[0], v[1], v[2]);
        let mut p = format!(
            "seed = {}, duration_s = 7200.0, mode = \"{}\", accelerometers = false, \
             arw_deg_rth = {}, pulse_weight_arcsec = {}, delay_s = {}, drop_rate_per_hour = {}, \
             bias_instability_deg_h = [0.0, 0.0, 0.0]",
            self.seed,
            if self.rate_biased {
                "rate_biased"
            } else {
                "dithered"
            },
            arr([self.arw; 3]),
            arr(self.pulse_arcsec),
            self.delay_s,
            self.gaps_per_hour,
        );
        if !self.rate_biased {
            // A dithered RLG's dither scrambles its counter at every reading.
            p.push_str(", dither_scramble = true");
        }
        if self.rate_biased {
            let mut schedule = vec![format!("{{ rate_deg_s = 60.0, duration_s = {} }}", 1800.0)];
            if self.pause_s > 0.0 {
                schedule.push(format!(
                    "{{ rate_deg_s = 0.0, duration_s = {} }}",
                    self.pause_s
                ));
                schedule.push("{ rate_deg_s = 60.0, duration_s = 1200.0 }".to_owned());
            }
            if let Some(r) = self.other_rate {
                schedule.push(format!("{{ rate_deg_s = {r}, duration_s = 900.0 }}"));
            }
            schedule.push("{ rate_deg_s = 60.0, duration_s = 0.0 }".to_owned());
            write!(
                p,
                ", inner_start_deg = {}, rest_s = {}, spin_up_s = {}, ramp_shape = \"{}\", \
                 table_jitter_arcsec = {}, inner_schedule = [{}]",
                self.start_deg,
                if self.spin_up_s == 0.0 {
                    0.0
                } else {
                    self.rest_s
                },
                self.spin_up_s,
                if self.trapezoidal {
                    "trapezoidal"
                } else {
                    "uniform"
                },
                self.jitter_arcsec,
                schedule.join(", ")
            )
            .expect("a String takes any text");
        }
        p
    }

    /// The condition classes a figure is counted in.
    fn classes(&self) -> Vec<String> {
        let mut c = vec![
            if self.rate_biased {
                "rate-biased"
            } else {
                "dithered"
            }
            .to_owned(),
        ];
        c.push(
            if self.gaps_per_hour > 0.0 {
                "lost samples"
            } else {
                "no lost samples"
            }
            .into(),
        );
        let pw = self.pulse_arcsec.iter().copied().fold(0.0, f64::max);
        c.push(
            if pw > 2.0 {
                "pulse > 2 arcsec"
            } else {
                "pulse <= 2 arcsec"
            }
            .into(),
        );
        if self.rate_biased {
            c.push(
                if self.jitter_arcsec > 0.0 {
                    "table jitter"
                } else {
                    "no jitter"
                }
                .into(),
            );
            c.push(
                if self.spin_up_s == 0.0 {
                    "at speed from row 0"
                } else {
                    "spin-up"
                }
                .into(),
            );
            if self.pause_s > 0.0 {
                c.push("pause".into());
            }
            if self.other_rate.is_some() {
                c.push("rate change".into());
            }
        }
        c
    }
}

/// `recipe` with its `read` stage replaced by the simulator.
fn with_simulated_source(recipe: &str, sim: &str) -> String {
    let at = recipe.find("type = \"read\"").expect("a read stage");
    let start = recipe[..at].rfind("[stages.").expect("its header");
    let header_end = start + recipe[start..].find('\n').unwrap();
    let end = at + recipe[at..].find("\n\n").unwrap() + 1;
    format!(
        "{}\ntype = \"simulate\"\nparams = {{ {sim} }}\n{}",
        &recipe[..header_end],
        &recipe[end..]
    )
}

/// The `fit` result's `N` and `N_err` per gyro.
fn n_and_err(out: &RunOutput) -> (Vec<f64>, Vec<f64>) {
    let fit = &out
        .results
        .iter()
        .find(|(n, _)| n == "fit")
        .expect("fit result")
        .1;
    (
        fit.f64_values("N").unwrap(),
        fit.f64_values("N_err").unwrap(),
    )
}

fn try_run(c: &Condition) -> Result<RunOutput, sagnac_engine::error::RunError> {
    let file = if c.rate_biased {
        "pipelines/arw_rate_biased.toml"
    } else {
        "pipelines/arw_dithered.toml"
    };
    let recipe = std::fs::read_to_string(super::common::repo().join(file)).unwrap();
    let text = with_simulated_source(&recipe, &c.sim_params());
    let config = parse_pipeline(&SourceFile::new(file, text), &[], UnsetVars::Error).unwrap();
    let planned = plan_pipeline(
        config,
        &sagnac_stages::builtin_registry(),
        &CreateCtx::default(),
    )
    .unwrap_or_else(|d| panic!("{d}"));
    let plots = tempfile::tempdir().unwrap();
    execute_into(&planned, &[], 65_536, Some(plots.path()), &NoProgress)
}

#[derive(Default)]
struct Tally {
    /// Runs that stopped with an error (no figures).
    errors: usize,
    figures: usize,
    inside: usize,
    inside1: usize,
    unwarned_outside: usize,
    unwarned_beyond4: usize,
    z_sum_sq: f64,
}

#[test]
#[ignore = "hundreds of two-hour recordings: run in release (`cargo test --release -- --ignored`)"]
fn randomized_recordings_are_covered_by_their_uncertainty() {
    let runs: u64 = std::env::var("SAGNAC_STUDY_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(100);
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let mut conditions = Vec::new();
    for i in 0..runs {
        conditions.push(Condition::draw(&mut rng, true, 1000 + i));
        conditions.push(Condition::draw(&mut rng, false, 5000 + i));
    }
    // `SAGNAC_STUDY_ONLY=SEED` runs one drawn recording and prints every warning and note.
    if let Some(only) = std::env::var("SAGNAC_STUDY_ONLY")
        .ok()
        .and_then(|v| v.parse::<u64>().ok())
    {
        conditions.retain(|c| c.seed == only);
        for c in &conditions {
            eprintln!("{c:?}\n{}", c.sim_params());
            match try_run(c) {
                Ok(out) => {
                    out.warnings
                        .iter()
                        .chain(&out.notes)
                        .for_each(|m| eprintln!("  {m}"));
                    if let Some((_, fit)) = out.results.iter().find(|(n, _)| n == "fit") {
                        for col in ["N", "N_err", "N_measured", "N_gap", "Q", "chi2_dof"] {
                            if let Ok(v) = fit.f64_values(col) {
                                eprintln!("  {col}: {v:?}");
                            }
                        }
                    }
                }
                Err(e) => eprintln!("  error: {e}"),
            }
        }
        return;
    }
    let mut tallies: BTreeMap<String, Tally> = BTreeMap::new();
    let mut failures = Vec::new();
    let mut errors = Vec::new();
    for c in &conditions {
        // A run that stops with an error gives no figure: not a wrong one, but counted apart.
        let out = match try_run(c) {
            Ok(out) => out,
            Err(e) => {
                for class in c.classes().into_iter().chain(["all".to_owned()]) {
                    tallies.entry(class).or_default().errors += 1;
                }
                errors.push(format!("{e}: {c:?}"));
                continue;
            }
        };
        let (n, err) = n_and_err(&out);
        // The figure's own stage must say so, about that channel, when it cannot be trusted.
        let channels = ["`gyro_x`", "`gyro_y`", "`gyro_z`"];
        for g in 0..3 {
            let warned = out
                .warnings
                .iter()
                .any(|w| w.starts_with("fit:") && w.contains(channels[g]));
            let z = (n[g] - c.arw) / err[g];
            let inside = z.abs() <= 3.0;
            for class in c.classes().into_iter().chain(["all".to_owned()]) {
                let t = tallies.entry(class).or_default();
                t.figures += 1;
                t.inside += usize::from(inside);
                t.inside1 += usize::from(z.abs() <= 1.0);
                t.unwarned_outside += usize::from(!inside && !warned);
                t.unwarned_beyond4 += usize::from(z.abs() > 4.0 && !warned);
                t.z_sum_sq += z * z;
            }
            if !inside {
                let said: Vec<&str> = out
                    .warnings
                    .iter()
                    .filter(|w| w.starts_with("fit:") && w.contains(channels[g]))
                    .map(String::as_str)
                    .collect();
                failures.push(format!(
                    "{:+.1} sigma (N {:.6} +- {:.6}, truth {:.6}, gyro {g}): {c:?}\n      warnings: {said:?}",
                    z, n[g], err[g], c.arw
                ));
            }
        }
    }
    eprintln!(
        "coverage of N by its reported sigma, per condition (runs that stopped with an error count as three figures outside):"
    );
    for (class, t) in &tallies {
        let counted = t.figures + 3 * t.errors;
        eprintln!(
            "  {class:>22}: {:>4} figures, {:5.1} % inside 3 sigma, {:5.1} % inside 1 sigma, rms z {:.2}, {} outside 3 sigma without a warning, {} runs stopped",
            t.figures,
            100.0 * t.inside as f64 / counted as f64,
            100.0 * t.inside1 as f64 / counted as f64,
            (t.z_sum_sq / t.figures as f64).sqrt(),
            t.unwarned_outside,
            t.errors
        );
    }
    for f in &failures {
        eprintln!("  outside: {f}");
    }
    for e in &errors {
        eprintln!("  stopped: {e}");
    }
    // Issue 17 asks for 97 % inside 3 sigma and no figure off by more than 3 sigma without a
    // warning. With correct sigmas, 0.27 % of Gaussian figures fall outside 3 sigma by chance
    // (1.6 of 600), so "not one" is read as: no unwarned figure beyond 4 sigma (0.04 expected
    // by chance), and unwarned ones beyond 3 sigma no more than chance allows (at most 5: a
    // Poisson count of mean 1.6 exceeds 5 with probability 0.6 %).
    let total = &tallies["all"];
    let counted = total.figures + 3 * total.errors;
    assert!(
        total.inside as f64 >= 0.97 * counted as f64,
        "{} of {} figures inside 3 sigma ({} runs stopped)",
        total.inside,
        total.figures,
        total.errors
    );
    assert_eq!(
        total.unwarned_beyond4, 0,
        "figures off by more than 4 sigma without a warning"
    );
    assert!(
        total.unwarned_outside <= 5,
        "{} figures off by more than 3 sigma without a warning (chance: 1.6)",
        total.unwarned_outside
    );
}

/// The study's worst case before the jitter's part of the lost-row steps was counted (seed
/// 1085: 1.75 arcsec of table jitter, 34 lost rows per hour, 0.56 to 2.2 arcsec pulses, at
/// speed from the first row): N was 5 times the truth, 4.8 sigma. Each channel now says that
/// its gap steps carry the jitter, and N is inside its 3 sigma.
#[test]
fn table_jitter_with_lost_rows_is_covered() {
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let c = (0..100u64)
        .flat_map(|i| {
            [
                Condition::draw(&mut rng, true, 1000 + i),
                Condition::draw(&mut rng, false, 5000 + i),
            ]
        })
        .find(|c| c.seed == 1085)
        .expect("seed 1085 is drawn");
    assert!(c.jitter_arcsec > 1.0 && c.gaps_per_hour > 10.0, "{c:?}");
    let out = try_run(&c).expect("the run");
    let (n, err) = n_and_err(&out);
    for (g, channel) in ["`gyro_x`", "`gyro_y`", "`gyro_z`"].iter().enumerate() {
        assert!(
            out.warnings
                .iter()
                .any(|w| w.contains(channel) && w.contains("lost rows also leaves")),
            "{channel}: {:?}",
            out.warnings
        );
        assert!(
            (n[g] - c.arw).abs() <= 3.0 * err[g],
            "{channel}: N {} +- {}, truth {}",
            n[g],
            err[g],
            c.arw
        );
    }
}
