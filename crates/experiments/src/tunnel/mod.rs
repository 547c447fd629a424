//! The paper's Deep Q-Network experiment: the tunnel environment (`env`),
//! the Q-network trained with double DQN on single-colour tunnels
//! (`train`, the network itself is `legible_nets::models::paper_tunnel`), the
//! legible evaluation on `C`-colour tunnels (`eval`) and the trajectory
//! figures (`figure`, drawn with `experiments::plot`); `report` is what
//! `eval tunnel` prints: the tables, the paper's numbers when they apply,
//! the JSON lines with the run's configuration.
//!
//! The main types are re-exported here: the environment's [`Tunnel`],
//! [`TunnelParams`] and [`Agent`], the evaluation's [`EvalConfig`],
//! [`AlphaResult`], [`evaluate`] and [`load_set`].

pub mod crashes;
pub mod env;
pub mod eval;
pub mod figure;
pub mod report;
pub mod train;

pub use env::{Agent, Tunnel, TunnelParams};
pub use eval::{evaluate, load_set, AlphaResult, EvalConfig};

use legible_nets::models::paper_tunnel::PaperTunnelConfig;

/// A policy set file for `colors` colours over one shared tunnel network:
/// the state is `[2 + C, W, S]` (obstacles, agent, colour 0..C-1) and
/// policy `c` sees channels `[2 + c, 0, 1]` (the paper's `M0` colour, `M1`
/// obstacles, `M2` agent). `model` is relative to the set file.
pub fn set_toml(net: &PaperTunnelConfig, colors: usize, model: &str, observer_tau: f64) -> String {
    let list = |v: &[usize]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(", ");
    let mut s = format!(
        "# The tunnel policy set: one shared network over per-colour views.\n\
         name = \"tunnel\"\n\n\
         [state]\nshape = [{}, {}, {}]\ndtype = \"i64\"\n\n\
         [network]\nmodel = \"{model}\"\n",
        2 + colors,
        net.width,
        net.sight
    );
    if model.ends_with(".safetensors") {
        s += &format!(
            "arch = {{ kind = \"paper_tunnel\", width = {}, sight = {}, matrices = {}, embedding = {}, \
             phi = [{}], stride = [{}], kernel = {}, padding = {}, psi = [{}], actions = {} }}\n",
            net.width,
            net.sight,
            net.matrices,
            net.embedding,
            list(&net.phi),
            list(&net.stride),
            net.kernel,
            net.padding,
            list(&net.psi),
            net.actions
        );
    }
    for c in 0..colors {
        s += &format!(
            "\n[[policy]]\nname = \"color{c}\"\nview = {{ axis = 1, select = [{}] }}\n",
            list(&env::view_channels(c))
        );
    }
    s += &format!("\n[observer]\nkind = \"boltzmann\"\ntau = {observer_tau}\n");
    s
}
