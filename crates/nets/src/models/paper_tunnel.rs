//! The paper's Q-network for the tunnel environment (Persiani & Hellstrom,
//! "Deep Q-Network experiment", the Q-network figure): every cell of each
//! of the three `W x S` matrices `M0` (cells of the pursued colour), `M1`
//! (obstacles), `M2` (the agent) is embedded as
//!
//! ```text
//! c_ij = w_i + s_j + t_ij        (w: row, s: sight column, t: occupied or not)
//! ```
//!
//! a convolution network `phi`, shared by the three matrices, maps each
//! embedded matrix to a feature vector, and a fully connected `psi` maps
//! `<phi(M0), phi(M1), phi(M2)>` to the 3 Q-values (up, down, stay).
//!
//! The paper gives `phi`'s channels (100, 100, 100, 100), `psi` (200, 200,
//! 50) and the embedding size 100, but not the kernels, strides or padding:
//! here every convolution is `kernel x kernel` with `padding` (3 and 1 by
//! default) and its own stride (default `[1, 1, 2, 2]`, which takes the
//! 12 x 20 matrix to 3 x 5), with a ReLU after every convolution and every
//! hidden layer of `psi`. Every size is a field of the spec, so a smaller
//! network trains on a CPU (`models/tunnel/README.md` says which was).
//!
//! Keys (PyTorch's names for `scripts/tunnel_torch.py`'s module):
//! `emb.w` `[W, E]`, `emb.s` `[S, E]`, `emb.t` `[2, E]`, `phi.{i}.weight`
//! / `.bias`, `psi.{i}.weight` / `.bias`.
//!
//! The input is `[N, 3, W, S]` 0/1 integers (i64). `t_ij` is computed as
//! `t_0 + x_ij (t_1 - t_0)`: exactly the table lookup for 0/1 cells, and
//! what the ONNX twin computes too.

use candle_core::{DType, Module, Tensor};
use candle_nn::{Conv2dConfig, VarBuilder};
use serde::{Deserialize, Serialize};

use super::layers::{ConvLayer, DenseStack};
use super::patch_conv::PatchConv;
use super::{Architecture, BuiltNetwork};
use crate::network::StateSpec;
use legible_core::engine::conv::HostConv2d;
use legible_onnx::ops::activation::Activation;

/// The spec of [`PaperTunnel`] (`arch = { kind = "paper_tunnel", ... }`);
/// [`Default`] and every missing field give the paper's sizes. Serializes
/// too, so a trainer can write the spec of the weights it saved.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PaperTunnelConfig {
    /// Tunnel width `W` (rows of each matrix).
    #[serde(default = "default_width")]
    pub width: usize,
    /// Sight `S` (columns of each matrix).
    #[serde(default = "default_sight")]
    pub sight: usize,
    /// Number of matrices `M0..`: 3 in the paper.
    #[serde(default = "default_matrices")]
    pub matrices: usize,
    /// Embedding size of `w_i`, `s_j`, `t_ij`.
    #[serde(default = "default_embedding")]
    pub embedding: usize,
    /// Output channels of `phi`'s convolutions.
    #[serde(default = "default_phi")]
    pub phi: Vec<usize>,
    /// Stride of each convolution (same length as `phi`).
    #[serde(default = "default_stride")]
    pub stride: Vec<usize>,
    /// Side of every convolution's square kernel (3).
    #[serde(default = "default_kernel")]
    pub kernel: usize,
    /// Zero padding of every convolution (1).
    #[serde(default = "default_padding")]
    pub padding: usize,
    /// Hidden sizes of `psi`.
    #[serde(default = "default_psi")]
    pub psi: Vec<usize>,
    /// Number of actions `A` (3: up, down, stay): the output is `[N, A]`.
    #[serde(default = "default_actions")]
    pub actions: usize,
}

fn default_width() -> usize {
    12
}
fn default_sight() -> usize {
    20
}
fn default_matrices() -> usize {
    3
}
fn default_embedding() -> usize {
    100
}
fn default_phi() -> Vec<usize> {
    vec![100, 100, 100, 100]
}
fn default_stride() -> Vec<usize> {
    vec![1, 1, 2, 2]
}
fn default_kernel() -> usize {
    3
}
fn default_padding() -> usize {
    1
}
fn default_psi() -> Vec<usize> {
    vec![200, 200, 50]
}
fn default_actions() -> usize {
    3
}

impl Default for PaperTunnelConfig {
    /// The paper's sizes.
    fn default() -> Self {
        PaperTunnelConfig {
            width: default_width(),
            sight: default_sight(),
            matrices: default_matrices(),
            embedding: default_embedding(),
            phi: default_phi(),
            stride: default_stride(),
            kernel: default_kernel(),
            padding: default_padding(),
            psi: default_psi(),
            actions: default_actions(),
        }
    }
}

impl PaperTunnelConfig {
    /// `(rows, columns)` of `phi`'s output for one matrix.
    pub fn phi_output(&self) -> candle_core::Result<(usize, usize)> {
        if self.stride.len() != self.phi.len() {
            candle_core::bail!(
                "paper_tunnel: {} strides for {} convolutions",
                self.stride.len(),
                self.phi.len()
            );
        }
        // A pad as wide as the kernel only ever sees padding; refusing it
        // also keeps the sizes below from overflowing.
        if self.padding >= self.kernel {
            candle_core::bail!(
                "paper_tunnel: padding {} must be smaller than the kernel {}",
                self.padding,
                self.kernel
            );
        }
        let (mut h, mut w) = (self.width, self.sight);
        for &s in &self.stride {
            let out = |n: usize| {
                n.checked_add(self.padding.checked_mul(2)?)?
                    .checked_sub(self.kernel)
                    .map(|v| v / s.max(1) + 1)
            };
            match (out(h), out(w), s) {
                (Some(a), Some(b), 1..) => (h, w) = (a, b),
                _ => candle_core::bail!("paper_tunnel: the convolutions shrink {h} x {w} to nothing"),
            }
        }
        Ok((h, w))
    }

    /// Features `psi` reads: `matrices * channels * rows * columns`.
    pub fn psi_input(&self) -> candle_core::Result<usize> {
        let (h, w) = self.phi_output()?;
        let c = self.phi.last().copied().unwrap_or(self.embedding);
        [c, h, w]
            .iter()
            .try_fold(self.matrices, |n, &d| n.checked_mul(d))
            .ok_or_else(|| candle_core::Error::Msg("paper_tunnel: psi's input size overflows".into()))
    }
}

/// The paper's tunnel Q-network as a candle-nn [`Module`]: states
/// `[N, matrices, width, sight]` i64 (0/1 cells) in, Q-values `[N, actions]`
/// f32 out. Trainable as built; [`PaperTunnel::freeze`] switches it to the
/// inference kernels.
#[derive(Debug)]
pub struct PaperTunnel {
    /// Set by `freeze`: `phi`'s first convolution folded through the
    /// embedding.
    folded: std::sync::OnceLock<FoldedEmbedding>,
    cfg: PaperTunnelConfig,
    /// Embeddings `w_i` `[W, E]`, `s_j` `[S, E]`, `t` `[2, E]`.
    w: Tensor,
    s: Tensor,
    t: Tensor,
    phi: Vec<ConvLayer>,
    /// The geometry of each of `phi`'s convolutions for the differentiable
    /// path ([`PaperTunnel::forward_trainable`]).
    patches: Vec<PatchConv>,
    psi: DenseStack,
}

impl Clone for PaperTunnel {
    /// A clone starts unfrozen (like its layers): it may be trained.
    fn clone(&self) -> Self {
        PaperTunnel {
            folded: Default::default(),
            cfg: self.cfg.clone(),
            w: self.w.clone(),
            s: self.s.clone(),
            t: self.t.clone(),
            phi: self.phi.clone(),
            patches: self.patches.clone(),
            psi: self.psi.clone(),
        }
    }
}

impl PaperTunnel {
    /// Builds the network from `vb` under the keys of the module docs:
    /// over a `VarMap` it creates fresh trainable weights (embeddings drawn
    /// from a normal distribution with standard deviation 0.5), over a file
    /// it reads them. Errors if the convolutions do not fit the
    /// `width x sight` matrix or a tensor is missing or misshapen.
    pub fn new(cfg: &PaperTunnelConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let e = cfg.embedding;
        let init = candle_nn::Init::Randn {
            mean: 0.0,
            stdev: 0.5,
        };
        let emb = vb.pp("emb");
        let w = emb.get_with_hints((cfg.width, e), "w", init)?;
        let s = emb.get_with_hints((cfg.sight, e), "s", init)?;
        let t = emb.get_with_hints((2, e), "t", init)?;
        let psi_in = cfg.psi_input()?;
        let conv_cfg = |stride| Conv2dConfig {
            padding: cfg.padding,
            stride,
            dilation: 1,
            groups: 1,
            cudnn_fwd_algo: None,
        };
        let mut phi = Vec::with_capacity(cfg.phi.len());
        let mut patches = Vec::with_capacity(cfg.phi.len());
        let (mut c_in, mut dims) = (e, (cfg.width, cfg.sight));
        for (i, (&c, &stride)) in cfg.phi.iter().zip(&cfg.stride).enumerate() {
            let conv = candle_nn::conv2d(c_in, c, cfg.kernel, conv_cfg(stride), vb.pp(format!("phi.{i}")))?;
            phi.push(ConvLayer::new(conv, Some(Activation::Relu)));
            let geometry = PatchConv::new(dims, cfg.kernel, stride, cfg.padding, vb.device())?;
            dims = geometry.output_dims();
            patches.push(geometry);
            c_in = c;
        }
        let sizes: Vec<usize> = std::iter::once(psi_in)
            .chain(cfg.psi.iter().copied())
            .chain(std::iter::once(cfg.actions))
            .collect();
        let psi = sizes
            .windows(2)
            .enumerate()
            .map(|(i, io)| candle_nn::linear(io[0], io[1], vb.pp(format!("psi.{i}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let psi = DenseStack::new(psi, Activation::Relu, false);
        Ok(PaperTunnel {
            folded: Default::default(),
            cfg: cfg.clone(),
            w,
            s,
            t,
            phi,
            patches,
            psi,
        })
    }

    /// The spec the network was built from.
    pub fn config(&self) -> &PaperTunnelConfig {
        &self.cfg
    }

    /// Run the engine's host kernels from now on (`models::layers`): for
    /// inference only, never for a network still being trained.
    ///
    /// It also folds the first convolution through the embedding. The
    /// embedded input is affine in the cells, `base + x * dt` with
    /// `base = w_i + s_j + t_0` and `dt = t_1 - t_0`, and so is a
    /// convolution with zero padding: `conv(base + x dt) = conv_{W'}(x) +
    /// (conv(base) + b)` with `W'[m, 0] = sum_e W[m, e] dt[e]`. The frozen
    /// network runs a one-channel convolution of the raw cells plus a
    /// constant map instead of embedding every cell into `E` channels (the
    /// paper's E = 100: 100x fewer multiply-adds in that layer).
    pub fn freeze(&self) -> candle_core::Result<()> {
        ConvLayer::freeze_chain(&self.phi)?;
        self.psi.freeze()?;
        if let Some(first) = self.phi.first() {
            if self.folded.get().is_none() && self.w.device().is_cpu() {
                let _ = self.folded.set(FoldedEmbedding::new(self, first)?);
            }
        }
        Ok(())
    }

    /// `(base [1, E, W, S], dt [1, E, 1, 1])` of the embedding.
    fn embedding_terms(&self) -> candle_core::Result<(Tensor, Tensor)> {
        let c = &self.cfg;
        let (e, h, w) = (c.embedding, c.width, c.sight);
        let t0 = self.t.get(0)?;
        let dt = (self.t.get(1)? - &t0)?.reshape((1, e, 1, 1))?;
        let base = self
            .w
            .t()?
            .reshape((e, h, 1))?
            .broadcast_add(&self.s.t()?.reshape((e, 1, w))?)?
            .broadcast_add(&t0.reshape((e, 1, 1))?)?
            .unsqueeze(0)?;
        Ok((base, dt))
    }

    /// `N` of states `[N, matrices, W, S]`, or the error naming the shape.
    fn check_states(&self, xs: &Tensor) -> candle_core::Result<usize> {
        let c = &self.cfg;
        match xs.dims() {
            &[n, m, h, w] if (m, h, w) == (c.matrices, c.width, c.sight) => Ok(n),
            d => candle_core::bail!(
                "paper_tunnel takes [N, {}, {}, {}] states, got {d:?}",
                c.matrices,
                c.width,
                c.sight
            ),
        }
    }

    /// The embedded matrices `[N * matrices, E, W, S]` of states `[N, matrices, W, S]`.
    fn embed(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let n = self.check_states(xs)?;
        let c = &self.cfg;
        let x = xs
            .to_dtype(DType::F32)?
            .reshape((n * c.matrices, 1, c.width, c.sight))?;
        let (base, dt) = self.embedding_terms()?;
        x.broadcast_mul(&dt)?.broadcast_add(&base)
    }

    /// The differentiable forward pass that training runs: the embedding
    /// folded into the first convolution (as [`PaperTunnel::freeze`] does,
    /// but in candle ops, so the gradients reach `w`, `s`, `t` and the
    /// kernel), every convolution a channels-last patch gather and one
    /// matmul (candle ops whose backward is cheap on the CPU). The same
    /// function as embedding every cell and running candle's `conv2d`
    /// ([`PaperTunnel::forward_embedded`]), in a fraction of the time.
    pub fn forward_trainable(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let Some(first) = self.phi.first() else {
            return self.forward_embedded(xs);
        };
        let n = self.check_states(xs)?;
        let c = &self.cfg;
        let x = xs
            .to_dtype(DType::F32)?
            .reshape((n * c.matrices, c.width, c.sight, 1))?;
        let (base, dt) = self.embedding_terms()?;
        let conv = first.conv();
        // conv(base + x dt) = conv_{W'}(x) + conv(base) + b, W' = sum_e W[:, e] dt[e].
        let folded = conv.weight().broadcast_mul(&dt)?.sum_keepdim(1)?;
        let offset = self.patches[0].forward(&base.permute((0, 2, 3, 1))?, conv.weight(), conv.bias())?;
        let mut y = self.patches[0]
            .forward(&x, &folded, None)?
            .broadcast_add(&offset)?;
        y = activate(first, y)?;
        for (layer, geometry) in self.phi.iter().zip(&self.patches).skip(1) {
            let conv = layer.conv();
            y = activate(layer, geometry.forward(&y, conv.weight(), conv.bias())?)?;
        }
        // <phi(M0), phi(M1), phi(M2)>, each flattened channel-major.
        self.psi.forward(&y.permute((0, 3, 1, 2))?.reshape((n, ()))?)
    }

    /// The network as the paper draws it, in candle ops: every cell
    /// embedded, then `phi` (candle's `conv2d`) and `psi`. The reference
    /// the other paths are tested against.
    pub fn forward_embedded(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let n = self.check_states(xs)?;
        let mut x = self.embed(xs)?;
        for conv in &self.phi {
            x = conv.forward(&x)?;
        }
        self.psi.forward(&x.reshape((n, ()))?)
    }
}

fn activate(layer: &ConvLayer, y: Tensor) -> candle_core::Result<Tensor> {
    match layer.activation() {
        Some(a) => a.apply(&y),
        None => Ok(y),
    }
}

impl Module for PaperTunnel {
    /// The frozen host path on the CPU once [`PaperTunnel::freeze`] has
    /// run, else [`PaperTunnel::forward_trainable`].
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        match self.folded.get() {
            Some(f) if xs.device().is_cpu() => {
                let n = xs.dim(0)?;
                let mut x = f.forward(self, xs)?;
                for conv in &self.phi[1..] {
                    x = conv.forward(&x)?;
                }
                // <phi(M0), phi(M1), phi(M2)>, each flattened channel-major.
                self.psi.forward(&x.reshape((n, ()))?)
            }
            _ => self.forward_trainable(xs),
        }
    }
}

/// `phi`'s first convolution applied to the raw cells (see
/// [`PaperTunnel::freeze`]).
#[derive(Debug)]
struct FoldedEmbedding {
    /// `W'` `[M, 1, k, k]`, no bias, no activation.
    conv: HostConv2d,
    /// `conv(base) + b`, channels-last `[1, OH, OW, M]`.
    offset: Tensor,
}

impl FoldedEmbedding {
    fn new(net: &PaperTunnel, first: &ConvLayer) -> candle_core::Result<FoldedEmbedding> {
        let conv = first.conv();
        let (base, dt) = net.embedding_terms()?;
        let folded = conv.weight().broadcast_mul(&dt)?.sum_keepdim(1)?;
        // Channels-last: the sum and ReLU run on the conv's NHWC rows, and
        // the next conv reads them without a copy (`HostConv2d`).
        let offset = conv.forward(&base)?.permute((0, 2, 3, 1))?.contiguous()?;
        Ok(FoldedEmbedding {
            conv: HostConv2d::new(&folded, None, conv.config(), None)?.with_channels_last_output(),
            offset,
        })
    }

    /// The first convolution's output (ReLU included) for states `[N, M, W, S]`.
    fn forward(&self, net: &PaperTunnel, xs: &Tensor) -> candle_core::Result<Tensor> {
        let c = &net.cfg;
        let n = net.check_states(xs)?;
        let (m, h, w) = (c.matrices, c.width, c.sight);
        let x = xs.to_dtype(DType::F32)?.reshape((n * m, 1, h, w))?;
        // `[N, OH, OW, M]` (contiguous: the conv's NHWC memory) + offset,
        // ReLU, handed on as an NCHW-shaped channels-last view.
        let y = self.conv.forward(&x)?.permute((0, 2, 3, 1))?;
        y.broadcast_add(&self.offset)?.relu()?.permute((0, 3, 1, 2))
    }
}

impl Architecture for PaperTunnelConfig {
    fn input(&self) -> StateSpec {
        StateSpec {
            dtype: candle_core::DType::I64,
            dims: vec![self.matrices, self.width, self.sight],
        }
    }

    fn actions(&self) -> usize {
        self.actions
    }

    fn convolutional(&self) -> bool {
        true
    }

    fn build(&self, vb: VarBuilder, host_kernels: bool) -> candle_core::Result<BuiltNetwork> {
        BuiltNetwork::frozen(PaperTunnel::new(self, vb)?, host_kernels, PaperTunnel::freeze)
    }
}

#[cfg(test)]
mod tests;
