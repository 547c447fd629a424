//! Triton's sequence extension: the request parameters `sequence_id`,
//! `sequence_start` and `sequence_end` that say "these requests are one
//! episode", as tritonclient's `infer(..., sequence_id=, sequence_start=,
//! sequence_end=)` sends them over HTTP (request `parameters`) and gRPC
//! (`ModelInferRequest.parameters`).
//!
//! A sequence is a server-side episode of its own kind (`infer` keeps
//! sequences in a store apart from `episode` ids): a start creates or
//! resets its belief, a step continues it, an end answers and then frees
//! it; a step for a sequence that was never started, has ended or was idle
//! past `max_sequence_idle_us` is an error that says so, never a fresh
//! episode (Triton's rule: the START flag must be set on a sequence's
//! first request).

use serde_json::{Map, Value};

use super::reply::ApiError;

/// A request's place in a sequence.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Sequence {
    /// The id as the client gave it (a uint64 or a string), for messages.
    pub id: String,
    /// The store's key: ids of the two kinds never meet (`7` and `"7"` are
    /// two sequences, as in Triton).
    pub key: String,
    pub start: bool,
    pub end: bool,
}

/// The longest string sequence id, in bytes (as for episode ids).
const MAX_ID_BYTES: usize = super::episodes::MAX_EPISODE_ID_BYTES;

impl Sequence {
    /// The sequence named by `params`, or `None` when the request is not
    /// part of one (no `sequence_id`, or Triton's "none": 0 or ""). A
    /// malformed value, or a start / end flag without an id, is a 400
    /// naming the parameter.
    pub fn of(params: Option<&Map<String, Value>>) -> Result<Option<Sequence>, ApiError> {
        let Some(p) = params else {
            return Ok(None);
        };
        let flag = |key| super::params::flag(params, key, "the request");
        let (start, end) = (flag("sequence_start")?, flag("sequence_end")?);
        let id = match p.get("sequence_id") {
            None => None,
            Some(Value::Number(n)) => match n.as_u64() {
                Some(0) => None,
                Some(k) => Some((k.to_string(), format!("u{k}"))),
                None => {
                    return Err(ApiError::bad_request(format!(
                        "parameters.sequence_id: {n} is not an unsigned 64-bit integer (or give a string)"
                    )))
                }
            },
            Some(Value::String(s)) if s.is_empty() => None,
            Some(Value::String(s)) if s.len() > MAX_ID_BYTES => {
                return Err(ApiError::bad_request(format!(
                    "parameters.sequence_id: {} bytes; at most {MAX_ID_BYTES}",
                    s.len()
                )))
            }
            Some(Value::String(s)) => Some((format!("{s:?}"), format!("s{s}"))),
            Some(v) => {
                return Err(ApiError::bad_request(format!(
                    "parameters.sequence_id must be an unsigned integer or a string, got {v}"
                )))
            }
        };
        match id {
            Some((id, key)) => Ok(Some(Sequence { id, key, start, end })),
            None if start || end => Err(ApiError::bad_request(format!(
                "parameters.{} is set but the request has no sequence_id (0 and \"\" mean none)",
                if start { "sequence_start" } else { "sequence_end" }
            ))),
            None => Ok(None),
        }
    }

    /// The 400 for a step of a sequence the server does not hold, in
    /// Triton's words, with why it may not be held.
    pub fn not_started(&self, model: &str, idle_us: u64) -> ApiError {
        ApiError::bad_request(format!(
            "inference request for sequence {} to model '{model}' must specify the START flag on the \
             first request of the sequence (this sequence was never started, has ended, or was idle \
             longer than max_sequence_idle_microseconds = {idle_us})",
            self.id
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn of(v: Value) -> Result<Option<Sequence>, ApiError> {
        Sequence::of(v.as_object())
    }

    #[test]
    fn ids_of_both_kinds_flags_and_none() {
        assert_eq!(of(json!({})).unwrap(), None);
        assert_eq!(of(json!({"sequence_id": 0})).unwrap(), None);
        assert_eq!(of(json!({"sequence_id": ""})).unwrap(), None);
        assert_eq!(Sequence::of(None).unwrap(), None);
        let s = of(json!({"sequence_id": 42, "sequence_start": true}))
            .unwrap()
            .unwrap();
        assert_eq!((s.id.as_str(), s.start, s.end), ("42", true, false));
        let t = of(json!({"sequence_id": "42", "sequence_end": true}))
            .unwrap()
            .unwrap();
        assert_eq!((t.id.as_str(), t.start, t.end), ("\"42\"", false, true));
        assert_ne!(s.key, t.key, "a number and a string are two sequences");
        // Unknown parameters are not the sequence's business.
        assert!(of(json!({"priority": 1, "timeout": 5})).unwrap().is_none());
    }

    #[test]
    fn malformed_values_name_the_parameter() {
        for (v, want) in [
            (json!({"sequence_id": -1}), "sequence_id"),
            (json!({"sequence_id": 1.5}), "sequence_id"),
            (json!({"sequence_id": [1]}), "sequence_id"),
            (
                json!({"sequence_id": 1, "sequence_start": "yes"}),
                "sequence_start",
            ),
            (json!({"sequence_end": true}), "sequence_end"),
            (json!({"sequence_id": "x".repeat(300)}), "at most"),
        ] {
            let e = of(v.clone()).unwrap_err().message;
            assert!(e.contains(want), "{v}: {e}");
        }
    }
}
