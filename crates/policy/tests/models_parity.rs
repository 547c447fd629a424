//! The safetensors architectures (`legible_nets::models`) and the ONNX path
//! in one policy set: a fixture network's `state_dict.safetensors` (written
//! by `scripts/make_safetensors_fixtures.py` from the same weights as its
//! ONNX exports) and its `legacy.onnx` give the same Q-values. Each against
//! PyTorch: crates/nets/tests/models_parity.rs.
//!
//! Tolerance: 1e-4 absolute, as there.

use std::path::Path;

use candle_core::{Device, Tensor};
use legible_testing::{fixtures, max_abs_diff};

const TOL: f64 = 1e-4;

fn read1(path: &Path) -> Tensor {
    let mut arrays = legible_core::arrays::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(arrays.len(), 1, "{}", path.display());
    arrays.remove(0).1
}

#[test]
fn policy_set_of_safetensors_and_onnx_agrees() {
    let dir = fixtures().join("onnx");
    let text = r#"
        [[policy]]
        name = "safetensors"
        model = "tunnel_embed/state_dict.safetensors"
        arch = { kind = "tunnel" }

        [[policy]]
        name = "onnx"
        model = "tunnel_embed/legacy.onnx"
    "#;
    let path = dir.join("models_parity.toml");
    let cfg = legible_policy::PolicySetConfig::parse(text, &path).unwrap();
    let set = legible_policy::PolicySet::from_config(cfg, &path, &Device::Cpu).unwrap();
    assert!(
        matches!(set.form(), legible_policy::SetForm::Separate(_)),
        "{}",
        set.form().describe()
    );
    let q = set
        .q_values(&read1(&dir.join("tunnel_embed/input_b5.npy")))
        .unwrap();
    assert_eq!(q.dims(), [5, 2, 3]);
    let a = q.narrow(1, 0, 1).unwrap().squeeze(1).unwrap();
    let b = q.narrow(1, 1, 1).unwrap().squeeze(1).unwrap();
    assert!(max_abs_diff(&a, &b) <= TOL);
}
