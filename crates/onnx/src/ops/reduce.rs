//! Reductions over axes (`ReduceMean` & co., `ArgMax`/`ArgMin`), running
//! sums (`CumSum`), the softmax family, and normalisations (`LayerNormalization`,
//! `InstanceNormalization`).

mod cumsum;
mod norm;
mod reductions;
mod softmax;

use super::Registry;
use crate::fact::{Dim, Fact, Known};

/// Register the reductions, the softmax family and the normalisations.
pub(crate) fn register(r: &mut Registry) {
    reductions::register(r);
    softmax::register(r);
    norm::register(r);
    cumsum::register(r);
}

/// The shape left after reducing `axes` (sorted, distinct) of `shape`.
pub(crate) fn reduced_shape(shape: &[Dim], axes: &[usize], keepdims: bool) -> Vec<Dim> {
    shape
        .iter()
        .enumerate()
        .filter_map(|(i, &d)| match (axes.contains(&i), keepdims) {
            (false, _) => Some(d),
            (true, true) => Some(Dim::known(1)),
            (true, false) => None,
        })
        .collect()
}

/// Concrete version of `reduced_shape`.
pub(crate) fn reduced_dims(dims: &[usize], axes: &[usize], keepdims: bool) -> Vec<usize> {
    dims.iter()
        .enumerate()
        .filter_map(|(i, &d)| match (axes.contains(&i), keepdims) {
            (false, _) => Some(d),
            (true, true) => Some(1),
            (true, false) => None,
        })
        .collect()
}

/// A fact with the same dtype and shape as `f` and no known value.
pub(crate) fn like(f: &Fact) -> Fact {
    Fact {
        known: Known::Nothing,
        ..f.clone()
    }
}

/// Run-time guard: the input has at least `min_rank` dims (the planner
/// checks shapes, but a kernel must not index past them).
pub(crate) fn check_rank(x: &candle_core::Tensor, min_rank: usize) -> candle_core::Result<()> {
    if x.rank() < min_rank {
        return Err(candle_core::Error::Msg(format!(
            "expected an input of rank >= {min_rank}, got shape {:?}",
            x.dims()
        )));
    }
    Ok(())
}

/// `ln(1 + s)` for `s` = the sum of `exp(c)` over a line's max-subtracted
/// values `c` (one of them 0) but its first maximum: the log-sum-exp of the
/// line less its maximum, with the digits of a sum that `1 + s` would round
/// away. NaN when a value is NaN or no value is 0 (an infinite maximum).
pub(crate) fn log1p_rest(c: impl Iterator<Item = f64>) -> f64 {
    let mut s = 0f64;
    let mut skipped = false;
    let mut nan = false;
    for v in c {
        if v == 0.0 && !skipped {
            skipped = true;
        } else {
            nan |= v.is_nan();
            s += v.exp();
        }
    }
    if !skipped || nan {
        return f64::NAN;
    }
    s.ln_1p()
}

/// `ln(1 + s)` elementwise in candle ops, accurate for tiny `s` (candle has
/// no log1p): `s * ln(u) / (u - 1)` with `u = 1 + s` (Goldberg), and `s`
/// itself where `u` rounds to 1.
pub(crate) fn log1p(s: &candle_core::Tensor) -> candle_core::Result<candle_core::Tensor> {
    let u = (s + 1.0)?;
    let exact = u.eq(1.0)?;
    let ratio = (s * u.log()?)?.div(&(&u - 1.0)?)?;
    exact.where_cond(s, &ratio)
}

/// `ln(sum(exp(c)))` over `axes` (kept) of max-subtracted `c`, in candle
/// ops: `ln_1p` of the sum over all but one maximum (the other maxima count
/// 1 each, exactly); `ln(sum)` where no value is 0 (an infinite maximum).
pub(crate) fn log_sum_exp_centred(
    c: &candle_core::Tensor,
    axes: &[usize],
) -> candle_core::Result<candle_core::Tensor> {
    let at_max = c.eq(0.0)?.to_dtype(c.dtype())?;
    let e = c.exp()?;
    let maxima = at_max.sum_keepdim(axes)?;
    let rest = (e.mul(&(1.0 - &at_max)?)?.sum_keepdim(axes)? + (&maxima - 1.0)?.relu()?)?;
    let plain = e.sum_keepdim(axes)?.log()?;
    maxima.gt(0.0)?.where_cond(&log1p(&rest)?, &plain)
}
