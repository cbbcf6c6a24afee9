//! `plot`: draws columns of one to three tables as a figure (SVG, and PNG) in the run's result
//! directory: layers of points, lines, dashed lines, stems or error bars, one panel per value of
//! a facet column, linear or log axes.

use std::collections::BTreeSet;
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, StringArray, UInt32Array, UInt64Array};
use arrow::datatypes::{DataType, Field, Float64Type, Schema, SchemaRef};
use sagnac_engine::schema::{NUMERIC, require_column, unit_of};
use sagnac_engine::{
    CreateCtx, ExecCtx, Needs, ParamDoc, ParamError, PlanError, PortDoc, Stage, StageDoc,
    StageError, StagePlan, Table, TypedFactory,
};
use serde::Deserialize;

use super::figure::{Figure, LayerLook, Panel, Series, Style};
use super::png::encode_rgb;
use super::render::{render_rgb, render_svg};

/// Most inputs a plot takes (measured values, a fit, one more).
const MAX_INPUTS: usize = 3;

/// Column types a facet may have: its values name the panels.
const FACET_TYPES: &[DataType] = &[
    DataType::Utf8,
    DataType::LargeUtf8,
    DataType::Int32,
    DataType::Int64,
    DataType::UInt32,
    DataType::UInt64,
];

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    Svg,
    Png,
}

impl Format {
    fn extension(self) -> &'static str {
        match self {
            Self::Svg => "svg",
            Self::Png => "png",
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LayerParams {
    #[serde(default)]
    pub input: usize,
    pub y: String,
    #[serde(default)]
    pub x: Option<String>,
    #[serde(default = "default_style")]
    pub style: Style,
    #[serde(default)]
    pub lo: Option<String>,
    #[serde(default)]
    pub hi: Option<String>,
    #[serde(default)]
    pub label: Option<String>,
    #[serde(default, rename = "where")]
    pub filter: Option<String>,
}

fn default_style() -> Style {
    Style::Points
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlotParams {
    pub file: String,
    #[serde(default)]
    pub title: Option<String>,
    pub x: String,
    #[serde(default)]
    pub log_x: bool,
    #[serde(default)]
    pub log_y: bool,
    #[serde(default)]
    pub facet: Option<String>,
    #[serde(default)]
    pub x_label: Option<String>,
    #[serde(default)]
    pub y_label: Option<String>,
    pub layers: Vec<LayerParams>,
    #[serde(default = "default_formats")]
    pub formats: Vec<Format>,
    #[serde(default = "default_columns")]
    pub columns: usize,
    #[serde(default = "default_panel_size")]
    pub panel_size: [u32; 2],
}

fn default_formats() -> Vec<Format> {
    vec![Format::Svg, Format::Png]
}
fn default_columns() -> usize {
    3
}
fn default_panel_size() -> [u32; 2] {
    [640, 440]
}

pub fn factory() -> TypedFactory<PlotParams> {
    let doc = StageDoc {
        kind: "plot".into(),
        summary: "Draws columns of up to three tables as a report figure (SVG and PNG) in the result directory: points, lines, dashed lines, stems or error bars, one panel per facet value, linear or log axes.".into(),
        params: vec![
            ParamDoc::required("file", "string", "file name without extension: writes <file>.svg and <file>.png next to the result tables"),
            ParamDoc::optional("title", "string", "none", "figure title"),
            ParamDoc::required("x", "string", "numeric column on the x axis (a layer may name another)"),
            ParamDoc::optional("log_x", "bool", "false", "log10 x axis; values <= 0 are left out and counted in a warning"),
            ParamDoc::optional("log_y", "bool", "false", "log10 y axis; values <= 0 are left out and counted in a warning"),
            ParamDoc::optional("facet", "string", "none (one panel)", "one panel per distinct value of this column (string or integer), in order of first appearance"),
            ParamDoc::optional("x_label", "string", "the x column's name", "x axis label; the column's unit is added in brackets unless the label has a `[`"),
            ParamDoc::optional("y_label", "string", "the first layer's y column name", "y axis label; the layers' common unit is added in brackets unless the label has a `[`"),
            ParamDoc::required(
                "layers",
                "[{ input, y, style, x, lo, hi, label, where }]",
                "what to draw, in drawing order (later layers on top; the legend follows the same order): `input` (index into inputs, default 0), `y` (numeric column), `style` (\"points\" (default), \"line\", \"dashed\", \"stems\", \"errorbars\"), optional `x` (overrides the plot's x), `lo`/`hi` (error-bar ends, errorbars only), `label` (legend text; default the y column, \"\" = none), `where` (Boolean column: draw only rows where it is true)",
            ),
            ParamDoc::optional("formats", "[\"svg\" | \"png\"]", "[\"svg\", \"png\"]", "files to write"),
            ParamDoc::optional("columns", "integer", "3", "panels per row"),
            ParamDoc::optional("panel_size", "[integer, integer]", "[640, 440]", "width and height of one panel in pixels"),
        ],
        inputs: vec![
            PortDoc::new("in0", "table drawn by layers with `input = 0`"),
            PortDoc::new("in1", "table drawn by layers with `input = 1`"),
            PortDoc::new("in2", "table drawn by layers with `input = 2`"),
        ],
        optional_inputs: 2,
        outputs: vec![PortDoc::new(
            "main",
            "what was written: `file` (name in the result directory), `format`, `panels` (UInt32), `points` (UInt64, data points drawn)",
        )],
        example: "[stages.adev_plot]\ntype = \"plot\"\ninputs = [\"adev\", \"fit.curve\"]\n[stages.adev_plot.params]\nfile = \"adev\"\ntitle = \"Allan deviation\"\nx = \"tau\"\nlog_x = true\nlog_y = true\nfacet = \"channel\"\nx_label = \"averaging time τ\"\ny_label = \"Allan deviation σ(τ)\"\nlayers = [\n  { input = 0, y = \"adev\", style = \"errorbars\", lo = \"adev_lo\", hi = \"adev_hi\", label = \"measured (68 % interval)\" },\n  { input = 1, y = \"adev_fit\", style = \"line\", label = \"5-term fit\" },\n  { input = 1, y = \"adev_N\", style = \"dashed\", label = \"N (angle random walk)\" },\n]\n".into(),
    };
    TypedFactory::new(doc, |p: PlotParams, _ctx: &CreateCtx| {
        let errors = check_params(&p);
        if errors.is_empty() {
            Ok(Box::new(Plot { params: p }) as Box<dyn Stage>)
        } else {
            Err(errors)
        }
    })
}

/// Parameter checks that need no schema; all problems at once.
fn check_params(p: &PlotParams) -> Vec<ParamError> {
    let mut errors = Vec::new();
    let f = &p.file;
    if f.is_empty()
        || f.starts_with('.')
        || f.contains(['/', '\\', '\0'])
        || f.chars().any(char::is_control)
    {
        errors.push(ParamError::new(
            "file",
            "must be a plain file name (no path separators, not hidden)",
        ));
    } else if [".svg", ".png"]
        .iter()
        .any(|e| f.to_ascii_lowercase().ends_with(e))
    {
        errors.push(ParamError::new(
            "file",
            format!(
                "give the name without extension (`{}`); the extension comes from `formats`",
                &f[..f.len() - 4]
            ),
        ));
    }
    if p.layers.is_empty() {
        errors.push(ParamError::new("layers", "at least one layer is needed"));
    }
    for (i, l) in p.layers.iter().enumerate() {
        if l.input >= MAX_INPUTS {
            errors.push(ParamError::new(
                format!("layers[{i}].input"),
                format!("a plot has at most {MAX_INPUTS} inputs (0, 1, 2)"),
            ));
        }
        match (l.style, &l.lo, &l.hi) {
            (Style::Errorbars, Some(_), Some(_)) => {}
            (Style::Errorbars, _, _) => errors.push(ParamError::new(
                format!("layers[{i}].style"),
                "errorbars need both `lo` and `hi` columns",
            )),
            (_, None, None) => {}
            (_, lo, _) => errors.push(ParamError::new(
                format!("layers[{i}].{}", if lo.is_some() { "lo" } else { "hi" }),
                "only style \"errorbars\" uses `lo` and `hi`",
            )),
        }
    }
    if p.formats.is_empty() {
        errors.push(ParamError::new("formats", "at least one format is needed"));
    }
    let unique: BTreeSet<&str> = p.formats.iter().map(|f| f.extension()).collect();
    if unique.len() != p.formats.len() {
        errors.push(ParamError::new("formats", "each format once"));
    }
    if p.columns == 0 || p.columns > 12 {
        errors.push(ParamError::new("columns", "must be 1 to 12"));
    }
    for (k, v) in p.panel_size.iter().enumerate() {
        if !(200..=4000).contains(v) {
            errors.push(ParamError::new(
                format!("panel_size[{k}]"),
                "must be 200 to 4000 pixels",
            ));
        }
    }
    errors
}

#[derive(Debug)]
pub struct Plot {
    params: PlotParams,
}

fn output_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("file", DataType::Utf8, false),
        Field::new("format", DataType::Utf8, false),
        Field::new("panels", DataType::UInt32, false),
        Field::new("points", DataType::UInt64, false),
    ]))
}

/// Checks one named column of input `input`; the error says which input and points at `param`.
fn check_column(
    schema: &Schema,
    input: usize,
    name: &str,
    types: &[DataType],
    param: &str,
) -> Result<(), PlanError> {
    require_column(schema, name, types, None)
        .map(|_| ())
        .map_err(|e| PlanError::invalid(format!("input {input}: {e}")).at_param(Some(param)))
}

/// `label [unit]`, unless the label already gives a unit in brackets.
fn with_unit(label: &str, unit: Option<&str>) -> String {
    match unit {
        Some(u) if !u.is_empty() && !label.contains('[') => format!("{label} [{u}]"),
        _ => label.to_owned(),
    }
}

impl Plot {
    fn x_of<'a>(&'a self, layer: &'a LayerParams) -> &'a str {
        layer.x.as_deref().unwrap_or(&self.params.x)
    }

    fn x_param(layer: &LayerParams, i: usize) -> String {
        if layer.x.is_some() {
            format!("layers[{i}].x")
        } else {
            "x".to_owned()
        }
    }

    /// The one unit shared by the columns, if they all have the same.
    fn common_unit<'a>(fields: impl IntoIterator<Item = Option<&'a str>>) -> Option<String> {
        let units: BTreeSet<Option<&str>> = fields.into_iter().collect();
        match units.len() {
            1 => units.into_iter().next().flatten().map(ToOwned::to_owned),
            _ => None,
        }
    }

    fn axis_units(&self, schemas: &[SchemaRef]) -> (Option<String>, Option<String>, Vec<String>) {
        fn unit<'s>(schemas: &'s [SchemaRef], input: usize, c: &str) -> Option<&'s str> {
            schemas
                .get(input)
                .and_then(|s| s.field_with_name(c).ok())
                .and_then(|f| unit_of(f))
        }
        let layers = &self.params.layers;
        let x_units: Vec<Option<&str>> = layers
            .iter()
            .map(|l| unit(schemas, l.input, self.x_of(l)))
            .collect();
        let y_units: Vec<Option<&str>> = layers
            .iter()
            .map(|l| unit(schemas, l.input, &l.y))
            .collect();
        let x = Self::common_unit(x_units.iter().copied());
        let y = Self::common_unit(y_units.iter().copied());
        let mut warnings = Vec::new();
        let distinct = |units: &[Option<&str>]| -> Vec<String> {
            let s: BTreeSet<String> = units
                .iter()
                .map(|u| u.unwrap_or("(none)").to_owned())
                .collect();
            s.into_iter().collect()
        };
        if x.is_none() {
            let u = distinct(&x_units);
            if u.len() > 1 {
                warnings.push(format!(
                    "the layers' x columns have different units ({}); the x axis label shows none",
                    u.join(", ")
                ));
            }
        }
        if y.is_none() {
            let u = distinct(&y_units);
            if u.len() > 1 {
                warnings.push(format!(
                    "the layers' y columns have different units ({}); the y axis label shows none",
                    u.join(", ")
                ));
            }
        }
        (x, y, warnings)
    }

    fn needs(&self, n_inputs: usize) -> Vec<Needs> {
        (0..n_inputs)
            .map(|input| {
                let mut cols: BTreeSet<String> = BTreeSet::new();
                for l in self.params.layers.iter().filter(|l| l.input == input) {
                    cols.insert(self.x_of(l).to_owned());
                    cols.insert(l.y.clone());
                    cols.extend(l.lo.iter().chain(&l.hi).chain(&l.filter).cloned());
                    cols.extend(self.params.facet.iter().cloned());
                }
                Needs::Columns {
                    columns: cols.into_iter().collect(),
                    passthrough: false,
                }
            })
            .collect()
    }

    /// Reads every layer's columns and cuts them into panels.
    /// The figure, with the warnings and the notes about what it leaves out.
    #[allow(clippy::type_complexity)]
    fn figure(&self, inputs: &[Table]) -> Result<(Figure, Vec<String>, Vec<String>), StageError> {
        let p = &self.params;
        let mut data = Vec::with_capacity(p.layers.len());
        for l in &p.layers {
            data.push(LayerData::read(
                &inputs[l.input],
                l,
                self.x_of(l),
                p.facet.as_deref(),
            )?);
        }
        // Panels in order of first appearance over the layers.
        let mut keys: Vec<String> = Vec::new();
        if p.facet.is_some() {
            let mut seen = BTreeSet::new();
            for d in &data {
                for k in d.facet.iter().flatten() {
                    if seen.insert(k.clone()) {
                        keys.push(k.clone());
                    }
                }
            }
        }
        let facet_title = |k: &str, d: &DataType| match (d, &p.facet) {
            (DataType::Utf8 | DataType::LargeUtf8, _) | (_, None) => k.to_owned(),
            (_, Some(f)) => format!("{f} {k}"),
        };
        let mut dropped = vec![Dropped::default(); p.layers.len()];
        let panel_of = |key: Option<&str>, dropped: &mut [Dropped]| Panel {
            title: key.map(|k| facet_title(k, &data[0].facet_type)),
            series: data
                .iter()
                .zip(dropped.iter_mut())
                .map(|(d, dr)| d.series(key, p.log_x, p.log_y, dr))
                .collect(),
        };
        let panels: Vec<Panel> = if p.facet.is_some() {
            keys.iter()
                .map(|k| panel_of(Some(k), &mut dropped))
                .collect()
        } else {
            vec![panel_of(None, &mut dropped)]
        };

        let schemas: Vec<SchemaRef> = inputs.iter().map(|t| t.schema().clone()).collect();
        let (x_unit, y_unit, _) = self.axis_units(&schemas);
        let x_label = with_unit(p.x_label.as_deref().unwrap_or(&p.x), x_unit.as_deref());
        let y_label = with_unit(
            p.y_label.as_deref().unwrap_or(&p.layers[0].y),
            y_unit.as_deref(),
        );
        let mut warnings = Vec::new();
        let mut notes = Vec::new();
        let mut layers = Vec::with_capacity(p.layers.len());
        for (i, l) in p.layers.iter().enumerate() {
            let drawn: usize = panels.iter().map(|pa| pa.series[i].len()).sum();
            let label = match &l.label {
                Some(s) if s.is_empty() => None,
                Some(s) => Some(s.clone()),
                None => Some(match &l.filter {
                    Some(w) => format!("{} ({w})", l.y),
                    None => l.y.clone(),
                }),
            };
            let d = dropped[i];
            if d.considered > 0 && d.zero == d.considered {
                // A term that a fit set to zero (a bound of a non-negative fit): nothing is
                // wrong, there is just no line to draw on a log axis.
                notes.push(format!(
                    "{}: layer {i} (`{}`) is 0 at all {} points and is not drawn on the log axis",
                    p.file, l.y, d.considered
                ));
            } else if d.off_log_axis > 0 {
                warnings.push(format!(
                    "{}: layer {i} (`{}`): {} of {} values are <= 0 and not drawn on the log axis{}",
                    p.file,
                    l.y,
                    d.off_log_axis,
                    d.considered,
                    if drawn == 0 { " (left out of the legend)" } else { "" }
                ));
            }
            if d.not_finite > 0 {
                warnings.push(format!(
                    "{}: layer {i} (`{}`): {} of {} rows are null, NaN or infinite and not drawn",
                    p.file, l.y, d.not_finite, d.considered
                ));
            }
            layers.push(LayerLook {
                style: l.style,
                // A layer with nothing to show would only clutter the legend.
                label: label.filter(|_| drawn > 0),
            });
        }
        let fig = Figure {
            title: p.title.clone(),
            x_label,
            y_label,
            log_x: p.log_x,
            log_y: p.log_y,
            layers,
            panels,
            columns: p.columns,
            panel_size: (p.panel_size[0], p.panel_size[1]),
        };
        if fig.points() == 0 {
            warnings.push(format!("{}: there is no data to plot", p.file));
        }
        Ok((fig, warnings, notes))
    }
}

/// Rows a layer could not draw.
#[derive(Debug, Clone, Copy, Default)]
struct Dropped {
    /// Rows that passed the `where` filter.
    considered: usize,
    not_finite: usize,
    off_log_axis: usize,
    /// Rows off the log axis because a value on it is exactly 0.
    zero: usize,
}

/// One layer's columns as plain vectors; nulls read as NaN.
struct LayerData {
    x: Vec<f64>,
    y: Vec<f64>,
    bounds: Option<(Vec<f64>, Vec<f64>)>,
    keep: Vec<bool>,
    facet: Option<Vec<String>>,
    facet_type: DataType,
}

fn floats(table: &Table, name: &str) -> Result<Vec<f64>, StageError> {
    let col = arrow::compute::cast(&table.column(name)?, &DataType::Float64)?;
    let a = col.as_primitive::<Float64Type>();
    Ok((0..a.len())
        .map(|i| if a.is_null(i) { f64::NAN } else { a.value(i) })
        .collect())
}

impl LayerData {
    fn read(
        table: &Table,
        l: &LayerParams,
        x: &str,
        facet: Option<&str>,
    ) -> Result<Self, StageError> {
        let keep = match &l.filter {
            Some(w) => {
                let col: ArrayRef = table.column(w)?;
                let b = col.as_boolean();
                (0..b.len()).map(|i| b.is_valid(i) && b.value(i)).collect()
            }
            None => vec![true; table.num_rows()],
        };
        let (facet, facet_type) = match facet {
            Some(f) => {
                let col = table.column(f)?;
                let t = col.data_type().clone();
                let s = arrow::compute::cast(&col, &DataType::Utf8)?;
                let s = s.as_string::<i32>();
                let keys = (0..s.len())
                    .map(|i| {
                        if s.is_null(i) {
                            "(null)".to_owned()
                        } else {
                            s.value(i).to_owned()
                        }
                    })
                    .collect();
                (Some(keys), t)
            }
            None => (None, DataType::Utf8),
        };
        let bounds = match (&l.lo, &l.hi) {
            (Some(lo), Some(hi)) => Some((floats(table, lo)?, floats(table, hi)?)),
            _ => None,
        };
        Ok(Self {
            x: floats(table, x)?,
            y: floats(table, &l.y)?,
            bounds,
            keep,
            facet,
            facet_type,
        })
    }

    /// The drawable points of panel `key` (all rows without a facet).
    fn series(&self, key: Option<&str>, log_x: bool, log_y: bool, dropped: &mut Dropped) -> Series {
        let mut s = Series {
            bounds: self.bounds.as_ref().map(|_| (Vec::new(), Vec::new())),
            ..Series::default()
        };
        for i in 0..self.x.len() {
            if !self.keep[i] {
                continue;
            }
            if let (Some(k), Some(f)) = (key, &self.facet)
                && f[i] != k
            {
                continue;
            }
            dropped.considered += 1;
            let (x, y) = (self.x[i], self.y[i]);
            if !(x.is_finite() && y.is_finite()) {
                dropped.not_finite += 1;
                continue;
            }
            if (log_x && x <= 0.0) || (log_y && y <= 0.0) {
                dropped.off_log_axis += 1;
                if (log_x && x == 0.0) || (log_y && y == 0.0) {
                    dropped.zero += 1;
                }
                continue;
            }
            s.x.push(x);
            s.y.push(y);
            if let (Some((lo, hi)), Some((slo, shi))) = (&self.bounds, &mut s.bounds) {
                // A missing bound draws no bar on that side.
                let l = if lo[i].is_finite() { lo[i].min(y) } else { y };
                let h = if hi[i].is_finite() { hi[i].max(y) } else { y };
                slo.push(l);
                shi.push(h);
            }
        }
        s
    }
}

impl Stage for Plot {
    fn plan(&self, inputs: &[SchemaRef]) -> Result<StagePlan, PlanError> {
        let p = &self.params;
        let mut errors = Vec::new();
        let mut facet_checked = BTreeSet::new();
        for (i, l) in p.layers.iter().enumerate() {
            let Some(schema) = inputs.get(l.input) else {
                errors.push(
                    PlanError::invalid(format!(
                        "layer {i} reads input {}, but the stage has {} input{}",
                        l.input,
                        inputs.len(),
                        if inputs.len() == 1 { "" } else { "s" }
                    ))
                    .at_param(Some(&format!("layers[{i}].input"))),
                );
                continue;
            };
            let mut check = |name: &str, types: &[DataType], param: String| {
                if let Err(e) = check_column(schema, l.input, name, types, &param) {
                    errors.push(e);
                }
            };
            check(self.x_of(l), NUMERIC, Self::x_param(l, i));
            check(&l.y, NUMERIC, format!("layers[{i}].y"));
            if let Some(lo) = &l.lo {
                check(lo, NUMERIC, format!("layers[{i}].lo"));
            }
            if let Some(hi) = &l.hi {
                check(hi, NUMERIC, format!("layers[{i}].hi"));
            }
            if let Some(w) = &l.filter {
                check(w, &[DataType::Boolean], format!("layers[{i}].where"));
            }
            if let Some(f) = &p.facet
                && facet_checked.insert(l.input)
            {
                check(f, FACET_TYPES, "facet".into());
            }
        }
        PlanError::collect(errors)?;
        let (_, _, mut warnings) = self.axis_units(inputs);
        for k in 0..inputs.len() {
            if !p.layers.iter().any(|l| l.input == k) {
                warnings.push(format!("input {k} is not drawn by any layer"));
            }
        }
        let mut plan = StagePlan::new(vec![output_schema()])
            .needs(self.needs(inputs.len()))
            .whole_series();
        for w in warnings {
            plan = plan.warn(w);
        }
        Ok(plan)
    }

    fn run(&self, inputs: &[Table], ctx: &ExecCtx) -> Result<Vec<Table>, StageError> {
        let (fig, warnings, notes) = self.figure(inputs)?;
        for w in warnings {
            ctx.warn(w);
        }
        for n in notes {
            ctx.note(n);
        }
        let mut files = Vec::new();
        for format in &self.params.formats {
            let name = format!("{}.{}", self.params.file, format.extension());
            let path = ctx.result_file(&name)?;
            let bytes = match format {
                Format::Svg => render_svg(&fig).map_err(StageError::data)?.into_bytes(),
                Format::Png => {
                    let (w, h, rgb) = render_rgb(&fig).map_err(StageError::data)?;
                    encode_rgb(w, h, &rgb)
                }
            };
            std::fs::write(&path, bytes).map_err(|e| StageError::io(path.display(), e))?;
            files.push((name, format.extension()));
        }
        let panels = fig.panels.len().max(1) as u32;
        let points = fig.points() as u64;
        let columns: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(
                files.iter().map(|f| f.0.as_str()),
            )),
            Arc::new(StringArray::from_iter_values(files.iter().map(|f| f.1))),
            Arc::new(UInt32Array::from(vec![panels; files.len()])),
            Arc::new(UInt64Array::from(vec![points; files.len()])),
        ];
        Ok(vec![Table::from_columns(
            output_schema(),
            &columns,
            ctx.batch_rows,
        )?])
    }
}
