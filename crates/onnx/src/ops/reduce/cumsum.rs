//! `CumSum`: running sums along an axis (`exclusive` starts at 0,
//! `reverse` runs from the end). Computed on the host in f64 for floats
//! and i64 (wrapping) for integers, returned in the input's dtype.

use candle_core::{DType, Tensor};

use super::like;
use crate::error::Result;
use crate::ops::elementwise::is_float;
use crate::ops::shape::{is_int, Operands, Src};
use crate::ops::{normalize_axis, BuildCtx, Built, Kernel, Registry, RunCtx};

#[derive(Debug)]
struct CumSum {
    /// A constant, or a run-time input resolved per call.
    axis: Src,
    exclusive: bool,
    reverse: bool,
}

impl CumSum {
    /// One pass per (outer, inner) line of `(outer, n, inner)` values.
    fn lines<T: Copy + Default>(
        &self,
        v: &mut [T],
        (outer, n, inner): (usize, usize, usize),
        add: impl Fn(T, T) -> T,
    ) {
        for o in 0..outer {
            for i in 0..inner {
                let mut acc = T::default();
                for step in 0..n {
                    let k = if self.reverse { n - 1 - step } else { step };
                    let at = (o * n + k) * inner + i;
                    let x = v[at];
                    if self.exclusive {
                        v[at] = acc;
                        acc = add(acc, x);
                    } else {
                        acc = add(acc, x);
                        v[at] = acc;
                    }
                }
            }
        }
    }
}

impl Kernel for CumSum {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        let dims = x.dims();
        let axis = match self.axis.ints(inputs, rc)?.as_slice() {
            &[a] => normalize_axis(a, dims.len()).ok_or_else(|| {
                candle_core::Error::Msg(format!("axis {a} is out of range for shape {dims:?}"))
            })?,
            other => candle_core::bail!("axis must be one integer, got {other:?}"),
        };
        let split = (
            dims[..axis].iter().product(),
            dims[axis],
            dims[axis + 1..].iter().product(),
        );
        let flat = x.flatten_all()?;
        let out = if is_float(x.dtype()) {
            let mut v = flat.to_dtype(DType::F64)?.to_vec1::<f64>()?;
            self.lines(&mut v, split, |a, b| a + b);
            Tensor::from_vec(v, dims, x.device())?
        } else {
            let mut v = flat.to_dtype(DType::I64)?.to_vec1::<i64>()?;
            self.lines(&mut v, split, i64::wrapping_add);
            Tensor::from_vec(v, dims, x.device())?
        };
        Ok(vec![out.to_dtype(x.dtype())?])
    }

    fn label(&self) -> String {
        match &self.axis {
            Src::Const(_) => "CumSum".to_string(),
            Src::Input(_) => "CumSum(axis at run time)".to_string(),
        }
    }
}

fn build(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    if x.dtype == DType::U8 {
        return Err(ctx.err("CumSum on bool or uint8 tensors is not supported"));
    }
    if !is_float(x.dtype) && !is_int(x.dtype) {
        return Err(ctx.err(format!("expects a numeric input, got {:?}", x.dtype)));
    }
    let axis_fact = ctx.input(1)?;
    if !is_int(axis_fact.dtype) {
        return Err(ctx.err(format!("axis must be an integer, got {:?}", axis_fact.dtype)));
    }
    let mut ops = Operands::default();
    ops.runtime_input(0);
    let axis = ops.take(ctx, 1)?;
    if let (Src::Const(t), Some(rank)) = (&axis, x.rank()) {
        let v = crate::ops::const_to_i64(t).map_err(|e| ctx.err(format!("reading axis: {e}")))?;
        match v.as_slice() {
            &[a] => {
                ctx.axis(a, rank)?;
            }
            other => return Err(ctx.err(format!("axis must be one integer, got {other:?}"))),
        }
    }
    let flag = |name: &str| -> Result<bool> {
        match ctx.attrs.int_or(name, 0)? {
            0 => Ok(false),
            1 => Ok(true),
            v => Err(ctx.err(format!("{name} must be 0 or 1, got {v}"))),
        }
    };
    let kernel = CumSum {
        axis,
        exclusive: flag("exclusive")?,
        reverse: flag("reverse")?,
    };
    Ok(Built::kernel(kernel, ops.runtime, vec![like(x)]))
}

pub(super) fn register(r: &mut Registry) {
    r.add("CumSum", build);
}

#[cfg(test)]
mod tests {
    use crate::ops::elementwise::test_util::*;

    #[test]
    fn running_sums_every_way() {
        let x = || In::Rt(tn(&[1., 2., 3., 4., 5., 6.], &[2, 3]));
        let ax = |a: i64| In::Const(ti(&[a], &[]));
        assert_eq!(
            f32s(&eval("CumSum", 14, vec![], &[x(), ax(1)])),
            [1., 3., 6., 4., 9., 15.]
        );
        assert_eq!(
            f32s(&eval("CumSum", 14, vec![], &[x(), ax(0)])),
            [1., 2., 3., 5., 7., 9.]
        );
        assert_eq!(
            f32s(&eval("CumSum", 14, vec![attr_i("exclusive", 1)], &[x(), ax(-1)])),
            [0., 1., 3., 0., 4., 9.]
        );
        assert_eq!(
            f32s(&eval("CumSum", 14, vec![attr_i("reverse", 1)], &[x(), ax(1)])),
            [6., 5., 3., 15., 11., 6.]
        );
        let i = In::Rt(ti(&[1, 2, 3], &[3]));
        assert_eq!(i64s(&eval("CumSum", 14, vec![], &[i, ax(0)])), [1, 3, 6]);
        // The axis as a run-time input.
        let axis = In::Rt(ti(&[1], &[]));
        assert_eq!(
            f32s(&eval("CumSum", 14, vec![], &[x(), axis])),
            [1., 3., 6., 4., 9., 15.]
        );
    }
}
