//! The engine thread: owns the [`PolicySet`] and the queue's receiving end,
//! takes the next batch from the [`Batcher`] whenever it is free, computes the Q-values of every row in one call, then the
//! legibility head once per distinct `alpha` in the batch, and answers each
//! request on its own channel. It runs on its own OS thread, so engine
//! calls never block the async runtime.
//!
//! A batch that fails is retried request by request, so one request whose
//! state makes the network give non-finite Q-values fails alone; a panic in
//! the engine fails its batch with a 500 and the thread keeps serving.
//!
//! No handoff for a lone client: [`Inline`] runs a one-row request on the
//! request's own task when the engine is idle (nothing queued, the engine
//! lock free, the gate open), which saves the trip to the engine thread and
//! back; a request that arrives while the engine is busy is queued and
//! gathered into the next batch as before. The engine thread and the inline
//! path take the same engine lock around each computation, so one
//! computation runs at a time either way.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Instant;

use super::batcher::{Batcher, EngineError, Job, JobOutput, JobResult, StateData};
use super::metrics::Metrics;
use candle_core::{Device, Tensor};
use legible_core::engine::host;
use legible_core::{ErrorKind, HasKind};
use legible_head::{LegibilityHead, LegibilityInputs, Prior};
use legible_policy::PolicySet;
use legible_policy::{Error, Result};

/// Lets tests and benches hold the engine, as if one call took a long time,
/// to fill the queue or to have requests in flight at shutdown
/// deterministically. Open unless [`EngineGate::close`] was called.
#[derive(Debug, Default)]
pub struct EngineGate {
    closed: Mutex<bool>,
    cv: Condvar,
}

impl EngineGate {
    /// Whether the engine is held (the inline path then queues instead).
    pub fn is_closed(&self) -> bool {
        *self.closed.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Holds the engine: the next batch waits until [`EngineGate::open`]
    /// (the batch already running finishes). Requests keep queueing, up to
    /// `max_queue`, and time out as usual.
    pub fn close(&self) {
        *self.closed.lock().unwrap_or_else(|p| p.into_inner()) = true;
    }

    /// Lets the engine take batches again, waking it if it waits.
    pub fn open(&self) {
        *self.closed.lock().unwrap_or_else(|p| p.into_inner()) = false;
        self.cv.notify_all();
    }

    fn wait(&self) {
        let mut closed = self.closed.lock().unwrap_or_else(|p| p.into_inner());
        while *closed {
            closed = self.cv.wait(closed).unwrap_or_else(|p| p.into_inner());
        }
    }
}

/// Starts the engine thread: it takes the next batch whenever it is free
/// and ends when every queue handle is dropped and the queue is drained.
/// The engine's share between its thread and the inline path: the set, the
/// lock one computation holds, the gate and the model's metrics.
#[derive(Clone)]
pub struct Engine {
    set: Arc<PolicySet>,
    lock: Arc<Mutex<()>>,
    gate: Arc<EngineGate>,
    metrics: Arc<Metrics>,
}

impl Engine {
    pub fn new(set: PolicySet, gate: Arc<EngineGate>, metrics: Arc<Metrics>) -> Engine {
        Engine {
            set: Arc::new(set),
            lock: Arc::default(),
            gate,
            metrics,
        }
    }

    /// `jobs` computed as one batch (a panic fails them all with a 500),
    /// counted in the metrics.
    fn run(&self, jobs: &[Job], rows: usize) -> Vec<JobResult> {
        let start = Instant::now();
        let results = match catch_unwind(AssertUnwindSafe(|| compute(&self.set, jobs))) {
            Ok(r) => r,
            Err(_) => jobs
                .iter()
                .map(|_| Err(internal("the engine panicked on this batch")))
                .collect(),
        };
        let took = start.elapsed();
        let m = &self.metrics;
        m.compute.observe(took.as_secs_f64());
        m.stats.record_batch(rows, jobs.len(), took);
        m.batch_size.observe(rows as f64);
        m.batch_requests.observe(jobs.len() as f64);
        results
    }
}

/// The inline path ([`Engine`] seen from a request).
#[derive(Clone)]
pub struct Inline {
    engine: Engine,
    /// Off with an opt-in `max_queue_delay` (a lone request then waits
    /// for company, as Triton's dynamic batcher makes it).
    enabled: bool,
}

/// The most rows a request may have to run inline: one state, the lone
/// client's step (a larger request would hold a runtime thread longer).
pub const INLINE_MAX_ROWS: usize = 1;

impl Inline {
    pub fn new(engine: Engine, enabled: bool) -> Inline {
        Inline { engine, enabled }
    }

    /// Runs `job` here and now if the engine is idle; `None`: it goes to
    /// the queue.
    pub fn try_run(&self, job: &Job) -> Option<JobResult> {
        let e = &self.engine;
        let queued = e.metrics.queue_depth.load(std::sync::atomic::Ordering::Acquire);
        if !self.enabled || job.rows > INLINE_MAX_ROWS || queued != 0 || e.gate.is_closed() {
            return None;
        }
        let _held = e.lock.try_lock().ok()?;
        e.metrics.queue_wait.observe(0.0);
        e.metrics.stats.queue.add(std::time::Duration::ZERO);
        e.run(std::slice::from_ref(job), job.rows).pop()
    }
}

pub fn spawn(engine: Engine, mut batcher: Batcher) -> Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("legible-engine".to_string())
        .spawn(move || {
            while let Some(batch) = batcher.next_batch() {
                engine.gate.wait();
                let results = {
                    let _held = engine.lock.lock().unwrap_or_else(|p| p.into_inner());
                    engine.run(&batch.jobs, batch.rows)
                };
                for (job, result) in batch.jobs.into_iter().zip(results) {
                    let _ = job.reply.send(result);
                }
            }
        })
        .map_err(|e| Error::argument("server", format!("cannot start the engine thread: {e}")))
}

fn internal(message: &str) -> EngineError {
    EngineError {
        user: false,
        message: message.to_string(),
    }
}

fn engine_error(e: Error) -> EngineError {
    EngineError {
        user: e.kind() == ErrorKind::Request,
        message: format!("{e:#}"),
    }
}

/// One result per job: the whole batch at once, or job by job if that fails.
pub fn compute(set: &PolicySet, jobs: &[Job]) -> Vec<JobResult> {
    match compute_batch(set, jobs) {
        Ok(outs) => outs.into_iter().map(Ok).collect(),
        Err(e) if jobs.len() == 1 => vec![Err(engine_error(e))],
        Err(_) => jobs
            .iter()
            .map(|j| {
                compute_batch(set, std::slice::from_ref(j))
                    .map_err(engine_error)
                    .map(|mut v| v.remove(0))
            })
            .collect(),
    }
}

fn compute_batch(set: &PolicySet, jobs: &[Job]) -> Result<Vec<JobOutput>> {
    let n: usize = jobs.iter().map(|j| j.rows).sum();
    let mut shape = vec![n];
    shape.extend_from_slice(&set.state().dims);
    let states = match &jobs[0].states {
        StateData::F32(_) => {
            let mut v = Vec::with_capacity(n * row_len(set));
            for j in jobs {
                match &j.states {
                    StateData::F32(x) => v.extend_from_slice(x),
                    StateData::I64(_) => return Err(Error::input("state", "mixed dtypes in one batch")),
                }
            }
            Tensor::from_vec(v, shape, &Device::Cpu)
        }
        StateData::I64(_) => {
            let mut v = Vec::with_capacity(n * row_len(set));
            for j in jobs {
                match &j.states {
                    StateData::I64(x) => v.extend_from_slice(x),
                    StateData::F32(_) => return Err(Error::input("state", "mixed dtypes in one batch")),
                }
            }
            Tensor::from_vec(v, shape, &Device::Cpu)
        }
    }
    .map_err(|e| Error::tensor("building the batch of states", e))?;
    let q = set.q_values(&states)?;
    let (c, a) = (set.n_policies(), set.n_actions());
    let q_host = host::to_f32_vec(&q).map_err(|e| Error::tensor("Q-values to the host", e))?;

    let mut action = vec![0u32; n];
    let mut greedy = vec![0u32; n];
    let mut posterior = vec![0f32; n * c];
    let mut legibility = vec![0f32; n];
    // Every action's posterior, kept only when a job asks for it.
    let full = jobs.iter().any(|j| j.posteriors);
    let mut posteriors = if full { vec![0f32; n * c * a] } else { Vec::new() };

    // Rows of each distinct alpha (the set's default or a request's own).
    let mut groups: Vec<(f64, Vec<usize>)> = Vec::new();
    let mut start = 0;
    for j in jobs {
        let rows = start..start + j.rows;
        match groups
            .iter_mut()
            .find(|(al, _)| al.to_bits() == j.alpha.to_bits())
        {
            Some((_, r)) => r.extend(rows),
            None => groups.push((j.alpha, rows.collect())),
        }
        start += j.rows;
    }
    let pursued: Vec<usize> = jobs.iter().flat_map(|j| j.pursued.iter().copied()).collect();
    let priors: Vec<_> = jobs.iter().flat_map(|j| j.priors.iter().cloned()).collect();
    let observer = set.settings().head.observer();
    for (alpha, rows) in &groups {
        let head = LegibilityHead::new(observer, *alpha)?;
        let out = if rows.len() == n {
            head.compute(&LegibilityInputs::new(&q, &pursued).prior(Prior::Beliefs(&priors)))?
        } else {
            let idx: Vec<u32> = rows.iter().map(|&r| r as u32).collect();
            let sub = Tensor::new(idx.as_slice(), q.device())
                .and_then(|i| q.index_select(&i, 0))
                .map_err(|e| Error::tensor("selecting an alpha group's rows", e))?;
            let p: Vec<usize> = rows.iter().map(|&r| pursued[r]).collect();
            let b: Vec<_> = rows.iter().map(|&r| priors[r].clone()).collect();
            head.compute(&LegibilityInputs::new(&sub, &p).prior(Prior::Beliefs(&b)))?
        };
        let post = host::to_f32_vec(&out.posterior).map_err(|e| Error::tensor("posterior to the host", e))?;
        for (k, &r) in rows.iter().enumerate() {
            let act = out.legible_action[k] as usize;
            action[r] = out.legible_action[k];
            greedy[r] = out.greedy_action[k];
            for pi in 0..c {
                posterior[r * c + pi] = post[(k * c + pi) * a + act];
            }
            legibility[r] = posterior[r * c + pursued[r]];
            if full {
                posteriors[r * c * a..(r + 1) * c * a].copy_from_slice(&post[k * c * a..(k + 1) * c * a]);
            }
        }
    }

    let mut outs = Vec::with_capacity(jobs.len());
    let mut r0 = 0;
    for j in jobs {
        let r1 = r0 + j.rows;
        outs.push(JobOutput {
            q: q_host[r0 * c * a..r1 * c * a].to_vec(),
            action: action[r0..r1].to_vec(),
            greedy: greedy[r0..r1].to_vec(),
            posterior: posterior[r0 * c..r1 * c].to_vec(),
            legibility: legibility[r0..r1].to_vec(),
            posteriors: if j.posteriors {
                posteriors[r0 * c * a..r1 * c * a].to_vec()
            } else {
                Vec::new()
            },
        });
        r0 = r1;
    }
    Ok(outs)
}

fn row_len(set: &PolicySet) -> usize {
    set.state().dims.iter().product()
}
