//! `scale`: pulse counts to angular rate or angle, and unit conversion of rates and angles.

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, Float64Array, RecordBatch};
use arrow::compute::cast;
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use rayon::prelude::*;
use sagnac_engine::schema::{sample_rate, with_unit};
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use crate::columns::{PerColumn, numeric_columns, unit_in};
use crate::noise::allan_fit::QUANTUM_KEY_PREFIX;
use crate::units::{Kind, Unit, factor};

/// Schema metadata key with the pulse weight(s) in arcsec (recording format).
pub const PULSE_WEIGHT_KEY: &str = "pulse_weight_arcsec";

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScaleParams {
    pub columns: Vec<String>,
    pub to: String,
    #[serde(default)]
    pub pulse_weight_arcsec: Option<PerColumn>,
    #[serde(default)]
    pub accumulate: bool,
}

pub fn factory() -> TypedFactory<ScaleParams> {
    let doc = StageDoc {
        kind: "scale".into(),
        summary: "Pulse counts to angular rate or angle, or a rate/angle to another unit.".into(),
        params: vec![
            ParamDoc::required("columns", "[string]", "columns to convert; the others pass through unchanged"),
            ParamDoc::required(
                "to",
                "string",
                "target unit: a rate (deg/h, deg/s, rad/s, arcsec/s) or an angle (arcsec, deg, rad)",
            ),
            ParamDoc::optional(
                "pulse_weight_arcsec",
                "float | [float]",
                "file metadata `pulse_weight_arcsec`",
                "angle of one pulse, one value or one per column; needed for `pulse` columns",
            )
            .unit("arcsec"),
            ParamDoc::optional(
                "accumulate",
                "bool",
                "false",
                "with an angle unit: output the accumulated angle (the gyro's phase) instead of per-sample increments",
            ),
        ],
        inputs: vec![PortDoc::new("in", "a table with the columns")],
        optional_inputs: 0,
        outputs: vec![PortDoc::new("main", "the table with the converted columns as Float64 in the target unit")],
        example: "[stages.rate]\ntype = \"scale\"\ninputs = [\"raw\"]\nparams = { columns = [\"gyro_x\", \"gyro_y\", \"gyro_z\"], to = \"deg/h\" }\n".into(),
    };
    TypedFactory::new(doc, |p: ScaleParams, _ctx: &CreateCtx| {
        let to = Unit::parse(&p.to)
            .filter(|u| matches!(u.kind, Kind::Rate | Kind::Angle))
            .ok_or_else(|| {
                vec![ParamError::new(
                    "to",
                    format!(
                        "`{}` is not a rate or angle unit (rates: {}; angles: {})",
                        p.to,
                        Unit::names_of(Kind::Rate).join(", "),
                        Unit::names_of(Kind::Angle).join(", ")
                    ),
                )]
            })?;
        if p.accumulate && to.kind != Kind::Angle {
            return Err(vec![ParamError::new(
                "accumulate",
                "`accumulate = true` needs an angle unit in `to`",
            )]);
        }
        if let Some(PerColumn::Each(v)) = &p.pulse_weight_arcsec
            && v.len() != p.columns.len()
        {
            return Err(vec![ParamError::new(
                "pulse_weight_arcsec",
                format!("{} pulse weights for {} columns", v.len(), p.columns.len()),
            )]);
        }
        Ok(Box::new(Scale { params: p, to }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct Scale {
    params: ScaleParams,
    to: Unit,
}

impl Scale {
    /// The planned output schema, for a run (planning succeeded on this input before).
    fn output_schema(&self, input: &SchemaRef) -> Result<SchemaRef, StageError> {
        Ok(self
            .plan(std::slice::from_ref(input))
            .map_err(|e| StageError::Internal(e.to_string()))?
            .outputs
            .remove(0))
    }

    /// Per column: the factor from stored values to the target unit, and the pulse weight
    /// (arcsec) of a column converted from pulses.
    fn factors(&self, schema: &SchemaRef) -> Result<Vec<(f64, Option<f64>)>, PlanError> {
        let fields = numeric_columns(schema, &self.params.columns, "columns")?;
        let n = fields.len();
        let mut errors = Vec::new();
        let mut out = Vec::with_capacity(n);
        for (i, f) in fields.iter().enumerate() {
            let param = format!("columns[{i}]");
            let mut quantum = None;
            let unit = match unit_in(f, &[Kind::Pulse, Kind::Rate, Kind::Angle], &param) {
                Ok(u) => u,
                Err(e) => {
                    errors.push(e);
                    continue;
                }
            };
            let k = match unit.kind {
                Kind::Pulse => {
                    let weights = self.params.pulse_weight_arcsec.clone().or_else(|| {
                        schema
                            .metadata()
                            .get(PULSE_WEIGHT_KEY)
                            .and_then(|t| PerColumn::parse_text(t))
                    });
                    let assumed = schema
                        .metadata()
                        .contains_key(crate::io::read::ASSUMED_SCHEMA_KEY);
                    let weights = match (weights, assumed) {
                        (Some(w), _) => Some(w),
                        // Validating without the file: its pulse weight is unknown, not missing.
                        (None, true) => Some(PerColumn::One(1.0)),
                        (None, false) => None,
                    };
                    let Some(weights) = weights else {
                        errors.push(
                            PlanError::invalid(format!(
                                "column `{}` is in pulses but no pulse weight is known: set `pulse_weight_arcsec` or give the file metadata `{PULSE_WEIGHT_KEY}`",
                                f.name()
                            ))
                            .at_param(Some(&param)),
                        );
                        continue;
                    };
                    let w = match weights.resolve(n) {
                        Ok(w) => w[i],
                        Err(m) => {
                            errors.push(
                                PlanError::invalid(format!("pulse weights: {m}"))
                                    .at_param(Some("pulse_weight_arcsec")),
                            );
                            continue;
                        }
                    };
                    if !(w.is_finite() && w > 0.0) {
                        errors.push(
                            PlanError::invalid(format!("pulse weight {w} arcsec must be positive"))
                                .at_param(Some("pulse_weight_arcsec")),
                        );
                        continue;
                    }
                    quantum = Some(w);
                    let to_angle = factor(
                        "arcsec",
                        if self.to.kind == Kind::Angle {
                            self.to.name
                        } else {
                            "arcsec"
                        },
                    )
                    .expect("angle units");
                    if self.to.kind == Kind::Angle {
                        w * to_angle
                    } else {
                        let Some(fs) = sample_rate(schema) else {
                            errors.push(
                                PlanError::invalid(
                                    "pulses to a rate need the sample rate (schema metadata `sample_rate_hz`)",
                                )
                                .at_param(Some(&param)),
                            );
                            continue;
                        };
                        w * fs * factor("arcsec/s", self.to.name).expect("rate units")
                    }
                }
                _ if unit.kind == self.to.kind => {
                    factor(unit.name, self.to.name).expect("same kind")
                }
                _ => {
                    errors.push(
                        PlanError::WrongUnit {
                            column: f.name().clone(),
                            found: unit.name.into(),
                            expected: format!(
                                "{} or pulse (to convert to `{}`)",
                                self.to.kind, self.to.name
                            ),
                        }
                        .at_param(Some(&param)),
                    );
                    continue;
                }
            };
            out.push((k, quantum));
        }
        PlanError::collect(errors)?;
        Ok(out)
    }
}

impl Stage for Scale {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let schema = &inputs[0];
        let factors = self.factors(schema)?;
        let fields: Vec<Field> = schema
            .fields()
            .iter()
            .map(|f| {
                if self.params.columns.contains(f.name()) {
                    with_unit(
                        &f.as_ref().clone().with_data_type(DataType::Float64),
                        self.to.name,
                    )
                } else {
                    f.as_ref().clone()
                }
            })
            .collect();
        // Each converted counter's quantum rides along for `allan_fit`'s known quantisation.
        let mut md = schema.metadata().clone();
        for (c, (_, w)) in self.params.columns.iter().zip(&factors) {
            if let Some(w) = w {
                md.insert(format!("{QUANTUM_KEY_PREFIX}{c}"), format!("{w}"));
            }
        }
        let out = Arc::new(Schema::new_with_metadata(fields, md));
        let mut plan = StagePlan::new(vec![out]).needs(vec![Needs::Columns {
            columns: self.params.columns.clone(),
            passthrough: true,
        }]);
        if self.params.accumulate {
            plan = plan.whole_series();
        }
        Ok(plan)
    }

    /// Counts (`Int64`) or `Float64` values are scaled in their own buffer when this stage is
    /// the last to read them and no one else holds it (`f64` is as wide as `i64`): no fresh
    /// columns beside the recording's.
    fn run_owned(&self, inputs: Vec<Table>, ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        if self.params.accumulate {
            return self.run(&inputs, ctx);
        }
        let input = inputs
            .into_iter()
            .next()
            .ok_or_else(|| StageError::Internal("scale has one input".into()))?;
        let factors = self
            .factors(input.schema())
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let out_schema = self.output_schema(input.schema())?;
        let mut parts = input.into_column_chunks();
        for (c, &(k, _)) in self.params.columns.iter().zip(&factors) {
            const STRETCH: usize = 1 << 16;
            let chunks = match parts.take(c)? {
                Ok(mut v) if matches!(v.data_type(), DataType::Int64 | DataType::Float64) => {
                    if v.data_type() == &DataType::Int64 {
                        v.values_mut::<i64>().par_chunks_mut(STRETCH).for_each(|s| {
                            for x in s {
                                // The f64 bits of the scaled count, over the count.
                                *x = (*x as f64 * k).to_bits().cast_signed();
                            }
                        });
                    } else {
                        v.values_mut::<f64>()
                            .par_chunks_mut(STRETCH)
                            .for_each(|s| s.iter_mut().for_each(|x| *x *= k));
                    }
                    parts.put_f64(c, v)?;
                    continue;
                }
                Ok(v) => vec![v.into_array()],
                Err(chunks) => chunks,
            };
            let converted: Vec<ArrayRef> = chunks
                .par_iter()
                .map(|chunk| convert(chunk, k, None))
                .collect::<Result<_, _>>()?;
            if converted.len() == 1 {
                parts.put(c, &converted[0])?;
            } else {
                parts.put_chunks(c, converted)?;
            }
        }
        Ok(vec![parts.into_table(out_schema)?])
    }

    fn run(&self, inputs: &[Table], _ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = &inputs[0];
        let schema = input.schema();
        let factors = self
            .factors(schema)
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let out_schema = self.output_schema(schema)?;
        let idx: Vec<usize> = self
            .params
            .columns
            .iter()
            .map(|c| schema.index_of(c))
            .collect::<Result<_, _>>()?;

        // Offsets of accumulated angles at the start of each batch, per column, computed
        // exactly (integer pulses summed as i128) so the phase of a 5 h record keeps every pulse.
        let starts: Vec<Vec<f64>> = if self.params.accumulate {
            idx.iter()
                .map(|&c| batch_start_sums(input.batches(), c))
                .collect::<Result<_, _>>()?
        } else {
            Vec::new()
        };

        let batches: Vec<RecordBatch> = input
            .batches()
            .par_iter()
            .enumerate()
            .map(|(b, batch)| {
                let mut cols = batch.columns().to_vec();
                for (j, &c) in idx.iter().enumerate() {
                    let start = if self.params.accumulate {
                        Some(starts[j][b])
                    } else {
                        None
                    };
                    cols[c] = convert(batch.column(c), factors[j].0, start)?;
                }
                Ok(RecordBatch::try_new(out_schema.clone(), cols)?)
            })
            .collect::<Result<_, StageError>>()?;
        Ok(vec![Table::new(out_schema, batches)?])
    }
}

/// Sum of a column over all batches before each batch (exact for integer columns).
fn batch_start_sums(batches: &[RecordBatch], c: usize) -> Result<Vec<f64>, StageError> {
    let mut out = Vec::with_capacity(batches.len());
    let mut int_acc: i128 = 0;
    let mut float_acc = Neumaier::default();
    for b in batches {
        let col = b.column(c);
        if let Some(a) = col.as_any().downcast_ref::<arrow::array::Int64Array>() {
            out.push(int_acc as f64);
            int_acc += a.values().iter().map(|&v| i128::from(v)).sum::<i128>();
        } else {
            out.push(float_acc.value());
            let f = cast(col, &DataType::Float64)?;
            let f = f
                .as_any()
                .downcast_ref::<Float64Array>()
                .expect("cast to f64");
            for &v in f.values() {
                float_acc.add(v);
            }
        }
    }
    Ok(out)
}

/// Compensated (Neumaier) running sum.
#[derive(Debug, Default, Clone, Copy)]
struct Neumaier {
    sum: f64,
    comp: f64,
}

impl Neumaier {
    fn add(&mut self, x: f64) {
        let t = self.sum + x;
        if self.sum.abs() >= x.abs() {
            self.comp += (self.sum - t) + x;
        } else {
            self.comp += (x - t) + self.sum;
        }
        self.sum = t;
    }

    fn value(self) -> f64 {
        self.sum + self.comp
    }
}

fn convert(col: &ArrayRef, k: f64, accumulate_from: Option<f64>) -> Result<ArrayRef, StageError> {
    if col.null_count() > 0 {
        return Err(StageError::data("null values cannot be scaled"));
    }
    let values: Vec<f64> = if let Some(a) = col.as_any().downcast_ref::<arrow::array::Int64Array>()
    {
        match accumulate_from {
            None => a.values().iter().map(|&v| v as f64 * k).collect(),
            Some(start) => {
                let mut acc = start as i128;
                a.values()
                    .iter()
                    .map(|&v| {
                        acc += i128::from(v);
                        acc as f64 * k
                    })
                    .collect()
            }
        }
    } else {
        let f = cast(col, &DataType::Float64)?;
        let f = f
            .as_any()
            .downcast_ref::<Float64Array>()
            .expect("cast to f64");
        match accumulate_from {
            None => f.values().iter().map(|&v| v * k).collect(),
            Some(start) => {
                let mut acc = Neumaier {
                    sum: start,
                    comp: 0.0,
                };
                f.values()
                    .iter()
                    .map(|&v| {
                        acc.add(v);
                        acc.value() * k
                    })
                    .collect()
            }
        }
    };
    Ok(Arc::new(Float64Array::from(values)))
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use arrow::array::{AsArray, Int64Array};
    use arrow::datatypes::Schema;
    use sagnac_engine::StageFactory;
    use sagnac_engine::schema::{SAMPLE_RATE_KEY, field, unit_of};
    use sagnac_engine::stage::CtxSinks;

    use super::*;
    use crate::signal::test_stage::f64_bits;

    fn input(pulses: &[i64], weight: &str) -> Table {
        let schema = Arc::new(Schema::new_with_metadata(
            vec![
                field("time", DataType::Float64, Some("s")),
                field("g", DataType::Int64, Some("pulse")),
            ],
            HashMap::from([
                (SAMPLE_RATE_KEY.to_owned(), "200".to_owned()),
                (PULSE_WEIGHT_KEY.to_owned(), weight.to_owned()),
            ]),
        ));
        let t: Vec<f64> = (1..=pulses.len()).map(|i| i as f64 / 200.0).collect();
        let cols: Vec<ArrayRef> = vec![
            sagnac_engine::table::f64_array(t),
            Arc::new(Int64Array::from(pulses.to_vec())),
        ];
        Table::from_columns(schema, &cols, 3).unwrap()
    }

    fn scale(params: &str, t: &Table) -> Result<Table, String> {
        scale_with(params, t.clone(), false)
    }

    /// `scale` through `run_owned` (the table moved in, as for its last reader) or `run`.
    fn scale_with(params: &str, t: Table, owned: bool) -> Result<Table, String> {
        let p = sagnac_engine::StageParams::from_table(params.parse().unwrap());
        let stage = factory()
            .create(&p, &CreateCtx::default())
            .map_err(|e| e[0].message.clone())?;
        stage
            .plan(&[t.schema().clone()])
            .map_err(|e| e.to_string())?;
        let sinks = CtxSinks::default();
        let ctx = ExecCtx::new("s", 1024, vec![None], &[], &sinks);
        let out = if owned {
            stage.run_owned(vec![t], &ctx)
        } else {
            stage.run(std::slice::from_ref(&t), &ctx)
        };
        Ok(out.map_err(|e| e.to_string())?.remove(0))
    }

    #[test]
    fn the_last_reader_scales_counts_and_rates_in_their_own_buffers_with_the_same_bits() {
        let pulses: Vec<i64> = (0..40).map(|i| (i * 37) % 11 - 5).collect();
        let params = "columns = [\"g\"]\nto = \"deg/h\"";
        let bits = |t: &Table| f64_bits(t, "g");
        // The counts are in one buffer, as `read` leaves them.
        let whole = |pulses: &[i64]| {
            let t = input(pulses, "1.5");
            let g = t.column("g").unwrap();
            let schema = t.schema().clone();
            let time = t.column("time").unwrap();
            drop(t);
            Table::from_columns(schema, &[time, g], 3).unwrap()
        };
        let copied = scale(params, &whole(&pulses)).unwrap();
        let t = whole(&pulses);
        let counts = t.batches()[0].column(1).to_data().buffers()[0].as_ptr();
        let owned = scale_with(params, t, true).unwrap();
        let rates = owned.batches()[0].column(1).to_data().buffers()[0].as_ptr();
        assert!(std::ptr::eq(rates, counts), "scaled in place");
        assert_eq!(bits(&owned), bits(&copied));
        assert_eq!(owned.schema(), copied.schema());
        // Rates scaled again (deg/h to deg/s), in place too.
        let again = "columns = [\"g\"]\nto = \"deg/s\"";
        let want = bits(&scale(again, &owned).unwrap());
        let ptr = owned.batches()[0].column(1).to_data().buffers()[0].as_ptr();
        let twice = scale_with(again, owned, true).unwrap();
        assert!(std::ptr::eq(
            twice.batches()[0].column(1).to_data().buffers()[0].as_ptr(),
            ptr
        ));
        assert_eq!(bits(&twice), want);
        // Counts someone else holds are copied, and left as they were.
        let t = whole(&pulses);
        let held = t.clone();
        let owned = scale_with(params, t, true).unwrap();
        assert_eq!(bits(&owned), bits(&copied));
        assert_eq!(
            held.column("g")
                .unwrap()
                .as_primitive::<arrow::datatypes::Int64Type>()
                .values()
                .as_ref(),
            pulses.as_slice()
        );
        // Counts in chunks of their own are converted chunk by chunk.
        let owned = scale_with(params, input(&pulses, "1.5"), true).unwrap();
        assert_eq!(bits(&owned), bits(&copied));
    }

    #[test]
    fn pulses_become_rates_value_by_value() {
        let pulses = [3, -1, 0, 7, 2, 5, 1];
        let t = input(&pulses, "1.5");
        let out = scale("columns = [\"g\"]\nto = \"deg/h\"", &t).unwrap();
        let got = out.f64_values("g").unwrap();
        // Slow oracle: n pulses * 1.5 arcsec over 5 ms, in deg/h (1 arcsec/s = 1 deg/h).
        for (g, &n) in got.iter().zip(&pulses) {
            let expect = n as f64 * 1.5 / 0.005;
            assert!(
                (g - expect).abs() <= 1e-12 * expect.abs().max(1.0),
                "{g} vs {expect}"
            );
        }
        assert_eq!(
            unit_of(out.schema().field_with_name("g").unwrap()),
            Some("deg/h")
        );
        // The counter's quantum rides along for `allan_fit`'s known quantisation.
        assert_eq!(
            out.schema()
                .metadata()
                .get(&format!("{QUANTUM_KEY_PREFIX}g"))
                .map(String::as_str),
            Some("1.5")
        );
        // The time column passes through without a copy.
        let a = t.batches()[0].column(0).to_data();
        let b = out.batches()[0].column(0).to_data();
        assert_eq!(a.buffers()[0].as_ptr(), b.buffers()[0].as_ptr());
    }

    #[test]
    fn accumulated_angle_is_exact_across_batches() {
        let pulses: Vec<i64> = (0..10).map(|i| i * 3 - 7).collect();
        let t = input(&pulses, "2");
        let out = scale("columns = [\"g\"]\nto = \"arcsec\"\naccumulate = true", &t).unwrap();
        let got = out.f64_values("g").unwrap();
        let mut acc = 0i64;
        for (g, n) in got.iter().zip(&pulses) {
            acc += n;
            assert_eq!(*g, acc as f64 * 2.0);
        }
    }

    #[test]
    fn nonsense_conversions_are_refused() {
        let t = input(&[1, 2], "1");
        let e = scale("columns = [\"time\"]\nto = \"deg/h\"", &t).unwrap_err();
        assert!(e.contains("unit `s`"), "{e}");
        let e = scale("columns = [\"g\"]\nto = \"degC\"", &t).unwrap_err();
        assert!(e.contains("not a rate or angle unit"), "{e}");
        let e = scale(
            "columns = [\"g\"]\nto = \"deg/h\"\npulse_weight_arcsec = [1.0, 2.0]",
            &t,
        )
        .unwrap_err();
        assert!(e.contains("2 pulse weights for 1 columns"), "{e}");
    }
}
