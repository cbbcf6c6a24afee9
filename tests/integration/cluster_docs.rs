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

/// The keys of a Secret manifest's `stringData`.
fn secret_keys(manifest: &str) -> Vec<String> {
    let after = &manifest[manifest.find("stringData:").unwrap()..];
    after
        .lines()
        .skip(1)
        .take_while(|l| l.starts_with("  "))
        .filter_map(|l| l.trim().split_once(':').map(|(k, _)| k.to_owned()))
        .collect()
}

#[test]
fn the_kubernetes_jobs_with_object_storage_shard_and_merge_in_the_bucket() {
    let var = |n: &str| std::env::var(format!("SAGNAC_TEST_S3_{n}")).ok();
    let (Some(endpoint), Some(bucket), Some(key_id), Some(secret)) =
        (var("ENDPOINT"), var("BUCKET"), var("KEY_ID"), var("SECRET"))
    else {
        eprintln!(
            "skipping the_kubernetes_jobs_with_object_storage_shard_and_merge_in_the_bucket: no S3 test server (run .ci/s3-test-server and source target/s3-test.env)"
        );
        return;
    };
    let doc = std::fs::read_to_string(repo().join("docs/cluster.md")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let nonce = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos();
    let prefix = format!("cluster-docs-{}-{nonce}", std::process::id());
    // The Secret's variables, with the test server's values; the server speaks plain HTTP.
    let keys = secret_keys(&block(&doc, "k8s-s3-secret"));
    assert_eq!(
        keys,
        [
            "AWS_ACCESS_KEY_ID",
            "AWS_SECRET_ACCESS_KEY",
            "AWS_REGION",
            "AWS_ENDPOINT_URL"
        ]
    );
    let env: Vec<(&str, String)> = vec![
        ("AWS_ACCESS_KEY_ID", key_id.clone()),
        ("AWS_SECRET_ACCESS_KEY", secret.clone()),
        ("AWS_REGION", "us-east-1".to_owned()),
        ("AWS_ENDPOINT_URL", endpoint.clone()),
        ("AWS_ALLOW_HTTP", "true".to_owned()),
    ];
    let url = sagnac_engine::store::ObjectUrl::parse(&format!("s3://{bucket}")).unwrap();
    let store = sagnac_engine::store::bucket_with_settings(
        &url,
        &[
            ("aws_endpoint", endpoint.as_str()),
            ("aws_allow_http", "true"),
            ("aws_region", "us-east-1"),
            ("aws_access_key_id", key_id.as_str()),
            ("aws_secret_access_key", secret.as_str()),
        ],
    )
    .unwrap();
    for (k, name) in ["a", "b", "c"].iter().enumerate() {
        let file = simulated_recording(
            dir.path(),
            &format!("{name}.parquet"),
            &["duration_s=900", &format!("seed={}", k + 1)],
        );
        store
            .put(
                &format!("{prefix}/archive/{name}.parquet"),
                std::fs::read(file).unwrap().into(),
            )
            .unwrap();
    }
    let recipe = recipe_path("arw_dithered.toml");
    let archive = format!("s3://{bucket}/{prefix}/archive");
    let map = |c: String| {
        c.replace("/recipes/arw_rate_biased.toml", &recipe)
            .replace("s3://lab-archive/2026", &archive)
            .replace(
                "s3://lab-results/2026",
                &format!("s3://{bucket}/{prefix}/out"),
            )
    };
    let single = shell(
        dir.path(),
        "sh",
        &format!(
            "sagnac run {recipe} --input '{archive}/*.parquet' --out s3://{bucket}/{prefix}/single"
        ),
        &env,
    );
    assert_eq!(single.0, 0, "{}", single.1);
    let shards = map(job_command(&block(&doc, "k8s-s3-shards")));
    assert!(block(&doc, "k8s-s3-shards").contains("secretRef: { name: sagnac-s3 }"));
    for index in 0..16 {
        let mut e = env.clone();
        e.push(("JOB_COMPLETION_INDEX", index.to_string()));
        let (code, err) = shell(dir.path(), "sh", &shards, &e);
        assert_eq!(code, 0, "index {index}: {err}");
    }
    let (code, err) = shell(
        dir.path(),
        "sh",
        &map(job_command(&block(&doc, "k8s-s3-merge"))),
        &env,
    );
    assert_eq!(code, 0, "{err}");
    let summary = |name: &str| store.get(&format!("{prefix}/{name}/summary.json")).unwrap();
    assert_eq!(summary("out"), summary("single"));
    let listing = |name: &str| -> Vec<String> {
        let at = format!("{prefix}/{name}/");
        store
            .list(&format!("{prefix}/{name}"))
            .unwrap()
            .into_iter()
            .map(|(k, _)| k.trim_start_matches(&at).to_owned())
            .collect()
    };
    assert_eq!(listing("out"), listing("single"));
}
