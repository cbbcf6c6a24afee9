//! `allan_fit`: the 5-term Allan model (quantisation, ARW, bias instability, rate random walk,
//! rate ramp) fitted to an `allan` table per channel, by weighted non-negative least squares,
//! with the quality of every fit, a test of a held quantisation, and the part of N that lost
//! samples add.
//!
//! * **Fit quality.** Each fit reports the generalised chi-square of its points under their
//!   modelled covariance (`kernels::fit_quality`: Allan points at neighbouring taus are
//!   strongly correlated, so the sum of independent squared residuals is not chi-square
//!   distributed), per degree of freedom, and its p-value. A fit is poor when
//!   `p < 1 - 0.99^(1/k)` for the `k` channels of the table (3 gyros: 0.0033): a run whose
//!   every channel follows the model then warns with probability 1 %. A poor fit is a warning
//!   naming the channel, and that channel's covariance is multiplied by `chi2/dof` (when above
//!   1), so its 1-sigma errors grow by the Birge ratio `sqrt(chi2/dof)`.
//! * **Held quantisation tested.** With `quantisation = "pulse_weight"` (or a given Q) the fit
//!   holds `A_-2`; the Allan points below the fit range where the quantisation dominates are
//!   then compared with it (`kernels::quantisation_check`, two one-sided tests: the mean
//!   ratio above the largest a constant-rate counter makes there, 1.41 for the octaves 1-32 s,
//!   plus 3 sigma; or raised alike at every octave, a 1 % t-test against the ratios' own
//!   spread, since a counter's departures alternate between octaves). When they hold more
//!   white angle noise than a counter makes (turntable jitter, methods.md 12.11), Q is
//!   fitted instead on the same taus, the channel's
//!   `quantisation_source` says `estimated`, a warning gives the measured against the counter's
//!   Q, and N and its uncertainty are those of the free fit.
//! * **Lost samples.** With the `gaps` table as second input, the white-rate part the gaps add
//!   (`kernels::lost_samples`: one uncancelled counter step per gap) is removed from `A_-1`
//!   (`lost_samples = "remove"`) or only reported and added in quadrature to N's uncertainty
//!   (`"report"`). When the quantisation test found white angle noise beyond the counter's
//!   (Q fitted), every reading carries it and each gap also leaves the difference of two of
//!   them: `sigma_x^2 +- sigma_x^2 / sqrt(3)` per gap, `sigma_x^2 = Q_fit^2 - Q_counter^2`
//!   (anywhere from 0 to `2 sigma_x^2`, as the noise's correlation from row to row decides),
//!   with a warning. When what is left of `N^2` is within 3 of its standard deviations from 0
//!   (the gaps' part is most of `N_measured`), a warning says that `N +- N_err` is a
//!   linearisation and gives the interval of N that `N^2`'s 3-sigma interval maps to.

use std::collections::HashMap;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Float64Type, Schema, SchemaRef, UInt64Type};
use rayon::prelude::*;
use sagnac_engine::schema::{field, require_column, unit_of};
use sagnac_engine::table::f64_array;
use sagnac_engine::{
    CreateCtx, ExecCtx, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc, StageError,
    StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use crate::kernels::allan_fit::{
    AllanFit, FitOptions, Floor, POWERS, SpectralCache, Weighting, fit_allan_cached, model_avar,
    noise_terms,
};
use crate::kernels::fit_quality::FitQuality;
use crate::kernels::lost_samples::{UNIFORM_STEP, remove_white_rate_part};
use crate::kernels::quantisation_check::{
    ALIKE_LEVEL, CounterCheck, Z_TEST, check_counter_quantisation,
};
use crate::units::{Kind, Unit, factor};

const TERM_NAMES: [&str; 5] = ["Q", "N", "B", "K", "R"];
const TERM_UNITS: [&str; 5] = ["arcsec", "deg/sqrt(h)", "deg/h", "deg/h/sqrt(h)", "deg/h^2"];

/// Probability that a run whose every channel follows the model warns of a poor fit.
const RUN_FALSE_WARNING: f64 = 0.01;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum WeightingParam {
    #[default]
    Model,
    /// Diagnostic only.
    Unweighted,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum FloorParam {
    Named(String),
    Fixed(f64),
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AllanFitParams {
    #[serde(default = "default_terms")]
    pub terms: Vec<String>,
    #[serde(default)]
    pub tau_min: f64,
    #[serde(default)]
    pub tau_max: Option<f64>,
    #[serde(default)]
    pub weighting: WeightingParam,
    #[serde(default = "default_floor")]
    pub quantisation_floor: FloorParam,
    #[serde(default = "default_significance")]
    pub significance: f64,
    #[serde(default = "default_quantisation")]
    pub quantisation: QuantisationParam,
    #[serde(default = "default_lost_samples")]
    pub lost_samples: String,
}

/// `quantisation`: `"fit"`, `"pulse_weight"` or a known Q in arcsec.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum QuantisationParam {
    Named(String),
    Known(f64),
}

fn default_quantisation() -> QuantisationParam {
    QuantisationParam::Named("fit".into())
}

fn default_lost_samples() -> String {
    "remove".into()
}

/// How the quantisation term is obtained.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Quantisation {
    Fit,
    /// `Q = w / sqrt(12)` from each channel's pulse weight `w` (schema metadata).
    PulseWeight,
    /// Q in arcsec.
    Known(f64),
}

/// What is done with the white-rate part lost samples add.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum LostSamples {
    /// Removed from `A_-1`, its scatter added to N's uncertainty.
    Remove,
    /// N as measured, `N_gap` added in quadrature to its uncertainty.
    Report,
}

fn default_terms() -> Vec<String> {
    TERM_NAMES.iter().map(|s| (*s).to_owned()).collect()
}
fn default_floor() -> FloorParam {
    FloorParam::Named("auto".into())
}
fn default_significance() -> f64 {
    2.0
}

pub fn factory() -> TypedFactory<AllanFitParams> {
    let doc = StageDoc {
        kind: "allan_fit".into(),
        summary: "5-term Allan model (Q, N, B, K, R) by weighted non-negative least squares, with honest 1-sigma errors, the quality of every fit, a test of a held quantisation, and the N that lost samples add.".into(),
        params: vec![
            ParamDoc::optional("terms", "[\"Q\"|\"N\"|\"B\"|\"K\"|\"R\"]", "[\"Q\", \"N\", \"B\", \"K\", \"R\"]", "terms allowed to be non-zero"),
            ParamDoc::optional("tau_min", "float", "0", "smallest tau used").unit("s"),
            ParamDoc::optional("tau_max", "float", "T/10 (a tenth of the record)", "largest tau used").unit("s"),
            ParamDoc::optional(
                "weighting",
                "\"model\" | \"unweighted\"",
                "\"model\"",
                "model: iterated inverse variances from the fitted model (methods.md 12.3); unweighted: ordinary least squares, a labelled diagnostic that is badly biased when quantisation dominates",
            ),
            ParamDoc::optional(
                "quantisation_floor",
                "\"auto\" | \"off\" | float",
                "\"auto\"",
                "model-error floor on the quantisation term, as a fraction of it (auto: from the data; zero when the counter noise is white)",
            ),
            ParamDoc::optional(
                "quantisation",
                "\"fit\" | \"pulse_weight\" | float",
                "\"fit\"",
                "fit: Q is estimated; pulse_weight: Q = w/sqrt(12) from each channel's pulse weight w (kept by `scale`), the quantisation of an ideal counter, so the short taus, where a counter's deterministic pattern departs from 3Q^2/tau^2, cannot bend N; a number: Q in arcsec. A held Q is tested on the Allan points below the fit range where it dominates: when their mean ratio to 3Q^2/tau^2 (after the fitted N and B parts) exceeds the largest mean ratio a counter at a constant rate reaches at those taus (1.41 for the octaves 1-32 s; methods.md 12.2 saw at most 1.2 on turntable records) plus 3 sigma, the short taus hold white angle noise a counter cannot make (table jitter raises every tau alike): Q is then fitted on the fit's taus instead, with a warning, and `quantisation_source` says `estimated`",
            )
            .unit("arcsec"),
            ParamDoc::optional(
                "significance",
                "float",
                "2",
                "B, K, R terms below this many sigmas are dropped and the fit redone (0 = plain exact NNLS)",
            ),
            ParamDoc::optional(
                "lost_samples",
                "\"remove\" | \"report\"",
                "\"remove\"",
                "with the `gaps` input: remove: the white-rate part the gaps add, A_gap = w^2 sum(E s^2) / T (one uncancelled counter step s per gap, methods.md 12.7), is subtracted from A_-1 and the scatter of the realised steps (relative 1.18/sqrt(G) for G uniform steps) added to its variance; N is the corrected figure, `N_measured` the one before. report: N stays as measured and N_gap is added in quadrature to its uncertainty, since the measured N is at most N_gap above the gyro's",
            ),
        ],
        inputs: vec![
            PortDoc::new("in", "an `allan` table (`channel, tau, m, n, adev, ...`) in a rate unit"),
            PortDoc::new(
                "gaps",
                "the `gaps` stage's `steps` table (per channel, the steps read from the counts around each gap), or its `main` table (every step taken as uniform: E s^2 = 1/6); the channels' pulse weights come from this stage's input metadata, as for `quantisation = \"pulse_weight\"`",
            ),
        ],
        optional_inputs: 1,
        outputs: vec![
            PortDoc::new(
                "main",
                "`channel, Q, N, B, K, R, Q_err, N_err, B_err, K_err, R_err` (arcsec, deg/sqrt(h), deg/h, deg/h/sqrt(h), deg/h^2; 1-sigma) plus fit diagnostics `chi2, dof, n_points, tau_min, tau_max, floor, weighting` (chi2 = sum of the fit's weights times squared residuals), the fit quality `chi2_dof, p_value, quality`: the generalised chi-square r^T C^-1 r of the fitted points under their modelled (spectral) covariance C, per degree of freedom (points less estimated terms), since Allan points at neighbouring taus are strongly correlated and a sum of independent squared residuals is not chi-square distributed; its p-value; good / poor / untested (no degree of freedom left). Poor is p below 1 - 0.99^(1/channels) (0.0033 for three gyros: a run whose every channel follows the model warns with probability 1 %); a poor fit is a warning, and its covariance is multiplied by chi2_dof when above 1, so its errors grow by the Birge ratio sqrt(chi2_dof), `quantisation_source` (pulse_weight / given: Q held and the short taus agree; estimated: Q fitted), and with the `gaps` input `N_measured, N_gap, N_gap_err, lost_samples`",
            ),
            PortDoc::new(
                "curve",
                "`channel, tau, adev, adev_fit, adev_Q, adev_N, adev_B, adev_K, adev_R`: the measured deviation, the fitted curve and each term (of the measured deviation, lost-sample part included), for plots",
            ),
        ],
        example: "[stages.fit]\ntype = \"allan_fit\"\ninputs = [\"adev\", \"gaps.steps\"]\nparams = { terms = [\"Q\", \"N\", \"B\"] }\n".into(),
    };
    TypedFactory::new(doc, |p: AllanFitParams, _ctx: &CreateCtx| {
        let mut errors = Vec::new();
        let mut terms = [false; 5];
        for (i, t) in p.terms.iter().enumerate() {
            match TERM_NAMES.iter().position(|n| n == t) {
                Some(j) => terms[j] = true,
                None => errors.push(ParamError::new(
                    format!("terms[{i}]"),
                    format!("unknown term `{t}`; terms are Q, N, B, K, R"),
                )),
            }
        }
        if !terms.iter().any(|&t| t) {
            errors.push(ParamError::new("terms", "at least one term is needed"));
        }
        let floor = match &p.quantisation_floor {
            FloorParam::Named(s) if s == "auto" => Floor::Auto,
            FloorParam::Named(s) if s == "off" => Floor::Off,
            FloorParam::Fixed(f) if f.is_finite() && *f >= 0.0 => Floor::Fixed(*f),
            _ => {
                errors.push(ParamError::new(
                    "quantisation_floor",
                    "use \"auto\", \"off\" or a fraction >= 0",
                ));
                Floor::Auto
            }
        };
        if let Some(t) = p.tau_max
            && (t.is_nan() || t <= p.tau_min)
        {
            errors.push(ParamError::new("tau_max", "must be larger than tau_min"));
        }
        if !(p.significance.is_finite() && p.significance >= 0.0) {
            errors.push(ParamError::new("significance", "must be >= 0"));
        }
        let quantisation = match &p.quantisation {
            QuantisationParam::Named(s) if s == "fit" => Quantisation::Fit,
            QuantisationParam::Named(s) if s == "pulse_weight" => Quantisation::PulseWeight,
            QuantisationParam::Known(q) if q.is_finite() && *q > 0.0 => Quantisation::Known(*q),
            _ => {
                errors.push(ParamError::new(
                    "quantisation",
                    "use \"fit\", \"pulse_weight\" or a quantisation noise Q > 0 in arcsec",
                ));
                Quantisation::Fit
            }
        };
        if quantisation != Quantisation::Fit && !terms[0] {
            errors.push(ParamError::new(
                "quantisation",
                "a known quantisation needs the term Q in `terms`",
            ));
        }
        let lost_samples = match p.lost_samples.as_str() {
            "remove" => LostSamples::Remove,
            "report" => LostSamples::Report,
            other => {
                errors.push(ParamError::new(
                    "lost_samples",
                    format!("use \"remove\" or \"report\", found \"{other}\""),
                ));
                LostSamples::Remove
            }
        };
        if !errors.is_empty() {
            return Err(errors);
        }
        let options = FitOptions {
            terms,
            tau_min: p.tau_min,
            tau_max: p.tau_max,
            weighting: match p.weighting {
                WeightingParam::Model => Weighting::ModelEdf,
                WeightingParam::Unweighted => Weighting::Unweighted,
            },
            quantisation_floor: floor,
            min_z_extra: p.significance,
            ..FitOptions::default()
        };
        Ok(Box::new(AllanFitStage {
            options,
            quantisation,
            lost_samples,
        }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct AllanFitStage {
    options: FitOptions,
    quantisation: Quantisation,
    lost_samples: LostSamples,
}

fn main_schema(with_gaps: bool) -> SchemaRef {
    let mut fields = vec![Field::new("channel", DataType::Utf8, false)];
    for (n, u) in TERM_NAMES.iter().zip(TERM_UNITS) {
        fields.push(field(n, DataType::Float64, Some(u)));
    }
    for (n, u) in TERM_NAMES.iter().zip(TERM_UNITS) {
        fields.push(field(&format!("{n}_err"), DataType::Float64, Some(u)));
    }
    fields.extend([
        Field::new("chi2", DataType::Float64, false),
        Field::new("dof", DataType::UInt64, false),
        Field::new("n_points", DataType::UInt64, false),
        field("tau_min", DataType::Float64, Some("s")),
        field("tau_max", DataType::Float64, Some("s")),
        Field::new("floor", DataType::Float64, false),
        Field::new("weighting", DataType::Utf8, false),
        Field::new("chi2_dof", DataType::Float64, false),
        Field::new("p_value", DataType::Float64, false),
        Field::new("quality", DataType::Utf8, false),
        Field::new("quantisation_source", DataType::Utf8, false),
    ]);
    if with_gaps {
        fields.extend([
            field("N_measured", DataType::Float64, Some(TERM_UNITS[1])),
            field("N_gap", DataType::Float64, Some(TERM_UNITS[1])),
            field("N_gap_err", DataType::Float64, Some(TERM_UNITS[1])),
            Field::new("lost_samples", DataType::Utf8, false),
        ]);
    }
    Arc::new(Schema::new(fields))
}

fn curve_schema(unit: &str) -> SchemaRef {
    let mut fields = vec![
        Field::new("channel", DataType::Utf8, false),
        field("tau", DataType::Float64, Some("s")),
        field("adev", DataType::Float64, Some(unit)),
        field("adev_fit", DataType::Float64, Some(unit)),
    ];
    for n in TERM_NAMES {
        fields.push(field(&format!("adev_{n}"), DataType::Float64, Some(unit)));
    }
    Arc::new(Schema::new(fields))
}

/// The gaps input: per channel (the `steps` table) or one count for all (the `main` table).
#[derive(Debug, Clone)]
enum GapTable {
    /// `gaps` and `duration_s` of the `main` table: every step uniform.
    Uniform { gaps: u64, duration_s: f64 },
    /// Per channel: gaps, duration, sum of E[s^2] and its standard deviation (pulse^2).
    PerChannel(HashMap<String, GapSteps>),
}

#[derive(Debug, Clone, Copy)]
struct GapSteps {
    gaps: u64,
    duration_s: f64,
    sum: f64,
    sum_std: f64,
}

impl GapTable {
    /// Which kind of gaps table the schema is, or why it is neither.
    fn kind_of(schema: &Schema) -> Result<bool, PlanError> {
        let has = |c: &str| schema.field_with_name(c).is_ok();
        let per_channel = has("channel") && has("step_var_sum");
        let cols: &[(&str, DataType)] = if per_channel {
            &[
                ("channel", DataType::Utf8),
                ("gaps", DataType::UInt64),
                ("duration_s", DataType::Float64),
                ("step_var_sum", DataType::Float64),
                ("step_var_sum_std", DataType::Float64),
            ]
        } else {
            &[
                ("gaps", DataType::UInt64),
                ("duration_s", DataType::Float64),
            ]
        };
        let errors: Vec<PlanError> = cols
            .iter()
            .filter_map(|(c, t)| require_column(schema, c, std::slice::from_ref(t), None).err())
            .map(|e| {
                PlanError::invalid(format!(
                    "second input (the `gaps` stage's `steps` or `main` table): {e}"
                ))
            })
            .collect();
        PlanError::collect(errors)?;
        Ok(per_channel)
    }

    fn read(table: &Table) -> Result<Self, StageError> {
        let per_channel =
            Self::kind_of(table.schema()).map_err(|e| StageError::Internal(e.to_string()))?;
        let batch = table.to_batch()?;
        let u64s = |c: &str| {
            batch
                .column_by_name(c)
                .expect("planned")
                .as_primitive::<UInt64Type>()
                .clone()
        };
        let f64s = |c: &str| {
            batch
                .column_by_name(c)
                .expect("planned")
                .as_primitive::<Float64Type>()
                .clone()
        };
        let (gaps, duration) = (u64s("gaps"), f64s("duration_s"));
        if !per_channel {
            if batch.num_rows() != 1 {
                return Err(StageError::data(format!(
                    "the gaps table (second input) has {} rows; the `gaps` stage's main table has one",
                    batch.num_rows()
                )));
            }
            return Ok(Self::Uniform {
                gaps: gaps.value(0),
                duration_s: duration.value(0),
            });
        }
        let channel = batch
            .column_by_name("channel")
            .expect("planned")
            .as_string::<i32>()
            .clone();
        let (sum, std) = (f64s("step_var_sum"), f64s("step_var_sum_std"));
        Ok(Self::PerChannel(
            (0..batch.num_rows())
                .map(|i| {
                    (
                        channel.value(i).to_owned(),
                        GapSteps {
                            gaps: gaps.value(i),
                            duration_s: duration.value(i),
                            sum: sum.value(i),
                            sum_std: std.value(i),
                        },
                    )
                })
                .collect(),
        ))
    }

    /// The steps of one channel.
    fn steps(&self, channel: &str) -> Result<GapSteps, String> {
        match self {
            Self::Uniform { gaps, duration_s } => {
                let g = *gaps as f64;
                Ok(GapSteps {
                    gaps: *gaps,
                    duration_s: *duration_s,
                    sum: g * UNIFORM_STEP.mean_sq,
                    sum_std: (g * UNIFORM_STEP.var_sq).sqrt(),
                })
            }
            Self::PerChannel(m) => m.get(channel).copied().ok_or_else(|| {
                format!(
                    "channel `{channel}` is not in the gaps table (second input); list it in the `gaps` stage's `columns`"
                )
            }),
        }
    }
}

/// What a channel's fit came to, before its columns are laid out.
struct ChannelResult {
    name: String,
    taus: Vec<f64>,
    avar: Vec<f64>,
    /// The fit of the measured Allan variance (for the curve).
    measured: AllanFit,
    /// The figures reported: the measured fit, widened when poor, with the gap part removed.
    reported: AllanFit,
    quality: Option<FitQuality>,
    poor: bool,
    source: &'static str,
    check: Option<CounterCheck>,
    /// Held Q in arcsec, when it was held.
    held_q: Option<f64>,
    /// `N_measured, N_gap, N_gap_err` (deg/sqrt(h)) with the gaps input.
    gap: Option<(f64, f64, f64)>,
    /// Length of the rate series the Allan variances were computed from, s.
    series_s: f64,
    /// Warnings, in the order they arose.
    warnings: Vec<String>,
}

/// The inputs of one channel's fit.
struct ChannelData<'a> {
    name: &'a str,
    taus: Vec<f64>,
    ms: Vec<usize>,
    avar: Vec<f64>,
    n_samples: usize,
    tau0: f64,
    series_s: f64,
}

impl AllanFitStage {
    fn rate_unit(schema: &Schema) -> Result<(String, f64), PlanError> {
        let mut errors = Vec::new();
        for (c, t) in [
            ("channel", vec![DataType::Utf8]),
            ("tau", vec![DataType::Float64]),
            ("m", vec![DataType::UInt64]),
            ("n", vec![DataType::UInt64]),
            ("adev", vec![DataType::Float64]),
        ] {
            if let Err(e) = require_column(schema, c, &t, None) {
                errors.push(e);
            }
        }
        PlanError::collect(errors)?;
        let f = schema.field_with_name("adev").expect("checked");
        let unit = unit_of(f).unwrap_or("");
        match Unit::parse(unit) {
            Some(u) if u.kind == Kind::Rate => {
                Ok((u.name.to_owned(), factor(u.name, "deg/h").expect("rate")))
            }
            _ => Err(PlanError::WrongUnit {
                column: "adev".into(),
                found: if unit.is_empty() {
                    "(none)".into()
                } else {
                    unit.into()
                },
                expected: format!(
                    "an angular rate ({})",
                    Unit::names_of(Kind::Rate).join(", ")
                ),
            }),
        }
    }

    /// The p-value below which a fit is poor, for `channels` fits in one run.
    fn poor_level(channels: usize) -> f64 {
        1.0 - (1.0 - RUN_FALSE_WARNING).powf(1.0 / channels.max(1) as f64)
    }

    /// Fits one channel: the fit (Q held, tested, or fitted), its quality, the gap part.
    #[allow(clippy::too_many_lines)]
    fn fit_channel(
        &self,
        spectra: &SpectralCache,
        schema: &Schema,
        to_deg_h: f64,
        gaps: Option<&GapTable>,
        poor_level: f64,
        d: &ChannelData,
    ) -> Result<ChannelResult, StageError> {
        let name = d.name;
        let q_arcsec = match self.quantisation {
            Quantisation::Fit => None,
            Quantisation::Known(q) => Some(q),
            Quantisation::PulseWeight => Some(
                pulse_weight_arcsec(schema, name).ok_or_else(|| {
                    StageError::data(format!(
                        "channel `{name}`: `quantisation = \"pulse_weight\"` needs the channel's pulse weight (schema metadata `{QUANTUM_KEY_PREFIX}{name}`, written by `scale` when it converts pulses); give Q in arcsec instead"
                    ))
                })? / 12f64.sqrt(),
            ),
        };
        let fit_with = |options: &FitOptions| {
            fit_allan_cached(
                spectra,
                &d.taus,
                &d.ms,
                &d.avar,
                d.n_samples,
                d.tau0,
                options,
            )
            .map_err(|e| StageError::data(format!("channel `{name}`: {e}")))
        };
        let mut warnings = Vec::new();
        let mut options = self.options.clone();
        let mut source = match self.quantisation {
            Quantisation::Fit => "estimated",
            Quantisation::PulseWeight => "pulse_weight",
            Quantisation::Known(_) => "given",
        };
        if let Some(q) = q_arcsec {
            // Q = sqrt(A_-2 / 3) in arcsec for a rate in deg/h and tau in s.
            options.fixed[0] = Some(3.0 * q * q / (to_deg_h * to_deg_h));
        }
        let mut fit = fit_with(&options)?;
        let mut check = None;
        if let Some(q) = q_arcsec {
            check = check_counter_quantisation(
                spectra,
                &d.taus,
                &d.ms,
                &d.avar,
                d.n_samples,
                d.tau0,
                &fit,
            );
            if let Some(c) = check.filter(CounterCheck::exceeds) {
                let held = if self.quantisation == Quantisation::PulseWeight {
                    format!("the counter's Q = w/sqrt(12) = {q:.3} arcsec")
                } else {
                    format!("the given Q = {q:.3} arcsec")
                };
                let mut free = options.clone();
                free.fixed[0] = None;
                let why = if c.exceeds_allowance() {
                    format!(
                        "beyond the {:.2} a counter at a constant rate can reach there, plus {Z_TEST} sigma ({:.2})",
                        1.0 + c.allowance,
                        c.limit,
                    )
                } else {
                    format!(
                        "and alike at every octave (mean ratio beyond {:.2}, {:.0} % one-sided, from their spread: standard error {:.3}), where a counter's departures alternate between octaves",
                        c.alike_limit,
                        100.0 * ALIKE_LEVEL,
                        c.spread_std,
                    )
                };
                let what = format!(
                    "channel `{name}`: the Allan variance at tau {} s is {:.2} times {held} (measured Q {:.3} arcsec), {why}: more white angle noise than the counter makes (turntable jitter?)",
                    fmt_range(c.tau_range),
                    c.ratio,
                    c.measured_q(q),
                );
                match fit_with(&free) {
                    Ok(f) => {
                        let nt = noise_terms(&f, to_deg_h);
                        warnings.push(format!(
                            "{what}; Q is fitted instead (Q = {:.3} +- {:.3} arcsec) and N's uncertainty is that fit's",
                            nt.q, nt.q_err
                        ));
                        fit = f;
                        source = "estimated";
                    }
                    Err(e) => warnings.push(format!(
                        "{what}; Q could not be fitted instead ({e}), so N also holds that noise: read it as an upper bound"
                    )),
                }
            }
        }
        let measured = fit.clone();
        let quality = fit.quality;
        let poor = quality.is_some_and(|q| q.p_value < poor_level);
        if let Some(qf) = quality.filter(|_| poor) {
            let b = qf.chi2_per_dof();
            let (lo, hi) = fit.tau_used;
            let widened = if b > 1.0 {
                for row in &mut fit.cov {
                    for v in row.iter_mut() {
                        *v *= b;
                    }
                }
                for v in &mut fit.free_var {
                    *v *= b;
                }
                format!(
                    "its uncertainties are widened by the Birge ratio {:.2}",
                    b.sqrt()
                )
            } else {
                "its uncertainties are kept (chi2/dof <= 1)".to_owned()
            };
            warnings.push(format!(
                "channel `{name}`: poor fit at tau {} s: chi2/dof = {:.2} on {} degrees of freedom, p = {:.2e} (poor below {:.4}): the model does not describe the Allan deviation there; {widened}",
                fmt_range((lo, hi)),
                b,
                qf.dof,
                qf.p_value,
                poor_level,
            ));
        }
        let mut gap = None;
        if let Some(g) = gaps {
            let n_measured = noise_terms(&fit, to_deg_h);
            let steps = g
                .steps(name)
                .map_err(|m| StageError::data(format!("channel `{name}`: {m}")))?;
            if steps.gaps == 0 {
                gap = Some((n_measured.n, 0.0, 0.0));
            } else {
                let w = pulse_weight_arcsec(schema, name).ok_or_else(|| {
                    StageError::data(format!(
                        "channel `{name}`: removing the lost samples' part of N needs the channel's pulse weight (schema metadata `{QUANTUM_KEY_PREFIX}{name}`, written by `scale` when it converts pulses)"
                    ))
                })?;
                if steps.duration_s.is_nan() || steps.duration_s <= 0.0 {
                    return Err(StageError::data(format!(
                        "channel `{name}`: the gaps table's duration is {} s",
                        steps.duration_s
                    )));
                }
                // A_gap = w^2 sum E[s^2] / T in (deg/h)^2 s (arcsec^2/s), then in fit units.
                let s2 = to_deg_h * to_deg_h;
                let mut part = w * w * steps.sum / steps.duration_s / s2;
                let mut part_std = w * w * steps.sum_std / steps.duration_s / s2;
                // White angle noise beyond the counter's (the quantisation test fired and Q
                // was fitted: table jitter) is an error of every reading too, and a lost row
                // leaves the difference of two of them, sigma_x^2 (e_b - e_a)^2 with
                // sigma_x^2 = Q_fit^2 - Q_counter^2: 2 sigma_x^2 for errors independent from
                // row to row, 0 for errors that a row does not change. Which, the rows do not
                // say (jitter of 20 ms correlation sampled every 5 ms is in between), so each
                // gap gets sigma_x^2 +- sigma_x^2 / sqrt(3), the whole interval [0, 2 sigma_x^2]
                // as a uniform, the same for every gap. (Without it, 1.75 arcsec of jitter and
                // 34 lost rows per hour left N 5 times the truth, 4.8 sigma.)
                let mut extra = 0.0;
                if let (Some(q_held), "estimated") = (q_arcsec, source) {
                    let q_fit = n_measured.q;
                    extra = (q_fit * q_fit - q_held * q_held).max(0.0);
                    if extra > 0.0 {
                        let per_gap = extra * steps.gaps as f64 / steps.duration_s / s2;
                        part += per_gap;
                        part_std = part_std.hypot(per_gap / 3f64.sqrt());
                    }
                }
                // N = sqrt(A_-1) / 60 (deg/h, s); delta-method error of the square root.
                let n_gap = (part * s2).sqrt() / 60.0;
                let n_gap_err = if part > 0.0 {
                    part_std * s2 / (2.0 * (part * s2).sqrt()) / 60.0
                } else {
                    0.0
                };
                gap = Some((n_measured.n, n_gap, n_gap_err));
                if extra > 0.0 {
                    warnings.push(format!(
                        "channel `{name}`: each of the {} lost rows also leaves the difference of two readings' white angle noise beyond the counter's ({:.3} arcsec rms): N_gap counts {:.3} arcsec^2 per gap, +- {:.3} (anywhere from 0 to twice that, as the noise's correlation from row to row decides)",
                        steps.gaps,
                        extra.sqrt(),
                        extra,
                        extra / 3f64.sqrt(),
                    ));
                }
                if self.lost_samples == LostSamples::Remove {
                    fit = remove_white_rate_part(&fit, part, part_std * part_std);
                    if let Some(w) = weak_remainder(name, &fit, n_measured.n, n_gap, to_deg_h) {
                        warnings.push(w);
                    }
                }
            }
        }
        Ok(ChannelResult {
            name: name.to_owned(),
            taus: d.taus.clone(),
            avar: d.avar.clone(),
            measured,
            reported: fit,
            quality,
            poor,
            source,
            check,
            held_q: q_arcsec,
            gap,
            series_s: d.series_s,
            warnings,
        })
    }
}

/// Standard deviations of `N^2` from zero below which what is left of N after removing the
/// gaps' part is a weak figure (see [`weak_remainder`]).
const WEAK_REMAINDER_Z: f64 = 3.0;

/// A warning when the `N^2` left after removing the gaps' part is within
/// [`WEAK_REMAINDER_Z`] of its standard deviations from zero. N is then the square root of a
/// small difference of two large figures: `N +- N_err` (the linearised error of the square
/// root) understates how far down it can be, so the warning gives the interval of N that the
/// 3-sigma interval of `N^2` maps to. (On the randomized study a record with 2.6 arcsec pulses
/// and 60 lost rows per hour had 81 % of `N_measured` in the gaps' part and N 3.3 linearised
/// sigmas above the truth, inside this interval.)
pub(crate) fn weak_remainder(
    name: &str,
    fit: &AllanFit,
    n_measured: f64,
    n_gap: f64,
    to_deg_h: f64,
) -> Option<String> {
    let a = fit.coeffs[1];
    let var = if fit.active[1] {
        fit.cov[1][1]
    } else {
        fit.free_var[1]
    };
    let sd = var.max(0.0).sqrt();
    if sd.is_nan() || sd <= 0.0 || a > WEAK_REMAINDER_Z * sd {
        return None;
    }
    // N = sqrt(A_-1) / 60 with A_-1 in (deg/h)^2 s.
    let n_of = |x: f64| (x.max(0.0) * to_deg_h * to_deg_h).sqrt() / 60.0;
    Some(format!(
        "channel `{name}`: N = {:.3e} deg/sqrt(h) is what is left of N_measured = {:.3e} after the lost samples' part N_gap = {:.3e} is removed, and N^2 is only {:.1} of its standard deviations from 0: its +- N_err is a linearisation that understates how far down N can be; at 3 sigma N lies in [{:.3e}, {:.3e}] deg/sqrt(h)",
        n_of(a),
        n_measured,
        n_gap,
        a / sd,
        n_of(a - 3.0 * sd),
        n_of(a + 3.0 * sd),
    ))
}

/// A tau range for messages: `lo-hi`, or one tau.
fn fmt_range((lo, hi): (f64, f64)) -> String {
    if lo == hi {
        fmt_tau(lo)
    } else {
        format!("{}-{}", fmt_tau(lo), fmt_tau(hi))
    }
}

/// A tau for messages: whole seconds when it is one.
fn fmt_tau(t: f64) -> String {
    if (t - t.round()).abs() < 1e-9 {
        format!("{t:.0}")
    } else {
        format!("{t:.3}")
    }
}

impl Stage for AllanFitStage {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let (unit, _) = Self::rate_unit(&inputs[0])?;
        let has_quanta = inputs[0]
            .metadata()
            .keys()
            .any(|k| k.starts_with(QUANTUM_KEY_PREFIX));
        // The channels are rows, known only when running; but a table without any quantum
        // cannot have the one asked for, which is worth saying before anything is read.
        if self.quantisation == Quantisation::PulseWeight && !has_quanta {
            return Err(PlanError::invalid(format!(
                "`quantisation = \"pulse_weight\"` needs the channels' pulse weights, and the input carries none (schema metadata `{QUANTUM_KEY_PREFIX}<channel>`, written by `scale` when it converts pulses); convert the counts with `scale`, or give Q in arcsec"
            ))
            .at_param(Some("quantisation")));
        }
        let with_gaps = inputs.len() > 1;
        if with_gaps {
            GapTable::kind_of(&inputs[1])?;
            if !has_quanta {
                return Err(PlanError::invalid(format!(
                    "the lost samples' part of N needs the channels' pulse weights, and the first input carries none (schema metadata `{QUANTUM_KEY_PREFIX}<channel>`, written by `scale` when it converts pulses)"
                )));
            }
        }
        Ok(StagePlan::new(vec![main_schema(with_gaps), curve_schema(&unit)]).whole_series())
    }

    #[allow(clippy::too_many_lines)]
    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = &inputs[0];
        let (unit, to_deg_h) =
            Self::rate_unit(input.schema()).map_err(|e| StageError::Internal(e.to_string()))?;
        let gaps = inputs.get(1).map(GapTable::read).transpose()?;
        let batch = input.to_batch()?;
        let channel = batch
            .column_by_name("channel")
            .expect("planned")
            .as_string::<i32>()
            .clone();
        let tau = batch
            .column_by_name("tau")
            .expect("planned")
            .as_primitive::<Float64Type>()
            .clone();
        let m = batch
            .column_by_name("m")
            .expect("planned")
            .as_primitive::<UInt64Type>()
            .clone();
        let n = batch
            .column_by_name("n")
            .expect("planned")
            .as_primitive::<UInt64Type>()
            .clone();
        let adev = batch
            .column_by_name("adev")
            .expect("planned")
            .as_primitive::<Float64Type>()
            .clone();

        // Channels in order of first appearance.
        let mut names: Vec<String> = Vec::new();
        for i in 0..channel.len() {
            let c = channel.value(i);
            if !names.iter().any(|x| x == c) {
                names.push(c.to_owned());
            }
        }
        let poor_level = Self::poor_level(names.len());
        // Channels are independent fits: one task each, gathered in channel order (so the
        // first failing channel is the one reported).
        // Channels fitted at the same taus share one covariance model.
        let spectra = SpectralCache::default();
        let fits: Vec<Result<ChannelResult, StageError>> = names
            .par_iter()
            .map(|name| {
                let rows: Vec<usize> = (0..channel.len())
                    .filter(|&i| channel.value(i) == name)
                    .collect();
                let first = rows[0];
                let tau0 = tau.value(first) / m.value(first) as f64;
                // n terms = phase points - 2m; rate samples = phase points - 1.
                let n_samples = (n.value(first) + 2 * m.value(first)).saturating_sub(1) as usize;
                let data = ChannelData {
                    name,
                    taus: rows.iter().map(|&i| tau.value(i)).collect(),
                    ms: rows.iter().map(|&i| m.value(i) as usize).collect(),
                    avar: rows
                        .iter()
                        .map(|&i| adev.value(i) * adev.value(i))
                        .collect(),
                    n_samples,
                    tau0,
                    series_s: n_samples as f64 * tau0,
                };
                self.fit_channel(
                    &spectra,
                    input.schema(),
                    to_deg_h,
                    gaps.as_ref(),
                    poor_level,
                    &data,
                )
            })
            .collect();
        let mut results = Vec::with_capacity(fits.len());
        for f in fits {
            results.push(f?);
        }
        for r in &results {
            for w in &r.warnings {
                ctx.warn(w.clone());
            }
        }
        let passed: Vec<String> = results
            .iter()
            .filter_map(|r| {
                r.check.filter(|c| !c.exceeds()).map(|c| {
                    format!(
                        "`{}` {:.2} (limit {:.2}, alike {:.2})",
                        r.name, c.ratio, c.limit, c.alike_limit
                    )
                })
            })
            .collect();
        if !passed.is_empty() {
            ctx.note(format!(
                "Q held; the short taus agree with it (mean ratio of the Allan variance to 3Q^2/tau^2): {}",
                passed.join(", ")
            ));
        }
        let untested: Vec<&str> = results
            .iter()
            .filter(|r| r.held_q.is_some() && r.check.is_none())
            .map(|r| r.name.as_str())
            .collect();
        if !untested.is_empty() {
            ctx.note(format!(
                "Q held but not tested on {}: no Allan point below the fit range where the quantisation dominates",
                untested.join(", ")
            ));
        }
        if let (Some(g), Some(r)) = (&gaps, results.first())
            && let Ok(steps) = g.steps(&r.name)
            && (steps.duration_s / r.series_s - 1.0).abs() > 0.1
        {
            ctx.note(format!(
                "the gaps table covers {:.0} s, the Allan series {:.0} s: the gaps' rate is taken from the gaps table; give `gaps` the table the Allan series is made of",
                steps.duration_s, r.series_s
            ));
        }

        let main = self.main_table(&results, to_deg_h, gaps.is_some(), ctx.batch_rows)?;

        let mut curve: Vec<(&str, f64, f64, AllanFitCoeffs)> = Vec::new();
        for r in &results {
            for (k, &t) in r.taus.iter().enumerate() {
                curve.push((r.name.as_str(), t, r.avar[k].sqrt(), r.measured.coeffs));
            }
        }
        let mut ccols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(curve.iter().map(|r| r.0))),
            f64_array(curve.iter().map(|r| r.1).collect()),
            f64_array(curve.iter().map(|r| r.2).collect()),
            f64_array(curve.iter().map(|r| model_avar(&r.3, r.1).sqrt()).collect()),
        ];
        for (j, &p) in POWERS.iter().enumerate() {
            ccols.push(f64_array(
                curve
                    .iter()
                    .map(|r| (r.3[j] * r.1.powi(p)).sqrt())
                    .collect(),
            ));
        }
        let curve = Table::from_columns(curve_schema(&unit), &ccols, ctx.batch_rows)?;
        Ok(vec![main, curve])
    }
}

impl AllanFitStage {
    /// The `main` output of the channels' results.
    fn main_table(
        &self,
        results: &[ChannelResult],
        to_deg_h: f64,
        with_gaps: bool,
        batch_rows: usize,
    ) -> Result<Table, StageError> {
        let terms: Vec<_> = results
            .iter()
            .map(|r| {
                let mut t = noise_terms(&r.reported, to_deg_h);
                if self.lost_samples == LostSamples::Report
                    && let Some((_, n_gap, _)) = r.gap
                {
                    t.n_err = t.n_err.hypot(n_gap);
                }
                t
            })
            .collect();
        let pick = |f: fn(&crate::kernels::allan_fit::NoiseTerms) -> f64| {
            f64_array(terms.iter().map(f).collect())
        };
        let mut cols: Vec<ArrayRef> = vec![Arc::new(StringArray::from_iter_values(
            results.iter().map(|r| r.name.as_str()),
        ))];
        cols.extend([
            pick(|t| t.q),
            pick(|t| t.n),
            pick(|t| t.b),
            pick(|t| t.k),
            pick(|t| t.r),
        ]);
        cols.extend([
            pick(|t| t.q_err),
            pick(|t| t.n_err),
            pick(|t| t.b_err),
            pick(|t| t.k_err),
            pick(|t| t.r_err),
        ]);
        let fits: Vec<&AllanFit> = results.iter().map(|r| &r.measured).collect();
        cols.push(f64_array(fits.iter().map(|f| f.chi2).collect()));
        cols.push(Arc::new(UInt64Array::from_iter_values(
            fits.iter().map(|f| f.dof as u64),
        )));
        cols.push(Arc::new(UInt64Array::from_iter_values(
            fits.iter().map(|f| f.n_points as u64),
        )));
        cols.push(f64_array(fits.iter().map(|f| f.tau_used.0).collect()));
        cols.push(f64_array(fits.iter().map(|f| f.tau_used.1).collect()));
        cols.push(f64_array(fits.iter().map(|f| f.floor).collect()));
        let label = match self.options.weighting {
            Weighting::ModelEdf => "model",
            Weighting::Unweighted => "unweighted (diagnostic)",
        };
        cols.push(Arc::new(StringArray::from_iter_values(
            results.iter().map(|_| label),
        )));
        cols.push(f64_array(
            results
                .iter()
                .map(|r| r.quality.map_or(f64::NAN, |q| q.chi2_per_dof()))
                .collect(),
        ));
        cols.push(f64_array(
            results
                .iter()
                .map(|r| r.quality.map_or(f64::NAN, |q| q.p_value))
                .collect(),
        ));
        cols.push(Arc::new(StringArray::from_iter_values(results.iter().map(
            |r| match r.quality {
                _ if r.poor => "poor",
                Some(q) if q.dof > 0 => "good",
                _ => "untested",
            },
        ))));
        cols.push(Arc::new(StringArray::from_iter_values(
            results.iter().map(|r| r.source),
        )));
        if with_gaps {
            let gap = |k: usize| {
                f64_array(
                    results
                        .iter()
                        .map(|r| {
                            r.gap.map_or(f64::NAN, |g| match k {
                                0 => g.0,
                                1 => g.1,
                                _ => g.2,
                            })
                        })
                        .collect(),
                )
            };
            cols.extend([gap(0), gap(1), gap(2)]);
            let mode = match self.lost_samples {
                LostSamples::Remove => "removed",
                LostSamples::Report => "reported",
            };
            cols.push(Arc::new(StringArray::from_iter_values(
                results.iter().map(|_| mode),
            )));
        }
        Ok(Table::from_columns(
            main_schema(with_gaps),
            &cols,
            batch_rows,
        )?)
    }
}

type AllanFitCoeffs = [f64; 5];

/// Prefix of the schema metadata key that carries a channel's angle quantum (its pulse weight).
pub const QUANTUM_KEY_PREFIX: &str = "quantum_arcsec.";

/// The pulse weight of `channel` from schema metadata, arcsec.
fn pulse_weight_arcsec(schema: &Schema, channel: &str) -> Option<f64> {
    schema
        .metadata()
        .get(&format!("{QUANTUM_KEY_PREFIX}{channel}"))
        .and_then(|v| v.trim().parse::<f64>().ok())
        .filter(|w| w.is_finite() && *w > 0.0)
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    use sagnac_engine::schema::SAMPLE_RATE_KEY;

    use crate::signal::test_stage::run_stage;

    use super::*;

    /// The first output of a stage run on `input` (the shared test runner, which also checks
    /// the outputs against the plan).
    fn run_one<P: serde::de::DeserializeOwned + 'static>(
        factory: &TypedFactory<P>,
        params: &str,
        input: &Table,
    ) -> Result<Table, String> {
        run_stage(factory, params, std::slice::from_ref(input)).map(|(mut out, _)| out.remove(0))
    }

    /// An `allan` table of a 1 Hz rate series (deg/h) with or without the channel's quantum.
    fn adev(quantum: Option<&str>) -> Table {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // White rate noise of N = 0.001 deg/sqrt(h) (0.06 deg/h at 1 s) plus white angle noise.
        let n = 20_000;
        let angle: Vec<f64> = (0..=n)
            .map(|_| {
                let v: f64 = StandardNormal.sample(&mut rng);
                0.3 * v
            })
            .collect::<Vec<f64>>();
        let rate: Vec<f64> = (0..n)
            .map(|k| {
                let w: f64 = StandardNormal.sample(&mut rng);
                0.06 * w + angle[k + 1] - angle[k]
            })
            .collect();
        let mut md = HashMap::from([(SAMPLE_RATE_KEY.to_owned(), "1".to_owned())]);
        if let Some(q) = quantum {
            md.insert(format!("{QUANTUM_KEY_PREFIX}g"), q.to_owned());
        }
        let schema = Arc::new(Schema::new_with_metadata(
            vec![field("g", DataType::Float64, Some("deg/h"))],
            md,
        ));
        let t = Table::from_columns(schema, &[f64_array(rate)], 4096).unwrap();
        run_one(
            &crate::noise::allan::factory(),
            "columns = [\"g\"]\ntaus = \"octave\"",
            &t,
        )
        .unwrap()
    }

    #[test]
    fn the_pulse_weight_gives_the_quantisation_and_its_absence_is_an_error() {
        let table = adev(Some("1.2"));
        assert!(
            table
                .schema()
                .metadata()
                .contains_key(&format!("{QUANTUM_KEY_PREFIX}g")),
            "allan keeps the channel's quantum"
        );
        let fit = run_one(
            &factory(),
            "terms = [\"Q\", \"N\"]\nquantisation = \"pulse_weight\"",
            &table,
        )
        .unwrap();
        let q = fit.f64_values("Q").unwrap()[0];
        assert!((q - 1.2 / 12f64.sqrt()).abs() < 1e-12, "Q = {q}");
        assert_eq!(fit.f64_values("Q_err").unwrap()[0], 0.0);
        let n = fit.f64_values("N").unwrap()[0];
        let n_err = fit.f64_values("N_err").unwrap()[0];
        assert!(
            n_err > 0.0 && (n - 0.001).abs() < 4.0 * n_err,
            "N = {n} +- {n_err}"
        );
        // A known number works without metadata; without any quantum the plan already refuses.
        let known = run_one(&factory(), "quantisation = 0.3", &adev(None)).unwrap();
        assert!((known.f64_values("Q").unwrap()[0] - 0.3).abs() < 1e-12);
        let e = run_one(&factory(), "quantisation = \"pulse_weight\"", &adev(None)).unwrap_err();
        assert!(e.contains("quantum_arcsec.") && e.contains("scale"), "{e}");
        assert!(
            e.contains("at Some(\"quantisation\")"),
            "found while planning: {e}"
        );
        let e = run_one(&factory(), "quantisation = \"exact\"", &adev(None)).unwrap_err();
        assert!(e.contains("pulse_weight"), "{e}");
    }
}
