//! The KServe v2 gRPC protocol (`inference.GRPCInferenceService`, as
//! Triton has it) on tonic, served by axum on its own port
//! (`--grpc-addr`) on the same runtime. Every RPC answers from what the
//! HTTP routes answer from (`kserve`, `triton`), and `ModelInfer` runs
//! through `kserve::run`, so both transports share the parsing, the checks
//! and the batcher. Tensors come in as typed `contents` or as
//! `raw_input_contents`; outputs go back as `raw_output_contents`, as
//! Triton sends them.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

use axum::http::StatusCode;
use serde_json::Value;
use tonic::{Request, Response, Status};

use super::binary;
use super::infer::{is_ready, AppState};
use super::kserve::{self, InferInput, InferRequest, RequestedOutput};
use super::reply::ApiError;
use super::repository::Served;
use super::triton;

/// The messages and the service trait generated from
/// `proto/grpc_service.proto`.
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod pb {
    tonic::include_proto!("inference");
}

use pb::grpc_inference_service_server::{GrpcInferenceService, GrpcInferenceServiceServer};

/// The gRPC service as an axum router (HTTP/2), for its own listener.
pub fn router(app: Arc<Served>) -> axum::Router {
    let limit = app.config.max_body_bytes;
    let service = GrpcInferenceServiceServer::new(Grpc { app }).max_decoding_message_size(limit);
    tonic::service::Routes::new(service).into_axum_router()
}

struct Grpc {
    app: Arc<Served>,
}

/// An [`ApiError`] as the gRPC status of the same meaning.
fn status(e: ApiError) -> Status {
    let code = match e.status {
        StatusCode::BAD_REQUEST => tonic::Code::InvalidArgument,
        StatusCode::NOT_FOUND => tonic::Code::NotFound,
        StatusCode::CONFLICT => tonic::Code::Aborted,
        StatusCode::PAYLOAD_TOO_LARGE => tonic::Code::ResourceExhausted,
        StatusCode::SERVICE_UNAVAILABLE => tonic::Code::Unavailable,
        StatusCode::GATEWAY_TIMEOUT => tonic::Code::DeadlineExceeded,
        _ => tonic::Code::Internal,
    };
    Status::new(code, e.message)
}

impl Grpc {
    /// Counts the answer in the metrics as route `{method}`, protocol
    /// `grpc`, with the
    /// HTTP status of the same meaning, and turns it into a gRPC reply.
    fn answer<T>(&self, method: &str, r: Result<T, ApiError>) -> Result<Response<T>, Status> {
        let code = r.as_ref().map(|_| 200).unwrap_or_else(|e| e.status.as_u16());
        self.app.metrics.record_request("grpc", method, code);
        r.map(Response::new).map_err(status)
    }

    /// The model and version the request names ("": the default
    /// version), or NOT_FOUND / UNAVAILABLE saying why not.
    fn check(&self, name: &str, version: &str) -> Result<&Arc<AppState>, ApiError> {
        self.app.find(name, Some(version))
    }
}

fn text(v: &Value) -> String {
    v.as_str().unwrap_or_default().to_string()
}

fn ints(v: &Value) -> Vec<i64> {
    v.as_array()
        .map(|a| a.iter().filter_map(Value::as_i64).collect())
        .unwrap_or_default()
}

fn tensor_metadata(v: &Value) -> Vec<pb::model_metadata_response::TensorMetadata> {
    v.as_array()
        .into_iter()
        .flatten()
        .map(|t| pb::model_metadata_response::TensorMetadata {
            name: text(&t["name"]),
            datatype: text(&t["datatype"]),
            shape: ints(&t["shape"]),
        })
        .collect()
}

fn duration(v: &Value) -> Option<pb::StatisticDuration> {
    Some(pb::StatisticDuration {
        count: v["count"].as_u64().unwrap_or(0),
        ns: v["ns"].as_u64().unwrap_or(0),
    })
}

fn data_type(v: &Value) -> i32 {
    pb::DataType::from_str_name(v.as_str().unwrap_or("")).unwrap_or(pb::DataType::TypeInvalid) as i32
}

fn reshape(v: &Value) -> Option<pb::ModelTensorReshape> {
    v.get("reshape").map(|r| pb::ModelTensorReshape {
        shape: ints(&r["shape"]),
    })
}

/// `triton::config`'s JSON as the protobuf `ModelConfig`.
fn model_config(c: &Value) -> pb::ModelConfig {
    let arr = |k: &str| c[k].as_array().cloned().unwrap_or_default();
    let db = &c["dynamic_batching"];
    let qp = &db["default_queue_policy"];
    pb::ModelConfig {
        name: text(&c["name"]),
        platform: text(&c["platform"]),
        backend: text(&c["backend"]),
        version_policy: Some(pb::ModelVersionPolicy {
            policy_choice: Some(pb::model_version_policy::PolicyChoice::Latest(
                pb::model_version_policy::Latest {
                    num_versions: c["version_policy"]["latest"]["num_versions"]
                        .as_u64()
                        .unwrap_or(1) as u32,
                },
            )),
        }),
        max_batch_size: c["max_batch_size"].as_i64().unwrap_or(0) as i32,
        input: arr("input")
            .iter()
            .map(|i| pb::ModelInput {
                name: text(&i["name"]),
                data_type: data_type(&i["data_type"]),
                dims: ints(&i["dims"]),
                reshape: reshape(i),
                optional: i["optional"].as_bool().unwrap_or(false),
            })
            .collect(),
        output: arr("output")
            .iter()
            .map(|o| pb::ModelOutput {
                name: text(&o["name"]),
                data_type: data_type(&o["data_type"]),
                dims: ints(&o["dims"]),
                reshape: reshape(o),
            })
            .collect(),
        instance_group: vec![pb::ModelInstanceGroup {
            name: text(&c["name"]),
            count: 1,
            kind: pb::model_instance_group::Kind::Cpu as i32,
        }],
        scheduling_choice: Some(pb::model_config::SchedulingChoice::DynamicBatching(
            pb::ModelDynamicBatching {
                preferred_batch_size: vec![],
                max_queue_delay_microseconds: db["max_queue_delay_microseconds"].as_u64().unwrap_or(0),
                preserve_ordering: false,
                default_queue_policy: Some(pb::ModelQueuePolicy {
                    timeout_action: pb::model_queue_policy::TimeoutAction::Reject as i32,
                    default_timeout_microseconds: qp["default_timeout_microseconds"].as_u64().unwrap_or(0),
                    allow_timeout_override: false,
                    max_queue_size: qp["max_queue_size"].as_u64().unwrap_or(0).min(u32::MAX as u64) as u32,
                }),
            },
        )),
        parameters: c["parameters"]
            .as_object()
            .into_iter()
            .flatten()
            .map(|(k, v)| {
                let p = pb::ModelParameter {
                    string_value: text(&v["string_value"]),
                };
                (k.clone(), p)
            })
            .collect::<HashMap<_, _>>(),
    }
}

/// One `stats` entry as the protobuf `ModelStatistics`.
fn model_statistics(s: &Value) -> pb::ModelStatistics {
    let i = &s["inference_stats"];
    pb::ModelStatistics {
        name: text(&s["name"]),
        version: text(&s["version"]),
        last_inference: s["last_inference"].as_u64().unwrap_or(0),
        inference_count: s["inference_count"].as_u64().unwrap_or(0),
        execution_count: s["execution_count"].as_u64().unwrap_or(0),
        inference_stats: Some(pb::InferStatistics {
            success: duration(&i["success"]),
            fail: duration(&i["fail"]),
            queue: duration(&i["queue"]),
            compute_input: duration(&i["compute_input"]),
            compute_infer: duration(&i["compute_infer"]),
            compute_output: duration(&i["compute_output"]),
            cache_hit: duration(&i["cache_hit"]),
            cache_miss: duration(&i["cache_miss"]),
        }),
        batch_stats: s["batch_stats"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|b| pb::InferBatchStatistics {
                batch_size: b["batch_size"].as_u64().unwrap_or(0),
                compute_input: duration(&b["compute_input"]),
                compute_infer: duration(&b["compute_infer"]),
                compute_output: duration(&b["compute_output"]),
            })
            .collect(),
    }
}

/// A typed `contents` field as the JSON values `kserve::run` checks.
fn contents(t: &pb::model_infer_request::InferInputTensor) -> Result<Vec<Value>, ApiError> {
    let c = t.contents.clone().unwrap_or_default();
    let floats = |v: Vec<f64>| -> Result<Vec<Value>, ApiError> {
        v.into_iter()
            .enumerate()
            .map(|(i, x)| {
                serde_json::Number::from_f64(x).map(Value::Number).ok_or_else(|| {
                    ApiError::bad_request(format!("input '{}'.data[{i}]: not a finite number", t.name))
                })
            })
            .collect()
    };
    match t.datatype.as_str() {
        "FP32" => floats(c.fp32_contents.into_iter().map(f64::from).collect()),
        "FP64" => floats(c.fp64_contents),
        "INT32" => Ok(c.int_contents.into_iter().map(Value::from).collect()),
        "INT64" => Ok(c.int64_contents.into_iter().map(Value::from).collect()),
        "BYTES" => c
            .bytes_contents
            .into_iter()
            .enumerate()
            .map(|(i, b)| {
                String::from_utf8(b)
                    .map(Value::String)
                    .map_err(|_| ApiError::bad_request(format!("input '{}'.data[{i}]: not UTF-8", t.name)))
            })
            .collect(),
        other => Err(ApiError::bad_request(format!(
            "input '{}': datatype {other} is not accepted (FP32, FP64, INT32, INT64 or BYTES)",
            t.name
        ))),
    }
}

/// A gRPC inference request as the KServe request both transports run.
fn infer_request(r: pb::ModelInferRequest) -> Result<InferRequest, ApiError> {
    let raw = !r.raw_input_contents.is_empty();
    if raw && r.raw_input_contents.len() != r.inputs.len() {
        return Err(ApiError::bad_request(format!(
            "{} raw_input_contents for {} inputs: give one per input, or none",
            r.raw_input_contents.len(),
            r.inputs.len()
        )));
    }
    let mut inputs = Vec::with_capacity(r.inputs.len());
    for (k, t) in r.inputs.iter().enumerate() {
        let values = if raw {
            let count = t.shape.iter().try_fold(1usize, |n, &d| {
                usize::try_from(d).ok().and_then(|d| n.checked_mul(d))
            });
            let count = count.ok_or_else(|| {
                ApiError::bad_request(format!(
                    "input '{}': shape {:?} is not a tensor's",
                    t.name, t.shape
                ))
            })?;
            binary::decode(&r.raw_input_contents[k], &t.datatype, count, &t.name)?
        } else {
            contents(t)?
        };
        inputs.push(InferInput {
            name: t.name.clone(),
            shape: t.shape.clone(),
            datatype: t.datatype.clone(),
            data: Some(Value::Array(values)),
            parameters: None,
        });
    }
    let mut outputs = Vec::with_capacity(r.outputs.len());
    for o in &r.outputs {
        if o.parameters.contains_key("classification") {
            return Err(ApiError::bad_request(format!(
                "output '{}': the classification extension is not implemented",
                o.name
            )));
        }
        outputs.push(RequestedOutput {
            name: o.name.clone(),
            parameters: None,
        });
    }
    Ok(InferRequest {
        id: (!r.id.is_empty()).then_some(r.id),
        inputs,
        outputs: (!outputs.is_empty()).then_some(outputs),
        parameters: None,
    })
}

#[tonic::async_trait]
impl GrpcInferenceService for Grpc {
    async fn server_live(
        &self,
        _: Request<pb::ServerLiveRequest>,
    ) -> Result<Response<pb::ServerLiveResponse>, Status> {
        self.answer("ServerLive", Ok(pb::ServerLiveResponse { live: true }))
    }

    async fn server_ready(
        &self,
        _: Request<pb::ServerReadyRequest>,
    ) -> Result<Response<pb::ServerReadyResponse>, Status> {
        let ready = self.app.is_ready();
        self.answer("ServerReady", Ok(pb::ServerReadyResponse { ready }))
    }

    async fn model_ready(
        &self,
        r: Request<pb::ModelReadyRequest>,
    ) -> Result<Response<pb::ModelReadyResponse>, Status> {
        let r = r.into_inner();
        let ready = self.check(&r.name, &r.version).is_ok_and(|m| is_ready(m));
        self.answer("ModelReady", Ok(pb::ModelReadyResponse { ready }))
    }

    async fn server_metadata(
        &self,
        _: Request<pb::ServerMetadataRequest>,
    ) -> Result<Response<pb::ServerMetadataResponse>, Status> {
        let m = pb::ServerMetadataResponse {
            name: "legible".to_string(),
            version: env!("CARGO_PKG_VERSION").to_string(),
            extensions: triton::EXTENSIONS.iter().map(|e| e.to_string()).collect(),
        };
        self.answer("ServerMetadata", Ok(m))
    }

    async fn model_metadata(
        &self,
        r: Request<pb::ModelMetadataRequest>,
    ) -> Result<Response<pb::ModelMetadataResponse>, Status> {
        let r = r.into_inner();
        let m = self.check(&r.name, &r.version).map(|app| {
            let j = kserve::metadata(app);
            pb::ModelMetadataResponse {
                name: text(&j["name"]),
                versions: app.versions.clone(),
                platform: text(&j["platform"]),
                inputs: tensor_metadata(&j["inputs"]),
                outputs: tensor_metadata(&j["outputs"]),
            }
        });
        self.answer("ModelMetadata", m)
    }

    async fn model_infer(
        &self,
        r: Request<pb::ModelInferRequest>,
    ) -> Result<Response<pb::ModelInferResponse>, Status> {
        let start = Instant::now();
        let r = r.into_inner();
        let run = async {
            let app = self.check(&r.model_name, &r.model_version)?;
            let (model_name, version) = (r.model_name.clone(), app.version.clone());
            let req = infer_request(r)?;
            let tensors = kserve::run(app, &req).await?;
            let mut outputs = Vec::with_capacity(tensors.len());
            let mut raw = Vec::with_capacity(tensors.len());
            for t in &tensors {
                outputs.push(pb::model_infer_response::InferOutputTensor {
                    name: t.name.to_string(),
                    datatype: t.datatype().to_string(),
                    shape: t.shape.iter().map(|&d| d as i64).collect(),
                    parameters: HashMap::new(),
                    contents: None,
                });
                let mut bytes = Vec::new();
                t.data.write_le(&mut bytes);
                raw.push(bytes);
            }
            Ok(pb::ModelInferResponse {
                model_name,
                model_version: version,
                id: req.id.unwrap_or_default(),
                parameters: HashMap::new(),
                outputs,
                raw_output_contents: raw,
            })
        };
        let result = run.await;
        self.app
            .metrics
            .record_latency("grpc", "ModelInfer", start.elapsed());
        self.answer("ModelInfer", result)
    }

    async fn model_statistics(
        &self,
        r: Request<pb::ModelStatisticsRequest>,
    ) -> Result<Response<pb::ModelStatisticsResponse>, Status> {
        let r = r.into_inner();
        // No name: every model that loaded.
        let checked = if r.name.is_empty() {
            Ok(self.app.loaded().collect::<Vec<_>>())
        } else {
            self.check(&r.name, &r.version).map(|m| vec![m])
        };
        let s = checked.map(|models| pb::ModelStatisticsResponse {
            model_stats: models
                .into_iter()
                .map(|m| model_statistics(&triton::stats(m)))
                .collect(),
        });
        self.answer("ModelStatistics", s)
    }

    async fn repository_index(
        &self,
        r: Request<pb::RepositoryIndexRequest>,
    ) -> Result<Response<pb::RepositoryIndexResponse>, Status> {
        let r = r.into_inner();
        let body = serde_json::json!({"ready": r.ready}).to_string();
        let index =
            triton::repository_index(&self.app, body.as_bytes()).map(|j| pb::RepositoryIndexResponse {
                models: j
                    .as_array()
                    .into_iter()
                    .flatten()
                    .map(|m| pb::repository_index_response::ModelIndex {
                        name: text(&m["name"]),
                        version: text(&m["version"]),
                        state: text(&m["state"]),
                        reason: text(&m["reason"]),
                    })
                    .collect(),
            });
        self.answer("RepositoryIndex", index)
    }

    async fn model_config(
        &self,
        r: Request<pb::ModelConfigRequest>,
    ) -> Result<Response<pb::ModelConfigResponse>, Status> {
        let r = r.into_inner();
        let c = self.check(&r.name, &r.version).map(|m| pb::ModelConfigResponse {
            config: Some(model_config(&triton::config(m))),
        });
        self.answer("ModelConfig", c)
    }
}
