//! Broadcasting binary and variadic ops, comparisons, logic, `Where`, `PRelu`.

use candle_core::{DType, Tensor};

use super::bin::Bin;
use super::{broadcast_dims, broadcast_fact, dims, is_float, same_dtype, with_host_f32};
use crate::error::Result;
use crate::fact::{Fact, Known};
use crate::ops::{BuildCtx, Built, Kernel, Registry, RunCtx};

impl Bin {
    /// `a op b` with numpy broadcasting.
    fn apply(self, a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
        if a.dtype() == DType::U8 && self.is_arith() {
            // uint8 arithmetic wraps: compute in i64, cast back (modular).
            let r = self.apply(&a.to_dtype(DType::I64)?, &b.to_dtype(DType::I64)?)?;
            return r.to_dtype(DType::U8);
        }
        if let Some(t) = self.host_f32(a, b) {
            return t;
        }
        match self {
            Bin::Add => a.broadcast_add(b),
            Bin::Sub => a.broadcast_sub(b),
            Bin::Mul => a.broadcast_mul(b),
            Bin::Div if is_float(a.dtype()) => a.broadcast_div(b),
            Bin::Div => int_div(a, b),
            Bin::Pow => pow(a, b),
            Bin::Max => a.broadcast_maximum(b),
            Bin::Min => a.broadcast_minimum(b),
            Bin::Equal => a.broadcast_eq(b),
            Bin::Less => a.broadcast_lt(b),
            Bin::Greater => a.broadcast_gt(b),
            Bin::LessOrEqual => a.broadcast_le(b),
            Bin::GreaterOrEqual => a.broadcast_ge(b),
            // Bools are 0/1 bytes.
            Bin::And => a.broadcast_minimum(b),
            Bin::Or => a.broadcast_maximum(b),
            Bin::Xor => a.broadcast_ne(b),
            // max(x, 0) + slope * min(x, 0); the slope broadcasts to x.
            Bin::PRelu => a.relu()?.broadcast_add(&a.minimum(0f64)?.broadcast_mul(b)?),
            Bin::Mod | Bin::Fmod => modulo(a, b, self == Bin::Fmod),
        }
    }
}

impl Bin {
    /// Host fast path for contiguous f32 CPU operands whose broadcast is
    /// a repetition of one operand's whole block: same shape, a scalar
    /// (`x / 255`), or a trailing block (`[N, A] - [A]`). candle's CPU
    /// binary ops hand even tiny tensors to a spinning thread pool, which
    /// costs more than the arithmetic on RL-sized tensors.
    fn host_f32(self, a: &Tensor, b: &Tensor) -> Option<candle_core::Result<Tensor>> {
        if !matches!(
            self,
            Bin::Add | Bin::Sub | Bin::Mul | Bin::Div | Bin::Max | Bin::Min
        ) {
            return None;
        }
        if a.dtype() != DType::F32 || b.dtype() != DType::F32 || !a.device().is_cpu() {
            return None;
        }
        let shape = broadcast_dims(a.dims(), b.dims()).ok()?;
        let n: usize = shape.iter().product();
        let (na, nb) = (a.elem_count(), b.elem_count());
        let trailing = |t: &Tensor| {
            let d = t.dims();
            let skip = d.iter().take_while(|&&x| x == 1).count();
            let d = &d[skip..];
            d.len() <= shape.len() && shape[shape.len() - d.len()..] == *d
        };
        // One operand is the full result, the other a repeated block.
        let ok = (na == n && (nb == n || nb == 1 || trailing(b))) || (nb == n && (na == 1 || trailing(a)));
        if !ok || n == 0 {
            return None;
        }
        let out = legible_core::engine::host::with_f32(a, |xa| {
            legible_core::engine::host::with_f32(b, |xb| match self {
                Bin::Add => map2(xa, xb, n, |x, y| x + y),
                Bin::Sub => map2(xa, xb, n, |x, y| x - y),
                Bin::Mul => map2(xa, xb, n, |x, y| x * y),
                Bin::Div => map2(xa, xb, n, |x, y| x / y),
                Bin::Max => map2(xa, xb, n, |x, y| {
                    if x.is_nan() || y.is_nan() {
                        f32::NAN
                    } else {
                        x.max(y)
                    }
                }),
                _ => map2(xa, xb, n, |x, y| {
                    if x.is_nan() || y.is_nan() {
                        f32::NAN
                    } else {
                        x.min(y)
                    }
                }),
            })
        })??;
        Some(Tensor::from_vec(out, shape, a.device()))
    }
}

/// `f` over two operands, one of `n` elements and the other a block that
/// repeats to fill it. Generic so that `f` inlines and the loops vectorise.
#[inline(always)]
fn map2(xa: &[f32], xb: &[f32], n: usize, f: impl Fn(f32, f32) -> f32) -> Vec<f32> {
    let mut out = Vec::with_capacity(n);
    if xa.len() == n {
        if xb.len() == 1 {
            let y = xb[0];
            out.extend(xa.iter().map(|&x| f(x, y)));
        } else {
            for block in xa.chunks_exact(xb.len()) {
                out.extend(block.iter().zip(xb).map(|(&x, &y)| f(x, y)));
            }
        }
    } else if xa.len() == 1 {
        let x = xa[0];
        out.extend(xb.iter().map(|&y| f(x, y)));
    } else {
        for block in xb.chunks_exact(xa.len()) {
            out.extend(xa.iter().zip(block).map(|(&x, &y)| f(x, y)));
        }
    }
    out
}

/// Both operands broadcast to their common shape, as host i64 values.
fn host_i64_pair(a: &Tensor, b: &Tensor) -> candle_core::Result<(Vec<usize>, Vec<i64>, Vec<i64>)> {
    let shape = broadcast_dims(a.dims(), b.dims())?;
    let host = |t: &Tensor| -> candle_core::Result<Vec<i64>> {
        t.to_dtype(DType::I64)?
            .broadcast_as(shape.as_slice())?
            .flatten_all()?
            .to_vec1::<i64>()
    };
    Ok((shape.clone(), host(a)?, host(b)?))
}

/// ONNX integer division: truncates toward zero; division by zero is an
/// error (not a panic). Integer tensors are shape-sized, so host is fine.
fn int_div(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let (shape, x, y) = host_i64_pair(a, b)?;
    let q = x
        .iter()
        .zip(&y)
        .map(|(&p, &q)| {
            p.checked_div(q).ok_or_else(|| {
                candle_core::Error::Msg(format!("integer division {p} / {q} (by zero or overflowing)"))
            })
        })
        .collect::<candle_core::Result<Vec<i64>>>()?;
    Tensor::from_vec(q, shape.as_slice(), a.device())?.to_dtype(a.dtype())
}

/// ONNX `Mod`: the remainder with the divisor's sign (`fmod = 0`, numpy's
/// `mod`) or the dividend's (`fmod = 1`, C's `fmod`).
/// Computed on the host in i64 or f64 (shape-sized tensors in practice);
/// an integer division by zero is an error.
fn modulo(a: &Tensor, b: &Tensor, fmod: bool) -> candle_core::Result<Tensor> {
    if is_float(a.dtype()) {
        let shape = broadcast_dims(a.dims(), b.dims())?;
        let host = |t: &Tensor| -> candle_core::Result<Vec<f64>> {
            t.to_dtype(DType::F64)?
                .broadcast_as(shape.as_slice())?
                .flatten_all()?
                .to_vec1::<f64>()
        };
        // fmod = 0 on floats is numpy's `mod` (the divisor's sign): the C
        // remainder moved by one divisor where the signs differ, so that
        // `-5 mod inf` is `inf` and `x mod 0` NaN, as numpy has them.
        let r: Vec<f64> = host(a)?
            .iter()
            .zip(host(b)?)
            .map(|(&x, y)| {
                let r = x % y;
                if !fmod && r != 0.0 && (r < 0.0) != (y < 0.0) {
                    r + y
                } else {
                    r
                }
            })
            .collect();
        return Tensor::from_vec(r, shape.as_slice(), a.device())?.to_dtype(a.dtype());
    }
    let (shape, x, y) = host_i64_pair(a, b)?;
    let r = x
        .iter()
        .zip(&y)
        .map(|(&p, &q)| {
            let r = p.checked_rem(q).ok_or_else(|| {
                candle_core::Error::Msg(format!("integer Mod {p} % {q} (by zero or overflowing)"))
            })?;
            Ok(if !fmod && r != 0 && (r < 0) != (q < 0) {
                r + q
            } else {
                r
            })
        })
        .collect::<candle_core::Result<Vec<i64>>>()?;
    Tensor::from_vec(r, shape.as_slice(), a.device())?.to_dtype(a.dtype())
}

fn int_pow(b: i64, e: i64) -> candle_core::Result<i64> {
    Ok(match (b, e) {
        (_, 0) => 1,
        (0, e) if e < 0 => {
            return Err(candle_core::Error::Msg(
                "integer 0 raised to a negative power".into(),
            ))
        }
        (1, _) => 1,
        (-1, e) => {
            if e % 2 == 0 {
                1
            } else {
                -1
            }
        }
        (_, e) if e < 0 => 0,
        (b, e) => b.wrapping_pow(e.min(u32::MAX as i64) as u32),
    })
}

/// `Pow`: the result has the base's type; the exponent may differ.
fn pow(x: &Tensor, y: &Tensor) -> candle_core::Result<Tensor> {
    if !is_float(x.dtype()) {
        if is_float(y.dtype()) {
            let r = pow(&x.to_dtype(DType::F64)?, y)?;
            return r.to_dtype(x.dtype());
        }
        let (shape, b, e) = host_i64_pair(x, y)?;
        let v = b
            .iter()
            .zip(&e)
            .map(|(&b, &e)| int_pow(b, e))
            .collect::<candle_core::Result<Vec<i64>>>()?;
        return Tensor::from_vec(v, shape.as_slice(), x.device())?.to_dtype(x.dtype());
    }
    let y = y.to_dtype(x.dtype())?;
    let shape = broadcast_dims(x.dims(), y.dims())?;
    let x = x.broadcast_as(shape.as_slice())?;
    let y = y.broadcast_as(shape.as_slice())?;
    if x.device().is_cpu() && x.dtype() == DType::F32 {
        let (xc, yc) = (x.contiguous()?, y.contiguous()?);
        let r = with_host_f32(&xc, |xs| {
            with_host_f32(&yc, |ys| {
                xs.iter().zip(ys).map(|(a, b)| a.powf(*b)).collect::<Vec<f32>>()
            })
        });
        if let Some(Some(v)) = r {
            return Tensor::from_vec(v, shape.as_slice(), x.device());
        }
    }
    pow_candle(&x, &y)
}

/// Real `x^y` from candle ops (candle's own `pow` is `exp(y ln x)`, NaN for
/// every negative base): |x|^y, negated for odd integer y, NaN for a
/// negative base with a non-integer exponent, and x^0 = 1.
fn pow_candle(x: &Tensor, y: &Tensor) -> candle_core::Result<Tensor> {
    let mag = y.mul(&x.abs()?.log()?)?.exp()?;
    let mag = y.eq(0f64)?.where_cond(&x.ones_like()?, &mag)?;
    let neg = x.lt(0f64)?;
    let y_floor = y.floor()?;
    let is_int = y.eq(&y_floor)?;
    let odd = y.sub(&((y * 0.5)?.floor()? * 2.0)?)?.eq(1f64)?;
    let r = neg.mul(&odd)?.where_cond(&mag.neg()?, &mag)?;
    let nan = Tensor::full(f32::NAN, x.shape(), x.device())?.to_dtype(x.dtype())?;
    neg.mul(&is_int.eq(0f64)?)?.where_cond(&nan, &r)
}

/// Binary and variadic ops: folds `op` over the inputs left to right.
#[derive(Debug)]
struct Nary {
    op: Bin,
    /// `Mean`: divide the sum by the input count.
    mean: bool,
}

impl Kernel for Nary {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let mut acc = inputs
            .first()
            .cloned()
            .ok_or_else(|| candle_core::Error::Msg("no inputs".into()))?;
        for t in &inputs[1..] {
            acc = self.op.apply(&acc, t)?;
        }
        if self.mean && inputs.len() > 1 {
            acc = (acc / inputs.len() as f64)?;
        }
        Ok(vec![acc])
    }

    fn label(&self) -> String {
        if self.mean {
            "Mean".into()
        } else {
            format!("{:?}", self.op)
        }
    }
}

/// `Pow` with a constant scalar exponent.
#[derive(Debug)]
struct PowScalar(f64);

impl Kernel for PowScalar {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        let e = self.0;
        let y = if e == 1.0 {
            x.clone()
        } else if e == 2.0 {
            x.sqr()?
        } else if e == 3.0 {
            x.sqr()?.mul(x)?
        } else if e == 0.5 {
            x.sqrt()?
        } else if e == -1.0 {
            x.recip()?
        } else if e == 0.0 {
            x.ones_like()?
        } else {
            x.powf(e)?
        };
        Ok(vec![y])
    }

    fn label(&self) -> String {
        format!("Pow({})", self.0)
    }
}

#[derive(Debug)]
struct WhereKernel;

impl Kernel for WhereKernel {
    fn run(&self, inputs: &[Tensor], _ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let (c, x, y) = (&inputs[0], &inputs[1], &inputs[2]);
        let shape = broadcast_dims(&broadcast_dims(c.dims(), x.dims())?, y.dims())?;
        let s = shape.as_slice();
        let c = if c.dtype() == DType::U8 {
            c.clone()
        } else {
            c.ne(0f64)?
        };
        Ok(vec![c
            .broadcast_as(s)?
            .where_cond(&x.broadcast_as(s)?, &y.broadcast_as(s)?)?])
    }

    fn label(&self) -> String {
        "Where".into()
    }
}

/// The value of a constant single-element exponent.
fn scalar_exponent(f: &Fact) -> Option<f64> {
    let t = f.as_const()?;
    if t.elem_count() != 1 {
        return None;
    }
    t.to_dtype(DType::F64)
        .ok()?
        .flatten_all()
        .ok()?
        .to_vec1::<f64>()
        .ok()?
        .first()
        .copied()
}

fn build_binary(ctx: &BuildCtx) -> Result<Built> {
    let mut op = Bin::of_op(ctx.op).ok_or_else(|| ctx.err("not a binary op"))?;
    if ctx.n_inputs() != 2 {
        return Err(ctx.err(format!("expects 2 inputs, got {}", ctx.n_inputs())));
    }
    if op == Bin::Mod {
        match ctx.attrs.int_or("fmod", 0)? {
            0 => {}
            1 => op = Bin::Fmod,
            f => return Err(ctx.err(format!("fmod must be 0 or 1, got {f}"))),
        }
    }
    let (a, b) = (ctx.input(0)?, ctx.input(1)?);
    let dt = if op == Bin::Pow {
        if a.dtype == DType::U8 && b.dtype == DType::U8 {
            return Err(ctx.err("Pow on bool tensors is not defined"));
        }
        a.dtype
    } else {
        same_dtype(ctx, &[0, 1])?
    };
    if op.is_logic() && dt != DType::U8 {
        return Err(ctx.err(format!("expects bool inputs, got {dt:?}")));
    }
    if op == Bin::PRelu && dt == DType::U8 {
        return Err(ctx.err("PRelu on bool tensors is not defined"));
    }
    if let Some(f) = dims::fold_binary(ctx, op, a, b)? {
        return Ok(Built::Folded(vec![f]));
    }
    let out_dt = if op.is_comparison() { DType::U8 } else { dt };
    let out = broadcast_fact(ctx, &[0, 1], out_dt)?;
    if op == Bin::PRelu {
        if let (Some(x), Some(o)) = (a.rank(), out.rank()) {
            if o != x {
                return Err(ctx.err(format!(
                    "slope {} does not broadcast to the input {}",
                    b.shape_string(),
                    a.shape_string()
                )));
            }
        }
    }
    if op == Bin::Pow && is_float(a.dtype) {
        let fits = matches!((a.rank(), b.rank()), (Some(x), Some(e)) if e <= x);
        if let (true, Some(e)) = (fits, scalar_exponent(b)) {
            return Ok(Built::kernel(PowScalar(e), vec![0], vec![out]));
        }
    }
    Ok(Built::kernel(Nary { op, mean: false }, vec![0, 1], vec![out]))
}

fn build_variadic(ctx: &BuildCtx) -> Result<Built> {
    let (op, mean) = match ctx.op {
        "Sum" => (Bin::Add, false),
        "Mean" => (Bin::Add, true),
        "Max" => (Bin::Max, false),
        "Min" => (Bin::Min, false),
        _ => return Err(ctx.err("not a variadic op")),
    };
    let n = ctx.n_inputs();
    if n == 0 {
        return Err(ctx.err("expects at least one input"));
    }
    let idx: Vec<usize> = (0..n).collect();
    let facts = idx
        .iter()
        .map(|&i| ctx.input(i))
        .collect::<Result<Vec<&Fact>>>()?;
    let dt = same_dtype(ctx, &idx)?;
    if mean && !is_float(dt) {
        return Err(ctx.err(format!("expects float inputs, got {dt:?}")));
    }
    if dt == DType::U8 && op == Bin::Add {
        return Err(ctx.err("Sum on bool tensors is not defined"));
    }
    if !mean {
        if let Some(f) = dims::fold_variadic(ctx, op, &facts)? {
            return Ok(Built::Folded(vec![f]));
        }
    }
    let out = broadcast_fact(ctx, &idx, dt)?;
    Ok(Built::kernel(Nary { op, mean }, idx, vec![out]))
}

fn build_where(ctx: &BuildCtx) -> Result<Built> {
    if ctx.n_inputs() != 3 {
        return Err(ctx.err(format!(
            "expects 3 inputs (condition, X, Y), got {}",
            ctx.n_inputs()
        )));
    }
    let (c, x, y) = (ctx.input(0)?, ctx.input(1)?, ctx.input(2)?);
    if c.dtype != DType::U8 {
        return Err(ctx.err(format!("condition must be bool, got {:?}", c.dtype)));
    }
    let dt = same_dtype(ctx, &[1, 2])?;
    if let Some(f) = dims::fold_where(ctx, c, x, y)? {
        return Ok(Built::Folded(vec![f]));
    }
    let out = broadcast_fact(ctx, &[0, 1, 2], dt)?;
    Ok(Built::kernel(
        WhereKernel,
        vec![0, 1, 2],
        vec![Fact {
            known: Known::Nothing,
            ..out
        }],
    ))
}

pub(super) fn register(r: &mut Registry) {
    for op in [
        "Add",
        "Sub",
        "Mul",
        "Div",
        "Pow",
        "Equal",
        "Less",
        "Greater",
        "LessOrEqual",
        "GreaterOrEqual",
        "And",
        "Or",
        "Xor",
        "PRelu",
        "Mod",
    ] {
        r.add(op, build_binary);
    }
    for op in ["Sum", "Mean", "Max", "Min"] {
        r.add(op, build_variadic);
    }
    r.add("Where", build_where);
}

#[cfg(test)]
mod tests;
