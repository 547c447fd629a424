//! Unit tests of the shape family, through the builders, with hand-worked
//! values. Inputs are given as facts (constant, symbolic shape, dims value)
//! plus the run-time tensors; `Dims` values read at run time are
//! materialised the way the planner does.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_onnx::onnx::{
    attribute_proto::AttributeType, tensor_proto::DataType, AttributeProto, TensorProto,
};

use crate::fact::{Dim, Fact, Known};
use crate::ops::{Built, Registry, RunCtx};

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
    crate::ops::with_test_ctx(op, opset, attrs, &facts, n_out, f)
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

mod axes;
mod reshape;
mod slice;
mod split;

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
