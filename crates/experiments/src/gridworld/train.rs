//! Tabular Q-learning of the three goal policies, and the policy set file
//! that serves them.
//!
//! One table per goal, learned on its own: every episode starts in a cell
//! drawn uniformly from the non-goal cells (exploring starts), the agent
//! acts epsilon-greedily (ties among the greedy actions broken at random),
//! and each step applies
//!
//! ```text
//! Q(s, a) <- Q(s, a) + lr * (r + gamma * max_a' Q(s', a') - Q(s, a))
//! ```
//!
//! with `max_a' Q(s', a') = 0` when `s'` is the goal. The episode ends at
//! the goal or after `max_steps`. Values are kept in f64 and written as
//! f32. The random numbers come from `StdRng::seed_from_u64(seed + goal)`,
//! so the tables are a function of the seed alone.
//!
//! With the defaults the tables converge to the optimal values
//! `gamma^d(s')` ([`super::optimal_q`]) to within f32 rounding, which the
//! report measures: ties between equally short paths are then exact, and
//! the greedy action (argmax, ties to the lowest index) is "up or down
//! before left or right". So every original policy first moves vertically
//! until it meets the top or bottom wall, then walks along that wall to
//! its goal, as the paper describes.

use std::path::Path;

use candle_core::{Device, Tensor};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::{optimal_q, step, Action, GOALS, GOAL_NAMES, N_ACTIONS, N_STATES};
use legible_core::arrays;
use legible_policy::{Error, Result};

/// The Boltzmann temperature of the observer written into `set.toml`.
///
/// The optimal values are `gamma^d` in `[0.28, 1]`, and the gap between a
/// step towards the goal and a bump is `(1 - gamma) gamma^(d-1)`, 0.1 next
/// to the goal and 0.03 twelve steps away. At `tau = 0.1` the observer's
/// step-towards/bump odds run from `e^1` near a goal to `e^0.3` far away:
/// decided enough that walls disambiguate, soft enough that `alpha = 1`
/// never prefers a bump (at `tau = 0.02` the legible `g1` policy keeps
/// bumping into the wall in the empty corner, the one action the far
/// goal's flatter distribution explains best).
pub const OBSERVER_TAU: f64 = 0.1;

/// Q-learning hyperparameters.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainConfig {
    /// Goal `i` learns from `StdRng::seed_from_u64(seed + i)`.
    pub seed: u64,
    /// Episodes per goal.
    pub episodes: usize,
    /// Step size `lr` of the update, in `(0, 1]`.
    pub learning_rate: f64,
    /// Discount `gamma`, in `(0, 1)`.
    pub discount: f64,
    /// Probability of a uniformly random action.
    pub epsilon: f64,
    /// Steps before an episode that has not reached the goal is cut.
    pub max_steps: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            seed: 0,
            episodes: 50_000,
            learning_rate: 0.5,
            discount: 0.9,
            epsilon: 0.2,
            max_steps: 100,
        }
    }
}

impl TrainConfig {
    fn validate(&self) -> Result<()> {
        let bad = |arg: &str, reason: String| Err(Error::argument(arg, reason));
        if self.episodes == 0 {
            return bad("episodes", "need at least one episode".to_string());
        }
        if !(self.learning_rate > 0.0 && self.learning_rate <= 1.0) {
            return bad(
                "learning_rate",
                format!("must be in (0, 1], got {}", self.learning_rate),
            );
        }
        if !(self.discount > 0.0 && self.discount < 1.0) {
            return bad("discount", format!("must be in (0, 1), got {}", self.discount));
        }
        if !(0.0..=1.0).contains(&self.epsilon) {
            return bad("epsilon", format!("must be in [0, 1], got {}", self.epsilon));
        }
        if self.max_steps == 0 {
            return bad("max_steps", "need at least one step per episode".to_string());
        }
        Ok(())
    }
}

/// One goal's learned table, `[N_STATES * N_ACTIONS]` row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct QTable {
    /// The goal cell (a state) the table was learned for.
    pub goal: usize,
    /// `Q(s, a)` at `s * N_ACTIONS + a`.
    pub values: Vec<f32>,
}

impl QTable {
    /// The greedy action of every state (ties to the lowest index).
    pub fn greedy(&self) -> Vec<u32> {
        self.values
            .chunks(N_ACTIONS)
            .map(|row| legible_head::argmax_lowest(row).unwrap_or(0) as u32)
            .collect()
    }
}

/// What training measured.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainReport {
    /// Per goal: the largest `|Q - Q*|` over the table, both in f32 (0 when
    /// Q-learning has converged to the optimal values exactly).
    pub max_error: Vec<f64>,
    /// Per goal: the fraction of episodes that reached the goal.
    pub success: Vec<f64>,
}

/// Learn the three tables (goal order `g0`, `g1`, `g2`). Errors (naming
/// the field) when a hyperparameter is out of range: no episodes or
/// steps, `learning_rate` outside `(0, 1]`, `discount` outside `(0, 1)`,
/// `epsilon` outside `[0, 1]`.
pub fn train(cfg: &TrainConfig) -> Result<(Vec<QTable>, TrainReport)> {
    cfg.validate()?;
    let mut tables = Vec::with_capacity(GOALS.len());
    let mut report = TrainReport {
        max_error: vec![],
        success: vec![],
    };
    for (i, &goal) in GOALS.iter().enumerate() {
        let mut rng = StdRng::seed_from_u64(cfg.seed.wrapping_add(i as u64));
        let (q, success) = q_learning(goal, cfg, &mut rng);
        let values: Vec<f32> = q.iter().map(|&x| x as f32).collect();
        let best = optimal_q(goal, cfg.discount);
        let err = values
            .iter()
            .zip(&best)
            .map(|(&v, &b)| (v as f64 - b as f32 as f64).abs())
            .fold(0.0, f64::max);
        report.max_error.push(err);
        report.success.push(success);
        tables.push(QTable { goal, values });
    }
    Ok((tables, report))
}

/// Q-learning for one goal; returns the f64 table and the success rate.
fn q_learning(goal: usize, cfg: &TrainConfig, rng: &mut StdRng) -> (Vec<f64>, f64) {
    let mut q = vec![0.0f64; N_STATES * N_ACTIONS];
    let starts: Vec<usize> = (0..N_STATES).filter(|&s| s != goal).collect();
    let mut reached = 0usize;
    for _ in 0..cfg.episodes {
        let mut s = starts[rng.random_range(0..starts.len())];
        for _ in 0..cfg.max_steps {
            let a = if rng.random::<f64>() < cfg.epsilon {
                rng.random_range(0..N_ACTIONS)
            } else {
                greedy_random_ties(&q[s * N_ACTIONS..(s + 1) * N_ACTIONS], rng)
            };
            let next = step(s, Action::from_index(a).expect("a < N_ACTIONS"));
            let done = next == goal;
            let target = if done {
                1.0
            } else {
                let row = &q[next * N_ACTIONS..(next + 1) * N_ACTIONS];
                cfg.discount * row.iter().copied().fold(f64::NEG_INFINITY, f64::max)
            };
            let e = &mut q[s * N_ACTIONS + a];
            *e += cfg.learning_rate * (target - *e);
            s = next;
            if done {
                reached += 1;
                break;
            }
        }
    }
    (q, reached as f64 / cfg.episodes as f64)
}

/// An argmax of `row`, uniformly among exact ties.
fn greedy_random_ties(row: &[f64], rng: &mut StdRng) -> usize {
    let best = row.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let ties = row.iter().filter(|&&x| x == best).count();
    let pick = if ties > 1 { rng.random_range(0..ties) } else { 0 };
    row.iter()
        .enumerate()
        .filter(|(_, &x)| x == best)
        .nth(pick)
        .map(|(i, _)| i)
        .expect("a row has a maximum")
}

/// Write the set into `dir`: `g0.npy`, `g1.npy`, `g2.npy` (f32 `[49, 4]`),
/// `states.npy` (all 49 cells, int64) and `set.toml` (a tabular policy
/// set, Boltzmann observer at `tau`, `alpha = 1`).
pub fn write_set(dir: &Path, tables: &[QTable], cfg: &TrainConfig, tau: f64) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|source| Error::io(dir, source))?;
    let dev = Device::Cpu;
    for (name, t) in GOAL_NAMES.iter().zip(tables) {
        let tensor = Tensor::from_vec(t.values.clone(), (N_STATES, N_ACTIONS), &dev)
            .map_err(|e| Error::tensor(format!("Q-table {name}"), e))?;
        arrays::write(&dir.join(format!("{name}.npy")), &[(String::new(), tensor)])?;
    }
    let states: Vec<i64> = (0..N_STATES as i64).collect();
    let states = Tensor::new(states.as_slice(), &dev).map_err(|e| Error::tensor("states", e))?;
    arrays::write(&dir.join("states.npy"), &[(String::new(), states)])?;
    let mut toml = format!(
        "# The paper's grid-world policies: written by `legible train gridworld --seed {} --episodes {}`\n\
         # (Q-learning: lr {}, gamma {}, epsilon {}, at most {} steps per episode; see README.md).\n\
         # States are cells row * 7 + col; actions up, down, left, right.\n\
         name = \"gridworld\"\n",
        cfg.seed, cfg.episodes, cfg.learning_rate, cfg.discount, cfg.epsilon, cfg.max_steps
    );
    for (i, name) in GOAL_NAMES.iter().enumerate() {
        let (r, c) = super::cell(GOALS[i]);
        toml.push_str(&format!(
            "\n[[policy]]\n# goal at row {r}, column {c}\nname = \"{name}\"\ntable = \"{name}.npy\"\n"
        ));
    }
    toml.push_str(&format!(
        "\n# f = g: the observer's action model is the agent's own, Boltzmann over Q_H = Q_R.\n\
         [observer]\nkind = \"boltzmann\"\ntau = {tau:?}\n\n[legibility]\nalpha = 1.0\n"
    ));
    let path = dir.join("set.toml");
    std::fs::write(&path, toml).map_err(|source| Error::io(&path, source))
}
