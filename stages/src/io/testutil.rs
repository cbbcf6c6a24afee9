//! Test helpers for the IO stages: small recordings, and running a tiny pipeline through the
//! engine (an `ExecCtx` can only be built by the engine).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{ArrayRef, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::file::properties::WriterProperties;
use sagnac_engine::exec::{NoProgress, RunOutput, execute};
use sagnac_engine::plan::PlannedPipeline;
use sagnac_engine::runner::prepare;
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, PlanError, PortDoc, Registry, Stage, StageDoc, StageError,
    StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

fn unit(f: Field, u: &str) -> Field {
    f.with_metadata(HashMap::from([("unit".to_owned(), u.to_owned())]))
}

/// A recording-format v1 table: `n` rows at `rate` Hz, with units and file metadata.
pub fn recording(n: usize, rate: f64) -> RecordBatch {
    let schema = Schema::new_with_metadata(
        vec![
            unit(Field::new("time", DataType::Float64, false), "s"),
            unit(Field::new("gyro_x", DataType::Int64, false), "pulse"),
            unit(Field::new("gyro_y", DataType::Int64, false), "pulse"),
            unit(Field::new("gyro_z", DataType::Int64, false), "pulse"),
            unit(Field::new("inner_angle", DataType::Float64, false), "deg"),
        ],
        HashMap::from([
            ("sample_rate_hz".to_owned(), rate.to_string()),
            ("pulse_weight_arcsec".to_owned(), "1.1,1.2,1.3".to_owned()),
            ("mode".to_owned(), "rate_biased".to_owned()),
        ]),
    );
    let idx: Vec<i64> = (0..n as i64).collect();
    let columns: Vec<ArrayRef> = vec![
        Arc::new(Float64Array::from_iter_values(
            idx.iter().map(|&i| i as f64 / rate),
        )),
        Arc::new(Int64Array::from_iter_values(idx.iter().map(|&i| 100 + i))),
        Arc::new(Int64Array::from_iter_values(
            idx.iter().map(|&i| 200 + 2 * i),
        )),
        Arc::new(Int64Array::from_iter_values(idx.iter().map(|&i| -i))),
        Arc::new(Float64Array::from_iter_values(
            idx.iter().map(|&i| (i as f64 * 0.5) % 360.0),
        )),
    ];
    RecordBatch::try_new(Arc::new(schema), columns).unwrap()
}

/// Replaces one column of a batch.
pub fn replace(batch: &RecordBatch, name: &str, column: ArrayRef) -> RecordBatch {
    let i = batch.schema().index_of(name).unwrap();
    let mut cols = batch.columns().to_vec();
    cols[i] = column;
    RecordBatch::try_new(batch.schema(), cols).unwrap()
}

/// Writes a batch to Parquet, optionally with small row groups.
pub fn write_parquet(path: &Path, batch: &RecordBatch, max_row_group: Option<usize>) {
    let mut props = WriterProperties::builder();
    if let Some(m) = max_row_group {
        props = props.set_max_row_group_row_count(Some(m));
    }
    let file = std::fs::File::create(path).unwrap();
    let mut w = ArrowWriter::try_new(file, batch.schema(), Some(props.build())).unwrap();
    w.write(batch).unwrap();
    w.close().unwrap();
}

/// A test stage reading some columns of its input and handing the input on unchanged.
#[derive(Debug)]
struct Probe {
    columns: Vec<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ProbeParams {
    columns: Vec<String>,
}

impl Probe {
    /// The input schema reduced to the probed columns.
    fn select(&self, schema: &SchemaRef) -> Result<SchemaRef, PlanError> {
        let idx = self
            .columns
            .iter()
            .map(|c| {
                schema
                    .index_of(c)
                    .map_err(|_| PlanError::invalid(format!("no column `{c}`")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Arc::new(
            schema
                .project(&idx)
                .map_err(|e| PlanError::invalid(e.to_string()))?,
        ))
    }
}

impl Stage for Probe {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        Ok(
            StagePlan::new(vec![self.select(&inputs[0])?]).needs(vec![Needs::Columns {
                columns: self.columns.clone(),
                passthrough: false,
            }]),
        )
    }

    fn run(&self, inputs: &[Table], _ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let schema = self
            .select(inputs[0].schema())
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let batches = inputs[0]
            .batches()
            .iter()
            .map(|b| {
                let cols = schema
                    .fields()
                    .iter()
                    .map(|f| b.column_by_name(f.name()).expect("planned").clone())
                    .collect();
                RecordBatch::try_new(schema.clone(), cols)
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(vec![Table::new(schema, batches)?])
    }
}

/// A test source emitting a small table with a NaN, text and units.
#[derive(Debug)]
struct Emit;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct NoParams {}

pub fn emitted() -> RecordBatch {
    let schema = Schema::new_with_metadata(
        vec![
            unit(Field::new("x", DataType::Float64, false), "deg"),
            Field::new("n", DataType::Int64, false),
            Field::new("s", DataType::Utf8, true),
        ],
        HashMap::from([("sample_rate_hz".to_owned(), "10".to_owned())]),
    );
    RecordBatch::try_new(
        Arc::new(schema),
        vec![
            Arc::new(Float64Array::from(vec![1.5, f64::NAN, -3.0])),
            Arc::new(Int64Array::from(vec![1, 2, 3])),
            Arc::new(StringArray::from(vec![Some("a"), None, Some("c,d")])),
        ],
    )
    .unwrap()
}

impl Stage for Emit {
    fn plan(&self, _inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        Ok(StagePlan::new(vec![emitted().schema()]))
    }

    fn run(&self, _inputs: &[Table], _ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let b = emitted();
        Ok(vec![Table::new(b.schema(), vec![b])?])
    }
}

fn test_doc(kind: &str, params: Vec<ParamDoc>, inputs: usize) -> StageDoc {
    StageDoc {
        kind: kind.into(),
        summary: String::new(),
        params,
        inputs: (0..inputs).map(|_| PortDoc::new("input", "")).collect(),
        optional_inputs: 0,
        outputs: vec![PortDoc::new("main", "")],
        example: String::new(),
    }
}

pub fn registry() -> Registry {
    let mut r = Registry::new();
    r.register(super::read::factory()).unwrap();
    r.register(super::write::factory()).unwrap();
    r.register(TypedFactory::new(
        test_doc("probe", vec![ParamDoc::required("columns", "[string]", "")], 1),
        |p: ProbeParams, _: &CreateCtx| Ok(Box::new(Probe { columns: p.columns }) as Box<dyn Stage>),
    ))
    .unwrap();
    r.register(TypedFactory::new(
        test_doc("emit", vec![], 0),
        |_: NoParams, _: &CreateCtx| Ok(Box::new(Emit) as Box<dyn Stage>),
    ))
    .unwrap();
    r
}

/// Plans a pipeline made of `stages` (TOML `[stages.*]` tables) in `dir`.
pub fn plan(dir: &Path, stages: &str, offline: bool) -> Result<PlannedPipeline, String> {
    let file = dir.join("pipeline.toml");
    std::fs::write(
        &file,
        format!("version = 1\n[settings]\nthreads = 1\nbatch_rows = 16\n{stages}"),
    )
    .unwrap();
    prepare(&file, &[], &registry(), offline).map_err(|d| d.to_string())
}

/// Plans and runs a pipeline; `protected` are the run's input files.
pub fn run(dir: &Path, stages: &str, protected: &[PathBuf]) -> Result<RunOutput, String> {
    let planned = plan(dir, stages, false)?;
    execute(&planned, protected, 16, &NoProgress).map_err(|e| e.to_string())
}

/// The one result table of a run.
pub fn result(out: &RunOutput, name: &str) -> Table {
    out.results
        .iter()
        .find(|(n, _)| n == name)
        .map_or_else(|| panic!("no result `{name}`"), |(_, t)| t.clone())
}

/// A TOML string literal for a path.
pub fn lit(path: &Path) -> String {
    toml_quote(&path.display().to_string())
}

fn toml_quote(s: &str) -> String {
    format!("{s:?}")
}
