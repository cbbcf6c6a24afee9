//! `harmonic_fit`: least-squares fit and removal of the rotation harmonics (methods.md
//! section 5, Eq. 17).

use std::collections::BTreeMap;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, BooleanArray, Float64Array, RecordBatch, StringArray, UInt32Array,
};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use rayon::prelude::*;
use sagnac_engine::schema::{field, require_column, sample_rate, unit_of};
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use crate::columns::common_unit;
use crate::kernels::angle::interval_centred;
use crate::kernels::harmonic_fit::{
    HarmonicScratch, HarmonicSums, accumulate, amplitude_phase, subtract_channels,
};
use crate::signal::revolution::{REVOLUTION, THETA};
use crate::signal::revolution_rows::{RevolutionSpan, revolution_rows};

/// Which harmonics are fitted.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(untagged)]
pub enum HarmonicsParam {
    /// `"auto"`: the `selected` rows of the `spectrum` table (second input), per channel.
    Auto(String),
    /// The same list for every channel.
    List(Vec<u32>),
}

/// What is fitted and subtracted.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(untagged)]
pub enum FitMode {
    /// `"global"` (one fit over all revolutions) or `"per_revolution"` (the paper-literal fit of
    /// each revolution on its own).
    Named(String),
    /// `{ window_revolutions = W }`: each revolution gets the fit of the W revolutions around it.
    Window { window_revolutions: usize },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    Global,
    PerRevolution,
    Window(usize),
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HarmonicFitParams {
    pub columns: Vec<String>,
    #[serde(default = "default_harmonics")]
    pub harmonics: HarmonicsParam,
    #[serde(default = "default_mode")]
    pub mode: FitMode,
    #[serde(default = "default_blocks")]
    pub se_blocks: usize,
    #[serde(default = "default_time")]
    pub time: String,
}

fn default_harmonics() -> HarmonicsParam {
    HarmonicsParam::Auto("auto".into())
}
fn default_mode() -> FitMode {
    FitMode::Named("global".into())
}
fn default_blocks() -> usize {
    32
}
fn default_time() -> String {
    "time".into()
}

pub fn factory() -> TypedFactory<HarmonicFitParams> {
    let doc = StageDoc {
        kind: "harmonic_fit".into(),
        summary: "Least-squares fit of a_0 + sum_k (a_k cos k theta + b_k sin k theta) per channel against the table angle at the middle of each sample interval, and its removal (the k >= 1 terms; the constant stays, so the residual keeps the bias). Normal equations are accumulated per revolution in parallel and merged in revolution order. Standard errors come from the scatter of the fits of blocks of revolutions (batch means), which holds for the non-white quantisation noise.".into(),
        params: vec![
            ParamDoc::required("columns", "[string]", "rate columns to fit"),
            ParamDoc::optional("harmonics", "\"auto\" | [integer]", "\"auto\"", "auto: the selected harmonics of each channel from the `spectrum` table (second input); or one list for all channels"),
            ParamDoc::optional("mode", "\"global\" | \"per_revolution\" | { window_revolutions = W }", "\"global\"", "what is subtracted: one fit of all revolutions; each revolution's own fit (paper-literal; multiply the final N by the reported sqrt(n / (n - 2K))); or for each revolution the fit of the W revolutions around it (slow amplitude drift)"),
            ParamDoc::optional("se_blocks", "integer", "32", "blocks of revolutions for the standard errors (at least 4)"),
            ParamDoc::optional("time", "string", "\"time\"", "time column"),
        ],
        inputs: vec![
            PortDoc::new("in", "the output of `revolution` (needs `revolution`, `theta`, time and the columns)"),
            PortDoc::new("spectrum", "optional: the `spectrum` table, for harmonics = \"auto\""),
        ],
        optional_inputs: 1,
        outputs: vec![
            PortDoc::new("residual", "the input with the fitted harmonics removed from the columns (Float64, same unit); other columns unchanged"),
            PortDoc::new("coefficients", "the global fit: `channel, k, a, b, amplitude, phase, a_err, b_err, amplitude_err, phase_err` (A sin(k theta + phase), phase in rad; k = 0 is the constant a_0)"),
        ],
        example: "[stages.harmonic_fit]\ntype = \"harmonic_fit\"\ninputs = [\"revolution\", \"spectrum\"]\nparams = { columns = [\"gyro_x\", \"gyro_y\", \"gyro_z\"], harmonics = \"auto\" }\n".into(),
    };
    TypedFactory::new(doc, |p: HarmonicFitParams, _ctx: &CreateCtx| {
        let mut errors = Vec::new();
        if let HarmonicsParam::Auto(s) = &p.harmonics
            && s != "auto"
        {
            errors.push(ParamError::new(
                "harmonics",
                format!("expected \"auto\" or a list of harmonic numbers, found \"{s}\""),
            ));
        }
        if let HarmonicsParam::List(ks) = &p.harmonics {
            let mut seen = std::collections::BTreeSet::new();
            for (i, &k) in ks.iter().enumerate() {
                if k == 0 {
                    errors.push(ParamError::new(
                        format!("harmonics[{i}]"),
                        "harmonic 0 is the constant, which is always fitted",
                    ));
                } else if !seen.insert(k) {
                    errors.push(ParamError::new(
                        format!("harmonics[{i}]"),
                        format!("harmonic {k} is listed twice"),
                    ));
                }
            }
        }
        let mode = match &p.mode {
            FitMode::Named(s) if s == "global" => Some(Mode::Global),
            FitMode::Named(s) if s == "per_revolution" => Some(Mode::PerRevolution),
            FitMode::Named(s) => {
                errors.push(ParamError::new("mode", format!("expected \"global\", \"per_revolution\" or {{ window_revolutions = W }}, found \"{s}\"")));
                None
            }
            FitMode::Window {
                window_revolutions: 0,
            } => {
                errors.push(ParamError::new(
                    "mode.window_revolutions",
                    "must be at least 1",
                ));
                None
            }
            FitMode::Window { window_revolutions } => Some(Mode::Window(*window_revolutions)),
        };
        if p.se_blocks < 4 {
            errors.push(ParamError::new("se_blocks", "must be at least 4"));
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(HarmonicFit {
            mode: mode.expect("checked"),
            params: p,
        }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct HarmonicFit {
    params: HarmonicFitParams,
    mode: Mode,
}

fn coefficients_schema(unit: Option<&str>) -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("channel", DataType::Utf8, false),
        Field::new("k", DataType::UInt32, false),
        field("a", DataType::Float64, unit),
        field("b", DataType::Float64, unit),
        field("amplitude", DataType::Float64, unit),
        field("phase", DataType::Float64, Some("rad")),
        field("a_err", DataType::Float64, unit),
        field("b_err", DataType::Float64, unit),
        field("amplitude_err", DataType::Float64, unit),
        field("phase_err", DataType::Float64, Some("rad")),
    ]))
}

impl HarmonicFit {
    fn check(&self, inputs: &[SchemaRef]) -> Result<Option<String>, PlanError> {
        let schema = &inputs[0];
        let mut errors = Vec::new();
        let unit = common_unit(schema, &self.params.columns, "columns", &mut errors);
        for (name, ty) in [
            (REVOLUTION, DataType::UInt32),
            (THETA, DataType::Float64),
            (self.params.time.as_str(), DataType::Float64),
        ] {
            if let Err(e) = require_column(schema, name, &[ty], None) {
                errors.push(e);
            }
        }
        if sample_rate(schema).is_none() {
            errors.push(PlanError::invalid(
                "the input has no sample rate (schema metadata `sample_rate_hz`)",
            ));
        }
        match (&self.params.harmonics, inputs.get(1)) {
            (HarmonicsParam::Auto(_), None) => errors.push(
                PlanError::invalid("harmonics = \"auto\" takes them from the `spectrum` table: add it as the second input, or list the harmonics")
                    .at_param(Some("harmonics")),
            ),
            (_, Some(spec)) => {
                for (name, ty) in [("channel", DataType::Utf8), ("k", DataType::UInt32), ("selected", DataType::Boolean)] {
                    if let Err(e) = require_column(spec, name, &[ty], None) {
                        errors.push(PlanError::invalid(format!("second input (spectrum): {e}")));
                    }
                }
            }
            (HarmonicsParam::List(_), None) => {}
        }
        PlanError::collect(errors)?;
        Ok(unit)
    }

    fn residual_schema(&self, input: &Schema) -> SchemaRef {
        let fields: Vec<Field> = input
            .fields()
            .iter()
            .map(|f| {
                if self.params.columns.contains(f.name()) {
                    field(f.name(), DataType::Float64, unit_of(f))
                } else {
                    f.as_ref().clone()
                }
            })
            .collect();
        Arc::new(Schema::new_with_metadata(fields, input.metadata().clone()))
    }

    /// The harmonics of each channel.
    fn harmonic_sets(&self, inputs: &[Table]) -> Result<Vec<Vec<u32>>, StageError> {
        if let HarmonicsParam::List(ks) = &self.params.harmonics {
            let mut ks = ks.clone();
            ks.sort_unstable();
            return Ok(vec![ks; self.params.columns.len()]);
        }
        let spec = &inputs[1];
        let mut by_channel: BTreeMap<String, Vec<u32>> = BTreeMap::new();
        for batch in spec.batches() {
            let col = |n: &str| {
                batch
                    .column(batch.schema().index_of(n).expect("planned"))
                    .clone()
            };
            let (ch, k, sel) = (col("channel"), col("k"), col("selected"));
            let ch = ch
                .as_any()
                .downcast_ref::<StringArray>()
                .ok_or_else(|| StageError::Internal("channel".into()))?;
            let k = k
                .as_any()
                .downcast_ref::<UInt32Array>()
                .ok_or_else(|| StageError::Internal("k".into()))?;
            let sel = sel
                .as_any()
                .downcast_ref::<BooleanArray>()
                .ok_or_else(|| StageError::Internal("selected".into()))?;
            for i in 0..batch.num_rows() {
                let entry = by_channel.entry(ch.value(i).to_owned()).or_default();
                if sel.is_valid(i) && sel.value(i) && k.value(i) > 0 {
                    entry.push(k.value(i));
                }
            }
        }
        self.params
            .columns
            .iter()
            .map(|c| {
                let mut ks = by_channel.get(c).cloned().ok_or_else(|| {
                    StageError::data(format!("the spectrum table has no rows for channel `{c}`; give `spectrum` the same columns"))
                })?;
                ks.sort_unstable();
                ks.dedup();
                Ok(ks)
            })
            .collect()
    }
}

impl Stage for HarmonicFit {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let unit = self.check(inputs)?;
        let mut needs = vec![Needs::Columns {
            columns: {
                let mut c = self.params.columns.clone();
                c.extend([
                    REVOLUTION.to_owned(),
                    THETA.to_owned(),
                    self.params.time.clone(),
                ]);
                c
            },
            passthrough: true,
        }];
        if inputs.len() > 1 {
            needs.push(Needs::All);
        }
        Ok(StagePlan::new(vec![
            self.residual_schema(&inputs[0]),
            coefficients_schema(unit.as_deref()),
        ])
        .needs(needs)
        .whole_series())
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let schemas: Vec<SchemaRef> = inputs.iter().map(|t| t.schema().clone()).collect();
        let unit = self
            .check(&schemas)
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let input = &inputs[0];
        let fs = sample_rate(input.schema()).expect("checked");
        let time = input.f64_column(&self.params.time)?;
        let theta = input.f64_column(THETA)?;
        let mut phi = Vec::new();
        interval_centred(&theta, &time, 1.0 / fs, &mut phi);
        drop(theta);
        let revs = revolution_rows(input, REVOLUTION)?.revolutions;
        if revs.is_empty() {
            return Err(StageError::data("the input has no complete revolution"));
        }
        let sets = self.harmonic_sets(inputs)?;
        let union: Vec<u32> = sets.iter().flatten().copied().collect();
        let empty = HarmonicSums::for_harmonics(&union, self.params.columns.len());
        let values: Vec<Vec<f64>> = self
            .params
            .columns
            .par_iter()
            .map(|c| input.f64_values(c))
            .collect::<Result<_, _>>()?;
        let refs: Vec<&[f64]> = values.iter().map(Vec::as_slice).collect();
        let per_rev: Vec<HarmonicSums> = revs
            .par_iter()
            .map_init(HarmonicScratch::default, |scratch, r| {
                let mut sums = empty.empty_like();
                let cols: Vec<&[f64]> = refs.iter().map(|c| &c[r.start_row..r.end_row]).collect();
                accumulate(&phi[r.start_row..r.end_row], &cols, &mut sums, scratch);
                sums
            })
            .collect();
        let mut global = empty.empty_like();
        for s in &per_rev {
            global.merge(s);
        }
        let mut coeffs = Vec::with_capacity(sets.len());
        for (c, ks) in sets.iter().enumerate() {
            let (x, _) = global.solve(c, ks).ok_or_else(|| {
                StageError::data(format!(
                    "`{}`: the revolutions do not determine {} harmonics (too few samples per revolution?)",
                    self.params.columns[c],
                    ks.len()
                ))
            })?;
            coeffs.push(x);
        }
        let errors = self.batch_errors(&per_rev, &sets, ctx);
        let residuals = self.residuals(&revs, &phi, values, &sets, &coeffs, &per_rev, ctx);
        let residual = self.residual_table(input, residuals)?;
        let table = coefficients_table(
            &self.params.columns,
            &sets,
            &coeffs,
            &errors,
            unit.as_deref(),
            ctx.batch_rows,
        )?;
        Ok(vec![residual, table])
    }
}

impl HarmonicFit {
    /// Standard errors of every coefficient from the scatter of block fits (batch means):
    /// `Var(beta) = sum_g n_g (beta_g - beta)^2 / ((G - 1) N)`.
    fn batch_errors(
        &self,
        per_rev: &[HarmonicSums],
        sets: &[Vec<u32>],
        ctx: &ExecCtx,
    ) -> Vec<Vec<f64>> {
        let g = self.params.se_blocks.min(per_rev.len());
        let nan = || {
            sets.iter()
                .map(|ks| vec![f64::NAN; 1 + 2 * ks.len()])
                .collect()
        };
        if g < 4 {
            ctx.warn(format!(
                "{} revolutions are too few for standard errors (need 4 blocks); they are NaN",
                per_rev.len()
            ));
            return nan();
        }
        let blocks: Vec<HarmonicSums> = (0..g)
            .map(|b| {
                let (s, e) = (b * per_rev.len() / g, (b + 1) * per_rev.len() / g);
                let mut sum = per_rev[0].empty_like();
                for r in &per_rev[s..e] {
                    sum.merge(r);
                }
                sum
            })
            .collect();
        let total: f64 = blocks.iter().map(|b| b.count as f64).sum();
        sets.iter()
            .enumerate()
            .map(|(c, ks)| {
                let fits: Vec<(f64, Vec<f64>)> = blocks
                    .iter()
                    .filter_map(|b| b.solve(c, ks).map(|(x, _)| (b.count as f64, x)))
                    .collect();
                if fits.len() < 4 {
                    ctx.warn(format!(
                        "`{}`: too few blocks determine the harmonics; standard errors are NaN",
                        self.params.columns[c]
                    ));
                    return vec![f64::NAN; 1 + 2 * ks.len()];
                }
                let w: f64 = fits.iter().map(|f| f.0).sum();
                (0..=2 * ks.len())
                    .map(|j| {
                        let mean = fits.iter().map(|(n, x)| n * x[j]).sum::<f64>() / w;
                        let ss: f64 = fits.iter().map(|(n, x)| n * (x[j] - mean).powi(2)).sum();
                        (ss / ((fits.len() - 1) as f64 * total)).sqrt()
                    })
                    .collect()
            })
            .collect()
    }

    /// Each channel minus the fitted harmonics (k >= 1) as the mode says.
    #[allow(clippy::too_many_arguments)]
    fn residuals(
        &self,
        revs: &[RevolutionSpan],
        phi: &[f64],
        mut values: Vec<Vec<f64>>,
        sets: &[Vec<u32>],
        global: &[Vec<f64>],
        per_rev: &[HarmonicSums],
        ctx: &ExecCtx,
    ) -> Vec<Vec<f64>> {
        let n = phi.len();
        // Row ranges and, per range, the revolution whose local fit applies (None = global).
        let mut spans: Vec<(usize, usize, Option<usize>)> = Vec::new();
        let mut row = 0;
        for (i, r) in revs.iter().enumerate() {
            if r.start_row > row {
                spans.push((row, r.start_row, None));
            }
            spans.push((r.start_row, r.end_row, Some(i)));
            row = r.end_row;
        }
        if row < n {
            spans.push((row, n, None));
        }
        let local = |c: usize, i: usize| -> Option<Vec<f64>> {
            let ks = &sets[c];
            match self.mode {
                Mode::Global => None,
                Mode::PerRevolution => per_rev[i].solve(c, ks).map(|x| x.0),
                Mode::Window(w) => {
                    let start = i.saturating_sub(w / 2).min(revs.len().saturating_sub(w));
                    let end = (start + w).min(revs.len());
                    let mut sum = per_rev[i].empty_like();
                    for s in &per_rev[start..end] {
                        sum.merge(s);
                    }
                    sum.solve(c, ks).map(|x| x.0)
                }
            }
        };
        let fallbacks = std::sync::atomic::AtomicUsize::new(0);
        // Every channel cut into the spans and regrouped per span, so that the sines and
        // cosines of a span's angles are computed once for all channels.
        let mut per_span: Vec<Vec<&mut [f64]>> = (0..spans.len())
            .map(|_| Vec::with_capacity(values.len()))
            .collect();
        for y in &mut values {
            let mut rest: &mut [f64] = y;
            let mut at = 0;
            for (j, &(s, e, _)) in spans.iter().enumerate() {
                let (_, tail) = std::mem::take(&mut rest).split_at_mut(s - at);
                let (piece, tail) = tail.split_at_mut(e - s);
                per_span[j].push(piece);
                rest = tail;
                at = e;
            }
        }
        let set_refs: Vec<&[u32]> = sets.iter().map(Vec::as_slice).collect();
        per_span
            .into_par_iter()
            .zip(spans.par_iter())
            .for_each_init(
                HarmonicScratch::default,
                |scratch, (mut ys, &(s, e, rev))| {
                    let own: Vec<Option<Vec<f64>>> = (0..ys.len())
                        .map(|c| {
                            rev.and_then(|i| {
                                let x = local(c, i);
                                if x.is_none() && self.mode != Mode::Global {
                                    fallbacks.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                                }
                                x
                            })
                        })
                        .collect();
                    let coeffs: Vec<&[f64]> = own
                        .iter()
                        .zip(global)
                        .map(|(o, g)| o.as_deref().unwrap_or(g))
                        .collect();
                    subtract_channels(&phi[s..e], &mut ys, &set_refs, &coeffs, scratch);
                },
            );
        let fallbacks = fallbacks.into_inner();
        if fallbacks > 0 {
            ctx.warn(format!("{fallbacks} revolution fits were undetermined (lost rows?) and used the global fit instead"));
        }
        if self.mode == Mode::PerRevolution {
            let mut rows: Vec<usize> = revs.iter().map(|r| r.end_row - r.start_row).collect();
            rows.sort_unstable();
            let typical = rows[rows.len() / 2] as f64;
            for (c, ks) in sets.iter().enumerate() {
                let factor = (typical / (typical - 2.0 * ks.len() as f64)).sqrt();
                ctx.warn(format!(
                    "`{}`: per-revolution fits remove {} of {typical} degrees of freedom per revolution; multiply its N by {factor:.5} (methods.md 5)",
                    self.params.columns[c],
                    2 * ks.len()
                ));
            }
        }
        values
    }

    fn residual_table(&self, input: &Table, residuals: Vec<Vec<f64>>) -> Result<Table, StageError> {
        let schema = self.residual_schema(input.schema());
        let arrays: BTreeMap<&str, Float64Array> = self
            .params
            .columns
            .iter()
            .zip(residuals)
            .map(|(c, v)| (c.as_str(), Float64Array::from(v)))
            .collect();
        let mut batches = Vec::with_capacity(input.batches().len());
        let mut offset = 0;
        for batch in input.batches() {
            let len = batch.num_rows();
            let columns: Vec<ArrayRef> = batch
                .schema()
                .fields()
                .iter()
                .zip(batch.columns())
                .map(|(f, col)| match arrays.get(f.name().as_str()) {
                    Some(a) => Arc::new(a.slice(offset, len)) as ArrayRef,
                    None => col.clone(),
                })
                .collect();
            batches.push(RecordBatch::try_new(schema.clone(), columns)?);
            offset += len;
        }
        Ok(Table::new(schema, batches)?)
    }
}

fn coefficients_table(
    columns: &[String],
    sets: &[Vec<u32>],
    coeffs: &[Vec<f64>],
    errors: &[Vec<f64>],
    unit: Option<&str>,
    batch_rows: usize,
) -> Result<Table, StageError> {
    let mut ch = Vec::new();
    let mut k = Vec::new();
    let mut cols: [Vec<f64>; 8] = Default::default();
    for (c, ks) in sets.iter().enumerate() {
        let (x, e) = (&coeffs[c], &errors[c]);
        let rows = std::iter::once((0_u32, x[0], 0.0, e[0], 0.0)).chain(
            ks.iter()
                .enumerate()
                .map(|(i, &kk)| (kk, x[1 + 2 * i], x[2 + 2 * i], e[1 + 2 * i], e[2 + 2 * i])),
        );
        for (kk, a, b, ae, be) in rows {
            let (amp, phase, amp_err, phase_err) = if kk == 0 {
                (a.abs(), 0.0, ae, 0.0)
            } else {
                amplitude_phase(a, b, ae, be)
            };
            ch.push(columns[c].clone());
            k.push(kk);
            for (v, x) in cols
                .iter_mut()
                .zip([a, b, amp, phase, ae, be, amp_err, phase_err])
            {
                v.push(x);
            }
        }
    }
    let mut arrays: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(ch)),
        Arc::new(UInt32Array::from(k)),
    ];
    arrays.extend(
        cols.into_iter()
            .map(|v| Arc::new(Float64Array::from(v)) as ArrayRef),
    );
    Ok(Table::from_columns(
        coefficients_schema(unit),
        &arrays,
        batch_rows,
    )?)
}
