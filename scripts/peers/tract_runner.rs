//! tract-runner: the tract side of scripts/bench_peers.py.
//!
//! Same CLI contract as `legible bench`:
//!
//!     tract-runner MODEL [MODEL...] --batch 1,8,64,256 --json [--warmup-ms N] [--iters N] [--threads T]
//!
//! prints one JSON object per batch size:
//!     {"model": ..., "engine": "tract", "batch": B, "median_us": .., "p99_us": .., "rows_per_s": .., "threads": T, ...}
//!
//! Each model is loaded once and typed with its declared input facts (batch
//! symbolic). Then for each batch size the batch symbol is substituted with the
//! concrete size and `into_optimized()` + `into_runnable()` build a plan for
//! exactly that shape: that is what a tract user after speed does. (If the
//! model cannot be typed with a symbolic batch, the input facts of the parsed
//! model are pinned to the concrete shape instead, before typing.) A single
//! `SimpleState` is spawned per plan and reused across calls (it keeps its
//! buffers), and each `state.run(..)` is timed with `Instant`.
//!
//! Several MODELs (a policy set) are run one after another per timed call, as a
//! tract user serving several policies would.
//!
//! Inputs are random: float inputs uniform in [0,1), integer inputs in {0,1},
//! bool inputs random.
use std::time::{Duration, Instant};

use anyhow::{anyhow as format_err, bail};
use tract_linalg::multithread::{set_default_executor, Executor};
use tract_onnx::prelude::*;
use tract_onnx::tract_hir::infer::Factoid;

struct Args {
    models: Vec<String>,
    batches: Vec<usize>,
    json: bool,
    warmup_ms: u64,
    iters: Option<usize>,
    threads: usize,
}

fn usage() -> ! {
    eprintln!(
        "usage: tract-runner MODEL [MODEL...] --batch 1,8,64,256 [--json] [--warmup-ms N] [--iters N] [--threads T]"
    );
    std::process::exit(2)
}

fn parse_args() -> Args {
    let mut a = Args {
        models: vec![],
        batches: vec![1, 8, 64, 256],
        json: false,
        warmup_ms: 200,
        iters: None,
        threads: 1,
    };
    let mut it = std::env::args().skip(1);
    while let Some(arg) = it.next() {
        let mut val = |name: &str| it.next().unwrap_or_else(|| panic!("{name} needs a value"));
        match arg.as_str() {
            "--batch" => {
                a.batches = val("--batch")
                    .split(',')
                    .filter(|s| !s.is_empty())
                    .map(|s| s.trim().parse().expect("--batch: integers"))
                    .collect()
            }
            "--json" => a.json = true,
            "--warmup-ms" => a.warmup_ms = val("--warmup-ms").parse().expect("--warmup-ms"),
            "--iters" => {
                let n: usize = val("--iters").parse().expect("--iters");
                a.iters = if n == 0 { None } else { Some(n) }
            }
            "--threads" => a.threads = val("--threads").parse().expect("--threads"),
            "-h" | "--help" => usage(),
            s if s.starts_with("--") => {
                eprintln!("unknown flag {s}");
                usage()
            }
            s => a.models.extend(s.split(',').filter(|s| !s.is_empty()).map(String::from)),
        }
    }
    if a.models.is_empty() || a.batches.is_empty() {
        usage()
    }
    a
}

/// xorshift64*: deterministic, dependency-free.
struct Rng(u64);
impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545F4914F6CDD1D)
    }
    fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn bit(&mut self) -> bool {
        self.next_u64() >> 63 == 1
    }
}

fn random_tensor(dt: DatumType, shape: &[usize], rng: &mut Rng) -> TractResult<Tensor> {
    let n: usize = shape.iter().product();
    macro_rules! float {
        ($t:ty) => {{
            let v: Vec<$t> = (0..n).map(|_| rng.unit() as $t).collect();
            Tensor::from_shape(shape, &v)
        }};
    }
    macro_rules! int {
        ($t:ty) => {{
            let v: Vec<$t> = (0..n).map(|_| rng.bit() as $t).collect();
            Tensor::from_shape(shape, &v)
        }};
    }
    match dt {
        DatumType::F32 => float!(f32),
        DatumType::F64 => float!(f64),
        DatumType::F16 => {
            let v: Vec<f32> = (0..n).map(|_| rng.unit() as f32).collect();
            Tensor::from_shape(shape, &v)?.cast_to_dt(DatumType::F16).map(|t| t.into_owned())
        }
        DatumType::I64 => int!(i64),
        DatumType::I32 => int!(i32),
        DatumType::I16 => int!(i16),
        DatumType::I8 => int!(i8),
        DatumType::U8 => int!(u8),
        DatumType::U16 => int!(u16),
        DatumType::U32 => int!(u32),
        DatumType::U64 => int!(u64),
        DatumType::Bool => {
            let v: Vec<bool> = (0..n).map(|_| rng.bit()).collect();
            Tensor::from_shape(shape, &v)
        }
        other => bail!("unsupported input datum type {other:?}"),
    }
}

/// One model pinned to one batch size, optimized, with a reusable state.
struct Prepared {
    state: TypedSimpleState,
    inputs: TVec<TValue>,
}

/// A loaded model: the inference model as parsed and, when tract could type it
/// with its declared (symbolic) input facts, the decluttered typed model.
struct Loaded {
    path: String,
    inference: InferenceModel,
    typed: TractResult<TypedModel>,
}

fn load(path: &str) -> TractResult<Loaded> {
    let inference = tract_onnx::onnx().model_for_path(path)?;
    let typed = inference.clone().into_typed();
    Ok(Loaded { path: path.to_string(), inference, typed })
}

fn finish(model: TypedModel, shapes: Vec<(DatumType, Vec<usize>)>, rng: &mut Rng) -> TractResult<Prepared> {
    let plan = model.into_optimized()?.into_runnable()?;
    let state = plan.spawn()?;
    let mut inputs = tvec!();
    for (dt, shape) in shapes {
        inputs.push(random_tensor(dt, &shape, rng)?.into_tvalue());
    }
    Ok(Prepared { state, inputs })
}

/// Preferred route: take the typed model (symbolic batch), substitute the batch
/// symbol with the concrete batch size, optimize. Robust to exports whose
/// value_info mentions the batch symbol (torch dynamo exports do).
fn prepare_typed(typed: &TypedModel, path: &str, batch: usize, rng: &mut Rng) -> TractResult<Prepared> {
    let mut subs = std::collections::HashMap::new();
    for i in 0..typed.input_outlets()?.len() {
        let fact = typed.input_fact(i)?;
        if fact.shape.rank() == 0 {
            continue;
        }
        match &fact.shape[0] {
            TDim::Sym(s) => {
                subs.insert(s.clone(), TDim::Val(batch as i64));
            }
            TDim::Val(v) if *v as usize == batch => (),
            TDim::Val(v) => bail!("{path}: input {i} has a fixed first dim {v}, cannot run batch {batch}"),
            other => bail!("{path}: input {i} first dim is {other}, not a plain batch symbol"),
        }
    }
    let model = typed.set_symbols(&subs)?;
    let mut shapes = vec![];
    for i in 0..model.input_outlets()?.len() {
        let fact = model.input_fact(i)?;
        let shape = fact
            .shape
            .as_concrete()
            .ok_or_else(|| format_err!("{path}: input {i} shape {:?} is not concrete", fact.shape))?
            .to_vec();
        shapes.push((fact.datum_type, shape));
    }
    finish(model, shapes, rng)
}

/// Fallback route: pin the input facts of the inference model to concrete
/// shapes (first dim = batch when unknown or symbolic), then type and optimize.
fn prepare_concrete(model: &InferenceModel, path: &str, batch: usize, rng: &mut Rng) -> TractResult<Prepared> {
    let mut model = model.clone();
    let n_inputs = model.input_outlets()?.len();
    let mut shapes = vec![];
    for i in 0..n_inputs {
        let fact = model.input_fact(i)?.clone();
        let dt = fact
            .datum_type
            .concretize()
            .ok_or_else(|| format_err!("{path}: input {i} has no declared datum type"))?;
        let rank = fact
            .shape
            .rank()
            .concretize()
            .ok_or_else(|| format_err!("{path}: input {i} has no declared rank"))?
            as usize;
        let mut shape = Vec::with_capacity(rank);
        for (d, dim) in fact.shape.dims().enumerate() {
            let concrete = dim.concretize().and_then(|t| t.to_i64().ok());
            match concrete {
                Some(v) if d == 0 && v as usize != batch => {
                    bail!("{path}: input {i} has a fixed first dim {v}, cannot run batch {batch}")
                }
                Some(v) if v >= 0 => shape.push(v as usize),
                _ if d == 0 => shape.push(batch),
                _ => bail!("{path}: input {i} dim {d} is symbolic and is not the batch dim"),
            }
        }
        model.set_input_fact(i, InferenceFact::dt_shape(dt, shape.clone()))?;
        shapes.push((dt, shape));
    }
    finish(model.into_typed()?, shapes, rng)
}

fn prepare(m: &Loaded, batch: usize, rng: &mut Rng) -> TractResult<Prepared> {
    match &m.typed {
        Ok(typed) => prepare_typed(typed, &m.path, batch, rng)
            .or_else(|e| prepare_concrete(&m.inference, &m.path, batch, rng).map_err(|_| e)),
        Err(typed_err) => prepare_concrete(&m.inference, &m.path, batch, rng)
            .map_err(|e| format_err!("{e:#} (and with symbolic batch: {typed_err:#})")),
    }
}

fn run_all(prepared: &mut [Prepared]) -> TractResult<()> {
    for p in prepared.iter_mut() {
        let out = p.state.run(p.inputs.clone())?;
        std::hint::black_box(&out);
    }
    Ok(())
}

fn json_str(s: &str) -> String {
    let mut o = String::from("\"");
    for c in s.chars() {
        match c {
            '"' => o.push_str("\\\""),
            '\\' => o.push_str("\\\\"),
            c if (c as u32) < 0x20 => o.push_str(&format!("\\u{:04x}", c as u32)),
            c => o.push(c),
        }
    }
    o.push('"');
    o
}

/// CPU time consumed by this process (all threads), in microseconds.
fn process_cpu_us() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 * 1e6 + ts.tv_nsec as f64 / 1e3
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    // nearest-rank on [0, n-1] with linear interpolation (numpy's default).
    if sorted.len() == 1 {
        return sorted[0];
    }
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

fn main() {
    let args = parse_args();
    if let Err(e) = bench(&args) {
        // One line, so that the harness can quote it.
        eprintln!("error: {}", format!("{e:#}").replace('\n', " "));
        std::process::exit(1);
    }
}

fn bench(args: &Args) -> TractResult<()> {
    if args.threads > 1 {
        set_default_executor(Executor::multithread(args.threads));
    }
    let mut rng = Rng(0x9E3779B97F4A7C15);
    let t0 = Instant::now();
    let mut loaded = vec![];
    for path in &args.models {
        loaded.push(load(path)?);
    }
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let model_label = args.models.join(",");
    for &batch in &args.batches {
        let t1 = Instant::now();
        let mut prepared = vec![];
        for m in &loaded {
            prepared.push(prepare(m, batch, &mut rng)?);
        }
        let prepare_ms = t1.elapsed().as_secs_f64() * 1e3;
        // warm-up: at least 3 calls, then until warmup_ms has elapsed.
        let w0 = Instant::now();
        let mut wn = 0usize;
        while wn < 3 || w0.elapsed() < Duration::from_millis(args.warmup_ms) {
            run_all(&mut prepared)?;
            wn += 1;
        }
        let per_call = w0.elapsed().as_secs_f64() / wn as f64;
        let iters = args.iters.unwrap_or_else(|| ((1.0 / per_call).ceil() as usize).clamp(20, 100_000));
        let mut samples = Vec::with_capacity(iters);
        let (cpu0, wall0) = (process_cpu_us(), Instant::now());
        for _ in 0..iters {
            let s = Instant::now();
            run_all(&mut prepared)?;
            samples.push(s.elapsed().as_nanos() as f64 / 1e3);
        }
        // Mean wall and process CPU time per call over the timed loop: their
        // ratio shows how much of the time the process was actually running.
        let mean_us = wall0.elapsed().as_nanos() as f64 / 1e3 / iters as f64;
        let cpu_us = (process_cpu_us() - cpu0) / iters as f64;
        samples.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let median = percentile(&samples, 0.5);
        let p99 = percentile(&samples, 0.99);
        let rows_per_s = batch as f64 / (median * 1e-6);
        if args.json {
            println!(
                "{{\"model\": {}, \"engine\": \"tract\", \"batch\": {batch}, \"median_us\": {median:.3}, \"p99_us\": {p99:.3}, \"rows_per_s\": {rows_per_s:.1}, \"threads\": {}, \"iters\": {iters}, \"mean_us\": {mean_us:.3}, \"cpu_us\": {cpu_us:.3}, \"load_ms\": {load_ms:.1}, \"prepare_ms\": {prepare_ms:.1}}}",
                json_str(&model_label),
                args.threads
            );
        } else {
            println!(
                "{model_label} tract batch={batch} median={median:.1}us p99={p99:.1}us rows/s={rows_per_s:.0} threads={} iters={iters}",
                args.threads
            );
        }
        drop(prepared);
    }
    Ok(())
}
