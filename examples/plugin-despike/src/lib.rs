//! # sagnac-plugin-despike
//!
//! An example sagnac plugin, built as a `cdylib` and loaded with `[plugins] paths = [...]` or
//! `--plugin PATH`. Its one stage type, `despike`, removes single-sample spikes (serial-link
//! glitches) from chosen rate columns by a Hampel rule and reports each replaced sample on its
//! `events` port. See `docs/plugins.md` for how to write one like it.

pub mod hampel;
pub mod stage;

sagnac_engine::export_plugin!(stage::factory());

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use arrow::array::{Array, ArrayRef, Int64Array, RecordBatch, StringArray, UInt64Array};
    use sagnac_engine::config::StageParams;
    use sagnac_engine::stage::CtxSinks;
    use sagnac_engine::{CreateCtx, ExecCtx, StageFactory, Table};
    use sagnac_stages::io::recording::recording_table;
    use sagnac_stages::kernels::simulate::{SimParams, simulate};

    /// A simulated 10-minute dithered recording (integer pulse counts, so the series-wide MAD
    /// is a quantised value) with `spikes` added to `gyro_x` at the given rows.
    fn recording_with_spikes(spikes: &[(usize, i64)]) -> (Table, Vec<i64>) {
        let params = SimParams {
            duration_s: 600.0,
            seed: 5,
            ..SimParams::default()
        };
        let (table, _) = recording_table(simulate(&params).unwrap(), 4096).unwrap();
        let idx = table.schema().index_of("gyro_x").unwrap();
        let clean: Vec<i64> = table
            .column("gyro_x")
            .unwrap()
            .as_any()
            .downcast_ref::<Int64Array>()
            .unwrap()
            .values()
            .to_vec();
        let mut dirty = clean.clone();
        for &(row, add) in spikes {
            dirty[row] += add;
        }
        let dirty: ArrayRef = std::sync::Arc::new(Int64Array::from(dirty));
        let mut offset = 0;
        let batches = table
            .batches()
            .iter()
            .map(|b| {
                let mut cols = b.columns().to_vec();
                cols[idx] = dirty.slice(offset, b.num_rows());
                offset += b.num_rows();
                RecordBatch::try_new(b.schema(), cols).unwrap()
            })
            .collect();
        (Table::new(table.schema().clone(), batches).unwrap(), clean)
    }

    #[test]
    fn replaces_exactly_the_glitches_of_a_simulated_recording() {
        // Glitches of a few hundred pulses in a channel at rest that counts 0 or 1 pulse per
        // sample (so the MAD is 0 and the one-pulse resolution sets the scale). The kernel's
        // statistical tests cover the thresholds; here the point is the Arrow side on recording
        // data (Int64 pulses, several batches, untouched columns shared).
        let spikes = [
            (10, 400),
            (5000, -350),
            (4095, 500),
            (4096, 300),
            (119_000, 600),
        ];
        let (input, clean) = recording_with_spikes(&spikes);
        let mut table = toml::Table::new();
        table.insert("columns".into(), toml::Value::Array(vec!["gyro_x".into()]));
        let stage = super::stage::factory()
            .create(&StageParams::from_table(table), &CreateCtx::default())
            .unwrap();
        let plan = stage.plan(std::slice::from_ref(input.schema())).unwrap();
        let sinks = CtxSinks::default();
        let protected: Vec<PathBuf> = Vec::new();
        let ctx = ExecCtx::new("clean", 4096, vec![None, None], &protected, &sinks);
        let out = stage.run(std::slice::from_ref(&input), &ctx).unwrap();
        assert_eq!(out[0].schema(), &plan.outputs[0]);
        assert_eq!(out[1].schema(), &plan.outputs[1]);

        let events = out[1].to_batch().unwrap();
        let rows = events
            .column(1)
            .as_any()
            .downcast_ref::<UInt64Array>()
            .unwrap();
        // Rows 4095 and 4096 are adjacent: a two-sample fault, left alone.
        assert_eq!(rows.values(), &[10, 5000, 119_000]);
        let names = events
            .column(0)
            .as_any()
            .downcast_ref::<StringArray>()
            .unwrap();
        assert!(names.iter().all(|n| n == Some("gyro_x")));
        assert!(
            sinks
                .warnings()
                .iter()
                .any(|w| w.contains("replaced 3 spikes in `gyro_x`"))
        );
        assert!(sinks.warnings().iter().any(|w| w.contains("left 1 runs")));

        let cleaned = out[0].f64_values("gyro_x").unwrap();
        for (i, (&c, &orig)) in cleaned.iter().zip(&clean).enumerate() {
            match i {
                // The local median of 0/1 counts is 0 or 1.
                10 | 5000 | 119_000 => {
                    assert!((c - orig as f64).abs() <= 1.0, "row {i}: {c} vs {orig}");
                }
                4095 | 4096 => assert_ne!(c, orig as f64),
                _ => assert_eq!(c, orig as f64, "row {i} changed"),
            }
        }
        // Columns that are not cleaned cross unchanged: the same buffers.
        let ptr =
            |t: &Table, c: &str| t.column_chunks(c).unwrap()[1].to_data().buffers()[0].as_ptr();
        assert_eq!(ptr(&out[0], "gyro_y"), ptr(&input, "gyro_y"));
    }

    #[test]
    fn bad_parameters_and_columns_are_reported_at_once() {
        let mut table = toml::Table::new();
        table.insert("columns".into(), toml::Value::Array(vec![]));
        table.insert("half_window".into(), toml::Value::Integer(0));
        let e = super::stage::factory()
            .create(&StageParams::from_table(table), &CreateCtx::default())
            .unwrap_err();
        assert_eq!(e.len(), 2);
        let (input, _) = recording_with_spikes(&[]);
        let mut table = toml::Table::new();
        table.insert(
            "columns".into(),
            toml::Value::Array(vec!["gyro_q".into(), "gyro_x".into()]),
        );
        table.insert("time".into(), "t".into());
        let stage = super::stage::factory()
            .create(&StageParams::from_table(table), &CreateCtx::default())
            .unwrap();
        let e = stage
            .plan(std::slice::from_ref(input.schema()))
            .unwrap_err()
            .flatten();
        assert_eq!(e.len(), 2);
        assert_eq!(e[0].param(), Some("time"));
        assert_eq!(e[1].param(), Some("columns[0]"));
    }
}
