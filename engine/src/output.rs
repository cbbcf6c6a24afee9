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
use parquet::schema::types::ColumnPath;
use rayon::prelude::*;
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
    let mut props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(
            ZstdLevel::try_new(1).map_err(|e| e.to_string())?,
        ))
        .set_key_value_metadata((!kv.is_empty()).then_some(kv));
    // Measured values rarely repeat, so a dictionary of them is built only to be thrown away
    // (it took two thirds of the time to write a 180 000-row angle difference); labels and
    // counts keep it.
    for f in table.schema().fields() {
        if matches!(f.data_type(), DataType::Float64 | DataType::Float32) {
            props = props.set_column_dictionary_enabled(ColumnPath::from(f.name().as_str()), false);
        }
    }
    let props = props.build();
    let mut w = ArrowWriter::try_new(file, table.schema().clone(), Some(props))
        .map_err(|e| e.to_string())?;
    for b in table.batches() {
        w.write(b).map_err(|e| e.to_string())?;
    }
    w.close().map_err(|e| e.to_string())?;
    Ok(())
}

/// Reads a table [`write_parquet`] wrote (schema, units and metadata as they were), in one
/// batch per row group.
pub fn read_parquet(path: &Path) -> Result<Table, String> {
    let file = File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let builder = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let schema = builder.schema().clone();
    let rows = usize::try_from(builder.metadata().file_metadata().num_rows()).unwrap_or(0);
    let batches = builder
        .with_batch_size(rows.max(1))
        .build()
        .and_then(|r| r.collect::<Result<Vec<_>, _>>().map_err(Into::into))
        .map_err(|e| format!("{}: {e}", path.display()))?;
    Table::new(schema, batches).map_err(|e| format!("{}: {e}", path.display()))
}

/// File name of a result: `adev.parquet`, `sim.truth.parquet`.
pub fn result_file_name(name: &str) -> String {
    format!("{name}.parquet")
}

/// `<process id>-<nanoseconds>`: a name for a temporary directory or prefix that no other
/// process (nor this one earlier) chose.
pub fn unique_suffix() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    format!("{}-{nanos}", std::process::id())
}

/// A local temporary directory `<system temp>/<prefix><unique suffix>`, removed with
/// everything in it when dropped (it is created by whoever writes into it).
#[derive(Debug)]
pub struct TempDir(PathBuf);

impl TempDir {
    pub fn new(prefix: &str) -> Self {
        Self(std::env::temp_dir().join(format!("{prefix}{}", unique_suffix())))
    }

    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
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
            // A finished result, or the shards of one (`--shard`) waiting for their merge.
            let is_ours = target.join("summary.json").is_file()
                || (target.is_dir()
                    && std::fs::read_dir(target).is_ok_and(|d| {
                        d.flatten().all(|e| {
                            crate::shard::Shard::from_dir_name(&e.file_name().to_string_lossy())
                                .is_some()
                        })
                    }));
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
    // The files are independent; one large table (a plotted series) would otherwise keep the
    // small ones waiting.
    let rows: Vec<Option<Vec<Value>>> = results
        .par_iter()
        .map(|(name, table)| {
            write_parquet(&dir.join(result_file_name(name)), table)?;
            Ok(table_rows_json(table))
        })
        .collect::<Result<_, String>>()?;
    let mut summary = Map::new();
    for ((name, _), rows) in results.iter().zip(rows) {
        if let Some(rows) = rows {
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

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use arrow::array::{ArrayRef, Float64Array, StringArray};
    use arrow::datatypes::{Field, Schema};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    use parquet::basic::Encoding;

    use super::*;

    fn table(rows: usize) -> Table {
        let schema = Arc::new(Schema::new(vec![
            Field::new("channel", DataType::Utf8, false),
            Field::new("value", DataType::Float64, false),
        ]));
        let channel: ArrayRef = Arc::new(StringArray::from_iter_values(
            (0..rows).map(|i| ["gyro_x", "gyro_y"][i % 2]),
        ));
        let value: ArrayRef = Arc::new(Float64Array::from_iter_values(
            (0..rows).map(|i| (i as f64).sqrt()),
        ));
        Table::from_columns(schema, &[channel, value], 1000).unwrap()
    }

    #[test]
    fn floats_are_written_plain_and_labels_with_a_dictionary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.parquet");
        let t = table(2500);
        write_parquet(&path, &t).unwrap();
        let reader = ParquetRecordBatchReaderBuilder::try_new(File::open(&path).unwrap()).unwrap();
        let meta = reader.metadata().row_group(0).clone();
        let back: Vec<_> = reader.build().unwrap().collect::<Result<_, _>>().unwrap();
        let back = Table::new(t.schema().clone(), back).unwrap();
        assert_eq!(
            back.f64_values("value").unwrap(),
            t.f64_values("value").unwrap()
        );
        let encodings = |c: usize| meta.column(c).encodings().collect::<Vec<_>>();
        assert!(encodings(0).contains(&Encoding::RLE_DICTIONARY));
        assert!(!encodings(1).contains(&Encoding::RLE_DICTIONARY));
    }

    #[test]
    fn every_result_is_written_and_the_small_ones_summarised_under_their_names() {
        let dir = tempfile::tempdir().unwrap();
        let results: Vec<(String, Table)> = [("zeta", 3), ("alpha", 5), ("mid", 4)]
            .into_iter()
            .chain([("big", SUMMARY_MAX_ROWS + 1)])
            .map(|(n, rows)| (n.to_owned(), table(rows)))
            .collect();
        let summary = write_results(dir.path(), &results).unwrap();
        assert_eq!(summary.len(), 3, "the big table is only on disk");
        for (name, t) in &results {
            assert!(dir.path().join(result_file_name(name)).is_file(), "{name}");
            if t.num_rows() <= SUMMARY_MAX_ROWS {
                let rows = summary[name].as_array().unwrap();
                assert_eq!(rows.len(), t.num_rows(), "{name}");
            }
        }
    }
}
