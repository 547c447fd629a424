//! The HTTP surface: routes, the body limit, JSON 404 / 405 answers, and
//! the middleware that counts every answer in the metrics.

use std::sync::Arc;
use std::time::Instant;

use axum::body::{Body, Bytes};
use axum::extract::rejection::BytesRejection;
use axum::extract::{DefaultBodyLimit, MatchedPath, Path, Request, State};
use axum::http::{header, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use serde_json::json;

use super::infer::{is_ready, AppState};
use super::reply::{json, reply, ApiError};
use super::{act, kserve};

type App = State<Arc<AppState>>;

/// Every route, with the state and layers.
pub fn router(app: Arc<AppState>) -> Router {
    let limit = app.config.max_body_bytes;
    Router::new()
        .route("/v2", get(server_metadata))
        .route("/v2/health/live", get(live))
        .route("/v2/health/ready", get(ready))
        .route("/v2/models/{name}", get(model_metadata))
        .route("/v2/models/{name}/ready", get(model_ready))
        .route("/v2/models/{name}/infer", post(infer))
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
    app.metrics.record_request(&route, resp.status().as_u16());
    if route.ends_with("/infer") || route == "/v1/act" {
        app.metrics.record_latency(&route, start.elapsed());
    }
    resp
}

/// A request body, or the error naming why it could not be read (413 when
/// it is larger than `--max-body-bytes`).
fn body(app: &AppState, b: Result<Bytes, BytesRejection>) -> Result<Bytes, ApiError> {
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

fn check_model(app: &AppState, name: &str) -> Result<(), ApiError> {
    if name == app.model.name {
        Ok(())
    } else {
        Err(ApiError::not_found(format!(
            "unknown model '{name}': this server serves '{}'",
            app.model.name
        )))
    }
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
            "extensions": [],
            "models": [app.model.name],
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
    let ok = is_ready(&app);
    let status = if ok {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    json(status, &json!({"ready": ok}))
}

async fn model_metadata(State(app): App, Path(name): Path<String>) -> Response {
    reply(check_model(&app, &name).map(|_| kserve::metadata(&app)))
}

async fn model_ready(State(app): App, Path(name): Path<String>) -> Response {
    match check_model(&app, &name) {
        Err(e) => e.into_response(),
        Ok(()) => ready(State(app)).await,
    }
}

async fn infer(State(app): App, Path(name): Path<String>, b: Result<Bytes, BytesRejection>) -> Response {
    let run = async {
        check_model(&app, &name)?;
        let b = body(&app, b)?;
        kserve::infer(&app, &b).await
    };
    reply(run.await)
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
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")],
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
