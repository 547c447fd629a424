//! Elementwise ops: numpy-broadcasting binary and variadic arithmetic,
//! comparisons and logic, `Where`, and unary math (the fusable activations
//! live in `activation.rs`).
//!
//! Binary arithmetic and comparisons on shape values (`Known::Dims`) are
//! evaluated symbolically at plan time (`dims.rs`), so PyTorch's shape
//! arithmetic (`x.size(0) * 64`, `size // 2`) folds away at load time.

mod bin;
mod binary;
mod dims;
#[cfg(test)]
pub(crate) mod test_util;
mod unary;

use candle_core::{DType, Device, Tensor};

use super::{broadcast_shapes, BuildCtx, Registry};
use crate::error::Result;
use crate::fact::{Dim, Fact};

/// Register the binary, variadic and unary elementwise ops.
pub(crate) fn register(r: &mut Registry) {
    binary::register(r);
    unary::register(r);
}

pub(crate) fn is_float(dt: DType) -> bool {
    matches!(dt, DType::F32 | DType::F64 | DType::F16 | DType::BF16)
}

/// Require a floating-point input.
pub(crate) fn expect_float<'a>(ctx: &BuildCtx<'a>, i: usize) -> Result<&'a Fact> {
    let f = ctx.input(i)?;
    if !is_float(f.dtype) {
        return Err(ctx.err(format!("input {i} must be a float tensor, got {:?}", f.dtype)));
    }
    Ok(f)
}

/// Require every listed input to have the same dtype; returns it.
pub(crate) fn same_dtype(ctx: &BuildCtx, inputs: &[usize]) -> Result<DType> {
    let first = ctx.input(inputs[0])?.dtype;
    for &i in &inputs[1..] {
        let dt = ctx.input(i)?.dtype;
        if dt != first {
            return Err(ctx.err(format!(
                "inputs {} and {i} have different dtypes ({first:?} vs {dt:?}); ONNX requires them to match",
                inputs[0]
            )));
        }
    }
    Ok(first)
}

/// The multidirectional broadcast of the listed inputs' shapes (`None` when
/// some rank is unknown), refined where `broadcast_shapes` gives up: an
/// unknown dim broadcast against a known size other than 1 must be that size.
pub(crate) fn broadcast_all(ctx: &BuildCtx, inputs: &[usize]) -> Result<Option<Vec<Dim>>> {
    let mut out: Option<Vec<Dim>> = None;
    for &i in inputs {
        let s = match &ctx.input(i)?.shape {
            Some(s) => s.clone(),
            None => return Ok(None),
        };
        out = Some(match out {
            None => s,
            Some(o) => {
                let mut b = broadcast_shapes(&o, &s).map_err(|e| ctx.err(e))?;
                let r = b.len();
                for (k, d) in b.iter_mut().enumerate() {
                    if *d != Dim::Unknown {
                        continue;
                    }
                    let pick = |sh: &[Dim]| (k + sh.len() >= r).then(|| sh[k + sh.len() - r]);
                    for cand in [pick(&o), pick(&s)].into_iter().flatten() {
                        if matches!(cand.as_known(), Some(v) if v != 1) {
                            *d = cand;
                        }
                    }
                }
                b
            }
        });
    }
    Ok(out)
}

/// A fact for a broadcast output of `dtype`.
pub(crate) fn broadcast_fact(ctx: &BuildCtx, inputs: &[usize], dtype: DType) -> Result<Fact> {
    Ok(match broadcast_all(ctx, inputs)? {
        Some(s) => Fact::new(dtype, s),
        None => Fact::unknown_shape(dtype),
    })
}

/// Numpy broadcasting of concrete shapes (run time).
pub(crate) fn broadcast_dims(a: &[usize], b: &[usize]) -> candle_core::Result<Vec<usize>> {
    let r = a.len().max(b.len());
    (0..r)
        .map(|i| {
            let x = if i + a.len() >= r { a[i + a.len() - r] } else { 1 };
            let y = if i + b.len() >= r { b[i + b.len() - r] } else { 1 };
            match (x, y) {
                _ if x == y => Ok(x),
                (1, _) => Ok(y),
                (_, 1) => Ok(x),
                _ => Err(candle_core::Error::Msg(format!(
                    "shapes {a:?} and {b:?} cannot be broadcast"
                ))),
            }
        })
        .collect()
}

/// Run `f` on the elements of a contiguous f32 tensor in host memory; `None`
/// for any other tensor (callers then use candle ops).
pub(crate) fn with_host_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Option<R> {
    if t.dtype() != DType::F32 || !legible_core::engine::host::is_host(t.device()) {
        return None;
    }
    legible_core::engine::host::with_f32(t, f)
}

/// A host f32 buffer as a CPU tensor.
pub(crate) fn host_tensor(v: Vec<f32>, dims: &[usize]) -> candle_core::Result<Tensor> {
    Tensor::from_vec(v, dims, &Device::Cpu)
}
