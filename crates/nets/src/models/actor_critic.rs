//! An actor-critic policy over discrete actions: a features trunk (none,
//! the observation flattened; or the Nature CNN), then a policy head
//! (hidden Linear layers, then the action logits) and a value head (hidden
//! Linear layers, then one value). What SB3's `ActorCriticPolicy` (PPO,
//! A2C; `MlpPolicy` and `CnnPolicy`) and CleanRL's `ppo.py` / `ppo_atari.py`
//! `Agent` compute.
//!
//! The network's output per row is `A + 1` values: `log pi(a | s)` for the
//! `A` actions (the log-softmax of the logits: what the policy set uses in
//! place of Q, the soft-Q view of the book's legibility page) and `V(s)`
//! last. [`SafetensorsNetwork`](super::SafetensorsNetwork) hands the first
//! `A` to the set and the last to [`QNetwork::values`](crate::QNetwork::values).
//!
//! Key layouts (`layout`):
//!
//! | part | `sb3` | `cleanrl` (`ppo.py`) | `cleanrl` with `cnn_features` (`ppo_atari.py`) |
//! |---|---|---|---|
//! | Nature CNN convs, Linear | `features_extractor.cnn.0/2/4`, `.linear.0` (`separate_trunks`: `pi_features_extractor.*` and `vf_features_extractor.*`) | - | `network.0/2/4`, `network.7` |
//! | policy hidden | `mlp_extractor.policy_net.0/2/..` | `actor.0/2/..` | - |
//! | logits | `action_net` | `actor.<2 * hidden>` | `actor` |
//! | value hidden | `mlp_extractor.value_net.0/2/..` | `critic.0/2/..` | - |
//! | value | `value_net` | `critic.<2 * hidden>` | `critic` |
//!
//! The hidden layers have `activation` after each (SB3's `MlpExtractor`
//! and CleanRL's Sequentials: Tanh by default), the CNN trunk ReLU, the
//! logits and the value none.

use candle_core::{Module, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::layers::{ConvLayer, DenseStack};
use super::mlp::{linear_layers, sequential_keys, MlpActivation};
use super::{Architecture, BuiltNetwork};
use crate::network::StateSpec;
use legible_onnx::ops::activation::Activation;

/// The spec of an actor-critic policy (`arch = { kind = "actor_critic",
/// input = [4], actions = 2, pi_hidden = [64, 64], vf_hidden = [64, 64] }`).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ActorCriticConfig {
    /// The observation's shape: `[n]` (or any shape, flattened) without a
    /// CNN, the frame `[channels, height, width]` with one.
    pub input: Vec<usize>,
    /// Number of actions `A`.
    pub actions: usize,
    /// Widths of the policy head's hidden layers (SB3's `net_arch` `pi`).
    #[serde(default)]
    pub pi_hidden: Vec<usize>,
    /// Widths of the value head's hidden layers (SB3's `net_arch` `vf`).
    #[serde(default)]
    pub vf_hidden: Vec<usize>,
    /// The activation after every hidden layer: Tanh by default (SB3's
    /// `ActorCriticPolicy` and CleanRL's `ppo.py`).
    #[serde(default = "default_activation")]
    pub activation: MlpActivation,
    /// The Nature CNN trunk's output width (SB3's `features_dim`, 512 in
    /// CleanRL's `ppo_atari.py`); absent for an MLP policy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cnn_features: Option<usize>,
    /// The input is multiplied by this before the first convolution (1/255
    /// for uint8 frames).
    #[serde(default = "default_scale")]
    pub scale: f64,
    /// Which key names the file uses.
    #[serde(default)]
    pub layout: ActorCriticLayout,
    /// SB3 `share_features_extractor = False`: the policy and the value
    /// head each have their own CNN trunk.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub separate_trunks: bool,
}

fn default_activation() -> MlpActivation {
    MlpActivation::Tanh
}

fn default_scale() -> f64 {
    1.0
}

/// Which library's state-dict key names the file uses.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ActorCriticLayout {
    /// Stable-Baselines3's `ActorCriticPolicy` (PPO, A2C).
    #[default]
    Sb3,
    /// CleanRL's `ppo.py` / `ppo_atari.py` `Agent`.
    Cleanrl,
}

impl ActorCriticConfig {
    /// Key prefixes of a trunk's three convolutions and its Linear.
    fn trunk_keys(&self, which: &str) -> [String; 4] {
        match self.layout {
            ActorCriticLayout::Sb3 => {
                let p = match (self.separate_trunks, which) {
                    (false, _) => "features_extractor".to_string(),
                    (true, w) => format!("{w}_features_extractor"),
                };
                [
                    format!("{p}.cnn.0"),
                    format!("{p}.cnn.2"),
                    format!("{p}.cnn.4"),
                    format!("{p}.linear.0"),
                ]
            }
            ActorCriticLayout::Cleanrl => [0, 2, 4, 7].map(|i| format!("network.{i}")),
        }
    }

    /// Key prefixes of a head's Linear layers, hidden ones then the output.
    fn head_keys(&self, pi: bool) -> Vec<String> {
        let hidden = if pi { &self.pi_hidden } else { &self.vf_hidden };
        let n = hidden.len();
        match self.layout {
            ActorCriticLayout::Sb3 => {
                let net = if pi { "policy_net" } else { "value_net" };
                let mut keys = sequential_keys(&format!("mlp_extractor.{net}"), n);
                keys.push(if pi { "action_net" } else { "value_net" }.to_string());
                keys
            }
            ActorCriticLayout::Cleanrl => {
                let p = if pi { "actor" } else { "critic" };
                if self.cnn_features.is_some() && n == 0 {
                    vec![p.to_string()]
                } else {
                    sequential_keys(p, n + 1)
                }
            }
        }
    }

    /// The trunk's output width: the CNN's features, or the flattened input.
    fn features(&self) -> usize {
        self.cnn_features.unwrap_or_else(|| self.input.iter().product())
    }

    /// `[channels, height, width]` after the three convolutions.
    fn conv_output(&self) -> candle_core::Result<[usize; 3]> {
        let [_, h, w] = self.input[..] else {
            candle_core::bail!(
                "a CNN policy takes frames [channels, height, width], not input {:?}",
                self.input
            );
        };
        super::nature_cnn::conv_output(h, w)
    }
}

/// A Nature CNN trunk: three convs (ReLU), flatten, Linear (ReLU).
#[derive(Debug, Clone)]
struct Trunk {
    convs: Vec<ConvLayer>,
    fc: DenseStack,
}

impl Trunk {
    fn new(
        cfg: &ActorCriticConfig,
        features: usize,
        keys: &[String; 4],
        vb: &VarBuilder,
    ) -> candle_core::Result<Self> {
        if !cfg.scale.is_finite() {
            candle_core::bail!("scale must be finite, got {}", cfg.scale);
        }
        let flat: usize = cfg.conv_output()?.iter().product();
        let convs = super::nature_cnn::convolutions(cfg.input[0], cfg.scale, &keys[..3], vb)?;
        let fc = candle_nn::linear(flat, features, vb.pp(&keys[3]))?;
        Ok(Trunk {
            convs,
            fc: DenseStack::new(vec![fc], Activation::Relu, true),
        })
    }

    fn freeze(&self) -> candle_core::Result<()> {
        ConvLayer::freeze_chain(&self.convs)?;
        self.fc.freeze()
    }
}

impl Module for Trunk {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let mut x = xs.clone();
        for conv in &self.convs {
            x = conv.forward(&x)?;
        }
        self.fc.forward(&x.flatten_from(1)?)
    }
}

/// The candle-nn module [`ActorCriticConfig`] describes: `[N, A + 1]` out,
/// `log pi` then `V`.
#[derive(Debug, Clone)]
pub(crate) struct ActorCritic {
    /// The policy's trunk (also the value head's unless `vf_trunk`).
    trunk: Option<Trunk>,
    /// The value head's own trunk (`separate_trunks`).
    vf_trunk: Option<Trunk>,
    pi: DenseStack,
    vf: DenseStack,
}

/// A head: `input -> hidden... -> out`, `act` after each hidden layer.
fn head(
    input: usize,
    hidden: &[usize],
    out: usize,
    keys: &[String],
    act: Activation,
    vb: &VarBuilder,
) -> candle_core::Result<DenseStack> {
    let sizes: Vec<usize> = std::iter::once(input)
        .chain(hidden.iter().copied())
        .chain(std::iter::once(out))
        .collect();
    Ok(DenseStack::new(linear_layers(&sizes, keys, vb)?, act, false))
}

impl ActorCritic {
    pub fn new(cfg: &ActorCriticConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        if cfg.actions == 0 {
            candle_core::bail!("an actor-critic policy needs at least one action");
        }
        if cfg.layout == ActorCriticLayout::Cleanrl && cfg.separate_trunks {
            candle_core::bail!("CleanRL's ppo_atari.py Agent has one trunk: remove separate_trunks");
        }
        let features = cfg.features();
        let (trunk, vf_trunk) = match cfg.cnn_features {
            Some(f) => {
                let pi = Trunk::new(cfg, f, &cfg.trunk_keys("pi"), &vb)?;
                let vf = cfg
                    .separate_trunks
                    .then(|| Trunk::new(cfg, f, &cfg.trunk_keys("vf"), &vb))
                    .transpose()?;
                (Some(pi), vf)
            }
            None => (None, None),
        };
        let act = cfg.activation.as_activation();
        let pi = head(
            features,
            &cfg.pi_hidden,
            cfg.actions,
            &cfg.head_keys(true),
            act,
            &vb,
        )?;
        let vf = head(features, &cfg.vf_hidden, 1, &cfg.head_keys(false), act, &vb)?;
        Ok(ActorCritic {
            trunk,
            vf_trunk,
            pi,
            vf,
        })
    }

    /// Run the engine's host kernels from now on (`models::layers`).
    pub fn freeze(&self) -> candle_core::Result<()> {
        for t in self.trunk.iter().chain(&self.vf_trunk) {
            t.freeze()?;
        }
        self.pi.freeze()?;
        self.vf.freeze()
    }
}

impl Module for ActorCritic {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let flat = |t: &Option<Trunk>| match t {
            Some(t) => t.forward(xs),
            None => xs.flatten_from(1),
        };
        let features = flat(&self.trunk)?;
        let vf_features = match &self.vf_trunk {
            Some(_) => flat(&self.vf_trunk)?,
            None => features.clone(),
        };
        let logits = self.pi.forward(&features)?;
        let log_pi = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
        let value = self.vf.forward(&vf_features)?;
        Tensor::cat(&[&log_pi, &value], 1)
    }
}

impl Architecture for ActorCriticConfig {
    fn input(&self) -> StateSpec {
        StateSpec::f32(self.input.clone())
    }

    fn actions(&self) -> usize {
        self.actions
    }

    fn convolutional(&self) -> bool {
        self.cnn_features.is_some()
    }

    fn value_head(&self) -> bool {
        true
    }

    fn build(&self, vb: VarBuilder, host_kernels: bool) -> candle_core::Result<BuiltNetwork> {
        BuiltNetwork::frozen(ActorCritic::new(self, vb)?, host_kernels, ActorCritic::freeze)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(layout: ActorCriticLayout, cnn: Option<usize>, pi: Vec<usize>) -> ActorCriticConfig {
        ActorCriticConfig {
            input: vec![4],
            actions: 2,
            pi_hidden: pi,
            vf_hidden: vec![8],
            activation: MlpActivation::Tanh,
            cnn_features: cnn,
            scale: 1.0,
            layout,
            separate_trunks: false,
        }
    }

    #[test]
    fn keys_per_layout() {
        let c = cfg(ActorCriticLayout::Sb3, None, vec![16, 16]);
        assert_eq!(
            c.head_keys(true),
            [
                "mlp_extractor.policy_net.0",
                "mlp_extractor.policy_net.2",
                "action_net"
            ]
        );
        assert_eq!(c.head_keys(false), ["mlp_extractor.value_net.0", "value_net"]);
        let c = cfg(ActorCriticLayout::Cleanrl, None, vec![64, 64]);
        assert_eq!(c.head_keys(true), ["actor.0", "actor.2", "actor.4"]);
        let c = cfg(ActorCriticLayout::Cleanrl, Some(512), vec![]);
        assert_eq!(c.head_keys(true), ["actor"]);
        assert_eq!(c.trunk_keys("pi")[3], "network.7");
        let mut c = cfg(ActorCriticLayout::Sb3, Some(32), vec![]);
        assert_eq!(c.trunk_keys("vf")[0], "features_extractor.cnn.0");
        c.separate_trunks = true;
        assert_eq!(c.trunk_keys("vf")[0], "vf_features_extractor.cnn.0");
    }
}
