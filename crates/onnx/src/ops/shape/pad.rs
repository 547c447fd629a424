//! Pad: modes constant, reflect, edge (and wrap, opset 19). Pads are an
//! attribute before opset 11 and an input from 11 (with an optional
//! `constant_value` input, and an `axes` input from 18). Negative pads crop.

use candle_core::{DType, Tensor};
use legible_core::error::kernel_error;
use legible_core::kernel_bail;

use super::{out_fact, Operands, Src};
use crate::error::Result;
use crate::fact::{shape_string, Dim};
use crate::ops::{BuildCtx, Built, Kernel, Registry, RunCtx};

pub(super) fn register(r: &mut Registry) {
    r.add("Pad", build_pad);
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Mode {
    Constant,
    Reflect,
    Edge,
    Wrap,
}

#[derive(Debug)]
struct PadKernel {
    x: Src,
    mode: Mode,
    /// `(axis, before, after)` for every axis with a non-zero pad; axes may
    /// be negative when the rank was unknown at build time.
    pads: Vec<(i64, i64, i64)>,
    /// The constant: captured, or read from an input at run time.
    value: Option<Src>,
    const_value: f64,
}

/// Source index, in the unpadded axis of size `n`, of padded position `i`
/// (`i` counts from the start of the unpadded data, so it may be negative).
fn source_index(mode: Mode, i: i64, n: i64) -> i64 {
    match mode {
        Mode::Edge => i.clamp(0, n - 1),
        Mode::Wrap => i.rem_euclid(n),
        Mode::Reflect | Mode::Constant => {
            if n == 1 {
                return 0;
            }
            let p = 2 * (n - 1);
            let j = i.rem_euclid(p);
            if j < n {
                j
            } else {
                p - j
            }
        }
    }
}

impl PadKernel {
    fn value(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<f64> {
        match &self.value {
            None => Ok(self.const_value),
            Some(src) => {
                let t = src.get(inputs, rc)?;
                if t.elem_count() != 1 {
                    kernel_bail!("Pad constant_value must be a scalar, got shape {:?}", t.dims());
                }
                t.flatten_all()?.to_dtype(DType::F64)?.get(0)?.to_scalar::<f64>()
            }
        }
    }
}

impl Kernel for PadKernel {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let mut x = self.x.get(inputs, rc)?;
        let value = if self.mode == Mode::Constant {
            self.value(inputs, rc)?
        } else {
            0.0
        };
        for &(a, before, after) in &self.pads {
            let axis = crate::ops::normalize_axis(a, x.rank()).ok_or_else(|| {
                kernel_error(format!("Pad axis {a} is out of range for shape {:?}", x.dims()))
            })?;
            // Crop first (negative pads), then pad.
            let n = x.dims()[axis] as i64;
            let cut_lo = (-before).max(0);
            let cut_hi = (-after).max(0);
            if cut_lo + cut_hi > n {
                kernel_bail!("Pad crops {} from an axis of size {n}", cut_lo + cut_hi);
            }
            if cut_lo + cut_hi > 0 {
                x = x.narrow(axis, cut_lo as usize, (n - cut_lo - cut_hi) as usize)?;
            }
            let (lo, hi) = (before.max(0) as usize, after.max(0) as usize);
            if lo + hi == 0 {
                continue;
            }
            let n = x.dims()[axis];
            let mut padded = x.dims().to_vec();
            padded[axis] = n + lo + hi; // each at most MAX_PAD (build_pad)
            crate::ops::check_alloc("Pad", &padded, x.dtype())?;
            x = match self.mode {
                Mode::Constant => {
                    let side = |len: usize| -> candle_core::Result<Tensor> {
                        let mut dims = x.dims().to_vec();
                        dims[axis] = len;
                        Tensor::full(value, dims, x.device())?.to_dtype(x.dtype())
                    };
                    let mut parts = Vec::with_capacity(3);
                    if lo > 0 {
                        parts.push(side(lo)?);
                    }
                    parts.push(x.clone());
                    if hi > 0 {
                        parts.push(side(hi)?);
                    }
                    Tensor::cat(&parts, axis)?
                }
                Mode::Edge if n > 0 => x.pad_with_same(axis, lo, hi)?,
                mode => {
                    if n == 0 {
                        kernel_bail!(
                            "Pad mode {mode:?} cannot pad an empty axis (shape {:?})",
                            x.dims()
                        );
                    }
                    if mode == Mode::Reflect && (lo >= n || hi >= n) && n > 1 {
                        kernel_bail!(
                            "Pad reflect pads ({lo}, {hi}) must be smaller than the axis size {n} (shape {:?})",
                            x.dims()
                        );
                    }
                    let idx: Vec<i64> = (-(lo as i64)..(n + hi) as i64)
                        .map(|i| source_index(mode, i, n as i64))
                        .collect();
                    let len = idx.len();
                    let idx = Tensor::from_vec(idx, len, x.device())?;
                    x.contiguous()?.index_select(&idx, axis)?
                }
            };
        }
        Ok(vec![x])
    }

    fn label(&self) -> String {
        format!("Pad({:?})", self.mode)
    }
}

/// The largest pad (or crop) per side accepted: far past any real model,
/// and small enough that sums of pads and sizes cannot overflow.
const MAX_PAD: u64 = 1 << 32;

fn build_pad(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    let mode = match ctx.attrs.string_or("mode", "constant")?.as_str() {
        "constant" => Mode::Constant,
        "reflect" => Mode::Reflect,
        "edge" => Mode::Edge,
        "wrap" if ctx.opset >= 19 => Mode::Wrap,
        other => {
            return Err(ctx.err(format!(
                "mode '{other}' is not supported (constant, reflect, edge, wrap from opset 19)"
            )))
        }
    };
    let mut ops = Operands::default();
    let (pads, axes, value, const_value) = if ctx.opset < 11 {
        let pads = ctx
            .attrs
            .ints("pads")?
            .ok_or_else(|| ctx.err("attribute 'pads' is required"))?;
        (pads, None, None, ctx.attrs.float_or("value", 0.0)? as f64)
    } else {
        let pads = ctx.const_ints(1, "pads")?;
        let axes = if ctx.opset >= 18 {
            ctx.opt_const_ints(3, "axes")?
        } else {
            None
        };
        let (value, cv) = match ctx.opt_input(2) {
            None => (None, 0.0),
            Some(f) => match f.as_const() {
                Some(t) => {
                    if t.elem_count() != 1 {
                        return Err(ctx.err(format!(
                            "constant_value must be a scalar, got shape {:?}",
                            t.dims()
                        )));
                    }
                    let v = t
                        .flatten_all()
                        .and_then(|t| t.to_dtype(DType::F64))
                        .and_then(|t| t.get(0))
                        .and_then(|t| t.to_scalar::<f64>())
                        .map_err(|e| ctx.err(format!("constant_value: {e}")))?;
                    (None, v)
                }
                None => (Some(ops.take(ctx, 2)?), 0.0),
            },
        };
        (pads, axes, value, cv)
    };
    let rank = x.rank();
    let axes: Vec<i64> = match axes {
        Some(a) => a,
        None => match rank {
            Some(r) => (0..r as i64).collect(),
            None if pads.len() % 2 == 0 => (0..(pads.len() / 2) as i64).collect(),
            None => return Err(ctx.err(format!("pads {pads:?} must hold two values per axis"))),
        },
    };
    if pads.len() != 2 * axes.len() {
        return Err(ctx.err(format!(
            "pads {pads:?} must hold {} values (begin and end for each of {} axes)",
            2 * axes.len(),
            axes.len()
        )));
    }
    if let Some(p) = pads.iter().find(|p| p.unsigned_abs() > MAX_PAD) {
        return Err(ctx.err(format!(
            "pad {p} is out of range (at most {MAX_PAD} in magnitude)"
        )));
    }
    let k = axes.len();
    let mut list: Vec<(i64, i64, i64)> = Vec::new();
    let mut out_shape = x.shape.clone();
    for (j, &a) in axes.iter().enumerate() {
        let (b, e) = (pads[j], pads[j + k]);
        let axis = match rank {
            Some(r) => ctx.axis(a, r)? as i64,
            None => a,
        };
        if let Some(s) = &mut out_shape {
            let i = axis as usize;
            let d = s[i].add(Dim::known(b + e));
            if d.as_known().is_some_and(|v| v < 0) {
                return Err(ctx.err(format!(
                    "pads {pads:?} crop axis {a} of {} below zero",
                    shape_string(s)
                )));
            }
            s[i] = d;
        }
        if b != 0 || e != 0 {
            list.push((axis, b, e));
        }
    }
    let xs = ops.take(ctx, 0)?;
    let kernel = PadKernel {
        x: xs,
        mode,
        pads: list,
        value,
        const_value,
    };
    Ok(Built::kernel(
        kernel,
        ops.runtime,
        vec![out_fact(x.dtype, out_shape)],
    ))
}
