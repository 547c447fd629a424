//! Subcommands. Each module parses nothing itself: clap derives the
//! arguments here and the module does the work.

mod act;
mod bench;
mod convert;
mod eval;
mod inspect;
mod output;
mod qvalues;
mod serve;
mod train;
mod tunnel;

use anyhow::Result;
use candle_core::Device;
use clap::{Parser, Subcommand};
use legible::nets::models::ArchSpec;

#[derive(Parser, Debug)]
#[command(
    name = "legible",
    version = legible::build_info::VERSION,
    about = "Serve pretrained RL policies legibly: ONNX import, batched Q-values, legibility head"
)]
pub struct Cli {
    /// Device to run on: cpu, cuda or cuda:N (cuda needs the `cuda` feature).
    #[arg(long, global = true, default_value = "cpu", env = "LEGIBLE_DEVICE")]
    device: String,

    /// Most threads one call may use (default: LEGIBLE_THREADS, else the number of physical cores, as onnxruntime; `serve`: 1). Work too small to split (under 32 rows per thread, or 2^18 multiply-adds per thread: an MLP at batch 1) stays on the calling thread; see the README.
    #[arg(long, global = true, env = "LEGIBLE_THREADS")]
    threads: Option<usize>,

    /// No progress bars (train, eval, bench, convert). They are drawn on stderr, and only when it is a terminal.
    #[arg(long, short, global = true)]
    quiet: bool,

    /// Most bytes one model load or one call may allocate at once (e.g. 4G, 512M); sizes read from files are checked against it before allocating (default: LEGIBLE_MAX_MEMORY, else a quarter of the machine's memory).
    #[arg(long, global = true, value_name = "BYTES", env = "LEGIBLE_MAX_MEMORY")]
    max_memory: Option<String>,

    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// An ONNX model's inputs, outputs, opset, ops and plan; a weights file's (safetensors, torch.save, CleanRL, SB3 .zip) tensors, inferred architecture and set file entry.
    Inspect(inspect::Args),
    /// One forward pass: read states from .npy/.npz, write Q-values.
    Qvalues(qvalues::Args),
    /// Median and p99 latency per call, and rows per second, after warm-up.
    Bench(bench::Args),
    /// List the ONNX op types the importer supports.
    Ops,
    /// Legible actions for states under a policy set: greedy vs legible and the observer's posterior.
    Act(act::Args),
    /// Convert a PyTorch torch.save state dict, a checkpoint or an SB3 .zip to safetensors (no Python needed).
    Convert(convert::Args),
    /// Serve a policy set over HTTP (KServe v2 and /v1/act) with dynamic batching.
    Serve(serve::Args),
    /// Train the policies of one of the paper's experiments.
    #[command(subcommand)]
    Train(train::Experiment),
    /// Run one of the paper's experiments through its policy set and write its figure.
    #[command(subcommand)]
    Eval(eval::Experiment),
}

pub fn run(cli: Cli) -> Result<()> {
    if !matches!(cli.command, Command::Serve(_)) {
        default_sigpipe();
    }
    legible::engine::alloc::keep_freed_memory();
    // LEGIBLE_SIMD checked before anything loads: a bad value is exit 2.
    legible::engine::simd::init()?;
    match cli.threads {
        Some(n) => legible::engine::threads::set_max_threads(n),
        // A server keeps one engine thread unless told otherwise: its HTTP
        // tasks need the other cores (two engine threads measured no
        // better; see the README's Serving section).
        None if matches!(cli.command, Command::Serve(_)) => legible::engine::threads::set_max_threads(1),
        None => legible::engine::threads::init(),
    }
    if let Some(size) = &cli.max_memory {
        legible::limits::set_max_memory(legible::limits::parse_size(size)?);
    }
    let device = parse_device(&cli.device)?;
    match cli.command {
        Command::Inspect(a) => inspect::run(a, &device),
        Command::Qvalues(a) => qvalues::run(a, &device),
        Command::Bench(a) => bench::run(a, &device, cli.quiet),
        Command::Act(a) => act::run(a, &device),
        Command::Convert(a) => convert::run(a, cli.quiet),
        Command::Serve(a) => serve::run(a, &device),
        Command::Train(e) => train::run(e, &device, cli.quiet),
        Command::Eval(e) => eval::run(e, &device, cli.quiet),
        Command::Ops => {
            let ops = legible::onnx::ops::Registry::standard().op_types();
            println!("{} ONNX op types (default domain, opsets 7-23):", ops.len());
            for chunk in ops.chunks(8) {
                println!("  {}", chunk.join(", "));
            }
            Ok(())
        }
    }
}

fn parse_device(s: &str) -> Result<Device, legible::Error> {
    let bad = |reason: String| legible::Error::argument("--device", reason);
    match s {
        "cpu" => Ok(Device::Cpu),
        _ if s == "cuda" || s.starts_with("cuda:") => {
            let ordinal = match s.strip_prefix("cuda:") {
                Some(n) => n
                    .parse::<usize>()
                    .map_err(|_| bad(format!("'{s}' has no valid device number")))?,
                None => 0,
            };
            Device::new_cuda(ordinal).map_err(|e| {
                bad(format!(
                    "cannot open {s}: {e} (built without the `cuda` feature?)"
                ))
            })
        }
        _ => Err(bad(format!("unknown device '{s}': expected cpu, cuda or cuda:N"))),
    }
}

/// Output piped into a reader that stops early (`legible inspect M | head`)
/// should end the process quietly, as it does for other Unix tools; Rust
/// ignores SIGPIPE, so `println!` would panic on the closed pipe instead.
/// Not for `serve`, whose sockets must see a closed peer as an error.
fn default_sigpipe() {
    #[cfg(unix)]
    // SAFETY: called at start-up, before any thread exists; SIG_DFL is a
    // valid disposition for SIGPIPE.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// `--arch`: an architecture as a set file's inline `arch` table.
fn parse_arch(text: &str) -> Result<ArchSpec, legible::Error> {
    ArchSpec::parse_inline(text).map_err(|e| legible::Error::argument("--arch", e))
}
