//! A multi-layer perceptron `input -> hidden... -> actions`, as CleanRL's
//! `QNetwork` (`network.0/2/4`) and SB3's `q_net` (`q_net.q_net.0/2/4`)
//! write it: an `nn.Sequential` of Linear layers with an activation after
//! every one but the last, so the Linear layers sit at even indices.

use candle_core::{Module, Tensor};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use super::layers::DenseStack;
use super::{Architecture, BuiltNetwork};
use crate::network::StateSpec;
use legible_core::engine::dense::DenseLayer;
use legible_onnx::ops::activation::Activation;

/// The spec of an MLP (`arch = { kind = "mlp", input = 4, actions = 2 }`):
/// `input -> hidden[0] -> ... -> actions` Linear layers.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct MlpConfig {
    /// Observation size.
    pub input: usize,
    /// Widths of the hidden layers, first to last; `[64, 64]` by default
    /// (CleanRL's DQN), `[]` for a single Linear layer.
    #[serde(default = "default_hidden")]
    pub hidden: Vec<usize>,
    /// Number of actions `A`: the output is `[N, A]`.
    pub actions: usize,
    /// The activation after every hidden layer (none after the output);
    /// ReLU by default.
    #[serde(default)]
    pub activation: MlpActivation,
    /// Key prefix of the `nn.Sequential`: "network" (CleanRL, the default),
    /// "q_net.q_net" (SB3's DQN policy).
    #[serde(default = "default_prefix")]
    pub prefix: String,
    /// Explicit key prefixes of the Linear layers, first to last, for
    /// models that do not follow the Sequential numbering.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub layers: Option<Vec<String>>,
    /// Quantiles per action of a QR-DQN network (sb3-contrib): the last
    /// layer gives `[N, quantiles, actions]` flat and the Q-values are the
    /// mean over quantiles. 1 (the default) for a plain Q-network.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub quantiles: usize,
}

pub(crate) fn one() -> usize {
    1
}

pub(crate) fn is_one(n: &usize) -> bool {
    *n == 1
}

fn default_hidden() -> Vec<usize> {
    vec![64, 64]
}

fn default_prefix() -> String {
    "network".to_string()
}

/// The hidden-layer activation of an MLP or dueling network, written in the
/// spec as `"relu"`, `"tanh"` or `"sigmoid"`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MlpActivation {
    /// `max(x, 0)`; the default.
    #[default]
    Relu,
    /// `tanh(x)`.
    Tanh,
    /// `1 / (1 + exp(-x))`.
    Sigmoid,
}

impl MlpActivation {
    pub(crate) fn as_activation(self) -> Activation {
        match self {
            MlpActivation::Relu => Activation::Relu,
            MlpActivation::Tanh => Activation::Tanh,
            MlpActivation::Sigmoid => Activation::Sigmoid,
        }
    }
}

/// The candle-nn module [`MlpConfig`] describes.
#[derive(Debug, Clone)]
pub(crate) struct Mlp {
    layers: DenseStack,
    activation: Activation,
}

impl Mlp {
    pub fn new(cfg: &MlpConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let sizes: Vec<usize> = std::iter::once(cfg.input)
            .chain(cfg.hidden.iter().copied())
            .chain(std::iter::once(cfg.actions))
            .collect();
        let n = sizes.len() - 1;
        let keys: Vec<String> = match &cfg.layers {
            Some(keys) if keys.len() == n => keys.clone(),
            Some(keys) => candle_core::bail!(
                "the spec lists {} layer keys for {n} Linear layers (hidden {:?})",
                keys.len(),
                cfg.hidden
            ),
            None => sequential_keys(&cfg.prefix, n),
        };
        let activation = cfg.activation.as_activation();
        let mut layers = linear_layers(&sizes[..n], &keys[..n - 1], &vb)?;
        layers.push(output_layer(
            sizes[n - 1],
            cfg.actions,
            cfg.quantiles,
            vb.pp(&keys[n - 1]),
        )?);
        Ok(Mlp {
            layers: DenseStack::new(layers, activation, false),
            activation,
        })
    }

    /// Run the packed dense kernel from now on (`models::layers`).
    pub fn freeze(&self) -> candle_core::Result<()> {
        self.layers.freeze()
    }

    /// The layers as `[K, M]` weights for stacking across policies.
    pub fn dense_layers(&self) -> candle_core::Result<Vec<DenseLayer>> {
        let last = self.layers.layers().len() - 1;
        self.layers
            .layers()
            .iter()
            .enumerate()
            .map(|(i, l)| {
                Ok(DenseLayer {
                    weight: l.weight().t()?.contiguous()?,
                    bias: l.bias().cloned(),
                    activation: (i < last).then_some(self.activation),
                })
            })
            .collect()
    }
}

impl Module for Mlp {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        self.layers.forward(xs)
    }
}

/// Keys of the Linear layers of an `nn.Sequential` that alternates Linear
/// and activation modules: `prefix.0`, `prefix.2`, ...
pub(crate) fn sequential_keys(prefix: &str, n: usize) -> Vec<String> {
    (0..n).map(|i| format!("{prefix}.{}", 2 * i)).collect()
}

/// The output Linear `input -> actions`; with `quantiles > 1` the file's
/// layer gives `quantiles * actions` outputs (SB3-contrib's QR-DQN views
/// them `[N, quantiles, actions]`), and the mean over quantiles, being
/// linear, is folded into its weights: one `actions`-wide layer, which a
/// set can still stack.
pub(crate) fn output_layer(
    input: usize,
    actions: usize,
    quantiles: usize,
    vb: VarBuilder,
) -> candle_core::Result<Linear> {
    if quantiles <= 1 {
        return candle_nn::linear(input, actions, vb);
    }
    let weight = vb.get((quantiles * actions, input), "weight")?;
    let bias = vb.get(quantiles * actions, "bias")?;
    let weight = weight.reshape((quantiles, actions, input))?.mean(0)?;
    let bias = bias.reshape((quantiles, actions))?.mean(0)?;
    Ok(Linear::new(weight, Some(bias)))
}

/// Linear layers `sizes[i] -> sizes[i + 1]` at `keys[i]`.
pub(crate) fn linear_layers(
    sizes: &[usize],
    keys: &[String],
    vb: &VarBuilder,
) -> candle_core::Result<Vec<Linear>> {
    keys.iter()
        .zip(sizes.windows(2))
        .map(|(key, io)| candle_nn::linear(io[0], io[1], vb.pp(key)))
        .collect()
}

impl Architecture for MlpConfig {
    fn input(&self) -> StateSpec {
        StateSpec::f32(vec![self.input])
    }

    fn actions(&self) -> usize {
        self.actions
    }

    fn build(&self, vb: VarBuilder, host_kernels: bool) -> candle_core::Result<BuiltNetwork> {
        let net = Mlp::new(self, vb)?;
        let dense = Some(net.dense_layers()?);
        if host_kernels {
            net.freeze()?;
        }
        Ok(BuiltNetwork {
            module: Box::new(net),
            dense,
        })
    }
}
