//! A column taken out of a table to be overwritten in place.
//!
//! A stage that makes a new column from an old one of the same width (a residual from a
//! signal, `f64` rates from `i64` counts) needs fresh memory for it while the old one is
//! alive, and on this machine a fresh 29 MB buffer costs more to map than most kernels cost
//! to fill it. When the stage is the last to read the old column ([`crate::Stage::run_owned`])
//! and its table held the only reference, the old buffer itself can take the new values.
//! [`OwnedValues::take`] hands it over when that is so, and says when it is not, so that the
//! stage falls back to a copy.

use std::sync::Arc;

use arrow::array::{Array, ArrayData, ArrayRef, Float64Array, RecordBatch};
use arrow::buffer::{Buffer, MutableBuffer, ScalarBuffer};
use arrow::datatypes::{ArrowNativeType, DataType, SchemaRef};

use crate::error::StageError;
use crate::table::Table;

/// The width in bytes of one value of a type whose values lie one after another in one buffer
/// (numbers, dates, times), or `None` (booleans are bits, strings and lists have offsets).
#[must_use]
pub fn fixed_width(data_type: &DataType) -> Option<usize> {
    match data_type {
        DataType::Boolean => None,
        t => t.primitive_width(),
    }
}

/// The values of a column of fixed-width values, in a buffer no one else holds.
#[derive(Debug)]
pub struct OwnedValues {
    data_type: DataType,
    len: usize,
    buffer: MutableBuffer,
}

impl OwnedValues {
    /// The values of `chunks` (one column, in row order) when they are consecutive pieces of
    /// one buffer, from its start, with no nulls, that nothing but `chunks` holds; otherwise
    /// the chunks back. The chunks are consumed either way (that is what drops their holds).
    pub fn take(chunks: Vec<ArrayRef>) -> Result<Self, Vec<ArrayRef>> {
        let Some(first) = chunks.first() else {
            return Err(chunks);
        };
        let data_type = first.data_type().clone();
        let Some(width) = fixed_width(&data_type) else {
            return Err(chunks);
        };
        let datas: Vec<ArrayData> = chunks.iter().map(Array::to_data).collect();
        let base = datas[0].buffers()[0].clone();
        let mut next = base.as_ptr();
        let one_run = datas.iter().all(|d| {
            let b = &d.buffers()[0];
            let start = b.as_ptr().wrapping_add(d.offset() * width);
            let ok = d.data_type() == &data_type
                && d.nulls().is_none()
                && b.data_ptr() == base.data_ptr()
                && start == next;
            next = start.wrapping_add(d.len() * width);
            ok
        });
        // Holders of the buffer: each chunk, its `ArrayData` here, and `base`. Any other is
        // someone else's, and so is a chunk array held twice.
        let ours = 2 * chunks.len() + 1;
        let unshared =
            chunks.iter().all(|c| Arc::strong_count(c) == 1) && base.strong_count() == ours;
        if !(one_run && unshared && base.ptr_offset() == 0 && datas[0].offset() == 0) {
            return Err(chunks);
        }
        let len: usize = datas.iter().map(ArrayData::len).sum();
        drop(datas);
        drop(chunks);
        let mut buffer = base
            .into_mutable()
            .expect("a buffer no one else holds (counted above), from its allocation's start");
        assert!(buffer.capacity() >= len * width);
        // SAFETY: the chunks were consecutive pieces of this allocation from its start,
        // `len * width` bytes in all, so those bytes are initialised values, and the capacity
        // holds them (checked).
        unsafe { buffer.set_len(len * width) };
        Ok(Self {
            data_type,
            len,
            buffer,
        })
    }

    pub fn data_type(&self) -> &DataType {
        &self.data_type
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The values as `T`s (any type of the column's width: the bytes are reinterpreted).
    ///
    /// # Panics
    /// If `T` is not as wide as the column's values.
    pub fn values_mut<T: ArrowNativeType>(&mut self) -> &mut [T] {
        assert_eq!(
            std::mem::size_of::<T>(),
            fixed_width(&self.data_type).unwrap_or(0),
            "values are reinterpreted only as a type of their width"
        );
        self.buffer.typed_data_mut::<T>()
    }

    /// The values as an array of their type (no copy).
    #[must_use]
    pub fn into_array(self) -> ArrayRef {
        let data = ArrayData::builder(self.data_type)
            .len(self.len)
            .add_buffer(self.buffer.into())
            .build()
            .expect("a buffer of `len` values of the type");
        arrow::array::make_array(data)
    }

    /// The buffer, now holding `f64` values, as a `Float64` array (no copy).
    ///
    /// # Panics
    /// If the values are not 8 bytes wide.
    #[must_use]
    pub fn into_f64_array(self) -> Float64Array {
        assert_eq!(self.data_type.primitive_width(), Some(8));
        let buffer: Buffer = self.buffer.into();
        Float64Array::new(ScalarBuffer::new(buffer, 0, self.len), None)
    }
}

impl OwnedValues {
    /// `f64` values in a buffer of their own (for a column that could not be taken).
    #[must_use]
    pub fn from_f64s(values: Vec<f64>) -> Self {
        Self {
            data_type: DataType::Float64,
            len: values.len(),
            buffer: MutableBuffer::from(values),
        }
    }
}

/// A table taken apart into its columns' chunks, to take some columns out and put new ones in
/// their place (see [`crate::Table::into_column_chunks`]).
#[derive(Debug)]
pub struct ColumnChunks {
    schema: SchemaRef,
    /// Per column, its chunks (one per batch); empty once taken.
    columns: Vec<Vec<ArrayRef>>,
    /// Rows per batch.
    batch_rows: Vec<usize>,
}

impl ColumnChunks {
    pub(crate) fn new(
        schema: SchemaRef,
        columns: Vec<Vec<ArrayRef>>,
        batch_rows: Vec<usize>,
    ) -> Self {
        Self {
            schema,
            columns,
            batch_rows,
        }
    }

    /// Takes column `name` out: its values in their own buffer when no one else holds it
    /// ([`OwnedValues::take`]), else its chunks (to be put back, converted, with
    /// [`ColumnChunks::put_chunks`]).
    pub fn take(&mut self, name: &str) -> Result<Result<OwnedValues, Vec<ArrayRef>>, StageError> {
        let idx = self.index(name)?;
        Ok(OwnedValues::take(std::mem::take(&mut self.columns[idx])))
    }

    /// Takes column `name` out as `f64` values to overwrite: its own buffer when it is a
    /// `Float64` (or other 8-byte) column no one else holds, a converted copy otherwise.
    pub fn take_f64(&mut self, name: &str) -> Result<OwnedValues, StageError> {
        let idx = self.index(name)?;
        let mut chunks = std::mem::take(&mut self.columns[idx]);
        if self.schema.field(idx).data_type() == &DataType::Float64 {
            match OwnedValues::take(chunks) {
                Ok(v) => return Ok(v),
                Err(c) => chunks = c,
            }
        }
        Ok(OwnedValues::from_f64s(f64_values(&chunks)?))
    }

    /// The type of column `name`'s values.
    pub fn data_type(&self, name: &str) -> Result<&DataType, StageError> {
        Ok(self.schema.field(self.index(name)?).data_type())
    }

    /// Puts `chunks` (one per batch, of the batches' lengths) in column `name`'s place.
    ///
    /// # Panics
    /// If the chunks do not have the batches' lengths.
    pub fn put_chunks(&mut self, name: &str, chunks: Vec<ArrayRef>) -> Result<(), StageError> {
        let idx = self.index(name)?;
        assert!(
            chunks.len() == self.batch_rows.len()
                && chunks
                    .iter()
                    .zip(&self.batch_rows)
                    .all(|(c, &n)| c.len() == n),
            "a chunk per batch, of its rows"
        );
        self.columns[idx] = chunks;
        Ok(())
    }

    /// Puts `values`, now `f64`s ([`OwnedValues::into_f64_array`]), in column `name`'s place.
    pub fn put_f64(&mut self, name: &str, values: OwnedValues) -> Result<(), StageError> {
        self.put(name, &(Arc::new(values.into_f64_array()) as ArrayRef))
    }

    /// Puts `array` (all rows of one column) in column `name`'s place, sliced along the
    /// batches (no copy).
    ///
    /// # Panics
    /// If `array` does not have the table's number of rows.
    pub fn put(&mut self, name: &str, array: &ArrayRef) -> Result<(), StageError> {
        let idx = self.index(name)?;
        let rows: usize = self.batch_rows.iter().sum();
        assert_eq!(array.len(), rows, "a column of every row");
        let mut start = 0;
        self.columns[idx] = self
            .batch_rows
            .iter()
            .map(|&n| {
                let piece = array.slice(start, n);
                start += n;
                piece
            })
            .collect();
        Ok(())
    }

    /// The table again, under `schema` (the same fields in the same order, up to metadata and
    /// the types of the columns put in).
    pub fn into_table(self, schema: SchemaRef) -> Result<Table, StageError> {
        if let Some(i) = self.columns.iter().position(Vec::is_empty)
            && !self.batch_rows.is_empty()
        {
            return Err(StageError::Internal(format!(
                "column `{}` was taken and not put back",
                self.schema.field(i).name()
            )));
        }
        let mut columns: Vec<std::vec::IntoIter<ArrayRef>> =
            self.columns.into_iter().map(Vec::into_iter).collect();
        let batches = (0..self.batch_rows.len())
            .map(|_| {
                let cols = columns
                    .iter_mut()
                    .map(|c| c.next().expect("a chunk per batch"))
                    .collect();
                RecordBatch::try_new(schema.clone(), cols)
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Table::new(schema, batches)?)
    }

    fn index(&self, name: &str) -> Result<usize, StageError> {
        self.schema
            .index_of(name)
            .map_err(|_| StageError::Internal(format!("column `{name}` missing at run time")))
    }
}

/// Chunks of one numeric column as contiguous `f64` values (others converted).
fn f64_values(chunks: &[ArrayRef]) -> Result<Vec<f64>, StageError> {
    let mut out = Vec::with_capacity(chunks.iter().map(Array::len).sum());
    for c in chunks {
        let f = arrow::compute::cast(c, &DataType::Float64)?;
        let f = f
            .as_any()
            .downcast_ref::<Float64Array>()
            .ok_or_else(|| StageError::Internal("cast to Float64 failed".into()))?;
        out.extend_from_slice(f.values());
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::Int64Array;
    use arrow::datatypes::{Field, Schema};

    fn table(n: usize) -> (Table, *const f64) {
        let schema = Arc::new(Schema::new(vec![
            Field::new("t", DataType::Float64, false),
            Field::new("x", DataType::Float64, false),
            Field::new("k", DataType::Int64, false),
        ]));
        let x = Float64Array::from((0..n).map(|i| i as f64 * 0.5).collect::<Vec<_>>());
        let ptr = x.values().as_ptr();
        let cols: Vec<ArrayRef> = vec![
            Arc::new(Float64Array::from(
                (0..n).map(|i| i as f64).collect::<Vec<_>>(),
            )),
            Arc::new(x),
            Arc::new(Int64Array::from(
                (0..n as i64).map(|i| i - 3).collect::<Vec<_>>(),
            )),
        ];
        (Table::from_columns(schema, &cols, 4).unwrap(), ptr)
    }

    #[test]
    fn a_column_no_one_else_holds_is_overwritten_in_its_own_buffer() {
        let (t, ptr) = table(10);
        let schema = t.schema().clone();
        let mut parts = t.into_column_chunks();
        let mut x = parts.take_f64("x").unwrap();
        assert_eq!(x.values_mut::<f64>().as_ptr(), ptr, "no copy");
        for v in x.values_mut::<f64>() {
            *v += 1.0;
        }
        parts
            .put("x", &(Arc::new(x.into_f64_array()) as ArrayRef))
            .unwrap();
        let t = parts.into_table(schema).unwrap();
        assert_eq!(t.batches().len(), 3, "the batches are kept");
        let x = t.f64_values("x").unwrap();
        assert_eq!(
            x,
            (0..10)
                .map(|i| f64::from(i) * 0.5 + 1.0)
                .collect::<Vec<_>>()
        );
    }

    #[test]
    fn a_shared_column_is_copied_and_the_other_holder_sees_no_change() {
        let (t, ptr) = table(10);
        let other = t.clone();
        let mut parts = t.into_column_chunks();
        let mut x = parts.take_f64("x").unwrap();
        assert_ne!(x.values_mut::<f64>().as_ptr(), ptr);
        x.values_mut::<f64>().fill(-1.0);
        assert_eq!(other.f64_values("x").unwrap()[3], 1.5);
        // So is a column that starts inside its buffer, or is not `Float64` (converted).
        let (t, _) = table(10);
        let sliced = Table::new(t.schema().clone(), t.batches()[1..].to_vec()).unwrap();
        drop(t);
        let mut parts = sliced.into_column_chunks();
        assert!(parts.take("x").unwrap().is_err());
        let k = parts.take_f64("k").unwrap();
        assert_eq!(
            k.into_f64_array().values().as_ref(),
            [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
        );
    }

    #[test]
    fn an_integer_buffer_takes_f64_values_in_place() {
        let (t, _) = table(9);
        let mut parts = t.into_column_chunks();
        let mut k = parts.take("k").unwrap().unwrap();
        assert_eq!(k.data_type(), &DataType::Int64);
        assert_eq!(k.len(), 9);
        for v in k.values_mut::<i64>() {
            *v = (*v as f64 * 0.25).to_bits() as i64;
        }
        let f = k.into_f64_array();
        assert_eq!(f.value(0), -0.75);
        assert_eq!(f.value(8), 1.25);
    }

    #[test]
    fn only_fixed_width_values_are_taken() {
        assert_eq!(fixed_width(&DataType::Float64), Some(8));
        assert_eq!(fixed_width(&DataType::UInt16), Some(2));
        assert_eq!(fixed_width(&DataType::Boolean), None);
        assert_eq!(fixed_width(&DataType::Utf8), None);
    }

    #[test]
    fn a_column_taken_and_not_put_back_is_an_internal_error() {
        let (t, _) = table(5);
        let schema = t.schema().clone();
        let mut parts = t.into_column_chunks();
        let _ = parts.take("t").unwrap();
        let e = parts.into_table(schema).unwrap_err().to_string();
        assert!(e.contains("column `t` was taken and not put back"), "{e}");
    }
}
