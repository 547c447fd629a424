//! `POST /v1/act`: plain JSON, one state or many.
//!
//! ```text
//! {"state": [..], "policy": "red", "alpha": 1.0, "episode": "ep-1"}
//!   -> {"action": 1, "greedy_action": 0, "posterior": [0.62, 0.38],
//!       "legibility": 0.62, "policy": "red", "episode": {"id": "ep-1", "step": 1}}
//! {"states": [[..], [..]], "policy": ["red", "blue"]}
//!   -> {"results": [{..}, {..}]}
//! ```
//!
//! In the batch form `policy` and `previous_action` may be one value for
//! every row or an array with one per row; `episode` and `episode_state`
//! are arrays (`null` for rows outside an episode). `episode_state` is the
//! client-carried alternative to `episode`: `null` (or `{}`) starts an
//! episode and every answer carries the state to send with the next step.

use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::episodes::EpisodeState;
use super::infer::{self, AppState, Episode, EpisodeOut, Inference, RowResult};
use super::reply::ApiError;
use super::repository::Served;
use super::state::{kind, StateBuilder};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ActRequest {
    /// The model to ask (default: the server's first model, by name).
    model: Option<String>,
    state: Option<Value>,
    states: Option<Vec<Value>>,
    policy: Option<Value>,
    alpha: Option<f64>,
    episode: Option<Value>,
    episode_state: Option<Value>,
    previous_action: Option<Value>,
}

#[derive(Debug, Serialize)]
pub struct ActResponse {
    action: u32,
    greedy_action: u32,
    /// `P^H(pi | s, action)` over the set's policies, in set order.
    posterior: Vec<f32>,
    /// `P^H(pi_R | s, action)`: how clearly the action shows the pursued policy.
    legibility: f32,
    policy: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    episode: Option<EpisodeRef>,
    #[serde(skip_serializing_if = "Option::is_none")]
    episode_state: Option<Box<EpisodeState>>,
}

#[derive(Debug, Serialize)]
struct EpisodeRef {
    id: String,
    step: u64,
}

#[derive(Debug, Serialize)]
pub struct BatchResponse {
    results: Vec<ActResponse>,
}

/// Either response shape.
#[derive(Debug, Serialize)]
#[serde(untagged)]
pub enum ActReply {
    One(ActResponse),
    Many(BatchResponse),
}

pub async fn handle(served: &Served, body: &[u8]) -> Result<ActReply, ApiError> {
    let req: ActRequest = serde_json::from_slice(body)
        .map_err(|e| ApiError::bad_request(format!("malformed request body: {e}")))?;
    let app: &AppState = match &req.model {
        None => served.default_model()?,
        Some(name) => served.find(name, None)?,
    };
    let (single, inf) = parse(app, req)?;
    let names: Vec<String> = inf
        .pursued
        .iter()
        .map(|&p| app.model.policies[p].clone())
        .collect();
    let rows = infer::run(app, inf).await?;
    let mut out: Vec<ActResponse> = rows.into_iter().zip(names).map(|(r, n)| response(r, n)).collect();
    Ok(if single {
        ActReply::One(out.remove(0))
    } else {
        ActReply::Many(BatchResponse { results: out })
    })
}

fn response(r: RowResult, policy: String) -> ActResponse {
    let (episode, episode_state) = match r.episode {
        None => (None, None),
        Some(EpisodeOut::Server { id, step }) => (Some(EpisodeRef { id, step }), None),
        Some(EpisodeOut::Client(st)) => (None, Some(st)),
    };
    ActResponse {
        action: r.action,
        greedy_action: r.greedy,
        posterior: r.posterior,
        legibility: r.legibility,
        policy,
        episode,
        episode_state,
    }
}

/// `(single form?, the inference)`.
fn parse(app: &AppState, req: ActRequest) -> Result<(bool, Inference), ApiError> {
    let m = &app.model;
    let mut b = StateBuilder::new(m.dtype);
    let (single, rows) = match (&req.state, &req.states) {
        (Some(s), None) => {
            b.push_nested(s, &m.dims, "state")?;
            (true, 1)
        }
        (None, Some(ss)) => {
            if ss.is_empty() {
                return Err(ApiError::bad_request("states: the batch is empty"));
            }
            for (i, s) in ss.iter().enumerate() {
                b.push_nested(s, &m.dims, &format!("states[{i}]"))?;
            }
            (false, ss.len())
        }
        (Some(_), Some(_)) => {
            return Err(ApiError::bad_request(
                "give either `state` (one) or `states` (a batch), not both",
            ))
        }
        (None, None) => {
            return Err(ApiError::bad_request(
                "missing `state` (one state) or `states` (a batch)",
            ))
        }
    };
    let per_row = |name: &str, v: &Option<Value>, broadcast: bool| -> Result<Vec<Value>, ApiError> {
        match v {
            None | Some(Value::Null) => Ok(vec![Value::Null; rows]),
            Some(Value::Array(items)) if !single => {
                if items.len() != rows {
                    return Err(ApiError::bad_request(format!(
                        "{name}: {} values for {rows} states",
                        items.len()
                    )));
                }
                Ok(items.clone())
            }
            Some(x) if single || broadcast => Ok(vec![x.clone(); rows]),
            Some(x) => Err(ApiError::bad_request(format!(
                "{name}: with `states`, give an array of one per row, got {}",
                kind(x)
            ))),
        }
    };
    let policies = per_row("policy", &req.policy, true)?;
    let mut pursued = Vec::with_capacity(rows);
    for (i, p) in policies.iter().enumerate() {
        let what = if single {
            "policy".to_string()
        } else {
            format!("policy[{i}]")
        };
        pursued.push(match p {
            Value::String(name) => m.policy(name, &what)?,
            Value::Null if m.n_policies() == 1 => 0,
            Value::Null => {
                return Err(ApiError::bad_request(format!(
                    "missing `policy`: the pursued policy, one of {}",
                    m.policies.join(", ")
                )))
            }
            other => {
                return Err(ApiError::bad_request(format!(
                    "{what}: expected a policy name, got {}",
                    kind(other)
                )))
            }
        });
    }
    let alpha = m.alpha(req.alpha)?;
    let previous_actions = per_row("previous_action", &req.previous_action, true)?
        .iter()
        .enumerate()
        .map(|(i, v)| match v {
            Value::Null => Ok(None),
            Value::Number(n) => n
                .as_u64()
                .and_then(|x| u32::try_from(x).ok())
                .map(Some)
                .ok_or_else(|| {
                    ApiError::bad_request(format!("previous_action[{i}]: {n} is not an action index"))
                }),
            other => Err(ApiError::bad_request(format!(
                "previous_action[{i}]: expected an action index, got {}",
                kind(other)
            ))),
        })
        .collect::<Result<Vec<_>, _>>()?;
    let ids = per_row("episode", &req.episode, false)?;
    let carried = per_row("episode_state", &req.episode_state, false)?;
    let mut episodes = Vec::with_capacity(rows);
    for (i, (id, st)) in ids.into_iter().zip(carried).enumerate() {
        episodes.push(match (id, st) {
            (Value::Null, Value::Null) => Episode::None,
            (Value::String(id), Value::Null) if !id.is_empty() => {
                Episode::server(id, &format!("episode[{i}]"))?
            }
            (Value::Null, Value::Object(o)) if o.is_empty() => Episode::Client(None),
            (Value::Null, st @ Value::Object(_)) => {
                let st: EpisodeState = serde_json::from_value(st)
                    .map_err(|e| ApiError::bad_request(format!("episode_state[{i}]: {e}")))?;
                Episode::Client(Some(Box::new(st)))
            }
            (Value::Null, other) => {
                return Err(ApiError::bad_request(format!(
                    "episode_state[{i}]: expected the object a previous response gave, got {}",
                    kind(&other)
                )))
            }
            (Value::String(_), Value::Null) => {
                return Err(ApiError::bad_request(format!("episode[{i}]: empty id")))
            }
            (Value::String(_), _) => {
                return Err(ApiError::bad_request(format!(
                    "row {i}: give `episode` (kept by the server) or `episode_state` (kept by you), not both"
                )))
            }
            (other, _) => {
                return Err(ApiError::bad_request(format!(
                    "episode[{i}]: expected an episode id (a string), got {}",
                    kind(&other)
                )))
            }
        });
    }
    let inf = Inference {
        rows,
        states: b.finish(),
        pursued,
        alpha,
        episodes,
        previous_actions,
        state_only: false,
        posteriors: false,
    };
    Ok((single, inf))
}
