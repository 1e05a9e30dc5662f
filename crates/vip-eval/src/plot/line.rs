//! Line charts: series over a shared x axis, optional log y.

use plotters::prelude::*;

use super::axis::*;
use super::*;
use super::{Area, DrawResult};

/// One line of a [`LineChart`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Series {
    /// Legend entry.
    pub name: String,
    /// `(x, y)` points in drawing order; non-finite points (and non-positive ones on a log
    /// axis) are skipped.
    pub points: Vec<(f64, f64)>,
}

impl Series {
    /// A series from a name and its points.
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self { name: name.into(), points }
    }
}

/// A chart of lines over a shared x axis, e.g. loss components over training steps.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LineChart {
    /// Title above the chart; empty for none.
    pub title: String,
    /// x-axis description (e.g. `step`).
    pub x_label: String,
    /// y-axis description (e.g. `loss`).
    pub y_label: String,
    /// Logarithmic y axis (for values spanning decades, like losses).
    pub log_y: bool,
    /// The lines, one colour each, in legend order.
    pub series: Vec<Series>,
    /// Picture size.
    pub size: PictureSize,
}

impl LineChart {
    /// An empty 1000×600 chart with a title and axis descriptions, linear y.
    pub fn new(
        title: impl Into<String>,
        x_label: impl Into<String>,
        y_label: impl Into<String>,
    ) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            ..Self::default()
        }
    }
}

/// The drawable points of each series (finite; positive on a log axis, then as log10).
pub(super) fn usable_lines(spec: &LineChart) -> Result<Vec<Vec<(f64, f64)>>, PlotError> {
    if spec.series.is_empty() {
        return Err(PlotError::Empty(format!("line chart `{}` has no series", spec.title)));
    }
    spec.series
        .iter()
        .map(|s| {
            let points: Vec<(f64, f64)> = s
                .points
                .iter()
                .filter(|(x, y)| x.is_finite() && y.is_finite() && (!spec.log_y || *y > 0.0))
                .map(|&(x, y)| (x, if spec.log_y { y.log10() } else { y }))
                .collect();
            if points.is_empty() {
                let why = if spec.log_y { "finite, positive" } else { "finite" };
                return Err(PlotError::Empty(format!(
                    "series `{}` of `{}` has no {why} point",
                    s.name, spec.title
                )));
            }
            Ok(points)
        })
        .collect()
}

pub(super) fn draw_lines(area: &Area, spec: &LineChart, lines: &[Vec<(f64, f64)>]) -> DrawResult {
    let err = |e: DrawingAreaErrorKind<_>| e.to_string();
    let mut legend: Vec<(&str, RGBColor)> =
        spec.series.iter().enumerate().map(|(i, s)| (s.name.as_str(), colour(i))).collect();
    if legend.len() == 1 && (legend[0].0.is_empty() || legend[0].0 == spec.y_label) {
        legend.clear(); // The axis already names the only line.
    }
    let body = header(area, &spec.title, &legend, Swatch::Line)?;

    let all = lines.iter().flatten();
    let (x_lo, x_hi, y_lo, y_hi) = all.fold(
        (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY),
        |r, &(x, y)| (r.0.min(x), r.1.max(x), r.2.min(y), r.3.max(y)),
    );
    let (x_lo, x_hi) = widen(x_lo, x_hi, 0.0);
    let (y_lo, y_hi) = widen(y_lo, y_hi, 0.05);
    // Labels about 30 px apart at the closest (log) or 45 px (linear).
    let plot_h = body.dim_in_pixel().1.saturating_sub(70) as usize;
    let (y_bold, y_light) = if spec.log_y {
        log_ticks(y_lo, y_hi, (plot_h / 30).max(3))
    } else {
        (nice_ticks(y_lo, y_hi, (plot_h / 45).clamp(3, 10)), Vec::new())
    };
    let x_ticks = nice_ticks(x_lo, x_hi, 10);
    let (x_decimals, y_decimals) = (decimals(&x_ticks), decimals(&y_bold));
    let log_y = spec.log_y;

    let mut chart = ChartBuilder::on(&body)
        .margin_left(12)
        .margin_right(28)
        .margin_top(6)
        .margin_bottom(10)
        .x_label_area_size(52)
        .y_label_area_size(84)
        .build_cartesian_2d(
            Ticked::new(x_lo, x_hi, x_ticks, Vec::new()),
            Ticked::new(y_lo, y_hi, y_bold, y_light),
        )
        .map_err(err)?;
    chart
        .configure_mesh()
        .bold_line_style(GRID)
        .light_line_style(FAINT_GRID)
        .axis_style(INK)
        .label_style(font(14.0).color(&INK))
        .axis_desc_style(font(16.0).color(&INK))
        .x_desc(spec.x_label.as_str())
        .y_desc(spec.y_label.as_str())
        .x_label_formatter(&|v| format_tick(*v, x_decimals))
        .y_label_formatter(&|v| {
            if log_y {
                format_tick(10f64.powf(*v), None)
            } else {
                format_tick(*v, y_decimals)
            }
        })
        .draw()
        .map_err(err)?;
    for (i, points) in lines.iter().enumerate() {
        let style = colour(i).stroke_width(2);
        chart.draw_series(LineSeries::new(points.iter().copied(), style)).map_err(err)?;
        // Sparse curves (evaluations every N steps) read better with their samples marked.
        if points.len() <= 25 {
            chart
                .draw_series(points.iter().map(|&p| Circle::new(p, 3, colour(i).filled())))
                .map_err(err)?;
        }
    }
    Ok(())
}
