//! What a plot shows, independent of Arrow and of the drawing library: panels of series, each
//! series drawn in one of a few styles, plus titles and axis labels.

use serde::Deserialize;

/// How a layer's points are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Style {
    /// Markers only.
    Points,
    /// A solid line through the points in table order.
    Line,
    /// A dashed line through the points in table order.
    Dashed,
    /// A vertical line from the axis (0, or the bottom of a log axis) to each point, with a
    /// small marker on top: spectra.
    Stems,
    /// Markers with vertical bars from `lo` to `hi`: confidence intervals.
    Errorbars,
}

/// One layer's look; the same in every panel.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerLook {
    pub style: Style,
    /// Legend text; `None` keeps the layer out of the legend.
    pub label: Option<String>,
}

/// The points of one layer in one panel. Every value is finite, and positive on a log axis
/// (the stage removes the others before it builds a figure).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Series {
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    /// Lower and upper ends of the error bars (style `errorbars` only), per point.
    pub bounds: Option<(Vec<f64>, Vec<f64>)>,
}

impl Series {
    pub fn len(&self) -> usize {
        self.x.len()
    }

    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }
}

/// One panel: a title (the facet value) and one series per layer, in layer order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Panel {
    pub title: Option<String>,
    pub series: Vec<Series>,
}

/// A whole figure: a grid of panels sharing the layer looks, axis labels and legend.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    pub title: Option<String>,
    pub x_label: String,
    pub y_label: String,
    pub log_x: bool,
    pub log_y: bool,
    pub layers: Vec<LayerLook>,
    pub panels: Vec<Panel>,
    /// Panels per row.
    pub columns: usize,
    /// Size of one panel in pixels (width, height).
    pub panel_size: (u32, u32),
}

impl Figure {
    /// Rows and columns of the panel grid (a figure without panels shows one empty panel).
    pub fn grid(&self) -> (usize, usize) {
        let n = self.panels.len().max(1);
        let cols = self.columns.clamp(1, n);
        (n.div_ceil(cols), cols)
    }

    /// Points drawn in all panels together.
    pub fn points(&self) -> usize {
        self.panels
            .iter()
            .flat_map(|p| &p.series)
            .map(Series::len)
            .sum()
    }
}
