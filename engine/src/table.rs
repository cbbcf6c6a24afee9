//! `Table` = an Arrow schema plus record batches (chunked columns).
//!
//! Tables are cheap to clone: batches and their columns are reference counted, so a stage that
//! leaves a column alone hands the same buffer on.

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, Float64Array, RecordBatch};
use arrow::compute::{cast, concat};
use arrow::datatypes::{DataType, SchemaRef};
use arrow::error::ArrowError;

use crate::column::F64Column;
use crate::error::StageError;
use crate::owned_column::ColumnChunks;

#[derive(Debug, Clone)]
pub struct Table {
    schema: SchemaRef,
    batches: Vec<RecordBatch>,
}

impl Table {
    /// A table from batches; every batch must have exactly `schema`'s fields.
    pub fn new(schema: SchemaRef, batches: Vec<RecordBatch>) -> Result<Self, ArrowError> {
        let batches = batches
            .into_iter()
            .map(|b| {
                if b.schema().fields() == schema.fields() {
                    b.with_schema(schema.clone())
                } else {
                    Err(ArrowError::SchemaError(format!(
                        "batch fields {:?} differ from the table's {:?}",
                        b.schema().fields(),
                        schema.fields()
                    )))
                }
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self { schema, batches })
    }

    /// An empty table with a schema.
    pub fn empty(schema: SchemaRef) -> Self {
        Self {
            schema,
            batches: Vec::new(),
        }
    }

    /// A table from whole columns, cut into batches of `batch_rows` rows without copying.
    pub fn from_columns(
        schema: SchemaRef,
        columns: &[ArrayRef],
        batch_rows: usize,
    ) -> Result<Self, ArrowError> {
        let rows = columns.first().map_or(0, arrow::array::Array::len);
        if columns.iter().any(|c| c.len() != rows) {
            return Err(ArrowError::InvalidArgumentError(
                "columns of a table must have equal lengths".into(),
            ));
        }
        let batch_rows = batch_rows.max(1);
        let mut batches = Vec::with_capacity(rows.div_ceil(batch_rows));
        let mut start = 0;
        while start < rows || (rows == 0 && batches.is_empty() && !columns.is_empty()) {
            let len = batch_rows.min(rows - start);
            let cols = columns.iter().map(|c| c.slice(start, len)).collect();
            batches.push(RecordBatch::try_new(schema.clone(), cols)?);
            start += len;
            if rows == 0 {
                break;
            }
        }
        Ok(Self { schema, batches })
    }

    pub fn schema(&self) -> &SchemaRef {
        &self.schema
    }

    pub fn batches(&self) -> &[RecordBatch] {
        &self.batches
    }

    pub fn num_rows(&self) -> usize {
        self.batches.iter().map(RecordBatch::num_rows).sum()
    }

    /// The chunks of one column, or `None` if it does not exist.
    pub fn column_chunks(&self, name: &str) -> Option<Vec<ArrayRef>> {
        let idx = self.schema.index_of(name).ok()?;
        Some(self.batches.iter().map(|b| b.column(idx).clone()).collect())
    }

    /// One column as a single array (concatenated only when it has several chunks).
    pub fn column(&self, name: &str) -> Result<ArrayRef, StageError> {
        let chunks = self.chunks_of(name)?;
        match chunks.len() {
            0 => Ok(arrow::array::new_empty_array(
                self.schema.field_with_name(name)?.data_type(),
            )),
            1 => Ok(chunks.into_iter().next().expect("one chunk")),
            _ => {
                let refs: Vec<&dyn Array> = chunks.iter().map(AsRef::as_ref).collect();
                Ok(concat(&refs)?)
            }
        }
    }

    /// One numeric column as its `f64` chunks, without copying a `Float64` column (integers and
    /// f32 are converted), for loops that need not see the column in one piece.
    pub fn f64_chunks(&self, name: &str) -> Result<Vec<Float64Array>, StageError> {
        self.chunks_of(name)?
            .into_iter()
            .map(chunk_as_f64)
            .collect()
    }

    /// Rows `rows` of one numeric column as contiguous `f64` values (integers and f32 are
    /// converted), copying (and converting) only the chunks that hold those rows.
    ///
    /// # Panics
    /// If the range is not within the table's rows.
    pub fn f64_range(
        &self,
        name: &str,
        rows: std::ops::Range<usize>,
    ) -> Result<Vec<f64>, StageError> {
        assert!(rows.start <= rows.end && rows.end <= self.num_rows());
        let mut out = Vec::with_capacity(rows.len());
        let mut offset = 0;
        for chunk in self.chunks_of(name)? {
            let (s, e) = (rows.start.max(offset), rows.end.min(offset + chunk.len()));
            offset += chunk.len();
            if s < e {
                let start = offset - chunk.len();
                out.extend_from_slice(&chunk_as_f64(chunk)?.values()[s - start..e - start]);
            }
        }
        Ok(out)
    }

    /// [`Table::column_chunks`], with a missing column as an error.
    fn chunks_of(&self, name: &str) -> Result<Vec<ArrayRef>, StageError> {
        self.column_chunks(name)
            .ok_or_else(|| StageError::Internal(format!("column `{name}` missing at run time")))
    }

    /// One numeric column as one `f64` slice: borrowed when its chunks are consecutive pieces
    /// of one `Float64` buffer (as stages build their new columns), joined otherwise.
    pub fn f64_column(&self, name: &str) -> Result<F64Column, StageError> {
        Ok(F64Column::new(self.f64_chunks(name)?))
    }

    /// One numeric column as contiguous `f64` values (integers and f32 are converted).
    pub fn f64_values(&self, name: &str) -> Result<Vec<f64>, StageError> {
        let mut out = Vec::with_capacity(self.num_rows());
        for chunk in self.f64_chunks(name)? {
            out.extend_from_slice(chunk.values());
        }
        Ok(out)
    }

    /// The same data under a schema with other metadata (fields must be identical).
    pub fn with_schema(&self, schema: SchemaRef) -> Result<Self, ArrowError> {
        Self::new(schema, self.batches.clone())
    }

    /// The columns at `indices` (in that order), sharing their buffers.
    ///
    /// # Panics
    /// If an index is out of range.
    #[must_use]
    pub fn project(&self, indices: &[usize]) -> Self {
        let schema = Arc::new(
            self.schema
                .project(indices)
                .expect("indices within the schema"),
        );
        let batches = self
            .batches
            .iter()
            .map(|b| {
                b.project(indices)
                    .and_then(|b| b.with_schema(schema.clone()))
                    .expect("the columns of a valid batch")
            })
            .collect();
        Self { schema, batches }
    }

    /// The table taken apart into its columns' chunks, to take columns out and put new ones in
    /// ([`ColumnChunks`]); a column's buffer can be taken only once no other table holds it.
    #[must_use]
    pub fn into_column_chunks(self) -> ColumnChunks {
        let batch_rows = self.batches.iter().map(RecordBatch::num_rows).collect();
        let mut columns: Vec<Vec<ArrayRef>> = (0..self.schema.fields().len())
            .map(|_| Vec::with_capacity(self.batches.len()))
            .collect();
        for b in self.batches {
            for (c, a) in columns.iter_mut().zip(b.columns()) {
                c.push(a.clone());
            }
        }
        ColumnChunks::new(self.schema, columns, batch_rows)
    }

    /// Concatenates all batches into one.
    pub fn to_batch(&self) -> Result<RecordBatch, ArrowError> {
        arrow::compute::concat_batches(&self.schema, &self.batches)
    }
}

/// One chunk as `f64` values: a `Float64` chunk as it is, any other numeric one converted.
fn chunk_as_f64(chunk: ArrayRef) -> Result<Float64Array, StageError> {
    let c = if chunk.data_type() == &DataType::Float64 {
        chunk
    } else {
        cast(&chunk, &DataType::Float64)?
    };
    c.as_any()
        .downcast_ref::<Float64Array>()
        .cloned()
        .ok_or_else(|| StageError::Internal("cast to Float64 failed".into()))
}

/// A column of `f64` values as an Arrow array.
pub fn f64_array(values: Vec<f64>) -> ArrayRef {
    Arc::new(Float64Array::from(values))
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::Int64Array;
    use arrow::datatypes::{Field, Schema};

    #[test]
    fn a_projection_shares_the_buffers_and_keeps_the_batches() {
        let schema = Arc::new(Schema::new(vec![
            Field::new("a", DataType::Float64, false),
            Field::new("b", DataType::Float64, false),
            Field::new("c", DataType::Float64, false),
        ]));
        let cols: Vec<ArrayRef> = (0..3)
            .map(|c| f64_array((0..10).map(|i| f64::from(c * 100 + i)).collect()))
            .collect();
        let t = Table::from_columns(schema, &cols, 4).unwrap();
        let p = t.project(&[2, 0]);
        let names: Vec<&str> = p
            .schema()
            .fields()
            .iter()
            .map(|f| f.name().as_str())
            .collect();
        assert_eq!(names, ["c", "a"]);
        assert_eq!(p.batches().len(), 3);
        assert_eq!(p.f64_values("c").unwrap(), t.f64_values("c").unwrap());
        let ptr = |t: &Table, k: usize| t.batches()[1].column(k).to_data().buffers()[0].as_ptr();
        assert_eq!(ptr(&p, 0), ptr(&t, 2));
        let none = t.project(&[]);
        assert_eq!(none.num_rows(), 10, "rows are kept without columns");
    }

    #[test]
    fn f64_chunks_are_the_chunks_converted() {
        let schema = Arc::new(Schema::new(vec![Field::new("b", DataType::Int64, false)]));
        let batches: Vec<RecordBatch> = [vec![1, 2], vec![3]]
            .into_iter()
            .map(|v| {
                RecordBatch::try_new(
                    schema.clone(),
                    vec![Arc::new(Int64Array::from(v)) as ArrayRef],
                )
                .unwrap()
            })
            .collect();
        let t = Table::new(schema, batches).unwrap();
        let chunks = t.f64_chunks("b").unwrap();
        let values: Vec<Vec<f64>> = chunks.iter().map(|c| c.values().to_vec()).collect();
        assert_eq!(values, vec![vec![1.0, 2.0], vec![3.0]]);
        assert!(t.f64_chunks("nope").is_err());
        assert_eq!(t.f64_range("b", 1..3).unwrap(), vec![2.0, 3.0]);
        assert_eq!(t.f64_range("b", 0..1).unwrap(), vec![1.0]);
        assert!(t.f64_range("b", 2..2).unwrap().is_empty());
    }

    #[test]
    fn columns_are_chunked_without_copying_and_read_back() {
        let schema = Arc::new(Schema::new(vec![
            Field::new("a", DataType::Float64, false),
            Field::new("b", DataType::Int64, false),
        ]));
        let a = f64_array((0..10).map(f64::from).collect());
        let b: ArrayRef = Arc::new(Int64Array::from((0..10).collect::<Vec<i64>>()));
        let t = Table::from_columns(schema, &[a.clone(), b], 4).unwrap();
        assert_eq!(t.batches().len(), 3);
        assert_eq!(t.num_rows(), 10);
        assert_eq!(t.f64_values("b").unwrap()[9], 9.0);
        let first = t.batches()[0].column(0).to_data();
        assert_eq!(
            first.buffers()[0].as_ptr(),
            a.to_data().buffers()[0].as_ptr()
        );
        assert_eq!(t.column("a").unwrap().len(), 10);
        // Read whole, the sliced column is the original buffer; the converted one a copy.
        let whole = t.f64_column("a").unwrap();
        assert!(whole.is_borrowed());
        assert_eq!(whole.as_ptr(), a.to_data().buffers()[0].as_ptr().cast());
        let converted = t.f64_column("b").unwrap();
        assert!(!converted.is_borrowed());
        assert_eq!(&*converted, t.f64_values("b").unwrap().as_slice());
    }
}
