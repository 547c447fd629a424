//! Unit tests of the shape family, through the builders, with hand-worked
//! values. Inputs are given as facts (constant, symbolic shape, dims value)
//! plus the run-time tensors; `Dims` values read at run time are
//! materialised the way the planner does.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_onnx::onnx::{
    attribute_proto::AttributeType, tensor_proto::DataType, AttributeProto, TensorProto,
};

use crate::onnx::fact::{Dim, Fact, Known};
use crate::onnx::ops::{Built, Registry, RunCtx};

const N: Dim = Dim::batch();
const fn k(v: i64) -> Dim {
    Dim::known(v)
}

// ------------------------------------------------------------ harness

fn registry() -> Registry {
    let mut r = Registry {
        builders: HashMap::new(),
    };
    super::register(&mut r);
    r
}

fn a_int(name: &str, v: i64) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Int as i32,
        i: v,
        ..Default::default()
    }
}
fn a_ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Ints as i32,
        ints: v.to_vec(),
        ..Default::default()
    }
}
fn a_float(name: &str, v: f32) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Float as i32,
        f: v,
        ..Default::default()
    }
}
fn a_floats(name: &str, v: &[f32]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Floats as i32,
        floats: v.to_vec(),
        ..Default::default()
    }
}
fn a_str(name: &str, v: &str) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::String as i32,
        s: v.as_bytes().to_vec(),
        ..Default::default()
    }
}
fn a_tensor(name: &str, t: TensorProto) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Tensor as i32,
        t: Some(t),
        ..Default::default()
    }
}

/// One node input: what the planner knows, and the run-time value.
#[derive(Clone)]
enum In {
    /// A run-time tensor whose shape is fully known at plan time.
    Rt(Tensor),
    /// A run-time tensor whose planned shape is symbolic.
    Sym(Tensor, Vec<Dim>),
    /// An initializer.
    Const(Tensor),
    /// A shape value.
    Dims(Vec<Dim>, bool),
    Absent,
}

impl In {
    fn fact(&self) -> Option<Fact> {
        match self {
            In::Rt(t) => Some(Fact::new(
                t.dtype(),
                t.dims().iter().map(|&d| k(d as i64)).collect(),
            )),
            In::Sym(t, s) => Some(Fact::new(t.dtype(), s.clone())),
            In::Const(t) => Some(Fact::constant(t.clone())),
            In::Dims(d, scalar) => Some(Fact::dims(d.clone(), *scalar)),
            In::Absent => None,
        }
    }

    fn value(&self, batch: usize) -> Option<Tensor> {
        match self {
            In::Rt(t) | In::Sym(t, _) | In::Const(t) => Some(t.clone()),
            In::Dims(d, scalar) => Some(materialize(d, *scalar, batch)),
            In::Absent => None,
        }
    }
}

fn materialize(d: &[Dim], scalar: bool, batch: usize) -> Tensor {
    let v: Vec<i64> = d.iter().map(|d| d.eval(batch).expect("known dim")).collect();
    if scalar {
        Tensor::new(v[0], &Device::Cpu).unwrap()
    } else {
        Tensor::new(v.as_slice(), &Device::Cpu).unwrap()
    }
}

fn fact_value(f: &Fact, batch: usize) -> Tensor {
    match &f.known {
        Known::Const(t) => t.clone(),
        Known::Dims(d) => materialize(d, f.rank() == Some(0), batch),
        Known::Nothing => panic!("folded output with no value"),
    }
}

fn build(op: &str, opset: i64, attrs: Vec<AttributeProto>, ins: &[In], n_out: usize) -> crate::Result<Built> {
    let reg = registry();
    let f = reg
        .get("", op)
        .unwrap_or_else(|| panic!("{op} is not registered"));
    let facts: Vec<Option<Fact>> = ins.iter().map(|i| i.fact()).collect();
    crate::onnx::ops::with_test_ctx(op, opset, attrs, &facts, n_out, f)
}

/// What a node produced: its output facts, values at `batch`, and whether
/// it folded at plan time.
struct Out {
    facts: Vec<Fact>,
    values: Vec<Tensor>,
    folded: bool,
}

fn exec_n(op: &str, opset: i64, attrs: Vec<AttributeProto>, ins: &[In], n_out: usize, batch: usize) -> Out {
    match build(op, opset, attrs, ins, n_out).unwrap_or_else(|e| panic!("{op} build failed: {e}")) {
        Built::Folded(facts) => {
            let values = facts.iter().map(|f| fact_value(f, batch)).collect();
            Out {
                facts,
                values,
                folded: true,
            }
        }
        Built::Kernel {
            kernel,
            inputs,
            outputs,
        } => {
            let args: Vec<Tensor> = inputs
                .iter()
                .map(|&i| ins[i].value(batch).expect("kernel reads a present input"))
                .collect();
            let values = kernel
                .run(&args, &RunCtx { batch })
                .unwrap_or_else(|e| panic!("{op} run failed: {e}"));
            Out {
                facts: outputs,
                values,
                folded: false,
            }
        }
    }
}

fn exec(op: &str, opset: i64, attrs: Vec<AttributeProto>, ins: &[In], batch: usize) -> Out {
    exec_n(op, opset, attrs, ins, 1, batch)
}

/// Build and run, expecting the run (not the build) to fail.
fn run_err(op: &str, opset: i64, attrs: Vec<AttributeProto>, ins: &[In]) -> String {
    match build(op, opset, attrs, ins, 1).expect("build succeeds") {
        Built::Folded(_) => panic!("{op} folded; expected a run-time error"),
        Built::Kernel { kernel, inputs, .. } => {
            let args: Vec<Tensor> = inputs.iter().map(|&i| ins[i].value(1).unwrap()).collect();
            kernel
                .run(&args, &RunCtx { batch: 1 })
                .expect_err("run should fail")
                .to_string()
        }
    }
}

fn build_err(op: &str, opset: i64, attrs: Vec<AttributeProto>, ins: &[In]) -> String {
    match build(op, opset, attrs, ins, 1) {
        Ok(_) => panic!("{op} should fail to build"),
        Err(e) => e.to_string(),
    }
}

fn f32s(t: &Tensor) -> Vec<f32> {
    t.to_dtype(DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}
fn i64s(t: &Tensor) -> Vec<i64> {
    t.to_dtype(DType::I64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}
fn dims_of(f: &Fact) -> Vec<Dim> {
    f.shape.clone().expect("rank known")
}
fn known_dims(f: &Fact) -> Vec<Dim> {
    match &f.known {
        Known::Dims(d) => d.clone(),
        Known::Const(t) => i64s(t).into_iter().map(k).collect(),
        Known::Nothing => panic!("not a shape value: {f:?}"),
    }
}

/// `0, 1, 2, ...` as f32 with the given shape.
fn iota(shape: &[usize]) -> Tensor {
    let n: usize = shape.iter().product();
    Tensor::arange(0f32, n as f32, &Device::Cpu)
        .unwrap()
        .reshape(shape)
        .unwrap()
}
fn ti(v: &[i64]) -> Tensor {
    Tensor::new(v, &Device::Cpu).unwrap()
}
fn ti0(v: i64) -> Tensor {
    Tensor::new(v, &Device::Cpu).unwrap()
}
fn tf(v: &[f32]) -> Tensor {
    Tensor::new(v, &Device::Cpu).unwrap()
}

// ------------------------------------------------------------ Shape, Size

#[test]
fn shape_of_symbolic_tensor_is_a_dims_value() {
    let x = In::Sym(iota(&[2, 64, 7, 7]), vec![N, k(64), k(7), k(7)]);
    let o = exec("Shape", 17, vec![], &[x], 2);
    assert!(o.folded);
    assert_eq!(known_dims(&o.facts[0]), vec![N, k(64), k(7), k(7)]);
    assert_eq!(o.facts[0].dtype, DType::I64);
    assert_eq!(dims_of(&o.facts[0]), vec![k(4)]);
    assert_eq!(i64s(&o.values[0]), vec![2, 64, 7, 7]);
}

#[test]
fn shape_start_end_from_opset_15() {
    let x = In::Sym(iota(&[3, 4, 5]), vec![N, k(4), k(5)]);
    let o = exec(
        "Shape",
        15,
        vec![a_int("start", 1), a_int("end", -1)],
        std::slice::from_ref(&x),
        3,
    );
    assert_eq!(known_dims(&o.facts[0]), vec![k(4)]);
    // Known values fold into a plain constant.
    assert!(o.facts[0].as_const().is_some());
    let o = exec("Shape", 15, vec![a_int("end", 1)], std::slice::from_ref(&x), 3);
    assert_eq!(known_dims(&o.facts[0]), vec![N]);
    let o = exec(
        "Shape",
        15,
        vec![a_int("start", -10), a_int("end", 10)],
        std::slice::from_ref(&x),
        3,
    );
    assert_eq!(known_dims(&o.facts[0]), vec![N, k(4), k(5)]);
    let o = exec(
        "Shape",
        15,
        vec![a_int("start", 2), a_int("end", 1)],
        std::slice::from_ref(&x),
        3,
    );
    assert_eq!(known_dims(&o.facts[0]), vec![]);
    // Before 15 the attributes do not exist.
    let o = exec("Shape", 14, vec![a_int("start", 1)], &[x], 3);
    assert_eq!(known_dims(&o.facts[0]).len(), 3);
}

#[test]
fn shape_with_unknown_dim_runs() {
    let x = In::Sym(iota(&[2, 3]), vec![N, Dim::Unknown]);
    let o = exec("Shape", 17, vec![], &[x], 2);
    assert!(!o.folded);
    assert_eq!(dims_of(&o.facts[0]), vec![k(2)]);
    assert_eq!(i64s(&o.values[0]), vec![2, 3]);
}

#[test]
fn size_folds_symbolically() {
    let o = exec("Size", 17, vec![], &[In::Rt(iota(&[2, 3]))], 1);
    assert!(o.folded);
    assert_eq!(i64s(&o.values[0]), vec![6]);
    let o = exec("Size", 17, vec![], &[In::Sym(iota(&[3, 4]), vec![N, k(4)])], 3);
    assert!(o.folded);
    assert_eq!(known_dims(&o.facts[0]), vec![Dim::Affine { coeff: 4, offset: 0 }]);
    assert_eq!(o.facts[0].rank(), Some(0));
    assert_eq!(i64s(&o.values[0]), vec![12]);
    let o = exec(
        "Size",
        17,
        vec![],
        &[In::Sym(iota(&[3, 4]), vec![N, Dim::Unknown])],
        3,
    );
    assert!(!o.folded);
    assert_eq!(i64s(&o.values[0]), vec![12]);
}

// ------------------------------------------------------------ Reshape

#[test]
fn reshape_copies_zero_and_infers_minus_one() {
    let x = In::Rt(iota(&[2, 3, 4]));
    let o = exec("Reshape", 13, vec![], &[x.clone(), In::Const(ti(&[0, -1]))], 1);
    assert_eq!(o.values[0].dims(), &[2, 12]);
    assert_eq!(dims_of(&o.facts[0]), vec![k(2), k(12)]);
    assert_eq!(f32s(&o.values[0]), f32s(&iota(&[24])));
    let o = exec("Reshape", 13, vec![], &[x.clone(), In::Const(ti(&[-1, 3, 2]))], 1);
    assert_eq!(o.values[0].dims(), &[4, 3, 2]);
    let e = build_err("Reshape", 13, vec![], &[x.clone(), In::Const(ti(&[5, -1]))]);
    assert!(e.contains("do not divide") || e.contains("cannot reshape"), "{e}");
    let e = build_err("Reshape", 13, vec![], &[x.clone(), In::Const(ti(&[-1, -1]))]);
    assert!(e.contains("only one -1"), "{e}");
    let e = build_err("Reshape", 13, vec![], &[x, In::Const(ti(&[5, 5]))]);
    assert!(e.contains("24 elements"), "{e}");
}

#[test]
fn reshape_allowzero() {
    let x = In::Rt(Tensor::zeros((0, 3), DType::F32, &Device::Cpu).unwrap());
    let o = exec(
        "Reshape",
        14,
        vec![a_int("allowzero", 1)],
        &[x, In::Const(ti(&[3, 0]))],
        1,
    );
    assert_eq!(o.values[0].dims(), &[3, 0]);
    assert_eq!(dims_of(&o.facts[0]), vec![k(3), k(0)]);
    // Before opset 14 allowzero does not exist: 0 copies.
    let x = In::Rt(iota(&[2, 3]));
    let o = exec(
        "Reshape",
        13,
        vec![a_int("allowzero", 1)],
        &[x, In::Const(ti(&[0, 3]))],
        1,
    );
    assert_eq!(o.values[0].dims(), &[2, 3]);
}

#[test]
fn reshape_symbolic_template() {
    let x = In::Sym(iota(&[3, 64, 7, 7]), vec![N, k(64), k(7), k(7)]);
    let o = exec("Reshape", 17, vec![], &[x.clone(), In::Const(ti(&[-1, 3136]))], 3);
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(3136)]);
    assert_eq!(o.values[0].dims(), &[3, 3136]);
    // A template with N in it, from shape arithmetic.
    let o = exec(
        "Reshape",
        17,
        vec![],
        &[x.clone(), In::Dims(vec![N, k(-1)], false)],
        3,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(3136)]);
    assert_eq!(o.values[0].dims(), &[3, 3136]);
    let o = exec(
        "Reshape",
        17,
        vec![],
        &[x.clone(), In::Dims(vec![N, k(64), k(49)], false)],
        3,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(64), k(49)]);
    assert_eq!(o.values[0].dims(), &[3, 64, 49]);
    let o = exec("Reshape", 17, vec![], &[x, In::Const(ti(&[0, 64, -1]))], 3);
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(64), k(49)]);
    // [N, 6] -> [-1, 3] is [2N, 3].
    let y = In::Sym(iota(&[2, 6]), vec![N, k(6)]);
    let o = exec("Reshape", 17, vec![], &[y, In::Const(ti(&[-1, 3]))], 2);
    assert_eq!(
        dims_of(&o.facts[0]),
        vec![Dim::Affine { coeff: 2, offset: 0 }, k(3)]
    );
    assert_eq!(o.values[0].dims(), &[4, 3]);
}

#[test]
fn reshape_runtime_shape_input() {
    let x = In::Rt(iota(&[2, 3, 4]));
    let s = In::Rt(ti(&[4, -1]));
    let o = exec("Reshape", 13, vec![], &[x, s], 1);
    assert!(!o.folded);
    assert_eq!(dims_of(&o.facts[0]), vec![Dim::Unknown, Dim::Unknown]);
    assert_eq!(o.values[0].dims(), &[4, 6]);
    assert_eq!(f32s(&o.values[0]), f32s(&iota(&[24])));
}

#[test]
fn reshape_of_dims_value_stays_dims() {
    let o = exec(
        "Reshape",
        13,
        vec![],
        &[In::Dims(vec![N], false), In::Const(ti(&[]))],
        5,
    );
    assert!(o.folded);
    assert_eq!(o.facts[0].rank(), Some(0));
    assert_eq!(known_dims(&o.facts[0]), vec![N]);
    let o = exec(
        "Reshape",
        13,
        vec![],
        &[In::Dims(vec![N], true), In::Const(ti(&[-1]))],
        5,
    );
    assert!(o.folded);
    assert_eq!(dims_of(&o.facts[0]), vec![k(1)]);
    assert_eq!(i64s(&o.values[0]), vec![5]);
}

/// `x.view(x.size(0), -1)` as the legacy exporter writes it, on a
/// `[N, 64, 7, 7]` input, in both Unsqueeze styles.
#[test]
fn view_batch_minus_one_folds_to_one_reshape() {
    for opset in [11, 13, 17] {
        let x = In::Sym(iota(&[3, 64, 7, 7]), vec![N, k(64), k(7), k(7)]);
        let shape = exec("Shape", opset, vec![], std::slice::from_ref(&x), 3);
        assert!(shape.folded);
        let dims = In::Dims(known_dims(&shape.facts[0]), false);
        let g = exec(
            "Gather",
            opset,
            vec![a_int("axis", 0)],
            &[dims, In::Const(ti0(0))],
            3,
        );
        assert!(g.folded);
        assert_eq!(g.facts[0].rank(), Some(0));
        let n = In::Dims(known_dims(&g.facts[0]), true);
        let u = if opset >= 13 {
            exec("Unsqueeze", opset, vec![], &[n, In::Const(ti(&[0]))], 3)
        } else {
            exec("Unsqueeze", opset, vec![a_ints("axes", &[0])], &[n], 3)
        };
        assert!(u.folded);
        assert_eq!(known_dims(&u.facts[0]), vec![N]);
        let u = In::Dims(known_dims(&u.facts[0]), false);
        let c = exec(
            "Concat",
            opset,
            vec![a_int("axis", 0)],
            &[u, In::Const(ti(&[-1]))],
            3,
        );
        assert!(c.folded);
        assert_eq!(known_dims(&c.facts[0]), vec![N, k(-1)]);
        let template = In::Dims(known_dims(&c.facts[0]), false);
        let built = build("Reshape", opset, vec![], &[x.clone(), template.clone()], 1).unwrap();
        let Built::Kernel {
            kernel,
            inputs,
            outputs,
        } = built
        else {
            panic!("Reshape must be a kernel")
        };
        // Only the data is read at run time: the template is captured.
        assert_eq!(inputs, vec![0]);
        assert_eq!(dims_of(&outputs[0]), vec![N, k(3136)]);
        for batch in [3usize, 1] {
            let t = iota(&[batch, 64, 7, 7]);
            let out = kernel.run(std::slice::from_ref(&t), &RunCtx { batch }).unwrap();
            assert_eq!(out[0].dims(), &[batch, 3136]);
            assert_eq!(f32s(&out[0]), f32s(&t));
        }
    }
}

/// The dynamo exporter's `Shape(start=0, end=1) -> Concat -> Reshape`.
#[test]
fn dynamo_shape_slice_pattern_folds() {
    let x = In::Sym(iota(&[2, 8, 4]), vec![N, k(8), k(4)]);
    let s = exec(
        "Shape",
        18,
        vec![a_int("start", 0), a_int("end", 1)],
        std::slice::from_ref(&x),
        2,
    );
    assert_eq!(known_dims(&s.facts[0]), vec![N]);
    let c = exec(
        "Concat",
        18,
        vec![a_int("axis", 0)],
        &[In::Dims(known_dims(&s.facts[0]), false), In::Const(ti(&[32]))],
        2,
    );
    assert_eq!(known_dims(&c.facts[0]), vec![N, k(32)]);
    let o = exec(
        "Reshape",
        18,
        vec![a_int("allowzero", 1)],
        &[x, In::Dims(known_dims(&c.facts[0]), false)],
        2,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(32)]);
    assert_eq!(o.values[0].dims(), &[2, 32]);
}

// ------------------------------------------------------------ Flatten

#[test]
fn flatten_axes() {
    let x = In::Rt(iota(&[2, 3, 4, 5]));
    let cases: [(i64, [usize; 2]); 6] = [
        (1, [2, 60]),
        (0, [1, 120]),
        (4, [120, 1]),
        (-1, [24, 5]),
        (-2, [6, 20]),
        (-4, [1, 120]),
    ];
    for (axis, want) in cases {
        let o = exec(
            "Flatten",
            13,
            vec![a_int("axis", axis)],
            std::slice::from_ref(&x),
            1,
        );
        assert_eq!(o.values[0].dims(), &want, "axis {axis}");
        assert_eq!(dims_of(&o.facts[0]), vec![k(want[0] as i64), k(want[1] as i64)]);
        assert_eq!(f32s(&o.values[0]), f32s(&iota(&[120])));
    }
    let o = exec("Flatten", 13, vec![], std::slice::from_ref(&x), 1);
    assert_eq!(o.values[0].dims(), &[2, 60]);
    let e = build_err("Flatten", 13, vec![a_int("axis", 5)], std::slice::from_ref(&x));
    assert!(e.contains("out of range"), "{e}");
    let e = build_err("Flatten", 13, vec![a_int("axis", -5)], &[x]);
    assert!(e.contains("out of range"), "{e}");
}

#[test]
fn flatten_symbolic_batch() {
    let x = In::Sym(iota(&[3, 4, 5]), vec![N, k(4), k(5)]);
    let o = exec("Flatten", 13, vec![], std::slice::from_ref(&x), 3);
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(20)]);
    let o = exec("Flatten", 13, vec![a_int("axis", -1)], &[x], 3);
    assert_eq!(
        dims_of(&o.facts[0]),
        vec![Dim::Affine { coeff: 4, offset: 0 }, k(5)]
    );
    assert_eq!(o.values[0].dims(), &[12, 5]);
}

// ------------------------------------------------------------ Transpose

#[test]
fn transpose_with_perm() {
    let x = iota(&[2, 3, 4]);
    let o = exec(
        "Transpose",
        13,
        vec![a_ints("perm", &[1, 0, 2])],
        &[In::Rt(x.clone())],
        1,
    );
    assert_eq!(o.values[0].dims(), &[3, 2, 4]);
    assert_eq!(f32s(&o.values[0]), f32s(&x.permute((1, 0, 2)).unwrap()));
    // [N, H, W, C] -> [N, C, H, W], symbolic batch.
    let x = iota(&[2, 3, 4, 5]);
    let o = exec(
        "Transpose",
        13,
        vec![a_ints("perm", &[0, 3, 1, 2])],
        &[In::Sym(x.clone(), vec![N, k(3), k(4), k(5)])],
        2,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(5), k(3), k(4)]);
    assert!(o.values[0].is_contiguous());
    // out[n, c, h, w] = x[n, h, w, c]: out[1, 2, 0, 3] = x[1, 0, 3, 2] = 60 + 15 + 2.
    let v = o.values[0].to_dtype(DType::F32).unwrap();
    let got: f32 = v
        .get(1)
        .unwrap()
        .get(2)
        .unwrap()
        .get(0)
        .unwrap()
        .get(3)
        .unwrap()
        .to_scalar()
        .unwrap();
    assert_eq!(got, 77.0);
    let e = build_err(
        "Transpose",
        13,
        vec![a_ints("perm", &[0, 0, 1])],
        &[In::Rt(iota(&[2, 3, 4]))],
    );
    assert!(e.contains("repeats"), "{e}");
    let e = build_err(
        "Transpose",
        13,
        vec![a_ints("perm", &[1, 0])],
        &[In::Rt(iota(&[2, 3, 4]))],
    );
    assert!(e.contains("rank 3"), "{e}");
}

#[test]
fn transpose_without_perm_reverses_rank_4() {
    let x = iota(&[2, 3, 4, 5]);
    let o = exec(
        "Transpose",
        13,
        vec![],
        &[In::Sym(x.clone(), vec![N, k(3), k(4), k(5)])],
        2,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![k(5), k(4), k(3), N]);
    assert_eq!(o.values[0].dims(), &[5, 4, 3, 2]);
    // out[d, c, b, a] = x[a, b, c, d]: out[4, 3, 2, 1] = x[1, 2, 3, 4] = 60 + 40 + 15 + 4.
    let got: f32 = o.values[0]
        .get(4)
        .unwrap()
        .get(3)
        .unwrap()
        .get(2)
        .unwrap()
        .get(1)
        .unwrap()
        .to_scalar()
        .unwrap();
    assert_eq!(got, 119.0);
    assert_eq!(f32s(&o.values[0]), f32s(&x.permute((3, 2, 1, 0)).unwrap()));
}

// ------------------------------------------------------------ Squeeze / Unsqueeze

#[test]
fn squeeze_both_opsets() {
    let x = In::Rt(iota(&[1, 3, 1, 2]));
    let o = exec(
        "Squeeze",
        11,
        vec![a_ints("axes", &[0, -2])],
        std::slice::from_ref(&x),
        1,
    );
    assert_eq!(o.values[0].dims(), &[3, 2]);
    assert_eq!(dims_of(&o.facts[0]), vec![k(3), k(2)]);
    let o = exec("Squeeze", 13, vec![], &[x.clone(), In::Const(ti(&[2]))], 1);
    assert_eq!(o.values[0].dims(), &[1, 3, 2]);
    // Opset 13 ignores the old attribute and takes the input.
    let o = exec(
        "Squeeze",
        13,
        vec![a_ints("axes", &[0])],
        &[x.clone(), In::Const(ti(&[-2]))],
        1,
    );
    assert_eq!(o.values[0].dims(), &[1, 3, 2]);
    // No axes: every dim known to be 1.
    let o = exec("Squeeze", 13, vec![], std::slice::from_ref(&x), 1);
    assert_eq!(o.values[0].dims(), &[3, 2]);
    let o = exec("Squeeze", 11, vec![], std::slice::from_ref(&x), 1);
    assert_eq!(o.values[0].dims(), &[3, 2]);
    let e = build_err("Squeeze", 13, vec![], &[x, In::Const(ti(&[1]))]);
    assert!(e.contains("size 3"), "{e}");
}

#[test]
fn squeeze_without_axes_keeps_the_batch() {
    let x = In::Sym(iota(&[1, 1, 4]), vec![N, k(1), k(4)]);
    let o = exec("Squeeze", 13, vec![], &[x], 1);
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(4)]);
    assert_eq!(o.values[0].dims(), &[1, 4]);
}

#[test]
fn unsqueeze_both_opsets() {
    let x = In::Rt(iota(&[3, 4]));
    let o = exec(
        "Unsqueeze",
        11,
        vec![a_ints("axes", &[0, 3])],
        std::slice::from_ref(&x),
        1,
    );
    assert_eq!(o.values[0].dims(), &[1, 3, 4, 1]);
    assert_eq!(dims_of(&o.facts[0]), vec![k(1), k(3), k(4), k(1)]);
    let o = exec("Unsqueeze", 13, vec![], &[x.clone(), In::Const(ti(&[-1]))], 1);
    assert_eq!(o.values[0].dims(), &[3, 4, 1]);
    let o = exec("Unsqueeze", 13, vec![], &[x.clone(), In::Const(ti(&[1, -1]))], 1);
    assert_eq!(o.values[0].dims(), &[3, 1, 4, 1]);
    assert_eq!(f32s(&o.values[0]), f32s(&iota(&[12])));
    let e = build_err("Unsqueeze", 13, vec![], &[x.clone(), In::Const(ti(&[0, 0]))]);
    assert!(e.contains("repeat"), "{e}");
    let e = build_err("Unsqueeze", 13, vec![], &[x.clone(), In::Const(ti(&[3]))]);
    assert!(e.contains("out of range"), "{e}");
    let e = build_err("Unsqueeze", 13, vec![], &[x]);
    assert!(e.contains("required"), "{e}");
}

#[test]
fn squeeze_unsqueeze_of_dims_values() {
    let o = exec(
        "Unsqueeze",
        13,
        vec![],
        &[In::Dims(vec![N], true), In::Const(ti(&[0]))],
        4,
    );
    assert!(o.folded);
    assert_eq!(dims_of(&o.facts[0]), vec![k(1)]);
    assert_eq!(i64s(&o.values[0]), vec![4]);
    let o = exec(
        "Squeeze",
        13,
        vec![],
        &[In::Dims(vec![N], false), In::Const(ti(&[0]))],
        4,
    );
    assert!(o.folded);
    assert_eq!(o.facts[0].rank(), Some(0));
    assert_eq!(known_dims(&o.facts[0]), vec![N]);
    let o = exec("Squeeze", 11, vec![], &[In::Dims(vec![N], false)], 4);
    assert!(o.folded);
    assert_eq!(o.facts[0].rank(), Some(0));
}

// ------------------------------------------------------------ Concat

#[test]
fn concat_negative_axis() {
    let a = iota(&[2, 2]);
    let b = (iota(&[2, 3]) + 10.0).unwrap();
    let o = exec(
        "Concat",
        13,
        vec![a_int("axis", -1)],
        &[In::Rt(a.clone()), In::Const(b.clone())],
        1,
    );
    assert_eq!(o.values[0].dims(), &[2, 5]);
    assert_eq!(
        f32s(&o.values[0]),
        vec![0., 1., 10., 11., 12., 2., 3., 13., 14., 15.]
    );
    let o = exec(
        "Concat",
        13,
        vec![a_int("axis", 0)],
        &[In::Rt(a.clone()), In::Rt(a.clone())],
        1,
    );
    assert_eq!(o.values[0].dims(), &[4, 2]);
    let e = build_err(
        "Concat",
        13,
        vec![a_int("axis", 0)],
        &[In::Rt(a.clone()), In::Rt(b)],
    );
    assert!(e.contains("disagree"), "{e}");
    let e = build_err("Concat", 13, vec![], &[In::Rt(a)]);
    assert!(e.contains("axis"), "{e}");
}

#[test]
fn concat_symbolic_shapes() {
    let a = In::Sym(iota(&[3, 2]), vec![N, k(2)]);
    let b = In::Sym(iota(&[3, 5]), vec![N, k(5)]);
    let o = exec("Concat", 13, vec![a_int("axis", 1)], &[a.clone(), b], 3);
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(7)]);
    assert_eq!(o.values[0].dims(), &[3, 7]);
    let o = exec("Concat", 13, vec![a_int("axis", 0)], &[a.clone(), a], 3);
    assert_eq!(
        dims_of(&o.facts[0]),
        vec![Dim::Affine { coeff: 2, offset: 0 }, k(2)]
    );
    assert_eq!(o.values[0].dims(), &[6, 2]);
}

#[test]
fn concat_dims_values() {
    let o = exec(
        "Concat",
        13,
        vec![a_int("axis", 0)],
        &[
            In::Dims(vec![N, k(3)], false),
            In::Const(ti(&[-1])),
            In::Dims(vec![N.add(k(1))], false),
        ],
        2,
    );
    assert!(o.folded);
    assert_eq!(
        known_dims(&o.facts[0]),
        vec![N, k(3), k(-1), Dim::Affine { coeff: 1, offset: 1 }]
    );
    assert_eq!(i64s(&o.values[0]), vec![2, 3, -1, 3]);
}

// ------------------------------------------------------------ Gather

#[test]
fn gather_axis0_2d_and_negative_indices() {
    let data = iota(&[4, 3]);
    let idx = ti(&[0, -1, 2, -4]).reshape((2, 2)).unwrap();
    // Run-time indices into a constant table (the host path) ...
    let o = exec(
        "Gather",
        13,
        vec![],
        &[In::Const(data.clone()), In::Rt(idx.clone())],
        1,
    );
    assert!(!o.folded);
    assert_eq!(o.values[0].dims(), &[2, 2, 3]);
    assert_eq!(dims_of(&o.facts[0]), vec![k(2), k(2), k(3)]);
    let want = vec![0., 1., 2., 9., 10., 11., 6., 7., 8., 0., 1., 2.];
    assert_eq!(f32s(&o.values[0]), want);
    // ... into run-time data (index_select) ...
    let o = exec(
        "Gather",
        13,
        vec![],
        &[In::Rt(data.clone()), In::Rt(idx.clone())],
        1,
    );
    assert_eq!(f32s(&o.values[0]), want);
    // ... and constant indices into run-time data.
    let o = exec(
        "Gather",
        13,
        vec![a_int("axis", 0)],
        &[In::Rt(data.clone()), In::Const(idx)],
        1,
    );
    assert_eq!(f32s(&o.values[0]), want);
    let e = build_err("Gather", 13, vec![], &[In::Rt(data.clone()), In::Const(ti(&[4]))]);
    assert!(e.contains("out of range"), "{e}");
    let e = run_err("Gather", 13, vec![], &[In::Const(data), In::Rt(ti(&[-5]))]);
    assert!(e.contains("out of range"), "{e}");
}

#[test]
fn gather_axis1_negative_and_2d_indices() {
    let data = iota(&[2, 4, 2]);
    let idx = ti(&[-1, 1, 0, -3, 3, 2]).reshape((3, 2)).unwrap();
    // out[i, a, b, j] = data[i, norm(idx[a, b]), j], idx = [[3, 1], [0, 1], [3, 2]].
    let rows = [3i64, 1, 0, 1, 3, 2];
    let mut want = Vec::new();
    for i in 0..2 {
        for &r in &rows {
            for j in 0..2 {
                want.push((i * 8 + r * 2 + j) as f32);
            }
        }
    }
    for ins in [
        [In::Rt(data.clone()), In::Rt(idx.clone())],
        [In::Rt(data.clone()), In::Const(idx.clone())],
        [In::Const(data.clone()), In::Rt(idx.clone())],
    ] {
        let o = exec("Gather", 13, vec![a_int("axis", 1)], &ins, 1);
        assert_eq!(o.values[0].dims(), &[2, 3, 2, 2]);
        assert_eq!(f32s(&o.values[0]), want);
    }
    let o = exec(
        "Gather",
        13,
        vec![a_int("axis", -2)],
        &[In::Rt(data.clone()), In::Const(idx)],
        1,
    );
    assert_eq!(f32s(&o.values[0]), want);
}

#[test]
fn gather_scalar_index_drops_the_axis() {
    let x = In::Sym(iota(&[2, 3, 4]), vec![N, k(3), k(4)]);
    let o = exec(
        "Gather",
        13,
        vec![a_int("axis", 1)],
        &[x.clone(), In::Const(ti0(-1))],
        2,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(4)]);
    assert_eq!(f32s(&o.values[0]), vec![8., 9., 10., 11., 20., 21., 22., 23.]);
    // Negative index on the symbolic batch axis: normalised at run time.
    let o = exec("Gather", 13, vec![a_int("axis", 0)], &[x, In::Const(ti0(-1))], 2);
    assert_eq!(dims_of(&o.facts[0]), vec![k(3), k(4)]);
    assert_eq!(f32s(&o.values[0])[0], 12.0);
}

/// The tunnel model's embedding: `obs[:, c]` of an int64 `[B, 3, 12, 20]`
/// observation, then rows of a `[2, 16]` table.
#[test]
fn gather_embedding_lookup() {
    let b = 2usize;
    let obs: Vec<i64> = (0..b * 3 * 12 * 20)
        .map(|i| ((i * 7 + i / 5) % 2) as i64)
        .collect();
    let obs = Tensor::from_vec(obs, (b, 3, 12, 20), &Device::Cpu).unwrap();
    let x = In::Sym(obs.clone(), vec![N, k(3), k(12), k(20)]);
    let sel = exec("Gather", 17, vec![a_int("axis", 1)], &[x, In::Const(ti0(1))], b);
    assert_eq!(dims_of(&sel.facts[0]), vec![N, k(12), k(20)]);
    assert_eq!(sel.facts[0].dtype, DType::I64);
    let table = (iota(&[2, 16]) * 0.5).unwrap();
    let emb = exec(
        "Gather",
        17,
        vec![],
        &[
            In::Const(table.clone()),
            In::Sym(sel.values[0].clone(), vec![N, k(12), k(20)]),
        ],
        b,
    );
    assert_eq!(dims_of(&emb.facts[0]), vec![N, k(12), k(20), k(16)]);
    assert_eq!(emb.values[0].dims(), &[b, 12, 20, 16]);
    let channel: Vec<i64> = i64s(&obs.narrow(1, 1, 1).unwrap());
    let rows = f32s(&table);
    let want: Vec<f32> = channel
        .iter()
        .flat_map(|&c| rows[c as usize * 16..(c as usize + 1) * 16].to_vec())
        .collect();
    assert_eq!(f32s(&emb.values[0]), want);
    // The generic path gives the same.
    let generic = exec(
        "Gather",
        17,
        vec![],
        &[
            In::Rt(table),
            In::Sym(sel.values[0].clone(), vec![N, k(12), k(20)]),
        ],
        b,
    );
    assert_eq!(f32s(&generic.values[0]), want);
}

/// Strided run-time indices (views) are read in place, block by block.
#[test]
fn gather_strided_indices() {
    let table = iota(&[3, 2]);
    let base = ti(&[0, 1, 2, 2, 1, 0, 0, 2, 1, 1, 0, 2])
        .reshape((2, 3, 2))
        .unwrap();
    let views = [
        base.transpose(0, 2).unwrap(),
        base.narrow(1, 1, 2).unwrap(),
        base.narrow(2, 1, 1).unwrap(),
    ];
    for idx in views {
        assert!(!idx.is_contiguous());
        let want: Vec<f32> = i64s(&idx)
            .iter()
            .flat_map(|&r| [2. * r as f32, 2. * r as f32 + 1.])
            .collect();
        for table_in in [In::Const(table.clone()), In::Rt(table.clone())] {
            let o = exec("Gather", 13, vec![], &[table_in, In::Rt(idx.clone())], 1);
            let mut shape = idx.dims().to_vec();
            shape.push(2);
            assert_eq!(o.values[0].dims(), shape.as_slice());
            assert_eq!(f32s(&o.values[0]), want);
        }
    }
}

#[test]
fn gather_on_dims_values() {
    let d = In::Dims(vec![N, k(64), k(7), k(7)], false);
    let o = exec("Gather", 13, vec![], &[d.clone(), In::Const(ti0(0))], 3);
    assert!(o.folded);
    assert_eq!(o.facts[0].rank(), Some(0));
    assert_eq!(known_dims(&o.facts[0]), vec![N]);
    let o = exec("Gather", 13, vec![], &[d.clone(), In::Const(ti(&[-1, 0]))], 3);
    assert!(o.folded);
    assert_eq!(known_dims(&o.facts[0]), vec![k(7), N]);
    let o = exec("Gather", 13, vec![], &[d.clone(), In::Const(ti(&[1, 2]))], 3);
    assert!(o.facts[0].as_const().is_some());
    // Run-time indices into a dims value: materialised and gathered.
    let o = exec("Gather", 13, vec![], &[d, In::Rt(ti(&[0, 1]))], 3);
    assert!(!o.folded);
    assert_eq!(i64s(&o.values[0]), vec![3, 64]);
}

// ------------------------------------------------------------ Slice

fn slice10(
    x: In,
    starts: &[i64],
    ends: &[i64],
    axes: Option<&[i64]>,
    steps: Option<&[i64]>,
    batch: usize,
) -> Out {
    let mut ins = vec![x, In::Const(ti(starts)), In::Const(ti(ends))];
    ins.push(axes.map_or(In::Absent, |a| In::Const(ti(a))));
    ins.push(steps.map_or(In::Absent, |s| In::Const(ti(s))));
    exec("Slice", 13, vec![], &ins, batch)
}

#[test]
fn slice_opset9_attributes() {
    let x = In::Rt(iota(&[3, 4]));
    let o = exec(
        "Slice",
        9,
        vec![
            a_ints("starts", &[1, 0]),
            a_ints("ends", &[1000, -1]),
            a_ints("axes", &[0, 1]),
        ],
        std::slice::from_ref(&x),
        1,
    );
    assert_eq!(o.values[0].dims(), &[2, 3]);
    assert_eq!(f32s(&o.values[0]), vec![4., 5., 6., 8., 9., 10.]);
    // Without axes: the first len(starts) axes.
    let o = exec(
        "Slice",
        9,
        vec![a_ints("starts", &[-1]), a_ints("ends", &[3])],
        &[x],
        1,
    );
    assert_eq!(o.values[0].dims(), &[1, 4]);
    assert_eq!(f32s(&o.values[0]), vec![8., 9., 10., 11.]);
}

#[test]
fn slice_inputs_clamping() {
    let x = In::Rt(iota(&[10]));
    let cases: [(i64, i64, Vec<f32>); 5] = [
        (2, 5, vec![2., 3., 4.]),
        (-3, i64::MAX, vec![7., 8., 9.]),
        (-100, 2, vec![0., 1.]),
        (8, 100, vec![8., 9.]),
        (5, 2, vec![]),
    ];
    for (s, e, want) in cases {
        let o = slice10(x.clone(), &[s], &[e], None, None, 1);
        assert_eq!(f32s(&o.values[0]), want, "{s}:{e}");
        assert_eq!(dims_of(&o.facts[0]), vec![k(want.len() as i64)]);
    }
    let o = slice10(x, &[1], &[9], Some(&[0]), Some(&[3]), 1);
    assert_eq!(f32s(&o.values[0]), vec![1., 4., 7.]);
}

#[test]
fn slice_negative_steps() {
    let x = In::Rt(iota(&[10]));
    let cases: [(i64, i64, i64, Vec<f32>); 5] = [
        (-1, i64::MIN, -1, (0..10).rev().map(|v| v as f32).collect()),
        (i64::MAX, i64::MIN, -3, vec![9., 6., 3., 0.]),
        (7, 2, -2, vec![7., 5., 3.]),
        (-2, -5, -1, vec![8., 7., 6.]),
        (2, 7, -1, vec![]),
    ];
    for (s, e, st, want) in cases {
        let o = slice10(x.clone(), &[s], &[e], Some(&[0]), Some(&[st]), 1);
        assert_eq!(f32s(&o.values[0]), want, "{s}:{e}:{st}");
        assert_eq!(dims_of(&o.facts[0]), vec![k(want.len() as i64)]);
    }
    // On a 2-D tensor along axis -1.
    let o = slice10(
        In::Rt(iota(&[2, 3])),
        &[-1],
        &[i64::MIN],
        Some(&[-1]),
        Some(&[-1]),
        1,
    );
    assert_eq!(f32s(&o.values[0]), vec![2., 1., 0., 5., 4., 3.]);
    let e = build_err(
        "Slice",
        13,
        vec![],
        &[
            In::Rt(iota(&[3])),
            In::Const(ti(&[0])),
            In::Const(ti(&[3])),
            In::Absent,
            In::Const(ti(&[0])),
        ],
    );
    assert!(e.contains("contain 0"), "{e}");
}

#[test]
fn slice_symbolic_batch() {
    let x = In::Sym(iota(&[5, 4]), vec![N, k(4)]);
    let o = slice10(x.clone(), &[1], &[i64::MAX], Some(&[0]), None, 5);
    assert_eq!(dims_of(&o.facts[0]), vec![N.sub(k(1)), k(4)]);
    assert_eq!(o.values[0].dims(), &[4, 4]);
    let o = slice10(x.clone(), &[0], &[-2], Some(&[0]), None, 5);
    assert_eq!(dims_of(&o.facts[0]), vec![N.sub(k(2)), k(4)]);
    assert_eq!(o.values[0].dims(), &[3, 4]);
    let o = slice10(x.clone(), &[0, 1], &[2, 3], Some(&[0, 1]), None, 5);
    assert_eq!(dims_of(&o.facts[0]), vec![Dim::Unknown, k(2)]);
    assert_eq!(o.values[0].dims(), &[2, 2]);
    // `x[:, :x.size(0)]`-style symbolic ends, resolved at run time.
    let o = exec(
        "Slice",
        13,
        vec![],
        &[
            x,
            In::Const(ti(&[0])),
            In::Dims(vec![N], false),
            In::Const(ti(&[0])),
        ],
        5,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(4)]);
    assert_eq!(o.values[0].dims(), &[5, 4]);
}

#[test]
fn slice_of_dims_value() {
    let d = In::Dims(vec![N, k(64), k(7), k(7)], false);
    let o = slice10(d.clone(), &[0], &[1], Some(&[0]), None, 2);
    assert!(o.folded);
    assert_eq!(known_dims(&o.facts[0]), vec![N]);
    let o = slice10(d.clone(), &[-2], &[i64::MAX], None, None, 2);
    assert!(o.facts[0].as_const().is_some());
    assert_eq!(known_dims(&o.facts[0]), vec![k(7), k(7)]);
    let o = slice10(d, &[-1], &[i64::MIN], None, Some(&[-2]), 2);
    assert_eq!(known_dims(&o.facts[0]), vec![k(7), k(64)]);
}

// ------------------------------------------------------------ Expand, Tile

#[test]
fn expand_broadcasts() {
    let x = In::Rt(tf(&[1., 2., 3.]).reshape((3, 1)).unwrap());
    let o = exec("Expand", 13, vec![], &[x.clone(), In::Const(ti(&[2, 1, 4]))], 1);
    assert_eq!(o.values[0].dims(), &[2, 3, 4]);
    assert_eq!(dims_of(&o.facts[0]), vec![k(2), k(3), k(4)]);
    assert_eq!(f32s(&o.values[0])[..8], [1., 1., 1., 1., 2., 2., 2., 2.]);
    // A shape with 1 where the input is larger keeps the input's size.
    let o = exec("Expand", 13, vec![], &[x.clone(), In::Const(ti(&[1]))], 1);
    assert_eq!(o.values[0].dims(), &[3, 1]);
    let o = exec(
        "Expand",
        13,
        vec![],
        &[x.clone(), In::Dims(vec![N, k(3), k(2)], false)],
        2,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(3), k(2)]);
    assert_eq!(o.values[0].dims(), &[2, 3, 2]);
    let o = exec("Expand", 13, vec![], &[x.clone(), In::Rt(ti(&[3, 5]))], 1);
    assert_eq!(o.values[0].dims(), &[3, 5]);
    let e = build_err("Expand", 13, vec![], &[x, In::Const(ti(&[2, 4]))]);
    assert!(e.contains("broadcast"), "{e}");
}

#[test]
fn tile_repeats() {
    let x = In::Rt(iota(&[2, 2]));
    let o = exec("Tile", 13, vec![], &[x, In::Const(ti(&[1, 2]))], 1);
    assert_eq!(o.values[0].dims(), &[2, 4]);
    assert_eq!(f32s(&o.values[0]), vec![0., 1., 0., 1., 2., 3., 2., 3.]);
    let x = In::Sym(iota(&[3, 2]), vec![N, k(2)]);
    let o = exec("Tile", 13, vec![], &[x.clone(), In::Const(ti(&[2, 1]))], 3);
    assert_eq!(
        dims_of(&o.facts[0]),
        vec![Dim::Affine { coeff: 2, offset: 0 }, k(2)]
    );
    assert_eq!(o.values[0].dims(), &[6, 2]);
    let e = build_err("Tile", 13, vec![], &[x, In::Const(ti(&[2]))]);
    assert!(e.contains("rank 2"), "{e}");
}

// ------------------------------------------------------------ Identity, Dropout

#[test]
fn identity_passes_through() {
    let o = exec("Identity", 16, vec![], &[In::Rt(iota(&[2]))], 1);
    assert_eq!(f32s(&o.values[0]), vec![0., 1.]);
    let o = exec("Identity", 16, vec![], &[In::Dims(vec![N, k(2)], false)], 7);
    assert!(o.folded);
    assert_eq!(known_dims(&o.facts[0]), vec![N, k(2)]);
}

#[test]
fn dropout_inference() {
    let x = In::Sym(iota(&[2, 3]), vec![N, k(3)]);
    let o = exec("Dropout", 13, vec![], std::slice::from_ref(&x), 2);
    assert_eq!(f32s(&o.values[0]), f32s(&iota(&[6])));
    let o = exec_n("Dropout", 13, vec![], &[x.clone(), In::Const(tf(&[0.5]))], 2, 2);
    assert_eq!(o.facts[1].dtype, DType::U8);
    assert_eq!(dims_of(&o.facts[1]), vec![N, k(3)]);
    assert_eq!(i64s(&o.values[1]), vec![1; 6]);
    // Before opset 10 the mask has the input's type.
    let o = exec_n(
        "Dropout",
        7,
        vec![a_float("ratio", 0.3)],
        std::slice::from_ref(&x),
        2,
        2,
    );
    assert_eq!(o.values[1].dtype(), DType::F32);
    let training = Tensor::new(&[1u8], &Device::Cpu).unwrap().reshape(()).unwrap();
    let e = build_err(
        "Dropout",
        13,
        vec![],
        &[x.clone(), In::Absent, In::Const(training)],
    );
    assert!(e.contains("training_mode"), "{e}");
    let off = Tensor::new(&[0u8], &Device::Cpu).unwrap().reshape(()).unwrap();
    let o = exec("Dropout", 13, vec![], &[x, In::Absent, In::Const(off)], 2);
    assert_eq!(o.values[0].dims(), &[2, 3]);
}

// ------------------------------------------------------------ Constant, ConstantOfShape

#[test]
fn constant_attributes() {
    let proto = TensorProto {
        dims: vec![2, 2],
        data_type: DataType::Float as i32,
        float_data: vec![1., 2., 3., 4.],
        ..Default::default()
    };
    let o = exec("Constant", 13, vec![a_tensor("value", proto)], &[], 1);
    assert!(o.folded);
    assert_eq!(o.values[0].dims(), &[2, 2]);
    assert_eq!(f32s(&o.values[0]), vec![1., 2., 3., 4.]);
    let o = exec("Constant", 13, vec![a_float("value_float", 2.5)], &[], 1);
    assert_eq!(o.values[0].rank(), 0);
    assert_eq!(f32s(&o.values[0]), vec![2.5]);
    let o = exec("Constant", 13, vec![a_floats("value_floats", &[1., -1.])], &[], 1);
    assert_eq!(f32s(&o.values[0]), vec![1., -1.]);
    let o = exec("Constant", 13, vec![a_int("value_int", 7)], &[], 1);
    assert_eq!(o.values[0].dtype(), DType::I64);
    assert_eq!(o.values[0].rank(), 0);
    let o = exec("Constant", 13, vec![a_ints("value_ints", &[-1, 3136])], &[], 1);
    assert_eq!(known_dims(&o.facts[0]), vec![k(-1), k(3136)]);
    let e = build_err("Constant", 13, vec![a_str("value_string", "hi")], &[]);
    assert!(e.contains("not supported"), "{e}");
    let e = build_err("Constant", 13, vec![], &[]);
    assert!(e.contains("none of the attributes"), "{e}");
}

#[test]
fn constant_of_shape() {
    let o = exec("ConstantOfShape", 13, vec![], &[In::Const(ti(&[2, 3]))], 1);
    assert!(o.folded);
    assert_eq!(o.values[0].dims(), &[2, 3]);
    assert_eq!(o.values[0].dtype(), DType::F32);
    assert_eq!(f32s(&o.values[0]), vec![0.; 6]);
    let value = TensorProto {
        dims: vec![1],
        data_type: DataType::Int64 as i32,
        int64_data: vec![5],
        ..Default::default()
    };
    let o = exec(
        "ConstantOfShape",
        13,
        vec![a_tensor("value", value.clone())],
        &[In::Dims(vec![N, k(2)], false)],
        3,
    );
    assert!(!o.folded);
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(2)]);
    assert_eq!(o.facts[0].dtype, DType::I64);
    assert_eq!(i64s(&o.values[0]), vec![5; 6]);
    let o = exec(
        "ConstantOfShape",
        13,
        vec![a_tensor("value", value)],
        &[In::Rt(ti(&[2]))],
        3,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![Dim::Unknown]);
    assert_eq!(i64s(&o.values[0]), vec![5; 2]);
    // An empty shape is a scalar.
    let o = exec("ConstantOfShape", 13, vec![], &[In::Const(ti(&[]))], 1);
    assert_eq!(o.values[0].rank(), 0);
}

// ------------------------------------------------------------ Split

#[test]
fn split_opset11_attribute_and_13_input() {
    let x = In::Rt(iota(&[2, 5]));
    let o = exec_n(
        "Split",
        11,
        vec![a_int("axis", -1), a_ints("split", &[2, 3])],
        std::slice::from_ref(&x),
        2,
        1,
    );
    assert_eq!(o.values[0].dims(), &[2, 2]);
    assert_eq!(f32s(&o.values[1]), vec![2., 3., 4., 7., 8., 9.]);
    assert_eq!(dims_of(&o.facts[1]), vec![k(2), k(3)]);
    let o = exec_n(
        "Split",
        13,
        vec![a_int("axis", 1)],
        &[x.clone(), In::Const(ti(&[4, 1]))],
        2,
        1,
    );
    assert_eq!(f32s(&o.values[0]), vec![0., 1., 2., 3., 5., 6., 7., 8.]);
    assert_eq!(f32s(&o.values[1]), vec![4., 9.]);
    // Even split into the node's outputs.
    let o = exec_n("Split", 13, vec![], &[In::Rt(iota(&[4, 2]))], 2, 1);
    assert_eq!(f32s(&o.values[1]), vec![4., 5., 6., 7.]);
    let e = match build(
        "Split",
        13,
        vec![a_int("axis", 1)],
        &[x, In::Const(ti(&[1, 1]))],
        2,
    ) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("sizes 1+1 != 5 must fail"),
    };
    assert!(e.contains("adds up to 2"), "{e}");
}

#[test]
fn split_opset18_num_outputs_uneven() {
    let x = In::Rt(iota(&[7]));
    let o = exec_n("Split", 18, vec![a_int("num_outputs", 3)], &[x], 3, 1);
    let sizes: Vec<usize> = o.values.iter().map(|t| t.dims()[0]).collect();
    assert_eq!(sizes, vec![3, 3, 1]);
    assert_eq!(f32s(&o.values[2]), vec![6.]);
    assert_eq!(dims_of(&o.facts[2]), vec![k(1)]);
    // On the symbolic batch: sizes resolved at run time.
    let x = In::Sym(iota(&[4, 2]), vec![N, k(2)]);
    let o = exec_n("Split", 18, vec![a_int("num_outputs", 2)], &[x], 2, 4);
    assert_eq!(o.values[1].dims(), &[2, 2]);
    assert_eq!(dims_of(&o.facts[0])[1], k(2));
}

#[test]
fn split_of_dims_value() {
    let d = In::Dims(vec![N, k(3), k(4)], false);
    let o = exec_n("Split", 13, vec![], &[d, In::Const(ti(&[1, 2]))], 2, 1);
    assert!(o.folded);
    assert_eq!(known_dims(&o.facts[0]), vec![N]);
    assert_eq!(known_dims(&o.facts[1]), vec![k(3), k(4)]);
}

// ------------------------------------------------------------ Range

#[test]
fn range_on_constants() {
    let o = exec(
        "Range",
        11,
        vec![],
        &[In::Const(ti0(1)), In::Const(ti0(10)), In::Const(ti0(3))],
        1,
    );
    assert!(o.folded);
    assert_eq!(i64s(&o.values[0]), vec![1, 4, 7]);
    let o = exec(
        "Range",
        11,
        vec![],
        &[In::Const(ti0(10)), In::Const(ti0(4)), In::Const(ti0(-2))],
        1,
    );
    assert_eq!(i64s(&o.values[0]), vec![10, 8, 6]);
    let f = |v: f32| In::Const(Tensor::new(v, &Device::Cpu).unwrap());
    let o = exec("Range", 11, vec![], &[f(0.0), f(1.0), f(0.25)], 1);
    assert_eq!(f32s(&o.values[0]), vec![0., 0.25, 0.5, 0.75]);
    let o = exec(
        "Range",
        11,
        vec![],
        &[In::Const(ti0(5)), In::Const(ti0(1)), In::Const(ti0(1))],
        1,
    );
    assert_eq!(o.values[0].dims(), &[0]);
    let e = build_err(
        "Range",
        11,
        vec![],
        &[In::Const(ti0(0)), In::Const(ti0(4)), In::Const(ti0(0))],
    );
    assert!(e.contains("delta is 0"), "{e}");
}

#[test]
fn range_symbolic_limit() {
    let o = exec(
        "Range",
        11,
        vec![],
        &[In::Const(ti0(0)), In::Dims(vec![N], true), In::Const(ti0(1))],
        4,
    );
    assert!(!o.folded);
    assert_eq!(dims_of(&o.facts[0]), vec![N]);
    assert_eq!(i64s(&o.values[0]), vec![0, 1, 2, 3]);
    // A batch-dependent value with a known length must not look constant.
    let ins = [
        In::Dims(vec![N], true),
        In::Dims(vec![N.add(k(2))], true),
        In::Const(ti0(1)),
    ];
    match build("Range", 11, vec![], &ins, 1).unwrap() {
        Built::Kernel { inputs, outputs, .. } => {
            assert_eq!(dims_of(&outputs[0]), vec![k(2)]);
            assert!(!inputs.is_empty());
        }
        Built::Folded(_) => panic!("must not fold"),
    }
    let o = exec("Range", 11, vec![], &ins, 5);
    assert_eq!(i64s(&o.values[0]), vec![5, 6]);
}

// ------------------------------------------------------------ Pad

#[test]
fn pad_constant_both_opsets() {
    let x = In::Rt(iota(&[2, 2]));
    // pads: [begin_0, begin_1, end_0, end_1].
    let o = exec(
        "Pad",
        11,
        vec![],
        &[
            x.clone(),
            In::Const(ti(&[0, 1, 1, 0])),
            In::Const(Tensor::new(9f32, &Device::Cpu).unwrap()),
        ],
        1,
    );
    assert_eq!(o.values[0].dims(), &[3, 3]);
    assert_eq!(dims_of(&o.facts[0]), vec![k(3), k(3)]);
    assert_eq!(f32s(&o.values[0]), vec![9., 0., 1., 9., 2., 3., 9., 9., 9.]);
    let o = exec(
        "Pad",
        2,
        vec![a_ints("pads", &[1, 0, 0, 0]), a_float("value", -1.0)],
        std::slice::from_ref(&x),
        1,
    );
    assert_eq!(f32s(&o.values[0]), vec![-1., -1., 0., 1., 2., 3.]);
    // Default constant 0, no constant_value input.
    let o = exec("Pad", 13, vec![], &[x.clone(), In::Const(ti(&[0, 0, 0, 2]))], 1);
    assert_eq!(f32s(&o.values[0]), vec![0., 1., 0., 0., 2., 3., 0., 0.]);
    // Opset 18 axes input.
    let o = exec(
        "Pad",
        18,
        vec![],
        &[x, In::Const(ti(&[1, 1])), In::Absent, In::Const(ti(&[-1]))],
        1,
    );
    assert_eq!(f32s(&o.values[0]), vec![0., 0., 1., 0., 0., 2., 3., 0.]);
}

#[test]
fn pad_reflect_edge_and_crop() {
    let x = In::Rt(tf(&[1., 2., 3., 4.]));
    let o = exec(
        "Pad",
        13,
        vec![a_str("mode", "reflect")],
        &[x.clone(), In::Const(ti(&[2, 3]))],
        1,
    );
    assert_eq!(f32s(&o.values[0]), vec![3., 2., 1., 2., 3., 4., 3., 2., 1.]);
    let o = exec(
        "Pad",
        13,
        vec![a_str("mode", "edge")],
        &[x.clone(), In::Const(ti(&[2, 1]))],
        1,
    );
    assert_eq!(f32s(&o.values[0]), vec![1., 1., 1., 2., 3., 4., 4.]);
    let o = exec(
        "Pad",
        19,
        vec![a_str("mode", "wrap")],
        &[x.clone(), In::Const(ti(&[1, 2]))],
        1,
    );
    assert_eq!(f32s(&o.values[0]), vec![4., 1., 2., 3., 4., 1., 2.]);
    // Negative pads crop.
    let o = exec("Pad", 13, vec![], &[x.clone(), In::Const(ti(&[-1, 2]))], 1);
    assert_eq!(f32s(&o.values[0]), vec![2., 3., 4., 0., 0.]);
    assert_eq!(dims_of(&o.facts[0]), vec![k(5)]);
    let e = build_err(
        "Pad",
        13,
        vec![a_str("mode", "wrap")],
        &[x.clone(), In::Const(ti(&[1, 1]))],
    );
    assert!(e.contains("not supported"), "{e}");
    let e = build_err("Pad", 13, vec![], &[x, In::Const(ti(&[1]))]);
    assert!(e.contains("2 values"), "{e}");
}

#[test]
fn pad_2d_reflect_symbolic_batch() {
    let x = In::Sym(iota(&[1, 2, 3]), vec![N, k(2), k(3)]);
    let o = exec(
        "Pad",
        13,
        vec![a_str("mode", "reflect")],
        &[x, In::Const(ti(&[0, 1, 1, 0, 1, 1]))],
        1,
    );
    assert_eq!(dims_of(&o.facts[0]), vec![N, k(4), k(5)]);
    // Rows reflect [r1, r0, r1, r0], columns [c1, c0, c1, c2, c1].
    let want = vec![
        4., 3., 4., 5., 4., //
        1., 0., 1., 2., 1., //
        4., 3., 4., 5., 4., //
        1., 0., 1., 2., 1.,
    ];
    assert_eq!(f32s(&o.values[0]), want);
}

// ------------------------------------------------------------ Cast

#[test]
fn cast_dtypes() {
    let x = In::Rt(tf(&[-1.7, 0.0, 0.4, 2.9]));
    let o = exec(
        "Cast",
        13,
        vec![a_int("to", DataType::Int64 as i64)],
        std::slice::from_ref(&x),
        1,
    );
    assert_eq!(o.values[0].dtype(), DType::I64);
    assert_eq!(i64s(&o.values[0]), vec![-1, 0, 0, 2]);
    let o = exec(
        "Cast",
        13,
        vec![a_int("to", DataType::Bool as i64)],
        std::slice::from_ref(&x),
        1,
    );
    assert_eq!(o.values[0].dtype(), DType::U8);
    assert_eq!(i64s(&o.values[0]), vec![1, 0, 1, 1]);
    let o = exec(
        "Cast",
        13,
        vec![a_int("to", DataType::Double as i64)],
        std::slice::from_ref(&x),
        1,
    );
    assert_eq!(o.facts[0].dtype, DType::F64);
    let o = exec(
        "Cast",
        13,
        vec![a_int("to", DataType::Float as i64)],
        std::slice::from_ref(&x),
        1,
    );
    assert_eq!(o.values[0].dtype(), DType::F32);
    let o = exec("CastLike", 15, vec![], &[x.clone(), In::Rt(ti(&[0]))], 1);
    assert_eq!(o.values[0].dtype(), DType::I64);
    let e = build_err("Cast", 13, vec![a_int("to", DataType::String as i64)], &[x]);
    assert!(e.contains("not supported"), "{e}");
}

#[test]
fn cast_of_dims_values() {
    let d = In::Dims(vec![N, k(4)], false);
    let o = exec(
        "Cast",
        13,
        vec![a_int("to", DataType::Int32 as i64)],
        std::slice::from_ref(&d),
        3,
    );
    assert!(o.folded);
    assert_eq!(known_dims(&o.facts[0]), vec![N, k(4)]);
    // To float: computed at run time from the materialised value.
    let o = exec("Cast", 13, vec![a_int("to", DataType::Float as i64)], &[d], 3);
    assert!(!o.folded);
    assert_eq!(f32s(&o.values[0]), vec![3., 4.]);
}

#[test]
fn registers_every_op() {
    let r = registry();
    for op in [
        "Shape",
        "Size",
        "Reshape",
        "Flatten",
        "Transpose",
        "Squeeze",
        "Unsqueeze",
        "Concat",
        "Gather",
        "Slice",
        "Expand",
        "Identity",
        "Dropout",
        "Constant",
        "ConstantOfShape",
        "Split",
        "Tile",
        "Range",
        "Pad",
        "Cast",
        "CastLike",
    ] {
        assert!(r.get("", op).is_some(), "{op}");
    }
}
