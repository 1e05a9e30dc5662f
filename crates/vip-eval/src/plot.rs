//! PNG charts for training curves and evaluation reports: [`line_chart`] (several series, optional
//! log y for losses), [`bar_chart`] (grouped bars with error whiskers and value labels, like the
//! paper's tables) and [`plot_metrics`] (the curves of a run's `metrics.jsonl`).
//!
//! Drawn with `plotters` into an RGB buffer and written with `png`, atomically (temporary file,
//! then rename), so a reader never sees half a picture. Text uses DejaVu Sans from
//! [`FONT_PATH`] (Debian `fonts-dejavu-core`, installed by `make setup`), loaded once.
//! The legend sits in a strip between the title and the plot, so it never covers data.

mod text;

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use text::{Canvas, Faces, FACES};

/// The font every chart uses (Debian package `fonts-dejavu-core`).
pub const FONT_PATH: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";
/// Its bold face, used for titles when present.
const BOLD_FONT_PATH: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans-Bold.ttf";

/// The keys [`plot_metrics`] draws when given none: the loss with its components, and the
/// learning rate.
pub const DEFAULT_METRIC_KEYS: &[&str] = &["loss", "lr"];

/// Why a chart could not be drawn or written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The font file could not be loaded.
    #[error("font {path}: {reason}; run `make setup` (or `apt-get install fonts-dejavu-core`)")]
    Font {
        /// The font file.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// A chart has nothing to draw: no series, or a series without a single usable point.
    #[error("nothing to plot: {0}")]
    Empty(String),
    /// The chart description is inconsistent (lengths, sizes).
    #[error("invalid chart: {0}")]
    Invalid(String),
    /// Reading the metrics or writing the picture failed.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said (shown in the message, so not chained as a source).
        error: std::io::Error,
    },
    /// A metrics file is malformed or holds none of the requested values.
    #[error("{path}: {reason}")]
    Metrics {
        /// The metrics file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// `plotters` or the PNG encoder failed.
    #[error("drawing {path}: {reason}")]
    Draw {
        /// The picture being drawn.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
}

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
#[derive(Debug, Clone, PartialEq)]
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
    /// Picture width in pixels (default 1000).
    pub width: u32,
    /// Picture height in pixels (default 600).
    pub height: u32,
}

impl Default for LineChart {
    fn default() -> Self {
        Self {
            title: String::new(),
            x_label: String::new(),
            y_label: String::new(),
            log_y: false,
            series: Vec::new(),
            width: 1000,
            height: 600,
        }
    }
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
#[derive(Debug, Clone, PartialEq)]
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
    /// Picture width in pixels (default 1000).
    pub width: u32,
    /// Picture height in pixels (default 600).
    pub height: u32,
}

impl Default for BarChart {
    fn default() -> Self {
        Self {
            title: String::new(),
            y_label: String::new(),
            y_max: None,
            groups: Vec::new(),
            series: Vec::new(),
            width: 1000,
            height: 600,
        }
    }
}

impl BarChart {
    /// An empty 1000×600 chart with a title, a y-axis description and its categories.
    pub fn new(title: impl Into<String>, y_label: impl Into<String>, groups: Vec<String>) -> Self {
        Self { title: title.into(), y_label: y_label.into(), groups, ..Self::default() }
    }
}

/// Draws `spec` as a PNG at `path` (parent folders are created).
pub fn line_chart(path: &Path, spec: &LineChart) -> Result<(), PlotError> {
    let lines = usable_lines(spec)?;
    render(path, spec.width, spec.height, |root| draw_lines(root, spec, &lines))
}

/// Draws `spec` as a PNG at `path` (parent folders are created).
pub fn bar_chart(path: &Path, spec: &BarChart) -> Result<(), PlotError> {
    check_bars(spec)?;
    render(path, spec.width, spec.height, |root| draw_bars(root, spec))
}

/// Draws the curves of `run_dir/metrics.jsonl` into one PNG at `out`: one panel per key,
/// stacked top to bottom, over `step`.
///
/// A key selects the field of that name and every field below it (`loss` draws `loss`,
/// `loss.l1`, `loss.nll`, …); an empty `keys` means [`DEFAULT_METRIC_KEYS`]. A panel has a log y
/// axis when its values are all positive and span more than a decade. Lines repeated after a
/// resume replace the earlier values of their steps; a malformed last line (a write in progress)
/// is ignored.
pub fn plot_metrics(run_dir: &Path, out: &Path, keys: &[&str]) -> Result<(), PlotError> {
    let file = run_dir.join("metrics.jsonl");
    let rows = read_metrics(&file)?;
    let keys = if keys.is_empty() { DEFAULT_METRIC_KEYS } else { keys };
    let mut panels = Vec::with_capacity(keys.len());
    for key in keys {
        let below = format!("{key}.");
        let mut by_field: BTreeMap<&str, BTreeMap<i64, f64>> = BTreeMap::new();
        for (step, fields) in &rows {
            for (name, value) in fields {
                if name == key || name.starts_with(&below) {
                    by_field.entry(name.as_str()).or_default().insert(*step, *value);
                }
            }
        }
        if by_field.is_empty() {
            let mut known: Vec<&str> =
                rows.iter().flat_map(|(_, f)| f.keys().map(String::as_str)).collect();
            known.sort_unstable();
            known.dedup();
            return Err(PlotError::Metrics {
                path: file,
                reason: format!("no numeric `{key}` (fields: {})", known.join(", ")),
            });
        }
        // The key itself first, then its components in name order.
        let mut series: Vec<Series> = by_field
            .into_iter()
            .map(|(name, steps)| {
                Series::new(name, steps.into_iter().map(|(s, v)| (s as f64, v)).collect())
            })
            .collect();
        series.sort_by_key(|s| s.name != *key);
        let values =
            series.iter().flat_map(|s| s.points.iter().map(|p| p.1)).filter(|v| v.is_finite());
        let (lo, hi) =
            values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
        let log_y = lo > 0.0 && hi / lo > 10.0;
        panels.push(LineChart {
            title: key.to_string(),
            x_label: "step".into(),
            y_label: key.to_string(),
            log_y,
            series,
            width: 1000,
            height: 380,
        });
    }
    let mut lines = Vec::with_capacity(panels.len());
    for panel in &panels {
        lines.push(
            usable_lines(panel)
                .map_err(|e| PlotError::Metrics { path: file.clone(), reason: e.to_string() })?,
        );
    }
    let height = 380 * panels.len() as u32;
    render(out, 1000, height, |root| {
        for ((area, panel), panel_lines) in
            root.split_evenly((panels.len(), 1)).iter().zip(&panels).zip(&lines)
        {
            draw_lines(area, panel, panel_lines)?;
        }
        Ok(())
    })
}

/// One line of `metrics.jsonl`: the step and its other numeric fields.
type MetricsLine = (i64, BTreeMap<String, f64>);

/// The lines of a metrics file that have a numeric `step` and at least one numeric field.
fn read_metrics(file: &Path) -> Result<Vec<MetricsLine>, PlotError> {
    let text = std::fs::read_to_string(file)
        .map_err(|error| PlotError::Io { path: file.to_path_buf(), error })?;
    let lines: Vec<(usize, &str)> =
        text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()).collect();
    let mut rows = Vec::with_capacity(lines.len());
    for (i, &(number, line)) in lines.iter().enumerate() {
        let value: serde_json::Value = match serde_json::from_str(line) {
            Ok(value) => value,
            Err(_) if i + 1 == lines.len() => break,
            Err(e) => {
                return Err(PlotError::Metrics {
                    path: file.to_path_buf(),
                    reason: format!("line {}: {e}", number + 1),
                })
            }
        };
        let Some(object) = value.as_object() else { continue };
        let Some(step) = object.get("step").and_then(serde_json::Value::as_f64) else { continue };
        let fields: BTreeMap<String, f64> = object
            .iter()
            .filter(|(k, _)| k.as_str() != "step")
            .filter_map(|(k, v)| v.as_f64().map(|v| (k.clone(), v)))
            .collect();
        if !fields.is_empty() {
            rows.push((step as i64, fields));
        }
    }
    if rows.is_empty() {
        return Err(PlotError::Metrics {
            path: file.to_path_buf(),
            reason: "no line with a numeric `step` and numeric values".into(),
        });
    }
    Ok(rows)
}

// ---------------------------------------------------------------------------------------------
// Rendering

type Area<'a> = DrawingArea<Canvas<'a>, Shift>;
type DrawResult = Result<(), String>;

/// Tableau 10: distinct in print and for the common colour-vision deficiencies.
const PALETTE: [RGBColor; 10] = [
    RGBColor(78, 121, 167),
    RGBColor(242, 142, 43),
    RGBColor(225, 87, 89),
    RGBColor(118, 183, 178),
    RGBColor(89, 161, 79),
    RGBColor(237, 201, 72),
    RGBColor(176, 122, 161),
    RGBColor(255, 157, 167),
    RGBColor(156, 117, 95),
    RGBColor(186, 176, 172),
];
const INK: RGBColor = RGBColor(40, 40, 40);
const GRID: RGBColor = RGBColor(225, 225, 225);
const FAINT_GRID: RGBColor = RGBColor(242, 242, 242);

fn colour(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

/// Registers DejaVu Sans with plotters, once per process; later calls repeat the first outcome.
fn ensure_font() -> Result<(), PlotError> {
    static LOADED: OnceLock<Result<(), String>> = OnceLock::new();
    let load = |path: &str| -> Result<&'static [u8], String> {
        let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
        Ok(Box::leak(bytes.into_boxed_slice()))
    };
    LOADED
        .get_or_init(|| {
            let unusable = || "not a usable TrueType font".to_string();
            let regular = load(FONT_PATH)?;
            // plotters measures text with the registered font; `Canvas` draws it.
            plotters::style::register_font("sans-serif", FontStyle::Normal, regular)
                .map_err(|_| unusable())?;
            let regular = ab_glyph::FontRef::try_from_slice(regular).map_err(|_| unusable())?;
            // Titles fall back to the regular face without the bold file.
            let bold = load(BOLD_FONT_PATH).ok().and_then(|bytes| {
                plotters::style::register_font("sans-serif", FontStyle::Bold, bytes).ok()?;
                ab_glyph::FontRef::try_from_slice(bytes).ok()
            });
            let _ = FACES.set(Faces { regular, bold });
            Ok(())
        })
        .clone()
        .map_err(|reason| PlotError::Font { path: FONT_PATH.into(), reason })
}

/// Draws with `paint` on a white `width`×`height` canvas and writes it to `path` atomically.
fn render(
    path: &Path,
    width: u32,
    height: u32,
    paint: impl FnOnce(&Area) -> DrawResult,
) -> Result<(), PlotError> {
    if !(64..=16384).contains(&width) || !(64..=16384).contains(&height) {
        return Err(PlotError::Invalid(format!("size {width}×{height} outside 64..=16384 pixels")));
    }
    ensure_font()?;
    let draw_err = |reason: String| PlotError::Draw { path: path.to_path_buf(), reason };
    let mut rgb = vec![255u8; width as usize * height as usize * 3];
    {
        let root =
            Canvas(BitMapBackend::with_buffer(&mut rgb, (width, height))).into_drawing_area();
        root.fill(&WHITE).map_err(|e| draw_err(e.to_string()))?;
        paint(&root).map_err(draw_err)?;
        root.present().map_err(|e| draw_err(e.to_string()))?;
    }
    write_png_atomic(path, width, height, &rgb)
}

fn write_png_atomic(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), PlotError> {
    fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> PlotError + '_ {
        move |error| PlotError::Io { path: path.to_path_buf(), error }
    }
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io_err(parent))?;
    }
    let name = path
        .file_name()
        .ok_or_else(|| PlotError::Invalid(format!("{}: not a file path", path.display())))?;
    let tmp = path.with_file_name(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id()));
    let written = (|| {
        let file = std::fs::File::create(&tmp).map_err(io_err(&tmp))?;
        let mut encoder = png::Encoder::new(BufWriter::new(file), width, height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let encode_err = |e: png::EncodingError| PlotError::Draw {
            path: path.to_path_buf(),
            reason: e.to_string(),
        };
        let mut writer = encoder.write_header().map_err(encode_err)?;
        writer.write_image_data(rgb).map_err(encode_err)?;
        writer.finish().map_err(encode_err)?;
        std::fs::rename(&tmp, path).map_err(io_err(path))
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

fn font(size: f64) -> FontDesc<'static> {
    FontDesc::new(FontFamily::SansSerif, size, FontStyle::Normal)
}

/// What a legend entry shows next to its name.
#[derive(Clone, Copy)]
enum Swatch {
    Line,
    Box,
}

/// Draws the title and a centred, wrapping legend strip; returns the area left for the plot.
fn header<'a>(
    area: &Area<'a>,
    title: &str,
    legend: &[(&str, RGBColor)],
    swatch: Swatch,
) -> Result<Area<'a>, String> {
    let err = |e: DrawingAreaErrorKind<_>| e.to_string();
    let (width, _) = area.dim_in_pixel();
    let mut top = 8i32;
    if !title.is_empty() {
        let title_font = FontDesc::new(FontFamily::SansSerif, 22.0, FontStyle::Bold).color(&INK);
        area.draw(&Text::new(
            title.to_string(),
            (width as i32 / 2, top),
            title_font.pos(Pos::new(HPos::Center, VPos::Top)),
        ))
        .map_err(err)?;
        top += 32;
    }
    let label_font = font(15.0).color(&INK);
    let (swatch_w, gap, spacing, row_h) = (26i32, 6i32, 22i32, 22i32);
    // Lay the entries out in rows no wider than the picture.
    let mut rows: Vec<Vec<(usize, i32)>> = vec![Vec::new()];
    let mut row_w = 0;
    for (i, (name, _)) in legend.iter().enumerate() {
        let (text_w, _) = area.estimate_text_size(name, &label_font).map_err(err)?;
        let entry_w = swatch_w + gap + text_w as i32;
        let needed = if row_w == 0 { entry_w } else { row_w + spacing + entry_w };
        if needed > width as i32 - 40 && row_w > 0 {
            rows.push(Vec::new());
            row_w = entry_w;
        } else {
            row_w = needed;
        }
        rows.last_mut().expect("one row").push((i, entry_w));
    }
    if !legend.is_empty() {
        for row in &rows {
            let total: i32 =
                row.iter().map(|(_, w)| w).sum::<i32>() + spacing * (row.len() as i32 - 1);
            let mut x = (width as i32 - total) / 2;
            let mid = top + row_h / 2;
            for &(i, entry_w) in row {
                let (name, colour) = legend[i];
                match swatch {
                    Swatch::Line => area.draw(&PathElement::new(
                        vec![(x, mid), (x + swatch_w, mid)],
                        colour.stroke_width(3),
                    )),
                    Swatch::Box => area.draw(&Rectangle::new(
                        [(x + 6, mid - 7), (x + swatch_w - 6, mid + 7)],
                        colour.filled(),
                    )),
                }
                .map_err(err)?;
                area.draw(&Text::new(
                    name.to_string(),
                    (x + swatch_w + gap, mid),
                    label_font.pos(Pos::new(HPos::Left, VPos::Center)),
                ))
                .map_err(err)?;
                x += entry_w + spacing;
            }
            top += row_h;
        }
        top += 4;
    }
    Ok(area.split_vertically(top).1)
}

/// The drawable points of each series (finite; positive on a log axis, then as log10).
fn usable_lines(spec: &LineChart) -> Result<Vec<Vec<(f64, f64)>>, PlotError> {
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

fn draw_lines(area: &Area, spec: &LineChart, lines: &[Vec<(f64, f64)>]) -> DrawResult {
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

fn check_bars(spec: &BarChart) -> Result<(), PlotError> {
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

fn draw_bars(area: &Area, spec: &BarChart) -> DrawResult {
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

// ---------------------------------------------------------------------------------------------
// Axes and labels

/// A linear f64 axis with ticks chosen here: labelled (bold) ones and grid-only (light) ones.
struct Ticked {
    lo: f64,
    hi: f64,
    bold: Vec<f64>,
    light: Vec<f64>,
}

impl Ticked {
    fn new(lo: f64, hi: f64, bold: Vec<f64>, light: Vec<f64>) -> Self {
        Self { lo, hi, bold, light }
    }
}

impl Ranged for Ticked {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        let along = (value - self.lo) / (self.hi - self.lo);
        (limit.0 as f64 + along * (limit.1 - limit.0) as f64).round() as i32
    }

    fn key_points<Hint: KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            self.light.clone()
        } else {
            self.bold.clone()
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.lo..self.hi
    }
}

/// `lo..hi` widened by `pad` of its span, or to a unit span when it is a single value.
fn widen(lo: f64, hi: f64, pad: f64) -> (f64, f64) {
    if hi - lo <= f64::EPSILON * hi.abs().max(1.0) {
        (lo - 0.5, hi + 0.5)
    } else {
        let margin = (hi - lo) * pad;
        (lo - margin, hi + margin)
    }
}

/// At most about `max_count` round ticks (1, 2 or 5 × 10^k apart) within `lo..=hi`.
fn nice_ticks(lo: f64, hi: f64, max_count: usize) -> Vec<f64> {
    let raw = (hi - lo) / max_count.max(1) as f64;
    let magnitude = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * magnitude)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * magnitude);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    // Multiplying (not accumulating) keeps ticks like 0.3 free of drift.
    (first..=last)
        .map(|k| k as f64 * step)
        .map(|t| if t.abs() < step * 1e-9 { 0.0 } else { t })
        .collect()
}

/// Ticks for a log10 axis given in log10 units: labelled ticks at decades, with 2 (3) and 5
/// between them while that keeps `max_labels` at most; grid lines at every 1..9 × 10^k.
fn log_ticks(lo: f64, hi: f64, max_labels: usize) -> (Vec<f64>, Vec<f64>) {
    let decades = (lo.floor() as i32)..=(hi.ceil() as i32);
    let within = |t: &f64| *t >= lo - 1e-9 && *t <= hi + 1e-9;
    let at = |k: i32, m: f64| k as f64 + m.log10();
    let with = |mantissas: &[f64]| -> Vec<f64> {
        decades
            .clone()
            .flat_map(|k| mantissas.iter().map(move |&m| at(k, m)))
            .filter(within)
            .collect()
    };
    // 2 and 3 are only 0.18 decades apart: 3 only on spans short enough to leave room.
    let finer: &[&[f64]] = if hi - lo < 1.2 {
        &[&[1.0, 2.0, 3.0, 5.0], &[1.0, 2.0, 5.0]]
    } else {
        &[&[1.0, 2.0, 5.0]]
    };
    let bold = finer
        .iter()
        .map(|m| with(m))
        .find(|ticks| ticks.len() <= max_labels)
        .unwrap_or_else(|| {
            // Every n-th decade on very long spans.
            let ticks = with(&[1.0]);
            let every = ticks.len().div_ceil(max_labels).max(1);
            ticks.into_iter().filter(|t| (t.round() as i64).rem_euclid(every as i64) == 0).collect()
        });
    let light =
        decades.flat_map(|k| (1..10).map(move |m| at(k, m as f64))).filter(within).collect();
    (bold, light)
}

/// Decimals that tell evenly spaced ticks apart (`0.0, 0.2, … 1.0`); `None` when the ticks
/// are too small or large for plain decimals, or not evenly spaced.
fn decimals(ticks: &[f64]) -> Option<usize> {
    let step = (ticks.get(1)? - ticks.first()?).abs();
    let largest = ticks.iter().fold(0f64, |m, t| m.max(t.abs()));
    if !(1e-3..1e5).contains(&step) || largest >= 1e5 {
        return None;
    }
    Some((-step.log10().floor()).max(0.0) as usize)
}

/// A tick label: `decimals` fixed decimals when given, else plain trimmed decimals for ordinary
/// magnitudes and `1e-4` style beyond them.
fn format_tick(v: f64, decimals: Option<usize>) -> String {
    let a = v.abs();
    if let Some(d) = decimals {
        // `-0.0` would print as "-0.0".
        return format!("{:.d$}", if a < 1e-12 { 0.0 } else { v });
    }
    if a == 0.0 {
        return "0".into();
    }
    // Slack for powers of ten computed as 0.000999…
    if !(0.999e-3..1e5).contains(&a) {
        return format!("{v:.1e}").replace(".0e", "e");
    }
    let s = format!("{v:.4}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// A value label on a bar: two decimals for rates, fewer for larger numbers.
fn format_value(v: f64) -> String {
    match v.abs() {
        a if a < 10.0 => format!("{v:.2}"),
        a if a < 100.0 => format!("{v:.1}"),
        _ => format!("{v:.0}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round() {
        let ticks = nice_ticks(0.0, 1.0, 8);
        let labels: Vec<String> = ticks.iter().map(|t| format_tick(*t, decimals(&ticks))).collect();
        assert_eq!(labels, ["0.0", "0.2", "0.4", "0.6", "0.8", "1.0"]);
        assert_eq!(
            nice_ticks(-0.5, 1000.5, 10),
            (0..=5).map(|k| k as f64 * 200.0).collect::<Vec<_>>()
        );
        let (bold, light) = log_ticks(-3.2, 0.4, 12);
        let labels: Vec<String> = bold.iter().map(|t| format_tick(10f64.powf(*t), None)).collect();
        assert_eq!(
            labels,
            ["0.001", "0.002", "0.005", "0.01", "0.02", "0.05", "0.1", "0.2", "0.5", "1", "2"]
        );
        let (bold, _) = log_ticks(-9.5, 1.0, 12);
        assert_eq!(bold, vec![-9.0, -8.0, -7.0, -6.0, -5.0, -4.0, -3.0, -2.0, -1.0, 0.0, 1.0]);
        assert!(light.len() > 20);
    }

    #[test]
    fn labels_read_well() {
        assert_eq!(format_tick(0.0001, None), "1e-4");
        assert_eq!(format_tick(0.25, None), "0.25");
        assert_eq!(format_tick(2000.0, decimals(&[0.0, 1000.0])), "2000");
        assert_eq!(format_tick(2.5e-4, decimals(&[0.0, 5e-5])), "2.5e-4");
        assert_eq!(format_value(0.7366), "0.74");
        assert_eq!(format_value(42.0), "42.0");
    }
}
