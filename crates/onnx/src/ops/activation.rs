//! Activations that other kernels can absorb (Gemm+Relu, Conv+Relu): the
//! `Activation` enum is both the fusion currency and the standalone kernel.

use candle_core::{DType, Tensor};

use super::{BuildCtx, Built, Kernel, Registry, RunCtx};
use crate::error::Result;
use crate::fact::Fact;

pub use legible_core::activation::Activation;

/// The activation a node computes, if it is one a kernel can absorb.
/// `Clip` qualifies only with constant bounds.
pub(crate) fn of_node(ctx: &BuildCtx) -> Result<Option<Activation>> {
    Ok(Some(match ctx.op {
        "Relu" => Activation::Relu,
        "LeakyRelu" => Activation::LeakyRelu(ctx.attrs.float_or("alpha", 0.01)?),
        "Sigmoid" => Activation::Sigmoid,
        "Tanh" => Activation::Tanh,
        "Clip" => {
            let (lo, hi) = match clip_bounds(ctx)? {
                Some(b) => b,
                None => return Ok(None),
            };
            Activation::Clip(lo, hi)
        }
        _ => return Ok(None),
    }))
}

/// Clip's bounds: attributes before opset 11, optional constant inputs
/// from 11 on. `None` when a bound is computed at run time.
fn clip_bounds(ctx: &BuildCtx) -> Result<Option<(f32, f32)>> {
    if ctx.opset < 11 {
        let lo = ctx.attrs.float_or("min", f32::MIN)?;
        let hi = ctx.attrs.float_or("max", f32::MAX)?;
        return Ok(Some((lo, hi)));
    }
    let bound = |i: usize, default: f32| -> Result<Option<f32>> {
        match ctx.opt_input(i) {
            None => Ok(Some(default)),
            Some(f) => match f.as_const() {
                Some(t) => {
                    let v = t
                        .to_dtype(DType::F64)
                        .and_then(|t| t.flatten_all())
                        .and_then(|t| t.to_vec1::<f64>())
                        .map_err(|e| ctx.err(format!("Clip bound input {i}: {e}")))?;
                    match v.as_slice() {
                        [x] => Ok(Some(*x as f32)),
                        _ => Err(ctx.err(format!(
                            "Clip bound input {i} must be a scalar, has {} values",
                            v.len()
                        ))),
                    }
                }
                None => Ok(None),
            },
        }
    };
    match (bound(1, f32::MIN)?, bound(2, f32::MAX)?) {
        (Some(lo), Some(hi)) => Ok(Some((lo, hi))),
        _ => Ok(None),
    }
}

#[derive(Debug)]
struct ActivationKernel(Activation);

impl Kernel for ActivationKernel {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        Ok(vec![self.0.apply(&inputs[0])?])
    }

    fn label(&self) -> String {
        self.0.name().to_string()
    }
}

/// Clip with bounds computed at run time.
#[derive(Debug)]
struct DynamicClip {
    has_min: bool,
    has_max: bool,
}

impl Kernel for DynamicClip {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let mut x = inputs[0].clone();
        let mut next = 1;
        if self.has_min {
            x = x.broadcast_maximum(&inputs[next].to_dtype(x.dtype())?)?;
            next += 1;
        }
        if self.has_max {
            x = x.broadcast_minimum(&inputs[next].to_dtype(x.dtype())?)?;
        }
        Ok(vec![x])
    }
}

fn build(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    if !matches!(x.dtype, DType::F32 | DType::F64 | DType::F16 | DType::BF16) && ctx.op != "Clip" {
        return Err(ctx.err(format!("expects a float input, got {:?}", x.dtype)));
    }
    let out = Fact {
        known: crate::fact::Known::Nothing,
        ..x.clone()
    };
    match of_node(ctx)? {
        Some(act) => Ok(Built::kernel(ActivationKernel(act), vec![0], vec![out])),
        None => {
            // Clip with a run-time bound.
            let mut inputs = vec![0];
            let has_min = ctx.opt_input(1).is_some();
            let has_max = ctx.opt_input(2).is_some();
            if has_min {
                inputs.push(1);
            }
            if has_max {
                inputs.push(2);
            }
            Ok(Built::kernel(DynamicClip { has_min, has_max }, inputs, vec![out]))
        }
    }
}

/// Register `Relu`, `LeakyRelu`, `Sigmoid`, `Tanh` and `Clip`.
pub(crate) fn register(r: &mut Registry) {
    for op in ["Relu", "LeakyRelu", "Sigmoid", "Tanh", "Clip"] {
        r.add(op, build);
    }
}
