//! The model repository: `--model-repository DIR` laid out as Triton's,
//! `DIR/<name>/<version>/` holding `set.toml` (a policy set, with the files
//! it names beside it) or `model.onnx` (a plain model, a set of one
//! policy), read into [`ModelSource`]s; and [`Served`], what the routes
//! look models up in.
//!
//! A model that fails to load is kept, with its reason, so the index can
//! list it UNAVAILABLE while the others serve (Triton does the same); only
//! a DIR that cannot be read, or that holds no model folder, stops the
//! start-up.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use candle_core::Device;

use super::config::ServerConfig;
use super::infer::AppState;
use super::metrics::ServerMetrics;
use super::reply::ApiError;
use legible_policy::PolicySet;
use legible_policy::{Error, Result};

/// One model version to serve: its name and version as the routes know
/// them, and the loaded set or why it did not load.
pub struct ModelSource {
    /// The model's name (its folder in the repository).
    pub name: String,
    /// Its version (the version folder's number).
    pub version: u64,
    /// The set, or the reason it is UNAVAILABLE.
    pub set: std::result::Result<PolicySet, String>,
}

/// Reads every `DIR/<name>/<version>/` and loads what it holds onto
/// `device`. Folders and files whose names start with `.` are skipped, as
/// are version folders whose name is not a number (Triton ignores them
/// too); a model folder with no version folder is listed with version 0
/// and the reason.
///
/// Errors (an [`legible_core::Error::Argument`] naming `--model-repository` and the
/// path): DIR cannot be read, or holds no model folder.
pub fn load(dir: &Path, device: &Device) -> Result<Vec<ModelSource>> {
    let flag = "--model-repository";
    let unreadable =
        |p: &Path, e: std::io::Error| Error::argument(flag, format!("cannot read {}: {e}", p.display()));
    let mut out = Vec::new();
    for model in sorted_dirs(dir).map_err(|e| unreadable(dir, e))? {
        let name = model
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let versions: Vec<(u64, std::path::PathBuf)> = match sorted_dirs(&model) {
            Err(e) => {
                out.push(unavailable(
                    &name,
                    0,
                    format!("cannot read {}: {e}", model.display()),
                ));
                continue;
            }
            Ok(v) => v
                .into_iter()
                .filter_map(|p| {
                    let n = p.file_name()?.to_str()?.parse::<u64>().ok()?;
                    Some((n, p))
                })
                .collect(),
        };
        if versions.is_empty() {
            let why = format!("{} has no numeric version folder (such as 1/)", model.display());
            out.push(unavailable(&name, 0, why));
        }
        for (version, path) in versions {
            let (set_file, onnx) = (path.join("set.toml"), path.join("model.onnx"));
            let set = if set_file.is_file() {
                PolicySet::load(&set_file, device).map_err(|e| e.to_string())
            } else if onnx.is_file() {
                PolicySet::load(&onnx, device).map_err(|e| e.to_string())
            } else {
                Err(format!(
                    "{} holds neither set.toml nor model.onnx",
                    path.display()
                ))
            };
            out.push(ModelSource {
                name: name.clone(),
                version,
                set,
            });
        }
    }
    if out.is_empty() {
        return Err(Error::argument(
            flag,
            format!(
                "{} holds no model folder (DIR/<name>/<version>/set.toml or model.onnx)",
                dir.display()
            ),
        ));
    }
    out.sort_by(|a, b| (&a.name, a.version).cmp(&(&b.name, b.version)));
    Ok(out)
}

fn unavailable(name: &str, version: u64, why: String) -> ModelSource {
    ModelSource {
        name: name.to_string(),
        version,
        set: Err(why),
    }
}

/// The sub-folders of `dir`, not hidden, by name.
fn sorted_dirs(dir: &Path) -> std::io::Result<Vec<std::path::PathBuf>> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(dir)? {
        let p = e?.path();
        let hidden = p
            .file_name()
            .is_some_and(|n| n.to_string_lossy().starts_with('.'));
        if p.is_dir() && !hidden {
            v.push(p);
        }
    }
    v.sort();
    Ok(v)
}

/// One name and version in the server, loaded or not.
pub struct Slot {
    pub name: String,
    pub version: String,
    /// The model, or why it is UNAVAILABLE.
    pub state: std::result::Result<Arc<AppState>, String>,
}

/// Every model the server serves, for the routes (HTTP and gRPC).
pub struct Served {
    pub config: ServerConfig,
    /// Per-route counters and latencies (each model has its own metrics).
    pub metrics: Arc<ServerMetrics>,
    /// False once shutdown has begun (shared with every model).
    pub ready: Arc<AtomicBool>,
    /// By name, then version (ascending).
    pub slots: Vec<Slot>,
}

impl Served {
    /// Accepting requests, with at least one model READY.
    pub fn is_ready(&self) -> bool {
        self.ready.load(Ordering::Relaxed) && self.loaded().next().is_some()
    }

    /// The models that loaded.
    pub fn loaded(&self) -> impl Iterator<Item = &Arc<AppState>> {
        self.slots.iter().filter_map(|s| s.state.as_ref().ok())
    }

    /// Every model name, once each.
    pub fn names(&self) -> Vec<&str> {
        let mut v: Vec<&str> = self.slots.iter().map(|s| s.name.as_str()).collect();
        v.dedup();
        v
    }

    /// The model that a route without a name serves (`/v1/act` without
    /// `model`): the first name's default version.
    pub fn default_model(&self) -> std::result::Result<&Arc<AppState>, ApiError> {
        let first = self.slots.first().map(|s| s.name.as_str()).unwrap_or_default();
        self.find(first, None)
    }

    /// Model `name` at `version` (`None` or empty: the highest version that
    /// loaded). 404 naming an unknown model or version; 503 with the reason
    /// for one that did not load.
    pub fn find(&self, name: &str, version: Option<&str>) -> std::result::Result<&Arc<AppState>, ApiError> {
        let of_name: Vec<&Slot> = self.slots.iter().filter(|s| s.name == name).collect();
        if of_name.is_empty() {
            return Err(ApiError::not_found(format!(
                "unknown model '{name}' (models: {})",
                self.names().join(", ")
            )));
        }
        let unavailable = |s: &Slot, why: &str| {
            ApiError::new(
                axum::http::StatusCode::SERVICE_UNAVAILABLE,
                format!("model '{}' version {} is UNAVAILABLE: {why}", s.name, s.version),
            )
        };
        match version.filter(|v| !v.is_empty()) {
            None => {
                if let Some(app) = of_name.iter().rev().find_map(|s| s.state.as_ref().ok()) {
                    return Ok(app);
                }
                let last = of_name[of_name.len() - 1];
                Err(unavailable(last, last.state.as_ref().err().map_or("", |w| w)))
            }
            Some(v) => match of_name.iter().find(|s| s.version == v) {
                Some(s) => s.state.as_ref().map_err(|why| unavailable(s, why)),
                None => Err(ApiError::not_found(format!(
                    "unknown version '{v}' of model '{name}' (versions: {})",
                    of_name
                        .iter()
                        .map(|s| s.version.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ))),
            },
        }
    }
}
