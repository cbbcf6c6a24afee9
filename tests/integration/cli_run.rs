//! Running recipes through the binary: results on disk, the JSON summary, batches, failures.

use std::path::Path;

use serde_json::Value;

use super::common::{recipe_path, sagnac, simulated_recording, write};

fn recipe() -> String {
    recipe_path("arw_dithered.toml")
}

/// `sagnac run <recipe> -i <input> -o <out> [extra] --format json`: the printed summary.
fn run_json(dir: &Path, input: &str, out: &str, extra: &[&str]) -> Value {
    let recipe = recipe();
    let mut args = vec!["run", recipe.as_str(), "-i", input, "-o", out];
    args.extend_from_slice(extra);
    args.extend_from_slice(&["--format", "json"]);
    let o = sagnac(dir, &args);
    assert_eq!(o.code, 0, "{}", o.stderr);
    serde_json::from_str(&o.stdout).expect("stdout is one JSON document")
}

fn summary(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

#[test]
fn dithered_recipe_writes_parquet_results_and_a_summary() {
    let dir = tempfile::tempdir().unwrap();
    simulated_recording(dir.path(), "rec.parquet", &["duration_s=1800", "seed=3"]);
    let before = std::fs::read(dir.path().join("rec.parquet")).unwrap();
    let o = sagnac(
        dir.path(),
        &["run", &recipe(), "--input", "rec.parquet", "--out", "out"],
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    assert!(o.stdout.contains("N [deg/sqrt(h)]"), "{}", o.stdout);
    let out = dir.path().join("out");
    for f in [
        "fit.parquet",
        "fit.curve.parquet",
        "adev.parquet",
        "summary.json",
    ] {
        assert!(out.join(f).is_file(), "missing {f}");
    }
    let s = summary(&out);
    assert_eq!(s["inputs"][0], "rec.parquet");
    let fit = s["results"]["fit"].as_array().unwrap();
    assert_eq!(fit.len(), 3);
    assert_eq!(fit[0]["channel"], "gyro_x");
    assert!(fit[0]["N"].as_f64().unwrap() > 0.0);
    assert!(s["results"]["adev"].as_array().unwrap().len() > 5);
    // The input is never touched.
    assert_eq!(
        before,
        std::fs::read(dir.path().join("rec.parquet")).unwrap()
    );
}

#[test]
fn json_format_prints_exactly_the_summary() {
    let dir = tempfile::tempdir().unwrap();
    simulated_recording(dir.path(), "rec.parquet", &["duration_s=1800"]);
    let printed = run_json(dir.path(), "rec.parquet", "out", &[]);
    assert_eq!(printed, summary(&dir.path().join("out")));
    assert_eq!(printed["pipeline"], recipe());
}

#[test]
fn batch_runs_every_file_and_reports_the_bad_one() {
    let dir = tempfile::tempdir().unwrap();
    simulated_recording(dir.path(), "a.parquet", &["duration_s=1800", "seed=1"]);
    simulated_recording(dir.path(), "b.parquet", &["duration_s=1800", "seed=2"]);
    write(dir.path(), "c.parquet", "this is not parquet");
    let o = sagnac(
        dir.path(),
        &[
            "run",
            &recipe(),
            "--input",
            "*.parquet",
            "--out",
            "out",
            "--format",
            "json",
        ],
    );
    assert_eq!(o.code, 1, "{}", o.stderr);
    let s: Value = serde_json::from_str(&o.stdout).unwrap();
    let files = s["files"].as_array().unwrap();
    assert_eq!(files.len(), 3);
    assert_eq!(files[0]["status"], "ok");
    assert_eq!(files[1]["status"], "ok");
    assert_eq!(files[2]["status"], "failed");
    assert!(
        files[2]["error"].as_str().unwrap().contains("c.parquet"),
        "{}",
        files[2]["error"]
    );
    assert!(dir.path().join("out/a/fit.parquet").is_file());
    assert!(dir.path().join("out/b/fit.parquet").is_file());
    assert!(!dir.path().join("out/c").exists());
    assert!(
        o.stderr.contains("1 of 3 input files failed"),
        "{}",
        o.stderr
    );

    // The batch gives the same numbers as the files one by one.
    let single = run_json(dir.path(), "b.parquet", "single", &[]);
    assert_eq!(single["results"], files[1]["results"]);
}

#[test]
fn thread_count_does_not_change_results() {
    let dir = tempfile::tempdir().unwrap();
    simulated_recording(dir.path(), "rec.parquet", &["duration_s=1800"]);
    let a = run_json(dir.path(), "rec.parquet", "o1", &["--threads", "1"]);
    let b = run_json(dir.path(), "rec.parquet", "o2", &["--threads", "2"]);
    assert_eq!(a["results"], b["results"]);
}

#[test]
fn a_failed_run_leaves_no_results() {
    let dir = tempfile::tempdir().unwrap();
    // 3 s of data, with a lost row: less than the Allan analysis needs.
    simulated_recording(
        dir.path(),
        "short.parquet",
        &["duration_s=3", "dropped_rows=[100]"],
    );
    let o = sagnac(
        dir.path(),
        &["run", &recipe(), "-i", "short.parquet", "-o", "out"],
    );
    assert_eq!(o.code, 1, "{}{}", o.stdout, o.stderr);
    assert!(o.stderr.contains("stage `"), "{}", o.stderr);
    // What the stages said before the failure is printed with it, before the error.
    let warned = o.stderr.find("warning: gaps: 1 gaps (1 rows lost)");
    let failed = o.stderr.find("stage `");
    assert!(warned.is_some() && warned < failed, "{}", o.stderr);
    assert!(!dir.path().join("out").exists());
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().contains("sagnac-tmp"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
}

/// In a batch, a file that fails prints what its stages said before it failed, named by the
/// file and ahead of its error, and keeps it in the summary; the other file completes.
#[test]
fn a_failed_file_of_a_batch_keeps_its_warnings() {
    let dir = tempfile::tempdir().unwrap();
    simulated_recording(
        dir.path(),
        "short.parquet",
        &["duration_s=3", "dropped_rows=[100]"],
    );
    simulated_recording(dir.path(), "rec.parquet", &["duration_s=1800"]);
    let o = sagnac(
        dir.path(),
        &[
            "run",
            &recipe(),
            "-i",
            "short.parquet",
            "-i",
            "rec.parquet",
            "-o",
            "out",
        ],
    );
    assert_eq!(o.code, 1, "{}{}", o.stdout, o.stderr);
    let warned = o
        .stderr
        .find("warning: short.parquet: gaps: 1 gaps (1 rows lost)");
    let failed = o.stderr.find("error: short.parquet:");
    assert!(warned.is_some() && warned < failed, "{}", o.stderr);
    assert!(o.stdout.contains("rec.parquet: ok"), "{}", o.stdout);
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("out/summary.json")).unwrap(),
    )
    .unwrap();
    let short = summary["files"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["status"] == "failed")
        .expect("the failed file");
    assert!(
        short["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .any(|w| w.as_str().unwrap().starts_with("gaps: 1 gaps")),
        "{short}"
    );
}

#[test]
fn an_existing_directory_that_is_not_ours_is_not_replaced() {
    let dir = tempfile::tempdir().unwrap();
    simulated_recording(dir.path(), "rec.parquet", &["duration_s=1800"]);
    std::fs::create_dir(dir.path().join("mine")).unwrap();
    write(&dir.path().join("mine"), "notes.txt", "keep me");
    let o = sagnac(
        dir.path(),
        &["run", &recipe(), "-i", "rec.parquet", "-o", "mine"],
    );
    assert_eq!(o.code, 1);
    assert!(
        o.stderr.contains("not a sagnac result directory"),
        "{}",
        o.stderr
    );
    assert!(dir.path().join("mine/notes.txt").is_file());
}

#[test]
fn command_line_mistakes_exit_with_2() {
    let dir = tempfile::tempdir().unwrap();
    assert_eq!(
        sagnac(dir.path(), &["run", &recipe(), "-i", "missing.parquet"]).code,
        2
    );
    assert_eq!(
        sagnac(dir.path(), &["run", &recipe(), "-i", "*.nothing"]).code,
        2
    );
    assert_eq!(
        sagnac(dir.path(), &["run", &recipe(), "--set", "novalue"]).code,
        2
    );
    assert_eq!(sagnac(dir.path(), &["frobnicate"]).code, 2);
    assert_eq!(sagnac(dir.path(), &["stages", "alan"]).code, 2);
    let o = sagnac(
        dir.path(),
        &["simulate", "--set", "sead=1", "--out", "x.parquet"],
    );
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("did you mean `seed`?"), "{}", o.stderr);
    // The recipe with no input: the variable has no value.
    let o = sagnac(dir.path(), &["run", &recipe()]);
    assert_eq!(o.code, 2);
    assert!(
        o.stderr.contains("variable `input` has no value"),
        "{}",
        o.stderr
    );
}

#[test]
fn stage_docs_are_listed() {
    let dir = tempfile::tempdir().unwrap();
    let o = sagnac(dir.path(), &["stages"]);
    for k in [
        "read",
        "write",
        "simulate",
        "scale",
        "average",
        "allan",
        "allan_fit",
    ] {
        assert!(o.stdout.contains(k), "{k} missing from:\n{}", o.stdout);
    }
    let o = sagnac(dir.path(), &["stages", "allan"]);
    assert!(
        o.stdout.contains("taus") && o.stdout.contains("example:"),
        "{}",
        o.stdout
    );
}

#[test]
fn timings_list_every_stage_on_stderr() {
    let dir = tempfile::tempdir().unwrap();
    simulated_recording(dir.path(), "rec.parquet", &["duration_s=600"]);
    let o = sagnac(
        dir.path(),
        &[
            "run",
            &recipe(),
            "-i",
            "rec.parquet",
            "-o",
            "out",
            "--timings",
        ],
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    assert!(
        o.stderr.contains("stage") && o.stderr.contains("seconds"),
        "{}",
        o.stderr
    );
    for stage in ["raw", "rate", "avg", "adev", "fit"] {
        assert!(
            o.stderr
                .lines()
                .any(|l| l.split_whitespace().next() == Some(stage)),
            "no timing for `{stage}`: {}",
            o.stderr
        );
    }
    assert!(!o.stdout.contains("seconds"), "timings go to stderr only");
}

/// A reader that goes away (`sagnac stages | head -1`) ends the output quietly, not in a panic.
#[test]
fn a_closed_pipe_on_stdout_is_not_a_panic() {
    use std::process::{Command, Stdio};
    let mut child = Command::new(env!("CARGO_BIN_EXE_sagnac"))
        .args(["stages", "simulate"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Close the read end before the child writes its (long) documentation.
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(out.status.code(), Some(0), "{stderr}");
}
