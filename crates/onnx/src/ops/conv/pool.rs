//! `MaxPool` (opsets 1, 8, 10, 11, 12, 22), `AveragePool` (1, 7, 10, 11,
//! 19, 22), 1-D and 2-D, and `GlobalAveragePool` / `GlobalMaxPool` (1, 22)
//! of any spatial rank.
//!
//! Attributes introduced by later opsets (count_include_pad at 7,
//! ceil_mode at 10, dilations at 10 / 19) are simply absent in older models,
//! and their defaults give the older semantics.
//!
//! Padding never contributes to a max; AveragePool divides by the taps
//! inside the input (count_include_pad = 0) or inside the padded input
//! (count_include_pad = 1; taps beyond the end padding, which ceil_mode can
//! create, never count), as onnxruntime and PyTorch do.

use candle_core::{DType, Device, Tensor};
use legible_core::error::kernel_error;
use legible_core::kernel_bail;

use super::super::{BuildCtx, Built, Kernel, RunCtx};
use super::geometry::{out_dims, parse_window};
use super::is_float;
use crate::error::Result;
use crate::fact::{Dim, Fact};
use legible_core::engine::conv::{Axis, Window};
use legible_core::engine::host::{is_cpu_f32, with_contiguous_f32};

#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum PoolKind {
    Max,
    Avg { count_include_pad: bool },
}

#[derive(Debug)]
pub(super) struct PoolKernel {
    kind: PoolKind,
    window: Window,
    /// Tests: take the candle path even where the host path applies.
    pub(super) force_candle: bool,
}

pub(super) fn build_max(ctx: &BuildCtx) -> Result<Built> {
    let (k, outputs) = build_kernel(ctx)?;
    Ok(Built::kernel(k, vec![0], outputs))
}

pub(super) fn build_avg(ctx: &BuildCtx) -> Result<Built> {
    build_max(ctx)
}

pub(super) fn build_kernel(ctx: &BuildCtx) -> Result<(PoolKernel, Vec<Fact>)> {
    let x = ctx.input(0)?;
    let kind = if ctx.op == "MaxPool" {
        if ctx.n_outputs > 1 {
            return Err(ctx.err(
                "MaxPool's second output (Indices) is not supported; only the pooled values Y can be computed",
            ));
        }
        PoolKind::Max
    } else {
        if !is_float(x.dtype) {
            return Err(ctx.err(format!("expects a float input, got {:?}", x.dtype)));
        }
        PoolKind::Avg {
            count_include_pad: ctx.attrs.int_or("count_include_pad", 0)? != 0,
        }
    };
    let kernel = ctx
        .attrs
        .ints("kernel_shape")?
        .ok_or_else(|| ctx.err("attribute 'kernel_shape' is required"))?;
    if kernel.iter().any(|&k| k < 1) {
        return Err(ctx.err(format!("kernel_shape {kernel:?} must be positive")));
    }
    let kernel: Vec<usize> = kernel.iter().map(|&k| k as usize).collect();
    let spatial = kernel.len();
    if let Some(r) = x.rank() {
        if r != spatial + 2 {
            return Err(ctx.err(format!(
                "X {} does not match kernel_shape {kernel:?} (expected rank {})",
                x.shape_string(),
                spatial + 2
            )));
        }
    }
    if spatial == 3 {
        return Err(ctx.err("3-D pooling (rank-5 input) is not supported; only 1-D and 2-D"));
    }
    let window = parse_window(ctx, spatial, &kernel, true)?;
    if !window.pads_below_extent() {
        return Err(ctx.err(format!(
            "pads {:?} must be smaller than the kernel {kernel:?} (a window would lie entirely in the padding)",
            ctx.attrs.ints("pads")?.unwrap_or_default()
        )));
    }
    let out = match x.shape.as_deref() {
        Some(s) => {
            let mut o = vec![s[0], s[1]];
            o.extend(
                out_dims(&window, &s[2..]).map_err(|e| ctx.err(format!("X {}: {e}", x.shape_string())))?,
            );
            o
        }
        None => vec![Dim::Unknown; spatial + 2],
    };
    Ok((
        PoolKernel {
            kind,
            window,
            force_candle: false,
        },
        vec![Fact::new(x.dtype, out)],
    ))
}

impl Kernel for PoolKernel {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        if x.rank() != self.window.rank + 2 {
            kernel_bail!(
                "expects a rank-{} input, got {:?}",
                self.window.rank + 2,
                x.dims()
            );
        }
        let one_d = self.window.rank == 1;
        let x4 = if one_d { x.unsqueeze(2)? } else { x.clone() };
        let (_, _, h, w) = x4.dims4()?;
        let axes = self.window.axes(h, w).map_err(kernel_error)?;
        let dilated = axes.iter().any(|a| a.dilation != 1);
        let y = if !self.force_candle && is_cpu_f32(&x4) {
            self.run_host(&x4, &axes)?
        } else if dilated {
            // candle's pools have no dilation: compute on the host.
            let host = x4.to_device(&Device::Cpu)?.to_dtype(DType::F32)?;
            self.run_host(&host, &axes)?
                .to_dtype(x.dtype())?
                .to_device(x.device())?
        } else {
            self.run_candle(&x4, &axes)?
        };
        Ok(vec![if one_d { y.squeeze(2)? } else { y }])
    }

    fn label(&self) -> String {
        let name = match self.kind {
            PoolKind::Max => "MaxPool",
            PoolKind::Avg { .. } => "AveragePool",
        };
        format!("{name}({})", self.window.describe())
    }
}

impl PoolKernel {
    fn run_host(&self, x: &Tensor, [ah, aw]: &[Axis; 2]) -> candle_core::Result<Tensor> {
        let x = x.contiguous()?;
        let (n, c, h, w) = x.dims4()?;
        let (oh, ow) = (ah.out, aw.out);
        let taps_h: Vec<(usize, usize)> = (0..oh).map(|o| ah.valid_taps(o)).collect();
        let taps_w: Vec<(usize, usize)> = (0..ow).map(|o| aw.valid_taps(o)).collect();
        let mut out = vec![0f32; n * c * oh * ow];
        let kind = self.kind;
        // Per-output reciprocal divisors (AveragePool).
        let inv: Vec<f32> = match kind {
            PoolKind::Max => Vec::new(),
            PoolKind::Avg { count_include_pad } => {
                let count = |a: &Axis, t: &[(usize, usize)], o: usize| {
                    if count_include_pad {
                        a.taps_in_padded(o)
                    } else {
                        t[o].1 - t[o].0
                    }
                };
                let mut v = Vec::with_capacity(oh * ow);
                for i in 0..oh {
                    for j in 0..ow {
                        let d = count(ah, &taps_h, i) * count(aw, &taps_w, j);
                        v.push(if d == 0 { f32::NAN } else { 1.0 / d as f32 });
                    }
                }
                v
            }
        };
        with_contiguous_f32(&x, |xs| {
            for (plane, dst) in xs.chunks_exact(h * w).zip(out.chunks_exact_mut(oh * ow)) {
                for i in 0..oh {
                    let (kh_lo, kh_hi) = taps_h[i];
                    let row0 = (i * ah.stride) as isize - ah.pad_begin as isize;
                    for j in 0..ow {
                        let (kw_lo, kw_hi) = taps_w[j];
                        let col0 = (j * aw.stride) as isize - aw.pad_begin as isize;
                        let mut acc = match kind {
                            PoolKind::Max => f32::NEG_INFINITY,
                            PoolKind::Avg { .. } => 0.0,
                        };
                        for ki in kh_lo..kh_hi {
                            let r = (row0 + (ki * ah.dilation) as isize) as usize;
                            let line = &plane[r * w..][..w];
                            for kj in kw_lo..kw_hi {
                                let v = line[(col0 + (kj * aw.dilation) as isize) as usize];
                                match kind {
                                    PoolKind::Max => {
                                        if v > acc || v.is_nan() {
                                            acc = v
                                        }
                                    }
                                    PoolKind::Avg { .. } => acc += v,
                                }
                            }
                        }
                        dst[i * ow + j] = match kind {
                            PoolKind::Max => acc,
                            PoolKind::Avg { .. } => acc * inv[i * ow + j],
                        };
                    }
                }
            }
        })?;
        Tensor::from_vec(out, (n, c, oh, ow), &Device::Cpu)
    }

    fn run_candle(&self, x: &Tensor, [ah, aw]: &[Axis; 2]) -> candle_core::Result<Tensor> {
        let (eh, ew) = (ah.needed_end(), aw.needed_end());
        let k = (ah.kernel, aw.kernel);
        let s = (ah.stride, aw.stride);
        let y = match self.kind {
            PoolKind::Max => {
                // With dilation 1 and pads below the kernel, every window
                // holds the edge element a replicated pad copies, so edge
                // padding never changes a max.
                x.pad_with_same(2, ah.pad_begin, eh)?
                    .pad_with_same(3, aw.pad_begin, ew)?
                    .max_pool2d_with_stride(k, s)?
            }
            PoolKind::Avg { count_include_pad } => {
                let y = x
                    .pad_with_zeros(2, ah.pad_begin, eh)?
                    .pad_with_zeros(3, aw.pad_begin, ew)?
                    .avg_pool2d_with_stride(k, s)?;
                // avg_pool2d divided by kh*kw: rescale where fewer taps count.
                let count = |a: &Axis, o: usize| {
                    if count_include_pad {
                        a.taps_in_padded(o)
                    } else {
                        let (lo, hi) = a.valid_taps(o);
                        hi - lo
                    }
                };
                let full = (ah.kernel * aw.kernel) as f64;
                let mut factor = Vec::with_capacity(ah.out * aw.out);
                for i in 0..ah.out {
                    for j in 0..aw.out {
                        let d = (count(ah, i) * count(aw, j)) as f64;
                        factor.push(if d == 0.0 { f64::NAN } else { full / d });
                    }
                }
                let y = y.narrow(2, 0, ah.out)?.narrow(3, 0, aw.out)?;
                if factor.iter().all(|&f| f == 1.0) {
                    y
                } else {
                    let f = Tensor::from_vec(factor, (ah.out, aw.out), y.device())?.to_dtype(y.dtype())?;
                    y.broadcast_mul(&f)?
                }
            }
        };
        y.narrow(2, 0, ah.out)?.narrow(3, 0, aw.out)
    }
}

/// GlobalAveragePool / GlobalMaxPool: reduce every spatial axis, keeping
/// them as size 1.
#[derive(Debug)]
struct GlobalPool {
    max: bool,
}

impl Kernel for GlobalPool {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        let dims = x.dims();
        if dims.len() < 3 {
            kernel_bail!("expects an input of rank 3 or more, got {dims:?}");
        }
        let flat = x.flatten_from(2)?;
        let y = if self.max {
            flat.max_keepdim(2)?
        } else {
            flat.mean_keepdim(2)?
        };
        let mut shape = vec![dims[0], dims[1]];
        shape.extend(std::iter::repeat_n(1, dims.len() - 2));
        Ok(vec![y.reshape(shape)?])
    }

    fn label(&self) -> String {
        if self.max {
            "GlobalMaxPool"
        } else {
            "GlobalAveragePool"
        }
        .to_string()
    }
}

pub(super) fn build_global(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    let max = ctx.op == "GlobalMaxPool";
    if !max && !is_float(x.dtype) {
        return Err(ctx.err(format!("expects a float input, got {:?}", x.dtype)));
    }
    let out = match x.shape.as_deref() {
        Some(s) if s.len() < 3 => {
            return Err(ctx.err(format!(
                "X {} must have rank 3 or more (N, C, spatial...)",
                x.shape_string()
            )))
        }
        Some(s) => {
            let mut o = vec![s[0], s[1]];
            o.extend(std::iter::repeat_n(Dim::known(1), s.len() - 2));
            Fact::new(x.dtype, o)
        }
        None => Fact::unknown_shape(x.dtype),
    };
    Ok(Built::kernel(GlobalPool { max }, vec![0], vec![out]))
}

#[cfg(test)]
mod tests;
