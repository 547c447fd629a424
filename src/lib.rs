//! legible: serve pretrained reinforcement-learning policies legibly
//! (Persiani & Hellstrom, "Policy Regularization for Legible Behavior").
//!
//! This crate is the workspace's front door: the `legible` binary (CLI) and
//! one import path for the layer crates below it, re-exported under the
//! module names the CLI, the tests and the benches use. A Rust user who
//! wants only the engine depends on a layer crate directly (`legible-policy`
//! for sets and the legibility head, `legible-onnx` for ONNX plans), which
//! compiles no server, training or plotting code.
//!
//! | module | crate | stage |
//! |---|---|---|
//! | [`error`], [`engine`], [`arrays`] | `legible-core` | typed error, host kernels, threads, npy |
//! | [`onnx`] | `legible-onnx` | ONNX load -> graph -> plan |
//! | [`convert`] | `legible-torch` | PyTorch checkpoints without Python |
//! | [`models`], [`policy::network`] | `legible-nets` | Q-networks (QNetwork, safetensors architectures) |
//! | [`legibility`] | `legible-head` | the legibility head |
//! | [`policy`] | `legible-policy` | policy sets |
//! | [`server`] | `legible-serve` | HTTP serving |
//! | [`experiments`] | `legible-experiments` | the paper's experiments |
//! | [`bench`](mod@bench) | this crate | timing statistics for `legible bench` |

pub mod bench;

pub use legible_core::{activation, arrays, engine, error, Error, Result};
pub use legible_experiments as experiments;
pub use legible_head as legibility;
pub use legible_nets::models;
pub use legible_onnx as onnx;
pub use legible_policy as policy;
pub use legible_serve as server;
pub use legible_torch as convert;
