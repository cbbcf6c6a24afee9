//! Results on disk: one Parquet file per result table plus `summary.json`, written into a
//! temporary directory that is renamed into place only when everything succeeded.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow::array::{Array, AsArray};
use arrow::datatypes::{
    DataType, Float32Type, Float64Type, Int32Type, Int64Type, UInt32Type, UInt64Type,
};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use serde_json::{Map, Value, json};

use crate::table::Table;

/// Result tables with at most this many rows go into `summary.json`.
pub const SUMMARY_MAX_ROWS: usize = 10_000;

/// A table's rows as JSON objects, or `None` when it is too large for the summary.
pub fn table_rows_json(table: &Table) -> Option<Vec<Value>> {
    if table.num_rows() > SUMMARY_MAX_ROWS {
        return None;
    }
    let mut rows = Vec::with_capacity(table.num_rows());
    for batch in table.batches() {
        for r in 0..batch.num_rows() {
            let mut obj = Map::new();
            for (f, col) in batch.schema().fields().iter().zip(batch.columns()) {
                obj.insert(f.name().clone(), cell_json(col.as_ref(), r));
            }
            rows.push(Value::Object(obj));
        }
    }
    Some(rows)
}

fn float_json(x: f64) -> Value {
    serde_json::Number::from_f64(x).map_or(Value::Null, Value::Number)
}

fn cell_json(col: &dyn Array, r: usize) -> Value {
    if col.is_null(r) {
        return Value::Null;
    }
    match col.data_type() {
        DataType::Float64 => float_json(col.as_primitive::<Float64Type>().value(r)),
        DataType::Float32 => float_json(f64::from(col.as_primitive::<Float32Type>().value(r))),
        DataType::Int64 => json!(col.as_primitive::<Int64Type>().value(r)),
        DataType::Int32 => json!(col.as_primitive::<Int32Type>().value(r)),
        DataType::UInt32 => json!(col.as_primitive::<UInt32Type>().value(r)),
        DataType::UInt64 => json!(col.as_primitive::<UInt64Type>().value(r)),
        DataType::Boolean => json!(col.as_boolean().value(r)),
        DataType::Utf8 => json!(col.as_string::<i32>().value(r)),
        DataType::LargeUtf8 => json!(col.as_string::<i64>().value(r)),
        _ => json!(
            arrow::util::display::ArrayFormatter::try_new(
                col,
                &arrow::util::display::FormatOptions::default()
            )
            .map(|f| f.value(r).to_string())
            .unwrap_or_default()
        ),
    }
}

/// Writes a table to a Parquet file (schema metadata, units included, are kept).
pub fn write_parquet(path: &Path, table: &Table) -> Result<(), String> {
    let file = File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
    // Schema metadata (sample rate, pulse weights, ...) also goes into the file's key-value
    // metadata, where other tools (pyarrow, Parquet viewers) look for it.
    let kv: Vec<KeyValue> = table
        .schema()
        .metadata()
        .iter()
        .map(|(k, v)| KeyValue::new(k.clone(), v.clone()))
        .collect();
    let props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(
            ZstdLevel::try_new(1).map_err(|e| e.to_string())?,
        ))
        .set_key_value_metadata((!kv.is_empty()).then_some(kv))
        .build();
    let mut w = ArrowWriter::try_new(file, table.schema().clone(), Some(props))
        .map_err(|e| e.to_string())?;
    for b in table.batches() {
        w.write(b).map_err(|e| e.to_string())?;
    }
    w.close().map_err(|e| e.to_string())?;
    Ok(())
}

/// File name of a result: `adev.parquet`, `sim.truth.parquet`.
pub fn result_file_name(name: &str) -> String {
    format!("{name}.parquet")
}

/// A directory being written; it appears at `target` only on [`StagingDir::commit`].
#[derive(Debug)]
pub struct StagingDir {
    pub path: PathBuf,
    target: PathBuf,
    committed: bool,
}

impl StagingDir {
    /// Creates a temporary sibling of `target`. Refuses a target that exists and is not a
    /// previous sagnac output (no `summary.json` in it), so no user files are ever replaced.
    pub fn create(target: &Path) -> Result<Self, String> {
        if target.exists() {
            let is_ours = target.join("summary.json").is_file();
            let empty =
                target.is_dir() && std::fs::read_dir(target).is_ok_and(|mut d| d.next().is_none());
            if !is_ours && !empty {
                return Err(format!(
                    "output directory {} exists and is not a sagnac result directory (no summary.json); choose another --out",
                    target.display()
                ));
            }
        }
        let parent = match target.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent).map_err(|e| format!("{}: {e}", parent.display()))?;
        let name = target
            .file_name()
            .map_or_else(|| "out".into(), |n| n.to_string_lossy().to_string());
        let path = parent.join(format!(".{name}.sagnac-tmp-{}", std::process::id()));
        if path.exists() {
            std::fs::remove_dir_all(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        }
        std::fs::create_dir_all(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(Self {
            path,
            target: target.to_path_buf(),
            committed: false,
        })
    }

    /// Renames the finished directory into place, replacing a previous result directory.
    pub fn commit(mut self) -> Result<PathBuf, String> {
        if self.target.exists() {
            let old = self.path.with_extension("old");
            std::fs::rename(&self.target, &old)
                .map_err(|e| format!("{}: {e}", self.target.display()))?;
            std::fs::rename(&self.path, &self.target)
                .map_err(|e| format!("{}: {e}", self.target.display()))?;
            let _ = std::fs::remove_dir_all(&old);
        } else {
            std::fs::rename(&self.path, &self.target)
                .map_err(|e| format!("{}: {e}", self.target.display()))?;
        }
        self.committed = true;
        Ok(self.target.clone())
    }
}

impl Drop for StagingDir {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// Writes the result tables of one run into `dir` and returns their summary object
/// (`{"<name>": [rows...]}` for tables small enough).
pub fn write_results(
    dir: &Path,
    results: &[(String, Table)],
) -> Result<Map<String, Value>, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut summary = Map::new();
    for (name, table) in results {
        write_parquet(&dir.join(result_file_name(name)), table)?;
        if let Some(rows) = table_rows_json(table) {
            summary.insert(name.clone(), Value::Array(rows));
        }
    }
    Ok(summary)
}

/// Writes `value` as pretty JSON.
pub fn write_json(path: &Path, value: &Value) -> Result<(), String> {
    let text = serde_json::to_string_pretty(value).map_err(|e| e.to_string())?;
    std::fs::write(path, text + "\n").map_err(|e| format!("{}: {e}", path.display()))
}
