//! The safetensors architectures (`legible_nets::models`) against PyTorch and
//! against the ONNX path: every fixture network with a
//! `state_dict.safetensors` (written by `scripts/make_safetensors_fixtures.py`
//! from the same weights as its ONNX exports) is loaded from its spec, run
//! on `input_b5.npy`, and compared with `expected_b5.npy` (PyTorch) and
//! with the ONNX plan of `legacy.onnx`. Then the key layouts the fixtures
//! do not hold (SB3's Nature CNN, f16/bf16 weights) from rewritten copies,
//! and the errors. A policy set of both: crates/policy/tests/models_parity.rs.
//!
//! Tolerance: 1e-4 absolute. The networks are untrained (|q| ~ 0.03 to
//! 0.1); candle's kernels sum in another order than PyTorch's and the
//! Nature CNN folds the 1/255 scale into its first conv, which costs a few
//! 1e-7 here, so 1e-4 leaves room across CPUs while still catching a wrong
//! layer, key or layout (those are off by 1e-2 or more).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use legible_nets::models::{ArchSpec, SafetensorsNetwork};
use legible_nets::network::{OnnxNetwork, QNetwork};
use legible_testing::{fixtures, max_abs_diff};
use serde::Deserialize;

const TOL: f64 = 1e-4;

/// The spec of each fixture net, as a policy set file writes it.
const SPECS: &[(&str, &str)] = &[
    (
        "cartpole_mlp",
        r#"{ kind = "mlp", input = 4, hidden = [120, 84], actions = 2 }"#,
    ),
    (
        "sb3_dqn",
        r#"{ kind = "mlp", input = 8, hidden = [64, 64], actions = 4, prefix = "q_net.q_net" }"#,
    ),
    ("nature_cnn", r#"{ kind = "nature_cnn", actions = 6 }"#),
    ("dueling", r#"{ kind = "dueling", input = 6, actions = 3 }"#),
    ("tunnel_embed", r#"{ kind = "tunnel" }"#),
    // Trunk + one Linear to H*A outputs: an MLP with explicit layer keys.
    (
        "multihead",
        r#"{ kind = "mlp", input = 4, hidden = [64], actions = 8, layers = ["trunk.0", "heads"] }"#,
    ),
];

fn spec(arch: &str) -> ArchSpec {
    #[derive(Deserialize)]
    struct Entry {
        arch: ArchSpec,
    }
    let entry: Entry = toml::from_str(&format!("arch = {arch}")).unwrap_or_else(|e| panic!("{arch}: {e}"));
    entry.arch
}

fn net_dir(net: &str) -> PathBuf {
    fixtures().join("onnx").join(net)
}

fn read1(path: &Path) -> Tensor {
    let mut arrays = legible_core::arrays::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(arrays.len(), 1, "{}", path.display());
    arrays.remove(0).1
}

fn load(file: &Path, arch: &str) -> legible_nets::Result<SafetensorsNetwork> {
    SafetensorsNetwork::load(file, &spec(arch), &Device::Cpu)
}

/// Output of `net` on `x`, flattened to `[B, -1]` for comparison.
fn run(net: &dyn QNetwork, x: &Tensor) -> Tensor {
    let q = net
        .forward(x)
        .unwrap_or_else(|e| panic!("{}: {e}", net.source().display()));
    q.flatten_from(1).unwrap()
}

fn flat(t: &Tensor) -> Tensor {
    t.flatten_from(1).unwrap()
}

#[test]
fn every_fixture_matches_pytorch_and_onnx() {
    // Every kernel build this CPU runs (avx512, avx2, portable on an
    // AVX-512 machine).
    legible_core::engine::simd::for_each_level(|level| {
        eprintln!("SIMD level {level}");
        fixtures_match_pytorch_and_onnx()
    });
}

fn fixtures_match_pytorch_and_onnx() {
    let mut covered = Vec::new();
    for entry in std::fs::read_dir(fixtures().join("onnx")).unwrap() {
        let dir = entry.unwrap().path();
        let file = dir.join("state_dict.safetensors");
        if !file.is_file() {
            continue;
        }
        let net = dir.file_name().unwrap().to_str().unwrap().to_string();
        let arch = SPECS
            .iter()
            .find(|(n, _)| *n == net)
            .unwrap_or_else(|| panic!("{net} has a state_dict.safetensors but no spec in SPECS"))
            .1;
        let st = load(&file, arch).unwrap_or_else(|e| panic!("{net}: {e}"));
        let onnx = OnnxNetwork::load(&dir.join("legacy.onnx"), &Device::Cpu).unwrap();
        assert_eq!(st.input(), onnx.input(), "{net}: input spec");
        let x = read1(&dir.join("input_b5.npy"));
        let want = flat(&read1(&dir.join("expected_b5.npy")));
        let got = run(&st, &x);
        let d_torch = max_abs_diff(&got, &want);
        let d_onnx = max_abs_diff(&got, &run(&onnx, &x));
        let d_ref = max_abs_diff(&run(&onnx, &x), &want);
        eprintln!("{net}: |safetensors - torch| {d_torch:.1e}, |safetensors - onnx| {d_onnx:.1e}, |onnx - torch| {d_ref:.1e}");
        assert!(
            d_torch <= TOL,
            "{net}: safetensors vs PyTorch max |diff| {d_torch:e}"
        );
        assert!(d_onnx <= TOL, "{net}: safetensors vs ONNX max |diff| {d_onnx:e}");
        covered.push(net);
    }
    covered.sort();
    let mut all: Vec<String> = SPECS.iter().map(|(n, _)| n.to_string()).collect();
    all.sort();
    assert_eq!(covered, all, "every spec has its fixture file");
}

#[test]
fn batch_one_matches_pytorch() {
    legible_core::engine::simd::for_each_level(batch_one_at)
}

fn batch_one_at(level: legible_core::engine::simd::SimdLevel) {
    for (net, arch) in SPECS {
        let dir = net_dir(net);
        let st = load(&dir.join("state_dict.safetensors"), arch).unwrap();
        let got = run(&st, &read1(&dir.join("input_b1.npy")));
        let d = max_abs_diff(&got, &flat(&read1(&dir.join("expected_b1.npy"))));
        assert!(d <= TOL, "{net} batch 1 at {level}: max |diff| {d:e}");
    }
}

#[test]
fn sb3_target_network_reads_with_its_prefix() {
    let dir = net_dir("sb3_dqn");
    let arch =
        r#"{ kind = "mlp", input = 8, hidden = [64, 64], actions = 4, prefix = "q_net_target.q_net" }"#;
    let st = load(&dir.join("state_dict.safetensors"), arch).unwrap();
    let d = max_abs_diff(
        &run(&st, &read1(&dir.join("input_b5.npy"))),
        &read1(&dir.join("expected_b5.npy")),
    );
    assert!(d <= TOL, "{d:e}");
}

/// The file's tensors with keys renamed by `rename` and cast to `dtype`,
/// written under the test's temp dir.
fn rewrite(net: &str, tag: &str, dtype: DType, rename: impl Fn(&str) -> String) -> PathBuf {
    let tensors =
        candle_core::safetensors::load(net_dir(net).join("state_dict.safetensors"), &Device::Cpu).unwrap();
    let out: HashMap<String, Tensor> = tensors
        .into_iter()
        .map(|(k, t)| (rename(&k), t.to_dtype(dtype).unwrap()))
        .collect();
    let path =
        PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("models_parity-{net}-{tag}.safetensors"));
    candle_core::safetensors::save(&out, &path).unwrap();
    path
}

#[test]
fn nature_cnn_sb3_layout() {
    // The same table scripts/make_safetensors_fixtures.py checks against
    // SB3's own CnnPolicy.
    let to_sb3 = |key: &str| {
        let (layer, param) = key.rsplit_once('.').unwrap();
        let layer = match layer {
            "network.0" => "features_extractor.cnn.0",
            "network.2" => "features_extractor.cnn.2",
            "network.4" => "features_extractor.cnn.4",
            "network.7" => "features_extractor.linear.0",
            "network.9" => "q_net.0",
            other => panic!("unexpected key {other}"),
        };
        format!("q_net.{layer}.{param}")
    };
    let file = rewrite("nature_cnn", "sb3", DType::F32, to_sb3);
    let dir = net_dir("nature_cnn");
    let x = read1(&dir.join("input_b5.npy"));
    let want = read1(&dir.join("expected_b5.npy"));
    let st = load(&file, r#"{ kind = "nature_cnn", actions = 6, layout = "sb3" }"#).unwrap();
    let d = max_abs_diff(&run(&st, &x), &want);
    assert!(d <= TOL, "sb3 layout: {d:e}");
    // The default (cleanrl) layout does not find SB3's keys, and says which.
    let e = load(&file, r#"{ kind = "nature_cnn", actions = 6 }"#)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("`network.0.weight`") && e.contains("q_net.features_extractor.cnn.0.bias"),
        "{e}"
    );
    std::fs::remove_file(file).unwrap();
}

#[test]
fn half_precision_weights_are_converted_to_f32() {
    let dir = net_dir("dueling");
    let x = read1(&dir.join("input_b5.npy"));
    let arch = r#"{ kind = "dueling", input = 6, actions = 3 }"#;
    for (tag, dtype) in [("f16", DType::F16), ("bf16", DType::BF16)] {
        let half = rewrite("dueling", tag, dtype, str::to_string);
        // The same rounded values stored as f32: the reference.
        let rounded_f32 = {
            let t = candle_core::safetensors::load(&half, &Device::Cpu).unwrap();
            let t: HashMap<_, _> = t
                .into_iter()
                .map(|(k, v)| (k, v.to_dtype(DType::F32).unwrap()))
                .collect();
            let p = half.with_extension("f32.safetensors");
            candle_core::safetensors::save(&t, &p).unwrap();
            p
        };
        let a = run(&load(&half, arch).unwrap(), &x);
        let b = run(&load(&rounded_f32, arch).unwrap(), &x);
        assert_eq!(a.dtype(), DType::F32);
        assert_eq!(max_abs_diff(&a, &b), 0.0, "{tag}: conversion is exact");
        // Rounding the weights moves the untrained net's outputs a little.
        let d = max_abs_diff(&a, &read1(&dir.join("expected_b5.npy")));
        assert!(d <= 2e-2, "{tag}: {d:e} from the f32 weights' outputs");
        std::fs::remove_file(half).unwrap();
        std::fs::remove_file(rounded_f32).unwrap();
    }
}

fn load_err(file: &Path, arch: &str) -> String {
    match load(file, arch) {
        Ok(_) => panic!("{arch} on {} loaded", file.display()),
        Err(e) => {
            let e = e.to_string();
            eprintln!("{e}");
            e
        }
    }
}

#[test]
fn missing_key_is_named() {
    let file = net_dir("cartpole_mlp").join("state_dict.safetensors");
    let e = load_err(
        &file,
        r#"{ kind = "mlp", input = 4, hidden = [120, 84], actions = 2, prefix = "q_net.q_net" }"#,
    );
    assert!(
        e.contains("`q_net.q_net.0.weight`") && e.contains("not in the file"),
        "{e}"
    );
    assert!(e.contains("network.0.weight"), "lists what the file has: {e}");
    assert!(
        e.contains("cartpole_mlp/state_dict.safetensors"),
        "names the file: {e}"
    );

    let file = net_dir("dueling").join("state_dict.safetensors");
    let e = load_err(
        &file,
        r#"{ kind = "dueling", input = 6, actions = 3, value_prefix = "v" }"#,
    );
    assert!(e.contains("`v.0.weight`"), "{e}");

    let file = net_dir("tunnel_embed").join("state_dict.safetensors");
    let e = load_err(&file, r#"{ kind = "tunnel", matrices = 4 }"#);
    assert!(e.contains("`type_emb.3.weight`"), "{e}");
}

#[test]
fn wrong_size_names_key_and_both_shapes() {
    let file = net_dir("cartpole_mlp").join("state_dict.safetensors");
    let e = load_err(
        &file,
        r#"{ kind = "mlp", input = 4, hidden = [100, 84], actions = 2 }"#,
    );
    assert!(
        e.contains("`network.0.weight`") && e.contains("[120, 4]") && e.contains("[100, 4]"),
        "{e}"
    );

    let file = net_dir("nature_cnn").join("state_dict.safetensors");
    let e = load_err(&file, r#"{ kind = "nature_cnn", actions = 4 }"#);
    assert!(
        e.contains("`network.9.weight`") && e.contains("[6, 512]") && e.contains("[4, 512]"),
        "{e}"
    );
    // A different frame size changes the flattened width the first Linear needs.
    let e = load_err(
        &file,
        r#"{ kind = "nature_cnn", actions = 6, height = 96, width = 96 }"#,
    );
    assert!(
        e.contains("`network.7.weight`") && e.contains("[512, 3136]") && e.contains("[512, 4096]"),
        "{e}"
    );
    let e = load_err(
        &file,
        r#"{ kind = "nature_cnn", actions = 6, height = 20, width = 20 }"#,
    );
    assert!(e.contains("too small"), "{e}");

    let file = net_dir("dueling").join("state_dict.safetensors");
    let e = load_err(
        &file,
        r#"{ kind = "dueling", input = 6, hidden = [32], actions = 3 }"#,
    );
    assert!(
        e.contains("`trunk.0.weight`") && e.contains("[64, 6]") && e.contains("[32, 6]"),
        "{e}"
    );

    let file = net_dir("tunnel_embed").join("state_dict.safetensors");
    let e = load_err(&file, r#"{ kind = "tunnel", embedding = 8 }"#);
    assert!(
        e.contains("`row_emb.weight`") && e.contains("[12, 16]") && e.contains("[12, 8]"),
        "{e}"
    );
    let e = load_err(&file, r#"{ kind = "tunnel", hidden = [64, 16] }"#);
    assert!(
        e.contains("`psi.2.weight`") && e.contains("[32, 64]") && e.contains("[16, 64]"),
        "{e}"
    );
}

#[test]
fn files_that_are_not_safetensors_are_errors() {
    let arch = r#"{ kind = "mlp", input = 4, hidden = [120, 84], actions = 2 }"#;
    let onnx = net_dir("cartpole_mlp").join("legacy.onnx");
    let e = load_err(&onnx, arch);
    assert!(e.contains("not a readable safetensors file"), "{e}");

    let tmp = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    let good = std::fs::read(net_dir("cartpole_mlp").join("state_dict.safetensors")).unwrap();
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("empty", vec![]),
        ("short", vec![1, 2, 3]),
        ("huge_header", u64::MAX.to_le_bytes().to_vec()),
        ("truncated", good[..good.len() / 2].to_vec()),
        ("header_only", good[..200].to_vec()),
        ("text", b"not a safetensors file at all".to_vec()),
    ];
    for (tag, bytes) in cases {
        let p = tmp.join(format!("models_parity-bad-{tag}.safetensors"));
        std::fs::write(&p, bytes).unwrap();
        let e = load_err(&p, arch);
        assert!(e.contains("not a readable safetensors file"), "{tag}: {e}");
        std::fs::remove_file(p).unwrap();
    }
    let e = load_err(&tmp.join("models_parity-no-such-file.safetensors"), arch);
    assert!(e.contains("no-such-file"), "{e}");
}

#[test]
fn tunnel_rejects_bad_states() {
    let dir = net_dir("tunnel_embed");
    let st = load(&dir.join("state_dict.safetensors"), r#"{ kind = "tunnel" }"#).unwrap();
    let x = read1(&dir.join("input_b5.npy"));
    for bad in [2i64, -1] {
        let mut v = x.flatten_all().unwrap().to_vec1::<i64>().unwrap();
        v[7] = bad;
        let xb = Tensor::from_vec(v, x.dims(), &Device::Cpu).unwrap();
        let e = st.forward(&xb).unwrap_err().to_string();
        assert!(e.contains(&format!("cell value {bad}")), "{e}");
    }
    let e = st
        .forward(&x.to_dtype(DType::F32).unwrap())
        .unwrap_err()
        .to_string();
    assert!(e.contains("I64"), "{e}");
}

/// A batch above the convolutional architectures' chunk size (16 rows) is
/// run in chunks and gives the same Q-values as the rows run alone.
#[test]
fn large_batches_of_a_conv_net_are_chunked_transparently() {
    let dir = net_dir("tunnel_embed");
    let net = load(&dir.join("state_dict.safetensors"), r#"{ kind = "tunnel" }"#).unwrap();
    let x = read1(&dir.join("input_b5.npy"));
    let want = read1(&dir.join("expected_b5.npy"));
    let big = x.repeat((8, 1, 1, 1)).unwrap(); // 40 rows: chunks of 14, 14, 12
    let got = run(&net, &big);
    assert_eq!(got.dims()[0], 40);
    for r in 0..8 {
        let d = max_abs_diff(&got.narrow(0, 5 * r, 5).unwrap(), &want);
        assert!(d <= 1e-4, "rows {}..{}: {d:e}", 5 * r, 5 * r + 5);
    }
}
