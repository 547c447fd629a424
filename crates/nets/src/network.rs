//! One Q-network, whatever format it came from: the [`QNetwork`] trait that
//! the ONNX plan and the safetensors architectures (`crate::models`) both
//! implement, so a policy set does not care which file a policy came from.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use crate::error::{Error, Result};
use legible_core::engine::chunks::chunk_rows;
use legible_core::engine::dense::DenseLayer;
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

/// How the rows of a batch are laid out against a [`StateSpec`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// Rows are `..dims` exactly.
    AsIs,
    /// Rows are image frames `[H, W, C]` of a `[C, H, W]` spec, as
    /// gymnasium image environments give them; they are transposed to
    /// `[C, H, W]` before the network runs.
    ChannelsLast,
}

impl StateSpec {
    /// An f32 state of shape `dims` per row: what every safetensors
    /// architecture takes.
    pub fn f32(dims: Vec<usize>) -> StateSpec {
        StateSpec {
            dtype: DType::F32,
            dims,
        }
    }

    /// Whether the spec is an image frame `[C, H, W]` (3-D, f32), which
    /// also takes its rows channel-last.
    pub fn is_frame(&self) -> bool {
        self.dtype == DType::F32 && self.dims.len() == 3
    }

    /// How rows of shape `row` (batch axis excluded) match this spec, or
    /// `None` when they do not. Follows SB3's `maybe_transpose`: a row that
    /// matches the spec as it is is taken as it is (so when both layouts
    /// fit, e.g. square frames with C == H == W, the row is read
    /// channel-first), else a frame's `[H, W, C]` is taken channel-last.
    pub fn layout_of(&self, row: &[usize]) -> Option<Layout> {
        if row == self.dims.as_slice() {
            return Some(Layout::AsIs);
        }
        match (self.is_frame(), row) {
            (true, [h, w, c]) if [*c, *h, *w] == self.dims[..] => Some(Layout::ChannelsLast),
            _ => None,
        }
    }

    /// A batch `[B, ..row]` this spec takes, in its own layout: as given,
    /// or channel-last frames transposed to `[B, C, H, W]`. Errors
    /// ([`legible_core::Error::Input`]) on another dtype or shape.
    pub fn adapt(&self, states: &Tensor) -> Result<Tensor> {
        let layout = match states.dims().split_first() {
            Some((_, row)) if states.dtype() == self.dtype => self.layout_of(row),
            _ => None,
        };
        match layout {
            Some(Layout::AsIs) => Ok(states.clone()),
            Some(Layout::ChannelsLast) => states
                .permute((0, 3, 1, 2))
                .and_then(|t| t.contiguous())
                .map_err(|e| Error::tensor("transposing channel-last frames", e)),
            None => Err(Error::input(
                "states",
                format!(
                    "expected {self}{}, got {:?} {:?}",
                    self.channels_last_text(),
                    states.dtype(),
                    states.dims()
                ),
            )),
        }
    }

    /// `" (or channel-last [N, H, W, C])"` for a frame, else empty: the
    /// tail of a shape error.
    pub fn channels_last_text(&self) -> String {
        match (self.is_frame(), self.dims.as_slice()) {
            (true, [c, h, w]) => format!(" (or channel-last [N, {h}, {w}, {c}])"),
            _ => String::new(),
        }
    }
}

/// What a network's [`QNetwork::forward`] gives per action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outputs {
    /// Q-values `Q(s, a)`: a Q-network (DQN, QR-DQN, a Q-table).
    QValues,
    /// `log pi(a | s)` of an actor-critic policy (PPO, A2C, an ONNX
    /// export of logits through [`LogitsNetwork`]): the soft-Q view's
    /// `Q = temperature * log pi` at the policy's own temperature, 1. A
    /// Boltzmann observer at `tau` over them gives `softmax(logits / tau)`,
    /// the policy's own distribution at `tau = 1`.
    LogProbs,
}

impl Outputs {
    /// `"Q-values"` or `"log-probabilities"`, for messages.
    pub fn describe(self) -> &'static str {
        match self {
            Outputs::QValues => "Q-values",
            Outputs::LogProbs => "log-probabilities",
        }
    }
}

/// A Q-network: states `[B, ...]` in, Q-values out (`[B, A]`, or `[B, H, A]`
/// / `[B, H*A]` for a multi-head network); for an actor-critic policy, its
/// log-probabilities in place of Q ([`Outputs::LogProbs`]) and its value
/// head's `V(s)` ([`Self::values`]).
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
    /// What [`forward`](Self::forward) gives: Q-values, or an actor-critic
    /// policy's log-probabilities.
    fn outputs(&self) -> Outputs {
        Outputs::QValues
    }
    /// The value head's `V(s)`, `[B]`, for states as [`forward`](Self::forward)
    /// takes them; `None` for a network without one (a Q-network).
    fn values(&self, _states: &Tensor) -> Result<Option<Tensor>> {
        Ok(None)
    }
    /// Whether [`values`](Self::values) gives `Some`: the network has a
    /// value head.
    fn has_values(&self) -> bool {
        false
    }
}

/// A network whose states are first normalised as SB3's `VecNormalize`
/// normalised them in training (`vecnormalize.pkl`: mean, variance,
/// epsilon, clip), so that raw observations give the answers the policy
/// was trained to give. Never stacked (its first layer reads normalised
/// states).
#[derive(Debug)]
pub struct NormalizedNetwork {
    inner: Box<dyn QNetwork>,
    norm: legible_torch::ObsNormalization,
    file: PathBuf,
}

impl NormalizedNetwork {
    /// `inner` behind the statistics of `file` (a `vecnormalize.pkl`).
    /// Errors name both files: an unreadable or malformed pickle
    /// ([`legible_torch::read_vecnormalize`]), statistics whose shape does
    /// not fit the network's input, or a network that does not take f32
    /// states.
    pub fn load(inner: Box<dyn QNetwork>, file: &Path) -> Result<NormalizedNetwork> {
        let norm = legible_torch::read_vecnormalize(file)?;
        let input = inner.input();
        let per_row: usize = input.dims.iter().product();
        let stats: usize = norm.shape.iter().product();
        if input.dtype != DType::F32 || stats != per_row {
            return Err(Error::invalid_model(inner.source(), format!(
                    "{} normalises observations of shape {:?} ({stats} values) but the network takes {input}: \
                     is it the VecNormalize this policy was trained with?",
                    file.display(),
                    norm.shape
                ),
            ));
        }
        Ok(NormalizedNetwork {
            inner,
            norm,
            file: file.to_path_buf(),
        })
    }

    /// The statistics file.
    pub fn statistics(&self) -> &Path {
        &self.file
    }

    fn normalize(&self, states: &Tensor) -> Result<Tensor> {
        // In the network's own layout (channel-last frames transposed first).
        let states = self.inner.input().adapt(states)?;
        let dims = states.dims().to_vec();
        let mut x: Vec<f32> = states
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| Error::tensor("states to normalise", e))?;
        self.norm.apply(&mut x);
        Tensor::from_vec(x, dims, states.device()).map_err(|e| Error::tensor("normalised states", e))
    }
}

impl QNetwork for NormalizedNetwork {
    fn source(&self) -> &Path {
        self.inner.source()
    }

    fn input(&self) -> &StateSpec {
        self.inner.input()
    }

    fn output_dims(&self) -> Option<Vec<usize>> {
        self.inner.output_dims()
    }

    fn forward(&self, states: &Tensor) -> Result<Tensor> {
        self.inner.forward(&self.normalize(states)?)
    }

    fn chunk_rows(&self) -> usize {
        self.inner.chunk_rows()
    }

    fn outputs(&self) -> Outputs {
        self.inner.outputs()
    }

    fn values(&self, states: &Tensor) -> Result<Option<Tensor>> {
        self.inner.values(&self.normalize(states)?)
    }

    fn has_values(&self) -> bool {
        self.inner.has_values()
    }
}

/// A network whose output is a policy's logits (an ONNX export of an
/// actor): its [`forward`](QNetwork::forward) gives `log_softmax(logits)`,
/// [`Outputs::LogProbs`]. No value head.
#[derive(Debug)]
pub struct LogitsNetwork(
    /// The network whose output is the logits `[B, A]`.
    pub Box<dyn QNetwork>,
);

impl QNetwork for LogitsNetwork {
    fn source(&self) -> &Path {
        self.0.source()
    }

    fn input(&self) -> &StateSpec {
        self.0.input()
    }

    fn output_dims(&self) -> Option<Vec<usize>> {
        self.0.output_dims()
    }

    fn forward(&self, states: &Tensor) -> Result<Tensor> {
        let logits = self.0.forward(states)?;
        if logits.rank() != 2 {
            return Err(Error::invalid_model(
                self.source(),
                format!(
                    "a policy's logits are [B, A], this network gives {:?}",
                    logits.dims()
                ),
            ));
        }
        candle_nn::ops::log_softmax(&logits, candle_core::D::Minus1).map_err(|e| {
            Error::tensor(
                format!("log_softmax of the logits of {}", self.source().display()),
                e,
            )
        })
    }

    fn chunk_rows(&self) -> usize {
        self.0.chunk_rows()
    }

    fn outputs(&self) -> Outputs {
        Outputs::LogProbs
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
    /// ([`legible_core::Error::InvalidModel`]) unless the graph has exactly one input and
    /// one output and the input's first axis is the batch (symbolic, or
    /// fixed at some k, run in chunks of k rows) with every other axis fixed.
    pub fn load(path: &Path, device: &Device) -> Result<OnnxNetwork> {
        let model = OnnxModel::load(path, device)?;
        let invalid = |reason: String| Error::invalid_model(path, reason);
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
        Ok(self.model.forward_rows(states)?)
    }

    fn chunk_rows(&self) -> usize {
        chunk_rows(self.model.plan.row_bytes(), self.model.plan.device())
    }

    fn dense_layers(&self) -> Option<Vec<DenseLayer>> {
        self.model.plan.dense_chain()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(dims: &[usize]) -> StateSpec {
        StateSpec::f32(dims.to_vec())
    }

    #[test]
    fn frames_take_either_layout_and_channel_first_wins_a_tie() {
        let s = spec(&[4, 44, 36]);
        assert_eq!(s.layout_of(&[4, 44, 36]), Some(Layout::AsIs));
        assert_eq!(s.layout_of(&[44, 36, 4]), Some(Layout::ChannelsLast));
        assert_eq!(s.layout_of(&[36, 44, 4]), None);
        // C == H: the two layouts differ in W's place, still unambiguous.
        let s = spec(&[4, 4, 6]);
        assert_eq!(s.layout_of(&[4, 6, 4]), Some(Layout::ChannelsLast));
        assert_eq!(s.layout_of(&[4, 4, 6]), Some(Layout::AsIs));
        // Both fit only when C == H == W: read as given, as SB3 does.
        assert_eq!(spec(&[3, 3, 3]).layout_of(&[3, 3, 3]), Some(Layout::AsIs));
        // Not a frame: a vector or an integer grid takes its one layout.
        assert_eq!(spec(&[4]).layout_of(&[4]), Some(Layout::AsIs));
        let grid = StateSpec {
            dtype: DType::I64,
            dims: vec![3, 12, 20],
        };
        assert_eq!(grid.layout_of(&[12, 20, 3]), None);
    }

    #[test]
    fn adapt_transposes_channel_last_frames() {
        let s = spec(&[2, 3, 4]);
        let chw = Tensor::arange(0f32, 48., &Device::Cpu)
            .unwrap()
            .reshape((2, 2, 3, 4))
            .unwrap();
        let hwc = chw.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap();
        let back = s.adapt(&hwc).unwrap();
        assert_eq!(back.dims(), [2, 2, 3, 4]);
        assert_eq!(
            back.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            chw.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
        assert!(s.adapt(&chw.narrow(3, 0, 3).unwrap()).is_err());
    }
}
