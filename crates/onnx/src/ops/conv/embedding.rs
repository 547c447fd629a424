//! A convolution over embedded cells, folded into table lookups.
//!
//! Grid-world Q-networks (the paper's tunnel net, MiniGrid agents) embed
//! every cell of an integer grid and convolve the result:
//! `Conv(Transpose(Gather(E, I) + P))`, with `E` `[V, D]` a constant
//! table, `I` `[N, H, W]` the cells, `P` an optional constant added per
//! cell (positional embeddings) and the transpose `[0, 3, 1, 2]` to NCHW.
//! The conv is linear in its input and zero padding stays zero, so
//!
//! ```text
//! out[oy, ox, m] = bias[m] + sum over taps (i, j) inside the input of
//!                  T[i, j, I[iy, ix], m]  +  sum over the same taps of (W * P)
//! with T[i, j, v, m] = sum_d W[m, d, i, j] E[v, d]
//! ```
//!
//! The second sum does not depend on the cells: one constant map
//! `[OH, OW, M]` (bias included), made at plan time. A position then costs
//! `taps x M` additions of table rows instead of `taps x D x M`
//! multiply-adds, and the embedded grid is never materialised (the
//! tunnel-like fixture, D = 16: see the README's performance section).
//! The plan (`fuse_embedding_convs`) builds this kernel when the chain
//! matches and every intermediate has no other reader. The tables and the
//! image loops are the engine's
//! (`legible_core::engine::conv::HostEmbeddingConv`); this file finds the
//! table and offset and reads the cells.

use candle_core::Tensor;
use legible_core::error::kernel_error;
use legible_core::kernel_bail;

use super::super::activation::Activation;
use super::super::shape::with_host_indices;
use super::super::{Absorb, Kernel, KernelInfo, RunCtx};
use legible_core::engine::conv::{Axis, HostEmbeddingConv};

/// The embedding a conv reads, as the plan found it.
pub struct EmbeddingLookup<'a> {
    /// `[V, D]` f32.
    pub table: &'a Tensor,
    /// Added to every looked-up row: broadcastable to `[H, W, D]`.
    pub offset: Option<&'a Tensor>,
    /// The grid's height: the cells are `[N, h, w]`.
    pub h: usize,
    /// The grid's width.
    pub w: usize,
}

/// The fused kernel: integer cells `[N, H, W]` in, the conv's output out.
#[derive(Debug)]
pub(super) struct EmbeddingConv(HostEmbeddingConv);

impl EmbeddingConv {
    /// For a conv with host weights `[M, D, kh, kw]` (row-major), bias
    /// `[M]` and resolved axes over `lookup`'s grid; `None` when the table
    /// or offset does not fit (shapes, dtype, size).
    pub fn new(
        weight: &[f32],
        (m, d, kh, kw): (usize, usize, usize, usize),
        bias: Option<&[f32]>,
        act: Option<Activation>,
        (ah, aw): (Axis, Axis),
        lookup: &EmbeddingLookup,
    ) -> Option<EmbeddingConv> {
        let &[vocab, dim] = lookup.table.dims() else {
            return None;
        };
        if !HostEmbeddingConv::fits(weight.len(), (m, d, kh, kw), (vocab, dim)) {
            return None;
        }
        let (h, w) = (lookup.h, lookup.w);
        let table = lookup.table.flatten_all().ok()?.to_vec1::<f32>().ok()?;
        let offset = match lookup.offset {
            Some(p) => Some(broadcast_offset(p, h, w, d)?),
            None => None,
        };
        HostEmbeddingConv::new(
            weight,
            (m, d, kh, kw),
            bias,
            act,
            (ah, aw),
            &table,
            vocab,
            offset.as_deref(),
        )
        .map(EmbeddingConv)
    }

    fn run_host(&self, idx: &Tensor) -> candle_core::Result<Tensor> {
        let (ah, aw) = self.0.axes();
        let (h, w) = (ah.input, aw.input);
        let &[n, ih, iw] = idx.dims() else {
            kernel_bail!("expects cells [N, {h}, {w}], got {:?}", idx.dims());
        };
        if (ih, iw) != (h, w) {
            kernel_bail!("expects cells [N, {h}, {w}], got {:?}", idx.dims());
        }
        // The cells are checked and turned into table rows by the engine.
        with_host_indices(idx, |blocks| self.0.run(n, blocks))?
    }
}

/// The offset added after the lookup, as `[H, W, D]` host values; `None`
/// when it does not broadcast to that without the batch axis.
fn broadcast_offset(p: &Tensor, h: usize, w: usize, d: usize) -> Option<Vec<f32>> {
    let dims = p.dims();
    // `[1, H, W, D]`-style shapes drop their leading ones; a batch-sized
    // leading axis would make the offset depend on the row.
    let lead = dims.len().saturating_sub(3);
    if dims[..lead].iter().any(|&x| x != 1) {
        return None;
    }
    let p = p.reshape(&dims[lead..]).ok()?;
    let p = p.broadcast_as((h, w, d)).ok()?;
    p.to_dtype(candle_core::DType::F32)
        .ok()?
        .contiguous()
        .ok()?
        .flatten_all()
        .ok()?
        .to_vec1::<f32>()
        .ok()
}

impl Kernel for EmbeddingConv {
    fn info(&self) -> KernelInfo {
        // table lookups and adds per tap, not multiply-adds: left unknown, so the batch split keeps its row rule.
        KernelInfo {
            macs_per_output: None,
            ..KernelInfo::default()
        }
    }

    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let idx = inputs
            .first()
            .ok_or_else(|| kernel_error("embedding conv without its cells"))?;
        if !idx.device().is_cpu() {
            kernel_bail!("the embedding conv runs on the CPU");
        }
        Ok(vec![self.run_host(idx)?])
    }

    fn label(&self) -> String {
        let (ah, aw) = self.0.axes();
        let (m, vocab) = self.0.dims();
        let mut s = format!("EmbeddingConv({}x{} {}x{}", m, vocab, ah.kernel, aw.kernel);
        if ah.stride != 1 || aw.stride != 1 {
            s += &format!(" s{}x{}", ah.stride, aw.stride);
        }
        s += ")";
        if let Some(a) = self.0.activation() {
            s += "+";
            s += a.name();
        }
        s
    }

    fn absorb(&mut self, what: Absorb) -> bool {
        match what {
            Absorb::ChannelsLastOutput => self.emit_channels_last(),
            _ => false,
        }
    }
}

impl EmbeddingConv {
    pub(crate) fn emit_channels_last(&mut self) -> bool {
        self.0.set_channels_last_output();
        true
    }
}
