//! Load benchmark for `legible serve`: starts the server in-process on
//! 127.0.0.1:0 and drives it with closed-loop clients (each sends its next
//! request when the last one is answered) over loopback HTTP, for a bounded
//! time, once per `max_batch` setting; reports throughput, p50 / p99
//! latency, the mean batch, and the p99 bound `max_queue_delay + 2 x` the
//! compute time of a full batch (measured here, in-process, first).
//!
//! ```sh
//! cargo bench --bench serve_load -- [--set tests/fixtures/sets/tunnel.toml] \
//!     [--clients 64] [--secs 10] [--max-batch 1,64] [--delay-us 500]
//! ```
//!
//! `LEGIBLE_BENCH_SET` sets the default set. Only loopback traffic; every
//! loop stops by itself after `--secs`.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use candle_core::{DType, Device, Tensor};
use legible::head::{LegibilityInputs, Prior};
use legible::policy::PolicySet;
use legible::serve::{Server, ServerConfig};
use serde_json::{json, Value};

struct Args {
    set: PathBuf,
    clients: usize,
    secs: f64,
    max_batch: Vec<usize>,
    delay_us: u64,
}

fn args() -> Args {
    let default_set = std::env::var("LEGIBLE_BENCH_SET").unwrap_or_else(|_| {
        concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/sets/tunnel.toml").to_string()
    });
    let mut a = Args {
        set: PathBuf::from(default_set),
        clients: 64,
        secs: 10.0,
        max_batch: vec![1, 64],
        delay_us: 500,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--set" => a.set = PathBuf::from(value()),
            "--clients" => a.clients = value().parse().expect("--clients N"),
            "--secs" => a.secs = value().parse().expect("--secs S"),
            "--max-batch" => {
                a.max_batch = value()
                    .split(',')
                    .map(|s| s.parse().expect("--max-batch 1,64"))
                    .collect()
            }
            "--delay-us" => a.delay_us = value().parse().expect("--delay-us N"),
            "--bench" => {}
            other => panic!("unknown argument {other}"),
        }
    }
    a
}

/// A small deterministic generator (no dependency for one bench).
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Random states of the set's shape: 0/1 integers or uniform floats.
fn random_states(set: &PolicySet, n: usize, rng: &mut Lcg) -> (Vec<Value>, Tensor) {
    let per: usize = set.state().dims.iter().product();
    let int = set.state().dtype == DType::I64;
    let flat: Vec<f64> = (0..n * per)
        .map(|_| {
            if int {
                (rng.next() < 0.2) as i64 as f64
            } else {
                rng.next() * 2.0 - 1.0
            }
        })
        .collect();
    let mut shape = vec![n];
    shape.extend_from_slice(&set.state().dims);
    let tensor = if int {
        Tensor::from_vec(
            flat.iter().map(|&x| x as i64).collect::<Vec<_>>(),
            shape,
            &Device::Cpu,
        )
    } else {
        Tensor::from_vec(
            flat.iter().map(|&x| x as f32).collect::<Vec<_>>(),
            shape,
            &Device::Cpu,
        )
    }
    .unwrap();
    let rows = (0..n)
        .map(|r| nest(&flat[r * per..(r + 1) * per], &set.state().dims, int))
        .collect();
    (rows, tensor)
}

fn nest(v: &[f64], dims: &[usize], int: bool) -> Value {
    match dims.split_first() {
        None if int => json!(v[0] as i64),
        None => json!(v[0] as f32),
        Some((&n, rest)) => {
            let step = v.len() / n;
            Value::Array(
                (0..n)
                    .map(|i| nest(&v[i * step..(i + 1) * step], rest, int))
                    .collect(),
            )
        }
    }
}

/// Median time of one engine call (Q-values and head) on `rows` rows.
fn full_batch_compute(set: &PolicySet, states: &Tensor, rows: usize) -> Duration {
    let x = states.narrow(0, 0, rows).unwrap();
    let pursued: Vec<usize> = (0..rows).map(|r| r % set.n_policies()).collect();
    let head = set.settings().head;
    let mut times = Vec::new();
    let start = Instant::now();
    while times.len() < 5 || (start.elapsed() < Duration::from_secs(2) && times.len() < 200) {
        let t = Instant::now();
        let q = set.q_values(&x).unwrap();
        head.compute(&LegibilityInputs::new(&q, &pursued).prior(Prior::Uniform))
            .unwrap();
        times.push(t.elapsed());
    }
    times.sort();
    times[times.len() / 2]
}

struct Outcome {
    requests: usize,
    errors: usize,
    elapsed: Duration,
    latencies: Vec<Duration>,
}

fn drive(url: &str, bodies: Arc<Vec<String>>, clients: usize, secs: f64) -> Outcome {
    let stop = Arc::new(AtomicBool::new(false));
    let threads: Vec<_> = (0..clients)
        .map(|c| {
            let (url, bodies, stop) = (url.to_string(), bodies.clone(), stop.clone());
            std::thread::spawn(move || {
                let agent: ureq::Agent = ureq::Agent::config_builder()
                    .http_status_as_error(false)
                    .timeout_global(Some(Duration::from_secs(30)))
                    .build()
                    .into();
                let mut lat = Vec::new();
                let mut errors = 0;
                let mut i = c * 7;
                while !stop.load(Ordering::Relaxed) {
                    let body = &bodies[i % bodies.len()];
                    i += 1;
                    let t = Instant::now();
                    let ok = agent
                        .post(&url)
                        .header("content-type", "application/json")
                        .send(body.as_str())
                        .ok()
                        .filter(|r| r.status() == 200)
                        .and_then(|mut r| r.body_mut().read_to_string().ok())
                        .is_some();
                    if ok {
                        lat.push(t.elapsed());
                    } else {
                        errors += 1;
                    }
                }
                (lat, errors)
            })
        })
        .collect();
    let start = Instant::now();
    std::thread::sleep(Duration::from_secs_f64(secs));
    stop.store(true, Ordering::Relaxed);
    let mut out = Outcome {
        requests: 0,
        errors: 0,
        elapsed: Duration::ZERO,
        latencies: Vec::new(),
    };
    for t in threads {
        let (lat, errors) = t.join().unwrap();
        out.errors += errors;
        out.latencies.extend(lat);
    }
    out.elapsed = start.elapsed();
    out.requests = out.latencies.len();
    out.latencies.sort();
    out
}

fn pct(v: &[Duration], p: f64) -> Duration {
    if v.is_empty() {
        return Duration::ZERO;
    }
    v[((v.len() as f64 - 1.0) * p).round() as usize]
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn main() {
    let a = args();
    legible::engine::threads::init();
    legible::engine::alloc::keep_freed_memory();
    let set = PolicySet::load(&a.set, &Device::Cpu).expect("loading the set");
    let mut rng = Lcg(42);
    let (rows, tensor) = random_states(&set, 256, &mut rng);
    let policies = set.policies().to_vec();
    let bodies: Vec<String> = rows
        .iter()
        .enumerate()
        .map(|(i, s)| json!({"state": s, "policy": policies[i % policies.len()]}).to_string())
        .collect();
    let bodies = Arc::new(bodies);
    println!(
        "set {} ({} policies, {} actions, {}), {} clients, {} s per run, max_queue_delay {} us",
        a.set.display(),
        set.n_policies(),
        set.n_actions(),
        set.form().describe(),
        a.clients,
        a.secs,
        a.delay_us
    );
    let mut results = Vec::new();
    for &mb in &a.max_batch {
        let compute = full_batch_compute(&set, &tensor, mb.min(256));
        let config = ServerConfig {
            policies: Some(a.set.clone()),
            addr: "127.0.0.1:0".parse().unwrap(),
            max_batch: mb,
            max_queue_delay_us: a.delay_us,
            max_queue: 4096,
            ..ServerConfig::default()
        };
        let (tx, rx) = std::sync::mpsc::channel();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let server = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()
                .unwrap();
            rt.block_on(async move {
                let set = PolicySet::load(config.policies.as_deref().unwrap(), &Device::Cpu).unwrap();
                let s = Server::bind(config, set).await.unwrap();
                tx.send((s.local_addr(), s.metrics())).unwrap();
                s.run(async move {
                    let _ = stop_rx.await;
                })
                .await
                .unwrap();
            })
        });
        let (addr, metrics) = rx.recv().unwrap();
        let url = format!("http://{addr}/v1/act");
        drive(&url, bodies.clone(), a.clients, 1.0); // warm-up
        let (b0, n0) = metrics.batches();
        let o = drive(&url, bodies.clone(), a.clients, a.secs);
        let (b1, n1) = metrics.batches();
        let _ = stop_tx.send(());
        server.join().unwrap();
        let rps = o.requests as f64 / o.elapsed.as_secs_f64();
        let mean_batch = (b1 - b0) as f64 / (n1 - n0).max(1) as f64;
        let bound = Duration::from_micros(a.delay_us) + 2 * compute;
        let (p50, p99) = (pct(&o.latencies, 0.5), pct(&o.latencies, 0.99));
        println!(
            "max_batch {mb:>4}: {rps:>9.0} req/s  p50 {:>8.2} ms  p99 {:>8.2} ms  mean batch {mean_batch:>6.1}  \
             errors {}  full-batch compute {:.2} ms  p99 bound {:.2} ms ({})",
            ms(p50),
            ms(p99),
            o.errors,
            ms(compute),
            ms(bound),
            if p99 < bound { "met" } else { "NOT met" }
        );
        results.push((mb, rps));
    }
    if let (Some(&(1, base)), Some(&(mb, best))) = (results.first(), results.last()) {
        println!("throughput max_batch {mb} / max_batch 1: {:.1}x", best / base);
    }
}
