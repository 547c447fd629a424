//! Element-wise data movement: `Trilu` (a triangle of the last two axes
//! kept, the rest zeroed) and `GatherElements` (one element per index along
//! an axis: `take_along_axis`). Any dtype; indices checked at run time.

use candle_core::{DType, Tensor};

use super::{Operands, Src};
use crate::error::Result;
use crate::fact::{Fact, Known};
use crate::ops::{BuildCtx, Built, Kernel, Registry, RunCtx};

#[derive(Debug)]
struct Trilu {
    upper: bool,
    /// The diagonal offset: a captured constant or a run-time input.
    k: Option<Src>,
}

impl Kernel for Trilu {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        let dims = x.dims();
        if dims.len() < 2 {
            candle_core::bail!("Trilu needs an input of rank >= 2, got shape {dims:?}");
        }
        let k = match &self.k {
            None => 0,
            Some(src) => match src.ints(inputs, rc)?.as_slice() {
                [k] => *k,
                other => candle_core::bail!("k must be one integer, got {other:?}"),
            },
        };
        let (n, m) = (dims[dims.len() - 2], dims[dims.len() - 1]);
        let mask: Vec<u8> = (0..n as i64)
            .flat_map(|i| {
                (0..m as i64).map(move |j| u8::from(if self.upper { j - i >= k } else { j - i <= k }))
            })
            .collect();
        let mask = Tensor::from_vec(mask, (n, m), x.device())?.broadcast_as(dims)?;
        Ok(vec![mask.where_cond(x, &x.zeros_like()?)?])
    }

    fn label(&self) -> String {
        format!("Trilu({})", if self.upper { "upper" } else { "lower" })
    }
}

fn build_trilu(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    if let Some(r) = x.rank().filter(|&r| r < 2) {
        return Err(ctx.err(format!("expects an input of rank >= 2, got rank {r}")));
    }
    let upper = match ctx.attrs.int_or("upper", 1)? {
        0 => false,
        1 => true,
        u => return Err(ctx.err(format!("upper must be 0 or 1, got {u}"))),
    };
    let mut ops = Operands::default();
    ops.runtime_input(0);
    let k = match ctx.opt_input(1) {
        Some(f) if !super::is_int(f.dtype) => {
            return Err(ctx.err(format!("k must be an integer, got {:?}", f.dtype)));
        }
        Some(_) => Some(ops.take(ctx, 1)?),
        None => None,
    };
    let out = Fact {
        known: Known::Nothing,
        ..x.clone()
    };
    Ok(Built::kernel(Trilu { upper, k }, ops.runtime, vec![out]))
}

#[derive(Debug)]
struct GatherElements {
    axis: usize,
}

impl Kernel for GatherElements {
    fn run(&self, inputs: &[Tensor], _rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let (x, idx) = (&inputs[0], &inputs[1]);
        let (xd, id) = (x.dims(), idx.dims());
        if xd.len() != id.len() {
            candle_core::bail!(
                "indices have rank {}, data rank {}: they must be equal",
                id.len(),
                xd.len()
            );
        }
        let size = xd[self.axis] as i64;
        let mut x = x.clone();
        for (d, (&have, &want)) in xd.iter().zip(id).enumerate() {
            if d != self.axis && want > have {
                candle_core::bail!("indices shape {id:?} exceeds data shape {xd:?} on axis {d}");
            }
            if d != self.axis && want < have {
                x = x.narrow(d, 0, want)?;
            }
        }
        let wrapped = idx
            .flatten_all()?
            .to_dtype(DType::I64)?
            .to_vec1::<i64>()?
            .into_iter()
            .map(|i| {
                let j = if i < 0 { i + size } else { i };
                if (0..size).contains(&j) {
                    Ok(j as u32)
                } else {
                    candle_core::bail!("index {i} is out of range for axis {} of size {size}", self.axis)
                }
            })
            .collect::<candle_core::Result<Vec<u32>>>()?;
        let idx = Tensor::from_vec(wrapped, id, x.device())?;
        Ok(vec![x.contiguous()?.gather(&idx, self.axis)?])
    }

    fn label(&self) -> String {
        format!("GatherElements({})", self.axis)
    }
}

fn build_gather_elements(ctx: &BuildCtx) -> Result<Built> {
    let (x, idx) = (ctx.input(0)?, ctx.input(1)?);
    if !super::is_int(idx.dtype) {
        return Err(ctx.err(format!("indices must be integers, got {:?}", idx.dtype)));
    }
    let rank = x.rank().ok_or_else(|| ctx.err("the data's rank must be known"))?;
    if rank == 0 {
        return Err(ctx.err("data must have rank >= 1, got a scalar"));
    }
    if let Some(r) = idx.rank().filter(|&r| r != rank) {
        return Err(ctx.err(format!(
            "indices have rank {r}, data rank {rank}: they must be equal"
        )));
    }
    let axis = ctx.axis(ctx.attrs.int_or("axis", 0)?, rank)?;
    let out = match &idx.shape {
        Some(s) => Fact::new(x.dtype, s.clone()),
        None => Fact::unknown_shape(x.dtype),
    };
    Ok(Built::kernel(GatherElements { axis }, vec![0, 1], vec![out]))
}

pub(super) fn register(r: &mut Registry) {
    r.add("Trilu", build_trilu);
    r.add("GatherElements", build_gather_elements);
}

#[cfg(test)]
mod tests {
    use crate::ops::elementwise::test_util::*;

    #[test]
    fn trilu_keeps_a_triangle() {
        let x = || In::Rt(tn(&[1., 2., 3., 4., 5., 6.], &[2, 3]));
        assert_eq!(f32s(&eval("Trilu", 14, vec![], &[x()])), [1., 2., 3., 0., 5., 6.]);
        assert_eq!(
            f32s(&eval("Trilu", 14, vec![attr_i("upper", 0)], &[x()])),
            [1., 0., 0., 4., 5., 0.]
        );
        let k = In::Const(ti(&[1], &[]));
        assert_eq!(
            f32s(&eval("Trilu", 14, vec![], &[x(), k])),
            [0., 2., 3., 0., 0., 6.]
        );
        let k = In::Const(ti(&[-1], &[]));
        assert_eq!(
            f32s(&eval("Trilu", 14, vec![attr_i("upper", 0)], &[x(), k])),
            [0., 0., 0., 4., 0., 0.]
        );
    }

    #[test]
    fn gather_elements_takes_along_an_axis() {
        let x = || In::Rt(tn(&[1., 2., 3., 4.], &[2, 2]));
        let idx = In::Rt(ti(&[0, 0, 1, 0], &[2, 2]));
        assert_eq!(
            f32s(&eval("GatherElements", 13, vec![attr_i("axis", 1)], &[x(), idx])),
            [1., 1., 4., 3.]
        );
        // Negative indices wrap; axis 0 with fewer columns than the data.
        let idx = In::Rt(ti(&[-1, 0], &[1, 2]));
        assert_eq!(f32s(&eval("GatherElements", 13, vec![], &[x(), idx])), [3., 2.]);
        let bad = eval_full(
            "GatherElements",
            13,
            vec![],
            &[x(), In::Rt(ti(&[2, 0], &[1, 2]))],
            1,
            1,
        );
        assert!(bad.is_err(), "an index out of range is an error");
    }
}
