//! Conv as a dense layer over output positions: the CPU path for
//! ungrouped convolutions with constant weights where the packed dense
//! kernel (`engine::dense`) exists.
//!
//! Each output position is one row of the dense kernel, its receptive
//! field (`kk = Cg*kh*kw` values) read in place from the input
//! (`in_place.rs`), and `PackedDense` multiplies the rows by the
//! transposed weights `[kk, M]`, packed once, with bias and ReLU in its
//! register tile. The result `[positions, M]` is channels-last (NHWC); when
//! the next op is a convolution it is handed on as a channels-last view
//! (`Tensor::permute` of the NHWC buffer, no copy), whose receptive fields
//! are then runs of `kw * C` values.
//!
//! This replaced copying each position's patch into a row buffer first
//! (and, for the special cases, a space-to-depth image or stride-1 kernel
//! row passes): at batch 256, one thread, the Nature CNN's three convs
//! went from 17.6 / 11.2 / 7.7 ms to 14.3 / 9.2 / 6.6 ms, since the patch
//! copies cost as much as a third of the multiply-adds and the kernel's
//! loads of the input overlap its arithmetic.
//!
//! Weights are packed in both patch orders, `(c, kh, kw)` for NCHW inputs
//! and `(kh, kw, c)` for channels-last ones.

use std::mem::MaybeUninit;
use std::ops::Range;
use std::sync::{Arc, Mutex};

use super::geometry::Axis;
use super::in_place::InPlace;
use super::layout::panel_width;
use super::layout::Order;
use crate::activation::Activation;
use crate::engine::dense::PackedDense;
use crate::engine::threads;
use crate::error::Error;

/// Input shapes whose geometry a conv keeps.
const GEOMETRIES: usize = 8;

/// The transposed weights, packed for both patch orders.
#[derive(Debug)]
pub(super) struct RowsConv {
    kk: usize,
    m: usize,
    nchw: PackedDense,
    nhwc: PackedDense,
    /// The in-place geometries of the last input shapes seen (a model's
    /// spatial size rarely changes, but nothing forbids it), at most
    /// `GEOMETRIES`.
    geometries: Mutex<Vec<Arc<InPlace>>>,
}

/// A conv's constant host weights and geometry, as the dense-kernel path
/// packs them.
#[derive(Clone, Copy)]
pub(super) struct ConvWeights<'a> {
    /// Row-major `[m, cg, kh, kw]`.
    pub weight: &'a [f32],
    /// `(m, cg, kh, kw)`.
    pub dims: (usize, usize, usize, usize),
    /// `[m]`.
    pub bias: Option<&'a [f32]>,
    pub act: Option<Activation>,
}

impl RowsConv {
    /// Both packings of `cw`; weights that are not `[m, cg, kh, kw]` or a
    /// bias that is not `[m]` are an [`Error::Argument`].
    pub fn new(cw: ConvWeights) -> Result<RowsConv, Error> {
        let ConvWeights {
            weight,
            dims: (m, cg, kh, kw),
            bias,
            act,
        } = cw;
        let kk = cg * kh * kw;
        if weight.len() != m * kk {
            return Err(Error::Argument {
                arg: "weight".into(),
                reason: format!(
                    "conv weights of {} floats are not [{m}, {cg}, {kh}, {kw}]",
                    weight.len()
                ),
            });
        }
        let mut nchw = vec![0f32; kk * m];
        let mut nhwc = vec![0f32; kk * m];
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
        Ok(RowsConv {
            kk,
            m,
            nchw: PackedDense::new(nchw, kk, m, bias, act)?,
            nhwc: PackedDense::new(nhwc, kk, m, bias, act)?,
            geometries: Mutex::new(Vec::new()),
        })
    }

    /// The in-place geometry of this input shape, built on first use.
    fn geometry(&self, order: Order, cg: usize, (ah, aw): (&Axis, &Axis)) -> Arc<InPlace> {
        let mut seen = self.geometries.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(g) = seen.iter().find(|g| g.is_for(order, cg, (ah, aw))) {
            return g.clone();
        }
        let g = Arc::new(InPlace::new(order, cg, (ah, aw)));
        if seen.len() == GEOMETRIES {
            seen.remove(0);
        }
        seen.push(g.clone());
        g
    }

    /// Convolve `n` images of `x` (`cg` channels, laid out as `order`) into
    /// `out`, `[n * oh * ow, m]` row-major (NHWC), every float of it written
    /// (so it may start uninitialised). `scratch` holds a
    /// padded copy of an image when the conv pads.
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
        out: &mut [MaybeUninit<f32>],
        scratch: &mut Vec<f32>,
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
            return self.run_images(x, order, n, cg, (ah, aw), out, scratch, all);
        }
        let per = n.div_ceil(threads);
        let parts: Vec<Mutex<&mut [MaybeUninit<f32>]>> = out[..n * p * self.m]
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
        out: &mut [MaybeUninit<f32>],
        parts: usize,
    ) {
        let (p, m, n_panels) = (ah.out * aw.out, self.m, self.nhwc.n_panels());
        let range = |i: usize| i * n_panels / parts..(i + 1) * n_panels / parts;
        let work = p * self.kk * m;
        let columns = threads::map_parts(parts, work, |i| {
            let ps = range(i);
            let mut buf = vec![MaybeUninit::uninit(); p * panel_width(m, &ps)];
            let mut scratch = Vec::new();
            self.run_images(x, order, 1, cg, (ah, aw), &mut buf, &mut scratch, ps);
            buf
        });
        for (i, buf) in columns.iter().enumerate() {
            let ps = range(i);
            let (c0, width) = (ps.start * 16, panel_width(m, &ps));
            for (dst, src) in out[..p * m].chunks_exact_mut(m).zip(buf.chunks_exact(width)) {
                // `src` was written whole by `run_images`.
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
        out: &mut [MaybeUninit<f32>],
        scratch: &mut Vec<f32>,
        ps: Range<usize>,
    ) {
        let dense = match order {
            Order::Nchw => &self.nchw,
            Order::Nhwc => &self.nhwc,
        };
        self.geometry(order, cg, (ah, aw))
            .run(dense, x, (order, cg), n, (ah, aw), out, scratch, ps)
    }
}
