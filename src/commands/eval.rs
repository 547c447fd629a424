//! `legible eval <experiment>`: run an experiment's legible evaluation.

use anyhow::Result;
use candle_core::Device;

#[derive(clap::Subcommand, Debug)]
pub enum Command {
    /// The paper's tunnel experiment: reward ratios, success and legibility per alpha.
    Tunnel(super::tunnel::EvalArgs),
}

pub fn run(cmd: Command, device: &Device) -> Result<()> {
    match cmd {
        Command::Tunnel(a) => super::tunnel::eval(a, device),
    }
}
