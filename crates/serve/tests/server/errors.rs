//! Bad input gets a 4xx naming the problem, and the server keeps serving.

use serde_json::json;

use crate::harness::TestServer;

fn infer(s: &TestServer, inputs: serde_json::Value) -> crate::harness::Reply {
    s.post(
        "/v2/models/cartpole/infer",
        &json!({ "inputs": inputs }).to_string(),
    )
}

fn policy() -> serde_json::Value {
    json!({"name": "policy", "shape": [1], "datatype": "BYTES", "data": ["trained"]})
}

#[test]
fn bad_requests_are_named_and_do_not_disturb_others() {
    let s = TestServer::start("cartpole", |c| {
        c.max_body_bytes = 4096;
        c.max_batch = 8;
    });
    let ok = json!({"state": [0.0, 0.1, 0.0, -0.1], "policy": "trained"});
    s.act(ok.clone()).expect(200, "");
    // /v1/act
    s.act(json!({"state": [0.0, 0.1, 0.0], "policy": "trained"}))
        .expect(400, "expected 4 elements");
    s.act(json!({"state": [[0.0], 0.1, 0.0, 0.2], "policy": "trained"}))
        .expect(400, "state[0]: expected a number, got an array");
    s.act(json!({"state": [0.0, "NaN", 0.0, 0.1], "policy": "trained"}))
        .expect(400, "state[1]: expected a number");
    s.act(json!({"state": [0.0, 1e39, 0.0, 0.1], "policy": "trained"}))
        .expect(400, "not a finite float32");
    s.act(json!({"state": [0.0, 0.1, 0.0, 0.1], "policy": "nobody"}))
        .expect(400, "no policy 'nobody'");
    s.act(json!({"state": [0.0, 0.1, 0.0, 0.1]}))
        .expect(400, "missing `policy`");
    s.act(json!({"state": [0.0, 0.1, 0.0, 0.1], "policy": "trained", "alpha": -1.0}))
        .expect(400, "alpha");
    s.act(json!({"state": [0.0, 0.1, 0.0, 0.1], "policy": "trained", "colour": 1}))
        .expect(400, "unknown field `colour`");
    s.act(json!({"policy": "trained"})).expect(400, "missing `state`");
    s.act(json!({"states": [], "policy": "trained"}))
        .expect(400, "empty");
    s.act(json!({"states": [[0.0, 0.1, 0.0, 0.1]], "policy": ["trained", "fixture"]}))
        .expect(400, "2 values for 1 states");
    let nine: Vec<_> = (0..9).map(|_| json!([0.0, 0.0, 0.0, 0.0])).collect();
    s.act(json!({"states": nine, "policy": "trained"}))
        .expect(400, "more than max_batch = 8");
    s.post(
        "/v1/act",
        "{\"state\": [0.0, NaN, 0.0, 0.0], \"policy\": \"trained\"}",
    )
    .expect(400, "malformed request body");
    s.post("/v1/act", "{\"state\": [0.0, 0.1")
        .expect(400, "malformed request body: EOF");
    s.post("/v1/act", "").expect(400, "malformed request body");
    let big = format!(
        "{{\"state\": [{}0.0], \"policy\": \"trained\"}}",
        "0.0, ".repeat(2000)
    );
    s.post("/v1/act", &big)
        .expect(413, "larger than the limit of 4096 bytes");
    // KServe
    let state = |shape: serde_json::Value, datatype: &str, data: serde_json::Value| json!({"name": "state", "shape": shape, "datatype": datatype, "data": data});
    infer(
        &s,
        json!([state(json!([1, 3]), "FP32", json!([0.0, 0.0, 0.0])), policy()]),
    )
    .expect(400, "shape [1, 3]");
    infer(
        &s,
        json!([
            state(json!([2, 4]), "FP32", json!([0.0, 0.0, 0.0, 0.0])),
            policy()
        ]),
    )
    .expect(400, "holds 8 values, data has 4");
    infer(
        &s,
        json!([
            state(json!([1, 4]), "BOOL", json!([true, false, true, true])),
            policy()
        ]),
    )
    .expect(400, "datatype BOOL");
    infer(
        &s,
        json!([state(json!([1, 4]), "INT64", json!([0, 1.5, 0, 0])), policy()]),
    )
    .expect(400, "datatype INT64 but the value is 1.5");
    infer(
        &s,
        json!([state(json!([1, 4]), "FP32", json!([0, "NaN", 0, 0])), policy()]),
    )
    .expect(400, "expected a number");
    // Without 'policy' the request is state-only (issue 27), not an error.
    infer(&s, json!([state(json!([1, 4]), "FP32", json!([0, 0, 0, 0]))])).expect(200, "");
    infer(&s, json!([policy()])).expect(400, "missing input 'state'");
    let bad_policy = json!({"name": "policy", "shape": [1], "datatype": "INT64", "data": [5]});
    infer(
        &s,
        json!([state(json!([1, 4]), "FP32", json!([0, 0, 0, 0])), bad_policy]),
    )
    .expect(400, "5 is not a policy index");
    let extra = json!({"name": "colour", "shape": [1], "datatype": "FP32", "data": [1]});
    infer(
        &s,
        json!([state(json!([1, 4]), "FP32", json!([0, 0, 0, 0])), policy(), extra]),
    )
    .expect(400, "unknown input 'colour'");
    let outputs = json!({"inputs": [state(json!([1, 4]), "FP32", json!([0, 0, 0, 0])), policy()], "outputs": [{"name": "value"}]});
    s.post("/v2/models/cartpole/infer", &outputs.to_string())
        .expect(400, "unknown output 'value'");
    s.post("/v2/models/cartpole/infer", "{\"inputs\": [")
        .expect(400, "malformed request body");
    // Still serving.
    s.act(ok).expect(200, "");
    let fine = infer(
        &s,
        json!([state(json!([1, 4]), "INT32", json!([0, 0, 0, 0])), policy()]),
    )
    .expect(200, "");
    assert_eq!(fine.json()["outputs"][1]["name"], "action");
    assert!(s.metric("legible_requests_total{route=\"/v1/act\",code=\"400\",protocol=\"http\"}") >= 15.0);
    assert_eq!(
        s.metric("legible_requests_total{route=\"/v1/act\",code=\"413\",protocol=\"http\"}"),
        1.0
    );
    s.stop().unwrap();
}

#[test]
fn a_state_outside_a_tabular_set_is_refused() {
    let s = TestServer::start("grid", |_| {});
    s.act(json!({"state": 4, "policy": "left"}))
        .expect(400, "outside the table's 4 states");
    s.act(json!({"state": 1.5, "policy": "left"}))
        .expect(400, "integer states");
    s.act(json!({"state": [1], "policy": "left"}))
        .expect(400, "expected a number");
    // Alone in its batch or not, only the bad row's request fails.
    s.act(json!({"state": 3, "policy": "right"})).expect(200, "");
    s.stop().unwrap();
}
