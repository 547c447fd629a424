//! A set of SB3 ONNX exports from the legacy (TorchScript) exporter, whose
//! graph has Cast (f32 to f32) and Flatten (axis 1 of `[N, 8]`) before the
//! first Gemm, stacks like the dynamo exporter's plain Gemm chain: those
//! ops give the rows back unchanged (`Kernel::keeps_rows`), so the plan
//! still exposes its dense layers. Each policy's Q-values in the stacked
//! set are the model's own, run alone (1e-5).

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use legible_policy::network::OnnxNetwork;
use legible_policy::{PolicySet, QNetwork, SetForm};

fn root() -> PathBuf {
    legible_testing::workspace_root()
}

fn npy(path: &std::path::Path) -> Tensor {
    legible_core::arrays::read(path).unwrap().remove(0).1
}

#[test]
fn legacy_exports_with_cast_and_flatten_expose_their_dense_layers() {
    let legacy = root().join("tests/fixtures/onnx/sb3_dqn/legacy.onnx");
    let net = OnnxNetwork::load(&legacy, &Device::Cpu).unwrap();
    let labels = net.model().plan.step_labels().join(" ");
    assert!(
        labels.contains("Flatten"),
        "the fixture lost its prefix: {labels}"
    );
    let layers = net
        .dense_layers()
        .expect("the Cast/Flatten prefix hides the dense layers");
    assert_eq!(layers.len(), 3);
    // The first layer reads the 8 inputs.
    assert!(layers[0].weight.dims().contains(&8));
}

#[test]
fn a_set_of_legacy_exports_stacks_and_gives_each_models_q_values() {
    let dir = root().join("tests/fixtures/onnx/sb3_dqn");
    let set = PolicySet::load(&root().join("tests/fixtures/sets/sb3_legacy.toml"), &Device::Cpu).unwrap();
    assert!(
        matches!(set.form(), SetForm::Stacked { .. }),
        "{}",
        set.form().describe()
    );
    let x = npy(&dir.join("input_b5.npy"));
    let q = set.q_values(&x).unwrap();
    assert_eq!(q.dims(), [5, 3, 4]);
    for (c, file) in ["legacy.onnx", "dynamo.onnx", "legacy.onnx"].iter().enumerate() {
        let alone = OnnxNetwork::load(&dir.join(file), &Device::Cpu)
            .unwrap()
            .forward(&x)
            .unwrap();
        let got = q.narrow(1, c, 1).unwrap().squeeze(1).unwrap();
        let d = legible_testing::max_abs_diff(&got, &alone);
        assert!(d <= 1e-5, "policy {c} ({file}): {d} off");
        assert!(legible_testing::max_abs_diff(&got, &npy(&dir.join("expected_b5.npy"))) <= 1e-4);
    }
    // Batch 1 goes through the same stacked pass.
    let x1 = npy(&dir.join("input_b1.npy"));
    let q1 = set.q_values(&x1).unwrap();
    let want = npy(&dir.join("expected_b1.npy"));
    for c in 0..3 {
        let got = q1.narrow(1, c, 1).unwrap().squeeze(1).unwrap();
        assert!(legible_testing::max_abs_diff(&got, &want) <= 1e-4);
    }
}
