//! `revolution`, `spectrum` and `harmonic_fit` on simulated rate-biased recordings whose
//! harmonics are known.

use std::f64::consts::TAU;

use arrow::array::{Array, BooleanArray, StringArray, UInt32Array, UInt64Array};
use sagnac_engine::Table;
use sagnac_engine::exec::{NoProgress, RunOutput, execute};
use sagnac_engine::runner::prepare;

use crate::kernels::simulate::geometry::{C_B_A, DEG, DEG_PER_H, earth_rate_on_gyros_deg_h};
use crate::kernels::simulate::trajectory::RippleModel;
use crate::kernels::simulate::{Mode, SimParams, Truth, simulate};

pub(crate) fn rate_biased(seed: u64, duration_s: f64) -> SimParams {
    SimParams {
        seed,
        duration_s,
        mode: Mode::RateBiased,
        inner_rate_deg_s: 60.0,
        accelerometers: false,
        ..SimParams::default()
    }
}

/// Runs `simulate` (with `params`) and then `stages` (TOML) with the built-in stages.
pub(crate) fn run_on(params: &SimParams, stages: &str) -> (RunOutput, Truth) {
    let truth = simulate(params).unwrap().truth;
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("p.toml");
    // Tables and arrays of tables of the parameters (schedules) go under the stage's params.
    let sim = toml::to_string(params)
        .unwrap()
        .lines()
        .map(|l| {
            if let Some(rest) = l.strip_prefix("[[") {
                format!("[[stages.sim.params.{rest}")
            } else if let Some(rest) = l.strip_prefix('[') {
                format!("[stages.sim.params.{rest}")
            } else {
                l.to_owned()
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    std::fs::write(
        &file,
        format!(
            "version = 1\n[settings]\nbatch_rows = 50000\n[stages.sim]\ntype = \"simulate\"\n[stages.sim.params]\n{sim}\n{stages}"
        ),
    )
    .unwrap();
    let planned =
        prepare(&file, &[], &crate::builtin_registry(), false).unwrap_or_else(|d| panic!("{d}"));
    let out = execute(&planned, &[], 50_000, &NoProgress).unwrap_or_else(|e| panic!("{e}"));
    (out, truth)
}

pub(crate) fn result(out: &RunOutput, name: &str) -> Table {
    out.results
        .iter()
        .find(|(n, _)| n == name)
        .map_or_else(|| panic!("no result `{name}`"), |(_, t)| t.clone())
}

fn f64s(t: &Table, c: &str) -> Vec<f64> {
    t.f64_values(c).unwrap()
}

fn strings(t: &Table, c: &str) -> Vec<String> {
    let a = t.column(c).unwrap();
    let a = a.as_any().downcast_ref::<StringArray>().unwrap();
    (0..a.len()).map(|i| a.value(i).to_owned()).collect()
}

fn u32s(t: &Table, c: &str) -> Vec<u32> {
    let a = t.column(c).unwrap();
    a.as_any()
        .downcast_ref::<UInt32Array>()
        .unwrap()
        .values()
        .to_vec()
}

/// Fourier coefficients `(a_k, b_k)` (deg/h) of the noise-free periodic rate of real gyro `g`
/// at steady table rate: the injected harmonics, the Earth rate on the tilted gyro and the
/// turntable rate ripple (seen through the gyro's 1/sqrt(3) projection).
pub(crate) fn expected_coefficients(truth: &Truth, g: usize, k: u32) -> (f64, f64) {
    let n = 4096;
    let w = truth.params.inner_rate_deg_s * DEG;
    let ripple = RippleModel::new(&truth.rate_ripple, truth.params.inner_start_deg * DEG);
    let (mut a, mut b) = (0.0, 0.0);
    for j in 0..n {
        let th = TAU * f64::from(j) / f64::from(n);
        let mut r = earth_rate_on_gyros_deg_h(truth.latitude_deg, 0.0, th / DEG)[g];
        for h in &truth.harmonics {
            r += h.amplitude_deg_h[g] * (f64::from(h.k) * th + h.phase_rad[g]).sin();
        }
        r += C_B_A[g][2] * ripple.eval(th, w).1 / DEG_PER_H;
        a += r * (f64::from(k) * th).cos();
        b += r * (f64::from(k) * th).sin();
    }
    (2.0 * a / f64::from(n), 2.0 * b / f64::from(n))
}

const CHAIN: &str = r#"
[stages.rate]
type = "scale"
inputs = ["sim"]
params = { columns = ["gyro_x", "gyro_y", "gyro_z"], to = "deg/h" }

[stages.revolution]
type = "revolution"
inputs = ["rate"]
params = { angle = "inner_angle" }
"#;

#[test]
fn revolutions_carry_the_true_table_angle_through_lost_rows_and_a_cut_end() {
    let mut p = rate_biased(3, 41.0);
    p.delay_s = 0.0;
    // Rows 3000, 3001 (15 s, in the turn [360, 720) deg) and 4321 (21.6 s) are lost.
    p.dropped_rows = vec![3000, 3001, 4321];
    let (out, truth) = run_on(
        &p,
        &format!("{CHAIN}\n[results]\nkeep = [\"revolution\"]\n"),
    );
    let main = result(&out, "revolution");
    let seg = result(&out, "revolution.segments");
    let time = f64s(&main, "time");
    let theta = f64s(&main, "theta");
    // The encoder rounds to 1e-4 deg; nothing else separates theta from the truth.
    for (t, th) in time.iter().zip(&theta) {
        let true_theta = (truth.inner_angle_deg_at(*t) * DEG).rem_euclid(TAU);
        let d = (th - true_theta + TAU / 2.0).rem_euclid(TAU) - TAU / 2.0;
        assert!(d.abs() < 1e-4 * DEG, "t = {t}: {d}");
    }
    // 5 s rest at 0 deg, 2 s ramp to 60 deg/s (60 deg), then 34 s at 60 deg/s: 2100 deg in
    // all. The turn from rest at 0 deg is not entered across a boundary; [360, 720) ..
    // [1440, 1800) are whole and [1800, 2160) is cut by the end of the record.
    let revs = u32s(&seg, "revolution");
    assert_eq!(revs, vec![0, 1, 2, 3]);
    let missing = seg.column("missing_rows").unwrap();
    let missing = missing.as_any().downcast_ref::<UInt64Array>().unwrap();
    assert_eq!(missing.values().iter().sum::<u64>(), 3);
    let rates = f64s(&seg, "mean_rate");
    for r in &rates[1..] {
        assert!((r - 60.0).abs() < 0.01, "{r}");
    }
    assert!(
        out.warnings
            .iter()
            .any(|w| w.contains("in no steady whole revolution") && w.contains("0.01-11.99 s")),
        "{:?}",
        out.warnings
    );
    let last_time = *time.last().unwrap();
    assert!(last_time < 41.0 - 1.0, "the cut last turn is dropped");
}

/// A table at 60 deg/s from the first row whose jitter (0.02 arcsec) is far below the encoder's
/// 1e-4 deg step: its periods repeat exactly until the jitter tips a sample over a step, which
/// moves a crossing by up to a step. Those turns are steady; the encoder floor keeps them, also
/// when `sync` interpolates the angle, where the step no longer shows.
#[test]
fn turns_that_only_the_encoder_rounding_moves_are_steady() {
    let mut p = rate_biased(1028, 1800.0);
    p.pulse_weight_arcsec = [2.33, 0.86, 2.51];
    p.rest_s = 0.0;
    p.spin_up_s = Some(0.0);
    p.delay_s = 0.0039;
    p.table_jitter_arcsec = 0.02;
    p.inner_start_deg = 79.97;
    // The chain with `sync` between the rates and the revolutions.
    let via_sync = CHAIN.replace(
        "inputs = [\"rate\"]\nparams = { angle = \"inner_angle\" }",
        "inputs = [\"sync\"]\nparams = { angle = \"table_angle\" }",
    );
    assert!(via_sync.contains("table_angle"), "{via_sync}");
    let stages = format!(
        r#"{via_sync}
[stages.sync]
type = "sync"
inputs = ["rate"]
params = {{ columns = ["gyro_x", "gyro_y", "gyro_z"], angle = "inner_angle", fallback_delay_s = DELAY }}

[results]
keep = ["revolution"]
"#
    );
    for delay in ["0.0", "0.0039"] {
        let (out, _) = run_on(&p, &stages.replace("DELAY", delay));
        let seg = result(&out, "revolution.segments");
        // 300 turns in 1800 s; the first and the last are cut by the record's ends.
        assert_eq!(seg.num_rows(), 299, "delay {delay}: {:?}", out.warnings);
        assert!(
            !out.warnings
                .iter()
                .any(|w| w.contains("not turned at a steady rate")),
            "{:?}",
            out.warnings
        );
    }
}

#[test]
fn only_revolutions_at_the_steady_rate_are_kept_through_pauses_rate_changes_and_reversals() {
    use crate::kernels::simulate::Segment;
    // The reversed plateau (292 s to the end) is shorter than each 60 deg/s one (90 s).
    let mut p = rate_biased(5, 350.0);
    p.delay_s = 0.0;
    p.rest_s = 2.0;
    // Spin-up at 7.5 deg/s^2 (8 s), a pause, a plateau at 30 deg/s, a reversal.
    p.max_accel_deg_s2 = 7.5;
    p.inner_start_deg = 174.0;
    p.inner_schedule = vec![
        Segment {
            rate_deg_s: 60.0,
            duration_s: 90.0,
        },
        Segment {
            rate_deg_s: 0.0,
            duration_s: 10.0,
        },
        Segment {
            rate_deg_s: 60.0,
            duration_s: 90.0,
        },
        Segment {
            rate_deg_s: 30.0,
            duration_s: 60.0,
        },
        Segment {
            rate_deg_s: -60.0,
            duration_s: 0.0,
        },
    ];
    let (out, truth) = run_on(
        &p,
        &format!("{CHAIN}\n[results]\nkeep = [\"revolution\"]\n"),
    );
    let seg = result(&out, "revolution.segments");
    let starts = f64s(&seg, "start_time");
    let durations = f64s(&seg, "duration");
    let rates = f64s(&seg, "mean_rate");
    // Every kept revolution lies inside a 60 deg/s plateau of the truth and turns at it (the
    // ripple averages out over a whole turn; the encoder's 1e-4 deg rounding is all that is left).
    let plateaus: Vec<(f64, f64)> = truth
        .inner_profile
        .iter()
        .filter(|piece| piece.accel_deg_s2 == 0.0 && (piece.rate0_deg_s - 60.0).abs() < 1e-9)
        .map(|piece| (piece.t_start_s, piece.t_end_s))
        .collect();
    assert_eq!(plateaus.len(), 2, "{:?}", truth.inner_profile);
    for ((t, d), r) in starts.iter().zip(&durations).zip(&rates) {
        assert!(
            plateaus.iter().any(|&(a, b)| *t >= a && t + d <= b + 1e-6),
            "revolution at {t}-{} s is outside the 60 deg/s plateaus {plateaus:?}",
            t + d
        );
        assert!((r - 60.0).abs() < 1e-5, "{r}");
    }
    // Two stretches at 60 deg/s (about 15 revolutions each), the 30 and -60 deg/s ones dropped
    // by name.
    let stretch = u32s(&seg, "stretch");
    let mut distinct = stretch.clone();
    distinct.dedup();
    assert_eq!(distinct.len(), 2, "{stretch:?}");
    assert!(stretch.len() >= 26, "{}", stretch.len());
    let warned = |what: &str| out.warnings.iter().any(|w| w.contains(what));
    assert!(warned("another rate or direction"), "{:?}", out.warnings);
    assert!(
        warned("30.0000 deg/s") && warned("-60.0000 deg/s"),
        "{:?}",
        out.warnings
    );
    assert!(warned("not turned at a steady rate"), "{:?}", out.warnings);
}

#[test]
fn keep_mode_keeps_every_row_with_a_null_revolution_outside_whole_turns() {
    // 5 s rest, 2 s ramp, then 5 whole revolutions: a steady stretch needs 3.
    let mut p = rate_biased(4, 40.0);
    p.delay_s = 0.0;
    let stages = CHAIN.replace(
        "params = { angle = \"inner_angle\" }",
        "params = { angle = \"inner_angle\", incomplete = \"keep\" }",
    );
    let (out, _) = run_on(
        &p,
        &format!("{stages}\n[results]\nkeep = [\"revolution\"]\n"),
    );
    let main = result(&out, "revolution");
    assert_eq!(main.num_rows(), 8000);
    let rev = main.column("revolution").unwrap();
    assert!(rev.null_count() > 1000, "rest and partial turns are null");
}

fn fit_chain(harmonics: &str, extra: &str) -> String {
    format!(
        r#"{CHAIN}
[stages.spectrum]
type = "spectrum"
inputs = ["revolution"]
params = {{ columns = ["gyro_x", "gyro_y", "gyro_z"] {extra} }}

[stages.harmonic_fit]
type = "harmonic_fit"
inputs = ["revolution", "spectrum"]
params = {{ columns = ["gyro_x", "gyro_y", "gyro_z"], harmonics = {harmonics} }}

[results]
keep = ["spectrum"]
"#
    )
}

#[test]
fn harmonic_amplitudes_and_phases_are_recovered_within_their_errors() {
    // 100 revolutions. Tolerance (methods.md 5): 1 % of the amplitude + 3 sigma, sigma the
    // reported standard error (batch means over 32 blocks: itself uncertain by ~13 %).
    let mut p = rate_biased(11, 610.0);
    p.delay_s = 0.0;
    let (out, truth) = run_on(&p, &fit_chain("[1, 2, 3, 4, 5, 6, 8, 10, 12]", ""));
    let c = result(&out, "harmonic_fit.coefficients");
    let (ch, k) = (strings(&c, "channel"), u32s(&c, "k"));
    let (a, b) = (f64s(&c, "a"), f64s(&c, "b"));
    let (ae, be) = (f64s(&c, "a_err"), f64s(&c, "b_err"));
    let mut z = Vec::new();
    for i in 0..ch.len() {
        if k[i] == 0 {
            continue;
        }
        let g = ["gyro_x", "gyro_y", "gyro_z"]
            .iter()
            .position(|n| *n == ch[i])
            .unwrap();
        let (ea, eb) = expected_coefficients(&truth, g, k[i]);
        let amp = ea.hypot(eb);
        for (got, want, err) in [(a[i], ea, ae[i]), (b[i], eb, be[i])] {
            assert!(err.is_finite() && err > 0.0);
            assert!(
                (got - want).abs() < 0.01 * amp + 3.0 * err,
                "{} k={}: {got} vs {want} +- {err}",
                ch[i],
                k[i]
            );
            z.push((got - want) / err);
        }
    }
    // The errors are honest: the z-scores of 54 coefficients scatter with a std near 1
    // (chi-square with 54 dof: 1 +- 0.1; bounds wide enough for the 13 % scatter of the SEs).
    let rms = (z.iter().map(|v| v * v).sum::<f64>() / z.len() as f64).sqrt();
    assert!((0.6..1.5).contains(&rms), "z rms {rms}");
}

#[test]
fn the_spectrum_selects_the_lines_above_its_floor_and_no_others() {
    let mut p = rate_biased(12, 200.0);
    p.delay_s = 0.0;
    let (out, truth) = run_on(&p, &fit_chain("\"auto\"", ""));
    let s = result(&out, "spectrum");
    let (ch, k) = (strings(&s, "channel"), u32s(&s, "k"));
    let (amp, thr) = (f64s(&s, "amplitude"), f64s(&s, "threshold"));
    let sel = s.column("selected").unwrap();
    let sel = sel.as_any().downcast_ref::<BooleanArray>().unwrap();
    let mut selected = 0;
    for i in 0..ch.len() {
        let g = ["gyro_x", "gyro_y", "gyro_z"]
            .iter()
            .position(|n| *n == ch[i])
            .unwrap();
        let (ea, eb) = expected_coefficients(&truth, g, k[i]);
        let truth_amp = ea.hypot(eb);
        // The floor is the median of ~19 noise bins, the threshold 5x it; a line at twice the
        // threshold is found with near certainty, one below a fifth of it is noise.
        if truth_amp > 2.0 * thr[i] {
            assert!(
                sel.value(i),
                "{} k={} ({truth_amp} vs {})",
                ch[i],
                k[i],
                thr[i]
            );
        }
        if sel.value(i) {
            selected += 1;
            assert!(
                truth_amp > 0.2 * thr[i],
                "{} k={} selected: {} but truth {truth_amp}",
                ch[i],
                k[i],
                amp[i]
            );
        }
    }
    assert!(selected >= 3, "at least the Earth-rate line on each gyro");
    let c = result(&out, "harmonic_fit.coefficients");
    assert_eq!(c.num_rows(), selected + 3);
}

#[test]
fn residual_has_no_line_left_at_the_fitted_harmonics() {
    let mut p = rate_biased(13, 200.0);
    p.delay_s = 0.0;
    let stages = format!(
        "{}\n[stages.after]\ntype = \"spectrum\"\ninputs = [\"harmonic_fit.residual\"]\nparams = {{ columns = [\"gyro_x\", \"gyro_y\", \"gyro_z\"] }}\n",
        fit_chain("[1, 2, 3]", "")
    )
    .replace("keep = [\"spectrum\"]", "keep = [\"spectrum\", \"after\"]");
    let (out, _) = run_on(&p, &stages);
    let before = result(&out, "spectrum");
    let after = result(&out, "after");
    let (k, amp_b, amp_a, thr) = (
        u32s(&before, "k"),
        f64s(&before, "amplitude"),
        f64s(&after, "amplitude"),
        f64s(&after, "threshold"),
    );
    // Resampling by linear interpolation leaves an error of at most h^2/8 |f''| per point,
    // h = 2 pi / 1200 rad between samples; removing lines of amplitude A_k changes it by at
    // most h^2/8 sum k^2 A_k, which bounds the change of any other bin.
    let h = TAU / 1200.0;
    let removed: f64 = (0..k.len())
        .filter(|&i| k[i] <= 3)
        .map(|i| f64::from(k[i] * k[i]) * amp_b[i])
        .sum();
    let bound = h * h / 8.0 * removed;
    for i in 0..k.len() {
        if k[i] <= 3 {
            // Removed down to the noise: the global fit over 33 revolutions leaves at most a few
            // noise amplitudes of 20 revolutions.
            assert!(
                amp_a[i] < thr[i] / 5.0 * 3.0,
                "k={} {} -> {} (thr {})",
                k[i],
                amp_b[i],
                amp_a[i],
                thr[i]
            );
        } else {
            assert!(
                (amp_a[i] - amp_b[i]).abs() <= bound,
                "k={} changed {} -> {} (bound {bound})",
                k[i],
                amp_b[i],
                amp_a[i]
            );
        }
    }
}

#[test]
fn per_revolution_and_window_modes_remove_the_lines_and_report_the_dof_factor() {
    let mut p = rate_biased(14, 150.0);
    p.delay_s = 0.0;
    for mode in ["\"per_revolution\"", "{ window_revolutions = 5 }"] {
        let stages = fit_chain("[1, 2]", "").replace(
            "harmonics = [1, 2] }",
            &format!("harmonics = [1, 2], mode = {mode} }}"),
        );
        let (out, _) = run_on(&p, &stages);
        if mode.contains("per_rev") {
            assert!(
                out.warnings.iter().any(|w| w.contains("multiply its N by")),
                "{:?}",
                out.warnings
            );
        }
        assert!(result(&out, "harmonic_fit").num_rows() > 20_000);
    }
}

#[test]
fn auto_without_a_spectrum_and_unknown_modes_are_plan_errors() {
    let p = rate_biased(1, 20.0);
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("p.toml");
    let sim = toml::to_string(&p).unwrap();
    std::fs::write(
        &file,
        format!(
            "version = 1\n[stages.sim]\ntype = \"simulate\"\n[stages.sim.params]\n{sim}\n{CHAIN}\n[stages.fit]\ntype = \"harmonic_fit\"\ninputs = [\"revolution\"]\nparams = {{ columns = [\"gyro_x\"], mode = \"sliding\" }}\n[stages.fit2]\ntype = \"harmonic_fit\"\ninputs = [\"revolution\"]\nparams = {{ columns = [\"gyro_x\"] }}\n"
        ),
    )
    .unwrap();
    let e = prepare(&file, &[], &crate::builtin_registry(), false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("found \"sliding\""), "{e}");
    assert!(e.contains("add it as the second input"), "{e}");
}
