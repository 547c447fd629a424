//! A dueling Q-network (Wang et al. 2016): a shared MLP trunk, then a value
//! stream `V` (one output) and an advantage stream `A` (one per action),
//! combined as `Q = V + A - mean(A)`.
//!
//! Each part is an `nn.Sequential` of Linear layers with the activation
//! between them, so its Linear layers sit at even indices: the trunk's at
//! `trunk.0`, `trunk.2`, ... (the trunk ends with an activation too). A
//! part with a single Linear may also be a bare `nn.Linear`, keys
//! `value.weight` / `value.bias`, as the value and advantage streams of the
//! dueling fixture in `scripts/make_fixtures.py` are; the loader takes
//! whichever the file has.
//! The prefixes are the `*_prefix` fields (defaults `trunk`, `value`,
//! `advantage`).

use candle_core::{Module, Tensor};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use super::layers::DenseStack;
use super::mlp::{linear_layers, sequential_keys, MlpActivation};
use super::{Architecture, BuiltNetwork};
use crate::network::StateSpec;

/// The spec of a dueling network (`arch = { kind = "dueling", input = 6,
/// actions = 3 }`); the output is `[N, actions]`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DuelingConfig {
    /// Observation size.
    pub input: usize,
    /// Widths of the trunk's layers (each followed by the activation);
    /// empty for streams that read the observation directly.
    #[serde(default = "default_hidden")]
    pub hidden: Vec<usize>,
    /// Hidden widths of the value stream before its one output.
    #[serde(default)]
    pub value_hidden: Vec<usize>,
    /// Hidden widths of the advantage stream before its `actions` outputs.
    #[serde(default)]
    pub advantage_hidden: Vec<usize>,
    /// Number of actions `A`: outputs of the advantage stream.
    pub actions: usize,
    /// The activation between the Linear layers of every part (ReLU by
    /// default).
    #[serde(default)]
    pub activation: MlpActivation,
    /// Key prefix of the trunk's `nn.Sequential` (`"trunk"`).
    #[serde(default = "default_trunk")]
    pub trunk_prefix: String,
    /// Key prefix of the value stream (`"value"`).
    #[serde(default = "default_value")]
    pub value_prefix: String,
    /// Key prefix of the advantage stream (`"advantage"`).
    #[serde(default = "default_advantage")]
    pub advantage_prefix: String,
}

fn default_hidden() -> Vec<usize> {
    vec![64]
}

fn default_trunk() -> String {
    "trunk".to_string()
}

fn default_value() -> String {
    "value".to_string()
}

fn default_advantage() -> String {
    "advantage".to_string()
}

/// The candle-nn module [`DuelingConfig`] describes.
#[derive(Debug, Clone)]
pub(crate) struct Dueling {
    /// The activation follows every trunk layer, the last included.
    trunk: DenseStack,
    value: DenseStack,
    advantage: DenseStack,
}

/// The Linear layers `sizes[0] -> ... -> sizes[last]` of the Sequential at
/// `prefix`, or the bare Linear at `prefix` when there is one layer and the
/// file has `prefix.weight`.
fn part(prefix: &str, sizes: &[usize], vb: &VarBuilder) -> candle_core::Result<Vec<Linear>> {
    let n = sizes.len() - 1;
    let keys = if n == 1 && vb.contains_tensor(&format!("{prefix}.weight")) {
        vec![prefix.to_string()]
    } else {
        sequential_keys(prefix, n)
    };
    linear_layers(sizes, &keys, vb)
}

impl Dueling {
    pub fn new(cfg: &DuelingConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let mut trunk_sizes = vec![cfg.input];
        trunk_sizes.extend(&cfg.hidden);
        let features = *trunk_sizes.last().expect("starts with the input");
        let stream = |hidden: &[usize], out: usize| {
            let mut sizes = vec![features];
            sizes.extend(hidden);
            sizes.push(out);
            sizes
        };
        let trunk = if cfg.hidden.is_empty() {
            Vec::new()
        } else {
            part(&cfg.trunk_prefix, &trunk_sizes, &vb)?
        };
        let act = cfg.activation.as_activation();
        let value = part(&cfg.value_prefix, &stream(&cfg.value_hidden, 1), &vb)?;
        let advantage = part(
            &cfg.advantage_prefix,
            &stream(&cfg.advantage_hidden, cfg.actions),
            &vb,
        )?;
        Ok(Dueling {
            trunk: DenseStack::new(trunk, act, true),
            value: DenseStack::new(value, act, false),
            advantage: DenseStack::new(advantage, act, false),
        })
    }

    /// Run the packed dense kernel from now on (`models::layers`).
    pub fn freeze(&self) -> candle_core::Result<()> {
        self.trunk.freeze()?;
        self.value.freeze()?;
        self.advantage.freeze()
    }
}

impl Module for Dueling {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let h = self.trunk.forward(xs)?;
        let v = self.value.forward(&h)?;
        let a = self.advantage.forward(&h)?;
        // PyTorch's order: (v + a) - mean(a).
        v.broadcast_add(&a)?.broadcast_sub(&a.mean_keepdim(1)?)
    }
}

impl Architecture for DuelingConfig {
    fn input(&self) -> StateSpec {
        StateSpec::f32(vec![self.input])
    }

    fn actions(&self) -> usize {
        self.actions
    }

    fn build(&self, vb: VarBuilder, host_kernels: bool) -> candle_core::Result<BuiltNetwork> {
        BuiltNetwork::frozen(Dueling::new(self, vb)?, host_kernels, Dueling::freeze)
    }
}
