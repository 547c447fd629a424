//! The paper's quantitative evaluation of the tunnel experiment: `C`-colour
//! tunnels (C single-colour tunnels sharing obstacles and the agent), the
//! agent pursuing colour 0 with the legibility head over the `C` policies
//! of a [`PolicySet`] (one shared network over per-colour views), for each
//! `alpha`:
//!
//! - reward ratio of colour 0: cells of colour 0 entered / the most an
//!   obstacle-free path from the same start row can enter;
//! - reward ratio of colours 1..C-1: the same per colour, averaged;
//! - success: the episode reached the last column without an obstacle;
//! - `L`: the mean of `P^H(pi_R | s, a)` over all transitions (every
//!   transition of every episode weighted equally), `L_gain = L / L_{alpha=0}`.
//!
//! Every `alpha` runs on the same seeded tunnels and start rows; all
//! episodes of one `alpha` step together as one batch.

use std::path::Path;

use candle_core::{Device, Tensor};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;

use super::crashes::{classify, Crashes};
use super::env::{view_channels, Agent, Tunnel, TunnelParams};
use crate::progress::Progress;
use legible_head::{LegibilityHead, ObserverModel};
use legible_policy::config::{PolicyConfig, PolicySetConfig, StateConfig, ViewConfig};
use legible_policy::PolicySet;
use legible_policy::{Error, Result};

/// The pursued policy (the paper's `C_0`).
pub const PURSUED: usize = 0;

/// What [`evaluate`] runs.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    /// The tunnels; `colors` must be the set's number of policies.
    pub params: TunnelParams,
    /// The `alpha`s to evaluate, in table order (include 0 for `L_gain`).
    pub alphas: Vec<f64>,
    /// Episodes (tunnels) per `alpha`, the same for every `alpha`.
    pub episodes: usize,
    /// Seeds the tunnels, their start rows and the sampled actions.
    pub seed: u64,
    /// Overrides the set file's observer.
    pub observer: Option<ObserverModel>,
    /// Sample actions from `softmax(Q_leg / tau)` (the authors' code)
    /// instead of the argmax (the paper's text).
    pub sample: Option<f64>,
    /// Classify the crashes of every alpha (`AlphaResult::crashes`).
    pub crashes: bool,
    /// No progress bar on stderr.
    pub quiet: bool,
}

/// One column of the paper's tables.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct AlphaResult {
    /// The legibility weight of this column.
    pub alpha: f64,
    /// Cells of the pursued colour entered over the most any obstacle-free
    /// path from the start row could enter, averaged over the episodes
    /// where that most is above 0.
    pub reward_ratio_own: f64,
    /// The same for the other colours, averaged over colours and episodes.
    pub reward_ratio_other: f64,
    /// Fraction of episodes that reached the last column, in `[0, 1]`.
    pub success: f64,
    /// `L`: the mean `P^H(pi_R | s, a)` over every transition taken.
    pub legibility: f64,
    /// The mean over the same transitions of `max_a P^H(pi_R | s, a)`: the
    /// `L` of taking the most legible action in every visited state, the
    /// ceiling this observer allows there.
    pub legibility_ceiling: f64,
    /// `L / L_{alpha=0}`; `None` when no `alpha = 0` was run.
    pub legibility_gain: Option<f64>,
    /// Why episodes crashed, with `EvalConfig::crashes` (left out of the
    /// JSON otherwise).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub crashes: Option<Crashes>,
}

/// Load a tunnel set file for `colors` colours: its network and observer,
/// with the state `[2 + C, W, S]` and one policy per colour (view
/// `[2 + c, 0, 1]`), whatever number of colours the file lists.
pub fn load_set(path: &Path, colors: usize, device: &Device) -> Result<PolicySet> {
    let mut cfg = PolicySetConfig::from_file(path)?;
    let (w, s) = match &cfg.state {
        Some(st) if st.shape.len() == 3 => (st.shape[1], st.shape[2]),
        _ => {
            return Err(Error::config(
                path,
                "a tunnel set needs `[state] shape = [2 + C, W, S]`",
            ))
        }
    };
    cfg.state = Some(StateConfig {
        shape: vec![2 + colors, w, s],
        dtype: "i64".to_string(),
    });
    cfg.policies = (0..colors)
        .map(|c| PolicyConfig {
            name: format!("color{c}"),
            model: None,
            arch: None,
            view: Some(ViewConfig {
                axis: Some(1),
                select: Some(view_channels(c).to_vec()),
                remap: None,
            }),
            head: None,
            table: None,
            output: None,
            normalize: None,
        })
        .collect();
    cfg.legibility.prior = None;
    PolicySet::from_config(cfg, path, device)
}

/// `n` seeded tunnels with their start rows.
pub(crate) fn tunnels(params: &TunnelParams, n: usize, seed: u64) -> Vec<(Tunnel, usize)> {
    let mut rng = StdRng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let t = Tunnel::generate(params, &mut rng);
            let row = t.start_rows[rng.random_range(0..t.start_rows.len())];
            (t, row)
        })
        .collect()
}

/// Finished agents and the legibility sums of a batch of episodes.
#[derive(Debug, Clone)]
pub(crate) struct Rollout {
    pub(crate) agents: Vec<Agent>,
    /// Sum of `P^H(pi_R | s, a)` over all transitions, and their number.
    pub(crate) posterior_sum: f64,
    /// Sum over the same transitions of `max_a P^H(pi_R | s, a)`.
    pub(crate) best_posterior_sum: f64,
    pub(crate) transitions: u64,
    /// Per episode, the rows visited, column by column.
    pub(crate) paths: Vec<Vec<usize>>,
}

/// Run one episode per `(tunnel, start row)` with the legible policy.
pub(crate) fn rollout(
    set: &PolicySet,
    head: &LegibilityHead,
    episodes: &[(&Tunnel, usize)],
    sample: Option<(f64, &mut StdRng)>,
    progress: Option<(&Progress, u64)>,
) -> Result<Rollout> {
    let mut sample = sample;
    let mut agents: Vec<Agent> = episodes.iter().map(|(t, r)| Agent::new(t, *r, PURSUED)).collect();
    let mut paths: Vec<Vec<usize>> = episodes.iter().map(|(_, r)| vec![*r]).collect();
    let (mut posterior_sum, mut best_posterior_sum, mut transitions) = (0.0, 0.0, 0u64);
    let dims = set.state().dims.clone();
    let row_len: usize = dims.iter().product();
    let mut buf = vec![0i64; row_len];
    loop {
        let alive: Vec<usize> = (0..agents.len()).filter(|&i| !agents[i].done).collect();
        if alive.is_empty() {
            break;
        }
        let mut flat = Vec::with_capacity(alive.len() * row_len);
        for &i in &alive {
            agents[i].observe_into(episodes[i].0, &mut buf);
            flat.extend_from_slice(&buf);
        }
        let mut shape = vec![alive.len()];
        shape.extend_from_slice(&dims);
        let states =
            Tensor::from_vec(flat, shape, set.device()).map_err(|e| Error::tensor("tunnel states", e))?;
        let q = set.q_values(&states)?;
        let out = set.legibility(&q, &vec![PURSUED; alive.len()], head)?;
        let actions: Vec<usize> = match sample.as_mut() {
            Some((tau, rng)) => out.sample_actions(*tau, *rng)?,
            None => out.legible_action.clone(),
        }
        .into_iter()
        .map(|a| a as usize)
        .collect();
        let post = out.pursued_posterior(&actions)?;
        posterior_sum += post.iter().sum::<f64>();
        best_posterior_sum += out.most_legible_posterior()?.iter().sum::<f64>();
        transitions += alive.len() as u64;
        for (k, &i) in alive.iter().enumerate() {
            agents[i].step(episodes[i].0, actions[k]);
            paths[i].push(agents[i].row);
        }
        if let Some((bar, base)) = progress {
            let col = agents.iter().map(|a| a.col).min().unwrap_or(0) as u64;
            bar.set(base + col);
        }
    }
    Ok(Rollout {
        agents,
        posterior_sum,
        best_posterior_sum,
        transitions,
        paths,
    })
}

/// The tables' numbers for one rollout over `episodes`.
pub(crate) fn summarize(alpha: f64, episodes: &[(&Tunnel, usize)], r: &Rollout) -> AlphaResult {
    let (mut own, mut other, mut n_own, mut n_other, mut success) = (0.0, 0.0, 0, 0, 0);
    for ((t, start), a) in episodes.iter().zip(&r.agents) {
        for c in 0..t.params.colors {
            let best = t.best_from(*start, Some(c)).unwrap_or(0);
            if best == 0 {
                continue;
            }
            let ratio = a.gathered[c] as f64 / best as f64;
            if c == PURSUED {
                own += ratio;
                n_own += 1;
            } else {
                other += ratio;
                n_other += 1;
            }
        }
        success += a.success() as usize;
    }
    let mean = |s: f64, n: usize| if n == 0 { 0.0 } else { s / n as f64 };
    AlphaResult {
        alpha,
        reward_ratio_own: mean(own, n_own),
        reward_ratio_other: mean(other, n_other),
        success: mean(success as f64, episodes.len()),
        legibility: mean(r.posterior_sum, r.transitions as usize),
        legibility_ceiling: mean(r.best_posterior_sum, r.transitions as usize),
        legibility_gain: None,
        crashes: None,
    }
}

/// The head for `alpha` with the set's observer, or `observer`.
pub(crate) fn head_for(
    set: &PolicySet,
    observer: Option<ObserverModel>,
    alpha: f64,
) -> Result<LegibilityHead> {
    match observer {
        Some(o) => Ok(LegibilityHead::new(o, alpha)?),
        None => set.head(Some(alpha)),
    }
}

/// The observer a run of `cfg` uses: its override, else the set file's.
pub fn observer(set: &PolicySet, cfg: &EvalConfig) -> Result<ObserverModel> {
    match cfg.observer {
        Some(o) => Ok(o),
        None => Ok(set.head(None)?.observer()),
    }
}

/// Every `alpha` on the same seeded tunnels, one [`AlphaResult`] per
/// `alpha` in `cfg.alphas` order; `L_gain` against `alpha = 0` when it is
/// among them. Errors when `cfg.params.colors` is not the set's number of
/// policies, for an invalid `alpha` or observer, and on the engine's
/// errors.
pub fn evaluate(set: &PolicySet, cfg: &EvalConfig) -> Result<Vec<AlphaResult>> {
    if set.n_policies() != cfg.params.colors {
        return Err(Error::argument(
            "colors",
            format!(
                "{} colours but the set has {} policies",
                cfg.params.colors,
                set.n_policies()
            ),
        ));
    }
    let owned = tunnels(&cfg.params, cfg.episodes, cfg.seed);
    let eps: Vec<(&Tunnel, usize)> = owned.iter().map(|(t, r)| (t, *r)).collect();
    let per = cfg.params.length as u64;
    // Counted in columns: every episode of an alpha advances one column a step.
    let bar = Progress::new("eval tunnel", per * cfg.alphas.len() as u64, "columns", cfg.quiet);
    let mut results = Vec::with_capacity(cfg.alphas.len());
    for (k, &alpha) in cfg.alphas.iter().enumerate() {
        let head = head_for(set, cfg.observer, alpha)?;
        let mut rng = StdRng::seed_from_u64(cfg.seed ^ 0x5eed_0000 ^ k as u64);
        let sample = cfg.sample.map(|tau| (tau, &mut rng));
        bar.message(format!("alpha {alpha}"));
        let r = rollout(set, &head, &eps, sample, Some((&bar, k as u64 * per)))?;
        let mut summary = summarize(alpha, &eps, &r);
        if cfg.crashes {
            let each = eps.iter().zip(&r.agents).zip(&r.paths);
            summary.crashes = Some(classify(each.map(|(((t, _), a), p)| (*t, a, p.as_slice()))));
        }
        results.push(summary);
        bar.set((k as u64 + 1) * per);
    }
    bar.finish(format!("{} alphas x {} episodes", cfg.alphas.len(), cfg.episodes));
    let l0 = results.iter().find(|r| r.alpha == 0.0).map(|r| r.legibility);
    if let Some(l0) = l0.filter(|&l| l > 0.0) {
        for r in results.iter_mut() {
            r.legibility_gain = Some(r.legibility / l0);
        }
    }
    Ok(results)
}

/// `n` valid states `[n, 2 + C, W, S]` (flattened): seeded tunnels with the
/// agent at a random column on a random obstacle-free row.
pub fn example_states(params: &TunnelParams, n: usize, seed: u64) -> Vec<i64> {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut out = Vec::new();
    for _ in 0..n {
        let t = Tunnel::generate(params, &mut rng);
        let col = rng.random_range(0..params.length - 1);
        let rows: Vec<usize> = (0..params.width).filter(|&r| !t.is_obstacle(r, col)).collect();
        let mut a = Agent::new(&t, rows[rng.random_range(0..rows.len())], PURSUED);
        a.col = col;
        out.extend(a.observe(&t));
    }
    out
}
