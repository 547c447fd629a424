//! The embedding + shared-conv Q-network of the tunnel experiment in
//! "Policy Regularization for Legible Behavior", as class `TunnelEmbedNet`
//! of `scripts/make_fixtures.py` writes it.
//!
//! Input: int64 `[N, matrices, rows, cols]`, each cell a value in
//! `0..types` (an occupancy grid per matrix). Cell `(i, j)` of matrix `k`
//! is embedded as `row_emb[i] + col_emb[j] + type_emb[k][x]`, giving
//! `[N, E, rows, cols]` per matrix; the shared conv net `phi` (Conv, ReLU,
//! ...) runs on each matrix, the results are flattened and concatenated in
//! matrix order, and the MLP `psi` (Linear, ReLU, ..., Linear) gives the
//! Q-values.
//!
//! Keys: `row_emb.weight` `[rows, E]`, `col_emb.weight` `[cols, E]`,
//! `type_emb.{k}.weight` `[types, E]`, `phi.{0,2,..}` (Conv2d),
//! `psi.{0,2,..}` (Linear). Every size is a config field; the defaults are
//! the fixture's (3 matrices of 12x20 binary cells, E = 16, convs 16 3x3
//! pad 1 and 8 3x3 stride 2 pad 1, psi 1440 -> 64 -> 32 -> 3).
//!
//! The three embedding lookups and the additions are folded at load time
//! into one table of `matrices * types * rows * cols` rows (23,040 floats
//! for the fixture), so a forward pass is one gather, one layout copy to
//! NCHW, the convs of all matrices as one batch of `N * matrices` images,
//! and the MLP.

use candle_core::{DType, Module, Tensor};
use candle_nn::{Conv2dConfig, VarBuilder};
use serde::{Deserialize, Serialize};

use super::layers::{ConvLayer, DenseStack};
use super::mlp::{linear_layers, sequential_keys};
use super::{Architecture, BuiltNetwork};
use crate::network::StateSpec;
use legible_onnx::ops::activation::Activation;

/// The spec of the embedding + shared-conv tunnel network
/// (`arch = { kind = "tunnel" }`); every field defaults to the fixture's
/// size.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TunnelConfig {
    /// Occupancy matrices per state (3), each run through the shared `phi`.
    #[serde(default = "default_matrices")]
    pub matrices: usize,
    /// Rows of each matrix (12).
    #[serde(default = "default_rows")]
    pub rows: usize,
    /// Columns of each matrix (20).
    #[serde(default = "default_cols")]
    pub cols: usize,
    /// Values a cell may take: rows of each `type_emb` table.
    #[serde(default = "default_types")]
    pub types: usize,
    /// Embedding width `E` (the first conv's input channels).
    #[serde(default = "default_embedding")]
    pub embedding: usize,
    /// The convolutions of `phi`, each followed by a ReLU.
    #[serde(default = "default_convs")]
    pub convs: Vec<TunnelConv>,
    /// Hidden widths of `psi`.
    #[serde(default = "default_hidden")]
    pub hidden: Vec<usize>,
    /// Number of actions `A` (3): the output is `[N, A]`.
    #[serde(default = "default_actions")]
    pub actions: usize,
}

/// One `nn.Conv2d` of `phi` (square kernel; PyTorch's defaults for
/// `stride` and `padding`).
#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TunnelConv {
    /// Output channels.
    pub channels: usize,
    /// Side of the square kernel.
    pub kernel: usize,
    /// Stride along both axes (1).
    #[serde(default = "one")]
    pub stride: usize,
    /// Zero padding on every side (0).
    #[serde(default)]
    pub padding: usize,
}

fn one() -> usize {
    1
}

fn default_matrices() -> usize {
    3
}

fn default_rows() -> usize {
    12
}

fn default_cols() -> usize {
    20
}

fn default_types() -> usize {
    2
}

fn default_embedding() -> usize {
    16
}

fn default_convs() -> Vec<TunnelConv> {
    vec![
        TunnelConv {
            channels: 16,
            kernel: 3,
            stride: 1,
            padding: 1,
        },
        TunnelConv {
            channels: 8,
            kernel: 3,
            stride: 2,
            padding: 1,
        },
    ]
}

fn default_hidden() -> Vec<usize> {
    vec![64, 32]
}

fn default_actions() -> usize {
    3
}

impl TunnelConfig {
    /// `[channels, height, width]` of one matrix after `phi`.
    pub fn phi_output(&self) -> candle_core::Result<[usize; 3]> {
        let (mut c, mut h, mut w) = (self.embedding, self.rows, self.cols);
        for (i, conv) in self.convs.iter().enumerate() {
            let (k, p) = (conv.kernel, conv.padding);
            if conv.stride == 0 || k == 0 || h + 2 * p < k || w + 2 * p < k {
                candle_core::bail!(
                    "conv {i} of phi ({k}x{k}, stride {}, padding {p}) does not fit its {h}x{w} input",
                    conv.stride
                );
            }
            (c, h, w) = (
                conv.channels,
                (h + 2 * p - k) / conv.stride + 1,
                (w + 2 * p - k) / conv.stride + 1,
            );
        }
        Ok([c, h, w])
    }
}

/// The candle-nn module [`TunnelConfig`] describes.
#[derive(Debug, Clone)]
pub(crate) struct Tunnel {
    cfg: TunnelConfig,
    /// `[matrices * types * rows * cols, E]`: row `((k * types + t) * rows
    /// + i) * cols + j` is `type_emb[k][t] + (row_emb[i] + col_emb[j])`.
    table: Tensor,
    /// `[matrices, rows, cols]` i64: `(k * types * rows + i) * cols + j`,
    /// the table row of value 0 at each cell.
    base: Tensor,
    phi: Vec<ConvLayer>,
    psi: DenseStack,
}

impl Tunnel {
    pub fn new(cfg: &TunnelConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let (m, t, r, c, e) = (cfg.matrices, cfg.types, cfg.rows, cfg.cols, cfg.embedding);
        let phi_out: usize = cfg.phi_output()?.iter().product();
        let row = candle_nn::embedding(r, e, vb.pp("row_emb"))?;
        let col = candle_nn::embedding(c, e, vb.pp("col_emb"))?;
        let types = (0..m)
            .map(|k| {
                Ok(candle_nn::embedding(t, e, vb.pp(format!("type_emb.{k}")))?
                    .embeddings()
                    .clone())
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        // Same arithmetic as PyTorch: t + (row + col).
        let pos = row
            .embeddings()
            .unsqueeze(1)?
            .broadcast_add(&col.embeddings().unsqueeze(0)?)?;
        let table = Tensor::stack(&types, 0)?
            .reshape((m, t, 1, 1, e))?
            .broadcast_add(&pos.reshape((1, 1, r, c, e))?)?
            .reshape((m * t * r * c, e))?
            .contiguous()?;
        let base: Vec<i64> = (0..m)
            .flat_map(|k| (0..r * c).map(move |cell| (k * t * r * c + cell) as i64))
            .collect();
        let base = Tensor::from_vec(base, (m, r, c), vb.device())?;
        let mut phi = Vec::with_capacity(cfg.convs.len());
        let mut c_in = e;
        for (i, conv) in cfg.convs.iter().enumerate() {
            let conv_cfg = Conv2dConfig {
                padding: conv.padding,
                stride: conv.stride,
                ..Default::default()
            };
            let key = format!("phi.{}", 2 * i);
            let layer = candle_nn::conv2d(c_in, conv.channels, conv.kernel, conv_cfg, vb.pp(key))?;
            phi.push(ConvLayer::new(layer, Some(Activation::Relu)));
            c_in = conv.channels;
        }
        let mut sizes = vec![m * phi_out];
        sizes.extend(&cfg.hidden);
        sizes.push(cfg.actions);
        let psi = linear_layers(&sizes, &sequential_keys("psi", sizes.len() - 1), &vb)?;
        let psi = DenseStack::new(psi, Activation::Relu, false);
        Ok(Tunnel {
            cfg: cfg.clone(),
            table,
            base,
            phi,
            psi,
        })
    }
}

impl Tunnel {
    /// Run the engine's host kernels from now on (`models::layers`).
    pub fn freeze(&self) -> candle_core::Result<()> {
        ConvLayer::freeze_chain(&self.phi)?;
        self.psi.freeze()
    }
}

impl Module for Tunnel {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let (m, t, r, c) = (self.cfg.matrices, self.cfg.types, self.cfg.rows, self.cfg.cols);
        let n = xs.dim(0)?;
        if xs.dtype() != DType::I64 || xs.dims() != [n, m, r, c] {
            candle_core::bail!(
                "expected I64 [N, {m}, {r}, {c}] cell values, got {:?} {:?}",
                xs.dtype(),
                xs.dims()
            );
        }
        if n == 0 {
            candle_core::bail!("the batch is empty");
        }
        // Out-of-range values would read another matrix's table rows.
        let (lo, hi) = (
            xs.min_all()?.to_scalar::<i64>()?,
            xs.max_all()?.to_scalar::<i64>()?,
        );
        if lo < 0 || hi >= t as i64 {
            let bad = if lo < 0 { lo } else { hi };
            candle_core::bail!("cell value {bad} is out of range: cells take values 0..{t}");
        }
        let stride = Tensor::new((r * c) as i64, xs.device())?;
        let idx = xs
            .broadcast_mul(&stride)?
            .broadcast_add(&self.base)?
            .flatten_all()?;
        let mut x = self
            .table
            .index_select(&idx, 0)?
            .reshape((n * m, r, c, self.cfg.embedding))?
            .permute((0, 3, 1, 2))?
            .contiguous()?;
        for conv in &self.phi {
            x = conv.forward(&x)?;
        }
        self.psi.forward(&x.reshape((n, ()))?)
    }
}

impl Architecture for TunnelConfig {
    fn input(&self) -> StateSpec {
        StateSpec {
            dtype: candle_core::DType::I64,
            dims: vec![self.matrices, self.rows, self.cols],
        }
    }

    fn actions(&self) -> usize {
        self.actions
    }

    fn convolutional(&self) -> bool {
        true
    }

    fn build(&self, vb: VarBuilder, host_kernels: bool) -> candle_core::Result<BuiltNetwork> {
        BuiltNetwork::frozen(Tunnel::new(self, vb)?, host_kernels, Tunnel::freeze)
    }
}
