//! One Q-network, whatever format it came from: the [`QNetwork`] trait that
//! the ONNX plan and the safetensors architectures (`crate::models`) both
//! implement, so a policy set does not care which file a policy came from.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use crate::engine::dense::DenseLayer;
use crate::engine::threads;
use crate::error::{Error, Result};
use crate::onnx::fact::Dim;
use crate::onnx::OnnxModel;

/// What a network takes per row: the state without the batch axis.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StateSpec {
    pub dtype: DType,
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
    fn input(&self) -> &StateSpec;
    /// Output dims per row, when the network declares them.
    fn output_dims(&self) -> Option<Vec<usize>>;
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

/// Bytes of the largest per-batch intermediate that a chunk of rows may
/// take (an eighth of a 2 MiB L2: the layer's own buffers, im2col for a
/// convolution, need the rest), but never fewer than `MIN_CHUNK_ROWS`
/// rows, below which per-call costs dominate. `LEGIBLE_CHUNK_BYTES`
/// overrides it (0: never split a batch).
const CHUNK_BYTES: usize = 256 << 10;
const MIN_CHUNK_ROWS: usize = 16;

fn chunk_rows(row_bytes: Option<usize>, device: &Device) -> usize {
    static BUDGET: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    let budget = *BUDGET.get_or_init(|| {
        std::env::var("LEGIBLE_CHUNK_BYTES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(CHUNK_BYTES)
    });
    match row_bytes {
        Some(b) if b > 0 && budget > 0 && device.is_cpu() => (budget / b).max(MIN_CHUNK_ROWS),
        _ => usize::MAX,
    }
}

/// Run `run` over `states` in chunks of at most `chunk` rows (one call
/// when they fit). Rows of a Q-network are independent, so cache-sized
/// chunks give the same Q-values while each layer's output is still in L2
/// when the next layer reads it.
///
/// With more than one thread allowed (`engine::threads`), the chunks run
/// on several threads at once: they share nothing but the weights.
pub fn forward_in_chunks(
    states: &Tensor,
    chunk: usize,
    run: impl Fn(Tensor) -> Result<Tensor> + Sync,
) -> Result<Tensor> {
    let rows = states.dims().first().copied().unwrap_or(0);
    if rows <= chunk {
        return run(states.clone());
    }
    let n_chunks = rows.div_ceil(chunk);
    let size = rows.div_ceil(n_chunks);
    let n_chunks = rows.div_ceil(size);
    // A chunk is at least MIN_CHUNK_ROWS rows of a network big enough to
    // need chunking: always worth a thread.
    let parts = threads::map_parts(n_chunks, usize::MAX, |i| {
        let start = i * size;
        let part = states
            .narrow(0, start, size.min(rows - start))
            .map_err(|e| Error::tensor("splitting the batch", e))?;
        run(part)
    })
    .into_iter()
    .collect::<Result<Vec<_>>>()?;
    Tensor::cat(&parts, 0).map_err(|e| Error::tensor("joining the batch", e))
}

/// Rows per chunk for a network whose intermediates are not known (the
/// safetensors convolutional architectures): `MIN_CHUNK_ROWS`, the size
/// from which their per-row cost stops falling. 0 in `LEGIBLE_CHUNK_BYTES`
/// turns this off as well.
pub fn conv_chunk_rows(device: &Device) -> usize {
    match chunk_rows(Some(usize::MAX), device) {
        usize::MAX => usize::MAX,
        _ => MIN_CHUNK_ROWS,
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
        // A model exported with a fixed batch of 1 still serves one state.
        let fixed_one = matches!(shape.first(), Some(Dim::Affine { coeff: 0, offset: 1 }));
        if !(batched || fixed_one) {
            return Err(invalid(format!(
                "input '{}' has shape {}: expected the batch as its first axis",
                spec.name,
                spec.shape_string()
            )));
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
        let chunk = chunk_rows(self.model.plan.row_bytes(), states.device());
        forward_in_chunks(states, chunk, |part| Ok(self.model.run(&[part])?.swap_remove(0)))
    }

    fn chunk_rows(&self) -> usize {
        chunk_rows(self.model.plan.row_bytes(), self.model.plan.device())
    }

    fn dense_layers(&self) -> Option<Vec<DenseLayer>> {
        self.model.plan.dense_chain()
    }
}
