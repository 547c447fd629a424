use std::path::PathBuf;
use std::time::Duration;

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use legible::bench::{measure, BenchConfig};
use legible::onnx::OnnxModel;
use legible::Error;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// ONNX model file.
    model: PathBuf,
    /// Batch sizes, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,32,256")]
    batch: Vec<usize>,
    /// One JSON object per line instead of a table.
    #[arg(long)]
    json: bool,
    /// Warm-up before timing, per batch size.
    #[arg(long, default_value_t = 200)]
    warmup_ms: u64,
    /// Least number of timed calls per batch size.
    #[arg(long, default_value_t = 50)]
    iters: usize,
    /// Least timing duration per batch size.
    #[arg(long, default_value_t = 1000)]
    min_time_ms: u64,
}

/// Random states of the shape and dtype an input wants at `batch`:
/// uniform [0, 1) floats, or 0/1 integers (occupancy grids, indices).
pub fn random_input(dtype: DType, dims: &[usize], device: &Device) -> Result<Tensor, Error> {
    let ctx = |e| Error::tensor("making a random input", e);
    match dtype {
        DType::F32 | DType::F64 | DType::F16 | DType::BF16 => Tensor::rand(0f32, 1f32, dims, device)
            .and_then(|t| t.to_dtype(dtype))
            .map_err(ctx),
        _ => Tensor::rand(0f32, 1f32, dims, device)
            .and_then(|t| t.ge(0.5))
            .and_then(|t| t.to_dtype(dtype))
            .map_err(ctx),
    }
}

pub fn run(args: Args, device: &Device) -> Result<()> {
    let model = OnnxModel::load(&args.model, device)?;
    let cfg = BenchConfig {
        warmup: Duration::from_millis(args.warmup_ms),
        min_iters: args.iters.max(1),
        min_time: Duration::from_millis(args.min_time_ms),
        ..BenchConfig::default()
    };
    if !args.json {
        println!(
            "{:>6} {:>12} {:>12} {:>14} {:>8}",
            "batch", "median_us", "p99_us", "rows_per_s", "iters"
        );
    }
    for &batch in &args.batch {
        if batch == 0 {
            return Err(Error::argument("--batch", "batch sizes must be at least 1").into());
        }
        let inputs: Vec<Tensor> = model
            .plan
            .inputs
            .iter()
            .map(|spec| {
                let dims: Vec<usize> = spec
                    .shape
                    .iter()
                    .map(|d| {
                        d.eval(batch)
                            .map(|v| v as usize)
                            .ok_or_else(|| Error::input(&spec.name, "has a dimension of unknown size"))
                    })
                    .collect::<Result<_, _>>()?;
                random_input(spec.dtype, &dims, device)
            })
            .collect::<Result<_, _>>()?;
        let stats = measure(&cfg, || model.run(&inputs).map(|_| ()))?;
        let rows_per_s = batch as f64 / (stats.median_us * 1e-6);
        if args.json {
            println!(
                "{}",
                serde_json::json!({
                    "model": args.model.display().to_string(),
                    "engine": "legible",
                    "batch": batch,
                    "median_us": round3(stats.median_us),
                    "p99_us": round3(stats.p99_us),
                    "mean_us": round3(stats.mean_us),
                    "rows_per_s": rows_per_s.round(),
                    "iters": stats.iters,
                    "threads": legible::engine::threads::max_threads(),
                })
            );
        } else {
            println!(
                "{batch:>6} {:>12.2} {:>12.2} {:>14.0} {:>8}",
                stats.median_us, stats.p99_us, rows_per_s, stats.iters
            );
        }
    }
    Ok(())
}

fn round3(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}
