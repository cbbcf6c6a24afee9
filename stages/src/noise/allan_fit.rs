//! `allan_fit`: the 5-term Allan model (quantisation, ARW, bias instability, rate random walk,
//! rate ramp) fitted to an `allan` table per channel, by weighted non-negative least squares.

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
use crate::units::{Kind, Unit, factor};

const TERM_NAMES: [&str; 5] = ["Q", "N", "B", "K", "R"];
const TERM_UNITS: [&str; 5] = ["arcsec", "deg/sqrt(h)", "deg/h", "deg/h/sqrt(h)", "deg/h^2"];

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

/// How the quantisation term is obtained.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Quantisation {
    Fit,
    /// `Q = w / sqrt(12)` from each channel's pulse weight `w` (schema metadata).
    PulseWeight,
    /// Q in arcsec.
    Known(f64),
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
        summary: "5-term Allan model (Q, N, B, K, R) by weighted non-negative least squares, with honest 1-sigma errors.".into(),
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
                "fit: Q is estimated; pulse_weight: Q = w/sqrt(12) from each channel's pulse weight w (kept by `scale`), the quantisation of an ideal counter, so the short taus, where a counter's deterministic pattern departs from 3Q^2/tau^2, cannot bend N; a number: Q in arcsec",
            )
            .unit("arcsec"),
            ParamDoc::optional(
                "significance",
                "float",
                "2",
                "B, K, R terms below this many sigmas are dropped and the fit redone (0 = plain exact NNLS)",
            ),
        ],
        inputs: vec![PortDoc::new("in", "an `allan` table (`channel, tau, m, n, adev, ...`) in a rate unit")],
        optional_inputs: 0,
        outputs: vec![
            PortDoc::new(
                "main",
                "`channel, Q, N, B, K, R, Q_err, N_err, B_err, K_err, R_err` (arcsec, deg/sqrt(h), deg/h, deg/h/sqrt(h), deg/h^2; 1-sigma) plus fit diagnostics `chi2, dof, n_points, tau_min, tau_max, floor, weighting`",
            ),
            PortDoc::new(
                "curve",
                "`channel, tau, adev, adev_fit, adev_Q, adev_N, adev_B, adev_K, adev_R`: the measured deviation, the fitted curve and each term, for plots",
            ),
        ],
        example: "[stages.fit]\ntype = \"allan_fit\"\ninputs = [\"adev\"]\nparams = { terms = [\"Q\", \"N\", \"B\"] }\n".into(),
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
        }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct AllanFitStage {
    options: FitOptions,
    quantisation: Quantisation,
}

fn main_schema() -> SchemaRef {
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
    ]);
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
}

impl Stage for AllanFitStage {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let (unit, _) = Self::rate_unit(&inputs[0])?;
        // The channels are rows, known only when running; but a table without any quantum
        // cannot have the one asked for, which is worth saying before anything is read.
        if self.quantisation == Quantisation::PulseWeight
            && !inputs[0]
                .metadata()
                .keys()
                .any(|k| k.starts_with(QUANTUM_KEY_PREFIX))
        {
            return Err(PlanError::invalid(format!(
                "`quantisation = \"pulse_weight\"` needs the channels' pulse weights, and the input carries none (schema metadata `{QUANTUM_KEY_PREFIX}<channel>`, written by `scale` when it converts pulses); convert the counts with `scale`, or give Q in arcsec"
            ))
            .at_param(Some("quantisation")));
        }
        Ok(StagePlan::new(vec![main_schema(), curve_schema(&unit)]).whole_series())
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = &inputs[0];
        let (unit, to_deg_h) =
            Self::rate_unit(input.schema()).map_err(|e| StageError::Internal(e.to_string()))?;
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
        // Channels are independent fits: one task each, gathered in channel order (so the
        // first failing channel is the one reported).
        // Channels fitted at the same taus share one covariance model.
        let spectra = SpectralCache::default();
        let fits: Vec<Result<ChannelFit, StageError>> = names
            .par_iter()
            .map(|name| {
                let rows: Vec<usize> = (0..channel.len())
                    .filter(|&i| channel.value(i) == name)
                    .collect();
                let taus: Vec<f64> = rows.iter().map(|&i| tau.value(i)).collect();
                let ms: Vec<usize> = rows.iter().map(|&i| m.value(i) as usize).collect();
                let avar: Vec<f64> = rows
                    .iter()
                    .map(|&i| adev.value(i) * adev.value(i))
                    .collect();
                let first = rows[0];
                let tau0 = tau.value(first) / m.value(first) as f64;
                // n terms = phase points - 2m; rate samples = phase points - 1.
                let n_samples = (n.value(first) + 2 * m.value(first)).saturating_sub(1) as usize;
                let q_arcsec = match self.quantisation {
                    Quantisation::Fit => None,
                    Quantisation::Known(q) => Some(q),
                    Quantisation::PulseWeight => Some(
                        pulse_weight_arcsec(input.schema(), name).ok_or_else(|| {
                            StageError::data(format!(
                                "channel `{name}`: `quantisation = \"pulse_weight\"` needs the channel's pulse weight (schema metadata `{QUANTUM_KEY_PREFIX}{name}`, written by `scale` when it converts pulses); give Q in arcsec instead"
                            ))
                        })? / 12f64.sqrt(),
                    ),
                };
                let mut options = self.options.clone();
                if let Some(q) = q_arcsec {
                    // Q = sqrt(A_-2 / 3) in arcsec for a rate in deg/h and tau in s.
                    options.fixed[0] = Some(3.0 * q * q / (to_deg_h * to_deg_h));
                }
                let fit = fit_allan_cached(&spectra, &taus, &ms, &avar, n_samples, tau0, &options)
                    .map_err(|e| StageError::data(format!("channel `{name}`: {e}")))?;
                Ok((name.clone(), taus, avar, fit))
            })
            .collect();
        let mut main_rows: Vec<(String, AllanFit)> = Vec::new();
        let mut curve: Vec<(String, f64, f64, AllanFitCoeffs)> = Vec::new();
        for f in fits {
            let (name, taus, avar, fit) = f?;
            for (k, &t) in taus.iter().enumerate() {
                curve.push((name.clone(), t, avar[k].sqrt(), fit.coeffs));
            }
            main_rows.push((name, fit));
        }

        let terms: Vec<_> = main_rows
            .iter()
            .map(|(_, f)| noise_terms(f, to_deg_h))
            .collect();
        let pick = |f: fn(&crate::kernels::allan_fit::NoiseTerms) -> f64| {
            f64_array(terms.iter().map(f).collect())
        };
        let mut cols: Vec<ArrayRef> = vec![Arc::new(StringArray::from_iter_values(
            main_rows.iter().map(|r| r.0.as_str()),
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
        cols.push(f64_array(main_rows.iter().map(|r| r.1.chi2).collect()));
        cols.push(Arc::new(UInt64Array::from_iter_values(
            main_rows.iter().map(|r| r.1.dof as u64),
        )));
        cols.push(Arc::new(UInt64Array::from_iter_values(
            main_rows.iter().map(|r| r.1.n_points as u64),
        )));
        cols.push(f64_array(
            main_rows.iter().map(|r| r.1.tau_used.0).collect(),
        ));
        cols.push(f64_array(
            main_rows.iter().map(|r| r.1.tau_used.1).collect(),
        ));
        cols.push(f64_array(main_rows.iter().map(|r| r.1.floor).collect()));
        let label = match self.options.weighting {
            Weighting::ModelEdf => "model",
            Weighting::Unweighted => "unweighted (diagnostic)",
        };
        cols.push(Arc::new(StringArray::from_iter_values(
            main_rows.iter().map(|_| label),
        )));
        let main = Table::from_columns(main_schema(), &cols, ctx.batch_rows)?;

        let mut ccols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(
                curve.iter().map(|r| r.0.as_str()),
            )),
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

/// One channel's name, taus, Allan variances and fit.
type ChannelFit = (String, Vec<f64>, Vec<f64>, AllanFit);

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
