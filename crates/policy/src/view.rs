//! Per-policy views of the state, for one network shared by every policy:
//! the paper's tunnel, where policy `c` sees the cells of color `c`, the
//! obstacles and the agent. The set applies all `C` views to a batch of `B`
//! states and runs the network once over the `B * C` rows.

use candle_core::{DType, Device, Tensor};

use super::config::ViewConfig;
use super::network::StateSpec;
use crate::error::{Error, Result};
use legible_core::engine::host;

/// One policy's view of the state in a
/// [`SetForm::Shared`](crate::SetForm::Shared) set, from its `view` table,
/// checked at load: remap values, then keep some indices of one axis.
#[derive(Debug, Clone)]
pub struct View {
    remap: Vec<[i64; 2]>,
    /// `(axis counted without the batch axis, indices)`.
    select: Option<(usize, Tensor)>,
}

impl View {
    /// Check `cfg` against the state it will see; `Ok((view, dims the view
    /// gives per row))`, or the reason it does not fit.
    pub(crate) fn new(
        cfg: &ViewConfig,
        state: &StateSpec,
        device: &Device,
    ) -> std::result::Result<(View, Vec<usize>), String> {
        let mut dims = state.dims.clone();
        let remap = cfg.remap.clone().unwrap_or_default();
        if !remap.is_empty() && state.dtype.is_float() {
            for [from, to] in &remap {
                let exact = |v: i64| (v as f32) as i64 == v;
                if !exact(*from) || !exact(*to) {
                    return Err(format!(
                        "remap value {from} or {to} is not exact in {:?}",
                        state.dtype
                    ));
                }
            }
        }
        if let Some(i) = (1..remap.len()).find(|&i| remap[..i].iter().any(|p| p[0] == remap[i][0])) {
            return Err(format!(
                "remap maps {} twice: each value may be remapped once",
                remap[i][0]
            ));
        }
        let select = match (cfg.axis, &cfg.select) {
            (None, None) => None,
            (Some(_), None) => return Err("`axis` without `select`".to_string()),
            (axis, Some(indices)) => {
                let axis = axis.unwrap_or(1);
                if axis == 0 || axis > dims.len() {
                    return Err(format!(
                        "axis {axis} is not a state axis: the state is {state} and axis 0 is the batch"
                    ));
                }
                let size = dims[axis - 1];
                if let Some(bad) = indices.iter().find(|&&i| i >= size) {
                    return Err(format!(
                        "select index {bad} is out of range for axis {axis} of size {size}"
                    ));
                }
                if indices.is_empty() {
                    return Err("`select` is empty".to_string());
                }
                dims[axis - 1] = indices.len();
                let idx: Vec<u32> = indices.iter().map(|&i| i as u32).collect();
                let t = Tensor::new(idx.as_slice(), device).map_err(|e| e.to_string())?;
                Some((axis, t))
            }
        };
        Ok((View { remap, select }, dims))
    }

    /// The indices, when the view only selects along the axis right after
    /// the batch: several such views are one `index_select` of all their
    /// indices (the set's batched pass).
    pub(crate) fn first_axis_select(&self) -> Option<&Tensor> {
        match &self.select {
            Some((1, idx)) if self.remap.is_empty() => Some(idx),
            _ => None,
        }
    }

    /// Apply the view to states `[B, ...]`.
    pub(crate) fn apply(&self, states: &Tensor) -> Result<Tensor> {
        let ctx = |e| Error::tensor("applying a policy view", e);
        let mut x = if self.remap.is_empty() {
            states.clone()
        } else {
            remap(states, &self.remap).map_err(ctx)?
        };
        if let Some((axis, idx)) = &self.select {
            x = x.index_select(idx, *axis).map_err(ctx)?;
        }
        Ok(x)
    }
}

fn remap(states: &Tensor, pairs: &[[i64; 2]]) -> candle_core::Result<Tensor> {
    // The common case, an i64 grid on the host: one pass.
    if states.dtype() == DType::I64 && host::is_host(states.device()) {
        let mut v = states.flatten_all()?.to_vec1::<i64>()?;
        for x in v.iter_mut() {
            if let Some([_, to]) = pairs.iter().find(|[from, _]| from == x) {
                *x = *to;
            }
        }
        return Tensor::from_vec(v, states.dims(), states.device());
    }
    // Elsewhere, tensor ops on the states' device. Every comparison reads
    // the original values, so pairs do not chain (`[[1, 2], [2, 3]]` maps
    // 1 to 2, not to 3).
    let mut out = states.clone();
    for [from, to] in pairs {
        let from_t = Tensor::new(*from as f64, states.device())?.to_dtype(states.dtype())?;
        let to_t = Tensor::new(*to as f64, states.device())?
            .to_dtype(states.dtype())?
            .broadcast_as(states.dims())?;
        let mask = states.broadcast_eq(&from_t)?;
        out = mask.where_cond(&to_t, &out)?;
    }
    Ok(out)
}
