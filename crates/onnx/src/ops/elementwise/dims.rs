//! Plan-time evaluation of elementwise ops on shape values (`Known::Dims`):
//! `N * 64`, `size // 2`, `Equal(shape, -1)`, `Where(...)` over `Shape`
//! outputs. Anything whose result depends on the batch size in a way a `Dim`
//! cannot express is left to a run-time kernel (`Ok(None)`).

use candle_core::{Device, Tensor};

use super::bin::Bin;
use crate::error::Result;
use crate::fact::{Dim, Fact, Known};
use crate::ops::BuildCtx;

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

/// Which signs `d` takes over every batch size N >= 0: (negative, zero,
/// positive). `None` for an unknown dim.
fn signs(d: Dim) -> Option<[bool; 3]> {
    let (k, m) = match d {
        Dim::Affine { coeff, offset } => (coeff, offset),
        Dim::Unknown => return None,
    };
    Some(match k.signum() {
        0 => [m < 0, m == 0, m > 0],
        // m, m + k, m + 2k, ...
        1 => [m < 0, m <= 0 && (-m) % k == 0, true],
        _ => [true, m >= 0 && m % (-k) == 0, m > 0],
    })
}

/// Whether `pred(sign)` holds for every possible sign of `d` (`Some(true)`),
/// for none (`Some(false)`), or depends on N (`None`).
fn decide(d: Dim, pred: impl Fn(usize) -> bool) -> Option<bool> {
    let s = signs(d)?;
    let possible: Vec<bool> = (0..3).filter(|&i| s[i]).map(pred).collect();
    if possible.iter().all(|&p| p) {
        Some(true)
    } else if possible.iter().all(|&p| !p) {
        Some(false)
    } else {
        None
    }
}

const NEG: usize = 0;
const ZERO: usize = 1;
const POS: usize = 2;

/// One element of `a op b`, or `None` when it is not expressible.
/// Comparisons and Max/Min are decided from the sign of `a - b` over every
/// batch size (`N == -1` is false, `N + 1 > N` is true).
fn elem(ctx: &BuildCtx, op: Bin, a: Dim, b: Dim) -> Result<Option<Elem>> {
    let known = |d: Dim| (d != Dim::Unknown).then_some(Elem::Dim(d));
    let diff = a.sub(b);
    let cmp = |pred: fn(usize) -> bool| decide(diff, pred).map(Elem::Bool);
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
        Bin::Max => match (decide(diff, |s| s != NEG), decide(diff, |s| s != POS)) {
            (Some(true), _) => Some(Elem::Dim(a)),
            (_, Some(true)) => Some(Elem::Dim(b)),
            _ => None,
        },
        Bin::Min => match (decide(diff, |s| s != POS), decide(diff, |s| s != NEG)) {
            (Some(true), _) => Some(Elem::Dim(a)),
            (_, Some(true)) => Some(Elem::Dim(b)),
            _ => None,
        },
        Bin::Equal => cmp(|s| s == ZERO),
        Bin::Less => cmp(|s| s == NEG),
        Bin::Greater => cmp(|s| s == POS),
        Bin::LessOrEqual => cmp(|s| s != POS),
        Bin::GreaterOrEqual => cmp(|s| s != NEG),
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
        .map_err(|e| crate::Error::tensor("shape comparison", e))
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
            crate::ops::const_to_i64(t).map_err(|e| ctx.err(format!("condition: {e}")))?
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

#[cfg(test)]
mod tests {
    use super::super::test_util::*;
    use crate::fact::{Dim, Fact, Known};
    use crate::ops::Built;
    use candle_core::{Device, Tensor};

    const N: Dim = Dim::batch();

    fn aff(coeff: i64, offset: i64) -> Dim {
        Dim::Affine { coeff, offset }
    }

    fn scalar(v: i64) -> In {
        In::Const(Tensor::new(v, &Device::Cpu).unwrap())
    }

    fn folded(op: &str, inputs: &[In]) -> Fact {
        match build(op, 14, vec![], inputs, 1).unwrap() {
            Built::Folded(mut f) => f.remove(0),
            Built::Kernel { .. } => panic!("{op} should fold"),
        }
    }

    fn dims_of(f: &Fact) -> Vec<Dim> {
        f.as_dims().expect("a shape value")
    }

    #[test]
    fn mul_add_sub_fold_symbolically() {
        // Shape [N, 64, 7, 7] times 2, elementwise with a broadcast scalar.
        let shape = || In::Dims(vec![N, Dim::known(64), Dim::known(7), Dim::known(7)], false);
        let f = folded("Mul", &[shape(), scalar(2)]);
        assert!(matches!(f.known, Known::Dims(_)));
        assert_eq!(
            dims_of(&f),
            [aff(2, 0), Dim::known(128), Dim::known(14), Dim::known(14)]
        );
        assert_eq!(f.shape.as_deref(), Some(&[Dim::known(4)][..]));
        // N * 64 on 0-D values stays 0-D.
        let f = folded("Mul", &[In::Dims(vec![N], true), scalar(64)]);
        assert_eq!(f.rank(), Some(0));
        assert_eq!(dims_of(&f), [aff(64, 0)]);
        let f = folded(
            "Add",
            &[
                In::Dims(vec![N], false),
                In::Const(Tensor::new(&[1i64], &Device::Cpu).unwrap()),
            ],
        );
        assert_eq!(dims_of(&f), [aff(1, 1)]);
        let f = folded("Sub", &[In::Dims(vec![aff(3, 2)], true), In::Dims(vec![N], true)]);
        assert_eq!(dims_of(&f), [aff(2, 2)]);
        // Elementwise on equal lengths; all-known results become constants.
        let f = folded(
            "Sub",
            &[
                In::Dims(vec![N, Dim::known(5)], false),
                In::Dims(vec![N, Dim::known(2)], false),
            ],
        );
        assert!(matches!(f.known, Known::Const(_)));
        assert_eq!(dims_of(&f), [Dim::known(0), Dim::known(3)]);
        let f = folded("Neg", &[In::Dims(vec![N], true)]);
        assert_eq!(dims_of(&f), [aff(-1, 0)]);
        let f = folded(
            "Sum",
            &[In::Dims(vec![N], true), scalar(1), In::Dims(vec![N], true)],
        );
        assert_eq!(dims_of(&f), [aff(2, 1)]);
    }

    #[test]
    fn div_folds_exactly_or_runs() {
        let f = folded("Div", &[In::Dims(vec![aff(64, 0)], true), scalar(64)]);
        assert_eq!(dims_of(&f), [N]);
        let f = folded(
            "Div",
            &[In::Dims(vec![aff(2, 2), Dim::known(9)], false), scalar(2)],
        );
        assert_eq!(dims_of(&f), [aff(1, 1), Dim::known(4)]);
        // Known elements truncate toward zero, as the ONNX kernel does.
        let f = folded(
            "Div",
            &[
                In::Dims(vec![aff(2, 0), Dim::known(-7)], false),
                In::Dims(vec![Dim::known(2)], false),
            ],
        );
        assert_eq!(dims_of(&f), [N, Dim::known(-3)]);
        // N // 2 is not a Dim: a kernel that gets the shape value at run time.
        let inputs = [In::Dims(vec![N], true), scalar(2)];
        match build("Div", 14, vec![], &inputs, 1).unwrap() {
            Built::Kernel {
                inputs: idx, outputs, ..
            } => {
                assert_eq!(idx, vec![0, 1]);
                assert_eq!(outputs[0].rank(), Some(0));
            }
            Built::Folded(_) => panic!("N / 2 cannot fold"),
        }
        let (out, _, _) = eval_full("Div", 14, vec![], &inputs, 1, 5).unwrap();
        assert_eq!(i64s(&out[0]), [2]);
        assert!(build("Div", 14, vec![], &[In::Dims(vec![N], true), scalar(0)], 1).is_err());
    }

    #[test]
    fn symbolic_products_run_at_run_time() {
        let inputs = [In::Dims(vec![N], true), In::Dims(vec![N], true)];
        assert!(matches!(
            build("Mul", 14, vec![], &inputs, 1).unwrap(),
            Built::Kernel { .. }
        ));
        let (out, _, folded) = eval_full("Mul", 14, vec![], &inputs, 1, 3).unwrap();
        assert!(!folded);
        assert_eq!(i64s(&out[0]), [9]);
    }

    #[test]
    fn max_min_fold_when_decided() {
        let f = folded(
            "Max",
            &[
                In::Dims(vec![aff(1, 1), Dim::known(3)], false),
                In::Dims(vec![N, Dim::known(5)], false),
            ],
        );
        assert_eq!(dims_of(&f), [aff(1, 1), Dim::known(5)]);
        let f = folded(
            "Min",
            &[In::Dims(vec![aff(1, 1)], false), In::Dims(vec![N], false)],
        );
        assert_eq!(dims_of(&f), [N]);
        // max(N, 2) depends on N.
        let inputs = [In::Dims(vec![N], true), scalar(2)];
        assert!(matches!(
            build("Max", 14, vec![], &inputs, 1).unwrap(),
            Built::Kernel { .. }
        ));
        let (out, _, _) = eval_full("Max", 14, vec![], &inputs, 1, 7).unwrap();
        assert_eq!(i64s(&out[0]), [7]);
    }

    #[test]
    fn equal_and_where_fold() {
        // Equal([N, 64], [-1, 64]): N is never -1.
        let shape = || In::Dims(vec![N, Dim::known(64)], false);
        let f = folded(
            "Equal",
            &[
                shape(),
                In::Const(Tensor::new(&[-1i64, 64], &Device::Cpu).unwrap()),
            ],
        );
        assert_eq!(f.as_const().unwrap().to_vec1::<u8>().unwrap(), [0, 1]);
        let f = folded(
            "Greater",
            &[In::Dims(vec![aff(1, 1)], true), In::Dims(vec![N], true)],
        );
        assert_eq!(f.as_const().unwrap().to_vec0::<u8>().unwrap(), 1);
        // N == 4 depends on N: run time.
        let inputs = [In::Dims(vec![N], true), scalar(4)];
        assert!(matches!(
            build("Equal", 14, vec![], &inputs, 1).unwrap(),
            Built::Kernel { .. }
        ));
        let (out, _, _) = eval_full("Equal", 14, vec![], &inputs, 1, 4).unwrap();
        assert_eq!(out[0].to_vec0::<u8>().unwrap(), 1);
        // Where(cond, ones, shape) with a constant condition keeps the symbols.
        let cond = In::Const(Tensor::new(&[0u8, 1], &Device::Cpu).unwrap());
        let f = folded(
            "Where",
            &[
                cond,
                In::Const(Tensor::new(&[1i64], &Device::Cpu).unwrap()),
                shape(),
            ],
        );
        assert_eq!(dims_of(&f), [N, Dim::known(1)]);
        // A run-time condition is a kernel that gets the shape value.
        let cond = In::Rt(Tensor::new(&[1u8, 0], &Device::Cpu).unwrap());
        let inputs = [
            cond,
            In::Const(Tensor::new(&[1i64], &Device::Cpu).unwrap()),
            shape(),
        ];
        let (out, _, folded) = eval_full("Where", 14, vec![], &inputs, 1, 6).unwrap();
        assert!(!folded);
        assert_eq!(i64s(&out[0]), [1, 64]);
    }

    #[test]
    fn length_mismatch_is_an_error() {
        let r = build(
            "Add",
            14,
            vec![],
            &[In::Dims(vec![N, N], false), In::Dims(vec![N, N, N], false)],
            1,
        );
        assert!(r.is_err());
    }
}
