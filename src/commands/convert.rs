use std::path::PathBuf;

use anyhow::Result;
use legible::experiments::progress::Progress;
use legible::nets::checkpoint::{ModelFile, Weights};
use legible::nets::infer::inline_toml;
use legible::torch::{self, Options};
use legible::Error;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// A torch.save file (.pt / .pth / CleanRL's .cleanrl_model): a state dict, or a
    /// checkpoint holding one; or a stable-baselines3 DQN / QR-DQN .zip (its online network).
    model: PathBuf,
    /// The safetensors file to write, overwritten if it exists (default: MODEL with a
    /// .safetensors extension, if no such file exists).
    #[arg(long, short)]
    out: Option<PathBuf>,
    /// Dotted key of the state dict in a checkpoint (`model`, `policy.q_net`); by default
    /// the top level, else the one dict of tensors found (preferring state_dict, model, ...).
    #[arg(long)]
    key: Option<String>,
    /// Cast float tensors to this dtype: f32, f16, bf16 or f64 (integers are kept).
    #[arg(long)]
    dtype: Option<String>,
    /// Keep only the tensors named under this key prefix (`q_net` keeps `q_net.*`).
    #[arg(long)]
    prefix: Option<String>,
    /// With --prefix: drop the prefix from the names written.
    #[arg(long)]
    strip_prefix: bool,
}

pub fn run(args: Args, quiet: bool) -> Result<()> {
    let dtype = match &args.dtype {
        Some(s) => Some(
            torch::parse_float_dtype(s)
                .ok_or_else(|| Error::argument("--dtype", format!("'{s}' is not f32, f16, bf16 or f64")))?,
        ),
        None => None,
    };
    let out = match &args.out {
        Some(out) => out.clone(),
        None => {
            let out = args.model.with_extension("safetensors");
            if out.exists() {
                return Err(Error::argument(
                    "--out",
                    format!("{} exists: name it with --out to overwrite it", out.display()),
                )
                .into());
            }
            out
        }
    };
    let opts = Options {
        key: args.key,
        dtype,
        prefix: args.prefix,
        strip_prefix: args.strip_prefix,
    };
    // The converter reports no progress of its own: a spinner with the
    // elapsed time says a large file is still being read and written.
    let size = std::fs::metadata(&args.model).map(|m| m.len()).unwrap_or(0);
    let spinner = Progress::spinner(
        "convert",
        format!(
            "{} ({:.1} MiB)",
            args.model.display(),
            size as f64 / (1 << 20) as f64
        ),
        quiet,
    );
    let converted = torch::convert(&args.model, &out, &opts);
    spinner.clear();
    let s = converted?;
    for note in &s.notes {
        eprintln!("note: {note}");
    }
    let dtypes: Vec<String> = s.dtypes.iter().map(|(d, n)| format!("{d} x{n}")).collect();
    let from = match &s.key {
        Some(k) => format!("key '{k}' of "),
        None => String::new(),
    };
    match &s.sb3 {
        Some(i) => println!(
            "read {} (an SB3 {} archive)",
            args.model.display(),
            i.algorithm.name()
        ),
        None => println!("read {from}{} ({})", args.model.display(), s.format),
    }
    println!(
        "wrote {}: {} tensors, {} parameters, dtypes {}",
        s.out.display(),
        s.tensors,
        s.parameters,
        dtypes.join(", ")
    );
    // What a set file needs beside the weights, when legible can tell.
    let written = Weights::read(&s.out, ModelFile::Safetensors)?;
    match written.infer(&s.out) {
        Ok(i) => println!(
            "architecture: {} (inferred when the set file gives none): arch = {}",
            i.recognised,
            inline_toml(&i.spec)
        ),
        Err(e) => eprintln!("note: {e}"),
    }
    Ok(())
}
