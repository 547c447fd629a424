//! `legible serve`: an HTTP inference server for a policy set, with
//! dynamic batching.
//!
//! Layers, from the socket inward (the README's "Serving" section has the
//! protocol, ARCHITECTURE.md the data flow):
//!
//! - [`routes`]: axum routes, the body limit, metrics per route and status;
//! - [`kserve`] and [`act`]: the two protocols' JSON, parsed into one
//!   [`infer::Inference`] (states converted by [`state`]);
//! - [`infer`]: episodes in, the queue, the answer, episodes out;
//! - [`episodes`]: the sequential observer's per-episode state, server-side
//!   (TTL, LRU bound) or client-carried;
//! - [`batcher`]: the bounded queue and the rule that coalesces requests
//!   into batches (Triton's dynamic batcher semantics);
//! - [`worker`]: the engine (policy set and legibility head) on its own OS
//!   thread, which owns the queue's receiving end;
//! - [`metrics`]: Prometheus text at `/metrics`.

pub mod act;
pub mod batcher;
pub mod config;
pub mod episodes;
pub mod infer;
pub mod kserve;
pub mod metrics;
pub mod reply;
pub mod routes;
pub mod state;
pub mod worker;

use std::future::Future;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use tokio::net::TcpListener;

pub use config::ServerConfig;
pub use metrics::Metrics;
pub use worker::EngineGate;

use episodes::EpisodeStore;
use infer::{AppState, ModelInfo};
use legible_core::error::{Error, Result};
use legible_policy::PolicySet;

/// A bound, not yet running server.
pub struct Server {
    listener: TcpListener,
    app: Arc<AppState>,
    gate: Arc<EngineGate>,
    worker: std::thread::JoinHandle<()>,
}

impl Server {
    /// Binds `config.addr` and starts the engine thread and the batcher
    /// (call inside a tokio runtime).
    pub async fn bind(config: ServerConfig, set: PolicySet) -> Result<Server> {
        config.validate()?;
        let model = ModelInfo::of(&set)?;
        let metrics = Arc::new(Metrics::default());
        let gate = Arc::new(EngineGate::default());
        let policy = batcher::BatchPolicy {
            max_batch: config.max_batch,
            max_queue_delay: config.max_queue_delay(),
            max_queue: config.max_queue,
        };
        let (queue, batcher) = batcher::queue(policy, metrics.clone());
        let worker = worker::spawn(set, batcher, metrics.clone(), gate.clone())?;
        let listener = TcpListener::bind(config.addr)
            .await
            .map_err(|e| Error::argument("--addr", format!("cannot listen on {}: {e}", config.addr)))?;
        let episodes = Arc::new(EpisodeStore::new(
            config.max_episodes,
            config.episode_ttl(),
            metrics.clone(),
        ));
        let app = Arc::new(AppState {
            config,
            model,
            queue,
            episodes,
            metrics,
            ready: AtomicBool::new(true),
        });
        Ok(Server {
            listener,
            app,
            gate,
            worker,
        })
    }

    /// The address it listens on (the real port when bound to port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.listener.local_addr().unwrap_or(self.app.config.addr)
    }

    pub fn metrics(&self) -> Arc<Metrics> {
        self.app.metrics.clone()
    }

    /// Holds the engine (for tests and benches).
    pub fn engine_gate(&self) -> Arc<EngineGate> {
        self.gate.clone()
    }

    pub fn model_name(&self) -> &str {
        &self.app.model.name
    }

    /// Serves until `shutdown` completes, then stops accepting, lets the
    /// requests in flight finish (at most `shutdown_timeout`), drains the
    /// queue and stops the engine thread.
    pub async fn run(self, shutdown: impl Future<Output = ()> + Send + 'static) -> Result<()> {
        let Server {
            listener,
            app,
            worker,
            ..
        } = self;
        let (stop_tx, mut stop_rx) = tokio::sync::watch::channel(false);
        let flag = app.clone();
        let signal = async move {
            shutdown.await;
            flag.ready.store(false, Ordering::Relaxed);
            let _ = stop_tx.send(true);
        };
        let grace = app.config.shutdown_timeout();
        let serve = axum::serve(listener, routes::router(app.clone())).with_graceful_shutdown(signal);
        let drain_timeout = async move {
            let _ = stop_rx.wait_for(|s| *s).await;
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
        let _ = tokio::task::spawn_blocking(move || worker.join()).await;
        Ok(())
    }
}

/// Completes on Ctrl-C or SIGTERM.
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
