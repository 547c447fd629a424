//! Slice: attributes `starts`/`ends`/`axes` before opset 10, inputs
//! `starts`/`ends`/`axes`/`steps` from 10. Negative starts and ends count
//! from the back, out-of-range values (PyTorch writes INT64_MAX for "to the
//! end") clamp, negative steps walk backwards.

use candle_core::Tensor;
use legible_core::error::kernel_error;
use legible_core::kernel_bail;

use super::{out_fact, Ints, Operands, Src};
use crate::error::Result;
use crate::fact::{Dim, Fact, Known};
use crate::ops::{normalize_axis, BuildCtx, Built, Kernel, Registry, RunCtx};

pub(super) fn register(r: &mut Registry) {
    r.add("Slice", build_slice);
}

/// Ends at or beyond this mean "to the end" whatever the size (PyTorch
/// exports INT64_MAX, older exporters INT32_MAX).
const BIG: i64 = i32::MAX as i64;

/// First index and length of `start:end:step` over a dim of size `n`.
pub(super) fn slice_range(n: usize, start: i64, end: i64, step: i64) -> (usize, usize) {
    let n = n as i64;
    if n == 0 {
        return (0, 0);
    }
    let s = if start < 0 { start.saturating_add(n) } else { start };
    let e = if end < 0 { end.saturating_add(n) } else { end };
    if step > 0 {
        let (s, e) = (s.clamp(0, n), e.clamp(0, n));
        let len = if e > s { (e - s + step - 1) / step } else { 0 };
        (s as usize, len as usize)
    } else {
        let (s, e) = (s.clamp(0, n - 1), e.clamp(-1, n - 1));
        let k = step.saturating_neg();
        let len = if s > e { (s - e + k - 1) / k } else { 0 };
        (s as usize, len as usize)
    }
}

/// The sliced size of a symbolic dim, in the cases that have an affine
/// answer for every batch size large enough.
fn slice_dim(d: Dim, start: Dim, end: Dim, step: i64) -> Dim {
    if let (Some(n), Some(s), Some(e)) = (d.as_known(), start.as_known(), end.as_known()) {
        return Dim::known(slice_range(n.max(0) as usize, s, e, step).1 as i64);
    }
    let (s, e) = (start.as_known(), end.as_known());
    match step {
        1 => match (s, e) {
            (Some(s), Some(e)) if s >= 0 && e >= BIG => d.sub(Dim::known(s)),
            (Some(s), Some(e)) if s < 0 && e >= BIG => Dim::known(-s),
            (Some(s), Some(e)) if s >= 0 && e < 0 => d.sub(Dim::known(s - e)),
            (Some(s), Some(e)) if s < 0 && e < 0 => Dim::known((e - s).max(0)),
            (Some(0), None) if end == d => d,
            _ => Dim::Unknown,
        },
        -1 => match (s, e) {
            (Some(s), Some(e)) if (s == -1 || s >= BIG) && e <= -BIG => d,
            _ => Dim::Unknown,
        },
        _ => Dim::Unknown,
    }
}

#[derive(Debug)]
struct SliceKernel {
    x: Src,
    starts: Ints,
    ends: Ints,
    axes: Vec<i64>,
    steps: Vec<i64>,
}

impl Kernel for SliceKernel {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let mut x = self.x.get(inputs, rc)?;
        let starts = self.starts.eval(inputs, rc)?;
        let ends = self.ends.eval(inputs, rc)?;
        if starts.len() != self.axes.len() || ends.len() != self.axes.len() {
            kernel_bail!(
                "Slice starts {starts:?} and ends {ends:?} must have one value per axis {:?}",
                self.axes
            );
        }
        for (k, &a) in self.axes.iter().enumerate() {
            let axis = normalize_axis(a, x.rank()).ok_or_else(|| {
                kernel_error(format!("Slice axis {a} is out of range for shape {:?}", x.dims()))
            })?;
            let step = self.steps[k];
            let (first, len) = slice_range(x.dims()[axis], starts[k], ends[k], step);
            x = if step == 1 || len <= 1 {
                x.narrow(axis, first, len)?
            } else {
                let idx: Vec<i64> = (0..len as i64).map(|i| first as i64 + i * step).collect();
                let idx = Tensor::from_vec(idx, len, x.device())?;
                x.contiguous()?.index_select(&idx, axis)?
            };
        }
        Ok(vec![x])
    }

    fn label(&self) -> String {
        format!("Slice(axes={:?})", self.axes)
    }
}

fn build_slice(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    let mut ops = Operands::default();
    let (starts, ends, axes, steps) = if ctx.opset < 10 {
        let starts = ctx
            .attrs
            .ints("starts")?
            .ok_or_else(|| ctx.err("attribute 'starts' is required"))?;
        let ends = ctx
            .attrs
            .ints("ends")?
            .ok_or_else(|| ctx.err("attribute 'ends' is required"))?;
        let axes = ctx.attrs.ints("axes")?;
        let known = |v: &[i64]| Ints::Known(v.iter().map(|&i| Dim::known(i)).collect());
        (known(&starts), known(&ends), axes, None)
    } else {
        let starts = Ints::take(&mut ops, ctx, 1, "starts")?;
        let ends = Ints::take(&mut ops, ctx, 2, "ends")?;
        (
            starts,
            ends,
            ctx.opt_const_ints(3, "axes")?,
            ctx.opt_const_ints(4, "steps")?,
        )
    };
    // The number of sliced axes: from whichever of starts/axes/steps says.
    let count = match (&axes, starts.known(), ends.known(), &steps) {
        (Some(a), ..) => a.len(),
        (None, Some(s), ..) => s.len(),
        (None, None, Some(e), _) => e.len(),
        (None, None, None, Some(s)) => s.len(),
        _ => match ctx.input(1)?.shape.as_deref() {
            Some([n]) if n.as_known().is_some() => n.as_known().unwrap_or(0) as usize,
            _ => return Err(ctx.err("cannot tell how many axes are sliced: give axes, or constant starts")),
        },
    };
    let axes = axes.unwrap_or_else(|| (0..count as i64).collect());
    let steps = steps.unwrap_or_else(|| vec![1; count]);
    for (what, n) in [
        ("starts", starts.known().map(|s| s.len())),
        ("ends", ends.known().map(|s| s.len())),
        ("steps", Some(steps.len())),
    ] {
        if let Some(n) = n.filter(|&n| n != count) {
            return Err(ctx.err(format!(
                "{what} has {n} values but {count} axes are sliced ({axes:?})"
            )));
        }
    }
    if steps.contains(&0) {
        return Err(ctx.err(format!("steps {steps:?} contain 0")));
    }
    let mut out_shape = x.shape.clone();
    if let Some(s) = &mut out_shape {
        let r = s.len();
        let mut seen = vec![false; r];
        for (k, &a) in axes.iter().enumerate() {
            let i = ctx.axis(a, r)?;
            if std::mem::replace(&mut seen[i], true) {
                return Err(ctx.err(format!("axes {axes:?} repeat axis {a}")));
            }
            s[i] = match (starts.known(), ends.known()) {
                (Some(st), Some(en)) => slice_dim(s[i], st[k], en[k], steps[k]),
                _ => Dim::Unknown,
            };
        }
    }
    // Shape arithmetic: a slice of a dims vector.
    if let (Known::Dims(v), Some(st), Some(en)) = (&x.known, starts.known(), ends.known()) {
        let st: Option<Vec<i64>> = st.iter().map(|d| d.as_known()).collect();
        let en: Option<Vec<i64>> = en.iter().map(|d| d.as_known()).collect();
        if let (Some(st), Some(en), [a]) = (st, en, axes.as_slice()) {
            if normalize_axis(*a, 1) == Some(0) && x.rank() == Some(1) {
                let (first, len) = slice_range(v.len(), st[0], en[0], steps[0]);
                let picked = (0..len as i64)
                    .map(|i| v[(first as i64 + i * steps[0]) as usize])
                    .collect();
                return Ok(Built::Folded(vec![Fact::dims(picked, false)]));
            }
        }
    }
    let xs = ops.take(ctx, 0)?;
    let kernel = SliceKernel {
        x: xs,
        starts,
        ends,
        axes,
        steps,
    };
    Ok(Built::kernel(
        kernel,
        ops.runtime,
        vec![out_fact(x.dtype, out_shape)],
    ))
}
