//! Dynamic batching, the bounded queue, timeouts and graceful shutdown.
//! The engine gate holds the engine so that requests are queued or in
//! flight when the test needs them to be, whatever the machine's load.

use std::thread::JoinHandle;

use serde_json::{json, Value};

use crate::harness::{post, Reply, TestServer};

fn send(s: &TestServer, body: Value) -> JoinHandle<Reply> {
    let url = format!("{}/v1/act", s.base);
    std::thread::spawn(move || post(&url, &body.to_string()))
}

/// Holds the engine with one request in it; returns that request.
fn hold_engine(s: &TestServer) -> JoinHandle<Reply> {
    s.gate.close();
    let first = send(s, json!({"state": 0, "policy": "left"}));
    s.wait_for("the first batch to reach the engine", |s| {
        s.metric("legible_requests_in_flight") == 1.0 && s.metric("legible_queue_depth") == 0.0
    });
    first
}

#[test]
fn concurrent_requests_coalesce_into_one_batch() {
    let s = TestServer::start("grid", |c| c.max_batch = 64);
    let first = hold_engine(&s);
    let clients: Vec<_> = (0..24)
        .map(|i| {
            send(
                &s,
                json!({"state": i % 4, "policy": if i % 2 == 0 { "left" } else { "right" }}),
            )
        })
        .collect();
    s.wait_for("24 queued requests", |s| s.metric("legible_queue_depth") == 24.0);
    s.gate.open();
    for (i, c) in clients.into_iter().enumerate() {
        let r = c.join().unwrap().expect(200, "").json();
        let single = s
            .act(json!({"state": i % 4, "policy": if i % 2 == 0 { "left" } else { "right" }}))
            .json();
        assert_eq!(r, single, "request {i}: batched and alone must agree");
    }
    first.join().unwrap().expect(200, "");
    // The held batch had 1 request; the 24 queued behind it went as one.
    let total = s.metric("legible_batch_requests_count");
    let le16 = s.metric("legible_batch_requests_bucket{le=\"16.0\"}");
    assert_eq!(total - le16, 1.0, "exactly one batch of more than 16 requests");
    assert_eq!(
        s.metric("legible_batch_size_bucket{le=\"32.0\"}")
            - s.metric("legible_batch_size_bucket{le=\"16.0\"}"),
        1.0
    );
    s.stop().unwrap();
}

#[test]
fn a_batch_mixes_policies_alphas_and_a_bad_request() {
    let s = TestServer::start("grid", |_| {});
    let first = hold_engine(&s);
    let bodies = [
        json!({"state": 0, "policy": "left", "alpha": 0.0}),
        json!({"state": 0, "policy": "left", "alpha": 5.0}),
        json!({"state": 99, "policy": "left"}),
        json!({"states": [0, 1], "policy": ["right", "left"], "alpha": 2.0}),
        json!({"state": 0, "policy": "right"}),
    ];
    let clients: Vec<_> = bodies.iter().map(|b| send(&s, b.clone())).collect();
    s.wait_for("5 queued requests", |s| s.metric("legible_queue_depth") == 5.0);
    s.gate.open();
    let replies: Vec<Reply> = clients.into_iter().map(|c| c.join().unwrap()).collect();
    first.join().unwrap().expect(200, "");
    assert_eq!(
        s.metric("legible_batch_requests_count"),
        2.0,
        "the held batch, then one of five"
    );
    for (body, r) in bodies.iter().zip(replies) {
        if body["state"] == 99 {
            r.expect(400, "outside the table's 4 states");
        } else {
            let alone = s.act(body.clone()).expect(200, "").json();
            assert_eq!(r.expect(200, "").json(), alone, "{body}");
        }
    }
    s.stop().unwrap();
}

#[test]
fn a_full_queue_answers_503_at_once() {
    let s = TestServer::start("grid", |c| {
        c.max_queue = 3;
        c.max_batch = 1;
    });
    let first = hold_engine(&s);
    let queued: Vec<_> = (0..3)
        .map(|_| send(&s, json!({"state": 1, "policy": "left"})))
        .collect();
    s.wait_for("a full queue", |s| s.metric("legible_queue_depth") == 3.0);
    let r = s
        .act(json!({"state": 1, "policy": "left"}))
        .expect(503, "queue is full");
    assert_eq!(r.retry_after.as_deref(), Some("1"));
    let k = s.post(
        "/v2/models/grid/infer",
        r#"{"inputs": [{"name": "state", "shape": [1], "datatype": "INT64", "data": [1]},
                       {"name": "policy", "shape": [1], "datatype": "BYTES", "data": ["left"]}]}"#,
    );
    k.expect(503, "queue is full");
    s.gate.open();
    for q in queued {
        q.join().unwrap().expect(200, "");
    }
    first.join().unwrap().expect(200, "");
    s.act(json!({"state": 1, "policy": "left"})).expect(200, "");
    assert_eq!(
        s.metric("legible_requests_total{route=\"/v1/act\",code=\"503\",protocol=\"http\"}"),
        1.0
    );
    s.stop().unwrap();
}

#[test]
fn a_request_past_its_timeout_gets_504_and_is_skipped() {
    let s = TestServer::start("grid", |c| c.request_timeout_ms = 1000);
    let first = hold_engine(&s);
    s.act(json!({"state": 2, "policy": "left"}))
        .expect(504, "within 1000 ms");
    first.join().unwrap().expect(504, "within 1000 ms");
    s.gate.open();
    // The queued one never runs: the engine drops it when it gets there.
    s.wait_for("the timed-out request to leave the queue", |s| {
        s.metric("legible_timed_out_in_queue_total") == 1.0 && s.metric("legible_queue_depth") == 0.0
    });
    s.act(json!({"state": 2, "policy": "left"})).expect(200, "");
    s.stop().unwrap();
}

#[test]
fn shutdown_finishes_requests_in_flight() {
    let mut s = TestServer::start("grid", |_| {});
    let first = hold_engine(&s);
    let queued = send(&s, json!({"state": 1, "policy": "right"}));
    s.wait_for("a queued request", |s| s.metric("legible_queue_depth") == 1.0);
    let addr = s.base.trim_start_matches("http://").to_string();
    s.signal_stop();
    // New connections are refused once the listener is closed.
    let refused = (0..500).any(|_| {
        std::thread::sleep(std::time::Duration::from_millis(20));
        std::net::TcpStream::connect(&addr).is_err()
    });
    assert!(refused, "still accepting after the shutdown signal");
    s.gate.open();
    first.join().unwrap().expect(200, "");
    queued.join().unwrap().expect(200, "");
    s.stop().unwrap();
}
