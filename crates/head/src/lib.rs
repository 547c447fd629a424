//! **legible-head**: the legibility head. May use: legible-core (host helpers, error), candle, rand, serde. It knows nothing of how the Q-values were computed: no model formats, no policy sets, no server.
//!
//! The Mirror Agent Model (Persiani & Hellstrom, "Policy regularization for
//! legible behavior", Method section): legible action selection on top of
//! the Q-values of a set of pretrained policies.
//!
//! The agent pursues one policy `pi_R` out of a set `Pi` of `C` policies.
//! The observer (the agent's second-order theory of mind) turns its own
//! Q-values `Q_H(pi, s, .)` into action probabilities with a function `g`
//! ([`ObserverModel`]) and infers the pursued policy by Bayes' rule:
//!
//! ```text
//! P^H(a | pi, s)  = g(Q_H(pi, s, .))[a]
//! P^H(pi | s, a)  = P^H(a | pi, s) P^H(pi) / sum_pi' P^H(a | pi', s) P^H(pi')
//! Q_leg(s, a)     = Q_R(pi_R, s, a) + alpha * log P^H(pi_R | s, a)
//! ```
//!
//! `-log P^H(pi_R | s, a)` is the cross-entropy between the agent's policy
//! distribution (all mass on `pi_R`) and the observer's posterior, the
//! paper's Eq. 1; `Q_leg` is Eq. 2. The legible action is `argmax_a Q_leg`.
//!
//! [`LegibilityHead::compute`] takes `Q_R` and (optionally) `Q_H` as
//! `[B, C, A]` tensors for a batch of `B` states and returns every
//! intermediate as a [`LegibilityOutput`]. Everything is computed in log
//! space (log-softmax, logsumexp), so for finite inputs every output is
//! finite unless a probability is exactly zero: a Boltzmann observer with
//! Q gaps of `1e4` at `tau = 0.01` gives log-probabilities near `-1e6`, not
//! `NaN`. (Log-probabilities below `-f64::MAX` clamp there, and `Q_leg`
//! clamps to the f32 range.)
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use legible_head::{LegibilityHead, LegibilityInputs, ObserverModel};
//!
//! // One state, two policies, two actions; the agent pursues policy 0.
//! let q = Tensor::new(&[[[1.0f32, 0.9], [2.0, 0.0]]], &Device::Cpu).unwrap();
//! let head = LegibilityHead::new(ObserverModel::Boltzmann { tau: 1.0 }, 1.0)?;
//! let out = head.compute(&LegibilityInputs::new(&q, &[0]))?;
//! // Policy 1 also favours action 0, so action 1 tells the observer more.
//! assert_eq!((out.greedy_action[0], out.legible_action[0]), (0, 1));
//! # Ok::<(), legible_core::Error>(())
//! ```
//!
//! # Zero probabilities
//!
//! Only the epsilon-greedy family with `eps = 0` ([`ObserverModel::Greedy`])
//! and zero prior entries give exact zeros:
//!
//! - if `P^H(a | pi_R, s) = 0` (or `P^H(pi_R) = 0`), the observer could never
//!   attribute `a` to `pi_R`: `Q_leg(s, a) = -inf` (for `alpha > 0`) and `a`
//!   is never chosen, unless every action's `Q_leg` is `-inf`, in which case
//!   the legible action falls back to the greedy action `argmax Q_R(pi_R)`;
//! - if an action has probability zero under every policy with non-zero
//!   prior, the observation carries no information and its posterior column
//!   is the prior itself (it still sums to 1);
//! - with `alpha = 0` the regulariser is switched off: `Q_leg = Q_R(pi_R)`
//!   exactly, so the legible action is the greedy one.
//!
//! # Paths
//!
//! Contiguous f32 CPU tensors take a fused host kernel: a few flat passes
//! over the batch in f64 with inlined, vectorizable `exp`/`ln` (compiled at
//! the engine's SIMD level through `simd::dispatch`, with FMA where the
//! level has it), linear space where that is
//! exact and log space for the entries that would underflow, no candle ops
//! and one allocation per output. Anything else (another device, another
//! dtype, a strided view) takes a chain of candle ops on the tensors'
//! device, in f64 where the device has it. [`LegibilityHead::compute_ops`]
//! forces the second. Both agree with the f64 [`reference`](mod@reference) implementation
//! within `1e-5` (relative, for values beyond 1 in magnitude).
//!
//! The [`sequential`] observer keeps a belief over `Pi` across an episode
//! and uses it as the prior; [`metrics`] accumulates the paper's `L` and
//! `L_gain`.

#![warn(missing_docs)]

mod fused;
mod head;
mod host;
mod math;
pub mod metrics;
pub mod observer;
mod ops;
mod probs;
mod rare;
pub mod reference;
mod rows;
mod select;
pub mod sequential;

use candle_core::Tensor;

pub use head::{LegibilityHead, PRIOR_TOLERANCE};
pub use host::{HostPrior, LegibilityRows};
pub use metrics::{legibility_gain, LegibilityAccumulator};
pub use observer::ObserverModel;
pub use select::argmax_lowest;
use select::sample_softmax;
pub use sequential::{Belief, SequentialObserver};

/// The pursued policy `pi_R`, one index into `Pi` per row.
#[derive(Debug, Clone, Copy)]
pub enum Pursued<'a> {
    /// Host indices, one per row.
    Indices(&'a [usize]),
    /// A `[B]` integer tensor (u8, u32, i16, i32 or i64), any device.
    Tensor(&'a Tensor),
}

impl<'a> From<&'a [usize]> for Pursued<'a> {
    fn from(v: &'a [usize]) -> Self {
        Pursued::Indices(v)
    }
}

impl<'a> From<&'a Vec<usize>> for Pursued<'a> {
    fn from(v: &'a Vec<usize>) -> Self {
        Pursued::Indices(v)
    }
}

impl<'a, const N: usize> From<&'a [usize; N]> for Pursued<'a> {
    fn from(v: &'a [usize; N]) -> Self {
        Pursued::Indices(v)
    }
}

impl<'a> From<&'a Tensor> for Pursued<'a> {
    fn from(t: &'a Tensor) -> Self {
        Pursued::Tensor(t)
    }
}

/// The observer's prior `P^H(Pi)` for each row.
#[derive(Debug, Clone, Copy, Default)]
pub enum Prior<'a> {
    /// `1 / C` for every policy (the paper's ignorant observer).
    #[default]
    Uniform,
    /// A `[B, C]` tensor of probabilities: non-negative, each row summing to
    /// 1 within `1e-4`.
    Probs(&'a Tensor),
    /// One [`Belief`] per row (the sequential observer's state), in log space.
    Beliefs(&'a [Belief]),
}

/// What [`LegibilityHead::compute`] reads.
#[derive(Debug, Clone, Copy)]
pub struct LegibilityInputs<'a> {
    /// The agent's Q-values `Q_R`, `[B, C, A]`, float (f32 for the fast path).
    pub q_r: &'a Tensor,
    /// The observer's Q-values `Q_H`, `[B, C, A]`; `None` means `Q_R`.
    pub q_h: Option<&'a Tensor>,
    /// The pursued policy per row.
    pub pursued: Pursued<'a>,
    /// The observer's prior over policies.
    pub prior: Prior<'a>,
}

impl<'a> LegibilityInputs<'a> {
    /// `Q_R` and `pi_R`; the observer uses `Q_R` and a uniform prior.
    pub fn new(q_r: &'a Tensor, pursued: impl Into<Pursued<'a>>) -> Self {
        LegibilityInputs {
            q_r,
            q_h: None,
            pursued: pursued.into(),
            prior: Prior::Uniform,
        }
    }

    /// Gives the observer its own Q-values.
    pub fn observer_q(mut self, q_h: &'a Tensor) -> Self {
        self.q_h = Some(q_h);
        self
    }

    /// Sets the observer's prior.
    pub fn prior(mut self, prior: Prior<'a>) -> Self {
        self.prior = prior;
        self
    }
}

/// Everything the head computes for a batch of `B` states, `C` policies and
/// `A` actions. Tensors are f32 on the inputs' device.
#[derive(Debug, Clone)]
pub struct LegibilityOutput {
    /// `P^H(a | pi, s)`, `[B, C, A]`: each `[b, c, :]` sums to 1.
    pub action_probs: Tensor,
    /// `P^H(pi | s, a)` for every candidate action, `[B, C, A]`: each
    /// `[b, :, a]` sums to 1.
    pub posterior: Tensor,
    /// `Q_R(pi_R, s, a) + alpha * log P^H(pi_R | s, a)`, `[B, A]`; `-inf`
    /// where the observer gives the action zero probability under `pi_R`.
    pub q_leg: Tensor,
    /// `argmax_a Q_leg` per row (ties to the lowest index; the greedy action
    /// if every `Q_leg` of the row is `-inf`).
    pub legible_action: Vec<u32>,
    /// `argmax_a Q_R(pi_R, s, a)` per row (ties to the lowest index).
    pub greedy_action: Vec<u32>,
    /// `pi_R` per row, as validated.
    pub pursued: Vec<usize>,
}

impl LegibilityOutput {
    /// The batch size `B`.
    pub fn batch(&self) -> usize {
        self.pursued.len()
    }

    /// Samples one action per row from `softmax(Q_leg / tau)` (what the
    /// authors' published code does instead of the argmax). Actions whose
    /// `Q_leg` is `-inf` have probability zero; a row whose `Q_leg` is all
    /// `-inf` gives its greedy action. `tau` must be finite and `> 0`.
    pub fn sample_actions<R: rand::Rng + ?Sized>(
        &self,
        tau: f64,
        rng: &mut R,
    ) -> legible_core::Result<Vec<u32>> {
        let b = self.batch();
        let q = host_values(&self.q_leg, "q_leg")?;
        let a = q.len().checked_div(b).unwrap_or(0);
        let mut out = Vec::with_capacity(b);
        for (row, &greedy) in self.greedy_action.iter().enumerate() {
            let picked = sample_softmax(&q[row * a..(row + 1) * a], tau, rng)?;
            out.push(picked.map_or(greedy, |i| i as u32));
        }
        Ok(out)
    }

    /// `P^H(pi_R | s, a)` for the action taken in each row (`actions[b] < A`),
    /// the quantity the paper's legibility `L` averages.
    pub fn pursued_posterior(&self, actions: &[usize]) -> legible_core::Result<Vec<f64>> {
        let b = self.batch();
        if actions.len() != b {
            return Err(legible_core::Error::argument(
                "actions",
                format!("expected one action per row ({b}), got {}", actions.len()),
            ));
        }
        let (_, c, a) = self
            .posterior
            .dims3()
            .map_err(|e| legible_core::Error::tensor("posterior", e))?;
        let post = host_values(&self.posterior, "posterior")?;
        let mut out = Vec::with_capacity(b);
        for (row, (&act, &pi)) in actions.iter().zip(&self.pursued).enumerate() {
            if act >= a {
                return Err(legible_core::Error::argument(
                    "actions",
                    format!("row {row}: action {act} out of range for {a} actions"),
                ));
            }
            out.push(post[(row * c + pi) * a + act] as f64);
        }
        Ok(out)
    }

    /// `max_a P^H(pi_R | s, a)` per row: the posterior of the most legible
    /// action, the most one step can show this observer. Its mean over the
    /// visited states bounds `L` from above on those states.
    pub fn most_legible_posterior(&self) -> legible_core::Result<Vec<f64>> {
        let (_, c, a) = self
            .posterior
            .dims3()
            .map_err(|e| legible_core::Error::tensor("posterior", e))?;
        let post = host_values(&self.posterior, "posterior")?;
        Ok(self
            .pursued
            .iter()
            .enumerate()
            .map(|(row, &pi)| {
                let at = (row * c + pi) * a;
                post[at..at + a].iter().fold(0.0f64, |m, &p| m.max(p as f64))
            })
            .collect())
    }
}

/// A tensor's f32 values on the host (zero-copy where possible).
fn host_values(t: &Tensor, what: &str) -> legible_core::Result<Vec<f32>> {
    legible_core::engine::host::with_f32(t, |s| s.to_vec())
        .map(Ok)
        .unwrap_or_else(|| legible_core::engine::host::to_f32_vec(t))
        .map_err(|e| legible_core::Error::tensor(what, e))
}
