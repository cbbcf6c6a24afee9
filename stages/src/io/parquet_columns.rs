//! Decoding Parquet columns of fixed-width values straight into one buffer per column.
//!
//! Arrow's Parquet reader hands out a fresh array per batch. Kept as they are, those arrays
//! are many small allocations that each cost page faults on first touch, and every later stage
//! that needs a column in one piece joins a copy of it. Here every (row group, column) pair is
//! one task: it decodes its column chunk batch by batch and copies each batch into its own
//! stretch of the column's buffer, so the batch arrays are freed (and their memory reused by
//! the next batch) at once, and the many small tasks keep both cores busy to the end, where
//! whole row groups (4 in a 5-hour file) leave one core idle while the other finishes.

use super::input_file::Chunks;

use arrow::array::{Array, ArrayData, ArrayRef, make_array};
use arrow::buffer::MutableBuffer;
use arrow::datatypes::DataType;
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::{ArrowReaderMetadata, ParquetRecordBatchReaderBuilder};
use rayon::prelude::*;
use sagnac_engine::owned_column::fixed_width;

/// What decoding found instead of whole columns.
#[derive(Debug)]
pub enum WholeColumnsError {
    /// A column has missing values: the caller decodes batch by batch to report them.
    Nulls,
    /// The file could not be read or decoded.
    Read(String),
}

/// The columns `roots` (root column indices of the file, each of type `types[i]`, which
/// [`fixed_width`] must accept) of every row group of the Parquet file `path`, each in one
/// array whose values lie in one buffer.
///
/// # Panics
/// If `roots` and `types` differ in length or a type has no fixed width.
pub fn decode_whole_columns(
    chunks: &Chunks,
    metadata: &ArrowReaderMetadata,
    roots: &[usize],
    types: &[DataType],
    batch_rows: usize,
) -> Result<Vec<ArrayRef>, WholeColumnsError> {
    assert_eq!(roots.len(), types.len());
    let widths: Vec<usize> = types
        .iter()
        .map(|t| fixed_width(t).expect("a fixed-width type"))
        .collect();
    let group_rows: Vec<usize> = metadata
        .metadata()
        .row_groups()
        .iter()
        .map(|g| usize::try_from(g.num_rows()).unwrap_or(0))
        .collect();
    let rows: usize = group_rows.iter().sum();
    let mut buffers: Vec<MutableBuffer> = widths
        .par_iter()
        .map(|w| MutableBuffer::from_len_zeroed(rows * w))
        .collect();
    // Each task's stretch: column `c`, row group `g`, the bytes of that group's rows.
    let mut tasks: Vec<(usize, usize, &mut [u8])> = Vec::new();
    for (c, buffer) in buffers.iter_mut().enumerate() {
        let mut rest = buffer.as_slice_mut();
        for (g, &n) in group_rows.iter().enumerate() {
            let (stretch, tail) = rest.split_at_mut(n * widths[c]);
            tasks.push((c, g, stretch));
            rest = tail;
        }
    }
    tasks
        .into_par_iter()
        .map(|(c, g, stretch)| {
            decode_chunk(
                chunks, metadata, roots[c], g, widths[c], batch_rows, stretch,
            )
        })
        .collect::<Result<(), _>>()?;
    Ok(buffers
        .into_iter()
        .zip(types)
        .map(|(buffer, t)| {
            let data = ArrayData::builder(t.clone())
                .len(rows)
                .add_buffer(buffer.into())
                .build()
                .expect("a buffer of `rows` values of the type");
            make_array(data)
        })
        .collect())
}

/// Decodes one column chunk into `out` (its rows' bytes).
fn decode_chunk(
    chunks: &Chunks,
    metadata: &ArrowReaderMetadata,
    root: usize,
    group: usize,
    width: usize,
    batch_rows: usize,
    out: &mut [u8],
) -> Result<(), WholeColumnsError> {
    let fail =
        |e: &dyn std::fmt::Display| WholeColumnsError::Read(format!("row group {group}: {e}"));
    // Each task has its own reader: clones of one file handle share a cursor.
    let file = chunks.reader().map_err(|e| fail(&e))?;
    let mask = ProjectionMask::roots(metadata.parquet_schema(), [root]);
    let reader = ParquetRecordBatchReaderBuilder::new_with_metadata(file, metadata.clone())
        .with_projection(mask)
        .with_row_groups(vec![group])
        .with_batch_size(batch_rows)
        .build()
        .map_err(|e| fail(&e))?;
    let mut at = 0;
    for batch in reader {
        let batch = batch.map_err(|e| fail(&e))?;
        let column: &ArrayRef = batch.column(0);
        if column.null_count() > 0 {
            return Err(WholeColumnsError::Nulls);
        }
        let data = column.to_data();
        let bytes = &data.buffers()[0].as_slice()
            [data.offset() * width..(data.offset() + data.len()) * width];
        let end = at + bytes.len();
        if end > out.len() {
            return Err(fail(&"more rows than the file's metadata says"));
        }
        out[at..end].copy_from_slice(bytes);
        at = end;
    }
    if at == out.len() {
        Ok(())
    } else {
        Err(fail(&"fewer rows than the file's metadata says"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{Float64Array, Int32Array, Int64Array, RecordBatch};
    use arrow::datatypes::{Field, Schema};
    use parquet::arrow::arrow_reader::ArrowReaderOptions;
    use std::fs::File;
    use std::path::Path;
    use std::sync::Arc;

    use crate::io::testutil::write_parquet;

    fn is_one_buffer(a: &dyn Array) -> bool {
        a.to_data().buffers().len() == 1 && a.offset() == 0
    }

    fn metadata(path: &Path) -> ArrowReaderMetadata {
        ArrowReaderMetadata::load(&File::open(path).unwrap(), ArrowReaderOptions::new()).unwrap()
    }

    #[test]
    fn whole_columns_match_the_batch_reader_across_row_groups_and_batches() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.parquet");
        let n = 10_007;
        let schema = Arc::new(Schema::new(vec![
            Field::new("a", DataType::Float64, false),
            Field::new("b", DataType::Int64, true),
            Field::new("c", DataType::Int32, false),
        ]));
        let a: Vec<f64> = (0..n).map(|i| f64::from(i) * 0.37 - 1e3).collect();
        let b: Vec<i64> = (0..n).map(|i| i64::from(i) * 7_919 - (1 << 40)).collect();
        let c: Vec<i32> = (0..n).map(|i| (i * 31) % 977 - 500).collect();
        let batch = RecordBatch::try_new(
            schema,
            vec![
                Arc::new(Float64Array::from(a.clone())),
                Arc::new(Int64Array::from(b.clone())),
                Arc::new(Int32Array::from(c.clone())),
            ],
        )
        .unwrap();
        // Row groups of 3000 rows (the last one short), batches of 700 (not dividing them).
        write_parquet(&path, &batch, Some(3000));
        let md = metadata(&path);
        assert_eq!(md.metadata().num_row_groups(), 4);
        // Only `c` and `a`, in that order.
        let cols = decode_whole_columns(
            &Chunks::Local(path.clone()),
            &md,
            &[2, 0],
            &[DataType::Int32, DataType::Float64],
            700,
        )
        .unwrap();
        assert!(cols.iter().all(|c| is_one_buffer(c.as_ref())));
        assert_eq!(
            cols[0]
                .as_any()
                .downcast_ref::<Int32Array>()
                .unwrap()
                .values(),
            &c[..]
        );
        assert_eq!(
            cols[1]
                .as_any()
                .downcast_ref::<Float64Array>()
                .unwrap()
                .values(),
            &a[..]
        );
        // A nullable column without nulls is decoded too.
        let cols = decode_whole_columns(
            &Chunks::Local(path.clone()),
            &md,
            &[1],
            &[DataType::Int64],
            4096,
        )
        .unwrap();
        assert_eq!(
            cols[0]
                .as_any()
                .downcast_ref::<Int64Array>()
                .unwrap()
                .values(),
            &b[..]
        );
    }

    #[test]
    fn a_column_with_missing_values_is_left_to_the_batch_reader() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.parquet");
        let schema = Arc::new(Schema::new(vec![Field::new("a", DataType::Float64, true)]));
        let values: Vec<Option<f64>> = (0..100)
            .map(|i| (i != 61).then_some(f64::from(i)))
            .collect();
        let batch =
            RecordBatch::try_new(schema, vec![Arc::new(Float64Array::from(values))]).unwrap();
        write_parquet(&path, &batch, Some(40));
        let md = metadata(&path);
        let got = decode_whole_columns(
            &Chunks::Local(path.clone()),
            &md,
            &[0],
            &[DataType::Float64],
            16,
        );
        assert!(matches!(got, Err(WholeColumnsError::Nulls)), "{got:?}");
    }
}
