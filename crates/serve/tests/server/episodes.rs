//! The sequential observer's episodes: server-side (TTL, LRU bound,
//! one request at a time) and client-carried, which must agree.

use std::time::Duration;

use serde_json::{json, Value};

use crate::harness::TestServer;

fn legibility(r: &Value) -> f64 {
    r["legibility"].as_f64().unwrap()
}

#[test]
fn server_side_episodes_accumulate_evidence() {
    let s = TestServer::start("grid", |_| {});
    let step = |id: &str| {
        s.act(json!({"state": 0, "policy": "left", "episode": id}))
            .expect(200, "")
            .json()
    };
    let one = step("e1");
    assert_eq!(one["episode"], json!({"id": "e1", "step": 1}));
    let two = step("e1");
    assert_eq!(two["episode"]["step"], 2);
    // The observer has seen action 1 once already: it is surer of "left".
    assert!(legibility(&two) > legibility(&one) + 0.05, "{one} {two}");
    // Another episode starts from the prior.
    let other = step("e2");
    assert_eq!(other["episode"]["step"], 1);
    assert!((legibility(&other) - legibility(&one)).abs() < 1e-6);
    // The client reports that it executed action 0 (which both policies
    // share) instead: the observer learned nothing from that step.
    let r = s
        .act(json!({"state": 0, "policy": "left", "episode": "e2", "previous_action": 0}))
        .expect(200, "")
        .json();
    let after_0 = legibility(&r);
    assert!(after_0 < legibility(&two) - 0.05, "{r}");
    assert_eq!(s.metric("legible_episodes"), 2.0);
    s.act(json!({"state": 0, "policy": "left", "episode": "e2", "previous_action": 7}))
        .expect(400, "action 7 out of range");
    // Batch form: one id per row.
    let b = s
        .act(json!({"states": [0, 0], "policy": "left", "episode": ["e1", null]}))
        .expect(200, "")
        .json();
    assert_eq!(b["results"][0]["episode"]["step"], 3);
    assert!(b["results"][1].get("episode").is_none());
    s.act(json!({"states": [0, 0], "policy": "left", "episode": "e1"}))
        .expect(400, "one per row");
    s.act(json!({"states": [0, 0], "policy": "left", "episode": ["e9", "e9"]}))
        .expect(409, "episode 'e9' is in use");
    // Ids are bounded: 256 bytes are kept, 257 refused before anything runs.
    let longest = "x".repeat(256);
    s.act(json!({"state": 0, "policy": "left", "episode": longest}))
        .expect(200, "");
    s.act(json!({"state": 0, "policy": "left", "episode": "x".repeat(257)}))
        .expect(400, "the episode id is 257 bytes; at most 256");
    // alpha is finite, >= 0 and at most 1e6.
    s.act(json!({"state": 0, "policy": "left", "alpha": 1e308}))
        .expect(400, "alpha: 1e308 is past the largest a request may ask for, 1e6");
    s.act(json!({"state": 0, "policy": "left", "alpha": -1.0}))
        .expect(400, "alpha");
    s.act(json!({"state": 0, "policy": "left", "alpha": 1e6}))
        .expect(200, "");
    s.stop().unwrap();
}

#[test]
fn client_carried_state_gives_the_same_answers() {
    let s = TestServer::start("grid", |_| {});
    let mut carried = json!({});
    for (t, (state, prev)) in [(0, None), (1, None), (0, Some(2)), (2, None)]
        .into_iter()
        .enumerate()
    {
        let mut server = json!({"state": state, "policy": "left", "episode": "ep"});
        let mut client = json!({"state": state, "policy": "left", "episode_state": carried});
        if let Some(p) = prev {
            server["previous_action"] = json!(p);
            client["previous_action"] = json!(p);
        }
        let a = s.act(server).expect(200, "").json();
        let b = s.act(client).expect(200, "").json();
        assert_eq!(a["action"], b["action"], "step {t}");
        assert_eq!(a["posterior"], b["posterior"], "step {t}");
        assert_eq!(b["episode_state"]["step"], t as u64 + 1);
        carried = b["episode_state"].clone();
    }
    let mut bad = carried.clone();
    bad["belief"]["log_p"] = json!([0.0, 0.0]);
    s.act(json!({"state": 0, "policy": "left", "episode_state": bad}))
        .expect(400, "sum to 2");
    let mut bad = carried.clone();
    bad["pending"]["q"] = json!([1.0, 2.0]);
    s.act(json!({"state": 0, "policy": "left", "episode_state": bad}))
        .expect(400, "pending.q has 2 values");
    s.act(json!({"state": 0, "policy": "left", "episode_state": 3}))
        .expect(400, "episode_state");
    s.act(json!({"state": 0, "policy": "left", "episode_state": carried, "episode": "x"}))
        .expect(400, "not both");
    s.stop().unwrap();
}

#[test]
fn episodes_expire_and_are_bounded() {
    let s = TestServer::start("grid", |c| {
        c.max_episodes = 2;
        c.episode_ttl_s = 1;
    });
    let step = |id: &str| {
        s.act(json!({"state": 0, "policy": "left", "episode": id}))
            .expect(200, "")
            .json()["episode"]["step"]
            .as_u64()
            .unwrap()
    };
    assert_eq!((step("a"), step("a"), step("b")), (1, 2, 1));
    // A third episode evicts the least recently used, "a".
    assert_eq!(step("c"), 1);
    assert_eq!(
        s.metric("legible_episodes_removed_total{reason=\"capacity\"}"),
        1.0
    );
    assert_eq!(step("c"), 2);
    assert_eq!(step("a"), 1, "evicted, so a new episode");
    std::thread::sleep(Duration::from_millis(2100));
    assert_eq!(step("c"), 1, "expired after its TTL");
    assert!(s.metric("legible_episodes_removed_total{reason=\"ttl\"}") >= 1.0);
    s.stop().unwrap();
}

#[test]
fn one_request_at_a_time_per_episode() {
    let s = TestServer::start("grid", |_| {});
    s.gate.close();
    let base = s.base.clone();
    let first = std::thread::spawn(move || {
        crate::harness::post(
            &format!("{base}/v1/act"),
            r#"{"state": 0, "policy": "left", "episode": "solo"}"#,
        )
    });
    s.wait_for("the first request to be in the engine", |s| {
        s.metric("legible_requests_in_flight") == 1.0
    });
    s.act(json!({"state": 0, "policy": "left", "episode": "solo"}))
        .expect(409, "in use by another request");
    s.gate.open();
    assert_eq!(first.join().unwrap().status, 200);
    let r = s
        .act(json!({"state": 0, "policy": "left", "episode": "solo"}))
        .expect(200, "")
        .json();
    assert_eq!(r["episode"]["step"], 2);
    s.stop().unwrap();
}
