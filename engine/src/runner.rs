//! One pipeline over zero, one or many input files: load, plan, execute, write results.
//!
//! With several inputs the pipeline runs once per file, files in parallel on the same pool;
//! a failing file is reported and the others still complete. A pipeline with `[fan_in]` runs
//! its per-file stages once per file and the rest once over all of them
//! ([`crate::fan_in`], [`run_fan_in`]).

use std::path::{Path, PathBuf};
use std::sync::{Mutex, PoisonError};

use rayon::prelude::*;
use serde_json::{Map, Value, json};

use crate::config::{PipelineConfig, UnsetVars, load_pipeline};
use crate::diagnostic::Diagnostics;
use crate::exec::{Progress, RunOutput, execute_into};
use crate::fan_in_run::run_fan_in;
use crate::output::{write_json, write_results};
use crate::plan::{PlannedPipeline, plan_pipeline};
use crate::plugin::with_pipeline_plugins;
use crate::registry::Registry;
use crate::results_dir::ResultsDir;
use crate::shard::Shard;
use crate::stage::CreateCtx;
use crate::table::Table;

/// What to run.
#[derive(Debug, Clone, Default)]
pub struct RunRequest {
    pub pipeline: PathBuf,
    pub inputs: Vec<PathBuf>,
    /// `--set name=value`.
    pub sets: Vec<(String, String)>,
    pub out: PathBuf,
    /// `--threads`; overrides `[settings] threads`.
    pub threads: Option<usize>,
    /// `--shard K/N`: run only this shard's share of the sorted inputs, into
    /// `out/shard-K-of-N` (see [`crate::shard`]).
    pub shard: Option<Shard>,
}

/// Why a run did not complete.
#[derive(Debug)]
pub enum RunFailure {
    /// The command line or pipeline is invalid (exit code 2).
    Invalid(Diagnostics),
    /// Running failed (exit code 1).
    Failed(String),
}

impl std::fmt::Display for RunFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Invalid(d) => write!(f, "{d}"),
            Self::Failed(m) => write!(f, "error: {m}"),
        }
    }
}

/// One file's outcome.
#[derive(Debug)]
pub struct FileOutcome {
    pub input: Option<PathBuf>,
    /// Result tables (small ones are also in `summary`), or the error text.
    pub outcome: Result<Vec<(String, Table)>, String>,
    pub warnings: Vec<String>,
    pub notes: Vec<String>,
}

/// A finished run (for a batch: possibly with failed files).
#[derive(Debug)]
pub struct RunReport {
    pub summary: Value,
    /// Per input file. In a fan-in run their results are empty: they are in `gathered`.
    pub files: Vec<FileOutcome>,
    /// A fan-in run's results over all files, with the gathering stages' warnings and notes.
    pub gathered: Option<FileOutcome>,
    pub out_dir: PathBuf,
}

impl RunReport {
    pub fn failed_files(&self) -> usize {
        self.files.iter().filter(|f| f.outcome.is_err()).count()
    }
}

fn sets_for(req: &RunRequest, input: Option<&Path>) -> Vec<(String, String)> {
    with_input(&req.sets, input.map(|i| i.display().to_string()).as_deref())
}

/// `--set` pairs with `input` set to `input` when there is one (replacing a `--set input=`).
pub(crate) fn with_input(sets: &[(String, String)], input: Option<&str>) -> Vec<(String, String)> {
    let mut sets = sets.to_vec();
    if let Some(i) = input {
        sets.retain(|(k, _)| k != "input");
        sets.push(("input".to_owned(), i.to_owned()));
    }
    sets
}

/// Loads and plans the pipeline for one input.
pub fn prepare(
    pipeline: &Path,
    sets: &[(String, String)],
    registry: &Registry,
    offline: bool,
) -> Result<PlannedPipeline, Diagnostics> {
    let unset = if offline {
        UnsetVars::Keep
    } else {
        UnsetVars::Error
    };
    let config: PipelineConfig = load_pipeline(pipeline, sets, unset)?;
    let registry = with_pipeline_plugins(registry, &config)?;
    let ctx = CreateCtx {
        offline,
        pipeline_dir: pipeline.parent().map(Path::to_path_buf).unwrap_or_default(),
    };
    plan_pipeline(config, &registry, &ctx)
}

pub(crate) fn thread_pool(threads: usize) -> Result<rayon::ThreadPool, RunFailure> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("sagnac-{i}"))
        .build()
        .map_err(|e| RunFailure::Failed(format!("cannot start worker threads: {e}")))
}

/// Runs a pipeline as the request says.
pub fn run(
    req: &RunRequest,
    registry: &Registry,
    progress: &dyn Progress,
) -> Result<RunReport, RunFailure> {
    let first = req.inputs.first().map(PathBuf::as_path);
    if load_pipeline(&req.pipeline, &sets_for(req, first), UnsetVars::Error)
        .is_ok_and(|c| c.fan_in.is_some())
    {
        return run_fan_in(req, registry, progress);
    }
    // Plan the first (or only) file up front: a pipeline that is invalid for reasons that do
    // not depend on the data fails the whole command with exit code 2.
    let planned = prepare(&req.pipeline, &sets_for(req, first), registry, false);
    let threads = req.threads.unwrap_or(match &planned {
        Ok(p) => p.config.settings.threads,
        Err(_) => 0,
    });
    let pool = thread_pool(threads)?;
    let pipeline_name = req.pipeline.display().to_string();

    if req.inputs.len() <= 1 && req.shard.is_none() {
        let planned = planned.map_err(RunFailure::Invalid)?;
        let staging = ResultsDir::create(&req.out).map_err(RunFailure::Failed)?;
        let (mut output, results) = pool
            .install(|| run_planned(&planned, &req.inputs, staging.path(), progress))
            .map_err(RunFailure::Failed)?;
        let summary = json!({
            "pipeline": pipeline_name,
            "inputs": req.inputs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
            "results": Value::Object(results),
            "warnings": output.warnings,
            "notes": output.notes,
        });
        write_json(&staging.path().join("summary.json"), &summary).map_err(RunFailure::Failed)?;
        let out_dir = staging
            .commit_with([&mut output])
            .map_err(RunFailure::Failed)?;
        let files = vec![FileOutcome {
            input: req.inputs.first().cloned(),
            outcome: Ok(std::mem::take(&mut output.results)),
            warnings: std::mem::take(&mut output.warnings),
            notes: std::mem::take(&mut output.notes),
        }];
        return Ok(RunReport {
            summary,
            files,
            gathered: None,
            out_dir,
        });
    }

    // Batch. A problem that no input file can fix (a TOML or stage-type error) is invalid for
    // all files alike; data-dependent planning errors fail only their file.
    if let Err(d) = &planned
        && load_pipeline(&req.pipeline, &sets_for(req, first), UnsetVars::Error)
            .and_then(|c| with_pipeline_plugins(registry, &c).map(drop))
            .is_err()
    {
        return Err(RunFailure::Invalid(d.clone()));
    }
    drop(planned);
    // A shard's files and result directories are those a run over all of them would give.
    let (inputs, dirs, out, shard) = match req.shard {
        None => (
            req.inputs.clone(),
            batch_dir_names(&req.inputs),
            req.out.clone(),
            None,
        ),
        Some(s) => {
            let mut all = req.inputs.clone();
            all.sort();
            let names = batch_dir_names(&all);
            let mine = s.select(all.len());
            (
                mine.iter().map(|&k| all[k].clone()).collect(),
                mine.iter().map(|&k| names[k].clone()).collect(),
                req.out.join(s.dir_name()),
                Some(s.summary(&all)),
            )
        }
    };
    let staging = ResultsDir::create(&out).map_err(RunFailure::Failed)?;
    let outcomes: Vec<(FileOutcome, Value, Option<RunOutput>)> = pool.install(|| {
        inputs
            .par_iter()
            .zip(&dirs)
            .map(|(input, dir)| {
                // What this file's stages said before it failed, kept for its outcome.
                let before_failure = FailureRecorder::new(progress);
                let one = || -> Result<(RunOutput, Map<String, Value>), String> {
                    let planned =
                        prepare(&req.pipeline, &sets_for(req, Some(input)), registry, false)
                            .map_err(|d| d.to_string())?;
                    run_planned(
                        &planned,
                        std::slice::from_ref(input),
                        &staging.path().join(dir),
                        &before_failure,
                    )
                };
                match one() {
                    Ok((mut output, results)) => {
                        let entry = json!({
                            "input": input.display().to_string(),
                            "status": "ok",
                            "error": Value::Null,
                            "results": Value::Object(results),
                            "warnings": output.warnings,
                            "notes": output.notes,
                        });
                        let outcome = FileOutcome {
                            input: Some(input.clone()),
                            outcome: Ok(std::mem::take(&mut output.results)),
                            warnings: output.warnings.clone(),
                            notes: output.notes.clone(),
                        };
                        (outcome, entry, Some(output))
                    }
                    Err(e) => {
                        let _ = std::fs::remove_dir_all(staging.path().join(dir));
                        let (warnings, notes) = before_failure.take();
                        let entry = json!({
                            "input": input.display().to_string(),
                            "status": "failed",
                            "error": e,
                            "results": {},
                            "warnings": warnings,
                            "notes": notes,
                        });
                        let outcome = FileOutcome {
                            input: Some(input.clone()),
                            outcome: Err(e),
                            warnings,
                            notes,
                        };
                        (outcome, entry, None)
                    }
                }
            })
            .collect()
    });
    let mut files = Vec::new();
    let mut entries = Vec::new();
    let mut outputs = Vec::new();
    for (f, e, o) in outcomes {
        files.push(f);
        entries.push(e);
        outputs.extend(o);
    }
    let mut summary = json!({ "pipeline": pipeline_name, "files": entries });
    if let Some(shard) = shard {
        summary["shard"] = shard;
    }
    write_json(&staging.path().join("summary.json"), &summary).map_err(RunFailure::Failed)?;
    let out_dir = staging
        .commit_with(&mut outputs)
        .map_err(RunFailure::Failed)?;
    Ok(RunReport {
        summary,
        files,
        gathered: None,
        out_dir,
    })
}

/// Forwards a run's progress and keeps what its stages said before it failed: in a batch
/// every file reports its own, next to its error.
pub(crate) struct FailureRecorder<'a> {
    inner: &'a dyn Progress,
    said: Mutex<(Vec<String>, Vec<String>)>,
}

impl<'a> FailureRecorder<'a> {
    pub(crate) fn new(inner: &'a dyn Progress) -> Self {
        Self {
            inner,
            said: Mutex::new((Vec::new(), Vec::new())),
        }
    }

    /// The warnings and notes of a failed run (empty if it did not fail in a stage).
    pub(crate) fn take(&self) -> (Vec<String>, Vec<String>) {
        std::mem::take(&mut *self.said.lock().unwrap_or_else(PoisonError::into_inner))
    }
}

impl Progress for FailureRecorder<'_> {
    fn stage_started(&self, stage: &str) {
        self.inner.stage_started(stage);
    }

    fn stage_finished(&self, stage: &str, seconds: f64) {
        self.inner.stage_finished(stage, seconds);
    }

    fn run_failed(&self, warnings: &[String], notes: &[String]) {
        let mut said = self.said.lock().unwrap_or_else(PoisonError::into_inner);
        said.0.extend_from_slice(warnings);
        said.1.extend_from_slice(notes);
    }
}

pub(crate) fn run_planned(
    planned: &PlannedPipeline,
    inputs: &[PathBuf],
    dir: &Path,
    progress: &dyn Progress,
) -> Result<(RunOutput, Map<String, Value>), String> {
    let mut output = execute_into(
        planned,
        inputs,
        planned.config.settings.batch_rows,
        Some(dir),
        progress,
    )
    .map_err(|e| e.to_string())?;
    match write_results(dir, &output.results) {
        Ok(summary) => Ok((output, summary)),
        Err(e) => {
            output.discard_files();
            Err(e)
        }
    }
}

/// Result directory names for a batch: the file stems, made unique.
pub(crate) fn batch_dir_names(inputs: &[PathBuf]) -> Vec<String> {
    let mut names: Vec<String> = Vec::with_capacity(inputs.len());
    for p in inputs {
        let stem = p
            .file_stem()
            .map_or_else(|| "input".to_owned(), |s| s.to_string_lossy().to_string());
        let mut name = stem.clone();
        let mut k = 2;
        while names.contains(&name) {
            name = format!("{stem}-{k}");
            k += 1;
        }
        names.push(name);
    }
    names
}
