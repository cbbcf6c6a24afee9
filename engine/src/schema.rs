//! Column descriptions: Arrow type, a `unit` per column (field metadata) and the sample rate
//! (schema metadata), with the checks stages make while planning.

use std::collections::HashMap;
use std::sync::Arc;

use arrow::datatypes::{DataType, Field, Schema, SchemaRef};

use crate::error::PlanError;

/// Field metadata key holding a column's unit (`s`, `pulse`, `deg/h`, ...).
pub const UNIT_KEY: &str = "unit";
/// Schema metadata key holding the sample rate in Hz, as text.
pub const SAMPLE_RATE_KEY: &str = "sample_rate_hz";

/// A field with a unit.
pub fn field(name: &str, data_type: DataType, unit: Option<&str>) -> Field {
    let f = Field::new(name, data_type, false);
    match unit {
        Some(u) => f.with_metadata(HashMap::from([(UNIT_KEY.to_owned(), u.to_owned())])),
        None => f,
    }
}

/// The unit of a field, if it has one.
pub fn unit_of(field: &Field) -> Option<&str> {
    field.metadata().get(UNIT_KEY).map(String::as_str)
}

/// The field with its unit replaced.
pub fn with_unit(field: &Field, unit: &str) -> Field {
    let mut md = field.metadata().clone();
    md.insert(UNIT_KEY.to_owned(), unit.to_owned());
    field.clone().with_metadata(md)
}

/// The sample rate recorded in a schema.
pub fn sample_rate(schema: &Schema) -> Option<f64> {
    schema
        .metadata()
        .get(SAMPLE_RATE_KEY)
        .and_then(|s| s.trim().parse::<f64>().ok())
        .filter(|r| r.is_finite() && *r > 0.0)
}

/// A schema with new fields and the same metadata.
pub fn with_fields(schema: &Schema, fields: Vec<Field>) -> SchemaRef {
    Arc::new(Schema::new_with_metadata(fields, schema.metadata().clone()))
}

/// A copy of the schema with one metadata entry set.
pub fn with_metadata(schema: &Schema, key: &str, value: &str) -> SchemaRef {
    let mut md = schema.metadata().clone();
    md.insert(key.to_owned(), value.to_owned());
    Arc::new(Schema::new_with_metadata(
        schema
            .fields()
            .iter()
            .map(|f| f.as_ref().clone())
            .collect::<Vec<_>>(),
        md,
    ))
}

/// Formats a sample rate for schema metadata without losing digits (shortest round-trip form).
pub fn format_rate(hz: f64) -> String {
    format!("{hz}")
}

/// Numeric types a stage that computes in `f64` accepts.
pub const NUMERIC: &[DataType] = &[
    DataType::Float64,
    DataType::Float32,
    DataType::Int64,
    DataType::Int32,
    DataType::UInt32,
    DataType::UInt64,
];

/// Checks that a column exists and has one of `types`. `param` is the parameter path that named
/// the column (for the error location), e.g. `columns[1]`.
pub fn require_column<'a>(
    schema: &'a Schema,
    name: &str,
    types: &[DataType],
    param: Option<&str>,
) -> Result<&'a Field, PlanError> {
    let Ok(f) = schema.field_with_name(name) else {
        return Err(PlanError::MissingColumn {
            column: name.to_owned(),
            available: schema.fields().iter().map(|f| f.name().clone()).collect(),
        }
        .at_param(param));
    };
    if !types.is_empty() && !types.contains(f.data_type()) {
        return Err(PlanError::WrongType {
            column: name.to_owned(),
            found: f.data_type().to_string(),
            expected: types
                .iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join(" or "),
        }
        .at_param(param));
    }
    Ok(f)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn units_and_rates_round_trip_through_metadata() {
        let f = field("gyro_x", DataType::Int64, Some("pulse"));
        assert_eq!(unit_of(&f), Some("pulse"));
        assert_eq!(unit_of(&with_unit(&f, "deg/h")), Some("deg/h"));
        let s = Schema::new(vec![f]);
        assert_eq!(sample_rate(&s), None);
        let s = with_metadata(&s, SAMPLE_RATE_KEY, &format_rate(200.0));
        assert_eq!(sample_rate(&s), Some(200.0));
    }

    #[test]
    fn missing_and_mistyped_columns_name_what_exists() {
        let s = Schema::new(vec![field("time", DataType::Float64, Some("s"))]);
        let e = require_column(&s, "gyro", NUMERIC, Some("columns[0]")).unwrap_err();
        assert!(e.to_string().contains("available: time"), "{e}");
        assert_eq!(e.param(), Some("columns[0]"));
        let e = require_column(&s, "time", &[DataType::Int64], None).unwrap_err();
        assert!(e.to_string().contains("Float64"), "{e}");
    }
}
