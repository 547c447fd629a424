//! A blocking HTTP client for the server tests (ureq, no TLS): answers of
//! any status come back as a [`Reply`], never as an error.

use std::time::Duration;

use serde_json::Value;

#[derive(Debug)]
pub struct Reply {
    pub status: u16,
    pub retry_after: Option<String>,
    pub content_type: String,
    pub body: String,
}

impl Reply {
    pub fn json(&self) -> Value {
        serde_json::from_str(&self.body).unwrap_or_else(|e| panic!("not JSON ({e}): {}", self.body))
    }

    /// The `error` of a failed request's JSON body.
    pub fn error(&self) -> String {
        self.json()["error"]
            .as_str()
            .unwrap_or_else(|| panic!("no error field: {}", self.body))
            .to_string()
    }

    /// Asserts the status, and that a 4xx/5xx body names `needle`.
    #[track_caller]
    pub fn expect(self, status: u16, needle: &str) -> Reply {
        assert_eq!(self.status, status, "body: {}", self.body);
        if status >= 400 {
            let e = self.error();
            assert!(e.contains(needle), "error {e:?} does not mention {needle:?}");
        }
        self
    }
}

pub fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(120)))
        .build()
        .into()
}

fn reply(r: Result<ureq::http::Response<ureq::Body>, ureq::Error>) -> Reply {
    let mut r = r.expect("HTTP request failed");
    let header = |n: &str| r.headers().get(n).map(|v| v.to_str().unwrap().to_string());
    let retry_after = header("retry-after");
    let content_type = header("content-type").unwrap_or_default();
    let body = r.body_mut().read_to_string().expect("reading the body");
    Reply {
        status: r.status().as_u16(),
        retry_after,
        content_type,
        body,
    }
}

pub fn get(url: &str) -> Reply {
    reply(agent().get(url).call())
}

pub fn post(url: &str, body: &str) -> Reply {
    reply(
        agent()
            .post(url)
            .header("content-type", "application/json")
            .send(body),
    )
}

/// A raw answer: status, the binary-extension header and the body's bytes.
pub struct RawReply {
    pub status: u16,
    pub header_length: Option<usize>,
    pub body: Vec<u8>,
}

/// POSTs `body` with `Inference-Header-Content-Length: json_len` (Triton's
/// binary tensor data extension).
pub fn post_binary(url: &str, json_len: usize, body: &[u8]) -> RawReply {
    let mut r = agent()
        .post(url)
        .header("content-type", "application/octet-stream")
        .header("inference-header-content-length", json_len.to_string())
        .send(body)
        .expect("HTTP request failed");
    let header_length = r
        .headers()
        .get("inference-header-content-length")
        .map(|v| v.to_str().unwrap().parse().unwrap());
    let body = r.body_mut().read_to_vec().expect("reading the body");
    RawReply {
        status: r.status().as_u16(),
        header_length,
        body,
    }
}
