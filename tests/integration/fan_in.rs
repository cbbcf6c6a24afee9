//! `[fan_in]` through the binary: per-file stages once per file, the rest once over the
//! gathered outputs; failures by file, metadata that must agree, `validate`.

use std::path::Path;

use serde_json::Value;

use super::common::{sagnac, simulated_recording, tree, write};

/// 60-s averages of a gyro.
const PER_FILE: &str = r#"
[stages.read]
type = "read"
params = { path = "${input}" }

[stages.scale]
type = "scale"
inputs = ["read"]
params = { columns = ["gyro_x", "gyro_y", "gyro_z"], to = "deg/h" }

[stages.average]
type = "average"
inputs = ["scale"]
params = { period_s = 60.0, columns = ["gyro_x"] }
"#;

/// The averages per file; over all files, a plot of them with one panel per file.
fn recipe_text() -> String {
    format!(
        r#"version = 1

[fan_in]
per_file = ["read", "scale", "average"]
on_failure = "${{on_failure}}"
agree = ["sample_rate_hz"]

[vars]
on_failure = "stop"
{PER_FILE}
[stages.plot]
type = "plot"
inputs = ["average"]
params = {{ file = "means", x = "time", facet = "source", layers = [{{ y = "gyro_x" }}], formats = ["svg"] }}

[results]
keep = ["average"]
"#
    )
}

fn run(dir: &Path, recipe: &str, extra: &[&str]) -> (i32, Value, String) {
    let mut args = vec!["run", recipe, "--format", "json"];
    args.extend_from_slice(extra);
    let o = sagnac(dir, &args);
    let summary = serde_json::from_str(&o.stdout).unwrap_or(Value::Null);
    (o.code, summary, o.stderr)
}

fn recordings(dir: &Path) {
    for (name, seed) in [("a.parquet", "1"), ("b.parquet", "2"), ("c.parquet", "3")] {
        simulated_recording(dir, name, &["duration_s=600", &format!("seed={seed}")]);
    }
}

#[test]
fn per_file_outputs_are_gathered_with_their_source_and_equal_single_runs() {
    let dir = tempfile::tempdir().unwrap();
    recordings(dir.path());
    let recipe = write(dir.path(), "fan.toml", &recipe_text());
    let recipe = recipe.to_str().unwrap();
    let (code, s, err) = run(dir.path(), recipe, &["-i", "*.parquet", "-o", "out"]);
    assert_eq!(code, 0, "{err}");
    let rows = s["results"]["average"].as_array().unwrap();
    assert_eq!(rows.len(), 30, "10 one-minute means per file");
    let sources: Vec<&str> = rows.iter().map(|r| r["source"].as_str().unwrap()).collect();
    assert_eq!(&sources[..10], ["a"; 10]);
    assert_eq!(&sources[20..], ["c"; 10]);
    let files = s["files"].as_array().unwrap();
    assert_eq!(files.len(), 3);
    assert!(files.iter().all(|f| f["status"] == "ok"), "{files:?}");
    assert_eq!(files[1]["source"], "b");
    assert!(dir.path().join("out/means.svg").is_file());
    assert!(dir.path().join("out/average.parquet").is_file());

    // The same figures as a run of the file alone, bit for bit.
    let single = write(
        dir.path(),
        "single.toml",
        &format!("version = 1\n{PER_FILE}"),
    );
    let (code, one, err) = run(
        dir.path(),
        single.to_str().unwrap(),
        &["-i", "b.parquet", "-o", "single"],
    );
    assert_eq!(code, 0, "{err}");
    let alone = one["results"]["average"].as_array().unwrap();
    for (g, a) in rows[10..20].iter().zip(alone) {
        assert_eq!(g["gyro_x"], a["gyro_x"]);
        assert_eq!(g["time"], a["time"]);
    }

    // Threads change nothing.
    let (_, one_thread, _) = run(
        dir.path(),
        recipe,
        &["-i", "*.parquet", "-o", "out1", "--threads", "1"],
    );
    assert_eq!(one_thread["results"], s["results"]);
}

#[test]
fn a_failed_file_stops_the_run_or_is_reported_by_name() {
    let dir = tempfile::tempdir().unwrap();
    recordings(dir.path());
    write(dir.path(), "d.parquet", "this is not parquet");
    let recipe = write(dir.path(), "fan.toml", &recipe_text());
    let recipe = recipe.to_str().unwrap();

    // "stop": nothing is written, the error names the file.
    let (code, _, err) = run(dir.path(), recipe, &["-i", "*.parquet", "-o", "out"]);
    assert_ne!(code, 0);
    assert!(err.contains("d.parquet"), "{err}");
    assert!(!dir.path().join("out").exists());

    // "continue": the others are gathered, the failed file is in the summary.
    let (code, s, err) = run(
        dir.path(),
        recipe,
        &[
            "-i",
            "*.parquet",
            "-o",
            "out",
            "--set",
            "on_failure=continue",
        ],
    );
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("1 of 4 input files failed"), "{err}");
    let files = s["files"].as_array().unwrap();
    assert_eq!(files[3]["status"], "failed");
    assert!(files[3]["error"].as_str().unwrap().contains("d.parquet"));
    assert_eq!(s["results"]["average"].as_array().unwrap().len(), 30);
    assert!(dir.path().join("out/summary.json").is_file());
}

#[test]
fn files_that_disagree_on_agreed_metadata_are_an_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    simulated_recording(dir.path(), "a.parquet", &["duration_s=600"]);
    simulated_recording(
        dir.path(),
        "b.parquet",
        &["duration_s=600", "sample_rate_hz=100"],
    );
    let recipe = write(dir.path(), "fan.toml", &recipe_text());
    let (code, _, err) = run(
        dir.path(),
        recipe.to_str().unwrap(),
        &["-i", "*.parquet", "-o", "out"],
    );
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("input b.parquet: metadata `sample_rate_hz` is `100`"),
        "{err}"
    );
    assert!(!dir.path().join("out").exists());
}

#[test]
fn fan_in_mistakes_are_reported_before_running() {
    let dir = tempfile::tempdir().unwrap();
    simulated_recording(dir.path(), "a.parquet", &["duration_s=600"]);
    let bad = recipe_text()
        .replace(
            r#"per_file = ["read", "scale", "average"]"#,
            r#"per_file = ["read", "scal", "average"]"#,
        )
        .replace(r#"file = "means""#, r#"file = "means ${input}""#);
    let recipe = write(dir.path(), "bad.toml", &bad);
    let (code, _, err) = run(
        dir.path(),
        recipe.to_str().unwrap(),
        &["-i", "a.parquet", "-o", "out"],
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("unknown stage `scal`"), "{err}");
    assert!(
        err.contains("per-file stage `average` reads `scale`"),
        "{err}"
    );
    assert!(err.contains("`${input}` has no single value"), "{err}");

    // `validate` shows both parts.
    let good = write(dir.path(), "fan.toml", &recipe_text());
    let o = sagnac(
        dir.path(),
        &["validate", good.to_str().unwrap(), "-i", "a.parquet"],
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    assert!(o.stdout.contains("per input file"), "{}", o.stdout);
    assert!(o.stdout.contains("source, time [s]"), "{}", o.stdout);
    let o = sagnac(dir.path(), &["validate", good.to_str().unwrap()]);
    assert_eq!(o.code, 0, "{}", o.stderr);
}

#[test]
fn a_fan_in_runs_in_shards_and_their_merge_is_the_one_run() {
    let dir = tempfile::tempdir().unwrap();
    recordings(dir.path());
    simulated_recording(dir.path(), "d.parquet", &["duration_s=600", "seed=4"]);
    write(dir.path(), "e.parquet", "not parquet");
    let recipe = write(dir.path(), "fan.toml", &recipe_text());
    let recipe = recipe.to_str().unwrap();
    let continuing = ["--set", "on_failure=continue"];
    let mut single = vec!["-i", "*.parquet", "-o", "single"];
    single.extend_from_slice(&continuing);
    let (code, _, err) = run(dir.path(), recipe, &single);
    assert_eq!(code, 1, "e.parquet fails: {err}");

    // Shards of 5 files: 0/2 takes a, c, e (e fails), 1/2 takes b, d.
    for k in ["1/2", "0/2"] {
        let mut args = vec!["-i", "*.parquet", "-o", "out", "--shard", k];
        args.extend_from_slice(&continuing);
        let (code, s, err) = run(dir.path(), recipe, &args);
        assert!(code == 0 || (k == "0/2" && code == 1), "{k}: {err}");
        assert!(s["fan_in"]["pipeline_file"].is_string(), "{s}");
        if k == "1/2" {
            // Before shard 0 is done there is nothing to merge.
            let o = sagnac(dir.path(), &["merge", "out"]);
            assert_eq!(o.code, 1);
            assert!(o.stderr.contains("shard 0 of 2 missing"), "{}", o.stderr);
        }
    }
    assert!(
        dir.path()
            .join("out/shard-0-of-2/.per-file/a/average.parquet")
            .is_file(),
        "a shard stores its per-file results for the gather"
    );
    let o = sagnac(dir.path(), &["merge", "out", "--format", "json"]);
    assert_eq!(o.code, 1, "e.parquet failed: {}", o.stderr);
    assert!(o.stderr.contains("e.parquet"), "{}", o.stderr);
    // The gathered results, the plot over all files and the summary, byte for byte.
    assert_eq!(
        tree(&dir.path().join("out")),
        tree(&dir.path().join("single"))
    );
    let merged: Value = serde_json::from_str(&o.stdout).unwrap();
    assert_eq!(merged["results"]["average"].as_array().unwrap().len(), 40);
}
