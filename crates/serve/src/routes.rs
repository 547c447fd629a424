//! The HTTP surface: routes, the body limit, JSON 404 / 405 answers, and
//! the middleware that counts every answer in the metrics. Every model
//! route also answers under `/v2/models/{name}/versions/{version}`, as
//! Triton's do.

use std::sync::Arc;
use std::time::Instant;

use axum::body::{Body, Bytes};
use axum::extract::rejection::BytesRejection;
use axum::extract::{DefaultBodyLimit, MatchedPath, Path, Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use serde::Deserialize;
use serde_json::json;

use super::infer::is_ready;
use super::infer::AppState;
use super::reply::{json, reply, ApiError};
use super::repository::Served;
use super::{act, binary, kserve, metrics, triton};

type App = State<Arc<Served>>;

/// Every route, with the state and layers.
pub fn router(app: Arc<Served>) -> Router {
    let limit = app.config.max_body_bytes;
    Router::new()
        .route("/v2", get(server_metadata))
        .route("/v2/health/live", get(live))
        .route("/v2/health/ready", get(ready))
        .route("/v2/models/{name}", get(model_metadata))
        .route("/v2/models/{name}/ready", get(model_ready))
        .route("/v2/models/{name}/infer", post(infer))
        .route("/v2/models/{name}/config", get(model_config))
        .route("/v2/models/{name}/stats", get(model_stats))
        .route("/v2/models/{name}/versions/{version}", get(model_metadata))
        .route("/v2/models/{name}/versions/{version}/ready", get(model_ready))
        .route("/v2/models/{name}/versions/{version}/infer", post(infer))
        .route("/v2/models/{name}/versions/{version}/config", get(model_config))
        .route("/v2/models/{name}/versions/{version}/stats", get(model_stats))
        .route("/v2/models/stats", get(all_stats))
        .route("/v2/repository/index", post(repository_index))
        .route("/v1/act", post(act_route))
        .route("/metrics", get(metrics))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(limit))
        .layer(middleware::from_fn_with_state(app.clone(), track))
        .with_state(app)
}

/// Counts the answer by route template and status; times inference routes.
async fn track(State(app): App, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "(unmatched)".to_string());
    let start = Instant::now();
    let resp = next.run(req).await;
    app.metrics.record_request("http", &route, resp.status().as_u16());
    if route.ends_with("/infer") || route == "/v1/act" {
        app.metrics.record_latency("http", &route, start.elapsed());
    }
    resp
}

/// A request body, or the error naming why it could not be read (413 when
/// it is larger than `--max-body-bytes`).
fn body(app: &Served, b: Result<Bytes, BytesRejection>) -> Result<Bytes, ApiError> {
    b.map_err(|r| {
        let status = r.status();
        if status == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::new(
                status,
                format!(
                    "request body larger than the limit of {} bytes",
                    app.config.max_body_bytes
                ),
            )
        } else {
            ApiError::new(status, format!("cannot read the request body: {}", r.body_text()))
        }
    })
}

/// A model route's path: the model's name and, under `/versions/{v}`, its
/// version.
#[derive(Debug, Deserialize)]
struct ModelPath {
    name: String,
    version: Option<String>,
}

/// The model a route names, or the 404 / 503 saying why not.
fn check_model<'a>(app: &'a Served, path: &ModelPath) -> Result<&'a Arc<AppState>, ApiError> {
    app.find(&path.name, path.version.as_deref())
}

/// KServe v2 server metadata, plus what the engine runs with (`engine`:
/// SIMD level, detected level, thread cap, CPU model), so a client can see
/// which kernels serve it.
async fn server_metadata(State(app): App) -> Response {
    use legible_core::engine::{machine, simd, threads};
    json(
        StatusCode::OK,
        &json!({
            "name": "legible",
            "version": env!("CARGO_PKG_VERSION"),
            "extensions": triton::EXTENSIONS,
            "models": app.names(),
            "engine": {
                "simd": simd::level().name(),
                "simd_detected": simd::SimdLevel::detect().name(),
                "threads": threads::max_threads(),
                "cpu": machine::cpu_model(),
            },
        }),
    )
}

async fn live() -> Response {
    json(StatusCode::OK, &json!({"live": true}))
}

async fn ready(State(app): App) -> Response {
    let ok = app.is_ready();
    let status = if ok {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    json(status, &json!({"ready": ok}))
}

async fn model_metadata(State(app): App, Path(path): Path<ModelPath>) -> Response {
    reply(check_model(&app, &path).map(|m| kserve::metadata(m)))
}

async fn model_ready(State(app): App, Path(path): Path<ModelPath>) -> Response {
    match check_model(&app, &path) {
        Err(e) => e.into_response(),
        Ok(m) => {
            let ok = is_ready(m);
            let status = if ok {
                StatusCode::OK
            } else {
                StatusCode::SERVICE_UNAVAILABLE
            };
            json(status, &json!({"ready": ok}))
        }
    }
}

async fn model_config(State(app): App, Path(path): Path<ModelPath>) -> Response {
    reply(check_model(&app, &path).map(|m| triton::config(m)))
}

async fn model_stats(State(app): App, Path(path): Path<ModelPath>) -> Response {
    reply(check_model(&app, &path).map(|m| json!({"model_stats": [triton::stats(m)]})))
}

async fn all_stats(State(app): App) -> Response {
    let all: Vec<_> = app.loaded().map(|m| triton::stats(m)).collect();
    reply(Ok(json!({"model_stats": all})))
}

async fn repository_index(State(app): App, b: Result<Bytes, BytesRejection>) -> Response {
    reply(body(&app, b).and_then(|b| triton::repository_index(&app, &b)))
}

async fn infer(
    State(app): App,
    Path(path): Path<ModelPath>,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> Response {
    let run = async {
        let m = check_model(&app, &path)?;
        let b = body(&app, b)?;
        let length =
            match headers.get(binary::HEADER_LENGTH) {
                None => None,
                Some(v) => Some(v.to_str().map_err(|_| {
                    ApiError::bad_request("header Inference-Header-Content-Length is not text")
                })?),
            };
        if app.config.bench_echo {
            return echo(m, length, &b).await;
        }
        kserve::infer(m, length, &b).await
    };
    match run.await {
        Ok(r) => r.into_response(),
        Err(e) => e.into_response(),
    }
}

/// `--bench-echo`: the first answer, computed, then its bytes again for
/// every request, unread: the do-nothing server benchmarks compare with.
async fn echo(app: &AppState, length: Option<&str>, body: &[u8]) -> Result<binary::EncodedReply, ApiError> {
    if let Some(r) = app.echo.get() {
        return Ok(r.clone());
    }
    let r = kserve::infer(app, length, body).await?;
    Ok(app.echo.get_or_init(|| r).clone())
}

async fn act_route(State(app): App, b: Result<Bytes, BytesRejection>) -> Response {
    let run = async {
        let b = body(&app, b)?;
        act::handle(&app, &b).await
    };
    reply(run.await)
}

async fn metrics(State(app): App) -> Response {
    (
        StatusCode::OK,
        [(header::CONTENT_TYPE, metrics::CONTENT_TYPE)],
        Body::from(app.metrics.render()),
    )
        .into_response()
}

async fn not_found(req: Request) -> Response {
    ApiError::not_found(format!("no route {} {}", req.method(), req.uri().path())).into_response()
}

async fn method_not_allowed(req: Request) -> Response {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        format!("method {} is not allowed on {}", req.method(), req.uri().path()),
    )
    .into_response()
}
