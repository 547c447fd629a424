//! The observer's action model `g`: how the observer turns the Q-values of
//! one candidate policy in one state into `P^H(a | pi, s)`.

use super::math::log1p_rest;
use serde::{Deserialize, Serialize};

use legible_core::{Error, Result};

/// The function `g` of the paper: `P^H(a | pi, s) = g(Q^H(pi, s, .))[a]`.
///
/// Deserializes from a tagged table, as a policy-set file carries it:
/// `{"kind": "boltzmann", "tau": 0.1}`, `{"kind": "epsilon_greedy", "eps": 0.05}`
/// or `{"kind": "greedy"}`. Deserializing does not check the parameters;
/// [`ObserverModel::validate`] does (and [`super::LegibilityHead::new`] calls it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ObserverModel {
    /// `softmax(Q / tau)`, computed as a log-softmax (`tau > 0`). Every action
    /// has a non-zero probability, however large the Q gaps.
    Boltzmann {
        /// The temperature: small `tau` concentrates the mass on the
        /// argmax, large `tau` spreads it toward uniform.
        tau: f64,
    },
    /// `1 - eps + eps/|A|` on the argmax, `eps/|A|` elsewhere (`eps` in
    /// `[0, 1]`). With `k` tied maxima each gets `(1 - eps)/k + eps/|A|`.
    /// With `eps = 0` every non-maximal action has probability exactly zero.
    EpsilonGreedy {
        /// The mass spread uniformly over all `|A|` actions.
        eps: f64,
    },
    /// `EpsilonGreedy { eps: 0 }`: ties share the mass, the rest get zero.
    Greedy,
}

impl ObserverModel {
    /// Checks the parameters: `tau` finite and `> 0` (and not subnormal),
    /// `eps` in `[0, 1]`.
    pub fn validate(&self) -> Result<()> {
        match *self {
            ObserverModel::Boltzmann { tau } => {
                // Normal, so that 1 / tau is finite.
                if !(tau.is_finite() && tau >= f64::MIN_POSITIVE) {
                    return Err(Error::argument(
                        "tau",
                        format!("the Boltzmann observer's temperature must be finite and > 0, got {tau}"),
                    ));
                }
            }
            ObserverModel::EpsilonGreedy { eps } => {
                if !(0.0..=1.0).contains(&eps) {
                    return Err(Error::argument(
                        "eps",
                        format!("the epsilon-greedy observer's eps must be in [0, 1], got {eps}"),
                    ));
                }
            }
            ObserverModel::Greedy => {}
        }
        Ok(())
    }

    /// `eps` for the epsilon-greedy family, `None` for Boltzmann.
    pub(crate) fn eps(&self) -> Option<f64> {
        match *self {
            ObserverModel::Boltzmann { .. } => None,
            ObserverModel::EpsilonGreedy { eps } => Some(eps),
            ObserverModel::Greedy => Some(0.0),
        }
    }

    /// Whether `g` can give an action probability exactly zero (the
    /// epsilon-greedy family with `eps = 0`).
    pub(crate) fn has_zeros(&self) -> bool {
        self.eps() == Some(0.0)
    }

    /// `log P^H(a | pi, s)` for one policy in one state: `q` holds the
    /// `|A|` observer Q-values, `out` receives `|A|` log-probabilities
    /// (`-inf` where `g` gives exactly zero). `q` must be finite and the
    /// model valid; the caller checks both.
    pub fn log_probs_into(&self, q: &[f32], out: &mut [f64]) {
        debug_assert_eq!(q.len(), out.len());
        if q.is_empty() {
            return;
        }
        let m = q.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        match *self {
            ObserverModel::Boltzmann { tau } => {
                for (o, &x) in out.iter_mut().zip(q) {
                    // Clamped: a log-probability below -f64::MAX is not -inf.
                    *o = ((x as f64 - m as f64) / tau).max(f64::MIN);
                }
                // The argmax's z is 0: ln_1p of the others' share, so that
                // its log-probability keeps its digits (-4e-18, not 0).
                let lse = log1p_rest(out.iter().copied());
                for o in out.iter_mut() {
                    *o -= lse;
                }
            }
            ObserverModel::EpsilonGreedy { .. } | ObserverModel::Greedy => {
                let eps = self.eps().unwrap_or(0.0);
                let k = q.iter().filter(|&&x| x == m).count();
                let (hi, lo) = eps_greedy_masses(eps, k, q.len());
                let (hi, lo) = (hi.ln(), lo.ln());
                for (o, &x) in out.iter_mut().zip(q) {
                    *o = if x == m { hi } else { lo };
                }
            }
        }
    }

    /// `P^H(a | pi, s)` for one policy in one state (see [`Self::log_probs_into`]).
    pub fn probs(&self, q: &[f32]) -> Vec<f64> {
        let mut out = vec![0.0; q.len()];
        self.log_probs_into(q, &mut out);
        out.iter_mut().for_each(|x| *x = x.exp());
        out
    }
}

/// The epsilon-greedy masses `(on each of the k maxima, elsewhere)` for
/// `n` actions.
pub(crate) fn eps_greedy_masses(eps: f64, k: usize, n: usize) -> (f64, f64) {
    let lo = eps / n as f64;
    ((1.0 - eps) / k as f64 + lo, lo)
}
