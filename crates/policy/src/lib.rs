//! **legible-policy**: policy sets. May use: legible-core, legible-onnx, legible-nets, legible-head, candle, serde, toml. No server, no CLI, no training: the Python package stands on this crate.
//!
//! Policy sets: C pretrained policies behind one call that turns B states
//! into the Q tensor `[B, C, A]` the legibility head reads.
//!
//! - [`config`]: the policy set file (TOML), [`PolicySetConfig`] and its
//!   parts;
//! - [`network`]: the [`QNetwork`] trait every format implements
//!   (ONNX plans here, safetensors architectures in `legible_nets::models`);
//! - [`PolicySet`], which loads a file into one of the four [`SetForm`]s:
//!   same-architecture MLPs run as one pass ([`StackedMlp`]), separate
//!   networks, one shared network over per-policy [`View`]s of the state,
//!   one multi-head network, or one Q-table per policy ([`Tables`]).
//!
//! Four CartPole policies that drive the cart to different targets, and
//! the actions that show an observer which target the agent pursues:
//!
//! ```rust
//! use candle_core::Device;
//! use legible_policy::{PolicySet, SetForm};
//! use std::path::Path;
//!
//! let dir = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/cartpole-targets"));
//! let set = PolicySet::load(&dir.join("set.toml"), &Device::Cpu)?;
//! assert_eq!(set.policies(), ["far-left", "left", "right", "far-right"]);
//! // Four ONNX MLPs of one architecture: stacked into one pass.
//! assert!(matches!(set.form(), SetForm::Stacked { .. }));
//!
//! let states = legible_core::arrays::read(&dir.join("states.npy"))?.remove(0).1; // f32 [64, 4]
//! let q = set.q_values(&states)?;
//! assert_eq!(q.dims(), [64, 4, 2]); // [B, C, A]
//!
//! // Pursue "far-right" in every state, with the file's observer and alpha.
//! let pursued = vec![set.policy_index("far-right")?; 64];
//! let out = set.legibility(&q, &pursued, &set.head(None)?)?;
//! assert_eq!(out.legible_action.len(), 64);
//! assert!(out.legible_action.iter().all(|&a| a < 2));
//! # Ok::<(), legible_policy::Error>(())
//! ```

#![warn(missing_docs)]

mod act;
mod checks;
pub mod config;
pub mod error;
mod load;
mod set;
mod stacked;
mod tabular;
mod view;

pub use act::{ActRows, RowPrior};
pub use checks::{StateCheck, F32_EXACT_INT};
pub use config::{
    LegibilityConfig, NetworkConfig, ObserverConfig, PolicyConfig, PolicySetConfig, StateConfig, ViewConfig,
};
pub use error::{Error, Result};
/// The network layer, re-exported: a policy set is built of [`QNetwork`]s.
pub use legible_nets::network;
pub use legible_nets::{Layout, QNetwork, StateSpec};
pub use set::{PolicySet, Query, SetForm, SetSettings, States};
pub use stacked::StackedMlp;
pub use tabular::Tables;
pub use view::View;
