//! Recordings and results in an S3-compatible store (the local test servers `.ci/s3-test-server`
//! starts; these tests skip, saying so, without them): a batch from `s3://` to `s3://` gives the
//! local run's figures bit for bit, sharded runs merge in the store into that run, and every
//! store failure is an error naming the URL, with no credential in it and no `summary.json`.

use std::io::Write as _;
use std::net::TcpListener;
use std::path::Path;
use std::time::{Duration, Instant};

use bytes::Bytes;
use sagnac_engine::store::{Bucket, ObjectUrl, bucket_with_settings};
use serde_json::Value;

use super::common::{Output, recipe_path, sagnac, sagnac_with_env, simulated_recording, write};

/// The test servers' settings, from the environment `.ci/s3-test-server` writes.
struct S3 {
    endpoint: String,
    bucket: String,
    key_id: String,
    secret: String,
    auth_endpoint: String,
    auth_key_id: String,
    auth_secret: String,
    reader_key_id: String,
    reader_secret: String,
}

fn s3(test: &str) -> Option<S3> {
    let var = |n: &str| std::env::var(format!("SAGNAC_TEST_S3_{n}")).ok();
    let found = (|| {
        Some(S3 {
            endpoint: var("ENDPOINT")?,
            bucket: var("BUCKET")?,
            key_id: var("KEY_ID")?,
            secret: var("SECRET")?,
            auth_endpoint: var("AUTH_ENDPOINT")?,
            auth_key_id: var("AUTH_KEY_ID")?,
            auth_secret: var("AUTH_SECRET")?,
            reader_key_id: var("READER_KEY_ID")?,
            reader_secret: var("READER_SECRET")?,
        })
    })();
    if found.is_none() {
        eprintln!(
            "skipping {test}: no S3 test server (run .ci/s3-test-server and source target/s3-test.env)"
        );
    }
    found
}

impl S3 {
    /// The settings a user would export for the open server.
    fn env(&self) -> Vec<(&str, &str)> {
        vec![
            ("AWS_ENDPOINT_URL", self.endpoint.as_str()),
            ("AWS_ALLOW_HTTP", "true"),
            ("AWS_REGION", "us-east-1"),
            ("AWS_ACCESS_KEY_ID", self.key_id.as_str()),
            ("AWS_SECRET_ACCESS_KEY", self.secret.as_str()),
        ]
    }

    /// The same for the server that checks credentials, with the given key.
    fn auth_env<'a>(&'a self, key_id: &'a str, secret: &'a str) -> Vec<(&'a str, &'a str)> {
        vec![
            ("AWS_ENDPOINT_URL", self.auth_endpoint.as_str()),
            ("AWS_ALLOW_HTTP", "true"),
            ("AWS_REGION", "us-east-1"),
            ("AWS_ACCESS_KEY_ID", key_id),
            ("AWS_SECRET_ACCESS_KEY", secret),
        ]
    }

    fn client(&self, endpoint: &str, key_id: &str, secret: &str) -> Bucket {
        let url = ObjectUrl::parse(&format!("s3://{}", self.bucket)).unwrap();
        bucket_with_settings(
            &url,
            &[
                ("aws_endpoint", endpoint),
                ("aws_allow_http", "true"),
                ("aws_region", "us-east-1"),
                ("aws_access_key_id", key_id),
                ("aws_secret_access_key", secret),
            ],
        )
        .unwrap()
    }

    fn store(&self) -> Bucket {
        self.client(&self.endpoint, &self.key_id, &self.secret)
    }

    /// A prefix of this test's own in the shared bucket.
    fn prefix(test: &str) -> String {
        let nonce = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos();
        format!("{test}-{}-{nonce}", std::process::id())
    }

    fn url(&self, key: &str) -> String {
        format!("s3://{}/{key}", self.bucket)
    }

    /// What no message may contain.
    fn secrets(&self) -> [&str; 3] {
        [&self.secret, &self.auth_secret, &self.reader_secret]
    }
}

fn upload(store: &Bucket, key: &str, path: &Path) {
    store
        .put(key, Bytes::from(std::fs::read(path).unwrap()))
        .unwrap();
}

/// Keys under `prefix`, relative to it.
fn listing(store: &Bucket, prefix: &str) -> Vec<String> {
    store
        .list(prefix)
        .unwrap()
        .into_iter()
        .map(|(k, _)| k[prefix.len() + 1..].to_owned())
        .collect()
}

fn json(bytes: &[u8]) -> Value {
    serde_json::from_slice(bytes).unwrap()
}

fn assert_no_secret(s3: &S3, o: &Output) {
    for secret in s3.secrets() {
        assert!(
            !o.stderr.contains(secret) && !o.stdout.contains(secret),
            "a credential appears in the output: {}",
            o.stderr
        );
    }
}

#[test]
fn a_batch_from_the_store_to_the_store_equals_the_local_run() {
    let Some(s3) = s3("a_batch_from_the_store_to_the_store_equals_the_local_run") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("rec")).unwrap();
    let store = s3.store();
    let prefix = S3::prefix("batch");
    for (name, seed) in [("a", 1), ("b", 2), ("c", 3)] {
        let file = format!("rec/{name}.parquet");
        simulated_recording(
            dir.path(),
            &file,
            &["duration_s=1200", &format!("seed={seed}")],
        );
        upload(&store, &format!("{prefix}/{file}"), &dir.path().join(&file));
    }
    // Something else under the prefix the glob must not take.
    store
        .put(&format!("{prefix}/rec/notes.txt"), Bytes::from_static(b"x"))
        .unwrap();
    let recipe = recipe_path("arw_dithered.toml");
    let local = sagnac(
        dir.path(),
        &["run", &recipe, "-i", "rec/*.parquet", "-o", "local"],
    );
    assert_eq!(local.code, 0, "{}", local.stderr);

    let input = s3.url(&format!("{prefix}/rec/*.parquet"));
    let out = s3.url(&format!("{prefix}/out"));
    let o = sagnac_with_env(
        dir.path(),
        &["run", &recipe, "-i", &input, "-o", &out],
        &s3.env(),
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    assert_no_secret(&s3, &o);
    assert!(o.stderr.contains("object storage: fetched"), "{}", o.stderr);

    // Every result file byte for byte, and nothing else but the summary.
    let remote = listing(&store, &format!("{prefix}/out"));
    let mut expected = vec!["summary.json".to_owned()];
    for stem in ["a", "b", "c"] {
        for e in std::fs::read_dir(dir.path().join("local").join(stem)).unwrap() {
            let name = e.unwrap().file_name().to_string_lossy().to_string();
            let key = format!("{prefix}/out/{stem}/{name}");
            assert_eq!(
                store.get(&key).unwrap().as_ref(),
                std::fs::read(dir.path().join("local").join(stem).join(&name)).unwrap(),
                "{key}"
            );
            expected.push(format!("{stem}/{name}"));
        }
    }
    expected.sort();
    assert_eq!(remote, expected);
    // The summary has the same figures, warnings and notes; only the inputs' names differ.
    let remote_summary = json(&store.get(&format!("{prefix}/out/summary.json")).unwrap());
    let local_summary = json(&std::fs::read(dir.path().join("local/summary.json")).unwrap());
    let files = |s: &Value| s["files"].as_array().unwrap().clone();
    assert_eq!(files(&remote_summary).len(), 3);
    for (r, l) in files(&remote_summary)
        .iter()
        .zip(files(&local_summary).iter())
    {
        for key in ["status", "results", "warnings", "notes"] {
            assert_eq!(r[key], l[key], "{key} of {}", r["input"]);
        }
        assert!(r["input"].as_str().unwrap().starts_with("s3://"));
    }

    // `inspect` and `validate --input` read the object's footer (and inspect its time and
    // angle columns), as they read the file.
    let object = s3.url(&format!("{prefix}/rec/a.parquet"));
    let o = sagnac_with_env(
        dir.path(),
        &["inspect", &object, "--format", "json"],
        &s3.env(),
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    let local = sagnac(
        dir.path(),
        &["inspect", "rec/a.parquet", "--format", "json"],
    );
    let mut remote_report = json(o.stdout.as_bytes());
    remote_report["file"] = Value::Null;
    let mut local_report = json(local.stdout.as_bytes());
    local_report["file"] = Value::Null;
    assert_eq!(remote_report, local_report);
    let o = sagnac_with_env(
        dir.path(),
        &["validate", &recipe, "--input", &object],
        &s3.env(),
    );
    assert_eq!(o.code, 0, "{}", o.stderr);

    // `read_table` takes a result table from the store.
    let table_recipe = write(
        dir.path(),
        "table.toml",
        "version = 1\n[stages.fit]\ntype = \"read_table\"\nparams = { path = \"${fit}\" }\n",
    );
    let fit = format!("fit={}", s3.url(&format!("{prefix}/out/a/fit.parquet")));
    let o = sagnac_with_env(
        dir.path(),
        &[
            "run",
            table_recipe.to_str().unwrap(),
            "--set",
            &fit,
            "-o",
            "table",
            "--format",
            "json",
        ],
        &s3.env(),
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    assert_eq!(
        json(o.stdout.as_bytes())["results"]["fit"],
        local_summary["files"][0]["results"]["fit"]
    );

    // CSV is streamed from the store, with the same figures as from disk.
    simulated_recording(dir.path(), "d.csv", &["duration_s=600", "seed=4"]);
    upload(
        &store,
        &format!("{prefix}/d.csv"),
        &dir.path().join("d.csv"),
    );
    let csv_recipe = write(
        dir.path(),
        "csv.toml",
        r#"version = 1
[stages.raw]
type = "read"
params = { path = "${input}" }
[stages.rate]
type = "scale"
inputs = ["raw"]
params = { columns = ["gyro_x", "gyro_y"], to = "deg/h", pulse_weight_arcsec = 1.0 }
[stages.avg]
type = "average"
inputs = ["rate"]
params = { period_s = 1.0, columns = ["gyro_x", "gyro_y"] }
[stages.adev]
type = "allan"
inputs = ["avg"]
params = { columns = ["gyro_x", "gyro_y"], taus = "octave" }
"#,
    );
    let csv_recipe = csv_recipe.to_str().unwrap();
    let local = sagnac(
        dir.path(),
        &["run", csv_recipe, "-i", "d.csv", "-o", "local_csv"],
    );
    assert_eq!(local.code, 0, "{}", local.stderr);
    let o = sagnac_with_env(
        dir.path(),
        &[
            "run",
            csv_recipe,
            "-i",
            &s3.url(&format!("{prefix}/d.csv")),
            "-o",
            "remote_csv",
        ],
        &s3.env(),
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    let l = json(&std::fs::read(dir.path().join("local_csv/summary.json")).unwrap());
    let r = json(&std::fs::read(dir.path().join("remote_csv/summary.json")).unwrap());
    assert_eq!(r["results"], l["results"]);
    assert!(
        r["results"]["adev"]
            .as_array()
            .is_some_and(|a| !a.is_empty())
    );
    let remote_csv = s3.url(&format!("{prefix}/d.csv"));
    assert_eq!(
        r["warnings"].to_string().replace(&remote_csv, "d.csv"),
        l["warnings"].to_string()
    );
}

#[test]
fn sharded_runs_in_the_store_merge_into_one_run() {
    let Some(s3) = s3("sharded_runs_in_the_store_merge_into_one_run") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let store = s3.store();
    let prefix = S3::prefix("shards");
    for (name, seed) in [("a", 1), ("b", 2), ("c", 3), ("d", 4)] {
        let file = format!("{name}.parquet");
        simulated_recording(
            dir.path(),
            &file,
            &["duration_s=900", &format!("seed={seed}")],
        );
        upload(
            &store,
            &format!("{prefix}/rec/{file}"),
            &dir.path().join(&file),
        );
    }
    let recipe = recipe_path("arw_dithered.toml");
    let input = s3.url(&format!("{prefix}/rec/*.parquet"));
    let run = |out: &str, extra: &[&str]| {
        let out = s3.url(&format!("{prefix}/{out}"));
        let mut args = vec![
            "run",
            recipe.as_str(),
            "-i",
            input.as_str(),
            "-o",
            out.as_str(),
        ];
        args.extend_from_slice(extra);
        sagnac_with_env(dir.path(), &args, &s3.env())
    };
    let o = run("single", &[]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    let o = run("sharded", &["--shard", "1/2"]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    let merged_url = s3.url(&format!("{prefix}/sharded"));
    let o = sagnac_with_env(dir.path(), &["merge", &merged_url], &s3.env());
    assert_eq!(o.code, 1);
    assert!(o.stderr.contains("shard 0 of 2 missing"), "{}", o.stderr);
    assert!(o.stderr.contains(&merged_url), "{}", o.stderr);
    let o = run("sharded", &["--shard", "0/2"]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    let o = sagnac_with_env(dir.path(), &["merge", &merged_url], &s3.env());
    assert_eq!(o.code, 0, "{}", o.stderr);
    assert_no_secret(&s3, &o);
    // One run's objects, the summary byte for byte, and no shard prefix left.
    let single = listing(&store, &format!("{prefix}/single"));
    let merged = listing(&store, &format!("{prefix}/sharded"));
    assert_eq!(merged, single);
    for rel in &single {
        assert_eq!(
            store.get(&format!("{prefix}/sharded/{rel}")).unwrap(),
            store.get(&format!("{prefix}/single/{rel}")).unwrap(),
            "{rel}"
        );
    }
}

/// Accepts connections and never answers: a store that hangs.
fn silent_server() -> String {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || {
        let mut held = Vec::new();
        for c in listener.incoming() {
            held.push(c);
        }
    });
    format!("http://{addr}")
}

#[test]
fn store_errors_name_the_url_and_leave_no_summary() {
    let Some(s3) = s3("store_errors_name_the_url_and_leave_no_summary") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let store = s3.store();
    let prefix = S3::prefix("errors");
    let recording = simulated_recording(dir.path(), "a.parquet", &["duration_s=600"]);
    upload(&store, &format!("{prefix}/a.parquet"), &recording);
    let bytes = std::fs::read(&recording).unwrap();
    store
        .put(
            &format!("{prefix}/cut.parquet"),
            Bytes::copy_from_slice(&bytes[..bytes.len() / 2]),
        )
        .unwrap();
    store
        .put(
            &format!("{prefix}/theirs/data.txt"),
            Bytes::from_static(b"keep"),
        )
        .unwrap();
    let recipe = recipe_path("arw_dithered.toml");
    let good = s3.url(&format!("{prefix}/a.parquet"));
    let out = s3.url(&format!("{prefix}/out"));
    let run = |input: &str, out: &str, env: &[(&str, &str)]| {
        let o = sagnac_with_env(dir.path(), &["run", &recipe, "-i", input, "-o", out], env);
        assert_no_secret(&s3, &o);
        o
    };
    let no_summary = |key: &str| {
        assert!(
            !listing(&store, key).contains(&"summary.json".to_owned()),
            "{key} has a summary"
        );
    };

    // No credentials at all: said at once, without asking an instance-metadata service.
    let bare = [
        ("AWS_ENDPOINT_URL", s3.endpoint.as_str()),
        ("AWS_ALLOW_HTTP", "true"),
    ];
    let started = Instant::now();
    let o = run(&good, &out, &bare);
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(o.stderr.contains("no credentials"), "{}", o.stderr);
    assert!(o.stderr.contains(&good), "{}", o.stderr);
    assert!(started.elapsed() < Duration::from_secs(10));
    no_summary(&format!("{prefix}/out"));

    // No such bucket, no such object.
    let o = run("s3://sagnac-no-such-bucket/a.parquet", &out, &s3.env());
    assert_ne!(o.code, 0);
    assert!(
        o.stderr.contains("s3://sagnac-no-such-bucket/a.parquet"),
        "{}",
        o.stderr
    );
    assert!(o.stderr.contains("no such bucket"), "{}", o.stderr);
    let missing = s3.url(&format!("{prefix}/missing.parquet"));
    let o = run(&missing, &out, &s3.env());
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(
        o.stderr.contains(&format!("{missing} does not exist")),
        "{}",
        o.stderr
    );
    let o = run(
        &s3.url(&format!("{prefix}/none-*.parquet")),
        &out,
        &s3.env(),
    );
    assert_eq!(o.code, 2, "{}", o.stderr);
    assert!(o.stderr.contains("matches no object"), "{}", o.stderr);

    // A truncated object: an error naming it, nothing written.
    let cut = s3.url(&format!("{prefix}/cut.parquet"));
    let o = run(&cut, &out, &s3.env());
    assert_ne!(o.code, 0);
    assert!(o.stderr.contains(&cut), "{}", o.stderr);
    assert!(
        o.stderr.contains("not a readable Parquet file"),
        "{}",
        o.stderr
    );
    no_summary(&format!("{prefix}/out"));

    // Someone else's prefix is not replaced.
    let theirs = s3.url(&format!("{prefix}/theirs"));
    let o = run(&good, &theirs, &s3.env());
    assert_ne!(o.code, 0);
    assert!(o.stderr.contains("is not a sagnac result"), "{}", o.stderr);
    assert_eq!(listing(&store, &format!("{prefix}/theirs")), ["data.txt"]);

    // A store that never answers: retried with a short timeout, then an error naming the URL.
    let silent = silent_server();
    let hanging = [
        ("AWS_ENDPOINT_URL", silent.as_str()),
        ("AWS_ALLOW_HTTP", "true"),
        ("AWS_ACCESS_KEY_ID", s3.key_id.as_str()),
        ("AWS_SECRET_ACCESS_KEY", s3.secret.as_str()),
        ("SAGNAC_STORE_TIMEOUT_S", "0.5"),
        ("SAGNAC_STORE_RETRIES", "2"),
    ];
    let started = Instant::now();
    let o = run(&good, "local-out", &hanging);
    assert_ne!(o.code, 0);
    assert!(o.stderr.contains(&good), "{}", o.stderr);
    assert!(o.stderr.contains("did not answer in time"), "{}", o.stderr);
    assert!(o.stderr.contains("after 2 retries"), "{}", o.stderr);
    assert!(started.elapsed() < Duration::from_secs(20));
    assert!(!dir.path().join("local-out").exists());

    // Rejected credentials and denied access, on the server that checks them.
    let wrong = s3.auth_env("AKIAWRONGWRONGWRONG", "not-the-secret");
    let o = run(&s3.url("a.parquet"), "local-out", &wrong);
    assert_ne!(o.code, 0);
    assert!(
        o.stderr.contains("credentials were rejected"),
        "{}",
        o.stderr
    );
    let reader = s3.auth_env(&s3.reader_key_id, &s3.reader_secret);
    let root = format!("s3://{}", s3.bucket);
    let o = run(recording.to_str().unwrap(), &root, &reader);
    assert_eq!(o.code, 1, "{}", o.stderr);
    assert!(o.stderr.contains("access denied"), "{}", o.stderr);
    assert!(o.stderr.contains(&root), "{}", o.stderr);
    let auth = s3.client(&s3.auth_endpoint, &s3.auth_key_id, &s3.auth_secret);
    assert!(auth.list("").unwrap().is_empty(), "nothing was written");
}

#[test]
fn a_failed_run_keeps_the_old_results_and_an_interrupted_commit_is_replaced() {
    let Some(s3) = s3("a_failed_run_keeps_the_old_results_and_an_interrupted_commit_is_replaced")
    else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let store = s3.store();
    let prefix = S3::prefix("commit");
    let recording = simulated_recording(dir.path(), "a.parquet", &["duration_s=600"]);
    let mut bad = std::fs::File::create(dir.path().join("bad.parquet")).unwrap();
    bad.write_all(b"not parquet").unwrap();
    let recipe = recipe_path("arw_dithered.toml");
    let out = s3.url(&format!("{prefix}/out"));
    let run = |input: &Path| {
        sagnac_with_env(
            dir.path(),
            &["run", &recipe, "-i", input.to_str().unwrap(), "-o", &out],
            &s3.env(),
        )
    };
    let o = run(&recording);
    assert_eq!(o.code, 0, "{}", o.stderr);
    let summary_key = format!("{prefix}/out/summary.json");
    let first = store.get(&summary_key).unwrap();
    let committed = listing(&store, &format!("{prefix}/out"));

    // A run that fails leaves the previous results whole.
    let o = run(&dir.path().join("bad.parquet"));
    assert_ne!(o.code, 0);
    assert_eq!(store.get(&summary_key).unwrap(), first);
    assert_eq!(listing(&store, &format!("{prefix}/out")), committed);

    // What a run killed while moving its parts leaves: no summary, a marker, a stale part
    // and an upload's temporary prefix. A rerun takes the prefix and replaces it all.
    store
        .delete_all(std::slice::from_ref(&summary_key))
        .unwrap();
    for key in [
        ".sagnac-incomplete",
        "stale/x.parquet",
        ".sagnac-tmp-1-2/a/x.parquet",
    ] {
        store
            .put(
                &format!("{prefix}/out/{key}"),
                Bytes::from_static(b"left over"),
            )
            .unwrap();
    }
    let o = run(&recording);
    assert_eq!(o.code, 0, "{}", o.stderr);
    assert_eq!(listing(&store, &format!("{prefix}/out")), committed);
    assert_eq!(store.get(&summary_key).unwrap(), first);
}

#[test]
fn a_sharded_fan_in_in_the_store_merges_into_the_one_run() {
    let Some(s3) = s3("a_sharded_fan_in_in_the_store_merges_into_the_one_run") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let store = s3.store();
    let prefix = S3::prefix("fan-in");
    for (name, seed) in [("a", 1), ("b", 2), ("c", 3)] {
        let file = format!("{name}.parquet");
        simulated_recording(
            dir.path(),
            &file,
            &["duration_s=600", &format!("seed={seed}")],
        );
        upload(
            &store,
            &format!("{prefix}/rec/{file}"),
            &dir.path().join(&file),
        );
    }
    // Per file: one-minute means; over all files: a plot of them by source.
    let recipe = write(
        dir.path(),
        "fan.toml",
        r#"version = 1
[fan_in]
per_file = ["read", "average"]
[stages.read]
type = "read"
params = { path = "${input}" }
[stages.average]
type = "average"
inputs = ["read"]
params = { period_s = 60.0, columns = ["gyro_x"] }
[stages.plot]
type = "plot"
inputs = ["average"]
params = { file = "means", x = "time", facet = "source", layers = [{ y = "gyro_x" }], formats = ["svg"] }
[results]
keep = ["average"]
"#,
    );
    let recipe = recipe.to_str().unwrap();
    let input = s3.url(&format!("{prefix}/rec/*.parquet"));
    let run = |out: &str, extra: &[&str]| {
        let out = s3.url(&format!("{prefix}/{out}"));
        let mut args = vec!["run", recipe, "-i", input.as_str(), "-o", out.as_str()];
        args.extend_from_slice(extra);
        sagnac_with_env(dir.path(), &args, &s3.env())
    };
    let o = run("single", &[]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    for k in ["0/2", "1/2"] {
        let o = run("sharded", &["--shard", k]);
        assert_eq!(o.code, 0, "{k}: {}", o.stderr);
    }
    let o = sagnac_with_env(
        dir.path(),
        &["merge", &s3.url(&format!("{prefix}/sharded"))],
        &s3.env(),
    );
    assert_eq!(o.code, 0, "{}", o.stderr);
    let single = listing(&store, &format!("{prefix}/single"));
    assert_eq!(listing(&store, &format!("{prefix}/sharded")), single);
    assert!(single.contains(&"means.svg".to_owned()), "{single:?}");
    for rel in &single {
        assert_eq!(
            store.get(&format!("{prefix}/sharded/{rel}")).unwrap(),
            store.get(&format!("{prefix}/single/{rel}")).unwrap(),
            "{rel}"
        );
    }
}
