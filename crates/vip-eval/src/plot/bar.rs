//! Grouped bar charts with error whiskers and value labels.

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::axis::*;
use super::*;
use super::{Area, DrawResult};

/// One series of a [`BarChart`]: one bar per group.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BarSeries {
    /// Legend entry (e.g. `ours (pre-trained)`).
    pub name: String,
    /// One value per group; `None` (or non-finite) leaves the slot empty, marked `n/a`.
    pub values: Vec<Option<f64>>,
    /// Error whiskers per group as absolute `(lower, upper)` bounds (e.g. a 95 % Wilson
    /// interval); empty for none, else one entry per group.
    pub errors: Vec<Option<(f64, f64)>>,
}

impl BarSeries {
    /// A series of values without whiskers.
    pub fn new(name: impl Into<String>, values: Vec<Option<f64>>) -> Self {
        Self { name: name.into(), values, errors: Vec::new() }
    }
}

/// Grouped bars: groups along x (e.g. tasks), one bar per series in each group.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BarChart {
    /// Title above the chart; empty for none.
    pub title: String,
    /// y-axis description (e.g. `success rate`).
    pub y_label: String,
    /// Top of the value scale (e.g. `Some(1.0)` for rates); `None` fits the data. The axis adds
    /// a little headroom above it for the value labels.
    pub y_max: Option<f64>,
    /// x-axis categories, in order.
    pub groups: Vec<String>,
    /// The series, one colour each, in legend order.
    pub series: Vec<BarSeries>,
    /// Picture size.
    pub size: PictureSize,
}

impl BarChart {
    /// An empty 1000×600 chart with a title, a y-axis description and its categories.
    pub fn new(title: impl Into<String>, y_label: impl Into<String>, groups: Vec<String>) -> Self {
        Self { title: title.into(), y_label: y_label.into(), groups, ..Self::default() }
    }
}

pub(super) fn check_bars(spec: &BarChart) -> Result<(), PlotError> {
    if spec.groups.is_empty() || spec.series.is_empty() {
        return Err(PlotError::Empty(format!(
            "bar chart `{}` needs groups and series",
            spec.title
        )));
    }
    for s in &spec.series {
        if s.values.len() != spec.groups.len() {
            return Err(PlotError::Invalid(format!(
                "series `{}` has {} values for {} groups",
                s.name,
                s.values.len(),
                spec.groups.len()
            )));
        }
        if !s.errors.is_empty() && s.errors.len() != spec.groups.len() {
            return Err(PlotError::Invalid(format!(
                "series `{}` has {} error bounds for {} groups",
                s.name,
                s.errors.len(),
                spec.groups.len()
            )));
        }
    }
    if let Some(top) = spec.y_max.filter(|m| !m.is_finite() || *m <= 0.0) {
        return Err(PlotError::Invalid(format!("y_max {top} is not a positive number")));
    }
    if !spec.series.iter().flat_map(|s| &s.values).any(|v| v.is_some_and(f64::is_finite)) {
        return Err(PlotError::Empty(format!("bar chart `{}` has no values", spec.title)));
    }
    Ok(())
}

pub(super) fn draw_bars(area: &Area, spec: &BarChart) -> DrawResult {
    let err = |e: DrawingAreaErrorKind<_>| e.to_string();
    let legend: Vec<(&str, RGBColor)> =
        spec.series.iter().enumerate().map(|(i, s)| (s.name.as_str(), colour(i))).collect();
    let body = header(area, &spec.title, &legend, Swatch::Box)?;

    let value = |s: &BarSeries, g: usize| s.values[g].filter(|v| v.is_finite());
    let error = |s: &BarSeries, g: usize| {
        s.errors.get(g).copied().flatten().filter(|(lo, hi)| lo.is_finite() && hi.is_finite())
    };
    let extremes = spec.series.iter().flat_map(|s| {
        (0..spec.groups.len()).flat_map(move |g| {
            let (lo, hi) = error(s, g).unwrap_or((f64::NAN, f64::NAN));
            [value(s, g), Some(lo), Some(hi)].into_iter().flatten().filter(|v| v.is_finite())
        })
    });
    let (data_lo, data_hi) = extremes.fold((0f64, 0f64), |(lo, hi), v| (lo.min(v), hi.max(v)));
    let top = spec.y_max.unwrap_or(data_hi).max(data_hi);
    let top = if top > 0.0 { top } else { 1.0 };
    // Headroom for the labels above the tallest bars.
    let (y_lo, y_hi) = (if data_lo < 0.0 { data_lo * 1.12 } else { 0.0 }, top * 1.12);

    let groups = spec.groups.len();
    let centres: Vec<f64> = (0..groups).map(|g| g as f64 + 0.5).collect();
    let y_ticks = nice_ticks(
        y_lo,
        top,
        (body.dim_in_pixel().1.saturating_sub(60) as usize / 45).clamp(3, 10),
    );
    let mut chart = ChartBuilder::on(&body)
        .margin_left(12)
        .margin_right(28)
        .margin_top(6)
        .margin_bottom(10)
        .x_label_area_size(40)
        .y_label_area_size(78)
        .build_cartesian_2d(
            Ticked::new(0.0, groups as f64, centres, Vec::new()),
            Ticked::new(y_lo, y_hi, y_ticks.clone(), Vec::new()),
        )
        .map_err(err)?;
    let y_decimals = decimals(&y_ticks);
    let names = &spec.groups;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .bold_line_style(GRID)
        .axis_style(INK)
        .label_style(font(15.0).color(&INK))
        .axis_desc_style(font(16.0).color(&INK))
        .y_desc(spec.y_label.as_str())
        .x_label_formatter(&|x| names.get(x.floor().max(0.0) as usize).cloned().unwrap_or_default())
        .y_label_formatter(&|v| format_tick(*v, y_decimals))
        .draw()
        .map_err(err)?;

    // Each group holds its bars in the middle 80 %, with a sliver between neighbours.
    let slot = 0.8 / spec.series.len() as f64;
    let bar_px = {
        let (w, _) = chart.plotting_area().dim_in_pixel();
        (w as f64 / groups as f64 * slot) as i32
    };
    let label_size = (bar_px as f64 * 0.38).clamp(10.0, 15.0);
    let value_font = font(label_size).color(&INK);
    let missing_font = font(label_size).color(&RGBColor(150, 150, 150));
    let pixel_y = (y_hi - y_lo) / chart.plotting_area().dim_in_pixel().1 as f64;
    for (j, s) in spec.series.iter().enumerate() {
        for g in 0..groups {
            let left = g as f64 + 0.1 + j as f64 * slot;
            let (x0, x1, mid) = (left + slot * 0.06, left + slot * 0.94, left + slot / 2.0);
            let Some(v) = value(s, g) else {
                chart
                    .draw_series([Text::new(
                        "n/a",
                        (mid, 0.0 + 4.0 * pixel_y),
                        missing_font.pos(Pos::new(HPos::Center, VPos::Bottom)),
                    )])
                    .map_err(err)?;
                continue;
            };
            chart
                .draw_series([Rectangle::new([(x0, 0.0), (x1, v)], colour(j).filled())])
                .map_err(err)?;
            let mut label_at = v.max(0.0);
            if let Some((lo, hi)) = error(s, g) {
                let cap = slot * 0.18;
                let whisker = INK.stroke_width(2);
                chart
                    .draw_series([
                        PathElement::new(vec![(mid, lo), (mid, hi)], whisker),
                        PathElement::new(vec![(mid - cap, lo), (mid + cap, lo)], whisker),
                        PathElement::new(vec![(mid - cap, hi), (mid + cap, hi)], whisker),
                    ])
                    .map_err(err)?;
                label_at = label_at.max(hi);
            }
            let text = Text::new(
                format_value(v),
                (mid, label_at + 7.0 * pixel_y),
                value_font.pos(Pos::new(HPos::Center, VPos::Bottom)),
            );
            chart.draw_series([text]).map_err(err)?;
        }
    }
    Ok(())
}
