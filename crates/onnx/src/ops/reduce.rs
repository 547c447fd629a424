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

pub(crate) use legible_core::logspace::{log1p_rest, log_sum_exp_centred};
