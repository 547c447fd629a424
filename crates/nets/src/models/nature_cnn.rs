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
//! SB3's CnnPolicy with a non-empty `net_arch` (hidden layers after the
//! features) is not this architecture.

use candle_core::{Module, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder};

use super::layers::{ConvLayer, DenseStack};
use super::{Architecture, BuiltNetwork};
use crate::network::StateSpec;
use legible_onnx::ops::activation::Activation;
use serde::Deserialize;

/// The spec of a Nature CNN (`arch = { kind = "nature_cnn", actions = 6 }`);
/// only `actions` is required, the rest default to the Atari sizes.
#[derive(Debug, Clone, PartialEq, Deserialize)]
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
    /// Width of the fully connected layer after the convolutions.
    #[serde(default = "default_features")]
    pub features: usize,
    /// Number of actions `A`: the output is `[N, A]`.
    pub actions: usize,
    /// The input is multiplied by this before the first convolution.
    #[serde(default = "default_scale")]
    pub scale: f64,
    /// Which key names the file uses (`cleanrl` by default).
    #[serde(default)]
    pub layout: CnnLayout,
    /// First key component: "network" (cleanrl) or "q_net" (sb3) when absent.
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
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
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

impl NatureCnnConfig {
    /// The key prefixes of conv 1-3, the feature Linear and the output Linear.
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
                    format!("{p}.q_net.0"),
                ]
            }
        }
    }

    /// `[channels, height, width]` after the three convolutions.
    pub fn conv_output(&self) -> candle_core::Result<[usize; 3]> {
        let (mut h, mut w) = (self.height, self.width);
        for (i, &(_, k, s)) in CONVS.iter().enumerate() {
            if h < k || w < k {
                candle_core::bail!(
                    "a {}x{} input is too small for the Nature CNN: conv {} ({k}x{k}) sees {h}x{w}",
                    self.height,
                    self.width,
                    i + 1
                );
            }
            (h, w) = ((h - k) / s + 1, (w - k) / s + 1);
        }
        Ok([CONVS[2].0, h, w])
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
        let mut convs = Vec::with_capacity(3);
        let mut c_in = cfg.channels;
        for (key, &(c_out, k, stride)) in keys.iter().zip(&CONVS) {
            let conv_cfg = Conv2dConfig {
                stride,
                ..Default::default()
            };
            convs.push(candle_nn::conv2d(c_in, c_out, k, conv_cfg, vb.pp(key))?);
            c_in = c_out;
        }
        // conv(x * s) = conv_{w * s}(x): no pass over the input for the scale.
        let first = &convs[0];
        let scaled = (first.weight() * cfg.scale)?;
        convs[0] = Conv2d::new(scaled, first.bias().cloned(), *first.config());
        let fc = candle_nn::linear(flat, cfg.features, vb.pp(&keys[3]))?;
        let out = candle_nn::linear(cfg.features, cfg.actions, vb.pp(&keys[4]))?;
        Ok(NatureCnn {
            convs: convs
                .into_iter()
                .map(|c| ConvLayer::new(c, Some(Activation::Relu)))
                .collect(),
            head: DenseStack::new(vec![fc, out], Activation::Relu, false),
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
        StateSpec {
            dtype: candle_core::DType::F32,
            dims: vec![self.channels, self.height, self.width],
        }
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
