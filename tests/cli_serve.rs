//! The `legible serve` binary: configuration from the environment, exit
//! status 0 after SIGTERM, 2 for a bad configuration or a repository that
//! cannot be read. The server in-process (every route, protocol, batching,
//! episodes): crates/serve/tests/server/.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::json;

use legible_testing::fixture_set as set_path;
use legible_testing::http::{get, post};

fn legible() -> Command {
    Command::new(env!("CARGO_BIN_EXE_legible"))
}

#[test]
fn serves_from_environment_variables_and_exits_0_on_sigterm() {
    let mut child = legible()
        .arg("serve")
        .env("LEGIBLE_POLICIES", set_path("grid"))
        .env("LEGIBLE_ADDR", "127.0.0.1:0")
        .env("LEGIBLE_MAX_BATCH", "4")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let banner = lines.next().expect("a start-up line").unwrap();
    assert!(banner.contains("max_batch 4"), "{banner}");
    let base = banner
        .split("listening on ")
        .nth(1)
        .expect("the address")
        .trim()
        .to_string();
    let r = post(
        &format!("{base}/v1/act"),
        &json!({"state": 0, "policy": "left"}).to_string(),
    );
    assert_eq!(r.status, 200, "{}", r.body);
    let m = get(&format!("{base}/v2/models/grid")).json();
    assert_eq!(m["parameters"]["max_batch"], 4);
    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let t = Instant::now();
    let code = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "still running after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(code.code(), Some(0));
    let rest: Vec<String> = lines.map_while(Result::ok).collect();
    assert!(rest.iter().any(|l| l.contains("stopped")), "{rest:?}");
}

#[test]
fn a_bad_configuration_exits_2_naming_it() {
    let out = legible()
        .args(["serve", "--addr", "127.0.0.1:0", "--max-batch", "0", "--policies"])
        .arg(set_path("grid"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--max-batch"));
    let out = legible()
        .args(["serve", "--addr", "127.0.0.1:0", "--policies", "no/such/set.toml"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no/such/set.toml"));
}

#[test]
fn a_repository_that_cannot_be_read_is_a_startup_error() {
    let bin = env!("CARGO_BIN_EXE_legible");
    let out = std::process::Command::new(bin)
        .args([
            "serve",
            "--addr",
            "127.0.0.1:0",
            "--model-repository",
            "/no/such/repository",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("--model-repository") && err.contains("cannot read /no/such/repository"),
        "{err}"
    );
    let empty = std::env::temp_dir().join(format!("legible-repo-empty-{}", std::process::id()));
    std::fs::create_dir_all(&empty).unwrap();
    let out = std::process::Command::new(bin)
        .args(["serve", "--addr", "127.0.0.1:0", "--model-repository"])
        .arg(&empty)
        .output()
        .unwrap();
    let _ = std::fs::remove_dir_all(&empty);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("holds no model folder"),
        "{err}"
    );
}
