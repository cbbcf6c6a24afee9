//! `sagnac inspect FILE`: what a recording holds, before any pipeline runs on it: columns,
//! units, file metadata, rows, duration, sample rate, gaps, the turntable's motion as segments
//! and whether the delay between table and gyros is observable.
//!
//! The file is read as the `read` stage reads it (the footer, then only the time and angle
//! columns), so what inspect says about units, sample rate and gaps is what a pipeline gets.
//! The motion comes from [`sagnac_stages::kernels::motion`]; the delay's observability from
//! [`sagnac_stages::kernels::delay::delay_observability`], the criterion `sync` applies, so
//! the two never disagree.
//!
//! The JSON keys and the exit codes are documented in [`HELP`], the command's long help
//! (`sagnac inspect --help`).

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::ExitCode;

use parquet::arrow::arrow_reader::{ArrowReaderMetadata, ArrowReaderOptions};
use sagnac_engine::schema::{SAMPLE_RATE_KEY, sample_rate, unit_of};
use sagnac_engine::stage::CtxSinks;
use sagnac_engine::{CreateCtx, ExecCtx, Stage, Table};
use sagnac_stages::io::input_file::InputFile;
use sagnac_stages::io::read::{OnGap, ReadFormat, ReadParams, ReadStage};
use sagnac_stages::kernels::angle::unwrap;
use sagnac_stages::kernels::delay::{MIN_RATE_CHANGE_DEG_S, Observability, delay_observability};
use sagnac_stages::kernels::motion::{Motion, MotionKind, table_motion};
use sagnac_stages::units::{Kind, Unit};
use serde_json::{Value, json};

use crate::report::fmt_g;
use crate::stdout::outln;
use crate::{EXIT_FAILED, EXIT_INVALID, Format};

/// The long help of `sagnac inspect`: what it prints, the JSON keys, the exit codes.
pub const HELP: &str = "\
Describe a recording before running anything on it: columns, units, metadata, rows, duration,
sample rate, gaps, the turntable's motion as segments (rest, ramps, plateaus, reversals) and
whether the delay between table and gyros is observable.

The file is read as the `read` stage reads it (the footer, then only the time and angle
columns). Motion thresholds come from the record's own noise (encoder noise and rounding on
a rate smoothed over 0.2 s): a ramp is an acceleration beyond 5 sigma of its noise, rest a mean
rate within 5 sigma of the rate noise from zero. The delay is judged with the criterion `sync`
applies (see `sagnac stages sync`).

--format json prints one JSON object on stdout; every key is always present (null where it
does not apply):
  file, format (parquet | csv), rows
  columns: [{name, type, unit}]            type: the Arrow type; unit: string or null
  metadata: {key: value}                   every file metadata key (Parquet; {} for CSV); a
                                           simulated file's `truth` is replaced by a note
  simulation_truth: null | {bytes, mode, delay_s, rows_generated, rows_written, dropped_rows,
                     encoder_resolution_deg, encoder_noise_deg}      dropped_rows: a count
  time: {column, start_s, end_s, duration_s}  duration: end - start + one sample period
  sample_rate: {hz, source, metadata_hz, measured_hz, median_step_s}
                                           hz: the rate gaps are counted at (a pipeline's);
                                           source: metadata | estimated (from the first
                                           rows) | command line; measured: 1 / median step
                                           of all rows
  gaps: {count, lost_rows, first: [{row, from_s, to_s, lost_rows}]}
                                           a step over 1.5 sample periods; first: at most 5
  inner, outer: null | {column, unit, reversals, noise, segments}
    noise: {half_window_rows, rate_deg_s, accel_deg_s2, resolution_deg,
            rest_threshold_deg_s, ramp_threshold_deg_s2}
    segments: [{kind, start_row, end_row, start_s, end_s, duration_s, start_rate_deg_s,
                end_rate_deg_s, mean_rate_deg_s, accel_deg_s2, rate_rms_deg_s,
                rate_max_dev_deg_s}]
              kind: rest | plateau | accelerating | decelerating | reversal;
              rows start_row..end_row; end_s is the next segment's start_s
  delay: null | {observable, rate_change_deg_s, rate_noise_deg_s, threshold_deg_s, reason}
                                           reason: why not (null when observable)
  warnings: [string]                       what `read` warns about (gaps, units, rate)

Exit codes: 0 inspected; 1 the file cannot be inspected (not Parquet or CSV, unreadable, no
time column, bad time values); 2 a bad command line (the file does not exist, a column named
by --time, --angle or --outer is not in it).";

/// File metadata key of a simulated recording's truth (see `simulate_cmd`).
const TRUTH_KEY: &str = crate::simulate_cmd::TRUTH_KEY;
/// A step longer than this many sample periods is a gap (as `read` and `sync` count them).
const GAP_FACTOR: f64 = 1.5;
/// Gaps listed by position.
const GAPS_SHOWN: usize = 5;
/// Rows `sync` needs at least to decide on the delay.
const MIN_DELAY_ROWS: usize = 10;
/// Batch size of the decoded columns (the engine's default).
const BATCH_ROWS: usize = 65_536;
/// The stage id `read`'s messages carry here (stripped again).
const READ_ID: &str = "inspect";

/// What `sagnac inspect` was asked.
#[derive(Debug)]
pub struct Request<'a> {
    pub file: &'a Path,
    pub format: Format,
    /// The time column, and whether the command line named it.
    pub time: (&'a str, bool),
    pub angle: Option<&'a str>,
    pub outer: Option<&'a str>,
    /// `--sample-rate`: the rate, Hz, for a file without `sample_rate_hz` metadata.
    pub sample_rate_hz: Option<f64>,
}

/// Why the inspection stopped: the message and the exit code.
struct Failure {
    message: String,
    note: Option<String>,
    code: u8,
}

impl Failure {
    fn failed(message: impl Into<String>) -> Self {
        Self {
            message: message.into(),
            note: None,
            code: EXIT_FAILED,
        }
    }

    fn invalid(message: impl Into<String>) -> Self {
        Self {
            message: message.into(),
            note: None,
            code: EXIT_INVALID,
        }
    }
}

/// Runs `sagnac inspect`.
pub fn run(req: &Request) -> ExitCode {
    match inspect(req) {
        Ok(report) => {
            match req.format {
                Format::Json => outln!(
                    "{}",
                    serde_json::to_string_pretty(&report).unwrap_or_default()
                ),
                Format::Text => print_text(&report),
            }
            ExitCode::SUCCESS
        }
        Err(f) => {
            eprintln!("error: {}", f.message);
            if let Some(n) = f.note {
                eprintln!("note: {n}");
            }
            ExitCode::from(f.code)
        }
    }
}

/// An angle column to analyse: its name, unit and factor to degrees.
struct AngleColumn {
    name: String,
    unit: String,
    to_deg: f64,
    /// The file gives no unit; deg was assumed.
    assumed: bool,
}

/// The whole report as JSON (the text form is printed from it, so the two agree).
fn inspect(req: &Request) -> Result<Value, Failure> {
    let path = req.file;
    let shown = path.display().to_string();
    let input = InputFile::new(path).map_err(Failure::invalid)?;
    match &input {
        InputFile::Remote(url) => match sagnac_engine::store::exists(url) {
            Ok(true) => {}
            Ok(false) => {
                return Err(Failure::invalid(format!(
                    "input object {shown} does not exist"
                )));
            }
            Err(e) => return Err(Failure::invalid(e)),
        },
        InputFile::Local(_) => {
            if !path.exists() {
                return Err(Failure::invalid(format!(
                    "input file {shown} does not exist"
                )));
            }
            if !path.is_file() {
                return Err(Failure::invalid(format!("{shown} is not a file")));
            }
        }
    }
    let (time_name, time_given) = req.time;
    let params = ReadParams {
        path: shown.clone(),
        format: ReadFormat::Auto,
        rename: BTreeMap::new(),
        sample_rate_hz: req.sample_rate_hz,
        units: BTreeMap::new(),
        metadata: BTreeMap::new(),
        time: time_name.to_owned(),
        on_gap: OnGap::Warn,
        columns: None,
    };
    let stage = ReadStage::new(params, &CreateCtx::default()).map_err(|errors| {
        let flag = |path: &str| match path {
            "sample_rate_hz" => "--sample-rate".to_owned(),
            "time" => "--time".to_owned(),
            other => format!("`{other}`"),
        };
        Failure::invalid(
            errors
                .iter()
                .map(|e| format!("{}: {e}", flag(&e.path)))
                .collect::<Vec<_>>()
                .join("; "),
        )
    })?;
    // The footer (CSV: the first rows): columns, units, the sample rate.
    let plan = stage.plan(&[]).map_err(|e| {
        let mut f = Failure::failed(e.to_string());
        match e.param() {
            Some("time") => {
                f.note = Some("`--time COLUMN` names the time column".into());
                if time_given {
                    f.code = EXIT_INVALID;
                }
            }
            Some("sample_rate_hz") => {
                f.note = Some("`--sample-rate HZ` gives the sample rate".into());
            }
            Some("format") => {
                f.note = Some(
                    "inspect reads Parquet (.parquet, .parq, .pq) and CSV (.csv, .txt) files"
                        .into(),
                );
            }
            _ => {}
        }
        f
    })?;
    let schema = plan.outputs[0].clone();
    let is_parquet = input.starts_with_parquet_magic();
    let file_metadata = if is_parquet {
        parquet_metadata(&input, &shown)?
    } else {
        BTreeMap::new()
    };
    let inner = angle_column(&schema, req.angle, "inner_angle", "--angle", &shown)?;
    let outer = angle_column(&schema, req.outer, "outer_angle", "--outer", &shown)?;

    // Only the time and angle columns are decoded.
    let mut demand: BTreeSet<String> = BTreeSet::from([time_name.to_owned()]);
    demand.extend(inner.iter().chain(&outer).map(|c| c.name.clone()));
    let sinks = CtxSinks::default();
    let ctx = ExecCtx::new(READ_ID, BATCH_ROWS, vec![Some(demand)], &[], &sinks);
    let table = stage
        .run(&[], &ctx)
        .map_err(|e| Failure::failed(e.to_string()))?
        .into_iter()
        .next()
        .ok_or_else(|| Failure::failed(format!("{shown}: reading gave no table")))?;
    let prefix = format!("{READ_ID}: ");
    let mut warnings: Vec<String> = plan
        .warnings
        .iter()
        .cloned()
        .chain(sinks.warnings())
        .map(|w| w.strip_prefix(&prefix).map_or(w.clone(), str::to_owned))
        .collect();
    for c in inner.iter().chain(&outer).filter(|c| c.assumed) {
        warnings.push(format!(
            "{shown} gives no unit for `{}`; taken as deg",
            c.name
        ));
    }

    let time = table
        .f64_column(time_name)
        .map_err(|e| Failure::failed(e.to_string()))?;
    let fs =
        sample_rate(&schema).ok_or_else(|| Failure::failed(format!("{shown}: no sample rate")))?;
    let rows = time.len();
    let (t0, t1) = (time[0], time[rows - 1]);
    let median = median_step(&time);

    let columns: Vec<Value> = schema
        .fields()
        .iter()
        .map(|f| json!({ "name": f.name(), "type": f.data_type().to_string(), "unit": unit_of(f) }))
        .collect();
    let truth = file_metadata.get(TRUTH_KEY).map(|t| truth_summary(t));
    let metadata: serde_json::Map<String, Value> = file_metadata
        .iter()
        .map(|(k, v)| {
            let v = if k == TRUTH_KEY {
                format!(
                    "({} bytes of simulation truth, summarised in `simulation_truth`)",
                    v.len()
                )
            } else {
                v.clone()
            };
            (k.clone(), Value::String(v))
        })
        .collect();
    let metadata_hz = file_metadata
        .get(SAMPLE_RATE_KEY)
        .and_then(|v| v.trim().parse::<f64>().ok());

    let inner_axis = analyse(&table, &time, fs, inner.as_ref())?;
    let outer_axis = analyse(&table, &time, fs, outer.as_ref())?;
    let delay = inner_axis
        .as_ref()
        .map(|a| delay_report(&time, &a.angle, &a.motion, fs));

    Ok(json!({
        "file": shown,
        "format": if is_parquet { "parquet" } else { "csv" },
        "rows": rows,
        "columns": columns,
        "metadata": metadata,
        "simulation_truth": truth,
        "time": {
            "column": time_name,
            "start_s": t0,
            "end_s": t1,
            "duration_s": t1 - t0 + 1.0 / fs,
        },
        "sample_rate": {
            "hz": fs,
            "source": if req.sample_rate_hz.is_some() {
                "command line"
            } else if metadata_hz.is_some() {
                "metadata"
            } else {
                "estimated"
            },
            "metadata_hz": metadata_hz,
            "measured_hz": median.map(|m| 1.0 / m),
            "median_step_s": median,
        },
        "gaps": gaps(&time, fs),
        "inner": inner_axis.as_ref().map(|a| motion_json(&a.motion, a.column)),
        "outer": outer_axis.as_ref().map(|a| motion_json(&a.motion, a.column)),
        "delay": delay,
        "warnings": warnings,
    }))
}

/// One table axis: its column, unwrapped angle (deg) and motion.
struct Axis<'a> {
    column: &'a AngleColumn,
    angle: Vec<f64>,
    motion: Motion,
}

/// The axis of column `c`, if there is one.
fn analyse<'a>(
    table: &Table,
    time: &[f64],
    fs: f64,
    c: Option<&'a AngleColumn>,
) -> Result<Option<Axis<'a>>, Failure> {
    let Some(column) = c else { return Ok(None) };
    let mut angle = Vec::new();
    unwrap(time, &angle_deg(table, column)?, 360.0, &mut angle);
    let motion = table_motion(time, &angle, fs);
    Ok(Some(Axis {
        column,
        angle,
        motion,
    }))
}

/// The file's key-value metadata as `read` sees it (from the footer).
fn parquet_metadata(input: &InputFile, shown: &str) -> Result<BTreeMap<String, String>, Failure> {
    let file = input
        .chunks()
        .and_then(|c| c.reader().map_err(|e| e.to_string()))
        .map_err(|e| Failure::failed(format!("cannot open {shown}: {e}")))?;
    let md = ArrowReaderMetadata::load(&file, ArrowReaderOptions::new())
        .map_err(|e| Failure::failed(format!("{shown} is not a readable Parquet file: {e}")))?;
    Ok(md
        .schema()
        .metadata()
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect())
}

/// The angle column to analyse: the one named on the command line (which must exist), else
/// `default` if the file has it.
fn angle_column(
    schema: &arrow::datatypes::Schema,
    named: Option<&str>,
    default: &str,
    flag: &str,
    file: &str,
) -> Result<Option<AngleColumn>, Failure> {
    let name = named.unwrap_or(default);
    let Ok(field) = schema.field_with_name(name) else {
        if named.is_some() {
            let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
            return Err(Failure::invalid(format!(
                "{file} has no column `{name}` (`{flag} {name}`; columns: {})",
                names.join(", ")
            )));
        }
        return Ok(None);
    };
    if !field.data_type().is_numeric() {
        return Err(Failure::failed(format!(
            "{file}: the angle column `{name}` holds {}, not numbers",
            field.data_type()
        )));
    }
    // `read` gives the v1 angle columns their unit; another column without one is taken in deg.
    let (unit, assumed) = match unit_of(field) {
        Some(u) => (u, false),
        None => ("deg", true),
    };
    match Unit::parse(unit) {
        Some(u) if u.kind == Kind::Angle => Ok(Some(AngleColumn {
            name: name.to_owned(),
            unit: unit.to_owned(),
            to_deg: u.si / Unit::parse("deg").map_or(1.0, |d| d.si),
            assumed,
        })),
        _ => {
            let message = format!(
                "{file}: the angle column `{name}` has unit `{unit}`, not an angle (deg, rad, ...)"
            );
            Err(if named.is_some() {
                Failure::invalid(message)
            } else {
                Failure::failed(message)
            })
        }
    }
}

/// The column's values in degrees.
fn angle_deg(table: &Table, c: &AngleColumn) -> Result<Vec<f64>, Failure> {
    let mut v = table
        .f64_values(&c.name)
        .map_err(|e| Failure::failed(e.to_string()))?;
    if c.to_deg != 1.0 {
        for a in &mut v {
            *a *= c.to_deg;
        }
    }
    Ok(v)
}

/// The median time step, s; `None` for fewer than two rows.
fn median_step(time: &[f64]) -> Option<f64> {
    let mut steps: Vec<f64> = time.windows(2).map(|w| w[1] - w[0]).collect();
    if steps.is_empty() {
        return None;
    }
    let mid = steps.len() / 2;
    let (_, m, _) = steps.select_nth_unstable_by(mid, f64::total_cmp);
    Some(*m)
}

/// Gaps in the time column, counted as `read` counts them.
fn gaps(time: &[f64], fs: f64) -> Value {
    let period = 1.0 / fs;
    let (mut count, mut lost) = (0u64, 0u64);
    let mut first = Vec::new();
    for (k, w) in time.windows(2).enumerate() {
        let step = w[1] - w[0];
        if step > GAP_FACTOR * period {
            let rows = ((step / period).round() - 1.0).max(1.0) as u64;
            count += 1;
            lost += rows;
            if first.len() < GAPS_SHOWN {
                first
                    .push(json!({ "row": k + 1, "from_s": w[0], "to_s": w[1], "lost_rows": rows }));
            }
        }
    }
    json!({ "count": count, "lost_rows": lost, "first": first })
}

/// The few truth values a test engineer compares with; the rest of the JSON is left out.
fn truth_summary(text: &str) -> Value {
    let parsed: Value = serde_json::from_str(text).unwrap_or(Value::Null);
    let get = |k: &str| parsed.get(k).cloned().unwrap_or(Value::Null);
    json!({
        "bytes": text.len(),
        "mode": get("mode"),
        "delay_s": get("delay_s"),
        "rows_generated": get("rows_generated"),
        "rows_written": get("rows_written"),
        "dropped_rows": parsed.get("dropped_rows").and_then(Value::as_array).map(Vec::len),
        "encoder_resolution_deg": get("encoder_resolution_deg"),
        "encoder_noise_deg": get("encoder_noise_deg"),
    })
}

fn motion_json(m: &Motion, c: &AngleColumn) -> Value {
    let n = &m.noise;
    let segments: Vec<Value> = m
        .segments
        .iter()
        .map(|s| {
            json!({
                "kind": s.kind.as_str(),
                "start_row": s.start_row,
                "end_row": s.end_row,
                "start_s": s.start_s,
                "end_s": s.end_s,
                "duration_s": s.duration_s(),
                "start_rate_deg_s": s.start_rate_deg_s,
                "end_rate_deg_s": s.end_rate_deg_s,
                "mean_rate_deg_s": s.mean_rate_deg_s,
                "accel_deg_s2": s.accel_deg_s2,
                "rate_rms_deg_s": s.rate_rms_deg_s,
                "rate_max_dev_deg_s": s.rate_max_dev_deg_s,
            })
        })
        .collect();
    json!({
        "column": c.name,
        "unit": c.unit,
        "reversals": m.reversals,
        "noise": {
            "half_window_rows": n.half_rows,
            "rate_deg_s": n.rate_deg_s,
            "accel_deg_s2": n.accel_deg_s2,
            "resolution_deg": n.resolution_deg,
            "rest_threshold_deg_s": n.rest_threshold_deg_s,
            "ramp_threshold_deg_s2": n.ramp_threshold_deg_s2,
        },
        "segments": segments,
    })
}

/// Whether `sync` could estimate the delay, and why not.
fn delay_report(time: &[f64], angle: &[f64], motion: &Motion, fs: f64) -> Value {
    let what_to_do =
        "record a spin-up or a reversal, or give the delay to `sync` (`delay = SECONDS`)";
    if time.len() < MIN_DELAY_ROWS {
        return json!({
            "observable": false,
            "rate_change_deg_s": null,
            "rate_noise_deg_s": null,
            "threshold_deg_s": null,
            "reason": format!("{} rows are too few to estimate a delay", time.len()),
        });
    }
    match delay_observability(time, angle, fs, MIN_RATE_CHANGE_DEG_S) {
        Ok(o) => json!({
            "observable": o.observable,
            "rate_change_deg_s": o.rate_change_deg_s,
            "rate_noise_deg_s": o.rate_noise_deg_s,
            "threshold_deg_s": o.threshold_deg_s,
            "reason": (!o.observable).then(|| format!("{}; {what_to_do}", why_not(&o, motion))),
        }),
        Err(e) => json!({
            "observable": false,
            "rate_change_deg_s": null,
            "rate_noise_deg_s": null,
            "threshold_deg_s": null,
            "reason": format!("the rate change cannot be measured: {e}; {what_to_do}"),
        }),
    }
}

/// Why the delay is not observable, in the table's terms.
fn why_not(o: &Observability, motion: &Motion) -> String {
    let measured = format!(
        "its rms change beyond constant rate is {} deg/s, below the {} deg/s needed",
        fmt_g(o.rate_change_deg_s),
        fmt_g(o.threshold_deg_s)
    );
    // Segments are split only where the rate changes.
    match motion.segments.as_slice() {
        [only] if !only.kind.is_ramp() => {
            let how = if only.kind == MotionKind::Rest {
                " (the table is at rest throughout)"
            } else {
                " (the table turns at one steady rate throughout)"
            };
            format!(
                "the table rate never changes{how}: a delay at constant rate is an angle offset ({measured})"
            )
        }
        _ => format!("the table rate changes too little: {measured}"),
    }
}

/// The terminal form of the report.
fn print_text(r: &Value) {
    let f = |v: &Value| v.as_f64().map_or_else(|| "-".to_owned(), fmt_g);
    let file = r["file"].as_str().unwrap_or("");
    outln!(
        "{file} ({}, {} rows)",
        r["format"].as_str().unwrap_or(""),
        r["rows"]
    );
    let t = &r["time"];
    outln!(
        "time      `{}` from {} s to {} s: {} s",
        t["column"].as_str().unwrap_or(""),
        f(&t["start_s"]),
        f(&t["end_s"]),
        f(&t["duration_s"])
    );
    let sr = &r["sample_rate"];
    let from = match sr["source"].as_str() {
        Some("metadata") => "from the file metadata",
        Some("command line") => "from --sample-rate",
        _ => "estimated: no sample_rate_hz metadata",
    };
    outln!(
        "rate      {} Hz ({from}); measured {} Hz (median step {} s)",
        f(&sr["hz"]),
        f(&sr["measured_hz"]),
        f(&sr["median_step_s"])
    );
    let g = &r["gaps"];
    if g["count"] == 0 {
        outln!("gaps      none");
    } else {
        let first: Vec<String> = g["first"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|x| {
                format!(
                    "row {} ({} s -> {} s, {} lost)",
                    x["row"],
                    f(&x["from_s"]),
                    f(&x["to_s"]),
                    x["lost_rows"]
                )
            })
            .collect();
        outln!(
            "gaps      {} ({} rows lost); {}{}",
            g["count"],
            g["lost_rows"],
            if g["count"].as_u64() > Some(GAPS_SHOWN as u64) {
                "first: "
            } else {
                ""
            },
            first.join(", ")
        );
    }

    outln!("\ncolumns");
    let cols: Vec<[String; 3]> = r["columns"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|c| {
            [
                c["name"].as_str().unwrap_or("").to_owned(),
                c["type"].as_str().unwrap_or("").to_owned(),
                c["unit"].as_str().unwrap_or("-").to_owned(),
            ]
        })
        .collect();
    print_aligned(&["name", "type", "unit"], &cols, &[false, false, false]);

    outln!("\nmetadata");
    let md = r["metadata"].as_object();
    if md.is_none_or(serde_json::Map::is_empty) {
        outln!("  (none)");
    }
    for (k, v) in md.into_iter().flatten() {
        let v = if k == TRUTH_KEY {
            truth_line(&r["simulation_truth"])
        } else {
            v.as_str().unwrap_or("").to_owned()
        };
        outln!("  {k}: {v}");
    }

    for key in ["inner", "outer"] {
        let m = &r[key];
        if m.is_null() {
            continue;
        }
        print_motion(m);
    }
    let d = &r["delay"];
    if !d.is_null() {
        if d["observable"] == true {
            outln!(
                "\ndelay     observable: the table rate changes by {} deg/s rms beyond constant rate (needs {})",
                f(&d["rate_change_deg_s"]),
                f(&d["threshold_deg_s"])
            );
        } else {
            outln!(
                "\ndelay     NOT observable: {}",
                d["reason"].as_str().unwrap_or("")
            );
        }
    }
    for w in r["warnings"].as_array().into_iter().flatten() {
        eprintln!("warning: {}", w.as_str().unwrap_or(""));
    }
}

fn truth_line(t: &Value) -> String {
    let show = |v: &Value| match v {
        Value::String(s) => s.clone(),
        Value::Null => "?".to_owned(),
        other => other.to_string(),
    };
    format!(
        "({} bytes of simulation truth: mode {}, delay {} s, {} of {} rows written, {} dropped)",
        t["bytes"],
        show(&t["mode"]),
        show(&t["delay_s"]),
        show(&t["rows_written"]),
        show(&t["rows_generated"]),
        show(&t["dropped_rows"])
    )
}

fn print_motion(m: &Value) {
    let f = |v: &Value| v.as_f64().map_or_else(|| "-".to_owned(), fmt_g);
    let n = &m["noise"];
    let segments = m["segments"].as_array().map_or(&[][..], Vec::as_slice);
    outln!(
        "\n{} [{}]: {} segment{}, {} reversal{}; rate noise {} deg/s (rest below {} deg/s, ramps beyond {} deg/s^2)",
        m["column"].as_str().unwrap_or(""),
        m["unit"].as_str().unwrap_or(""),
        segments.len(),
        if segments.len() == 1 { "" } else { "s" },
        m["reversals"],
        if m["reversals"] == 1 { "" } else { "s" },
        f(&n["rate_deg_s"]),
        f(&n["rest_threshold_deg_s"]),
        f(&n["ramp_threshold_deg_s2"])
    );
    let time = |v: &Value| {
        v.as_f64()
            .map_or_else(|| "-".to_owned(), |x| format!("{x:.3}"))
    };
    let rows: Vec<[String; 7]> = segments
        .iter()
        .map(|s| {
            let rate = if s["kind"] == "rest" || s["kind"] == "plateau" {
                f(&s["mean_rate_deg_s"])
            } else {
                format!(
                    "{} -> {}",
                    f(&s["start_rate_deg_s"]),
                    f(&s["end_rate_deg_s"])
                )
            };
            let accel = if s["kind"] == "rest" || s["kind"] == "plateau" {
                String::new()
            } else {
                f(&s["accel_deg_s2"])
            };
            [
                s["kind"].as_str().unwrap_or("").to_owned(),
                time(&s["start_s"]),
                time(&s["end_s"]),
                format!("{}..{}", s["start_row"], s["end_row"]),
                rate,
                accel,
                f(&s["rate_rms_deg_s"]),
            ]
        })
        .collect();
    print_aligned(
        &[
            "kind",
            "start [s]",
            "end [s]",
            "rows",
            "rate [deg/s]",
            "accel [deg/s^2]",
            "rate rms [deg/s]",
        ],
        &rows,
        &[false, true, true, true, true, true, true],
    );
}

/// A table with a header, columns padded to their widest cell (right-aligned where asked).
fn print_aligned<const N: usize>(header: &[&str; N], rows: &[[String; N]], right: &[bool; N]) {
    let widths: [usize; N] = std::array::from_fn(|c| {
        rows.iter()
            .map(|r| r[c].len())
            .chain([header[c].len()])
            .max()
            .unwrap_or(0)
    });
    let line = |cells: [&str; N]| {
        let parts: Vec<String> = (0..N)
            .map(|c| {
                let w = widths[c];
                if right[c] {
                    format!("{:>w$}", cells[c])
                } else {
                    format!("{:<w$}", cells[c])
                }
            })
            .collect();
        parts.join("  ").trim_end().to_owned()
    };
    outln!("  {}", line(*header));
    for r in rows {
        outln!("  {}", line(std::array::from_fn(|c| r[c].as_str())));
    }
}
