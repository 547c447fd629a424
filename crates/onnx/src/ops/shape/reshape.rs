//! Ops that change a tensor's shape without moving its data: Reshape,
//! Flatten, Squeeze, Unsqueeze.

use candle_core::Tensor;
use legible_core::error::kernel_error;
use legible_core::kernel_bail;

use super::{infer_dim, out_fact, product, Ints, Operands, Src};
use crate::error::Result;
use crate::fact::{shape_string, Dim, Fact, Known};
use crate::ops::{BuildCtx, Built, Kernel, Registry, RunCtx};

pub(super) fn register(r: &mut Registry) {
    r.add("Reshape", build_reshape);
    r.add("Flatten", build_flatten);
    r.add("Squeeze", build_squeeze);
    r.add("Unsqueeze", build_unsqueeze);
}

// ---------------------------------------------------------------- Reshape

/// The concrete target of a Reshape: `0` copies the input dim (unless
/// `allowzero`), one `-1` is inferred.
pub(super) fn reshape_target(
    input: &[usize],
    spec: &[i64],
    allowzero: bool,
) -> candle_core::Result<Vec<usize>> {
    let mut out = Vec::with_capacity(spec.len());
    let mut hole = None;
    for (i, &v) in spec.iter().enumerate() {
        match v {
            0 if !allowzero => match input.get(i) {
                Some(&d) => out.push(d),
                None => {
                    return Err(kernel_error(format!(
                        "shape {spec:?} copies dim {i} (0) but the input {input:?} has rank {}",
                        input.len()
                    )))
                }
            },
            -1 if hole.is_none() => {
                hole = Some(i);
                out.push(1);
            }
            v if v < 0 => {
                return Err(kernel_error(format!(
                    "invalid shape {spec:?}: only one -1 is allowed, no other negative value"
                )))
            }
            v => out.push(v as usize),
        }
    }
    let total: usize = input.iter().product();
    let known: usize = out.iter().product();
    if let Some(h) = hole {
        if known == 0 || !total.is_multiple_of(known) {
            kernel_bail!("cannot reshape {input:?} to {spec:?}: {total} elements do not divide into {known}");
        }
        out[h] = total / known;
    } else if known != total {
        kernel_bail!("cannot reshape {input:?} ({total} elements) to {spec:?} ({known} elements)");
    }
    Ok(out)
}

/// The same at plan time, on symbolic dims.
fn reshape_shape(
    input: Option<&[Dim]>,
    spec: &[Dim],
    allowzero: bool,
) -> std::result::Result<Vec<Dim>, String> {
    let mut out = Vec::with_capacity(spec.len());
    let mut hole = None;
    for (i, &d) in spec.iter().enumerate() {
        match d.as_known() {
            Some(0) if !allowzero => match input {
                Some(s) => out.push(*s.get(i).ok_or_else(|| {
                    format!(
                        "shape {} copies dim {i} (0) but the input has rank {}",
                        shape_string(spec),
                        s.len()
                    )
                })?),
                None => out.push(Dim::Unknown),
            },
            Some(-1) if hole.is_none() => {
                hole = Some(i);
                out.push(Dim::Unknown);
            }
            Some(v) if v < 0 => {
                return Err(format!(
                    "invalid shape {}: only one -1 is allowed",
                    shape_string(spec)
                ))
            }
            _ => out.push(d),
        }
    }
    if let Some(input) = input {
        let others: Vec<Dim> = out
            .iter()
            .enumerate()
            .filter(|&(i, _)| Some(i) != hole)
            .map(|(_, &d)| d)
            .collect();
        if hole.is_some() && product(&others).as_known() == Some(0) {
            return Err(format!(
                "cannot infer the -1 of {} from a zero-sized shape",
                shape_string(spec)
            ));
        }
        match hole {
            Some(h) => {
                if let (Some(a), Some(b)) = (product(input).as_known(), product(&others).as_known()) {
                    if a % b != 0 {
                        return Err(format!(
                            "cannot reshape {} to {}: {a} elements do not divide into {b}",
                            shape_string(input),
                            shape_string(spec)
                        ));
                    }
                }
                out[h] = infer_dim(input, &others)
            }
            None => {
                if let (Some(a), Some(b)) = (product(input).as_known(), product(&others).as_known()) {
                    if a != b {
                        return Err(format!(
                            "cannot reshape {} ({a} elements) to {} ({b} elements)",
                            shape_string(input),
                            shape_string(spec)
                        ));
                    }
                }
            }
        }
    }
    Ok(out)
}

#[derive(Debug)]
struct ReshapeKernel {
    x: Src,
    shape: Ints,
    allowzero: bool,
}

impl Kernel for ReshapeKernel {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = self.x.get(inputs, rc)?;
        let spec = self.shape.eval(inputs, rc)?;
        let target = reshape_target(x.dims(), &spec, self.allowzero)?;
        Ok(vec![x.reshape(target)?])
    }

    fn keeps_rows(&self, features: usize) -> bool {
        // [N, F] -> [N, F]: the batch copied (0) or inferred (-1), the
        // features named or inferred after a copied batch.
        let Ints::Known(spec) = &self.shape else {
            return false;
        };
        let spec: Option<Vec<i64>> = spec.iter().map(|d| d.as_known()).collect();
        let rows = match spec.as_deref() {
            Some([0, f]) if !self.allowzero => *f == -1 || *f == features as i64,
            Some([-1, f]) => *f == features as i64 && features > 0,
            _ => false,
        };
        rows && matches!(self.x, Src::Input(0))
    }

    fn label(&self) -> String {
        match &self.shape {
            Ints::Known(d) => format!("Reshape{}", shape_string(d)),
            Ints::Runtime(_) => "Reshape".into(),
        }
    }
}

fn build_reshape(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    let allowzero = ctx.opset >= 14 && ctx.attrs.int_or("allowzero", 0)? != 0;
    let mut ops = Operands::default();
    let shape = Ints::take(&mut ops, ctx, 1, "shape")?;
    let out_shape = match shape.known() {
        Some(spec) => Some(reshape_shape(x.shape.as_deref(), spec, allowzero).map_err(|e| ctx.err(e))?),
        None => match ctx.input(1)?.shape.as_deref() {
            Some([n]) => n.as_known().map(|n| vec![Dim::Unknown; n.max(0) as usize]),
            _ => None,
        },
    };
    // Shape arithmetic: a 0-D/1-D value reshaped to 0-D/1-D keeps its dims.
    if let (Known::Dims(v), Some(s)) = (&x.known, &out_shape) {
        if s.len() <= 1 {
            return Ok(Built::Folded(vec![Fact::dims(v.clone(), s.is_empty())]));
        }
    }
    let xs = ops.take(ctx, 0)?;
    let kernel = ReshapeKernel {
        x: xs,
        shape,
        allowzero,
    };
    Ok(Built::kernel(
        kernel,
        ops.runtime,
        vec![out_fact(x.dtype, out_shape)],
    ))
}

// ---------------------------------------------------------------- Flatten

#[derive(Debug)]
struct FlattenKernel {
    x: Src,
    axis: i64,
}

impl Kernel for FlattenKernel {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = self.x.get(inputs, rc)?;
        let r = x.rank() as i64;
        let a = if self.axis < 0 { self.axis + r } else { self.axis };
        if !(0..=r).contains(&a) {
            kernel_bail!("Flatten axis {} is out of range for rank {r}", self.axis);
        }
        let (lo, hi) = x.dims().split_at(a as usize);
        let shape = (lo.iter().product::<usize>(), hi.iter().product::<usize>());
        Ok(vec![x.reshape(shape)?])
    }

    fn keeps_rows(&self, _features: usize) -> bool {
        // On a 2-D input, axes 1 and -1 both give [N, F] back.
        matches!(self.axis, 1 | -1) && matches!(self.x, Src::Input(0))
    }

    fn label(&self) -> String {
        format!("Flatten(axis={})", self.axis)
    }
}

fn build_flatten(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    let axis = ctx.attrs.int_or("axis", 1)?;
    let out_shape = match &x.shape {
        Some(s) => {
            let r = s.len() as i64;
            let a = if axis < 0 { axis + r } else { axis };
            if !(0..=r).contains(&a) {
                return Err(ctx.err(format!(
                    "axis {axis} is out of range for rank {r} (allowed {}..={r})",
                    -r
                )));
            }
            let (lo, hi) = s.split_at(a as usize);
            Some(vec![product(lo), product(hi)])
        }
        None => Some(vec![Dim::Unknown, Dim::Unknown]),
    };
    let mut ops = Operands::default();
    let xs = ops.take(ctx, 0)?;
    Ok(Built::kernel(
        FlattenKernel { x: xs, axis },
        ops.runtime,
        vec![out_fact(x.dtype, out_shape)],
    ))
}

// ---------------------------------------------------------------- Squeeze / Unsqueeze

/// The axes of Squeeze/Unsqueeze: an attribute before opset 13, an input
/// (optional for Squeeze) from 13.
fn axes_arg(ctx: &BuildCtx) -> Result<Option<Vec<i64>>> {
    if ctx.opset < 13 {
        ctx.attrs.ints("axes")
    } else {
        ctx.opt_const_ints(1, "axes")
    }
}

#[derive(Debug)]
struct SqueezeKernel {
    x: Src,
    /// `None`: every dim of size 1.
    axes: Option<Vec<i64>>,
}

impl Kernel for SqueezeKernel {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = self.x.get(inputs, rc)?;
        let dims = x.dims();
        let out: Vec<usize> = match &self.axes {
            None => dims.iter().copied().filter(|&d| d != 1).collect(),
            Some(axes) => {
                let mut drop = vec![false; dims.len()];
                for &a in axes {
                    let i = super::super::normalize_axis(a, dims.len()).ok_or_else(|| {
                        kernel_error(format!("Squeeze axis {a} is out of range for shape {dims:?}"))
                    })?;
                    if dims[i] != 1 {
                        kernel_bail!("Squeeze axis {a} has size {} in shape {dims:?}, not 1", dims[i]);
                    }
                    drop[i] = true;
                }
                dims.iter()
                    .zip(&drop)
                    .filter(|(_, &d)| !d)
                    .map(|(&s, _)| s)
                    .collect()
            }
        };
        Ok(vec![x.reshape(out)?])
    }

    fn label(&self) -> String {
        match &self.axes {
            Some(a) => format!("Squeeze{a:?}"),
            None => "Squeeze".into(),
        }
    }
}

fn build_squeeze(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    let mut axes = axes_arg(ctx)?.filter(|a| !a.is_empty());
    let out_shape = match &x.shape {
        Some(s) => {
            let r = s.len();
            let norm: Vec<usize> = match &axes {
                Some(a) => {
                    let mut v = Vec::with_capacity(a.len());
                    for &ax in a {
                        let i = ctx.axis(ax, r)?;
                        if let Some(d) = s[i].as_known().filter(|&d| d != 1) {
                            return Err(ctx.err(format!(
                                "cannot squeeze axis {ax} of size {d} in {}",
                                shape_string(s)
                            )));
                        }
                        if v.contains(&i) {
                            return Err(ctx.err(format!("axes {a:?} repeat axis {ax}")));
                        }
                        v.push(i);
                    }
                    v
                }
                // Without axes, squeeze the dims known to be 1: a symbolic
                // dim (the batch) stays, whatever its run-time size.
                None => {
                    let v: Vec<usize> = (0..r).filter(|&i| s[i].as_known() == Some(1)).collect();
                    axes = Some(v.iter().map(|&i| i as i64).collect());
                    v
                }
            };
            Some(
                (0..r)
                    .filter(|i| !norm.contains(i))
                    .map(|i| s[i])
                    .collect::<Vec<_>>(),
            )
        }
        None => None,
    };
    if let (Known::Dims(v), Some(s)) = (&x.known, &out_shape) {
        if s.len() <= 1 {
            return Ok(Built::Folded(vec![Fact::dims(v.clone(), s.is_empty())]));
        }
    }
    let mut ops = Operands::default();
    let xs = ops.take(ctx, 0)?;
    Ok(Built::kernel(
        SqueezeKernel { x: xs, axes },
        ops.runtime,
        vec![out_fact(x.dtype, out_shape)],
    ))
}

/// Unsqueeze's output dims: `1` at each (normalised) axis of the output.
fn unsqueeze_dims<T: Copy>(dims: &[T], axes: &[i64], one: T) -> std::result::Result<Vec<T>, String> {
    let r = dims.len() + axes.len();
    let mut at = vec![false; r];
    for &a in axes {
        let i = super::super::normalize_axis(a, r)
            .ok_or_else(|| format!("axis {a} is out of range for output rank {r}"))?;
        if std::mem::replace(&mut at[i], true) {
            return Err(format!("axes {axes:?} repeat axis {a}"));
        }
    }
    let mut src = dims.iter();
    Ok(at
        .iter()
        .map(|&one_here| {
            if one_here {
                one
            } else {
                *src.next().unwrap_or(&one)
            }
        })
        .collect())
}

#[derive(Debug)]
struct UnsqueezeKernel {
    x: Src,
    axes: Vec<i64>,
}

impl Kernel for UnsqueezeKernel {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = self.x.get(inputs, rc)?;
        let out = unsqueeze_dims(x.dims(), &self.axes, 1).map_err(kernel_error)?;
        Ok(vec![x.reshape(out)?])
    }

    fn label(&self) -> String {
        format!("Unsqueeze{:?}", self.axes)
    }
}

fn build_unsqueeze(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    let axes = axes_arg(ctx)?.ok_or_else(|| ctx.err("axes are required"))?;
    let out_shape = match &x.shape {
        Some(s) => Some(unsqueeze_dims(s, &axes, Dim::known(1)).map_err(|e| ctx.err(e))?),
        None => None,
    };
    if let (Known::Dims(v), Some(s)) = (&x.known, &out_shape) {
        if s.len() <= 1 {
            return Ok(Built::Folded(vec![Fact::dims(v.clone(), s.is_empty())]));
        }
    }
    let mut ops = Operands::default();
    let xs = ops.take(ctx, 0)?;
    Ok(Built::kernel(
        UnsqueezeKernel { x: xs, axes },
        ops.runtime,
        vec![out_fact(x.dtype, out_shape)],
    ))
}
