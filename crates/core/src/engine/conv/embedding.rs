//! A convolution over embedded cells, folded into table lookups: the host
//! computation of the ONNX importer's embedding conv
//! (`onnx::ops::conv::embedding`, which finds the chain and reads the
//! cells).
//!
//! Grid-world Q-networks (the paper's tunnel net, MiniGrid agents) embed
//! every cell of an integer grid and convolve the result. The conv is
//! linear in its input and zero padding stays zero, so
//!
//! ```text
//! out[oy, ox, m] = bias[m] + sum over taps (i, j) inside the input of
//!                  T[i, j, I[iy, ix], m]  +  sum over the same taps of (W * P)
//! with T[i, j, v, m] = sum_d W[m, d, i, j] E[v, d]
//! ```
//!
//! with `E` `[V, D]` the table, `I` the cells and `P` an optional constant
//! added per cell (positional embeddings). The second sum does not depend
//! on the cells: one constant map `[OH, OW, M]` (bias included), made once.
//! A position then costs `taps x M` additions of table rows instead of
//! `taps x D x M` multiply-adds, and the embedded grid is never
//! materialised.

use crate::error::kernel_error;
use crate::kernel_bail;
use candle_core::{Device, Tensor};

use super::geometry::Axis;
use crate::activation::Activation;
use crate::engine::simd::{Simd, WithSimd};

/// Largest lookup table `[kh * kw * V, M]` the fold builds, in floats
/// (16 MiB): past that a vocabulary is a language model's, not a grid's.
const MAX_TABLE_FLOATS: usize = 4 << 20;

/// The fused kernel: integer cells `[N, H, W]` in, the conv's output out.
#[derive(Debug)]
pub struct HostEmbeddingConv {
    ah: Axis,
    aw: Axis,
    vocab: usize,
    m: usize,
    /// `[kh * kw, V, M]`.
    taps: Vec<f32>,
    /// `[OH, OW, M]`: the bias plus the offset's share.
    base: Vec<f32>,
    act: Option<Activation>,
    channels_last_out: bool,
}

impl HostEmbeddingConv {
    /// Whether [`HostEmbeddingConv::new`] builds tables for a conv with
    /// `weight_len` host weights `[M, D, kh, kw]` over a `[vocab, dim]`
    /// table: the shapes fit and the tables stay within their size limit.
    /// Checked before the table is copied to the host.
    pub fn fits(
        weight_len: usize,
        (m, d, kh, kw): (usize, usize, usize, usize),
        (vocab, dim): (usize, usize),
    ) -> bool {
        !(dim != d || vocab == 0 || weight_len != m * d * kh * kw || kh * kw * vocab * m > MAX_TABLE_FLOATS)
    }

    /// For a conv with host weights `[M, D, kh, kw]` (row-major), bias
    /// `[M]` and resolved axes over the grid, reading `table` `[V, D]`
    /// (row-major, `V = vocab`) and adding `offset` `[H, W, D]` to every
    /// looked-up row; `None` when they do not fit
    /// ([`HostEmbeddingConv::fits`], the table's and offset's lengths).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        weight: &[f32],
        (m, d, kh, kw): (usize, usize, usize, usize),
        bias: Option<&[f32]>,
        act: Option<Activation>,
        (ah, aw): (Axis, Axis),
        table: &[f32],
        vocab: usize,
        offset: Option<&[f32]>,
    ) -> Option<HostEmbeddingConv> {
        let (h, w) = (ah.input, aw.input);
        if !Self::fits(weight.len(), (m, d, kh, kw), (vocab, d))
            || table.len() != vocab * d
            || offset.is_some_and(|p| p.len() != h * w * d)
        {
            return None;
        }
        let at = |o: usize, c: usize, i: usize, j: usize| weight[((o * d + c) * kh + i) * kw + j] as f64;
        // T[i, j, v, o], summed in f64 and rounded once.
        let mut taps = vec![0f32; kh * kw * vocab * m];
        for i in 0..kh {
            for j in 0..kw {
                for v in 0..vocab {
                    let row = &table[v * d..][..d];
                    for o in 0..m {
                        let s: f64 = (0..d).map(|c| at(o, c, i, j) * row[c] as f64).sum();
                        taps[((i * kw + j) * vocab + v) * m + o] = s as f32;
                    }
                }
            }
        }
        let mut base = vec![0f32; ah.out * aw.out * m];
        for oy in 0..ah.out {
            for ox in 0..aw.out {
                for o in 0..m {
                    let mut s = bias.map_or(0.0, |b| b[o] as f64);
                    if let Some(p) = &offset {
                        for_each_tap(&ah, &aw, oy, ox, |i, j, iy, ix| {
                            let cell = &p[(iy * w + ix) * d..][..d];
                            s += (0..d).map(|c| at(o, c, i, j) * cell[c] as f64).sum::<f64>();
                        });
                    }
                    base[(oy * aw.out + ox) * m + o] = s as f32;
                }
            }
        }
        Some(HostEmbeddingConv {
            ah,
            aw,
            vocab,
            m,
            taps,
            base,
            act,
            channels_last_out: false,
        })
    }

    /// The two resolved axes (their `input` is the grid's size).
    pub fn axes(&self) -> (&Axis, &Axis) {
        (&self.ah, &self.aw)
    }

    /// `(output channels, vocabulary size)`.
    pub fn dims(&self) -> (usize, usize) {
        (self.m, self.vocab)
    }

    /// The activation applied to the output, if any.
    pub fn activation(&self) -> Option<Activation> {
        self.act
    }

    /// Return outputs as channels-last views (NHWC memory, NCHW shape).
    pub fn set_channels_last_output(&mut self) {
        self.channels_last_out = true;
    }

    /// The cells of `n` images, each checked against `V` (negative ones
    /// wrap, as Gather's do) and turned into its row offset (`v * M`).
    fn cell_offsets(&self, n: usize, blocks: &[&[i64]]) -> candle_core::Result<Vec<u32>> {
        let (h, w, m) = (self.ah.input, self.aw.input, self.m);
        let vocab = self.vocab;
        // Every cell checked and turned into its row offset once
        // (branch-free, so that it vectorises; the offender is looked for
        // only when there is one).
        let mut cells: Vec<u32> = Vec::with_capacity(n * h * w);
        let mut inside = true;
        for b in blocks {
            cells.extend(b.iter().map(|&v| {
                let j = v + ((v >> 63) & vocab as i64);
                inside &= (j as u64) < vocab as u64;
                (j as u32).wrapping_mul(m as u32)
            }));
        }
        match inside {
            true => Ok(cells),
            false => {
                let v = blocks
                    .iter()
                    .flat_map(|b| b.iter())
                    .find(|&&v| !(-(vocab as i64)..vocab as i64).contains(&v))
                    .copied()
                    .unwrap_or_default();
                Err(kernel_error(format!(
                    "Gather index {v} is out of range for an axis of size {vocab}"
                )))
            }
        }
    }

    /// `n` images of integer cells `[N, H, W]`, as row-major `blocks` of
    /// indices (checked against `V`; negative ones wrap, as Gather's do),
    /// to the conv's output `[N, M, OH, OW]` (a channels-last view when
    /// asked).
    pub fn run(&self, n: usize, blocks: &[&[i64]]) -> candle_core::Result<Tensor> {
        let cells = self.cell_offsets(n, blocks)?;
        let (h, w) = (self.ah.input, self.aw.input);
        let (oh, ow, m) = (self.ah.out, self.aw.out, self.m);
        if cells.len() != n * h * w {
            kernel_bail!("cells {:?} hold {} values", [n, h, w], cells.len());
        }
        let per_out = oh * ow * m;
        let mut nhwc = vec![0f32; n * per_out];
        for (img, out) in nhwc.chunks_exact_mut(per_out.max(1)).enumerate() {
            run_image(self, &cells[img * h * w..][..h * w], out);
        }
        if self.channels_last_out {
            return Tensor::from_vec(nhwc, (n, oh, ow, m), &Device::Cpu)?.permute((0, 3, 1, 2));
        }
        let mut out = vec![0f32; n * per_out];
        crate::engine::transpose::transpose_batched(&nhwc, n, oh * ow, m, &mut out);
        Tensor::from_vec(out, (n, m, oh, ow), &Device::Cpu)
    }
}

/// One image at the process's SIMD level (`engine::simd`): `cells`
/// `[H, W]` already turned into row offsets (`v * M`, checked below
/// `V * M`), `out` `[OH, OW, M]`.
fn run_image(k: &HostEmbeddingConv, cells: &[u32], out: &mut [f32]) {
    assert!(out.len() == k.base.len() && cells.len() >= k.ah.input * k.aw.input);
    crate::engine::simd::dispatch(Image { k, cells, out })
}

/// [`run_image`]'s arguments, checked.
struct Image<'a> {
    k: &'a HostEmbeddingConv,
    cells: &'a [u32],
    out: &'a mut [f32],
}

impl WithSimd for Image<'_> {
    type Output = ();

    /// One image, tap by tap: each tap's table rows are added to the
    /// outputs whose window it falls inside, a row of outputs at a time, so
    /// the inner loop is load, load, add, store with no dependency between
    /// positions (per position, one chain of `kh * kw` adds was latency
    /// bound).
    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) {
        let Image { k, cells, out } = self;
        let (m, stride, lanes) = (k.m, k.aw.stride, S::LANES);
        out.copy_from_slice(&k.base);
        let (dst, taps) = (out.as_mut_ptr(), k.taps.as_ptr());
        // Every tap's contribution to every output row it reaches, as runs
        // of positions (`valid_outputs` per tap: no divisions per
        // position). Loops, not a closure: a closure would be compiled
        // without the level's features.
        let (ah, aw) = (&k.ah, &k.aw);
        let tap_rows = k.vocab * m;
        for i in 0..ah.kernel {
            let (ylo, yhi) = ah.valid_outputs(i);
            for j in 0..aw.kernel {
                let (xlo, xhi) = aw.valid_outputs(j);
                if xlo >= xhi {
                    continue;
                }
                for oy in ylo..yhi {
                    let iy = oy * ah.stride + i * ah.dilation - ah.pad_begin;
                    // The input column of output `xlo` (inside: `valid_outputs`).
                    let ix = xlo * aw.stride + j * aw.dilation - aw.pad_begin;
                    let (table, first, cell) = (
                        (i * aw.kernel + j) * tap_rows,
                        oy * aw.out + xlo,
                        iy * aw.input + ix,
                    );
                    let count = xhi - xlo;
                    // The run's last cell is inside the image (`valid_outputs`);
                    // checked once here instead of per position.
                    assert!(
                        cell + (count - 1) * stride < cells.len(),
                        "a tap run reads past the cells"
                    );
                    let run = TapRun {
                        outs: dst.wrapping_add(first * m),
                        table: taps.wrapping_add(table),
                        cells: cells[cell..].as_ptr(),
                        count,
                        stride,
                        m,
                    };
                    // SAFETY: output position `first + o` is inside the image
                    // (`valid_outputs`), so its `M` values lie inside `out`;
                    // each cell is a checked offset below `V * M`
                    // (`cell_offsets`), so its row lies inside this tap's
                    // `V * M` block; the cells read are inside `cells`
                    // (asserted above).
                    unsafe {
                        // A row of exactly 1, 2 or 4 vectors (M = 16, 32, 64
                        // with AVX-512): the per-position loop unrolled, no
                        // lane loop or tail (the generic form cost the
                        // tunnel-like net ~10% at batch 256).
                        match (m % lanes == 0).then_some(m / lanes) {
                            Some(1) => add_rows::<S, 1>(s, run),
                            Some(2) => add_rows::<S, 2>(s, run),
                            Some(4) => add_rows::<S, 4>(s, run),
                            _ => add_rows::<S, 0>(s, run),
                        }
                    }
                }
            }
        }
        if let Some(a) = k.act {
            a.apply_slice(out);
        }
    }
}

/// One tap over one output row: outputs `outs`, `outs + M`, ... (`count`
/// of them) add the table rows at `table` picked by the cells at `cells`,
/// `cells + stride`, ...
#[derive(Clone, Copy)]
struct TapRun {
    outs: *mut f32,
    table: *const f32,
    cells: *const u32,
    count: usize,
    stride: usize,
    m: usize,
}

/// `run`'s rows added, `V` whole vectors per row (`M = V * LANES`), or
/// with `V == 0` any `M` (whole vectors, then a masked tail).
///
/// # Safety
/// `run.count` positions of `run.m` floats from `run.outs` are writable,
/// the cells `run.cells + o * run.stride` (`o < count`) readable, and each
/// cell an offset of a row of `m` floats inside the table at `run.table`.
#[inline(always)]
unsafe fn add_rows<S: Simd, const V: usize>(s: S, run: TapRun) {
    let (m, lanes) = (run.m, S::LANES);
    // SAFETY: the caller's contract (above) covers every pointer below.
    unsafe {
        for o in 0..run.count {
            let out = run.outs.add(o * m);
            let row = run.table.add(*run.cells.add(o * run.stride) as usize);
            if V > 0 {
                for v in 0..V {
                    let at = v * lanes;
                    s.store(out.add(at), s.add(s.load(out.add(at)), s.load(row.add(at))));
                }
                continue;
            }
            let mut lane = 0;
            while lane + lanes <= m {
                s.store(out.add(lane), s.add(s.load(out.add(lane)), s.load(row.add(lane))));
                lane += lanes;
            }
            if lane < m {
                let n = m - lane;
                let sum = s.add(s.load_partial(out.add(lane), n), s.load_partial(row.add(lane), n));
                s.store_partial(out.add(lane), sum, n);
            }
        }
    }
}

/// Calls `f(i, j, iy, ix)` for the taps of output `(oy, ox)` that read
/// inside the input.
#[inline(always)]
fn for_each_tap(ah: &Axis, aw: &Axis, oy: usize, ox: usize, mut f: impl FnMut(usize, usize, usize, usize)) {
    let (ilo, ihi) = ah.valid_taps(oy);
    let (jlo, jhi) = aw.valid_taps(ox);
    for i in ilo..ihi {
        let iy = oy * ah.stride + i * ah.dilation - ah.pad_begin;
        for j in jlo..jhi {
            f(i, j, iy, aw.dilation * j + ox * aw.stride - aw.pad_begin);
        }
    }
}
