//! Planning and running a pipeline with `[fan_in]` (see [`crate::fan_in`]): every file's
//! per-file part planned first, then the gathering part against the gathered schemas; the
//! per-file parts run with at most one file per worker thread in flight, so memory is bounded
//! by the files being worked on, not by the whole set; then the gathering part runs once.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

use serde_json::{Value, json};

use crate::config::{PipelineConfig, UnsetVars, load_pipeline};
use crate::diagnostic::{Diagnostic, Diagnostics};
use crate::exec::{Progress, RunOutput, execute_into};
use crate::fan_in::{
    INPUT_PROBE, OnFailure, check, gather_config, is_whole_result, per_file_config,
};
use crate::gather::{GatheredFactory, GatheredSlots, gather_tables, gathered_schema};
use crate::output::{write_json, write_results};
use crate::plan::{PlannedPipeline, plan_pipeline};
use crate::plugin::with_pipeline_plugins;
use crate::registry::Registry;
use crate::results_dir::ResultsDir;
use crate::runner::{
    FailureRecorder, FileOutcome, RunFailure, RunReport, RunRequest, batch_dir_names, thread_pool,
    with_input,
};
use crate::stage::CreateCtx;
use crate::table::Table;

/// One input file of a fan-in: its per-file part planned against it, or why it could not be.
#[derive(Debug)]
pub struct PlannedFile {
    pub input: Option<PathBuf>,
    /// The file's stem, made unique: its rows' `source` and its result directory.
    pub source: String,
    pub plan: Result<PlannedPipeline, String>,
}

impl PlannedFile {
    /// The input as messages name it.
    fn shown(&self) -> String {
        self.input
            .as_ref()
            .map_or_else(|| "the input".to_owned(), |p| p.display().to_string())
    }
}

/// A per-file result gathered over the files.
#[derive(Debug)]
pub struct GatheredResult {
    /// `id` or `id.port`, as the per-file part's result is named.
    pub name: String,
    pub stage: String,
    pub port: usize,
    pub schema: arrow::datatypes::SchemaRef,
    /// A result of the whole pipeline (else only read by the gathering part).
    pub whole_result: bool,
}

/// A fan-in pipeline planned for its input files.
#[derive(Debug)]
pub struct PlannedFanIn {
    /// The pipeline as loaded for the first file.
    pub config: PipelineConfig,
    pub files: Vec<PlannedFile>,
    pub gathered: Vec<GatheredResult>,
    /// The gathering part, with the stand-in stages' ids; `None` when every stage is per file.
    pub gather: Option<(PlannedPipeline, Vec<String>)>,
    slots: Vec<(String, Arc<GatheredSlots>)>,
}

/// The type name of the stand-in for per-file stage `id` in the gathering part.
fn stand_in_kind(id: &str) -> String {
    format!("{id} (gathered)")
}

fn file_diagnostics(input: &Path, d: Diagnostics) -> Vec<Diagnostic> {
    d.0.into_iter()
        .map(|mut x| {
            x.message = format!("input {}: {}", input.display(), x.message);
            x
        })
        .collect()
}

/// Plans a fan-in pipeline over `inputs`. With none and `offline`, the per-file part is
/// planned as `validate` does without an input. Problems that concern the pipeline or the set
/// of files (a schema or `agree` key that differs between files) are returned, all at once; a
/// file whose own planning fails is returned as such when `[fan_in] on_failure = "continue"`,
/// and is an error otherwise.
pub fn plan_fan_in(
    pipeline: &Path,
    sets: &[(String, String)],
    inputs: &[PathBuf],
    registry: &Registry,
    offline: bool,
) -> Result<PlannedFanIn, Diagnostics> {
    let unset = if offline && inputs.is_empty() {
        UnsetVars::Keep
    } else {
        UnsetVars::Error
    };
    let first = inputs.first().map(|p| p.display().to_string());
    let config = load_pipeline(pipeline, &with_input(sets, first.as_deref()), unset)?;
    let probe = load_pipeline(pipeline, &with_input(sets, Some(INPUT_PROBE)), unset)?;
    let fan_in = config.fan_in.clone().expect("a fan-in pipeline");
    let mut errors = check(&config, &probe);
    if inputs.is_empty() && !offline {
        errors.push(
            Diagnostic::new("the pipeline has `[fan_in]` but no input file was given")
                .at(&config.source, fan_in.span.clone())
                .note("give the files with `--input 'runs/*.parquet'` (or several `--input`)"),
        );
    }
    if !errors.is_empty() {
        return Err(Diagnostics(errors));
    }
    let registry = with_pipeline_plugins(registry, &config)?;
    let ctx = CreateCtx {
        offline,
        pipeline_dir: pipeline.parent().map(Path::to_path_buf).unwrap_or_default(),
    };

    // Every file's per-file part, planned against that file.
    let sources = batch_dir_names(inputs);
    let mut files: Vec<PlannedFile> = Vec::new();
    if inputs.is_empty() {
        files.push(PlannedFile {
            input: None,
            source: "input".to_owned(),
            plan: plan_pipeline(per_file_config(&config), &registry, &ctx)
                .map_err(|d| d.to_string()),
        });
    }
    for (input, source) in inputs.iter().zip(sources) {
        let shown = input.display().to_string();
        let plan = load_pipeline(pipeline, &with_input(sets, Some(&shown)), unset)
            .and_then(|c| plan_pipeline(per_file_config(&c), &registry, &ctx));
        let plan = match plan {
            Ok(p) => Ok(p),
            Err(d) if fan_in.on_failure == OnFailure::Stop => {
                errors.extend(file_diagnostics(input, d));
                continue;
            }
            Err(d) => Err(Diagnostics(file_diagnostics(input, d)).to_string()),
        };
        files.push(PlannedFile {
            input: Some(input.clone()),
            source,
            plan,
        });
    }
    if !errors.is_empty() {
        return Err(Diagnostics(errors));
    }
    let planned: Vec<(&PlannedFile, &PlannedPipeline)> = files
        .iter()
        .filter_map(|f| f.plan.as_ref().ok().map(|p| (f, p)))
        .collect();
    let Some(&(_, reference)) = planned.first() else {
        let all: Vec<Diagnostic> = files
            .iter()
            .filter_map(|f| f.plan.as_ref().err())
            .map(|e| Diagnostic::new(e.trim_end().to_owned()))
            .chain([Diagnostic::new("no input file could be planned")])
            .collect();
        return Err(Diagnostics(all));
    };

    // `agree`: one value per key across the files, in every per-file output that carries it.
    for (key, span) in &fan_in.agree {
        let mut carried = false;
        for (f, p) in &planned[1..] {
            let differs = reference
                .stages
                .iter()
                .zip(&p.stages)
                .flat_map(|(a, b)| {
                    a.plan
                        .outputs
                        .iter()
                        .zip(&b.plan.outputs)
                        .map(move |(x, y)| (a, x, y))
                })
                .find(|(_, x, y)| x.metadata().get(key) != y.metadata().get(key));
            if let Some((stage, x, y)) = differs {
                let value = |s: &arrow::datatypes::Schema| {
                    s.metadata()
                        .get(key)
                        .map_or_else(|| "not given".to_owned(), |v| format!("`{v}`"))
                };
                errors.push(
                    Diagnostic::new(format!(
                        "input {}: metadata `{key}` is {} in the output of `{}`, but {} for {}",
                        f.shown(),
                        value(y),
                        stage.id,
                        value(x),
                        planned[0].0.shown()
                    ))
                    .at(&config.source, span.clone())
                    .label("`agree` requires one value across the input files"),
                );
            }
        }
        carried |= reference.stages.iter().any(|s| {
            s.plan
                .outputs
                .iter()
                .any(|o| o.metadata().contains_key(key))
        });
        // Validating without an input, the per-file part is planned on defaults that carry
        // no file metadata.
        if !carried && !inputs.is_empty() {
            errors.push(
                Diagnostic::new(format!(
                    "no per-file output carries metadata `{key}` named in `[fan_in] agree`"
                ))
                .at(&config.source, span.clone()),
            );
        }
    }

    // The gathered schema of every per-file result.
    let mut gathered = Vec::new();
    for r in &reference.results {
        let stage = reference.stages[r.node].id.clone();
        let schemas: Vec<(String, &arrow::datatypes::Schema)> = planned
            .iter()
            .map(|(f, p)| (f.shown(), p.stages[r.node].plan.outputs[r.port].as_ref()))
            .collect();
        let named: Vec<(&str, &arrow::datatypes::Schema)> =
            schemas.iter().map(|(n, s)| (n.as_str(), *s)).collect();
        match gathered_schema(&fan_in.source_column, &named) {
            Ok(schema) => {
                let port_names = &reference.stages[r.node].port_names;
                gathered.push(GatheredResult {
                    name: r.name.clone(),
                    whole_result: is_whole_result(&config, &stage, port_names, r.port),
                    stage,
                    port: r.port,
                    schema,
                });
            }
            Err(e) => errors.push(
                Diagnostic::new(format!("the output `{}` cannot be gathered: {e}", r.name))
                    .at(&config.source, fan_in.span.clone()),
            ),
        }
    }
    if !errors.is_empty() {
        return Err(Diagnostics(errors));
    }

    // The gathering part, each per-file stage it reads standing in as a source.
    let mut slots = Vec::new();
    let gather = match gather_config(&config, stand_in_kind) {
        None => None,
        Some(part) => {
            let mut with_stand_ins = Registry::clone(&registry);
            let mut stand_ins = Vec::new();
            for sc in part
                .stages
                .iter()
                .filter(|s| s.kind == stand_in_kind(&s.id))
            {
                let original = reference
                    .stages
                    .iter()
                    .find(|s| s.id == sc.id)
                    .expect("a gathered stage is per file");
                let schemas = (0..original.port_names.len())
                    .map(|port| {
                        gathered
                            .iter()
                            .find(|g| g.stage == sc.id && g.port == port)
                            .map_or_else(
                                || Arc::new(arrow::datatypes::Schema::empty()),
                                |g| g.schema.clone(),
                            )
                    })
                    .collect();
                let cell = GatheredSlots::new(schemas);
                let ports = registry
                    .get(&original.kind)
                    .map(|f| f.doc().outputs.clone())
                    .unwrap_or_default();
                with_stand_ins
                    .register_from(
                        Arc::new(GatheredFactory::new(
                            &sc.kind,
                            &original.kind,
                            &ports,
                            cell.clone(),
                        )),
                        "fan-in",
                    )
                    .map_err(|e| Diagnostics(vec![Diagnostic::new(e.to_string())]))?;
                slots.push((sc.id.clone(), cell));
                stand_ins.push(sc.id.clone());
            }
            Some((plan_pipeline(part, &with_stand_ins, &ctx)?, stand_ins))
        }
    };
    Ok(PlannedFanIn {
        config,
        files,
        gathered,
        gather,
        slots,
    })
}

/// The plans `validate` shows for a fan-in pipeline: the per-file part (for `input`, or
/// without one) and the gathering part.
pub fn validate_fan_in(
    pipeline: &Path,
    sets: &[(String, String)],
    input: Option<&Path>,
    registry: &Registry,
) -> Result<Vec<PlannedPipeline>, Diagnostics> {
    let inputs: Vec<PathBuf> = input.map(Path::to_path_buf).into_iter().collect();
    let planned = plan_fan_in(pipeline, sets, &inputs, registry, input.is_none())?;
    let mut out = Vec::new();
    for f in planned.files {
        out.push(f.plan.map_err(|e| Diagnostics(vec![Diagnostic::new(e)]))?);
    }
    out.extend(planned.gather.map(|(p, _)| p));
    Ok(out)
}

/// What one file's per-file part did.
struct FileRun {
    output: Result<RunOutput, String>,
    warnings: Vec<String>,
    notes: Vec<String>,
}

/// Where per-file results a shard stores for the gather live, under its directory.
pub const PER_FILE_DIR: &str = ".per-file";

/// Runs a fan-in pipeline as the request says. With `--shard K/N` only the per-file parts of
/// the shard's files run, and their results are stored for [`merge_fan_in`].
pub fn run_fan_in(
    req: &RunRequest,
    registry: &Registry,
    progress: &dyn Progress,
) -> Result<RunReport, RunFailure> {
    // A shard plans every file (footers only), as a single run would, so that its sources and
    // its checks across the files are the same; it runs only its own.
    let mut inputs = req.inputs.clone();
    if req.shard.is_some() {
        inputs.sort();
    }
    let planned = plan_fan_in(&req.pipeline, &req.sets, &inputs, registry, false)
        .map_err(RunFailure::Invalid)?;
    let fan_in = planned.config.fan_in.clone().expect("a fan-in pipeline");
    let settings = planned.config.settings.clone();
    let pool = thread_pool(req.threads.unwrap_or(settings.threads))?;
    let (out, selected) = match req.shard {
        None => (req.out.clone(), (0..planned.files.len()).collect()),
        Some(s) => (req.out.join(s.dir_name()), s.select(planned.files.len())),
    };
    let staging = ResultsDir::create(&out).map_err(RunFailure::Failed)?;
    let runs = run_files(
        &planned,
        &selected,
        &inputs,
        staging.path(),
        &pool,
        progress,
    );
    if fan_in.on_failure == OnFailure::Stop
        && let Some((f, r)) = planned
            .files
            .iter()
            .zip(&runs)
            .find_map(|(f, r)| r.as_ref().filter(|r| r.output.is_err()).map(|r| (f, r)))
    {
        progress.run_failed(&r.warnings, &r.notes);
        let e = r.output.as_ref().err().cloned().unwrap_or_default();
        return Err(RunFailure::Failed(format!(
            "input {}: {e} (`[fan_in] on_failure = \"stop\"`: the run stops at the first failed file)",
            f.shown()
        )));
    }
    match req.shard {
        Some(s) => store_shard(req, &planned, &inputs, &selected, runs, staging, s),
        None => gather_and_commit(
            &planned,
            runs,
            &Finish {
                pipeline: req.pipeline.display().to_string(),
                inputs: &inputs,
            },
            staging,
            progress,
        ),
    }
}

/// Runs the per-file parts of files `selected`: every worker thread takes the next file when
/// it is done with one, so at most one file per thread is in flight; a failure under "stop"
/// starts no more. The others are `None`.
fn run_files(
    planned: &PlannedFanIn,
    selected: &[usize],
    inputs: &[PathBuf],
    staging: &Path,
    pool: &rayon::ThreadPool,
    progress: &dyn Progress,
) -> Vec<Option<FileRun>> {
    let fan_in = planned.config.fan_in.as_ref().expect("a fan-in pipeline");
    let batch_rows = planned.config.settings.batch_rows;
    let n = planned.files.len();
    let runs: Vec<Mutex<Option<FileRun>>> = (0..n).map(|_| Mutex::new(None)).collect();
    let next = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    pool.broadcast(|_| {
        while !stop.load(Ordering::SeqCst) {
            let j = next.fetch_add(1, Ordering::SeqCst);
            let Some(&k) = selected.get(j) else {
                break;
            };
            let file = &planned.files[k];
            let recorder = FailureRecorder::new(progress);
            let output = match &file.plan {
                Err(e) => Err(e.trim_end().to_owned()),
                Ok(p) => execute_into(
                    p,
                    inputs,
                    batch_rows,
                    Some(&staging.join(&file.source)),
                    &recorder,
                )
                .map_err(|e| e.to_string()),
            };
            let (mut warnings, mut notes) = recorder.take();
            if let Ok(o) = &output {
                warnings.clone_from(&o.warnings);
                notes.clone_from(&o.notes);
            } else {
                // Its result files (plots) are not results of the run.
                let _ = std::fs::remove_dir_all(staging.join(&file.source));
                if fan_in.on_failure == OnFailure::Stop {
                    stop.store(true, Ordering::SeqCst);
                }
            }
            *runs[k].lock().unwrap_or_else(PoisonError::into_inner) = Some(FileRun {
                output,
                warnings,
                notes,
            });
        }
    });
    runs.into_iter()
        .map(|m| m.into_inner().unwrap_or_else(PoisonError::into_inner))
        .collect()
}

/// A file's entry in a summary.
fn file_entry(f: &PlannedFile, r: Option<&FileRun>) -> Value {
    let (status, error) = match r.map(|r| &r.output) {
        None => ("not run", None),
        Some(Ok(_)) => ("ok", None),
        Some(Err(e)) => ("failed", Some(e.clone())),
    };
    json!({
        "input": f.shown(),
        "source": f.source,
        "status": status,
        "error": error,
        "warnings": r.map(|r| r.warnings.clone()).unwrap_or_default(),
        "notes": r.map(|r| r.notes.clone()).unwrap_or_default(),
    })
}

/// A file's outcome in the report (its per-file results are gathered, not its own).
fn file_outcome(f: &PlannedFile, r: Option<&FileRun>) -> FileOutcome {
    FileOutcome {
        input: f.input.clone(),
        outcome: match r.map(|r| &r.output) {
            Some(Ok(_)) => Ok(Vec::new()),
            Some(Err(e)) => Err(e.clone()),
            None => Err("not run".to_owned()),
        },
        warnings: r.map(|r| r.warnings.clone()).unwrap_or_default(),
        notes: r.map(|r| r.notes.clone()).unwrap_or_default(),
    }
}

/// A shard of a fan-in: its files' per-file results stored under `.per-file/<source>/` for
/// the gather, their files (plots) under `<source>/`, and a summary that says how to plan
/// the whole again (the pipeline file and `--set` values).
fn store_shard(
    req: &RunRequest,
    planned: &PlannedFanIn,
    inputs: &[PathBuf],
    selected: &[usize],
    runs: Vec<Option<FileRun>>,
    staging: ResultsDir,
    shard: crate::shard::Shard,
) -> Result<RunReport, RunFailure> {
    let mut entries = Vec::new();
    let mut files = Vec::new();
    for &k in selected {
        let (f, r) = (&planned.files[k], runs[k].as_ref());
        if let Some(Ok(o)) = r.map(|r| &r.output) {
            write_results(
                &staging.path().join(PER_FILE_DIR).join(&f.source),
                &o.results,
            )
            .map_err(RunFailure::Failed)?;
        }
        entries.push(file_entry(f, r));
        files.push(file_outcome(f, r));
    }
    let pipeline_file = std::fs::canonicalize(&req.pipeline)
        .unwrap_or_else(|_| req.pipeline.clone())
        .display()
        .to_string();
    let summary = json!({
        "pipeline": req.pipeline.display().to_string(),
        "shard": shard.summary(inputs),
        "fan_in": {
            "pipeline_file": pipeline_file,
            "sets": req.sets.iter().map(|(k, v)| json!([k, v])).collect::<Vec<_>>(),
        },
        "files": entries,
    });
    write_json(&staging.path().join("summary.json"), &summary).map_err(RunFailure::Failed)?;
    let mut outputs: Vec<RunOutput> = runs
        .into_iter()
        .flatten()
        .filter_map(|r| r.output.ok())
        .collect();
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

/// The gather of a sharded fan-in run: the shards' stored per-file results (their result
/// directories, local, by shard index) gathered as one run over all files gathers them, the
/// gathering part run once, and everything committed to `out` as that run writes it.
/// `first` is shard 0's summary, `entries` every file's entry in input order.
pub fn merge_fan_in(
    out: &Path,
    first: &Value,
    entries: &[Value],
    shard_dirs: &[PathBuf],
    registry: &Registry,
    progress: &dyn Progress,
) -> Result<RunReport, String> {
    let given = first["pipeline"].as_str().unwrap_or_default().to_owned();
    // The pipeline as the shards ran it; where it was, or where it is named from here.
    let pipeline = first["fan_in"]["pipeline_file"]
        .as_str()
        .map(PathBuf::from)
        .filter(|p| p.is_file())
        .unwrap_or_else(|| PathBuf::from(&given));
    let sets: Vec<(String, String)> = first["fan_in"]["sets"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|kv| Some((kv[0].as_str()?.to_owned(), kv[1].as_str()?.to_owned())))
        .collect();
    let inputs: Vec<PathBuf> = first["shard"]["inputs"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|i| i.as_str().map(PathBuf::from))
        .collect();
    let planned = plan_fan_in(&pipeline, &sets, &inputs, registry, false).map_err(|d| {
        format!(
            "planning {} again over the shards' inputs failed:\n{d}",
            pipeline.display()
        )
    })?;
    let count = shard_dirs.len();
    let staging = ResultsDir::create(out)?;
    let mut runs = Vec::with_capacity(planned.files.len());
    for (k, f) in planned.files.iter().enumerate() {
        let entry = &entries[k];
        if entry["source"].as_str() != Some(f.source.as_str()) {
            return Err(format!(
                "input {}: shard {} stored it as `{}`, planned here as `{}`",
                f.shown(),
                k % count,
                entry["source"],
                f.source
            ));
        }
        let dir = &shard_dirs[k % count];
        let said = |key: &str| -> Vec<String> {
            entry[key]
                .as_array()
                .into_iter()
                .flatten()
                .filter_map(|v| v.as_str().map(str::to_owned))
                .collect()
        };
        let output = match entry["status"].as_str() {
            Some("ok") => {
                let stored = dir.join(PER_FILE_DIR).join(&f.source);
                let results = planned
                    .gathered
                    .iter()
                    .map(|g| {
                        let path = stored.join(crate::output::result_file_name(&g.name));
                        crate::output::read_parquet(&path)
                            .map(|t| (g.name.clone(), t))
                            .map_err(|e| format!("shard {}: {e}", k % count))
                    })
                    .collect::<Result<Vec<_>, _>>()?;
                copy_dir(&dir.join(&f.source), &staging.path().join(&f.source))?;
                Some(Ok(RunOutput::from_results(
                    results,
                    said("warnings"),
                    said("notes"),
                )))
            }
            Some("failed") => Some(Err(entry["error"].as_str().unwrap_or_default().to_owned())),
            _ => None,
        };
        runs.push(output.map(|output| FileRun {
            output,
            warnings: said("warnings"),
            notes: said("notes"),
        }));
    }
    gather_and_commit(
        &planned,
        runs,
        &Finish {
            pipeline: given,
            inputs: &inputs,
        },
        staging,
        progress,
    )
    .map_err(|f| match f {
        RunFailure::Invalid(d) => d.to_string(),
        RunFailure::Failed(m) => m,
    })
}

/// Copies the files under `from` (absent: nothing) to `to`.
fn copy_dir(from: &Path, to: &Path) -> Result<(), String> {
    if !from.is_dir() {
        return Ok(());
    }
    std::fs::create_dir_all(to).map_err(|e| format!("{}: {e}", to.display()))?;
    for e in std::fs::read_dir(from).map_err(|e| format!("{}: {e}", from.display()))? {
        let e = e.map_err(|e| format!("{}: {e}", from.display()))?;
        let target = to.join(e.file_name());
        if e.path().is_dir() {
            copy_dir(&e.path(), &target)?;
        } else {
            std::fs::copy(e.path(), &target)
                .map_err(|err| format!("{}: {err}", target.display()))?;
        }
    }
    Ok(())
}

/// What the summary of a whole fan-in says of where it came from.
struct Finish<'a> {
    pipeline: String,
    inputs: &'a [PathBuf],
}

/// The gather of a fan-in whose per-file parts ran (here, or in shards): gathered results,
/// the gathering part, the summary, the commit.
fn gather_and_commit(
    planned: &PlannedFanIn,
    runs: Vec<Option<FileRun>>,
    finish: &Finish,
    staging: ResultsDir,
    progress: &dyn Progress,
) -> Result<RunReport, RunFailure> {
    let settings = planned.config.settings.clone();
    let ok: Vec<(&PlannedFile, &RunOutput)> = planned
        .files
        .iter()
        .zip(&runs)
        .filter_map(|(f, r)| Some((f, r.as_ref()?.output.as_ref().ok()?)))
        .collect();
    if ok.is_empty() {
        return Err(RunFailure::Failed(format!(
            "every input file failed: {}",
            planned
                .files
                .iter()
                .zip(&runs)
                .filter_map(|(f, r)| Some(format!(
                    "{}: {}",
                    f.shown(),
                    r.as_ref()?.output.as_ref().err()?
                )))
                .collect::<Vec<_>>()
                .join("; ")
        )));
    }

    // Gather.
    let mut results: Vec<(String, Table)> = Vec::new();
    for g in &planned.gathered {
        let tables: Vec<(&str, &Table)> = ok
            .iter()
            .filter_map(|(f, o)| {
                let t = o.results.iter().find(|(name, _)| *name == g.name)?;
                Some((f.source.as_str(), &t.1))
            })
            .collect();
        let table = gather_tables(&g.schema, &tables)
            .map_err(|e| RunFailure::Failed(format!("cannot gather `{}`: {e}", g.name)))?;
        if let Some((_, cell)) = planned.slots.iter().find(|(id, _)| *id == g.stage) {
            cell.fill(g.port, table.clone());
        }
        if g.whole_result {
            results.push((g.name.clone(), table));
        }
    }
    let mut gather_output = match &planned.gather {
        None => None,
        Some((plan, stand_ins)) => {
            let mut o = execute_into(
                plan,
                finish.inputs,
                settings.batch_rows,
                Some(staging.path()),
                progress,
            )
            .map_err(|e| RunFailure::Failed(e.to_string()))?;
            let own = std::mem::take(&mut o.results)
                .into_iter()
                .filter(|(name, _)| {
                    let stage = name.split('.').next().unwrap_or(name);
                    !stand_ins.iter().any(|s| s == stage)
                });
            results.extend(own);
            Some(o)
        }
    };
    let summary_results = write_results(staging.path(), &results).map_err(RunFailure::Failed)?;

    // Per file, what the report and the summary say of it.
    let files: Vec<FileOutcome> = planned
        .files
        .iter()
        .zip(&runs)
        .map(|(f, r)| file_outcome(f, r.as_ref()))
        .collect();
    let entries: Vec<Value> = planned
        .files
        .iter()
        .zip(&runs)
        .map(|(f, r)| file_entry(f, r.as_ref()))
        .collect();
    let (warnings, notes) = gather_output
        .as_ref()
        .map(|o| (o.warnings.clone(), o.notes.clone()))
        .unwrap_or_default();
    let summary = json!({
        "pipeline": finish.pipeline,
        "inputs": finish.inputs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        "files": entries,
        "results": Value::Object(summary_results),
        "warnings": warnings,
        "notes": notes,
    });
    write_json(&staging.path().join("summary.json"), &summary).map_err(RunFailure::Failed)?;
    let mut outputs: Vec<RunOutput> = runs
        .into_iter()
        .flatten()
        .filter_map(|r| r.output.ok())
        .collect();
    outputs.extend(gather_output.take());
    let out_dir = staging
        .commit_with(&mut outputs)
        .map_err(RunFailure::Failed)?;

    Ok(RunReport {
        summary,
        files,
        gathered: Some(FileOutcome {
            input: None,
            outcome: Ok(results),
            warnings,
            notes,
        }),
        out_dir,
    })
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::AtomicUsize;

    use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
    use serde::Deserialize;

    use super::*;
    use crate::exec::NoProgress;
    use crate::registry::{ParamDoc, PortDoc, StageDoc, TypedFactory};
    use crate::stage::{ExecCtx, Stage, StagePlan};
    use crate::table::f64_array;

    /// A source of one row `x` = the length of its `path`, which holds the files in flight for
    /// a while and counts them.
    #[derive(Debug)]
    struct Slow {
        path: String,
        running: Arc<AtomicUsize>,
        peak: Arc<AtomicUsize>,
    }

    #[derive(Deserialize)]
    struct SlowParams {
        path: String,
    }

    fn x_schema() -> SchemaRef {
        Arc::new(Schema::new(vec![Field::new("x", DataType::Float64, false)]))
    }

    impl Stage for Slow {
        fn plan(&self, _: &[SchemaRef]) -> Result<StagePlan, crate::PlanError> {
            Ok(StagePlan::new(vec![x_schema()]))
        }
        fn run(&self, _: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, crate::StageError> {
            let now = self.running.fetch_add(1, Ordering::SeqCst) + 1;
            self.peak.fetch_max(now, Ordering::SeqCst);
            std::thread::sleep(std::time::Duration::from_millis(30));
            self.running.fetch_sub(1, Ordering::SeqCst);
            #[allow(clippy::cast_precision_loss)]
            let x = self.path.len() as f64;
            Ok(vec![Table::from_columns(
                x_schema(),
                &[f64_array(vec![x])],
                ctx.batch_rows,
            )?])
        }
    }

    fn registry(peak: &Arc<AtomicUsize>) -> Registry {
        let mut r = Registry::new();
        let running = Arc::new(AtomicUsize::new(0));
        let peak = peak.clone();
        r.register(TypedFactory::new(
            StageDoc {
                kind: "slow".into(),
                summary: String::new(),
                params: vec![ParamDoc::required("path", "string", "")],
                inputs: Vec::new(),
                optional_inputs: 0,
                outputs: vec![PortDoc::new("main", "")],
                example: String::new(),
            },
            move |p: SlowParams, _: &CreateCtx| {
                Ok(Box::new(Slow {
                    path: p.path,
                    running: running.clone(),
                    peak: peak.clone(),
                }) as Box<dyn Stage>)
            },
        ))
        .unwrap();
        r
    }

    #[test]
    fn files_in_flight_are_at_most_one_per_thread() {
        let dir = tempfile::tempdir().unwrap();
        let pipeline = dir.path().join("p.toml");
        std::fs::write(
            &pipeline,
            "version = 1\n[fan_in]\nper_file = [\"s\"]\n[stages.s]\ntype = \"slow\"\nparams = { path = \"${input}\" }\n",
        )
        .unwrap();
        let inputs: Vec<PathBuf> = (0..12)
            .map(|k| dir.path().join("x".repeat(k + 1)))
            .collect();
        for threads in [1, 2, 3] {
            let peak = Arc::new(AtomicUsize::new(0));
            let req = RunRequest {
                pipeline: pipeline.clone(),
                inputs: inputs.clone(),
                sets: Vec::new(),
                out: dir.path().join(format!("out{threads}")),
                threads: Some(threads),
                shard: None,
            };
            let report = run_fan_in(&req, &registry(&peak), &NoProgress).unwrap();
            assert_eq!(peak.load(Ordering::SeqCst), threads, "{threads} threads");
            let Ok(results) = &report.gathered.as_ref().unwrap().outcome else {
                panic!("the run failed")
            };
            let (name, table) = &results[0];
            assert_eq!(name, "s");
            assert_eq!(table.num_rows(), 12);
            // In input order, whatever order the files finished in.
            let x = table.f64_values("x").unwrap();
            let want: Vec<f64> = inputs
                .iter()
                .map(|p| p.display().to_string().len() as f64)
                .collect();
            assert_eq!(x, want);
        }
    }
}
