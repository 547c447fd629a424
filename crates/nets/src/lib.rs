//! legible-nets: Q-networks, whatever file they came from.
//!
//! What it is: the [`QNetwork`] trait (input spec, output dims, forward,
//! the dense layers a policy set may stack) with its two implementations:
//! [`OnnxNetwork`] over an ONNX plan, and [`SafetensorsNetwork`], one of the
//! safetensors architectures in [`models`] (MLP, Nature CNN, dueling, the
//! tunnel networks) built from an [`ArchSpec`]. [`PaperTunnel`] is also a
//! trainable candle-nn module (`legible train tunnel` uses it).
//!
//! What it may use: legible-core, legible-onnx, legible-torch (checkpoints
//! read as tensors), candle and candle-nn, safetensors, serde, serde_json
//! (a safetensors header's metadata). Nothing above it: no policy sets, no
//! legibility head, no server, no CLI.
//!
//! Any model file becomes a [`QNetwork`] through [`load_network`]: ONNX,
//! safetensors, a `torch.save` state dict (CleanRL's `.cleanrl_model`) or
//! an SB3 `.zip`, the architecture of weights given by an [`ArchSpec`] or
//! inferred from the tensors' names and shapes ([`mod@infer`]).
//!
//! The CartPole Q-network from its safetensors weights and from its ONNX
//! export gives the same Q-values, and those PyTorch computed:
//!
//! ```rust
//! use candle_core::Device;
//! use legible_nets::{ArchSpec, OnnxNetwork, QNetwork, SafetensorsNetwork};
//! use std::path::Path;
//!
//! let dir = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/cartpole"));
//! // The `arch` table of a policy set file: CleanRL's 4-120-84-2 QNetwork.
//! let spec: ArchSpec = toml::from_str("kind = 'mlp'\ninput = 4\nhidden = [120, 84]\nactions = 2")?;
//! let st = SafetensorsNetwork::load(&dir.join("cartpole.safetensors"), &spec, &Device::Cpu)?;
//! let onnx = OnnxNetwork::load(&dir.join("cartpole.onnx"), &Device::Cpu)?;
//! assert_eq!(st.input(), onnx.input()); // F32 [N, 4]
//!
//! let states = legible_core::arrays::read(&dir.join("states.npy"))?.remove(0).1; // [64, 4]
//! let torch = legible_core::arrays::read(&dir.join("qvalues.npy"))?.remove(0).1; // [64, 2]
//! for net in [&st as &dyn QNetwork, &onnx] {
//!     let q = net.forward(&states)?;
//!     assert_eq!(q.dims(), [64, 2]);
//!     let diff = (q - &torch)?.abs()?.max_all()?.to_scalar::<f32>()?;
//!     assert!(diff < 1e-4, "{} is {diff} off", net.source().display());
//! }
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

#![warn(missing_docs)]

pub mod checkpoint;
pub mod error;
pub mod infer;
pub mod models;
pub mod network;

pub use checkpoint::{load_network, load_network_as, ModelFile, Weights, VECNORMALIZE_FILE};
pub use error::{Error, Result};
pub use infer::{infer, inline_toml, Inferred};
pub use models::paper_tunnel::{PaperTunnel, PaperTunnelConfig};
pub use models::{ArchSpec, SafetensorsNetwork};
pub use network::{Layout, LogitsNetwork, NormalizedNetwork, OnnxNetwork, Outputs, QNetwork, StateSpec};
