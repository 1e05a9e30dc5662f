//! The drawing surface of the charts: plotters' RGB bitmap backend with our own text drawing.
//!
//! plotters 0.3.7's `ab_glyph` renderer drops each glyph's left side bearing, so narrow glyphs
//! (`.`, `l`, `i`) sit crooked against their neighbours. [`Canvas`] draws text itself with the
//! same font and the same advance widths plotters uses for its layout, glyphs placed at their
//! true bounds; everything else goes straight to the bitmap backend.

use std::sync::OnceLock;

use ab_glyph::{Font, FontRef, GlyphId, PxScale, ScaleFont};
use plotters::prelude::BitMapBackend;
use plotters_backend::text_anchor::{HPos, VPos};
use plotters_backend::{
    BackendColor, BackendCoord, BackendStyle, BackendTextStyle, DrawingBackend, DrawingErrorKind,
    FontStyle,
};

/// The faces text is drawn with, set once by the font loader.
pub(super) struct Faces {
    /// The regular face.
    pub regular: FontRef<'static>,
    /// The bold face (titles), when its file is present.
    pub bold: Option<FontRef<'static>>,
}

/// Set by `ensure_font` before any drawing.
pub(super) static FACES: OnceLock<Faces> = OnceLock::new();

/// plotters' bitmap backend over an RGB buffer, with correct glyph placement.
pub(super) struct Canvas<'a>(pub BitMapBackend<'a>);

type Error<'a> = DrawingErrorKind<<BitMapBackend<'a> as DrawingBackend>::ErrorType>;

impl<'a> DrawingBackend for Canvas<'a> {
    type ErrorType = <BitMapBackend<'a> as DrawingBackend>::ErrorType;

    fn get_size(&self) -> (u32, u32) {
        self.0.get_size()
    }
    fn ensure_prepared(&mut self) -> Result<(), Error<'a>> {
        self.0.ensure_prepared()
    }
    fn present(&mut self) -> Result<(), Error<'a>> {
        self.0.present()
    }
    fn draw_pixel(&mut self, point: BackendCoord, color: BackendColor) -> Result<(), Error<'a>> {
        self.0.draw_pixel(point, color)
    }
    fn draw_line<S: BackendStyle>(
        &mut self,
        from: BackendCoord,
        to: BackendCoord,
        style: &S,
    ) -> Result<(), Error<'a>> {
        self.0.draw_line(from, to, style)
    }
    fn draw_rect<S: BackendStyle>(
        &mut self,
        ul: BackendCoord,
        br: BackendCoord,
        style: &S,
        fill: bool,
    ) -> Result<(), Error<'a>> {
        self.0.draw_rect(ul, br, style, fill)
    }
    // Paths, circles and polygons: the trait's own rasterizers, which the bitmap backend
    // uses too, drawing through the pixel, line and rectangle calls above.
    fn blit_bitmap(
        &mut self,
        pos: BackendCoord,
        size: (u32, u32),
        src: &[u8],
    ) -> Result<(), Error<'a>> {
        self.0.blit_bitmap(pos, size, src)
    }

    fn draw_text<S: BackendTextStyle>(
        &mut self,
        text: &str,
        style: &S,
        pos: BackendCoord,
    ) -> Result<(), Error<'a>> {
        let colour = style.color();
        let Some(faces) = FACES.get() else {
            return self.0.draw_text(text, style, pos); // Unreachable: charts load the font first.
        };
        if colour.alpha == 0.0 || text.is_empty() {
            return Ok(());
        }
        let face = match style.style() {
            FontStyle::Bold => faces.bold.as_ref().unwrap_or(&faces.regular),
            _ => &faces.regular,
        };
        let size = style.size() as f32;
        let font = face.as_scaled(PxScale::from(size));
        // The box plotters lays text out with: advance widths, height size / 1.24.
        let (glyphs, width) = layout(&font, text);
        let height = size / 1.24;
        let dx = match style.anchor().h_pos {
            HPos::Left => 0.0,
            HPos::Center => -width / 2.0,
            HPos::Right => -width,
        };
        let dy = match style.anchor().v_pos {
            VPos::Top => 0.0,
            VPos::Center => -height / 2.0,
            VPos::Bottom => -height,
        };
        // Capitals centred in the box.
        let cap = font
            .outline_glyph(font.scaled_glyph('H'))
            .map_or(size * 0.6, |g| g.px_bounds().height());
        let baseline = (height + cap) / 2.0;
        let transform = style.transform();
        let (w, h) = self.get_size();
        for (id, caret) in glyphs {
            let glyph = id
                .with_scale_and_position(font.scale(), ab_glyph::point(caret + dx, baseline + dy));
            let Some(outline) = font.outline_glyph(glyph) else { continue };
            let bounds = outline.px_bounds();
            let mut result = Ok(());
            outline.draw(|gx, gy, coverage| {
                if result.is_err() || coverage <= 0.0 {
                    return;
                }
                let (x, y) = transform
                    .transform(bounds.min.x as i32 + gx as i32, bounds.min.y as i32 + gy as i32);
                let (x, y) = (pos.0 + x, pos.1 + y);
                if x >= 0 && y >= 0 && (x as u32) < w && (y as u32) < h {
                    let alpha = colour.alpha * f64::from(coverage.min(1.0));
                    result = self.0.draw_pixel((x, y), BackendColor { alpha, rgb: colour.rgb });
                }
            });
            result?;
        }
        Ok(())
    }
}

/// Each glyph of `text` with its pen position (advances and kerning), and the total width.
fn layout<F: Font>(font: &impl ScaleFont<F>, text: &str) -> (Vec<(GlyphId, f32)>, f32) {
    let mut glyphs = Vec::with_capacity(text.len());
    let mut caret = 0.0;
    for c in text.chars() {
        let id = font.glyph_id(c);
        if let Some(&(previous, _)) = glyphs.last() {
            caret += font.kern(previous, id);
        }
        glyphs.push((id, caret));
        caret += font.h_advance(id);
    }
    (glyphs, caret)
}
