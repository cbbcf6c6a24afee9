//! A simulated recording as an Arrow table in the recording format (recording-format.md),
//! and its ground truth as a table.

use std::sync::Arc;

use arrow::array::{ArrayRef, Int64Array, StringArray};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sagnac_engine::Table;
use sagnac_engine::schema::{SAMPLE_RATE_KEY, field};
use sagnac_engine::table::f64_array;

use crate::kernels::simulate::{Recording, Truth};

/// Schema metadata key of the truth table holding every injected value as JSON.
pub const TRUTH_JSON_KEY: &str = "truth_json";

/// The recording schema: gyro pulses, optional accelerometers, turntable angles, temperature.
pub fn recording_schema(metadata: &[(String, String)], accelerometers: bool) -> SchemaRef {
    let mut fields = vec![field("time", DataType::Float64, Some("s"))];
    for g in ["gyro_x", "gyro_y", "gyro_z"] {
        fields.push(field(g, DataType::Int64, Some("pulse")));
    }
    if accelerometers {
        for a in ["acc_x", "acc_y", "acc_z"] {
            fields.push(field(a, DataType::Float64, Some("m/s")));
        }
    }
    fields.push(field("inner_angle", DataType::Float64, Some("deg")));
    fields.push(field("outer_angle", DataType::Float64, Some("deg")));
    fields.push(field("temperature", DataType::Float64, Some("degC")));
    let md: std::collections::HashMap<String, String> = metadata.iter().cloned().collect();
    Arc::new(Schema::new_with_metadata(fields, md))
}

/// The recording as a table, cut into batches of `batch_rows`.
pub fn recording_table(
    rec: Recording,
    batch_rows: usize,
) -> Result<(Table, Truth), arrow::error::ArrowError> {
    let schema = recording_schema(&rec.metadata, rec.acc.is_some());
    debug_assert!(rec.metadata.iter().any(|(k, _)| k == SAMPLE_RATE_KEY));
    let mut cols: Vec<ArrayRef> = vec![f64_array(rec.time)];
    for g in rec.gyro {
        cols.push(Arc::new(Int64Array::from(g)));
    }
    if let Some(acc) = rec.acc {
        for a in acc {
            cols.push(f64_array(a));
        }
    }
    cols.push(f64_array(rec.inner_angle_deg));
    cols.push(f64_array(rec.outer_angle_deg));
    cols.push(f64_array(rec.temperature_degc));
    Ok((Table::from_columns(schema, &cols, batch_rows)?, rec.truth))
}

const TRUTH_COLUMNS: &[(&str, &str)] = &[
    ("pulse_weight_arcsec", "arcsec"),
    ("quantisation_arcsec", "arcsec"),
    ("arw_deg_rth", "deg/sqrt(h)"),
    ("bias_deg_h", "deg/h"),
    ("bias_instability_deg_h", "deg/h"),
    ("rrw_deg_h_rth", "deg/h/sqrt(h)"),
    ("trend_amplitude_deg_h", "deg/h"),
    ("trend_slope_deg_h", "deg/h"),
    ("earth_rate_at_rest_deg_h", "deg/h"),
    ("earth_rate_rotating_mean_deg_h", "deg/h"),
    ("initial_counter_phase", "pulse"),
    ("delay_s", "s"),
];

/// Schema of the truth table: one row per gyro.
pub fn truth_schema() -> SchemaRef {
    let mut fields = vec![Field::new("channel", DataType::Utf8, false)];
    for (n, u) in TRUTH_COLUMNS {
        fields.push(field(n, DataType::Float64, Some(u)));
    }
    fields.push(Field::new("dropped_rows", DataType::Int64, false));
    Arc::new(Schema::new(fields))
}

/// The truth as a per-gyro table; the full truth is in the schema metadata as JSON.
pub fn truth_table(truth: &Truth) -> Result<Table, arrow::error::ArrowError> {
    let json = serde_json::to_string(truth)
        .map_err(|e| arrow::error::ArrowError::ExternalError(Box::new(e)))?;
    let base = truth_schema();
    let schema = Arc::new(Schema::new_with_metadata(
        base.fields().clone(),
        std::collections::HashMap::from([(TRUTH_JSON_KEY.to_owned(), json)]),
    ));
    let per_gyro = |f: &dyn Fn(usize) -> f64| f64_array((0..3).map(f).collect());
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(vec!["gyro_x", "gyro_y", "gyro_z"])),
        per_gyro(&|i| truth.pulse_weight_arcsec[i]),
        per_gyro(&|i| truth.pulse_weight_arcsec[i] / 12f64.sqrt()),
        per_gyro(&|i| truth.arw_deg_rth[i]),
        per_gyro(&|i| truth.bias_deg_h[i]),
        per_gyro(&|i| truth.bias_instability_deg_h[i]),
        per_gyro(&|i| truth.rrw_deg_h_rth[i]),
        per_gyro(&|i| {
            if truth.temperature_trend {
                truth.trend_amplitude_deg_h[i]
            } else {
                0.0
            }
        }),
        per_gyro(&|i| {
            if truth.temperature_trend {
                truth.trend_slope_deg_h[i]
            } else {
                0.0
            }
        }),
        per_gyro(&|i| truth.earth_rate_at_rest_deg_h[i]),
        per_gyro(&|i| truth.earth_rate_rotating_mean_deg_h[i]),
        per_gyro(&|i| truth.initial_counter_phase[i]),
        per_gyro(&|_| truth.delay_s),
        Arc::new(Int64Array::from(vec![truth.dropped_rows.len() as i64; 3])),
    ];
    Table::from_columns(schema, &cols, 1024)
}
