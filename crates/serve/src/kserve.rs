//! The Open Inference Protocol (KServe v2 REST): model metadata and
//! `POST /v2/models/{name}/infer`.
//!
//! Inputs: `state` (`[B, ...state dims]`, FP32 / FP64 / INT32 / INT64,
//! converted to the set's dtype; data flat or nested), `policy` (`[B]` or
//! `[1]`: BYTES names or INT32 / INT64 indices), optional `alpha` (`[1]`,
//! FP32 / FP64) and `episode` (`[B]` BYTES ids, server-side episodes).
//! Outputs: `q_values` FP32 `[B, C, A]`, `action` and `greedy_action` INT64
//! `[B]`, `posterior` FP32 `[B, C]` (for the returned action), `legibility`
//! FP32 `[B]`; all of them unless the request names some in `outputs`.

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use super::infer::{self, AppState, Episode, Inference};
use super::reply::ApiError;
use super::state::{kind, leaves, shape_text, StateBuilder};

const INPUTS: &[&str] = &["state", "policy", "alpha", "episode"];
const OUTPUTS: &[&str] = &["q_values", "action", "greedy_action", "posterior", "legibility"];

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct InferRequest {
    id: Option<String>,
    inputs: Vec<InferInput>,
    outputs: Option<Vec<RequestedOutput>>,
    #[allow(dead_code)]
    parameters: Option<Value>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct InferInput {
    name: String,
    shape: Vec<i64>,
    datatype: String,
    data: Value,
    #[allow(dead_code)]
    parameters: Option<Value>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RequestedOutput {
    name: String,
    #[allow(dead_code)]
    parameters: Option<Value>,
}

#[derive(Debug, Serialize)]
pub struct InferResponse {
    model_name: String,
    model_version: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    id: Option<String>,
    outputs: Vec<Value>,
}

pub const VERSION: &str = "1";

fn datatype(dtype: candle_core::DType) -> &'static str {
    match dtype {
        candle_core::DType::I64 => "INT64",
        _ => "FP32",
    }
}

/// `GET /v2/models/{name}`.
pub fn metadata(app: &AppState) -> Value {
    let m = &app.model;
    let mut state_shape: Vec<i64> = vec![-1];
    state_shape.extend(m.dims.iter().map(|&d| d as i64));
    let (c, a) = (m.n_policies() as i64, m.n_actions as i64);
    json!({
        "name": m.name,
        "versions": [VERSION],
        "platform": "legible",
        "inputs": [
            {"name": "state", "datatype": datatype(m.dtype), "shape": state_shape},
            {"name": "policy", "datatype": "BYTES", "shape": [-1]},
            {"name": "alpha", "datatype": "FP64", "shape": [1]},
            {"name": "episode", "datatype": "BYTES", "shape": [-1]},
        ],
        "outputs": [
            {"name": "q_values", "datatype": "FP32", "shape": [-1, c, a]},
            {"name": "action", "datatype": "INT64", "shape": [-1]},
            {"name": "greedy_action", "datatype": "INT64", "shape": [-1]},
            {"name": "posterior", "datatype": "FP32", "shape": [-1, c]},
            {"name": "legibility", "datatype": "FP32", "shape": [-1]},
        ],
        "parameters": {
            "policies": m.policies,
            "n_actions": m.n_actions,
            "alpha": m.alpha,
            "observer": m.observer,
            "form": m.form,
            "max_batch": app.config.max_batch,
        },
    })
}

pub async fn infer(app: &AppState, body: &[u8]) -> Result<InferResponse, ApiError> {
    let req: InferRequest = serde_json::from_slice(body)
        .map_err(|e| ApiError::bad_request(format!("malformed request body: {e}")))?;
    let wanted = requested_outputs(&req)?;
    let inf = parse(app, &req)?;
    let b = inf.rows;
    let rows = infer::run(app, inf).await?;
    let (c, a) = (app.model.n_policies(), app.model.n_actions);
    let mut outputs = Vec::new();
    for name in wanted {
        let (datatype, shape, data): (&str, Vec<usize>, Value) = match name {
            "q_values" => (
                "FP32",
                vec![b, c, a],
                json!(rows
                    .iter()
                    .flat_map(|r| r.q.iter().copied())
                    .collect::<Vec<f32>>()),
            ),
            "action" => (
                "INT64",
                vec![b],
                json!(rows.iter().map(|r| r.action as i64).collect::<Vec<_>>()),
            ),
            "greedy_action" => (
                "INT64",
                vec![b],
                json!(rows.iter().map(|r| r.greedy as i64).collect::<Vec<_>>()),
            ),
            "posterior" => (
                "FP32",
                vec![b, c],
                json!(rows
                    .iter()
                    .flat_map(|r| r.posterior.iter().copied())
                    .collect::<Vec<f32>>()),
            ),
            _ => (
                "FP32",
                vec![b],
                json!(rows.iter().map(|r| r.legibility).collect::<Vec<_>>()),
            ),
        };
        outputs.push(json!({"name": name, "datatype": datatype, "shape": shape, "data": data}));
    }
    Ok(InferResponse {
        model_name: app.model.name.clone(),
        model_version: VERSION,
        id: req.id,
        outputs,
    })
}

fn requested_outputs(req: &InferRequest) -> Result<Vec<&'static str>, ApiError> {
    let Some(outs) = &req.outputs else {
        return Ok(OUTPUTS.to_vec());
    };
    outs.iter()
        .map(|o| {
            OUTPUTS.iter().copied().find(|n| *n == o.name).ok_or_else(|| {
                ApiError::bad_request(format!(
                    "unknown output '{}' (outputs: {})",
                    o.name,
                    OUTPUTS.join(", ")
                ))
            })
        })
        .collect()
}

fn parse(app: &AppState, req: &InferRequest) -> Result<Inference, ApiError> {
    let m = &app.model;
    for (i, inp) in req.inputs.iter().enumerate() {
        if !INPUTS.contains(&inp.name.as_str()) {
            return Err(ApiError::bad_request(format!(
                "unknown input '{}' (inputs: {})",
                inp.name,
                INPUTS.join(", ")
            )));
        }
        if req.inputs[..i].iter().any(|p| p.name == inp.name) {
            return Err(ApiError::bad_request(format!(
                "input '{}' is given twice",
                inp.name
            )));
        }
    }
    let find = |name: &str| req.inputs.iter().find(|i| i.name == name);
    let state = find("state").ok_or_else(|| ApiError::bad_request("missing input 'state'"))?;
    let shape = &state.shape;
    let dims_ok =
        shape.len() == m.dims.len() + 1 && shape[1..].iter().zip(&m.dims).all(|(&s, &d)| s == d as i64);
    if !dims_ok || shape[0] < 1 {
        return Err(ApiError::bad_request(format!(
            "input 'state': shape {shape:?}, the set takes [B, {}] (B >= 1)",
            shape_text(&m.dims).trim_matches(['[', ']'])
        )));
    }
    let rows = shape[0] as usize;
    let values = leaves(&state.data);
    let want = rows.saturating_mul(m.dims.iter().product::<usize>());
    if values.len() != want {
        return Err(ApiError::bad_request(format!(
            "input 'state': shape {shape:?} holds {want} values, data has {}",
            values.len()
        )));
    }
    let mut b = StateBuilder::new(m.dtype);
    b.push_tensor(&values, &state.datatype, "input 'state'")?;

    let pursued = match find("policy") {
        None if m.n_policies() == 1 => vec![0; rows],
        None => {
            return Err(ApiError::bad_request(format!(
                "missing input 'policy': the pursued policy per row, one of {}",
                m.policies.join(", ")
            )))
        }
        Some(p) => {
            let v = per_row(p, rows)?;
            v.iter()
                .enumerate()
                .map(|(i, x)| match (p.datatype.as_str(), x) {
                    ("BYTES", Value::String(name)) => m.policy(name, &format!("input 'policy'.data[{i}]")),
                    ("INT32" | "INT64", Value::Number(n)) => n
                        .as_u64()
                        .map(|k| k as usize)
                        .filter(|&k| k < m.n_policies())
                        .ok_or_else(|| {
                            ApiError::bad_request(format!(
                                "input 'policy'.data[{i}]: {n} is not a policy index (0..{})",
                                m.n_policies()
                            ))
                        }),
                    (dt @ ("BYTES" | "INT32" | "INT64"), other) => Err(ApiError::bad_request(format!(
                        "input 'policy'.data[{i}]: datatype {dt} but the value is {}",
                        kind(other)
                    ))),
                    (dt, _) => Err(ApiError::bad_request(format!(
                        "input 'policy': datatype {dt}, expected BYTES (names) or INT32/INT64 (indices)"
                    ))),
                })
                .collect::<Result<Vec<_>, _>>()?
        }
    };
    let alpha = match find("alpha") {
        None => None,
        Some(x) => {
            let v = leaves(&x.data);
            match (x.datatype.as_str(), v.as_slice()) {
                ("FP32" | "FP64", [Value::Number(n)]) => n.as_f64(),
                _ => {
                    return Err(ApiError::bad_request(format!(
                        "input 'alpha': expected one FP32 or FP64 value, got {} {}",
                        x.datatype,
                        kind(&x.data)
                    )))
                }
            }
        }
    };
    let episodes = match find("episode") {
        None => vec![Episode::None; rows],
        Some(e) => per_row(e, rows)?
            .into_iter()
            .enumerate()
            .map(|(i, v)| match (e.datatype.as_str(), v) {
                ("BYTES", Value::String(id)) if !id.is_empty() => {
                    Episode::server(id, &format!("input 'episode'.data[{i}]"))
                }
                (_, v) => Err(ApiError::bad_request(format!(
                    "input 'episode'.data[{i}]: expected a non-empty BYTES id, got {} {}",
                    e.datatype,
                    kind(&v)
                ))),
            })
            .collect::<Result<Vec<_>, _>>()?,
    };
    Ok(Inference {
        rows,
        states: b.finish(),
        pursued,
        alpha: m.alpha(alpha)?,
        episodes,
        previous_actions: vec![None; rows],
    })
}

/// An input of shape `[B]` (or `[1]`, for every row) as one value per row.
fn per_row(inp: &InferInput, rows: usize) -> Result<Vec<Value>, ApiError> {
    let v: Vec<Value> = leaves(&inp.data).into_iter().cloned().collect();
    let shape_ok = inp.shape.len() == 1 && (inp.shape[0] == rows as i64 || inp.shape[0] == 1);
    if !shape_ok || v.len() as i64 != inp.shape[0] {
        return Err(ApiError::bad_request(format!(
            "input '{}': shape {:?} with {} values, expected [{rows}] (or [1] for every row)",
            inp.name,
            inp.shape,
            v.len()
        )));
    }
    Ok(if v.len() == rows {
        v
    } else {
        vec![v[0].clone(); rows]
    })
}
