//! The grid-world policies through the engine: a [`PolicySet`] answers the
//! Q-values of all 49 cells, the legibility head turns them into the
//! original (greedy) and the legible action of every cell for every goal,
//! and rollouts from start cells give the paper's `L`, the mean
//! `P^H(pi_R | s, a)` along a trajectory.

use candle_core::Tensor;

use super::{arrows, cell_name, rollout, Trajectory, GOALS, N_ACTIONS, N_STATES};
use legible_head::{LegibilityAccumulator, LegibilityHead, ObserverModel};
use legible_policy::{Error, Result};
use legible_policy::{PolicySet, SetForm};

/// One goal's two policies over every cell.
#[derive(Debug, Clone)]
pub struct GoalPolicies {
    /// The policy's name in the set.
    pub name: String,
    /// The goal cell.
    pub goal: usize,
    /// `argmax_a Q_R(pi_R, s, a)` per state.
    pub greedy: Vec<u32>,
    /// `argmax_a Q_leg(s, a)` per state.
    pub legible: Vec<u32>,
    /// `P^H(pi_R | s, a)` of the greedy action per state.
    pub p_greedy: Vec<f64>,
    /// `P^H(pi_R | s, a)` of the legible action per state.
    pub p_legible: Vec<f64>,
}

/// A rollout with its legibility.
#[derive(Debug, Clone, PartialEq)]
pub struct Scored {
    /// The rollout (see [`rollout`]).
    pub trajectory: Trajectory,
    /// `L`: the mean of `P^H(pi_R | s_t, a_t)` over the steps (`None` for
    /// a start in the goal).
    pub legibility: Option<f64>,
}

impl GoalPolicies {
    /// The original policy's rollout from `start` (a state below 49).
    pub fn original(&self, start: usize) -> Result<Scored> {
        check_start(start)?;
        Ok(self.score(start, false))
    }

    /// The legible policy's rollout from `start` (a state below 49).
    pub fn legible_from(&self, start: usize) -> Result<Scored> {
        check_start(start)?;
        Ok(self.score(start, true))
    }

    fn score(&self, start: usize, legible: bool) -> Scored {
        let (policy, p) = if legible {
            (&self.legible, &self.p_legible)
        } else {
            (&self.greedy, &self.p_greedy)
        };
        let trajectory = rollout(policy, start, self.goal);
        let steps = trajectory.actions.len();
        let legibility =
            (steps > 0).then(|| trajectory.states[..steps].iter().map(|&s| p[s]).sum::<f64>() / steps as f64);
        Scored {
            trajectory,
            legibility,
        }
    }

    /// `L` averaged over episodes from every start cell but the goal
    /// cells (each episode weighted equally), original then legible.
    pub fn mean_over_starts(&self) -> Result<(f64, f64)> {
        let mut acc = [LegibilityAccumulator::new(), LegibilityAccumulator::new()];
        for start in (0..N_STATES).filter(|s| !GOALS.contains(s)) {
            for (i, legible) in [false, true].into_iter().enumerate() {
                let scored = self.score(start, legible);
                let p = if legible { &self.p_legible } else { &self.p_greedy };
                let t = &scored.trajectory;
                let steps: Vec<f64> = t.states[..t.actions.len()].iter().map(|&s| p[s]).collect();
                acc[i].record_all(&steps)?;
                acc[i].end_episode();
            }
        }
        let l = |a: &LegibilityAccumulator| a.legibility().unwrap_or(f64::NAN);
        Ok((l(&acc[0]), l(&acc[1])))
    }
}

/// A start cell must be one of the 49 states.
pub(crate) fn check_start(start: usize) -> Result<()> {
    if start < N_STATES {
        Ok(())
    } else {
        Err(Error::argument(
            "start",
            format!(
                "state {start} is not a cell of the 7x7 grid (0 to {})",
                N_STATES - 1
            ),
        ))
    }
}

/// Both policies of every goal, and the head that made them.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// The policy set's `name`.
    pub set_name: String,
    /// The observer and `alpha` the legible policies were computed with.
    pub head: LegibilityHead,
    /// One entry per goal, in goal order (`g0`, `g1`, `g2`).
    pub goals: Vec<GoalPolicies>,
}

/// Run the set's Q-tables through the legibility head for all 49 cells,
/// once per goal. The set must be the grid-world's: three tabular policies
/// (goals `g0`, `g1`, `g2` in that order) over 49 states and 4 actions.
pub fn evaluate(set: &PolicySet, head: &LegibilityHead) -> Result<Evaluation> {
    let SetForm::Tabular(tables) = set.form() else {
        return Err(Error::config(
            set.path(),
            format!(
                "the grid-world needs Q-tables, set '{}' has {}",
                set.name(),
                set.form().describe()
            ),
        ));
    };
    if set.n_policies() != GOALS.len() || tables.n_states() != N_STATES || set.n_actions() != N_ACTIONS {
        return Err(Error::config(
            set.path(),
            format!(
                "the grid-world needs {} Q-tables [{N_STATES}, {N_ACTIONS}] (goals top-left, top-right, \
                 bottom-right), set '{}' has {} of [{}, {}]",
                GOALS.len(),
                set.name(),
                set.n_policies(),
                tables.n_states(),
                set.n_actions()
            ),
        ));
    }
    let states: Vec<i64> = (0..N_STATES as i64).collect();
    let states = Tensor::new(states.as_slice(), set.device()).map_err(|e| Error::tensor("cell states", e))?;
    let q = set.q_values(&states)?;
    let mut goals = Vec::with_capacity(GOALS.len());
    for (i, &goal) in GOALS.iter().enumerate() {
        let out = set.legibility(&q, &vec![i; N_STATES], head)?;
        let idx = |v: &[u32]| v.iter().map(|&a| a as usize).collect::<Vec<_>>();
        goals.push(GoalPolicies {
            name: set.policies()[i].clone(),
            goal,
            p_greedy: out.pursued_posterior(&idx(&out.greedy_action))?,
            p_legible: out.pursued_posterior(&idx(&out.legible_action))?,
            greedy: out.greedy_action,
            legible: out.legible_action,
        });
    }
    Ok(Evaluation {
        set_name: set.name().to_string(),
        head: *head,
        goals,
    })
}

impl Evaluation {
    /// Both policies of every goal as arrows, the trajectories from
    /// `starts` with their `L`, and `L` over all start cells.
    pub fn text(&self, starts: &[usize]) -> Result<String> {
        let mut s = String::new();
        let observer = match self.head.observer() {
            ObserverModel::Boltzmann { tau } => format!("Boltzmann tau={tau}"),
            ObserverModel::EpsilonGreedy { eps } => format!("epsilon-greedy eps={eps}"),
            ObserverModel::Greedy => "greedy".to_string(),
        };
        s.push_str(&format!(
            "set '{}': alpha {}, {observer} observer, Q_H = Q_R, uniform prior at every step\n\
             arrows: ^ up, v down, < left, > right; * the goal; L = mean P(pi_R | s, a) along a trajectory\n",
            self.set_name,
            self.head.alpha()
        ));
        for g in &self.goals {
            s.push_str(&format!("\n{} (goal {})\n", g.name, cell_name(g.goal)));
            s.push_str(&format!("  {:<16}legible\n", "original"));
            for (o, l) in arrows(&g.greedy, g.goal).iter().zip(arrows(&g.legible, g.goal)) {
                s.push_str(&format!("  {o:<16}{l}\n"));
            }
            for &start in starts {
                for (label, sc) in [
                    ("original", g.original(start)?),
                    ("legible", g.legible_from(start)?),
                ] {
                    let t = &sc.trajectory;
                    let path: String = t.actions.iter().map(|a| a.arrow()).collect();
                    s.push_str(&format!(
                        "  from {} {label:<8} {:>2} steps {:<14} L = {}{}\n",
                        cell_name(start),
                        t.actions.len(),
                        path,
                        sc.legibility.map_or("-".to_string(), |l| format!("{l:.4}")),
                        if t.reached {
                            ""
                        } else {
                            "  (does not reach the goal)"
                        }
                    ));
                }
            }
            let (lo, ll) = g.mean_over_starts()?;
            s.push_str(&format!(
                "  from every non-goal cell (46 episodes): L original {lo:.4}, legible {ll:.4}\n"
            ));
        }
        Ok(s)
    }
}
