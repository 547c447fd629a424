//! What the figures are drawn with: plotters' bitmap backend on an RGB
//! buffer (text, axes, shapes), the DejaVu Sans subset committed in
//! `fonts/` for every label (plotters' `ab_glyph` rendering: no system
//! font, no fontconfig), and PNG output through the `png` crate.

use std::path::Path;
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;

use legible_policy::{Error, Result};

/// The font family every figure names; registered on first use.
pub const FONT: &str = "sans-serif";

/// DejaVu Sans cut to the characters the figures write (`fonts/README.md`).
static FONT_BYTES: &[u8] = include_bytes!("../fonts/DejaVuSans-subset.ttf");

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The bytes are a valid TTF (a test draws text with them), so this
        // cannot fail at run time.
        let ok = plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok();
        debug_assert!(ok, "the committed font does not parse");
    });
}

/// The drawing area a figure's closure draws on.
pub type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// What a drawing closure returns: plotters' errors, boxed.
pub type DrawResult = std::result::Result<(), Box<dyn std::error::Error>>;

/// A drawn figure: 8-bit RGB pixels, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    width: u32,
    height: u32,
    rgb: Vec<u8>,
}

impl Image {
    /// A `width` x `height` white image with `draw` run on it.
    pub fn draw(width: u32, height: u32, draw: impl FnOnce(&Area) -> DrawResult) -> Result<Image> {
        register_font();
        let mut rgb = vec![255u8; (width * height * 3) as usize];
        {
            let area = BitMapBackend::with_buffer(&mut rgb, (width, height)).into_drawing_area();
            draw(&area)
                .and_then(|()| area.present().map_err(Into::into))
                .map_err(|e| Error::argument("figure", format!("cannot draw the figure: {e}")))?;
        }
        Ok(Image { width, height, rgb })
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The colour of pixel `(x, y)`; `None` outside the image.
    pub fn pixel(&self, x: u32, y: u32) -> Option<[u8; 3]> {
        (x < self.width && y < self.height).then(|| {
            let i = ((y * self.width + x) * 3) as usize;
            [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
        })
    }

    /// The image as PNG bytes (8-bit RGB).
    pub fn to_png(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        let fail = |e: png::EncodingError| Error::argument("png", format!("cannot encode the figure: {e}"));
        {
            let mut enc = png::Encoder::new(&mut out, self.width, self.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc.write_header().map_err(fail)?;
            writer.write_image_data(&self.rgb).map_err(fail)?;
            writer.finish().map_err(fail)?;
        }
        Ok(out)
    }

    /// Write the image as a PNG file.
    pub fn write_png(&self, path: &Path) -> Result<()> {
        let bytes = self.to_png()?;
        std::fs::write(path, bytes).map_err(|source| Error::io(path, source))
    }
}

/// A text style in the figures' font.
pub fn text(size: f64, color: RGBColor) -> TextStyle<'static> {
    TextStyle {
        font: (FONT, size).into_font(),
        color: color.to_backend_color(),
        pos: plotters::style::text_anchor::Pos::default(),
    }
}

/// `style` anchored by its centre.
pub fn centred(style: TextStyle<'static>) -> TextStyle<'static> {
    style.pos(plotters::style::text_anchor::Pos::new(
        plotters::style::text_anchor::HPos::Center,
        plotters::style::text_anchor::VPos::Center,
    ))
}

/// `style` anchored by its left edge, centred vertically.
pub fn left(style: TextStyle<'static>) -> TextStyle<'static> {
    style.pos(plotters::style::text_anchor::Pos::new(
        plotters::style::text_anchor::HPos::Left,
        plotters::style::text_anchor::VPos::Center,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_is_drawn_in_the_committed_font() {
        let img = Image::draw(120, 40, |area| {
            area.draw(&Text::new("legible α τ", (4, 10), text(20.0, BLACK)))?;
            Ok(())
        })
        .unwrap();
        let dark = (0..120)
            .flat_map(|x| (0..40).map(move |y| (x, y)))
            .filter(|&(x, y)| img.pixel(x, y).unwrap()[0] < 128)
            .count();
        assert!(dark > 100, "{dark} dark pixels: the text was not drawn");
    }

    #[test]
    fn png_has_signature_and_size() {
        let png = Image::draw(7, 5, |_| Ok(())).unwrap().to_png().unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        assert_eq!(&png[12..16], b"IHDR");
        assert_eq!(u32::from_be_bytes(png[16..20].try_into().unwrap()), 7);
        assert_eq!(u32::from_be_bytes(png[20..24].try_into().unwrap()), 5);
    }
}
