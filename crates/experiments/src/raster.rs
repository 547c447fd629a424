//! A small RGB canvas for the experiments' figures: filled rectangles,
//! thick lines, circles, rings and triangles with one-pixel anti-aliased
//! edges, alpha blending, and PNG output (the `png` crate; no system
//! libraries, no fonts).

use std::path::Path;

use legible_core::error::{Error, Result};

/// An sRGB colour.
pub type Rgb = [u8; 3];

/// A point in pixel coordinates (x right, y down; pixel `(i, j)` covers
/// `[i, i + 1) x [j, j + 1)`, its centre at `(i + 0.5, j + 0.5)`).
pub type Point = (f64, f64);

/// An RGB image being drawn: every drawing call clips at the edges and
/// mixes its colour into the pixels it covers.
#[derive(Debug, Clone, PartialEq)]
pub struct Canvas {
    width: usize,
    height: usize,
    /// RGB, row-major.
    data: Vec<u8>,
}

impl Canvas {
    /// A `width` x `height` pixel image filled with `background`.
    pub fn new(width: usize, height: usize, background: Rgb) -> Canvas {
        let data = background
            .iter()
            .copied()
            .cycle()
            .take(width * height * 3)
            .collect();
        Canvas { width, height, data }
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// The colour of pixel `(x, y)`; `None` outside the image.
    pub fn pixel(&self, x: usize, y: usize) -> Option<Rgb> {
        (x < self.width && y < self.height).then(|| {
            let i = (y * self.width + x) * 3;
            [self.data[i], self.data[i + 1], self.data[i + 2]]
        })
    }

    /// Mix `color` into pixel `(x, y)` with weight `alpha` in `[0, 1]`.
    pub fn blend(&mut self, x: i64, y: i64, color: Rgb, alpha: f64) {
        if x < 0 || y < 0 || x as usize >= self.width || y as usize >= self.height || alpha <= 0.0 {
            return;
        }
        let a = alpha.min(1.0);
        let i = (y as usize * self.width + x as usize) * 3;
        for (k, &c) in color.iter().enumerate() {
            let old = self.data[i + k] as f64;
            self.data[i + k] = (old + (c as f64 - old) * a).round() as u8;
        }
    }

    /// Fill the pixels whose centres lie in `[x0, x1) x [y0, y1)`, mixed in
    /// with weight `alpha`.
    pub fn fill_rect(&mut self, (x0, y0): Point, (x1, y1): Point, color: Rgb, alpha: f64) {
        let (i0, i1) = ((x0 - 0.5).ceil() as i64, (x1 - 0.5).ceil() as i64);
        let (j0, j1) = ((y0 - 0.5).ceil() as i64, (y1 - 0.5).ceil() as i64);
        for y in j0..j1 {
            for x in i0..i1 {
                self.blend(x, y, color, alpha);
            }
        }
    }

    /// Set every pixel of the box `(x0, y0)-(x1, y1)` to the coverage that
    /// `coverage(centre)` gives, mixed with `alpha`.
    fn shade(&mut self, lo: Point, hi: Point, color: Rgb, alpha: f64, coverage: impl Fn(Point) -> f64) {
        let x0 = lo.0.floor().max(0.0) as i64;
        let y0 = lo.1.floor().max(0.0) as i64;
        let x1 = (hi.0.ceil() as i64).min(self.width as i64);
        let y1 = (hi.1.ceil() as i64).min(self.height as i64);
        for y in y0..y1 {
            for x in x0..x1 {
                let c = coverage((x as f64 + 0.5, y as f64 + 0.5)).clamp(0.0, 1.0);
                self.blend(x, y, color, c * alpha);
            }
        }
    }

    /// A line of `width` pixels from `a` to `b`, round caps.
    pub fn line(&mut self, a: Point, b: Point, width: f64, color: Rgb, alpha: f64) {
        let r = width / 2.0;
        let lo = (a.0.min(b.0) - r - 1.0, a.1.min(b.1) - r - 1.0);
        let hi = (a.0.max(b.0) + r + 1.0, a.1.max(b.1) + r + 1.0);
        self.shade(lo, hi, color, alpha, |p| r + 0.5 - segment_distance(p, a, b));
    }

    /// A filled disc.
    pub fn disc(&mut self, c: Point, radius: f64, color: Rgb) {
        let pad = radius + 1.0;
        self.shade((c.0 - pad, c.1 - pad), (c.0 + pad, c.1 + pad), color, 1.0, |p| {
            radius + 0.5 - dist(p, c)
        });
    }

    /// A circle outline of `width` pixels centred on `radius`.
    pub fn ring(&mut self, c: Point, radius: f64, width: f64, color: Rgb) {
        let pad = radius + width + 1.0;
        self.shade((c.0 - pad, c.1 - pad), (c.0 + pad, c.1 + pad), color, 1.0, |p| {
            width / 2.0 + 0.5 - (dist(p, c) - radius).abs()
        });
    }

    /// A filled triangle, edges anti-aliased by 4x4 supersampling.
    pub fn triangle(&mut self, a: Point, b: Point, c: Point, color: Rgb) {
        let lo = (a.0.min(b.0).min(c.0) - 1.0, a.1.min(b.1).min(c.1) - 1.0);
        let hi = (a.0.max(b.0).max(c.0) + 1.0, a.1.max(b.1).max(c.1) + 1.0);
        self.shade(lo, hi, color, 1.0, |(px, py)| {
            let mut inside = 0;
            for i in 0..4 {
                for j in 0..4 {
                    let q = (
                        px - 0.5 + (i as f64 + 0.5) / 4.0,
                        py - 0.5 + (j as f64 + 0.5) / 4.0,
                    );
                    if in_triangle(q, a, b, c) {
                        inside += 1;
                    }
                }
            }
            inside as f64 / 16.0
        });
    }

    /// An arrow from `a` to `b`: a shaft of `width` and a head `head` long.
    pub fn arrow(&mut self, a: Point, b: Point, width: f64, head: f64, color: Rgb) {
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let len = (dx * dx + dy * dy).sqrt();
        if len == 0.0 {
            return;
        }
        let (ux, uy) = (dx / len, dy / len);
        let base = (b.0 - ux * head, b.1 - uy * head);
        self.line(a, (base.0 + ux, base.1 + uy), width, color, 1.0);
        let half = head * 0.6;
        self.triangle(
            b,
            (base.0 - uy * half, base.1 + ux * half),
            (base.0 + uy * half, base.1 - ux * half),
            color,
        );
    }

    /// The image as PNG bytes (8-bit RGB).
    pub fn to_png(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        let fail = |e: png::EncodingError| Error::argument("png", format!("cannot encode the figure: {e}"));
        {
            let mut enc = png::Encoder::new(&mut out, self.width as u32, self.height as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc.write_header().map_err(fail)?;
            writer.write_image_data(&self.data).map_err(fail)?;
            writer.finish().map_err(fail)?;
        }
        Ok(out)
    }

    /// Write the image as a PNG file.
    pub fn write_png(&self, path: &Path) -> Result<()> {
        let bytes = self.to_png()?;
        std::fs::write(path, bytes).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })
    }
}

fn dist(a: Point, b: Point) -> f64 {
    ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt()
}

fn segment_distance(p: Point, a: Point, b: Point) -> f64 {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len2 = dx * dx + dy * dy;
    let t = if len2 == 0.0 {
        0.0
    } else {
        (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / len2).clamp(0.0, 1.0)
    };
    dist(p, (a.0 + t * dx, a.1 + t * dy))
}

fn in_triangle(p: Point, a: Point, b: Point, c: Point) -> bool {
    let edge = |u: Point, v: Point| (v.0 - u.0) * (p.1 - u.1) - (v.1 - u.1) * (p.0 - u.0);
    let (e0, e1, e2) = (edge(a, b), edge(b, c), edge(c, a));
    (e0 >= 0.0 && e1 >= 0.0 && e2 >= 0.0) || (e0 <= 0.0 && e1 <= 0.0 && e2 <= 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_cover_what_they_should() {
        let mut c = Canvas::new(40, 30, [255, 255, 255]);
        c.fill_rect((0.0, 0.0), (10.0, 10.0), [0, 0, 0], 1.0);
        assert_eq!(c.pixel(9, 9), Some([0, 0, 0]));
        assert_eq!(c.pixel(10, 10), Some([255, 255, 255]));
        c.disc((25.0, 15.0), 4.0, [255, 0, 0]);
        assert_eq!(c.pixel(25, 15), Some([255, 0, 0]));
        assert_eq!(c.pixel(31, 15), Some([255, 255, 255]));
        c.triangle((30.0, 2.0), (38.0, 2.0), (34.0, 9.0), [0, 0, 255]);
        assert_eq!(c.pixel(34, 4), Some([0, 0, 255]));
        assert_eq!(c.pixel(31, 8), Some([255, 255, 255]));
        c.line((2.0, 25.0), (20.0, 25.0), 3.0, [0, 255, 0], 1.0);
        assert_eq!(c.pixel(10, 25), Some([0, 255, 0]));
        assert_eq!(c.pixel(10, 28), Some([255, 255, 255]));
        assert_eq!(c.pixel(40, 0), None);
    }

    #[test]
    fn png_has_signature_and_size() {
        let png = Canvas::new(7, 5, [1, 2, 3]).to_png().unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        assert_eq!(&png[12..16], b"IHDR");
        assert_eq!(u32::from_be_bytes(png[16..20].try_into().unwrap()), 7);
        assert_eq!(u32::from_be_bytes(png[20..24].try_into().unwrap()), 5);
    }
}
