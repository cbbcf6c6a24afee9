//! `sagnac`: the command line. Argument parsing, progress display and exit codes only; the
//! work is done by `sagnac-engine` and the stages of `sagnac-stages`.

mod demo;
mod inspect;
mod progress;
mod report;
mod simulate_cmd;
mod stdout;

use std::path::PathBuf;

use crate::stdout::outln;
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};
use sagnac_engine::Registry;

/// Large buffers are kept for reuse instead of being mapped afresh each time (see
/// `sagnac_engine::memory`).
#[global_allocator]
static ALLOCATOR: sagnac_engine::memory::ReusingAllocator = sagnac_engine::memory::ReusingAllocator;
use sagnac_engine::diagnostic::{Diagnostic, did_you_mean};
use sagnac_engine::fan_in_run::validate_fan_in;
use sagnac_engine::runner::{RunFailure, RunRequest, prepare, run};
use sagnac_engine::shard::Shard;
use sagnac_engine::store;

/// Exit code of a run that failed.
const EXIT_FAILED: u8 = 1;
/// Exit code of an invalid command line or pipeline.
const EXIT_INVALID: u8 = 2;

#[derive(Parser, Debug)]
#[command(
    name = "sagnac",
    version,
    about = "Ring-laser-gyro test recordings to calibration and noise figures"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
enum Format {
    Text,
    Json,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run a pipeline on one or more recordings.
    Run {
        /// The pipeline file (TOML).
        pipeline: PathBuf,
        /// An input recording; repeat it or give a glob to run the pipeline once per file (or,
        /// for a pipeline with `[fan_in]`, its per-file stages once per file and the rest once).
        #[arg(long = "input", short = 'i')]
        inputs: Vec<String>,
        /// Set a pipeline variable: `--set name=value` (fills `${name}`).
        #[arg(long = "set", value_name = "NAME=VALUE")]
        sets: Vec<String>,
        /// Output directory for the results.
        #[arg(long, short = 'o', default_value = "sagnac-out")]
        out: PathBuf,
        /// Worker threads (default: `[settings] threads`, 0 = one per core).
        #[arg(long)]
        threads: Option<usize>,
        /// `text` prints the small results; `json` prints exactly the summary on stdout.
        #[arg(long, value_enum, default_value = "text")]
        format: Format,
        /// Load a plugin library (repeatable); its stages can then be used like built-ins.
        #[arg(long = "plugin", value_name = "PATH")]
        plugins: Vec<PathBuf>,
        /// Print each stage's wall time on stderr when the run ends (summed over input files).
        #[arg(long)]
        timings: bool,
        /// Run only shard K of N of the sorted inputs (file k when k mod N = K), into
        /// OUT/shard-K-of-N; `sagnac merge OUT` gathers the shards.
        #[arg(long, value_name = "K/N")]
        shard: Option<String>,
    },
    /// Gather the shards of a `--shard` batch (OUT/shard-K-of-N) into OUT, as one run over
    /// all files would have written it; a missing shard or a failed file is reported.
    Merge {
        /// The `--out` directory the shards were run into.
        out: PathBuf,
        /// `text` lists the files; `json` prints exactly the merged summary on stdout.
        #[arg(long, value_enum, default_value = "text")]
        format: Format,
    },
    /// Check a pipeline without running it (plans against the input's schema when given).
    Validate {
        pipeline: PathBuf,
        #[arg(long = "input", short = 'i')]
        input: Option<PathBuf>,
        #[arg(long = "set", value_name = "NAME=VALUE")]
        sets: Vec<String>,
        /// Load a plugin library (repeatable); its stages can then be used like built-ins.
        #[arg(long = "plugin", value_name = "PATH")]
        plugins: Vec<PathBuf>,
    },
    /// List the stage types, or show the documentation of one.
    Stages {
        /// A stage type.
        kind: Option<String>,
        /// Load a plugin library (repeatable); its stages can then be used like built-ins.
        #[arg(long = "plugin", value_name = "PATH")]
        plugins: Vec<PathBuf>,
    },
    /// Write a simulated recording (Parquet or CSV) with its truth in the file metadata.
    Simulate {
        /// A preset. Noise tests: `dithered` (2 h at rest), `dithered_5h`, `rate_biased` (5 h at
        /// 60 deg/s) or `lab_rate_biased` (2 h at 60 deg/s: 1.6" pulses, 3 ms delay, 8 s spin-up
        /// from 174 deg). Dual-axis turntable (rate-biased, the paper's mode differences, lock-in
        /// with run scatter): `sf_sweep` (12 rates 5-90 deg/s, 5 runs of +-10 revolutions, about
        /// 6 h), `step1` (outer at -90 deg, +-10 revolutions x 5 at 60 deg/s), `step3` (inner
        /// 60 and outer 6 deg/s for 15 min), `navigation` (the same for 1 h) or `alignment`
        /// (+-20 revolutions at 60 deg/s for 40 min).
        #[arg(long, default_value = "dithered")]
        preset: String,
        /// Set a simulator parameter: `--set seed=7` (see `sagnac stages simulate`).
        #[arg(long = "set", value_name = "NAME=VALUE")]
        sets: Vec<String>,
        /// Output file (`.parquet` or `.csv`).
        #[arg(long, short = 'o')]
        out: PathBuf,
    },
    /// Describe a recording: columns, units, metadata, duration, sample rate, gaps, the
    /// turntable's motion as segments, and whether the delay is observable.
    #[command(long_about = inspect::HELP)]
    Inspect {
        /// The recording (Parquet or CSV).
        file: PathBuf,
        /// `text` for the terminal; `json` prints one JSON object on stdout.
        #[arg(long, value_enum, default_value = "text")]
        format: Format,
        /// The turntable angle analysed for motion and delay observability (default
        /// `inner_angle`, if the file has it).
        #[arg(long, value_name = "COLUMN")]
        angle: Option<String>,
        /// The outer-gimbal angle (default `outer_angle`, if the file has it).
        #[arg(long, value_name = "COLUMN")]
        outer: Option<String>,
        /// The time column, in s (default `time`).
        #[arg(long, value_name = "COLUMN")]
        time: Option<String>,
        /// The sample rate, for a file without `sample_rate_hz` metadata (else estimated).
        #[arg(long = "sample-rate", value_name = "HZ")]
        sample_rate: Option<f64>,
    },
    /// Simulate a recording (5 h rate-biased by default), run the ARW recipe of its mode on it
    /// and compare with truth.
    Demo {
        /// Directory for the recording, the recipe and its results.
        #[arg(long, short = 'o', default_value = "sagnac-demo")]
        out: PathBuf,
        /// `rate-biased` (5 h at 60 deg/s, the paper's procedure) or `dithered` (2 h at rest).
        #[arg(long, value_enum, default_value = "rate-biased")]
        mode: demo::DemoMode,
    },
}

fn main() -> ExitCode {
    sagnac_engine::memory::hold_mmap_threshold();
    let cli = Cli::parse();
    let mut registry = sagnac_stages::builtin_registry();
    let plugins = match &cli.command {
        Command::Run { plugins, .. }
        | Command::Validate { plugins, .. }
        | Command::Stages { plugins, .. } => plugins.as_slice(),
        _ => &[],
    };
    if let Err(code) = load_plugins(&mut registry, plugins) {
        return code;
    }
    match cli.command {
        Command::Run {
            pipeline,
            inputs,
            sets,
            out,
            threads,
            format,
            timings,
            shard,
            ..
        } => cmd_run(
            &registry,
            pipeline,
            &inputs,
            &sets,
            out,
            (threads, timings, shard.as_deref()),
            format,
        ),
        Command::Merge { out, format } => cmd_merge(&registry, &out, format),
        Command::Validate {
            pipeline,
            input,
            sets,
            ..
        } => cmd_validate(&registry, &pipeline, input.as_deref(), &sets),
        Command::Stages { kind, .. } => cmd_stages(&registry, kind.as_deref()),
        Command::Simulate { preset, sets, out } => match parse_sets(&sets) {
            Ok(sets) => simulate_cmd::run(&preset, &sets, &out),
            Err(code) => code,
        },
        Command::Demo { out, mode } => demo::run(&registry, &out, mode),
        Command::Inspect {
            file,
            format,
            angle,
            outer,
            time,
            sample_rate,
        } => inspect::run(&inspect::Request {
            file: &file,
            format,
            time: (time.as_deref().unwrap_or("time"), time.is_some()),
            angle: angle.as_deref(),
            outer: outer.as_deref(),
            sample_rate_hz: sample_rate,
        }),
    }
}

/// Loads `--plugin` libraries into the registry; every failure is reported, then exit code 2.
fn load_plugins(registry: &mut Registry, paths: &[PathBuf]) -> Result<(), ExitCode> {
    let mut ok = true;
    for p in paths {
        if let Err(e) = sagnac_engine::plugin::load_into(registry, p) {
            eprint!("{}", Diagnostic::new(format!("{e} (from `--plugin`)")));
            ok = false;
        }
    }
    if ok {
        Ok(())
    } else {
        Err(ExitCode::from(EXIT_INVALID))
    }
}

/// Parses `name=value` pairs; a malformed one is a command-line error.
fn parse_sets(sets: &[String]) -> Result<Vec<(String, String)>, ExitCode> {
    sets.iter()
        .map(|s| match s.split_once('=') {
            Some((k, v)) if !k.trim().is_empty() => Ok((k.trim().to_owned(), v.to_owned())),
            _ => {
                eprintln!("error: `--set {s}` must have the form NAME=VALUE");
                Err(ExitCode::from(EXIT_INVALID))
            }
        })
        .collect()
}

/// Expands globs in `--input` arguments; a pattern matching nothing is an error. Object-store
/// URLs (`s3://bucket/runs/*.parquet`) are listed in their store.
fn expand_inputs(inputs: &[String]) -> Result<Vec<PathBuf>, String> {
    let mut out = Vec::new();
    for i in inputs {
        if store::is_remote(i) {
            out.extend(expand_remote(i)?);
        } else if i.contains(['*', '?', '[']) {
            let paths = glob::glob(i).map_err(|e| format!("invalid glob `{i}`: {e}"))?;
            let mut matched: Vec<PathBuf> = paths
                .filter_map(Result::ok)
                .filter(|p| p.is_file())
                .collect();
            if matched.is_empty() {
                return Err(format!("`--input {i}` matches no file"));
            }
            matched.sort();
            out.extend(matched);
        } else {
            let p = PathBuf::from(i);
            check_input_exists(&p)?;
            out.push(p);
        }
    }
    Ok(out)
}

/// An input named without a glob must be there: a file, or an object in its store.
fn check_input_exists(input: &std::path::Path) -> Result<(), String> {
    match store::remote_url(input) {
        None if input.is_file() => Ok(()),
        None => Err(format!("input file {} does not exist", input.display())),
        Some(url) => store::exists(&url?)?
            .then_some(())
            .ok_or_else(|| format!("input object {} does not exist", input.display())),
    }
}

fn expand_remote(input: &str) -> Result<Vec<PathBuf>, String> {
    let url = store::ObjectUrl::parse(input)?;
    if url.key.contains(['*', '?', '[']) {
        let matched = store::glob(input)?;
        if matched.is_empty() {
            return Err(format!("`--input {input}` matches no object"));
        }
        Ok(matched
            .into_iter()
            .map(|u| PathBuf::from(u.to_string()))
            .collect())
    } else {
        let p = PathBuf::from(input);
        check_input_exists(&p)?;
        Ok(vec![p])
    }
}

/// What this process exchanged with object stores, when it did (on stderr).
fn print_store_traffic() {
    let t = store::traffic();
    if t.get_requests + t.put_requests == 0 {
        return;
    }
    eprintln!(
        "object storage: fetched {} bytes in {} requests, stored {} bytes in {} requests",
        t.bytes_fetched, t.get_requests, t.bytes_stored, t.put_requests
    );
}

fn cmd_run(
    registry: &Registry,
    pipeline: PathBuf,
    inputs: &[String],
    sets: &[String],
    out: PathBuf,
    (threads, timings, shard): (Option<usize>, bool, Option<&str>),
    format: Format,
) -> ExitCode {
    let sets = match parse_sets(sets) {
        Ok(s) => s,
        Err(code) => return code,
    };
    let shard = match shard.map(Shard::parse).transpose() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_INVALID);
        }
    };
    let inputs = match expand_inputs(inputs) {
        Ok(i) => i,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_INVALID);
        }
    };
    let req = RunRequest {
        pipeline,
        inputs,
        sets,
        out,
        threads,
        shard,
    };
    let progress = progress::TerminalProgress::new(timings);
    let outcome = run(&req, registry, &progress);
    print_store_traffic();
    match outcome {
        Ok(report) => {
            progress.finish();
            let failed = report.failed_files();
            match format {
                Format::Json => outln!(
                    "{}",
                    serde_json::to_string_pretty(&report.summary).unwrap_or_default()
                ),
                Format::Text => report::print_text(&report),
            }
            if failed > 0 {
                eprintln!(
                    "error: {failed} of {} input files failed (see above; the others completed)",
                    report.files.len()
                );
                ExitCode::from(EXIT_FAILED)
            } else {
                ExitCode::SUCCESS
            }
        }
        Err(RunFailure::Invalid(d)) => {
            progress.finish();
            eprintln!("{d}");
            ExitCode::from(EXIT_INVALID)
        }
        Err(f @ RunFailure::Failed(_)) => {
            progress.finish();
            progress.print_before_failure();
            eprintln!("{f}");
            ExitCode::from(EXIT_FAILED)
        }
    }
}

fn cmd_merge(registry: &Registry, out: &std::path::Path, format: Format) -> ExitCode {
    let progress = progress::TerminalProgress::new(false);
    let merged = sagnac_engine::shard::merge(out, registry, &progress);
    progress.finish();
    print_store_traffic();
    match merged {
        Ok(merged) => {
            let files = merged.summary["files"].as_array().map_or(0, Vec::len);
            match format {
                Format::Json => outln!(
                    "{}",
                    serde_json::to_string_pretty(&merged.summary).unwrap_or_default()
                ),
                Format::Text => {
                    for f in merged.summary["files"].as_array().into_iter().flatten() {
                        outln!(
                            "== {}: {}",
                            f["input"].as_str().unwrap_or_default(),
                            if f["status"] == "ok" { "ok" } else { "FAILED" }
                        );
                    }
                    outln!("merged {files} files into {}", out.display());
                }
            }
            for (input, e) in &merged.failed {
                eprintln!("error: {input}: {e}");
            }
            if merged.failed.is_empty() {
                ExitCode::SUCCESS
            } else {
                eprintln!(
                    "error: {} of {files} input files failed (see above; the others completed)",
                    merged.failed.len()
                );
                ExitCode::from(EXIT_FAILED)
            }
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(EXIT_FAILED)
        }
    }
}

fn cmd_validate(
    registry: &Registry,
    pipeline: &std::path::Path,
    input: Option<&std::path::Path>,
    sets: &[String],
) -> ExitCode {
    let mut sets = match parse_sets(sets) {
        Ok(s) => s,
        Err(code) => return code,
    };
    if let Some(i) = input {
        if let Err(e) = check_input_exists(i) {
            eprintln!("error: {e}");
            return ExitCode::from(EXIT_INVALID);
        }
        sets.retain(|(k, _)| k != "input");
        sets.push(("input".into(), i.display().to_string()));
    }
    let fan_in = sagnac_engine::config::load_pipeline(
        pipeline,
        &sets,
        sagnac_engine::config::UnsetVars::Keep,
    )
    .is_ok_and(|c| c.fan_in.is_some());
    if fan_in {
        return match validate_fan_in(pipeline, &sets, input, registry) {
            Ok(parts) => {
                for (k, planned) in parts.iter().enumerate() {
                    for w in &planned.warnings {
                        eprintln!("warning: {w}");
                    }
                    outln!(
                        "{}",
                        if k == 0 {
                            "per input file ([fan_in] per_file):"
                        } else {
                            "once over all input files, per-file outputs gathered:"
                        }
                    );
                    report::print_plan(planned);
                }
                ExitCode::SUCCESS
            }
            Err(d) => {
                eprintln!("{d}");
                ExitCode::from(EXIT_INVALID)
            }
        };
    }
    match prepare(pipeline, &sets, registry, input.is_none()) {
        Ok(planned) => {
            for w in &planned.warnings {
                eprintln!("warning: {w}");
            }
            if !planned.config.unset_vars.is_empty() {
                eprintln!(
                    "note: validated without a value for {}; give `--input` to plan against a real file",
                    planned
                        .config
                        .unset_vars
                        .iter()
                        .map(|v| format!("`${{{v}}}`"))
                        .collect::<Vec<_>>()
                        .join(", ")
                );
            }
            report::print_plan(&planned);
            ExitCode::SUCCESS
        }
        Err(d) => {
            eprintln!("{d}");
            ExitCode::from(EXIT_INVALID)
        }
    }
}

fn cmd_stages(registry: &Registry, kind: Option<&str>) -> ExitCode {
    match kind {
        None => {
            report::print_stage_list(registry);
            ExitCode::SUCCESS
        }
        Some(k) => match registry.get(k) {
            Some(f) => {
                report::print_stage_doc(f.doc(), registry.origin(k).unwrap_or("built-in"));
                ExitCode::SUCCESS
            }
            None => {
                let mut d = Diagnostic::new(format!("unknown stage type `{k}`"));
                d = match did_you_mean(k, registry.kinds()) {
                    Some(s) => d.label(format!("did you mean `{s}`?")),
                    None => d.note("`sagnac stages` lists the stage types"),
                };
                eprint!("{d}");
                ExitCode::from(EXIT_INVALID)
            }
        },
    }
}
