#![allow(dead_code)]
//! Helpers shared by the integration tests.

use std::path::PathBuf;
use std::process::Command;

use candle_core::{DType, Tensor};

/// The `legible` binary this test build made, as a [`Command`]. Under
/// `LEGIBLE_TEST_RUNNER` (words split on white space: an emulator such as
/// `qemu-aarch64-static`, which `scripts/test-aarch64` sets, since a
/// cross-built binary cannot be started directly) it runs through that.
pub fn legible_command() -> Command {
    let bin = env!("CARGO_BIN_EXE_legible");
    let runner = std::env::var("LEGIBLE_TEST_RUNNER").unwrap_or_default();
    let mut words = runner.split_whitespace();
    match words.next() {
        Some(first) => {
            let mut c = Command::new(first);
            c.args(words).arg(bin);
            c
        }
        None => Command::new(bin),
    }
}

pub fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

pub fn npy(path: &std::path::Path) -> Tensor {
    Tensor::read_npy(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
}

/// Largest |a - b| over all elements, after checking shapes agree.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    let a = a
        .to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    let b = b
        .to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    a.iter()
        .zip(&b)
        .map(|(x, y)| if x == y { 0.0 } else { (x - y).abs() })
        .fold(0.0, f64::max)
}

pub fn manifest() -> Vec<serde_json::Value> {
    let p = fixtures().join("onnx/manifest.json");
    serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap()
}

/// A graph input or output declaration for hand-built ONNX models: element
/// type `elem` (1 = float), dimensions (`None`: the symbolic batch).
pub fn value_info(name: &str, elem: i32, dims: &[Option<i64>]) -> candle_onnx::onnx::ValueInfoProto {
    use candle_onnx::onnx::tensor_shape_proto::{dimension, Dimension};
    use candle_onnx::onnx::{type_proto, TensorShapeProto, TypeProto, ValueInfoProto};
    let dim = dims
        .iter()
        .map(|d| Dimension {
            denotation: String::new(),
            value: Some(match d {
                Some(v) => dimension::Value::DimValue(*v),
                None => dimension::Value::DimParam("batch".into()),
            }),
        })
        .collect();
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            denotation: String::new(),
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: elem,
                shape: Some(TensorShapeProto { dim }),
            })),
        }),
        ..Default::default()
    }
}

/// A one-output node for hand-built ONNX models, named after its op and
/// output.
pub fn node(
    op: &str,
    inputs: &[&str],
    output: &str,
    attribute: Vec<candle_onnx::onnx::AttributeProto>,
) -> candle_onnx::onnx::NodeProto {
    candle_onnx::onnx::NodeProto {
        op_type: op.into(),
        name: format!("{op}_{output}"),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.into()],
        attribute,
        ..Default::default()
    }
}

/// A model of `graph` at IR version 8, default-domain opset 17.
pub fn opset17(graph: candle_onnx::onnx::GraphProto) -> candle_onnx::onnx::ModelProto {
    candle_onnx::onnx::ModelProto {
        ir_version: 8,
        opset_import: vec![candle_onnx::onnx::OperatorSetIdProto {
            domain: String::new(),
            version: 17,
        }],
        graph: Some(graph),
        ..Default::default()
    }
}
