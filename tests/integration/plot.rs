//! The `plot` stage through the binary: figures land in the result directory (per file in a
//! batch), are listed in the summary, and a failed run leaves none behind.

use std::path::Path;

use serde_json::Value;

use super::common::{repo, sagnac, simulated_recording, write};

const ADEV_PLOT: &str = r#"
[stages.adev_plot]
type = "plot"
inputs = ["adev", "fit.curve"]
[stages.adev_plot.params]
file = "adev"
title = "Allan deviation"
x = "tau"
log_x = true
log_y = true
facet = "channel"
x_label = "averaging time τ"
y_label = "Allan deviation σ(τ)"
layers = [
  { input = 0, y = "adev", style = "errorbars", lo = "adev_lo", hi = "adev_hi", label = "measured (68 % interval)" },
  { input = 1, y = "adev_fit", style = "line", label = "fit" },
  { input = 1, y = "adev_Q", style = "dashed", label = "Q" },
  { input = 1, y = "adev_N", style = "dashed", label = "N" },
  { input = 1, y = "adev_B", style = "dashed", label = "B" },
  { input = 1, y = "adev_K", style = "dashed", label = "K" },
  { input = 1, y = "adev_R", style = "dashed", label = "R" },
]
"#;

/// The shipped dithered recipe with `extra` stages added before its `[results]`.
fn recipe_with(dir: &Path, extra: &str) -> String {
    let shipped = std::fs::read_to_string(repo().join("pipelines/arw_dithered.toml")).unwrap();
    let at = shipped.find("[results]").unwrap();
    let text = format!("{}{extra}\n{}", &shipped[..at], &shipped[at..]);
    write(dir, "plots.toml", &text).display().to_string()
}

#[test]
fn the_dithered_recipe_with_an_allan_plot_writes_svg_and_png() {
    let dir = tempfile::tempdir().unwrap();
    simulated_recording(dir.path(), "rec.parquet", &["duration_s=1800", "seed=5"]);
    let recipe = recipe_with(dir.path(), ADEV_PLOT);
    let o = sagnac(
        dir.path(),
        &[
            "run",
            &recipe,
            "-i",
            "rec.parquet",
            "-o",
            "out",
            "--format",
            "json",
        ],
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    let out = dir.path().join("out");
    let svg = std::fs::read_to_string(out.join("adev.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
    for channel in ["gyro_x", "gyro_y", "gyro_z"] {
        assert!(svg.contains(&format!("\n{channel}\n")), "panel {channel}");
    }
    let png = std::fs::read(out.join("adev.png")).unwrap();
    assert_eq!(png[..4], [0x89, b'P', b'N', b'G']);
    if let Ok(review) = std::env::var("SAGNAC_PLOT_REVIEW_DIR") {
        std::fs::create_dir_all(&review).unwrap();
        std::fs::copy(
            out.join("adev.png"),
            Path::new(&review).join("adev_sim.png"),
        )
        .unwrap();
        std::fs::copy(
            out.join("adev.svg"),
            Path::new(&review).join("adev_sim.svg"),
        )
        .unwrap();
    }
    let summary: Value = serde_json::from_str(&o.stdout).unwrap();
    let rows = summary["results"]["adev_plot"].as_array().unwrap();
    let files: Vec<&str> = rows.iter().map(|r| r["file"].as_str().unwrap()).collect();
    assert_eq!(files, ["adev.svg", "adev.png"]);
    assert_eq!(rows[0]["panels"], 3);
    assert!(rows[0]["points"].as_u64().unwrap() > 30);
}

#[test]
fn a_batch_puts_each_files_figure_in_its_own_directory() {
    let dir = tempfile::tempdir().unwrap();
    simulated_recording(dir.path(), "a.parquet", &["duration_s=1800", "seed=1"]);
    simulated_recording(dir.path(), "b.parquet", &["duration_s=1800", "seed=2"]);
    let recipe = recipe_with(
        dir.path(),
        &ADEV_PLOT.replace("file = \"adev\"", "file = \"adev\"\nformats = [\"svg\"]"),
    );
    let o = sagnac(
        dir.path(),
        &[
            "run",
            &recipe,
            "-i",
            "a.parquet",
            "-i",
            "b.parquet",
            "-o",
            "out",
        ],
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    for f in ["a", "b"] {
        let files = dir.path().join("out").join(f);
        assert!(files.join("adev.svg").is_file(), "{f}");
        assert!(
            !files.join("adev.png").exists(),
            "{f}: only the formats asked for"
        );
    }
}

#[test]
fn a_run_that_fails_leaves_no_figure() {
    let dir = tempfile::tempdir().unwrap();
    simulated_recording(dir.path(), "rec.parquet", &["duration_s=1800"]);
    // Two plots of one name: the second fails the run after the first has drawn.
    let twice = format!(
        "{ADEV_PLOT}{}",
        ADEV_PLOT.replace("adev_plot", "adev_plot_2")
    );
    let recipe = recipe_with(dir.path(), &twice);
    let o = sagnac(
        dir.path(),
        &["run", &recipe, "-i", "rec.parquet", "-o", "out"],
    );
    assert_eq!(o.code, 1, "{}", o.stderr);
    assert!(o.stderr.contains("written twice"), "{}", o.stderr);
    assert!(!dir.path().join("out").exists());
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().contains("sagnac-tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}
