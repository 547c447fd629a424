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
use crate::engine::dense::PackedDense;
use crate::onnx::ops::activation::Activation;

#[derive(Debug)]
pub(super) struct SpaceToDepth {
    s: usize,
    cg: usize,
    m: usize,
    /// Kernel rows and columns of the stride-1 form (`kh / s`, `kw / s`).
    kh: usize,
    kw: usize,
    /// Kernel row `Y` of the stride-1 form, `[(X, c, by, bx), M]`: the
    /// first with the bias, the last with the activation.
    by_kernel_row: Vec<PackedDense>,
}

impl SpaceToDepth {
    /// For `weight` `[m, cg, kh, kw]` with the same stride `s > 1` on both
    /// axes, `s` dividing both kernel sizes, and no dilation; else `None`.
    pub fn new(
        weight: &[f32],
        (m, cg, kh, kw): (usize, usize, usize, usize),
        (stride, dilation): ([usize; 2], [usize; 2]),
        bias: Option<&[f32]>,
        act: Option<Activation>,
    ) -> Option<SpaceToDepth> {
        let s = stride[0];
        if s < 2 || stride[1] != s || dilation != [1, 1] || kh % s != 0 || kw % s != 0 {
            return None;
        }
        let (kh2, kw2, c2) = (kh / s, kw / s, cg * s * s);
        let by_kernel_row = (0..kh2)
            .map(|ky| {
                let k = kw2 * c2;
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
                let b = if ky == 0 { bias } else { None };
                let a = if ky + 1 == kh2 { act } else { None };
                PackedDense::new(w, k, m, b, a)
            })
            .collect();
        Some(SpaceToDepth {
            s,
            cg,
            m,
            kh: kh2,
            kw: kw2,
            by_kernel_row,
        })
    }

    /// Convolve `n` NCHW images of `x` into `out`, `[n * oh * ow, m]`
    /// (NHWC). `scratch` holds the space-to-depth image and the virtual
    /// output rows.
    pub fn run(
        &self,
        x: &[f32],
        n: usize,
        (ah, aw): (&Axis, &Axis),
        out: &mut [f32],
        scratch: &mut Vec<f32>,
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
        assert!(out.len() >= n * oh * ow * m, "conv output too short");
        for img in 0..n {
            let src = &x[img * cg * h * w..][..cg * h * w];
            self.fill(src, (ah, aw), (h2, w2), xs);
            for (ky, dense) in self.by_kernel_row.iter().enumerate() {
                dense.run_into(&xs[ky * w2 * c2..], c2, rows, virt, m, ky > 0);
            }
            let dst = &mut out[img * oh * ow * m..][..oh * ow * m];
            for (oy, row) in dst.chunks_exact_mut(ow * m).enumerate() {
                row.copy_from_slice(&virt[oy * w2 * m..][..ow * m]);
            }
        }
    }

    /// The space-to-depth image `[h2, w2, (c, by, bx)]` of one NCHW image,
    /// zeros where it falls in the padding (the slack after it stays zero).
    fn fill(&self, src: &[f32], (ah, aw): (&Axis, &Axis), (h2, w2): (usize, usize), xs: &mut [f32]) {
        let (s, cg) = (self.s, self.cg);
        let (h, w) = (ah.input, aw.input);
        let c2 = cg * s * s;
        xs.fill(0.0);
        for y in 0..h2 {
            for c in 0..cg {
                for by in 0..s {
                    let iy = (s * y + by) as isize - ah.pad_begin as isize;
                    if iy < 0 || iy as usize >= h {
                        continue;
                    }
                    let line = &src[(c * h + iy as usize) * w..][..w];
                    for xx in 0..w2 {
                        let ix0 = (s * xx) as isize - aw.pad_begin as isize;
                        let at = (y * w2 + xx) * c2 + (c * s + by) * s;
                        let dst = &mut xs[at..at + s];
                        if ix0 >= 0 && ix0 as usize + s <= w {
                            copy_short(dst, &line[ix0 as usize..ix0 as usize + s]);
                        } else {
                            for (bx, d) in dst.iter_mut().enumerate() {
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
}
