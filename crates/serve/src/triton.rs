//! Triton's extensions beyond the core KServe v2 protocol: the model
//! configuration (`GET /v2/models/{name}/config`), statistics
//! (`GET /v2/models/{name}/stats`) and the repository index
//! (`POST /v2/repository/index`), in the JSON Triton answers with, so
//! tritonclient's `get_model_config`, `get_inference_statistics` and
//! `get_model_repository_index` read them as they read Triton's.

use serde::Deserialize;
use serde_json::{json, Value};

use super::infer::AppState;
use super::reply::ApiError;
use super::repository::Served;

/// What `/v2` lists under `extensions`.
pub const EXTENSIONS: &[&str] = &[
    "binary_tensor_data",
    "model_configuration",
    "statistics",
    "model_repository",
    "sequence",
];

fn data_type(dtype: candle_core::DType) -> &'static str {
    match dtype {
        candle_core::DType::I64 => "TYPE_INT64",
        _ => "TYPE_FP32",
    }
}

/// A per-row scalar in Triton's batched configuration: one element per
/// row on the wire (`[B]`), declared as `[1]` reshaped to a scalar.
fn per_row(name: &str, data_type: &str, optional: bool) -> Value {
    json!({"name": name, "data_type": data_type, "format": "FORMAT_NONE", "dims": [1],
           "reshape": {"shape": []}, "optional": optional})
}

/// `GET /v2/models/{name}/config`: dims without the batch dimension
/// (`max_batch_size` > 0), the dynamic batcher's settings, one CPU instance.
pub fn config(app: &AppState) -> Value {
    let m = &app.model;
    let cfg = &app.config;
    let (c, a) = (m.n_policies() as i64, m.n_actions as i64);
    let state = if m.dims.is_empty() {
        per_row("state", data_type(m.dtype), false)
    } else {
        json!({"name": "state", "data_type": data_type(m.dtype), "format": "FORMAT_NONE", "dims": m.dims})
    };
    let text = |s: String| json!({"string_value": s});
    json!({
        "name": m.name,
        "platform": "",
        "backend": "legible",
        // Every version is served: the latest N, N being how many there are.
        "version_policy": {"latest": {"num_versions": app.versions.len()}},
        "max_batch_size": cfg.max_batch,
        "input": [
            state,
            // Optional: without it, an answer about every policy.
            per_row("policy", "TYPE_STRING", true),
            // One value for the whole request, not one per row.
            {"name": "alpha", "data_type": "TYPE_FP64", "format": "FORMAT_NONE", "dims": [1], "optional": true},
            per_row("episode", "TYPE_STRING", true),
        ],
        "output": [
            {"name": "q_values", "data_type": "TYPE_FP32", "dims": [c, a]},
            {"name": "action", "data_type": "TYPE_INT64", "dims": [1], "reshape": {"shape": []}},
            {"name": "greedy_action", "data_type": "TYPE_INT64", "dims": [1], "reshape": {"shape": []}},
            {"name": "posterior", "data_type": "TYPE_FP32", "dims": [c]},
            {"name": "legibility", "data_type": "TYPE_FP32", "dims": [1], "reshape": {"shape": []}},
            {"name": "greedy_actions", "data_type": "TYPE_INT64", "dims": [c]},
            {"name": "posteriors", "data_type": "TYPE_FP32", "dims": [a, c]},
        ],
        // The sequence extension (parameters sequence_id / sequence_start /
        // sequence_end), requests of many sequences batched together as
        // Triton's "oldest" strategy does. Requests outside any sequence
        // are batched as `dynamic_batching` says (in Triton the two are
        // one choice; this JSON gives both, the gRPC config the sequence
        // one).
        "sequence_batching": {
            "max_sequence_idle_microseconds": cfg.max_sequence_idle_us,
            "oldest": {
                "max_candidate_sequences": cfg.max_episodes,
                "preferred_batch_size": [],
                "max_queue_delay_microseconds": cfg.max_queue_delay_us,
                "preserve_ordering": false,
            },
        },
        "dynamic_batching": {
            "preferred_batch_size": [],
            "max_queue_delay_microseconds": cfg.max_queue_delay_us,
            "preserve_ordering": false,
            "default_queue_policy": {
                "timeout_action": "REJECT",
                "default_timeout_microseconds": cfg.request_timeout_ms.saturating_mul(1000),
                "allow_timeout_override": false,
                "max_queue_size": cfg.max_queue,
            },
        },
        "instance_group": [{"name": m.name, "kind": "KIND_CPU", "count": 1}],
        "parameters": {
            "policies": text(m.policies.join(",")),
            "n_actions": text(m.n_actions.to_string()),
            "alpha": text(m.alpha.to_string()),
            "observer": text(format!("{:?}", m.observer)),
            "form": text(m.form.to_string()),
        },
    })
}

/// One model's entry in `GET /v2/models/{name}/stats`'s `model_stats`
/// (and `/v2/models/stats`, one per model).
pub fn stats(app: &AppState) -> Value {
    app.metrics.stats.to_json(&app.model.name, &app.version)
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct IndexRequest {
    /// Only the models that are ready.
    #[serde(default)]
    ready: bool,
}

/// `POST /v2/repository/index`: the body may be empty (tritonclient
/// sends none) or `{"ready": true}`. Every model version, READY or
/// UNAVAILABLE with the reason it did not load.
pub fn repository_index(app: &Served, body: &[u8]) -> Result<Value, ApiError> {
    let req: IndexRequest = if body.iter().all(u8::is_ascii_whitespace) {
        IndexRequest::default()
    } else {
        serde_json::from_slice(body)
            .map_err(|e| ApiError::bad_request(format!("malformed request body: {e}")))?
    };
    let serving = app.ready.load(std::sync::atomic::Ordering::Relaxed);
    let models = app
        .slots
        .iter()
        .filter_map(|s| {
            let entry = match &s.state {
                Ok(_) if serving => json!({"name": s.name, "version": s.version, "state": "READY"}),
                Ok(_) => json!({"name": s.name, "version": s.version, "state": "UNAVAILABLE",
                                "reason": "shutting down"}),
                Err(why) => json!({"name": s.name, "version": s.version, "state": "UNAVAILABLE",
                                   "reason": why}),
            };
            (!req.ready || entry["state"] == "READY").then_some(entry)
        })
        .collect();
    Ok(Value::Array(models))
}
