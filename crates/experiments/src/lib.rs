//! The paper's experiments, run through the same engine that serves users:
//! each experiment trains (or ships) its policies as an ordinary policy set,
//! loads it with [`legible_policy::PolicySet`], and asks the legibility head
//! for the original and the legible actions.
//!
//! - [`gridworld`]: 7x7 grid, three goals in three corners, one tabular
//!   Q-learning policy per goal; the figure of original against legible
//!   policies ("Grid-world experiment").
//! - [`tunnel`]: the tunnel environment, double-DQN training of the paper's
//!   tunnel Q-network, the legible evaluation (reward ratios, success, L,
//!   L_gain per alpha) and its trajectory figures ("Deep Q-Network
//!   experiment").
//! - [`raster`]: the small RGB canvas and PNG writer the figures use.
//! - [`adam`]: the fused Adam the tunnel trainer uses on the CPU.
//! - [`seeded_init`]: variables initialised from a seeded generator, so a
//!   training run's `--seed` reproduces it.

pub mod adam;
pub mod gridworld;
pub mod raster;
pub mod seeded_init;
pub mod tunnel;
