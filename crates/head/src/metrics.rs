//! The paper's legibility measures (DQN experiment, quantitative
//! evaluation):
//!
//! ```text
//! L         = E_{(s,a) ~ episode} [ P^H(pi_R | s, a) ]     each transition weighted 1/|episode|
//! L_gain(x) = L_{alpha = x} / L_{alpha = 0}
//! ```
//!
//! [`LegibilityAccumulator`] collects `P^H(pi_R | s_t, a_t)` of the taken
//! actions step by step (e.g. from
//! [`super::LegibilityOutput::pursued_posterior`]), closes episodes, and
//! reports the mean of the episodes' `L` (every episode weighted equally).

use serde::{Deserialize, Serialize};

use legible_core::{Error, Result};

/// Running legibility over steps and episodes.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LegibilityAccumulator {
    step_sum: f64,
    steps: u64,
    episode_sum: f64,
    episodes: u64,
}

impl LegibilityAccumulator {
    /// No steps and no closed episodes (the same as [`Default`]).
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one step of the running episode: `p = P^H(pi_R | s_t, a_t)`, a
    /// probability (`[0, 1]`, with `1e-6` of slack for f32 rounding).
    pub fn record(&mut self, p: f64) -> Result<()> {
        if !(-1e-6..=1.0 + 1e-6).contains(&p) {
            return Err(Error::argument(
                "p",
                format!("must be a probability in [0, 1], got {p}"),
            ));
        }
        self.step_sum += p.clamp(0.0, 1.0);
        self.steps += 1;
        Ok(())
    }

    /// [`Self::record`] for several steps; nothing is added on error.
    pub fn record_all(&mut self, ps: &[f64]) -> Result<()> {
        let mut next = self.clone();
        for &p in ps {
            next.record(p)?;
        }
        *self = next;
        Ok(())
    }

    /// `L` of the running episode so far (`None` before its first step).
    pub fn episode_legibility(&self) -> Option<f64> {
        (self.steps > 0).then(|| self.step_sum / self.steps as f64)
    }

    /// Closes the running episode and returns its `L`; an episode without
    /// steps is dropped (`None`).
    pub fn end_episode(&mut self) -> Option<f64> {
        let l = self.episode_legibility()?;
        self.episode_sum += l;
        self.episodes += 1;
        self.step_sum = 0.0;
        self.steps = 0;
        Some(l)
    }

    /// The mean `L` over the closed episodes (`None` before the first).
    pub fn legibility(&self) -> Option<f64> {
        (self.episodes > 0).then(|| self.episode_sum / self.episodes as f64)
    }

    /// The number of closed episodes.
    pub fn episodes(&self) -> u64 {
        self.episodes
    }

    /// Steps recorded in the running episode.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// `L_gain = L_self / L_baseline`, the baseline being the same policy
    /// run with `alpha = 0`.
    pub fn gain_over(&self, baseline: &Self) -> Result<f64> {
        let l = self
            .legibility()
            .ok_or_else(|| Error::argument("l_alpha", "no closed episode"))?;
        let l0 = baseline
            .legibility()
            .ok_or_else(|| Error::argument("l_0", "the baseline has no closed episode"))?;
        legibility_gain(l, l0)
    }
}

/// `L_gain = l_alpha / l_0`: both probabilities, `l_0 > 0`.
pub fn legibility_gain(l_alpha: f64, l_0: f64) -> Result<f64> {
    if !(0.0..=1.0).contains(&l_alpha) {
        return Err(Error::argument(
            "l_alpha",
            format!("must be in [0, 1], got {l_alpha}"),
        ));
    }
    if !(l_0 > 0.0 && l_0 <= 1.0) {
        return Err(Error::argument("l_0", format!("must be in (0, 1], got {l_0}")));
    }
    Ok(l_alpha / l_0)
}
