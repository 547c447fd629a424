//! Sliding-window geometry shared by Conv and the pools: attribute parsing
//! (kernel_shape, strides, dilations, pads, auto_pad, ceil_mode) and the
//! output size of each spatial axis as dimension facts, per the ONNX spec.
//! The window itself and its axes (`Window`, `Axis`) live with the host
//! kernels in `legible_core::engine::conv::geometry`.

use super::super::BuildCtx;
use crate::error::Result;
use crate::fact::Dim;
use legible_core::engine::conv::{AutoPad, Window};

/// The largest stride, dilation or pad accepted: far past any real model,
/// small enough that window arithmetic on any accepted size cannot overflow.
const MAX_WINDOW: i64 = 1 << 24;

fn positive(ctx: &BuildCtx, name: &str, v: &[i64], rank: usize) -> Result<Vec<usize>> {
    if v.len() != rank {
        return Err(ctx.err(format!(
            "attribute '{name}' has {} values, expected {rank} (one per spatial axis)",
            v.len()
        )));
    }
    v.iter()
        .map(|&x| {
            if (1..=MAX_WINDOW).contains(&x) {
                Ok(x as usize)
            } else {
                Err(ctx.err(format!(
                    "attribute '{name}' must be in 1..={MAX_WINDOW}, got {v:?}"
                )))
            }
        })
        .collect()
}

/// Lift per-axis values of a 1-D op to the normalised two axes.
fn two(v: &[usize], fill: usize) -> [usize; 2] {
    match v {
        [a] => [fill, *a],
        [a, b] => [*a, *b],
        _ => [fill, fill],
    }
}

/// Parse the window attributes of a node with `rank` spatial axes whose
/// kernel is `kernel` (from `kernel_shape` or the weight's shape).
/// `ceil_mode` is read only for pools.
pub(super) fn parse_window(ctx: &BuildCtx, rank: usize, kernel: &[usize], pool: bool) -> Result<Window> {
    if !(1..=2).contains(&rank) {
        return Err(ctx.err(format!(
            "{rank}-D windows are not supported (only 1-D and 2-D, i.e. inputs of rank 3 or 4)"
        )));
    }
    if kernel.len() != rank || kernel.contains(&0) || kernel.iter().any(|&k| k > MAX_WINDOW as usize) {
        return Err(ctx.err(format!(
            "kernel shape {kernel:?} is invalid for {rank} spatial axes"
        )));
    }
    let ones = vec![1i64; rank];
    let stride = positive(
        ctx,
        "strides",
        &ctx.attrs.ints("strides")?.unwrap_or_else(|| ones.clone()),
        rank,
    )?;
    let dilation = positive(
        ctx,
        "dilations",
        &ctx.attrs.ints("dilations")?.unwrap_or(ones),
        rank,
    )?;
    let auto_pad = match ctx.attrs.string_or("auto_pad", "NOTSET")?.as_str() {
        "NOTSET" | "" => AutoPad::NotSet,
        "SAME_UPPER" => AutoPad::SameUpper,
        "SAME_LOWER" => AutoPad::SameLower,
        "VALID" => AutoPad::Valid,
        other => {
            return Err(ctx.err(format!(
                "auto_pad '{other}' is not one of NOTSET, SAME_UPPER, SAME_LOWER, VALID"
            )))
        }
    };
    let mut pads = [[0usize; 2]; 2];
    if auto_pad == AutoPad::NotSet {
        if let Some(p) = ctx.attrs.ints("pads")? {
            if p.len() != 2 * rank {
                return Err(ctx.err(format!(
                    "attribute 'pads' has {} values, expected {} (begin and end per spatial axis)",
                    p.len(),
                    2 * rank
                )));
            }
            if p.iter().any(|&x| x < 0) {
                return Err(ctx.err(format!("negative pads {p:?} are not supported")));
            }
            if p.iter().any(|&x| x > MAX_WINDOW) {
                return Err(ctx.err(format!("pads {p:?} are out of range (at most {MAX_WINDOW})")));
            }
            let off = 2 - rank;
            for i in 0..rank {
                pads[i + off] = [p[i] as usize, p[i + rank] as usize];
            }
        }
    }
    let ceil_mode = pool && ctx.attrs.int_or("ceil_mode", 0)? != 0;
    Ok(Window {
        rank,
        kernel: two(kernel, 1),
        stride: two(&stride, 1),
        dilation: two(&dilation, 1),
        pads,
        auto_pad,
        ceil_mode,
    })
}

/// Output sizes of the spatial axes of an op with window `w` as dimension
/// facts: exact when the input size is known, `Unknown` otherwise. Errors
/// (kernel larger than a known input) are reported at plan time.
pub(super) fn out_dims(w: &Window, spatial: &[Dim]) -> std::result::Result<Vec<Dim>, String> {
    let off = 2 - w.rank;
    spatial
        .iter()
        .enumerate()
        .map(|(i, d)| match d.as_known() {
            Some(n) if n >= 0 => Ok(Dim::known(w.axis(i + off, n as usize)?.out as i64)),
            _ => Ok(Dim::Unknown),
        })
        .collect()
}
