//! Results committed to an object store as a local results directory is: parts first under a
//! temporary prefix, then moved under the result prefix, `summary.json` written last as the
//! commit marker, the temporary prefix removed. Old results stay whole until the new ones are
//! fully uploaded; a run killed during the move leaves no `summary.json` (a marker says the
//! prefix is sagnac's), and a rerun replaces everything cleanly.

use std::path::{Path, PathBuf};

use bytes::Bytes;

use super::client::bucket;
use super::url::ObjectUrl;

/// The commit marker, as in a local results directory.
pub const SUMMARY: &str = "summary.json";

/// Left under a result prefix while its objects are being replaced.
const INCOMPLETE: &str = ".sagnac-incomplete";

/// Temporary prefixes of uploads in progress start with this.
const TEMPORARY: &str = ".sagnac-tmp-";

/// Checks that `out` may receive results before anything runs: the bucket answers with these
/// credentials, and the prefix is empty or holds sagnac results (whole or interrupted), so
/// no one else's objects are ever replaced.
pub fn check_target(out: &ObjectUrl) -> Result<(), String> {
    let b = bucket(out)?;
    let objects = b.list(&out.key)?;
    let names: Vec<String> = objects
        .iter()
        .filter_map(|(k, _)| relative(out, k))
        .collect();
    let ours = names.is_empty()
        || names.iter().any(|n| n == SUMMARY || n == INCOMPLETE)
        || names.iter().all(|n| {
            // Interrupted uploads, or the shards of a result waiting for their merge.
            n.starts_with(TEMPORARY)
                || n.split_once('/')
                    .is_some_and(|(d, _)| crate::shard::Shard::from_dir_name(d).is_some())
        });
    if !ours {
        return Err(format!(
            "{out} holds objects and is not a sagnac result (no {SUMMARY}); choose another --out"
        ));
    }
    // The results can be written: a probe under a temporary name, gone at once (a run of
    // an hour that could not store its results would be lost).
    let probe = out.join(&format!("{TEMPORARY}{}-probe", std::process::id()));
    b.put(&probe.key, Bytes::from_static(b"write check\n"))
        .and_then(|()| b.delete_all(&[probe.key]))
        .map_err(|e| format!("cannot write results under {out}: {e}"))
}

/// `key` relative to the prefix `out`, when it is under it.
fn relative(out: &ObjectUrl, key: &str) -> Option<String> {
    ObjectUrl {
        key: key.to_owned(),
        ..out.clone()
    }
    .strip_prefix(out)
}

/// Every file under `dir`, as `(path, name relative to dir with / separators)`, sorted.
fn files_under(dir: &Path) -> Result<Vec<(PathBuf, String)>, String> {
    let mut found = Vec::new();
    let mut pending = vec![dir.to_path_buf()];
    while let Some(d) = pending.pop() {
        for e in std::fs::read_dir(&d).map_err(|e| format!("{}: {e}", d.display()))? {
            let e = e.map_err(|e| format!("{}: {e}", d.display()))?;
            let path = e.path();
            if path.is_dir() {
                pending.push(path);
            } else {
                let rel = path
                    .strip_prefix(dir)
                    .map_err(|e| e.to_string())?
                    .components()
                    .map(|c| c.as_os_str().to_string_lossy().to_string())
                    .collect::<Vec<_>>()
                    .join("/");
                found.push((path, rel));
            }
        }
    }
    found.sort_by(|a, b| a.1.cmp(&b.1));
    Ok(found)
}

/// Uploads the finished local results directory `dir` as the results under `out`.
pub fn publish(dir: &Path, out: &ObjectUrl) -> Result<(), String> {
    let b = bucket(out)?;
    let files = files_under(dir)?;
    let summary = files
        .iter()
        .find(|(_, rel)| rel == SUMMARY)
        .ok_or_else(|| format!("{}: the results have no {SUMMARY}", dir.display()))?;
    let summary_bytes = Bytes::from(
        std::fs::read(&summary.0).map_err(|e| format!("{}: {e}", summary.0.display()))?,
    );
    let tmp = out.join(&format!("{TEMPORARY}{}", crate::output::unique_suffix()));
    let parts: Vec<&(PathBuf, String)> = files.iter().filter(|(_, rel)| rel != SUMMARY).collect();

    // 1. Parts under the temporary prefix; old results untouched if this fails.
    let mut uploads = Vec::with_capacity(parts.len());
    for (path, rel) in &parts {
        let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        uploads.push((tmp.join(rel).key, Bytes::from(bytes)));
    }
    let tmp_keys: Vec<String> = uploads.iter().map(|(k, _)| k.clone()).collect();
    if let Err(e) = b.put_all(uploads) {
        let _ = b.delete_all(&tmp_keys);
        return Err(e);
    }

    // 2. Replace the old results (and what interrupted runs left, their temporary prefixes
    // included) by the parts, then commit.
    let moves: Vec<(String, String)> = parts
        .iter()
        .zip(&tmp_keys)
        .map(|((_, rel), from)| (from.clone(), out.join(rel).key))
        .collect();
    replace(
        out,
        &moves,
        summary_bytes,
        &tmp_keys,
        Some(&format!("{}/", tmp.key)),
    )
}

/// Moves `(from, to)` objects in `out`'s bucket and writes `summary` as `out/summary.json`
/// last: the remote half of a merge. The sources are removed only after the commit, so a
/// merge killed halfway can be run again.
pub fn commit_moves(
    out: &ObjectUrl,
    moves: &[(String, String)],
    summary: &[u8],
    remove_after: &[String],
) -> Result<(), String> {
    replace(
        out,
        moves,
        Bytes::copy_from_slice(summary),
        remove_after,
        None,
    )
}

/// The commit under `out`, one way for runs and merges: the marker, the old summary gone
/// (with `clear_except`, every other object under `out` too, but the marker and the keys
/// starting with it), the objects moved, the summary written, then `sources` and the
/// marker removed.
fn replace(
    out: &ObjectUrl,
    moves: &[(String, String)],
    summary: Bytes,
    sources: &[String],
    clear_except: Option<&str>,
) -> Result<(), String> {
    let b = bucket(out)?;
    b.put(
        &out.join(INCOMPLETE).key,
        Bytes::from_static(b"results being replaced\n"),
    )?;
    b.delete_all(&[out.join(SUMMARY).key])?;
    if let Some(keep) = clear_except {
        let old: Vec<String> = b
            .list(&out.key)?
            .into_iter()
            .filter_map(|(k, _)| {
                let rel = relative(out, &k)?;
                (rel != INCOMPLETE && !k.starts_with(keep)).then_some(k)
            })
            .collect();
        b.delete_all(&old)?;
    }
    b.copy_all(moves)?;
    b.put(&out.join(SUMMARY).key, summary)?;
    b.delete_all(sources)?;
    b.delete_all(&[out.join(INCOMPLETE).key])?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::super::client::{Bucket, register_store};
    use super::*;

    fn bucket_named(name: &str) -> (ObjectUrl, Bucket) {
        let root = ObjectUrl::parse(&format!("s3://{name}")).unwrap();
        register_store(&root, Arc::new(object_store::memory::InMemory::new()));
        (root.clone(), bucket(&root).unwrap())
    }

    fn keys(b: &Bucket, prefix: &str) -> Vec<String> {
        b.list(prefix)
            .unwrap()
            .into_iter()
            .map(|(k, _)| k)
            .collect()
    }

    fn results_dir(files: &[(&str, &str)]) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        for (rel, text) in files {
            let path = dir.path().join(rel);
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(path, text).unwrap();
        }
        dir
    }

    #[test]
    fn results_replace_old_ones_whole_and_the_summary_is_the_commit() {
        let (root, b) = bucket_named("publish-replace");
        let out = root.join("runs/out");
        check_target(&out).unwrap();
        let first = results_dir(&[
            ("summary.json", "{1}"),
            ("a/fit.parquet", "1"),
            ("b/x", "1"),
        ]);
        publish(first.path(), &out).unwrap();
        assert_eq!(
            keys(&b, "runs/out"),
            [
                "runs/out/a/fit.parquet",
                "runs/out/b/x",
                "runs/out/summary.json"
            ]
        );
        // A rerun with fewer results: nothing of the old ones is left.
        check_target(&out).unwrap();
        let second = results_dir(&[("summary.json", "{2}"), ("a/fit.parquet", "2")]);
        publish(second.path(), &out).unwrap();
        assert_eq!(
            keys(&b, "runs/out"),
            ["runs/out/a/fit.parquet", "runs/out/summary.json"]
        );
        assert_eq!(b.get("runs/out/summary.json").unwrap().as_ref(), b"{2}");
        assert_eq!(b.get("runs/out/a/fit.parquet").unwrap().as_ref(), b"2");
        // A sibling prefix whose name starts the same is not touched.
        b.put("runs/output/keep", Bytes::from_static(b"k")).unwrap();
        publish(second.path(), &out).unwrap();
        assert_eq!(keys(&b, "runs/output"), ["runs/output/keep"]);
    }

    #[test]
    fn a_prefix_is_taken_only_when_it_is_empty_or_sagnacs() {
        let (root, b) = bucket_named("publish-target");
        b.put("theirs/data.csv", Bytes::from_static(b"x")).unwrap();
        let err = check_target(&root.join("theirs")).unwrap_err();
        assert!(
            err.contains("s3://publish-target/theirs holds objects"),
            "{err}"
        );
        assert_eq!(
            keys(&b, "theirs"),
            ["theirs/data.csv"],
            "the check leaves nothing"
        );
        // What an interrupted run leaves: only temporary parts, or the marker.
        b.put("a/.sagnac-tmp-7-1/x/fit.parquet", Bytes::from_static(b"x"))
            .unwrap();
        check_target(&root.join("a")).unwrap();
        b.put("b/.sagnac-incomplete", Bytes::from_static(b"x"))
            .unwrap();
        b.put("b/stale/fit.parquet", Bytes::from_static(b"x"))
            .unwrap();
        check_target(&root.join("b")).unwrap();
        let dir = results_dir(&[("summary.json", "{}"), ("r/fit.parquet", "new")]);
        publish(dir.path(), &root.join("b")).unwrap();
        assert_eq!(keys(&b, "b"), ["b/r/fit.parquet", "b/summary.json"]);
        publish(dir.path(), &root.join("a")).unwrap();
        assert_eq!(keys(&b, "a"), ["a/r/fit.parquet", "a/summary.json"]);
    }

    #[test]
    fn results_without_a_summary_are_not_published() {
        let (root, b) = bucket_named("publish-no-summary");
        let dir = results_dir(&[("a/fit.parquet", "1")]);
        let err = publish(dir.path(), &root.join("out")).unwrap_err();
        assert!(err.contains("no summary.json"), "{err}");
        assert!(keys(&b, "").is_empty());
    }
}
