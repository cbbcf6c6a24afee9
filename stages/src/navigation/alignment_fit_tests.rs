//! `alignment_fit` on simulated alignment experiments with known N: the bias and scatter of N
//! over many independent sets of 15 runs against the reported bootstrap `N_std` (methods.md 8),
//! the chain `spread` -> `alignment_fit` -> `plot` on a gathered `fine_align`-like table, and
//! the input errors.
//!
//! The runs are the ideal estimator's heading errors: the heading error after T is the
//! running average of the east gyro's white noise, `psi(T) = N / (Omega cos L) W(T) / T`
//! with W a Brownian motion, so the errors of one run at different T are correlated as
//! `sqrt(T1 / T2)`, as real runs are.

use std::collections::HashMap;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, Float64Array, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use sagnac_engine::schema::{field, unit_of};
use sagnac_engine::stage::CtxSinks;
use sagnac_engine::{CreateCtx, ExecCtx, StageFactory, StageParams, Table};

use crate::kernels::alignment_fit::tests::{LATITUDE_RAD, ideal_set, paper_times_h};
use crate::kernels::alignment_fit::{Form, bootstrap, fit, regressor, stds};
use crate::signal::test_stage::{run_stage, with_schema};

/// The ARW of the simulated horizontal gyros, deg/sqrt(h).
const N_TRUE: f64 = 0.001;

/// `c4(n)`: the mean of a sample std of `n` normal values over the true std,
/// `sqrt(2 / (n - 1)) Gamma(n / 2) / Gamma((n - 1) / 2)`.
fn c4(n: usize) -> f64 {
    use statrs::function::gamma::ln_gamma;
    let n = n as f64;
    (2.0 / (n - 1.0)).sqrt() * (ln_gamma(n / 2.0) - ln_gamma((n - 1.0) / 2.0)).exp()
}

/// One form's figures over the sets: `N / N_true - 1` and the reported `N_std / N_true`.
#[derive(Debug, Default)]
struct Figures {
    error: Vec<f64>,
    reported: Vec<f64>,
    /// Sets whose `sigma_0` was held at 0.
    bound: usize,
    /// Sets whose bootstrap N and `sigma_0` correlate beyond the stage's warning.
    confounded: usize,
}

impl Figures {
    fn mean(v: &[f64]) -> f64 {
        v.iter().sum::<f64>() / v.len() as f64
    }
    fn bias(&self) -> f64 {
        Self::mean(&self.error)
    }
    fn scatter(&self) -> f64 {
        let m = self.bias();
        (self.error.iter().map(|e| (e - m).powi(2)).sum::<f64>() / (self.error.len() - 1) as f64)
            .sqrt()
    }
    fn standard_error(&self) -> f64 {
        self.scatter() / (self.error.len() as f64).sqrt()
    }
    /// Mean reported `N_std` over the set-to-set scatter of N.
    fn coverage_ratio(&self) -> f64 {
        Self::mean(&self.reported) / self.scatter()
    }
}

/// `sets` independent sets of 15 runs at T = 12, 16, ..., 40 min, `sigma_0 = 0`, each fitted in
/// every form with a `reps`-replicate bootstrap.
fn monte_carlo(sets: usize, reps: usize, seed: u64) -> [Figures; 3] {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let t = paper_times_h();
    let x: Vec<f64> = t.iter().map(|&t| regressor(t, LATITUDE_RAD)).collect();
    let mut out: [Figures; 3] = Default::default();
    let all: Vec<usize> = (0..15).collect();
    for set in 0..sets {
        let samples = ideal_set(&mut rng, 15, &t, N_TRUE);
        let s = stds(&samples, &all);
        let boot = bootstrap(&x, &samples, reps, seed ^ set as u64);
        for (i, form) in Form::ALL.iter().enumerate() {
            let f = fit(*form, &x, &s).unwrap();
            out[i].error.push(f.n / N_TRUE - 1.0);
            let sc = boot.scatter(i);
            out[i].reported.push(sc.n_std / N_TRUE);
            out[i].bound += usize::from(f.sigma0_bound);
            out[i].confounded +=
                usize::from(sc.correlation.abs() > super::alignment_fit::CONFOUNDED);
        }
    }
    out
}

/// Prints the figures and checks: the one-term N is unbiased for what a 15-run std is
/// (`c4(15) = 0.982` of the true std, so -1.8 %) within 2 standard errors, and every form's
/// mean reported `N_std` is within 25 % of the set-to-set scatter of N.
fn check_monte_carlo(sets: usize, reps: usize, seed: u64) {
    let figures = monte_carlo(sets, reps, seed);
    println!("{sets} sets of 15 runs, T = 12..40 min, sigma_0 = 0, bootstrap {reps}:");
    for (form, f) in Form::ALL.iter().zip(&figures) {
        println!(
            "  {:>9}: N bias {:+.1} % (standard error {:.1} %), scatter {:.1} %, mean N_std {:.1} % ({:.2} of the scatter); sigma_0 held at 0 in {} sets, N and sigma_0 confounded in {}",
            form.name(),
            100.0 * f.bias(),
            100.0 * f.standard_error(),
            100.0 * f.scatter(),
            100.0 * Figures::mean(&f.reported),
            f.coverage_ratio(),
            f.bound,
            f.confounded
        );
    }
    let one = &figures[2];
    let expected = c4(15) - 1.0;
    assert!(
        (one.bias() - expected).abs() < 2.0 * one.standard_error(),
        "one_term bias {:.4} against the 15-run std's {expected:.4} +- 2 x {:.4}",
        one.bias(),
        one.standard_error()
    );
    for (form, f) in Form::ALL.iter().zip(&figures) {
        assert!(
            (f.coverage_ratio() - 1.0).abs() < 0.25,
            "{form:?}: mean N_std / scatter = {:.3}",
            f.coverage_ratio()
        );
    }
}

#[test]
fn over_many_sets_the_bootstrap_n_std_matches_the_scatter_of_n() {
    check_monte_carlo(200, 500, 101);
}

/// The study (CI runs ignored tests in release; 5 s): 1000 sets with 2000-replicate
/// bootstraps. methods.md 8's independent Monte Carlo (1e5 sets): additive -20 % +- 27 %,
/// rss -16 % +- 22 %, `one_term` -2 % +- 15.5 %. Measured here: additive -18.7 % +- 26.8 %,
/// rss -12.2 % +- 22.1 %, `one_term` -1.8 % +- 15.3 % (standard errors 0.5 to 0.8 %); the
/// mean bootstrap `N_std` is 0.84, 0.91 and 0.88 of the scatter (a bootstrap over 15 runs
/// sees the runs' plug-in spread, `(n - 1) / n` of the variance, and their sample fourth
/// moment, low on average for so few); `sigma_0` held at 0 in 49 % of the sets (additive
/// and rss), the additive N and `sigma_0` confounded (`|r| > 0.9`) in 27 %.
#[test]
#[ignore = "1000 sets x 2000 replicates; run in release"]
fn study_bias_and_scatter_of_n_over_1000_sets() {
    check_monte_carlo(1000, 2000, 7);
}

#[test]
fn c4_is_the_tabulated_value() {
    assert!((c4(15) - 0.982_316).abs() < 1e-6, "{}", c4(15));
    assert!((c4(2) - 0.797_885).abs() < 1e-6);
}

/// A gathered `fine_align`-like table: runs `run01`.. of rows every 10 s from a few seconds
/// after each record's start to `minutes`, base headings near 180 deg (so that some wrap to
/// -180) with the ideal estimator's error path in every row.
fn gathered(runs: usize, minutes: f64, seed: u64, metadata: bool) -> Table {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let scale = N_TRUE * regressor(1.0, LATITUDE_RAD) / 3600.0; // deg per W(h)/T(h)
    let (mut src, mut time, mut heading) = (Vec::new(), Vec::new(), Vec::new());
    let names: Vec<String> = (1..=runs).map(|i| format!("run{i:02}")).collect();
    for name in &names {
        let start = 3.0 + 5.0 * rng.random_range(0.0..1.0f64);
        let true_heading = 179.995;
        let (mut w, mut t_prev) = (0.0, 0.0);
        let mut t = 10.0;
        while t <= minutes * 60.0 + 1e-9 {
            let th = t / 3600.0;
            let z: f64 = StandardNormal.sample(&mut rng);
            w += z * (th - t_prev).sqrt();
            t_prev = th;
            let h = true_heading + scale * w / th;
            src.push(name.as_str());
            time.push(start + t);
            heading.push(if h > 180.0 { h - 360.0 } else { h });
            t += 10.0;
        }
    }
    let deg = Some("deg");
    let fields = vec![
        Field::new("source", DataType::Utf8, false),
        field("time", DataType::Float64, Some("s")),
        field("heading", DataType::Float64, deg),
        field("base_heading", DataType::Float64, deg),
        field("heading_std", DataType::Float64, deg),
        field("roll", DataType::Float64, deg),
        field("pitch", DataType::Float64, deg),
    ];
    let md = if metadata {
        HashMap::from([("latitude_deg".to_owned(), "39.98".to_owned())])
    } else {
        HashMap::new()
    };
    let n = time.len();
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(src)),
        Arc::new(Float64Array::from(time)),
        Arc::new(Float64Array::from(heading.clone())),
        Arc::new(Float64Array::from(heading)),
        Arc::new(Float64Array::from(vec![0.003; n])),
        Arc::new(Float64Array::from(vec![0.0; n])),
        Arc::new(Float64Array::from(vec![0.0; n])),
    ];
    Table::from_columns(Arc::new(Schema::new_with_metadata(fields, md)), &cols, 4096).unwrap()
}

use rand::RngExt;

const SPREAD: &str = "column = \"base_heading\"\nat = [12.0, 16.0, 20.0, 24.0, 28.0, 32.0, 36.0, 40.0]\nat_unit = \"min\"\nangle = true\nunit = \"arcsec\"";

fn spread(t: &Table) -> Result<Vec<Table>, String> {
    run_stage(
        &crate::estimation::spread::factory(),
        SPREAD,
        std::slice::from_ref(t),
    )
    .map(|r| r.0)
}

fn eq19(params: &str, t: &Table) -> Result<(Vec<Table>, Vec<String>), String> {
    run_stage(
        &super::alignment_fit::factory(),
        params,
        std::slice::from_ref(t),
    )
}

#[test]
fn spread_then_fit_then_plot() {
    let g = gathered(15, 41.0, 5, true);
    let s = spread(&g).unwrap();
    let (out, warnings) = eq19("bootstrap = 500", &s[1]).unwrap();
    let fit = &out[0];
    let forms = fit.column("form").unwrap();
    let forms: Vec<&str> = forms
        .as_string::<i32>()
        .iter()
        .map(Option::unwrap)
        .collect();
    assert_eq!(forms, ["additive", "rss", "one_term"]);
    let field_unit =
        |t: &Table, n: &str| unit_of(t.schema().field_with_name(n).unwrap()).map(str::to_owned);
    assert_eq!(field_unit(fit, "N").as_deref(), Some("deg/sqrt(h)"));
    assert_eq!(
        field_unit(fit, "sigma0_std_arcsec").as_deref(),
        Some("arcsec")
    );
    let (n, n_std) = (
        fit.f64_values("N").unwrap(),
        fit.f64_values("N_std").unwrap(),
    );
    let sigma0 = fit.f64_values("sigma0_arcsec").unwrap();
    println!("fit of one set: N {n:?} +- {n_std:?}, sigma0 {sigma0:?}; warnings {warnings:?}");
    // One set pins the one-term N to its scatter (15 %): within 4 of its reported sigmas.
    assert!(
        (n[2] - N_TRUE).abs() < 4.0 * n_std[2],
        "{} +- {}",
        n[2],
        n_std[2]
    );
    assert_eq!(sigma0[2], 0.0);
    assert_eq!(fit.f64_values("sigma0_std_arcsec").unwrap()[2], 0.0);
    for (i, form) in ["additive", "rss"].iter().enumerate() {
        let held = format!("the {form} fit held sigma_0 at 0");
        assert_eq!(
            warnings.iter().any(|w| w.contains(&held)),
            sigma0[i] == 0.0,
            "{form}: {warnings:?}"
        );
    }
    // The fit repeats exactly with its seed.
    let (again, _) = eq19("bootstrap = 500", &s[1]).unwrap();
    assert_eq!(again[0].f64_values("N_std").unwrap(), n_std);
    let curve = &out[1];
    assert_eq!(field_unit(curve, "T_min").as_deref(), Some("min"));
    let tc = curve.f64_values("T_min").unwrap();
    assert_eq!((tc[0], tc[tc.len() - 1]), (12.0, 40.0));
    // The curve's additive model at 12 min is the fit's.
    let x12 = regressor(0.2, LATITUDE_RAD);
    assert!(
        (curve.f64_values("additive_arcsec").unwrap()[0] - (n[0] * x12 + sigma0[0])).abs() < 1e-9
    );

    // `plot` draws the spread (std with std_se error bars) and the curves together.
    let plot = r#"
file = "eq19"
x = "T_min"
log_x = true
log_y = true
layers = [
  { input = 0, y = "std_arcsec", style = "errorbars", lo = "std_lo_arcsec", hi = "std_hi_arcsec", label = "spread across runs (1 se)" },
  { input = 1, y = "additive_arcsec", style = "line", label = "additive" },
  { input = 1, y = "rss_arcsec", style = "dashed", label = "rss" },
  { input = 1, y = "one_term_arcsec", style = "line", label = "one term" },
]
"#;
    let stage = crate::report::plot::factory()
        .create(
            &StageParams::from_table(plot.parse().unwrap()),
            &CreateCtx::default(),
        )
        .unwrap();
    let inputs = [s[0].clone(), curve.clone()];
    let schemas: Vec<SchemaRef> = inputs.iter().map(|t| t.schema().clone()).collect();
    stage.plan(&schemas).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let sinks = CtxSinks::default();
    let ctx = ExecCtx::new("plot", 1000, vec![None], &[], &sinks).with_result_dir(dir.path());
    let drawn = stage.run(&inputs, &ctx).unwrap();
    assert!(dir.path().join("eq19.svg").exists() && dir.path().join("eq19.png").exists());
    let points = drawn[0].column("points").unwrap();
    let points = points.as_any().downcast_ref::<UInt64Array>().unwrap();
    assert_eq!(
        points.value(0),
        8 + 3 * 200,
        "8 spreads and three 200-point curves"
    );
    assert!(sinks.warnings().is_empty(), "{:?}", sinks.warnings());
}

#[test]
fn bad_input_is_named() {
    let s = spread(&gathered(4, 41.0, 6, true)).unwrap();
    let samples = &s[1];
    // Latitude: neither the file metadata nor the param.
    let bare = with_schema(
        samples,
        Arc::new(Schema::new(samples.schema().fields().clone())),
    );
    let e = eq19("", &bare).unwrap_err();
    assert!(
        e.contains("no latitude") && e.contains("latitude_deg"),
        "{e}"
    );
    assert!(eq19("latitude_deg = 39.98\nbootstrap = 100", &bare).is_ok());
    // A missing value column, or a non-numeric one.
    let only = samples.project(&[0, 1]);
    let e = eq19("", &only).unwrap_err();
    assert!(e.contains("`value_*`"), "{e}");
    let e = eq19("value = \"source\"", samples).unwrap_err();
    assert!(e.contains("type Utf8"), "{e}");
    let e = eq19("value = \"heading\"", samples).unwrap_err();
    assert!(e.contains("missing column `heading`"), "{e}");
    // One run only.
    let one = samples.batches()[0].slice(0, 8);
    let one = Table::new(samples.schema().clone(), vec![one]).unwrap();
    let e = eq19("", &one).unwrap_err();
    assert!(e.contains("1 run(s)") && e.contains("`run01`"), "{e}");
    // A run shorter than the largest T: `spread` names it and how far it reaches.
    let mut g = gathered(4, 41.0, 6, true);
    let short = gathered(1, 30.0, 9, true);
    let short = {
        let src = short.column("source").unwrap();
        let n = src.len();
        let names: ArrayRef = Arc::new(StringArray::from_iter_values(std::iter::repeat_n(
            "run05", n,
        )));
        let mut cols: Vec<ArrayRef> = short.to_batch().unwrap().columns().to_vec();
        cols[0] = names;
        Table::from_columns(short.schema().clone(), &cols, 4096).unwrap()
    };
    let both = arrow::compute::concat_batches(
        g.schema(),
        &[g.to_batch().unwrap(), short.to_batch().unwrap()],
    )
    .unwrap();
    g = Table::new(g.schema().clone(), vec![both]).unwrap();
    let e = spread(&g).unwrap_err();
    assert!(
        e.contains("`run05`") && e.contains("T = 32 min") && e.contains("29.83"),
        "{e}"
    );
    // Runs at different T.
    let mut b = samples.to_batch().unwrap().columns().to_vec();
    let mut t = samples.f64_values("T_min").unwrap();
    t[9] = 16.5;
    b[1] = Arc::new(Float64Array::from(t));
    let moved = Table::from_columns(samples.schema().clone(), &b, 4096).unwrap();
    let e = eq19("", &moved).unwrap_err();
    assert!(e.contains("run `run02`") && e.contains("the same T"), "{e}");
    let e = eq19("bootstrap = 10", samples).unwrap_err();
    assert!(e.contains("bootstrap"), "{e}");
}

/// A `spread.samples`-like table of `runs` ideal runs at T = 12..40 min whose extra error
/// (6 arcsec) is fully correlated with the ARW one, so that they follow the additive form.
fn additive_samples(runs: usize, seed: u64) -> Table {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let t = paper_times_h();
    let x: Vec<f64> = t.iter().map(|&t| regressor(t, LATITUDE_RAD)).collect();
    let set = ideal_set(&mut rng, runs, &t, N_TRUE);
    let (mut src, mut ts, mut vs) = (Vec::new(), Vec::new(), Vec::new());
    for (r, run) in set.iter().enumerate() {
        for (k, v) in run.iter().enumerate() {
            src.push(format!("run{r:03}"));
            ts.push(t[k] * 60.0);
            vs.push(v * (1.0 + 6.0 / (N_TRUE * x[k])));
        }
    }
    let schema = Arc::new(Schema::new_with_metadata(
        vec![
            Field::new("source", DataType::Utf8, false),
            field("T_min", DataType::Float64, Some("min")),
            field("value_arcsec", DataType::Float64, Some("arcsec")),
        ],
        HashMap::from([("latitude_deg".to_owned(), "39.98".to_owned())]),
    ));
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(src)),
        Arc::new(Float64Array::from(ts)),
        Arc::new(Float64Array::from(vs)),
    ];
    Table::from_columns(schema, &cols, 4096).unwrap()
}

#[test]
fn twelve_to_forty_minutes_do_not_separate_n_from_sigma0() {
    // 2000 runs: sigma_0 (6 arcsec) 5 of its sigmas from the bound (1.1 arcsec, against
    // about 5 for 15 runs), and the estimates' correlation is the design's (1/sqrt(T) spans a
    // factor 1.83 only), not a chance of one set.
    let (out, warnings) = eq19("bootstrap = 400", &additive_samples(2000, 8)).unwrap();
    let fit = &out[0];
    let (n, n_std) = (
        fit.f64_values("N").unwrap(),
        fit.f64_values("N_std").unwrap(),
    );
    let (s0, s0_std) = (
        fit.f64_values("sigma0_arcsec").unwrap(),
        fit.f64_values("sigma0_std_arcsec").unwrap(),
    );
    assert!(
        (n[0] - N_TRUE).abs() < 4.0 * n_std[0],
        "{} +- {}",
        n[0],
        n_std[0]
    );
    assert!(
        (s0[0] - 6.0).abs() < 4.0 * s0_std[0],
        "{} +- {}",
        s0[0],
        s0_std[0]
    );
    assert!(
        warnings
            .iter()
            .any(|w| w.contains("does not separate them")),
        "{warnings:?}"
    );
    assert!(
        !warnings.iter().any(|w| w.contains("additive fit held")),
        "{warnings:?}"
    );
}
