//! The Open Inference Protocol (KServe v2 REST): model metadata and
//! `POST /v2/models/{name}[/versions/{v}]/infer`, JSON or with Triton's
//! binary tensor data extension (`binary`), mixed freely per tensor.
//!
//! Inputs: `state` (`[B, ...state dims]`, FP32 / FP64 / INT32 / INT64,
//! converted to the set's dtype; data flat or nested), optional `policy`
//! (`[B]` or `[1]`: BYTES names or INT32 / INT64 indices), optional `alpha`
//! (`[1]`, FP32 / FP64) and `episode` (`[B]` BYTES ids, server-side
//! episodes); the sequence extension's request parameters (`sequence`).
//! Outputs with `policy`: `q_values` FP32 `[B, C, A]`, `action` and
//! `greedy_action` INT64 `[B]`, `posterior` FP32 `[B, C]` (for the returned
//! action), `legibility` FP32 `[B]`. Without it (a state-only request, what
//! generic KServe tooling sends): `q_values`, `greedy_actions` INT64
//! `[B, C]` (each policy's greedy action) and `posteriors` FP32 `[B, A, C]`
//! (the observer's posterior over the policies for every candidate
//! action). All of them unless the request names some in `outputs`.
//! An output is binary when it asks for `parameters.binary_data`, or when
//! the request's `parameters.binary_data_output` is true.

use serde::{Deserialize, Serialize};
use serde_json::{json, Map, Value};

use super::binary::{self, Chunks, EncodedReply, OutputData};
use super::infer::{self, AppState, Episode, Inference};
use super::params::flag;
use super::reply::ApiError;
use super::sequence::Sequence;
use super::state::{kind, leaves, shape_text, StateBuilder};
use legible_head::argmax_lowest;

const INPUTS: &[&str] = &["state", "policy", "alpha", "episode"];
const OUTPUTS: &[&str] = &[
    "q_values",
    "action",
    "greedy_action",
    "posterior",
    "legibility",
    "greedy_actions",
    "posteriors",
];
/// A request with a pursued policy answers these by default.
const PURSUED_OUTPUTS: &[&str] = &["q_values", "action", "greedy_action", "posterior", "legibility"];
/// A state-only request's outputs (the others need a pursued policy).
const STATE_ONLY_OUTPUTS: &[&str] = &["q_values", "greedy_actions", "posteriors"];

/// A KServe inference request (the HTTP JSON; the gRPC transport builds
/// the same). Fields the server does not use (`model_name`,
/// `model_version`, ... as some clients send) are ignored, as Triton's and
/// KServe's servers ignore them; the fields it uses are checked.
#[derive(Debug, Deserialize)]
pub struct InferRequest {
    pub id: Option<String>,
    pub inputs: Vec<InferInput>,
    pub outputs: Option<Vec<RequestedOutput>>,
    /// `binary_data_output` and the sequence extension's `sequence_id`,
    /// `sequence_start`, `sequence_end` are read; others (`priority`,
    /// `timeout`, ...) are accepted and ignored.
    pub parameters: Option<Map<String, Value>>,
}

/// One input tensor.
#[derive(Debug, Deserialize)]
pub struct InferInput {
    pub name: String,
    pub shape: Vec<i64>,
    pub datatype: String,
    /// Absent when the tensor is binary (`parameters.binary_data_size`).
    pub data: Option<Value>,
    pub parameters: Option<Map<String, Value>>,
}

impl InferInput {
    /// The tensor's values (binary ones already decoded by [`resolve`]).
    fn data(&self) -> &Value {
        self.data.as_ref().unwrap_or(&Value::Null)
    }
}

/// An output the request asks for.
#[derive(Debug, Deserialize)]
pub struct RequestedOutput {
    pub name: String,
    pub parameters: Option<Map<String, Value>>,
}

#[derive(Debug, Serialize)]
struct ResponseHeader<'a> {
    model_name: &'a str,
    model_version: &'a str,
    #[serde(skip_serializing_if = "Option::is_none")]
    id: Option<String>,
    outputs: Vec<OutputHeader<'a>>,
}

/// One output in the answer's JSON: its values in `data`, or where they
/// lie in the binary part (`parameters.binary_data_size`). Serialized as
/// it stands, with no `serde_json::Value` built for it (a lone request's
/// answer is on its critical path).
#[derive(Debug, Serialize)]
struct OutputHeader<'a> {
    name: &'a str,
    datatype: &'a str,
    shape: &'a [usize],
    #[serde(skip_serializing_if = "Option::is_none")]
    parameters: Option<BinaryParameters>,
    #[serde(skip_serializing_if = "Option::is_none")]
    data: Option<&'a OutputData>,
}

#[derive(Debug, Serialize)]
struct BinaryParameters {
    binary_data_size: usize,
}

/// The request's JSON. Parsed plainly first; only a body that fails is
/// parsed again with its path tracked, so the 400 names the field
/// (`inputs[0].shape: ...`) while a good body pays no tracking.
fn parse_request(json_part: &[u8]) -> Result<InferRequest, ApiError> {
    if let Ok(req) = serde_json::from_slice(json_part) {
        return Ok(req);
    }
    let de = &mut serde_json::Deserializer::from_slice(json_part);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let at = e.path().to_string();
        match at.as_str() {
            "." | "" => ApiError::bad_request(format!("malformed request body: {}", e.inner())),
            _ => ApiError::bad_request(format!("malformed request body: {at}: {}", e.inner())),
        }
    })
}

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
        "versions": app.versions,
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
            {"name": "greedy_actions", "datatype": "INT64", "shape": [-1, c]},
            {"name": "posteriors", "datatype": "FP32", "shape": [-1, a, c]},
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

/// One output tensor of an answer, before either transport encodes it.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputTensor {
    pub name: &'static str,
    pub shape: Vec<usize>,
    pub data: OutputData,
    /// Whether the HTTP answer carries it as binary data.
    pub binary: bool,
}

impl OutputTensor {
    pub fn datatype(&self) -> &'static str {
        match self.data {
            OutputData::F32(_) => "FP32",
            OutputData::I64(_) => "INT64",
        }
    }
}

/// `POST /v2/models/{name}[/versions/{v}]/infer`: `header` is the
/// request's `Inference-Header-Content-Length` (binary tensors follow the
/// JSON when it is there).
pub async fn infer(app: &AppState, header: Option<&str>, body: &[u8]) -> Result<EncodedReply, ApiError> {
    let (json_part, binary_part) = binary::split(header, body)?;
    let mut req = parse_request(json_part)?;
    resolve(&mut req.inputs, binary_part)?;
    let tensors = run(app, &req).await?;
    let mut outputs = Vec::with_capacity(tensors.len());
    let mut tail = Vec::new();
    for t in &tensors {
        let (parameters, data) = if t.binary {
            let binary_data_size = t.data.write_le(&mut tail);
            (Some(BinaryParameters { binary_data_size }), None)
        } else {
            (None, Some(&t.data))
        };
        outputs.push(OutputHeader {
            name: t.name,
            datatype: t.datatype(),
            shape: &t.shape,
            parameters,
            data,
        });
    }
    let head = ResponseHeader {
        model_name: &app.model.name,
        model_version: &app.version,
        id: req.id,
        outputs,
    };
    let mut body = serde_json::to_vec(&head)
        .map_err(|e| ApiError::internal(format!("cannot serialize the response: {e}")))?;
    if tail.is_empty() {
        return Ok(EncodedReply { json_len: None, body });
    }
    let json_len = body.len();
    body.extend_from_slice(&tail);
    Ok(EncodedReply {
        json_len: Some(json_len),
        body,
    })
}

/// Runs a request whose inputs all hold their values (binary ones
/// decoded): the tensors to answer with, in the order asked for.
pub async fn run(app: &AppState, req: &InferRequest) -> Result<Vec<OutputTensor>, ApiError> {
    let mut inf = parse(app, req)?;
    let wanted = requested_outputs(req, inf.state_only)?;
    inf.posteriors = wanted.iter().any(|&(n, _)| n == "posteriors");
    let b = inf.rows;
    let rows = infer::run(app, inf).await?;
    let (c, a) = (app.model.n_policies(), app.model.n_actions);
    Ok(wanted
        .into_iter()
        .map(|(name, binary)| {
            let (shape, data) = match name {
                "q_values" => (
                    vec![b, c, a],
                    OutputData::F32(rows.iter().flat_map(|r| r.q.iter().copied()).collect()),
                ),
                "action" => (
                    vec![b],
                    OutputData::I64(rows.iter().map(|r| r.action as i64).collect()),
                ),
                "greedy_action" => (
                    vec![b],
                    OutputData::I64(rows.iter().map(|r| r.greedy as i64).collect()),
                ),
                "posterior" => (
                    vec![b, c],
                    OutputData::F32(rows.iter().flat_map(|r| r.posterior.iter().copied()).collect()),
                ),
                "greedy_actions" => (
                    vec![b, c],
                    OutputData::I64(
                        rows.iter()
                            // The head's tie rule (the Q-values are finite).
                            .flat_map(|r| r.q.chunks(a).map(|q| argmax_lowest(q).unwrap_or(0) as i64))
                            .collect(),
                    ),
                ),
                // The head's [C, A] per row, as [A, C]: a distribution over
                // the policies per candidate action.
                "posteriors" => (
                    vec![b, a, c],
                    OutputData::F32(
                        rows.iter()
                            .flat_map(|r| {
                                (0..a).flat_map(move |k| (0..c).map(move |pi| r.posteriors[pi * a + k]))
                            })
                            .collect(),
                    ),
                ),
                _ => (
                    vec![b],
                    OutputData::F32(rows.iter().map(|r| r.legibility).collect()),
                ),
            };
            OutputTensor {
                name,
                shape,
                data,
                binary,
            }
        })
        .collect())
}

/// Decodes every binary input (`parameters.binary_data_size`) from the
/// body's binary part, in order, into its `data`.
fn resolve(inputs: &mut [InferInput], binary_part: &[u8]) -> Result<(), ApiError> {
    let mut chunks = Chunks::new(binary_part);
    for inp in inputs.iter_mut() {
        let size = inp.parameters.as_ref().and_then(|p| p.get("binary_data_size"));
        match (size, &inp.data) {
            (None, Some(_)) => {}
            (None, None) => {
                return Err(ApiError::bad_request(format!(
                    "input '{}': neither data nor parameters.binary_data_size",
                    inp.name
                )))
            }
            (Some(_), Some(_)) => {
                return Err(ApiError::bad_request(format!(
                    "input '{}': both data and parameters.binary_data_size; give one",
                    inp.name
                )))
            }
            (Some(size), None) => {
                let size = size.as_u64().ok_or_else(|| {
                    ApiError::bad_request(format!(
                        "input '{}': binary_data_size {size} is not a byte count",
                        inp.name
                    ))
                })? as usize;
                let count = inp.shape.iter().try_fold(1usize, |n, &d| {
                    usize::try_from(d).ok().and_then(|d| n.checked_mul(d))
                });
                let count = count.ok_or_else(|| {
                    ApiError::bad_request(format!(
                        "input '{}': shape {:?} is not a tensor's",
                        inp.name, inp.shape
                    ))
                })?;
                let bytes = chunks.take(size, &inp.name)?;
                let values = binary::decode(bytes, &inp.datatype, count, &inp.name)?;
                inp.data = Some(Value::Array(values));
            }
        }
    }
    chunks.finish()
}

/// The outputs to return, each with whether it goes in binary form.
fn requested_outputs(req: &InferRequest, state_only: bool) -> Result<Vec<(&'static str, bool)>, ApiError> {
    let all_binary = flag(req.parameters.as_ref(), "binary_data_output", "the request")?;
    let Some(outs) = &req.outputs else {
        let names = if state_only {
            STATE_ONLY_OUTPUTS
        } else {
            PURSUED_OUTPUTS
        };
        return Ok(names.iter().map(|&n| (n, all_binary)).collect());
    };
    outs.iter()
        .map(|o| {
            let name = OUTPUTS.iter().copied().find(|n| *n == o.name).ok_or_else(|| {
                ApiError::bad_request(format!(
                    "unknown output '{}' (outputs: {})",
                    o.name,
                    OUTPUTS.join(", ")
                ))
            })?;
            if state_only && !STATE_ONLY_OUTPUTS.contains(&name) {
                return Err(ApiError::bad_request(format!(
                    "output '{name}' needs input 'policy' (the pursued policy); without it the \
                     outputs are {}",
                    STATE_ONLY_OUTPUTS.join(", ")
                )));
            }
            let what = format!("output '{name}'");
            if o.parameters
                .as_ref()
                .is_some_and(|p| p.contains_key("classification"))
            {
                return Err(ApiError::bad_request(format!(
                    "{what}: the classification extension is not implemented"
                )));
            }
            let own = flag(o.parameters.as_ref(), "binary_data", &what)?;
            let explicit = o
                .parameters
                .as_ref()
                .is_some_and(|p| p.contains_key("binary_data"));
            Ok((name, if explicit { own } else { all_binary }))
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
    let values = leaves(state.data());
    let want = rows.saturating_mul(m.dims.iter().product::<usize>());
    if values.len() != want {
        return Err(ApiError::bad_request(format!(
            "input 'state': shape {shape:?} holds {want} values, data has {}",
            values.len()
        )));
    }
    let mut b = StateBuilder::new(m.dtype);
    b.push_tensor(&values, &state.datatype, "input 'state'")?;

    let mut state_only = false;
    let pursued = match find("policy") {
        None if m.n_policies() == 1 => vec![0; rows],
        // A state-only request: about every policy (the head's posterior
        // does not depend on the pursued one).
        None => {
            state_only = true;
            vec![0; rows]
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
            let v = leaves(x.data());
            match (x.datatype.as_str(), v.as_slice()) {
                ("FP32" | "FP64", [Value::Number(n)]) => n.as_f64(),
                _ => {
                    return Err(ApiError::bad_request(format!(
                        "input 'alpha': expected one FP32 or FP64 value, got {} {}",
                        x.datatype,
                        kind(x.data())
                    )))
                }
            }
        }
    };
    let sequence = Sequence::of(req.parameters.as_ref())?;
    let episodes = match (find("episode"), sequence) {
        (Some(_), Some(seq)) => {
            return Err(ApiError::bad_request(format!(
                "the request is in sequence {} (parameters.sequence_id) and has an 'episode' input: \
                 give one of the two",
                seq.id
            )))
        }
        (None, Some(seq)) if rows != 1 => {
            return Err(ApiError::bad_request(format!(
                "a request in sequence {} carries one state (input 'state' of shape [1, ...]), not {rows}",
                seq.id
            )))
        }
        (_, Some(seq)) if state_only => {
            return Err(ApiError::bad_request(format!(
                "a request in sequence {} needs input 'policy': a step of a sequence chooses an action",
                seq.id
            )))
        }
        (None, Some(seq)) => vec![Episode::Sequence(seq)],
        (None, None) => vec![Episode::None; rows],
        (Some(_), None) if state_only => {
            return Err(ApiError::bad_request(
                "input 'episode' needs input 'policy': an episode's step chooses an action",
            ))
        }
        (Some(e), None) => per_row(e, rows)?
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
        state_only,
        posteriors: false,
    })
}

/// An input of shape `[B]` (or `[1]`, for every row) as one value per row.
fn per_row(inp: &InferInput, rows: usize) -> Result<Vec<Value>, ApiError> {
    let v: Vec<Value> = leaves(inp.data()).into_iter().cloned().collect();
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
