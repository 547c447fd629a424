//! legible: serve pretrained reinforcement-learning policies legibly
//! (Persiani & Hellstrom, "Policy Regularization for Legible Behavior").
//!
//! This crate is the workspace's front door: the `legible` binary (CLI) and
//! one import path for the layer crates below it, each re-exported under
//! its crate's own name (`legible::head` is `legible-head`, and so on). A Rust user who
//! wants only the engine depends on a layer crate directly (`legible-policy`
//! for sets and the legibility head, `legible-onnx` for ONNX plans), which
//! compiles no server, training or plotting code.
//!
//! | module | crate | stage |
//! |---|---|---|
//! | [`error`] | every crate | one error over the layers' own |
//! | [`engine`], [`arrays`] | `legible-core` | host kernels, threads, npy |
//! | [`onnx`] | `legible-onnx` | ONNX load -> graph -> plan |
//! | [`torch`] | `legible-torch` | PyTorch checkpoints without Python |
//! | [`nets`] | `legible-nets` | Q-networks (QNetwork, safetensors architectures, checkpoints) |
//! | [`head`] | `legible-head` | the legibility head |
//! | [`policy`] | `legible-policy` | policy sets |
//! | [`serve`] | `legible-serve` | HTTP and gRPC serving |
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

pub mod error;

pub use error::{Error, Result};
pub use legible_core::{activation, arrays, engine, files, limits};
pub use legible_experiments as experiments;
pub use legible_head as head;
pub use legible_nets as nets;
pub use legible_onnx as onnx;
pub use legible_policy as policy;
pub use legible_serve as serve;
pub use legible_torch as torch;

/// The book's Rust examples (`docs/src/*.md`), compiled and run as this
/// crate's doctests so that the book cannot drift from the API: one item
/// per page that has ```` ```rust ```` blocks (CONTRIBUTING.md, "Examples
/// in the book are tests"). Only built by `cargo test --doc`.
#[cfg(doctest)]
// `console,no-run` and `python,no-run` mark blocks for tests/book.rs and
// python/tests/test_book.py; rustdoc skips them (not Rust) but takes
// `no-run` for a misspelt `no_run`.
#[allow(rustdoc::invalid_codeblock_attributes)]
pub mod book {
    #[doc = include_str!("../docs/src/getting-started.md")]
    pub struct GettingStarted;
    #[doc = include_str!("../docs/src/checkpoints.md")]
    pub struct Checkpoints;
    #[doc = include_str!("../docs/src/legibility.md")]
    pub struct Legibility;
}
