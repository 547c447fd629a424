//! `Conv` (opsets 1, 11, 22: the semantics did not change), 1-D and 2-D.
//!
//! CPU paths, chosen per call by the input's memory order:
//! - an ungrouped conv with constant weights, where the packed dense kernel
//!   exists (AVX-512), reads its receptive fields in place (`rows.rs`,
//!   `in_place.rs`), from NCHW input or from a channels-last one (an
//!   NCHW-shaped view of NHWC memory, which the plan arranges between a
//!   conv, or a Transpose from NHWC, and the convs reading it; see
//!   `Absorb::ChannelsLastOutput`);
//! - any other conv runs im2col + `gemm` (below).
//!
//! Every path writes NCHW output, or channels-last when the plan asked.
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
//! Candle path (other devices, other dtypes, run-time weights): explicit
//! zero padding when the pads are asymmetric, `conv2d`, with unequal
//! strides emulated by a stride-1 conv and subsampling and unequal
//! dilations by dilating the kernel with zeros.

use std::sync::{Mutex, OnceLock};

use candle_core::{DType, Device, Tensor};

use super::super::activation::Activation;
use super::super::{Absorb, BuildCtx, Built, Kernel, KernelInfo, Rewrite, RunCtx};
use super::embedding::{EmbeddingConv, EmbeddingLookup};
use super::geometry::{Axis, Window};
use super::im2col::im2col;
use super::rows::{ConvWeights, Order, RowsConv};
use super::{host_ok, is_float, to_host_f32, with_host_f32};
use crate::fact::{Dim, Fact};
use legible_core::error::Result;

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

pub(super) struct ConvKernel {
    pub(super) window: Window,
    group: usize,
    /// Output channels and input channels per group, when known at plan time.
    c_out: Option<usize>,
    c_in_group: Option<usize>,
    /// Constant weights `[M, Cg, kh, kw]` (a 1-D kernel gets kh = 1) on the
    /// model's device, or `None` when W is a run-time input.
    weight: Option<Tensor>,
    /// The same, row-major `[M, Cg*kh*kw]` on the host, for the fast path.
    host_weight: Option<Vec<f32>>,
    /// Constant per-output-channel bias `[M]` (device and host copies).
    bias: Option<Tensor>,
    host_bias: Option<Vec<f32>>,
    runtime_bias: bool,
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
    /// Tests: take the candle path even where the fast path applies.
    pub(super) force_candle: bool,
}

impl std::fmt::Debug for ConvKernel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.label())
    }
}

pub(super) fn build(ctx: &BuildCtx) -> Result<Built> {
    let (kernel, inputs, outputs) = build_kernel(ctx)?;
    Ok(Built::kernel(kernel, inputs, outputs))
}

pub(super) fn build_kernel(ctx: &BuildCtx) -> Result<(ConvKernel, Vec<usize>, Vec<Fact>)> {
    let x = ctx.input(0)?;
    let w = ctx.input(1)?;
    if !is_float(x.dtype) {
        return Err(ctx.err(format!("expects a float input, got {:?}", x.dtype)));
    }
    if w.dtype != x.dtype {
        return Err(ctx.err(format!(
            "X is {:?} but W is {:?}; ONNX requires them to match",
            x.dtype, w.dtype
        )));
    }
    let w_shape = w.shape.as_deref().ok_or_else(|| ctx.err("W has unknown rank"))?;
    let rank = w_shape.len();
    if let Some(xr) = x.rank() {
        if xr != rank {
            return Err(ctx.err(format!(
                "X {} and W {} must have the same rank",
                x.shape_string(),
                w.shape_string()
            )));
        }
    }
    match rank {
        3 | 4 => {}
        5 => return Err(ctx.err("3-D convolution (rank-5 input) is not supported; only 1-D and 2-D")),
        _ => {
            return Err(ctx.err(format!(
                "W {} must have rank 3 (1-D) or 4 (2-D)",
                w.shape_string()
            )))
        }
    }
    let spatial = rank - 2;
    let w_spatial: Vec<Option<usize>> = w_shape[2..]
        .iter()
        .map(|d| d.as_known().map(|v| v as usize))
        .collect();
    let kernel: Vec<usize> = match ctx.attrs.ints("kernel_shape")? {
        Some(k) => {
            if k.len() != spatial || k.iter().any(|&v| v < 1) {
                return Err(ctx.err(format!(
                    "kernel_shape {k:?} is invalid for a {spatial}-D convolution"
                )));
            }
            let k: Vec<usize> = k.iter().map(|&v| v as usize).collect();
            for (a, b) in k.iter().zip(&w_spatial) {
                if matches!(b, Some(b) if b != a) {
                    return Err(ctx.err(format!(
                        "kernel_shape {k:?} does not match W {}",
                        w.shape_string()
                    )));
                }
            }
            k
        }
        None => w_spatial
            .iter()
            .map(|d| {
                d.ok_or_else(|| {
                    ctx.err(format!(
                        "W {} has unknown spatial dims and no kernel_shape",
                        w.shape_string()
                    ))
                })
            })
            .collect::<Result<_>>()?,
    };
    let window = Window::parse(ctx, spatial, &kernel, false)?;
    let group = ctx.attrs.int_or("group", 1)?;
    if group < 1 {
        return Err(ctx.err(format!("group must be positive, got {group}")));
    }
    let group = group as usize;
    let c_out = w_shape[0].as_known().map(|v| v as usize);
    let c_in_group = w_shape[1].as_known().map(|v| v as usize);
    let x_shape = x.shape.as_deref();
    if let Some(m) = c_out {
        if m % group != 0 {
            return Err(ctx.err(format!(
                "W {} has {m} output channels, not divisible by group {group}",
                w.shape_string()
            )));
        }
    }
    if let (Some(c), Some(cg)) = (x_shape.and_then(|s| s[1].as_known()), c_in_group) {
        if c as usize != cg * group {
            return Err(ctx.err(format!(
                "X {} has {c} channels but W {} with group {group} expects {}",
                x.shape_string(),
                w.shape_string(),
                cg * group
            )));
        }
    }

    // Weights, lifted to the 2-D form.
    let (weight, host_weight) = match w.as_const() {
        Some(t) => {
            let t = if spatial == 1 {
                t.unsqueeze(2)
            } else {
                Ok(t.clone())
            }
            .and_then(|t| t.to_device(ctx.device))
            .map_err(|e| ctx.err(format!("W: {e}")))?;
            let host = if x.dtype == DType::F32 {
                Some(to_host_f32(&t).map_err(|e| ctx.err(format!("W: {e}")))?)
            } else {
                None
            };
            (Some(t), host)
        }
        None => (None, None),
    };

    // Bias.
    let mut inputs = vec![0];
    if weight.is_none() {
        inputs.push(1);
    }
    let (mut bias, mut host_bias, mut runtime_bias) = (None, None, false);
    if let Some(b) = ctx.opt_input(2) {
        if b.dtype != x.dtype {
            return Err(ctx.err(format!("B is {:?} but X is {:?}", b.dtype, x.dtype)));
        }
        match b.shape.as_deref() {
            Some([d]) if c_out.is_none() || d.as_known().map(|v| v as usize) == c_out => {}
            _ => {
                return Err(ctx.err(format!(
                    "B {} must be 1-D with one value per output channel (W {})",
                    b.shape_string(),
                    w.shape_string()
                )))
            }
        }
        match b.as_const() {
            Some(t) => {
                let t = t.to_device(ctx.device).map_err(|e| ctx.err(format!("B: {e}")))?;
                if x.dtype == DType::F32 {
                    host_bias = Some(to_host_f32(&t).map_err(|e| ctx.err(format!("B: {e}")))?);
                }
                bias = Some(t);
            }
            None => {
                runtime_bias = true;
                inputs.push(2);
            }
        }
    }

    let mut out_shape = Vec::with_capacity(rank);
    out_shape.push(x_shape.map(|s| s[0]).unwrap_or(Dim::Unknown));
    out_shape.push(c_out.map(|m| Dim::known(m as i64)).unwrap_or(Dim::Unknown));
    match x_shape {
        Some(s) => out_shape.extend(
            window
                .out_dims(&s[2..])
                .map_err(|e| ctx.err(format!("X {}: {e}", x.shape_string())))?,
        ),
        None => out_shape.extend(std::iter::repeat_n(Dim::Unknown, spatial)),
    }
    let kernel = ConvKernel {
        window,
        group,
        c_out,
        c_in_group,
        weight,
        host_weight,
        bias,
        host_bias,
        runtime_bias,
        act: None,
        scratch: Mutex::new(Scratch::default()),
        rows: OnceLock::new(),
        channels_last_out: false,
        force_candle: false,
    };
    Ok((kernel, inputs, vec![Fact::new(x.dtype, out_shape)]))
}

fn msg(s: impl Into<String>) -> candle_core::Error {
    candle_core::Error::Msg(s.into())
}

impl Kernel for ConvKernel {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        let mut next = 1;
        let w_rt = if self.weight.is_none() {
            next += 1;
            Some(&inputs[1])
        } else {
            None
        };
        let b_rt = if self.runtime_bias {
            Some(&inputs[next])
        } else {
            None
        };
        if x.rank() != self.window.rank + 2 {
            return Err(msg(format!(
                "Conv expects a rank-{} input, got {:?}",
                self.window.rank + 2,
                x.dims()
            )));
        }
        let y = match (&self.host_weight, b_rt) {
            (Some(hw), None) if !self.force_candle && host_ok(x) => self.run_host(x, hw)?,
            _ => self.run_candle(x, w_rt, b_rt)?,
        };
        Ok(vec![y])
    }

    fn label(&self) -> String {
        let mut s = String::from("Conv");
        if let (Some(m), Some(cg)) = (self.c_out, self.c_in_group) {
            s += &format!("({m}x{cg} {}", self.window.describe());
            if self.group != 1 {
                s += &format!(" g{}", self.group);
            }
            s += ")";
        }
        if let Some(a) = self.act {
            s += "+";
            s += a.name();
        }
        s
    }

    fn absorb(&mut self, what: Absorb) -> bool {
        match what {
            Absorb::Bias(b) => self.fuse_bias(b),
            Absorb::Activation(a) => self.fuse_activation(a),
            Absorb::InputScale(s) => self.fuse_input_scale(s),
            Absorb::ChannelsLastOutput => self.emit_channels_last(),
        }
    }

    fn info(&self) -> KernelInfo {
        KernelInfo {
            reads_channels_last: self.reads_channels_last(),
            weight_bytes: self.weight_bytes(),
            ..KernelInfo::default()
        }
    }

    fn rewrite(&self, how: Rewrite) -> Option<Box<dyn Kernel>> {
        match how {
            Rewrite::FromEmbedding(lookup) => self.fold_embedding(lookup),
        }
    }
}

impl ConvKernel {
    pub(crate) fn fuse_bias(&mut self, bias: &Tensor) -> bool {
        // After an activation the add no longer commutes into the conv.
        if self.act.is_some() || self.runtime_bias {
            return false;
        }
        let Some(m) = self.c_out else { return false };
        let out_rank = self.window.rank + 2;
        let dims = bias.dims();
        // Broadcastable per output channel: [.., M, 1, ..] aligned at the
        // channel axis, or all ones (a scalar).
        let per_channel = dims.len() <= out_rank && {
            let lead = out_rank - dims.len();
            dims.iter().enumerate().all(|(i, &d)| {
                let axis = i + lead;
                d == 1 || (axis == 1 && d == m)
            })
        };
        if !per_channel {
            return false;
        }
        let Some(weight) = &self.weight else { return false };
        let dtype = weight.dtype();
        let fused = (|| -> candle_core::Result<(Tensor, Option<Vec<f32>>)> {
            let add = bias.to_device(weight.device())?.to_dtype(dtype)?.flatten_all()?;
            let add = if add.elem_count() == 1 {
                add.broadcast_as(m)?.contiguous()?
            } else {
                add
            };
            let total = match &self.bias {
                Some(b) => (b + &add)?,
                None => add,
            };
            let host = if self.host_weight.is_some() {
                Some(to_host_f32(&total)?)
            } else {
                None
            };
            Ok((total, host))
        })();
        match fused {
            Ok((b, host)) => {
                self.bias = Some(b);
                self.rows = OnceLock::new();
                self.host_bias = host;
                true
            }
            Err(_) => false,
        }
    }
    pub(crate) fn fuse_input_scale(&mut self, scale: f32) -> bool {
        // conv(s x) = conv(x) with s W: zero padding stays zero.
        let Some(w) = &self.weight else { return false };
        let Ok(w) = w * scale as f64 else { return false };
        if let Some(h) = &mut self.host_weight {
            h.iter_mut().for_each(|v| *v *= scale);
        }
        self.weight = Some(w);
        self.rows = OnceLock::new();
        true
    }
    pub(crate) fn fuse_activation(&mut self, act: Activation) -> bool {
        if self.act.is_some() {
            return false;
        }
        self.act = Some(act);
        self.rows = OnceLock::new();
        true
    }
    pub(crate) fn emit_channels_last(&mut self) -> bool {
        // Both host paths make NHWC output for one group.
        if self.host_weight.is_none() || self.group != 1 {
            return false;
        }
        self.channels_last_out = true;
        true
    }
    pub(crate) fn weight_bytes(&self) -> usize {
        self.host_weight
            .as_ref()
            .map_or(0, |w| std::mem::size_of_val(w.as_slice()))
    }
    pub(crate) fn fold_embedding(&self, lookup: &EmbeddingLookup) -> Option<Box<dyn Kernel>> {
        // 2-D, ungrouped, constant host weights and bias.
        if self.window.rank != 2 || self.group != 1 || self.runtime_bias || self.force_candle {
            return None;
        }
        let (Some(m), Some(d), Some(w)) = (self.c_out, self.c_in_group, self.host_weight.as_deref()) else {
            return None;
        };
        let [kh, kw] = self.window.kernel;
        let [ah, aw] = self.window.axes(lookup.h, lookup.w).ok()?;
        let fused = EmbeddingConv::new(
            w,
            (m, d, kh, kw),
            self.host_bias.as_deref(),
            self.act,
            (ah, aw),
            lookup,
        )?;
        Some(Box::new(fused))
    }
}

/// A 2-D convolution with constant f32 weights, run by the Conv kernel's
/// host path (chunked im2col and one gemm per chunk, bias and activation
/// fused): what the safetensors convolutional architectures
/// (`crate::models`) run at inference instead of candle's `conv2d`.
#[derive(Debug)]
pub struct HostConv2d(ConvKernel);

impl HostConv2d {
    /// `weight` `[M, C/groups, kh, kw]`, `bias` `[M]`; symmetric `padding`,
    /// the same `stride` and `dilation` on both axes (candle's
    /// `Conv2dConfig`), and an optional activation applied in place.
    pub fn new(
        weight: &Tensor,
        bias: Option<&Tensor>,
        cfg: &candle_nn::Conv2dConfig,
        act: Option<Activation>,
    ) -> candle_core::Result<HostConv2d> {
        let (m, cg, kh, kw) = weight.dims4()?;
        let weight = weight.to_dtype(DType::F32)?.to_device(&Device::Cpu)?;
        let host_weight = Some(to_host_f32(&weight)?);
        let (bias, host_bias) = match bias {
            Some(b) => {
                let b = b.to_dtype(DType::F32)?.to_device(&Device::Cpu)?.flatten_all()?;
                if b.elem_count() != m {
                    return Err(msg(format!("bias {:?} for {m} output channels", b.dims())));
                }
                let host = to_host_f32(&b)?;
                (Some(b), Some(host))
            }
            None => (None, None),
        };
        let p = cfg.padding;
        let window = Window {
            rank: 2,
            kernel: [kh, kw],
            stride: [cfg.stride; 2],
            dilation: [cfg.dilation; 2],
            pads: [[p, p], [p, p]],
            auto_pad: super::geometry::AutoPad::NotSet,
            ceil_mode: false,
        };
        Ok(HostConv2d(ConvKernel {
            window,
            group: cfg.groups,
            c_out: Some(m),
            c_in_group: Some(cg),
            weight: Some(weight),
            host_weight,
            bias,
            host_bias,
            runtime_bias: false,
            act,
            scratch: Mutex::new(Scratch::default()),
            rows: OnceLock::new(),
            channels_last_out: false,
            force_candle: false,
        }))
    }

    /// Return outputs as channels-last views (NHWC memory, NCHW shape), for
    /// a next layer that is a convolution too: it reads them without a copy
    /// (see `rows.rs`). Grouped convolutions keep NCHW.
    pub fn with_channels_last_output(mut self) -> HostConv2d {
        self.0.channels_last_out = self.0.group == 1;
        self
    }

    /// `x` `[N, C, H, W]` f32 on the CPU (any layout) to `[N, M, OH, OW]`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        if x.rank() != 4 || !host_ok(x) {
            return Err(msg(format!(
                "HostConv2d takes a 4-D f32 CPU tensor, got {:?} {:?} on {:?}",
                x.dtype(),
                x.dims(),
                x.device()
            )));
        }
        let hw = self.0.host_weight.as_deref().expect("built with host weights");
        self.0.run_host(x, hw)
    }
}

impl ConvKernel {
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
    /// host weights, the packed dense kernel on this CPU.
    fn rows_conv(&self) -> Option<&RowsConv> {
        self.rows
            .get_or_init(|| {
                let (Some(m), Some(cg), Some(w)) = (self.c_out, self.c_in_group, self.host_weight.as_deref())
                else {
                    return None;
                };
                let [kh, kw] = self.window.kernel;
                (self.group == 1 && legible_core::engine::dense::has_packed_kernel()).then(|| {
                    RowsConv::new(ConvWeights {
                        weight: w,
                        dims: (m, cg, kh, kw),
                        bias: self.host_bias.as_deref(),
                        act: self.act,
                    })
                })
            })
            .as_ref()
    }

    /// Whether the host path would read a channels-last input without a
    /// copy (and can make channels-last output): the in-place path.
    pub(super) fn reads_channels_last(&self) -> bool {
        self.host_weight.is_some() && self.group == 1 && legible_core::engine::dense::has_packed_kernel()
    }

    /// The in-place path: NCHW or channels-last input, NHWC result
    /// returned as a channels-last view or transposed to NCHW.
    fn run_rows(&self, x: &Tensor, rows: &RowsConv, channels_last: bool) -> candle_core::Result<Tensor> {
        let x = if channels_last { x.clone() } else { x.contiguous()? };
        let (n, c, h, w) = self.nchw(&x);
        let [ah, aw] = self.window.axes(h, w).map_err(msg)?;
        let (Some(m), Some(cg)) = (self.c_out, self.c_in_group) else {
            return Err(msg("Conv fast path without known weight shapes"));
        };
        if c != cg {
            return Err(msg(format!(
                "input {:?} has {c} channels; the weights expect {cg}",
                x.dims()
            )));
        }
        let order = if channels_last { Order::Nhwc } else { Order::Nchw };
        let p = ah.out * aw.out;
        let mut buffers = self.buffers();
        let scratch: &mut Scratch = &mut buffers;
        let (storage, layout) = x.storage_and_layout();
        let candle_core::Storage::Cpu(cpu) = &*storage else {
            return Err(msg("host fast path needs a CPU tensor"));
        };
        let data = &cpu.as_slice::<f32>()?[layout.start_offset()..][..n * c * h * w];
        let spatial = if self.window.rank == 1 {
            vec![aw.out]
        } else {
            vec![ah.out, aw.out]
        };
        if self.channels_last_out {
            let mut out = vec![0f32; n * p * m];
            rows.run(data, order, n, cg, (&ah, &aw), &mut out, &mut scratch.patches);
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
        rows.run(data, order, n, cg, (&ah, &aw), &mut nhwc[..n * p * m], patches);
        let mut out = vec![0f32; n * p * m];
        legible_core::engine::transpose::transpose_batched(nhwc, n, p, m, &mut out);
        let mut dims = vec![n, m];
        dims.extend(&spatial);
        Tensor::from_vec(out, dims, &Device::Cpu)
    }

    fn run_host(&self, x: &Tensor, weight: &[f32]) -> candle_core::Result<Tensor> {
        let channels_last = is_channels_last(x);
        if let Some(rows) = self.rows_conv() {
            return self.run_rows(x, rows, channels_last);
        }
        let x = x.contiguous()?;
        let (n, c, h, w) = self.nchw(&x);
        let [ah, aw] = self.window.axes(h, w).map_err(msg)?;
        let g = self.group;
        let (Some(m), Some(cg)) = (self.c_out, self.c_in_group) else {
            return Err(msg("Conv fast path without known weight shapes"));
        };
        if c != cg * g {
            return Err(msg(format!(
                "input {:?} has {c} channels; the weights expect {} (group {g})",
                x.dims(),
                cg * g
            )));
        }
        let kk = cg * ah.kernel * aw.kernel;
        if weight.len() != m * kk {
            return Err(msg(format!(
                "Conv weights hold {} values, expected {m}x{kk}",
                weight.len()
            )));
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
        // Channels-last output (group 1 only: see `emit_channels_last`)
        // goes to `nhwc`, NCHW output to the uninitialised `out`.
        let channels_last = self.channels_last_out && g == 1;
        let mut nhwc = if channels_last {
            vec![0f32; total]
        } else {
            Vec::new()
        };
        let mut out: Vec<f32> = Vec::with_capacity(if channels_last { 0 } else { total });
        let dst_base = out.spare_capacity_mut().as_mut_ptr().cast::<f32>();
        with_host_f32(&x, |xs| {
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
                    let bias = self.host_bias.as_deref().map(|bv| &bv[gi * mg..][..mg]);
                    // One thread: the engine splits batches by rows.
                    let par = gemm::Parallelism::None;
                    matmul_bias(tmp, wg, cols, bias, (mg, ldc, kk), par);
                    if let Some(act) = self.act {
                        act.apply_slice(tmp);
                    }
                    if channels_last {
                        // `[m, nbc * p]` -> the chunk's `[nbc * p, m]` rows.
                        let dst = &mut nhwc[b0 * p * m..][..ldc * m];
                        legible_core::engine::transpose::transpose_batched(tmp, 1, mg, ldc, dst);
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

    fn run_candle(
        &self,
        x: &Tensor,
        w_rt: Option<&Tensor>,
        b_rt: Option<&Tensor>,
    ) -> candle_core::Result<Tensor> {
        let one_d = self.window.rank == 1;
        let x4 = if one_d { x.unsqueeze(2)? } else { x.clone() };
        let mut w = match (w_rt, &self.weight) {
            (Some(w), _) if one_d => w.unsqueeze(2)?,
            (Some(w), _) => w.clone(),
            (None, Some(w)) => w.clone(),
            (None, None) => return Err(msg("Conv has no weights")),
        };
        if w.rank() != 4 {
            return Err(msg(format!(
                "W {:?} has the wrong rank for input {:?}",
                w.dims(),
                x.dims()
            )));
        }
        w = w.to_device(x.device())?.to_dtype(x.dtype())?;
        let (_, c, h, wd) = x4.dims4()?;
        let (m, cg, _, _) = w.dims4()?;
        if c != cg * self.group {
            return Err(msg(format!(
                "input {:?} has {c} channels; W {:?} with group {} expects {}",
                x.dims(),
                w.dims(),
                self.group,
                cg * self.group
            )));
        }
        let [ah, aw] = self.window.axes(h, wd).map_err(msg)?;
        let symmetric =
            ah.pad_begin == ah.pad_end && aw.pad_begin == aw.pad_end && ah.pad_begin == aw.pad_begin;
        let (xp, pad) = if symmetric {
            (x4, ah.pad_begin)
        } else {
            (
                x4.pad_with_zeros(2, ah.pad_begin, ah.pad_end)?.pad_with_zeros(
                    3,
                    aw.pad_begin,
                    aw.pad_end,
                )?,
                0,
            )
        };
        let (w, dilation) = if ah.dilation == aw.dilation {
            (w, ah.dilation)
        } else {
            (dilate_kernel(&w, ah.dilation, aw.dilation)?, 1)
        };
        let stride = if ah.stride == aw.stride { ah.stride } else { 1 };
        let mut y = xp.conv2d(&w, pad, stride, dilation, self.group)?;
        if stride != ah.stride {
            y = subsample(&y, 2, &ah)?;
        }
        if stride != aw.stride {
            y = subsample(&y, 3, &aw)?;
        }
        let bias = match (b_rt, &self.bias) {
            (Some(b), _) => Some(b.to_dtype(x.dtype())?),
            (None, Some(b)) => Some(b.to_device(x.device())?.to_dtype(x.dtype())?),
            (None, None) => None,
        };
        if let Some(b) = bias {
            y = y.broadcast_add(&b.reshape((1, m, 1, 1))?)?;
        }
        if let Some(act) = self.act {
            y = act.apply(&y)?;
        }
        if one_d {
            y = y.squeeze(2)?;
        }
        Ok(y)
    }
}

/// Whether `x` (`[N, C, ...]`) is an NCHW-shaped view of channels-last
/// memory (`[N, ..., C]` contiguous), as a conv's channels-last output or
/// a Transpose left as a view is. Strides of size-1 axes do not matter.
fn is_channels_last(x: &Tensor) -> bool {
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

/// Keep every `stride`-th element of `dim` (a stride-1 result -> strided).
fn subsample(y: &Tensor, dim: usize, axis: &Axis) -> candle_core::Result<Tensor> {
    let idx: Vec<u32> = (0..axis.out).map(|o| (o * axis.stride) as u32).collect();
    let idx = Tensor::new(idx.as_slice(), y.device())?;
    y.index_select(&idx, dim)
}

/// Insert `d - 1` zeros between kernel taps so a dilation-1 conv computes
/// the dilated one.
fn dilate_kernel(w: &Tensor, dh: usize, dw: usize) -> candle_core::Result<Tensor> {
    let (m, c, kh, kw) = w.dims4()?;
    let mut w = w.clone();
    if dw > 1 {
        w = w
            .unsqueeze(4)?
            .pad_with_zeros(4, 0, dw - 1)?
            .reshape((m, c, kh, kw * dw))?
            .narrow(3, 0, (kw - 1) * dw + 1)?;
    }
    let kw2 = w.dim(3)?;
    if dh > 1 {
        w = w
            .unsqueeze(3)?
            .pad_with_zeros(3, 0, dh - 1)?
            .reshape((m, c, kh * dh, kw2))?
            .narrow(2, 0, (kh - 1) * dh + 1)?;
    }
    w.contiguous()
}

#[cfg(test)]
#[path = "convolution_tests.rs"]
mod tests;
