//! Triton's sequence extension over KServe v2 HTTP: `sequence_id`,
//! `sequence_start`, `sequence_end` in the request's parameters carry an
//! episode's belief from step to step, exactly as server-side `episode`
//! ids do; steps of a sequence that was never started, has ended or was
//! reaped are refused; unknown request fields are ignored.

use std::time::Duration;

use serde_json::{json, Value};

use crate::harness::TestServer;

/// A one-row KServe infer body for the tabular "grid" set.
fn body(state: i64, params: Value) -> String {
    json!({
        "inputs": [
            {"name": "state", "shape": [1], "datatype": "INT64", "data": [state]},
            {"name": "policy", "shape": [1], "datatype": "BYTES", "data": ["left"]},
        ],
        "parameters": params,
    })
    .to_string()
}

fn output(r: &Value, name: &str) -> Value {
    r["outputs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|o| o["name"] == name)
        .unwrap_or_else(|| panic!("no output {name} in {r}"))["data"]
        .clone()
}

/// JSON numbers as f32 (KServe writes an f32 through f64, /v1/act as f32).
fn f32s(v: &Value) -> Vec<f32> {
    match v {
        Value::Array(a) => a.iter().flat_map(f32s).collect(),
        v => vec![v.as_f64().unwrap() as f32],
    }
}

fn infer(s: &TestServer, state: i64, params: Value) -> Value {
    s.post("/v2/models/grid/infer", &body(state, params))
        .expect(200, "")
        .json()
}

#[test]
fn a_sequence_carries_the_belief_as_an_episode_does() {
    let s = TestServer::start("grid", |_| {});
    let states = [0, 1, 0, 2, 0];
    for (t, &state) in states.iter().enumerate() {
        let last = t + 1 == states.len();
        let params = json!({"sequence_id": 42, "sequence_start": t == 0, "sequence_end": last});
        let seq = infer(&s, state, params);
        let ep = s
            .act(json!({"state": state, "policy": "left", "episode": "same"}))
            .expect(200, "")
            .json();
        assert_eq!(output(&seq, "action")[0], ep["action"], "step {t}");
        assert_eq!(
            f32s(&output(&seq, "posterior")),
            f32s(&ep["posterior"]),
            "step {t}"
        );
        assert_eq!(
            f32s(&output(&seq, "legibility")),
            f32s(&ep["legibility"]),
            "step {t}"
        );
        if t == 1 {
            assert_eq!(s.metric("legible_sequences"), 1.0);
        }
    }
    // The end freed it: another step is refused in Triton's words.
    s.post("/v2/models/grid/infer", &body(0, json!({"sequence_id": 42})))
        .expect(
            400,
            "must specify the START flag on the first request of the sequence",
        );
    assert_eq!(s.metric("legible_sequences"), 0.0);
    assert_eq!(s.metric("legible_sequences_removed_total{reason=\"end\"}"), 1.0);
    // A step for a sequence never started is the same error, not an episode.
    s.post("/v2/models/grid/infer", &body(0, json!({"sequence_id": 7})))
        .expect(400, "sequence 7 to model 'grid' must specify the START flag");
    s.stop().unwrap();
}

#[test]
fn interleaved_sequences_and_a_restart_keep_their_own_beliefs() {
    let s = TestServer::start("grid", |_| {});
    let start = |id: Value| json!({"sequence_id": id, "sequence_start": true});
    let a0 = infer(&s, 0, start(json!(1)));
    let b0 = infer(&s, 0, start(json!("1")));
    assert_eq!(output(&a0, "posterior"), output(&b0, "posterior"));
    let a1 = infer(&s, 0, json!({"sequence_id": 1}));
    // "1" and 1 are two sequences: b has seen one step, as a had.
    let b1 = infer(&s, 0, json!({"sequence_id": "1"}));
    assert_eq!(output(&a1, "posterior"), output(&b1, "posterior"));
    assert_ne!(
        output(&a0, "legibility"),
        output(&a1, "legibility"),
        "evidence accumulates"
    );
    // START again: back to the prior.
    let again = infer(&s, 0, start(json!(1)));
    assert_eq!(output(&again, "legibility"), output(&a0, "legibility"));
    // A sequence and an episode id together, and a batch, are refused.
    let both = json!({
        "inputs": [
            {"name": "state", "shape": [1], "datatype": "INT64", "data": [0]},
            {"name": "policy", "shape": [1], "datatype": "BYTES", "data": ["left"]},
            {"name": "episode", "shape": [1], "datatype": "BYTES", "data": ["e"]},
        ],
        "parameters": {"sequence_id": 3, "sequence_start": true},
    });
    s.post("/v2/models/grid/infer", &both.to_string())
        .expect(400, "give one of the two");
    let batch = json!({
        "inputs": [
            {"name": "state", "shape": [2], "datatype": "INT64", "data": [0, 1]},
            {"name": "policy", "shape": [1], "datatype": "BYTES", "data": ["left"]},
        ],
        "parameters": {"sequence_id": 3, "sequence_start": true},
    });
    s.post("/v2/models/grid/infer", &batch.to_string())
        .expect(400, "carries one state");
    s.post("/v2/models/grid/infer", &body(0, json!({"sequence_id": -3})))
        .expect(400, "parameters.sequence_id");
    s.post("/v2/models/grid/infer", &body(0, json!({"sequence_start": true})))
        .expect(400, "no sequence_id");
    s.stop().unwrap();
}

#[test]
fn an_idle_sequence_is_reaped_and_then_refused() {
    let s = TestServer::start("grid", |c| c.max_sequence_idle_us = 200_000);
    infer(&s, 0, json!({"sequence_id": 9, "sequence_start": true}));
    infer(&s, 0, json!({"sequence_id": 9}));
    std::thread::sleep(Duration::from_millis(400));
    s.post("/v2/models/grid/infer", &body(0, json!({"sequence_id": 9})))
        .expect(400, "idle longer than max_sequence_idle_microseconds = 200000");
    assert!(s.metric("legible_sequences_removed_total{reason=\"ttl\"}") >= 1.0);
    let cfg = s.get("/v2/models/grid/config").expect(200, "").json();
    assert_eq!(
        cfg["sequence_batching"]["max_sequence_idle_microseconds"],
        200_000
    );
    s.stop().unwrap();
}

#[test]
fn request_fields_the_server_does_not_use_are_ignored() {
    let s = TestServer::start("grid", |_| {});
    let r = json!({
        "model_name": "grid",
        "model_version": "1",
        "id": "x",
        "inputs": [
            {"name": "state", "shape": [1], "datatype": "INT64", "data": [0], "extra": 1},
            {"name": "policy", "shape": [1], "datatype": "BYTES", "data": ["left"]},
        ],
        "outputs": [{"name": "action", "note": "unused"}],
        "parameters": {"priority": 1, "timeout": 1000, "whatever": [1, 2]},
    });
    s.post("/v2/models/grid/infer", &r.to_string()).expect(200, "");
    // What the server reads is still checked.
    let bad = json!({"model_name": "grid", "inputs": [{"name": "state", "shape": "x", "datatype": "INT64", "data": [0]}]});
    s.post("/v2/models/grid/infer", &bad.to_string())
        .expect(400, "shape");
    s.stop().unwrap();
}
