//! The KServe v2 gRPC protocol (`inference.GRPCInferenceService`, as
//! Triton has it) on tonic, served by axum on its own port
//! (`--grpc-addr`) on the same runtime. Every RPC answers from what the
//! HTTP routes answer from (`kserve`, `triton`), and `ModelInfer` runs
//! through `kserve::run`, so both transports share the parsing, the checks
//! and the batcher. Tensors come in as typed `contents` or as
//! `raw_input_contents`; outputs go back as `raw_output_contents`, as
//! Triton sends them. `ModelStreamInfer` (bidirectional streaming, how
//! tritonclient's `start_stream` / `async_stream_infer` send sequences)
//! answers each request of a stream in order, an error as the response's
//! `error_message` without closing the stream, as Triton does.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

use axum::http::StatusCode;
use serde_json::Value;
use tonic::codegen::tokio_stream::wrappers::ReceiverStream;
use tonic::codegen::tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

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

/// One inference, as `ModelInfer` and each request of `ModelStreamInfer`
/// run it.
async fn infer_one(served: &Served, r: pb::ModelInferRequest) -> Result<pb::ModelInferResponse, ApiError> {
    let app = served.find(&r.model_name, Some(&r.model_version))?;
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
}

/// `ModelStreamInfer`'s answers.
type ResponseStream =
    std::pin::Pin<Box<dyn Stream<Item = Result<pb::ModelStreamInferResponse, Status>> + Send>>;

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
    let sb = &c["sequence_batching"];
    let oldest = &sb["oldest"];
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
        // One scheduling choice in the protobuf: the sequence batcher,
        // whose "oldest" strategy batches requests of many sequences (and
        // requests outside any) as the dynamic batcher does.
        scheduling_choice: Some(pb::model_config::SchedulingChoice::SequenceBatching(
            pb::ModelSequenceBatching {
                max_sequence_idle_microseconds: sb["max_sequence_idle_microseconds"].as_u64().unwrap_or(0),
                strategy_choice: Some(pb::model_sequence_batching::StrategyChoice::Oldest(
                    pb::model_sequence_batching::StrategyOldest {
                        max_candidate_sequences: oldest["max_candidate_sequences"]
                            .as_u64()
                            .unwrap_or(0)
                            .min(i32::MAX as u64) as i32,
                        preferred_batch_size: vec![],
                        max_queue_delay_microseconds: oldest["max_queue_delay_microseconds"]
                            .as_u64()
                            .unwrap_or(0),
                        preserve_ordering: false,
                    },
                )),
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

/// Request parameters as the HTTP JSON has them (the sequence extension's
/// `sequence_id` arrives as `int64_param`, `uint64_param` or
/// `string_param`, its flags as `bool_param`).
fn parameters(p: &HashMap<String, pb::InferParameter>) -> serde_json::Map<String, Value> {
    use pb::infer_parameter::ParameterChoice as P;
    p.iter()
        .filter_map(|(k, v)| {
            let v = match v.parameter_choice.as_ref()? {
                P::BoolParam(b) => Value::Bool(*b),
                P::Int64Param(i) => Value::from(*i),
                P::Uint64Param(u) => Value::from(*u),
                P::StringParam(s) => Value::String(s.clone()),
                P::DoubleParam(d) => serde_json::Number::from_f64(*d).map(Value::Number)?,
            };
            Some((k.clone(), v))
        })
        .collect()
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
        parameters: Some(parameters(&r.parameters)),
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
        let result = infer_one(&self.app, r.into_inner()).await;
        self.app
            .metrics
            .record_latency("grpc", "ModelInfer", start.elapsed());
        self.answer("ModelInfer", result)
    }

    type ModelStreamInferStream = ResponseStream;

    /// Each request of the stream in turn (a sequence's steps stay in
    /// order), each answer or error sent back before the next is read.
    async fn model_stream_infer(
        &self,
        r: Request<Streaming<pb::ModelInferRequest>>,
    ) -> Result<Response<Self::ModelStreamInferStream>, Status> {
        let mut incoming = r.into_inner();
        let served = self.app.clone();
        let (tx, rx) = tokio::sync::mpsc::channel(16);
        tokio::spawn(async move {
            loop {
                let req = match incoming.message().await {
                    Ok(Some(req)) => req,
                    // The client closed its side, or the stream broke.
                    Ok(None) | Err(_) => break,
                };
                let start = Instant::now();
                let (id, model_name, model_version) =
                    (req.id.clone(), req.model_name.clone(), req.model_version.clone());
                let result = infer_one(&served, req).await;
                served
                    .metrics
                    .record_latency("grpc", "ModelStreamInfer", start.elapsed());
                let code = result.as_ref().map(|_| 200).unwrap_or_else(|e| e.status.as_u16());
                served.metrics.record_request("grpc", "ModelStreamInfer", code);
                let msg = match result {
                    Ok(resp) => pb::ModelStreamInferResponse {
                        error_message: String::new(),
                        infer_response: Some(resp),
                    },
                    // Triton's form: the error in the message, the stream open.
                    Err(e) => pb::ModelStreamInferResponse {
                        error_message: e.message,
                        infer_response: Some(pb::ModelInferResponse {
                            model_name,
                            model_version,
                            id,
                            ..Default::default()
                        }),
                    },
                };
                if tx.send(Ok(msg)).await.is_err() {
                    break;
                }
            }
        });
        let stream: ResponseStream = Box::pin(ReceiverStream::new(rx));
        Ok(Response::new(stream))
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
