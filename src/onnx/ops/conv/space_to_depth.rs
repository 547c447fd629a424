//! Strided convolutions of NCHW inputs as stride-1 ones, for the implicit
//! dense path: a `k x k` kernel with stride `s` (`s` divides `k`) over
//! `[C, H, W]` is a `k/s x k/s` kernel with stride 1 over the
//! space-to-depth image `[H/s, W/s, C*s*s]`, whose channel `(c, by, bx)` at
//! `(Y, X)` is input `(c, s*Y + by, s*X + bx)`. That image is built once
//! per image (runs of `s` values) with the padding in it; each kernel row
//! is then one accumulating dense pass over it (as in `rows.rs`), with no
//! patch copies. The Nature CNN's first conv (8x8, stride 4, C = 4) becomes
//! 2x2 over 21 x 21 x 64.

use super::geometry::Axis;
use super::im2col::copy_short;
use super::rows::{panel_width, ConvWeights, KernelRowPasses};

#[derive(Debug)]
pub(super) struct SpaceToDepth {
    s: usize,
    cg: usize,
    m: usize,
    /// Kernel rows and columns of the stride-1 form (`kh / s`, `kw / s`).
    kh: usize,
    kw: usize,
    /// Kernel row `Y` of the stride-1 form, `[(X, c, by, bx), M]`.
    by_kernel_row: KernelRowPasses,
}

impl SpaceToDepth {
    /// For `weight` `[m, cg, kh, kw]` with the same stride `s > 1` on both
    /// axes, `s` dividing both kernel sizes, and no dilation; else `None`.
    pub fn new(cw: ConvWeights) -> Option<SpaceToDepth> {
        let ConvWeights {
            weight,
            dims: (m, cg, kh, kw),
            stride,
            dilation,
            bias,
            act,
        } = cw;
        let s = stride[0];
        if s < 2 || stride[1] != s || dilation != [1, 1] || kh % s != 0 || kw % s != 0 {
            return None;
        }
        let (kh2, kw2, c2) = (kh / s, kw / s, cg * s * s);
        let k = kw2 * c2;
        let weights = (0..kh2)
            .map(|ky| {
                let mut w = vec![0f32; k * m];
                for kx in 0..kw2 {
                    for c in 0..cg {
                        for by in 0..s {
                            for bx in 0..s {
                                let row = kx * c2 + (c * s + by) * s + bx;
                                for o in 0..m {
                                    w[row * m + o] =
                                        weight[((o * cg + c) * kh + s * ky + by) * kw + s * kx + bx];
                                }
                            }
                        }
                    }
                }
                w
            })
            .collect();
        let by_kernel_row = KernelRowPasses::new(weights, k, m, bias, act);
        Some(SpaceToDepth {
            s,
            cg,
            m,
            kh: kh2,
            kw: kw2,
            by_kernel_row,
        })
    }

    /// Convolve `n` NCHW images of `x` into `out`, `[n * oh * ow, width]`
    /// (NHWC) for the output channels of panels `ps`. `scratch` holds the
    /// space-to-depth image and the virtual output rows.
    pub fn run(
        &self,
        x: &[f32],
        n: usize,
        (ah, aw): (&Axis, &Axis),
        out: &mut [f32],
        scratch: &mut Vec<f32>,
        ps: std::ops::Range<usize>,
    ) {
        let (s, cg, m) = (self.s, self.cg, self.m);
        let (h, w) = (ah.input, aw.input);
        let (oh, ow) = (ah.out, aw.out);
        let c2 = cg * s * s;
        // The stride-1 form reads rows Y < oh + kh - 1 and columns
        // X < ow + kw - 1; virtual outputs run over all `w2` columns.
        let (h2, w2) = (oh + self.kh - 1, ow + self.kw - 1);
        let rows = oh * w2;
        // Virtual outputs past `ow` read up to `kw * c2` past the end.
        let image = h2 * w2 * c2 + self.kw * c2;
        scratch.resize(image + rows * m, 0.0);
        let (xs, virt) = scratch.split_at_mut(image);
        assert!(x.len() >= n * cg * h * w, "conv input too short");
        let width = panel_width(m, &ps);
        assert!(out.len() >= n * oh * ow * width, "conv output too short");
        xs.fill(0.0);
        for img in 0..n {
            let src = &x[img * cg * h * w..][..cg * h * w];
            self.fill(src, (ah, aw), (h2, w2), xs);
            let dst = &mut out[img * oh * ow * width..][..oh * ow * width];
            self.by_kernel_row
                .run(xs, w2 * c2, c2, (w2, ow), virt, dst, ps.clone());
        }
    }

    /// The space-to-depth image `[h2, w2, (c, by, bx)]` of one NCHW image.
    /// Cells in the padding are never written: `xs` is zeroed once per call
    /// and every image writes the same cells.
    fn fill(&self, src: &[f32], (ah, aw): (&Axis, &Axis), (h2, w2): (usize, usize), xs: &mut [f32]) {
        let (s, cg) = (self.s, self.cg);
        let (h, w) = (ah.input, aw.input);
        let c2 = cg * s * s;
        // Columns whose `s` inputs are all inside: one fixed-size copy each.
        let pad = aw.pad_begin;
        let x_lo = pad.div_ceil(s).min(w2);
        let x_hi = if w + pad >= s {
            ((w + pad - s) / s + 1).clamp(x_lo, w2)
        } else {
            x_lo
        };
        for y in 0..h2 {
            for c in 0..cg {
                for by in 0..s {
                    let iy = (s * y + by) as isize - ah.pad_begin as isize;
                    if iy < 0 || iy as usize >= h {
                        continue;
                    }
                    let line = &src[(c * h + iy as usize) * w..][..w];
                    let base = y * w2 * c2 + (c * s + by) * s;
                    let interior = Interior {
                        line,
                        xs: &mut *xs,
                        base,
                        c2,
                        pad,
                        s,
                    };
                    match s {
                        2 => interior.copy::<2>(x_lo, x_hi),
                        3 => interior.copy::<3>(x_lo, x_hi),
                        4 => interior.copy::<4>(x_lo, x_hi),
                        _ => interior.copy_any(x_lo, x_hi),
                    }
                    for xx in (0..x_lo).chain(x_hi..w2) {
                        let ix0 = (s * xx) as isize - pad as isize;
                        let at = base + xx * c2;
                        for (bx, d) in xs[at..at + s].iter_mut().enumerate() {
                            let ix = ix0 + bx as isize;
                            if ix >= 0 && (ix as usize) < w {
                                *d = line[ix as usize];
                            }
                        }
                    }
                }
            }
        }
    }
}

/// One input line's interior columns into the space-to-depth image.
struct Interior<'a> {
    line: &'a [f32],
    xs: &'a mut [f32],
    base: usize,
    c2: usize,
    pad: usize,
    s: usize,
}

impl Interior<'_> {
    /// Fixed-size copies (a runtime length would be a `memcpy` call each).
    #[inline(always)]
    fn copy<const S: usize>(self, x_lo: usize, x_hi: usize) {
        for xx in x_lo..x_hi {
            let ix = S * xx - self.pad;
            let at = self.base + xx * self.c2;
            let d: &mut [f32; S] = (&mut self.xs[at..at + S]).try_into().expect("S values");
            d.copy_from_slice(&self.line[ix..ix + S]);
        }
    }

    fn copy_any(self, x_lo: usize, x_hi: usize) {
        for xx in x_lo..x_hi {
            let ix = self.s * xx - self.pad;
            let at = self.base + xx * self.c2;
            copy_short(&mut self.xs[at..at + self.s], &self.line[ix..ix + self.s]);
        }
    }
}
