//! Text output: result tables with units, plans, and stage documentation.

use crate::stdout::outln;
use arrow::array::Array;
use arrow::util::display::{ArrayFormatter, FormatOptions};
use sagnac_engine::Table;
use sagnac_engine::plan::PlannedPipeline;
use sagnac_engine::registry::{Registry, StageDoc};
use sagnac_engine::runner::RunReport;
use sagnac_engine::schema::{sample_rate, unit_of};

/// Tables with at most this many rows are printed; larger ones are only named.
const PRINT_MAX_ROWS: usize = 40;

/// A float with 6 significant digits, switching to exponent form for very large/small values.
pub fn fmt_g(x: f64) -> String {
    if x == 0.0 || !x.is_finite() {
        return format!("{x}");
    }
    let mag = x.abs().log10().floor();
    if (-4.0..6.0).contains(&mag) {
        let decimals = (5.0 - mag).max(0.0) as usize;
        let s = format!("{x:.decimals$}");
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_owned()
        } else {
            s
        }
    } else {
        format!("{x:.5e}")
    }
}

fn cell(col: &dyn Array, row: usize) -> String {
    // A null (a figure not estimated) must not print as a number.
    if col.is_null(row) {
        return "-".to_owned();
    }
    if let Some(f) = col.as_any().downcast_ref::<arrow::array::Float64Array>() {
        return fmt_g(f.value(row));
    }
    ArrayFormatter::try_new(col, &FormatOptions::default())
        .map_or_else(|_| "?".into(), |f| f.value(row).to_string())
}

/// `name [unit]`, or the bare name for a column without a unit.
fn column_label(field: &arrow::datatypes::Field) -> String {
    match unit_of(field) {
        Some(u) => format!("{} [{u}]", field.name()),
        None => field.name().clone(),
    }
}

/// Prints a table with a header of `name [unit]`.
pub fn print_table(name: &str, table: &Table) {
    let schema = table.schema();
    let headers: Vec<String> = schema.fields().iter().map(|f| column_label(f)).collect();
    let mut rows: Vec<Vec<String>> = Vec::new();
    for b in table.batches() {
        for r in 0..b.num_rows() {
            rows.push(b.columns().iter().map(|c| cell(c.as_ref(), r)).collect());
        }
    }
    let widths: Vec<usize> = (0..headers.len())
        .map(|c| {
            rows.iter()
                .map(|r| r[c].len())
                .chain([headers[c].len()])
                .max()
                .unwrap_or(0)
        })
        .collect();
    outln!("{name}");
    let line = |cells: &[String]| {
        cells
            .iter()
            .zip(&widths)
            .map(|(c, w)| format!("{c:>w$}"))
            .collect::<Vec<_>>()
            .join("  ")
    };
    outln!("  {}", line(&headers));
    for r in &rows {
        outln!("  {}", line(r));
    }
    outln!();
}

/// The text report of a run.
pub fn print_text(report: &RunReport) {
    let batch = report.files.len() > 1;
    for f in &report.files {
        if batch {
            let name = f
                .input
                .as_ref()
                .map_or_else(String::new, |p| p.display().to_string());
            match &f.outcome {
                Ok(_) => outln!("== {name}: ok"),
                Err(e) => {
                    outln!("== {name}: FAILED");
                    eprintln!("error: {name}: {e}");
                    continue;
                }
            }
        }
        for n in &f.notes {
            eprintln!("note: {n}");
        }
        for w in &f.warnings {
            eprintln!("warning: {w}");
        }
        if let Ok(results) = &f.outcome {
            for (name, table) in results {
                if table.num_rows() <= PRINT_MAX_ROWS {
                    print_table(name, table);
                } else {
                    outln!("{name}: {} rows (in {name}.parquet)\n", table.num_rows());
                }
            }
        }
    }
    outln!("results in {}", report.out_dir.display());
}

/// What `validate` prints: each stage with its output columns.
pub fn print_plan(planned: &PlannedPipeline) {
    outln!(
        "pipeline {} is valid: {} stages",
        planned.config.source.path.display(),
        planned.stages.len()
    );
    for &i in &planned.graph.order {
        let st = &planned.stages[i];
        outln!("  {} ({})", st.id, st.kind);
        for (port, schema) in st.plan.outputs.iter().enumerate() {
            let cols: Vec<String> = schema.fields().iter().map(|f| column_label(f)).collect();
            let rate =
                sample_rate(schema).map_or_else(String::new, |r| format!(" @ {} Hz", fmt_g(r)));
            outln!("    .{}{rate}: {}", st.port_names[port], cols.join(", "));
        }
    }
    let results: Vec<&str> = planned.results.iter().map(|r| r.name.as_str()).collect();
    outln!("  results: {}", results.join(", "));
}

pub fn print_stage_list(registry: &Registry) {
    let docs: Vec<&StageDoc> = registry.docs().collect();
    let w = docs.iter().map(|d| d.kind.len()).max().unwrap_or(0);
    for d in docs {
        let origin = registry.origin(&d.kind).unwrap_or("built-in");
        let tag = if origin == "built-in" {
            String::new()
        } else {
            format!("  [plugin {origin}]")
        };
        outln!("{:w$}  {}{tag}", d.kind, d.summary);
    }
    outln!("\n`sagnac stages TYPE` shows one stage's parameters, ports and an example.");
}

pub fn print_stage_doc(doc: &StageDoc, origin: &str) {
    outln!("{}: {}", doc.kind, doc.summary);
    if origin != "built-in" {
        outln!("(plugin: {origin})");
    }
    outln!("\nparameters:");
    if doc.params.is_empty() {
        outln!("  (none)");
    }
    for p in &doc.params {
        let default = p
            .default
            .as_deref()
            .map_or_else(|| "required".to_owned(), |d| format!("default {d}"));
        let unit = p
            .unit
            .as_deref()
            .map_or_else(String::new, |u| format!(", unit {u}"));
        outln!("  {} ({}; {default}{unit})\n      {}", p.name, p.ty, p.doc);
    }
    outln!("\ninputs:");
    if doc.inputs.is_empty() {
        outln!("  (none: a source stage)");
    }
    let required = doc.inputs.len() - doc.optional_inputs.min(doc.inputs.len());
    for (i, p) in doc.inputs.iter().enumerate() {
        let opt = if i >= required { " (optional)" } else { "" };
        outln!("  {}{opt}: {}", p.name, p.doc);
    }
    outln!("\noutputs:");
    if doc.outputs.is_empty() {
        outln!("  (none: a sink stage)");
    }
    for p in &doc.outputs {
        outln!("  {}: {}", p.name, p.doc);
    }
    outln!("\nexample:\n{}", doc.example);
}
