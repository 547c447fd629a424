//! Triton's additions to KServe v2: the binary tensor data extension,
//! versioned routes, model configuration, statistics and the repository
//! index.

use serde_json::{json, Value};

use crate::harness::{post_binary, TestServer};

/// A request whose `state` is binary (FP32 little-endian), `policy` JSON,
/// asking for `action` in binary and `legibility` in JSON.
fn mixed_request(states: &[[f32; 4]], policy: &str) -> (usize, Vec<u8>) {
    let header = json!({
        "inputs": [
            {"name": "state", "shape": [states.len(), 4], "datatype": "FP32",
             "parameters": {"binary_data_size": states.len() * 16}},
            {"name": "policy", "shape": [1], "datatype": "BYTES", "data": [policy]},
        ],
        "outputs": [
            {"name": "action", "parameters": {"binary_data": true}},
            {"name": "legibility"},
        ],
    })
    .to_string();
    let mut body = header.clone().into_bytes();
    for s in states {
        for x in s {
            body.extend_from_slice(&x.to_le_bytes());
        }
    }
    (header.len(), body)
}

#[test]
fn binary_inputs_and_outputs_agree_with_json() {
    let s = TestServer::start("cartpole", |_| {});
    let states = [[0.01f32, -0.02, 0.03, 0.04], [0.1, 0.5, -0.05, -0.4]];
    let (len, body) = mixed_request(&states, "trained");
    let r = post_binary(
        &format!("{}/v2/models/cartpole/versions/1/infer", s.base),
        len,
        &body,
    );
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let n = r.header_length.expect("a binary answer names its JSON length");
    let head: Value = serde_json::from_slice(&r.body[..n]).unwrap();
    assert_eq!(head["model_version"], "1");
    assert_eq!(head["outputs"][0]["parameters"]["binary_data_size"], 16);
    let actions: Vec<i64> = r.body[n..]
        .chunks_exact(8)
        .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
        .collect();
    let json_req = json!({"inputs": [
        {"name": "state", "shape": [2, 4], "datatype": "FP32", "data": states.concat()},
        {"name": "policy", "shape": [1], "datatype": "BYTES", "data": ["trained"]}]});
    let j = s
        .post("/v2/models/cartpole/infer", &json_req.to_string())
        .expect(200, "")
        .json();
    let want: Vec<i64> = j["outputs"][1]["data"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_i64().unwrap())
        .collect();
    assert_eq!(actions, want);
    assert_eq!(head["outputs"][1]["data"], j["outputs"][4]["data"]);
}

#[test]
fn malformed_binary_bodies_are_400s_naming_the_problem() {
    let s = TestServer::start("cartpole", |_| {});
    let url = format!("{}/v2/models/cartpole/infer", s.base);
    let (len, body) = mixed_request(&[[0.0; 4]], "trained");
    let cases = [
        (len + 1000, body.clone(), "only"),
        (len, body[..body.len() - 4].to_vec(), "binary_data_size 16"),
        (
            len,
            [body.as_slice(), &[0u8; 3]].concat(),
            "3 bytes of binary data after",
        ),
    ];
    for (len, body, needle) in cases {
        let r = post_binary(&url, len, &body);
        let text = String::from_utf8_lossy(&r.body).to_string();
        assert_eq!(r.status, 400, "{text}");
        assert!(text.contains(needle), "{text} does not mention {needle:?}");
    }
    let no_data = json!({"inputs": [{"name": "state", "shape": [1, 4], "datatype": "FP32"}]});
    s.post("/v2/models/cartpole/infer", &no_data.to_string())
        .expect(400, "neither data nor parameters.binary_data_size");
    // Still serving.
    let (len, body) = mixed_request(&[[0.0; 4]], "trained");
    assert_eq!(post_binary(&url, len, &body).status, 200);
}

#[test]
fn versions_config_stats_and_the_repository_index() {
    let s = TestServer::start("grid", |c| c.max_queue_delay_us = 0);
    let meta = s.get("/v2").expect(200, "").json();
    assert!(meta["extensions"]
        .as_array()
        .unwrap()
        .contains(&json!("binary_tensor_data")));
    assert_eq!(
        s.get("/v2/models/grid/versions/1").expect(200, "").json(),
        s.get("/v2/models/grid").json()
    );
    s.get("/v2/models/grid/versions/1/ready").expect(200, "");
    s.get("/v2/models/grid/versions/2/ready")
        .expect(404, "unknown version '2' of model 'grid'");
    let cfg = s.get("/v2/models/grid/versions/1/config").expect(200, "").json();
    assert_eq!(cfg["max_batch_size"], 64);
    assert_eq!(cfg["input"][0]["data_type"], "TYPE_INT64");
    assert_eq!(cfg["output"][0]["dims"], json!([2, 3]));
    assert_eq!(cfg["dynamic_batching"]["max_queue_delay_microseconds"], 0);
    s.get("/v2/models/other/config")
        .expect(404, "unknown model 'other'");

    let req = json!({"inputs": [
        {"name": "state", "shape": [2], "datatype": "INT64", "data": [0, 1]},
        {"name": "policy", "shape": [1], "datatype": "BYTES", "data": ["left"]}]});
    s.post("/v2/models/grid/versions/1/infer", &req.to_string())
        .expect(200, "");
    let st = s.get("/v2/models/grid/stats").expect(200, "").json();
    let m = &st["model_stats"][0];
    assert_eq!(
        (m["name"].clone(), m["version"].clone()),
        (json!("grid"), json!("1"))
    );
    assert_eq!(m["inference_count"], 2);
    assert_eq!(m["execution_count"], 1);
    assert_eq!(m["inference_stats"]["success"]["count"], 1);
    assert_eq!(m["batch_stats"][0]["batch_size"], 2);
    assert_eq!(s.get("/v2/models/stats").expect(200, "").json(), st);

    let index = s.post("/v2/repository/index", "").expect(200, "").json();
    assert_eq!(index, json!([{"name": "grid", "version": "1", "state": "READY"}]));
    s.post("/v2/repository/index", r#"{"ready": true}"#)
        .expect(200, "");
    s.post("/v2/repository/index", r#"{"bogus": 1}"#)
        .expect(400, "bogus");
}
