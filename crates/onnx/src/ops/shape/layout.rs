//! Ops that move data into a new layout: Transpose, Expand, Tile.

use crate::ops::{Absorb, KernelInfo};
use candle_core::Tensor;
use legible_core::error::kernel_error;
use legible_core::kernel_bail;

use super::{out_fact, Ints, Operands, Src};
use crate::error::Result;
use crate::fact::{shape_string, Dim, Known};
use crate::ops::{broadcast_shapes, BuildCtx, Built, Kernel, Registry, RunCtx};

pub(super) fn register(r: &mut Registry) {
    r.add("Transpose", build_transpose);
    r.add("Expand", build_expand);
    r.add("Tile", build_tile);
}

// ---------------------------------------------------------------- Transpose

/// Host fast path for permutations that, once axes that stay adjacent are
/// merged, are a batch of 2-D transposes (`[B, H, W, C] -> [B, C, H, W]` is
/// `[B, HW, C] -> [B, C, HW]`): `engine::transpose`, several times faster
/// than candle's element-by-element strided copy.
fn host_batched_transpose(x: &Tensor, perm: &[usize]) -> Option<candle_core::Result<Tensor>> {
    if x.dtype() != candle_core::DType::F32 || !x.device().is_cpu() || !x.is_contiguous() {
        return None;
    }
    let dims = x.dims();
    // Merge runs of input axes that appear consecutively in `perm`.
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for &p in perm {
        match groups.last_mut() {
            Some(g) if *g.last().expect("groups are non-empty") + 1 == p => g.push(p),
            _ => groups.push(vec![p]),
        }
    }
    let size = |g: &Vec<usize>| g.iter().map(|&a| dims[a]).product::<usize>();
    // Output order of groups; the input order is by first axis.
    let (outer, rows, cols) = match groups.as_slice() {
        [a, b] if a[0] > b[0] => (1, size(b), size(a)),
        [o, a, b] if o[0] == 0 && a[0] > b[0] => (size(o), size(b), size(a)),
        _ => return None,
    };
    // Input per outer index: [rows, cols]; output: [cols, rows].
    let out = legible_core::engine::host::with_f32(x, |xs| {
        let mut out = vec![0f32; xs.len()];
        legible_core::engine::transpose::transpose_batched(xs, outer, rows, cols, &mut out);
        out
    })?;
    let shape: Vec<usize> = perm.iter().map(|&p| dims[p]).collect();
    Some(Tensor::from_vec(out, shape, x.device()))
}

#[derive(Debug)]
struct TransposeKernel {
    x: Src,
    /// `None`: reverse all axes.
    perm: Option<Vec<usize>>,
    /// Return the permuted view without copying: set by the plan when the
    /// perm is channels-last to channels-first and every reader reads such
    /// a view directly (a conv).
    as_view: bool,
}

impl Kernel for TransposeKernel {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = self.x.get(inputs, rc)?;
        let perm = match &self.perm {
            Some(p) => p.clone(),
            None => (0..x.rank()).rev().collect(),
        };
        if perm.len() != x.rank() {
            kernel_bail!("perm {perm:?} does not match input shape {:?}", x.dims());
        }
        if perm.iter().enumerate().all(|(i, &p)| i == p) {
            return Ok(vec![x]);
        }
        if self.as_view && x.is_contiguous() {
            return Ok(vec![x.permute(perm)?]);
        }
        if let Some(t) = host_batched_transpose(&x, &perm) {
            return Ok(vec![t?]);
        }
        Ok(vec![x.permute(perm)?.contiguous()?])
    }

    fn label(&self) -> String {
        match &self.perm {
            Some(p) => format!("Transpose{p:?}"),
            None => "Transpose".into(),
        }
    }

    fn absorb(&mut self, what: Absorb) -> bool {
        match what {
            Absorb::ChannelsLastOutput => self.emit_channels_last(),
            _ => false,
        }
    }

    fn info(&self) -> KernelInfo {
        KernelInfo {
            permutation: self.permutation(),
            ..KernelInfo::default()
        }
    }
}

impl TransposeKernel {
    pub(crate) fn permutation(&self) -> Option<Vec<usize>> {
        match self.x {
            Src::Input(0) => self.perm.clone(),
            _ => None,
        }
    }
    pub(crate) fn emit_channels_last(&mut self) -> bool {
        // `[N, d1.., C] -> [N, C, d1..]`: the view has channels-last strides.
        let to_channels_first = |p: &[usize]| {
            let r = p.len();
            r >= 3 && p[0] == 0 && p[1] == r - 1 && p[2..].iter().enumerate().all(|(i, &a)| a == i + 1)
        };
        if !self.perm.as_deref().is_some_and(to_channels_first) {
            return false;
        }
        self.as_view = true;
        true
    }
}

fn build_transpose(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    let perm = match ctx.attrs.ints("perm")? {
        Some(p) => {
            let r = p.len();
            let mut seen = vec![false; r];
            let mut out = Vec::with_capacity(r);
            for &a in &p {
                let i = super::super::normalize_axis(a, r)
                    .ok_or_else(|| ctx.err(format!("perm {p:?} is not a permutation of 0..{r}")))?;
                if std::mem::replace(&mut seen[i], true) {
                    return Err(ctx.err(format!("perm {p:?} repeats axis {a}")));
                }
                out.push(i);
            }
            Some(out)
        }
        None => None,
    };
    let out_shape = match (&x.shape, &perm) {
        (Some(s), Some(p)) => {
            if p.len() != s.len() {
                return Err(ctx.err(format!(
                    "perm {p:?} has {} axes but the input {} has rank {}",
                    p.len(),
                    shape_string(s),
                    s.len()
                )));
            }
            Some(p.iter().map(|&i| s[i]).collect())
        }
        (Some(s), None) => Some(s.iter().rev().copied().collect()),
        (None, Some(p)) => Some(vec![Dim::Unknown; p.len()]),
        (None, None) => None,
    };
    // A 0-D/1-D shape value is its own transpose.
    if matches!(x.known, Known::Dims(_)) {
        return Ok(Built::Folded(vec![x.clone()]));
    }
    let mut ops = Operands::default();
    let xs = ops.take(ctx, 0)?;
    Ok(Built::kernel(
        TransposeKernel {
            x: xs,
            perm,
            as_view: false,
        },
        ops.runtime,
        vec![out_fact(x.dtype, out_shape)],
    ))
}

// ---------------------------------------------------------------- Expand

/// Numpy broadcasting of concrete sizes (Expand's target may hold 1 where
/// the input is larger).
fn broadcast_sizes(a: &[usize], b: &[usize]) -> candle_core::Result<Vec<usize>> {
    let r = a.len().max(b.len());
    (0..r)
        .map(|i| {
            let da = if i + a.len() >= r { a[i + a.len() - r] } else { 1 };
            let db = if i + b.len() >= r { b[i + b.len() - r] } else { 1 };
            match (da, db) {
                (x, y) if x == y => Ok(x),
                (1, y) => Ok(y),
                (x, 1) => Ok(x),
                _ => Err(kernel_error(format!("cannot expand shape {a:?} to {b:?}"))),
            }
        })
        .collect()
}

#[derive(Debug)]
struct ExpandKernel {
    x: Src,
    shape: Ints,
}

impl Kernel for ExpandKernel {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = self.x.get(inputs, rc)?;
        let spec = self.shape.eval(inputs, rc)?;
        let spec: Vec<usize> = spec
            .iter()
            .map(|&d| {
                usize::try_from(d)
                    .map_err(|_| kernel_error(format!("Expand shape {spec:?} has a negative dim")))
            })
            .collect::<candle_core::Result<_>>()?;
        let out = broadcast_sizes(x.dims(), &spec)?;
        crate::ops::check_alloc("Expand", &out, x.dtype())?;
        if out == x.dims() {
            return Ok(vec![x]);
        }
        let lifted = x.reshape(unsqueeze_front(x.dims(), out.len()))?;
        Ok(vec![lifted.broadcast_as(out)?.contiguous()?])
    }

    fn label(&self) -> String {
        "Expand".into()
    }
}

fn unsqueeze_front(dims: &[usize], rank: usize) -> Vec<usize> {
    let mut v = vec![1; rank.saturating_sub(dims.len())];
    v.extend_from_slice(dims);
    v
}

fn build_expand(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    let mut ops = Operands::default();
    let shape = Ints::take(&mut ops, ctx, 1, "shape")?;
    let out_shape = match (&x.shape, shape.known()) {
        (Some(s), Some(spec)) => Some(broadcast_shapes(s, spec).map_err(|e| ctx.err(e))?),
        (_, _) => match ctx.input(1)?.shape.as_deref() {
            Some([n]) => n.as_known().map(|n| {
                let n = (n.max(0) as usize).max(x.rank().unwrap_or(0));
                vec![Dim::Unknown; n]
            }),
            _ => None,
        },
    };
    let xs = ops.take(ctx, 0)?;
    Ok(Built::kernel(
        ExpandKernel { x: xs, shape },
        ops.runtime,
        vec![out_fact(x.dtype, out_shape)],
    ))
}

// ---------------------------------------------------------------- Tile

#[derive(Debug)]
struct TileKernel {
    x: Src,
    repeats: Vec<usize>,
}

impl Kernel for TileKernel {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = self.x.get(inputs, rc)?;
        if self.repeats.len() != x.rank() {
            kernel_bail!(
                "Tile repeats {:?} do not match input shape {:?}",
                self.repeats,
                x.dims()
            );
        }
        if self.repeats.iter().all(|&r| r == 1) {
            return Ok(vec![x]);
        }
        let out: Option<Vec<usize>> = x
            .dims()
            .iter()
            .zip(&self.repeats)
            .map(|(&d, &r)| d.checked_mul(r))
            .collect();
        let out = out
            .ok_or_else(|| kernel_error(format!("Tile of {:?} by {:?} overflows", x.dims(), self.repeats)))?;
        crate::ops::check_alloc("Tile", &out, x.dtype())?;
        Ok(vec![x.repeat(self.repeats.as_slice())?])
    }

    fn label(&self) -> String {
        format!("Tile{:?}", self.repeats)
    }
}

fn build_tile(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    let reps = ctx.const_ints(1, "repeats")?;
    let repeats: Vec<usize> = reps
        .iter()
        .map(|&r| usize::try_from(r).map_err(|_| ctx.err(format!("repeats {reps:?} has a negative value"))))
        .collect::<Result<_>>()?;
    let out_shape = match &x.shape {
        Some(s) => {
            if s.len() != repeats.len() {
                return Err(ctx.err(format!(
                    "repeats {reps:?} has {} values but the input {} has rank {}",
                    reps.len(),
                    shape_string(s),
                    s.len()
                )));
            }
            Some(s.iter().zip(&reps).map(|(&d, &r)| d.mul(Dim::known(r))).collect())
        }
        None => Some(vec![Dim::Unknown; repeats.len()]),
    };
    let mut ops = Operands::default();
    let xs = ops.take(ctx, 0)?;
    Ok(Built::kernel(
        TileKernel { x: xs, repeats },
        ops.runtime,
        vec![out_fact(x.dtype, out_shape)],
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Every permutation of rank 2 to 4 agrees with candle's permute, on the
    /// fast path or off it.
    #[test]
    fn matches_candle_permute() {
        let perms: &[&[usize]] = &[
            &[1, 0],
            &[0, 2, 1],
            &[2, 0, 1],
            &[1, 2, 0],
            &[0, 3, 1, 2],
            &[0, 2, 3, 1],
            &[3, 2, 1, 0],
            &[0, 1, 3, 2],
            &[2, 3, 0, 1],
        ];
        for perm in perms {
            let dims: Vec<usize> = [3usize, 17, 5, 19][..perm.len()].to_vec();
            let x = Tensor::randn(0f32, 1.0, dims, &Device::Cpu).unwrap();
            let want = x.permute(perm.to_vec()).unwrap().contiguous().unwrap();
            let got = TransposeKernel {
                x: Src::Input(0),
                perm: Some(perm.to_vec()),
                as_view: false,
            }
            .run(std::slice::from_ref(&x), &RunCtx { batch: 1 })
            .unwrap()
            .remove(0);
            assert_eq!(got.dims(), want.dims(), "{perm:?}");
            let d = (got - want)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert_eq!(d, 0.0, "{perm:?}");
        }
    }
}
