//! `--shard K/N` and `sagnac merge`: shards run apart, merged, give what one run over all
//! files gives; a missing shard and a failed file are reported.

use std::path::Path;

use serde_json::Value;

use super::common::{recipe_path, sagnac, simulated_recording, write};

fn run(dir: &Path, extra: &[&str]) -> (i32, String) {
    let recipe = recipe_path("arw_dithered.toml");
    let mut args = vec!["run", recipe.as_str(), "-i", "*.parquet", "-o", "out"];
    args.extend_from_slice(extra);
    let o = sagnac(dir, &args);
    (o.code, o.stderr)
}

fn summary(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn merged_shards_equal_one_run_over_all_files() {
    let dir = tempfile::tempdir().unwrap();
    for (name, seed) in [("a", 1), ("b", 2), ("c", 3), ("d", 4), ("e", 5)] {
        simulated_recording(
            dir.path(),
            &format!("{name}.parquet"),
            &["duration_s=1200", &format!("seed={seed}")],
        );
    }
    write(dir.path(), "f.parquet", "not parquet");
    // One run over all files, for reference (one file fails in both).
    let recipe = recipe_path("arw_dithered.toml");
    let o = sagnac(
        dir.path(),
        &["run", &recipe, "-i", "*.parquet", "-o", "single"],
    );
    assert_eq!(o.code, 1, "{}", o.stderr);
    let single = summary(&dir.path().join("single/summary.json"));

    // Shard 2 of 3 first (files c and f; f fails there, as in the single run): a merge
    // before the others are done names what is missing.
    let (code, err) = run(dir.path(), &["--shard", "2/3"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("1 of 2 input files failed"), "{err}");
    let o = sagnac(dir.path(), &["merge", "out"]);
    assert_eq!(o.code, 1);
    assert!(
        o.stderr.contains("shards 0, 1 of 3 missing"),
        "{}",
        o.stderr
    );
    assert!(!dir.path().join("out/summary.json").exists());
    for k in ["0/3", "1/3"] {
        let (code, err) = run(dir.path(), &["--shard", k]);
        assert_eq!(code, 0, "{k}: {err}");
    }
    let o = sagnac(dir.path(), &["merge", "out", "--format", "json"]);
    assert_eq!(o.code, 1, "f.parquet failed: {}", o.stderr);
    assert!(o.stderr.contains("f.parquet"), "{}", o.stderr);
    let merged = summary(&dir.path().join("out/summary.json"));
    assert_eq!(merged, serde_json::from_str::<Value>(&o.stdout).unwrap());
    // The same entries, figures bit for bit, in the same order, and the same directories.
    assert_eq!(merged["files"], single["files"]);
    // And the summary itself byte for byte: a number read back from a shard's summary and
    // written again must not move by one unit in the last place.
    assert_eq!(
        std::fs::read(dir.path().join("out/summary.json")).unwrap(),
        std::fs::read(dir.path().join("single/summary.json")).unwrap()
    );
    for stem in ["a", "b", "c", "d", "e"] {
        assert!(dir.path().join(format!("out/{stem}/fit.parquet")).is_file());
    }
    assert!(!dir.path().join("out/shard-0-of-3").exists());
}

#[test]
fn a_bad_shard_is_a_command_line_error() {
    let dir = tempfile::tempdir().unwrap();
    simulated_recording(dir.path(), "a.parquet", &["duration_s=600"]);
    for bad in ["3/3", "x/2", "1"] {
        let (code, err) = run(dir.path(), &["--shard", bad]);
        assert_eq!(code, 2, "{bad}: {err}");
        assert!(err.contains("K/N"), "{err}");
    }
    let o = sagnac(dir.path(), &["merge", "nowhere"]);
    assert_eq!(o.code, 1);
    assert!(o.stderr.contains("nowhere"), "{}", o.stderr);
}
