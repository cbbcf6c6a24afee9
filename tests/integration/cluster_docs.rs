//! `docs/cluster.md`'s scripts run as far as one machine allows: the Slurm array script once
//! per task with `SLURM_ARRAY_TASK_ID` set, then the merge script; the Kubernetes Indexed
//! Job's command once per index with `JOB_COMPLETION_INDEX` set, then the merge Job's. Both
//! must give what one run over all files gives.

use std::path::Path;
use std::process::Command;

use serde_json::Value;

use super::common::{recipe_path, repo, sagnac, simulated_recording};

/// The first fenced block after `<!-- marker -->`.
fn block(doc: &str, marker: &str) -> String {
    let start = doc
        .find(&format!("<!-- {marker} -->"))
        .unwrap_or_else(|| panic!("docs/cluster.md has no {marker} block"));
    let rest = &doc[start..];
    let open = rest.find("```").unwrap();
    let body = &rest[open..];
    let first_line_end = body.find('\n').unwrap();
    let close = body[first_line_end..].find("```").unwrap();
    body[first_line_end + 1..first_line_end + close].to_owned()
}

/// The command of a Job manifest: the line after `args:`.
fn job_command(manifest: &str) -> String {
    let after = &manifest[manifest.find("args:").unwrap()..];
    let line = after.lines().nth(1).unwrap().trim();
    line.strip_prefix("- ").unwrap().to_owned()
}

/// Runs a shell script with `sagnac` on the PATH and the given environment.
fn shell(dir: &Path, shell: &str, script: &str, env: &[(&str, String)]) -> (i32, String) {
    let bin = Path::new(env!("CARGO_BIN_EXE_sagnac")).parent().unwrap();
    let path = format!(
        "{}:{}",
        bin.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let mut cmd = Command::new(shell);
    cmd.arg("-c").arg(script).current_dir(dir).env("PATH", path);
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().expect("run the shell");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn files(summary: &Path) -> Value {
    let s: Value = serde_json::from_str(&std::fs::read_to_string(summary).unwrap()).unwrap();
    s["files"].clone()
}

#[test]
fn the_slurm_and_kubernetes_scripts_shard_and_merge_an_archive() {
    let doc = std::fs::read_to_string(repo().join("docs/cluster.md")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let archive = dir.path().join("data/archive");
    std::fs::create_dir_all(&archive).unwrap();
    for (k, name) in ["a", "b", "c"].iter().enumerate() {
        simulated_recording(
            &archive,
            &format!("{name}.parquet"),
            &["duration_s=900", &format!("seed={}", k + 1)],
        );
    }
    let recipe = recipe_path("arw_dithered.toml");
    let glob = format!("{}/*.parquet", archive.display());
    let o = sagnac(dir.path(), &["run", &recipe, "-i", &glob, "-o", "single"]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    let single = files(&dir.path().join("single/summary.json"));

    // Slurm: every array task, then the merge job.
    let array = block(&doc, "slurm-array");
    assert!(array.contains("#SBATCH --array=0-15"), "{array}");
    let out = dir.path().join("slurm-out");
    let env = |extra: &[(&'static str, String)]| -> Vec<(&'static str, String)> {
        let mut e = vec![
            ("RECIPE", recipe.clone()),
            ("ARCHIVE", archive.display().to_string()),
            ("OUT", out.display().to_string()),
        ];
        e.extend(extra.iter().cloned());
        e
    };
    for task in 0..16 {
        let (code, err) = shell(
            dir.path(),
            "bash",
            &array,
            &env(&[
                ("SLURM_ARRAY_TASK_ID", task.to_string()),
                ("SLURM_CPUS_PER_TASK", "1".to_owned()),
            ]),
        );
        assert_eq!(code, 0, "task {task}: {err}");
    }
    let (code, err) = shell(dir.path(), "bash", &block(&doc, "slurm-merge"), &env(&[]));
    assert_eq!(code, 0, "{err}");
    assert_eq!(files(&out.join("summary.json")), single);

    // Kubernetes: the Indexed Job's command per index, then the merge Job's, with the
    // container paths mapped onto this machine.
    let map = |c: String| {
        c.replace("/recipes/arw_rate_biased.toml", &recipe)
            .replace("/data", &dir.path().join("data").display().to_string())
    };
    let shards = map(job_command(&block(&doc, "k8s-shards")));
    assert!(block(&doc, "k8s-shards").contains("completionMode: Indexed"));
    for index in 0..16 {
        let (code, err) = shell(
            dir.path(),
            "sh",
            &shards,
            &[("JOB_COMPLETION_INDEX", index.to_string())],
        );
        assert_eq!(code, 0, "index {index}: {err}");
    }
    let (code, err) = shell(
        dir.path(),
        "sh",
        &map(job_command(&block(&doc, "k8s-merge"))),
        &[],
    );
    assert_eq!(code, 0, "{err}");
    assert_eq!(files(&dir.path().join("data/out/summary.json")), single);
}
