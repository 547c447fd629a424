//! [`ServerConfig`]: every knob of `legible serve`, one struct that clap
//! fills from flags or environment variables (and serde from a file or a
//! test), checked once by [`ServerConfig::validate`].

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use legible_policy::{Error, Result};

/// The server's settings. Every flag has an environment variable
/// (`LEGIBLE_` + the flag in upper snake case).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, clap::Args)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// The policy set file (TOML) or model file to serve, as the one model
    /// (version 1); or give `--model-repository`.
    #[arg(
        long,
        env = "LEGIBLE_POLICIES",
        required_unless_present = "model_repository",
        conflicts_with = "model_repository"
    )]
    pub policies: Option<PathBuf>,

    /// A Triton-style model repository: every `DIR/<name>/<version>/`
    /// holding `set.toml` or `model.onnx` is served as model `<name>`,
    /// version `<version>` (the highest by default), each with its own
    /// batcher and engine thread.
    #[arg(long, env = "LEGIBLE_MODEL_REPOSITORY")]
    pub model_repository: Option<PathBuf>,

    /// Address to listen on (port 0: any free port, printed at start-up).
    #[arg(long, env = "LEGIBLE_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: SocketAddr,

    /// Address for the KServe v2 gRPC service (`inference.GRPCInferenceService`),
    /// beside HTTP and sharing its batcher; none: no gRPC.
    #[arg(long, env = "LEGIBLE_GRPC_ADDR")]
    pub grpc_addr: Option<SocketAddr>,

    /// Most state rows in one engine call (Triton's max_batch_size); 1 turns
    /// dynamic batching off. A request with more rows is refused.
    #[arg(long, env = "LEGIBLE_MAX_BATCH", default_value_t = 64)]
    pub max_batch: usize,

    /// Opt-in upper bound on waiting for a fuller batch (Triton's
    /// max_queue_delay_microseconds): once the engine is free, it waits
    /// for more requests while the oldest queued one is younger than this.
    /// 0 (the default): latency first, whatever is queued runs at once.
    #[arg(long, env = "LEGIBLE_MAX_QUEUE_DELAY_US", default_value_t = 0)]
    pub max_queue_delay_us: u64,

    /// Most requests waiting for the engine; beyond it, 503 with Retry-After.
    #[arg(long, env = "LEGIBLE_MAX_QUEUE", default_value_t = 1024)]
    pub max_queue: usize,

    /// A request not answered within this time gets 504 (and is dropped
    /// from the queue if it has not run yet).
    #[arg(long, env = "LEGIBLE_REQUEST_TIMEOUT_MS", default_value_t = 10_000)]
    pub request_timeout_ms: u64,

    /// Largest request body accepted; beyond it, 413.
    #[arg(long, env = "LEGIBLE_MAX_BODY_BYTES", default_value_t = 4 << 20)]
    pub max_body_bytes: usize,

    /// Most episodes whose observer belief the server keeps; the least
    /// recently used one is evicted beyond it.
    #[arg(long, env = "LEGIBLE_MAX_EPISODES", default_value_t = 100_000)]
    pub max_episodes: usize,

    /// An episode not seen for this long is forgotten.
    #[arg(long, env = "LEGIBLE_EPISODE_TTL_S", default_value_t = 900)]
    pub episode_ttl_s: u64,

    /// A Triton sequence (`sequence_id`) with no request for this long is
    /// reaped, and a later step for it is refused (Triton's
    /// max_sequence_idle_microseconds; Triton's own default is 1 s, this
    /// one a minute, for environments that render or wait between steps).
    #[arg(long, env = "LEGIBLE_MAX_SEQUENCE_IDLE_US", default_value_t = 60_000_000)]
    pub max_sequence_idle_us: u64,

    /// On SIGTERM / Ctrl-C, how long in-flight requests get to finish.
    #[arg(long, env = "LEGIBLE_SHUTDOWN_TIMEOUT_S", default_value_t = 30)]
    pub shutdown_timeout_s: u64,

    /// Benchmarks only: `/infer` computes its first answer, then answers
    /// every request with those bytes without reading it (a do-nothing
    /// server on the same stack, `scripts/bench_serve.py`).
    #[arg(long, hide = true, env = "LEGIBLE_BENCH_ECHO")]
    pub bench_echo: bool,

    /// Benchmarks only: every request goes through the queue and the
    /// engine thread, a lone one too (the design before the inline path;
    /// `scripts/bench_serve.py` measures both).
    #[arg(long, hide = true, env = "LEGIBLE_BENCH_NO_INLINE")]
    pub bench_no_inline: bool,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            policies: None,
            model_repository: None,
            addr: SocketAddr::from(([127, 0, 0, 1], 8080)),
            grpc_addr: None,
            max_batch: 64,
            max_queue_delay_us: 0,
            max_queue: 1024,
            request_timeout_ms: 10_000,
            max_body_bytes: 4 << 20,
            max_episodes: 100_000,
            episode_ttl_s: 900,
            max_sequence_idle_us: 60_000_000,
            shutdown_timeout_s: 30,
            bench_echo: false,
            bench_no_inline: false,
        }
    }
}

impl ServerConfig {
    /// Checks the values that have a lower bound: `max_batch`, `max_queue`,
    /// `request_timeout_ms`, `max_body_bytes`, `max_episodes`,
    /// `episode_ttl_s` and `max_sequence_idle_us` must be at least 1
    /// (`max_queue_delay_us` and
    /// `shutdown_timeout_s` may be 0). The error is an `Error::Argument`
    /// naming the flag; [`Server::bind`](crate::Server::bind) calls this.
    pub fn validate(&self) -> Result<()> {
        let at_least_one = [
            ("--max-batch", self.max_batch as u64),
            ("--max-queue", self.max_queue as u64),
            ("--request-timeout-ms", self.request_timeout_ms),
            ("--max-body-bytes", self.max_body_bytes as u64),
            ("--max-episodes", self.max_episodes as u64),
            ("--episode-ttl-s", self.episode_ttl_s),
            ("--max-sequence-idle-us", self.max_sequence_idle_us),
        ];
        for (flag, v) in at_least_one {
            if v == 0 {
                return Err(Error::argument(flag, "must be at least 1"));
            }
        }
        Ok(())
    }

    /// `max_queue_delay_us` as a [`Duration`].
    pub fn max_queue_delay(&self) -> Duration {
        Duration::from_micros(self.max_queue_delay_us)
    }

    /// `request_timeout_ms` as a [`Duration`].
    pub fn request_timeout(&self) -> Duration {
        Duration::from_millis(self.request_timeout_ms)
    }

    /// `episode_ttl_s` as a [`Duration`].
    pub fn episode_ttl(&self) -> Duration {
        Duration::from_secs(self.episode_ttl_s)
    }

    /// `max_sequence_idle_us` as a [`Duration`].
    pub fn max_sequence_idle(&self) -> Duration {
        Duration::from_micros(self.max_sequence_idle_us)
    }

    /// `shutdown_timeout_s` as a [`Duration`].
    pub fn shutdown_timeout(&self) -> Duration {
        Duration::from_secs(self.shutdown_timeout_s)
    }
}
