//! Plugin stages through the real binary: the example despike plugin and the test-only plugins
//! (one that panics, one of another ABI version, one whose output breaks its plan, one that is
//! no plugin at all), each built here with cargo.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, OnceLock};

use arrow::array::{Array, ArrayRef, Int64Array, RecordBatch, RecordBatchReader};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use serde_json::Value;

use super::common::{Output, recipe_path, repo, sagnac, simulated_recording, write};

/// The plugin crates the tests load.
const PLUGINS: &[&str] = &[
    "sagnac-plugin-despike",
    "sagnac-test-plugin-passthrough",
    "sagnac-test-plugin-panicky",
    "sagnac-test-plugin-bad-output",
    "sagnac-test-plugin-wrong-abi",
    "sagnac-test-plugin-not-a-plugin",
];

/// Builds every plugin crate once per test run, with the profile and target directory of the
/// `sagnac` binary under test (so the compiled dependencies are shared), and returns the
/// directory that holds the libraries.
fn plugin_dir() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let exe = PathBuf::from(env!("CARGO_BIN_EXE_sagnac"));
        let profile_dir = exe.parent().expect("binary in a profile directory");
        let target = profile_dir
            .parent()
            .expect("profile directory in a target directory");
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let mut cmd = Command::new(cargo);
        cmd.arg("build")
            .arg("--manifest-path")
            .arg(repo().join("Cargo.toml"))
            .env("CARGO_TARGET_DIR", target);
        if profile_dir.file_name().is_some_and(|n| n == "release") {
            cmd.arg("--release");
        }
        for p in PLUGINS {
            cmd.args(["-p", p]);
        }
        let out = cmd.output().expect("run cargo build");
        assert!(
            out.status.success(),
            "building the plugins failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        profile_dir.to_path_buf()
    })
}

/// The library file of a plugin crate.
fn lib(package: &str) -> String {
    let name = package.replace('-', "_");
    plugin_dir()
        .join(format!(
            "{}{name}{}",
            std::env::consts::DLL_PREFIX,
            std::env::consts::DLL_SUFFIX
        ))
        .display()
        .to_string()
}

fn despike() -> String {
    lib("sagnac-plugin-despike")
}

fn recipe() -> String {
    recipe_path("arw_dithered_despiked.toml")
}

/// A one-stage pipeline over a recording: `read` then a stage of type `kind` with `params`.
fn one_stage(kind: &str, params: &str) -> String {
    format!(
        "version = 1\n[stages.raw]\ntype = \"read\"\nparams = {{ path = \"${{input}}\" }}\n\
         [stages.it]\ntype = \"{kind}\"\ninputs = [\"raw\"]\nparams = {{ {params} }}\n"
    )
}

fn assert_fails(o: &Output, code: i32, needles: &[&str]) {
    assert_eq!(o.code, code, "stdout:\n{}\nstderr:\n{}", o.stdout, o.stderr);
    for n in needles {
        assert!(o.stderr.contains(n), "missing {n:?} in:\n{}", o.stderr);
    }
    // No panic reaches the host's (or the plugin's) panic hook: it is all in the error.
    assert!(
        !o.stderr.contains("panicked at"),
        "a raw panic:\n{}",
        o.stderr
    );
}

#[test]
fn plugin_stages_are_listed_with_their_docs_and_origin() {
    let dir = tempfile::tempdir().unwrap();
    let lib = despike();
    let o = sagnac(dir.path(), &["stages", "--plugin", &lib]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    let line = o
        .stdout
        .lines()
        .find(|l| l.starts_with("despike "))
        .expect(&o.stdout);
    let canonical = Path::new(&lib).canonicalize().unwrap();
    assert!(
        line.contains(&format!("[plugin {}]", canonical.display())),
        "{line}"
    );
    assert!(
        o.stdout.lines().any(|l| l.starts_with("average ")),
        "built-ins stay"
    );
    let o = sagnac(dir.path(), &["stages", "despike", "--plugin", &lib]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    for needle in [
        "half_window (integer; default 5)",
        "events: one row per replaced sample",
        "(plugin: ",
    ] {
        assert!(
            o.stdout.contains(needle),
            "missing {needle:?} in {}",
            o.stdout
        );
    }
}

#[test]
fn validate_plans_plugin_stages_like_built_ins() {
    let dir = tempfile::tempdir().unwrap();
    let set = format!("despike={}", despike());
    let o = sagnac(dir.path(), &["validate", &recipe(), "--set", &set]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    assert!(o.stdout.contains("clean (despike)"), "{}", o.stdout);
    assert!(
        o.stdout
            .contains(".events: column, row, time [s], value [deg/h], replacement [deg/h]"),
        "{}",
        o.stdout
    );
    // A plan error of a plugin stage points at the parameter in the pipeline file.
    simulated_recording(dir.path(), "rec.parquet", &["duration_s=60"]);
    let p = write(
        dir.path(),
        "p.toml",
        &one_stage("despike", "columns = [\"gyro_x\", \"gyro_w\"]"),
    );
    let o = sagnac(
        dir.path(),
        &[
            "validate",
            p.to_str().unwrap(),
            "-i",
            "rec.parquet",
            "--plugin",
            &despike(),
        ],
    );
    assert_fails(
        &o,
        2,
        &[
            "stage `it` (despike): missing column `gyro_w`",
            "p.toml:8:33",
        ],
    );
}

#[test]
fn a_missing_or_foreign_library_is_a_clear_pipeline_error() {
    let dir = tempfile::tempdir().unwrap();
    write(dir.path(), "fake.so", "not a library");
    let cases: Vec<(String, Vec<String>)> = vec![
        ("nope.so".into(), vec!["nope.so does not exist".into()]),
        ("fake.so".into(), vec!["cannot load plugin".into()]),
        (
            lib("sagnac-test-plugin-not-a-plugin"),
            vec!["is not a sagnac plugin: it does not export `sagnac_plugin_abi_version`".into()],
        ),
        (
            lib("sagnac-test-plugin-wrong-abi"),
            vec![format!(
                "was built for sagnac plugin ABI version 999, but this sagnac uses version {}",
                sagnac_engine::plugin::ABI_VERSION
            )],
        ),
    ];
    for (path, needles) in &cases {
        let needles: Vec<&str> = needles.iter().map(String::as_str).collect();
        let o = sagnac(dir.path(), &["stages", "--plugin", path]);
        assert_fails(&o, 2, &needles);
        // From a pipeline, the error points at the path in the file.
        let text = format!(
            "version = 1\n[plugins]\npaths = [\"{path}\"]\n[stages.a]\ntype = \"simulate\"\n"
        );
        let p = write(dir.path(), "p.toml", &text);
        let o = sagnac(dir.path(), &["validate", p.to_str().unwrap()]);
        let mut with_location = needles.clone();
        with_location.push("p.toml:3:10");
        assert_fails(&o, 2, &with_location);
    }
}

#[test]
fn plugins_table_is_checked_like_the_rest_of_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "p.toml",
        "version = 1\n[plugins]\npath = [\"a.so\"]\n[stages.a]\ntype = \"simulate\"\n",
    );
    let o = sagnac(dir.path(), &["validate", p.to_str().unwrap()]);
    assert_fails(
        &o,
        2,
        &[
            "unknown key in `[plugins]` `path`",
            "p.toml:3:1",
            "did you mean `paths`?",
        ],
    );
    let p = write(
        dir.path(),
        "p.toml",
        "version = 1\n[plugins]\npaths = [1]\n[stages.a]\ntype = \"simulate\"\n",
    );
    let o = sagnac(dir.path(), &["validate", p.to_str().unwrap()]);
    assert_fails(
        &o,
        2,
        &["a plugin path must be a non-empty string", "p.toml:3:10"],
    );
}

#[test]
fn two_libraries_with_one_stage_type_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let copy = dir.path().join("libcopy_of_despike.so");
    std::fs::copy(despike(), &copy).unwrap();
    let o = sagnac(
        dir.path(),
        &[
            "stages",
            "--plugin",
            &despike(),
            "--plugin",
            copy.to_str().unwrap(),
        ],
    );
    assert_fails(
        &o,
        2,
        &["registers stage type `despike`, which is already registered by"],
    );
    // The same library named twice (command line and pipeline) is loaded once.
    simulated_recording(dir.path(), "rec.parquet", &["duration_s=60"]);
    let text = format!(
        "[plugins]\npaths = [\"{}\"]\n{}",
        despike(),
        one_stage("despike", "columns = [\"gyro_x\"]")
    );
    let p = write(
        dir.path(),
        "p.toml",
        &format!("version = 1\n{}", text.replacen("version = 1\n", "", 1)),
    );
    let o = sagnac(
        dir.path(),
        &[
            "validate",
            p.to_str().unwrap(),
            "-i",
            "rec.parquet",
            "--plugin",
            &despike(),
        ],
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
}

#[test]
fn panics_in_a_plugin_are_errors_naming_plugin_and_stage() {
    let dir = tempfile::tempdir().unwrap();
    simulated_recording(dir.path(), "rec.parquet", &["duration_s=60"]);
    let panicky = lib("sagnac-test-plugin-panicky");
    let plugin = "plugin `sagnac-test-plugin-panicky` 0.1.0";
    for (at, code) in [("create", 2), ("plan", 2), ("run", 1)] {
        let p = write(
            dir.path(),
            "p.toml",
            &one_stage("panicky", &format!("at = \"{at}\"")),
        );
        let o = sagnac(
            dir.path(),
            &[
                "run",
                p.to_str().unwrap(),
                "-i",
                "rec.parquet",
                "-o",
                "out",
                "--plugin",
                &panicky,
            ],
        );
        let message =
            format!("panicked in `{at}` of stage type `panicky`: deliberate panic in {at}");
        assert_fails(&o, code, &[plugin, &message, "`it`"]);
        assert!(
            !dir.path().join("out").exists(),
            "a failed run leaves no results"
        );
    }
}

#[test]
fn an_output_that_breaks_its_own_plan_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    simulated_recording(dir.path(), "rec.parquet", &["duration_s=60"]);
    let p = write(dir.path(), "p.toml", &one_stage("bad_output", ""));
    let o = sagnac(
        dir.path(),
        &[
            "run",
            p.to_str().unwrap(),
            "-i",
            "rec.parquet",
            "-o",
            "out",
            "--plugin",
            &lib("sagnac-test-plugin-bad-output"),
        ],
    );
    assert_fails(
        &o,
        1,
        &[
            "stage `it` failed: internal error: plugin `sagnac-test-plugin-bad-output` 0.1.0",
            "stage type `bad_output`: the output breaks the plugin's own plan: output port `main` has columns [time_renamed: Float64]",
        ],
    );
}

#[test]
fn a_pass_through_plugin_runs_and_warns_through_the_host() {
    let dir = tempfile::tempdir().unwrap();
    simulated_recording(dir.path(), "rec.parquet", &["duration_s=60"]);
    let p = write(dir.path(), "p.toml", &one_stage("passthrough", ""));
    let o = sagnac(
        dir.path(),
        &[
            "run",
            p.to_str().unwrap(),
            "-i",
            "rec.parquet",
            "-o",
            "out",
            "--format",
            "json",
            "--plugin",
            &lib("sagnac-test-plugin-passthrough"),
        ],
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    let s: Value = serde_json::from_str(&o.stdout).unwrap();
    assert_eq!(s["warnings"][0], "it: passed 12000 rows in 1 batches");
    assert!(dir.path().join("out/it.parquet").is_file());
}

/// Copies a recording with `add` pulses added to `gyro_x` at the given rows.
fn with_spikes(src: &Path, dst: &Path, spikes: &[(usize, i64)]) {
    let file = std::fs::File::open(src).unwrap();
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).unwrap();
    // The recording-format metadata (sample rate, pulse weights) is file key-value metadata.
    let kv: Vec<KeyValue> = builder
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .cloned()
        .unwrap_or_default()
        .into_iter()
        .filter(|k| k.key != "ARROW:schema")
        .collect();
    let reader = builder.build().unwrap();
    let schema = reader.schema();
    let batches: Vec<RecordBatch> = reader.collect::<Result<_, _>>().unwrap();
    let batch = arrow::compute::concat_batches(&schema, &batches).unwrap();
    let idx = schema.index_of("gyro_x").unwrap();
    let mut gyro = batch
        .column(idx)
        .as_any()
        .downcast_ref::<Int64Array>()
        .unwrap()
        .values()
        .to_vec();
    for &(row, add) in spikes {
        gyro[row] += add;
    }
    let mut columns = batch.columns().to_vec();
    columns[idx] = Arc::new(Int64Array::from(gyro)) as ArrayRef;
    let batch = RecordBatch::try_new(schema.clone(), columns).unwrap();
    let props = WriterProperties::builder()
        .set_key_value_metadata(Some(kv))
        .build();
    let mut w =
        ArrowWriter::try_new(std::fs::File::create(dst).unwrap(), schema, Some(props)).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
}

#[test]
fn batch_of_despiked_files_in_parallel_equals_the_files_one_by_one() {
    let dir = tempfile::tempdir().unwrap();
    let set = format!("despike={}", despike());
    let mut names = Vec::new();
    for (k, spikes) in [
        vec![(100, 900), (50_000, -700)],
        vec![(7, 500), (8, 500), (90_000, 800)],
        vec![(33_333, 1000)],
    ]
    .into_iter()
    .enumerate()
    {
        let seed = format!("seed={}", k + 1);
        let clean = simulated_recording(
            dir.path(),
            &format!("clean{k}.parquet"),
            &["duration_s=1800", &seed],
        );
        let name = format!("rec{k}.parquet");
        with_spikes(&clean, &dir.path().join(&name), &spikes);
        names.push(name);
    }
    let recipe = recipe();
    let mut args = vec![
        "run",
        recipe.as_str(),
        "--set",
        &set,
        "-o",
        "batch",
        "--threads",
        "3",
        "--format",
        "json",
    ];
    for n in &names {
        args.extend(["-i", n.as_str()]);
    }
    let o = sagnac(dir.path(), &args);
    assert_eq!(o.code, 0, "{}\n{}", o.stdout, o.stderr);
    let batch: Value = serde_json::from_str(&o.stdout).unwrap();
    for (k, n) in names.iter().enumerate() {
        let out = format!("single{k}");
        let o = sagnac(
            dir.path(),
            &[
                "run",
                &recipe,
                "--set",
                &set,
                "-i",
                n,
                "-o",
                &out,
                "--threads",
                "1",
                "--format",
                "json",
            ],
        );
        assert_eq!(o.code, 0, "{}", o.stderr);
        let single: Value = serde_json::from_str(&o.stdout).unwrap();
        let file = &batch["files"][k];
        assert_eq!(file["status"], "ok");
        assert_eq!(file["results"], single["results"], "file {n}");
        assert_eq!(file["warnings"], single["warnings"], "file {n}");
    }
    // The spikes are where they were put (rows 7 and 8 are a two-sample fault, left alone).
    let rows = |k: usize| -> Vec<u64> {
        batch["files"][k]["results"]["clean.events"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["row"].as_u64().unwrap())
            .collect()
    };
    assert_eq!(rows(0), [100, 50_000]);
    assert_eq!(rows(1), [90_000]);
    assert_eq!(rows(2), [33_333]);
}
