//! `Reduce*` over axes, and `ArgMax` / `ArgMin`.

use candle_core::{DType, Tensor};

use super::{like, log1p_rest, log_sum_exp_centred, reduced_dims, reduced_shape};
use crate::error::Result;
use crate::fact::{Dim, Fact, Known};
use crate::ops::elementwise::{host_tensor, is_float, with_host_f32};
use crate::ops::{Absorb, BuildCtx, Built, Kernel, Registry, RunCtx};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Red {
    Sum,
    Mean,
    Max,
    Min,
    Prod,
    L1,
    L2,
    SumSquare,
    LogSumExp,
}

impl Red {
    fn of_op(op: &str) -> Option<Red> {
        Some(match op {
            "ReduceSum" => Red::Sum,
            "ReduceMean" => Red::Mean,
            "ReduceMax" => Red::Max,
            "ReduceMin" => Red::Min,
            "ReduceProd" => Red::Prod,
            "ReduceL1" => Red::L1,
            "ReduceL2" => Red::L2,
            "ReduceSumSquare" => Red::SumSquare,
            "ReduceLogSumExp" => Red::LogSumExp,
            _ => return None,
        })
    }

    /// The opset from which `axes` is an input rather than an attribute.
    fn axes_input_since(self) -> i64 {
        if self == Red::Sum {
            13
        } else {
            18
        }
    }
}

/// The largest finite value of a float dtype, as f64.
fn finite_max(dt: DType) -> f64 {
    match dt {
        DType::F64 => f64::MAX,
        DType::F16 => 65504.0,
        _ => f32::MAX as f64,
    }
}

#[derive(Debug)]
struct Reduce {
    kind: Red,
    /// Sorted, distinct, non-empty.
    axes: Vec<usize>,
    keepdims: bool,
}

impl Reduce {
    fn max_over(&self, x: &Tensor, min: bool) -> candle_core::Result<Tensor> {
        let mut r = x.clone();
        for &a in &self.axes {
            r = if min { r.min_keepdim(a)? } else { r.max_keepdim(a)? };
        }
        Ok(r)
    }

    fn reduce(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let dims = x.dims();
        let count: usize = self.axes.iter().map(|&a| dims[a]).product();
        let float = is_float(x.dtype());
        if count == 0 && matches!(self.kind, Red::Max | Red::Min | Red::LogSumExp) {
            return Err(candle_core::Error::Msg(format!(
                "{:?} over an empty axis of shape {dims:?}",
                self.kind
            )));
        }
        let axes = self.axes.as_slice();
        match self.kind {
            Red::Sum => x.sum_keepdim(axes),
            Red::Mean if float => x.sum_keepdim(axes)? / count as f64,
            Red::Mean => {
                if count == 0 {
                    return Err(candle_core::Error::Msg("integer mean over an empty axis".into()));
                }
                let n = Tensor::new(count as i64, x.device())?.to_dtype(x.dtype())?;
                x.sum_keepdim(axes)?.broadcast_div(&n)
            }
            Red::Max => self.max_over(x, false),
            Red::Min => self.max_over(x, true),
            Red::Prod => prod(x, axes),
            Red::L1 => x.abs()?.sum_keepdim(axes),
            Red::L2 => x.sqr()?.sum_keepdim(axes)?.sqrt(),
            Red::SumSquare if float => x.sqr()?.sum_keepdim(axes),
            Red::SumSquare => x.mul(x)?.sum_keepdim(axes),
            Red::LogSumExp => {
                // max + ln(sum(exp(x - max))), with the max clamped finite so
                // that all -inf (or +inf) slices give -inf (+inf), not NaN;
                // the sum's log as ln_1p of all but one maximum's share.
                let m = self.max_over(x, false)?;
                let lim = finite_max(x.dtype());
                let m = m.clamp(-lim, lim)?;
                log_sum_exp_centred(&x.broadcast_sub(&m)?, axes)? + m
            }
        }
    }
}

/// The reduction of one line of `n` values `at(0..n)` (host path).
fn reduce_line(kind: Red, n: usize, at: impl Fn(usize) -> f32) -> f32 {
    let sum = |f: &dyn Fn(f32) -> f32| (0..n).map(|k| f(at(k))).sum::<f32>();
    match kind {
        Red::Sum => sum(&|v| v),
        Red::Mean => sum(&|v| v) / n as f32,
        // NaN wins, as in onnxruntime (`f32::max` would drop it).
        Red::Max => (0..n)
            .map(&at)
            .fold(f32::NEG_INFINITY, |a, v| if v > a || v.is_nan() { v } else { a }),
        Red::Min => (0..n)
            .map(&at)
            .fold(f32::INFINITY, |a, v| if v < a || v.is_nan() { v } else { a }),
        Red::Prod => (0..n).map(&at).product(),
        Red::L1 => sum(&|v| v.abs()),
        Red::L2 => sum(&|v| v * v).sqrt(),
        Red::SumSquare => sum(&|v| v * v),
        Red::LogSumExp => {
            let m = (0..n)
                .map(&at)
                .fold(f32::NEG_INFINITY, f32::max)
                .clamp(f32::MIN, f32::MAX);
            // In f64, and ln_1p of all but one maximum's share: ln(1 + 3e-8)
            // keeps its digits. No value at the maximum: an all -inf line
            // (-inf) or an infinite maximum.
            let l = log1p_rest((0..n).map(|k| f64::from(at(k) - m)));
            if l.is_nan() {
                m + sum(&|v| (v - m).exp()).ln()
            } else {
                (f64::from(m) + l) as f32
            }
        }
    }
}

impl Reduce {
    /// Host path for f32 CPU data when the axes are one contiguous run
    /// (the input is then (outer, n, inner), reduced over n).
    fn host(&self, x: &Tensor) -> Option<Vec<f32>> {
        let (first, last) = (*self.axes.first()?, *self.axes.last()?);
        if last - first + 1 != self.axes.len() {
            return None;
        }
        let dims = x.dims();
        let outer: usize = dims[..first].iter().product();
        let n: usize = dims[first..=last].iter().product();
        let inner: usize = dims[last + 1..].iter().product();
        if n == 0 {
            return None;
        }
        with_host_f32(x, |xs| {
            let mut out = Vec::with_capacity(outer * inner);
            for o in 0..outer {
                for i in 0..inner {
                    out.push(reduce_line(self.kind, n, |k| xs[(o * n + k) * inner + i]));
                }
            }
            out
        })
    }
}

impl Kernel for Reduce {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        if x.rank() == 0 {
            // A scalar reduces over nothing: the elementwise part only.
            let one = Reduce {
                kind: self.kind,
                axes: vec![0],
                keepdims: true,
            };
            return Ok(vec![one.reduce(&x.reshape(1)?)?.reshape(())?]);
        }
        super::check_rank(x, self.axes.last().map_or(0, |a| a + 1))?;
        if let Some(v) = self.host(x) {
            return Ok(vec![host_tensor(
                v,
                &reduced_dims(x.dims(), &self.axes, self.keepdims),
            )?]);
        }
        let r = self.reduce(x)?;
        let r = if self.keepdims {
            r
        } else {
            r.reshape(reduced_dims(x.dims(), &self.axes, false))?
        };
        Ok(vec![r])
    }

    fn label(&self) -> String {
        format!("Reduce{:?}{:?}", self.kind, self.axes)
    }

    /// `Log(ReduceSum(Exp(x)))` (a LogSoftmax's function expansion) is
    /// `ReduceLogSumExp(x)`, in its stable form.
    fn absorb(&mut self, what: Absorb) -> bool {
        match what {
            Absorb::LogOfExpSum if self.kind == Red::Sum => {
                self.kind = Red::LogSumExp;
                true
            }
            _ => false,
        }
    }
}

/// Product over `axes` (candle has no product reduction): the kept axes
/// first, the reduced ones last, then a host pass per output element.
fn prod(x: &Tensor, axes: &[usize]) -> candle_core::Result<Tensor> {
    let dims = x.dims();
    let kept: Vec<usize> = (0..dims.len()).filter(|i| !axes.contains(i)).collect();
    let perm: Vec<usize> = kept.iter().chain(axes).copied().collect();
    let inner: usize = axes.iter().map(|&a| dims[a]).product();
    let outer: usize = kept.iter().map(|&a| dims[a]).product();
    let out_dims = reduced_dims(dims, axes, true);
    let xp = x.permute(perm)?.contiguous()?.flatten_all()?;
    if inner == 0 {
        return Tensor::ones(out_dims, x.dtype(), x.device());
    }
    let t = if is_float(x.dtype()) {
        let v = xp.to_dtype(DType::F64)?.to_vec1::<f64>()?;
        let p: Vec<f64> = v.chunks(inner).map(|c| c.iter().product()).collect();
        Tensor::from_vec(p, outer, x.device())?
    } else {
        let v = xp.to_dtype(DType::I64)?.to_vec1::<i64>()?;
        let p: Vec<i64> = v
            .chunks(inner)
            .map(|c| c.iter().fold(1i64, |a, &b| a.wrapping_mul(b)))
            .collect();
        Tensor::from_vec(p, outer, x.device())?
    };
    t.to_dtype(x.dtype())?.reshape(out_dims)
}

#[derive(Debug)]
struct Identity;

impl Kernel for Identity {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        Ok(vec![inputs[0].clone()])
    }

    fn label(&self) -> String {
        "Identity".into()
    }
}

/// Sorted, distinct, normalised axes.
fn norm_axes(ctx: &BuildCtx, axes: &[i64], rank: usize) -> Result<Vec<usize>> {
    let mut out = axes
        .iter()
        .map(|&a| ctx.axis(a, rank))
        .collect::<Result<Vec<usize>>>()?;
    out.sort_unstable();
    out.dedup();
    Ok(out)
}

fn build_reduce(ctx: &BuildCtx) -> Result<Built> {
    let kind = Red::of_op(ctx.op).ok_or_else(|| ctx.err("not a reduction"))?;
    let x = ctx.input(0)?;
    let shape = ctx.shape(0)?;
    let rank = shape.len();
    if matches!(kind, Red::L2 | Red::LogSumExp) && !is_float(x.dtype) {
        return Err(ctx.err(format!("expects a float input, got {:?}", x.dtype)));
    }
    // Axes: an attribute before `axes_input_since`, the optional input 1
    // from then on. Either form is honoured whatever the opset (ignoring
    // input 1 would silently reduce over every axis).
    let axes = match ctx.opt_input(1) {
        Some(_) => Some(ctx.const_ints(1, "axes")?),
        None => ctx.attrs.ints("axes")?,
    };
    let keepdims = ctx.attrs.int_or("keepdims", 1)? != 0;
    let noop = ctx.opset >= kind.axes_input_since() && ctx.attrs.int_or("noop_with_empty_axes", 0)? != 0;
    let axes = match axes {
        Some(a) if !a.is_empty() => norm_axes(ctx, &a, rank)?,
        _ if noop => {
            return Ok(match x.known {
                Known::Nothing => Built::kernel(Identity, vec![0], vec![like(x)]),
                _ => Built::Folded(vec![x.clone()]),
            })
        }
        _ => (0..rank).collect(),
    };
    let out_shape = reduced_shape(shape, &axes, keepdims);
    if let Some(f) = fold_dims(kind, x, &axes, keepdims) {
        return Ok(Built::Folded(vec![f]));
    }
    let out = Fact::new(x.dtype, out_shape);
    Ok(Built::kernel(Reduce { kind, axes, keepdims }, vec![0], vec![out]))
}

/// Sum / product of a 1-D shape value (`numel` computations).
fn fold_dims(kind: Red, x: &Fact, axes: &[usize], keepdims: bool) -> Option<Fact> {
    let values = match &x.known {
        Known::Dims(v) if x.rank() == Some(1) && axes == [0] => v,
        _ => return None,
    };
    let r = match kind {
        Red::Sum => values.iter().fold(Dim::known(0), |a, &b| a.add(b)),
        Red::Prod => values.iter().fold(Dim::known(1), |a, &b| a.mul(b)),
        _ => return None,
    };
    (r != Dim::Unknown).then(|| Fact::dims(vec![r], !keepdims))
}

#[derive(Debug)]
struct ArgReduce {
    axis: usize,
    keepdims: bool,
    min: bool,
    last: bool,
}

impl Kernel for ArgReduce {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        let n = x.dim(self.axis)?;
        if n == 0 {
            return Err(candle_core::Error::Msg(format!(
                "arg-reduction over an empty axis of shape {:?}",
                x.dims()
            )));
        }
        // candle keeps the first extreme; the last one is the first of the
        // reversed axis.
        let src = if self.last {
            x.flip(&[self.axis])?
        } else {
            x.clone()
        };
        let idx = if self.min {
            src.argmin_keepdim(self.axis)?
        } else {
            src.argmax_keepdim(self.axis)?
        };
        let mut idx = idx.to_dtype(DType::I64)?;
        if self.last {
            idx = idx.affine(-1.0, (n - 1) as f64)?;
        }
        if !self.keepdims {
            idx = idx.squeeze(self.axis)?;
        }
        Ok(vec![idx])
    }

    fn label(&self) -> String {
        format!("Arg{}({})", if self.min { "Min" } else { "Max" }, self.axis)
    }
}

fn build_arg(ctx: &BuildCtx) -> Result<Built> {
    let shape = ctx.shape(0)?;
    let axis = ctx.axis(ctx.attrs.int_or("axis", 0)?, shape.len())?;
    let keepdims = ctx.attrs.int_or("keepdims", 1)? != 0;
    let last = ctx.attrs.int_or("select_last_index", 0)? != 0;
    let out = Fact::new(DType::I64, reduced_shape(shape, &[axis], keepdims));
    let k = ArgReduce {
        axis,
        keepdims,
        min: ctx.op == "ArgMin",
        last,
    };
    Ok(Built::kernel(k, vec![0], vec![out]))
}

pub(super) fn register(r: &mut Registry) {
    for op in [
        "ReduceSum",
        "ReduceMean",
        "ReduceMax",
        "ReduceMin",
        "ReduceProd",
        "ReduceL1",
        "ReduceL2",
        "ReduceSumSquare",
        "ReduceLogSumExp",
    ] {
        r.add(op, build_reduce);
    }
    r.add("ArgMax", build_arg);
    r.add("ArgMin", build_arg);
}

#[cfg(test)]
mod tests;
