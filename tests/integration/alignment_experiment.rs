//! `pipelines/alignment_experiment.toml` and `pipelines/alignment_compare.toml` through the
//! binary on short simulated runs: the spread and the fits over a glob of runs, the plot, and
//! bad input (an empty glob, runs of other sample rates or latitudes, a run shorter than the
//! largest T), each a clear error naming the file. The Monte Carlo over many sets is
//! `alignment_study.rs`.

use std::path::Path;

use serde_json::Value;

use super::common::{recipe_path, sagnac, tree};

/// Short alignment runs (5 min after the rest) with every error but the noise off.
fn runs(dir: &Path, names: &[&str], extra: &[&str]) {
    for (k, name) in names.iter().enumerate() {
        let seed = format!("seed={}", k + 1);
        let start = format!("inner_start_deg={}", 37 * k);
        let mut args = vec![
            "simulate",
            "--preset",
            "alignment",
            "--out",
            name,
            "--set",
            "duration_s=305",
            "--set",
            &seed,
            "--set",
            &start,
            "--set",
            "arw_deg_rth=[0.001, 0.001, 0.001]",
            "--set",
            "harmonics=[]",
            "--set",
            "bias_deg_h=[0, 0, 0]",
        ];
        for e in extra {
            args.extend(["--set", e]);
        }
        let o = sagnac(dir, &args);
        assert_eq!(o.code, 0, "{}", o.stderr);
    }
}

fn run_recipe(dir: &Path, input: &str, extra: &[&str]) -> (i32, Value, String) {
    let recipe = recipe_path("alignment_experiment.toml");
    let mut args = vec![
        "run",
        recipe.as_str(),
        "-i",
        input,
        "-o",
        "out",
        "--set",
        "times_min=[2.0, 3.0, 4.0, 5.0]",
        "--set",
        "coarse_s=60",
        "--set",
        "bootstrap=200",
        "--format",
        "json",
    ];
    args.extend_from_slice(extra);
    let o = sagnac(dir, &args);
    let s = serde_json::from_str(&o.stdout).unwrap_or(Value::Null);
    (o.code, s, o.stderr)
}

#[test]
fn the_recipe_gives_the_spread_and_the_three_fits_over_a_glob_of_runs() {
    let dir = tempfile::tempdir().unwrap();
    let names = [
        "r1.parquet",
        "r2.parquet",
        "r3.parquet",
        "r4.parquet",
        "r5.parquet",
    ];
    runs(dir.path(), &names, &[]);
    let (code, s, err) = run_recipe(dir.path(), "r*.parquet", &[]);
    assert_eq!(code, 0, "{err}");
    let spread = s["results"]["spread"].as_array().unwrap();
    assert_eq!(spread.len(), 4);
    for r in spread {
        assert_eq!(r["sources"], 5, "{r}");
        assert!(r["std_arcsec"].as_f64().unwrap() > 0.0, "{r}");
    }
    let fit = s["results"]["alignment_fit"].as_array().unwrap();
    let forms: Vec<&str> = fit.iter().map(|r| r["form"].as_str().unwrap()).collect();
    assert_eq!(forms, ["additive", "rss", "one_term"]);
    for r in fit {
        assert!(r["N"].as_f64().unwrap() > 0.0, "{r}");
        assert!(r["N_std"].as_f64().unwrap() > 0.0, "{r}");
    }
    // The heading histories of every run, gathered, and the plot.
    let fine = s["results"]["fine"].as_array().unwrap();
    assert_eq!(fine.len(), 5 * 305);
    assert_eq!(fine[0]["source"], "r1");
    assert!(dir.path().join("out/azimuth_spread.svg").is_file());
    let files = s["files"].as_array().unwrap();
    assert!(files.iter().all(|f| f["status"] == "ok"), "{files:?}");

    // The comparison recipe on two experiments' fits (here the same one twice, and the
    // Allan side from the same table: a ratio of 1 with the propagated error).
    let fit_file = dir.path().join("out/alignment_fit.parquet");
    let f = fit_file.display().to_string();
    let compare = recipe_path("alignment_compare.toml");
    let allan = write_allan_fit(dir.path());
    let sets = [
        format!("rate_biased={f}"),
        format!("dithered={f}"),
        format!("allan_rate_biased={allan}"),
        format!("allan_dithered={allan}"),
    ];
    let mut args = vec!["run", compare.as_str(), "-o", "cmp", "--format", "json"];
    for s in &sets {
        args.extend(["--set", s.as_str()]);
    }
    let o = sagnac(dir.path(), &args);
    assert_eq!(o.code, 0, "{}", o.stderr);
    let c: Value = serde_json::from_str(&o.stdout).unwrap();
    let ratio = c["results"]["alignment_ratio"].as_array().unwrap();
    assert_eq!(ratio.len(), 3);
    for r in ratio {
        assert!((r["ratio"].as_f64().unwrap() - 1.0).abs() < 1e-12, "{r}");
        assert!(r["ratio_err"].as_f64().unwrap() > 0.0, "{r}");
    }
    assert_eq!(c["results"]["allan_ratio"].as_array().unwrap().len(), 3);
}

/// An Allan-fit-like result table (`channel, N, N_err`) as the ARW recipes write it.
fn write_allan_fit(dir: &Path) -> String {
    use std::sync::Arc;

    use arrow::array::{ArrayRef, Float64Array, StringArray};
    use arrow::datatypes::{DataType, Field, Schema};

    let schema = Arc::new(Schema::new(vec![
        Field::new("channel", DataType::Utf8, false),
        Field::new("N", DataType::Float64, false),
        Field::new("N_err", DataType::Float64, false),
    ]));
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(vec!["gyro_x", "gyro_y", "gyro_z"])),
        Arc::new(Float64Array::from(vec![0.001, 0.0011, 0.0009])),
        Arc::new(Float64Array::from(vec![1e-5, 1e-5, 1e-5])),
    ];
    let table = sagnac_engine::Table::from_columns(schema, &cols, 16).unwrap();
    let path = dir.join("allan_fit.parquet");
    sagnac_engine::output::write_parquet(&path, &table).unwrap();
    path.display().to_string()
}

#[test]
fn an_empty_glob_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let (code, _, err) = run_recipe(dir.path(), "runs/*.parquet", &[]);
    assert_eq!(code, 2);
    assert!(err.contains("matches no file"), "{err}");
}

#[test]
fn runs_of_another_sample_rate_or_latitude_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    runs(dir.path(), &["a.parquet", "b.parquet"], &[]);
    runs(dir.path(), &["c.parquet"], &["sample_rate_hz=100"]);
    runs(dir.path(), &["d.parquet"], &["latitude_deg=45"]);
    let (code, _, err) = run_recipe(dir.path(), "*.parquet", &[]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("input c.parquet: metadata `sample_rate_hz` is `100`"),
        "{err}"
    );
    assert!(
        err.contains("input d.parquet: metadata `latitude_deg` is `45`"),
        "{err}"
    );
    assert!(!dir.path().join("out").exists());
}

#[test]
fn a_run_shorter_than_the_largest_time_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    runs(dir.path(), &["long1.parquet", "long2.parquet"], &[]);
    runs(dir.path(), &["short.parquet"], &["duration_s=200"]);
    let (code, _, err) = run_recipe(dir.path(), "*.parquet", &[]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("short"), "{err}");
    assert!(!dir.path().join("out").exists());
}

#[test]
fn the_experiment_in_three_shards_merges_into_the_one_run() {
    let dir = tempfile::tempdir().unwrap();
    let names = ["r1.parquet", "r2.parquet", "r3.parquet", "r4.parquet"];
    runs(dir.path(), &names, &[]);
    let (code, _, err) = run_recipe(dir.path(), "r*.parquet", &[]);
    assert_eq!(code, 0, "{err}");
    std::fs::rename(dir.path().join("out"), dir.path().join("single")).unwrap();
    for k in ["2/3", "0/3", "1/3"] {
        let (code, _, err) = run_recipe(dir.path(), "r*.parquet", &["--shard", k]);
        assert_eq!(code, 0, "{k}: {err}");
    }
    let o = sagnac(dir.path(), &["merge", "out"]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    // The spread, the fits (bootstrap included), the gathered headings, the plot and the
    // summary, byte for byte.
    assert_eq!(
        tree(&dir.path().join("out")),
        tree(&dir.path().join("single"))
    );
}
