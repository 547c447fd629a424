//! Dense layers `act(x W + b)` on the host, with the weights packed once at
//! load time into 16-column panels so that the inner loop is a register
//! tile of up to 6 rows x 64 columns: per step of K, four weight vectors
//! loaded, six inputs broadcast, 24 FMAs, and no per-call packing. The
//! Q-networks of RL policies are small (K and M of tens to hundreds, a few
//! hundred rows per call), where a general GEMM's packing and dispatch cost
//! as much as the arithmetic. Strided rows let a policy set run one
//! policy's layer on its block of columns of a shared buffer (see
//! `policy::stacked`) without copies.
//!
//! The tile is written once over `engine::simd::Simd` (`kernel.rs`) and
//! runs at the process's SIMD level: AVX-512, AVX2 + FMA, NEON, or
//! portable Rust, each with a tile sized for its register file.

use candle_core::Tensor;

use crate::activation::Activation;
use crate::error::Error;

mod kernel;
use crate::engine::simd::{self, Simd, WithSimd};
use kernel::{k_block, row_block, tile_dispatch, tile_panels, tile_rows, tile_vectors, Tile, TileRows};

/// One dense layer as the importer or a safetensors architecture found it.
#[derive(Debug, Clone)]
pub struct DenseLayer {
    /// `[K, M]`, f32.
    pub weight: Tensor,
    /// `[M]`, f32.
    pub bias: Option<Tensor>,
    /// Applied after the bias; `None` for a linear layer.
    pub activation: Option<Activation>,
}

impl DenseLayer {
    /// `K`, the width of an input row (dim 0 of `weight`).
    pub fn in_features(&self) -> usize {
        self.weight.dims()[0]
    }

    /// `M`, the width of an output row (dim 1 of `weight`).
    pub fn out_features(&self) -> usize {
        self.weight.dims()[1]
    }
}

const LANES: usize = 16;

/// 16 floats on a cache line of their own.
#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
struct Line([f32; LANES]);

/// The left operand of a call: where each row's K values are.
#[derive(Clone, Copy)]
pub(crate) enum Rows<'a> {
    /// Row `r` is `x[r * stride..][..K]`.
    Strided {
        /// The buffer holding every row.
        x: &'a [f32],
        /// Floats from one row's start to the next (at least `K`).
        stride: usize,
    },
    /// Row `r` is read in place from runs of `x` (see [`Gather`]).
    Gathered(Gather<'a>),
}

/// Rows made of runs of one buffer: row `r`'s K values are, for each
/// segment `s` in order, `x[starts[r] + segments[s]..][..run]`. A
/// convolution's receptive fields are such runs of its input (`kw` values
/// per channel and kernel row of an NCHW image, `kw * C` per kernel row of
/// an NHWC one), so it multiplies its weights without copying patches.
#[derive(Clone, Copy)]
pub(crate) struct Gather<'a> {
    /// The buffer the runs are read from (a conv's input image).
    pub x: &'a [f32],
    /// Offset in `x` of each row's first run: one entry per row.
    pub starts: &'a [usize],
    /// Offset of each run from its row's start; `K` is
    /// `segments.len() * run`.
    pub segments: &'a [usize],
    /// Floats per run.
    pub run: usize,
}

impl Rows<'_> {
    fn x(&self) -> &[f32] {
        match self {
            Rows::Strided { x, .. } => x,
            Rows::Gathered(g) => g.x,
        }
    }
}

impl Gather<'_> {
    /// The pieces of K block `k0..k0 + kn` as `(offset from a row's start,
    /// length)`: the contiguous runs of every row, in K order.
    fn pieces(&self, k0: usize, kn: usize, pieces: &mut Vec<(usize, usize)>) {
        pieces.clear();
        let mut k = k0;
        while k < k0 + kn {
            let (segment, within) = (k / self.run, k % self.run);
            let len = (self.run - within).min(k0 + kn - k);
            pieces.push((self.segments[segment] + within, len));
            k += len;
        }
    }
}
/// Weights from which [`Output::split_k`] splits K, and from which
/// `Linear` runs one row through the packed kernel: 1 MiB, past what stays
/// in cache between calls.
pub const SPLIT_K_FLOATS: usize = 1 << 18;

/// A dense layer with host weights, ready for [`PackedDense::run`], the
/// one entry ([`Input`] rows, an [`Output`]).
#[derive(Debug, Clone)]
pub struct PackedDense {
    k: usize,
    m: usize,
    /// `ceil(M / 16)` panels, each `[K, 16]` (zero-padded), one cache line
    /// per step of K (so that no vector load of them splits two lines).
    panels: Vec<Line>,
    /// `[ceil(M / 16) * 16]`, zero-padded (zeros when there is no bias).
    bias: Vec<f32>,
    act: Option<Activation>,
}

impl PackedDense {
    /// `weight` row-major `[k, m]`; `bias` of length `m`. A weight that is
    /// not `k * m` floats, or a bias that is not `m`, is an
    /// [`Error::Argument`] (a malformed checkpoint must not panic here).
    pub fn new(
        weight: Vec<f32>,
        k: usize,
        m: usize,
        bias: Option<&[f32]>,
        act: Option<Activation>,
    ) -> Result<Self, Error> {
        if Some(weight.len()) != k.checked_mul(m) {
            return Err(Error::Argument {
                arg: "weight".into(),
                reason: format!(
                    "a dense layer's weight has {} floats, not [{k}, {m}]",
                    weight.len()
                ),
            });
        }
        if let Some(b) = bias.filter(|b| b.len() != m) {
            return Err(Error::Argument {
                arg: "bias".into(),
                reason: format!("a dense layer's bias has {} floats, not {m}", b.len()),
            });
        }
        let n_panels = m.div_ceil(LANES);
        let mut panels = vec![Line([0.0; LANES]); n_panels * k];
        for kk in 0..k {
            for j in 0..m {
                let (p, lane) = (j / LANES, j % LANES);
                panels[p * k + kk].0[lane] = weight[kk * m + j];
            }
        }
        let mut padded = vec![0f32; n_panels * LANES];
        if let Some(b) = bias {
            padded[..m].copy_from_slice(b);
        }
        Ok(PackedDense {
            k,
            m,
            panels,
            bias: padded,
            act,
        })
    }

    /// `K`, the width of an input row.
    pub fn k(&self) -> usize {
        self.k
    }

    /// `M`, the width of an output row.
    pub fn m(&self) -> usize {
        self.m
    }

    /// The one entry: `out[r * stride + j] = act(sum_i x_r[i] W[i, j] + b[j])`
    /// for each row `x_r` of `input` and every column `j` the call covers
    /// (every column, or the panels [`Output::panels`] names, written from
    /// column 0); the rest of the output is left alone. [`Output`] says
    /// where and how: an initialised slice, memory that need not be
    /// initialised, or a `Vec` the call sizes to `[rows, M]`; accumulating
    /// into what the output holds instead of starting from the bias; K
    /// split across threads for a few rows of a large layer.
    ///
    /// Panics when the input's rows are not K long inside its buffer or the
    /// output is too short for them (a caller's bug, not a user's input).
    pub fn run(&self, input: Input<'_>, output: Output<'_>) {
        let Output {
            target,
            stride,
            accumulate,
            panels,
            split_k,
        } = output;
        let rows = input.rows;
        let contiguous = matches!(input.lhs, Rows::Strided { stride, .. } if stride == self.k);
        match target {
            Target::Vec(v) => {
                assert!(
                    !accumulate && panels.is_none(),
                    "a Vec output is a fresh [rows, M] buffer"
                );
                let n = rows * self.m;
                v.clear();
                if let (true, true, Rows::Strided { x, .. }) = (split_k, contiguous, input.lhs) {
                    if let Some(block) = self.split_k_block(rows) {
                        v.resize(n, 0.0);
                        return self.run_split_k(x, rows, v, block);
                    }
                }
                v.reserve(n);
                // The kernel writes every float of the first `n` before
                // anything reads one (no `accumulate`), so the buffer is not
                // zero-filled first (at batch 256 that fill was 6-8% of a
                // CartPole MLP's call).
                self.run_rows(
                    &input.lhs,
                    rows,
                    OutBuf::from(&mut v.spare_capacity_mut()[..n]),
                    self.m,
                    false,
                    0..self.n_panels(),
                );
                // SAFETY: `run_rows` wrote columns `0..m` of rows `0..rows`
                // at stride `m`: the first `n` floats.
                unsafe { v.set_len(n) };
            }
            Target::Slice { buf, init } => {
                assert!(init || !accumulate, "accumulating into uninitialised memory");
                if let (true, true, true, Rows::Strided { x, .. }) = (
                    split_k && init && !accumulate && panels.is_none(),
                    contiguous,
                    stride == self.m,
                    input.lhs,
                ) {
                    if let Some(block) = self.split_k_block(rows) {
                        // SAFETY: an initialised `&mut [f32]` made the buffer
                        // (`init`), borrowed for this call.
                        let out = unsafe { std::slice::from_raw_parts_mut(buf.ptr, buf.len) };
                        return self.run_split_k(x, rows, out, block);
                    }
                }
                let ps = panels.unwrap_or(0..self.n_panels());
                self.run_rows(&input.lhs, rows, buf, stride, accumulate, ps)
            }
        }
    }

    /// The rows of W in `ks` and the column panels in `ps` only (output
    /// column `j` of panel `ps.start` and up written at `j - 16 *
    /// ps.start`); the activation only with `finish` (a partial sum of
    /// [`PackedDense::run_split_k`] leaves it to the caller). Generic over
    /// the SIMD level; [`RangeCall`] runs it under [`simd::dispatch`].
    ///
    /// # Safety
    /// `lhs`, `rows`, `out` and `out_stride` have been checked against the
    /// layer's `k` and `m` (as `run_rows` does): every row of `lhs` holds
    /// `k` values and `out` holds `rows` rows of `out_stride >= m` floats,
    /// initialised where the call reads them (with `accumulate`).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn run_range<S: Simd>(
        &self,
        s: S,
        lhs: &Rows,
        rows: usize,
        out: OutBuf,
        out_stride: usize,
        accumulate: bool,
        (ks, ps): (std::ops::Range<usize>, std::ops::Range<usize>),
        finish: bool,
    ) {
        // SAFETY: the pointer arithmetic below stays inside `lhs`, the packed panels and `out`, whose sizes `run_rows` checked against `rows`, `k` and `out_stride`.
        unsafe {
            let n_panels = ps.end;
            let width = self.m.min(ps.end * LANES) - ps.start * LANES;
            let relu = finish && matches!(self.act, Some(Activation::Relu));
            let x = lhs.x().as_ptr();
            let mut starts = [std::ptr::null::<f32>(); 12];
            // A gathered call's pieces of each K block (allocated only for it).
            let mut gathered = Vec::new();
            // K in blocks whose slice of a 4-panel tile (`kc x 64` floats)
            // stays in L1 while every row tile of the call meets it; partial
            // sums wait in `out` between blocks.
            let kc = k_block(ks.len(), rows);
            let mut k0 = ks.start;
            while k0 < ks.end {
                let kn = kc.min(ks.end - k0);
                let (first, last) = (k0 == ks.start, k0 + kn == ks.end);
                let strided = [(k0, kn)];
                let pieces: &[(usize, usize)] = match lhs {
                    Rows::Strided { .. } => &strided,
                    Rows::Gathered(g) => {
                        g.pieces(k0, kn, &mut gathered);
                        &gathered
                    }
                };
                // Rows in blocks (see `row_block`), each met by every
                // column tile before the next.
                let rb = row_block::<S>(rows, n_panels - ps.start);
                let mut b0 = 0;
                while b0 < rows {
                    let b_end = (b0 + rb).min(rows);
                    let mut p0 = ps.start;
                    while p0 < n_panels {
                        let p = (n_panels - p0).min(tile_panels::<S>());
                        let cols = (self.m - p0 * LANES).min(p * LANES);
                        let t = Tile {
                            pieces,
                            panel: self.k * LANES,
                            w: self
                                .panels
                                .as_ptr()
                                .cast::<f32>()
                                .add(p0 * self.k * LANES + k0 * LANES),
                            bias: self.bias.as_ptr().add(p0 * LANES),
                            cols,
                            accumulate: accumulate || !first,
                            relu: relu && last,
                        };
                        let v = tile_vectors::<S>(p, cols);
                        let mut r0 = b0;
                        while r0 < b_end {
                            let r = (b_end - r0).min(tile_rows::<S>(v));
                            let tile_rows = match lhs {
                                Rows::Strided { stride, .. } => {
                                    TileRows::Strided(x.add(r0 * stride), *stride)
                                }
                                Rows::Gathered(g) => {
                                    for (start, &at) in starts.iter_mut().zip(&g.starts[r0..r0 + r]) {
                                        *start = x.add(at);
                                    }
                                    TileRows::Starts(&starts[..r])
                                }
                            };
                            let op = out.ptr.add(r0 * out_stride + (p0 - ps.start) * LANES);
                            tile_dispatch(s, r, v, &t, tile_rows, op, out_stride);
                            r0 += r;
                        }
                        p0 += p;
                    }
                    b0 = b_end;
                }
                k0 += kn;
            }
            if let Some(act) = self.act.filter(|a| finish && *a != Activation::Relu) {
                for r in 0..rows {
                    // Every row's `width` columns were written above.
                    act.apply_slice(std::slice::from_raw_parts_mut(out.ptr.add(r * out_stride), width));
                }
            }
        }
    }

    /// Column panels of the output (16 columns each, the last one partial
    /// when `M` is not a multiple of 16).
    pub(crate) fn n_panels(&self) -> usize {
        self.m.div_ceil(LANES)
    }

    /// The checks and dispatch of every call but `run_split_k`'s parts:
    /// that each of `lhs`'s `rows` rows holds `k` values inside its buffer
    /// and that `out` holds `rows` rows of the panels' width. `out` may be
    /// uninitialised unless `accumulate`.
    fn run_rows(
        &self,
        lhs: &Rows,
        rows: usize,
        out: OutBuf,
        out_stride: usize,
        accumulate: bool,
        ps: std::ops::Range<usize>,
    ) {
        match lhs {
            Rows::Strided { x, stride } => {
                if rows > 0 {
                    assert!(x.len() >= (rows - 1) * stride + self.k, "x is too short");
                }
            }
            Rows::Gathered(g) => {
                assert_eq!(g.segments.len() * g.run, self.k, "gathered rows are not K long");
                let reach = g.segments.iter().max().map_or(0, |s| s + g.run);
                let last = g.starts.iter().max().map_or(0, |s| s + reach);
                assert!(g.x.len() >= last, "a gathered row reads past x");
            }
        }
        let width = self.m.min(ps.end * LANES).saturating_sub(ps.start * LANES);
        if rows == 0 || width == 0 {
            return;
        }
        assert!(out.len >= (rows - 1) * out_stride + width, "out is too short");
        simd::dispatch(RangeCall {
            layer: self,
            lhs,
            rows,
            out,
            out_stride,
            accumulate,
            ranges: (0..self.k, ps),
            finish: true,
        })
    }

    /// The K block of each thread's part when [`PackedDense::run_split_k`]
    /// splits `rows` rows, or `None` when it runs them on this thread.
    fn split_k_block(&self, rows: usize) -> Option<usize> {
        let (k, m) = (self.k, self.m);
        // Only weights past 1 MiB (a quarter of this machine's L2 pair) are
        // worth a hand-over: smaller ones stay in cache between calls.
        let threads = match k * m >= SPLIT_K_FLOATS {
            true => crate::engine::threads::threads_for(rows * k * m),
            false => 1,
        };
        // Blocks of at least 256 rows of W.
        let block = k.div_ceil(threads.max(1)).div_ceil(16) * 16;
        (threads > 1 && block >= 256 && block < k).then_some(block)
    }

    /// [`PackedDense::run`] for a few rows of a layer too large for the
    /// cache (the Nature CNN's 3136 x 512 at batch 8), with K split across
    /// up to `parts` threads: each streams a contiguous block of every
    /// panel into a partial sum, the partials are added and the activation
    /// applied after. Memory bound, so each core brings its own bandwidth;
    /// the batch split (`engine::chunks`) does not cover so few rows.
    /// `block` is [`Self::split_k_block`]'s answer for `rows`.
    fn run_split_k(&self, x: &[f32], rows: usize, out: &mut [f32], block: usize) {
        let (k, m) = (self.k, self.m);
        assert!(
            x.len() >= rows * k && out.len() >= rows * m,
            "x or out is too short"
        );
        let parts = k.div_ceil(block);
        let partials: Vec<std::sync::Mutex<Vec<f32>>> = (1..parts)
            .map(|_| std::sync::Mutex::new(vec![0f32; rows * m]))
            .collect();
        let first = std::sync::Mutex::new(&mut *out);
        crate::engine::threads::for_each_part(parts, rows * k * m, |i| {
            let ks = i * block..((i + 1) * block).min(k);
            let lhs = Rows::Strided { x, stride: k };
            // x holds rows x k and each output rows x m (asserted
            // above / allocated so), as `RangeCall` requires.
            let run = |out: &mut [f32], accumulate| {
                simd::dispatch(RangeCall {
                    layer: self,
                    lhs: &lhs,
                    rows,
                    out: OutBuf::from(out),
                    out_stride: m,
                    accumulate,
                    ranges: (ks.clone(), 0..self.n_panels()),
                    finish: false,
                })
            };
            // The first part starts from the bias in `out`; the others
            // accumulate into their zeroed partial sums.
            match i {
                0 => run(&mut first.lock().unwrap_or_else(|e| e.into_inner())[..], false),
                _ => run(
                    &mut partials[i - 1].lock().unwrap_or_else(|e| e.into_inner())[..],
                    true,
                ),
            }
        });
        let out = &mut out[..rows * m];
        for part in partials {
            let part = part.into_inner().unwrap_or_else(|e| e.into_inner());
            for (o, p) in out.iter_mut().zip(&part) {
                *o += p;
            }
        }
        if let Some(act) = self.act {
            act.apply_slice(out);
        }
    }
}

/// The rows a [`PackedDense::run`] call multiplies.
#[derive(Clone, Copy)]
pub struct Input<'a> {
    lhs: Rows<'a>,
    rows: usize,
}

impl<'a> Input<'a> {
    /// `rows` rows of `x`, row `r` at `x[r * stride..][..K]` (a policy
    /// set's block of columns of a shared buffer has `stride > K`).
    pub fn strided(x: &'a [f32], stride: usize, rows: usize) -> Self {
        Input {
            lhs: Rows::Strided { x, stride },
            rows,
        }
    }

    /// One row per `g.starts` entry, read in place as runs of `g.x` (see
    /// [`Gather`]: how a conv reads its receptive fields).
    pub(crate) fn gathered(g: Gather<'a>) -> Self {
        Input {
            lhs: Rows::Gathered(g),
            rows: g.starts.len(),
        }
    }
}

/// Where and how a [`PackedDense::run`] call writes.
pub struct Output<'a> {
    target: Target<'a>,
    stride: usize,
    accumulate: bool,
    panels: Option<std::ops::Range<usize>>,
    split_k: bool,
}

enum Target<'a> {
    Slice { buf: OutBuf<'a>, init: bool },
    Vec(&'a mut Vec<f32>),
}

impl<'a> Output<'a> {
    /// Row `r` of the output at `out[r * stride..]` (`stride >= M`, or the
    /// panels' width with [`Output::panels`]).
    pub fn to(out: &'a mut [f32], stride: usize) -> Self {
        Self::with(
            Target::Slice {
                buf: OutBuf::from(out),
                init: true,
            },
            stride,
        )
    }

    /// [`Output::to`] into memory that need not be initialised: when the
    /// call returns, every float it covers is written (and nothing else),
    /// so a caller that covers a buffer's every float with such calls (a
    /// policy set's column blocks, threads' panels of one conv image) may
    /// take it as initialised without a zero fill. Not with
    /// [`Output::accumulate`].
    pub fn uninit(out: &'a mut [std::mem::MaybeUninit<f32>], stride: usize) -> Self {
        Self::with(
            Target::Slice {
                buf: OutBuf::from(out),
                init: false,
            },
            stride,
        )
    }

    /// A fresh `[rows, M]` buffer in `out` (cleared, grown as needed, not
    /// zero-filled first): a caller that keeps the `Vec` allocates once.
    pub fn vec(out: &'a mut Vec<f32>) -> Self {
        Self::with(Target::Vec(out), 0)
    }

    fn with(target: Target<'a>, stride: usize) -> Self {
        Output {
            target,
            stride,
            accumulate: false,
            panels: None,
            split_k: false,
        }
    }

    /// Add `x W` to what the output holds instead of to the bias (the
    /// activation is applied to the sum).
    pub fn accumulate(mut self, yes: bool) -> Self {
        self.accumulate = yes;
        self
    }

    /// Only the output columns of 16-column panels `ps`, written from
    /// column 0 of the output (how threads share one image's conv).
    pub fn panels(mut self, ps: std::ops::Range<usize>) -> Self {
        self.panels = Some(ps);
        self
    }

    /// Let a few rows of a layer too large for the cache (the Nature
    /// CNN's 3136 x 512 at batch 8) split K across threads: each streams a
    /// contiguous block of every panel into a partial sum, the partials
    /// are added and the activation applied after. Only for contiguous
    /// rows into a whole initialised `[rows, M]` output; otherwise (and
    /// when the layer or the call is too small to gain) the call runs on
    /// this thread.
    pub fn split_k(mut self) -> Self {
        self.split_k = true;
        self
    }
}

/// One [`PackedDense::run_range`] call, as a [`WithSimd`] body: the
/// checks of `run_rows` / `run_split_k` done (every row of `lhs` holds `k`
/// values, `out` holds `rows` rows of `out_stride` floats, wide enough for
/// the panels), which is what makes running it safe.
struct RangeCall<'a, 'b> {
    layer: &'a PackedDense,
    lhs: &'a Rows<'a>,
    rows: usize,
    out: OutBuf<'b>,
    out_stride: usize,
    accumulate: bool,
    ranges: (std::ops::Range<usize>, std::ops::Range<usize>),
    finish: bool,
}

impl WithSimd for RangeCall<'_, '_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, s: S) {
        // SAFETY: only `run_rows` and `run_split_k` build a `RangeCall`,
        // after checking the bounds `run_range` needs (see the struct).
        unsafe {
            self.layer.run_range(
                s,
                self.lhs,
                self.rows,
                self.out,
                self.out_stride,
                self.accumulate,
                self.ranges,
                self.finish,
            )
        }
    }
}

/// Where a call writes: `len` floats at `ptr`, borrowed mutably for `'a`,
/// from an initialised slice or from memory that need not be initialised
/// (which a call that does not accumulate writes whole before anything
/// reads it).
#[derive(Clone, Copy)]
struct OutBuf<'a> {
    ptr: *mut f32,
    len: usize,
    _borrow: std::marker::PhantomData<&'a mut [f32]>,
}

impl<'a> From<&'a mut [f32]> for OutBuf<'a> {
    fn from(out: &'a mut [f32]) -> Self {
        OutBuf {
            ptr: out.as_mut_ptr(),
            len: out.len(),
            _borrow: std::marker::PhantomData,
        }
    }
}

impl<'a> From<&'a mut [std::mem::MaybeUninit<f32>]> for OutBuf<'a> {
    fn from(out: &'a mut [std::mem::MaybeUninit<f32>]) -> Self {
        OutBuf {
            ptr: out.as_mut_ptr().cast(),
            len: out.len(),
            _borrow: std::marker::PhantomData,
        }
    }
}

// The unit tests (tile edges, gathered rows, accumulation, timing) are
// in tests.rs.
#[cfg(test)]
mod tests;
