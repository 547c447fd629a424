//! The server's metrics, rendered in the Prometheus text format (0.0.4) at
//! `GET /metrics`. Counters and histograms are atomics: recording costs a
//! few uncontended atomic adds (the per-route request counter takes a
//! short lock).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Duration;

/// Latency buckets, seconds: 50 us to 10 s.
const LATENCY_BUCKETS: &[f64] = &[
    0.00005, 0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0,
    10.0,
];

/// Batch-size buckets, rows.
const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0, 1024.0];

/// A cumulative histogram with fixed bucket bounds (Prometheus
/// semantics: bucket `le` counts observations `<= le`). Lock-free;
/// [`Metrics`] holds the server's, which only the server records into.
#[derive(Debug)]
pub struct Histogram {
    bounds: &'static [f64],
    /// Per-bucket (not cumulative) counts, plus one for `+Inf`.
    counts: Vec<AtomicU64>,
    count: AtomicU64,
    /// The sum of observations, as f64 bits.
    sum: AtomicU64,
}

impl Histogram {
    fn new(bounds: &'static [f64]) -> Self {
        Histogram {
            bounds,
            counts: (0..=bounds.len()).map(|_| AtomicU64::new(0)).collect(),
            count: AtomicU64::new(0),
            sum: AtomicU64::new(0f64.to_bits()),
        }
    }

    /// Records one observation `v` (in the histogram's unit).
    pub(crate) fn observe(&self, v: f64) {
        let i = self
            .bounds
            .iter()
            .position(|&b| v <= b)
            .unwrap_or(self.bounds.len());
        self.counts[i].fetch_add(1, Ordering::Relaxed);
        self.count.fetch_add(1, Ordering::Relaxed);
        let _ = self
            .sum
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |bits| {
                Some((f64::from_bits(bits) + v).to_bits())
            });
    }

    /// Records a duration, in seconds.
    pub(crate) fn observe_duration(&self, d: Duration) {
        self.observe(d.as_secs_f64());
    }

    /// The sum of every observation so far (seconds for the latency
    /// histograms, rows or requests for the batch ones).
    pub fn sum(&self) -> f64 {
        f64::from_bits(self.sum.load(Ordering::Relaxed))
    }

    /// How many observations there have been; `sum() / count()` is the mean.
    pub fn count(&self) -> u64 {
        self.count.load(Ordering::Relaxed)
    }

    fn render(&self, out: &mut String, name: &str, labels: &str) {
        let sep = if labels.is_empty() { "" } else { "," };
        let mut cum = 0;
        for (i, b) in self.bounds.iter().enumerate() {
            cum += self.counts[i].load(Ordering::Relaxed);
            let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {cum}");
        }
        cum += self.counts[self.bounds.len()].load(Ordering::Relaxed);
        let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {cum}");
        let braces = |s: &str| {
            if s.is_empty() {
                String::new()
            } else {
                format!("{{{s}}}")
            }
        };
        let sum = f64::from_bits(self.sum.load(Ordering::Relaxed));
        let _ = writeln!(out, "{name}_sum{} {sum}", braces(labels));
        let _ = writeln!(out, "{name}_count{} {cum}", braces(labels));
    }
}

/// Every metric the server exports: the histograms are readable here, all
/// of it (per-route counters and latencies, gauges) through
/// [`Metrics::render`]. [`Server::metrics`](crate::Server::metrics) hands
/// out the live one.
#[derive(Debug)]
pub struct Metrics {
    /// Requests answered, by route template and status code.
    requests: Mutex<BTreeMap<(String, u16), u64>>,
    /// End-to-end latency of the inference routes, by route.
    latency: Mutex<BTreeMap<String, std::sync::Arc<Histogram>>>,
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
    /// Episodes in the store.
    pub(crate) episodes: AtomicUsize,
    /// Episodes forgotten after the TTL.
    pub(crate) episodes_expired: AtomicU64,
    /// Episodes evicted to make room (least recently used first).
    pub(crate) episodes_evicted: AtomicU64,
    /// Triton's per-model statistics (`/v2/models/{name}/stats`).
    pub(crate) stats: crate::stats::ModelStats,
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics {
            requests: Mutex::default(),
            latency: Mutex::default(),
            queue_wait: Histogram::new(LATENCY_BUCKETS),
            batch_size: Histogram::new(BATCH_BUCKETS),
            batch_requests: Histogram::new(BATCH_BUCKETS),
            compute: Histogram::new(LATENCY_BUCKETS),
            queue_depth: AtomicUsize::new(0),
            in_flight: AtomicUsize::new(0),
            dropped_timed_out: AtomicU64::new(0),
            episodes: AtomicUsize::new(0),
            episodes_expired: AtomicU64::new(0),
            episodes_evicted: AtomicU64::new(0),
            stats: crate::stats::ModelStats::default(),
        }
    }
}

impl Metrics {
    /// Counts one answered request.
    pub(crate) fn record_request(&self, route: &str, status: u16) {
        let mut m = self.requests.lock().unwrap_or_else(|p| p.into_inner());
        *m.entry((route.to_string(), status)).or_insert(0) += 1;
    }

    /// Observes the latency of one inference request.
    pub(crate) fn record_latency(&self, route: &str, d: Duration) {
        let h = {
            let mut m = self.latency.lock().unwrap_or_else(|p| p.into_inner());
            m.entry(route.to_string())
                .or_insert_with(|| std::sync::Arc::new(Histogram::new(LATENCY_BUCKETS)))
                .clone()
        };
        h.observe_duration(d);
    }

    /// The Prometheus text exposition (format 0.0.4) of this one set of
    /// metrics, every per-model series without a `model` label.
    pub fn render(&self) -> String {
        render_all(self, &[("", "", self)])
    }
}

/// The Prometheus text exposition (format 0.0.4): exactly what
/// `GET /metrics` answers. `routes` holds the per-route counters and
/// latencies; each of `models` is `(name, version, metrics)`, its series
/// labelled `model` and `version` (unlabelled when the name is empty).
/// Every family has one `# HELP` and `# TYPE`, as the format requires,
/// however many models there are.
pub(crate) fn render_all(routes: &Metrics, models: &[(&str, &str, &Metrics)]) -> String {
    let mut out = String::with_capacity(8192);
    header(
        &mut out,
        "legible_requests_total",
        "counter",
        "HTTP requests answered, by route and status code.",
    );
    for ((route, code), n) in routes.requests.lock().unwrap_or_else(|p| p.into_inner()).iter() {
        let _ = writeln!(
            out,
            "legible_requests_total{{route=\"{route}\",code=\"{code}\"}} {n}"
        );
    }
    header(
        &mut out,
        "legible_request_duration_seconds",
        "histogram",
        "End-to-end latency of inference requests (parse, queue, engine, reply), by route.",
    );
    let latency: Vec<_> = routes
        .latency
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .iter()
        .map(|(r, h)| (r.clone(), h.clone()))
        .collect();
    for (route, h) in latency {
        h.render(
            &mut out,
            "legible_request_duration_seconds",
            &format!("route=\"{route}\""),
        );
    }
    let label = |name: &str, version: &str| {
        if name.is_empty() {
            String::new()
        } else {
            format!("model=\"{name}\",version=\"{version}\"")
        }
    };
    // `{labels}` or nothing, for a series with no other label.
    let braces = |l: String| if l.is_empty() { l } else { format!("{{{l}}}") };
    type Hist = fn(&Metrics) -> &Histogram;
    let hists: [(&str, &str, Hist); 4] = [
        (
            "legible_queue_wait_seconds",
            "Time a request waited in the queue before the engine took it.",
            |m| &m.queue_wait,
        ),
        ("legible_batch_size", "State rows per engine call.", |m| {
            &m.batch_size
        }),
        (
            "legible_batch_requests",
            "Requests coalesced into one engine call.",
            |m| &m.batch_requests,
        ),
        (
            "legible_compute_seconds",
            "Duration of one engine call (Q-values and legibility head).",
            |m| &m.compute,
        ),
    ];
    for (name, help, h) in hists {
        header(&mut out, name, "histogram", help);
        for (n, v, m) in models {
            h(m).render(&mut out, name, &label(n, v));
        }
    }
    type Load = fn(&Metrics) -> u64;
    let scalars: [(&str, &str, &str, Load); 4] = [
        (
            "legible_queue_depth",
            "gauge",
            "Requests waiting for the engine.",
            |m| m.queue_depth.load(Ordering::Relaxed) as u64,
        ),
        (
            "legible_requests_in_flight",
            "gauge",
            "Requests accepted and not yet answered.",
            |m| m.in_flight.load(Ordering::Relaxed) as u64,
        ),
        (
            "legible_episodes",
            "gauge",
            "Episodes whose observer belief the server holds.",
            |m| m.episodes.load(Ordering::Relaxed) as u64,
        ),
        (
            "legible_timed_out_in_queue_total",
            "counter",
            "Requests that timed out before the engine reached them (skipped, not computed).",
            |m| m.dropped_timed_out.load(Ordering::Relaxed),
        ),
    ];
    for (name, kind, help, v) in scalars {
        header(&mut out, name, kind, help);
        for (n, ver, m) in models {
            let _ = writeln!(out, "{name}{} {}", braces(label(n, ver)), v(m));
        }
    }
    header(
        &mut out,
        "legible_episodes_removed_total",
        "counter",
        "Episodes forgotten, by reason.",
    );
    for (n, ver, m) in models {
        let l = label(n, ver);
        let sep = if l.is_empty() { "" } else { "," };
        for (reason, c) in [("ttl", &m.episodes_expired), ("capacity", &m.episodes_evicted)] {
            let _ = writeln!(
                out,
                "legible_episodes_removed_total{{{l}{sep}reason=\"{reason}\"}} {}",
                c.load(Ordering::Relaxed)
            );
        }
    }
    out
}

fn header(out: &mut String, name: &str, kind: &str, help: &str) {
    let _ = writeln!(out, "# HELP {name} {help}");
    let _ = writeln!(out, "# TYPE {name} {kind}");
}
