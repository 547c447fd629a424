//! Load-time and run-time errors: reported with what is wrong, never a panic.

use candle_core::{DType, Device, Tensor};
use candle_onnx::onnx::{GraphProto, ModelProto, NodeProto, ValueInfoProto};
use legible_onnx::model::Graph;
use legible_onnx::plan::Plan;
use legible_onnx::Error;

fn value(name: &str, dims: &[Option<i64>]) -> ValueInfoProto {
    legible_testing::value_info(name, 1, dims)
}

fn node(op: &str, name: &str, inputs: &[&str], outputs: &[&str]) -> NodeProto {
    NodeProto {
        op_type: op.into(),
        name: name.into(),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: outputs.iter().map(|s| s.to_string()).collect(),
        ..Default::default()
    }
}

fn model(nodes: Vec<NodeProto>, inputs: Vec<ValueInfoProto>, output: &str) -> ModelProto {
    legible_testing::opset17(GraphProto {
        node: nodes,
        input: inputs,
        output: vec![value(output, &[None])],
        ..Default::default()
    })
}

fn plan(m: ModelProto) -> Result<Plan, Error> {
    let g = Graph::from_proto(m, "test.onnx".as_ref(), ".".as_ref(), &Device::Cpu)?;
    Plan::build(&g, &Device::Cpu)
}

#[test]
fn every_unsupported_op_is_reported_at_once() {
    let m = model(
        vec![
            node("Relu", "r", &["x"], &["a"]),
            node("FancyOp", "fancy_1", &["a"], &["b"]),
            node("OtherOp", "other_1", &["b"], &["y"]),
        ],
        vec![value("x", &[None, Some(4)])],
        "y",
    );
    match plan(m) {
        Err(Error::Unsupported { ops }) => {
            assert_eq!(ops.len(), 2);
            let msg = Error::Unsupported { ops }.to_string();
            for part in ["FancyOp", "fancy_1", "OtherOp", "other_1", "opset 17"] {
                assert!(msg.contains(part), "{msg}");
            }
        }
        other => panic!("expected Unsupported, got {other:?}"),
    }
}

#[test]
fn a_value_nothing_produces_is_invalid() {
    let m = model(
        vec![node("Relu", "r", &["ghost"], &["y"])],
        vec![value("x", &[None, Some(4)])],
        "y",
    );
    let e = plan(m).unwrap_err().to_string();
    assert!(e.contains("ghost") && e.contains("r"), "{e}");
}

#[test]
fn wrong_dtype_and_shape_are_input_errors() {
    let m = model(
        vec![node("Relu", "r", &["x"], &["y"])],
        vec![value("x", &[None, Some(4)])],
        "y",
    );
    let p = plan(m).unwrap();
    let ints = Tensor::zeros((2, 4), DType::I64, &Device::Cpu).unwrap();
    let e = p.run(&[ints]).unwrap_err();
    assert!(matches!(e, Error::Core(legible_core::Error::Input { .. })), "{e}");
    assert!(e.to_string().contains("dtype"), "{e}");
    let wide = Tensor::zeros((2, 5), DType::F32, &Device::Cpu).unwrap();
    let e = p.run(&[wide]).unwrap_err().to_string();
    assert!(e.contains("[N, 4]") && e.contains("[2, 5]"), "{e}");
    let e = p.run(&[]).unwrap_err().to_string();
    assert!(e.contains("1 input"), "{e}");
}

#[test]
fn corrupt_bytes_are_a_decode_error() {
    let dir = std::env::temp_dir().join(format!("legible-errors-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("garbage.onnx");
    std::fs::write(&p, [0xff_u8, 0xff, 0xff, 0x01, 0x02, 0x03]).unwrap();
    let e = Graph::load(&p, &Device::Cpu).unwrap_err();
    assert!(matches!(e, Error::Decode { .. }), "{e}");
}

#[test]
fn a_runtime_shape_mismatch_names_the_node() {
    // MatMul of [N, 4] by a runtime [3, 2]: the planner cannot know the
    // right operand's size, the kernel reports it with the node's name.
    let mut m = model(
        vec![node("MatMul", "mm", &["x", "w"], &["y"])],
        vec![value("x", &[None, Some(4)]), value("w", &[Some(3), Some(2)])],
        "y",
    );
    m.graph.as_mut().unwrap().input[1] = value("w", &[Some(3), Some(2)]);
    let e = plan(m).unwrap_err().to_string();
    assert!(e.contains("mm") && e.contains("MatMul"), "{e}");
}

/// Mutated and truncated real exports must give `Ok` or an error, never a
/// panic, from loading through a run.
#[test]
fn mutated_models_never_panic() {
    let dir = legible_testing::fixtures().join("onnx");
    let mut seed: u64 = 0x9e37_79b9_7f4a_7c15;
    let mut next = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        seed
    };
    let tmp = std::env::temp_dir().join(format!("legible-mutate-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    for net in ["cartpole_mlp", "dueling", "tunnel_embed", "multihead"] {
        let original = std::fs::read(dir.join(net).join("legacy.onnx")).unwrap();
        let x = legible_testing::npy(&dir.join(net).join("input_b1.npy"));
        for i in 0..60 {
            let mut bytes = original.clone();
            if i % 3 == 0 {
                bytes.truncate((next() as usize) % bytes.len());
            } else {
                for _ in 0..1 + next() % 8 {
                    let at = (next() as usize) % bytes.len();
                    bytes[at] = next() as u8;
                }
            }
            let p = tmp.join(format!("{net}_{i}.onnx"));
            std::fs::write(&p, &bytes).unwrap();
            if let Ok(m) = legible_onnx::OnnxModel::load(&p, &Device::Cpu) {
                let _ = m.run(std::slice::from_ref(&x));
            }
        }
    }
}

/// A scalar input given as one element (`[1]`, how numpy code and onnx's
/// test data hand scalars over) is that scalar; two elements are refused.
#[test]
fn a_declared_scalar_takes_a_one_element_array_and_nothing_more() {
    let m = legible_testing::opset17(GraphProto {
        node: vec![node("Add", "add", &["x", "s"], &["y"])],
        input: vec![value("x", &[None, Some(2)]), value("s", &[])],
        output: vec![value("y", &[None, Some(2)])],
        ..Default::default()
    });
    let p = plan(m).unwrap();
    let x = Tensor::new(&[[1f32, 2.]], &Device::Cpu).unwrap();
    let y = p
        .run(&[x.clone(), Tensor::new(&[10f32], &Device::Cpu).unwrap()])
        .unwrap();
    assert_eq!(y[0].to_vec2::<f32>().unwrap(), [[11., 12.]]);
    let err = p
        .run(&[x, Tensor::new(&[1f32, 2.], &Device::Cpu).unwrap()])
        .unwrap_err();
    assert!(err.to_string().contains("expected shape []"), "{err}");
}
