//! States from JSON: a nested array of the set's per-row shape (one
//! integer for a tabular set), or a KServe tensor (flat or nested data of a
//! declared shape and datatype), converted to the set's dtype. Every error
//! names the element and what was wrong with it.

use candle_core::DType;
use serde_json::Value;

use super::batcher::StateData;
use super::reply::ApiError;

/// Accumulates rows of states in the set's dtype.
pub struct StateBuilder {
    dtype: DType,
    f32s: Vec<f32>,
    i64s: Vec<i64>,
}

impl StateBuilder {
    pub fn new(dtype: DType) -> Self {
        StateBuilder {
            dtype,
            f32s: Vec::new(),
            i64s: Vec::new(),
        }
    }

    pub fn finish(self) -> StateData {
        match self.dtype {
            DType::I64 => StateData::I64(self.i64s),
            _ => StateData::F32(self.f32s),
        }
    }

    /// One state given as a nested array of shape `dims`; `what` names it
    /// in errors (`state`, `states[3]`).
    pub fn push_nested(&mut self, v: &Value, dims: &[usize], what: &str) -> Result<(), ApiError> {
        match dims.split_first() {
            None => self.push_value(v, what),
            Some((&n, rest)) => {
                let Value::Array(items) = v else {
                    return Err(ApiError::bad_request(format!(
                        "{what}: expected an array of {n} (the state is {}), got {}",
                        shape_text(dims),
                        kind(v)
                    )));
                };
                if items.len() != n {
                    return Err(ApiError::bad_request(format!(
                        "{what}: expected {n} elements (the state is {}), got {}",
                        shape_text(dims),
                        items.len()
                    )));
                }
                for (i, x) in items.iter().enumerate() {
                    self.push_nested(x, rest, &format!("{what}[{i}]"))?;
                }
                Ok(())
            }
        }
    }

    /// One number, converted to the set's dtype.
    pub fn push_value(&mut self, v: &Value, what: &str) -> Result<(), ApiError> {
        let Value::Number(num) = v else {
            return Err(ApiError::bad_request(format!(
                "{what}: expected a number, got {}",
                kind(v)
            )));
        };
        match self.dtype {
            DType::I64 => {
                let x = match (num.as_i64(), num.as_f64()) {
                    (Some(i), _) => i,
                    (None, Some(f)) if f.fract() == 0.0 && f.abs() < 9.0e15 => f as i64,
                    _ => {
                        return Err(ApiError::bad_request(format!(
                            "{what}: the set takes integer states, got {num}"
                        )))
                    }
                };
                self.i64s.push(x);
            }
            _ => self.push_f64(num.as_f64().unwrap_or(f64::NAN), what)?,
        }
        Ok(())
    }

    fn push_f64(&mut self, f: f64, what: &str) -> Result<(), ApiError> {
        let x = f as f32;
        if !x.is_finite() {
            return Err(ApiError::bad_request(format!(
                "{what}: {f} is not a finite float32 value"
            )));
        }
        self.f32s.push(x);
        Ok(())
    }

    /// A KServe tensor's leaves (already flattened and counted), declared
    /// `datatype`, converted to the set's dtype.
    pub fn push_tensor(&mut self, leaves: &[&Value], datatype: &str, what: &str) -> Result<(), ApiError> {
        let float = match datatype {
            "FP32" | "FP64" => true,
            "INT32" | "INT64" => false,
            other => {
                return Err(ApiError::bad_request(format!(
                    "{what}: datatype {other} is not accepted for states (FP32, FP64, INT32 or INT64)"
                )))
            }
        };
        for (i, v) in leaves.iter().enumerate() {
            let at = format!("{what}.data[{i}]");
            let Value::Number(num) = v else {
                return Err(ApiError::bad_request(format!(
                    "{at}: expected a number, got {}",
                    kind(v)
                )));
            };
            if !float {
                let Some(x) = num.as_i64() else {
                    return Err(ApiError::bad_request(format!(
                        "{at}: datatype {datatype} but the value is {num}"
                    )));
                };
                if datatype == "INT32" && i32::try_from(x).is_err() {
                    return Err(ApiError::bad_request(format!(
                        "{at}: {x} is out of range for INT32"
                    )));
                }
                match self.dtype {
                    DType::I64 => self.i64s.push(x),
                    _ => self.push_f64(x as f64, &at)?,
                }
            } else {
                let f = num.as_f64().unwrap_or(f64::NAN);
                match self.dtype {
                    DType::I64 if f.fract() == 0.0 && f.abs() < 9.0e15 => self.i64s.push(f as i64),
                    DType::I64 => {
                        return Err(ApiError::bad_request(format!(
                            "{at}: the set takes integer states, got {num}"
                        )))
                    }
                    _ => self.push_f64(f, &at)?,
                }
            }
        }
        Ok(())
    }
}

/// Every leaf of a (possibly nested) JSON array, in row-major order.
pub fn leaves(v: &Value) -> Vec<&Value> {
    fn walk<'a>(v: &'a Value, out: &mut Vec<&'a Value>) {
        match v {
            Value::Array(items) => items.iter().for_each(|x| walk(x, out)),
            other => out.push(other),
        }
    }
    let mut out = Vec::new();
    walk(v, &mut out);
    out
}

/// `[4]`, `[3, 12, 20]`, `a scalar`.
pub fn shape_text(dims: &[usize]) -> String {
    if dims.is_empty() {
        return "a scalar".to_string();
    }
    let d: Vec<String> = dims.iter().map(|d| d.to_string()).collect();
    format!("[{}]", d.join(", "))
}

/// What a JSON value is, for error messages.
pub fn kind(v: &Value) -> String {
    match v {
        Value::Null => "null".to_string(),
        Value::Bool(b) => format!("the boolean {b}"),
        Value::Number(n) => format!("the number {n}"),
        Value::String(s) if s.len() <= 40 => format!("the string \"{s}\""),
        Value::String(_) => "a string".to_string(),
        Value::Array(a) => format!("an array of {}", a.len()),
        Value::Object(_) => "an object".to_string(),
    }
}
