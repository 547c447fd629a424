use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use legible::bench::{measure, measure_pair, BenchConfig};
use legible::experiments::progress::Progress;
use legible::onnx::plan::StepTime;
use legible::onnx::OnnxModel;
use legible::policy::{ActRows, PolicySet, RowPrior, States};
use legible::Error;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// ONNX model file (or --policies SET.toml).
    #[arg(required_unless_present_any = ["policies", "fma_peak"], conflicts_with = "policies")]
    model: Option<PathBuf>,
    /// A policy set file: time the Q-values of all its policies per call,
    /// batched, against the same policies run one after another.
    #[arg(long)]
    policies: Option<PathBuf>,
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
    /// After each batch size's timing, time every plan step on its own
    /// (on the calling thread, chunk by chunk) and print where a call
    /// spends its time.
    #[arg(long, conflicts_with = "policies")]
    profile: bool,
    /// Measure one thread's FMA throughput (GFLOP/s) at every SIMD level
    /// this CPU has, before timing a model if one is given: the ceiling a
    /// model's GFLOP/s is a fraction of.
    #[arg(long)]
    fma_peak: bool,
}

/// Random states of the shape and dtype an input wants at `batch`:
/// uniform [0, 1) floats, or 0/1 integers (occupancy grids, indices).
pub fn random_input(dtype: DType, dims: &[usize], device: &Device) -> Result<Tensor, Error> {
    let ctx = |e| Error::tensor("making a random input", e);
    // Drawn in f32, then converted: both live at once. The shape comes
    // from the model file or --batch, so it is checked first.
    legible::limits::check_elements(
        &format!("a random input of shape {dims:?}"),
        dims,
        4 + dtype.size_in_bytes(),
    )?;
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

pub fn run(args: Args, device: &Device, quiet: bool) -> Result<()> {
    let cfg = BenchConfig {
        warmup: Duration::from_millis(args.warmup_ms),
        min_iters: args.iters.max(1),
        min_time: Duration::from_millis(args.min_time_ms),
        ..BenchConfig::default()
    };
    if args.fma_peak {
        fma_peak(&args, &cfg)?;
    }
    if let Some(set) = &args.policies {
        return run_set(&args, set, &cfg, device, quiet);
    }
    let Some(path) = args.model.clone() else {
        // `--fma-peak` alone (clap requires a model or a set otherwise).
        return Ok(());
    };
    let model = OnnxModel::load(&path, device)?;
    if !args.json {
        println!("engine: {}", legible::engine::summary());
        println!(
            "{:>6} {:>12} {:>12} {:>14} {:>8}",
            "batch", "median_us", "p99_us", "rows_per_s", "iters"
        );
    }
    let bar = Progress::new("bench", args.batch.len() as u64, "batch sizes", quiet);
    for (done, &batch) in args.batch.iter().enumerate() {
        if batch == 0 {
            return Err(Error::argument("--batch", "batch sizes must be at least 1").into());
        }
        bar.set(done as u64);
        bar.message(format!("timing batch {batch}"));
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
                            .and_then(|v| usize::try_from(v).ok())
                            .ok_or_else(|| Error::input(&spec.name, format!("has no size at batch {batch}")))
                    })
                    .collect::<Result<_, _>>()?;
                random_input(spec.dtype, &dims, device)
            })
            .collect::<Result<_, _>>()?;
        let stats = measure(&cfg, || model.run_batched(&inputs).map(|_| ()))?;
        let rows_per_s = batch as f64 / (stats.median_us * 1e-6);
        // Lines go to stdout with the bar (stderr) cleared, so neither overwrites the other.
        bar.suspend(|| {
            if args.json {
                println!(
                    "{}",
                    serde_json::json!({
                        "model": path.display().to_string(),
                        "engine": "legible",
                        "batch": batch,
                        "median_us": round3(stats.median_us),
                        "p99_us": round3(stats.p99_us),
                        "mean_us": round3(stats.mean_us),
                        "rows_per_s": rows_per_s.round(),
                        "iters": stats.iters,
                        "threads": legible::engine::threads::max_threads(),
                        "simd": legible::engine::simd::level().name(),
                        "cpu": legible::engine::machine::cpu_model(),
                    })
                );
            } else {
                println!(
                    "{batch:>6} {:>12.2} {:>12.2} {:>14.0} {:>8}",
                    stats.median_us, stats.p99_us, rows_per_s, stats.iters
                );
            }
        });
        if args.profile {
            bar.message(format!("profiling batch {batch}"));
            bar.suspend(|| profile(&model, &inputs, &cfg, &path, batch, args.json))?;
        }
    }
    bar.set(args.batch.len() as u64);
    bar.clear();
    Ok(())
}

/// `bench --fma-peak`: one thread's FMA GFLOP/s at each level this CPU
/// has, highest first, each measured over the timing's minimum duration.
fn fma_peak(args: &Args, cfg: &BenchConfig) -> Result<()> {
    use legible::engine::simd;
    let mut peaks = serde_json::Map::new();
    if !args.json {
        let cpu = legible::engine::machine::cpu_model().unwrap_or_else(|| "unknown CPU".into());
        println!("fma peak, one thread ({cpu}):");
    }
    for level in simd::supported_levels().into_iter().rev() {
        let gflops = simd::fma_peak_gflops(level, cfg.min_time)?;
        if args.json {
            peaks.insert(level.name().into(), round3(gflops).into());
        } else {
            println!("  {:<9} {gflops:8.1} GFLOP/s", level.name());
        }
    }
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "fma_peak_gflops": peaks,
                "simd": simd::level().name(),
                "cpu": legible::engine::machine::cpu_model(),
            })
        );
    }
    Ok(())
}

/// `bench --profile`: every plan step's mean time per call over a timed
/// run as long as the latency measurement's, and its share of the sum.
fn profile(
    model: &OnnxModel,
    inputs: &[Tensor],
    cfg: &BenchConfig,
    path: &std::path::Path,
    batch: usize,
    json: bool,
) -> Result<()> {
    let mut times = model.plan.step_times();
    let call = |times: &mut [StepTime]| -> Result<(), Error> {
        match inputs {
            [x] if model.plan.inputs.len() == 1 && model.plan.outputs.len() == 1 => {
                model.forward_rows_profiled(x, times)?;
                Ok(())
            }
            _ => {
                model.plan.run_profiled(inputs, times)?;
                Ok(())
            }
        }
    };
    // Warm-up calls are timed into a scratch copy and dropped.
    let mut scratch = times.clone();
    let start = Instant::now();
    while start.elapsed() < cfg.warmup {
        call(&mut scratch)?;
    }
    let start = Instant::now();
    let mut calls = 0u64;
    while calls < cfg.min_iters as u64 || start.elapsed() < cfg.min_time {
        call(&mut times)?;
        calls += 1;
    }
    let sum: f64 = times.iter().map(|t| t.total.as_secs_f64()).sum();
    if !json {
        println!("  profile at batch {batch} ({calls} calls, mean per call):");
        println!(
            "  {:>4} {:>10} {:>6}  {:<28} node",
            "step", "mean_us", "share", "op"
        );
    }
    for (k, t) in times.iter().enumerate() {
        let mean_us = t.total.as_secs_f64() * 1e6 / calls as f64;
        let share = if sum > 0.0 {
            t.total.as_secs_f64() / sum
        } else {
            0.0
        };
        if json {
            println!(
                "{}",
                serde_json::json!({
                    "model": path.display().to_string(),
                    "batch": batch,
                    "step": k,
                    "op": t.label,
                    "node": t.node,
                    "mean_us": round3(mean_us),
                    "share": round3(share),
                })
            );
        } else {
            println!(
                "  {k:>4} {mean_us:>10.2} {:>5.1}%  {:<28} {}",
                100.0 * share,
                t.label,
                t.node
            );
        }
    }
    Ok(())
}

/// `bench --policies`: for each batch size, the batched pass and the
/// one-policy-after-another baseline, measured alternately in the same run.
fn run_set(
    args: &Args,
    path: &std::path::Path,
    cfg: &BenchConfig,
    device: &Device,
    quiet: bool,
) -> Result<()> {
    let set = PolicySet::load(path, device)?;
    if !args.json {
        println!("engine: {}", legible::engine::summary());
        println!(
            "{} ({} policies, {} actions): {}",
            set.name(),
            set.n_policies(),
            set.n_actions(),
            set.form().describe()
        );
        println!(
            "{:>6} {:>12} {:>12} {:>14} {:>15} {:>8} {:>9} {:>7} {:>9}",
            "batch",
            "median_us",
            "p99_us",
            "rows_per_s",
            "sequential_us",
            "speedup",
            "head_us",
            "head_%",
            "act_us"
        );
    }
    let bar = Progress::new("bench", args.batch.len() as u64, "batch sizes", quiet);
    for (done, &batch) in args.batch.iter().enumerate() {
        if batch == 0 {
            return Err(Error::argument("--batch", "batch sizes must be at least 1").into());
        }
        bar.set(done as u64);
        bar.message(format!("timing batch {batch}"));
        let states = example_states(&set, batch, device)?;
        let (batched, sequential) = measure_pair(
            cfg,
            || set.q_values(&states).map(|_| ()),
            || {
                set.q_values_with(
                    &states,
                    legible::policy::Query {
                        one_policy_at_a_time: true,
                        ..Default::default()
                    },
                )
                .map(|_| ())
            },
        )?;
        // The legibility head on these Q-values, with the set's settings,
        // pursuing policy 0 in every row.
        let q = set.q_values(&states)?;
        let head = set.head(None)?;
        let pursued = vec![0usize; batch];
        let head_stats = measure(cfg, || set.legibility(&q, &pursued, &head).map(|_| ()))?;
        // Both in one call on host states, the path of a policy step
        // (`PolicySet::act_rows`: no allocation once warm).
        let host_states = match states.dtype() {
            DType::F32 => {
                Some(legible::engine::host::to_f32_vec(&states).map_err(|e| Error::tensor("states", e))?)
            }
            _ => None,
        };
        let mut acted = ActRows::default();
        let act_stats = measure(cfg, || {
            let x = match &host_states {
                Some(x) => States::F32(x, states.dims()),
                None => States::Tensor(&states),
            };
            set.act_rows(x, &pursued, RowPrior::Set, &head, &mut acted)
        })?;
        let rows_per_s = batch as f64 / (batched.median_us * 1e-6);
        let speedup = sequential.median_us / batched.median_us;
        let head_pct = 100.0 * head_stats.median_us / batched.median_us;
        bar.suspend(|| {
            if args.json {
                println!(
                    "{}",
                    serde_json::json!({
                        "policies": path.display().to_string(),
                        "set": set.name(),
                        "form": set.form().describe(),
                        "n_policies": set.n_policies(),
                        "engine": "legible",
                        "batch": batch,
                        "median_us": round3(batched.median_us),
                        "p99_us": round3(batched.p99_us),
                        "mean_us": round3(batched.mean_us),
                        "rows_per_s": rows_per_s.round(),
                        "iters": batched.iters,
                        "sequential_median_us": round3(sequential.median_us),
                        "sequential_p99_us": round3(sequential.p99_us),
                        "speedup_vs_sequential": round3(speedup),
                        "head_median_us": round3(head_stats.median_us),
                        "head_pct_of_q": round3(head_pct),
                        "act_median_us": round3(act_stats.median_us),
                        "act_p99_us": round3(act_stats.p99_us),
                        "threads": legible::engine::threads::max_threads(),
                        "simd": legible::engine::simd::level().name(),
                        "cpu": legible::engine::machine::cpu_model(),
                    })
                );
            } else {
                println!(
                    "{batch:>6} {:>12.2} {:>12.2} {:>14.0} {:>15.2} {:>7.2}x {:>9.2} {:>6.1}% {:>9.2}",
                    batched.median_us,
                    batched.p99_us,
                    rows_per_s,
                    sequential.median_us,
                    speedup,
                    head_stats.median_us,
                    head_pct,
                    act_stats.median_us
                );
            }
        });
    }
    bar.set(args.batch.len() as u64);
    bar.clear();
    Ok(())
}

/// Random states a set accepts: as `random_input`, or state indices for
/// Q-tables.
pub fn example_states(set: &PolicySet, batch: usize, device: &Device) -> Result<Tensor, Error> {
    if let legible::policy::SetForm::Tabular(t) = set.form() {
        let idx: Vec<i64> = (0..batch).map(|i| (i % t.n_states()) as i64).collect();
        return Tensor::new(idx.as_slice(), device).map_err(|e| Error::tensor("state indices", e));
    }
    let mut dims = vec![batch];
    dims.extend_from_slice(&set.state().dims);
    random_input(set.state().dtype, &dims, device)
}

fn round3(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}
