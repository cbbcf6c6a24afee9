//! Sharded batches: `--shard K/N` runs the files `k` of the sorted inputs with `k mod N = K`
//! into `OUT/shard-K-of-N/`, so that N processes started by a scheduler (a Slurm array, a
//! Kubernetes Indexed Job) share one batch with no coordination; [`merge`] then gathers the
//! shards into the batch a single run over all files gives: the same per-file results, in the
//! same order, under `OUT/`.

use std::path::{Path, PathBuf};

use serde_json::{Value, json};

use crate::exec::Progress;
use crate::fan_in_run::merge_fan_in;
use crate::output::{TempDir, write_json};
use crate::registry::Registry;
use crate::store::{ObjectUrl, SUMMARY, bucket, commit_moves, remote_url};

/// One shard of N.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// `K/N` with `0 <= K < N`.
    pub fn parse(text: &str) -> Result<Self, String> {
        let bad = || format!("`--shard {text}` must be K/N with 0 <= K < N, e.g. 3/16");
        let (k, n) = text.split_once('/').ok_or_else(bad)?;
        let index: usize = k.trim().parse().map_err(|_| bad())?;
        let count: usize = n.trim().parse().map_err(|_| bad())?;
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Self { index, count })
    }

    /// The positions in a sorted list of `len` inputs that are this shard's.
    pub fn select(self, len: usize) -> Vec<usize> {
        (self.index..len).step_by(self.count).collect()
    }

    /// The shard a result directory name `shard-K-of-N` names.
    pub fn from_dir_name(name: &str) -> Option<Self> {
        let (k, n) = name.strip_prefix("shard-")?.split_once("-of-")?;
        Self::parse(&format!("{k}/{n}")).ok()
    }

    /// The shard's result directory under `OUT`.
    pub fn dir_name(self) -> String {
        format!("shard-{}-of-{}", self.index, self.count)
    }

    /// What a shard's `summary.json` says of it: which shard, and the whole sorted input
    /// list it took its share of (so that a merge can check the shards belong together).
    pub fn summary(self, all: &[PathBuf]) -> Value {
        json!({
            "index": self.index,
            "count": self.count,
            "inputs": all.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        })
    }
}

/// What [`merge`] found.
#[derive(Debug)]
pub struct Merged {
    pub summary: Value,
    /// Per input in order: its name and its error, for the failed ones.
    pub failed: Vec<(String, String)>,
}

/// Gathers `out/shard-K-of-N/` into `out/`: `summary.json` with every file's entry in the
/// order of the sorted inputs, and the per-file result directories moved up. Every shard
/// must be there and finished (its `summary.json` is written last, so a shard killed halfway
/// has none); a missing one is an error naming the shard numbers, and nothing is moved.
///
/// Shards of a pipeline with `[fan_in]` hold their files' per-file results; the merge gathers
/// them and runs the gathering part once (planning the pipeline again over all inputs, with
/// the shards' `--set` values), so `OUT` is what one run over all files writes.
pub fn merge(out: &Path, registry: &Registry, progress: &dyn Progress) -> Result<Merged, String> {
    if let Some(url) = remote_url(out) {
        return merge_remote(&url?, registry, progress);
    }
    let entries = std::fs::read_dir(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let mut found: Vec<(Shard, PathBuf)> = Vec::new();
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if let Some(s) = Shard::from_dir_name(&name) {
            found.push((s, e.path()));
        }
    }
    let count = shard_count(found.iter().map(|(s, _)| *s), &out.display().to_string())?;
    let mut summaries: Vec<Option<Value>> = vec![None; count];
    for (s, dir) in &found {
        let text = std::fs::read_to_string(dir.join("summary.json")).ok();
        summaries[s.index] = text.and_then(|t| serde_json::from_str(&t).ok());
    }
    let fan_in = fan_in_summary(&summaries);
    let merged = gather_summaries(summaries).map_err(|e| format!("{}: {e}", out.display()))?;
    if let Some(first) = fan_in {
        let mut dirs = vec![PathBuf::new(); count];
        for (s, dir) in &found {
            dirs[s.index].clone_from(dir);
        }
        return merge_gathered(out, &first, merged, &dirs, registry, progress);
    }
    // Everything checked: move the per-file directories up, then write the summary last.
    for (s, dir) in &found {
        for e in std::fs::read_dir(dir).map_err(|e| format!("{}: {e}", dir.display()))? {
            let e = e.map_err(|e| format!("{}: {e}", dir.display()))?;
            if e.path().is_dir() {
                let target = out.join(e.file_name());
                if target.exists() {
                    std::fs::remove_dir_all(&target)
                        .map_err(|err| format!("{}: {err}", target.display()))?;
                }
                std::fs::rename(e.path(), &target)
                    .map_err(|err| format!("shard {}: {}: {err}", s.index, target.display()))?;
            }
        }
    }
    write_json(&out.join("summary.json"), &merged.summary)?;
    for (_, dir) in &found {
        let _ = std::fs::remove_dir_all(dir);
    }
    Ok(merged)
}

/// [`merge`] of shards under an object-store prefix: the per-file objects are copied up, the
/// summary written last, and the shard prefixes removed only then (a merge killed halfway
/// can be run again).
fn merge_remote(
    out: &ObjectUrl,
    registry: &Registry,
    progress: &dyn Progress,
) -> Result<Merged, String> {
    let b = bucket(out)?;
    let objects = b.list(&out.key)?;
    // (shard, key relative to the shard's prefix, full key)
    let mut parts: Vec<(Shard, String, String)> = Vec::new();
    for (key, _) in &objects {
        let rel = ObjectUrl {
            key: key.clone(),
            ..out.clone()
        }
        .strip_prefix(out)
        .unwrap_or_default();
        let Some((dir, rest)) = rel.split_once('/') else {
            continue;
        };
        if let Some(s) = Shard::from_dir_name(dir) {
            parts.push((s, rest.to_owned(), key.clone()));
        }
    }
    let count = shard_count(parts.iter().map(|(s, _, _)| *s), &out.to_string())?;
    let mut summaries: Vec<Option<Value>> = vec![None; count];
    for (s, rest, key) in &parts {
        if rest == SUMMARY {
            let bytes = b.get(key)?;
            summaries[s.index] = serde_json::from_slice(&bytes).ok();
        }
    }
    let fan_in = fan_in_summary(&summaries);
    let merged = gather_summaries(summaries).map_err(|e| format!("{out}: {e}"))?;
    if let Some(first) = fan_in {
        // The gather reads the shards' stored results and files: fetched into a local
        // directory (their summaries are read already).
        let local = TempDir::new("sagnac-merge-");
        let dirs: Vec<PathBuf> = (0..count)
            .map(|k| local.path().join(Shard { index: k, count }.dir_name()))
            .collect();
        for (s, rest, key) in parts.iter().filter(|(_, rest, _)| rest != SUMMARY) {
            let path = dirs[s.index].join(rest);
            if let Some(parent) = path.parent() {
                std::fs::create_dir_all(parent)
                    .map_err(|e| format!("{}: {e}", parent.display()))?;
            }
            std::fs::write(&path, b.get(key)?).map_err(|e| format!("{}: {e}", path.display()))?;
        }
        return merge_gathered(
            &PathBuf::from(out.to_string()),
            &first,
            merged,
            &dirs,
            registry,
            progress,
        );
    }
    let moves: Vec<(String, String)> = parts
        .iter()
        .filter(|(_, rest, _)| rest.contains('/'))
        .map(|(_, rest, key)| (key.clone(), out.join(rest).key))
        .collect();
    let sources: Vec<String> = parts.iter().map(|(_, _, key)| key.clone()).collect();
    let text = serde_json::to_string_pretty(&merged.summary).map_err(|e| e.to_string())? + "\n";
    commit_moves(out, &moves, text.as_bytes(), &sources)?;
    Ok(merged)
}

/// The first shard's summary when the shards are of a fan-in (the gather is the merge's).
fn fan_in_summary(summaries: &[Option<Value>]) -> Option<Value> {
    summaries
        .iter()
        .flatten()
        .next()
        .filter(|s| s.get("fan_in").is_some())
        .cloned()
}

/// The merge of a fan-in's shards (local directories by shard index): the gather, run once.
fn merge_gathered(
    out: &Path,
    first: &Value,
    merged: Merged,
    dirs: &[PathBuf],
    registry: &Registry,
    progress: &dyn Progress,
) -> Result<Merged, String> {
    let entries = merged.summary["files"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    let report = merge_fan_in(out, first, &entries, dirs, registry, progress)
        .map_err(|e| format!("{}: {e}", out.display()))?;
    Ok(Merged {
        summary: report.summary,
        failed: merged.failed,
    })
}

/// The number of shards the found ones are of; they must all be of one run.
fn shard_count(found: impl Iterator<Item = Shard>, shown: &str) -> Result<usize, String> {
    let found: Vec<Shard> = found.collect();
    let Some(count) = found.iter().map(|s| s.count).max() else {
        return Err(format!("{shown} holds no shard directories (shard-K-of-N)"));
    };
    if let Some(s) = found.iter().find(|s| s.count != count) {
        return Err(format!(
            "{shown} holds shards of {} and of {count}: merge the shards of one run",
            s.count
        ));
    }
    Ok(count)
}

/// The merged summary from every shard's (`None` for a shard missing or unfinished).
fn gather_summaries(summaries: Vec<Option<Value>>) -> Result<Merged, String> {
    let count = summaries.len();
    let missing: Vec<String> = (0..count)
        .filter(|&k| summaries[k].is_none())
        .map(|k| k.to_string())
        .collect();
    if !missing.is_empty() {
        return Err(format!(
            "shard{} {} of {count} missing or unfinished (no summary.json): rerun {} before merging",
            if missing.len() > 1 { "s" } else { "" },
            missing.join(", "),
            if missing.len() > 1 { "them" } else { "it" },
        ));
    }
    let summaries: Vec<Value> = summaries.into_iter().flatten().collect();
    let first = &summaries[0];
    for (k, s) in summaries.iter().enumerate() {
        if s["pipeline"] != first["pipeline"] || s["shard"]["inputs"] != first["shard"]["inputs"] {
            return Err(format!(
                "shard {k} ran another pipeline or other inputs than shard 0: merge the shards of one run"
            ));
        }
    }
    let inputs = first["shard"]["inputs"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    let mut files = Vec::with_capacity(inputs.len());
    let mut failed = Vec::new();
    for k in 0..inputs.len() {
        let shard = &summaries[k % count];
        let entry = shard["files"]
            .get(k / count)
            .cloned()
            .ok_or_else(|| format!("shard {} lacks the entry of input {k}", k % count))?;
        if entry["input"] != inputs[k] {
            return Err(format!(
                "shard {}'s entry {} is {} where input {k} is {}",
                k % count,
                k / count,
                entry["input"],
                inputs[k]
            ));
        }
        if entry["status"] != "ok" {
            failed.push((
                entry["input"].as_str().unwrap_or_default().to_owned(),
                entry["error"].as_str().unwrap_or_default().to_owned(),
            ));
        }
        files.push(entry);
    }
    let summary = json!({ "pipeline": first["pipeline"], "files": files });
    Ok(Merged { summary, failed })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_split_the_sorted_inputs_round_robin() {
        let s = Shard::parse("1/3").unwrap();
        assert_eq!(s.select(8), [1, 4, 7]);
        assert_eq!(s.dir_name(), "shard-1-of-3");
        assert_eq!(Shard::parse("0/1").unwrap().select(2), [0, 1]);
        assert!(Shard::parse("5/4").is_err());
        assert!(Shard::parse("1/0").is_err());
        assert!(Shard::parse("a/3").is_err());
        assert!(Shard::parse("3").is_err());
        // Every input is in exactly one shard.
        let mut all: Vec<usize> = (0..4)
            .flat_map(|k| Shard { index: k, count: 4 }.select(10))
            .collect();
        all.sort_unstable();
        assert_eq!(all, (0..10).collect::<Vec<_>>());
    }
}
