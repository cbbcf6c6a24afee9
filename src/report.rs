//! Text output: result tables with units, plans, and stage documentation.

use crate::stdout::outln;
use arrow::array::Array;
use arrow::util::display::{ArrayFormatter, FormatOptions};
use sagnac_engine::Table;
use sagnac_engine::plan::PlannedPipeline;
use sagnac_engine::registry::{Registry, StageDoc};
use sagnac_engine::runner::{FileOutcome, RunReport};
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

/// Widest line a printed table may take before its columns are split into groups.
const PRINT_MAX_WIDTH: usize = 120;

/// Splits the columns after the first (the row key, repeated in every group) into groups whose
/// lines fit `max` characters (two of indent, two between columns); a column wider than that
/// gets a group of its own.
fn column_groups(widths: &[usize], max: usize) -> Vec<Vec<usize>> {
    let Some((&key, rest)) = widths.split_first() else {
        return Vec::new();
    };
    let mut groups: Vec<Vec<usize>> = Vec::new();
    let mut line = 0;
    for (i, &w) in rest.iter().enumerate() {
        let c = i + 1;
        match groups.last_mut() {
            Some(g) if line + 2 + w <= max => {
                g.push(c);
                line += 2 + w;
            }
            _ => {
                groups.push(vec![0, c]);
                line = 2 + key + 2 + w;
            }
        }
    }
    if groups.is_empty() {
        groups.push(vec![0]);
    }
    groups
}

/// Prints a table with a header of `name [unit]`; a table wider than 120 characters is
/// printed in groups of columns, each led by the first column.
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
    let line = |cells: &[String], group: &[usize]| {
        group
            .iter()
            .map(|&c| format!("{:>w$}", cells[c], w = widths[c]))
            .collect::<Vec<_>>()
            .join("  ")
    };
    for (k, group) in column_groups(&widths, PRINT_MAX_WIDTH).iter().enumerate() {
        if k > 0 {
            outln!();
        }
        outln!("  {}", line(&headers, group));
        for r in &rows {
            outln!("  {}", line(r, group));
        }
    }
    outln!();
}

/// The text report of a run.
pub fn print_text(report: &RunReport) {
    let batch = report.files.len() > 1 || report.gathered.is_some();
    for f in &report.files {
        if batch {
            let name = f
                .input
                .as_ref()
                .map_or_else(String::new, |p| p.display().to_string());
            match &f.outcome {
                Ok(_) => outln!("== {name}: ok"),
                Err(e) => {
                    // What its stages said before it failed often says why.
                    outln!("== {name}: FAILED");
                    for n in &f.notes {
                        eprintln!("note: {name}: {n}");
                    }
                    for w in &f.warnings {
                        eprintln!("warning: {name}: {w}");
                    }
                    eprintln!("error: {name}: {e}");
                    continue;
                }
            }
        }
        print_outcome(f);
    }
    if let Some(g) = &report.gathered {
        outln!("== over all input files");
        print_outcome(g);
    }
    outln!("results in {}", report.out_dir.display());
}

/// Notes, warnings and the small result tables of one run.
fn print_outcome(f: &FileOutcome) {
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

#[cfg(test)]
mod tests {
    use super::column_groups;

    #[test]
    fn wide_tables_are_split_into_groups_led_by_the_first_column() {
        // Narrow: one group of every column.
        assert_eq!(column_groups(&[7, 5, 5], 120), vec![vec![0, 1, 2]]);
        // Each line is 2 + 7 + (2 + 30) * k: three columns of 30 fit in 120, the fourth not.
        let w = [7, 30, 30, 30, 30, 30];
        let groups = column_groups(&w, 120);
        assert_eq!(groups, vec![vec![0, 1, 2, 3], vec![0, 4, 5]]);
        for g in &groups {
            let len = 2 + g.iter().map(|&c| w[c]).sum::<usize>() + 2 * (g.len() - 1);
            assert!(len <= 120, "{g:?}: {len}");
        }
        // A column wider than the limit still gets printed, alone with the key.
        assert_eq!(
            column_groups(&[3, 200, 4], 120),
            vec![vec![0, 1], vec![0, 2]]
        );
        assert_eq!(column_groups(&[3], 120), vec![vec![0]]);
        assert!(column_groups(&[], 120).is_empty());
    }
}
