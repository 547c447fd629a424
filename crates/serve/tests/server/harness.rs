//! A real server on a loopback port (in-process, on its own runtime
//! thread) and a real HTTP client.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use candle_core::Device;
use legible_policy::PolicySet;
use legible_serve::{EngineGate, ModelSource, Server, ServerConfig};
use serde_json::Value;

pub use legible_testing::fixture_set as set_path;
pub use legible_testing::http::{get, post, post_binary, Reply};

pub fn load_set(name: &str) -> PolicySet {
    PolicySet::load(&set_path(name), &Device::Cpu).expect("loading the fixture set")
}

pub struct TestServer {
    pub base: String,
    /// The gRPC address (host:port), when `grpc_addr` was set.
    pub grpc: Option<String>,
    pub gate: Arc<EngineGate>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<legible_policy::Result<()>>>,
}

impl TestServer {
    /// Starts a server for fixture set `set` on 127.0.0.1:0.
    pub fn start(set: &str, tweak: impl FnOnce(&mut ServerConfig)) -> TestServer {
        Self::start_models(set_path(set), tweak, |config| {
            let path = config.policies.as_deref().unwrap();
            let set = PolicySet::load(path, &Device::Cpu)?;
            Ok(vec![ModelSource {
                name: set.name().to_string(),
                version: 1,
                set: Ok(set),
            }])
        })
    }

    /// Starts a server for every model of the repository `dir`
    /// (`--model-repository`) on 127.0.0.1:0.
    pub fn start_repository(dir: PathBuf) -> TestServer {
        let mut config = ServerConfig {
            addr: "127.0.0.1:0".parse().unwrap(),
            ..ServerConfig::default()
        };
        config.model_repository = Some(dir);
        Self::spawn(config, |config| {
            legible_serve::load_repository(config.model_repository.as_deref().unwrap(), &Device::Cpu)
        })
    }

    fn start_models(
        set: PathBuf,
        tweak: impl FnOnce(&mut ServerConfig),
        load: impl FnOnce(&ServerConfig) -> legible_policy::Result<Vec<ModelSource>> + Send + 'static,
    ) -> TestServer {
        let mut config = ServerConfig {
            policies: Some(set),
            addr: "127.0.0.1:0".parse().unwrap(),
            ..ServerConfig::default()
        };
        tweak(&mut config);
        Self::spawn(config, load)
    }

    fn spawn(
        config: ServerConfig,
        load: impl FnOnce(&ServerConfig) -> legible_policy::Result<Vec<ModelSource>> + Send + 'static,
    ) -> TestServer {
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let thread = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()
                .expect("runtime");
            rt.block_on(async move {
                let models = load(&config)?;
                let server = Server::bind_models(config, models).await?;
                ready_tx
                    .send((server.local_addr(), server.grpc_addr(), server.engine_gate()))
                    .unwrap();
                server
                    .run(async move {
                        let _ = stop_rx.await;
                    })
                    .await
            })
        });
        let (addr, grpc, gate) = ready_rx
            .recv_timeout(Duration::from_secs(60))
            .expect("the server did not start");
        TestServer {
            base: format!("http://{addr}"),
            grpc: grpc.map(|a| a.to_string()),
            gate,
            stop: Some(stop),
            thread: Some(thread),
        }
    }

    /// Begins the graceful shutdown without waiting for it.
    pub fn signal_stop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
    }

    /// Shuts down and returns what `Server::run` returned.
    pub fn stop(mut self) -> legible_policy::Result<()> {
        self.signal_stop();
        self.thread
            .take()
            .unwrap()
            .join()
            .expect("server thread panicked")
    }

    pub fn get(&self, path: &str) -> Reply {
        get(&format!("{}{path}", self.base))
    }

    pub fn post(&self, path: &str, body: &str) -> Reply {
        post(&format!("{}{path}", self.base), body)
    }

    pub fn act(&self, body: Value) -> Reply {
        self.post("/v1/act", &body.to_string())
    }

    /// The value of one metric line, e.g. `legible_queue_depth` or
    /// `legible_batch_requests_bucket{le="1"}`, its `model` and `version`
    /// labels left out (these servers have one model); 0 if absent.
    pub fn metric(&self, series: &str) -> f64 {
        let text = self.get("/metrics").body;
        text.lines()
            .map(without_model)
            .find_map(|l| {
                l.strip_prefix(series)
                    .map(str::to_string)
                    .and_then(|r| r.strip_prefix(' ').map(str::to_string))
            })
            .map(|v| v.trim().parse().unwrap())
            .unwrap_or(0.0)
    }

    /// Waits (up to 60 s: the machine may be loaded) for `cond`.
    pub fn wait_for(&self, what: &str, cond: impl Fn(&TestServer) -> bool) {
        let t = Instant::now();
        while !cond(self) {
            assert!(
                t.elapsed() < Duration::from_secs(60),
                "timed out waiting for {what}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        self.gate.open();
        self.signal_stop();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// A metric line without its `model` and `version` labels (label values
/// here hold no commas or quotes).
pub fn without_model(line: &str) -> String {
    let (Some(open), Some(close)) = (line.find('{'), line.find('}')) else {
        return line.to_string();
    };
    let kept: Vec<&str> = line[open + 1..close]
        .split(',')
        .filter(|l| !l.starts_with("model=") && !l.starts_with("version="))
        .collect();
    let labels = if kept.is_empty() {
        String::new()
    } else {
        format!("{{{}}}", kept.join(","))
    };
    format!("{}{labels}{}", &line[..open], &line[close + 1..])
}
