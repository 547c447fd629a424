//! One Q-network, whatever format it came from: the [`QNetwork`] trait that
//! the ONNX plan and the safetensors architectures (`crate::models`) both
//! implement, so a policy set does not care which file a policy came from.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use legible_core::engine::chunks::chunk_rows;
use legible_core::engine::dense::DenseLayer;
use legible_core::error::{Error, Result};
use legible_onnx::fact::Dim;
use legible_onnx::OnnxModel;

pub(crate) use legible_core::engine::chunks::{conv_chunk_rows, forward_in_chunks};

/// What a network takes per row: the state without the batch axis.
///
/// A batch of `B` states is a `[B, ..dims]` tensor of `dtype`. Displays as
/// `F32 [N, 4]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StateSpec {
    /// Element type: f32 for observations, i64 for the integer grids of the
    /// tunnel networks and Q-table states.
    pub dtype: DType,
    /// Per-row shape, batch axis excluded: `[4]` for CartPole, `[4, 84, 84]`
    /// for stacked Atari frames, `[]` for a scalar state index.
    pub dims: Vec<usize>,
}

impl std::fmt::Display for StateSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:?} [N", self.dtype)?;
        for d in &self.dims {
            write!(f, ", {d}")?;
        }
        write!(f, "]")
    }
}

/// A Q-network: states `[B, ...]` in, Q-values out (`[B, A]`, or `[B, H, A]`
/// / `[B, H*A]` for a multi-head network).
pub trait QNetwork: Send + Sync + std::fmt::Debug {
    /// The file it was loaded from, for error messages.
    fn source(&self) -> &Path;
    /// The per-row input [`forward`](Self::forward) checks its states against.
    fn input(&self) -> &StateSpec;
    /// Output dims per row, when the network declares them.
    fn output_dims(&self) -> Option<Vec<usize>>;
    /// Runs the network on states `[B, ..input().dims]`, in chunks of at
    /// most [`chunk_rows`](Self::chunk_rows) rows, on the tensor's device.
    /// Errors if the states do not match [`input`](Self::input) or a kernel
    /// fails.
    fn forward(&self, states: &Tensor) -> Result<Tensor>;
    /// The network as a chain of dense layers (`act(x W + b)`), when that is
    /// all it is: a policy set stacks such chains across policies.
    fn dense_layers(&self) -> Option<Vec<DenseLayer>> {
        None
    }
    /// The most rows `forward` runs in one piece (it splits larger
    /// batches): a caller that builds the rows (a set's views) builds them
    /// a chunk at a time.
    fn chunk_rows(&self) -> usize {
        usize::MAX
    }
}

/// An ONNX model with one input and one output.
#[derive(Debug)]
pub struct OnnxNetwork {
    path: PathBuf,
    model: OnnxModel,
    input: StateSpec,
}

impl OnnxNetwork {
    /// Loads and plans an ONNX file for `device`. Errors
    /// ([`Error::InvalidModel`]) unless the graph has exactly one input and
    /// one output and the input's first axis is the batch (symbolic, or
    /// fixed at some k, run in chunks of k rows) with every other axis fixed.
    pub fn load(path: &Path, device: &Device) -> Result<OnnxNetwork> {
        let model = OnnxModel::load(path, device)?;
        let invalid = |reason: String| Error::InvalidModel {
            path: path.to_path_buf(),
            reason,
        };
        if model.info.inputs.len() != 1 || model.info.outputs.len() != 1 {
            return Err(invalid(format!(
                "a Q-network takes one input and gives one output; this model has {} and {}",
                model.info.inputs.len(),
                model.info.outputs.len()
            )));
        }
        let spec = &model.info.inputs[0];
        let shape = spec.shape.clone().unwrap_or_default();
        let batched = matches!(shape.first(), Some(Dim::Affine { coeff: 1, offset: 0 }));
        // A graph exported with a fixed batch runs any batch in chunks of
        // it (`OnnxModel::forward_rows`), when its output keeps that batch.
        let fixed = model.fixed_batch().is_some();
        if !(batched || fixed) {
            let reason = match shape.first().and_then(|d| d.as_known()) {
                Some(k) => format!(
                    "input '{}' has shape {}: its batch (dimension 0) is fixed at {k} and its output {} \
                     does not keep it, so it cannot run other batch sizes; re-export with a dynamic batch \
                     (torch.onnx.export(..., dynamic_axes={{'{}': {{0: 'batch'}}}}), or dynamic=True)",
                    spec.name,
                    spec.shape_string(),
                    model.info.outputs[0].shape_string(),
                    spec.name
                ),
                None => format!(
                    "input '{}' has shape {}: expected the batch as its first axis",
                    spec.name,
                    spec.shape_string()
                ),
            };
            return Err(invalid(reason));
        }
        let dims = shape[1..]
            .iter()
            .map(|d| match d {
                Dim::Affine { coeff: 0, offset } if *offset > 0 => Ok(*offset as usize),
                _ => Err(invalid(format!(
                    "input '{}' has shape {}: only the batch axis may be symbolic",
                    spec.name,
                    spec.shape_string()
                ))),
            })
            .collect::<Result<Vec<_>>>()?;
        let input = StateSpec {
            dtype: spec.dtype,
            dims,
        };
        Ok(OnnxNetwork {
            path: path.to_path_buf(),
            model,
            input,
        })
    }

    /// The planned ONNX model underneath (graph info, plan), for callers
    /// that need more than Q-values.
    pub fn model(&self) -> &OnnxModel {
        &self.model
    }
}

impl QNetwork for OnnxNetwork {
    fn source(&self) -> &Path {
        &self.path
    }

    fn input(&self) -> &StateSpec {
        &self.input
    }

    fn output_dims(&self) -> Option<Vec<usize>> {
        let shape = self.model.info.outputs[0].shape.as_ref()?;
        shape[1..]
            .iter()
            .map(|d| d.as_known().map(|v| v as usize))
            .collect()
    }

    fn forward(&self, states: &Tensor) -> Result<Tensor> {
        self.model.forward_rows(states)
    }

    fn chunk_rows(&self) -> usize {
        chunk_rows(self.model.plan.row_bytes(), self.model.plan.device())
    }

    fn dense_layers(&self) -> Option<Vec<DenseLayer>> {
        self.model.plan.dense_chain()
    }
}
