//! The Atari DQN network of Mnih et al. (2015), "Nature CNN": frames
//! `[N, 4, 84, 84]` f32 in 0..255, scaled by `scale` (1/255) inside, then
//! Conv 32 8x8 stride 4, Conv 64 4x4 stride 2, Conv 64 3x3 stride 1,
//! Flatten, Linear -> 512, Linear -> actions, ReLU after every layer but
//! the last.
//!
//! Key layouts (`layout`, with `prefix` replacing the first component):
//!
//! | layer | `cleanrl` (prefix `network`) | `sb3` (prefix `q_net`) |
//! |---|---|---|
//! | conv 1-3 | `network.0`, `.2`, `.4` | `q_net.features_extractor.cnn.0`, `.2`, `.4` |
//! | Linear -> 512 | `network.7` | `q_net.features_extractor.linear.0` |
//! | Linear -> actions | `network.9` | `q_net.q_net.0` |
//!
//! CleanRL's `dqn_atari.py` QNetwork is one `nn.Sequential` (Conv, ReLU,
//! Conv, ReLU, Conv, ReLU, Flatten, Linear, ReLU, Linear); SB3's DQN
//! `CnnPolicy` writes its online network under `q_net` and the target
//! network under `q_net_target` (`prefix = "q_net_target"` reads that one).
//! SB3's CnnPolicy with a non-empty `net_arch` has those Linear layers
//! after the features (`hidden`, keys `q_net.q_net.0`, `.2`, ...), and
//! sb3-contrib's QR-DQN CnnPolicy (`prefix = "quantile_net"`) an output of
//! `quantiles * actions`, averaged over quantiles (`quantiles`).

use candle_core::{Module, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder};

use super::layers::{ConvLayer, DenseStack};
use super::{Architecture, BuiltNetwork};
use crate::network::StateSpec;
use legible_onnx::ops::activation::Activation;
use serde::{Deserialize, Serialize};

/// The spec of a Nature CNN (`arch = { kind = "nature_cnn", actions = 6 }`);
/// only `actions` is required, the rest default to the Atari sizes.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct NatureCnnConfig {
    /// Stacked frames (input channels).
    #[serde(default = "default_channels")]
    pub channels: usize,
    /// Frame height in pixels (84).
    #[serde(default = "default_side")]
    pub height: usize,
    /// Frame width in pixels (84).
    #[serde(default = "default_side")]
    pub width: usize,
    /// Width of the fully connected layer after the convolutions (SB3's
    /// `features_dim`).
    #[serde(default = "default_features")]
    pub features: usize,
    /// Widths of hidden Linear layers between the features and the output
    /// (SB3's CnnPolicy `net_arch`; none by default and in CleanRL).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub hidden: Vec<usize>,
    /// Quantiles per action of a QR-DQN network: Q-values are the mean of
    /// the output `[N, quantiles, actions]` over quantiles (1: plain DQN).
    #[serde(default = "super::mlp::one", skip_serializing_if = "super::mlp::is_one")]
    pub quantiles: usize,
    /// Number of actions `A`: the output is `[N, A]`.
    pub actions: usize,
    /// The input is multiplied by this before the first convolution.
    #[serde(default = "default_scale")]
    pub scale: f64,
    /// Which key names the file uses (`cleanrl` by default).
    #[serde(default)]
    pub layout: CnnLayout,
    /// First key component: "network" (cleanrl) or "q_net" (sb3) when absent.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub prefix: Option<String>,
}

fn default_channels() -> usize {
    4
}

fn default_side() -> usize {
    84
}

fn default_features() -> usize {
    512
}

fn default_scale() -> f64 {
    1.0 / 255.0
}

/// Which library's state-dict key names the file uses.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CnnLayout {
    /// CleanRL's `dqn_atari.py`: one `nn.Sequential` under `network`.
    #[default]
    Cleanrl,
    /// Stable-Baselines3's DQN `CnnPolicy`: `q_net.features_extractor.*`
    /// and `q_net.q_net.0`.
    Sb3,
}

/// Kernel size and stride of the three convolutions, and their widths.
const CONVS: [(usize, usize, usize); 3] = [(32, 8, 4), (64, 4, 2), (64, 3, 1)];

/// `[channels, height, width]` after the three convolutions on a
/// `height x width` frame; an error when a kernel would not fit.
pub(crate) fn conv_output(height: usize, width: usize) -> candle_core::Result<[usize; 3]> {
    let (mut h, mut w) = (height, width);
    for (i, &(_, k, s)) in CONVS.iter().enumerate() {
        if h < k || w < k {
            candle_core::bail!(
                "a {height}x{width} input is too small for the Nature CNN: conv {} ({k}x{k}) sees {h}x{w}",
                i + 1
            );
        }
        (h, w) = ((h - k) / s + 1, (w - k) / s + 1);
    }
    Ok([CONVS[2].0, h, w])
}

/// The three convolutions (ReLU) of a Nature CNN on `c_in` channels, from
/// the state-dict prefixes `keys`, with the input scale folded into the
/// first one's weights: conv(x * s) = conv_{w * s}(x), no pass over the
/// input for it. Shared by the Q-network and the actor-critic trunk.
pub(crate) fn convolutions(
    c_in: usize,
    scale: f64,
    keys: &[String],
    vb: &VarBuilder,
) -> candle_core::Result<Vec<ConvLayer>> {
    let mut convs = Vec::with_capacity(3);
    let mut c_in = c_in;
    for (key, &(c_out, k, stride)) in keys.iter().zip(&CONVS) {
        let conv_cfg = Conv2dConfig {
            stride,
            ..Default::default()
        };
        convs.push(candle_nn::conv2d(c_in, c_out, k, conv_cfg, vb.pp(key))?);
        c_in = c_out;
    }
    let first = &convs[0];
    let scaled = (first.weight() * scale)?;
    convs[0] = Conv2d::new(scaled, first.bias().cloned(), *first.config());
    Ok(convs
        .into_iter()
        .map(|c| ConvLayer::new(c, Some(Activation::Relu)))
        .collect())
}

impl NatureCnnConfig {
    /// The key prefixes of conv 1-3, the feature Linear, then the head's
    /// Linear layers (the `hidden` ones, then the output).
    pub fn head_keys(&self) -> Vec<String> {
        let n = self.hidden.len() + 1;
        match self.layout {
            CnnLayout::Cleanrl => {
                let p = self.prefix.as_deref().unwrap_or("network");
                (0..n).map(|i| format!("{p}.{}", 9 + 2 * i)).collect()
            }
            CnnLayout::Sb3 => {
                let p = self.prefix.as_deref().unwrap_or("q_net");
                // QR-DQN's QuantileNetwork names its head after itself.
                let head = if p.starts_with("quantile_net") {
                    "quantile_net"
                } else {
                    "q_net"
                };
                super::mlp::sequential_keys(&format!("{p}.{head}"), n)
            }
        }
    }

    /// The key prefixes of conv 1-3, the feature Linear and the first head
    /// Linear (the output one without `hidden`).
    pub fn keys(&self) -> [String; 5] {
        match self.layout {
            CnnLayout::Cleanrl => {
                let p = self.prefix.as_deref().unwrap_or("network");
                [0, 2, 4, 7, 9].map(|i| format!("{p}.{i}"))
            }
            CnnLayout::Sb3 => {
                let p = self.prefix.as_deref().unwrap_or("q_net");
                [
                    format!("{p}.features_extractor.cnn.0"),
                    format!("{p}.features_extractor.cnn.2"),
                    format!("{p}.features_extractor.cnn.4"),
                    format!("{p}.features_extractor.linear.0"),
                    self.head_keys()[0].clone(),
                ]
            }
        }
    }

    /// `[channels, height, width]` after the three convolutions.
    pub fn conv_output(&self) -> candle_core::Result<[usize; 3]> {
        conv_output(self.height, self.width)
    }
}

/// The candle-nn module [`NatureCnnConfig`] describes.
#[derive(Debug, Clone)]
pub(crate) struct NatureCnn {
    /// The first one has `scale` folded into its weights.
    convs: Vec<ConvLayer>,
    /// fc (ReLU) and the output layer.
    head: DenseStack,
}

impl NatureCnn {
    pub fn new(cfg: &NatureCnnConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        if !cfg.scale.is_finite() {
            candle_core::bail!("scale must be finite, got {}", cfg.scale);
        }
        let flat: usize = cfg.conv_output()?.iter().product();
        let keys = cfg.keys();
        let convs = convolutions(cfg.channels, cfg.scale, &keys[..3], &vb)?;
        let mut head = vec![candle_nn::linear(flat, cfg.features, vb.pp(&keys[3]))?];
        let head_keys = cfg.head_keys();
        let mut sizes = vec![cfg.features];
        sizes.extend(&cfg.hidden);
        let n = sizes.len();
        head.extend(super::mlp::linear_layers(&sizes, &head_keys[..n - 1], &vb)?);
        head.push(super::mlp::output_layer(
            sizes[n - 1],
            cfg.actions,
            cfg.quantiles,
            vb.pp(&head_keys[n - 1]),
        )?);
        Ok(NatureCnn {
            convs,
            head: DenseStack::new(head, Activation::Relu, false),
        })
    }

    /// Run the engine's host kernels from now on (`models::layers`).
    pub fn freeze(&self) -> candle_core::Result<()> {
        ConvLayer::freeze_chain(&self.convs)?;
        self.head.freeze()
    }
}

impl Module for NatureCnn {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let mut x = xs.clone();
        for conv in &self.convs {
            x = conv.forward(&x)?;
        }
        self.head.forward(&x.flatten_from(1)?)
    }
}

impl Architecture for NatureCnnConfig {
    fn input(&self) -> StateSpec {
        StateSpec::f32(vec![self.channels, self.height, self.width])
    }

    fn actions(&self) -> usize {
        self.actions
    }

    fn convolutional(&self) -> bool {
        true
    }

    fn build(&self, vb: VarBuilder, host_kernels: bool) -> candle_core::Result<BuiltNetwork> {
        BuiltNetwork::frozen(NatureCnn::new(self, vb)?, host_kernels, NatureCnn::freeze)
    }
}
