//! **legible-serve**: the HTTP server. May use: legible-policy and everything below it, axum, tokio, clap (the flags), serde_json. Nothing of the experiments or the CLI.
//!
//! `legible serve`: an HTTP inference server for a policy set, with
//! dynamic batching.
//!
//! The public API is small: [`ServerConfig`] (every knob, as clap flags,
//! environment variables or serde), [`Server`] (bind, then run until a
//! shutdown future completes), [`shutdown_signal`] (Ctrl-C or SIGTERM),
//! [`ServerMetrics`] and [`Metrics`] (what `GET /metrics` exports, per
//! route and per model) and
//! [`EngineGate`] (holds the engine, for tests and benches). The README's
//! "Serving" section has the protocol.
//!
//! Inside, from the socket inward (ARCHITECTURE.md has the data flow):
//!
//! - `routes`: axum routes, the body limit, metrics per route and status;
//! - `kserve` and `act`: the two protocols' JSON, parsed into one
//!   `Inference` (states converted by `state`);
//! - `infer`: episodes in, the queue, the answer, episodes out;
//! - `episodes`: the sequential observer's per-episode state, server-side
//!   (TTL, LRU bound) or client-carried;
//! - `batcher`: the bounded queue and the rule that coalesces requests
//!   into batches (Triton's dynamic batcher semantics);
//! - `worker`: the engine (policy set and legibility head) on its own OS
//!   thread, which owns the queue's receiving end;
//! - `metrics`: the prometheus-client registry, OpenMetrics text at
//!   `/metrics`;
//! - `repository`: `--model-repository DIR`, and the models the routes
//!   look up by name and version.
//!
//! # Example
//!
//! Serve the shipped CartPole set on a free loopback port, ask it whether
//! it is live, and shut it down:
//!
//! ```rust
//! use std::io::{Read, Write};
//!
//! use candle_core::Device;
//! use legible_policy::PolicySet;
//! use legible_serve::{Server, ServerConfig};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let config = ServerConfig {
//!     policies: Some(concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/cartpole-targets/set.toml").into()),
//!     addr: "127.0.0.1:0".parse()?,
//!     ..ServerConfig::default()
//! };
//! let set = PolicySet::load(config.policies.as_deref().unwrap(), &Device::Cpu)?;
//! let rt = tokio::runtime::Runtime::new()?;
//! let server = rt.block_on(Server::bind(config, set))?;
//! let addr = server.local_addr(); // the real port, not 0
//! assert_eq!(server.model_name(), "cartpole-targets");
//!
//! let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
//! let serving = rt.spawn(server.run(async {
//!     let _ = stopped.await;
//! }));
//!
//! let mut http = std::net::TcpStream::connect(addr)?;
//! http.write_all(b"GET /v2/health/live HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")?;
//! let mut reply = String::new();
//! http.read_to_string(&mut reply)?;
//! assert!(reply.starts_with("HTTP/1.1 200"), "{reply}");
//! assert!(reply.ends_with(r#"{"live":true}"#), "{reply}");
//!
//! stop.send(()).ok();
//! rt.block_on(serving)??; // requests drained, engine thread stopped
//! # Ok(())
//! # }
//! ```

#![warn(missing_docs)]

mod act;
mod batcher;
mod binary;
mod config;
mod episodes;
mod grpc;
mod infer;
mod kserve;
mod metrics;
mod params;
mod reply;
mod repository;
mod routes;
mod sequence;
mod state;
mod stats;
mod triton;
mod worker;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use tokio::net::TcpListener;

pub use config::ServerConfig;
pub use metrics::{Metrics, ServerMetrics};
pub use worker::EngineGate;

pub use repository::{load as load_repository, ModelSource};

/// The KServe v2 gRPC messages (`inference.*`, generated from
/// `proto/grpc_service.proto`), for clients and tests that speak to
/// `--grpc-addr`.
pub use grpc::pb as grpc_proto;

use episodes::EpisodeStore;
use infer::{AppState, ModelInfo};
use legible_policy::PolicySet;
use legible_policy::{Error, Result};
use repository::{Served, Slot};

/// A bound, not yet running server: the socket is listening and the engine
/// threads are up, but no request is answered until [`Server::run`].
pub struct Server {
    listener: TcpListener,
    /// The gRPC service's listener (`--grpc-addr`).
    grpc_listener: Option<TcpListener>,
    served: Arc<Served>,
    /// In front of every model's engine thread.
    gate: Arc<EngineGate>,
    workers: Vec<std::thread::JoinHandle<()>>,
}

impl Server {
    /// Binds `config.addr` and starts the engine thread and the batcher
    /// for one set, served as model `set.name()`, version 1 (call inside a
    /// tokio runtime). `config.policies` and `config.model_repository` are
    /// not read here: `set` is what gets served.
    ///
    /// Errors: an [`legible_core::Error::Argument`] when `config` fails
    /// [`ServerConfig::validate`], the address cannot be bound (`--addr`)
    /// or the engine thread cannot start; an error naming the setting when
    /// the set's prior or forgetting factor does not make a valid
    /// sequential observer.
    pub async fn bind(config: ServerConfig, set: PolicySet) -> Result<Server> {
        ModelInfo::of(&set)?;
        let name = set.name().to_string();
        Self::bind_models(
            config,
            vec![ModelSource {
                name,
                version: 1,
                set: Ok(set),
            }],
        )
        .await
    }

    /// Binds `config.addr` and starts one engine thread and batcher per
    /// model that loaded (a model repository, [`load_repository`]). A
    /// source that did not load, or whose observer settings are invalid,
    /// is served as UNAVAILABLE with its reason; the others serve.
    ///
    /// Errors: as [`Server::bind`], and an [`legible_core::Error::Argument`] when
    /// `models` is empty.
    pub async fn bind_models(config: ServerConfig, models: Vec<ModelSource>) -> Result<Server> {
        config.validate()?;
        if models.is_empty() {
            return Err(Error::argument("--model-repository", "no model to serve"));
        }
        let routes_metrics = Arc::new(ServerMetrics::default());
        let ready = Arc::new(AtomicBool::new(true));
        let policy = batcher::BatchPolicy {
            max_batch: config.max_batch,
            max_queue_delay: config.max_queue_delay(),
            max_queue: config.max_queue,
        };
        let versions_of = |name: &str| -> Vec<String> {
            models
                .iter()
                .filter(|m| m.name == name)
                .map(|m| m.version.to_string())
                .collect()
        };
        let all_versions: Vec<Vec<String>> = models.iter().map(|m| versions_of(&m.name)).collect();
        let gate = Arc::new(EngineGate::default());
        let (mut slots, mut workers) = (Vec::new(), Vec::new());
        for (m, versions) in models.into_iter().zip(all_versions) {
            let version = m.version.to_string();
            let loaded = m.set.and_then(|set| {
                ModelInfo::of(&set)
                    .map(|info| (set, info))
                    .map_err(|e| e.to_string())
            });
            let state = match loaded {
                Err(why) => Err(why),
                Ok((set, mut model)) => {
                    // The repository's folder names the model, not the set file.
                    model.name = m.name.clone();
                    let metrics = routes_metrics.model(&m.name, &version);
                    let (queue, batcher) = batcher::queue(policy, metrics.clone());
                    let engine = worker::Engine::new(set, gate.clone(), metrics.clone());
                    let inline = worker::Inline::new(
                        engine.clone(),
                        config.max_queue_delay_us == 0 && !config.bench_no_inline,
                    );
                    workers.push(worker::spawn(engine, batcher)?);
                    let episodes = Arc::new(EpisodeStore::new(
                        config.max_episodes,
                        config.episode_ttl(),
                        metrics.episodes.clone(),
                    ));
                    let sequences = Arc::new(EpisodeStore::new(
                        config.max_episodes,
                        config.max_sequence_idle(),
                        metrics.sequences.clone(),
                    ));
                    Ok(Arc::new(AppState {
                        config: config.clone(),
                        model,
                        version: version.clone(),
                        versions,
                        queue,
                        episodes,
                        sequences,
                        inline,
                        metrics,
                        ready: ready.clone(),
                        echo: std::sync::OnceLock::new(),
                    }))
                }
            };
            slots.push(Slot {
                name: m.name,
                version,
                state,
            });
        }
        let listener = TcpListener::bind(config.addr)
            .await
            .map_err(|e| Error::argument("--addr", format!("cannot listen on {}: {e}", config.addr)))?;
        let grpc_listener = match config.grpc_addr {
            None => None,
            Some(addr) => Some(
                TcpListener::bind(addr)
                    .await
                    .map_err(|e| Error::argument("--grpc-addr", format!("cannot listen on {addr}: {e}")))?,
            ),
        };
        let served = Arc::new(Served {
            config,
            metrics: routes_metrics,
            ready,
            slots,
        });
        Ok(Server {
            listener,
            grpc_listener,
            served,
            gate,
            workers,
        })
    }

    /// The address it listens on (the real port when bound to port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.listener.local_addr().unwrap_or(self.served.config.addr)
    }

    /// The gRPC service's address (the real port when bound to port 0), if
    /// `grpc_addr` was set.
    pub fn grpc_addr(&self) -> Option<SocketAddr> {
        self.grpc_listener.as_ref().and_then(|l| l.local_addr().ok())
    }

    /// The live per-route metrics (shared with the running server, so a
    /// handle taken before [`Server::run`] keeps counting while it serves).
    pub fn metrics(&self) -> Arc<ServerMetrics> {
        self.served.metrics.clone()
    }

    /// The gate in front of every model's engine thread: close it to hold
    /// every batch (for tests and benches that need a full queue or
    /// requests in flight).
    pub fn engine_gate(&self) -> Arc<EngineGate> {
        self.gate.clone()
    }

    /// The default model's name (the first in name order), as it appears
    /// in `/v2/models/{name}`.
    pub fn model_name(&self) -> &str {
        self.served.slots.first().map_or("", |s| s.name.as_str())
    }

    /// Every model's name, version and whether it loaded (`Err`: why not),
    /// by name then version.
    pub fn models(&self) -> Vec<(String, String, std::result::Result<(), String>)> {
        self.served
            .slots
            .iter()
            .map(|s| {
                (
                    s.name.clone(),
                    s.version.clone(),
                    s.state.as_ref().map(|_| ()).map_err(|e| e.clone()),
                )
            })
            .collect()
    }

    /// Serves until `shutdown` completes, then stops accepting (readiness
    /// turns 503), lets the requests in flight finish (at most
    /// `shutdown_timeout_s`), drains the queue and stops the engine thread.
    ///
    /// Returns `Ok` also when the grace period runs out (it then returns at
    /// once, with a note on stderr, leaving the engine thread behind); an
    /// error only when accepting connections fails.
    pub async fn run(self, shutdown: impl Future<Output = ()> + Send + 'static) -> Result<()> {
        let Server {
            listener,
            grpc_listener,
            served: app,
            workers,
            ..
        } = self;
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let flag = app.clone();
        let signal = async move {
            shutdown.await;
            flag.ready.store(false, Ordering::Relaxed);
            let _ = stop_tx.send(true);
        };
        let stopped = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
            let _ = rx.wait_for(|s| *s).await;
        };
        let grace = app.config.shutdown_timeout();
        let http = axum::serve(listener, routes::router(app.clone()))
            .with_graceful_shutdown(stopped(stop_rx.clone()));
        // gRPC: the same runtime and batcher, its own port, the same
        // graceful shutdown.
        let grpc_router = grpc_listener.map(|l| (l, grpc::router(app.clone())));
        let grpc_stop = stopped(stop_rx.clone());
        let grpc = async move {
            match grpc_router {
                Some((l, router)) => axum::serve(l, router).with_graceful_shutdown(grpc_stop).await,
                None => Ok(()),
            }
        };
        let serve = async {
            let ((), h, g) = tokio::join!(signal, http, grpc);
            h.and(g)
        };
        let mut drain_rx = stop_rx;
        let drain_timeout = async move {
            let _ = drain_rx.wait_for(|s| *s).await;
            tokio::time::sleep(grace).await;
        };
        let finished = tokio::select! {
            r = serve => {
                r.map_err(|e| Error::argument("server", format!("serving failed: {e}")))?;
                true
            }
            _ = drain_timeout => false,
        };
        if !finished {
            eprintln!(
                "legible serve: requests still in flight after {} s; exiting anyway",
                grace.as_secs()
            );
            return Ok(());
        }
        // Every route is done: dropping the last queue handle lets the
        // engine thread drain the queue and stop.
        drop(app);
        let _ = tokio::task::spawn_blocking(move || {
            for w in workers {
                let _ = w.join();
            }
        })
        .await;
        Ok(())
    }
}

/// Completes on Ctrl-C or (on Unix) SIGTERM: the `shutdown` future that
/// `legible serve` gives [`Server::run`]. If the SIGTERM handler cannot be
/// installed, only Ctrl-C counts.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}
