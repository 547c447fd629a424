//! Ops that make values: Constant, ConstantOfShape, Range.

use legible_core::error::kernel_error;
use legible_core::kernel_bail;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use super::{is_int, out_fact, Ints, Operands, Src};
use crate::error::Result;
use crate::fact::{Dim, Fact};
use crate::ops::{BuildCtx, Built, Kernel, Registry, RunCtx};
use crate::tensor_proto::{to_tensor, ExternalData};

pub(super) fn register(r: &mut Registry) {
    r.add("Constant", build_constant);
    r.add("ConstantOfShape", build_constant_of_shape);
    r.add("Range", build_range);
}

// ---------------------------------------------------------------- Constant

fn build_constant(ctx: &BuildCtx) -> Result<Built> {
    let attrs = ctx.attrs.attrs;
    for unsupported in ["sparse_value", "value_string", "value_strings"] {
        if attrs.has(unsupported) {
            return Err(ctx.err(format!(
                "attribute '{unsupported}' is not supported (only numeric dense values)"
            )));
        }
    }
    let wrap = |e: candle_core::Error| ctx.err(e.to_string());
    let t = if let Some(proto) = ctx.attrs.tensor("value")? {
        to_tensor(proto, &mut ExternalData::new(Path::new(".")), ctx.device)
            .map_err(|e| ctx.err(format!("value: {e}")))?
    } else if let Some(v) = ctx.attrs.float("value_float")? {
        Tensor::new(v, ctx.device).map_err(wrap)?
    } else if let Some(v) = ctx.attrs.floats("value_floats")? {
        Tensor::new(v.as_slice(), ctx.device).map_err(wrap)?
    } else if let Some(v) = ctx.attrs.int("value_int")? {
        Tensor::new(v, ctx.device).map_err(wrap)?
    } else if let Some(v) = ctx.attrs.ints("value_ints")? {
        Tensor::new(v.as_slice(), ctx.device).map_err(wrap)?
    } else {
        return Err(ctx.err("has none of the attributes value, value_float(s), value_int(s)"));
    };
    Ok(Built::Folded(vec![Fact::constant(t)]))
}

// ---------------------------------------------------------------- ConstantOfShape

/// Fill a tensor of `shape` with the one value in `value`.
fn fill(value: &Tensor, shape: &[usize]) -> candle_core::Result<Tensor> {
    crate::ops::check_alloc("ConstantOfShape", shape, value.dtype())?;
    let ones = vec![1usize; shape.len()];
    value.reshape(ones)?.broadcast_as(shape)?.contiguous()
}

fn to_sizes(v: &[i64]) -> candle_core::Result<Vec<usize>> {
    v.iter()
        .map(|&d| {
            usize::try_from(d).map_err(|_| kernel_error(format!("negative dimension {d} in shape {v:?}")))
        })
        .collect()
}

#[derive(Debug)]
struct ConstantOfShapeKernel {
    shape: Ints,
    value: Tensor,
}

impl Kernel for ConstantOfShapeKernel {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let shape = to_sizes(&self.shape.eval(inputs, rc)?)?;
        Ok(vec![fill(&self.value, &shape)?])
    }

    fn label(&self) -> String {
        "ConstantOfShape".into()
    }
}

fn build_constant_of_shape(ctx: &BuildCtx) -> Result<Built> {
    let value = match ctx.attrs.tensor("value")? {
        Some(proto) => {
            let t = to_tensor(proto, &mut ExternalData::new(Path::new(".")), ctx.device)
                .map_err(|e| ctx.err(format!("value: {e}")))?;
            if t.elem_count() != 1 {
                return Err(ctx.err(format!("value must hold one element, has shape {:?}", t.dims())));
            }
            t.flatten_all().map_err(|e| ctx.err(e.to_string()))?
        }
        None => Tensor::zeros(1, DType::F32, ctx.device).map_err(|e| ctx.err(e.to_string()))?,
    };
    let mut ops = Operands::default();
    let shape = Ints::take(&mut ops, ctx, 0, "shape")?;
    let out_shape = match shape.known() {
        Some(d) => {
            if let Some(v) = d.iter().find(|v| v.as_known().is_some_and(|v| v < 0)) {
                return Err(ctx.err(format!("shape has a negative dimension {v}")));
            }
            if let Some(sizes) = super::known_sizes(d) {
                let t = fill(&value, &sizes).map_err(|e| ctx.err(e.to_string()))?;
                return Ok(Built::Folded(vec![Fact::constant(t)]));
            }
            Some(d.to_vec())
        }
        None => match ctx.input(0)?.shape.as_deref() {
            Some([n]) => n.as_known().map(|n| vec![Dim::Unknown; n.max(0) as usize]),
            _ => None,
        },
    };
    let dtype = value.dtype();
    Ok(Built::kernel(
        ConstantOfShapeKernel { shape, value },
        ops.runtime,
        vec![out_fact(dtype, out_shape)],
    ))
}

// ---------------------------------------------------------------- Range

/// Number of elements of `range(start, limit, delta)`.
fn range_len_f(start: f64, limit: f64, delta: f64) -> usize {
    ((limit - start) / delta).ceil().max(0.0) as usize
}

fn range_len_i(start: i64, limit: i64, delta: i64) -> usize {
    let span = limit as i128 - start as i128;
    let d = delta as i128;
    // ceil(span / d) for either sign of d.
    let n = if (span > 0) == (d > 0) && span != 0 {
        (span.abs() + d.abs() - 1) / d.abs()
    } else {
        0
    };
    // Past usize it is refused by size anyway (`check_alloc`).
    usize::try_from(n).unwrap_or(usize::MAX)
}

fn range_tensor(dtype: DType, s: &[Tensor; 3], device: &Device) -> candle_core::Result<Tensor> {
    let scalar = |t: &Tensor| -> candle_core::Result<Tensor> {
        if t.elem_count() != 1 {
            kernel_bail!("Range inputs must be scalars, got shape {:?}", t.dims());
        }
        t.flatten_all()?.get(0)
    };
    let [a, b, c] = [scalar(&s[0])?, scalar(&s[1])?, scalar(&s[2])?];
    if is_int(dtype) {
        let (a, b, c) = (
            a.to_dtype(DType::I64)?.to_scalar::<i64>()?,
            b.to_dtype(DType::I64)?.to_scalar::<i64>()?,
            c.to_dtype(DType::I64)?.to_scalar::<i64>()?,
        );
        if c == 0 {
            kernel_bail!("Range delta is 0");
        }
        let n = range_len_i(a, b, c);
        crate::ops::check_alloc("Range", &[n], DType::I64)?;
        let v: Vec<i64> = (0..n as i64).map(|i| a + i * c).collect();
        Tensor::from_vec(v, n, device)?.to_dtype(dtype)
    } else {
        let (a, b, c) = (
            a.to_dtype(DType::F64)?.to_scalar::<f64>()?,
            b.to_dtype(DType::F64)?.to_scalar::<f64>()?,
            c.to_dtype(DType::F64)?.to_scalar::<f64>()?,
        );
        if c == 0.0 {
            kernel_bail!("Range delta is 0");
        }
        if !(a.is_finite() && b.is_finite() && c.is_finite()) {
            kernel_bail!("Range start {a}, limit {b} and delta {c} must be finite");
        }
        let n = range_len_f(a, b, c);
        crate::ops::check_alloc("Range", &[n], DType::F64)?;
        let v: Vec<f64> = (0..n).map(|i| a + i as f64 * c).collect();
        Tensor::from_vec(v, n, device)?.to_dtype(dtype)
    }
}

#[derive(Debug)]
struct RangeKernel {
    srcs: [Src; 3],
    dtype: DType,
    device: Device,
}

impl Kernel for RangeKernel {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let t = [
            self.srcs[0].get(inputs, rc)?,
            self.srcs[1].get(inputs, rc)?,
            self.srcs[2].get(inputs, rc)?,
        ];
        Ok(vec![range_tensor(self.dtype, &t, &self.device)?])
    }

    fn label(&self) -> String {
        "Range".into()
    }
}

fn build_range(ctx: &BuildCtx) -> Result<Built> {
    let facts = [ctx.input(0)?, ctx.input(1)?, ctx.input(2)?];
    let dtype = facts[0].dtype;
    if facts.iter().any(|f| f.dtype != dtype) {
        return Err(ctx.err(format!(
            "start, limit and delta must share a dtype, got {:?}, {:?}, {:?}",
            facts[0].dtype, facts[1].dtype, facts[2].dtype
        )));
    }
    if let Some(f) = facts.iter().find(|f| f.rank().is_some_and(|r| r > 1)) {
        return Err(ctx.err(format!(
            "start, limit and delta must be scalars, got shape {}",
            f.shape_string()
        )));
    }
    let consts: Option<Vec<&Tensor>> = facts.iter().map(|f| f.as_const()).collect();
    if let Some(c) = consts {
        let t = range_tensor(dtype, &[c[0].clone(), c[1].clone(), c[2].clone()], ctx.device)
            .map_err(|e| ctx.err(e.to_string()))?;
        return Ok(Built::Folded(vec![Fact::constant(t)]));
    }
    // Symbolic bounds (e.g. `arange(x.size(0))`): the length is known as
    // an expression when the division is exact.
    let dims: Option<Vec<Dim>> = facts
        .iter()
        .map(|f| f.as_dims().and_then(|d| d.first().copied()))
        .collect();
    let len = match dims {
        Some(d) => infer_dim_len(d[0], d[1], d[2]),
        None => Dim::Unknown,
    };
    let mut ops = Operands::default();
    let srcs = [ops.take(ctx, 0)?, ops.take(ctx, 1)?, ops.take(ctx, 2)?];
    let kernel = RangeKernel {
        srcs,
        dtype,
        device: ctx.device.clone(),
    };
    Ok(Built::kernel(
        kernel,
        ops.runtime,
        vec![Fact::new(dtype, vec![len])],
    ))
}

/// Length of `range(start, limit, delta)` as a dimension expression.
fn infer_dim_len(start: Dim, limit: Dim, delta: Dim) -> Dim {
    let k = match delta.as_known() {
        Some(k) if k != 0 => k,
        _ => return Dim::Unknown,
    };
    let span = limit.sub(start);
    if let Some(s) = span.as_known() {
        return Dim::known(range_len_i(0, s, k) as i64);
    }
    // Exact for every batch size only when the division is; a span that
    // is negative at some batch sizes would clamp to 0, which an affine
    // expression cannot say, but that is the model's problem.
    if k > 0 {
        span.div(Dim::known(k))
    } else {
        span.neg().div(Dim::known(-k))
    }
}
