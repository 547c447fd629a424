//! Op semantics pinned against onnxruntime on small hand-built models
//! (tests/fixtures/onnx/ops, made by scripts/make_fixtures.py): the cases
//! engines get wrong (2-input Gemm, Transpose without perm, negative
//! Flatten axis, Conv auto_pad, ReduceMean axes as an input at opset 18,
//! Softmax before and after opset 13, ...).
//!
//! Tolerance: 1e-5 absolute for floats, exact for integers.

use candle_core::{DType, Device};
use legible_onnx::OnnxModel;
use legible_testing::{fixtures, max_abs_diff};

#[test]
fn every_op_case_matches_onnxruntime() {
    let dir = fixtures().join("onnx/ops");
    let cases: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.join("cases.json")).unwrap()).unwrap();
    assert!(cases.len() >= 50);
    let mut failures = Vec::new();
    for case in &cases {
        let name = case["name"].as_str().unwrap();
        let result = (|| -> Result<(), String> {
            let model = OnnxModel::load(&dir.join(format!("{name}.onnx")), &Device::Cpu)
                .map_err(|e| e.to_string())?;
            let arrays =
                candle_core::Tensor::read_npz(dir.join(format!("{name}.npz"))).map_err(|e| e.to_string())?;
            let get = |n: &str| arrays.iter().find(|(k, _)| k == n).map(|(_, t)| t.clone());
            let inputs: Vec<_> = model
                .plan
                .inputs
                .iter()
                .map(|i| get(&i.name).ok_or(format!("npz lacks input {}", i.name)))
                .collect::<Result<_, _>>()?;
            let got = model.run(&inputs).map_err(|e| e.to_string())?;
            for (o, g) in model.info.outputs.iter().zip(&got) {
                let want =
                    get(&format!("expected_{}", o.name)).ok_or(format!("npz lacks expected_{}", o.name))?;
                if g.dims() != want.dims() {
                    return Err(format!(
                        "output {}: shape {:?}, expected {:?}",
                        o.name,
                        g.dims(),
                        want.dims()
                    ));
                }
                let tol = if want.dtype().is_float() { 1e-5 } else { 0.0 };
                let want = if want.dtype() == DType::F64 {
                    want.to_dtype(DType::F32).unwrap()
                } else {
                    want
                };
                let d = max_abs_diff(g, &want);
                if d > tol {
                    return Err(format!("output {}: max |diff| {d:e}", o.name));
                }
            }
            Ok(())
        })();
        if let Err(e) = result {
            failures.push(format!("{name}: {e}"));
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} cases fail:\n{}",
        failures.len(),
        cases.len(),
        failures.join("\n")
    );
}
