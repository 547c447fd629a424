//! The `legible` binary as a user runs it: inspect, qvalues and bench on
//! real exports, and the errors bad input must give (exit status 2 and a
//! message naming the problem, never a panic).

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::*;

fn legible(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_legible"))
        .args(args)
        .output()
        .expect("runs the binary")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn fixture(net: &str, file: &str) -> PathBuf {
    fixtures().join("onnx").join(net).join(file)
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("legible-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn inspect_reports_inputs_outputs_opset_and_ops() {
    let o = legible(&["inspect", s(&fixture("nature_cnn", "dynamo.onnx"))]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.contains("ai.onnx 20"), "{out}");
    assert!(out.contains("obs"), "{out}");
    assert!(out.contains("[N, 4, 84, 84]"), "{out}");
    assert!(out.contains("[N, 6]"), "{out}");
    assert!(out.contains("Conv"), "{out}");
    // PyTorch counts 1687206 parameters; the export adds the /255 constant.
    assert!(out.contains("parameters: 1687207"), "{out}");
}

#[test]
fn qvalues_writes_what_pytorch_computed() {
    let out = tmp("q_dueling.npy");
    let o = legible(&[
        "qvalues",
        s(&fixture("dueling", "dynamo.onnx")),
        "--input",
        s(&fixture("dueling", "input_b5.npy")),
        "--output",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let got = npy(&out);
    let want = npy(&fixture("dueling", "expected_b5.npy"));
    assert!(max_abs_diff(&got, &want) <= 1e-5);
}

#[test]
fn bench_json_prints_one_object_per_batch() {
    let o = legible(&[
        "bench",
        s(&fixture("cartpole_mlp", "legacy.onnx")),
        "--batch",
        "1,8",
        "--json",
        "--warmup-ms",
        "10",
        "--iters",
        "20",
        "--min-time-ms",
        "10",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines: Vec<serde_json::Value> = stdout(&o)
        .lines()
        .map(|l| serde_json::from_str(l).expect("each line is JSON"))
        .collect();
    assert_eq!(lines.len(), 2);
    for (line, b) in lines.iter().zip([1, 8]) {
        assert_eq!(line["batch"], b);
        assert!(line["median_us"].as_f64().unwrap() > 0.0);
        assert!(line["p99_us"].as_f64().unwrap() >= line["median_us"].as_f64().unwrap());
        assert!(line["rows_per_s"].as_f64().unwrap() > 0.0);
        assert!(line["model"].as_str().unwrap().ends_with("legacy.onnx"));
    }
}

#[test]
fn truncated_model_is_a_clear_error_with_status_2() {
    let bytes = std::fs::read(fixture("cartpole_mlp", "legacy.onnx")).unwrap();
    let cut = tmp("truncated.onnx");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let o = legible(&["inspect", s(&cut)]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains("truncated.onnx"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn missing_external_data_names_the_file() {
    let dir = tmp("extdata");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(fixture("sb3_dqn", "dynamo.onnx"), dir.join("dynamo.onnx")).unwrap();
    let o = legible(&["inspect", s(&dir.join("dynamo.onnx"))]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("dynamo.onnx.data"), "{}", stderr(&o));
}

#[test]
fn wrong_input_shape_is_a_clear_error_with_status_2() {
    let bad = tmp("bad_obs.npy");
    candle_core::Tensor::zeros((3, 5), candle_core::DType::F32, &candle_core::Device::Cpu)
        .unwrap()
        .write_npy(&bad)
        .unwrap();
    let o = legible(&[
        "qvalues",
        s(&fixture("cartpole_mlp", "dynamo.onnx")),
        "--input",
        s(&bad),
        "--output",
        s(&tmp("never.npy")),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(
        err.contains("obs") && err.contains("[N, 4]") && err.contains("[3, 5]"),
        "{err}"
    );
}

#[test]
fn non_integer_states_for_an_int64_model_are_refused() {
    let bad = tmp("half.npy");
    candle_core::Tensor::full(0.5f32, (2, 3, 12, 20), &candle_core::Device::Cpu)
        .unwrap()
        .write_npy(&bad)
        .unwrap();
    let o = legible(&[
        "qvalues",
        s(&fixture("tunnel_embed", "legacy.onnx")),
        "--input",
        s(&bad),
        "--output",
        s(&tmp("never2.npy")),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("int64"), "{}", stderr(&o));
}

#[test]
fn missing_model_file_is_status_2() {
    let o = legible(&["inspect", "/nonexistent/model.onnx"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("/nonexistent/model.onnx"));
}
