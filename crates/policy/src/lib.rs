//! Policy sets: C pretrained policies behind one call that turns B states
//! into the Q tensor `[B, C, A]` the legibility head reads.
//!
//! - [`config`]: the policy set file (TOML);
//! - [`network`]: the [`network::QNetwork`] trait every format implements
//!   (ONNX plans here, safetensors architectures in `legible_nets::models`);
//! - [`stacked`]: same-architecture MLPs run as one pass;
//! - [`view`]: per-policy views of the state for a shared network;
//! - [`tabular`]: one Q-table per policy;
//! - [`set`]: [`PolicySet`], which loads a file into one of the four
//!   forms.

pub mod config;
mod load;
pub mod set;
pub mod stacked;
pub mod tabular;
pub mod view;

pub use config::PolicySetConfig;
/// The network layer, re-exported: a policy set is built of [`QNetwork`]s.
pub use legible_nets::network;
pub use legible_nets::{QNetwork, StateSpec};
pub use set::{PolicySet, SetForm, SetSettings};
