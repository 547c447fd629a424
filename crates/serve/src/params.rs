//! Request parameters (a KServe request's `parameters` object): the typed
//! readers the infer and sequence parsers share.

use serde_json::{Map, Value};

use super::reply::ApiError;
use super::state::kind;

/// A boolean parameter, or a 400 naming it when it is not a boolean.
pub(crate) fn flag(params: Option<&Map<String, Value>>, key: &str, what: &str) -> Result<bool, ApiError> {
    match params.and_then(|p| p.get(key)) {
        None => Ok(false),
        Some(Value::Bool(b)) => Ok(*b),
        Some(v) => Err(ApiError::bad_request(format!(
            "{what}: parameters.{key} must be true or false, got {}",
            kind(v)
        ))),
    }
}
