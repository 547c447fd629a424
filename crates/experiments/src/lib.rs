//! **legible-experiments**: the paper's experiments. May use: legible-policy and everything below it, candle-nn (training), rand, plotters and png (figures), indicatif (progress bars), sha2 (file identities), anyhow. Nothing of the server or the CLI.
//!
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
//! - [`plot`]: what the figures are drawn with (plotters on an RGB buffer,
//!   a committed font, PNG output: [`Image`]).
//! - [`progress`]: the progress bars of the long commands (indicatif on
//!   stderr, drawn only on a terminal).
//!
//! Inside, not public: `adam`, the fused Adam the tunnel trainer uses on
//! the CPU, and `seeded_init`, variables initialised from a seeded
//! generator, so a training run's `--seed` reproduces it.
//!
//! # Example
//!
//! A greedy grid-world policy from the optimal Q-values walks from the
//! empty corner up the wall to goal `g0`; an agent rolls through a seeded
//! tunnel of the paper's size, one column per step:
//!
//! ```rust
//! use legible_experiments::gridworld::{self, Action, QTable};
//! use legible_experiments::tunnel::env::STAY;
//! use legible_experiments::{Agent, Tunnel, TunnelParams};
//! use rand::rngs::StdRng;
//! use rand::SeedableRng;
//!
//! let goal = gridworld::GOALS[0]; // top-left
//! let q = gridworld::optimal_q(goal, 0.9);
//! let table = QTable { goal, values: q.iter().map(|&v| v as f32).collect() };
//! let walk = gridworld::rollout(&table.greedy(), gridworld::CORNER_START, goal);
//! assert!(walk.reached);
//! assert_eq!(walk.actions, vec![Action::Up; 6]);
//!
//! let params = TunnelParams::default(); // 200 columns, 12 rows, sight 20
//! let tunnel = Tunnel::generate(&params, &mut StdRng::seed_from_u64(7));
//! let mut agent = Agent::new(&tunnel, tunnel.start_rows[0], 0);
//! let state = agent.observe(&tunnel); // [2 + C, W, S], flattened
//! assert_eq!(state.len(), (2 + params.colors) * params.width * params.sight);
//! while !agent.done {
//!     agent.step(&tunnel, STAY);
//! }
//! assert!(agent.success() || agent.crashed);
//! ```

#![warn(missing_docs)]

pub(crate) mod adam;
pub mod gridworld;
pub mod plot;
pub mod progress;
pub(crate) mod seeded_init;
pub mod tunnel;

pub use plot::Image;
pub use tunnel::{Agent, Tunnel, TunnelParams};
