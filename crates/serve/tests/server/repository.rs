//! `--model-repository`: a temporary Triton-style repository built from the
//! shipped models, every model under its own name and version, a model that
//! fails to load listed UNAVAILABLE while the others serve.

use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use crate::harness::{get, post, TestServer};

/// A repository in the temp folder, removed on drop.
pub struct Repo(pub PathBuf);

impl Drop for Repo {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        if p.is_file() {
            std::fs::copy(&p, to.join(p.file_name().unwrap())).unwrap();
        }
    }
}

/// `targets/1` and `targets/3` (the CartPole target set), `cartpole/1`
/// (the plain ONNX model), `tabular/1` (a tabular set), `broken/1` (a set
/// file naming a missing model) and `.hidden/` (skipped).
pub fn build_repository(tag: &str) -> Repo {
    let root = legible_testing::workspace_root();
    let dir = std::env::temp_dir().join(format!("legible-repo-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    copy_dir(&root.join("models/cartpole-targets"), &dir.join("targets/1"));
    copy_dir(&root.join("models/cartpole-targets"), &dir.join("targets/3"));
    std::fs::create_dir_all(dir.join("cartpole/1")).unwrap();
    std::fs::copy(
        root.join("models/cartpole/cartpole.onnx"),
        dir.join("cartpole/1/model.onnx"),
    )
    .unwrap();
    copy_dir(&root.join("tests/fixtures/sets"), &dir.join("tabular/1"));
    std::fs::rename(dir.join("tabular/1/tabular.toml"), dir.join("tabular/1/set.toml")).unwrap();
    std::fs::create_dir_all(dir.join("broken/1")).unwrap();
    std::fs::write(
        dir.join("broken/1/set.toml"),
        "[[policy]]\nname = \"gone\"\nmodel = \"missing.onnx\"\n",
    )
    .unwrap();
    std::fs::create_dir_all(dir.join(".hidden/1")).unwrap();
    Repo(dir)
}

fn cartpole_infer(version: Option<&str>, policy: &str) -> (String, Value) {
    let path = match version {
        Some(v) => format!("/versions/{v}/infer"),
        None => "/infer".to_string(),
    };
    let body = json!({"inputs": [
        {"name": "state", "shape": [1, 4], "datatype": "FP32", "data": [0.01, -0.02, 0.03, 0.04]},
        {"name": "policy", "shape": [1], "datatype": "BYTES", "data": [policy]},
    ]});
    (path, body)
}

#[test]
fn every_model_serves_under_its_name_and_version() {
    let repo = build_repository("serve");
    let s = TestServer::start_repository(repo.0.clone());

    let meta = get(&format!("{}/v2", s.base)).expect(200, "").json();
    assert_eq!(
        meta["models"],
        json!(["broken", "cartpole", "tabular", "targets"])
    );

    // The highest version by default; every version by its number.
    let m = get(&format!("{}/v2/models/targets", s.base))
        .expect(200, "")
        .json();
    assert_eq!(m["versions"], json!(["1", "3"]));
    for (version, expect) in [(None, "3"), (Some("1"), "1"), (Some("3"), "3")] {
        let (path, body) = cartpole_infer(version, "left");
        let r = post(&format!("{}/v2/models/targets{path}", s.base), &body.to_string())
            .expect(200, "")
            .json();
        assert_eq!(r["model_name"], "targets");
        assert_eq!(r["model_version"], expect, "{version:?}");
    }
    let (path, body) = cartpole_infer(Some("2"), "left");
    post(&format!("{}/v2/models/targets{path}", s.base), &body.to_string())
        .expect(404, "unknown version '2' of model 'targets' (versions: 1, 3)");

    // The plain ONNX model: a set of one policy, named by its file.
    let m = get(&format!("{}/v2/models/cartpole", s.base))
        .expect(200, "")
        .json();
    assert_eq!(m["name"], "cartpole");
    let (path, body) = cartpole_infer(None, "model");
    let r = post(&format!("{}/v2/models/cartpole{path}", s.base), &body.to_string())
        .expect(200, "")
        .json();
    assert_eq!(r["model_version"], "1");

    // A tabular set beside them, with its own batcher and engine.
    let r = post(
        &format!("{}/v2/models/tabular/infer", s.base),
        &json!({"inputs": [{"name": "state", "shape": [2], "datatype": "INT64", "data": [0, 1]},
                           {"name": "policy", "shape": [1], "datatype": "BYTES", "data": ["t0"]}]})
        .to_string(),
    )
    .expect(200, "")
    .json();
    assert_eq!(r["outputs"][0]["shape"][0], 2);

    // /v1/act picks a model by name.
    post(
        &format!("{}/v1/act", s.base),
        &json!({"model": "targets", "state": [0.0, 0.0, 0.0, 0.0], "policy": "left"}).to_string(),
    )
    .expect(200, "");
    post(
        &format!("{}/v1/act", s.base),
        &json!({"model": "nope", "state": [0.0], "policy": "left"}).to_string(),
    )
    .expect(404, "unknown model 'nope'");

    // The broken model is listed with its reason and answers 503; the
    // server stays ready.
    post(&format!("{}/v2/models/broken/infer", s.base), "{}")
        .expect(503, "model 'broken' version 1 is UNAVAILABLE");
    get(&format!("{}/v2/health/ready", s.base)).expect(200, "");
    let index = post(&format!("{}/v2/repository/index", s.base), "")
        .expect(200, "")
        .json();
    let entries: Vec<(String, String, String)> = index
        .as_array()
        .unwrap()
        .iter()
        .map(|m| {
            let f = |k: &str| m[k].as_str().unwrap_or_default().to_string();
            (f("name"), f("version"), f("state"))
        })
        .collect();
    let want = [
        ("broken", "1", "UNAVAILABLE"),
        ("cartpole", "1", "READY"),
        ("tabular", "1", "READY"),
        ("targets", "1", "READY"),
        ("targets", "3", "READY"),
    ];
    let want: Vec<(String, String, String)> = want
        .iter()
        .map(|(a, b, c)| (a.to_string(), b.to_string(), c.to_string()))
        .collect();
    assert_eq!(entries, want);
    assert!(
        index[0]["reason"].as_str().unwrap().contains("missing.onnx"),
        "{index}"
    );
    let ready = post(&format!("{}/v2/repository/index", s.base), r#"{"ready": true}"#)
        .expect(200, "")
        .json();
    assert_eq!(ready.as_array().unwrap().len(), 4);

    // Per-model metrics and statistics: version 3 ran the default infer,
    // its own and the /v1/act.
    let text = get(&format!("{}/metrics", s.base)).expect(200, "").body;
    assert!(
        text.contains("legible_batch_size_count{model=\"targets\",version=\"3\"} 3"),
        "{text}"
    );
    let stats = get(&format!("{}/v2/models/stats", s.base)).expect(200, "").json();
    assert_eq!(stats["model_stats"].as_array().unwrap().len(), 4);
}
