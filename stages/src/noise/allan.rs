//! `allan`: overlapping Allan deviation of rate columns or of angle (phase) columns, with
//! chi-square confidence bounds from the equivalent degrees of freedom.

use std::collections::HashMap;
use std::sync::Arc;

use arrow::array::{ArrayRef, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use rayon::prelude::*;
use sagnac_engine::schema::{field, sample_rate};
use sagnac_engine::table::f64_array;
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use crate::columns::{numeric_columns, unit_in};
use crate::kernels::allan::{
    TauGrid, averaging_factors, confidence_interval, edf_greenhall, oadev_runs_at, phase_from_rate,
};
use crate::kernels::scan::finite_runs;
use crate::noise::allan_fit::QUANTUM_KEY_PREFIX;
use crate::units::{Kind, Unit};

/// One output row: channel, point, lower and upper bound.
type Row = (String, crate::kernels::allan::AllanPoint, f64, f64);

/// How the taus are chosen.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum TausParam {
    Named(String),
    PerDecade { per_decade: u32 },
    List(Vec<f64>),
}

impl TausParam {
    fn grid(&self) -> Result<TauGrid, String> {
        Ok(match self {
            Self::Named(s) => match s.as_str() {
                "octave" => TauGrid::Octave,
                "decade" => TauGrid::Decade,
                "all" => TauGrid::All,
                other => {
                    return Err(format!(
                        "unknown tau grid `{other}`; use \"octave\", \"decade\", \"all\", {{ per_decade = N }} or a list of taus in seconds"
                    ));
                }
            },
            Self::PerDecade { per_decade } if *per_decade > 0 => TauGrid::PerDecade(*per_decade),
            Self::PerDecade { .. } => return Err("`per_decade` must be at least 1".into()),
            Self::List(v) if v.is_empty() => return Err("the list of taus is empty".into()),
            Self::List(v) => TauGrid::Explicit(v.clone()),
        })
    }
}

/// Whether columns are rates (frequency data) or angles (phase data).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum DataKind {
    /// From the columns' units.
    #[default]
    Auto,
    Rate,
    Angle,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AllanParams {
    pub columns: Vec<String>,
    #[serde(default = "default_taus")]
    pub taus: TausParam,
    #[serde(default)]
    pub data: DataKind,
    #[serde(default)]
    pub alpha: i32,
    #[serde(default = "default_ci")]
    pub ci: f64,
    #[serde(default)]
    pub base_s: Option<f64>,
}

fn default_taus() -> TausParam {
    TausParam::Named("octave".into())
}

fn default_ci() -> f64 {
    0.683
}

pub fn factory() -> TypedFactory<AllanParams> {
    let doc = StageDoc {
        kind: "allan".into(),
        summary: "Overlapping Allan deviation per column, with chi-square confidence bounds.".into(),
        params: vec![
            ParamDoc::required("columns", "[string]", "rate columns (deg/h, deg/s, ...) or angle columns (phase data)"),
            ParamDoc::optional(
                "taus",
                "\"octave\" | \"decade\" | \"all\" | { per_decade = N } | [float]",
                "\"octave\"",
                "averaging times; a list gives taus in seconds, each a whole multiple of the sample time",
            )
            .unit("s"),
            ParamDoc::optional("data", "\"auto\" | \"rate\" | \"angle\"", "\"auto\"", "rate or phase (angle) data; auto decides by the unit"),
            ParamDoc::optional(
                "alpha",
                "integer",
                "0",
                "power-law noise exponent for the EDF (0 white FM, -1 flicker FM, -2 random walk FM, 1 flicker PM, 2 white PM)",
            ),
            ParamDoc::optional("ci", "float", "0.683", "confidence level of adev_lo..adev_hi"),
            ParamDoc::optional(
                "base_s",
                "float",
                "the sample time",
                "unit of the octave/decade/per_decade grids: on full-rate data, `base_s = 1.0` gives the taus of 1-s averages while every start offset contributes (methods.md 12.2: removes the fixed-angle alignment of 1-s blocks at constant rate); a whole number of samples",
            )
            .unit("s"),
        ],
        inputs: vec![PortDoc::new("in", "a regularly sampled table")],
        optional_inputs: 0,
        outputs: vec![PortDoc::new(
            "main",
            "`channel, tau, m, n, adev, adev_lo, adev_hi`: tau in s, m the averaging factor, n the number of terms; deviations in the input's rate unit",
        )],
        example: "[stages.adev]\ntype = \"allan\"\ninputs = [\"avg\"]\nparams = { columns = [\"gyro_x\", \"gyro_y\", \"gyro_z\"], taus = \"octave\" }\n".into(),
    };
    TypedFactory::new(doc, |p: AllanParams, _ctx: &CreateCtx| {
        let grid = p
            .taus
            .grid()
            .map_err(|m| vec![ParamError::new("taus", m)])?;
        if !(p.ci > 0.0 && p.ci < 1.0) {
            return Err(vec![ParamError::new(
                "ci",
                "must lie strictly between 0 and 1",
            )]);
        }
        if let Some(b) = p.base_s
            && !(b.is_finite() && b > 0.0)
        {
            return Err(vec![ParamError::new(
                "base_s",
                "must be a positive number of seconds",
            )]);
        }
        if p.base_s.is_some() && matches!(grid, TauGrid::All | TauGrid::Explicit(_)) {
            return Err(vec![ParamError::new(
                "base_s",
                "applies to the octave, decade and per_decade grids; a list of taus is already in seconds",
            )]);
        }
        if !(-4..=2).contains(&p.alpha) {
            return Err(vec![ParamError::new(
                "alpha",
                "must be an integer from -4 to 2",
            )]);
        }
        Ok(Box::new(Allan { params: p, grid }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct Allan {
    params: AllanParams,
    grid: TauGrid,
}

/// The output schema of `allan` for a deviation unit (shared with stages that read it).
pub fn allan_schema(unit: Option<&str>) -> SchemaRef {
    allan_schema_with(unit, HashMap::new())
}

/// [`allan_schema`] with schema metadata (the channels' quanta, for `allan_fit`).
pub fn allan_schema_with<S: std::hash::BuildHasher>(
    unit: Option<&str>,
    metadata: HashMap<String, String, S>,
) -> SchemaRef {
    let metadata: HashMap<String, String> = metadata.into_iter().collect();
    Arc::new(Schema::new_with_metadata(
        vec![
            Field::new("channel", DataType::Utf8, false),
            field("tau", DataType::Float64, Some("s")),
            Field::new("m", DataType::UInt64, false),
            Field::new("n", DataType::UInt64, false),
            field("adev", DataType::Float64, unit),
            field("adev_lo", DataType::Float64, unit),
            field("adev_hi", DataType::Float64, unit),
        ],
        metadata,
    ))
}

impl Allan {
    /// The deviation unit and whether the data are phase.
    fn resolve(&self, schema: &Schema) -> Result<(Option<String>, bool, f64), PlanError> {
        let fields = numeric_columns(schema, &self.params.columns, "columns")?;
        let mut errors = Vec::new();
        let fs = sample_rate(schema);
        if fs.is_none() {
            errors.push(PlanError::invalid(
                "the input has no sample rate (schema metadata `sample_rate_hz`)",
            ));
        }
        let mut units: Vec<Option<Unit>> = Vec::new();
        for (i, f) in fields.iter().enumerate() {
            let param = format!("columns[{i}]");
            let kinds: &[Kind] = match self.params.data {
                DataKind::Auto => &[Kind::Rate, Kind::Angle],
                DataKind::Rate => &[Kind::Rate],
                DataKind::Angle => &[Kind::Angle, Kind::Pulse],
            };
            let has_unit = sagnac_engine::schema::unit_of(f).is_some();
            if !has_unit && self.params.data != DataKind::Auto {
                units.push(None);
                continue;
            }
            match unit_in(f, kinds, &param) {
                Ok(u) => units.push(Some(u)),
                Err(e) => errors.push(e),
            }
        }
        PlanError::collect(errors)?;
        let first = units[0];
        if units.iter().any(|u| *u != first) {
            return Err(PlanError::invalid(
                "all columns of one `allan` stage must have the same unit",
            )
            .at_param(Some("columns")));
        }
        let phase = match (self.params.data, first) {
            (DataKind::Rate, _) => false,
            (DataKind::Angle, _) => true,
            (DataKind::Auto, Some(u)) => u.kind != Kind::Rate,
            (DataKind::Auto, None) => unreachable!("auto requires units"),
        };
        let out_unit = match first {
            None => None,
            Some(u) if !phase => Some(u.name.to_owned()),
            Some(u) => Some(
                u.per_second()
                    .map_or_else(|| format!("{}/s", u.name), |r| r.name.to_owned()),
            ),
        };
        Ok((out_unit, phase, 1.0 / fs.expect("checked")))
    }
}

impl Allan {
    /// The output schema, carrying the analysed channels' quanta from the input's metadata.
    fn output_schema(&self, input: &Schema, unit: Option<&str>) -> SchemaRef {
        let metadata: HashMap<String, String> = self
            .params
            .columns
            .iter()
            .filter_map(|c| {
                let key = format!("{QUANTUM_KEY_PREFIX}{c}");
                input.metadata().get(&key).map(|v| (key, v.clone()))
            })
            .collect();
        allan_schema_with(unit, metadata)
    }

    /// Averaging factors of the grid, in samples of `tau0`; with `base_s`, the grid is laid
    /// out in units of `base_s` and scaled back to samples.
    fn factors(&self, n_phase: usize, tau0: f64) -> Result<Vec<usize>, String> {
        let Some(base) = self.params.base_s else {
            return averaging_factors(&self.grid, n_phase, tau0).map_err(|e| e.to_string());
        };
        let k = (base / tau0).round();
        if k < 1.0 || (base / tau0 - k).abs() > 1e-6 * k {
            return Err(format!(
                "base_s = {base} s is not a whole number of {tau0} s samples"
            ));
        }
        let k = k as usize;
        let n_base = n_phase.saturating_sub(1) / k + 1;
        let ms = averaging_factors(&self.grid, n_base, base).map_err(|e| e.to_string())?;
        Ok(ms.into_iter().map(|m| m * k).collect())
    }
}

impl Stage for Allan {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let (unit, _, _) = self.resolve(&inputs[0])?;
        Ok(
            StagePlan::new(vec![self.output_schema(&inputs[0], unit.as_deref())])
                .needs(vec![Needs::Columns {
                    columns: self.params.columns.clone(),
                    passthrough: false,
                }])
                .whole_series(),
        )
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = &inputs[0];
        let (unit, phase_data, tau0) = self
            .resolve(input.schema())
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let per_channel: Vec<Result<Vec<Row>, StageError>> = self
            .params
            .columns
            .par_iter()
            .map(|c| {
                let values = input.f64_column(c)?;
                if let Some(row) = values.iter().position(|v| v.is_infinite()) {
                    return Err(StageError::data(format!(
                        "column `{c}` has an infinite value at row {row}"
                    )));
                }
                // NaN marks a missing value (`average` writes it for a block a gap emptied):
                // each run between them is a series of its own, and a second difference is
                // used only inside one run (the gap-robust estimator).
                let runs = finite_runs(&values);
                if runs.is_empty() {
                    return Err(StageError::data(format!(
                        "column `{c}` has no value (every row is NaN, missing)"
                    )));
                }
                let missing = values.len() - runs.iter().map(ExactSizeIterator::len).sum::<usize>();
                let phases: Vec<Vec<f64>> = runs
                    .iter()
                    .map(|r| {
                        let v = &values[r.clone()];
                        if phase_data {
                            v.iter().map(|x| x - v[0]).collect()
                        } else {
                            let mut p = Vec::with_capacity(v.len() + 1);
                            phase_from_rate(v, tau0, &mut p);
                            p
                        }
                    })
                    .collect();
                let longest = phases.iter().map(Vec::len).max().unwrap_or(0);
                if missing > 0 {
                    ctx.warn(format!(
                        "column `{c}`: {missing} of {} rows are missing (NaN), leaving {} runs of at most {longest} points; only the differences inside one run are used, and the taus reach to what the longest run allows",
                        values.len(),
                        runs.len()
                    ));
                }
                let ms = self
                    .factors(longest, tau0)
                    .map_err(|e| StageError::data(format!("column `{c}`: {e}")))?;
                let slices: Vec<&[f64]> = phases.iter().map(Vec::as_slice).collect();
                let points = oadev_runs_at(&slices, &ms, tau0);
                Ok(points
                    .into_iter()
                    .map(|p| {
                        // Runs are independent stretches of data: their degrees of
                        // freedom add.
                        let edf: f64 = phases
                            .iter()
                            .filter(|x| x.len() > 2 * p.m)
                            .map(|x| edf_greenhall(self.params.alpha, 2, p.m, x.len(), true, false))
                            .sum();
                        let (lo, hi) = confidence_interval(p.adev, edf, self.params.ci);
                        (c.clone(), p, lo, hi)
                    })
                    .collect())
            })
            .collect();
        let mut rows = Vec::new();
        for r in per_channel {
            rows.extend(r?);
        }
        let columns: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(
                rows.iter().map(|r| r.0.as_str()),
            )),
            f64_array(rows.iter().map(|r| r.1.tau).collect()),
            Arc::new(UInt64Array::from_iter_values(
                rows.iter().map(|r| r.1.m as u64),
            )),
            Arc::new(UInt64Array::from_iter_values(
                rows.iter().map(|r| r.1.n_terms as u64),
            )),
            f64_array(rows.iter().map(|r| r.1.adev).collect()),
            f64_array(rows.iter().map(|r| r.2).collect()),
            f64_array(rows.iter().map(|r| r.3).collect()),
        ];
        Ok(vec![Table::from_columns(
            self.output_schema(input.schema(), unit.as_deref()),
            &columns,
            ctx.batch_rows,
        )?])
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;
    use std::path::PathBuf;

    use arrow::array::AsArray;
    use arrow::datatypes::{Float64Type, UInt64Type};
    use sagnac_engine::StageFactory;
    use sagnac_engine::schema::SAMPLE_RATE_KEY;
    use sagnac_engine::stage::CtxSinks;

    use super::*;
    use crate::kernels::allan::oadev_at;

    fn conformance() -> Option<PathBuf> {
        let dir = PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../shared/conformance/allantools"
        ));
        if dir.is_dir() {
            Some(dir)
        } else {
            eprintln!(
                "SKIP: {} is absent; the Stable32 conformance check of the `allan` stage did not run",
                dir.display()
            );
            None
        }
    }

    /// Stable32's overlapping Allan deviations of PHASE.DAT (the NBS14 1000-point set as phase
    /// data), with their 68.3 % bounds, reproduced by the stage itself.
    #[test]
    fn stage_reproduces_stable32_on_phase_dat() {
        let Some(dir) = conformance() else { return };
        let phase: Vec<f64> = std::fs::read_to_string(dir.join("phasedat/PHASE.DAT"))
            .unwrap()
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty() && !l.starts_with('#'))
            .map(|l| l.parse().unwrap())
            .collect();
        let schema = Arc::new(Schema::new_with_metadata(
            vec![Field::new("x", DataType::Float64, false)],
            HashMap::from([(SAMPLE_RATE_KEY.to_owned(), "1".to_owned())]),
        ));
        let table = Table::from_columns(schema.clone(), &[f64_array(phase)], 300).unwrap();
        let params = sagnac_engine::StageParams::from_table(
            "columns = [\"x\"]\ndata = \"angle\"\ntaus = \"octave\""
                .parse()
                .unwrap(),
        );
        let stage = factory().create(&params, &CreateCtx::default()).unwrap();
        stage.plan(&[schema]).unwrap();
        let sinks = CtxSinks::default();
        let ctx = ExecCtx::new("adev", 1024, vec![None], &[], &sinks);
        let out = stage
            .run(&[table], &ctx)
            .unwrap()
            .remove(0)
            .to_batch()
            .unwrap();
        let m = out
            .column_by_name("m")
            .unwrap()
            .as_primitive::<UInt64Type>();
        let n = out
            .column_by_name("n")
            .unwrap()
            .as_primitive::<UInt64Type>();
        let col = |c: &str| {
            out.column_by_name(c)
                .unwrap()
                .as_primitive::<Float64Type>()
                .clone()
        };
        let (adev, lo, hi) = (col("adev"), col("adev_lo"), col("adev_hi"));
        let reference =
            std::fs::read_to_string(dir.join("phasedat/phase_dat_oadev_octave.txt")).unwrap();
        let mut checked = 0;
        for line in reference
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty() && !l.starts_with('#'))
        {
            let f: Vec<f64> = line
                .split_whitespace()
                .map(|t| t.parse().unwrap())
                .collect();
            let row = (0..out.num_rows())
                .find(|&r| m.value(r) as f64 == f[0])
                .expect("AF in output");
            assert_eq!(n.value(row) as f64, f[2], "terms at AF {}", f[0]);
            for (got, want, tol) in [
                (adev.value(row), f[5], 1e-4),
                (lo.value(row), f[4], 1e-3),
                (hi.value(row), f[6], 1e-3),
            ] {
                assert!(
                    (got / want - 1.0).abs() < tol,
                    "AF {}: {got} vs Stable32 {want}",
                    f[0]
                );
            }
            checked += 1;
        }
        assert_eq!(checked, 8);
    }

    /// `base_s` lays the octave grid out in seconds of 1-s blocks on full-rate data: the taus
    /// are those of the 1-s averages, and on white noise both estimate the same variance
    /// (the full-rate one with more start offsets, so a little more EDF).
    #[test]
    fn a_non_finite_value_is_named_with_its_column_and_row() {
        let schema = Arc::new(Schema::new_with_metadata(
            vec![
                field("g", DataType::Float64, Some("deg/h")),
                field("h", DataType::Float64, Some("deg/h")),
            ],
            HashMap::from([(SAMPLE_RATE_KEY.to_owned(), "1".to_owned())]),
        ));
        let good: Vec<f64> = (0..5000).map(|k| (f64::from(k) * 0.7).sin()).collect();
        let mut bad = good.clone();
        bad[4321] = f64::INFINITY;
        bad[4400] = f64::NAN;
        let table =
            Table::from_columns(schema.clone(), &[f64_array(good), f64_array(bad)], 1000).unwrap();
        let params =
            sagnac_engine::StageParams::from_table("columns = [\"g\", \"h\"]".parse().unwrap());
        let stage = factory().create(&params, &CreateCtx::default()).unwrap();
        stage.plan(&[schema]).unwrap();
        let sinks = CtxSinks::default();
        let ctx = ExecCtx::new("adev", 1024, vec![None], &[], &sinks);
        let err = stage.run(&[table], &ctx).unwrap_err().to_string();
        assert!(
            err.contains("column `h` has an infinite value at row 4321"),
            "{err}"
        );
    }

    /// NaN rows are missing values: the deviation is the gap-robust one over the runs
    /// between them, the taus reach as far as the longest run allows, the degrees of freedom
    /// of the runs add up (so the interval is wider than with the rows present), and a warning
    /// says how much is missing.
    #[test]
    fn nan_rows_are_missing_and_the_runs_between_them_are_used() {
        let schema = Arc::new(Schema::new_with_metadata(
            vec![field("g", DataType::Float64, Some("deg/h"))],
            HashMap::from([(SAMPLE_RATE_KEY.to_owned(), "1".to_owned())]),
        ));
        let full: Vec<f64> = (0..6000)
            .map(|k| (f64::from(k) * 0.7).sin() + (f64::from(k) * 0.013).cos())
            .collect();
        let mut holed = full.clone();
        for v in &mut holed[1500..2500] {
            *v = f64::NAN;
        }
        let run = |values: Vec<f64>| {
            let table = Table::from_columns(schema.clone(), &[f64_array(values)], 1000).unwrap();
            let params =
                sagnac_engine::StageParams::from_table("columns = [\"g\"]".parse().unwrap());
            let stage = factory().create(&params, &CreateCtx::default()).unwrap();
            stage.plan(std::slice::from_ref(&schema)).unwrap();
            let sinks = CtxSinks::default();
            let ctx = ExecCtx::new("adev", 1024, vec![None], &[], &sinks);
            let out = stage.run(&[table], &ctx).unwrap().remove(0);
            (out, sinks.warnings())
        };
        let (out, warnings) = run(holed.clone());
        assert_eq!(
            warnings,
            vec![
                "adev: column `g`: 1000 of 6000 rows are missing (NaN), leaving 2 runs of at most 3501 points; only the differences inside one run are used, and the taus reach to what the longest run allows"
            ]
        );
        let mut a = Vec::new();
        let mut b = Vec::new();
        phase_from_rate(&holed[..1500], 1.0, &mut a);
        phase_from_rate(&holed[2500..], 1.0, &mut b);
        let ms = averaging_factors(&TauGrid::Octave, b.len(), 1.0).unwrap();
        let want = oadev_runs_at(&[&a, &b], &ms, 1.0);
        let adev = out.f64_values("adev").unwrap();
        assert_eq!(adev.len(), want.len());
        for (k, w) in want.iter().enumerate() {
            assert_eq!(adev[k], w.adev, "m {}", w.m);
        }
        let (all, none) = run(full);
        assert!(none.is_empty(), "{none:?}");
        let width = |t: &Table, k: usize| {
            t.f64_values("adev_hi").unwrap()[k] / t.f64_values("adev_lo").unwrap()[k]
        };
        for (k, w) in want.iter().enumerate() {
            assert!(width(&out, k) > width(&all, k), "m {}", w.m);
        }
    }

    #[test]
    fn base_s_gives_the_one_second_taus_from_every_start_offset() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let n = 200 * 4000;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let rate: Vec<f64> = (0..n)
            .map(|_| {
                let v: f64 = StandardNormal.sample(&mut rng);
                v
            })
            .collect();
        let schema = Arc::new(Schema::new_with_metadata(
            vec![field("g", DataType::Float64, Some("deg/h"))],
            HashMap::from([(SAMPLE_RATE_KEY.to_owned(), "200".to_owned())]),
        ));
        let table =
            Table::from_columns(schema.clone(), &[f64_array(rate.clone())], 1 << 16).unwrap();
        let params = sagnac_engine::StageParams::from_table(
            "columns = [\"g\"]\ntaus = \"octave\"\nbase_s = 1.0"
                .parse()
                .unwrap(),
        );
        let stage = factory().create(&params, &CreateCtx::default()).unwrap();
        stage.plan(&[schema]).unwrap();
        let sinks = CtxSinks::default();
        let ctx = ExecCtx::new("adev", 1024, vec![None], &[], &sinks);
        let out = stage
            .run(&[table], &ctx)
            .unwrap()
            .remove(0)
            .to_batch()
            .unwrap();
        let tau = out
            .column_by_name("tau")
            .unwrap()
            .as_primitive::<Float64Type>()
            .clone();
        let adev = out
            .column_by_name("adev")
            .unwrap()
            .as_primitive::<Float64Type>()
            .clone();
        // The 1-s block means and their octave grid, computed with the kernels.
        let blocks: Vec<f64> = rate
            .chunks(200)
            .map(|c| c.iter().sum::<f64>() / 200.0)
            .collect();
        let mut phase = Vec::new();
        phase_from_rate(&blocks, 1.0, &mut phase);
        let ms = averaging_factors(&TauGrid::Octave, phase.len(), 1.0).unwrap();
        let reference = oadev_at(&phase, &ms, 1.0);
        assert_eq!(tau.len(), reference.len());
        for (i, r) in reference.iter().enumerate() {
            assert!(
                (tau.value(i) - r.tau).abs() < 1e-9,
                "tau {} vs {}",
                tau.value(i),
                r.tau
            );
            // Both estimate sigma^2 / (fs tau) for white rate noise; the block estimate has
            // relative variance ~ 1/(2 (N/m - 1)) in AVAR, so 4 sigma of it in ADEV is
            // 4 / sqrt(8 (N/m - 1)).
            let rel = 4.0 / (8.0 * (4000.0 / r.tau - 1.0)).sqrt();
            assert!(
                (adev.value(i) / r.adev - 1.0).abs() < rel,
                "tau {}: {} vs {}",
                r.tau,
                adev.value(i),
                r.adev
            );
        }
    }
}
