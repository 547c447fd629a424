//! Every endpoint, and answers checked against the library computing the
//! same thing in-process.

use candle_core::{DType, Device, Tensor};
use legible_head::{LegibilityHead, LegibilityInputs};
use serde_json::{json, Value};

use crate::harness::{load_set, TestServer};

fn f32s(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

fn close(a: &[f32], b: &[f32]) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "{a:?} vs {b:?}");
    }
}

/// What the library says for these states: (q [B*C*A], legible, greedy,
/// posterior of the legible action [B*C]).
fn reference(
    set: &str,
    states: Tensor,
    pursued: &[usize],
    alpha: f64,
) -> (Vec<f32>, Vec<u32>, Vec<u32>, Vec<f32>) {
    let set = load_set(set);
    let q = set.q_values(&states).unwrap();
    let head = LegibilityHead::new(set.settings().head.observer(), alpha).unwrap();
    let out = head.compute(&LegibilityInputs::new(&q, pursued)).unwrap();
    let (b, c, a) = q.dims3().unwrap();
    let post = out.posterior.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let mut p = Vec::new();
    for r in 0..b {
        for pi in 0..c {
            p.push(post[(r * c + pi) * a + out.legible_action[r] as usize]);
        }
    }
    let q = q.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    (q, out.legible_action, out.greedy_action, p)
}

#[test]
fn health_metadata_and_routing() {
    let s = TestServer::start("grid", |_| {});
    assert_eq!(s.get("/v2/health/live").expect(200, "").json()["live"], true);
    assert_eq!(s.get("/v2/health/ready").expect(200, "").json()["ready"], true);
    let meta = s.get("/v2").expect(200, "").json();
    assert_eq!(meta["models"], json!(["grid"]));
    assert_eq!(
        meta["engine"]["simd"],
        json!(legible_core::engine::simd::level().name()),
        "the SIMD level in {meta}"
    );
    let m = s.get("/v2/models/grid").expect(200, "").json();
    assert_eq!(m["name"], "grid");
    assert_eq!(m["parameters"]["policies"], json!(["left", "right"]));
    assert_eq!(
        m["inputs"][0],
        json!({"name": "state", "datatype": "INT64", "shape": [-1]})
    );
    assert_eq!(m["outputs"][0]["shape"], json!([-1, 2, 3]));
    s.get("/v2/models/grid/ready").expect(200, "");
    s.get("/v2/models/other").expect(404, "unknown model 'other'");
    s.get("/v2/models/other/ready")
        .expect(404, "unknown model 'other'");
    s.post("/v2/models/other/infer", "{}")
        .expect(404, "unknown model 'other'");
    s.get("/v3/nothing").expect(404, "no route GET /v3/nothing");
    s.get("/v1/act").expect(405, "GET");
    let metrics = s.get("/metrics").expect(200, "");
    assert!(
        metrics
            .content_type
            .starts_with("application/openmetrics-text; version=1.0.0"),
        "{}",
        metrics.content_type
    );
    assert!(metrics.body.ends_with("# EOF\n"), "{}", metrics.body);
    // OpenMetrics names a counter family without its `_total`.
    for name in [
        "legible_requests",
        "legible_request_duration_seconds",
        "legible_queue_wait_seconds",
        "legible_batch_size",
        "legible_queue_depth",
    ] {
        assert!(
            metrics.body.contains(&format!("# TYPE {name} ")),
            "{name} missing"
        );
    }
    assert_eq!(
        s.metric("legible_requests_total{route=\"/v2/models/{name}\",code=\"404\",protocol=\"http\"}"),
        1.0
    );
    s.stop().unwrap();
}

#[test]
fn act_single_and_batch_on_a_tabular_set() {
    let s = TestServer::start("grid", |_| {});
    // State 0: both policies prefer action 0; only "left" also likes action
    // 1, so action 1 is the legible one for "left", 2 for "right".
    let r = s
        .act(json!({"state": 0, "policy": "left"}))
        .expect(200, "")
        .json();
    assert_eq!(
        (r["action"].as_u64(), r["greedy_action"].as_u64()),
        (Some(1), Some(0))
    );
    let post = f32s(&r["posterior"]);
    assert!((post.iter().sum::<f32>() - 1.0).abs() < 1e-5 && post[0] > 0.5);
    assert_eq!(r["legibility"].as_f64().unwrap() as f32, post[0]);
    assert_eq!(r["policy"], "left");
    assert!(r.get("episode").is_none() && r.get("episode_state").is_none());
    // alpha = 0 turns the regulariser off: the greedy action.
    let r = s
        .act(json!({"state": 0, "policy": "left", "alpha": 0.0}))
        .expect(200, "")
        .json();
    assert_eq!(r["action"], 0);
    let b = s
        .act(json!({"states": [0, 0, 1, 3], "policy": ["left", "right", "right", "left"]}))
        .expect(200, "")
        .json();
    let res = b["results"].as_array().unwrap();
    assert_eq!(res.len(), 4);
    let (_, legible, greedy, _) = reference(
        "grid",
        Tensor::new(&[0i64, 0, 1, 3], &Device::Cpu).unwrap(),
        &[0, 1, 1, 0],
        1.0,
    );
    for (i, r) in res.iter().enumerate() {
        assert_eq!(r["action"].as_u64().unwrap() as u32, legible[i], "row {i}");
        assert_eq!(r["greedy_action"].as_u64().unwrap() as u32, greedy[i], "row {i}");
    }
    assert_eq!(res[1]["action"], 2);
    // One policy for every row.
    let b = s
        .act(json!({"states": [0, 0], "policy": "right"}))
        .expect(200, "")
        .json();
    assert_eq!(b["results"][1]["policy"], "right");
    s.stop().unwrap();
}

#[test]
fn kserve_infer_matches_the_library_on_float_states() {
    let s = TestServer::start("cartpole", |_| {});
    let states = [
        [0.01f32, -0.2, 0.03, 0.25],
        [0.1, 0.5, -0.05, -0.6],
        [-0.02, 0.0, 0.01, 0.02],
    ];
    let flat: Vec<f32> = states.iter().flatten().copied().collect();
    let (q, legible, greedy, post) = reference(
        "cartpole",
        Tensor::new(&states, &Device::Cpu).unwrap(),
        &[0, 1, 0],
        1.0,
    );
    let body = json!({
        "id": "req-7",
        "inputs": [
            {"name": "state", "shape": [3, 4], "datatype": "FP32", "data": flat},
            {"name": "policy", "shape": [3], "datatype": "BYTES", "data": ["trained", "fixture", "trained"]},
        ]
    });
    let r = s
        .post("/v2/models/cartpole/infer", &body.to_string())
        .expect(200, "")
        .json();
    assert_eq!(
        (r["model_name"].as_str(), r["id"].as_str()),
        (Some("cartpole"), Some("req-7"))
    );
    let out = |name: &str| {
        r["outputs"]
            .as_array()
            .unwrap()
            .iter()
            .find(|o| o["name"] == name)
            .unwrap()
            .clone()
    };
    assert_eq!(out("q_values")["shape"], json!([3, 2, 2]));
    close(&f32s(&out("q_values")["data"]), &q);
    let ints = |v: Value| {
        v["data"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as u32)
            .collect::<Vec<_>>()
    };
    assert_eq!(ints(out("action")), legible);
    assert_eq!(ints(out("greedy_action")), greedy);
    assert_eq!(out("action")["datatype"], "INT64");
    close(&f32s(&out("posterior")["data"]), &post);
    assert_eq!(out("posterior")["shape"], json!([3, 2]));
    // FP64, nested data, policy indices broadcast from [1], alpha, a subset of outputs.
    let body = json!({
        "inputs": [
            {"name": "state", "shape": [3, 4], "datatype": "FP64", "data": states},
            {"name": "policy", "shape": [1], "datatype": "INT64", "data": [1]},
            {"name": "alpha", "shape": [1], "datatype": "FP64", "data": [0.0]},
        ],
        "outputs": [{"name": "action"}, {"name": "greedy_action"}]
    });
    let r = s
        .post("/v2/models/cartpole/infer", &body.to_string())
        .expect(200, "")
        .json();
    let outs = r["outputs"].as_array().unwrap();
    assert_eq!(outs.len(), 2);
    assert_eq!(
        outs[0]["data"], outs[1]["data"],
        "alpha 0 gives the greedy action"
    );
    // The same through /v1/act.
    let r = s
        .act(json!({"state": states[1], "policy": "fixture"}))
        .expect(200, "")
        .json();
    assert_eq!(r["action"].as_u64().unwrap() as u32, legible[1]);
    close(&f32s(&r["posterior"]), &post[2..4]);
    s.stop().unwrap();
}

#[test]
fn integer_states_with_views_on_the_tunnel_like_set() {
    let s = TestServer::start("tunnel", |_| {});
    // Five 12x20 matrices: cells of each colour, obstacles, agent.
    let mut grid = vec![vec![vec![0i64; 20]; 12]; 5];
    grid[0][6][1] = 1;
    grid[1][3][4] = 1;
    grid[2][0][19] = 1;
    grid[3][11][19] = 1;
    grid[4][6][19] = 1;
    let flat: Vec<i64> = grid.iter().flatten().flatten().copied().collect();
    let states = Tensor::from_vec(flat.clone(), (1, 5, 12, 20), &Device::Cpu).unwrap();
    let (q, legible, _, _) = reference("tunnel", states, &[2], 1.0);
    let r = s
        .act(json!({"state": grid, "policy": "blue"}))
        .expect(200, "")
        .json();
    assert_eq!(r["action"].as_u64().unwrap() as u32, legible[0]);
    let body = json!({"inputs": [
        {"name": "state", "shape": [1, 5, 12, 20], "datatype": "INT32", "data": flat},
        {"name": "policy", "shape": [1], "datatype": "BYTES", "data": ["blue"]},
    ]});
    let r = s
        .post("/v2/models/tunnel/infer", &body.to_string())
        .expect(200, "")
        .json();
    close(&f32s(&r["outputs"][0]["data"]), &q);
    assert_eq!(load_set("tunnel").state().dtype, DType::I64);
    s.stop().unwrap();
}

/// A request with only `state` (generic KServe tooling): Q-values of every
/// policy, each policy's greedy action and the observer's posterior over
/// the policies for every candidate action, as the library computes them.
#[test]
fn state_only_requests_answer_about_every_policy() {
    let s = TestServer::start("cartpole", |_| {});
    let states = [[0.01f32, -0.2, 0.03, 0.25], [0.1, 0.5, -0.05, -0.6]];
    let flat: Vec<f32> = states.iter().flatten().copied().collect();
    let set = load_set("cartpole");
    let x = Tensor::new(&states, &Device::Cpu).unwrap();
    let q = set.q_values(&x).unwrap();
    let (b, c, a) = q.dims3().unwrap();
    let head = LegibilityHead::new(set.settings().head.observer(), set.settings().head.alpha()).unwrap();
    let post = head
        .compute(&LegibilityInputs::new(&q, &[0, 0]))
        .unwrap()
        .posterior;
    let post = post.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let qv = q.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let body = json!({"inputs": [{"name": "state", "shape": [2, 4], "datatype": "FP32", "data": flat}]});
    let r = s
        .post("/v2/models/cartpole/infer", &body.to_string())
        .expect(200, "")
        .json();
    let outs = r["outputs"].as_array().unwrap();
    let names: Vec<&str> = outs.iter().map(|o| o["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["q_values", "greedy_actions", "posteriors"]);
    close(&f32s(&outs[0]["data"]), &qv);
    assert_eq!(outs[1]["shape"], json!([b, c]));
    assert_eq!(outs[2]["shape"], json!([b, a, c]));
    let greedy: Vec<u64> = outs[1]["data"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    let posteriors = f32s(&outs[2]["data"]);
    for r in 0..b {
        for pi in 0..c {
            let row = &qv[(r * c + pi) * a..][..a];
            let best = (0..a).fold(0, |best, k| if row[k] > row[best] { k } else { best });
            assert_eq!(greedy[r * c + pi], best as u64, "row {r} policy {pi}");
            for k in 0..a {
                let got = posteriors[(r * a + k) * c + pi];
                let want = post[(r * c + pi) * a + k];
                assert!(
                    (got - want).abs() <= 1e-6,
                    "row {r} action {k} policy {pi}: {got} vs {want}"
                );
            }
        }
        for k in 0..a {
            let sum: f32 = posteriors[(r * a + k) * c..][..c].iter().sum();
            assert!((sum - 1.0).abs() < 1e-5, "a posterior sums to 1: {sum}");
        }
    }
    // Outputs that need a pursued policy are refused by name; an episode too.
    let ask = json!({"inputs": body["inputs"], "outputs": [{"name": "action"}]});
    s.post("/v2/models/cartpole/infer", &ask.to_string())
        .expect(400, "output 'action' needs input 'policy'");
    let ep = json!({"inputs": [
        {"name": "state", "shape": [1, 4], "datatype": "FP32", "data": [0.0, 0.0, 0.0, 0.0]},
        {"name": "episode", "shape": [1], "datatype": "BYTES", "data": ["e"]},
    ]});
    s.post("/v2/models/cartpole/infer", &ep.to_string())
        .expect(400, "input 'episode' needs input 'policy'");
    // With a policy, the new outputs can be asked for too.
    let both = json!({"inputs": [
        {"name": "state", "shape": [2, 4], "datatype": "FP32", "data": flat},
        {"name": "policy", "shape": [1], "datatype": "BYTES", "data": ["trained"]},
    ], "outputs": [{"name": "posteriors"}, {"name": "action"}]});
    let r = s
        .post("/v2/models/cartpole/infer", &both.to_string())
        .expect(200, "")
        .json();
    close(&f32s(&r["outputs"][0]["data"]), &posteriors);
    let cfg = s.get("/v2/models/cartpole/config").expect(200, "").json();
    assert_eq!(cfg["input"][1]["optional"], true);
    s.stop().unwrap();
}
