//! The Conv host kernel ([`HostConv`]): a convolution with constant f32
//! weights on contiguous or channels-last f32 CPU inputs, 1-D and 2-D.
//!
//! Two paths, chosen per call by the input's memory order:
//! - an ungrouped conv reads its receptive fields in place with the packed
//!   dense kernel (at every SIMD level) (`rows.rs`, `in_place.rs`), from
//!   NCHW input or from a channels-last one (an NCHW-shaped view of NHWC
//!   memory, which the ONNX plan arranges between a conv, or a Transpose
//!   from NHWC, and the convs reading it; see
//!   `onnx::ops::Absorb::ChannelsLastOutput`);
//! - any other conv runs im2col + `gemm` (below).
//!
//! Every path writes NCHW output, or channels-last when asked
//! ([`HostConv::set_channels_last_output`]).
//!
//! im2col + gemm: the batch is cut into chunks of a few images, as many as
//! keep the col buffer within [`COL_CHUNK`] floats. For each chunk and
//! group, im2col the images side by side into a reused
//! `[Cg*kh*kw, images*oh*ow]` buffer (skipped for 1x1 stride-1 unpadded
//! kernels, one image at a time, where the input already has that layout)
//! and multiply the `[Mg, Cg*kh*kw]` weights by it with one `gemm` call into
//! a reused `[Mg, images*oh*ow]` buffer pre-filled with the bias; the fused
//! activation runs over it while it is still in cache, and it is then
//! copied into the (uninitialised, freshly allocated) NCHW output. Putting
//! several images in one gemm gives it enough positions to fill its
//! microkernel tiles (one image of the Nature CNN's last conv has 49).
//!
//! `HostConv2d` (`conv2d.rs`) is the same kernel behind candle-nn's
//! `Conv2dConfig`, for the safetensors architectures.

use crate::error::kernel_error;
use crate::kernel_bail;
use std::sync::{Mutex, OnceLock};

use candle_core::{Device, Tensor};

use super::geometry::Window;
use super::im2col::im2col;
use super::layout::Order;
use super::rows::{ConvWeights, RowsConv};
use crate::activation::Activation;
use crate::engine::host::with_contiguous_f32;

#[derive(Default)]
struct Scratch {
    /// im2col output, `[Cg*kh*kw, oh*ow]`.
    col: Vec<f32>,
    /// The input split into horizontal-stride phases.
    phases: Vec<f32>,
    /// gemm output for a chunk of images, `[Mg, images * oh*ow]`.
    tmp: Vec<f32>,
    /// Patch rows of the rows path, one block.
    patches: Vec<f32>,
    /// The rows path's NHWC output, when the op returns NCHW.
    nhwc: Vec<f32>,
}

/// A call's scratch buffers: the kernel's, or its own when another call
/// holds those.
enum Buffers<'a> {
    Shared(std::sync::MutexGuard<'a, Scratch>),
    Own(Scratch),
}

impl std::ops::Deref for Buffers<'_> {
    type Target = Scratch;
    fn deref(&self) -> &Scratch {
        match self {
            Buffers::Shared(g) => g,
            Buffers::Own(s) => s,
        }
    }
}

impl std::ops::DerefMut for Buffers<'_> {
    fn deref_mut(&mut self) -> &mut Scratch {
        match self {
            Buffers::Shared(g) => g,
            Buffers::Own(s) => s,
        }
    }
}

/// A convolution with constant f32 host weights, run on the CPU: the host
/// half of the ONNX Conv kernel (`onnx::ops::conv::convolution`) and of
/// [`super::HostConv2d`]. Its fusions (bias, input scale, activation) are made
/// before the first call, which packs the weights for the in-place path.
pub struct HostConv {
    window: Window,
    group: usize,
    /// Output channels and input channels per group.
    c_out: usize,
    c_in_group: usize,
    /// Row-major `[M, Cg*kh*kw]` (a 1-D kernel has kh = 1).
    weight: Vec<f32>,
    /// Per-output-channel bias `[M]`.
    bias: Option<Vec<f32>>,
    act: Option<Activation>,
    /// The im2col buffers, reused across calls.
    scratch: Mutex<Scratch>,
    /// The in-place path's packed weights (`rows.rs`), made on first use
    /// (after the plan's fusions have changed the weights and bias);
    /// `None` where it does not apply.
    rows: OnceLock<Option<RowsConv>>,
    /// Return the output as a channels-last view (NHWC memory, NCHW
    /// shape): set by the plan when every reader is a conv that reads it so.
    channels_last_out: bool,
}

impl std::fmt::Debug for HostConv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "HostConv({}x{} {}",
            self.c_out,
            self.c_in_group,
            self.window.describe()
        )?;
        if self.group != 1 {
            write!(f, " g{}", self.group)?;
        }
        f.write_str(")")?;
        if let Some(a) = self.act {
            write!(f, "+{}", a.name())?;
        }
        Ok(())
    }
}

impl HostConv {
    /// A conv over `window` with `group` groups, `c_out` output channels
    /// and `c_in_group` input channels per group: `weight` row-major
    /// `[c_out, c_in_group, kh, kw]` (`kh = 1` for 1-D), `bias` `[c_out]`,
    /// `act` applied to the output.
    pub fn new(
        window: Window,
        group: usize,
        (c_out, c_in_group): (usize, usize),
        weight: Vec<f32>,
        bias: Option<Vec<f32>>,
        act: Option<Activation>,
    ) -> HostConv {
        HostConv {
            window,
            group,
            c_out,
            c_in_group,
            weight,
            bias,
            act,
            scratch: Mutex::new(Scratch::default()),
            rows: OnceLock::new(),
            channels_last_out: false,
        }
    }

    /// The window (kernel, strides, dilations, pads).
    pub fn window(&self) -> &Window {
        &self.window
    }

    /// The number of groups.
    pub fn group(&self) -> usize {
        self.group
    }

    /// `(output channels, input channels per group)`.
    pub fn dims(&self) -> (usize, usize) {
        (self.c_out, self.c_in_group)
    }

    /// The weights, row-major `[M, Cg*kh*kw]`.
    pub fn weight(&self) -> &[f32] {
        &self.weight
    }

    /// The bias `[M]`, if any.
    pub fn bias(&self) -> Option<&[f32]> {
        self.bias.as_deref()
    }

    /// The activation applied to the output, if any.
    pub fn activation(&self) -> Option<Activation> {
        self.act
    }

    /// Replace the bias (`[M]`: the old one plus a fused addition, summed
    /// by the caller).
    pub fn set_bias(&mut self, bias: Vec<f32>) {
        self.bias = Some(bias);
        self.rows = OnceLock::new();
    }

    /// Multiply the weights by `scale`: `conv(s x) = conv(x)` with `s W`,
    /// zero padding staying zero.
    pub fn scale_weights(&mut self, scale: f32) {
        self.weight.iter_mut().for_each(|v| *v *= scale);
        self.rows = OnceLock::new();
    }

    /// Set the activation applied to the output.
    pub fn set_activation(&mut self, act: Option<Activation>) {
        self.act = act;
        self.rows = OnceLock::new();
    }

    /// Return outputs as channels-last views (NHWC memory, NCHW shape), or
    /// NCHW ones with `on` false. Grouped convolutions keep NCHW: the
    /// result says whether the output is now as asked.
    pub fn set_channels_last_output(&mut self, on: bool) -> bool {
        // Both paths make NHWC output for one group.
        self.channels_last_out = on && self.group == 1;
        self.channels_last_out == on
    }

    /// Whether outputs are channels-last views.
    pub fn channels_last_output(&self) -> bool {
        self.channels_last_out
    }

    /// Input sizes as `(n, c, h, w)` with `h = 1` for 1-D.
    fn nchw(&self, x: &Tensor) -> (usize, usize, usize, usize) {
        let d = x.dims();
        if self.window.rank == 1 {
            (d[0], d[1], 1, d[2])
        } else {
            (d[0], d[1], d[2], d[3])
        }
    }

    /// The reused buffers; a concurrent call gets fresh ones of its own.
    fn buffers(&self) -> Buffers<'_> {
        match self.scratch.try_lock() {
            Ok(guard) => Buffers::Shared(guard),
            Err(_) => Buffers::Own(Scratch::default()),
        }
    }

    /// The in-place path's weights, if it applies: no groups, constant
    /// host weights (every SIMD level has the packed dense kernel). Weights
    /// the packing refuses (not the conv's own shape: a bug upstream) take
    /// the im2col path, which checks its operands itself.
    fn rows_conv(&self) -> Option<&RowsConv> {
        self.rows
            .get_or_init(|| {
                let [kh, kw] = self.window.kernel;
                (self.group == 1)
                    .then(|| {
                        RowsConv::new(ConvWeights {
                            weight: &self.weight,
                            dims: (self.c_out, self.c_in_group, kh, kw),
                            bias: self.bias.as_deref(),
                            act: self.act,
                        })
                        .ok()
                    })
                    .flatten()
            })
            .as_ref()
    }

    /// Whether [`HostConv::run`] would read a channels-last input without
    /// a copy (and can make channels-last output): the in-place path.
    pub fn reads_channels_last(&self) -> bool {
        self.group == 1
    }

    /// The in-place path: NCHW or channels-last input, NHWC result
    /// returned as a channels-last view or transposed to NCHW.
    fn run_rows(&self, x: &Tensor, rows: &RowsConv, channels_last: bool) -> candle_core::Result<Tensor> {
        let x = if channels_last { x.clone() } else { x.contiguous()? };
        let (n, c, h, w) = self.nchw(&x);
        let [ah, aw] = self.window.axes(h, w).map_err(kernel_error)?;
        let (m, cg) = (self.c_out, self.c_in_group);
        if c != cg {
            kernel_bail!("input {:?} has {c} channels; the weights expect {cg}", x.dims());
        }
        let order = if channels_last { Order::Nhwc } else { Order::Nchw };
        let p = ah.out * aw.out;
        let mut buffers = self.buffers();
        let scratch: &mut Scratch = &mut buffers;
        let (storage, layout) = x.storage_and_layout();
        let candle_core::Storage::Cpu(cpu) = &*storage else {
            kernel_bail!("host fast path needs a CPU tensor");
        };
        let data = &cpu.as_slice::<f32>()?[layout.start_offset()..][..n * c * h * w];
        let spatial = if self.window.rank == 1 {
            vec![aw.out]
        } else {
            vec![ah.out, aw.out]
        };
        if self.channels_last_out {
            // Not zero-filled: `rows.run` writes every float (a Nature CNN's
            // conv outputs at batch 256 are 21 MB a call).
            let mut out = Vec::with_capacity(n * p * m);
            rows.run(
                data,
                order,
                n,
                cg,
                (&ah, &aw),
                &mut out.spare_capacity_mut()[..n * p * m],
                &mut scratch.patches,
            );
            // SAFETY: `RowsConv::run` wrote all `n * p * m` floats of its output.
            unsafe { out.set_len(n * p * m) };
            let mut dims = vec![n];
            dims.extend(&spatial);
            dims.push(m);
            let y = Tensor::from_vec(out, dims, &Device::Cpu)?;
            return if self.window.rank == 1 {
                y.permute((0, 2, 1))
            } else {
                y.permute((0, 3, 1, 2))
            };
        }
        if scratch.nhwc.len() < n * p * m {
            scratch.nhwc.resize(n * p * m, 0.0);
        }
        let Scratch { patches, nhwc, .. } = scratch;
        let nhwc = &mut nhwc[..n * p * m];
        // SAFETY: `[f32]` and `[MaybeUninit<f32>]` have one layout, and
        // `rows.run` only writes initialised floats into it.
        let nhwc_out = unsafe { &mut *(nhwc as *mut [f32] as *mut [std::mem::MaybeUninit<f32>]) };
        rows.run(data, order, n, cg, (&ah, &aw), nhwc_out, patches);
        let mut out = vec![0f32; n * p * m];
        crate::engine::transpose::transpose_batched(nhwc, n, p, m, &mut out);
        let mut dims = vec![n, m];
        dims.extend(&spatial);
        Tensor::from_vec(out, dims, &Device::Cpu)
    }

    /// Convolve `x`, an f32 CPU tensor of rank `window.rank + 2` (`[N, C,
    /// H, W]`, or `[N, C, W]` for 1-D), contiguous or a channels-last view:
    /// NCHW output, or a channels-last view of NHWC memory when asked.
    pub fn run(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        if x.rank() != self.window.rank + 2 {
            kernel_bail!(
                "Conv expects a rank-{} input, got {:?}",
                self.window.rank + 2,
                x.dims()
            );
        }
        let weight = self.weight.as_slice();
        let channels_last = is_channels_last(x);
        if let Some(rows) = self.rows_conv() {
            return self.run_rows(x, rows, channels_last);
        }
        let x = x.contiguous()?;
        let (n, c, h, w) = self.nchw(&x);
        let [ah, aw] = self.window.axes(h, w).map_err(kernel_error)?;
        let g = self.group;
        let (m, cg) = (self.c_out, self.c_in_group);
        if c != cg * g {
            kernel_bail!(
                "input {:?} has {c} channels; the weights expect {} (group {g})",
                x.dims(),
                cg * g
            );
        }
        let kk = cg * ah.kernel * aw.kernel;
        if weight.len() != m * kk {
            kernel_bail!("Conv weights hold {} values, expected {m}x{kk}", weight.len());
        }
        let mg = m / g;
        let p = ah.out * aw.out;
        let direct = ah.kernel == 1
            && aw.kernel == 1
            && ah.stride == 1
            && aw.stride == 1
            && ah.pad_begin + ah.pad_end + aw.pad_begin + aw.pad_end == 0;
        // Images per gemm: enough that the positions fill gemm's tiles, few
        // enough that the col buffer stays in L2.
        let nb = if direct { 1 } else { images_per_chunk(n, kk * p) };
        let ld = nb * p;
        let mut buffers = self.buffers();
        let scratch: &mut Scratch = &mut buffers;
        if !direct && scratch.col.len() < kk * ld {
            scratch.col.resize(kk * ld, 0.0);
        }
        if scratch.tmp.len() < mg * ld {
            scratch.tmp.resize(mg * ld, 0.0);
        }
        let total = n * m * p;
        // Channels-last output (group 1 only: see `set_channels_last_output`)
        // goes to `nhwc`, NCHW output to the uninitialised `out`.
        let channels_last = self.channels_last_out && g == 1;
        let mut nhwc = if channels_last {
            vec![0f32; total]
        } else {
            Vec::new()
        };
        let mut out: Vec<f32> = Vec::with_capacity(if channels_last { 0 } else { total });
        let dst_base = out.spare_capacity_mut().as_mut_ptr().cast::<f32>();
        with_contiguous_f32(&x, |xs| {
            let mut b0 = 0;
            while b0 < n {
                let nbc = nb.min(n - b0);
                let ldc = nbc * p;
                for gi in 0..g {
                    let Scratch { col, phases, tmp, .. } = &mut *scratch;
                    let cols: &[f32] = if direct {
                        &xs[(b0 * c + gi * cg) * h * w..][..cg * h * w]
                    } else {
                        for bi in 0..nbc {
                            let xg = &xs[((b0 + bi) * c + gi * cg) * h * w..][..cg * h * w];
                            let span = (kk - 1) * ldc + p;
                            im2col(xg, cg, &ah, &aw, &mut col[bi * p..][..span], ldc, phases);
                        }
                        &col[..kk * ldc]
                    };
                    let tmp = &mut tmp[..mg * ldc];
                    let wg = &weight[gi * mg * kk..][..mg * kk];
                    let bias = self.bias.as_deref().map(|bv| &bv[gi * mg..][..mg]);
                    // One thread: the engine splits batches by rows.
                    let par = gemm::Parallelism::None;
                    matmul_bias(tmp, wg, cols, bias, (mg, ldc, kk), par);
                    if let Some(act) = self.act {
                        act.apply_slice(tmp);
                    }
                    if channels_last {
                        // `[m, nbc * p]` -> the chunk's `[nbc * p, m]` rows.
                        let dst = &mut nhwc[b0 * p * m..][..ldc * m];
                        crate::engine::transpose::transpose_batched(tmp, 1, mg, ldc, dst);
                        continue;
                    }
                    // Scatter `[mg, nbc, p]` into the NCHW output.
                    for (ch, row) in tmp.chunks_exact(ldc).enumerate() {
                        for (bi, seg) in row.chunks_exact(p).enumerate() {
                            let at = ((b0 + bi) * m + gi * mg + ch) * p;
                            assert!(at + p <= total);
                            // SAFETY: `at + p <= total`, the capacity of
                            // `out`, and `seg` is scratch, not `out`.
                            unsafe {
                                std::ptr::copy_nonoverlapping(seg.as_ptr(), dst_base.add(at), p);
                            }
                        }
                    }
                }
                b0 += nbc;
            }
        })?;
        if channels_last {
            let y = if self.window.rank == 1 {
                Tensor::from_vec(nhwc, (n, aw.out, m), &Device::Cpu)?.permute((0, 2, 1))?
            } else {
                Tensor::from_vec(nhwc, (n, ah.out, aw.out, m), &Device::Cpu)?.permute((0, 3, 1, 2))?
            };
            return Ok(y);
        }
        // SAFETY: the loops above wrote every `(image, channel, position)`
        // of the `n x m x p` output exactly once.
        unsafe { out.set_len(total) };
        let shape = if self.window.rank == 1 {
            vec![n, m, aw.out]
        } else {
            vec![n, m, ah.out, aw.out]
        };
        Tensor::from_vec(out, shape, &Device::Cpu)
    }
}

/// Whether `x` (`[N, C, ...]`) is an NCHW-shaped view of channels-last
/// memory (`[N, ..., C]` contiguous), as a conv's channels-last output or
/// a Transpose left as a view is. Strides of size-1 axes do not matter.
pub fn is_channels_last(x: &Tensor) -> bool {
    let dims = x.dims();
    let stride = x.layout().stride();
    if dims.len() < 3 || x.is_contiguous() {
        return false;
    }
    // Memory order: N, the spatial axes, then C.
    let mut order = vec![0];
    order.extend(2..dims.len());
    order.push(1);
    let mut want = 1;
    for &a in order.iter().rev() {
        if dims[a] > 1 && stride[a] != want {
            return false;
        }
        want *= dims[a];
    }
    true
}

/// The col buffer size, in floats, that the images of one gemm may fill.
const COL_CHUNK: usize = 128 * 1024;

/// How many of `n` images to im2col into one buffer and multiply with one
/// gemm, each image's col taking `per_image` floats: as many as fit
/// [`COL_CHUNK`], spread evenly over the chunks.
fn images_per_chunk(n: usize, per_image: usize) -> usize {
    let most = (COL_CHUNK / per_image.max(1)).clamp(1, n.max(1));
    let chunks = n.div_ceil(most).max(1);
    n.div_ceil(chunks).max(1)
}

/// `dst[mg, p] = bias + w[mg, kk] x col[kk, p]`, all row-major.
fn matmul_bias(
    dst: &mut [f32],
    w: &[f32],
    col: &[f32],
    bias: Option<&[f32]>,
    (mg, p, kk): (usize, usize, usize),
    par: gemm::Parallelism,
) {
    assert!(dst.len() >= mg * p && w.len() >= mg * kk && col.len() >= kk * p);
    if let Some(bias) = bias {
        for (row, &bv) in dst.chunks_exact_mut(p).zip(bias) {
            row.fill(bv);
        }
    }
    // SAFETY: the three buffers are distinct slices holding at least the
    // `mg x p`, `mg x kk` and `kk x p` row-major matrices described by the
    // strides (checked above); gemm reads lhs/rhs and writes dst only within
    // them.
    unsafe {
        gemm::gemm(
            mg,
            p,
            kk,
            dst.as_mut_ptr(),
            1,
            p as isize,
            bias.is_some(),
            w.as_ptr(),
            1,
            kk as isize,
            col.as_ptr(),
            1,
            p as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            par,
        );
    }
}
