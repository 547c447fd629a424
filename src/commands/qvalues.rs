use std::path::PathBuf;

use anyhow::Result;
use candle_core::{Device, Tensor};
use legible::nets::checkpoint::{load_network, ModelFile};
use legible::onnx::OnnxModel;
use legible::policy::QNetwork;
use legible::policy::{PolicySet, StateCheck};
use legible::{arrays, Error};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The model: ONNX, safetensors, a torch.save state dict (.pt, .pth,
    /// CleanRL's .cleanrl_model), a stable-baselines3 .zip, or a policy set
    /// file (.toml: Q-values [N, C, A] of all its policies). An actor-critic
    /// policy (PPO, A2C) gives its log-probabilities in place of Q, and its
    /// value head's V(s) as `values` ([N], a set's [N, C]; not in a .npy).
    model: PathBuf,
    /// The architecture of a weights file, as a set file's `arch` table
    /// (`{ kind = "mlp", input = 4, hidden = [64], actions = 2 }`); inferred
    /// from the tensors when absent.
    #[arg(long)]
    arch: Option<String>,
    /// States: a .npy array (single-input models) or a .npz with one array per model input.
    #[arg(long, short)]
    input: PathBuf,
    /// Where to write the outputs, by extension: .npy (one output), .npz
    /// (named by output), .csv (one row per state) or .json.
    #[arg(long, short)]
    output: PathBuf,
    /// Convert integer states beyond 2^24 in magnitude to float32, rounding
    /// (refused by default, as `act` does).
    #[arg(long)]
    allow_inexact: bool,
}

pub fn run(args: Args, device: &Device) -> Result<()> {
    super::output::Format::of(&args.output)?;
    let arch = args.arch.as_deref().map(super::parse_arch).transpose()?;
    let check = StateCheck {
        allow_non_finite: false,
        allow_inexact: args.allow_inexact,
    };
    let named = if args
        .model
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("toml"))
    {
        if arch.is_some() {
            return Err(Error::argument("--arch", "a set file names its own architectures").into());
        }
        let mut set = PolicySet::load(&args.model, device)?;
        set.set_state_check(set.state_check().or(check));
        let states = super::act::read_states(&set, &args.input)?;
        let mut named = vec![("q_values".to_string(), set.q_values(&states)?)];
        if let Some(v) = set.values(&states)? {
            named.push(("values".to_string(), v));
        }
        named
    } else if ModelFile::of(&args.model)? == ModelFile::Onnx && arch.is_none() {
        let model = OnnxModel::load(&args.model, device)?;
        let arrays_in = arrays::read(&args.input)?;
        let inputs = match_inputs(&model, arrays_in, &args.input, check)?;
        let outputs = model.run_batched(&inputs)?;
        model
            .info
            .outputs
            .iter()
            .map(|o| o.name.clone())
            .zip(outputs)
            .collect()
    } else {
        let net = load_network(&args.model, arch.as_ref(), device)?;
        let states = network_states(net.as_ref(), &args.input, check)?;
        let mut named = vec![("q_values".to_string(), net.forward(&states)?)];
        if let Some(v) = net.values(&states)? {
            named.push(("values".to_string(), v));
        }
        named
    };
    // A .npy holds one array: the Q-values (or log-probabilities) when a
    // value head added `values`; an ONNX model's several outputs are refused.
    let values = named.iter().any(|(n, _)| n == "values");
    super::output::write(&args.output, &named, values)?;
    for (name, t) in &named {
        eprintln!(
            "{name}: {:?} {:?} -> {}",
            t.dtype(),
            t.dims(),
            args.output.display()
        );
    }
    Ok(())
}

/// The one array of states in `path`, in the network's dtype.
fn network_states(net: &dyn QNetwork, path: &std::path::Path, check: StateCheck) -> Result<Tensor, Error> {
    let mut given = arrays::read(path)?;
    if given.len() != 1 {
        return Err(Error::input(
            "states",
            format!(
                "{} holds {} arrays: give one array of states",
                path.display(),
                given.len()
            ),
        ));
    }
    Ok(check.coerce_input("states", given.remove(0).1, net.input().dtype)?)
}

/// Pair the arrays of an .npy/.npz file with the model's inputs: by name,
/// or positionally when there is one of each; converted to each input's
/// dtype under `check` (integers an f32 input cannot hold exactly refused).
pub fn match_inputs(
    model: &OnnxModel,
    mut given: Vec<(String, Tensor)>,
    path: &std::path::Path,
    check: StateCheck,
) -> Result<Vec<Tensor>, Error> {
    let specs = &model.plan.inputs;
    let mut out = Vec::with_capacity(specs.len());
    if specs.len() == 1 && given.len() == 1 {
        let (_, t) = given.remove(0);
        out.push(check.coerce_input(&specs[0].name, t, specs[0].dtype)?);
        return Ok(out);
    }
    for spec in specs {
        let pos = given.iter().position(|(n, _)| n == &spec.name).ok_or_else(|| {
            Error::input(
                &spec.name,
                format!(
                    "{} has no array named '{}' (it holds: {})",
                    path.display(),
                    spec.name,
                    given
                        .iter()
                        .map(|(n, _)| if n.is_empty() {
                            "<unnamed .npy>"
                        } else {
                            n.as_str()
                        })
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            )
        })?;
        let (_, t) = given.remove(pos);
        out.push(check.coerce_input(&spec.name, t, spec.dtype)?);
    }
    Ok(out)
}
