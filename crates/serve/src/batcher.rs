//! The batcher: the bounded queue and the rule that coalesces requests
//! into engine calls. Latency first (continuous batching, as TEI and vLLM
//! do), with Triton's `max_queue_delay` as an opt-in bound.
//!
//! The engine thread owns the queue's receiving end ([`Batcher`]). A
//! request that arrives while the engine is idle wakes it and runs at once,
//! with no timer. Requests that arrive while the engine is busy pile up in
//! the queue; as soon as it is free it takes all of them (up to
//! `max_batch` rows) as one batch, so batches grow with the load and
//! nobody waits for a batch to fill. A request that would push a batch
//! past `max_batch` rows starts the next one. With `max_queue_delay` > 0
//! the engine, once free, also waits for more requests until the batch has
//! `max_batch` rows or its oldest request has waited that long (Triton's
//! dynamic batcher), for deployments that trade latency for fuller batches.
//!
//! The queue is bounded by a counter, not by the channel: [`Queue::submit`]
//! refuses at once when `max_queue` requests are waiting (the route answers
//! 503 with Retry-After), so nothing ever blocks on a full queue.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use std::sync::mpsc;

use tokio::sync::oneshot;

use super::metrics::Metrics;
use legible_head::Belief;

/// The state rows of one request, flat, in the set's dtype.
#[derive(Debug, Clone, PartialEq)]
pub enum StateData {
    F32(Vec<f32>),
    I64(Vec<i64>),
}

/// One request for the engine: `rows` states, the pursued policy and the
/// observer's prior for each, and one `alpha` for them all.
#[derive(Debug)]
pub struct Job {
    pub rows: usize,
    pub states: StateData,
    pub pursued: Vec<usize>,
    pub priors: Vec<Belief>,
    pub alpha: f64,
    /// Whether the answer carries every action's posterior
    /// ([`JobOutput::posteriors`]): a state-only request's.
    pub posteriors: bool,
    pub enqueued: Instant,
    pub reply: oneshot::Sender<JobResult>,
}

/// What the engine computed for one job, row-major per row.
#[derive(Debug, Clone, PartialEq)]
pub struct JobOutput {
    /// Q-values of every policy, `[rows, C, A]`.
    pub q: Vec<f32>,
    /// The legible action per row.
    pub action: Vec<u32>,
    pub greedy: Vec<u32>,
    /// `P^H(pi | s, a)` for the legible action, `[rows, C]`.
    pub posterior: Vec<f32>,
    /// `P^H(pi_R | s, a)` for the legible action, per row.
    pub legibility: Vec<f32>,
    /// `P^H(pi | s, a)` for every action, `[rows, C, A]`, when the job
    /// asked for it (else empty).
    pub posteriors: Vec<f32>,
}

/// An engine failure for one job; `user` when the input caused it (a
/// state for which the network gives non-finite Q-values).
#[derive(Debug, Clone)]
pub struct EngineError {
    pub user: bool,
    pub message: String,
}

pub type JobResult = Result<JobOutput, EngineError>;

/// A batch for the engine.
#[derive(Debug)]
pub struct Batch {
    pub jobs: Vec<Job>,
    pub rows: usize,
}

/// The requests' side of the queue (cloned into every route).
#[derive(Debug, Clone)]
pub struct Queue {
    tx: mpsc::Sender<Job>,
    capacity: usize,
    metrics: Arc<Metrics>,
}

/// The queue is full, or the engine has stopped.
#[derive(Debug, PartialEq, Eq)]
pub enum SubmitError {
    Full,
    Closed,
}

impl Queue {
    /// Enqueues `job`, or refuses at once; never blocks.
    pub fn submit(&self, job: Job) -> Result<(), SubmitError> {
        let depth = &self.metrics.queue_depth;
        let admitted = depth.fetch_update(Ordering::AcqRel, Ordering::Acquire, |d| {
            (d < self.capacity).then_some(d + 1)
        });
        if admitted.is_err() {
            return Err(SubmitError::Full);
        }
        self.tx.send(job).map_err(|_| {
            depth.fetch_sub(1, Ordering::AcqRel);
            SubmitError::Closed
        })
    }
}

/// Batching parameters.
#[derive(Debug, Clone, Copy)]
pub struct BatchPolicy {
    pub max_batch: usize,
    pub max_queue_delay: Duration,
    pub max_queue: usize,
}

/// The queue's receiving end and the batch-forming rule; owned by the
/// engine thread, which asks for the next batch whenever it is free.
#[derive(Debug)]
pub struct Batcher {
    rx: mpsc::Receiver<Job>,
    policy: BatchPolicy,
    /// A job that did not fit in the last batch: it starts the next one.
    carry: Option<Job>,
    metrics: Arc<Metrics>,
}

/// Makes the queue: its sending side for the routes, its receiving side
/// for the engine thread.
pub fn queue(policy: BatchPolicy, metrics: Arc<Metrics>) -> (Queue, Batcher) {
    let (tx, rx) = mpsc::channel();
    let queue = Queue {
        tx,
        capacity: policy.max_queue,
        metrics: metrics.clone(),
    };
    let batcher = Batcher {
        rx,
        policy,
        carry: None,
        metrics,
    };
    (queue, batcher)
}

impl Batcher {
    /// Blocks until a batch is due and returns it; `None` once every
    /// [`Queue`] is dropped and the queue is drained.
    pub fn next_batch(&mut self) -> Option<Batch> {
        let max_rows = self.policy.max_batch.max(1);
        let first = match self.carry.take() {
            Some(j) => j,
            None => loop {
                let j = self.rx.recv().ok()?;
                if let Some(j) = self.live(j) {
                    break j;
                }
            },
        };
        let deadline = first.enqueued + self.policy.max_queue_delay;
        let mut rows = first.rows;
        let mut jobs = vec![first];
        while rows < max_rows {
            let next = match self.rx.try_recv() {
                Ok(j) => Some(j),
                Err(mpsc::TryRecvError::Disconnected) => None,
                Err(mpsc::TryRecvError::Empty) => {
                    let left = deadline.saturating_duration_since(Instant::now());
                    if left.is_zero() {
                        None
                    } else {
                        self.rx.recv_timeout(left).ok()
                    }
                }
            };
            let Some(job) = next else { break };
            let Some(job) = self.live(job) else { continue };
            if rows + job.rows > max_rows {
                self.carry = Some(job);
                break;
            }
            rows += job.rows;
            jobs.push(job);
        }
        let now = Instant::now();
        self.metrics.queue_depth.fetch_sub(jobs.len(), Ordering::AcqRel);
        for j in &jobs {
            let waited = now.duration_since(j.enqueued);
            self.metrics.queue_wait.observe(waited.as_secs_f64());
            self.metrics.stats.queue.add(waited);
        }
        Some(Batch { jobs, rows })
    }

    /// The job, unless its request has already given up (timed out, or the
    /// client went away): then it leaves the queue without running.
    fn live(&self, job: Job) -> Option<Job> {
        if job.reply.is_closed() {
            self.metrics.queue_depth.fetch_sub(1, Ordering::AcqRel);
            self.metrics.dropped_timed_out.fetch_add(1, Ordering::Relaxed);
            None
        } else {
            Some(job)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(rows: usize) -> (Job, oneshot::Receiver<JobResult>) {
        let (tx, rx) = oneshot::channel();
        let j = Job {
            rows,
            states: StateData::F32(vec![0.0; rows]),
            pursued: vec![0; rows],
            priors: vec![Belief::uniform(1); rows],
            alpha: 1.0,
            posteriors: false,
            enqueued: Instant::now(),
            reply: tx,
        };
        (j, rx)
    }

    fn setup(max_batch: usize, max_queue: usize, delay_us: u64) -> (Queue, Batcher, Arc<Metrics>) {
        let m = Arc::new(Metrics::default());
        let policy = BatchPolicy {
            max_batch,
            max_queue_delay: Duration::from_micros(delay_us),
            max_queue,
        };
        let (q, b) = queue(policy, m.clone());
        (q, b, m)
    }

    #[test]
    fn batches_fill_to_max_rows_and_an_overflowing_request_starts_the_next() {
        let (q, mut b, m) = setup(4, 100, 0);
        let mut keep = Vec::new();
        for rows in [1, 2, 3, 1] {
            let (j, rx) = job(rows);
            q.submit(j).unwrap();
            keep.push(rx);
        }
        let first = b.next_batch().unwrap();
        assert_eq!(
            (first.rows, first.jobs.len()),
            (3, 2),
            "1 + 2; the 3 would overflow 4"
        );
        let second = b.next_batch().unwrap();
        assert_eq!(
            (second.rows, second.jobs.len()),
            (4, 2),
            "the carried 3, then the 1"
        );
        assert_eq!(m.queue_depth.load(Ordering::Relaxed), 0);
        drop(q);
        assert!(
            b.next_batch().is_none(),
            "no senders, empty queue: the batcher ends"
        );
    }

    #[test]
    fn the_queue_refuses_past_its_bound_and_skips_abandoned_requests() {
        let (q, mut b, m) = setup(8, 2, 0);
        let (j1, rx1) = job(1);
        let (j2, _rx2) = job(1);
        let (j3, _rx3) = job(1);
        q.submit(j1).unwrap();
        q.submit(j2).unwrap();
        assert_eq!(q.submit(j3).unwrap_err(), SubmitError::Full);
        drop(rx1); // the first request gave up (timed out)
        let batch = b.next_batch().unwrap();
        assert_eq!(batch.jobs.len(), 1);
        assert_eq!(m.dropped_timed_out.load(Ordering::Relaxed), 1);
        assert_eq!(m.queue_depth.load(Ordering::Relaxed), 0);
    }

    #[test]
    fn latency_first_a_lone_request_goes_at_once_and_a_backlog_goes_together() {
        let (q, mut b, _) = setup(8, 10, 0);
        let (j, _rx) = job(1);
        q.submit(j).unwrap();
        let t = Instant::now();
        assert_eq!(b.next_batch().unwrap().jobs.len(), 1);
        assert!(t.elapsed() < Duration::from_secs(1), "a lone request waited");
        // What queued while the engine was busy runs as one batch.
        let mut keep = Vec::new();
        for _ in 0..5 {
            let (j, rx) = job(1);
            q.submit(j).unwrap();
            keep.push(rx);
        }
        let batch = b.next_batch().unwrap();
        assert_eq!((batch.jobs.len(), batch.rows), (5, 5));
    }

    #[test]
    fn a_lone_request_waits_for_the_opt_in_delay_then_goes() {
        let (q, mut b, _) = setup(8, 10, 20_000);
        let (j, _rx) = job(1);
        let t = Instant::now();
        q.submit(j).unwrap();
        let batch = b.next_batch().unwrap();
        assert_eq!(batch.rows, 1);
        assert!(
            t.elapsed() >= Duration::from_millis(20),
            "left before max_queue_delay"
        );
    }
}
