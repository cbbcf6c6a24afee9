//! Gathering per-file outputs into one table (see [`crate::fan_in`]): the gathered schema,
//! the concatenation with a source column, and the source stage that stands in for a
//! per-file stage in the gathering part of a pipeline.

use std::sync::{Arc, Mutex, PoisonError};

use arrow::array::{ArrayRef, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field, Metadata, Schema, SchemaRef};

use crate::config::StageParams;
use crate::error::{ParamError, PlanError, StageError};
use crate::registry::{PortDoc, StageDoc, StageFactory};
use crate::schema::{UNIT_KEY, unit_of};
use crate::stage::{CreateCtx, ExecCtx, Stage, StagePlan};
use crate::table::Table;

/// The schema of one per-file output gathered over files: a first Utf8 column `source`,
/// then the files' columns. Columns must agree in name, type and unit across the files (else
/// an error naming the first file that differs and how); other field and schema metadata is
/// kept where every file gives it the same value and left out where they differ (a recorded
/// seed, a start time), since no one value would be true of the gathered table.
pub fn gathered_schema(
    source_column: &str,
    files: &[(&str, &Schema)],
) -> Result<SchemaRef, String> {
    let (first_name, first) = files.first().ok_or("no file to gather")?;
    if first.field_with_name(source_column).is_ok() {
        return Err(format!(
            "it already has a column `{source_column}`; name the source column otherwise with `[fan_in] source_column`"
        ));
    }
    let mut fields: Vec<Field> = first.fields().iter().map(|f| f.as_ref().clone()).collect();
    let mut metadata = first.metadata().clone();
    for (name, schema) in &files[1..] {
        let show = |s: &Schema| {
            s.fields()
                .iter()
                .map(|f| match unit_of(f) {
                    Some(u) => format!("{}: {} [{u}]", f.name(), f.data_type()),
                    None => format!("{}: {}", f.name(), f.data_type()),
                })
                .collect::<Vec<_>>()
                .join(", ")
        };
        let same = schema.fields().len() == fields.len()
            && schema.fields().iter().zip(&fields).all(|(a, b)| {
                a.name() == b.name() && a.data_type() == b.data_type() && unit_of(a) == unit_of(b)
            });
        if !same {
            return Err(format!(
                "{name}: its columns [{}] differ from those of {first_name} [{}]",
                show(schema),
                show(first)
            ));
        }
        for (f, other) in fields.iter_mut().zip(schema.fields()) {
            let kept = agreeing(f.metadata(), other.metadata());
            *f = f.clone().with_metadata(kept);
        }
        metadata = agreeing(&metadata, schema.metadata());
    }
    let mut all = Vec::with_capacity(fields.len() + 1);
    all.push(Field::new(source_column, DataType::Utf8, false));
    all.extend(fields);
    Ok(Arc::new(Schema::new_with_metadata(all, metadata)))
}

/// The entries of `a` that `b` has with the same value; a unit is never dropped (the columns
/// were checked to agree on it).
fn agreeing(a: &Metadata, b: &Metadata) -> Metadata {
    let mut kept = a.clone();
    kept.retain(|k, v| k == UNIT_KEY || b.get(k) == Some(v));
    kept
}

/// One table over files: each file's batches with its source name as a first column, files in
/// the order given, under the gathered schema.
pub fn gather_tables(schema: &SchemaRef, parts: &[(&str, &Table)]) -> Result<Table, String> {
    let mut batches = Vec::new();
    for (source, table) in parts {
        for b in table.batches() {
            if b.num_rows() == 0 {
                continue;
            }
            let mut columns: Vec<ArrayRef> = Vec::with_capacity(b.num_columns() + 1);
            columns.push(Arc::new(StringArray::from(vec![*source; b.num_rows()])));
            columns.extend(b.columns().iter().cloned());
            batches.push(
                RecordBatch::try_new(schema.clone(), columns)
                    .map_err(|e| format!("{source}: {e}"))?,
            );
        }
    }
    Table::new(schema.clone(), batches).map_err(|e| e.to_string())
}

/// Makes the stand-in of one per-file stage: a source with that stage's output ports, whose
/// gathered ports yield what [`GatheredSlots::fill`] put there.
#[derive(Debug)]
pub struct GatheredFactory {
    doc: StageDoc,
    slots: Arc<GatheredSlots>,
}

/// The gathered tables of a stand-in, by port, set before the gathering part runs.
#[derive(Debug)]
pub struct GatheredSlots {
    schemas: Vec<SchemaRef>,
    tables: Mutex<Vec<Option<Table>>>,
}

impl GatheredSlots {
    /// Per port of the per-file stage: the gathered schema, or an empty one for a port that is
    /// not gathered (nothing of the gathering part reads it).
    pub fn new(schemas: Vec<SchemaRef>) -> Arc<Self> {
        let n = schemas.len();
        Arc::new(Self {
            schemas,
            tables: Mutex::new(vec![None; n]),
        })
    }

    pub fn fill(&self, port: usize, table: Table) {
        self.tables.lock().unwrap_or_else(PoisonError::into_inner)[port] = Some(table);
    }
}

impl GatheredFactory {
    /// `kind` is the stand-in's type name; `ports` the per-file stage's output ports.
    pub fn new(
        kind: &str,
        per_file_kind: &str,
        ports: &[PortDoc],
        slots: Arc<GatheredSlots>,
    ) -> Self {
        Self {
            doc: StageDoc {
                kind: kind.to_owned(),
                summary: format!(
                    "the outputs of a per-file `{per_file_kind}` stage gathered over the input files"
                ),
                params: Vec::new(),
                inputs: Vec::new(),
                optional_inputs: 0,
                outputs: ports.to_vec(),
                example: String::new(),
            },
            slots,
        }
    }
}

impl StageFactory for GatheredFactory {
    fn doc(&self) -> &StageDoc {
        &self.doc
    }

    fn create(
        &self,
        _params: &StageParams,
        _ctx: &CreateCtx,
    ) -> Result<Box<dyn Stage>, Vec<ParamError>> {
        Ok(Box::new(Gathered {
            slots: self.slots.clone(),
        }))
    }
}

#[derive(Debug)]
struct Gathered {
    slots: Arc<GatheredSlots>,
}

impl Stage for Gathered {
    fn plan(&self, _inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        Ok(StagePlan::new(self.slots.schemas.clone()))
    }

    fn run(&self, _inputs: &[Table], _ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let mut tables = self
            .slots
            .tables
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        Ok(tables
            .iter_mut()
            .zip(&self.slots.schemas)
            .map(|(t, schema)| t.take().unwrap_or_else(|| Table::empty(schema.clone())))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::schema::field;
    use crate::table::f64_array;

    fn schema(unit: &str, md: &[(&str, &str)]) -> Schema {
        Schema::new_with_metadata(
            vec![
                field("time", DataType::Float64, Some("s")),
                field("x", DataType::Float64, Some(unit)),
            ],
            md.iter()
                .map(|(k, v)| ((*k).to_owned(), (*v).to_owned()))
                .collect::<std::collections::HashMap<String, String>>(),
        )
    }

    #[test]
    fn metadata_that_differs_between_files_is_left_out() {
        let a = schema("deg", &[("rate", "200"), ("seed", "1")]);
        let b = schema("deg", &[("rate", "200"), ("seed", "2")]);
        let g = gathered_schema("source", &[("a", &a), ("b", &b)]).unwrap();
        assert_eq!(g.field(0).name(), "source");
        assert_eq!(g.field(2).name(), "x");
        assert_eq!(unit_of(g.field(2)), Some("deg"));
        assert_eq!(g.metadata().get("rate").map(String::as_str), Some("200"));
        assert!(!g.metadata().contains_key("seed"));
    }

    #[test]
    fn columns_that_differ_between_files_are_an_error_naming_the_file() {
        let a = schema("deg", &[]);
        let b = schema("rad", &[]);
        let e = gathered_schema("source", &[("a.parquet", &a), ("b.parquet", &b)]).unwrap_err();
        assert!(e.starts_with("b.parquet:"), "{e}");
        assert!(e.contains("x: Float64 [rad]"), "{e}");
        let e = gathered_schema("time", &[("a.parquet", &a)]).unwrap_err();
        assert!(e.contains("already has a column `time`"), "{e}");
    }

    #[test]
    fn tables_are_gathered_in_order_with_their_source() {
        let a = Arc::new(schema("deg", &[]));
        let t = |v: &[f64]| {
            let b = RecordBatch::try_new(
                a.clone(),
                vec![
                    f64_array(v.to_vec()),
                    f64_array(v.iter().map(|x| 2.0 * x).collect()),
                ],
            )
            .unwrap();
            Table::new(a.clone(), vec![b]).unwrap()
        };
        let g = gathered_schema("source", &[("a", &a), ("b", &a)]).unwrap();
        let (ta, tb) = (t(&[1.0, 2.0]), t(&[3.0]));
        let out = gather_tables(&g, &[("a", &ta), ("b", &tb)]).unwrap();
        assert_eq!(out.num_rows(), 3);
        let batch = arrow::compute::concat_batches(&g, out.batches()).unwrap();
        let sources = batch
            .column(0)
            .as_any()
            .downcast_ref::<StringArray>()
            .unwrap();
        assert_eq!(
            sources.iter().flatten().collect::<Vec<_>>(),
            ["a", "a", "b"]
        );
    }
}
