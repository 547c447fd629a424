//! `legible eval EXPERIMENT`: run one of the paper's experiments through a
//! policy set and write its figure.

use std::path::PathBuf;

use anyhow::Result;
use candle_core::Device;
use legible::experiments::gridworld::{self, figure, CENTRE_START, CORNER_START};
use legible::head::{LegibilityHead, ObserverModel};
use legible::policy::PolicySet;

#[derive(clap::Subcommand, Debug)]
pub enum Experiment {
    /// The grid-world: original and legible policy of every goal as arrows
    /// (text on stdout, the paper's figure as a PNG) and L along the
    /// trajectories from the start cells.
    Gridworld(GridworldArgs),
    /// The paper's tunnel experiment: reward ratios, success and legibility per alpha,
    /// the two tables beside the paper's, and trajectory figures.
    Tunnel(Box<super::tunnel::EvalArgs>),
}

#[derive(clap::Args, Debug)]
pub struct GridworldArgs {
    /// The grid-world's policy set (from `legible train gridworld`).
    #[arg(long, default_value = "models/gridworld/set.toml")]
    policies: PathBuf,
    /// Weight of the legibility term (default: the set file's).
    #[arg(long)]
    alpha: Option<f64>,
    /// The Boltzmann observer's temperature (default: the set file's observer).
    #[arg(long)]
    tau: Option<f64>,
    /// Start cells of the trajectories, as states row * 7 + col.
    #[arg(long, value_delimiter = ',', default_values_t = [CORNER_START, CENTRE_START])]
    start: Vec<usize>,
    /// Where to write the figure (its folder is created).
    #[arg(long, default_value = "runs/gridworld.png")]
    out: PathBuf,
}

pub fn run(e: Experiment, device: &Device, quiet: bool) -> Result<()> {
    match e {
        Experiment::Tunnel(a) => super::tunnel::eval(*a, device, quiet),
        Experiment::Gridworld(a) => {
            let set = PolicySet::load(&a.policies, device)?;
            let head = match a.tau {
                Some(tau) => LegibilityHead::new(
                    ObserverModel::Boltzmann { tau },
                    a.alpha.unwrap_or(set.settings().head.alpha()),
                )?,
                None => set.head(a.alpha)?,
            };
            let eval = gridworld::evaluate(&set, &head)?;
            print!("{}", eval.text(&a.start)?);
            if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir).map_err(|source| legible::Error::io(dir, source))?;
            }
            figure::render(&eval, &a.start)?.write_png(&a.out)?;
            println!("\nwrote {}", a.out.display());
            Ok(())
        }
    }
}
