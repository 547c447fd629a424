//! Triton's binary tensor data extension: a request or response body that
//! is a JSON header followed by raw tensor bytes.
//!
//! The header `Inference-Header-Content-Length` gives the JSON's length;
//! the bytes after it are the binary tensors, one after another in the
//! order of the inputs (or outputs) whose `parameters.binary_data_size`
//! gives their length. Fixed-size datatypes are little-endian element
//! arrays, row-major; a BYTES tensor is each element as a 4-byte
//! little-endian length and then its bytes. tritonclient's HTTP client
//! sends every input this way by default and asks for binary outputs.

use serde_json::{Number, Value};

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};

use super::reply::ApiError;

/// The header naming the JSON part's length in a binary body.
pub const HEADER_LENGTH: &str = "inference-header-content-length";

/// A body's JSON part and its binary part (empty when the header is
/// absent: the whole body is JSON).
pub fn split<'a>(header: Option<&str>, body: &'a [u8]) -> Result<(&'a [u8], &'a [u8]), ApiError> {
    let Some(text) = header else {
        return Ok((body, &[]));
    };
    let n: usize = text.trim().parse().map_err(|_| {
        ApiError::bad_request(format!(
            "header Inference-Header-Content-Length: '{text}' is not a byte count"
        ))
    })?;
    if n > body.len() {
        return Err(ApiError::bad_request(format!(
            "header Inference-Header-Content-Length: {n} bytes of JSON, but the body has only {}",
            body.len()
        )));
    }
    Ok(body.split_at(n))
}

/// Hands out the binary part's tensors in order, checking that each fits
/// and that nothing is left over.
pub struct Chunks<'a> {
    rest: &'a [u8],
}

impl<'a> Chunks<'a> {
    /// The chunks of a body's binary part.
    pub fn new(binary: &'a [u8]) -> Self {
        Chunks { rest: binary }
    }

    /// The next `size` bytes, for input `name`.
    pub fn take(&mut self, size: usize, name: &str) -> Result<&'a [u8], ApiError> {
        if size > self.rest.len() {
            return Err(ApiError::bad_request(format!(
                "input '{name}': binary_data_size {size}, but only {} bytes of binary data are left in the body",
                self.rest.len()
            )));
        }
        let (chunk, rest) = self.rest.split_at(size);
        self.rest = rest;
        Ok(chunk)
    }

    /// A 400 unless every byte was claimed by an input.
    pub fn finish(self) -> Result<(), ApiError> {
        if self.rest.is_empty() {
            Ok(())
        } else {
            Err(ApiError::bad_request(format!(
                "{} bytes of binary data after the last input's binary_data_size",
                self.rest.len()
            )))
        }
    }
}

/// The bytes of one element of a fixed-size `datatype`, `None` for BYTES
/// and for datatypes the server has no use for.
fn element_size(datatype: &str) -> Option<usize> {
    match datatype {
        "FP32" | "INT32" => Some(4),
        "FP64" | "INT64" => Some(8),
        _ => None,
    }
}

/// An input's binary data as the JSON values its `data` would have held
/// (numbers, or strings for BYTES), so one path checks both forms.
/// `count` is the element count its shape declares.
pub fn decode(bytes: &[u8], datatype: &str, count: usize, name: &str) -> Result<Vec<Value>, ApiError> {
    if datatype == "BYTES" {
        return decode_bytes(bytes, count, name);
    }
    let Some(size) = element_size(datatype) else {
        return Err(ApiError::bad_request(format!(
            "input '{name}': datatype {datatype} is not accepted in binary form (FP32, FP64, INT32, INT64 or BYTES)"
        )));
    };
    if bytes.len() != count.saturating_mul(size) {
        return Err(ApiError::bad_request(format!(
            "input '{name}': binary_data_size {} does not hold the shape's {count} {datatype} values ({} bytes)",
            bytes.len(),
            count.saturating_mul(size)
        )));
    }
    bytes
        .chunks_exact(size)
        .enumerate()
        .map(|(i, b)| {
            let number = match datatype {
                "FP32" => float(f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64),
                "FP64" => float(f64::from_le_bytes(b.try_into().unwrap_or([0; 8]))),
                "INT32" => Some(Number::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]]))),
                _ => Some(Number::from(i64::from_le_bytes(b.try_into().unwrap_or([0; 8])))),
            };
            number.map(Value::Number).ok_or_else(|| {
                ApiError::bad_request(format!("input '{name}'.data[{i}]: not a finite number"))
            })
        })
        .collect()
}

fn float(x: f64) -> Option<Number> {
    Number::from_f64(x)
}

/// BYTES elements: each a 4-byte little-endian length and that many bytes,
/// which must be UTF-8 (policy names and episode ids are text).
fn decode_bytes(mut bytes: &[u8], count: usize, name: &str) -> Result<Vec<Value>, ApiError> {
    let mut out = Vec::with_capacity(count.min(bytes.len() / 4));
    while !bytes.is_empty() {
        let i = out.len();
        let Some((len, rest)) = bytes.split_first_chunk::<4>() else {
            return Err(ApiError::bad_request(format!(
                "input '{name}'.data[{i}]: BYTES element cut short in its 4-byte length"
            )));
        };
        let len = u32::from_le_bytes(*len) as usize;
        if len > rest.len() {
            return Err(ApiError::bad_request(format!(
                "input '{name}'.data[{i}]: BYTES element of {len} bytes, only {} left",
                rest.len()
            )));
        }
        let (text, rest) = rest.split_at(len);
        let text = std::str::from_utf8(text)
            .map_err(|_| ApiError::bad_request(format!("input '{name}'.data[{i}]: not UTF-8")))?;
        out.push(Value::String(text.to_string()));
        bytes = rest;
    }
    if out.len() != count {
        return Err(ApiError::bad_request(format!(
            "input '{name}': binary data holds {} BYTES elements, the shape {count}",
            out.len()
        )));
    }
    Ok(out)
}

/// One output tensor's values, either form.
#[derive(Debug, Clone, PartialEq)]
pub enum OutputData {
    /// FP32 values.
    F32(Vec<f32>),
    /// INT64 values.
    I64(Vec<i64>),
}

impl OutputData {
    /// Appends the values as little-endian bytes; returns how many.
    pub fn write_le(&self, out: &mut Vec<u8>) -> usize {
        let start = out.len();
        match self {
            OutputData::F32(v) => v.iter().for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
            OutputData::I64(v) => v.iter().for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
        }
        out.len() - start
    }
}

/// The values as a JSON array (`data`), written straight from the
/// vector: FP32 as the f64 numbers they widen to (a non-finite one as
/// `null`, as `serde_json::Value` gives), with no `Value` in between.
impl serde::Serialize for OutputData {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            OutputData::F32(v) => s.collect_seq(v.iter().map(|&x| x as f64)),
            OutputData::I64(v) => s.collect_seq(v),
        }
    }
}

/// An encoded HTTP answer: JSON, or a JSON header of `json_len` bytes and
/// binary tensors after it.
#[derive(Debug, Clone)]
pub struct EncodedReply {
    pub json_len: Option<usize>,
    pub body: Vec<u8>,
}

impl IntoResponse for EncodedReply {
    fn into_response(self) -> Response {
        let content_type = match self.json_len {
            None => "application/json",
            Some(_) => "application/octet-stream",
        };
        let mut r = (StatusCode::OK, [(header::CONTENT_TYPE, content_type)], self.body).into_response();
        if let Some(n) = self.json_len {
            r.headers_mut().insert(HEADER_LENGTH, HeaderValue::from(n));
        }
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_body_splits_at_the_header_length() {
        let body = b"{\"a\":1}\x01\x02";
        assert_eq!(split(Some("7"), body).unwrap(), (&body[..7], &body[7..]));
        assert_eq!(split(None, body).unwrap().1, b"");
        assert!(split(Some("99"), body).unwrap_err().message.contains("only 9"));
        assert!(split(Some("x"), body).unwrap_err().message.contains("'x'"));
    }

    #[test]
    fn fixed_and_bytes_elements_decode_and_sizes_are_checked() {
        let mut b = Vec::new();
        for x in [1.5f32, -2.0] {
            b.extend_from_slice(&x.to_le_bytes());
        }
        assert_eq!(
            decode(&b, "FP32", 2, "state").unwrap(),
            vec![Value::from(1.5), Value::from(-2.0)]
        );
        assert!(decode(&b, "FP32", 3, "state")
            .unwrap_err()
            .message
            .contains("binary_data_size 8"));
        let nan = f32::NAN.to_le_bytes();
        assert!(decode(&nan, "FP32", 1, "state")
            .unwrap_err()
            .message
            .contains("data[0]"));
        let mut s = Vec::new();
        for t in ["left", "far-right"] {
            s.extend_from_slice(&(t.len() as u32).to_le_bytes());
            s.extend_from_slice(t.as_bytes());
        }
        assert_eq!(
            decode(&s, "BYTES", 2, "policy").unwrap(),
            vec![Value::from("left"), Value::from("far-right")]
        );
        assert!(decode(&s[..6], "BYTES", 1, "policy")
            .unwrap_err()
            .message
            .contains("only 2"));
        assert!(decode(&s, "BYTES", 1, "policy")
            .unwrap_err()
            .message
            .contains("2 BYTES"));
    }

    #[test]
    fn output_data_serializes_as_the_json_values_it_stands_for() {
        let f = OutputData::F32(vec![0.1, -2.5, f32::NAN]);
        let as_values = Value::from(vec![Value::from(0.1f32 as f64), Value::from(-2.5), Value::Null]);
        assert_eq!(serde_json::to_string(&f).unwrap(), as_values.to_string());
        let i = OutputData::I64(vec![3, -1]);
        assert_eq!(serde_json::to_string(&i).unwrap(), "[3,-1]");
    }

    #[test]
    fn chunks_are_taken_in_order_and_leftovers_refused() {
        let mut c = Chunks::new(b"abcdef");
        assert_eq!(c.take(2, "a").unwrap(), b"ab");
        assert!(c.take(9, "b").is_err());
        assert_eq!(c.take(3, "b").unwrap(), b"cde");
        assert!(c.finish().unwrap_err().message.contains("1 bytes"));
    }
}
