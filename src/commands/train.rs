//! `legible train <experiment>`: train an experiment's Q-network.

use anyhow::Result;
use candle_core::Device;

#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// The paper's tunnel Q-network: double DQN on random single-colour tunnels.
    Tunnel(super::tunnel::TrainArgs),
}

pub fn run(cmd: Command, device: &Device) -> Result<()> {
    match cmd {
        Command::Tunnel(a) => super::tunnel::train(a, device),
    }
}
