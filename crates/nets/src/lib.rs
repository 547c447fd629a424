//! legible-nets: Q-networks, whatever file they came from.
//!
//! What it is: the [`QNetwork`] trait (input spec, output dims, forward,
//! the dense layers a policy set may stack) with its two implementations:
//! [`network::OnnxNetwork`] over an ONNX plan, and the safetensors
//! architectures in [`models`] (MLP, Nature CNN, dueling, the tunnel
//! networks), each a candle-nn module built from a serde spec.
//!
//! What it may use: legible-core, legible-onnx, candle and candle-nn,
//! safetensors, serde. Nothing above it: no policy sets, no legibility
//! head, no server, no CLI.

pub mod models;
pub mod network;

pub use network::{QNetwork, StateSpec};
