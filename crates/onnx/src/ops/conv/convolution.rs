//! `Conv` (opsets 1, 11, 22: the semantics did not change), 1-D and 2-D.
//!
//! CPU paths (constant f32 weights, f32 CPU input), chosen per call by the
//! input's memory order, are the engine's host kernel
//! (`legible_core::engine::conv::HostConv`, `crates/core/src/engine/conv/`):
//! - an ungrouped conv with constant weights reads its receptive fields in
//!   place with the packed dense kernel (at every SIMD level) (`rows.rs`,
//!   `in_place.rs`), from NCHW input or from a channels-last one (an
//!   NCHW-shaped view of NHWC memory, which the plan arranges between a
//!   conv, or a Transpose from NHWC, and the convs reading it; see
//!   `Absorb::ChannelsLastOutput`);
//! - any other conv runs im2col + `gemm` (`host.rs`).
//!
//! Every path writes NCHW output, or channels-last when the plan asked.
//!
//! Candle path (other devices, other dtypes, run-time weights): explicit
//! zero padding when the pads are asymmetric, `conv2d`, with unequal
//! strides emulated by a stride-1 conv and subsampling and unequal
//! dilations by dilating the kernel with zeros.

use candle_core::{DType, Tensor};
use legible_core::error::kernel_error;
use legible_core::kernel_bail;

use super::super::activation::Activation;
use super::super::{Absorb, BuildCtx, Built, Kernel, KernelInfo, Rewrite, RunCtx};
use super::embedding::{EmbeddingConv, EmbeddingLookup};
use super::geometry::{out_dims, parse_window};
use super::{is_float, to_host_f32};
use crate::error::Result;
use crate::fact::{Dim, Fact};
use legible_core::engine::conv::{Axis, HostConv, Window};
use legible_core::engine::host::is_cpu_f32;

pub(super) struct ConvKernel {
    pub(super) window: Window,
    group: usize,
    /// Output channels and input channels per group, when known at plan time.
    c_out: Option<usize>,
    c_in_group: Option<usize>,
    /// Constant weights `[M, Cg, kh, kw]` (a 1-D kernel gets kh = 1) on the
    /// model's device, or `None` when W is a run-time input.
    weight: Option<Tensor>,
    /// Constant per-output-channel bias `[M]` on the model's device.
    bias: Option<Tensor>,
    runtime_bias: bool,
    act: Option<Activation>,
    /// The host path (`legible_core::engine::conv::HostConv`): the same
    /// weights row-major `[M, Cg*kh*kw]` on the host, the host bias and
    /// activation, its scratch buffers and packed weights, and whether it
    /// returns channels-last output; `None` without constant f32 weights.
    host: Option<HostConv>,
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
    let window = parse_window(ctx, spatial, &kernel, false)?;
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
        Some(s) => out_shape
            .extend(out_dims(&window, &s[2..]).map_err(|e| ctx.err(format!("X {}: {e}", x.shape_string())))?),
        None => out_shape.extend(std::iter::repeat_n(Dim::Unknown, spatial)),
    }
    // The host path, with the weights' own shape (known: they are constant).
    let host = match (host_weight, &weight) {
        (Some(hw), Some(t)) => {
            let (m, cg, _, _) = t.dims4().map_err(|e| ctx.err(format!("W: {e}")))?;
            Some(HostConv::new(window.clone(), group, (m, cg), hw, host_bias, None))
        }
        _ => None,
    };
    let kernel = ConvKernel {
        window,
        group,
        c_out,
        c_in_group,
        weight,
        bias,
        runtime_bias,
        act: None,
        host,
        force_candle: false,
    };
    Ok((kernel, inputs, vec![Fact::new(x.dtype, out_shape)]))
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
            kernel_bail!(
                "Conv expects a rank-{} input, got {:?}",
                self.window.rank + 2,
                x.dims()
            );
        }
        let y = match (&self.host, b_rt) {
            (Some(host), None) if !self.force_candle && is_cpu_f32(x) => host.run(x)?,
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
            Absorb::LogOfExpSum => false,
        }
    }

    fn info(&self) -> KernelInfo {
        let [kh, kw] = self.window.kernel;
        KernelInfo {
            macs_per_output: self.c_in_group.map(|cg| cg * kh * kw),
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
            let host = if self.host.is_some() {
                Some(to_host_f32(&total)?)
            } else {
                None
            };
            Ok((total, host))
        })();
        match fused {
            Ok((b, host)) => {
                self.bias = Some(b);
                if let (Some(h), Some(v)) = (&mut self.host, host) {
                    h.set_bias(v);
                }
                true
            }
            Err(_) => false,
        }
    }
    pub(crate) fn fuse_input_scale(&mut self, scale: f32) -> bool {
        // conv(s x) = conv(x) with s W: zero padding stays zero.
        let Some(w) = &self.weight else { return false };
        let Ok(w) = w * scale as f64 else { return false };
        if let Some(h) = &mut self.host {
            h.scale_weights(scale);
        }
        self.weight = Some(w);
        true
    }
    pub(crate) fn fuse_activation(&mut self, act: Activation) -> bool {
        if self.act.is_some() {
            return false;
        }
        self.act = Some(act);
        if let Some(h) = &mut self.host {
            h.set_activation(Some(act));
        }
        true
    }
    pub(crate) fn emit_channels_last(&mut self) -> bool {
        // Both host paths make NHWC output for one group.
        match &mut self.host {
            Some(h) if self.group == 1 => h.set_channels_last_output(true),
            _ => false,
        }
    }
    /// Whether the host path would read a channels-last input without a
    /// copy (and can make channels-last output): the in-place path.
    pub(super) fn reads_channels_last(&self) -> bool {
        self.host.as_ref().is_some_and(HostConv::reads_channels_last)
    }
    pub(crate) fn weight_bytes(&self) -> usize {
        self.host
            .as_ref()
            .map_or(0, |h| std::mem::size_of_val(h.weight()))
    }
    pub(crate) fn fold_embedding(&self, lookup: &EmbeddingLookup) -> Option<Box<dyn Kernel>> {
        // 2-D, ungrouped, constant host weights and bias.
        if self.window.rank != 2 || self.group != 1 || self.runtime_bias || self.force_candle {
            return None;
        }
        let host = self.host.as_ref()?;
        let (m, d) = host.dims();
        let [kh, kw] = self.window.kernel;
        let [ah, aw] = self.window.axes(lookup.h, lookup.w).ok()?;
        let fused = EmbeddingConv::new(
            host.weight(),
            (m, d, kh, kw),
            host.bias(),
            host.activation(),
            (ah, aw),
            lookup,
        )?;
        Some(Box::new(fused))
    }
}

impl ConvKernel {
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
            (None, None) => return Err(kernel_error("Conv has no weights")),
        };
        if w.rank() != 4 {
            kernel_bail!("W {:?} has the wrong rank for input {:?}", w.dims(), x.dims());
        }
        w = w.to_device(x.device())?.to_dtype(x.dtype())?;
        let (_, c, h, wd) = x4.dims4()?;
        let (m, cg, _, _) = w.dims4()?;
        if c != cg * self.group {
            kernel_bail!(
                "input {:?} has {c} channels; W {:?} with group {} expects {}",
                x.dims(),
                w.dims(),
                self.group,
                cg * self.group
            );
        }
        let [ah, aw] = self.window.axes(h, wd).map_err(kernel_error)?;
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
mod tests;
