//! Concat and Split.

use candle_core::Tensor;
use legible_core::error::kernel_error;
use legible_core::kernel_bail;

use super::{out_fact, Operands, Src};
use crate::error::Result;
use crate::fact::{shape_string, Dim, Fact, Known};
use crate::ops::{normalize_axis, BuildCtx, Built, Kernel, Registry, RunCtx};

pub(super) fn register(r: &mut Registry) {
    r.add("Concat", build_concat);
    r.add("Split", build_split);
}

// ---------------------------------------------------------------- Concat

#[derive(Debug)]
struct ConcatKernel {
    parts: Vec<Src>,
    axis: i64,
}

impl Kernel for ConcatKernel {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let parts: Vec<Tensor> = self
            .parts
            .iter()
            .map(|p| p.get(inputs, rc))
            .collect::<candle_core::Result<_>>()?;
        let first = parts
            .first()
            .ok_or_else(|| kernel_error("Concat has no inputs"))?;
        let axis = normalize_axis(self.axis, first.rank()).ok_or_else(|| {
            kernel_error(format!(
                "Concat axis {} is out of range for shape {:?}",
                self.axis,
                first.dims()
            ))
        })?;
        if parts.len() == 1 {
            return Ok(parts);
        }
        Ok(vec![Tensor::cat(&parts, axis)?])
    }

    fn label(&self) -> String {
        format!("Concat(axis={})", self.axis)
    }
}

fn build_concat(ctx: &BuildCtx) -> Result<Built> {
    let n = ctx.n_inputs();
    if n == 0 {
        return Err(ctx.err("needs at least one input"));
    }
    let facts: Vec<&Fact> = (0..n).map(|i| ctx.input(i)).collect::<Result<_>>()?;
    let axis = ctx
        .attrs
        .int("axis")?
        .ok_or_else(|| ctx.err("attribute 'axis' is required"))?;
    let dtype = facts[0].dtype;
    if let Some(f) = facts.iter().find(|f| f.dtype != dtype) {
        return Err(ctx.err(format!("inputs mix dtypes {dtype:?} and {:?}", f.dtype)));
    }
    // Shape arithmetic: concatenating dims vectors (and constant i64 vectors).
    if facts.iter().any(|f| matches!(f.known, Known::Dims(_))) && facts.iter().all(|f| f.rank() == Some(1)) {
        if let Some(parts) = facts.iter().map(|f| f.as_dims()).collect::<Option<Vec<_>>>() {
            if normalize_axis(axis, 1) != Some(0) {
                return Err(ctx.err(format!("axis {axis} is out of range for 1-D inputs")));
            }
            return Ok(Built::Folded(vec![Fact::dims(parts.concat(), false)]));
        }
    }
    let rank = facts.iter().find_map(|f| f.rank());
    let out_shape = match rank {
        Some(r) => {
            let a = ctx.axis(axis, r)?;
            let mut out: Vec<Dim> = vec![Dim::Unknown; r];
            let mut along = Dim::known(0);
            for f in &facts {
                let s = match &f.shape {
                    Some(s) => s,
                    None => {
                        along = Dim::Unknown;
                        continue;
                    }
                };
                if s.len() != r {
                    return Err(ctx.err(format!(
                        "inputs have ranks {r} and {} ({})",
                        s.len(),
                        shape_string(s)
                    )));
                }
                along = along.add(s[a]);
                for (i, &d) in s.iter().enumerate() {
                    if i == a {
                        continue;
                    }
                    match (out[i], d) {
                        (Dim::Unknown, _) => out[i] = d,
                        (o, d) if o == d || d == Dim::Unknown => {}
                        (o, d) if o.as_known().is_some() && d.as_known().is_some() => {
                            return Err(ctx.err(format!(
                                "inputs disagree on dim {i} ({o} vs {d}) outside the concat axis {axis}"
                            )))
                        }
                        // Different symbolic expressions: prefer the known one.
                        (o, d) => {
                            if o.is_symbolic() && !d.is_symbolic() {
                                out[i] = d
                            }
                        }
                    }
                }
            }
            out[a] = along;
            Some(out)
        }
        None => None,
    };
    let mut ops = Operands::default();
    let parts = (0..n).map(|i| ops.take(ctx, i)).collect::<Result<Vec<_>>>()?;
    Ok(Built::kernel(
        ConcatKernel { parts, axis },
        ops.runtime,
        vec![out_fact(dtype, out_shape)],
    ))
}

// ---------------------------------------------------------------- Split

/// Equal chunks of `ceil(n / parts)`, the last one smaller (Split-18's
/// `num_outputs` rule, also used when older opsets split evenly).
fn even_split(n: usize, parts: usize) -> Vec<usize> {
    let chunk = n.div_ceil(parts.max(1));
    let mut left = n;
    (0..parts)
        .map(|_| {
            let c = chunk.min(left);
            left -= c;
            c
        })
        .collect()
}

#[derive(Debug)]
struct SplitKernel {
    x: Src,
    axis: i64,
    /// `None`: `parts` even chunks, computed from the run-time size.
    sizes: Option<Vec<usize>>,
    parts: usize,
}

impl Kernel for SplitKernel {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = self.x.get(inputs, rc)?;
        let axis = normalize_axis(self.axis, x.rank()).ok_or_else(|| {
            kernel_error(format!(
                "Split axis {} is out of range for shape {:?}",
                self.axis,
                x.dims()
            ))
        })?;
        let n = x.dims()[axis];
        let sizes = match &self.sizes {
            Some(s) => s.clone(),
            None => even_split(n, self.parts),
        };
        if sizes.iter().sum::<usize>() != n {
            kernel_bail!(
                "Split sizes {sizes:?} do not add up to {n} (shape {:?})",
                x.dims()
            );
        }
        let mut at = 0;
        let mut out = Vec::with_capacity(sizes.len());
        for s in sizes {
            out.push(x.narrow(axis, at, s)?);
            at += s;
        }
        Ok(out)
    }

    fn label(&self) -> String {
        match &self.sizes {
            Some(s) => format!("Split(axis={}, {s:?})", self.axis),
            None => format!("Split(axis={}, {} parts)", self.axis, self.parts),
        }
    }
}

fn build_split(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    let axis = ctx.attrs.int_or("axis", 0)?;
    let split = if ctx.opset < 13 {
        ctx.attrs.ints("split")?
    } else {
        ctx.opt_const_ints(1, "split")?
    };
    let num_outputs = if ctx.opset >= 18 {
        ctx.attrs.int("num_outputs")?
    } else {
        None
    };
    let sizes: Option<Vec<usize>> = match (&split, num_outputs) {
        (Some(_), Some(_)) => return Err(ctx.err("give either the split sizes or num_outputs, not both")),
        (Some(s), None) => Some(
            s.iter()
                .map(|&v| usize::try_from(v).map_err(|_| ctx.err(format!("split {s:?} has a negative size"))))
                .collect::<Result<_>>()?,
        ),
        (None, _) => None,
    };
    let parts = match (&sizes, num_outputs) {
        (Some(s), _) => s.len(),
        (None, Some(k)) if k >= 1 => k as usize,
        (None, Some(k)) => return Err(ctx.err(format!("num_outputs {k} must be >= 1"))),
        (None, None) => ctx.n_outputs,
    };
    if parts != ctx.n_outputs {
        return Err(ctx.err(format!(
            "splits into {parts} parts but the node has {} outputs",
            ctx.n_outputs
        )));
    }
    let r = x.rank();
    let a = match r {
        Some(r) => Some(ctx.axis(axis, r)?),
        None => None,
    };
    let along = match (&x.shape, a) {
        (Some(s), Some(a)) => s[a],
        _ => Dim::Unknown,
    };
    // Sizes along the axis, symbolic when the axis is and the split is even.
    let out_sizes: Vec<Dim> = match (&sizes, along.as_known()) {
        (Some(s), n) => {
            let total: usize = s.iter().sum();
            if let Some(n) = n.filter(|&n| n as usize != total) {
                return Err(ctx.err(format!(
                    "split {s:?} adds up to {total}, not the axis size {n} of {}",
                    x.shape_string()
                )));
            }
            s.iter().map(|&v| Dim::known(v as i64)).collect()
        }
        (None, Some(n)) => even_split(n.max(0) as usize, parts)
            .into_iter()
            .map(|v| Dim::known(v as i64))
            .collect(),
        (None, None) => vec![along.div(Dim::known(parts as i64)); parts],
    };
    let sizes = match (sizes, along.as_known()) {
        (None, Some(n)) => Some(even_split(n.max(0) as usize, parts)),
        (s, _) => s,
    };
    // Shape arithmetic: splitting a dims vector.
    if let (Known::Dims(v), Some(s)) = (&x.known, &sizes) {
        let mut at = 0;
        let mut outs = Vec::with_capacity(s.len());
        for &len in s {
            let part = v
                .get(at..at + len)
                .ok_or_else(|| ctx.err(format!("split {s:?} overruns {} dims", v.len())))?;
            outs.push(Fact::dims(part.to_vec(), false));
            at += len;
        }
        return Ok(Built::Folded(outs));
    }
    let outputs = out_sizes
        .iter()
        .map(|&d| {
            out_fact(
                x.dtype,
                x.shape.as_ref().map(|s| {
                    let mut s = s.clone();
                    if let Some(a) = a {
                        s[a] = d;
                    }
                    s
                }),
            )
        })
        .collect();
    let mut ops = Operands::default();
    let xs = ops.take(ctx, 0)?;
    Ok(Built::kernel(
        SplitKernel {
            x: xs,
            axis,
            sizes,
            parts,
        },
        ops.runtime,
        outputs,
    ))
}
