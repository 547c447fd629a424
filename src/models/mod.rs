//! Q-network architectures for weights that come as safetensors (or as a
//! PyTorch state dict converted by `legible convert`): a small serde spec
//! per architecture, candle-nn modules built with `new(cfg, vb)`, and the
//! state-dict key names PyTorch writes (`network.0.weight`, ...).
//!
//! The spec sits in the policy set file as `arch = { kind = "mlp", ... }`.

pub mod mlp;
pub mod paper_tunnel;

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use serde::Deserialize;

use crate::engine::dense::DenseLayer;
use crate::error::{Error, Result};
use crate::policy::network::{QNetwork, StateSpec};

/// Which architecture a safetensors file holds, with its sizes.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ArchSpec {
    Mlp(mlp::MlpConfig),
    /// The paper's tunnel Q-network (`models::paper_tunnel`).
    PaperTunnel(paper_tunnel::PaperTunnelConfig),
}

impl ArchSpec {
    /// The per-row input the architecture takes.
    pub fn input(&self) -> StateSpec {
        match self {
            ArchSpec::Mlp(c) => StateSpec {
                dtype: DType::F32,
                dims: vec![c.input],
            },
            ArchSpec::PaperTunnel(c) => StateSpec {
                dtype: DType::I64,
                dims: vec![c.matrices, c.width, c.sight],
            },
        }
    }

    pub fn actions(&self) -> usize {
        match self {
            ArchSpec::Mlp(c) => c.actions,
            ArchSpec::PaperTunnel(c) => c.actions,
        }
    }
}

/// A network built from a spec and a (memory-mapped) safetensors file.
pub struct SafetensorsNetwork {
    path: PathBuf,
    spec: ArchSpec,
    input: StateSpec,
    module: Box<dyn Module + Send + Sync>,
    dense: Option<Vec<DenseLayer>>,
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
        let invalid = |reason: String| Error::InvalidModel {
            path: path.to_path_buf(),
            reason,
        };
        std::fs::metadata(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        // SAFETY: the file is mapped read-only; like every mmap it must not
        // be truncated while the network is alive, which the README says.
        let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[path], DType::F32, device) }
            .map_err(|e| invalid(format!("not a readable safetensors file: {e}")))?;
        let (module, dense): (Box<dyn Module + Send + Sync>, _) = match spec {
            ArchSpec::Mlp(cfg) => {
                let mlp = mlp::Mlp::new(cfg, vb).map_err(|e| invalid(e.to_string()))?;
                let dense = Some(mlp.dense_layers().map_err(|e| invalid(e.to_string()))?);
                (Box::new(mlp), dense)
            }
            ArchSpec::PaperTunnel(cfg) => {
                let net = paper_tunnel::PaperTunnel::new(cfg, vb).map_err(|e| invalid(e.to_string()))?;
                (Box::new(net), None)
            }
        };
        Ok(SafetensorsNetwork {
            path: path.to_path_buf(),
            input: spec.input(),
            spec: spec.clone(),
            module,
            dense,
        })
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
        let want = &self.input;
        if states.dtype() != want.dtype || states.dims().get(1..) != Some(want.dims.as_slice()) {
            return Err(Error::input(
                "states",
                format!("expected {want}, got {:?} {:?}", states.dtype(), states.dims()),
            ));
        }
        self.module
            .forward(states)
            .map_err(|e| Error::tensor(format!("running {}", self.path.display()), e))
    }

    fn dense_layers(&self) -> Option<Vec<DenseLayer>> {
        self.dense.clone()
    }
}
