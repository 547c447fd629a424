//! Q-network architectures for weights that come as safetensors (or as a
//! PyTorch state dict converted by `legible convert`): a small serde spec
//! per architecture, candle-nn modules built with `new(cfg, vb)`, and the
//! state-dict key names PyTorch writes (`network.0.weight`, ...).
//!
//! The spec sits in the policy set file as `arch = { kind = "mlp", ... }`:
//!
//! | `kind` | module | input | keys (defaults) |
//! |---|---|---|---|
//! | `mlp` | [`mlp`] | f32 `[N, input]` | `network.0/2/4` (CleanRL), `prefix = "q_net.q_net"` for SB3 |
//! | `nature_cnn` | [`nature_cnn`] | f32 `[N, 4, 84, 84]` | `network.0/2/4/7/9` (CleanRL) or `layout = "sb3"` |
//! | `dueling` | [`dueling`] | f32 `[N, input]` | `trunk.0`, `value`, `advantage` |
//! | `actor_critic` | [`actor_critic`] | f32 `[N, ..input]` | SB3 `ActorCriticPolicy` (`layout = "sb3"`) or CleanRL `ppo.py` / `ppo_atari.py` |
//! | `tunnel` | [`tunnel`] | i64 `[N, 3, 12, 20]` | `row_emb`, `col_emb`, `type_emb.k`, `phi.*`, `psi.*` |
//!
//! Weights may be f32, f16 or bf16 in the file; they are converted to f32
//! on load. A tensor the spec needs that the file lacks, or that has
//! another shape, is an error naming the key (and both shapes); extra
//! tensors in the file (an SB3 target network, optimiser state) are
//! ignored.

pub mod actor_critic;
pub mod dueling;
mod header;
pub(crate) mod layers;
pub mod mlp;
pub mod nature_cnn;
pub mod paper_tunnel;
pub(crate) mod patch_conv;
pub mod tunnel;

use std::path::{Path, PathBuf};

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Module, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::network::{conv_chunk_rows, forward_in_chunks, Outputs, QNetwork, StateSpec};
use legible_core::engine::dense::DenseLayer;

/// Which architecture a safetensors file holds, with its sizes: the
/// `arch = { kind = "...", ... }` table of a policy set file (unknown kinds
/// and unknown fields are refused).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ArchSpec {
    /// `kind = "mlp"`: an MLP over f32 `[N, input]` ([`mlp`]).
    Mlp(mlp::MlpConfig),
    /// `kind = "nature_cnn"`: the Atari DQN network over f32 frames
    /// `[N, channels, height, width]` ([`nature_cnn`]).
    NatureCnn(nature_cnn::NatureCnnConfig),
    /// `kind = "dueling"`: a dueling MLP over f32 `[N, input]` ([`dueling`]).
    Dueling(dueling::DuelingConfig),
    /// `kind = "actor_critic"`: a PPO / A2C policy over f32 `[N, ..input]`,
    /// its log-probabilities in place of Q and a value head ([`actor_critic`]).
    ActorCritic(actor_critic::ActorCriticConfig),
    /// `kind = "tunnel"`: the embedding + shared-conv network over i64
    /// `[N, matrices, rows, cols]` cells ([`tunnel`]).
    Tunnel(tunnel::TunnelConfig),
    /// `kind = "paper_tunnel"`: the paper's tunnel Q-network over 0/1 i64
    /// `[N, matrices, width, sight]` ([`paper_tunnel`]).
    PaperTunnel(paper_tunnel::PaperTunnelConfig),
}

/// What a safetensors architecture provides. Each architecture is one file
/// whose config type implements this trait; registering it is a variant of
/// [`ArchSpec`] (its serde `kind`) and an arm of [`ArchSpec::architecture`],
/// the one place the enum is matched.
pub trait Architecture {
    /// The per-row input the network takes.
    fn input(&self) -> StateSpec;
    /// A, the Q-values per row.
    fn actions(&self) -> usize;
    /// Whether the network is convolutional: a set runs it in the
    /// cache-sized chunks of [`conv_chunk_rows`] instead of whole batches.
    fn convolutional(&self) -> bool {
        false
    }
    /// Whether the module's output is `[N, A + 1]`: `A` log-probabilities
    /// of an actor-critic policy, then its value `V(s)`.
    fn value_head(&self) -> bool {
        false
    }
    /// The network built from `vb` (PyTorch's key names), frozen onto the
    /// engine's host kernels when `host_kernels` (the CPU at inference).
    fn build(&self, vb: VarBuilder, host_kernels: bool) -> candle_core::Result<BuiltNetwork>;
}

/// What [`Architecture::build`] makes.
pub struct BuiltNetwork {
    /// The forward pass, states in, Q-values `[N, A]` out.
    pub module: Box<dyn Module + Send + Sync>,
    /// The network as a chain of dense layers, when it is one (an MLP): what
    /// a policy set stacks across policies.
    pub dense: Option<Vec<DenseLayer>>,
}

impl BuiltNetwork {
    /// `net`, a network a set cannot stack, first frozen onto the engine's
    /// host kernels by `freeze` when `host_kernels`.
    pub fn frozen<N: Module + Send + Sync + 'static>(
        net: N,
        host_kernels: bool,
        freeze: impl FnOnce(&N) -> candle_core::Result<()>,
    ) -> candle_core::Result<BuiltNetwork> {
        if host_kernels {
            freeze(&net)?;
        }
        Ok(BuiltNetwork {
            module: Box::new(net),
            dense: None,
        })
    }
}

impl ArchSpec {
    /// The architecture behind the spec: the registry of `kind`s.
    pub fn architecture(&self) -> &dyn Architecture {
        match self {
            ArchSpec::Mlp(c) => c,
            ArchSpec::NatureCnn(c) => c,
            ArchSpec::Dueling(c) => c,
            ArchSpec::ActorCritic(c) => c,
            ArchSpec::Tunnel(c) => c,
            ArchSpec::PaperTunnel(c) => c,
        }
    }

    /// The per-row input the architecture takes.
    pub fn input(&self) -> StateSpec {
        self.architecture().input()
    }

    /// `A`, the width of the network's output `[N, A]`.
    pub fn actions(&self) -> usize {
        self.architecture().actions()
    }

    /// A spec written as a set file's inline table (`{ kind = "mlp", input
    /// = 4, actions = 2 }`), or TOML's reason it is not one.
    pub fn parse_inline(text: &str) -> std::result::Result<ArchSpec, String> {
        #[derive(Deserialize)]
        struct Entry {
            arch: ArchSpec,
        }
        toml::from_str::<Entry>(&format!("arch = {text}"))
            .map(|e| e.arch)
            .map_err(|e| e.message().to_string())
    }
}

/// Where a network's tensors are: a memory-mapped safetensors file, or
/// tensors read out of a PyTorch checkpoint.
pub enum Store {
    /// A `.safetensors` file, mapped.
    Mapped(MmapedSafetensors),
    /// Tensors by name, already on the CPU in their file's dtype.
    Memory(std::collections::HashMap<String, Tensor>),
}

impl Store {
    fn shape(&self, name: &str) -> Option<Vec<usize>> {
        match self {
            Store::Mapped(f) => f.get(name).ok().map(|v| v.shape().to_vec()),
            Store::Memory(m) => m.get(name).map(|t| t.dims().to_vec()),
        }
    }

    fn load(&self, name: &str, dev: &Device) -> candle_core::Result<Tensor> {
        match self {
            Store::Mapped(f) => f.load(name, dev),
            Store::Memory(m) => m
                .get(name)
                .ok_or_else(|| candle_core::Error::Msg(format!("no tensor `{name}`")))?
                .to_device(dev),
        }
    }

    /// Every tensor's name and shape, sorted by name.
    pub(crate) fn shapes(&self) -> Vec<(String, Vec<usize>)> {
        let mut v: Vec<(String, Vec<usize>)> = match self {
            Store::Mapped(f) => f
                .tensors()
                .into_iter()
                .map(|(k, v)| (k, v.shape().to_vec()))
                .collect(),
            Store::Memory(m) => m.iter().map(|(k, t)| (k.clone(), t.dims().to_vec())).collect(),
        };
        v.sort();
        v
    }
}

/// The file's tensors behind candle's `VarBuilder`, with errors that name
/// the key and, for a shape mismatch, both shapes.
struct Weights {
    file: Store,
    /// Sorted, for the missing-key message.
    keys: Vec<String>,
}

impl Weights {
    fn missing(&self, name: &str) -> candle_core::Error {
        const SHOWN: usize = 8;
        let mut list = self
            .keys
            .iter()
            .take(SHOWN)
            .cloned()
            .collect::<Vec<_>>()
            .join(", ");
        if self.keys.len() > SHOWN {
            list.push_str(", ...");
        }
        candle_core::Error::Msg(format!(
            "tensor `{name}` is not in the file (check the spec's prefix or layout); \
             the file holds {} tensors: {list}",
            self.keys.len()
        ))
    }
}

impl SimpleBackend for Weights {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let shape = self.file.shape(name).ok_or_else(|| self.missing(name))?;
        if shape != s.dims() {
            return Err(candle_core::Error::Msg(format!(
                "tensor `{name}` has shape {shape:?} in the file but the spec needs {:?}",
                s.dims()
            )));
        }
        self.file.load(name, dev)?.to_dtype(dtype)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        if !self.contains_tensor(name) {
            return Err(self.missing(name));
        }
        self.file.load(name, dev)?.to_dtype(dtype)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.file.shape(name).is_some()
    }
}

/// A candle error's message without the backtrace `RUST_BACKTRACE` adds
/// or the path our own error names already.
pub(crate) fn message(e: candle_core::Error) -> String {
    match e {
        candle_core::Error::WithBacktrace { inner, .. } | candle_core::Error::WithPath { inner, .. } => {
            message(*inner)
        }
        e => e.to_string(),
    }
}

/// A network built from a spec and a (memory-mapped) safetensors file: the
/// [`QNetwork`] for the `.safetensors` entries of a policy set. On the CPU
/// it runs the engine's host kernels (the weights are frozen at load time);
/// an MLP also offers its [`dense_layers`](QNetwork::dense_layers) for
/// stacking.
pub struct SafetensorsNetwork {
    path: PathBuf,
    device: Device,
    spec: ArchSpec,
    input: StateSpec,
    module: Box<dyn Module + Send + Sync>,
    dense: Option<Vec<DenseLayer>>,
    /// Multiply-adds per state where known: an MLP's weights (a conv net's
    /// are not counted, so its batch split keeps the row rule).
    macs_per_row: Option<usize>,
    /// An actor-critic policy: the module's last output column is `V(s)`.
    value_head: bool,
}

impl std::fmt::Debug for SafetensorsNetwork {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SafetensorsNetwork")
            .field("path", &self.path)
            .field("spec", &self.spec)
            .finish()
    }
}

impl SafetensorsNetwork {
    /// Memory-map `path` and build `spec` from it on `device`. Errors name
    /// the file and, for a missing or misshapen tensor, its key.
    pub fn load(path: &Path, spec: &ArchSpec, device: &Device) -> Result<SafetensorsNetwork> {
        Self::build(path, Self::map(path)?, spec, device)
    }

    /// The safetensors file at `path`, mapped: its tensors and metadata.
    pub(crate) fn map(path: &Path) -> Result<Store> {
        std::fs::metadata(path).map_err(|source| Error::io(path, source))?;
        // A regular file whose header names each tensor once (`header`).
        header::check(path)?;
        // SAFETY: the file is mapped read-only; like every mmap it must not
        // be truncated while the network is alive, which the README says.
        let file = unsafe { MmapedSafetensors::new(path) }.map_err(|e| {
            Error::invalid_model(path, format!("not a readable safetensors file: {}", message(e)))
        })?;
        Ok(Store::Mapped(file))
    }

    /// Build `spec` from `store`'s tensors; `path` names the file in errors.
    pub(crate) fn build(
        path: &Path,
        store: Store,
        spec: &ArchSpec,
        device: &Device,
    ) -> Result<SafetensorsNetwork> {
        let invalid = |reason: String| Error::invalid_model(path, reason);
        let keys: Vec<String> = store.shapes().into_iter().map(|(k, _)| k).collect();
        let vb = VarBuilder::from_backend(
            Box::new(Weights { file: store, keys }),
            DType::F32,
            device.clone(),
        );
        let bad = |e| invalid(message(e));
        let host_kernels = legible_core::engine::host::is_host(device);
        let BuiltNetwork { module, dense } = spec.architecture().build(vb, host_kernels).map_err(bad)?;
        Ok(SafetensorsNetwork {
            value_head: spec.architecture().value_head(),
            device: device.clone(),
            path: path.to_path_buf(),
            input: spec.input(),
            spec: spec.clone(),
            module,
            macs_per_row: dense
                .as_ref()
                .map(|layers| layers.iter().map(|l| l.in_features() * l.out_features()).sum()),
            dense,
        })
    }

    /// The architecture it was built from.
    pub fn spec(&self) -> &ArchSpec {
        &self.spec
    }
}

impl QNetwork for SafetensorsNetwork {
    fn source(&self) -> &Path {
        &self.path
    }

    fn input(&self) -> &StateSpec {
        &self.input
    }

    fn output_dims(&self) -> Option<Vec<usize>> {
        Some(vec![self.spec.actions()])
    }

    fn forward(&self, states: &Tensor) -> Result<Tensor> {
        let out = self.run(states)?;
        if !self.value_head {
            return Ok(out);
        }
        out.narrow(1, 0, self.spec.actions())
            .and_then(|t| t.contiguous())
            .map_err(|e| Error::tensor(format!("log-probabilities of {}", self.path.display()), e))
    }

    fn values(&self, states: &Tensor) -> Result<Option<Tensor>> {
        if !self.value_head {
            return Ok(None);
        }
        let out = self.run(states)?;
        out.narrow(1, self.spec.actions(), 1)
            .and_then(|t| t.squeeze(1))
            .map(Some)
            .map_err(|e| Error::tensor(format!("values of {}", self.path.display()), e))
    }

    fn has_values(&self) -> bool {
        self.value_head
    }

    fn outputs(&self) -> Outputs {
        if self.value_head {
            Outputs::LogProbs
        } else {
            Outputs::QValues
        }
    }

    fn dense_layers(&self) -> Option<Vec<DenseLayer>> {
        self.dense.clone()
    }

    fn chunk_rows(&self) -> usize {
        self.chunk_rows_on(&self.device)
    }
}

impl SafetensorsNetwork {
    /// The module on `states`: `[N, A]`, or `[N, A + 1]` with a value head.
    fn run(&self, states: &Tensor) -> Result<Tensor> {
        let states = &self.input.adapt(states)?;
        forward_in_chunks(
            states,
            self.chunk_rows_on(states.device()),
            self.macs_per_row,
            |part| {
                self.module
                    .forward(&part)
                    .map_err(|e| Error::tensor(format!("running {}", self.path.display()), e))
            },
        )
    }

    fn chunk_rows_on(&self, device: &Device) -> usize {
        // Convolutions: per-row cost stops falling at a few rows and rises
        // once a batch's activations leave the cache.
        if self.spec.architecture().convolutional() {
            conv_chunk_rows(device)
        } else {
            usize::MAX
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(arch: &str) -> std::result::Result<ArchSpec, toml::de::Error> {
        #[derive(Deserialize)]
        struct Entry {
            arch: ArchSpec,
        }
        toml::from_str::<Entry>(&format!("arch = {arch}")).map(|e| e.arch)
    }

    #[test]
    fn specs_take_the_fixture_defaults() {
        let cnn = parse(r#"{ kind = "nature_cnn", actions = 6 }"#).unwrap();
        assert_eq!(
            cnn.input(),
            StateSpec {
                dtype: DType::F32,
                dims: vec![4, 84, 84]
            }
        );
        assert_eq!(cnn.actions(), 6);
        let tunnel = parse(r#"{ kind = "tunnel" }"#).unwrap();
        assert_eq!(
            tunnel.input(),
            StateSpec {
                dtype: DType::I64,
                dims: vec![3, 12, 20]
            }
        );
        assert_eq!(tunnel.actions(), 3);
        let ArchSpec::Tunnel(t) = &tunnel else {
            unreachable!()
        };
        assert_eq!(t.phi_output().unwrap(), [8, 6, 10]);
        let dueling = parse(r#"{ kind = "dueling", input = 6, actions = 3 }"#).unwrap();
        assert_eq!(
            dueling.input(),
            StateSpec {
                dtype: DType::F32,
                dims: vec![6]
            }
        );
    }

    #[test]
    fn nature_cnn_keys_per_layout() {
        let ArchSpec::NatureCnn(c) = parse(r#"{ kind = "nature_cnn", actions = 6 }"#).unwrap() else {
            unreachable!()
        };
        assert_eq!(c.keys()[3], "network.7");
        assert_eq!(c.conv_output().unwrap(), [64, 7, 7]);
        let sb3 = r#"{ kind = "nature_cnn", actions = 6, layout = "sb3", prefix = "q_net_target" }"#;
        let ArchSpec::NatureCnn(c) = parse(sb3).unwrap() else {
            unreachable!()
        };
        assert_eq!(c.keys()[0], "q_net_target.features_extractor.cnn.0");
        assert_eq!(c.keys()[4], "q_net_target.q_net.0");
    }

    #[test]
    fn unknown_fields_and_kinds_are_refused() {
        assert!(parse(r#"{ kind = "nature_cnn", actions = 6, chanels = 3 }"#).is_err());
        assert!(parse(r#"{ kind = "nature_cnn", actions = 6, layout = "rllib" }"#).is_err());
        assert!(parse(r#"{ kind = "transformer" }"#).is_err());
        assert!(
            parse(r#"{ kind = "dueling", actions = 3 }"#).is_err(),
            "input is required"
        );
    }
}
