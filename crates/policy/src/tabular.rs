//! Tabular policies: one Q-table `[S, A]` per policy (the paper's
//! gridworld), stored together as `[S, C, A]` so that a batch of integer
//! states is one row lookup.

use std::path::Path;

use candle_core::{DType, Device, Tensor};

use crate::error::{Error, Result};
use legible_core::arrays;
use legible_core::engine::host;

/// The Q-tables of a [`SetForm::Tabular`](crate::SetForm::Tabular) set,
/// held as one `[S, C, A]` f32 tensor: a batch of integer states is one
/// row lookup.
#[derive(Debug)]
pub struct Tables {
    /// `[S, C, A]`, f32.
    q: Tensor,
    states: usize,
}

impl Tables {
    /// Read one `.npy` table per policy: `(policy name, file)`.
    pub(crate) fn load(files: &[(String, std::path::PathBuf)], device: &Device) -> Result<Tables> {
        let mut tables = Vec::with_capacity(files.len());
        let mut shape: Option<(usize, usize, &str)> = None;
        for (name, path) in files {
            let t = read_table(name, path)?;
            let (s, a) = t.dims2().map_err(|e| Error::tensor("Q-table", e))?;
            match shape {
                Some((s0, a0, first)) if (s0, a0) != (s, a) => {
                    return Err(Error::policy(
                        name,
                        path,
                        format!("Q-table is [{s}, {a}] but policy '{first}' has [{s0}, {a0}]"),
                    ))
                }
                None => shape = Some((s, a, name)),
                _ => {}
            }
            tables.push(t);
        }
        let (states, _, _) = shape.expect("a policy set has at least one policy");
        let q = Tensor::stack(&tables, 1)
            .and_then(|t| t.to_device(device))
            .map_err(|e| Error::tensor("stacking Q-tables", e))?;
        Ok(Tables { q, states })
    }

    /// `S`: the valid states are `0..S`.
    pub fn n_states(&self) -> usize {
        self.states
    }

    /// `A`, the same in every table.
    pub fn n_actions(&self) -> usize {
        self.q.dims()[2]
    }

    /// Q-values `[B, C, A]` for integer states `[B]` or `[B, 1]`.
    pub(crate) fn lookup(&self, states: &Tensor) -> Result<Tensor> {
        let rows = states.elem_count();
        let ok_shape = matches!(states.dims(), [_] | [_, 1]);
        if !ok_shape {
            return Err(Error::input(
                "states",
                format!(
                    "tabular policies take integer states [N] or [N, 1], got {:?}",
                    states.dims()
                ),
            ));
        }
        let idx = index_of(states)?;
        if idx.len() != rows {
            return Err(Error::input("states", "could not read every state index"));
        }
        if let Some((row, &bad)) = idx.iter().enumerate().find(|(_, &s)| s as usize >= self.states) {
            return Err(Error::input(
                "states",
                format!(
                    "state {bad} (row {row}) is outside the table's {} states",
                    self.states
                ),
            ));
        }
        let idx =
            Tensor::new(idx.as_slice(), self.q.device()).map_err(|e| Error::tensor("state indices", e))?;
        self.q
            .index_select(&idx, 0)
            .map_err(|e| Error::tensor("Q-table lookup", e))
    }
}

fn read_table(name: &str, path: &Path) -> Result<Tensor> {
    let arrays = arrays::read(path).map_err(|e| Error::policy(name, path, e.to_string()))?;
    let [(_, t)] = arrays.as_slice() else {
        return Err(Error::policy(
            name,
            path,
            "expected one array (a .npy file) holding the Q-table",
        ));
    };
    if t.rank() != 2 {
        return Err(Error::policy(
            name,
            path,
            format!("a Q-table is [S, A], got {:?}", t.dims()),
        ));
    }
    let t = t.to_dtype(DType::F32).map_err(|e| Error::tensor("Q-table", e))?;
    let v = host::to_f32_vec(&t).map_err(|e| Error::tensor("Q-table", e))?;
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(Error::policy(
            name,
            path,
            format!("entry {i} of the Q-table is not finite"),
        ));
    }
    Ok(t)
}

/// Non-negative integer indices from an integer (or integral float) tensor.
fn index_of(states: &Tensor) -> Result<Vec<u32>> {
    let bad = |reason: String| Error::input("states", reason);
    let flat = states.flatten_all().map_err(|e| Error::tensor("states", e))?;
    let values: Vec<f64> = match states.dtype() {
        DType::I64 => flat
            .to_vec1::<i64>()
            .map(|v| v.into_iter().map(|x| x as f64).collect()),
        DType::U32 => flat
            .to_vec1::<u32>()
            .map(|v| v.into_iter().map(f64::from).collect()),
        DType::U8 => flat
            .to_vec1::<u8>()
            .map(|v| v.into_iter().map(f64::from).collect()),
        _ => flat.to_dtype(DType::F64).and_then(|t| t.to_vec1::<f64>()),
    }
    .map_err(|e| Error::tensor("states", e))?;
    values
        .iter()
        .enumerate()
        .map(|(row, &v)| {
            if v >= 0.0 && v.fract() == 0.0 && v < u32::MAX as f64 {
                Ok(v as u32)
            } else {
                Err(bad(format!("state {v} (row {row}) is not a table index")))
            }
        })
        .collect()
}
