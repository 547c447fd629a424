//! Double DQN with a replay buffer for the tunnel Q-network, on random
//! single-colour tunnels (as the paper trains it): `envs` tunnels run side
//! by side, epsilon-greedy actions from the online network, one gradient
//! step on a sampled batch per vector step, the target network copied from
//! the online one every `target_sync` steps, the weights saved every
//! `checkpoint_secs` seconds and at the end (so an interrupted run leaves
//! usable weights), a copy kept every `keep_every` (to choose a checkpoint
//! afterwards on validation tunnels).
//!
//! Double DQN target: `y = r + gamma (1 - done) Q_target(s', argmax_a Q_online(s', a))`,
//! Huber loss, Adam with the learning rate `lr / (1 + lr_decay * step)`.
//!
//! The online network is never frozen, so it runs
//! `PaperTunnel::forward_trainable` (the embedding folded into the first
//! convolution, patch-gather convolutions); the target network is frozen
//! and runs the inference kernels.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::adam::{AdamParams, FusedAdam};
use crate::progress::Progress;
use crate::seeded_init::seeded_var_builder;

use super::env::{view_channels, Agent, Step, Tunnel, TunnelParams, ACTIONS};
use legible_nets::models::paper_tunnel::{PaperTunnel, PaperTunnelConfig};

/// Everything one [`train`] run uses.
#[derive(Debug, Clone)]
pub struct TrainConfig {
    /// The network; its `width` and `sight` must be the tunnel's.
    pub net: PaperTunnelConfig,
    /// Single-colour tunnels (`colors` is forced to 1).
    pub env: TunnelParams,
    /// Adam's initial learning rate.
    pub lr: f64,
    /// The learning rate at gradient step `t` is `lr / (1 + lr_decay * t)`.
    pub lr_decay: f64,
    /// Replay buffer capacity, transitions (the oldest is overwritten).
    pub buffer: usize,
    /// Transitions per gradient step.
    pub batch: usize,
    /// Discount factor of the double-DQN target.
    pub gamma: f64,
    /// Probability of a uniformly random action.
    pub epsilon: f64,
    /// Tunnels stepped side by side.
    pub envs: usize,
    /// Gradient steps between target-network copies.
    pub target_sync: usize,
    /// Also store, at every step, the transitions of the two actions not
    /// taken (the tunnel is deterministic, so a copy of the agent steps
    /// them exactly). Obstacles next to the greedy path are otherwise
    /// entered only by epsilon's random moves, about once in 30 steps beside
    /// one, so the network rarely sees what entering one costs.
    pub all_actions: bool,
    /// Transitions in the buffer before the first gradient step.
    pub warmup: usize,
    /// Stop after this many tunnels have been finished...
    pub tunnels: usize,
    /// ... or after this much wall time, whichever comes first.
    pub max_time: Duration,
    /// Seconds between saves of `tunnel.safetensors` (and lines of
    /// `train_log.csv`).
    pub checkpoint_secs: u64,
    /// Keep a copy of the checkpoint this often, as
    /// `checkpoints/tunnel-step<N>.safetensors` (`N`: gradient steps).
    pub keep_every: Option<Duration>,
    /// Seeds the tunnels, the exploration, the sampled batches and (through
    /// its own stream) the initial weights.
    pub seed: u64,
    /// Where `tunnel.safetensors` and `train_log.csv` go.
    pub out: PathBuf,
    /// Start from these weights (a checkpoint of the same spec) instead of
    /// a random initialisation; the replay buffer starts empty.
    pub init: Option<PathBuf>,
    /// Gradient steps already taken (continues the learning-rate decay).
    pub start_step: u64,
    /// No progress bar on stderr.
    pub quiet: bool,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct TrainReport {
    /// Episodes (tunnels) finished.
    pub tunnels: usize,
    /// Environment steps taken (the untaken actions' copies not counted).
    pub transitions: u64,
    /// Gradient steps, `start_step` included.
    pub updates: u64,
    /// Wall time of the run.
    pub seconds: f64,
    /// Mean return of the last 100 finished tunnels.
    pub recent_return: f64,
    /// Success rate of the last 100 finished tunnels, in `[0, 1]`.
    pub recent_success: f64,
    /// Why the run ended.
    pub stopped: Stop,
}

/// Why a training run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stop {
    /// `TrainConfig::tunnels` episodes finished.
    Tunnels,
    /// `TrainConfig::max_time` passed first.
    TimeLimit,
}

impl TrainReport {
    /// One line on how the run ended against what it was asked for: "all
    /// 300 tunnels", or "the time limit (40 min) after 4180 of 30000
    /// tunnels".
    pub fn ending(&self, cfg: &TrainConfig) -> String {
        match self.stopped {
            Stop::Tunnels => format!("finished all {} tunnels", cfg.tunnels),
            Stop::TimeLimit => format!(
                "stopped at the time limit ({} min) after {} of {} tunnels",
                cfg.max_time.as_secs_f64() / 60.0,
                self.tunnels,
                cfg.tunnels
            ),
        }
    }
}

struct Replay {
    cap: usize,
    row: usize,
    obs: Vec<u8>,
    next: Vec<u8>,
    action: Vec<u32>,
    reward: Vec<f32>,
    done: Vec<f32>,
    len: usize,
    pos: usize,
}

impl Replay {
    fn new(cap: usize, row: usize) -> Replay {
        Replay {
            cap,
            row,
            obs: vec![0; cap * row],
            next: vec![0; cap * row],
            action: vec![0; cap],
            reward: vec![0.0; cap],
            done: vec![0.0; cap],
            len: 0,
            pos: 0,
        }
    }

    fn push(&mut self, obs: &[i64], action: usize, reward: f64, next: &[i64], done: bool) {
        let (i, r) = (self.pos, self.row);
        for (d, &s) in self.obs[i * r..(i + 1) * r].iter_mut().zip(obs) {
            *d = s as u8;
        }
        for (d, &s) in self.next[i * r..(i + 1) * r].iter_mut().zip(next) {
            *d = s as u8;
        }
        self.action[i] = action as u32;
        self.reward[i] = reward as f32;
        self.done[i] = done as u8 as f32;
        self.pos = (self.pos + 1) % self.cap;
        self.len = (self.len + 1).min(self.cap);
    }
}

/// The policy's view `[3, W, S]` of a `[2 + C, W, S]` state, for colour 0.
fn view0(state: &[i64], plane: usize) -> Vec<i64> {
    view_channels(0)
        .iter()
        .flat_map(|&c| state[c * plane..(c + 1) * plane].iter().copied())
        .collect()
}

/// The view after `step` (zeros once the episode is over: the target
/// ignores it).
fn next_view(t: &Tunnel, a: &Agent, step: Step, plane: usize) -> Vec<i64> {
    if step.done {
        vec![0; 3 * plane]
    } else {
        view0(&a.observe(t), plane)
    }
}

/// The actions other than `taken`, each stepped on a copy of the agent:
/// `(action, step, next view)`. The tunnel is deterministic, so these are
/// the transitions the agent would have made; `a` is not moved.
fn untaken(t: &Tunnel, a: &Agent, taken: usize, plane: usize) -> Vec<(usize, Step, Vec<i64>)> {
    (0..ACTIONS)
        .filter(|&other| other != taken)
        .map(|other| {
            let mut copy = a.clone();
            let step = copy.step(t, other);
            (other, step, next_view(t, &copy, step, plane))
        })
        .collect()
}

fn new_episode(params: &TunnelParams, rng: &mut StdRng) -> (Tunnel, Agent) {
    let t = Tunnel::generate(params, rng);
    let row = t.start_rows[rng.random_range(0..t.start_rows.len())];
    let a = Agent::new(&t, row, 0);
    (t, a)
}

/// A frozen copy of the online network (the target network).
fn snapshot(varmap: &VarMap, cfg: &PaperTunnelConfig, dev: &Device) -> candle_core::Result<PaperTunnel> {
    let data = varmap.data().lock().expect("varmap lock");
    let mut copies = HashMap::new();
    for (k, v) in data.iter() {
        copies.insert(k.clone(), v.as_tensor().copy()?.detach());
    }
    drop(data);
    let target = PaperTunnel::new(cfg, VarBuilder::from_tensors(copies, DType::F32, dev))?;
    // Never trained: it may run the engine's host kernels.
    if dev.is_cpu() {
        target.freeze()?;
    }
    Ok(target)
}

/// Save the online weights atomically (write, then rename).
pub(crate) fn save_weights(varmap: &VarMap, path: &Path) -> candle_core::Result<()> {
    let tmp = path.with_extension("safetensors.tmp");
    varmap.save(&tmp)?;
    std::fs::rename(&tmp, path).map_err(|e| candle_core::Error::Msg(format!("{}: {e}", path.display())))
}

/// Adam without weight decay: fused on the CPU, candle-nn's elsewhere.
enum Adam {
    Fused(FusedAdam),
    Candle(candle_nn::AdamW),
}

impl Adam {
    fn new(vars: Vec<Var>, lr: f64, dev: &Device) -> candle_core::Result<Adam> {
        if dev.is_cpu() {
            let params = AdamParams {
                lr,
                ..Default::default()
            };
            return Ok(Adam::Fused(FusedAdam::new(vars, params)?));
        }
        let params = candle_nn::ParamsAdamW {
            lr,
            weight_decay: 0.0,
            ..Default::default()
        };
        Ok(Adam::Candle(candle_nn::AdamW::new(vars, params)?))
    }

    fn set_learning_rate(&mut self, lr: f64) {
        match self {
            Adam::Fused(a) => a.set_learning_rate(lr),
            Adam::Candle(a) => a.set_learning_rate(lr),
        }
    }

    fn backward_step(&mut self, loss: &Tensor) -> candle_core::Result<()> {
        match self {
            Adam::Fused(a) => a.backward_step(loss),
            Adam::Candle(a) => a.backward_step(loss),
        }
    }
}

fn huber(d: &Tensor) -> candle_core::Result<Tensor> {
    let a = d.abs()?;
    let q = a.clamp(0.0, 1.0)?;
    ((q.sqr()? * 0.5)? + (a - q)?)?.mean_all()
}

/// Trains the tunnel Q-network on `dev` until `cfg.tunnels` episodes have
/// finished or `cfg.max_time` has passed, writing `tunnel.safetensors` and
/// `train_log.csv` into `cfg.out` (appending to the log when continuing
/// from `cfg.init`). Errors when the network's width and sight are not the
/// tunnel's, on I/O errors and on tensor errors.
pub fn train(cfg: &TrainConfig, dev: &Device) -> anyhow::Result<TrainReport> {
    let mut env = cfg.env.clone();
    env.colors = 1;
    anyhow::ensure!(
        (env.width, env.sight) == (cfg.net.width, cfg.net.sight),
        "the network's width/sight {}x{} do not match the tunnel's {}x{}",
        cfg.net.width,
        cfg.net.sight,
        env.width,
        env.sight
    );
    std::fs::create_dir_all(&cfg.out)?;
    let weights = cfg.out.join("tunnel.safetensors");
    use std::io::Write;
    // A continued run (`init`) appends to the first run's log.
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .write(true)
        .append(cfg.init.is_some())
        .truncate(cfg.init.is_none())
        .open(cfg.out.join("train_log.csv"))?;
    // The header goes into a new (or truncated) file, also when a continued
    // run writes to a folder of its own.
    if log.metadata()?.len() == 0 {
        writeln!(
            log,
            "seconds,tunnels,transitions,updates,lr,loss,recent_return,recent_success"
        )?;
    }

    let mut rng = StdRng::seed_from_u64(cfg.seed);
    let mut varmap = VarMap::new();
    // A seeded initialisation (candle's CPU generator cannot be seeded),
    // drawn from its own stream so the episodes' stream is the same either way.
    let vb = seeded_var_builder(&varmap, cfg.seed ^ 0x5eed_1417, DType::F32, dev);
    let online = PaperTunnel::new(&cfg.net, vb)?;
    if let Some(init) = &cfg.init {
        varmap.load(init)?;
    }
    let mut target = snapshot(&varmap, &cfg.net, dev)?;
    let mut opt = Adam::new(varmap.all_vars(), cfg.lr, dev)?;

    let (w, s) = (env.width, env.sight);
    let plane = w * s;
    let row = 3 * plane;
    let mut replay = Replay::new(cfg.buffer, row);
    let mut episodes: Vec<(Tunnel, Agent)> = (0..cfg.envs).map(|_| new_episode(&env, &mut rng)).collect();
    let mut recent: std::collections::VecDeque<(f64, bool)> = Default::default();
    let (mut tunnels, mut transitions, mut updates) = (0usize, 0u64, cfg.start_step);
    let mut last_loss = f64::NAN;
    let start = Instant::now();
    let mut last_ckpt = Instant::now();
    let mut last_kept = Instant::now();
    let bar = Progress::new("train tunnel", cfg.tunnels as u64, "tunnels", cfg.quiet);
    let stats = |recent: &std::collections::VecDeque<(f64, bool)>| {
        let n = recent.len().max(1) as f64;
        let ret = recent.iter().map(|r| r.0).sum::<f64>() / n;
        let succ = recent.iter().filter(|r| r.1).count() as f64 / n;
        (ret, succ)
    };

    while tunnels < cfg.tunnels && start.elapsed() < cfg.max_time {
        // Act in every tunnel.
        let states: Vec<Vec<i64>> = episodes
            .iter()
            .map(|(t, a)| view0(&a.observe(t), plane))
            .collect();
        let flat: Vec<i64> = states.iter().flatten().copied().collect();
        let x = Tensor::from_vec(flat, (cfg.envs, 3, w, s), dev)?;
        let greedy = online.forward(&x)?.detach().argmax(1)?.to_vec1::<u32>()?;
        for (i, (t, a)) in episodes.iter_mut().enumerate() {
            let action = if rng.random::<f64>() < cfg.epsilon {
                rng.random_range(0..ACTIONS)
            } else {
                greedy[i] as usize
            };
            if cfg.all_actions {
                for (other, step, next) in untaken(t, a, action, plane) {
                    replay.push(&states[i], other, step.reward, &next, step.done);
                }
            }
            let step = a.step(t, action);
            let next = next_view(t, a, step, plane);
            replay.push(&states[i], action, step.reward, &next, step.done);
            transitions += 1;
            if step.done {
                recent.push_back((a.reward, a.success()));
                if recent.len() > 100 {
                    recent.pop_front();
                }
                tunnels += 1;
                *t = Tunnel::generate(&env, &mut rng);
                *a = Agent::new(t, t.start_rows[rng.random_range(0..t.start_rows.len())], 0);
            }
        }
        // Learn.
        if replay.len >= cfg.warmup.max(cfg.batch) {
            let lr = cfg.lr / (1.0 + cfg.lr_decay * updates as f64);
            opt.set_learning_rate(lr);
            let idx: Vec<usize> = (0..cfg.batch).map(|_| rng.random_range(0..replay.len)).collect();
            let gather = |src: &[u8]| -> Vec<i64> {
                idx.iter()
                    .flat_map(|&i| src[i * row..(i + 1) * row].iter().map(|&v| v as i64))
                    .collect()
            };
            let b = cfg.batch;
            let obs = Tensor::from_vec(gather(&replay.obs), (b, 3, w, s), dev)?;
            let next = Tensor::from_vec(gather(&replay.next), (b, 3, w, s), dev)?;
            let act = Tensor::from_vec(
                idx.iter().map(|&i| replay.action[i]).collect::<Vec<_>>(),
                (b, 1),
                dev,
            )?;
            let rew = Tensor::from_vec(idx.iter().map(|&i| replay.reward[i]).collect::<Vec<_>>(), b, dev)?;
            let done = Tensor::from_vec(idx.iter().map(|&i| replay.done[i]).collect::<Vec<_>>(), b, dev)?;
            let best_next = online.forward(&next)?.detach().argmax_keepdim(1)?;
            let q_next = target.forward(&next)?.gather(&best_next, 1)?.squeeze(1)?;
            let y = (rew + ((1.0 - done)? * q_next)?.affine(cfg.gamma, 0.0)?)?.detach();
            let q = online.forward(&obs)?.gather(&act, 1)?.squeeze(1)?;
            let loss = huber(&(q - y)?)?;
            opt.backward_step(&loss)?;
            last_loss = loss.to_scalar::<f32>()? as f64;
            updates += 1;
            if updates % cfg.target_sync as u64 == 0 {
                target = snapshot(&varmap, &cfg.net, dev)?;
            }
        }
        let (ret, succ) = stats(&recent);
        bar.set(tunnels as u64);
        bar.message(format!(
            "upd {updates} loss {last_loss:.3} return {ret:.1} success {succ:.2}"
        ));
        if last_ckpt.elapsed().as_secs() >= cfg.checkpoint_secs {
            save_weights(&varmap, &weights)?;
            last_ckpt = Instant::now();
            if cfg.keep_every.is_some_and(|every| last_kept.elapsed() >= every) {
                let kept = cfg.out.join("checkpoints");
                std::fs::create_dir_all(&kept)?;
                std::fs::copy(&weights, kept.join(format!("tunnel-step{updates}.safetensors")))?;
                last_kept = Instant::now();
            }
            let lr = cfg.lr / (1.0 + cfg.lr_decay * updates as f64);
            writeln!(
                log,
                "{:.0},{tunnels},{transitions},{updates},{lr:.6},{last_loss:.4},{ret:.3},{succ:.3}",
                start.elapsed().as_secs_f64()
            )?;
            log.flush()?;
        }
    }
    save_weights(&varmap, &weights)?;
    let (ret, succ) = stats(&recent);
    writeln!(
        log,
        "{:.0},{tunnels},{transitions},{updates},,{last_loss:.4},{ret:.3},{succ:.3}",
        start.elapsed().as_secs_f64()
    )?;
    let stopped = if tunnels >= cfg.tunnels {
        Stop::Tunnels
    } else {
        Stop::TimeLimit
    };
    let report = TrainReport {
        tunnels,
        transitions,
        updates,
        seconds: start.elapsed().as_secs_f64(),
        recent_return: ret,
        recent_success: succ,
        stopped,
    };
    // A run cut short by the time limit leaves the bar at the tunnels it did.
    bar.finish(format!(
        "{}; return {ret:.1} success {succ:.2}",
        report.ending(cfg)
    ));
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tunnel::env::{DOWN, STAY, UP};

    /// A 4 x 6 single-colour tunnel: an obstacle at (2, 1), colour at (0, 1).
    fn tunnel() -> Tunnel {
        let params = TunnelParams {
            length: 6,
            width: 4,
            sight: 3,
            colors: 1,
            ..TunnelParams::default()
        };
        let (w, l) = (params.width, params.length);
        let mut obstacle = vec![false; w * l];
        obstacle[2 * l + 1] = true;
        let mut color = vec![false; w * l];
        color[1] = true;
        Tunnel::from_cells(params, obstacle, vec![color])
    }

    #[test]
    fn untaken_actions_are_the_steps_a_copy_would_make() {
        let t = tunnel();
        let a = Agent::new(&t, 1, 0);
        let plane = t.params.width * t.params.sight;
        let got = untaken(&t, &a, STAY, plane);
        let actions: Vec<usize> = got.iter().map(|g| g.0).collect();
        assert_eq!(actions, [UP, DOWN]);
        // Up enters the colour cell; the next view has the agent at row 0.
        let (_, up, next) = &got[0];
        assert_eq!((up.reward, up.done), (1.0, false));
        assert_eq!(next.len(), 3 * plane);
        assert_eq!(next[2 * plane], 1, "agent plane, row 0, column 0");
        // Down enters the obstacle: the crash the greedy path never makes.
        let (_, down, next) = &got[1];
        assert_eq!((down.reward, down.done), (-10.0, true));
        assert!(next.iter().all(|&v| v == 0));
        // The agent itself has not moved.
        assert_eq!((a.row, a.col, a.done, a.reward), (1, 0, false, 0.0));
        let mut real = a.clone();
        assert_eq!(real.step(&t, DOWN), *down);
    }
}
