//! `spectrum`: which rotation harmonics the gyro outputs carry (methods.md section 5).

use std::sync::Arc;

use arrow::array::{ArrayRef, BooleanArray, Float64Array, StringArray, UInt32Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use rayon::prelude::*;
use sagnac_engine::schema::{field, require_column, sample_rate};
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use crate::columns::common_unit;
use crate::kernels::angle::interval_centred;
use crate::kernels::spectrum::{
    AmplitudeSpectrum, HarmonicSpectrum, concatenated_harmonics, median, resample_revolution,
};
use crate::signal::revolution::{REVOLUTION, THETA};
use crate::signal::revolution_rows::{RevolutionRows, RevolutionSpan, revolution_rows};

/// How a harmonic is judged present.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rule {
    /// Bin `R k` of the `R` revolutions laid end to end above `threshold` x the noise floor
    /// next to it (the noise of `R` revolutions, and blue quantisation noise measured where it
    /// matters).
    #[default]
    Concatenated,
    /// The paper's rule: above `threshold` x the median harmonic amplitude of one revolution in
    /// at least `min_revolutions` of the `R` revolutions.
    EveryRevolution,
}

impl Rule {
    /// The name a recipe gives the rule (`rule = "..."`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Concatenated => "concatenated",
            Self::EveryRevolution => "every_revolution",
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpectrumParams {
    pub columns: Vec<String>,
    #[serde(default = "default_revolutions")]
    pub revolutions: usize,
    #[serde(default)]
    pub start_revolution: Option<u32>,
    #[serde(default = "default_points")]
    pub points_per_revolution: usize,
    #[serde(default = "default_kmax")]
    pub k_max: usize,
    #[serde(default = "default_threshold")]
    pub threshold: f64,
    #[serde(default)]
    pub rule: Rule,
    #[serde(default)]
    pub min_revolutions: Option<usize>,
    #[serde(default = "default_max")]
    pub max_harmonics: usize,
    #[serde(default = "default_time")]
    pub time: String,
}

fn default_revolutions() -> usize {
    20
}
fn default_points() -> usize {
    1024
}
fn default_kmax() -> usize {
    50
}
fn default_threshold() -> f64 {
    5.0
}
fn default_max() -> usize {
    9
}
fn default_time() -> String {
    "time".into()
}

pub fn factory() -> TypedFactory<SpectrumParams> {
    let doc = StageDoc {
        kind: "spectrum".into(),
        summary: "Amplitude spectrum of R whole revolutions per channel, resampled in the angle domain so that harmonic k of the rotation is an exact bin, and the harmonics judged present (at most `max_harmonics`, the strongest first).".into(),
        params: vec![
            ParamDoc::required("columns", "[string]", "rate columns to analyse"),
            ParamDoc::optional("revolutions", "integer", "20", "R, the revolutions analysed"),
            ParamDoc::optional("start_revolution", "integer", "the first of R revolutions at steady rate (within 1 % of the median)", "first revolution analysed"),
            ParamDoc::optional("points_per_revolution", "integer", "1024", "M, uniform angles per revolution (linear interpolation)"),
            ParamDoc::optional("k_max", "integer", "50", "highest harmonic examined"),
            ParamDoc::optional("threshold", "float", "5.0", "eta: a harmonic must exceed eta x the noise floor"),
            ParamDoc::optional("rule", "\"concatenated\" | \"every_revolution\"", "\"concatenated\"", "concatenated: bin R k of the R revolutions against the median of the bins around it; every_revolution: the paper's rule, against the median harmonic of each revolution in at least `min_revolutions` of them"),
            ParamDoc::optional("min_revolutions", "integer", "R", "q, for rule = every_revolution"),
            ParamDoc::optional("max_harmonics", "integer", "9", "at most this many harmonics are selected per channel (the paper found 9)"),
            ParamDoc::optional("time", "string", "\"time\"", "time column"),
        ],
        inputs: vec![PortDoc::new("in", "the output of `revolution` (needs `revolution`, `theta`, time and the columns)")],
        optional_inputs: 0,
        outputs: vec![PortDoc::new(
            "main",
            "`channel, k, frequency_hz, amplitude, threshold, revolutions_above, selected` for k = 1..k_max; amplitude and threshold in the column's unit (amplitude of A sin(k theta + phase)); revolutions_above counts the single revolutions above the paper's per-revolution threshold",
        )],
        example: "[stages.spectrum]\ntype = \"spectrum\"\ninputs = [\"revolution\"]\nparams = { columns = [\"gyro_x\", \"gyro_y\", \"gyro_z\"], revolutions = 20 }\n".into(),
    };
    TypedFactory::new(doc, |p: SpectrumParams, _ctx: &CreateCtx| {
        let mut errors = Vec::new();
        if p.revolutions < 2 {
            errors.push(ParamError::new(
                "revolutions",
                "must be at least 2 (the noise floor lies between the harmonic bins)",
            ));
        }
        if p.points_per_revolution < 8 {
            errors.push(ParamError::new(
                "points_per_revolution",
                "must be at least 8",
            ));
        }
        if p.k_max == 0 || 2 * p.k_max >= p.points_per_revolution {
            errors.push(ParamError::new(
                "k_max",
                "must be at least 1 and below half of points_per_revolution",
            ));
        }
        if !(p.threshold.is_finite() && p.threshold > 0.0) {
            errors.push(ParamError::new("threshold", "must be a positive number"));
        }
        if let Some(q) = p.min_revolutions
            && (q == 0 || q > p.revolutions)
        {
            errors.push(ParamError::new(
                "min_revolutions",
                format!("must be between 1 and revolutions ({})", p.revolutions),
            ));
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(Spectrum { params: p }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct Spectrum {
    params: SpectrumParams,
}

fn spectrum_schema(unit: Option<&str>) -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("channel", DataType::Utf8, false),
        Field::new("k", DataType::UInt32, false),
        field("frequency_hz", DataType::Float64, Some("Hz")),
        field("amplitude", DataType::Float64, unit),
        field("threshold", DataType::Float64, unit),
        Field::new("revolutions_above", DataType::UInt32, false),
        Field::new("selected", DataType::Boolean, false),
    ]))
}

impl Spectrum {
    fn check(&self, schema: &Schema) -> Result<Option<String>, PlanError> {
        let mut errors = Vec::new();
        let unit = common_unit(schema, &self.params.columns, "columns", &mut errors);
        for (name, types) in [
            (REVOLUTION, &[DataType::UInt32][..]),
            (THETA, &[DataType::Float64][..]),
            (self.params.time.as_str(), &[DataType::Float64][..]),
        ] {
            if let Err(e) = require_column(schema, name, types, None) {
                errors.push(e);
            }
        }
        if sample_rate(schema).is_none() {
            errors.push(PlanError::invalid(
                "the input has no sample rate (schema metadata `sample_rate_hz`)",
            ));
        }
        PlanError::collect(errors)?;
        Ok(unit)
    }
}

impl Stage for Spectrum {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let unit = self.check(&inputs[0])?;
        let mut needs = self.params.columns.clone();
        needs.extend([
            REVOLUTION.to_owned(),
            THETA.to_owned(),
            self.params.time.clone(),
        ]);
        Ok(StagePlan::new(vec![spectrum_schema(unit.as_deref())])
            .needs(vec![Needs::Columns {
                columns: needs,
                passthrough: false,
            }])
            .whole_series())
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let input = &inputs[0];
        let unit = self
            .check(input.schema())
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let p = &self.params;
        let fs = sample_rate(input.schema()).expect("checked");
        let time = input.f64_values(&p.time)?;
        let rows = revolution_rows(input, REVOLUTION)?;
        let window = self.window(&rows, &time)?;
        let revs = &rows.revolutions[window.clone()];
        let f0 = revs.len() as f64 / revs.iter().map(|r| r.duration(&time)).sum::<f64>();
        // Only the analysed revolutions' rows are read, with the row before them, whose angle
        // the first row's interval centre needs as on the whole record.
        let first = revs[0].start_row.saturating_sub(1);
        let span = first..revs[revs.len() - 1].end_row;
        let theta = input.f64_range(THETA, span.clone())?;
        let mut phi = Vec::new();
        interval_centred(&theta, &time[span.clone()], 1.0 / fs, &mut phi);
        let local: Vec<RevolutionSpan> = revs
            .iter()
            .map(|r| RevolutionSpan {
                start_row: r.start_row - first,
                end_row: r.end_row - first,
                ..*r
            })
            .collect();
        let per_channel: Vec<Result<ChannelSpectrum, StageError>> = p
            .columns
            .par_iter()
            .map(|c| {
                let values = input.f64_range(c, span.clone())?;
                Ok(self.channel_spectrum(&local, &phi, &values))
            })
            .collect();
        let mut out = Output::default();
        for (c, s) in p.columns.iter().zip(per_channel) {
            let s = s?;
            out.push(c, &s, f0, self.select(&s));
        }
        ctx.note(format!(
            "spectrum of revolutions {}..{} ({} of {}), rule `{}`",
            rows.revolutions[window.start].index,
            rows.revolutions[window.end - 1].index,
            revs.len(),
            rows.revolutions.len(),
            p.rule.name()
        ));
        Ok(vec![out.table(unit.as_deref(), ctx.batch_rows)?])
    }
}

struct ChannelSpectrum {
    concatenated: HarmonicSpectrum,
    /// Per harmonic: single revolutions above `threshold` x their median harmonic.
    above: Vec<u32>,
    /// Median over revolutions of each revolution's median harmonic amplitude.
    per_revolution_floor: f64,
}

impl Spectrum {
    /// The revolutions analysed.
    fn window(
        &self,
        rows: &RevolutionRows,
        time: &[f64],
    ) -> Result<std::ops::Range<usize>, StageError> {
        let r = self.params.revolutions;
        let n = rows.revolutions.len();
        if n < r {
            return Err(StageError::data(format!(
                "the record has {n} complete revolutions; the spectrum needs {r} (parameter `revolutions`)"
            )));
        }
        if let Some(start) = self.params.start_revolution {
            let Some(i) = rows.revolutions.iter().position(|x| x.index == start) else {
                return Err(StageError::data(format!(
                    "revolution {start} (parameter `start_revolution`) is not in the record"
                )));
            };
            if i + r > n {
                return Err(StageError::data(format!(
                    "revolutions {start}.. have only {} complete revolutions; `revolutions` asks for {r}",
                    n - i
                )));
            }
            return Ok(i..i + r);
        }
        let durations: Vec<f64> = rows.revolutions.iter().map(|x| x.duration(time)).collect();
        let typical = median(&mut durations.clone());
        let steady: Vec<bool> = durations
            .iter()
            .map(|d| (d / typical - 1.0).abs() < 0.01)
            .collect();
        for start in 0..=n - r {
            if steady[start..start + r].iter().all(|&s| s) {
                return Ok(start..start + r);
            }
        }
        Err(StageError::data(format!(
            "no {r} consecutive revolutions at steady rate (within 1 % of the median revolution period); give `start_revolution`"
        )))
    }

    fn channel_spectrum(
        &self,
        revs: &[RevolutionSpan],
        phi: &[f64],
        values: &[f64],
    ) -> ChannelSpectrum {
        let p = &self.params;
        let m = p.points_per_revolution;
        let mut concatenated = vec![0.0; revs.len() * m];
        for (i, rev) in revs.iter().enumerate() {
            let (s, e) = (rev.start_row, rev.end_row);
            resample_revolution(
                &phi[s..e],
                &values[s..e],
                0.0,
                &mut concatenated[i * m..(i + 1) * m],
            );
        }
        let mut long = AmplitudeSpectrum::new(revs.len() * m);
        let mut scratch = Vec::new();
        let spectrum =
            concatenated_harmonics(&concatenated, revs.len(), p.k_max, &mut long, &mut scratch);
        let mut single = AmplitudeSpectrum::new(m);
        let mut amps = vec![0.0; p.k_max + 1];
        let mut above = vec![0_u32; p.k_max];
        let mut floors = Vec::with_capacity(revs.len());
        for i in 0..revs.len() {
            single.amplitudes(&concatenated[i * m..(i + 1) * m], &mut amps);
            let mut h = amps[1..].to_vec();
            let floor = median(&mut h);
            floors.push(floor);
            for (k, a) in amps[1..].iter().enumerate() {
                if *a > p.threshold * floor {
                    above[k] += 1;
                }
            }
        }
        ChannelSpectrum {
            concatenated: spectrum,
            above,
            per_revolution_floor: median(&mut floors),
        }
    }

    /// The threshold of each harmonic and whether it is selected.
    fn select(&self, s: &ChannelSpectrum) -> (Vec<f64>, Vec<bool>) {
        let p = &self.params;
        let q = p.min_revolutions.unwrap_or(p.revolutions);
        let (thresholds, candidate): (Vec<f64>, Vec<bool>) = (0..p.k_max)
            .map(|k| match p.rule {
                Rule::Concatenated => {
                    let t = p.threshold * s.concatenated.local_floor[k];
                    (t, s.concatenated.amplitude[k] > t)
                }
                Rule::EveryRevolution => (
                    p.threshold * s.per_revolution_floor,
                    s.above[k] as usize >= q,
                ),
            })
            .unzip();
        let mut order: Vec<usize> = (0..p.k_max).filter(|&k| candidate[k]).collect();
        order.sort_by(|&a, &b| {
            let ra = s.concatenated.amplitude[a] / thresholds[a];
            let rb = s.concatenated.amplitude[b] / thresholds[b];
            rb.total_cmp(&ra)
        });
        let mut selected = vec![false; p.k_max];
        for &k in order.iter().take(p.max_harmonics) {
            selected[k] = true;
        }
        (thresholds, selected)
    }
}

#[derive(Default)]
struct Output {
    channel: Vec<String>,
    k: Vec<u32>,
    frequency: Vec<f64>,
    amplitude: Vec<f64>,
    threshold: Vec<f64>,
    above: Vec<u32>,
    selected: Vec<bool>,
}

impl Output {
    fn push(
        &mut self,
        channel: &str,
        s: &ChannelSpectrum,
        f0: f64,
        (thr, sel): (Vec<f64>, Vec<bool>),
    ) {
        for k in 0..thr.len() {
            self.channel.push(channel.to_owned());
            self.k.push(u32::try_from(k + 1).unwrap_or(u32::MAX));
            self.frequency.push((k + 1) as f64 * f0);
            self.amplitude.push(s.concatenated.amplitude[k]);
            self.threshold.push(thr[k]);
            self.above.push(s.above[k]);
            self.selected.push(sel[k]);
        }
    }

    fn table(self, unit: Option<&str>, batch_rows: usize) -> Result<Table, StageError> {
        let columns: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from(self.channel)),
            Arc::new(UInt32Array::from(self.k)),
            Arc::new(Float64Array::from(self.frequency)),
            Arc::new(Float64Array::from(self.amplitude)),
            Arc::new(Float64Array::from(self.threshold)),
            Arc::new(UInt32Array::from(self.above)),
            Arc::new(BooleanArray::from(self.selected)),
        ];
        Ok(Table::from_columns(
            spectrum_schema(unit),
            &columns,
            batch_rows,
        )?)
    }
}

#[cfg(test)]
mod tests {
    use super::Rule;

    #[test]
    fn a_rule_is_named_as_a_recipe_spells_it() {
        #[derive(serde::Deserialize)]
        struct P {
            rule: Rule,
        }
        for rule in [Rule::Concatenated, Rule::EveryRevolution] {
            let p: P = toml::from_str(&format!("rule = \"{}\"", rule.name())).unwrap();
            assert_eq!(p.rule, rule);
        }
    }
}
