//! The server's metrics through `prometheus-client` (typed families,
//! labels, the OpenMetrics text exposition at `GET /metrics`).
//!
//! [`ServerMetrics`] owns the registry: the per-route families (labelled
//! `route`, `code` and `protocol`) and the per-model histogram families
//! (labelled `model` and `version`). Each model gets a [`Metrics`]: its
//! handles into those histograms, plus plain atomics for the gauges and
//! counters, because the queue admits requests by a compare-and-swap on its
//! depth and the episode store sets its size; a collector reads those
//! atomics at scrape time, so recording stays a few atomic adds.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeLabelSet, EncodeMetric};
use prometheus_client::metrics::counter::{ConstCounter, Counter};
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::metrics::MetricType;
use prometheus_client::registry::Registry;

/// What `GET /metrics` answers with (the OpenMetrics text format, which
/// Prometheus scrapes natively).
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// Latency buckets, seconds: 50 us to 10 s.
const LATENCY_BUCKETS: &[f64] = &[
    0.00005, 0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0,
    10.0,
];

/// Batch-size buckets, rows.
const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0, 1024.0];

fn latency_histogram() -> Histogram {
    Histogram::new(LATENCY_BUCKETS.iter().copied())
}

fn batch_histogram() -> Histogram {
    Histogram::new(BATCH_BUCKETS.iter().copied())
}

/// A histogram family whose members get `buckets`' bounds.
fn hist<L: Clone + std::hash::Hash + Eq>(buckets: fn() -> Histogram) -> Histograms<L> {
    Family::new_with_constructor(buckets)
}

/// A family of histograms built with fixed buckets.
type Histograms<L> = Family<L, Histogram, fn() -> Histogram>;

/// The labels of every per-model series.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct ModelLabels {
    model: String,
    version: String,
}

/// `legible_requests_total`'s labels.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RequestLabels {
    route: String,
    code: String,
    protocol: String,
}

/// `legible_request_duration_seconds`'s labels.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RouteLabels {
    route: String,
    protocol: String,
}

/// One model's metrics. The histograms are handles into the server's
/// families; the rest are atomics that [`ServerMetrics`] exports at scrape
/// time (see the module's note).
#[derive(Debug)]
pub struct Metrics {
    /// Enqueue to hand-over to the engine, seconds.
    pub queue_wait: Histogram,
    /// Rows per engine call.
    pub batch_size: Histogram,
    /// Requests per engine call.
    pub batch_requests: Histogram,
    /// One engine call (Q-values and head), seconds.
    pub compute: Histogram,
    /// Requests waiting for the engine.
    pub(crate) queue_depth: AtomicUsize,
    /// Requests accepted and not yet answered (queued or running).
    pub(crate) in_flight: AtomicUsize,
    /// Requests that timed out before the engine reached them.
    pub(crate) dropped_timed_out: AtomicU64,
    /// The `episode` ids' store.
    pub(crate) episodes: Arc<StoreCounters>,
    /// The Triton sequences' store.
    pub(crate) sequences: Arc<StoreCounters>,
    /// Triton's per-model statistics (`/v2/models/{name}/stats`).
    pub(crate) stats: crate::stats::ModelStats,
}

impl Default for Metrics {
    /// Metrics of their own, in no registry (unit tests).
    fn default() -> Self {
        Self::with(
            latency_histogram(),
            batch_histogram(),
            batch_histogram(),
            latency_histogram(),
        )
    }
}

impl Metrics {
    fn with(
        queue_wait: Histogram,
        batch_size: Histogram,
        batch_requests: Histogram,
        compute: Histogram,
    ) -> Self {
        Metrics {
            queue_wait,
            batch_size,
            batch_requests,
            compute,
            queue_depth: AtomicUsize::new(0),
            in_flight: AtomicUsize::new(0),
            dropped_timed_out: AtomicU64::new(0),
            episodes: Arc::default(),
            sequences: Arc::default(),
            stats: crate::stats::ModelStats::default(),
        }
    }
}

/// One episode store's size and what it forgot (`episodes::EpisodeStore`).
#[derive(Debug, Default)]
pub struct StoreCounters {
    /// Entries held.
    pub(crate) size: AtomicUsize,
    /// Forgotten after the TTL (idle).
    pub(crate) expired: AtomicU64,
    /// Evicted to make room (least recently used first).
    pub(crate) evicted: AtomicU64,
    /// Ended by the client (a sequence's END).
    pub(crate) ended: AtomicU64,
}

/// The registry behind `GET /metrics`, and every family in it.
/// [`Server::metrics`](crate::Server::metrics) hands out the live one.
#[derive(Debug)]
pub struct ServerMetrics {
    registry: Registry,
    requests: Family<RequestLabels, Counter>,
    latency: Histograms<RouteLabels>,
    queue_wait: Histograms<ModelLabels>,
    batch_size: Histograms<ModelLabels>,
    batch_requests: Histograms<ModelLabels>,
    compute: Histograms<ModelLabels>,
    models: Arc<Models>,
}

impl Default for ServerMetrics {
    fn default() -> Self {
        let mut registry = Registry::default();
        let requests = Family::<RequestLabels, Counter>::default();
        registry.register(
            "legible_requests",
            "Requests answered, by route (gRPC: the method), status code (gRPC: the HTTP status of the same meaning) and protocol",
            requests.clone(),
        );

        let latency: Histograms<RouteLabels> = hist(latency_histogram);
        registry.register(
            "legible_request_duration_seconds",
            "End-to-end latency of inference requests (parse, queue, engine, reply), by route and protocol",
            latency.clone(),
        );
        let (queue_wait, compute) = (hist(latency_histogram), hist(latency_histogram));
        let (batch_size, batch_requests) = (hist(batch_histogram), hist(batch_histogram));
        for (name, help, f) in [
            (
                "legible_queue_wait_seconds",
                "Time a request waited in the queue before the engine took it",
                &queue_wait,
            ),
            ("legible_batch_size", "State rows per engine call", &batch_size),
            (
                "legible_batch_requests",
                "Requests coalesced into one engine call",
                &batch_requests,
            ),
            (
                "legible_compute_seconds",
                "Duration of one engine call (Q-values and legibility head)",
                &compute,
            ),
        ] {
            registry.register(name, help, f.clone());
        }
        let models = Arc::new(Models::default());
        registry.register_collector(Box::new(models.clone()));
        ServerMetrics {
            registry,
            requests,
            latency,
            queue_wait,
            batch_size,
            batch_requests,
            compute,
            models,
        }
    }
}

impl ServerMetrics {
    /// A new model's metrics, its series labelled `model` and `version`.
    pub(crate) fn model(&self, name: &str, version: &str) -> Arc<Metrics> {
        let labels = ModelLabels {
            model: name.to_string(),
            version: version.to_string(),
        };
        let m = Arc::new(Metrics::with(
            self.queue_wait.get_or_create_owned(&labels),
            self.batch_size.get_or_create_owned(&labels),
            self.batch_requests.get_or_create_owned(&labels),
            self.compute.get_or_create_owned(&labels),
        ));
        self.models.lock().push((labels, m.clone()));
        m
    }

    /// State rows computed and engine calls made so far, every model
    /// together (`rows / calls` is the mean batch size; the load bench).
    pub fn batches(&self) -> (u64, u64) {
        self.models
            .lock()
            .iter()
            .map(|(_, m)| m.stats.batches())
            .fold((0, 0), |(r, c), (r2, c2)| (r + r2, c + c2))
    }

    /// Counts one answer (`protocol`: `http` or `grpc`).
    pub(crate) fn record_request(&self, protocol: &str, route: &str, status: u16) {
        let labels = RequestLabels {
            route: route.to_string(),
            code: status.to_string(),
            protocol: protocol.to_string(),
        };
        self.requests.get_or_create(&labels).inc();
    }

    /// Observes the latency of one inference request.
    pub(crate) fn record_latency(&self, protocol: &str, route: &str, d: Duration) {
        let labels = RouteLabels {
            route: route.to_string(),
            protocol: protocol.to_string(),
        };
        self.latency.get_or_create(&labels).observe(d.as_secs_f64());
    }

    /// The OpenMetrics text exposition: exactly what `GET /metrics`
    /// answers (`application/openmetrics-text`), ending in `# EOF`.
    pub fn render(&self) -> String {
        let mut out = String::with_capacity(8192);
        // Writing to a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut out, &self.registry);
        out
    }
}

/// Every model's atomics, exported at scrape time.
#[derive(Debug, Default)]
struct Models(Mutex<Vec<(ModelLabels, Arc<Metrics>)>>);

impl Models {
    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<(ModelLabels, Arc<Metrics>)>> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }
}

type Read = fn(&Metrics) -> u64;

/// The gauges and counters read from each model's atomics.
const SCALARS: &[(&str, &str, MetricType, Read)] = &[
    (
        "legible_queue_depth",
        "Requests waiting for the engine.",
        MetricType::Gauge,
        |m| m.queue_depth.load(Ordering::Relaxed) as u64,
    ),
    (
        "legible_requests_in_flight",
        "Requests accepted and not yet answered.",
        MetricType::Gauge,
        |m| m.in_flight.load(Ordering::Relaxed) as u64,
    ),
    (
        "legible_episodes",
        "Episodes whose observer belief the server holds.",
        MetricType::Gauge,
        |m| m.episodes.size.load(Ordering::Relaxed) as u64,
    ),
    (
        "legible_sequences",
        "Triton sequences (sequence_id) whose observer belief the server holds.",
        MetricType::Gauge,
        |m| m.sequences.size.load(Ordering::Relaxed) as u64,
    ),
    (
        "legible_timed_out_in_queue",
        "Requests that timed out before the engine reached them (skipped, not computed).",
        MetricType::Counter,
        |m| m.dropped_timed_out.load(Ordering::Relaxed),
    ),
];

/// A `*_removed_total` family: name, help, the store it counts, reasons.
type RemovedFamily = (
    &'static str,
    &'static str,
    fn(&Metrics) -> &StoreCounters,
    &'static [&'static str],
);

/// `legible_episodes_removed_total`'s labels.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RemovedLabels {
    model: String,
    version: String,
    reason: String,
}

impl Collector for Models {
    fn encode(&self, mut encoder: DescriptorEncoder) -> Result<(), std::fmt::Error> {
        let models = self.lock();
        for &(name, help, kind, read) in SCALARS {
            let mut family = encoder.encode_descriptor(name, help, None, kind)?;
            for (labels, m) in models.iter() {
                let e = family.encode_family(labels)?;
                match kind {
                    MetricType::Counter => ConstCounter::new(read(m)).encode(e)?,
                    _ => ConstGauge::new(read(m) as i64).encode(e)?,
                }
            }
        }
        let stores: [RemovedFamily; 2] = [
            (
                "legible_episodes_removed",
                "Episodes forgotten, by reason.",
                |m| &m.episodes,
                &["ttl", "capacity"],
            ),
            (
                "legible_sequences_removed",
                "Triton sequences forgotten, by reason (end: the client's sequence_end).",
                |m| &m.sequences,
                &["ttl", "capacity", "end"],
            ),
        ];
        for (name, help, store, reasons) in stores {
            let mut family = encoder.encode_descriptor(name, help, None, MetricType::Counter)?;
            for (labels, m) in models.iter() {
                let c = store(m);
                for &reason in reasons {
                    let n = match reason {
                        "ttl" => &c.expired,
                        "capacity" => &c.evicted,
                        _ => &c.ended,
                    };
                    let l = RemovedLabels {
                        model: labels.model.clone(),
                        version: labels.version.clone(),
                        reason: reason.to_string(),
                    };
                    ConstCounter::new(n.load(Ordering::Relaxed)).encode(family.encode_family(&l)?)?;
                }
            }
        }
        Ok(())
    }
}
