//! `read_table`: a result table sagnac wrote (any Parquet file of a few columns), read whole,
//! as it is, so that a later pipeline can set the results of earlier runs side by side (the
//! fits of two modes' runs, a calibration against another). Unlike `read`, there is no time
//! column, sample rate or recording format to check: the columns, their units and the schema
//! metadata are the file's.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use sagnac_engine::{
    CreateCtx, ExecCtx, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc, StageError,
    StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use super::common::is_unset;
use super::input_file::{ChunkSource, InputFile};

/// Rows read at most: a result table, not a recording (`read` is for those).
const MAX_ROWS: i64 = 10_000_000;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReadTableParams {
    pub path: String,
    #[serde(default)]
    pub columns: BTreeMap<String, ColumnType>,
}

/// A column type as a recipe names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ColumnType {
    String,
    Float,
    Integer,
    Bool,
}

impl ColumnType {
    fn data_type(self) -> DataType {
        match self {
            Self::String => DataType::Utf8,
            Self::Float => DataType::Float64,
            Self::Integer => DataType::Int64,
            Self::Bool => DataType::Boolean,
        }
    }
}

#[derive(Debug)]
struct ReadTable {
    path: PathBuf,
    columns: BTreeMap<String, ColumnType>,
    /// Validating without the file (its path a `${var}` left unset): plan `columns`.
    offline_default: bool,
}

pub fn factory() -> TypedFactory<ReadTableParams> {
    let doc = StageDoc {
        kind: "read_table".into(),
        summary: "Reads a result table sagnac wrote (a Parquet file of a run's results directory, e.g. `out/alignment_fit.parquet`) whole and as it is: its columns, units and metadata. Planning opens only the footer. For recordings use `read`.".into(),
        params: vec![
            ParamDoc::required(
                "path",
                "string",
                "the Parquet file (relative to the working directory)",
            ),
            ParamDoc::optional(
                "columns",
                "{ column = \"string\" | \"float\" | \"integer\" | \"bool\" }",
                "{} (none checked)",
                "columns the pipeline reads, with their types: planning checks the file has them (an error naming the file and the column otherwise); validating without the file, the plan is these columns",
            ),
        ],
        inputs: vec![],
        optional_inputs: 0,
        outputs: vec![PortDoc::new("main", "the table")],
        example: "[stages.fit_rb]\ntype = \"read_table\"\nparams = { path = \"${rate_biased}\" }\n"
            .into(),
    };
    TypedFactory::new(doc, |p: ReadTableParams, ctx: &CreateCtx| {
        if p.path.trim().is_empty() {
            return Err(vec![ParamError::new("path", "must not be empty")]);
        }
        Ok(Box::new(ReadTable {
            offline_default: ctx.offline && is_unset(&p.path),
            path: PathBuf::from(p.path),
            columns: p.columns,
        }) as Box<dyn Stage>)
    })
}

impl ReadTable {
    /// A reader of the whole table (from an object store: its chunks fetched together).
    fn builder(&self) -> Result<ParquetRecordBatchReaderBuilder<ChunkSource>, String> {
        let shown = self.path.display();
        let input = InputFile::new(&self.path)?;
        let chunks = input.chunks().map_err(|e| format!("cannot open {e}"))?;
        let file = chunks
            .reader()
            .map_err(|e| format!("cannot open {shown}: {e}"))?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file)
            .map_err(|e| format!("{shown} is not a readable Parquet file: {e}"))?;
        let roots: Vec<usize> = (0..builder.schema().fields().len()).collect();
        let md = parquet::arrow::arrow_reader::ArrowReaderMetadata::try_new(
            builder.metadata().clone(),
            parquet::arrow::arrow_reader::ArrowReaderOptions::new(),
        )
        .map_err(|e| e.to_string())?;
        chunks.prefetch(&md, &roots, None)?;
        Ok(builder)
    }
}

fn read_whole(
    path: &Path,
    builder: ParquetRecordBatchReaderBuilder<ChunkSource>,
) -> Result<Table, String> {
    let schema = builder.schema().clone();
    let reader = builder.build().map_err(|e| e.to_string())?;
    let batches = reader
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    Table::new(schema, batches).map_err(|e| e.to_string())
}

impl Stage for ReadTable {
    fn plan(&self, _inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        if self.offline_default {
            let fields: Vec<Field> = self
                .columns
                .iter()
                .map(|(name, ty)| Field::new(name, ty.data_type(), true))
                .collect();
            return Ok(StagePlan::new(vec![Arc::new(Schema::new(fields))]));
        }
        let builder = self
            .builder()
            .map_err(|m| PlanError::invalid(m).at_param(Some("path")))?;
        let schema = builder.schema();
        let mut errors = Vec::new();
        for (name, ty) in &self.columns {
            match schema.field_with_name(name) {
                Ok(f) if *f.data_type() == ty.data_type() => {}
                Ok(f) => errors.push(
                    PlanError::invalid(format!(
                        "{}: column `{name}` is {}, not {ty:?}",
                        self.path.display(),
                        f.data_type()
                    ))
                    .at_param(Some("columns")),
                ),
                Err(_) => errors.push(
                    PlanError::invalid(format!(
                        "{} has no column `{name}` (its columns: {})",
                        self.path.display(),
                        schema
                            .fields()
                            .iter()
                            .map(|f| f.name().as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ))
                    .at_param(Some("columns")),
                ),
            }
        }
        PlanError::collect(errors)?;
        let rows = builder.metadata().file_metadata().num_rows();
        if rows > MAX_ROWS {
            return Err(PlanError::invalid(format!(
                "{} has {rows} rows: `read_table` is for result tables; read a recording with `read`",
                self.path.display()
            ))
            .at_param(Some("path")));
        }
        Ok(StagePlan::new(vec![builder.schema().clone()]))
    }

    fn run(&self, _inputs: &[Table], _ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let builder = self.builder().map_err(StageError::data)?;
        let table = read_whole(&self.path, builder).map_err(StageError::data)?;
        // A remote table's fetched bytes can go.
        if let Ok(input) = InputFile::new(&self.path) {
            input.release();
        }
        Ok(vec![table])
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use arrow::array::{ArrayRef, Float64Array, StringArray};
    use arrow::datatypes::{DataType, Field, Schema};

    use super::*;
    use crate::signal::test_stage::run_stage;

    #[test]
    fn a_written_result_comes_back_as_it_was() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("fit.parquet");
        let schema = Arc::new(Schema::new_with_metadata(
            vec![
                Field::new("form", DataType::Utf8, false),
                sagnac_engine::schema::field("N", DataType::Float64, Some("deg/sqrt(h)")),
            ],
            [("latitude_deg".to_owned(), "40".to_owned())]
                .into_iter()
                .collect::<std::collections::HashMap<_, _>>(),
        ));
        let cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(vec!["additive", "rss"])),
            Arc::new(Float64Array::from(vec![0.001, 0.0011])),
        ];
        let table = Table::from_columns(schema.clone(), &cols, 1024).unwrap();
        sagnac_engine::output::write_parquet(&path, &table).unwrap();
        let (out, w) = run_stage(
            &factory(),
            &format!("path = {:?}", path.display().to_string()),
            &[],
        )
        .unwrap();
        assert!(w.is_empty(), "{w:?}");
        assert_eq!(out[0].num_rows(), 2);
        assert_eq!(out[0].f64_values("N").unwrap(), [0.001, 0.0011]);
        let got = out[0].schema();
        assert_eq!(
            sagnac_engine::schema::unit_of(got.field(1)),
            Some("deg/sqrt(h)")
        );
        assert_eq!(
            got.metadata().get("latitude_deg").map(String::as_str),
            Some("40")
        );
    }

    #[test]
    fn the_columns_a_pipeline_reads_are_checked_and_planned_offline() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("fit.parquet");
        let schema = Arc::new(Schema::new(vec![
            Field::new("form", DataType::Utf8, false),
            Field::new("N", DataType::Float64, false),
        ]));
        let cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(vec!["rss"])),
            Arc::new(Float64Array::from(vec![0.001])),
        ];
        let table = Table::from_columns(schema, &cols, 16).unwrap();
        sagnac_engine::output::write_parquet(&path, &table).unwrap();
        let shown = format!("{:?}", path.display().to_string());
        let ok = format!("path = {shown}\ncolumns = {{ form = \"string\", N = \"float\" }}");
        assert!(run_stage(&factory(), &ok, &[]).is_ok());
        let bad = format!("path = {shown}\ncolumns = {{ form = \"float\", N_std = \"float\" }}");
        let e = run_stage(&factory(), &bad, &[]).unwrap_err();
        assert!(e.contains("column `form` is Utf8, not Float"), "{e}");
        assert!(
            e.contains("has no column `N_std` (its columns: form, N)"),
            "{e}"
        );
        // Validating without the file: the declared columns are the plan.
        let stage = sagnac_engine::StageFactory::create(
            &factory(),
            &sagnac_engine::StageParams::from_table(
                "path = \"${fit}\"\ncolumns = { form = \"string\", N = \"float\" }"
                    .parse()
                    .unwrap(),
            ),
            &CreateCtx {
                offline: true,
                ..CreateCtx::default()
            },
        )
        .unwrap();
        let plan = stage.plan(&[]).unwrap();
        let names: Vec<&str> = plan.outputs[0]
            .fields()
            .iter()
            .map(|f| f.name().as_str())
            .collect();
        assert_eq!(names, ["N", "form"]);
    }

    #[test]
    fn a_missing_or_foreign_file_is_an_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("nope.parquet");
        let e = run_stage(
            &factory(),
            &format!("path = {:?}", missing.display().to_string()),
            &[],
        )
        .unwrap_err();
        assert!(
            e.contains("nope.parquet") && e.contains("cannot open"),
            "{e}"
        );
        let text = dir.path().join("text.parquet");
        std::fs::write(&text, "not parquet").unwrap();
        let e = run_stage(
            &factory(),
            &format!("path = {:?}", text.display().to_string()),
            &[],
        )
        .unwrap_err();
        assert!(e.contains("not a readable Parquet file"), "{e}");
    }
}
