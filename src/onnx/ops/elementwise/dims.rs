//! Plan-time evaluation of elementwise ops on shape values (`Known::Dims`):
//! `N * 64`, `size // 2`, `Equal(shape, -1)`, `Where(...)` over `Shape`
//! outputs. Anything whose result depends on the batch size in a way a `Dim`
//! cannot express is left to a run-time kernel (`Ok(None)`).

use candle_core::{Device, Tensor};

use super::binary::Bin;
use crate::error::Result;
use crate::onnx::fact::{Dim, Fact, Known};
use crate::onnx::ops::BuildCtx;

/// A shape value: its elements and whether it is 0-D.
struct DimsVal {
    values: Vec<Dim>,
    scalar: bool,
}

fn dims_val(f: &Fact) -> Option<DimsVal> {
    let values = f.as_dims()?;
    Some(DimsVal {
        values,
        scalar: f.rank() == Some(0),
    })
}

/// The inputs as shape values, when all are and at least one is symbolic
/// (all-constant inputs are left to the planner's generic folding).
fn dims_inputs(facts: &[&Fact]) -> Option<Vec<DimsVal>> {
    if !facts.iter().any(|f| matches!(f.known, Known::Dims(_))) {
        return None;
    }
    facts.iter().map(|f| dims_val(f)).collect()
}

/// Broadcast lengths of 0-D/1-D values (`Err` on a mismatch).
fn broadcast_len(ctx: &BuildCtx, vals: &[&DimsVal]) -> Result<(usize, bool)> {
    let mut len = 1;
    for v in vals {
        let n = v.values.len();
        if n != 1 && len != 1 && n != len {
            return Err(ctx.err(format!(
                "shape values of lengths {len} and {n} cannot be broadcast"
            )));
        }
        if n != 1 {
            len = n;
        }
    }
    Ok((len, vals.iter().all(|v| v.scalar)))
}

fn at(v: &DimsVal, i: usize) -> Dim {
    if v.values.len() == 1 {
        v.values[0]
    } else {
        v.values[i]
    }
}

enum Elem {
    Dim(Dim),
    Bool(bool),
}

/// ONNX integer division truncates toward zero.
fn trunc_div(ctx: &BuildCtx, a: i64, b: i64) -> Result<i64> {
    a.checked_div(b).ok_or_else(|| {
        ctx.err(format!(
            "integer division {a} / {b} (division by zero or overflow) in shape arithmetic"
        ))
    })
}

/// One element of `a op b`, or `None` when it is not expressible.
fn elem(ctx: &BuildCtx, op: Bin, a: Dim, b: Dim) -> Result<Option<Elem>> {
    let known = |d: Dim| (d != Dim::Unknown).then_some(Elem::Dim(d));
    // The difference decides comparisons and Max/Min whenever it does not
    // depend on N (equal coefficients).
    let diff = a.sub(b).as_known();
    Ok(match op {
        Bin::Add => known(a.add(b)),
        Bin::Sub => known(a.sub(b)),
        Bin::Mul => known(a.mul(b)),
        Bin::Div => match (a.as_known(), b.as_known()) {
            (Some(x), Some(y)) => Some(Elem::Dim(Dim::known(trunc_div(ctx, x, y)?))),
            (_, Some(0)) => return Err(ctx.err("division by zero in shape arithmetic")),
            // Exact divisions only, where floor and truncation agree.
            _ => known(a.div(b)),
        },
        Bin::Max => diff.map(|d| Elem::Dim(if d >= 0 { a } else { b })),
        Bin::Min => diff.map(|d| Elem::Dim(if d <= 0 { a } else { b })),
        Bin::Equal => diff.map(|d| Elem::Bool(d == 0)),
        Bin::Less => diff.map(|d| Elem::Bool(d < 0)),
        Bin::Greater => diff.map(|d| Elem::Bool(d > 0)),
        Bin::LessOrEqual => diff.map(|d| Elem::Bool(d <= 0)),
        Bin::GreaterOrEqual => diff.map(|d| Elem::Bool(d >= 0)),
        _ => None,
    })
}

fn bool_fact(values: Vec<bool>, scalar: bool) -> Result<Fact> {
    let v: Vec<u8> = values.into_iter().map(u8::from).collect();
    let t = match (scalar, v.first()) {
        (true, Some(&b)) => Tensor::new(b, &Device::Cpu),
        _ => Tensor::new(v.as_slice(), &Device::Cpu),
    };
    t.map(Fact::constant)
        .map_err(|e| crate::error::Error::tensor("shape comparison", e))
}

enum Folded {
    Dims(DimsVal),
    Bools(Vec<bool>, bool),
}

/// `a op b` elementwise, or `None` when some element is not expressible.
fn apply(ctx: &BuildCtx, op: Bin, a: &DimsVal, b: &DimsVal) -> Result<Option<Folded>> {
    let (len, scalar) = broadcast_len(ctx, &[a, b])?;
    let mut dims = Vec::with_capacity(len);
    let mut bools = Vec::with_capacity(len);
    for i in 0..len {
        match elem(ctx, op, at(a, i), at(b, i))? {
            Some(Elem::Dim(d)) => dims.push(d),
            Some(Elem::Bool(b)) => bools.push(b),
            None => return Ok(None),
        }
    }
    Ok(Some(if op.is_comparison() {
        Folded::Bools(bools, scalar)
    } else {
        Folded::Dims(DimsVal { values: dims, scalar })
    }))
}

fn to_fact(f: Folded) -> Result<Fact> {
    match f {
        Folded::Dims(d) => Ok(Fact::dims(d.values, d.scalar)),
        Folded::Bools(b, scalar) => bool_fact(b, scalar),
    }
}

/// `a op b` on shape values, when both are and the result is expressible.
pub(super) fn fold_binary(ctx: &BuildCtx, op: Bin, a: &Fact, b: &Fact) -> Result<Option<Fact>> {
    let vals = match dims_inputs(&[a, b]) {
        Some(v) => v,
        None => return Ok(None),
    };
    apply(ctx, op, &vals[0], &vals[1])?.map(to_fact).transpose()
}

/// Variadic Sum / Max / Min folded pairwise.
pub(super) fn fold_variadic(ctx: &BuildCtx, op: Bin, facts: &[&Fact]) -> Result<Option<Fact>> {
    let mut vals = match dims_inputs(facts) {
        Some(v) => v.into_iter(),
        None => return Ok(None),
    };
    let mut acc = match vals.next() {
        Some(v) => v,
        None => return Ok(None),
    };
    for v in vals {
        acc = match apply(ctx, op, &acc, &v)? {
            Some(Folded::Dims(d)) => d,
            _ => return Ok(None),
        };
    }
    to_fact(Folded::Dims(acc)).map(Some)
}

/// `Neg` of a shape value.
pub(super) fn fold_neg(x: &Fact) -> Option<Fact> {
    let v = dims_inputs(&[x])?.pop()?;
    let values: Vec<Dim> = v.values.iter().map(|d| d.neg()).collect();
    values
        .iter()
        .all(|d| *d != Dim::Unknown)
        .then(|| Fact::dims(values, v.scalar))
}

/// `Where(cond, x, y)` with a constant condition and shape-value branches.
pub(super) fn fold_where(ctx: &BuildCtx, cond: &Fact, x: &Fact, y: &Fact) -> Result<Option<Fact>> {
    let c = match cond.as_const() {
        Some(t) if t.rank() <= 1 => {
            crate::onnx::ops::const_to_i64(t).map_err(|e| ctx.err(format!("condition: {e}")))?
        }
        _ => return Ok(None),
    };
    let mut branches = match dims_inputs(&[x, y]) {
        Some(v) => v.into_iter(),
        None => return Ok(None),
    };
    let cv = DimsVal {
        values: c.iter().map(|&v| Dim::known(v)).collect(),
        scalar: cond.rank() == Some(0),
    };
    let (xv, yv) = match (branches.next(), branches.next()) {
        (Some(x), Some(y)) => (x, y),
        _ => return Ok(None),
    };
    let all = [&cv, &xv, &yv];
    let (len, scalar) = broadcast_len(ctx, &all)?;
    let mut out = Vec::with_capacity(len);
    for i in 0..len {
        let pick = if at(&cv, i) != Dim::known(0) {
            at(&xv, i)
        } else {
            at(&yv, i)
        };
        if pick == Dim::Unknown {
            return Ok(None);
        }
        out.push(pick);
    }
    Ok(Some(Fact::dims(out, scalar)))
}
