//! Tables across the ABI: one Arrow C stream per table, one struct array per record batch. The
//! schema (with the `unit` field metadata and the sample-rate schema metadata) travels as the
//! stream's schema; column buffers are shared through release callbacks, never copied.

use std::sync::Arc;

use arrow::array::{RecordBatchIterator, RecordBatchReader};
use arrow::error::ArrowError;
use arrow::ffi_stream::{FFI_ArrowArrayStream, RecordBatchStreamReader};

use crate::table::Table;

/// A stream that hands out the table's batches (the stream keeps them alive).
pub fn export_table(table: &Table) -> FFI_ArrowArrayStream {
    let schema = table.schema().clone();
    let batches: Vec<_> = table.batches().to_vec();
    let reader = RecordBatchIterator::new(batches.into_iter().map(Ok), schema);
    FFI_ArrowArrayStream::new(Box::new(reader))
}

/// Reads a whole stream into a table (the batches keep the producer's buffers alive).
pub fn import_table(stream: FFI_ArrowArrayStream) -> Result<Table, ArrowError> {
    let reader = RecordBatchStreamReader::try_new(stream)?;
    let schema = reader.schema();
    let batches = reader.collect::<Result<Vec<_>, _>>()?;
    let schema = Arc::clone(&schema);
    Table::new(schema, batches)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::schema::{SAMPLE_RATE_KEY, field, unit_of, with_metadata};
    use crate::table::f64_array;
    use arrow::datatypes::{DataType, Schema};

    #[test]
    fn a_table_crosses_with_metadata_and_without_copying() {
        let schema = Arc::new(Schema::new(vec![field(
            "gyro_x",
            DataType::Float64,
            Some("deg/h"),
        )]));
        let schema = with_metadata(&schema, SAMPLE_RATE_KEY, "200");
        let col = f64_array((0..10).map(f64::from).collect());
        let t = Table::from_columns(schema, std::slice::from_ref(&col), 4).unwrap();
        let back = import_table(export_table(&t)).unwrap();
        assert_eq!(back.batches().len(), 3);
        assert_eq!(back.schema().metadata()[SAMPLE_RATE_KEY], "200");
        assert_eq!(unit_of(back.schema().field(0)), Some("deg/h"));
        let ptr = |a: &arrow::array::ArrayRef| a.to_data().buffers()[0].as_ptr();
        assert_eq!(ptr(back.batches()[0].column(0)), ptr(&col));
        assert_eq!(back.f64_values("gyro_x").unwrap()[9], 9.0);
    }
}
