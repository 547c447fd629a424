//! Ops that describe or pass values through: Shape, Size, Identity,
//! Dropout (inference), Cast, CastLike.

use candle_core::{DType, Tensor};

use super::{is_int, out_fact, product, Operands, Src};
use crate::error::Result;
use crate::fact::{Dim, Fact, Known};
use crate::ops::{BuildCtx, Built, Kernel, Registry, RunCtx};
use crate::tensor_proto::{candle_dtype, elem_type_name};

pub(super) fn register(r: &mut Registry) {
    r.add("Shape", build_shape);
    r.add("Size", build_size);
    r.add("Identity", build_identity);
    r.add("Dropout", build_dropout);
    r.add("Cast", build_cast);
    r.add("CastLike", build_cast);
}

// ---------------------------------------------------------------- Shape

/// `[start, end)` of Shape (opset 15), clamped to `[0, rank]`.
fn shape_window(start: i64, end: Option<i64>, rank: usize) -> (usize, usize) {
    let r = rank as i64;
    let clamp = |v: i64| (if v < 0 { v + r } else { v }).clamp(0, r) as usize;
    let a = clamp(start);
    let b = end.map_or(rank, clamp);
    (a, b.max(a))
}

#[derive(Debug)]
struct ShapeKernel {
    start: i64,
    end: Option<i64>,
}

impl Kernel for ShapeKernel {
    fn run(&self, inputs: &[Tensor], _rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = &inputs[0];
        let (a, b) = shape_window(self.start, self.end, x.rank());
        let v: Vec<i64> = x.dims()[a..b].iter().map(|&d| d as i64).collect();
        Ok(vec![Tensor::new(v.as_slice(), x.device())?])
    }

    fn label(&self) -> String {
        "Shape".into()
    }
}

fn build_shape(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    let (start, end) = if ctx.opset >= 15 {
        (ctx.attrs.int_or("start", 0)?, ctx.attrs.int("end")?)
    } else {
        (0, None)
    };
    let out_shape = match &x.shape {
        Some(s) => {
            let (a, b) = shape_window(start, end, s.len());
            let dims = s[a..b].to_vec();
            if !dims.contains(&Dim::Unknown) {
                return Ok(Built::Folded(vec![Fact::dims(dims, false)]));
            }
            vec![Dim::known((b - a) as i64)]
        }
        None => vec![Dim::Unknown],
    };
    Ok(Built::kernel(
        ShapeKernel { start, end },
        vec![0],
        vec![Fact::new(DType::I64, out_shape)],
    ))
}

// ---------------------------------------------------------------- Size

#[derive(Debug)]
struct SizeKernel;

impl Kernel for SizeKernel {
    fn run(&self, inputs: &[Tensor], _rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        Ok(vec![Tensor::new(
            inputs[0].elem_count() as i64,
            inputs[0].device(),
        )?])
    }

    fn label(&self) -> String {
        "Size".into()
    }
}

fn build_size(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    if let Some(s) = &x.shape {
        let n = product(s);
        if n != Dim::Unknown {
            return Ok(Built::Folded(vec![Fact::dims(vec![n], true)]));
        }
    }
    Ok(Built::kernel(
        SizeKernel,
        vec![0],
        vec![Fact::new(DType::I64, vec![])],
    ))
}

// ---------------------------------------------------------------- Identity, Dropout

/// Passes its inputs through; with `mask`, also a tensor of ones shaped like
/// input 0 (Dropout's mask at inference).
#[derive(Debug)]
struct PassThrough {
    x: Src,
    mask: Option<DType>,
}

impl Kernel for PassThrough {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = self.x.get(inputs, rc)?;
        let mut out = vec![x.clone()];
        if let Some(dt) = self.mask {
            out.push(Tensor::ones(x.shape(), dt, x.device())?);
        }
        Ok(out)
    }

    fn keeps_rows(&self, _features: usize) -> bool {
        self.mask.is_none() && matches!(self.x, Src::Input(0))
    }

    fn label(&self) -> String {
        if self.mask.is_some() {
            "Dropout".into()
        } else {
            "Identity".into()
        }
    }
}

fn build_identity(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    if !matches!(x.known, Known::Nothing) {
        return Ok(Built::Folded(vec![x.clone()]));
    }
    Ok(Built::kernel(
        PassThrough {
            x: Src::Input(0),
            mask: None,
        },
        vec![0],
        vec![x.clone()],
    ))
}

fn build_dropout(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    if ctx.opset >= 12 {
        if let Some(tm) = ctx.opt_input(2) {
            let training = match tm.as_const() {
                Some(t) => super::super::const_to_i64(&t.to_dtype(DType::I64).map_err(|e| ctx.err(e.to_string()))?)
                    .map_err(|e| ctx.err(format!("training_mode: {e}")))?
                    .iter()
                    .any(|&v| v != 0),
                None => {
                    return Err(ctx.err(
                        "training_mode is computed at run time: only inference (training_mode = false) is supported",
                    ))
                }
            };
            if training {
                return Err(ctx.err("training_mode = true is not supported: this engine only runs inference"));
            }
        }
    }
    let mask_dtype = if ctx.opset >= 10 { DType::U8 } else { x.dtype };
    let want_mask = ctx.n_outputs >= 2;
    let mut out = vec![x.clone()];
    if want_mask {
        out.push(out_fact(mask_dtype, x.shape.clone()));
    }
    if !matches!(x.known, Known::Nothing) {
        if !want_mask {
            return Ok(Built::Folded(out));
        }
        if let Some(sizes) = x.known_shape() {
            let ones = Tensor::ones(sizes, mask_dtype, ctx.device).map_err(|e| ctx.err(e.to_string()))?;
            return Ok(Built::Folded(vec![x.clone(), Fact::constant(ones)]));
        }
    }
    let mut ops = Operands::default();
    let src = ops.take(ctx, 0)?;
    let kernel = PassThrough {
        x: src,
        mask: want_mask.then_some(mask_dtype),
    };
    Ok(Built::kernel(kernel, ops.runtime, out))
}

// ---------------------------------------------------------------- Cast

#[derive(Debug)]
struct CastKernel {
    x: Src,
    to: DType,
    to_bool: bool,
}

impl Kernel for CastKernel {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let x = self.x.get(inputs, rc)?;
        let y = if self.to_bool {
            if x.dtype() == DType::U8 {
                x.ne(0u8)?
            } else {
                x.ne(0f64)?
            }
        } else if x.dtype() == self.to {
            x
        } else {
            x.to_dtype(self.to)?
        };
        Ok(vec![y])
    }

    fn keeps_rows(&self, _features: usize) -> bool {
        // The input is f32 (the chain starts at an f32 input).
        self.to == DType::F32 && !self.to_bool && matches!(self.x, Src::Input(0))
    }

    fn label(&self) -> String {
        format!("Cast({:?})", self.to)
    }
}

fn build_cast(ctx: &BuildCtx) -> Result<Built> {
    let x = ctx.input(0)?;
    let (to, to_bool) = if ctx.op == "CastLike" {
        (ctx.input(1)?.dtype, false)
    } else {
        let elem = ctx
            .attrs
            .int("to")?
            .ok_or_else(|| ctx.err("attribute 'to' is required"))?;
        let to = candle_dtype(elem as i32).ok_or_else(|| {
            ctx.err(format!(
                "casting to {} is not supported",
                elem_type_name(elem as i32)
            ))
        })?;
        // BOOL is 9: a cast to bool is `x != 0`, not a truncation.
        (to, elem == 9)
    };
    // Shape arithmetic stays symbolic through integer casts.
    if let Known::Dims(_) = &x.known {
        if is_int(to) && !to_bool && to == DType::I64 {
            return Ok(Built::Folded(vec![x.clone()]));
        }
    }
    if x.dtype == to && !to_bool {
        return build_identity(ctx);
    }
    let mut ops = Operands::default();
    let src = ops.take(ctx, 0)?;
    let out = out_fact(to, x.shape.clone());
    Ok(Built::kernel(
        CastKernel { x: src, to, to_bool },
        ops.runtime,
        vec![out],
    ))
}
