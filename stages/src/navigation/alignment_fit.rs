//! Stage `alignment_fit`: Eq. 19 (methods.md 8) fitted to the heading spread across runs at
//! several alignment times, from the `spread` stage's `samples` table
//! ([`crate::kernels::alignment_fit`]): the horizontal gyros' angle random walk `N` and the
//! "other factors" term `sigma_0`, in the additive, RSS and one-term forms, with
//! uncertainties from a bootstrap over the runs.
//!
//! The spreads at different T come from the same runs and are strongly correlated, so no
//! formula for independent points gives an honest uncertainty; the bootstrap resamples whole
//! runs (every T from the same resampled runs) and refits. Over 1000 simulated sets of 15
//! runs its mean `N_std` is 0.84 to 0.91 of the set-to-set scatter of N
//! (`alignment_fit_tests`): a bootstrap over so few runs is somewhat short, since it sees
//! their plug-in spread and their sample fourth moment.
//!
//! What one set of 15 runs at T = 12 to 40 min can tell (same study, `sigma_0 = 0`): the
//! one-term N is within 2 % of the truth on average (the -1.8 % of a 15-run sample std) with
//! 15 % scatter; the additive N is 19 % low with 27 % scatter and the RSS N 12 % low with
//! 22 %, since `1/sqrt(T)` spans a factor 1.83 only and N and `sigma_0` are nearly
//! confounded. The stage warns when that shows in the bootstrap.

use std::sync::Arc;

use arrow::array::{ArrayRef, StringArray};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sagnac_engine::schema::{NUMERIC, field, require_column, with_fields};
use sagnac_engine::table::f64_array;
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use super::setup::plan_latitude;
use crate::columns::unit_in;
use crate::estimation::spread::{SOURCE_TYPES, source_blocks, values};
use crate::kernels::alignment_fit::{Fit, Form, bootstrap, fit, model, regressor, stds};
use crate::units::{Kind, factor};

/// Fewest bootstrap replicates: the std of `B` replicates scatters by `1 / sqrt(2 B)`, 7 %
/// at 100.
const MIN_REPLICATES: usize = 100;

/// `|r|` of the bootstrap's additive N and `sigma_0` above which they are said not to be
/// separated: N's variance is then more than `1 / (1 - r^2) = 5` times what it would be with
/// `sigma_0` known.
pub(crate) const CONFOUNDED: f64 = 0.9;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlignmentFitParams {
    #[serde(default = "default_source")]
    pub source: String,
    #[serde(default)]
    pub time: Option<String>,
    #[serde(default)]
    pub value: Option<String>,
    #[serde(default)]
    pub latitude_deg: Option<f64>,
    #[serde(default = "default_bootstrap")]
    pub bootstrap: usize,
    #[serde(default = "default_seed")]
    pub seed: u64,
    #[serde(default = "default_curve_points")]
    pub curve_points: usize,
}

fn default_source() -> String {
    "source".into()
}
fn default_bootstrap() -> usize {
    2000
}
fn default_seed() -> u64 {
    19
}
fn default_curve_points() -> usize {
    200
}

pub fn factory() -> TypedFactory<AlignmentFitParams> {
    let doc = StageDoc {
        kind: "alignment_fit".into(),
        summary: "Eq. 19 (methods.md 8) fitted to the heading spread across runs at several alignment times T, from `spread.samples`: N (deg/sqrt(h)) and sigma_0 (arcsec) of the additive form sigma = N/(Omega_ie cos L sqrt(T)) + sigma_0, the RSS form sigma^2 = (N/(Omega_ie cos L sqrt(T)))^2 + sigma_0^2 and the one-term form sigma_0 = 0; N, sigma_0 >= 0; equal relative weights iterated from the model (fixed weights from the observed spreads would favour points that scattered low); 1-sigma errors from a bootstrap over the runs, since the spreads at different T come from the same runs.".into(),
        params: vec![
            ParamDoc::optional("source", "string", "\"source\"", "Utf8 column naming each row's run"),
            ParamDoc::optional("time", "string", "the one column named `T_*`", "alignment time column (a time unit in its metadata)"),
            ParamDoc::optional("value", "string", "the one column named `value_*`", "each run's heading at T (an angle unit in its metadata)"),
            ParamDoc::optional("latitude_deg", "float", "the file metadata `latitude_deg`", "site latitude L in Eq. 19").unit("deg"),
            ParamDoc::optional("bootstrap", "integer", "2000", "bootstrap replicates (at least 100: the std of B replicates scatters by 1/sqrt(2B))"),
            ParamDoc::optional("seed", "integer", "19", "seed of the bootstrap's resampling, so that a run repeats exactly"),
            ParamDoc::optional("curve_points", "integer", "200", "rows of the `curve` output (at least 2)"),
        ],
        inputs: vec![PortDoc::new(
            "in",
            "the `spread` stage's `samples` table: `source`, `T_<unit>`, `value_<unit>`, every run at the same T",
        )],
        optional_inputs: 0,
        outputs: vec![
            PortDoc::new(
                "fit",
                "one row per form (additive, rss, one_term): `form`, `N`, `N_std` (deg/sqrt(h)), `sigma0_arcsec`, `sigma0_std_arcsec` (arcsec; one_term 0 and 0); errors are the bootstrap's 1-sigma",
            ),
            PortDoc::new(
                "curve",
                "the fitted models on a fine grid over the T range, for `plot`: the time column (same name and unit as the input's), `additive_arcsec`, `rss_arcsec`, `one_term_arcsec`",
            ),
        ],
        example: "[stages.eq19]\ntype = \"alignment_fit\"\ninputs = [\"heading_spread.samples\"]\nparams = { bootstrap = 2000 }\n".into(),
    };
    TypedFactory::new(doc, |p: AlignmentFitParams, _ctx: &CreateCtx| {
        let mut errors = Vec::new();
        if p.bootstrap < MIN_REPLICATES {
            errors.push(ParamError::new(
                "bootstrap",
                format!("at least {MIN_REPLICATES} replicates"),
            ));
        }
        if p.curve_points < 2 {
            errors.push(ParamError::new("curve_points", "at least 2"));
        }
        if p.latitude_deg.is_some_and(|l| !(l > -90.0 && l < 90.0)) {
            errors.push(ParamError::new("latitude_deg", "must be in (-90, 90)"));
        }
        if !errors.is_empty() {
            return Err(errors);
        }
        Ok(Box::new(AlignmentFit { p }) as Box<dyn Stage>)
    })
}

#[derive(Debug)]
pub struct AlignmentFit {
    p: AlignmentFitParams,
}

/// What planning found.
struct Layout {
    time: String,
    value: String,
    /// Time column to h.
    to_h: f64,
    /// Value column to arcsec.
    to_arcsec: f64,
    latitude_deg: f64,
    time_field: Field,
}

/// The column `given`, or the one column whose name starts with `prefix`.
fn pick(
    schema: &Schema,
    given: Option<&str>,
    prefix: &str,
    param: &str,
) -> Result<String, PlanError> {
    if let Some(g) = given {
        return Ok(g.to_owned());
    }
    let found: Vec<&str> = schema
        .fields()
        .iter()
        .map(|f| f.name().as_str())
        .filter(|n| n.starts_with(prefix))
        .collect();
    match found.as_slice() {
        [one] => Ok((*one).to_owned()),
        _ => Err(PlanError::invalid(format!(
            "{} columns named `{prefix}*` ({}); name the one to use with `{param}`",
            found.len(),
            found.join(", ")
        ))
        .at_param(Some(param))),
    }
}

impl AlignmentFit {
    fn layout(&self, schema: &Schema) -> Result<Layout, PlanError> {
        let p = &self.p;
        let mut errors = Vec::new();
        if let Err(e) = require_column(schema, &p.source, SOURCE_TYPES, Some("source")) {
            errors.push(e);
        }
        let unit = |given: Option<&str>, prefix: &str, param: &str, kind: Kind, to: &str| {
            let name = pick(schema, given, prefix, param)?;
            let f = require_column(schema, &name, NUMERIC, Some(param))?;
            let u = unit_in(f, &[kind], param)?;
            let k = factor(u.name, to).map_err(|e| PlanError::invalid(e.to_string()))?;
            Ok::<_, PlanError>((name, k, f.clone()))
        };
        let time = unit(p.time.as_deref(), "T_", "time", Kind::Time, "h")
            .map_err(|e| errors.push(e))
            .ok();
        let value = unit(p.value.as_deref(), "value_", "value", Kind::Angle, "arcsec")
            .map_err(|e| errors.push(e))
            .ok();
        let latitude_deg = plan_latitude(
            p.latitude_deg,
            schema,
            "Eq. 19 needs Omega_ie cos L",
            &mut errors,
        );
        PlanError::collect(errors)?;
        let ((time, to_h, time_field), (value, to_arcsec, _)) =
            (time.expect("no error"), value.expect("no error"));
        Ok(Layout {
            time,
            value,
            to_h,
            to_arcsec,
            latitude_deg,
            time_field: field(
                time_field.name(),
                DataType::Float64,
                sagnac_engine::schema::unit_of(&time_field),
            ),
        })
    }

    fn schemas(input: &Schema, layout: &Layout) -> (SchemaRef, SchemaRef) {
        let f = |n: &str, u: &str| field(n, DataType::Float64, Some(u));
        let fit = with_fields(
            input,
            vec![
                Field::new("form", DataType::Utf8, false),
                f("N", "deg/sqrt(h)"),
                f("N_std", "deg/sqrt(h)"),
                f("sigma0_arcsec", "arcsec"),
                f("sigma0_std_arcsec", "arcsec"),
            ],
        );
        let mut curve = vec![layout.time_field.clone()];
        curve.extend(
            Form::ALL
                .iter()
                .map(|k| f(&format!("{}_arcsec", k.name()), "arcsec")),
        );
        (fit, with_fields(input, curve))
    }
}

/// The runs' T (every run must have the first run's) and their values, `samples[run][k]`.
struct Runs {
    t: Vec<f64>,
    samples: Vec<Vec<f64>>,
}

/// The input's [`Runs`].
fn gather(input: &Table, p: &AlignmentFitParams, layout: &Layout) -> Result<Runs, StageError> {
    let blocks = source_blocks(input, &p.source)?;
    if blocks.len() < 2 {
        return Err(StageError::data(format!(
            "{} run(s) in column `{}`{}: a spread across runs needs at least two (15 or more for a useful fit)",
            blocks.len(),
            p.source,
            blocks
                .first()
                .map_or(String::new(), |b| format!(" (`{}`)", b.name))
        )));
    }
    let t = values(input, &layout.time)?;
    let v = values(input, &layout.value)?;
    let first = &t[blocks[0].rows.clone()];
    if let Some(i) = first
        .windows(2)
        .position(|w| w[1].partial_cmp(&w[0]) != Some(std::cmp::Ordering::Greater))
    {
        return Err(StageError::data(format!(
            "run `{}`: `{}` does not increase at its row {}; give `spread.samples`",
            blocks[0].name,
            layout.time,
            i + 1
        )));
    }
    if first.iter().any(|x| !(x.is_finite() && *x > 0.0)) {
        return Err(StageError::data(format!(
            "`{}` has a T that is not > 0",
            layout.time
        )));
    }
    let mut samples = Vec::with_capacity(blocks.len());
    for b in &blocks {
        let tb = &t[b.rows.clone()];
        if tb != first {
            return Err(StageError::data(format!(
                "run `{}` has `{}` = {:?}, run `{}` {:?}: every run needs the same T",
                b.name, layout.time, tb, blocks[0].name, first
            )));
        }
        let vb = &v[b.rows.clone()];
        if let Some(k) = vb.iter().position(|x| !x.is_finite()) {
            return Err(StageError::data(format!(
                "run `{}`: `{}` is {} at T = {}",
                b.name, layout.value, vb[k], tb[k]
            )));
        }
        samples.push(vb.iter().map(|x| x * layout.to_arcsec).collect());
    }
    Ok(Runs {
        t: first.to_vec(),
        samples,
    })
}

impl Stage for AlignmentFit {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let layout = self.layout(&inputs[0])?;
        let (a, b) = Self::schemas(&inputs[0], &layout);
        Ok(StagePlan::new(vec![a, b])
            .needs(vec![Needs::Columns {
                columns: vec![self.p.source.clone(), layout.time, layout.value],
                passthrough: false,
            }])
            .whole_series())
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let p = &self.p;
        let input = &inputs[0];
        let layout = self
            .layout(input.schema())
            .map_err(|e| StageError::Internal(e.to_string()))?;
        let Runs { t, samples } = gather(input, p, &layout)?;
        if t.len() < 2 {
            return Err(StageError::data(format!(
                "one T ({}) only: Eq. 19 needs the spread at two or more",
                t[0]
            )));
        }
        let lat = layout.latitude_deg.to_radians();
        let x: Vec<f64> = t.iter().map(|&t| regressor(t * layout.to_h, lat)).collect();
        let s = stds(&samples, &(0..samples.len()).collect::<Vec<_>>());
        if let Some(k) = s
            .iter()
            .position(|s| s.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater))
        {
            return Err(StageError::data(format!(
                "the spread at T = {} is 0: every run has the same value",
                t[k]
            )));
        }
        let fits: Vec<Fit> = Form::ALL
            .iter()
            .map(|&f| fit(f, &x, &s).expect("positive spreads"))
            .collect();
        let boot = bootstrap(&x, &samples, p.bootstrap, p.seed);
        if boot.skipped > 0 {
            ctx.note(format!(
                "{} of {} bootstrap replicates drew one run only at some T and were left out",
                boot.skipped, p.bootstrap
            ));
        }
        let scatter: Vec<_> = (0..Form::ALL.len()).map(|i| boot.scatter(i)).collect();
        for (form, f) in Form::ALL.iter().zip(&fits) {
            if !f.converged {
                ctx.warn(format!(
                    "the {} fit's reweighting did not reach its fixed point",
                    form.name()
                ));
            }
            if f.sigma0_bound {
                ctx.warn(format!(
                    "the {} fit held sigma_0 at 0 (its free value is negative): it is a one-term fit in effect",
                    form.name()
                ));
            }
        }
        let r = scatter[0].correlation;
        if r.abs() > CONFOUNDED {
            ctx.warn(format!(
                "over the bootstrap the additive N and sigma_0 correlate at r = {r:.2}: T from {} to {} (1/sqrt(T) over a factor {:.2}) does not separate them, so N_std is large; the one-term N assumes sigma_0 = 0",
                t[0],
                t[t.len() - 1],
                x[0] / x[x.len() - 1]
            ));
        }
        let (fit_schema, curve_schema) = Self::schemas(input.schema(), &layout);
        let cols: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(
                Form::ALL.iter().map(|f| f.name()),
            )),
            f64_array(fits.iter().map(|f| f.n).collect()),
            f64_array(scatter.iter().map(|s| s.n_std).collect()),
            f64_array(fits.iter().map(|f| f.sigma0).collect()),
            f64_array(
                scatter
                    .iter()
                    .zip(Form::ALL)
                    .map(|(s, f)| {
                        if f == Form::OneTerm {
                            0.0
                        } else {
                            s.sigma0_std
                        }
                    })
                    .collect(),
            ),
        ];
        let fit_table = Table::from_columns(fit_schema, &cols, ctx.batch_rows)?;
        let (t0, t1) = (t[0], t[t.len() - 1]);
        let m = p.curve_points;
        let grid: Vec<f64> = (0..m)
            .map(|i| t0 + (t1 - t0) * i as f64 / (m - 1) as f64)
            .collect();
        let mut cols: Vec<ArrayRef> = vec![f64_array(grid.clone())];
        for (form, f) in Form::ALL.iter().zip(&fits) {
            cols.push(f64_array(
                grid.iter()
                    .map(|&g| model(*form, f.n, f.sigma0, regressor(g * layout.to_h, lat)))
                    .collect(),
            ));
        }
        let curve = Table::from_columns(curve_schema, &cols, ctx.batch_rows)?;
        Ok(vec![fit_table, curve])
    }
}
