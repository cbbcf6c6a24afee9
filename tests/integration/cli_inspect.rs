//! `sagnac inspect` through the binary on short simulated recordings: the JSON against the
//! simulation truth (segment kinds, boundary times, plateau rates, gaps, the delay's
//! observability, the same decision as `sync`), the text form, CSV, and bad input.
//!
//! Boundary tolerance: 3 samples. The kernel's change-point fit moves a corner by at most
//! `m = (180 sigma^2 / (a dt^2 / 2)^2)^(1/5)` rows (see the motion kernel's tests), which for
//! these 30 deg/s^2 ramps and 1e-4 deg rounding (sigma^2 = q^2 / 12) is one row, plus one for
//! the row at the corner that fits both sides and one for a lost row there. The simulated
//! angle lags by the delay, so a corner at `t` shows at `t + delay`.

use std::path::{Path, PathBuf};

use parquet::arrow::arrow_reader::{ArrowReaderMetadata, ArrowReaderOptions};
use sagnac_stages::kernels::simulate::Truth;
use serde_json::Value;

use super::common::{sagnac, write};

const FS: f64 = 200.0;
const BOUNDARY_TOL_S: f64 = 3.0 / FS;

/// `sagnac simulate --preset PRESET --out NAME --set ...` in `dir`.
fn simulate(dir: &Path, name: &str, preset: &str, sets: &[&str]) -> PathBuf {
    let mut args = vec!["simulate", "--preset", preset, "--out", name];
    for s in sets {
        args.extend_from_slice(&["--set", s]);
    }
    let o = sagnac(dir, &args);
    assert_eq!(o.code, 0, "simulate failed: {}", o.stderr);
    dir.join(name)
}

/// The truth a simulated Parquet file carries in its metadata.
fn truth(path: &Path) -> Truth {
    let file = std::fs::File::open(path).unwrap();
    let md = ArrowReaderMetadata::load(&file, ArrowReaderOptions::new()).unwrap();
    serde_json::from_str(&md.schema().metadata()["truth"]).unwrap()
}

/// `sagnac inspect FILE --format json [extra]`: stdout must be exactly one JSON object.
fn inspect_json(dir: &Path, file: &str, extra: &[&str]) -> Value {
    let mut args = vec!["inspect", file, "--format", "json"];
    args.extend_from_slice(extra);
    let o = sagnac(dir, &args);
    assert_eq!(o.code, 0, "{}", o.stderr);
    assert!(
        o.stderr.is_empty(),
        "json mode writes only stdout: {}",
        o.stderr
    );
    serde_json::from_str(&o.stdout).expect("stdout is one JSON document")
}

fn segments(report: &Value) -> &[Value] {
    report["inner"]["segments"].as_array().unwrap()
}

fn kinds(report: &Value) -> Vec<&str> {
    segments(report)
        .iter()
        .map(|s| s["kind"].as_str().unwrap())
        .collect()
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("{v} is not a number"))
}

/// Each segment starts where its profile piece does (one segment per piece: rest, ramps and
/// holds), and each rest or plateau has the piece's rate. The plateau rate's tolerance: the
/// least-squares slope over `T` moves by at most `1.5 e / T` for an angle error bounded by
/// `e / 2`: rounding (`q`) plus the rate ripple (`2 sum rho_k / k` rad peak to peak).
fn check_against_truth(report: &Value, truth: &Truth) {
    let segs = segments(report);
    let pieces = &truth.inner_profile;
    assert_eq!(segs.len(), pieces.len(), "{segs:#?}\n{pieces:#?}");
    let ripple: f64 = truth
        .rate_ripple
        .iter()
        .map(|r| r.rho / f64::from(r.k))
        .sum::<f64>()
        .to_degrees();
    for (i, (s, p)) in segs.iter().zip(pieces).enumerate() {
        if i > 0 {
            let want = p.t_start_s + truth.delay_s;
            // Each row lost next to the corner moves the first row after it by one more.
            let lost_near = truth
                .dropped_rows
                .iter()
                .filter(|&&k| ((k + 1) as f64 / FS - want).abs() <= 2.0 * BOUNDARY_TOL_S)
                .count();
            let tol = BOUNDARY_TOL_S + lost_near as f64 / FS;
            let got = num(&s["start_s"]);
            assert!(
                (got - want).abs() <= tol,
                "segment {i} starts at {got} s, the profile at {want} s (tolerance {tol} s)"
            );
        }
        if p.accel_deg_s2 == 0.0 {
            let span = num(&s["duration_s"]) - 0.4;
            let tol = 1.5 * (truth.encoder_resolution_deg + 2.0 * ripple) / span;
            let got = num(&s["mean_rate_deg_s"]);
            assert!(
                (got - p.rate0_deg_s).abs() <= tol,
                "segment {i}: {got} deg/s, the profile {} (tolerance {tol})",
                p.rate0_deg_s
            );
        } else {
            let a = num(&s["accel_deg_s2"]);
            // The end rates are the neighbours' (exact to the tolerance above); the duration
            // is known to two boundary tolerances.
            let duration = num(&s["duration_s"]);
            let tol = p.accel_deg_s2.abs() * 2.0 * BOUNDARY_TOL_S / duration;
            assert!(
                (a - p.accel_deg_s2).abs() <= tol,
                "ramp {i}: {a} deg/s^2, the profile {}",
                p.accel_deg_s2
            );
        }
    }
}

#[test]
fn spin_up_record_matches_its_truth() {
    let dir = tempfile::tempdir().unwrap();
    let path = simulate(
        dir.path(),
        "rec.parquet",
        "rate_biased",
        &[
            "duration_s=180",
            "accelerometers=false",
            "inner_start_deg=174",
        ],
    );
    let truth = truth(&path);
    let r = inspect_json(dir.path(), "rec.parquet", &[]);
    assert_eq!(r["file"], "rec.parquet");
    assert_eq!(r["format"], "parquet");
    assert_eq!(r["rows"], 36_000);
    assert!((num(&r["time"]["duration_s"]) - 180.0).abs() < 1e-9);
    assert_eq!(r["sample_rate"]["hz"], 200.0);
    assert_eq!(r["sample_rate"]["source"], "metadata");
    assert!((num(&r["sample_rate"]["measured_hz"]) - 200.0).abs() < 1e-6);
    assert_eq!(r["gaps"]["count"], 0);
    // Columns with their Arrow types and units; metadata with the truth only summarised.
    let cols = r["columns"].as_array().unwrap();
    let col = |n: &str| cols.iter().find(|c| c["name"] == n).unwrap();
    assert_eq!(col("time")["unit"], "s");
    assert_eq!(col("gyro_x")["type"], "Int64");
    assert_eq!(col("gyro_x")["unit"], "pulse");
    assert_eq!(col("inner_angle")["unit"], "deg");
    assert!(cols.iter().all(|c| c["name"] != "acc_x"));
    assert_eq!(r["metadata"]["mode"], "rate_biased");
    assert_eq!(r["metadata"]["sample_rate_hz"], "200");
    let note = r["metadata"]["truth"].as_str().unwrap();
    assert!(
        note.len() < 100 && note.contains("simulation truth"),
        "{note}"
    );
    let t = &r["simulation_truth"];
    assert!(t["bytes"].as_u64().unwrap() > 1000);
    assert_eq!(t["delay_s"], truth.delay_s);
    assert_eq!(t["rows_written"], 36_000);
    assert_eq!(t["dropped_rows"], 0);

    assert_eq!(kinds(&r), ["rest", "accelerating", "plateau"]);
    check_against_truth(&r, &truth);
    assert_eq!(r["inner"]["reversals"], 0);
    assert_eq!(r["inner"]["column"], "inner_angle");
    // The outer axis is locked: one rest segment.
    let outer = r["outer"]["segments"].as_array().unwrap();
    assert_eq!(outer.len(), 1);
    assert_eq!(outer[0]["kind"], "rest");
    assert_eq!(r["delay"]["observable"], true);
    assert!(r["delay"]["reason"].is_null());
}

#[test]
fn pause_and_reversals_are_segments() {
    let dir = tempfile::tempdir().unwrap();
    let schedule = "inner_schedule=[{rate_deg_s = 30.0, duration_s = 20.0}, \
                    {rate_deg_s = 0.0, duration_s = 5.0}, {rate_deg_s = -20.0, duration_s = 20.0}, \
                    {rate_deg_s = 40.0, duration_s = 0.0}]";
    let path = simulate(
        dir.path(),
        "rev.parquet",
        "rate_biased",
        &[
            "duration_s=90",
            "accelerometers=false",
            "rest_s=3",
            schedule,
        ],
    );
    let truth = truth(&path);
    let r = inspect_json(dir.path(), "rev.parquet", &[]);
    assert_eq!(
        kinds(&r),
        [
            "rest",
            "accelerating",
            "plateau",
            "decelerating",
            "rest",
            "accelerating",
            "plateau",
            "reversal",
            "plateau"
        ]
    );
    check_against_truth(&r, &truth);
    assert_eq!(r["inner"]["reversals"], 2);
    assert_eq!(r["delay"]["observable"], true);
}

#[test]
fn lost_rows_are_counted_exactly_and_do_not_move_the_segments() {
    let dir = tempfile::tempdir().unwrap();
    let path = simulate(
        dir.path(),
        "gaps.parquet",
        "rate_biased",
        &[
            "duration_s=120",
            "accelerometers=false",
            "dropped_rows=[1000, 1001, 1002, 1399, 5000, 12000]",
            "drop_rate_per_hour=150",
            "seed=3",
        ],
    );
    let truth = truth(&path);
    let dropped = &truth.dropped_rows;
    assert!(dropped.len() > 6, "{dropped:?}");
    // A gap is a run of consecutive lost rows.
    let runs = 1 + dropped.windows(2).filter(|w| w[1] != w[0] + 1).count();
    let r = inspect_json(dir.path(), "gaps.parquet", &[]);
    let g = &r["gaps"];
    assert_eq!(g["count"], runs);
    assert_eq!(g["lost_rows"], dropped.len());
    assert_eq!(r["rows"], truth.rows_written);
    // The first gap: after generated row 999 (t = 1000 / fs), the next row is generated row 1003.
    let first = &g["first"][0];
    assert_eq!(first["row"], 1000);
    assert!((num(&first["from_s"]) - 1000.0 / FS).abs() < 1e-9);
    assert!((num(&first["to_s"]) - 1004.0 / FS).abs() < 1e-9);
    assert_eq!(first["lost_rows"], 3);
    assert!(g["first"].as_array().unwrap().len() <= 5);
    assert!(
        r["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .any(|w| w.as_str().unwrap().contains(&format!("{runs} gaps"))),
        "{}",
        r["warnings"]
    );
    assert_eq!(kinds(&r), ["rest", "accelerating", "plateau"]);
    check_against_truth(&r, &truth);
    assert_eq!(r["delay"]["observable"], true);
}

#[test]
fn a_record_at_rest_says_why_the_delay_is_not_observable() {
    let dir = tempfile::tempdir().unwrap();
    simulate(
        dir.path(),
        "rest.parquet",
        "dithered",
        &[
            "duration_s=120",
            "accelerometers=false",
            "encoder_noise_deg=5e-4",
        ],
    );
    let r = inspect_json(dir.path(), "rest.parquet", &[]);
    assert_eq!(kinds(&r), ["rest"]);
    let d = &r["delay"];
    assert_eq!(d["observable"], false);
    let reason = d["reason"].as_str().unwrap();
    assert!(
        reason.contains("the table rate never changes")
            && reason.contains("at rest throughout")
            && reason.contains("delay = SECONDS"),
        "{reason}"
    );
    assert!(num(&d["rate_change_deg_s"]) < num(&d["threshold_deg_s"]));
    // The terminal says it too.
    let o = sagnac(dir.path(), &["inspect", "rest.parquet"]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    assert!(
        o.stdout
            .contains("NOT observable: the table rate never changes"),
        "{}",
        o.stdout
    );
}

/// The delay table `sync` writes for `file`, through a read -> scale -> sync pipeline.
fn sync_delay(dir: &Path, file: &str) -> Value {
    let pipeline = "version = 1\n\
        [stages.read]\ntype = \"read\"\nparams = { path = \"${input}\" }\n\
        [stages.scale]\ntype = \"scale\"\ninputs = [\"read\"]\n\
        params = { columns = [\"gyro_x\", \"gyro_y\", \"gyro_z\"], to = \"deg/h\" }\n\
        [stages.sync]\ntype = \"sync\"\ninputs = [\"scale\"]\nparams = { fallback_delay_s = 0.0 }\n\
        [results]\nkeep = [\"sync.delay\"]\n";
    write(dir, "sync.toml", pipeline);
    let out = format!("out-{file}");
    let o = sagnac(
        dir,
        &[
            "run",
            "sync.toml",
            "-i",
            file,
            "-o",
            &out,
            "--format",
            "json",
        ],
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    let s: Value = serde_json::from_str(&o.stdout).unwrap();
    s["results"]["sync.delay"][0].clone()
}

#[test]
fn inspect_and_sync_decide_alike() {
    let dir = tempfile::tempdir().unwrap();
    simulate(
        dir.path(),
        "spin.parquet",
        "rate_biased",
        &[
            "duration_s=60",
            "accelerometers=false",
            "dropped_rows=[3000]",
        ],
    );
    // After the rest the table creeps at 0.02 deg/s: a rate change, but too small. A table at
    // rest throughout is not observable either, and `sync` goes on with the given delay.
    simulate(
        dir.path(),
        "rest.parquet",
        "dithered",
        &["duration_s=60", "accelerometers=false"],
    );
    simulate(
        dir.path(),
        "slow.parquet",
        "dithered",
        &[
            "duration_s=60",
            "accelerometers=false",
            "inner_rate_deg_s=0.02",
        ],
    );
    for (file, observable) in [
        ("spin.parquet", true),
        ("slow.parquet", false),
        ("rest.parquet", false),
    ] {
        let r = inspect_json(dir.path(), file, &[]);
        let d = sync_delay(dir.path(), file);
        assert_eq!(r["delay"]["observable"], observable, "{file}");
        assert_eq!(d["observable"], observable, "{file}: {d}");
        assert_eq!(
            r["delay"]["rate_change_deg_s"], d["rate_change_deg_s"],
            "{file}"
        );
        assert_eq!(
            r["delay"]["rate_noise_deg_s"], d["rate_noise_deg_s"],
            "{file}"
        );
        if !observable {
            let reason = r["delay"]["reason"].as_str().unwrap();
            let why = if file == "rest.parquet" {
                "never changes"
            } else {
                "changes too little"
            };
            assert!(reason.contains(why), "{file}: {reason}");
            assert_eq!(d["applied_from"], "given", "{file}: {d}");
        }
    }
}

#[test]
fn csv_recordings_are_inspected_like_parquet() {
    let dir = tempfile::tempdir().unwrap();
    let sets = ["duration_s=40", "accelerometers=false", "seed=2"];
    simulate(dir.path(), "rec.csv", "rate_biased", &sets);
    simulate(dir.path(), "rec.parquet", "rate_biased", &sets);
    let csv = inspect_json(dir.path(), "rec.csv", &[]);
    let pq = inspect_json(dir.path(), "rec.parquet", &[]);
    assert_eq!(csv["format"], "csv");
    assert_eq!(csv["metadata"], serde_json::json!({}));
    assert!(csv["simulation_truth"].is_null());
    assert_eq!(csv["sample_rate"]["source"], "estimated");
    assert_eq!(csv["sample_rate"]["hz"], 200.0);
    assert!(
        csv["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .any(|w| w.as_str().unwrap().contains("estimated 200 Hz")),
        "{}",
        csv["warnings"]
    );
    // The same angles give the same segments.
    assert_eq!(csv["rows"], pq["rows"]);
    assert_eq!(csv["inner"]["segments"], pq["inner"]["segments"]);
    assert_eq!(csv["delay"], pq["delay"]);
}

#[test]
fn text_output_is_an_aligned_table() {
    let dir = tempfile::tempdir().unwrap();
    simulate(
        dir.path(),
        "rec.parquet",
        "rate_biased",
        &["duration_s=30", "accelerometers=false"],
    );
    let o = sagnac(dir.path(), &["inspect", "rec.parquet"]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    let out = &o.stdout;
    for want in [
        "rec.parquet (parquet, 6000 rows)",
        "200 Hz (from the file metadata)",
        "gaps      none",
        "gyro_x",
        "truth: (",
        "inner_angle [deg]: 3 segments, 0 reversals",
        "delay     observable",
    ] {
        assert!(out.contains(want), "`{want}` missing in:\n{out}");
    }
    // The segment table: a header and one line per segment, the time columns aligned.
    let lines: Vec<&str> = out.lines().collect();
    let h = lines
        .iter()
        .position(|l| l.trim_start().starts_with("kind "))
        .unwrap();
    let header = lines[h];
    let end = header.find("end [s]").unwrap() + "end [s]".len();
    for (i, kind) in ["rest", "accelerating", "plateau"].iter().enumerate() {
        let line = lines[h + 1 + i];
        assert!(line.trim_start().starts_with(kind), "{line}");
        // Right-aligned: each end time finishes under its header.
        assert!(
            line.as_bytes()[end - 1].is_ascii_digit(),
            "{line}\n{header}"
        );
        assert_eq!(line.as_bytes().get(end), Some(&b' '), "{line}\n{header}");
    }
}

#[test]
fn bad_input_is_a_clear_error_with_its_exit_code() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let run = |args: &[&str]| {
        let o = sagnac(d, args);
        assert!(!o.stderr.contains("panicked"), "{}", o.stderr);
        assert!(o.stdout.is_empty(), "{}", o.stdout);
        o
    };
    let o = run(&["inspect", "nope.parquet"]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("nope.parquet does not exist"),
        "{}",
        o.stderr
    );

    write(d, "junk.parquet", "this is not parquet");
    let o = run(&["inspect", "junk.parquet", "--format", "json"]);
    assert_eq!(o.code, 1);
    assert!(
        o.stderr
            .contains("junk.parquet is not a readable Parquet file"),
        "{}",
        o.stderr
    );

    write(d, "rec.dat", "time,inner_angle\n0,1\n");
    let o = run(&["inspect", "rec.dat"]);
    assert_eq!(o.code, 1);
    assert!(
        o.stderr.contains("cannot tell the format") && o.stderr.contains("rec.dat"),
        "{}",
        o.stderr
    );

    write(
        d,
        "notime.csv",
        "t,inner_angle\n0.005,1\n0.010,1\n0.015,1\n",
    );
    let o = run(&["inspect", "notime.csv"]);
    assert_eq!(o.code, 1);
    assert!(
        o.stderr.contains("notime.csv has no time column `time`") && o.stderr.contains("--time"),
        "{}",
        o.stderr
    );
    // Named on the command line and absent: a command-line error.
    let o = run(&["inspect", "notime.csv", "--time", "zeit"]);
    assert_eq!(o.code, 2, "{}", o.stderr);
    // The right name works.
    let r = inspect_json(d, "notime.csv", &["--time", "t"]);
    assert_eq!(r["rows"], 3);
    assert_eq!(kinds(&r), ["rest"]);
    let reason = r["delay"]["reason"].as_str().unwrap();
    assert!(reason.contains("3 rows are too few"), "{reason}");
    // A column without a unit is taken in degrees, with a warning.
    write(d, "az.csv", "time,azimuth\n0.005,10\n0.010,10\n0.015,10\n");
    let r = inspect_json(d, "az.csv", &["--angle", "azimuth"]);
    assert_eq!(r["inner"]["unit"], "deg");
    assert!(
        r["warnings"].as_array().unwrap().iter().any(|w| w
            .as_str()
            .unwrap()
            .contains("no unit for `azimuth`; taken as deg")),
        "{}",
        r["warnings"]
    );

    let o = run(&["inspect", "notime.csv", "--time", "t", "--angle", "azimuth"]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("no column `azimuth`") && o.stderr.contains("inner_angle"),
        "{}",
        o.stderr
    );

    write(
        d,
        "back.csv",
        "time,inner_angle\n0.005,1\n0.004,1\n0.015,1\n",
    );
    let o = run(&["inspect", "back.csv"]);
    assert_eq!(o.code, 1);
    assert!(
        o.stderr.contains("back.csv") && o.stderr.contains("does not increase"),
        "{}",
        o.stderr
    );

    // Cut short: the footer is gone.
    let good = simulate(
        d,
        "good.parquet",
        "dithered",
        &["duration_s=5", "accelerometers=false"],
    );
    let bytes = std::fs::read(good).unwrap();
    std::fs::write(d.join("cut.parquet"), &bytes[..bytes.len() / 2]).unwrap();
    let o = run(&["inspect", "cut.parquet"]);
    assert_eq!(o.code, 1);
    assert!(o.stderr.contains("cut.parquet"), "{}", o.stderr);

    // One row: no sample rate can be estimated, `--sample-rate` gives it.
    write(d, "one.csv", "time,inner_angle\n0.005,10\n");
    let o = run(&["inspect", "one.csv"]);
    assert_eq!(o.code, 1);
    assert!(
        o.stderr
            .contains("cannot estimate the sample rate of one.csv")
            && o.stderr.contains("--sample-rate HZ"),
        "{}",
        o.stderr
    );
    let r = inspect_json(d, "one.csv", &["--sample-rate", "200"]);
    assert_eq!(r["sample_rate"]["source"], "command line");
    assert_eq!(kinds(&r), ["rest"]);
    let o = run(&["inspect", "one.csv", "--sample-rate", "0"]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("--sample-rate"), "{}", o.stderr);
    // A directory, a column that is not an angle, and a NaN angle.
    let o = run(&["inspect", "."]);
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("is not a file"), "{}", o.stderr);
    let o = run(&["inspect", "notime.csv", "--time", "t", "--angle", "t"]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("has unit `s`, not an angle"),
        "{}",
        o.stderr
    );
    write(
        d,
        "nan.csv",
        "time,inner_angle\n0.005,10\n0.010,nan\n0.015,3\n",
    );
    let o = run(&["inspect", "nan.csv"]);
    assert_eq!(o.code, 1);
    assert!(
        o.stderr.contains("nan.csv: `inner_angle` is NaN at row 1"),
        "{}",
        o.stderr
    );

    // A file without a turntable angle is still inspected (no motion, no delay).
    write(d, "imu.csv", "time,gyro_x\n0.005,1\n0.010,2\n0.015,3\n");
    let r = inspect_json(d, "imu.csv", &[]);
    assert!(r["inner"].is_null() && r["outer"].is_null() && r["delay"].is_null());
}
