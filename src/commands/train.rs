//! `legible train EXPERIMENT`: train the policies of one of the paper's
//! experiments and write them as a policy set.

use std::path::PathBuf;

use anyhow::Result;
use candle_core::Device;
use legible::experiments::gridworld::{self, TrainConfig, OBSERVER_TAU};

#[derive(clap::Subcommand, Debug)]
pub enum Experiment {
    /// The grid-world: tabular Q-learning of one policy per goal; writes
    /// g0.npy, g1.npy, g2.npy, states.npy and set.toml.
    Gridworld(GridworldArgs),
    /// The paper's tunnel Q-network: double DQN on random single-colour tunnels;
    /// writes safetensors checkpoints.
    Tunnel(Box<super::tunnel::TrainArgs>),
}

#[derive(clap::Args, Debug)]
pub struct GridworldArgs {
    /// Seed of the random number generator (goal i uses seed + i).
    #[arg(long, default_value_t = TrainConfig::default().seed)]
    seed: u64,
    /// Q-learning episodes per goal.
    #[arg(long, default_value_t = TrainConfig::default().episodes)]
    episodes: usize,
    /// The folder to write the policy set into (the shipped set is
    /// `models/gridworld`: name it to replace it).
    #[arg(long, default_value = "runs/gridworld")]
    out: PathBuf,
}

pub fn run(e: Experiment, device: &Device, quiet: bool) -> Result<()> {
    match e {
        Experiment::Tunnel(a) => super::tunnel::train(*a, device, quiet),
        Experiment::Gridworld(a) => {
            let cfg = TrainConfig {
                seed: a.seed,
                episodes: a.episodes,
                ..TrainConfig::default()
            };
            let (tables, report) = gridworld::train(&cfg)?;
            gridworld::write_set(&a.out, &tables, &cfg, OBSERVER_TAU)?;
            println!(
                "trained {} goals: {} episodes each, lr {}, gamma {}, epsilon {}, at most {} steps, seed {}",
                tables.len(),
                cfg.episodes,
                cfg.learning_rate,
                cfg.discount,
                cfg.epsilon,
                cfg.max_steps,
                cfg.seed
            );
            for (i, name) in gridworld::GOAL_NAMES.iter().enumerate() {
                println!(
                    "  {name}: {:.1}% of episodes reached the goal; max |Q - Q*| = {:.1e} (f32)",
                    100.0 * report.success[i],
                    report.max_error[i]
                );
            }
            println!("wrote {}", a.out.join("set.toml").display());
            Ok(())
        }
    }
}
