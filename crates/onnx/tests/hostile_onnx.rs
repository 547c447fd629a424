//! Hostile ONNX graphs (issue 21): sizes that constant folding, a kernel or
//! `bench` would allocate, counts that wrap, opsets out of range, nodes
//! that list extra inputs, attributes out of any schema's range. Each is
//! refused at load with an error naming the node and the size. `bench`'s
//! refusal: tests/cli_hostile.rs.

use candle_core::Device;
use candle_onnx::onnx::{
    attribute_proto::AttributeType, AttributeProto, GraphProto, ModelProto, NodeProto, TensorProto,
};
use legible_onnx::model::Graph;
use legible_onnx::plan::Plan;
use legible_testing::{node, opset17, value_info};

fn ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Ints as i32,
        ints: v.to_vec(),
        ..Default::default()
    }
}

fn int(name: &str, v: i64) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Int as i32,
        i: v,
        ..Default::default()
    }
}

fn i64_tensor(name: &str, v: &[i64], scalar: bool) -> TensorProto {
    TensorProto {
        name: name.into(),
        data_type: 7,
        dims: if scalar { vec![] } else { vec![v.len() as i64] },
        int64_data: v.to_vec(),
        ..Default::default()
    }
}

fn f32_tensor(name: &str, v: &[f32], dims: &[i64]) -> TensorProto {
    TensorProto {
        name: name.into(),
        data_type: 1,
        dims: dims.to_vec(),
        float_data: v.to_vec(),
        ..Default::default()
    }
}

/// A graph `x [N, 4] -> nodes -> y` with `inits` as initializers.
fn model(nodes: Vec<NodeProto>, inits: Vec<TensorProto>) -> ModelProto {
    opset17(GraphProto {
        node: nodes,
        initializer: inits,
        input: vec![value_info("x", 1, &[None, Some(4)])],
        output: vec![value_info("y", 1, &[None])],
        ..Default::default()
    })
}

fn plan_err(m: ModelProto) -> String {
    let r = Graph::from_proto(m, "t.onnx".as_ref(), ".".as_ref(), &Device::Cpu)
        .and_then(|g| Plan::build(&g, &Device::Cpu));
    match r {
        Ok(_) => panic!("a hostile model loaded"),
        Err(e) => e.to_string(),
    }
}

/// `y = x + fold`, where `fold` is what `nodes` make from constants.
fn folding(nodes: Vec<NodeProto>, inits: Vec<TensorProto>) -> String {
    let mut all = nodes;
    all.push(node("Add", &["x", "fold"], "y", vec![]));
    plan_err(model(all, inits))
}

#[test]
fn constant_of_shape_that_wraps_or_is_huge_is_refused() {
    for shape in [vec![1i64 << 32, 1 << 32], vec![1 << 40], vec![1 << 62, 4]] {
        let e = folding(
            vec![node("ConstantOfShape", &["s"], "fold", vec![])],
            vec![i64_tensor("s", &shape, false)],
        );
        assert!(
            e.contains("ConstantOfShape") && e.contains("memory limit"),
            "{shape:?}: {e}"
        );
    }
}

#[test]
fn huge_ranges_are_refused() {
    let e = folding(
        vec![node("Range", &["a", "b", "d"], "fold", vec![])],
        vec![
            i64_tensor("a", &[0], true),
            i64_tensor("b", &[1 << 62], true),
            i64_tensor("d", &[1], true),
        ],
    );
    assert!(e.contains("Range") && e.contains("memory limit"), "{e}");
    let e = folding(
        vec![node("Range", &["a", "b", "d"], "fold", vec![])],
        vec![
            f32_tensor("a", &[0.0], &[]),
            f32_tensor("b", &[1e30], &[]),
            f32_tensor("d", &[1e-30], &[]),
        ],
    );
    assert!(e.contains("Range") && e.contains("memory limit"), "{e}");
}

#[test]
fn huge_tiles_expands_and_pads_are_refused() {
    let c = || f32_tensor("c", &[1.0; 4], &[1, 4]);
    let e = folding(
        vec![node("Tile", &["c", "r"], "fold", vec![])],
        vec![c(), i64_tensor("r", &[1 << 40, 1], false)],
    );
    assert!(e.contains("Tile") && e.contains("memory limit"), "{e}");
    let e = folding(
        vec![node("Expand", &["c", "s"], "fold", vec![])],
        vec![c(), i64_tensor("s", &[1 << 40, 4], false)],
    );
    assert!(e.contains("Expand") && e.contains("memory limit"), "{e}");
    let e = folding(
        vec![node("Pad", &["c", "p"], "fold", vec![])],
        vec![c(), i64_tensor("p", &[1 << 40, 0, 0, 0], false)],
    );
    assert!(e.contains("Pad") && e.contains("out of range"), "{e}");
    let e = folding(
        vec![node("Pad", &["c", "p"], "fold", vec![])],
        vec![c(), i64_tensor("p", &[1 << 31, 0, 1 << 31, 0], false)],
    );
    assert!(e.contains("Pad") && e.contains("memory limit"), "{e}");
}

#[test]
fn conv_pads_of_2_pow_40_are_refused() {
    let conv = node(
        "Conv",
        &["img", "w"],
        "c",
        vec![ints("pads", &[1 << 40, 1 << 40, 1 << 40, 1 << 40])],
    );
    let m = opset17(GraphProto {
        node: vec![conv],
        initializer: vec![f32_tensor("w", &[1.0], &[1, 1, 1, 1])],
        input: vec![value_info("img", 1, &[None, Some(1), Some(4), Some(4)])],
        output: vec![value_info("c", 1, &[None])],
        ..Default::default()
    });
    let e = plan_err(m);
    assert!(e.contains("Conv") && e.contains("pads"), "{e}");
}

#[test]
fn opsets_out_of_range_or_missing_are_refused() {
    let relu = || vec![node("Relu", &["x"], "y", vec![])];
    for v in [1, 6, 29, 9999, -5] {
        let mut m = model(relu(), vec![]);
        m.opset_import[0].version = v;
        let e = plan_err(m);
        assert!(e.contains(&format!("opset {v}")), "{v}: {e}");
    }
    let mut m = model(relu(), vec![]);
    m.opset_import.clear();
    let e = plan_err(m);
    assert!(e.contains("imports no opset"), "{e}");
    // "ai.onnx" is the default domain's other name; 9..20 is what exporters write by default, 28 the newest onnx 1.23 defines.
    for v in [9, 11, 17, 20, 23, 28] {
        let mut m = model(relu(), vec![]);
        m.opset_import[0].domain = "ai.onnx".into();
        m.opset_import[0].version = v;
        let g = Graph::from_proto(m, "t.onnx".as_ref(), ".".as_ref(), &Device::Cpu).unwrap();
        Plan::build(&g, &Device::Cpu).unwrap();
    }
}

#[test]
fn extra_inputs_and_attributes_out_of_range_are_refused() {
    let mut relu = node("Relu", &["x"], "y", vec![]);
    relu.input.extend(std::iter::repeat_n("x".to_string(), 10));
    let e = plan_err(model(vec![relu], vec![]));
    assert!(e.contains("11 input(s)") && e.contains("Relu takes 1"), "{e}");
    let gemm = |a: AttributeProto| {
        model(
            vec![node("Gemm", &["x", "w"], "y", vec![a])],
            vec![f32_tensor("w", &[1.0; 8], &[4, 2])],
        )
    };
    let e = plan_err(gemm(int("transB", 1 << 40)));
    assert!(e.contains("transB") && e.contains("0 or 1"), "{e}");
    let e = plan_err(model(
        vec![node("Flatten", &["x"], "y", vec![int("axis", 1 << 40)])],
        vec![],
    ));
    assert!(e.contains("axis") && e.contains("out of range"), "{e}");
}
