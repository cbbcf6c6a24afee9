//! Tests of the `plot` stage: parameter and plan checks, and the four default report plots
//! (Allan deviation, spectrum, detrend, sync) drawn from synthetic tables with the schemas the
//! producing stages have.
//!
//! Set `SAGNAC_PLOT_REVIEW_DIR` to a directory to keep copies of the drawn files for looking
//! at them.

use std::path::Path;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, BooleanArray, Float64Array, StringArray, UInt32Array, UInt64Array,
};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use sagnac_engine::schema::field;
use sagnac_engine::stage::CtxSinks;
use sagnac_engine::{CreateCtx, ExecCtx, Stage, StageParams, Table};

use super::plot::factory;

fn make(params: &str) -> Result<Box<dyn Stage>, String> {
    let p = StageParams::from_table(params.parse().expect("TOML"));
    sagnac_engine::StageFactory::create(&factory(), &p, &CreateCtx::default()).map_err(|e| {
        e.iter()
            .map(|e| format!("{}: {}", e.path, e.message))
            .collect::<Vec<_>>()
            .join("\n")
    })
}

fn table(fields: Vec<Field>, columns: &[ArrayRef]) -> Table {
    Table::from_columns(Arc::new(Schema::new(fields)), columns, 1000).unwrap()
}

fn f64s(v: impl IntoIterator<Item = f64>) -> ArrayRef {
    Arc::new(Float64Array::from_iter_values(v))
}

fn strings<'a>(v: impl IntoIterator<Item = &'a str>) -> ArrayRef {
    Arc::new(StringArray::from_iter_values(v))
}

/// A deterministic scatter in [-1, 1) (a hash of `i`), for noisy-looking synthetic data.
fn wiggle(i: usize, seed: u64) -> f64 {
    let mut z = (i as u64)
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(seed);
    z ^= z >> 30;
    z = z.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z ^= z >> 27;
    (z >> 11) as f64 / (1u64 << 52) as f64 - 1.0
}

const CHANNELS: [&str; 3] = ["gyro_x", "gyro_y", "gyro_z"];

/// Allan deviation of quantisation, ARW and bias instability in deg/h at tau in s
/// (`sigma_Q = sqrt(3) Q / tau` with Q in arcsec; `sigma_N = 60 N / sqrt(tau)` with N in
/// deg/sqrt(h); `sigma_B = 0.664 B`).
fn model(q: f64, n: f64, b: f64, tau: f64) -> [f64; 3] {
    [3f64.sqrt() * q / tau, 60.0 * n / tau.sqrt(), 0.664 * b]
}

/// An `allan` table and an `allan_fit` curve table for three channels, octave taus.
fn allan_tables() -> (Table, Table) {
    let mut rows: Vec<(usize, f64, u64, u64)> = Vec::new();
    for c in 0..3 {
        for k in 0..12 {
            let m = 1u64 << k;
            rows.push((c, m as f64, m, 7200 - 2 * m));
        }
    }
    let terms =
        |c: usize, tau: f64| model(0.4 + 0.1 * c as f64, 0.002 + 0.001 * c as f64, 0.003, tau);
    let fit = |c: usize, tau: f64| terms(c, tau).iter().map(|s| s * s).sum::<f64>().sqrt();
    let edf = |r: &(usize, f64, u64, u64)| (r.3 as f64 / r.2 as f64).max(1.0);
    let measured: Vec<f64> = rows
        .iter()
        .enumerate()
        .map(|(i, r)| fit(r.0, r.1) * (1.0 + 0.8 * wiggle(i, 1) / edf(r).sqrt()))
        .collect();
    let u = Some("deg/h");
    let adev = table(
        vec![
            Field::new("channel", DataType::Utf8, false),
            field("tau", DataType::Float64, Some("s")),
            Field::new("m", DataType::UInt64, false),
            Field::new("n", DataType::UInt64, false),
            field("adev", DataType::Float64, u),
            field("adev_lo", DataType::Float64, u),
            field("adev_hi", DataType::Float64, u),
        ],
        &[
            strings(rows.iter().map(|r| CHANNELS[r.0])),
            f64s(rows.iter().map(|r| r.1)),
            Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.2))),
            Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.3))),
            f64s(measured.clone()),
            f64s(
                rows.iter()
                    .zip(&measured)
                    .map(|(r, a)| a * (1.0 - 1.0 / (1.0 + edf(r).sqrt()))),
            ),
            f64s(
                rows.iter()
                    .zip(&measured)
                    .map(|(r, a)| a * (1.0 + 1.5 / (1.0 + edf(r).sqrt()))),
            ),
        ],
    );
    let names = ["adev_Q", "adev_N", "adev_B", "adev_K", "adev_R"];
    let mut fields = vec![
        Field::new("channel", DataType::Utf8, false),
        field("tau", DataType::Float64, Some("s")),
        field("adev", DataType::Float64, u),
        field("adev_fit", DataType::Float64, u),
    ];
    fields.extend(names.iter().map(|n| field(n, DataType::Float64, u)));
    let mut cols = vec![
        strings(rows.iter().map(|r| CHANNELS[r.0])),
        f64s(rows.iter().map(|r| r.1)),
        f64s(measured),
        f64s(rows.iter().map(|r| fit(r.0, r.1))),
    ];
    for t in 0..3 {
        cols.push(f64s(rows.iter().map(|r| terms(r.0, r.1)[t])));
    }
    // K and R were not fitted: all zero, as allan_fit writes them.
    cols.push(f64s(rows.iter().map(|_| 0.0)));
    cols.push(f64s(rows.iter().map(|_| 0.0)));
    (adev, table(fields, &cols))
}

const ALLAN_PLOT: &str = r#"
file = "adev"
title = "Allan deviation"
x = "tau"
log_x = true
log_y = true
facet = "channel"
x_label = "averaging time τ"
y_label = "Allan deviation σ(τ)"
layers = [
  { input = 0, y = "adev", style = "errorbars", lo = "adev_lo", hi = "adev_hi", label = "measured (68 % interval)" },
  { input = 1, y = "adev_fit", style = "line", label = "fit" },
  { input = 1, y = "adev_Q", style = "dashed", label = "Q quantisation" },
  { input = 1, y = "adev_N", style = "dashed", label = "N angle random walk" },
  { input = 1, y = "adev_B", style = "dashed", label = "B bias instability" },
  { input = 1, y = "adev_K", style = "dashed", label = "K rate random walk" },
  { input = 1, y = "adev_R", style = "dashed", label = "R rate ramp" },
]
"#;

/// A spectrum table: revolution harmonics over a noise floor, with a detection threshold.
fn spectrum_table() -> Table {
    let f_rev = 1.0 / 36.0;
    let mut rows: Vec<(usize, u32, f64, bool)> = Vec::new();
    for c in 0..3 {
        for k in 1..=120u32 {
            let harmonic = match (k, c) {
                (1, _) => 0.8 - 0.2 * c as f64,
                (2, _) => 0.05,
                (4, 1) => 0.02,
                (3, 2) => 0.03,
                _ => 0.0,
            };
            let floor = 0.002 * (1.0 + 0.6 * wiggle(k as usize + 500 * c, 9));
            let a = harmonic + floor;
            rows.push((c, k, a, a > 0.01));
        }
    }
    let u = Some("deg/h");
    table(
        vec![
            Field::new("channel", DataType::Utf8, false),
            Field::new("k", DataType::UInt32, false),
            field("frequency_hz", DataType::Float64, Some("Hz")),
            field("amplitude", DataType::Float64, u),
            field("threshold", DataType::Float64, u),
            Field::new("selected", DataType::Boolean, false),
        ],
        &[
            strings(rows.iter().map(|r| CHANNELS[r.0])),
            Arc::new(UInt32Array::from_iter_values(rows.iter().map(|r| r.1))),
            f64s(rows.iter().map(|r| f64::from(r.1) * f_rev)),
            f64s(rows.iter().map(|r| r.2)),
            f64s(rows.iter().map(|_| 0.01)),
            Arc::new(BooleanArray::from(
                rows.iter().map(|r| r.3).collect::<Vec<_>>(),
            )),
        ],
    )
}

const SPECTRUM_PLOT: &str = r#"
file = "spectrum"
title = "Rate spectrum at revolution harmonics"
x = "frequency_hz"
log_y = true
facet = "channel"
x_label = "frequency"
y_label = "amplitude"
columns = 1
panel_size = [960, 340]
layers = [
  { y = "amplitude", style = "stems", label = "amplitude" },
  { y = "threshold", style = "dashed", label = "detection threshold" },
  { y = "amplitude", style = "points", where = "selected", label = "selected harmonics" },
]
"#;

/// 6 s block means drifting with temperature, and the fitted trend.
fn detrend_table() -> Table {
    let mut rows: Vec<(usize, f64, f64, f64)> = Vec::new();
    for c in 0..3 {
        for i in 0..600 {
            let t = 6.0 * (i as f64 + 1.0);
            let trend = 15.0 + 0.1 * c as f64 + 0.02 * (t / 3600.0) - 0.008 * (t / 3600.0).powi(2);
            let mean = trend + 0.004 * wiggle(i + 1000 * c, 4);
            rows.push((c, t, mean, trend));
        }
    }
    let u = Some("deg/h");
    table(
        vec![
            Field::new("channel", DataType::Utf8, false),
            field("time", DataType::Float64, Some("s")),
            field("block_mean", DataType::Float64, u),
            field("fitted", DataType::Float64, u),
        ],
        &[
            strings(rows.iter().map(|r| CHANNELS[r.0])),
            f64s(rows.iter().map(|r| r.1)),
            f64s(rows.iter().map(|r| r.2)),
            f64s(rows.iter().map(|r| r.3)),
        ],
    )
}

const DETREND_PLOT: &str = r#"
file = "detrend"
title = "6 s block means and fitted trend"
x = "time"
facet = "channel"
y_label = "rate"
columns = 1
panel_size = [960, 320]
layers = [
  { y = "block_mean", style = "points", label = "6 s block mean" },
  { y = "fitted", style = "line", label = "fitted trend" },
]
"#;

/// Gyro-minus-turntable angle at 100 Hz: a delay shows as a rate-proportional offset before
/// compensation; after it only encoder noise remains.
fn sync_table() -> Table {
    let n = 12_000;
    let t: Vec<f64> = (0..n).map(|i| i as f64 / 100.0).collect();
    let before: Vec<f64> = t
        .iter()
        .enumerate()
        .map(|(i, t)| 18.0 * (2.0 * std::f64::consts::PI * t / 20.0).sin() + 1.5 * wiggle(i, 2))
        .collect();
    let after: Vec<f64> = (0..n).map(|i| 1.5 * wiggle(i, 3)).collect();
    let u = Some("arcsec");
    table(
        vec![
            field("time", DataType::Float64, Some("s")),
            field("before", DataType::Float64, u),
            field("after", DataType::Float64, u),
        ],
        &[f64s(t), f64s(before), f64s(after)],
    )
}

const SYNC_PLOT: &str = r#"
file = "sync"
title = "Gyro minus turntable angle"
x = "time"
y_label = "angle difference"
columns = 1
panel_size = [960, 440]
layers = [
  { y = "before", style = "line", label = "before delay compensation" },
  { y = "after", style = "line", label = "after delay compensation" },
]
"#;

/// What one plot run produced.
struct Drawn {
    output: Table,
    warnings: Vec<String>,
    notes: Vec<String>,
    svg: String,
    png: Vec<u8>,
}

fn draw(params: &str, inputs: &[Table], dir: &Path) -> Result<Drawn, String> {
    let stage = make(params)?;
    let schemas: Vec<SchemaRef> = inputs.iter().map(|t| t.schema().clone()).collect();
    let plan = stage.plan(&schemas).map_err(|e| e.to_string())?;
    let sinks = CtxSinks::default();
    let ctx = ExecCtx::new("plot", 1000, vec![None], &[], &sinks).with_result_dir(dir);
    let out = stage.run(inputs, &ctx).map_err(|e| e.to_string())?;
    let output = out.into_iter().next().expect("one output");
    assert_eq!(output.schema().fields(), plan.outputs[0].fields());
    let file = params
        .lines()
        .find_map(|l| l.strip_prefix("file = "))
        .expect("file param")
        .trim_matches('"');
    let svg =
        std::fs::read_to_string(dir.join(format!("{file}.svg"))).map_err(|e| e.to_string())?;
    let png = std::fs::read(dir.join(format!("{file}.png"))).map_err(|e| e.to_string())?;
    if let Ok(review) = std::env::var("SAGNAC_PLOT_REVIEW_DIR") {
        std::fs::create_dir_all(&review).unwrap();
        for ext in ["svg", "png"] {
            let name = format!("{file}.{ext}");
            std::fs::copy(dir.join(&name), Path::new(&review).join(&name)).unwrap();
        }
    }
    let mut warnings = plan.warnings;
    warnings.extend(sinks.warnings());
    Ok(Drawn {
        output,
        warnings,
        notes: sinks.notes(),
        svg,
        png,
    })
}

/// The texts of an SVG's `<text>` elements.
fn svg_texts(svg: &str) -> Vec<String> {
    svg.split("<text")
        .skip(1)
        .filter_map(|s| {
            let body = &s[s.find('>')? + 1..];
            Some(body[..body.find("</text>")?].trim().to_owned())
        })
        .collect()
}

fn count(texts: &[String], t: &str) -> usize {
    texts.iter().filter(|x| *x == t).count()
}

fn check_files(d: &Drawn, panels: u32) {
    assert!(
        d.svg.starts_with("<svg"),
        "{}",
        &d.svg[..100.min(d.svg.len())]
    );
    assert!(d.svg.trim_end().ends_with("</svg>"));
    assert_eq!(
        d.svg.matches("<text").count(),
        d.svg.matches("</text>").count()
    );
    assert_eq!(
        d.png[..8],
        [0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1a, b'\n']
    );
    let col = |name: &str| d.output.column(name).unwrap();
    let files = col("file");
    let files = files.as_any().downcast_ref::<StringArray>().unwrap();
    assert_eq!(files.len(), 2);
    let panels_col = col("panels");
    let p = panels_col.as_any().downcast_ref::<UInt32Array>().unwrap();
    assert!(p.values().iter().all(|&x| x == panels), "{p:?}");
}

#[test]
fn allan_plot_has_a_panel_per_channel_log_labels_and_skips_zero_terms() {
    let dir = tempfile::tempdir().unwrap();
    let (adev, curve) = allan_tables();
    let d = draw(ALLAN_PLOT, &[adev, curve], dir.path()).unwrap();
    check_files(&d, 3);
    let texts = svg_texts(&d.svg);
    for c in CHANNELS {
        assert_eq!(count(&texts, c), 1, "panel title {c}");
    }
    assert_eq!(count(&texts, "Allan deviation"), 1);
    assert_eq!(count(&texts, "averaging time τ [s]"), 3);
    assert_eq!(count(&texts, "Allan deviation σ(τ) [deg/h]"), 3);
    assert_eq!(
        count(&texts, "1000"),
        3,
        "decade labels on the tau axis: {texts:?}"
    );
    assert_eq!(
        count(&texts, "N angle random walk"),
        1,
        "one legend for all panels"
    );
    // K and R are all zero (not fitted): not drawable on a log axis, not in the legend, and
    // a note rather than a warning, since nothing is wrong.
    assert_eq!(count(&texts, "K rate random walk"), 0);
    let k = d
        .notes
        .iter()
        .find(|w| w.contains("`adev_K`"))
        .expect("note");
    assert!(k.contains("is 0 at all 36 points"), "{k}");
    assert!(
        d.warnings.iter().all(|w| !w.contains("adev_K")),
        "{:?}",
        d.warnings
    );
    let points = d.output.column("points").unwrap();
    let points = points.as_any().downcast_ref::<UInt64Array>().unwrap();
    assert_eq!(
        points.value(0),
        5 * 36,
        "measured, fit, Q, N, B for 3 x 12 taus"
    );
}

#[test]
fn spectrum_plot_marks_selected_harmonics() {
    let dir = tempfile::tempdir().unwrap();
    let d = draw(SPECTRUM_PLOT, &[spectrum_table()], dir.path()).unwrap();
    check_files(&d, 3);
    let texts = svg_texts(&d.svg);
    assert_eq!(count(&texts, "selected harmonics"), 1);
    assert_eq!(count(&texts, "frequency [Hz]"), 3);
    let points = d.output.column("points").unwrap();
    let points = points.as_any().downcast_ref::<UInt64Array>().unwrap();
    // 360 stems + 360 threshold points + the selected: k = 1, 2 in every channel, plus one
    // more harmonic in two channels.
    assert_eq!(points.value(0), 360 + 360 + 8);
    assert!(d.warnings.is_empty(), "{:?}", d.warnings);
}

#[test]
fn detrend_plot_stacks_channels() {
    let dir = tempfile::tempdir().unwrap();
    let d = draw(DETREND_PLOT, &[detrend_table()], dir.path()).unwrap();
    check_files(&d, 3);
    let texts = svg_texts(&d.svg);
    assert_eq!(count(&texts, "rate [deg/h]"), 3);
    assert_eq!(count(&texts, "time [s]"), 3);
    assert_eq!(count(&texts, "fitted trend"), 1);
}

#[test]
fn sync_plot_draws_two_series_in_one_panel_and_decimates_long_lines() {
    let dir = tempfile::tempdir().unwrap();
    let d = draw(SYNC_PLOT, &[sync_table()], dir.path()).unwrap();
    check_files(&d, 1);
    let texts = svg_texts(&d.svg);
    assert_eq!(count(&texts, "angle difference [arcsec]"), 1);
    assert_eq!(count(&texts, "before delay compensation"), 1);
    // 2 x 12 000 points on about 900 pixel columns: at most four vertices a column survive.
    assert!(d.svg.len() < 400_000, "SVG of {} bytes", d.svg.len());
}

#[test]
fn empty_data_draws_an_empty_panel_with_a_note() {
    let dir = tempfile::tempdir().unwrap();
    let empty = Table::empty(detrend_table().schema().clone());
    let params = DETREND_PLOT.replace("file = \"detrend\"", "file = \"empty\"");
    let d = draw(&params, &[empty], dir.path()).unwrap();
    check_files(&d, 1);
    assert_eq!(count(&svg_texts(&d.svg), "no data to show"), 1);
    assert!(
        d.warnings.iter().any(|w| w.contains("no data to plot")),
        "{:?}",
        d.warnings
    );
}

#[test]
fn values_off_a_log_axis_are_a_warning_unless_the_whole_layer_is_zero() {
    let dir = tempfile::tempdir().unwrap();
    let t = table(
        vec![
            field("time", DataType::Float64, Some("s")),
            field("before", DataType::Float64, Some("arcsec")),
            field("after", DataType::Float64, Some("arcsec")),
        ],
        &[
            f64s([1.0, 2.0, 3.0, 4.0]),
            f64s([1.0, 0.0, -2.0, 3.0]),
            f64s([0.0; 4]),
        ],
    );
    let params = SYNC_PLOT.replace("columns = 1", "columns = 1\nlog_y = true");
    let d = draw(&params, &[t], dir.path()).unwrap();
    let w = d.warnings.join("\n");
    assert!(
        w.contains("`before`): 2 of 4 values are <= 0 and not drawn on the log axis"),
        "a zero among other values is a warning: {w}"
    );
    assert!(!w.contains("`after`"), "{w}");
    let n = d.notes.join("\n");
    assert!(n.contains("`after`) is 0 at all 4 points"), "{n}");
}

#[test]
fn nulls_and_non_finite_values_are_skipped_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let t = table(
        vec![
            field("time", DataType::Float64, Some("s")),
            field("before", DataType::Float64, Some("arcsec")).with_nullable(true),
            field("after", DataType::Float64, Some("arcsec")),
        ],
        &[
            f64s([0.0, 1.0, 2.0, 3.0]),
            Arc::new(Float64Array::from(vec![
                Some(1.0),
                None,
                Some(f64::NAN),
                Some(2.0),
            ])),
            f64s([1.0, 1.0, f64::INFINITY, 1.0]),
        ],
    );
    let d = draw(SYNC_PLOT, &[t], dir.path()).unwrap();
    let w = d.warnings.join("\n");
    assert!(
        w.contains("`before`): 2 of 4 rows are null, NaN or infinite"),
        "{w}"
    );
    assert!(w.contains("`after`): 1 of 4 rows"), "{w}");
}

#[test]
fn parameter_mistakes_are_reported_together() {
    let e = make(
        r#"file = "../adev.svg"
x = "tau"
columns = 0
layers = [
  { input = 5, y = "adev", style = "errorbars" },
  { y = "adev", style = "line", lo = "adev_lo" },
]"#,
    )
    .unwrap_err();
    for want in [
        "file: must be a plain file name",
        "layers[0].input: a plot has at most 3 inputs",
        "layers[0].style: errorbars need both `lo` and `hi`",
        "layers[1].lo: only style \"errorbars\"",
        "columns: must be 1 to 12",
    ] {
        assert!(e.contains(want), "missing `{want}` in:\n{e}");
    }
    let e = make("file = \"adev.svg\"\nx = \"tau\"\nlayers = [{ y = \"adev\" }]").unwrap_err();
    assert!(e.contains("without extension (`adev`)"), "{e}");
    let e = make("file = \"a\"\nx = \"tau\"\nlayers = [{ y = \"adev\", style = \"bars\" }]")
        .unwrap_err();
    assert!(
        e.starts_with("layers[0].style: unknown variant `bars`"),
        "{e}"
    );
    let e = make("file = \"a\"\nx = \"tau\"\nlayers = []").unwrap_err();
    assert!(e.contains("layers: at least one layer"), "{e}");
}

#[test]
fn plan_names_every_bad_column_and_input_with_its_parameter() {
    let (adev, curve) = allan_tables();
    let stage = make(
        r#"file = "a"
x = "tau"
facet = "chan"
layers = [
  { input = 0, y = "adev_typo", style = "errorbars", lo = "adev_lo", hi = "n_missing" },
  { input = 1, y = "adev_fit", x = "taux" },
  { input = 2, y = "adev" },
  { input = 0, y = "adev", where = "adev" },
  { input = 0, y = "channel" },
]"#,
    )
    .unwrap();
    let e = stage
        .plan(&[adev.schema().clone(), curve.schema().clone()])
        .unwrap_err();
    let errors: Vec<(Option<String>, String)> = e
        .flatten()
        .into_iter()
        .map(|e| (e.param().map(ToOwned::to_owned), e.to_string()))
        .collect();
    let has = |param: &str, text: &str| {
        errors
            .iter()
            .any(|(p, m)| p.as_deref() == Some(param) && m.contains(text))
    };
    assert!(
        has("layers[0].y", "input 0: missing column `adev_typo`"),
        "{errors:?}"
    );
    assert!(
        has("layers[0].hi", "missing column `n_missing`"),
        "{errors:?}"
    );
    assert!(
        has("layers[1].x", "input 1: missing column `taux`"),
        "{errors:?}"
    );
    assert!(
        has(
            "layers[2].input",
            "reads input 2, but the stage has 2 inputs"
        ),
        "{errors:?}"
    );
    assert!(has("layers[3].where", "expected Boolean"), "{errors:?}");
    assert!(has("layers[4].y", "has type Utf8"), "{errors:?}");
    assert!(has("facet", "input 0: missing column `chan`"), "{errors:?}");
    assert!(has("facet", "input 1: missing column `chan`"), "{errors:?}");
    assert_eq!(errors.len(), 8, "{errors:?}");
}

#[test]
fn plan_reads_only_the_drawn_columns_and_warns_on_mixed_units() {
    let (adev, _) = allan_tables();
    let stage = make(
        "file = \"a\"\nx = \"tau\"\nlayers = [{ y = \"adev\" }, { y = \"m\", style = \"line\" }]",
    )
    .unwrap();
    let plan = stage.plan(&[adev.schema().clone()]).unwrap();
    assert_eq!(
        plan.needs,
        vec![sagnac_engine::Needs::Columns {
            columns: vec!["adev".into(), "m".into(), "tau".into()],
            passthrough: false,
        }]
    );
    assert!(plan.whole_series);
    assert!(
        plan.warnings
            .iter()
            .any(|w| w.contains("different units ((none), deg/h)")),
        "{:?}",
        plan.warnings
    );
}

#[test]
fn outside_a_pipeline_run_the_stage_says_it_has_nowhere_to_write() {
    let stage = make(SYNC_PLOT).unwrap();
    let sinks = CtxSinks::default();
    let ctx = ExecCtx::new("sync_plot", 1000, vec![None], &[], &sinks);
    let e = stage.run(&[sync_table()], &ctx).unwrap_err().to_string();
    assert!(e.contains("without a result directory"), "{e}");
}

#[test]
fn two_plots_of_one_name_in_a_run_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let stage = make(SYNC_PLOT).unwrap();
    let sinks = CtxSinks::default();
    let ctx = ExecCtx::new("p", 1000, vec![None], &[], &sinks).with_result_dir(dir.path());
    stage.run(&[sync_table()], &ctx).unwrap();
    let e = stage.run(&[sync_table()], &ctx).unwrap_err().to_string();
    assert!(e.contains("written twice"), "{e}");
}
