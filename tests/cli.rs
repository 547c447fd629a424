//! The `legible` binary as a user runs it: inspect, qvalues and bench on
//! real exports, and the errors bad input must give (exit status 2 and a
//! message naming the problem, never a panic).

use std::path::{Path, PathBuf};
use std::process::Output;

use legible_testing::{fixtures, max_abs_diff, npy};

fn legible(args: &[&str]) -> Output {
    legible_testing::legible_command!()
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

/// `--fma-peak` alone: one JSON object with a positive figure for every
/// level the CPU has (portable always) and the level in use among them;
/// with a model, that object first and then the model's batches.
#[test]
fn bench_fma_peak_measures_every_level() {
    let o = legible(&["bench", "--fma-peak", "--json", "--min-time-ms", "1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines: Vec<serde_json::Value> = stdout(&o)
        .lines()
        .map(|l| serde_json::from_str(l).expect("each line is JSON"))
        .collect();
    assert_eq!(lines.len(), 1, "{lines:?}");
    let peaks = lines[0]["fma_peak_gflops"].as_object().expect("a map of levels");
    assert!(peaks.contains_key("portable"), "{peaks:?}");
    assert!(
        peaks.values().all(|g| g.as_f64().is_some_and(|g| g > 0.0)),
        "{peaks:?}"
    );
    let level = lines[0]["simd"].as_str().unwrap();
    assert!(peaks.contains_key(level), "{level} not among {peaks:?}");

    let o = legible(&[
        "bench",
        s(&fixture("cartpole_mlp", "legacy.onnx")),
        "--fma-peak",
        "--batch",
        "1",
        "--json",
        "--warmup-ms",
        "1",
        "--iters",
        "5",
        "--min-time-ms",
        "1",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines: Vec<serde_json::Value> = stdout(&o)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2, "{lines:?}");
    assert!(lines[0]["fma_peak_gflops"].is_object() && lines[1]["batch"] == 1);
}

/// `--profile`: after each batch's timing line, one line per plan step
/// (in plan order, as `inspect --plan` lists them) whose shares sum to 1.
#[test]
fn bench_profile_reports_every_plan_step() {
    let model = fixture("nature_cnn", "legacy.onnx");
    let o = legible(&[
        "bench",
        s(&model),
        "--batch",
        "2",
        "--json",
        "--profile",
        "--warmup-ms",
        "0",
        "--iters",
        "3",
        "--min-time-ms",
        "0",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines: Vec<serde_json::Value> = stdout(&o)
        .lines()
        .map(|l| serde_json::from_str(l).expect("each line is JSON"))
        .collect();
    let plan = legible::onnx::OnnxModel::load(&model, &candle_core::Device::Cpu)
        .unwrap()
        .plan
        .step_labels();
    assert_eq!(lines.len(), 1 + plan.len(), "{lines:?}");
    assert!(lines[0]["median_us"].as_f64().unwrap() > 0.0);
    let steps = &lines[1..];
    for (k, (line, label)) in steps.iter().zip(&plan).enumerate() {
        assert_eq!(line["step"], k);
        assert_eq!(line["op"].as_str().unwrap(), label);
        assert_eq!(line["batch"], 2);
        assert!(line["mean_us"].as_f64().unwrap() >= 0.0);
    }
    let share: f64 = steps.iter().map(|l| l["share"].as_f64().unwrap()).sum();
    assert!((share - 1.0).abs() < 0.01, "shares sum to {share}");
    // Not for policy sets: their forms have no single plan.
    let o = legible(&[
        "bench",
        "--policies",
        "models/cartpole-targets/set.toml",
        "--profile",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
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

fn set_file(name: &str) -> PathBuf {
    fixtures().join("sets").join(name)
}

#[test]
fn act_json_gives_one_object_per_state_with_posteriors() {
    let o = legible(&[
        "act",
        "--policies",
        s(&set_file("tunnel_views.toml")),
        "--policy",
        "green",
        "--input",
        s(&set_file("tunnel_states.npy")),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines: Vec<serde_json::Value> = stdout(&o)
        .lines()
        .map(|l| serde_json::from_str(l).expect("one JSON object per line"))
        .collect();
    assert_eq!(lines.len(), 5);
    for v in &lines {
        for key in ["posterior_greedy", "posterior_legible"] {
            let p: Vec<f64> = serde_json::from_value(v[key].clone()).unwrap();
            assert_eq!(p.len(), 4);
            assert!((p.iter().sum::<f64>() - 1.0).abs() < 1e-5, "{v}");
        }
        assert!(v["greedy_action"].as_u64().unwrap() < 3);
        // The legible action never makes the pursued policy less likely.
        let g = v["posterior_greedy"][1].as_f64().unwrap();
        let l = v["posterior_legible"][1].as_f64().unwrap();
        assert!(l >= g - 1e-6, "{v}");
    }
    // alpha = 0 switches the regulariser off: legible = greedy.
    let o = legible(&[
        "act",
        "--policies",
        s(&set_file("tunnel_views.toml")),
        "--policy",
        "green",
        "--alpha",
        "0",
        "--input",
        s(&set_file("tunnel_states.npy")),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    for l in stdout(&o).lines() {
        let v: serde_json::Value = serde_json::from_str(l).unwrap();
        assert_eq!(v["greedy_action"], v["legible_action"]);
    }
}

#[test]
fn act_writes_npz_and_explains() {
    let out = tmp("act.npz");
    let o = legible(&[
        "act",
        "--policies",
        s(&set_file("tabular.toml")),
        "--policy",
        "t1",
        "--input",
        s(&tmp_states()),
        "--output",
        s(&out),
        "--explain",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("posterior"), "{}", stdout(&o));
    let arrays = legible::arrays::read(&out).unwrap();
    let names: Vec<&str> = arrays.iter().map(|(n, _)| n.as_str()).collect();
    for want in [
        "legible_action",
        "greedy_action",
        "q_values",
        "posterior_greedy",
        "posterior_legible",
    ] {
        assert!(names.contains(&want), "{names:?}");
    }
}

fn tmp_states() -> PathBuf {
    let p = tmp("tabular_states.npy");
    let t = candle_core::Tensor::new(&[0i64, 4, 8], &candle_core::Device::Cpu).unwrap();
    legible::arrays::write(&p, &[(String::new(), t)]).unwrap();
    p
}

#[test]
fn act_errors_are_status_2_and_named() {
    let o = legible(&[
        "act",
        "--policies",
        s(&set_file("tunnel_views.toml")),
        "--policy",
        "purple",
        "--input",
        s(&set_file("tunnel_states.npy")),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("purple") && stderr(&o).contains("red, green"),
        "{}",
        stderr(&o)
    );
    let o = legible(&[
        "act",
        "--policies",
        s(&set_file("tunnel_views.toml")),
        "--policy",
        "red",
        "--input",
        s(&fixture("cartpole_mlp", "input_b5.npy")),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("states"), "{}", stderr(&o));
    let o = legible(&[
        "act",
        "--policies",
        s(&set_file("missing.toml")),
        "--policy",
        "red",
        "--input",
        s(&set_file("tunnel_states.npy")),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
}

#[test]
fn bench_policies_json_reports_batched_and_sequential() {
    let o = legible(&[
        "bench",
        "--policies",
        s(&set_file("multihead.toml")),
        "--batch",
        "1,8",
        "--json",
        "--warmup-ms",
        "10",
        "--iters",
        "5",
        "--min-time-ms",
        "10",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines: Vec<serde_json::Value> = stdout(&o)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    for (v, b) in lines.iter().zip([1, 8]) {
        assert_eq!(v["batch"], b);
        assert_eq!(v["n_policies"], 4);
        for key in [
            "median_us",
            "sequential_median_us",
            "head_median_us",
            "act_median_us",
        ] {
            assert!(v[key].as_f64().unwrap() > 0.0, "{v}");
        }
    }
}

/// Output into a pipe whose reader has gone (`legible inspect M | head`)
/// ends the process quietly, as SIGPIPE ends other Unix tools, instead of
/// a panic in `println!`.
#[cfg(unix)]
#[test]
fn a_closed_output_pipe_is_not_a_panic() {
    use std::os::unix::process::ExitStatusExt;
    use std::process::Stdio;
    let mut child = legible_testing::legible_command!()
        .args(["inspect", "--plan", s(&fixture("nature_cnn", "legacy.onnx"))])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Close the read end before the model is even loaded.
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = stderr(&out);
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        out.status.success() || out.status.signal() == Some(13),
        "{:?}: {err}",
        out.status
    );
}
