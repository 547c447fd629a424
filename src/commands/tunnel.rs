//! `legible train tunnel` and `legible eval tunnel`: arguments and runs.
//! The work is in `legible::experiments::tunnel`.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Result;
use candle_core::Device;
use legible::experiments::tunnel::{self as exp, env::TunnelParams};
use legible::head::ObserverModel;
use legible::nets::models::paper_tunnel::PaperTunnelConfig;

/// Tunnel parameters shared by training and evaluation (defaults: the paper's text).
#[derive(clap::Args, Debug, Clone)]
pub struct TunnelFlags {
    /// Tunnel length L (the paper: 200; the authors' code: 170).
    #[arg(long, default_value_t = 200)]
    length: usize,
    /// Tunnel width W.
    #[arg(long, default_value_t = 12)]
    width: usize,
    /// Sight S: columns the agent sees, its own included.
    #[arg(long, default_value_t = 20)]
    sight: usize,
    /// Coloured rectangles per colour.
    #[arg(long, default_value_t = 5)]
    rects: usize,
    /// Obstacles (squares or lines) per tunnel.
    #[arg(long, default_value_t = 10)]
    obstacles: usize,
    /// Cost of every up/down move (the paper: 0; the authors' code: 0.1).
    #[arg(long, default_value_t = 0.0)]
    steer_cost: f64,
}

impl TunnelFlags {
    fn params(&self, colors: usize) -> TunnelParams {
        TunnelParams {
            length: self.length,
            width: self.width,
            sight: self.sight,
            colors,
            rects: self.rects,
            obstacles: self.obstacles,
            steer_cost: self.steer_cost,
            ..TunnelParams::default()
        }
    }
}

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    #[command(flatten)]
    tunnel: TunnelFlags,
    /// Output folder: tunnel.safetensors, set.toml, train_log.csv (the
    /// shipped weights are `models/tunnel`: name it to replace them).
    #[arg(long, default_value = "runs/tunnel")]
    out: PathBuf,
    /// Embedding size (the paper: 100).
    #[arg(long, default_value_t = 100)]
    embedding: usize,
    /// Channels of phi's convolutions (the paper: 100,100,100,100).
    #[arg(long, value_delimiter = ',', default_value = "100,100,100,100")]
    phi: Vec<usize>,
    /// Stride of each convolution (not in the paper).
    #[arg(long, value_delimiter = ',', default_value = "1,1,2,2")]
    stride: Vec<usize>,
    /// Hidden sizes of psi (the paper: 200,200,50).
    #[arg(long, value_delimiter = ',', default_value = "200,200,50")]
    psi: Vec<usize>,
    /// Tunnels to train on (the paper: 30000).
    #[arg(long, default_value_t = 30000)]
    tunnels: usize,
    /// Stop after this many minutes even if fewer tunnels were done.
    #[arg(long, default_value_t = 40.0)]
    minutes: f64,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Learning-rate decay: lr / (1 + decay * step).
    #[arg(long, default_value_t = 1e-4)]
    lr_decay: f64,
    /// Replay buffer size.
    #[arg(long, default_value_t = 150000)]
    buffer: usize,
    #[arg(long, default_value_t = 64)]
    batch: usize,
    #[arg(long, default_value_t = 0.98)]
    gamma: f64,
    #[arg(long, default_value_t = 0.1)]
    epsilon: f64,
    /// Tunnels stepped side by side.
    #[arg(long, default_value_t = 16)]
    envs: usize,
    /// Gradient steps between target-network copies.
    #[arg(long, default_value_t = 500)]
    target_sync: usize,
    #[arg(long, default_value_t = 2000)]
    warmup: usize,
    /// Also store the transitions of the two actions not taken at every
    /// step (the tunnel is deterministic): far more examples of entering
    /// an obstacle than epsilon's random moves give.
    #[arg(long)]
    all_actions: bool,
    /// Seconds between checkpoints.
    #[arg(long, default_value_t = 60)]
    checkpoint_secs: u64,
    /// Also keep a copy of the checkpoint every this many minutes, as
    /// checkpoints/tunnel-step<N>.safetensors in --out (N: gradient steps,
    /// the --start-step to continue from it); 0: keep none.
    #[arg(long, default_value_t = 0.0)]
    keep_every: f64,
    /// Continue from these weights (same spec); the replay buffer starts empty.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Gradient steps already taken by --init's run (continues the lr decay).
    #[arg(long, default_value_t = 0)]
    start_step: u64,
    /// The Boltzmann observer's temperature written into set.toml.
    #[arg(long, default_value_t = 0.1)]
    observer_tau: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn train(a: TrainArgs, device: &Device, quiet: bool) -> Result<()> {
    let net = PaperTunnelConfig {
        width: a.tunnel.width,
        sight: a.tunnel.sight,
        embedding: a.embedding,
        phi: a.phi.clone(),
        stride: a.stride.clone(),
        psi: a.psi.clone(),
        ..PaperTunnelConfig::default()
    };
    net.psi_input()?;
    let cfg = exp::train::TrainConfig {
        net: net.clone(),
        env: a.tunnel.params(1),
        lr: a.lr,
        lr_decay: a.lr_decay,
        buffer: a.buffer,
        batch: a.batch,
        gamma: a.gamma,
        epsilon: a.epsilon,
        envs: a.envs,
        target_sync: a.target_sync,
        all_actions: a.all_actions,
        warmup: a.warmup,
        tunnels: a.tunnels,
        max_time: Duration::from_secs_f64(a.minutes * 60.0),
        checkpoint_secs: a.checkpoint_secs,
        keep_every: (a.keep_every > 0.0).then(|| Duration::from_secs_f64(a.keep_every * 60.0)),
        seed: a.seed,
        out: a.out.clone(),
        init: a.init.clone(),
        start_step: a.start_step,
        quiet,
    };
    std::fs::create_dir_all(&a.out)?;
    std::fs::write(
        a.out.join("set.toml"),
        exp::set_toml(&net, 4, "tunnel.safetensors", a.observer_tau),
    )?;
    let r = exp::train::train(&cfg, device)?;
    println!(
        "trained on {} tunnels ({} transitions, {} gradient steps) in {:.0} s ({}); last 100 tunnels: return {:.2}, success {:.2}",
        r.tunnels,
        r.transitions,
        r.updates,
        r.seconds,
        r.ending(&cfg),
        r.recent_return,
        r.recent_success
    );
    println!("weights: {}", a.out.join("tunnel.safetensors").display());
    Ok(())
}

fn observer(s: &str) -> Result<ObserverModel, String> {
    let (kind, arg) = s.split_once(':').unwrap_or((s, ""));
    let num = || arg.parse::<f64>().map_err(|e| format!("'{s}': {e}"));
    let o = match kind {
        "boltzmann" => ObserverModel::Boltzmann { tau: num()? },
        "epsilon" | "epsilon_greedy" => ObserverModel::EpsilonGreedy { eps: num()? },
        "greedy" => ObserverModel::Greedy,
        _ => return Err(format!("'{s}': expected boltzmann:TAU, epsilon:EPS or greedy")),
    };
    o.validate().map_err(|e| e.to_string())?;
    Ok(o)
}

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    #[command(flatten)]
    tunnel: TunnelFlags,
    /// The tunnel policy set (its network and observer; views are made for --colors).
    #[arg(long, default_value = "models/tunnel/set.toml")]
    policies: PathBuf,
    /// Colours C per tunnel (policies in the set).
    #[arg(long, default_value_t = 4)]
    colors: usize,
    /// Values of alpha, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0,0.1,0.5,1,2,5")]
    alpha: Vec<f64>,
    /// Episodes (tunnels) per alpha.
    #[arg(long, default_value_t = 200)]
    episodes: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Observer model instead of the set file's: boltzmann:TAU, epsilon:EPS, greedy.
    #[arg(long, value_parser = observer)]
    observer: Option<ObserverModel>,
    /// Sample actions from softmax(Q_leg / TAU) (the authors' code) instead of the argmax (the paper's text).
    #[arg(long, value_name = "TAU")]
    sample: Option<f64>,
    /// Folder for the trajectory figures (the README's are `docs/figures`).
    #[arg(long, default_value = "runs/figures")]
    figures: PathBuf,
    /// Alphas to draw figures for.
    #[arg(long, value_delimiter = ',', default_value = "0,1")]
    figure_alpha: Vec<f64>,
    /// Trials averaged in each figure.
    #[arg(long, default_value_t = 200)]
    figure_trials: usize,
    /// Seed of the figures' tunnel.
    #[arg(long, default_value_t = 1)]
    figure_seed: u64,
    /// Write no figures.
    #[arg(long)]
    no_figures: bool,
    /// One JSON object per alpha instead of the tables.
    #[arg(long)]
    json: bool,
    /// Also say why episodes crashed: blind (a move beside the obstacle was
    /// safe) or in a dead end, and the shape hit (a table, or a `crashes`
    /// object in each JSON line).
    #[arg(long)]
    crashes: bool,
    /// Instead of evaluating: write this many example states `[N, 2 + C, W, S]` (i64) to --write-states.
    #[arg(long, default_value_t = 64)]
    states: usize,
    /// Write example states from seeded tunnels to this .npy file and exit.
    #[arg(long)]
    write_states: Option<PathBuf>,
}

pub fn eval(a: EvalArgs, device: &Device, quiet: bool) -> Result<()> {
    if let Some(path) = &a.write_states {
        let p = a.tunnel.params(a.colors);
        let v = exp::eval::example_states(&p, a.states, a.seed);
        let t = candle_core::Tensor::from_vec(v, (a.states, 2 + a.colors, p.width, p.sight), &Device::Cpu)?;
        legible::arrays::write(path, &[("states".to_string(), t)])?;
        println!("wrote {} states to {}", a.states, path.display());
        return Ok(());
    }
    let set = exp::eval::load_set(&a.policies, a.colors, device)?;
    let cfg = exp::eval::EvalConfig {
        params: a.tunnel.params(a.colors),
        alphas: a.alpha.clone(),
        episodes: a.episodes,
        seed: a.seed,
        observer: a.observer,
        sample: a.sample,
        crashes: a.crashes,
        quiet,
    };
    let observer = exp::eval::observer(&set, &cfg)?;
    let (policies, network) = exp::report::set_files(&a.policies)?;
    let run = exp::report::RunInfo::new(
        &cfg,
        observer,
        policies,
        network,
        device_name(device),
        legible::build_info::COMMIT,
        legible::build_info::dirty(),
    );
    let results = exp::eval::evaluate(&set, &cfg)?;
    if a.json {
        for line in exp::report::json_lines(&results, &run) {
            println!("{}", serde_json::to_string(&line)?);
        }
    } else {
        println!(
            "tunnel: L={} W={} S={} C={}, {} episodes, seed {}, observer {:?}, actions {}",
            cfg.params.length,
            cfg.params.width,
            cfg.params.sight,
            cfg.params.colors,
            a.episodes,
            a.seed,
            observer,
            exp::report::actions(a.sample)
        );
        if run.is_paper() {
            println!("the paper's configuration: its numbers in brackets\n");
        } else {
            // Numbers from another configuration are not comparable with the paper's.
            println!(
                "not the paper's configuration ({}): no paper numbers\n",
                run.differs_from_paper.join(", ")
            );
        }
        print!("{}", exp::report::tables(&results, a.colors, run.is_paper()));
    }
    if !a.no_figures {
        let files = exp::figure::figures(
            &set,
            &cfg,
            &a.figure_alpha,
            a.figure_trials,
            a.figure_seed,
            &a.figures,
        )?;
        for f in files {
            eprintln!("figure: {}", f.display());
        }
    }
    Ok(())
}

/// The device as `--device` names it (`cpu`, `cuda:0`).
fn device_name(device: &Device) -> String {
    match device.location() {
        candle_core::DeviceLocation::Cpu => "cpu".to_string(),
        candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
        candle_core::DeviceLocation::Metal { gpu_id } => format!("metal:{gpu_id}"),
    }
}
