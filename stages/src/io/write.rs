//! `write`: a table to a Parquet, CSV or JSON file.
//!
//! The file is written to a temporary path the engine renames into place only when the whole
//! run succeeded, so a failed run leaves no partial file; the run's input files are refused.

use std::fs::File;
use std::io::{BufWriter, Write as _};
use std::path::{Path, PathBuf};

use arrow::array::RecordBatch;
use arrow::datatypes::SchemaRef;
use arrow::json::writer::JsonArray;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StageFactory, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use super::common::{extension, is_unset, show};

/// zstd level for Parquet output (fast, and still much smaller than snappy).
const ZSTD_LEVEL: i32 = 3;

/// Output file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WriteFormat {
    /// By extension: `.parquet` (`.parq`, `.pq`), `.csv`, `.json`.
    #[default]
    Auto,
    Parquet,
    Csv,
    Json,
}

/// Parameters of `write`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WriteParams {
    pub path: String,
    #[serde(default)]
    pub format: WriteFormat,
    #[serde(default)]
    pub overwrite: bool,
}

/// The `write` stage.
#[derive(Debug)]
pub struct WriteStage {
    path: PathBuf,
    /// `None` while the path is an unset `${...}` (offline validation).
    format: Option<WriteFormat>,
    overwrite: bool,
    /// Validating without the path: check nothing on disk.
    unset_path: bool,
}

pub fn doc() -> StageDoc {
    StageDoc {
        kind: "write".into(),
        summary: "Writes its input table to a file: Parquet (zstd; schema metadata such as the sample rate and \
                  column units are kept), CSV with a header line, or JSON (an array of row objects; NaN and \
                  infinities as null). The file appears only if the whole run succeeds; the parent directory \
                  is created; the run's input files are never overwritten."
            .into(),
        params: vec![
            ParamDoc::required("path", "string", "The file to write."),
            ParamDoc::optional(
                "format",
                "\"auto\" | \"parquet\" | \"csv\" | \"json\"",
                "\"auto\"",
                "File format; auto goes by the extension (.parquet/.parq/.pq, .csv, .json).",
            ),
            ParamDoc::optional(
                "overwrite",
                "bool",
                "false",
                "Replace an existing file; without it an existing file is an error (checked when planning).",
            ),
        ],
        inputs: vec![PortDoc::new("input", "The table to write (all its columns).")],
        optional_inputs: 0,
        outputs: vec![],
        example: "[stages.save]\ntype = \"write\"\ninputs = [\"adev\"]\nparams = { path = \"out/adev.csv\", overwrite = true }\n"
            .into(),
    }
}

pub fn factory() -> impl StageFactory {
    TypedFactory::new(doc(), |params: WriteParams, ctx: &CreateCtx| {
        WriteStage::new(&params, ctx).map(|s| Box::new(s) as Box<dyn Stage>)
    })
}

fn format_from_extension(path: &Path) -> Option<WriteFormat> {
    match extension(path).as_deref() {
        Some("parquet" | "parq" | "pq") => Some(WriteFormat::Parquet),
        Some("csv") => Some(WriteFormat::Csv),
        Some("json") => Some(WriteFormat::Json),
        _ => None,
    }
}

impl WriteStage {
    pub fn new(params: &WriteParams, ctx: &CreateCtx) -> Result<Self, Vec<ParamError>> {
        if params.path.trim().is_empty() {
            return Err(vec![ParamError::new("path", "the path is empty")]);
        }
        let path = PathBuf::from(&params.path);
        let unset_path = is_unset(&params.path);
        if !unset_path && path.file_name().is_none() {
            return Err(vec![ParamError::new(
                "path",
                format!("`{}` does not name a file", params.path),
            )]);
        }
        let format = match params.format {
            WriteFormat::Auto => match format_from_extension(&path) {
                Some(f) => Some(f),
                None if unset_path && ctx.offline => None,
                None => {
                    return Err(vec![ParamError::new(
                        "format",
                        format!(
                            "cannot tell the format of `{}` from its extension; use .parquet, .csv or .json, or \
                             set format",
                            params.path
                        ),
                    )]);
                }
            },
            f => Some(f),
        };
        Ok(Self {
            path,
            format,
            overwrite: params.overwrite,
            unset_path,
        })
    }

    fn existing_error(&self) -> Option<String> {
        if self.path.is_dir() {
            return Some(format!("{} is a directory", show(&self.path)));
        }
        (!self.overwrite && self.path.exists()).then(|| {
            format!(
                "{} already exists; set overwrite = true to replace it",
                show(&self.path)
            )
        })
    }

    fn write_file(&self, tmp: &Path, table: &Table) -> Result<(), StageError> {
        let err = |e: &dyn std::fmt::Display| StageError::io(show(&self.path), e);
        let file = File::create(tmp).map_err(|e| err(&e))?;
        let schema: SchemaRef = table.schema().clone();
        match self.format.unwrap_or_default() {
            WriteFormat::Parquet | WriteFormat::Auto => {
                let level = ZstdLevel::try_new(ZSTD_LEVEL).map_err(|e| err(&e))?;
                let props = WriterProperties::builder()
                    .set_compression(Compression::ZSTD(level))
                    .build();
                let mut w = ArrowWriter::try_new(file, schema, Some(props)).map_err(|e| err(&e))?;
                for b in table.batches() {
                    w.write(b).map_err(|e| err(&e))?;
                }
                w.close().map_err(|e| err(&e))?;
            }
            WriteFormat::Csv => {
                let mut w = arrow::csv::WriterBuilder::new()
                    .with_header(true)
                    .build(BufWriter::new(file));
                if table.batches().is_empty() {
                    // The header is written with the first batch.
                    w.write(&RecordBatch::new_empty(schema))
                        .map_err(|e| err(&e))?;
                }
                for b in table.batches() {
                    w.write(b).map_err(|e| err(&e))?;
                }
                w.into_inner().flush().map_err(|e| err(&e))?;
            }
            WriteFormat::Json => {
                let mut w = arrow::json::WriterBuilder::new()
                    .with_explicit_nulls(true)
                    .build::<_, JsonArray>(BufWriter::new(file));
                for b in table.batches() {
                    w.write(b).map_err(|e| err(&e))?;
                }
                w.finish().map_err(|e| err(&e))?;
                let mut inner = w.into_inner();
                if table.num_rows() == 0 {
                    inner.write_all(b"[]").map_err(|e| err(&e))?;
                }
                inner.write_all(b"\n").map_err(|e| err(&e))?;
                inner.flush().map_err(|e| err(&e))?;
            }
        }
        Ok(())
    }
}

impl Stage for WriteStage {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        if inputs.len() != 1 {
            return Err(PlanError::invalid(format!(
                "`write` takes one input, got {}",
                inputs.len()
            )));
        }
        if !self.unset_path
            && let Some(message) = self.existing_error()
        {
            return Err(PlanError::invalid(message).at_param(Some("path")));
        }
        Ok(StagePlan::new(vec![]).needs(vec![Needs::All]))
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let [table] = inputs else {
            return Err(StageError::Internal(format!(
                "`write` got {} inputs",
                inputs.len()
            )));
        };
        if self.format.is_none() || self.unset_path {
            return Err(StageError::data(format!(
                "the path `{}` is not set",
                show(&self.path)
            )));
        }
        if let Some(message) = self.existing_error() {
            return Err(StageError::io(show(&self.path), message));
        }
        // `stage_file` compares absolute paths; also compare resolved ones (`..`, symlinks).
        if let Ok(target) = self.path.canonicalize()
            && ctx
                .protected
                .iter()
                .any(|p| p.canonicalize().is_ok_and(|p| p == target))
        {
            return Err(StageError::data(format!(
                "refusing to overwrite the input file {}",
                show(&self.path)
            )));
        }
        if let Some(parent) = self.path.parent()
            && !parent.as_os_str().is_empty()
        {
            std::fs::create_dir_all(parent).map_err(|e| StageError::io(parent.display(), e))?;
        }
        let tmp = ctx.stage_file(&self.path)?;
        self.write_file(&tmp, table)?;
        Ok(vec![])
    }
}

#[cfg(test)]
mod tests {
    use arrow::array::AsArray;
    use arrow::datatypes::Float64Type;
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    use sagnac_engine::schema::{sample_rate, unit_of};

    use super::super::testutil::{lit, plan, recording, run, write_parquet};

    fn pipeline(path: &std::path::Path, extra: &str) -> String {
        format!(
            "[stages.src]\ntype = \"emit\"\n[stages.save]\ntype = \"write\"\ninputs = [\"src\"]\nparams = {{ path = {}{extra} }}\n",
            lit(path)
        )
    }

    #[test]
    fn parquet_round_trip_keeps_metadata_and_units() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/dir/out.parquet");
        let mut out = run(dir.path(), &pipeline(&path, ""), &[]).unwrap();
        assert!(!path.exists(), "the file appears only on commit");
        out.commit_files().unwrap();
        let reader =
            ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&path).unwrap()).unwrap();
        let schema = reader.schema().clone();
        assert_eq!(sample_rate(&schema), Some(10.0));
        assert_eq!(unit_of(schema.field_with_name("x").unwrap()), Some("deg"));
        let batches: Vec<_> = reader.build().unwrap().collect::<Result<_, _>>().unwrap();
        let x = batches[0].column(0).as_primitive::<Float64Type>();
        assert_eq!(x.value(0), 1.5);
        assert!(x.value(1).is_nan());
        assert_eq!(batches[0].column(2).as_string::<i32>().value(2), "c,d");
        let names: Vec<_> = std::fs::read_dir(path.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1, "no temporary file left: {names:?}");
    }

    #[test]
    fn csv_and_json_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let csv = dir.path().join("out.csv");
        run(dir.path(), &pipeline(&csv, ""), &[])
            .unwrap()
            .commit_files()
            .unwrap();
        assert_eq!(
            std::fs::read_to_string(&csv).unwrap(),
            "x,n,s\n1.5,1,a\nNaN,2,\n-3.0,3,\"c,d\"\n"
        );

        let json = dir.path().join("out.json");
        run(dir.path(), &pipeline(&json, ""), &[])
            .unwrap()
            .commit_files()
            .unwrap();
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(
            v,
            serde_json::json!([
                { "x": 1.5, "n": 1, "s": "a" },
                { "x": null, "n": 2, "s": null },
                { "x": -3.0, "n": 3, "s": "c,d" },
            ])
        );

        // Explicit format wins over the extension.
        let txt = dir.path().join("out.txt");
        run(dir.path(), &pipeline(&txt, ", format = \"csv\""), &[])
            .unwrap()
            .commit_files()
            .unwrap();
        assert!(
            std::fs::read_to_string(&txt)
                .unwrap()
                .starts_with("x,n,s\n")
        );
        let e = plan(
            dir.path(),
            &pipeline(&dir.path().join("out.xyz"), ""),
            false,
        )
        .unwrap_err();
        assert!(e.contains("cannot tell the format"), "{e}");
    }

    #[test]
    fn recordings_round_trip_through_read_and_write() {
        let dir = tempfile::tempdir().unwrap();
        let input = dir.path().join("rec.parquet");
        write_parquet(&input, &recording(40, 200.0), Some(16));
        let copy = dir.path().join("copy.parquet");
        let stages = format!(
            "[stages.raw]\ntype = \"read\"\nparams = {{ path = {} }}\n[stages.save]\ntype = \"write\"\ninputs = [\"raw\"]\nparams = {{ path = {} }}\n",
            lit(&input),
            lit(&copy)
        );
        run(dir.path(), &stages, std::slice::from_ref(&input))
            .unwrap()
            .commit_files()
            .unwrap();
        let stages = format!(
            "[stages.raw]\ntype = \"read\"\nparams = {{ path = {} }}\n",
            lit(&copy)
        );
        let out = run(dir.path(), &stages, &[]).unwrap();
        let t = &out.results[0].1;
        assert_eq!(sample_rate(t.schema()), Some(200.0));
        assert_eq!(
            unit_of(t.schema().field_with_name("gyro_z").unwrap()),
            Some("pulse")
        );
        assert_eq!(
            t.schema().metadata().get("mode").map(String::as_str),
            Some("rate_biased")
        );
        assert_eq!(t.f64_values("gyro_z").unwrap()[39], -39.0);
    }

    #[test]
    fn existing_files_need_overwrite() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.csv");
        std::fs::write(&path, "old").unwrap();
        let e = plan(dir.path(), &pipeline(&path, ""), false).unwrap_err();
        assert!(
            e.contains("already exists") && e.contains("overwrite = true"),
            "{e}"
        );
        run(dir.path(), &pipeline(&path, ", overwrite = true"), &[])
            .unwrap()
            .commit_files()
            .unwrap();
        assert!(std::fs::read_to_string(&path).unwrap().starts_with("x,n,s"));
        let e = plan(
            dir.path(),
            &pipeline(dir.path(), ", format = \"csv\", overwrite = true"),
            false,
        )
        .unwrap_err();
        assert!(e.contains("is a directory"), "{e}");
        // Offline validation with an unset path checks nothing on disk.
        let stages = "[stages.src]\ntype = \"emit\"\n[stages.save]\ntype = \"write\"\ninputs = [\"src\"]\nparams = { path = \"${out}\" }\n";
        assert!(plan(dir.path(), stages, true).is_ok());
    }

    #[test]
    fn input_files_are_never_overwritten() {
        let dir = tempfile::tempdir().unwrap();
        let input = dir.path().join("in.parquet");
        write_parquet(&input, &recording(10, 100.0), None);
        let before = std::fs::read(&input).unwrap();
        let e = run(
            dir.path(),
            &pipeline(&input, ", overwrite = true"),
            std::slice::from_ref(&input),
        )
        .unwrap_err();
        assert!(e.contains("refusing to overwrite the input file"), "{e}");
        // The same file by another spelling.
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        let other = dir.path().join("sub/../in.parquet");
        let e = run(
            dir.path(),
            &pipeline(&other, ", overwrite = true"),
            std::slice::from_ref(&input),
        )
        .unwrap_err();
        assert!(e.contains("refusing to overwrite the input file"), "{e}");
        assert_eq!(std::fs::read(&input).unwrap(), before);
    }
}
