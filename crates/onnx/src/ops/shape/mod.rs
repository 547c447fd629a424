//! Shape and data-movement ops: the ones PyTorch exports wrap around every
//! `view`, `flatten`, `cat`, `embedding` and indexing expression.
//!
//! Besides running on tensors, these ops propagate `Known::Dims` values
//! (shape arithmetic) symbolically, so that `Shape -> Gather -> Unsqueeze ->
//! Concat -> Reshape` folds at load time into one Reshape whose target is a
//! template like `[N, -1]`, resolved against the batch size at run time.
//!
//! Kernels capture constant inputs and shape templates (`Ints::Known`) at
//! build time. A `Known::Dims` value used as *data* is listed as a run-time
//! input, which the planner materialises for each call's batch size: were
//! it captured, a kernel with no run-time input and a fully known output
//! shape would look constant to the planner and be folded at batch 1.

use candle_core::{DType, Tensor};

use super::{BuildCtx, Registry, RunCtx};
use crate::error::Result;
use crate::fact::{Dim, Fact, Known};

mod constant;
mod elements;
mod gather;
mod info;
mod layout;
mod pad;
mod reshape;
mod slice;
mod split;

pub(crate) use gather::with_host_indices;
#[cfg(test)]
mod tests;

/// Register the shape and data-movement ops.
pub(crate) fn register(r: &mut Registry) {
    info::register(r);
    constant::register(r);
    reshape::register(r);
    layout::register(r);
    gather::register(r);
    slice::register(r);
    split::register(r);
    pad::register(r);
    elements::register(r);
}

/// Where a kernel finds one operand at run time.
#[derive(Clone, Debug)]
pub(crate) enum Src {
    /// Position in the kernel's run-time inputs.
    Input(usize),
    /// A constant captured at build time.
    Const(Tensor),
}

impl Src {
    /// The operand as a tensor.
    pub(crate) fn get(&self, inputs: &[Tensor], _rc: &RunCtx) -> candle_core::Result<Tensor> {
        match self {
            Src::Input(i) => inputs
                .get(*i)
                .cloned()
                .ok_or_else(|| candle_core::Error::Msg(format!("kernel input {i} is missing"))),
            Src::Const(t) => Ok(t.clone()),
        }
    }

    /// The operand as i64 values (any integer dtype).
    pub(crate) fn ints(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<i64>> {
        super::const_to_i64(&self.get(inputs, rc)?)
    }
}

/// Operand sources for one kernel, collecting the node inputs that must be
/// passed at run time.
#[derive(Default)]
pub(crate) struct Operands {
    pub(crate) runtime: Vec<usize>,
}

impl Operands {
    /// Capture input `i` when it is a constant, otherwise make it a run-time
    /// input (shape values included: see the module doc).
    pub(crate) fn take(&mut self, ctx: &BuildCtx, i: usize) -> Result<Src> {
        let f = ctx.input(i)?;
        Ok(match &f.known {
            Known::Const(t) => Src::Const(
                t.to_device(ctx.device)
                    .map_err(|e| ctx.err(format!("moving constant input {i} to the device: {e}")))?,
            ),
            Known::Dims(_) | Known::Nothing => self.runtime_input(i),
        })
    }

    /// Input `i` as a run-time input, whatever is known of it.
    pub(crate) fn runtime_input(&mut self, i: usize) -> Src {
        let pos = match self.runtime.iter().position(|&j| j == i) {
            Some(p) => p,
            None => {
                self.runtime.push(i);
                self.runtime.len() - 1
            }
        };
        Src::Input(pos)
    }
}

/// Integer values used as kernel parameters (target shapes, repeats): known
/// at plan time (possibly symbolic), or read from a run-time tensor.
#[derive(Clone, Debug)]
pub(crate) enum Ints {
    Known(Vec<Dim>),
    Runtime(Src),
}

impl Ints {
    /// Input `i` as integer parameters.
    pub(crate) fn take(ops: &mut Operands, ctx: &BuildCtx, i: usize, what: &str) -> Result<Ints> {
        let f = ctx.input(i)?;
        if !is_int(f.dtype) {
            return Err(ctx.err(format!(
                "input {i} ({what}) must be an integer tensor, got {:?}",
                f.dtype
            )));
        }
        if let Some(r) = f.rank() {
            if r > 1 {
                return Err(ctx.err(format!(
                    "input {i} ({what}) must be 1-D, has shape {}",
                    f.shape_string()
                )));
            }
        }
        match f.as_dims() {
            Some(d) => Ok(Ints::Known(d)),
            None => Ok(Ints::Runtime(ops.take(ctx, i)?)),
        }
    }

    pub(crate) fn eval(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<i64>> {
        match self {
            Ints::Known(d) => eval_dims(d, rc),
            Ints::Runtime(s) => s.ints(inputs, rc),
        }
    }

    pub(crate) fn known(&self) -> Option<&[Dim]> {
        match self {
            Ints::Known(d) => Some(d),
            Ints::Runtime(_) => None,
        }
    }
}

/// Evaluate dimension expressions at the call's batch size (values may be
/// negative: shape templates hold -1).
pub(crate) fn eval_dims(dims: &[Dim], rc: &RunCtx) -> candle_core::Result<Vec<i64>> {
    dims.iter()
        .map(|d| {
            d.eval(rc.batch).ok_or_else(|| {
                candle_core::Error::Msg(format!("dimension {d} cannot be computed at batch {}", rc.batch))
            })
        })
        .collect()
}

pub(crate) fn is_int(dt: DType) -> bool {
    matches!(dt, DType::I64 | DType::U8 | DType::U32 | DType::I16 | DType::I32)
}

/// Symbolic product of dims (`Unknown` as soon as two symbolic dims meet).
pub(crate) fn product(dims: &[Dim]) -> Dim {
    dims.iter().fold(Dim::known(1), |acc, &d| acc.mul(d))
}

/// `prod(total) / prod(part)`, cancelling equal symbolic factors first, so
/// that `[N, 64, 7, 7]` reshaped to `[N, -1]` infers 3136.
pub(crate) fn infer_dim(total: &[Dim], part: &[Dim]) -> Dim {
    let mut num: Vec<Dim> = Vec::new();
    let mut k_num: i64 = 1;
    for &d in total {
        match d.as_known() {
            Some(v) => k_num = k_num.saturating_mul(v),
            None => num.push(d),
        }
    }
    let mut k_den: i64 = 1;
    let mut den: Vec<Dim> = Vec::new();
    for &d in part {
        match d.as_known() {
            Some(v) => k_den = k_den.saturating_mul(v),
            None => {
                // Unknown never cancels: two unknowns need not be equal.
                match num.iter().position(|&n| n == d && d != Dim::Unknown) {
                    Some(p) => {
                        num.remove(p);
                    }
                    None => den.push(d),
                }
            }
        }
    }
    if !den.is_empty() || k_den == 0 || k_num % k_den != 0 {
        return Dim::Unknown;
    }
    product(&num).mul(Dim::known(k_num / k_den))
}

/// Facts for outputs computed at run time: same dtype, given shape.
pub(crate) fn out_fact(dtype: DType, shape: Option<Vec<Dim>>) -> Fact {
    match shape {
        Some(s) => Fact::new(dtype, s),
        None => Fact::unknown_shape(dtype),
    }
}

/// Concrete sizes of a shape whose dims are all known.
pub(crate) fn known_sizes(shape: &[Dim]) -> Option<Vec<usize>> {
    shape
        .iter()
        .map(|d| d.as_known().and_then(|v| usize::try_from(v).ok()))
        .collect()
}
