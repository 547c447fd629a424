//! Hostile inputs (issue 21) through the CLI: `act` and `qvalues` refuse
//! non-finite and inexact states unless allowed, a file over the memory
//! limit says its size once, `bench` refuses a declared batch of 2^31. The
//! loaders' side: crates/policy/tests/hostile_files.rs and
//! crates/onnx/tests/hostile_onnx.rs.

use std::path::{Path, PathBuf};

use candle_onnx::onnx::GraphProto;
use legible_testing::{node, opset17, value_info};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("legible-hostile-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `legible act` on the CartPole set with `states` (`[2, 4]`, as `.npy`
/// bytes) and `flags`: (exit code, stderr).
fn act(name: &str, states: &[u8], flags: &[&str]) -> (Option<i32>, String) {
    let dir = scratch(name);
    let p = dir.join("s.npy");
    std::fs::write(&p, states).unwrap();
    let set = legible_testing::fixtures().join("sets/cartpole.toml");
    let out = legible_testing::legible_command!()
        .args([
            "act",
            "--policies",
            set.to_str().unwrap(),
            "--policy",
            "trained",
            "--input",
        ])
        .arg(&p)
        .args(flags)
        .output()
        .unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn npy_of(descr: &str, data: &[u8]) -> Vec<u8> {
    legible_testing::npy_bytes(descr, "(2, 4)", data)
}

#[test]
fn act_refuses_non_finite_and_inexact_states_unless_allowed() {
    let mut x = [0f32; 8];
    x[6] = f32::NAN;
    let nan: Vec<u8> = x.iter().flat_map(|v| v.to_le_bytes()).collect();
    let (code, err) = act("nan", &npy_of("<f4", &nan), &[]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("element 6 is NaN") && err.contains("--allow-non-finite"),
        "{err}"
    );
    let (_, err) = act("nan-ok", &npy_of("<f4", &nan), &["--allow-non-finite"]);
    assert!(!err.contains("not a finite number"), "{err}");

    let mut big = [0i64; 8];
    big[1] = 1 << 40;
    let big: Vec<u8> = big.iter().flat_map(|v| v.to_le_bytes()).collect();
    let (code, err) = act("big", &npy_of("<i8", &big), &[]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("element 1 is 1099511627776") && err.contains("2^24"),
        "{err}"
    );
    let (code, err) = act("big-ok", &npy_of("<i8", &big), &["--allow-inexact"]);
    assert_eq!(code, Some(0), "{err}");
}

/// `legible qvalues MODEL --input s.npy --output q.npy` plus `flags`: the
/// exit code and stderr.
fn qvalues(name: &str, model: &Path, states: &[u8], flags: &[&str]) -> (Option<i32>, String) {
    let dir = scratch(name);
    let p = dir.join("s.npy");
    std::fs::write(&p, states).unwrap();
    let out = legible_testing::legible_command!()
        .arg("qvalues")
        .arg(model)
        .arg("--input")
        .arg(&p)
        .arg("--output")
        .arg(dir.join("q.npy"))
        .args(flags)
        .output()
        .unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn qvalues_refuses_inexact_integer_states_unless_allowed() {
    // The rule `act` applies: an integer past 2^24 would be rounded by the
    // conversion to an f32 input, so it is refused unless asked for.
    let mut big = [0i64; 8];
    big[1] = (1 << 24) + 1;
    let big: Vec<u8> = big.iter().flat_map(|v| v.to_le_bytes()).collect();
    let small: Vec<u8> = [3i64; 8].iter().flat_map(|v| v.to_le_bytes()).collect();
    let f = legible_testing::fixtures();
    for model in [
        f.join("onnx/cartpole_mlp/dynamo.onnx"),
        f.join("onnx/cartpole_mlp/state_dict.safetensors"),
        f.join("sets/cartpole.toml"),
    ] {
        let m = model.display();
        let (code, err) = qvalues("qv-big", &model, &npy_of("<i8", &big), &[]);
        assert_eq!(code, Some(2), "{m}: {err}");
        assert!(
            err.contains("element 1 is 16777217") && err.contains("--allow-inexact"),
            "{m}: {err}"
        );
        let (code, err) = qvalues("qv-big-ok", &model, &npy_of("<i8", &big), &["--allow-inexact"]);
        assert_eq!(code, Some(0), "{m}: {err}");
        let (code, err) = qvalues("qv-small", &model, &npy_of("<i8", &small), &[]);
        assert_eq!(code, Some(0), "{m}: {err}");
    }
}

#[test]
fn a_file_over_the_limit_says_its_size_once() {
    let model = legible_testing::fixtures().join("onnx/cartpole_mlp/legacy.onnx");
    let size = std::fs::metadata(&model).unwrap().len().to_string();
    let out = legible_testing::legible_command!()
        .args(["--max-memory", "1K", "inspect"])
        .arg(&model)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains(&format!("{size} bytes is over the memory limit of 1024 bytes")),
        "{err}"
    );
    assert_eq!(err.matches(&size).count(), 1, "{err}");
}

#[test]
fn bench_refuses_a_declared_batch_of_2_pow_31() {
    let m = opset17(GraphProto {
        node: vec![node("Relu", &["x"], "y", vec![])],
        input: vec![value_info("x", 1, &[Some(1 << 31), Some(4)])],
        output: vec![value_info("y", 1, &[Some(1 << 31), Some(4)])],
        ..Default::default()
    });
    let dir = std::env::temp_dir().join(format!("legible-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("big.onnx");
    std::fs::write(&p, prost::Message::encode_to_vec(&m)).unwrap();
    let out = legible_testing::legible_command!()
        .args([
            "bench",
            p.to_str().unwrap(),
            "--iters",
            "1",
            "--warmup-ms",
            "0",
            "--min-time-ms",
            "0",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    // Refused at load already: the Relu's declared output is too large.
    assert!(
        err.contains("[2147483648, 4]") && err.contains("memory limit"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
