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
//! | [`build_info`] | this crate | the git commit the build came from |
//!
//! # Example
//!
//! Load a policy set of four CartPole policies, compute their Q-values
//! `[B, C, A]` for a batch of states, and the legible action of each state
//! for an agent that pursues the "left" target:
//!
//! ```rust
//! use candle_core::Device;
//! use legible::policy::PolicySet;
//! use std::path::Path;
//!
//! let dir = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/models/cartpole-targets"));
//! let set = PolicySet::load(&dir.join("set.toml"), &Device::Cpu)?;
//! let states = legible::arrays::read(&dir.join("states.npy"))?.remove(0).1; // f32 [64, 4]
//! let q = set.q_values(&states)?;
//! assert_eq!(q.dims(), [64, set.n_policies(), set.n_actions()]);
//!
//! let pursued = vec![set.policy_index("left")?; 64];
//! let out = set.legibility(&q, &pursued, &set.head(None)?)?;
//! assert_eq!(out.legible_action.len(), 64);
//! # Ok::<(), legible::Error>(())
//! ```

#![warn(missing_docs)]

pub mod bench;
pub mod build_info;

pub use legible_core::{activation, arrays, engine, error, files, limits, Error, Result};
pub use legible_experiments as experiments;
pub use legible_head as legibility;
pub use legible_nets::models;
pub use legible_nets::{checkpoint, infer};
pub use legible_onnx as onnx;
pub use legible_policy as policy;
pub use legible_serve as server;
pub use legible_torch as convert;
