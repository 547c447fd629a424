//! The sequential observer: a belief over the policy set that is updated
//! after every observed `(s, a)` and used as the prior for the next
//! legibility computation.
//!
//! ```text
//! log P_t(pi) = lambda * log P_{t-1}(pi) + log P^H(a_t | pi, s_t) - normaliser
//! ```
//!
//! `lambda = 1` is plain Bayesian filtering; `lambda < 1` tempers the old
//! belief toward uniform before each update (`P^lambda`, renormalised), so
//! old evidence fades; `lambda = 0` forgets everything but the last step. A
//! policy whose belief is exactly zero (a greedy observer saw an action it
//! rules out) stays at zero for any `lambda > 0`, since `0^lambda = 0`.
//! An observation that every policy with non-zero belief rules out carries
//! no usable information: the belief becomes the tempered prior.

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use super::head::PRIOR_TOLERANCE;
use super::math::log_sum_exp_parts;
use super::{LegibilityHead, LegibilityInputs, LegibilityOutput, Prior, Pursued};
use legible_core::{Error, Result};

/// One episode's belief `log P_t(Pi)` over the `C` policies: plain data the
/// caller owns, stores (serde; zero probabilities serialize as `null`) and
/// passes back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Belief {
    /// Natural-log probabilities, `-inf` for zero; they sum (as
    /// probabilities) to 1.
    #[serde(with = "neg_inf_as_null")]
    pub log_p: Vec<f64>,
}

impl Belief {
    /// The ignorant observer: `1 / C` each.
    pub fn uniform(n_policies: usize) -> Self {
        Belief {
            log_p: vec![-(n_policies as f64).ln(); n_policies],
        }
    }

    /// From probabilities: finite, `>= 0`, summing to 1 within `1e-4`
    /// (renormalised exactly).
    pub fn from_probs(p: &[f64]) -> Result<Self> {
        if p.is_empty() {
            return Err(Error::argument("belief", "needs at least one policy"));
        }
        if let Some(x) = p.iter().find(|x| !(x.is_finite() && **x >= 0.0)) {
            return Err(Error::argument(
                "belief",
                format!("probabilities must be finite and >= 0, got {x}"),
            ));
        }
        let sum: f64 = p.iter().sum();
        if (sum - 1.0).abs() > PRIOR_TOLERANCE {
            return Err(Error::argument(
                "belief",
                format!("probabilities sum to {sum}, not 1"),
            ));
        }
        Ok(Belief {
            log_p: p.iter().map(|&x| (x / sum).ln()).collect(),
        })
    }

    /// `P_t(pi)` for each policy.
    pub fn probs(&self) -> Vec<f64> {
        self.log_p.iter().map(|x| x.exp()).collect()
    }

    /// `C`, the number of policies the belief is over.
    pub fn n_policies(&self) -> usize {
        self.log_p.len()
    }

    /// Checks that this is a belief over `n_policies` policies: no NaN or
    /// `+inf`, probabilities summing to 1 within `1e-4`.
    pub fn validate(&self, n_policies: usize) -> Result<()> {
        match self.problem(n_policies) {
            None => Ok(()),
            Some(why) => Err(Error::argument("belief", why)),
        }
    }

    /// What is wrong with the belief for `n_policies` policies, if anything
    /// (the reason [`Belief::validate`] gives).
    pub fn problem(&self, n_policies: usize) -> Option<String> {
        if self.log_p.len() != n_policies {
            return Some(format!(
                "has {} policies, the Q-values have {n_policies}",
                self.log_p.len()
            ));
        }
        if let Some(x) = self.log_p.iter().find(|x| x.is_nan() || **x == f64::INFINITY) {
            return Some(format!("log-probabilities must be finite or -inf, got {x}"));
        }
        let sum: f64 = self.log_p.iter().map(|x| x.exp()).sum();
        if (sum - 1.0).abs() > PRIOR_TOLERANCE {
            return Some(format!("probabilities sum to {sum}, not 1"));
        }
        None
    }
}

/// A [`LegibilityHead`] whose prior is a per-episode [`Belief`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SequentialObserver {
    head: LegibilityHead,
    forgetting: f64,
}

impl SequentialObserver {
    /// `forgetting` is `lambda` in `[0, 1]` (1: no forgetting).
    pub fn new(head: LegibilityHead, forgetting: f64) -> Result<Self> {
        if !(0.0..=1.0).contains(&forgetting) {
            return Err(Error::argument(
                "lambda",
                format!("the forgetting factor must be in [0, 1], got {forgetting}"),
            ));
        }
        Ok(SequentialObserver { head, forgetting })
    }

    /// The head behind [`Self::legibility`]; [`Self::observe`] updates
    /// beliefs with its observer model.
    pub fn head(&self) -> &LegibilityHead {
        &self.head
    }

    /// The forgetting factor `lambda`, in `[0, 1]`.
    pub fn forgetting(&self) -> f64 {
        self.forgetting
    }

    /// Legibility of each row's candidate actions against that row's
    /// current belief (one belief per row: one per running episode).
    pub fn legibility<'a>(
        &self,
        q_r: &'a Tensor,
        q_h: Option<&'a Tensor>,
        pursued: impl Into<Pursued<'a>>,
        beliefs: &'a [Belief],
    ) -> Result<LegibilityOutput> {
        let mut inp = LegibilityInputs::new(q_r, pursued).prior(Prior::Beliefs(beliefs));
        inp.q_h = q_h;
        self.head.compute(&inp)
    }

    /// Updates one belief with an observed `(s, a)`: `q_h` holds the
    /// observer's Q-values in `s`, `[C, A]` row-major, `action < A`. The
    /// belief is left untouched on error.
    pub fn observe(&self, belief: &mut Belief, q_h: &[f32], n_actions: usize, action: usize) -> Result<()> {
        let c = belief.n_policies();
        if c == 0 || n_actions == 0 || q_h.len() != c * n_actions {
            return Err(Error::argument(
                "q_h",
                format!(
                    "expected {c} policies x {n_actions} actions = {} Q-values, got {}",
                    c * n_actions,
                    q_h.len()
                ),
            ));
        }
        belief.validate(c)?;
        if let Some(x) = q_h.iter().find(|x| !x.is_finite()) {
            return Err(Error::argument(
                "q_h",
                format!("Q-values must be finite, got {x}"),
            ));
        }
        if action >= n_actions {
            return Err(Error::argument(
                "action",
                format!("action {action} out of range for {n_actions} actions"),
            ));
        }
        self.update(belief, q_h, n_actions, action);
        Ok(())
    }

    /// [`Self::observe`] for a batch: `q_h` is `[B, C, A]` (any device),
    /// one belief and one action per row. All-or-nothing on error.
    pub fn observe_batch(&self, beliefs: &mut [Belief], q_h: &Tensor, actions: &[usize]) -> Result<()> {
        let (b, c, a) = q_h.dims3().map_err(|_| {
            Error::argument(
                "q_h",
                format!("expected a [B, C, A] tensor, got shape {:?}", q_h.dims()),
            )
        })?;
        if c == 0 || a == 0 {
            return Err(Error::argument("q_h", "needs at least one policy and one action"));
        }
        if beliefs.len() != b {
            return Err(Error::argument(
                "belief",
                format!("{} beliefs for {b} rows of Q-values", beliefs.len()),
            ));
        }
        if actions.len() != b {
            return Err(Error::argument(
                "actions",
                format!("{} actions for {b} rows of Q-values", actions.len()),
            ));
        }
        let q = legible_core::engine::host::with_f32(q_h, |s| s.to_vec())
            .map(Ok)
            .unwrap_or_else(|| legible_core::engine::host::to_f32_vec(q_h))
            .map_err(|e| Error::tensor("q_h", e))?;
        if let Some(x) = q.iter().find(|x| !x.is_finite()) {
            return Err(Error::argument(
                "q_h",
                format!("Q-values must be finite, got {x}"),
            ));
        }
        for (row, (belief, &act)) in beliefs.iter().zip(actions).enumerate() {
            if let Some(why) = belief.problem(c) {
                return Err(Error::argument("belief", format!("row {row}: {why}")));
            }
            if act >= a {
                return Err(Error::argument(
                    "actions",
                    format!("row {row}: action {act} out of range for {a} actions"),
                ));
            }
        }
        for (row, (belief, &act)) in beliefs.iter_mut().zip(actions).enumerate() {
            self.update(belief, &q[row * c * a..(row + 1) * c * a], a, act);
        }
        Ok(())
    }

    /// The update itself, on validated inputs.
    fn update(&self, belief: &mut Belief, q_h: &[f32], n_actions: usize, action: usize) {
        let lambda = self.forgetting;
        let model = self.head.observer();
        let mut lp = vec![0.0; n_actions];
        let tempered: Vec<f64> = belief
            .log_p
            .iter()
            .map(|&l| if lambda == 0.0 { 0.0 } else { lambda * l })
            .collect();
        let mut post = Vec::with_capacity(tempered.len());
        for (k, &t) in tempered.iter().enumerate() {
            model.log_probs_into(&q_h[k * n_actions..(k + 1) * n_actions], &mut lp);
            post.push(t + lp[action]);
        }
        let mut z = log_sum_exp_parts(&post);
        if z.0 == f64::NEG_INFINITY {
            post = tempered;
            z = log_sum_exp_parts(&post);
        }
        // (l - m) - ln_1p(..): a belief near 1 keeps its log's digits.
        for (dst, l) in belief.log_p.iter_mut().zip(post) {
            *dst = (l - z.0) - z.1;
        }
    }
}

/// `-inf` as `null`, so that beliefs with zeros survive JSON.
mod neg_inf_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(
            v.iter()
                .map(|&x| if x == f64::NEG_INFINITY { None } else { Some(x) }),
        )
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
        let v: Vec<Option<f64>> = Deserialize::deserialize(d)?;
        Ok(v.into_iter().map(|x| x.unwrap_or(f64::NEG_INFINITY)).collect())
    }
}
