//! Conv as a dense layer over patch rows: the CPU path for ungrouped
//! convolutions with constant weights where the packed dense kernel
//! (`engine::dense`) exists.
//!
//! Each output position gets one row holding its receptive field (`kk =
//! Cg*kh*kw` values), and `PackedDense` multiplies a block of rows by the
//! transposed weights `[kk, M]`, packed once, with bias and ReLU in its
//! register tile. The result `[positions, M]` is channels-last (NHWC). This
//! beats the `[kk, positions]` im2col + `gemm` path because:
//! - a patch row is a few contiguous runs of the input (`kw` values per
//!   channel and kernel row from NCHW, `kw * C` from NHWC), where the
//!   `[kk, positions]` layout gathers every `stride`-th value;
//! - nothing is packed per call: the rows are the dense kernel's left
//!   operand as they are, and blocks of them stay in L1 between the copy
//!   and the multiply;
//! - the output needs no scatter, and when the next op is a convolution it
//!   is handed on as a channels-last view (`Tensor::permute` of the NHWC
//!   buffer, no copy), which that conv reads with runs of `kw * C`.
//!
//! Weights are packed in both patch orders, `(c, kh, kw)` for NCHW inputs
//! and `(kh, kw, c)` for channels-last ones.

use std::ops::Range;
use std::sync::Mutex;

use super::geometry::Axis;
use super::im2col::copy_short;
use super::space_to_depth::SpaceToDepth;
use crate::engine::dense::PackedDense;
use crate::engine::threads;
use crate::onnx::ops::activation::Activation;

/// Floats of patch rows copied before each multiply (64 KiB). Enough rows
/// (32 of the Nature CNN's 512-wide patches) that the dense kernel splits K
/// into blocks of 128 (`engine::dense::k_block`), whose weights stay in L1
/// while the rows stream from L2: its conv2 and conv3 took 8-10% less time
/// at batch 64 than with 32 KiB blocks, which kept each tile's whole-K
/// weights (128 KiB) in L2 instead. 128 and 256 KiB measured the same.
const BLOCK_FLOATS: usize = 16 * 1024;

/// The input's memory order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Order {
    /// `[N, C, H, W]`, contiguous.
    Nchw,
    /// `[N, H, W, C]`, contiguous (an NCHW tensor with channels-last strides).
    Nhwc,
}

/// The transposed weights, packed for both patch orders, and per kernel
/// row for the implicit path.
#[derive(Debug)]
pub(super) struct RowsConv {
    kk: usize,
    m: usize,
    nchw: PackedDense,
    nhwc: PackedDense,
    /// Kernel row `i` alone, `[(j, c), M]`, for the implicit path.
    by_kernel_row: KernelRowPasses,
    /// NCHW inputs of strided convs, where it applies.
    space_to_depth: Option<SpaceToDepth>,
}

/// A conv's constant host weights and geometry, as the dense-kernel paths
/// (this file's and `space_to_depth.rs`) pack them.
#[derive(Clone, Copy)]
pub(super) struct ConvWeights<'a> {
    /// Row-major `[m, cg, kh, kw]`.
    pub weight: &'a [f32],
    /// `(m, cg, kh, kw)`.
    pub dims: (usize, usize, usize, usize),
    pub stride: [usize; 2],
    pub dilation: [usize; 2],
    /// `[m]`.
    pub bias: Option<&'a [f32]>,
    pub act: Option<Activation>,
}

impl RowsConv {
    pub fn new(cw: ConvWeights) -> RowsConv {
        let ConvWeights {
            weight,
            dims: (m, cg, kh, kw),
            bias,
            act,
            ..
        } = cw;
        let kk = cg * kh * kw;
        assert_eq!(weight.len(), m * kk, "conv weights are not [m, cg, kh, kw]");
        let mut nchw = vec![0f32; kk * m];
        let mut nhwc = vec![0f32; kk * m];
        let per_row = kw * cg;
        for o in 0..m {
            for c in 0..cg {
                for i in 0..kh {
                    for j in 0..kw {
                        let v = weight[((o * cg + c) * kh + i) * kw + j];
                        nchw[((c * kh + i) * kw + j) * m + o] = v;
                        nhwc[((i * kw + j) * cg + c) * m + o] = v;
                    }
                }
            }
        }
        // The NHWC order's rows for kernel row `i` are its block `i`.
        let by_kernel_row = KernelRowPasses::new(
            (0..kh)
                .map(|i| nhwc[i * per_row * m..][..per_row * m].to_vec())
                .collect(),
            per_row,
            m,
            bias,
            act,
        );
        RowsConv {
            kk,
            m,
            nchw: PackedDense::new(nchw, kk, m, bias, act),
            nhwc: PackedDense::new(nhwc, kk, m, bias, act),
            by_kernel_row,
            space_to_depth: SpaceToDepth::new(cw),
        }
    }

    /// Whether NCHW inputs run here (space-to-depth) rather than through
    /// im2col + gemm.
    pub fn takes_nchw(&self) -> bool {
        self.space_to_depth.is_some()
    }

    /// Convolve `n` images of `x` (`cg` channels, laid out as `order`) into
    /// `out`, `[n * oh * ow, m]` row-major (NHWC). `col` is scratch.
    ///
    /// Outside a batch split (a batch too small for the plan to split by
    /// rows: under 32 rows per thread), more than one thread takes a share
    /// of the images, or, for one image, a share of the output channels
    /// (16-channel panels: each thread reads the whole input but only its
    /// part of the weights, and writes its columns into its own buffer,
    /// interleaved after). Sharing one image's output rows instead measured
    /// no faster (Nature CNN 277 -> 289 µs, tunnel-like 66 -> 73 µs at batch
    /// 1), the helper pulling all the weights into its own cache.
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &self,
        x: &[f32],
        order: Order,
        n: usize,
        cg: usize,
        (ah, aw): (&Axis, &Axis),
        out: &mut [f32],
        col: &mut Vec<f32>,
    ) {
        let (p, image) = (ah.out * aw.out, cg * ah.input * aw.input);
        let work = n * p * self.kk * self.m;
        let all = 0..self.nhwc.n_panels();
        let threads = threads::threads_for(work);
        if n == 1 && threads > 1 && all.len() >= 2 {
            return self.run_panel_split(x, order, cg, (ah, aw), out, threads.min(all.len()));
        }
        let threads = threads.min(n);
        if threads <= 1 {
            return self.run_images(x, order, n, cg, (ah, aw), out, col, all);
        }
        let per = n.div_ceil(threads);
        let parts: Vec<Mutex<&mut [f32]>> = out[..n * p * self.m]
            .chunks_mut(per * p * self.m)
            .map(Mutex::new)
            .collect();
        threads::for_each_part(parts.len(), work, |i| {
            let mut out = parts[i].lock().unwrap_or_else(|e| e.into_inner());
            let images = per.min(n - i * per);
            let mut scratch = Vec::new();
            let x = &x[i * per * image..];
            self.run_images(
                x,
                order,
                images,
                cg,
                (ah, aw),
                &mut out,
                &mut scratch,
                all.clone(),
            );
        });
    }

    /// One image's output channels in `parts` panel ranges, one per thread.
    fn run_panel_split(
        &self,
        x: &[f32],
        order: Order,
        cg: usize,
        (ah, aw): (&Axis, &Axis),
        out: &mut [f32],
        parts: usize,
    ) {
        let (p, m, n_panels) = (ah.out * aw.out, self.m, self.nhwc.n_panels());
        let range = |i: usize| i * n_panels / parts..(i + 1) * n_panels / parts;
        let work = p * self.kk * m;
        let columns = threads::map_parts(parts, work, |i| {
            let ps = range(i);
            let mut buf = vec![0f32; p * panel_width(m, &ps)];
            let mut scratch = Vec::new();
            self.run_images(x, order, 1, cg, (ah, aw), &mut buf, &mut scratch, ps);
            buf
        });
        for (i, buf) in columns.iter().enumerate() {
            let ps = range(i);
            let (c0, width) = (ps.start * 16, panel_width(m, &ps));
            for (dst, src) in out[..p * m].chunks_exact_mut(m).zip(buf.chunks_exact(width)) {
                dst[c0..c0 + width].copy_from_slice(src);
            }
        }
    }

    /// [`RowsConv::run`] on the calling thread, for the output channels of
    /// panels `ps` (`out`: `[n * oh * ow, width]`).
    #[allow(clippy::too_many_arguments)]
    fn run_images(
        &self,
        x: &[f32],
        order: Order,
        n: usize,
        cg: usize,
        (ah, aw): (&Axis, &Axis),
        out: &mut [f32],
        col: &mut Vec<f32>,
        ps: Range<usize>,
    ) {
        let p = ah.out * aw.out;
        let total = n * p;
        let width = panel_width(self.m, &ps);
        assert!(out.len() >= total * width, "conv output buffer too short");
        assert!(x.len() >= n * cg * ah.input * aw.input, "conv input too short");
        let block = (BLOCK_FLOATS / self.kk.max(1)).max(6) / 6 * 6;
        if col.len() < block * self.kk {
            col.resize(block * self.kk, 0.0);
        }
        let dense = match order {
            Order::Nchw => &self.nchw,
            Order::Nhwc => &self.nhwc,
        };
        if let (Order::Nchw, Some(s2d)) = (order, &self.space_to_depth) {
            return s2d.run(x, n, (ah, aw), out, col, ps);
        }
        if order == Order::Nhwc && implicit_pays(ah, aw, self.m) {
            return self.run_implicit(x, n, cg, (ah, aw), out, col, ps);
        }
        let taps = Taps::new(aw);
        let mut g0 = 0;
        while g0 < total {
            let rows = block.min(total - g0);
            let geo = Geometry {
                cg,
                ah,
                aw,
                taps: &taps,
            };
            fill_rows(x, order, &geo, g0, &mut col[..rows * self.kk]);
            dense.run_panels(
                col,
                self.kk,
                rows,
                &mut out[g0 * width..],
                width,
                false,
                ps.clone(),
            );
            g0 += rows;
        }
    }
}

impl RowsConv {
    /// Channels-last input without patch rows. In a zero-padded copy of an
    /// image whose width `wp` is a multiple of the horizontal stride `s`
    /// (the vertical one is 1), kernel row `i`'s patch segment of output
    /// `(oy, ox)` is `kw * C` contiguous values at `((oy + i*dh) * wp +
    /// ox*s) * C`. Over "virtual" outputs `ox < wp/s` that offset is
    /// `r * s * C` for `r = oy * (wp/s) + ox` (plus `i*dh*wp*C`),
    /// so each kernel row is one dense layer over the padded image read with
    /// row stride `s * C`, accumulated in place; the virtual columns past
    /// `ow` are computed and dropped. Chosen when they cost less than the
    /// patch copies (`implicit_pays`).
    #[allow(clippy::too_many_arguments)]
    fn run_implicit(
        &self,
        x: &[f32],
        n: usize,
        cg: usize,
        (ah, aw): (&Axis, &Axis),
        out: &mut [f32],
        scratch: &mut Vec<f32>,
        ps: Range<usize>,
    ) {
        let (h, w, s) = (ah.input, aw.input, aw.stride);
        let hp = h + ah.pad_begin + ah.pad_end;
        let wp = (w + aw.pad_begin + aw.pad_end).div_ceil(s) * s;
        let ov = wp / s;
        let (oh, ow, m) = (ah.out, aw.out, self.m);
        let rows = oh * ov;
        // The last virtual outputs read up to `kw * C` past the padded
        // image's end: slack, zeros.
        let padded = hp * wp * cg + (aw.kernel + s) * cg;
        scratch.resize(padded + rows * m, 0.0);
        let (xp, virt) = scratch.split_at_mut(padded);
        xp.fill(0.0);
        for img in 0..n {
            let src = &x[img * h * w * cg..][..h * w * cg];
            for (r, line) in src.chunks_exact(w * cg).enumerate() {
                let at = ((r + ah.pad_begin) * wp + aw.pad_begin) * cg;
                xp[at..at + w * cg].copy_from_slice(line);
            }
            let width = panel_width(m, &ps);
            let dst = &mut out[img * oh * ow * width..][..oh * ow * width];
            self.by_kernel_row
                .run(xp, ah.dilation * wp * cg, s * cg, (ov, ow), virt, dst, ps.clone());
        }
    }
}

/// One accumulating dense pass per kernel row over a padded image, the
/// first with the bias, the last with the activation: the implicit path
/// here and the space-to-depth one (`space_to_depth.rs`).
#[derive(Debug)]
pub(super) struct KernelRowPasses {
    passes: Vec<PackedDense>,
    m: usize,
}

impl KernelRowPasses {
    /// `weights[i]` row-major `[k, m]`, kernel row `i`'s.
    pub fn new(
        weights: Vec<Vec<f32>>,
        k: usize,
        m: usize,
        bias: Option<&[f32]>,
        act: Option<Activation>,
    ) -> Self {
        let last = weights.len().saturating_sub(1);
        let passes = weights
            .into_iter()
            .enumerate()
            .map(|(i, w)| {
                let b = if i == 0 { bias } else { None };
                let a = if i == last { act } else { None };
                PackedDense::new(w, k, m, b, a)
            })
            .collect();
        KernelRowPasses { passes, m }
    }

    /// Virtual output row `r` of pass `i` reads `x[i * row_step + r *
    /// x_stride..][..k]`; the `ov` virtual columns of every output row are
    /// summed in `virt` and the first `ow` of them copied to `out`
    /// (`[rows / ov * ow, width]`), for the output channels of panels `ps`
    /// (`width` of them: all `m` for `0..n_panels`).
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &self,
        x: &[f32],
        row_step: usize,
        x_stride: usize,
        (ov, ow): (usize, usize),
        virt: &mut [f32],
        out: &mut [f32],
        ps: Range<usize>,
    ) {
        let width = panel_width(self.m, &ps);
        let rows = out.len() / (ow * width) * ov;
        for (i, dense) in self.passes.iter().enumerate() {
            dense.run_panels(&x[i * row_step..], x_stride, rows, virt, width, i > 0, ps.clone());
        }
        for (oy, row) in out.chunks_exact_mut(ow * width).enumerate() {
            row.copy_from_slice(&virt[oy * ov * width..][..ow * width]);
        }
    }
}

/// Output channels of panels `ps` (16 each) of an `m`-channel layer.
pub(super) fn panel_width(m: usize, ps: &Range<usize>) -> usize {
    m.min(ps.end * 16).saturating_sub(ps.start * 16)
}

/// Whether the implicit path beats patch copies: horizontal dilation 1 (the
/// segments must be contiguous), vertical stride 1 (one output row per
/// padded input row keeps the row stride uniform), and the dropped virtual columns (`wp/s -
/// ow` per output row, each `M` outputs) cost less than copying the
/// patches, which costs about as much as `M / 2` outputs' multiply-adds per
/// position (measured on the tunnel-like and Nature CNN convs: implicit
/// wins at M = 8 and 16 with 10% extra columns, loses at M = 64).
fn implicit_pays(ah: &Axis, aw: &Axis, m: usize) -> bool {
    if aw.dilation != 1 || ah.stride != 1 {
        return false;
    }
    let s = aw.stride;
    let wp = (aw.input + aw.pad_begin + aw.pad_end).div_ceil(s) * s;
    let extra = wp / s - aw.out;
    extra * m < 2 * aw.out
}

/// What the patch copies need to know about the convolution.
struct Geometry<'a> {
    cg: usize,
    ah: &'a Axis,
    aw: &'a Axis,
    taps: &'a Taps,
}

/// The patch rows of global positions `g0..` (image-major) into `col`.
fn fill_rows(x: &[f32], order: Order, geo: &Geometry, g0: usize, col: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has the feature `fill_rows_avx512` is compiled for.
        return unsafe { fill_rows_avx512(x, order, geo, g0, col) };
    }
    fill_rows_impl(x, order, geo, g0, col)
}

/// [`fill_rows_impl`] compiled with AVX-512, so that the short copies are
/// single wide moves (the crate is otherwise built for baseline x86-64).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fill_rows_avx512(x: &[f32], order: Order, geo: &Geometry, g0: usize, col: &mut [f32]) {
    fill_rows_impl(x, order, geo, g0, col)
}

#[inline(always)]
fn fill_rows_impl(x: &[f32], order: Order, geo: &Geometry, g0: usize, col: &mut [f32]) {
    let (ah, aw, cg) = (geo.ah, geo.aw, geo.cg);
    let kk = cg * ah.kernel * aw.kernel;
    let per_image = cg * ah.input * aw.input;
    // Walk (image, oy, ox) along the rows: no divisions per row.
    let p = ah.out * aw.out;
    let (mut img, pos) = (g0 / p, g0 % p);
    let (mut oy, mut ox) = (pos / aw.out, pos % aw.out);
    for row in col.chunks_exact_mut(kk) {
        let image = &x[img * per_image..][..per_image];
        match order {
            Order::Nchw => patch_nchw(image, geo, oy, ox, row),
            Order::Nhwc => patch_nhwc(image, geo, oy, ox, row),
        }
        ox += 1;
        if ox == aw.out {
            ox = 0;
            oy += 1;
            if oy == ah.out {
                oy = 0;
                img += 1;
            }
        }
    }
}

/// Per output column: the kernel taps that fall inside the input.
struct Taps {
    valid: Vec<(usize, usize)>,
}

impl Taps {
    fn new(aw: &Axis) -> Taps {
        Taps {
            valid: (0..aw.out).map(|o| aw.valid_taps(o)).collect(),
        }
    }
}

/// The input row of kernel row `i` at output row `oy`, if inside.
#[inline(always)]
fn input_row(ah: &Axis, oy: usize, i: usize) -> Option<usize> {
    let r = (oy * ah.stride + i * ah.dilation) as isize - ah.pad_begin as isize;
    (r >= 0 && (r as usize) < ah.input).then_some(r as usize)
}

/// The input column of tap `j` at output column `ox` (inside by `Taps`).
#[inline(always)]
fn input_col(aw: &Axis, ox: usize, j: usize) -> usize {
    (ox * aw.stride + j * aw.dilation) - aw.pad_begin
}

/// Patch `(c, i, j)` of an NCHW image `[cg, h, w]`: runs of `kw` values.
#[inline(always)]
fn patch_nchw(x: &[f32], geo: &Geometry, oy: usize, ox: usize, row: &mut [f32]) {
    let (ah, aw, cg) = (geo.ah, geo.aw, geo.cg);
    let (h, w, kh, kw) = (ah.input, aw.input, ah.kernel, aw.kernel);
    let (lo, hi) = geo.taps.valid[ox];
    let full = lo == 0 && hi == kw && aw.dilation == 1;
    for c in 0..cg {
        let plane = &x[c * h * w..][..h * w];
        for i in 0..kh {
            let seg = &mut row[(c * kh + i) * kw..][..kw];
            let Some(r) = input_row(ah, oy, i) else {
                seg.fill(0.0);
                continue;
            };
            let line = &plane[r * w..][..w];
            if full {
                let at = input_col(aw, ox, 0);
                copy_short(seg, &line[at..at + kw]);
            } else {
                seg[..lo].fill(0.0);
                seg[hi..].fill(0.0);
                for j in lo..hi {
                    seg[j] = line[input_col(aw, ox, j)];
                }
            }
        }
    }
}

/// Patch `(i, j, c)` of a channels-last image `[h, w, cg]`: one run of
/// `kw * cg` values per kernel row when dilation is 1 and every tap is
/// inside, else runs of `cg`.
#[inline(always)]
fn patch_nhwc(x: &[f32], geo: &Geometry, oy: usize, ox: usize, row: &mut [f32]) {
    let (ah, aw, cg) = (geo.ah, geo.aw, geo.cg);
    let (w, kh, kw) = (aw.input, ah.kernel, aw.kernel);
    let (lo, hi) = geo.taps.valid[ox];
    let run = kw * cg;
    for i in 0..kh {
        let seg = &mut row[i * run..][..run];
        let Some(r) = input_row(ah, oy, i) else {
            seg.fill(0.0);
            continue;
        };
        let line = &x[r * w * cg..][..w * cg];
        if aw.dilation == 1 && lo < hi {
            // Taps lo..hi are adjacent input columns: one contiguous run.
            let at = input_col(aw, ox, lo) * cg;
            if lo > 0 {
                seg[..lo * cg].fill(0.0);
            }
            if hi < kw {
                seg[hi * cg..].fill(0.0);
            }
            copy_short(&mut seg[lo * cg..hi * cg], &line[at..at + (hi - lo) * cg]);
        } else {
            seg.fill(0.0);
            for j in lo..hi {
                let at = input_col(aw, ox, j) * cg;
                copy_short(&mut seg[j * cg..(j + 1) * cg], &line[at..at + cg]);
            }
        }
    }
}

#[cfg(test)]
mod timing {
    use super::*;

    fn axis(input: usize, kernel: usize, stride: usize, pad: usize) -> Axis {
        Axis {
            input,
            out: (input + 2 * pad - kernel) / stride + 1,
            kernel,
            stride,
            dilation: 1,
            pad_begin: pad,
            pad_end: pad,
        }
    }

    /// The patch copies alone, per image:
    /// `cargo test --release --lib conv::rows::timing -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn timing_fill() {
        for &(c, hw, k, s, pad) in &[
            (4, 84, 8, 4, 0),
            (32, 20, 4, 2, 0),
            (64, 9, 3, 1, 0),
            (16, 12, 3, 1, 1),
        ] {
            let (ah, aw) = (
                axis(hw, k, s, pad),
                axis(if hw == 12 { 20 } else { hw }, k, s, pad),
            );
            let x: Vec<f32> = (0..c * ah.input * aw.input).map(|v| v as f32).collect();
            let taps = Taps::new(&aw);
            let geo = Geometry {
                cg: c,
                ah: &ah,
                aw: &aw,
                taps: &taps,
            };
            let kk = c * k * k;
            let p = ah.out * aw.out;
            let mut col = vec![0f32; p * kk];
            for order in [Order::Nchw, Order::Nhwc] {
                let best = (0..7)
                    .map(|_| {
                        let t = std::time::Instant::now();
                        for _ in 0..50 {
                            fill_rows(&x, order, &geo, 0, &mut col);
                            std::hint::black_box(&col);
                        }
                        t.elapsed().as_secs_f64() * 1e6 / 50.0
                    })
                    .fold(f64::MAX, f64::min);
                println!("c {c:3} {hw}x{hw} k{k} s{s} {order:?}: {best:7.2} us/img");
            }
        }
    }
}
