//! Draws a [`Figure`] with plotters: as SVG text (always) and as an RGB image for PNG.
//!
//! Layout, top to bottom: the figure title, one legend for all panels (every panel has the same
//! layers, so a legend per panel would repeat itself and hide data), then the panel grid. Each
//! layer has its own colour and, so that the plot still reads when printed in grey, its own
//! marker shape or dash pattern.

use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::axis::Scale;
use super::decimate::{distinct_pixels, line_vertices, tallest_stems};
use super::figure::{Figure, LayerLook, Panel, Series, Style};
use super::font::{FAMILY, ensure_registered};

/// Colour-blind safe colours (Okabe and Ito), ordered so that neighbours also differ in
/// lightness.
const COLOURS: [RGBColor; 7] = [
    RGBColor(0, 0, 0),
    RGBColor(213, 94, 0),
    RGBColor(0, 114, 178),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(230, 159, 0),
    RGBColor(86, 180, 233),
];
/// Dash and gap lengths (pixels) of the k-th dashed layer.
const DASHES: [(i32, i32); 4] = [(10, 5), (4, 4), (18, 6), (2, 3)];
const GRID_MAJOR: RGBColor = RGBColor(205, 205, 205);
const GRID_MINOR: RGBColor = RGBColor(235, 235, 235);

// Plotters draws text at 1/1.24 of the size asked for (its size includes line spacing): these
// give 20, 16, 15, 14 and 14 pixel fonts.
const TITLE_SIZE: f64 = 24.8;
const PANEL_TITLE_SIZE: f64 = 19.8;
const AXIS_LABEL_SIZE: f64 = 18.6;
const TICK_SIZE: f64 = 17.4;
const LEGEND_SIZE: f64 = 17.4;
const LEGEND_ROW: u32 = 28;
const LEGEND_SAMPLE: i32 = 36;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Marker {
    Circle,
    Square,
    TriangleUp,
    Diamond,
    Cross,
    TriangleDown,
}

const MARKERS: [Marker; 6] = [
    Marker::Circle,
    Marker::Square,
    Marker::TriangleUp,
    Marker::Diamond,
    Marker::Cross,
    Marker::TriangleDown,
];

/// How layer `i` looks: its colour, marker and (for dashed lines) dash pattern.
#[derive(Debug, Clone, Copy)]
struct Pen {
    colour: RGBColor,
    marker: Marker,
    dash: (i32, i32),
}

fn pens(layers: &[LayerLook]) -> Vec<Pen> {
    let mut dashed = 0;
    layers
        .iter()
        .enumerate()
        .map(|(i, l)| {
            let dash = DASHES[dashed % DASHES.len()];
            if l.style == Style::Dashed {
                dashed += 1;
            }
            Pen {
                colour: COLOURS[i % COLOURS.len()],
                marker: MARKERS[i % MARKERS.len()],
                dash,
            }
        })
        .collect()
}

/// The figure's size in pixels.
pub fn figure_size(fig: &Figure) -> (u32, u32) {
    let (pw, ph) = fig.panel_size;
    let (rows, cols) = fig.grid();
    let width = pw * cols as u32;
    let legend = legend_height(fig, width);
    (width, title_height(fig) + legend + ph * rows as u32)
}

fn title_height(fig: &Figure) -> u32 {
    if fig.title.is_some() { 44 } else { 10 }
}

/// Legend entries with their text widths, broken into rows that fit `width`.
fn legend_rows(fig: &Figure, width: u32) -> Vec<Vec<(usize, u32)>> {
    let mut rows: Vec<Vec<(usize, u32)>> = Vec::new();
    let mut used = 0;
    let limit = width.saturating_sub(40);
    for (i, l) in fig.layers.iter().enumerate() {
        let Some(label) = &l.label else { continue };
        let text_w = text_width(label, LEGEND_SIZE);
        let entry = LEGEND_SAMPLE as u32 + 8 + text_w + 26;
        if rows.is_empty() || used + entry > limit {
            rows.push(Vec::new());
            used = 0;
        }
        rows.last_mut().expect("a row").push((i, text_w));
        used += entry;
    }
    rows
}

fn legend_height(fig: &Figure, width: u32) -> u32 {
    let n = legend_rows(fig, width).len() as u32;
    if n == 0 { 0 } else { n * LEGEND_ROW + 8 }
}

/// Width of `text` in the embedded font, in pixels.
fn text_width(text: &str, size: f64) -> u32 {
    let font = (FAMILY, size).into_font();
    font.box_size(text).map_or_else(
        // Only if the font is unusable, which ensure_registered has ruled out.
        |_| (text.chars().count() as f64 * size * 0.6) as u32,
        |(w, _)| w,
    )
}

/// The figure as an SVG document.
pub fn render_svg(fig: &Figure) -> Result<String, String> {
    ensure_registered()?;
    let size = figure_size(fig);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        draw_figure(fig, &root, false)?;
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(svg)
}

/// The figure as 8-bit RGB pixels (rows top to bottom) with its size.
pub fn render_rgb(fig: &Figure) -> Result<(u32, u32, Vec<u8>), String> {
    ensure_registered()?;
    let (w, h) = figure_size(fig);
    let mut rgb = vec![255u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        draw_figure(fig, &root, true)?;
        root.present().map_err(|e| e.to_string())?;
    }
    Ok((w, h, rgb))
}

/// `raster`: the backend fills a thick polyline as one polygon, which breaks up and grows spikes
/// where a dense line zigzags; lines are then drawn segment by segment.
fn draw_figure<DB: DrawingBackend>(
    fig: &Figure,
    root: &DrawingArea<DB, Shift>,
    raster: bool,
) -> Result<(), String> {
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(err)?;
    let (width, _) = root.dim_in_pixel();
    let pens = pens(&fig.layers);

    let (head, rest) = root.split_vertically(title_height(fig));
    if let Some(title) = &fig.title {
        let style = TextStyle::from((FAMILY, TITLE_SIZE, FontStyle::Bold).into_font())
            .pos(Pos::new(HPos::Center, VPos::Center));
        head.draw(&Text::new(title.clone(), (width as i32 / 2, 24), style))
            .map_err(err)?;
    }
    let (legend, grid) = rest.split_vertically(legend_height(fig, width));
    draw_legend(fig, &pens, &legend, width)?;

    let cells = grid.split_evenly(fig.grid());
    let empty = Panel::default();
    let panels: Vec<&Panel> = if fig.panels.is_empty() {
        vec![&empty]
    } else {
        fig.panels.iter().collect()
    };
    for (panel, cell) in panels.into_iter().zip(cells.iter()) {
        draw_panel(fig, &pens, panel, cell, raster)?;
    }
    Ok(())
}

fn draw_legend<DB: DrawingBackend>(
    fig: &Figure,
    pens: &[Pen],
    area: &DrawingArea<DB, Shift>,
    width: u32,
) -> Result<(), String> {
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let text_style =
        TextStyle::from((FAMILY, LEGEND_SIZE).into_font()).pos(Pos::new(HPos::Left, VPos::Center));
    for (r, row) in legend_rows(fig, width).iter().enumerate() {
        let total: u32 = row
            .iter()
            .map(|(_, w)| LEGEND_SAMPLE as u32 + 8 + w + 26)
            .sum::<u32>()
            - 26;
        let mut x = (width.saturating_sub(total) / 2) as i32;
        let y = (r as u32 * LEGEND_ROW + LEGEND_ROW / 2 + 2) as i32;
        for &(i, text_w) in row {
            let pen = pens[i];
            let look = &fig.layers[i];
            let style = ShapeStyle::from(pen.colour).stroke_width(2);
            let (x0, x1, mid) = (x, x + LEGEND_SAMPLE, x + LEGEND_SAMPLE / 2);
            match look.style {
                Style::Line => area
                    .draw(&PathElement::new(vec![(x0, y), (x1, y)], style))
                    .map_err(err)?,
                Style::Dashed => area
                    .draw(&DashedPathElement::new(
                        vec![(x0, y), (x1, y)],
                        pen.dash.0,
                        pen.dash.1,
                        style,
                    ))
                    .map_err(err)?,
                Style::Points => draw_marker(area, (mid, y), pen, 4).map_err(err)?,
                Style::Stems => area
                    .draw(&PathElement::new(
                        vec![(mid, y + 9), (mid, y - 9)],
                        ShapeStyle::from(pen.colour).stroke_width(2),
                    ))
                    .map_err(err)?,
                Style::Errorbars => {
                    draw_error_bar(area, (mid, y + 9), (mid, y - 9), pen).map_err(err)?;
                    draw_marker(area, (mid, y), pen, 3).map_err(err)?;
                }
            }
            let label = look.label.clone().unwrap_or_default();
            area.draw(&Text::new(label, (x1 + 8, y), text_style.clone()))
                .map_err(err)?;
            x = x1 + 8 + text_w as i32 + 26;
        }
    }
    Ok(())
}

/// The range of one axis over every value a panel draws.
fn panel_scales(fig: &Figure, panel: &Panel) -> (Scale, Scale) {
    let xs = panel.series.iter().flat_map(|s| s.x.iter().copied());
    let mut ys: Vec<f64> = Vec::new();
    let mut stems = false;
    for (s, look) in panel.series.iter().zip(&fig.layers) {
        ys.extend(&s.y);
        if let Some((lo, hi)) = &s.bounds {
            // A lower bound that a log axis cannot show is drawn to the axis' bottom edge.
            ys.extend(lo.iter().filter(|v| !fig.log_y || **v > 0.0));
            ys.extend(hi);
        }
        stems |= look.style == Style::Stems && !s.is_empty();
    }
    (
        Scale::fit(xs, fig.log_x, false),
        Scale::fit(ys, fig.log_y, stems),
    )
}

fn draw_panel<DB: DrawingBackend>(
    fig: &Figure,
    pens: &[Pen],
    panel: &Panel,
    cell: &DrawingArea<DB, Shift>,
    raster: bool,
) -> Result<(), String> {
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let (xs, ys) = panel_scales(fig, panel);
    let widest_tick = ys
        .major_ticks()
        .iter()
        .map(|v| text_width(&ys.label(*v), TICK_SIZE))
        .max()
        .unwrap_or(0);
    let mut builder = ChartBuilder::on(cell);
    builder
        .margin_top(8)
        .margin_bottom(6)
        .margin_left(6)
        .margin_right(22)
        .x_label_area_size(TICK_SIZE as u32 + AXIS_LABEL_SIZE as u32 + 24)
        .y_label_area_size(widest_tick + AXIS_LABEL_SIZE as u32 + 22);
    if let Some(t) = &panel.title {
        builder.caption(t, (FAMILY, PANEL_TITLE_SIZE, FontStyle::Bold));
    }
    let mut chart = builder.build_cartesian_2d(xs, ys).map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(fig.x_label.as_str())
        .y_desc(fig.y_label.as_str())
        .bold_line_style(GRID_MAJOR)
        .light_line_style(GRID_MINOR)
        .axis_style(BLACK)
        .label_style((FAMILY, TICK_SIZE))
        .axis_desc_style((FAMILY, AXIS_LABEL_SIZE))
        .draw()
        .map_err(err)?;
    let area = chart.plotting_area();
    // A full frame: a report figure reads as a box, not two loose axes.
    area.draw(&Rectangle::new(
        [(xs.lo, ys.lo), (xs.hi, ys.hi)],
        ShapeStyle::from(BLACK).stroke_width(1),
    ))
    .map_err(err)?;

    // In layer order: the recipe decides what lies on top.
    for (i, series) in panel.series.iter().enumerate().take(fig.layers.len()) {
        draw_series(area, series, fig.layers[i].style, pens[i], &ys, raster).map_err(err)?;
    }
    if panel.series.iter().all(Series::is_empty) {
        let (w, h) = area.dim_in_pixel();
        let style = TextStyle::from((FAMILY, AXIS_LABEL_SIZE).into_font())
            .color(&RGBColor(110, 110, 110))
            .pos(Pos::new(HPos::Center, VPos::Center));
        let note = Text::new(
            "no data to show".to_owned(),
            (w as i32 / 2, h as i32 / 2),
            style,
        );
        area.strip_coord_spec().draw(&note).map_err(err)?;
    }
    Ok(())
}

type PlotArea<'a, DB> = DrawingArea<DB, Cartesian2d<Scale, Scale>>;

fn draw_series<DB: DrawingBackend>(
    area: &PlotArea<'_, DB>,
    s: &Series,
    style: Style,
    pen: Pen,
    ys: &Scale,
    raster: bool,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let px: Vec<(f64, f64)> =
        s.x.iter()
            .zip(&s.y)
            .map(|(&x, &y)| {
                let (u, v) = area.map_coordinate(&(x, y));
                (f64::from(u), f64::from(v))
            })
            .collect();
    let point = |i: usize| (s.x[i], s.y[i]);
    let stroke = ShapeStyle::from(pen.colour).stroke_width(2);
    match style {
        Style::Line => {
            let pts: Vec<(f64, f64)> = line_vertices(&px).into_iter().map(point).collect();
            if raster {
                for w in pts.windows(2) {
                    area.draw(&PathElement::new(w.to_vec(), stroke))?;
                }
            } else {
                area.draw(&PathElement::new(pts, stroke))?;
            }
        }
        Style::Dashed => {
            let pts: Vec<(f64, f64)> = line_vertices(&px).into_iter().map(point).collect();
            area.draw(&DashedPathElement::new(pts, pen.dash.0, pen.dash.1, stroke))?;
        }
        Style::Points => {
            let shown = distinct_pixels(&px);
            // Smaller markers where there are many, so that they do not merge into a blot.
            let r = match shown.len() {
                0..=150 => 4,
                151..=400 => 3,
                _ => 2,
            };
            for i in shown {
                draw_marker(area, point(i), pen, r)?;
            }
        }
        Style::Stems => {
            // Stand on zero on a linear axis, on the bottom edge on a log axis.
            let foot = if ys.log { ys.lo } else { 0.0 };
            let base = f64::from(
                area.map_coordinate(&(s.x.first().copied().unwrap_or(0.0), foot))
                    .1,
            );
            let thin = ShapeStyle::from(pen.colour).stroke_width(1);
            for i in tallest_stems(&px, base) {
                area.draw(&PathElement::new(vec![(s.x[i], foot), point(i)], thin))?;
            }
        }
        Style::Errorbars => {
            let (lo, hi) = s
                .bounds
                .as_ref()
                .expect("error-bar layers carry their bounds");
            for i in 0..s.len() {
                let low = if ys.log && lo[i] <= 0.0 { ys.lo } else { lo[i] };
                draw_error_bar(area, (s.x[i], low), (s.x[i], hi[i]), pen)?;
            }
            for i in distinct_pixels(&px) {
                draw_marker(area, point(i), pen, 3)?;
            }
        }
    }
    Ok(())
}

/// A vertical bar from `low` to `high` with short caps.
fn draw_error_bar<DB: DrawingBackend, CT: CoordTranslate>(
    area: &DrawingArea<DB, CT>,
    low: CT::From,
    high: CT::From,
    pen: Pen,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>>
where
    CT::From: Clone,
{
    let style = ShapeStyle::from(pen.colour).stroke_width(1);
    area.draw(&PathElement::new(vec![low.clone(), high.clone()], style))?;
    for end in [low, high] {
        area.draw(&(EmptyElement::at(end) + PathElement::new(vec![(-4, 0), (4, 0)], style)))?;
    }
    Ok(())
}

/// One filled marker of the pen's shape, `r` pixels from centre to edge.
fn draw_marker<DB: DrawingBackend, CT: CoordTranslate>(
    area: &DrawingArea<DB, CT>,
    at: CT::From,
    pen: Pen,
    r: i32,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let fill = ShapeStyle::from(pen.colour).filled();
    let anchor = EmptyElement::at(at);
    match pen.marker {
        Marker::Circle => area.draw(&(anchor + Circle::new((0, 0), r, fill))),
        Marker::Square => area.draw(&(anchor + Rectangle::new([(-r, -r), (r, r)], fill))),
        Marker::TriangleUp => {
            area.draw(&(anchor + Polygon::new(vec![(0, -r - 1), (r + 1, r), (-r - 1, r)], fill)))
        }
        Marker::TriangleDown => {
            area.draw(&(anchor + Polygon::new(vec![(0, r + 1), (r + 1, -r), (-r - 1, -r)], fill)))
        }
        Marker::Diamond => area.draw(
            &(anchor + Polygon::new(vec![(0, -r - 1), (r + 1, 0), (0, r + 1), (-r - 1, 0)], fill)),
        ),
        Marker::Cross => {
            let line = ShapeStyle::from(pen.colour).stroke_width(2);
            area.draw(
                &(anchor
                    + PathElement::new(vec![(-r, -r), (r, r)], line)
                    + PathElement::new(vec![(-r, r), (r, -r)], line)),
            )
        }
    }
}
