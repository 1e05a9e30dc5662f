//! PNG charts for training curves and evaluation reports: [`line_chart`] (several series, optional
//! log y for losses), [`bar_chart`] (grouped bars with error whiskers and value labels, like the
//! paper's tables) and [`plot_metrics`] (the curves of a run's `metrics.jsonl`).
//!
//! Drawn with `plotters` into an RGB buffer and written with `png`, atomically (temporary file,
//! then rename), so a reader never sees half a picture. Text uses DejaVu Sans from
//! [`FONT_PATH`] (Debian `fonts-dejavu-core`, installed by `make setup`), loaded once.
//! The legend sits in a strip between the title and the plot, so it never covers data.

mod axis;
mod bar;
mod line;
mod metrics;
mod text;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use text::{Canvas, Faces, FACES};

pub use bar::{BarChart, BarSeries};
pub use line::{LineChart, Series};
pub use metrics::{plot_metrics, read_metrics, MetricsLine};

/// The font every chart uses (Debian package `fonts-dejavu-core`).
pub const FONT_PATH: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";
/// Its bold face, used for titles when present.
const BOLD_FONT_PATH: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans-Bold.ttf";

/// A picture's size in pixels; every chart is 1000×600 unless it says otherwise.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PictureSize {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
}

impl Default for PictureSize {
    fn default() -> Self {
        Self { width: 1000, height: 600 }
    }
}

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
    #[error(transparent)]
    Io(#[from] vip_core::IoError),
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

/// Draws `spec` as a PNG at `path` (parent folders are created).
pub fn line_chart(path: &Path, spec: &LineChart) -> Result<(), PlotError> {
    let lines = line::usable_lines(spec)?;
    render(path, spec.size, |root| line::draw_lines(root, spec, &lines))
}

/// Draws `spec` as a PNG at `path` (parent folders are created).
pub fn bar_chart(path: &Path, spec: &BarChart) -> Result<(), PlotError> {
    bar::check_bars(spec)?;
    render(path, spec.size, |root| bar::draw_bars(root, spec))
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

/// Draws with `paint` on a white canvas of `size` and writes it to `path` atomically.
fn render(
    path: &Path,
    size: PictureSize,
    paint: impl FnOnce(&Area) -> DrawResult,
) -> Result<(), PlotError> {
    let PictureSize { width, height } = size;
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
    let io_err = |error| PlotError::Io(vip_core::IoError::new(path, error));
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io_err)?;
    }
    let encode_err =
        |e: png::EncodingError| PlotError::Draw { path: path.to_path_buf(), reason: e.to_string() };
    let mut bytes = Vec::new();
    let mut encoder = png::Encoder::new(&mut bytes, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(encode_err)?;
    writer.write_image_data(rgb).map_err(encode_err)?;
    writer.finish().map_err(encode_err)?;
    vip_core::fs::write_atomic(path, &bytes).map_err(io_err)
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
