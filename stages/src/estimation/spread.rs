//! Stage `spread`: per chosen time T, the mean and standard deviation across sources of one
//! column sampled at T ([`crate::kernels::spread`]), from a table that gathers several
//! sources' rows (a `source` column; each source's rows in one block, in time order).
//!
//! The second output keeps every source's sampled value, so that a later fit can resample the
//! sources (a bootstrap) instead of trusting the spreads at different T to be independent:
//! they come from the same sources.

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sagnac_engine::schema::{NUMERIC, field, require_column, unit_of, with_fields};
use sagnac_engine::table::f64_array;
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use crate::kernels::spread::{around_circular_mean, median_spacing, nearest_row, spread};
use crate::units::{Kind, Unit, factor};

/// Column types a source name may have.
pub(crate) const SOURCE_TYPES: &[DataType] = &[DataType::Utf8, DataType::LargeUtf8];

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Origin {
    /// T counts from each source's first row.
    #[default]
    FirstRow,
    /// T is the time column's value.
    Zero,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpreadParams {
    pub column: String,
    #[serde(default = "default_source")]
    pub source: String,
    #[serde(default = "default_time")]
    pub time: String,
    pub at: Vec<f64>,
    #[serde(default = "default_at_unit")]
    pub at_unit: String,
    #[serde(default)]
    pub from: Origin,
    #[serde(default)]
    pub angle: bool,
    #[serde(default)]
    pub unit: Option<String>,
}

fn default_source() -> String {
    "source".into()
}
fn default_time() -> String {
    "time".into()
}
fn default_at_unit() -> String {
    "s".into()
}

pub fn factory() -> TypedFactory<SpreadParams> {
    let doc = StageDoc {
        kind: "spread".into(),
        summary: "Per chosen time T, the mean and sample standard deviation across sources of one column sampled at T (each source's row nearest T; a source whose rows do not come within its median row spacing of T is an error), plain or as angles around their circular mean; and every source's sampled value, for a bootstrap over the sources.".into(),
        params: vec![
            ParamDoc::required("column", "string", "numeric column whose spread is taken (e.g. `base_heading`)"),
            ParamDoc::optional("source", "string", "\"source\"", "Utf8 column naming each row's source; each source's rows form one block"),
            ParamDoc::optional("time", "string", "\"time\"", "time column (a time unit in its metadata; none is taken as s, with a warning)"),
            ParamDoc::required("at", "[float]", "the times T, > 0 and increasing, in `at_unit`"),
            ParamDoc::optional("at_unit", "\"s\" | \"min\" | \"h\"", "\"s\"", "unit of `at` and of the output's `T_<at_unit>` column"),
            ParamDoc::optional("from", "\"first_row\" | \"zero\"", "\"first_row\"", "first_row: T counts from each source's first row time; zero: T is the time column's value"),
            ParamDoc::optional("angle", "bool", "false", "values are angles in the column's unit: deviations are taken around the circular mean (wrapped to half a turn), the mean is reported in (-180, 180] deg"),
            ParamDoc::optional("unit", "string", "the column's unit", "unit of the value statistics (`deg`, `arcsec`, `rad`, ...: one of the column's kind)"),
        ],
        inputs: vec![PortDoc::new(
            "in",
            "rows of several sources: the `source` column, `time`, and `column`; each source's rows in one block, in time order",
        )],
        optional_inputs: 0,
        outputs: vec![
            PortDoc::new(
                "spread",
                "one row per T: `T_<at_unit>`, `mean_<unit>`, `std_<unit>` (sample std, n - 1), `std_se_<unit>` (its standard error under normality, std / sqrt(2 (n - 1))), `std_lo_<unit>`, `std_hi_<unit>` (std -+ std_se, for error bars), `sources` (UInt64); the input's schema metadata",
            ),
            PortDoc::new(
                "samples",
                "one row per source and T: `source`, `T_<at_unit>`, `value_<unit>` (for angles the value on one branch around the circular mean, so that the plain std of a T's values is the spread's std)",
            ),
        ],
        example: "[stages.heading_spread]\ntype = \"spread\"\ninputs = [\"aligned\"]\nparams = { column = \"base_heading\", at = [12.0, 16.0, 20.0, 24.0, 28.0, 32.0, 36.0, 40.0], at_unit = \"min\", angle = true, unit = \"arcsec\" }\n".into(),
    };
    TypedFactory::new(doc, |p: SpreadParams, _ctx: &CreateCtx| {
        let mut errors = Vec::new();
        if p.at.is_empty() {
            errors.push(ParamError::new("at", "give at least one time"));
        }
        for (i, t) in p.at.iter().enumerate() {
            if !(t.is_finite() && *t > 0.0) {
                errors.push(ParamError::new(format!("at[{i}]"), "must be > 0"));
            } else if i > 0 && *t <= p.at[i - 1] {
                errors.push(ParamError::new(
                    format!("at[{i}]"),
                    format!("must be larger than at[{}] = {}", i - 1, p.at[i - 1]),
                ));
            }
        }
        if !matches!(p.at_unit.as_str(), "s" | "min" | "h") {
            errors.push(ParamError::new(
                "at_unit",
                format!("use \"s\", \"min\" or \"h\", found \"{}\"", p.at_unit),
            ));
        }
        if let Some(u) = &p.unit
            && Unit::parse(u).is_none()
        {
            errors.push(ParamError::new("unit", format!("unknown unit `{u}`")));
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(SpreadStage { p }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct SpreadStage {
    p: SpreadParams,
}

/// What planning found: the conversions and the output names.
struct Layout {
    /// Time column value to `at_unit`.
    to_at: f64,
    /// Column value to the output unit.
    to_out: f64,
    /// The output unit's name, when there is one.
    unit: Option<String>,
    /// A full turn in the output unit, for angles.
    turn: Option<f64>,
    warnings: Vec<String>,
}

impl SpreadStage {
    fn layout(&self, schema: &Schema) -> Result<Layout, PlanError> {
        let p = &self.p;
        let mut errors = Vec::new();
        let mut warnings = Vec::new();
        if let Err(e) = require_column(schema, &p.source, SOURCE_TYPES, Some("source")) {
            errors.push(e);
        }
        let mut to_at = 1.0;
        match require_column(schema, &p.time, NUMERIC, Some("time")) {
            Ok(f) => match unit_of(f) {
                None => {
                    warnings.push(format!("column `{}` has no unit; taken as s", p.time));
                    to_at = factor("s", &p.at_unit).unwrap_or(1.0);
                }
                Some(u) => match factor(u, &p.at_unit) {
                    Ok(f) => to_at = f,
                    Err(e) => errors.push(
                        PlanError::invalid(format!("column `{}`: {e}", p.time))
                            .at_param(Some("time")),
                    ),
                },
            },
            Err(e) => errors.push(e),
        }
        let (mut to_out, mut unit, mut turn) = (1.0, None, None);
        match require_column(schema, &p.column, NUMERIC, Some("column")) {
            Ok(f) => {
                let have = unit_of(f).map(str::to_owned);
                unit = p.unit.clone().or_else(|| have.clone());
                match (&have, &p.unit) {
                    (Some(h), Some(w)) => match factor(h, w) {
                        Ok(k) => to_out = k,
                        Err(e) => errors.push(
                            PlanError::invalid(format!("column `{}`: {e}", p.column))
                                .at_param(Some("unit")),
                        ),
                    },
                    (None, Some(w)) => errors.push(
                        PlanError::invalid(format!(
                            "column `{}` has no unit, so it cannot be converted to `{w}`",
                            p.column
                        ))
                        .at_param(Some("unit")),
                    ),
                    _ => {}
                }
                if p.angle {
                    match unit.as_deref().and_then(Unit::parse) {
                        Some(u) if u.kind == Kind::Angle => {
                            turn = Some(std::f64::consts::TAU / u.si);
                        }
                        _ => errors.push(
                            PlanError::invalid(format!(
                                "angle = true needs column `{}` in an angle unit ({}); it has {}",
                                p.column,
                                Unit::names_of(Kind::Angle).join(", "),
                                have.map_or("none".to_owned(), |h| format!("`{h}`"))
                            ))
                            .at_param(Some("angle")),
                        ),
                    }
                }
            }
            Err(e) => errors.push(e),
        }
        PlanError::collect(errors)?;
        Ok(Layout {
            to_at,
            to_out,
            unit,
            turn,
            warnings,
        })
    }

    fn named(stem: &str, unit: Option<&str>) -> Field {
        let name = match unit {
            Some(u) => format!("{stem}_{u}"),
            None => stem.to_owned(),
        };
        field(&name, DataType::Float64, unit)
    }

    fn schemas(&self, input: &Schema, layout: &Layout) -> (SchemaRef, SchemaRef) {
        let u = layout.unit.as_deref();
        let t = Self::named("T", Some(&self.p.at_unit));
        let spread = with_fields(
            input,
            vec![
                t.clone(),
                Self::named("mean", u),
                Self::named("std", u),
                Self::named("std_se", u),
                Self::named("std_lo", u),
                Self::named("std_hi", u),
                Field::new("sources", DataType::UInt64, false),
            ],
        );
        let samples = with_fields(
            input,
            vec![
                Field::new("source", DataType::Utf8, false),
                t,
                Self::named("value", u),
            ],
        );
        (spread, samples)
    }
}

/// One source's rows: its name and the row range.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Block {
    pub name: String,
    pub rows: std::ops::Range<usize>,
}

/// The blocks of equal consecutive names of `column`, in order; a name that comes back after
/// another, or a null, is an error.
pub(crate) fn source_blocks(input: &Table, column: &str) -> Result<Vec<Block>, StageError> {
    let col = input.column(column)?;
    let col = arrow::compute::cast(&col, &DataType::Utf8)?;
    let names = col.as_string::<i32>();
    if names.null_count() > 0 {
        return Err(StageError::data(format!(
            "column `{column}` has {} null source names",
            names.null_count()
        )));
    }
    let mut blocks: Vec<Block> = Vec::new();
    for i in 0..names.len() {
        let name = names.value(i);
        match blocks.last_mut() {
            Some(b) if b.name == name => b.rows.end = i + 1,
            _ => {
                if let Some(b) = blocks.iter().find(|b| b.name == name) {
                    return Err(StageError::data(format!(
                        "source `{name}` appears in two blocks (rows {}..{} and from row {i}); gather each source's rows together",
                        b.rows.start, b.rows.end
                    )));
                }
                blocks.push(Block {
                    name: name.to_owned(),
                    rows: i..i + 1,
                });
            }
        }
    }
    Ok(blocks)
}

/// A numeric column as `f64`, refusing nulls.
pub(crate) fn values(input: &Table, column: &str) -> Result<Vec<f64>, StageError> {
    let nulls = input.column(column)?.null_count();
    if nulls > 0 {
        return Err(StageError::data(format!(
            "column `{column}` has {nulls} null values"
        )));
    }
    input.f64_values(column)
}

impl Stage for SpreadStage {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let layout = self.layout(&inputs[0])?;
        let (a, b) = self.schemas(&inputs[0], &layout);
        let p = &self.p;
        let mut plan = StagePlan::new(vec![a, b])
            .needs(vec![Needs::Columns {
                columns: vec![p.source.clone(), p.time.clone(), p.column.clone()],
                passthrough: false,
            }])
            .whole_series();
        for w in layout.warnings {
            plan = plan.warn(w);
        }
        Ok(plan)
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let p = &self.p;
        let input = &inputs[0];
        let layout = self
            .layout(input.schema())
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let blocks = source_blocks(input, &p.source)?;
        if blocks.len() < 2 {
            return Err(StageError::data(format!(
                "{} source(s) in column `{}`{}: a spread needs at least two",
                blocks.len(),
                p.source,
                blocks
                    .first()
                    .map_or(String::new(), |b| format!(" (`{}`)", b.name))
            )));
        }
        let time = values(input, &p.time)?;
        let value = values(input, &p.column)?;
        // samples[k][s]: source s's value at at[k], in the output unit.
        let mut samples = vec![Vec::with_capacity(blocks.len()); p.at.len()];
        for b in &blocks {
            let t = &time[b.rows.clone()];
            if let Some(i) = t.iter().position(|x| !x.is_finite()) {
                return Err(StageError::data(format!(
                    "source `{}`: `{}` is {} at its row {i}",
                    b.name, p.time, t[i]
                )));
            }
            if let Some(i) = t.windows(2).position(|w| w[1] <= w[0]) {
                return Err(StageError::data(format!(
                    "source `{}`: `{}` does not increase at its row {} ({} then {}); sort each source's rows by time",
                    b.name,
                    p.time,
                    i + 1,
                    t[i],
                    t[i + 1]
                )));
            }
            let start = match p.from {
                Origin::FirstRow => t[0],
                Origin::Zero => 0.0,
            };
            let offsets: Vec<f64> = t.iter().map(|x| (x - start) * layout.to_at).collect();
            let Some(spacing) = median_spacing(&offsets) else {
                return Err(StageError::data(format!(
                    "source `{}` has one row: no row spacing to sample T with",
                    b.name
                )));
            };
            for (k, &at) in p.at.iter().enumerate() {
                let row = nearest_row(&offsets, at, spacing).map_err(|r| {
                    let u = &p.at_unit;
                    let why = if (r.first..=r.last).contains(&at) {
                        "has no row within its row spacing of"
                    } else {
                        "does not reach"
                    };
                    StageError::data(format!(
                        "source `{}` {why} T = {at} {u}: its rows cover {:.6} to {:.6} {u} (row spacing {spacing:.3e} {u})",
                        b.name, r.first, r.last
                    ))
                })?;
                let v = value[b.rows.start + row];
                if !v.is_finite() {
                    return Err(StageError::data(format!(
                        "source `{}`: `{}` is {v} at T = {at} {}",
                        b.name, p.column, p.at_unit
                    )));
                }
                samples[k].push(v * layout.to_out);
            }
        }
        if let Some(turn) = layout.turn {
            for s in &mut samples {
                *s = around_circular_mean(s, turn);
            }
        }
        let stats: Vec<_> = samples
            .iter()
            .map(|s| spread(s).expect("two sources or more"))
            .collect();
        let mean = |m: f64| match layout.turn {
            Some(turn) => crate::kernels::spread::wrap_half_turn(m, turn),
            None => m,
        };
        if stats.iter().any(|s| s.std == 0.0) {
            ctx.warn(format!(
                "`{}` has the same value in every source at some T: its spread is 0",
                p.column
            ));
        }
        let (spread_schema, samples_schema) = self.schemas(input.schema(), &layout);
        let cols: Vec<ArrayRef> = vec![
            f64_array(p.at.clone()),
            f64_array(stats.iter().map(|s| mean(s.mean)).collect()),
            f64_array(stats.iter().map(|s| s.std).collect()),
            f64_array(stats.iter().map(|s| s.std_se).collect()),
            f64_array(stats.iter().map(|s| s.std - s.std_se).collect()),
            f64_array(stats.iter().map(|s| s.std + s.std_se).collect()),
            Arc::new(UInt64Array::from_iter_values(
                stats.iter().map(|s| s.n as u64),
            )),
        ];
        let spread_table = Table::from_columns(spread_schema, &cols, ctx.batch_rows)?;
        let (mut names, mut ts, mut vs) = (Vec::new(), Vec::new(), Vec::new());
        for (s, b) in blocks.iter().enumerate() {
            for (k, &at) in p.at.iter().enumerate() {
                names.push(b.name.as_str());
                ts.push(at);
                vs.push(samples[k][s]);
            }
        }
        let cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(names)),
            f64_array(ts),
            f64_array(vs),
        ];
        let samples_table = Table::from_columns(samples_schema, &cols, ctx.batch_rows)?;
        Ok(vec![spread_table, samples_table])
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use arrow::array::Float64Array;

    use crate::signal::test_stage::run_stage;

    use super::*;

    /// A gathered table: `source` first, `time` (s), `heading` (deg), one block per source;
    /// schema metadata as a recording's.
    fn gathered(rows: &[(&str, f64, f64)]) -> Table {
        let schema = Arc::new(Schema::new_with_metadata(
            vec![
                Field::new("source", DataType::Utf8, false),
                field("time", DataType::Float64, Some("s")),
                field("heading", DataType::Float64, Some("deg")),
            ],
            HashMap::from([("latitude_deg".to_owned(), "39.98".to_owned())]),
        ));
        let cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(rows.iter().map(|r| r.0))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.1))),
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|r| r.2))),
        ];
        Table::from_columns(schema, &cols, 4096).unwrap()
    }

    /// Three sources, rows every 30 s starting 7 s (`a`), 12 s (`b`) and 3 s (`c`) after
    /// their record start, headings near +-180 deg that differ per row.
    fn hand_rows() -> Vec<(&'static str, f64, f64)> {
        let mut rows = Vec::new();
        for (name, t0, h0) in [("a", 7.0, 179.99), ("b", 12.0, -179.98), ("c", 3.0, 179.97)] {
            for i in 0..9 {
                let h = h0 + 0.001 * f64::from(i);
                rows.push((
                    name,
                    t0 + 30.0 * f64::from(i),
                    if h > 180.0 { h - 360.0 } else { h },
                ));
            }
        }
        rows
    }

    fn run(params: &str, t: &Table) -> Result<(Vec<Table>, Vec<String>), String> {
        run_stage(&factory(), params, std::slice::from_ref(t))
    }

    #[test]
    fn angles_across_180_match_a_naive_reference() {
        let rows = hand_rows();
        let t = gathered(&rows);
        let (out, warnings) = run(
            "column = \"heading\"\nat = [1.0, 2.0, 4.0]\nat_unit = \"min\"\nangle = true\nunit = \"arcsec\"",
            &t,
        )
        .unwrap();
        assert!(warnings.is_empty(), "{warnings:?}");
        let s = &out[0];
        assert_eq!(
            s.schema()
                .metadata()
                .get("latitude_deg")
                .map(String::as_str),
            Some("39.98"),
            "metadata handed on"
        );
        let unit = |n: &str| unit_of(s.schema().field_with_name(n).unwrap()).map(str::to_owned);
        assert_eq!(unit("T_min").as_deref(), Some("min"));
        assert_eq!(unit("std_arcsec").as_deref(), Some("arcsec"));
        // Naive reference: the row whose offset is nearest T (offsets 0, 30, 60, ... s), the
        // headings taken as 180 + (h - 180 mod 360), i.e. unwrapped by hand near 180.
        for (k, at_s) in [60.0, 120.0, 240.0].iter().enumerate() {
            let row = (at_s / 30.0f64).round() as usize;
            let v: Vec<f64> = ["a", "b", "c"]
                .iter()
                .map(|n| {
                    let h = rows.iter().filter(|r| r.0 == *n).nth(row).unwrap().2;
                    (if h < 0.0 { h + 360.0 } else { h }) * 3600.0
                })
                .collect();
            let m = v.iter().sum::<f64>() / 3.0;
            let sd = (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / 2.0).sqrt();
            let want_mean = if m > 180.0 * 3600.0 {
                m - 360.0 * 3600.0
            } else {
                m
            };
            assert!((s.f64_values("mean_arcsec").unwrap()[k] - want_mean).abs() < 1e-6);
            assert!(
                (s.f64_values("std_arcsec").unwrap()[k] - sd).abs() < 1e-6,
                "{k}"
            );
            assert!((s.f64_values("std_se_arcsec").unwrap()[k] - sd / 2.0).abs() < 1e-6);
            let samples = &out[1];
            let vals = samples.f64_values("value_arcsec").unwrap();
            let mine: Vec<f64> = (0..3).map(|src| vals[src * 3 + k]).collect();
            let mm = mine.iter().sum::<f64>() / 3.0;
            let msd = (mine.iter().map(|x| (x - mm).powi(2)).sum::<f64>() / 2.0).sqrt();
            assert!(
                (msd - sd).abs() < 1e-6,
                "the samples' plain std is the spread's"
            );
        }
        let n = s.column("sources").unwrap();
        assert_eq!(
            n.as_any().downcast_ref::<UInt64Array>().unwrap().value(0),
            3
        );
        // Without `angle` the same table is a 360 deg spread, which is what a plain mean does.
        let (plain, _) = run("column = \"heading\"\nat = [60.0]", &t).unwrap();
        assert!(plain[0].f64_values("std_deg").unwrap()[0] > 100.0);
    }

    #[test]
    fn from_zero_uses_the_absolute_time() {
        let t = gathered(&hand_rows());
        // Absolute T = 37 s: a's row at 37 s (index 1), b's at 42 s (1), c's at 33 s (1).
        let (out, _) = run("column = \"heading\"\nat = [37.0]\nfrom = \"zero\"", &t).unwrap();
        let v = out[1].f64_values("value_deg").unwrap();
        assert!(
            (v[0] - 179.991).abs() < 1e-9 && (v[1] - -179.979).abs() < 1e-9,
            "{v:?}"
        );
    }

    #[test]
    fn bad_input_names_the_source() {
        let mut rows = hand_rows();
        // A run that is short: `b` loses its last four rows (it reaches 3 x 30 s = 1.5 min).
        rows.retain(|r| !(r.0 == "b" && r.1 > 130.0));
        let e = run(
            "column = \"heading\"\nat = [1.0, 4.0]\nat_unit = \"min\"",
            &gathered(&rows),
        )
        .unwrap_err();
        assert!(
            e.contains("`b`") && e.contains("T = 4 min") && e.contains("1.500000"),
            "{e}"
        );
        // A gap: `c` loses its rows at 60 and 90 s after its start.
        let mut gap = hand_rows();
        gap.retain(|r| !(r.0 == "c" && (r.1 == 63.0 || r.1 == 93.0)));
        let e = run("column = \"heading\"\nat = [75.0]", &gathered(&gap)).unwrap_err();
        assert!(
            e.contains("`c` has no row within") && e.contains("T = 75 s"),
            "{e}"
        );
        let one: Vec<_> = hand_rows().into_iter().filter(|r| r.0 == "a").collect();
        let e = run("column = \"heading\"\nat = [60.0]", &gathered(&one)).unwrap_err();
        assert!(e.contains("at least two") && e.contains("`a`"), "{e}");
        let mut split = hand_rows();
        let a = split.remove(0);
        split.push(a);
        let e = run("column = \"heading\"\nat = [60.0]", &gathered(&split)).unwrap_err();
        assert!(e.contains("`a`") && e.contains("two blocks"), "{e}");
        let mut unsorted = hand_rows();
        unsorted.swap(10, 11);
        let e = run("column = \"heading\"\nat = [60.0]", &gathered(&unsorted)).unwrap_err();
        assert!(e.contains("`b`") && e.contains("does not increase"), "{e}");
        let mut nan = hand_rows();
        nan[2].2 = f64::NAN;
        let e = run("column = \"heading\"\nat = [60.0]", &gathered(&nan)).unwrap_err();
        assert!(e.contains("`a`") && e.contains("NaN"), "{e}");
        let t = gathered(&hand_rows());
        let e = run("column = \"roll\"\nat = [60.0]", &t).unwrap_err();
        assert!(e.contains("missing column `roll`"), "{e}");
        let e = run("column = \"source\"\nat = [60.0]", &t).unwrap_err();
        assert!(e.contains("type Utf8"), "{e}");
        let e = run("column = \"heading\"\nat = [60.0, 30.0]", &t).unwrap_err();
        assert!(e.contains("at[1]"), "{e}");
        let e = run("column = \"heading\"\nat = [60.0]\nunit = \"deg/h\"", &t).unwrap_err();
        assert!(e.contains("cannot convert"), "{e}");
    }
}
