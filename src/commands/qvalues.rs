use std::path::PathBuf;

use anyhow::Result;
use candle_core::{Device, Tensor};
use legible::onnx::OnnxModel;
use legible::{arrays, Error};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// ONNX model file.
    model: PathBuf,
    /// States: a .npy array (single-input models) or a .npz with one array per model input.
    #[arg(long, short)]
    input: PathBuf,
    /// Where to write the outputs, by extension: .npy (one output), .npz
    /// (named by output), .csv (one row per state) or .json.
    #[arg(long, short)]
    output: PathBuf,
}

pub fn run(args: Args, device: &Device) -> Result<()> {
    super::output::Format::of(&args.output)?;
    let model = OnnxModel::load(&args.model, device)?;
    let arrays_in = arrays::read(&args.input)?;
    let inputs = match_inputs(&model, arrays_in, &args.input)?;
    let outputs = model.run_batched(&inputs)?;
    let named: Vec<(String, Tensor)> = model
        .info
        .outputs
        .iter()
        .map(|o| o.name.clone())
        .zip(outputs)
        .collect();
    super::output::write(&args.output, &named, false)?;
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

/// Pair the arrays of an .npy/.npz file with the model's inputs: by name,
/// or positionally when there is one of each.
pub fn match_inputs(
    model: &OnnxModel,
    mut given: Vec<(String, Tensor)>,
    path: &std::path::Path,
) -> Result<Vec<Tensor>, Error> {
    let specs = &model.plan.inputs;
    let mut out = Vec::with_capacity(specs.len());
    if specs.len() == 1 && given.len() == 1 {
        let (_, t) = given.remove(0);
        out.push(arrays::coerce(&specs[0].name, t, specs[0].dtype)?);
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
        out.push(arrays::coerce(&spec.name, t, spec.dtype)?);
    }
    Ok(out)
}
