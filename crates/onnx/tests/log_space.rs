//! Log-probabilities keep their digits: a LogSoftmax whose maximum has a
//! probability within 1e-9 of 1 returns that log-probability (about -2e-9),
//! not 0, whether the file holds the op or its function expansion
//! (`ReduceMax`, `Sub`, `Exp`, `ReduceSum`, `Log`, `Sub`: onnx's backend
//! tests `logsoftmax_small_log_probability_*`, which the plain sum rounded).

use candle_core::{Device, Tensor};
use candle_onnx::onnx::{attribute_proto, AttributeProto, GraphProto, NodeProto, TensorProto};
use legible_onnx::model::Graph;
use legible_onnx::plan::Plan;
use legible_testing::{node, opset17, value_info};

fn ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: attribute_proto::AttributeType::Ints as i32,
        ints: v.to_vec(),
        ..Default::default()
    }
}

fn int(name: &str, v: i64) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: attribute_proto::AttributeType::Int as i32,
        i: v,
        ..Default::default()
    }
}

fn plan(nodes: Vec<NodeProto>, initializer: Vec<TensorProto>) -> Plan {
    let m = opset17(GraphProto {
        node: nodes,
        initializer,
        input: vec![value_info("x", 1, &[None, Some(3)])],
        output: vec![value_info("y", 1, &[None, Some(3)])],
        ..Default::default()
    });
    let g = Graph::from_proto(m, "test.onnx".as_ref(), ".".as_ref(), &Device::Cpu).unwrap();
    Plan::build(&g, &Device::Cpu).unwrap()
}

/// `[0, -20, -25]` and its exact log-softmax (in f64).
fn case() -> (Tensor, [f64; 3]) {
    let x = [0.0f64, -20.0, -25.0];
    let l = ((-20f64).exp() + (-25f64).exp()).ln_1p();
    let x32: Vec<f32> = x.iter().map(|&v| v as f32).collect();
    (
        Tensor::from_vec(x32, (1, 3), &Device::Cpu).unwrap(),
        [x[0] - l, x[1] - l, x[2] - l],
    )
}

fn assert_relative(plan: &Plan, what: &str) {
    let (x, want) = case();
    let y: Vec<f32> = plan.run(&[x]).unwrap()[0]
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    for (g, w) in y.iter().zip(want) {
        assert!(
            ((*g as f64) - w).abs() <= 1e-6 * w.abs(),
            "{what}: {y:?}, want {want:?}"
        );
    }
}

#[test]
fn log_softmax_keeps_a_tiny_log_probability() {
    let p = plan(
        vec![node("LogSoftmax", &["x"], "y", vec![int("axis", 1)])],
        vec![],
    );
    assert_relative(&p, "LogSoftmax");
}

#[test]
fn the_function_expansion_is_fused_into_a_stable_log_sum_exp() {
    let axes = TensorProto {
        name: "axes".into(),
        dims: vec![1],
        data_type: 7,
        int64_data: vec![1],
        ..Default::default()
    };
    let p = plan(
        vec![
            node(
                "ReduceMax",
                &["x"],
                "m",
                vec![ints("axes", &[1]), int("keepdims", 1)],
            ),
            node("Sub", &["x", "m"], "c", vec![]),
            node("Exp", &["c"], "e", vec![]),
            node("ReduceSum", &["e", "axes"], "s", vec![int("keepdims", 1)]),
            node("Log", &["s"], "l", vec![]),
            node("Sub", &["c", "l"], "y", vec![]),
        ],
        vec![axes],
    );
    let labels = p.step_labels();
    assert_eq!(labels, ["ReduceMax", "Sub", "Exp+ReduceSum+Log", "Sub"]);
    assert_relative(&p, "the expansion");
}
