//! Triton's per-model statistics (`GET /v2/models/{name}/stats`): counts
//! and cumulative nanoseconds, as Triton's statistics extension reports
//! them, kept beside the Prometheus metrics because they answer a
//! different client (tritonclient's `get_inference_statistics`, perf
//! tools).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde_json::{json, Value};

/// A count and the total time of what it counts.
#[derive(Debug, Default)]
pub struct TimeCount {
    count: AtomicU64,
    ns: AtomicU64,
}

impl TimeCount {
    /// Counts one, lasting `d`.
    pub fn add(&self, d: Duration) {
        self.add_n(1, d);
    }

    /// Counts `n`, each lasting `d`.
    pub fn add_n(&self, n: u64, d: Duration) {
        self.count.fetch_add(n, Ordering::Relaxed);
        let ns = d.as_nanos().min(u64::MAX as u128) as u64;
        self.ns.fetch_add(ns.saturating_mul(n), Ordering::Relaxed);
    }

    /// `{"count": .., "ns": ..}`.
    pub fn to_json(&self) -> Value {
        json!({"count": self.count.load(Ordering::Relaxed), "ns": self.ns.load(Ordering::Relaxed)})
    }
}

/// One model's statistics. Requests count once each (`success`, `fail`,
/// `queue`, `compute_infer`: a request in a batch is charged the batch's
/// compute time, as Triton does); `inference_count` counts state rows and
/// `execution_count` engine calls.
#[derive(Debug, Default)]
pub struct ModelStats {
    /// Requests answered, from being handed to the engine path to the answer.
    pub success: TimeCount,
    /// Requests that failed after parsing (queue full, timeout, engine error).
    pub fail: TimeCount,
    /// Time each request waited in the queue.
    pub queue: TimeCount,
    /// Engine time of each request's batch.
    pub compute_infer: TimeCount,
    inference_count: AtomicU64,
    execution_count: AtomicU64,
    /// Milliseconds since the Unix epoch of the last engine call.
    last_inference_ms: AtomicU64,
    /// Engine calls and their time, by rows in the batch.
    batches: Mutex<BTreeMap<usize, (u64, u64)>>,
}

impl ModelStats {
    /// One engine call of `rows` rows for `requests` requests, lasting `d`.
    pub fn record_batch(&self, rows: usize, requests: usize, d: Duration) {
        self.inference_count.fetch_add(rows as u64, Ordering::Relaxed);
        self.execution_count.fetch_add(1, Ordering::Relaxed);
        self.compute_infer.add_n(requests as u64, d);
        let now = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|t| t.as_millis() as u64)
            .unwrap_or(0);
        self.last_inference_ms.store(now, Ordering::Relaxed);
        let mut b = self.batches.lock().unwrap_or_else(|p| p.into_inner());
        let e = b.entry(rows).or_default();
        e.0 += 1;
        e.1 += d.as_nanos().min(u64::MAX as u128) as u64;
    }

    /// `(rows, engine calls)` so far: `rows / calls` is the mean batch.
    pub fn batches(&self) -> (u64, u64) {
        (
            self.inference_count.load(Ordering::Relaxed),
            self.execution_count.load(Ordering::Relaxed),
        )
    }

    /// The model's entry of Triton's `model_stats` array.
    pub fn to_json(&self, name: &str, version: &str) -> Value {
        let zero = json!({"count": 0, "ns": 0});
        let batches: Vec<Value> = self
            .batches
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .map(|(&rows, &(count, ns))| {
                json!({
                    "batch_size": rows,
                    "compute_input": {"count": count, "ns": 0},
                    "compute_infer": {"count": count, "ns": ns},
                    "compute_output": {"count": count, "ns": 0},
                })
            })
            .collect();
        json!({
            "name": name,
            "version": version,
            "last_inference": self.last_inference_ms.load(Ordering::Relaxed),
            "inference_count": self.inference_count.load(Ordering::Relaxed),
            "execution_count": self.execution_count.load(Ordering::Relaxed),
            "inference_stats": {
                "success": self.success.to_json(),
                "fail": self.fail.to_json(),
                "queue": self.queue.to_json(),
                "compute_input": zero,
                "compute_infer": self.compute_infer.to_json(),
                "compute_output": zero,
                "cache_hit": zero,
                "cache_miss": zero,
            },
            "batch_stats": batches,
        })
    }
}
