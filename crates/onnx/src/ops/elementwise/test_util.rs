//! Test helpers shared by the elementwise and reduce tests: build a node
//! through its registered builder and run the result.

#![allow(dead_code)]

use candle_core::{DType, Device, Tensor};
use candle_onnx::onnx::{attribute_proto::AttributeType, AttributeProto};

use crate::error::Result;
use crate::fact::{Dim, Fact, Known};
use crate::ops::{Built, Registry, RunCtx};

pub fn attr_i(name: &str, i: i64) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Int as i32,
        i,
        ..Default::default()
    }
}

pub fn attr_f(name: &str, f: f32) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Float as i32,
        f,
        ..Default::default()
    }
}

pub fn attr_is(name: &str, ints: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Ints as i32,
        ints: ints.to_vec(),
        ..Default::default()
    }
}

pub fn attr_s(name: &str, s: &str) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::String as i32,
        s: s.as_bytes().to_vec(),
        ..Default::default()
    }
}

/// One node input in a test.
pub enum In {
    /// A run-time input with this value; its fact has a fully known shape.
    Rt(Tensor),
    /// A run-time input whose fact has this (symbolic) shape.
    RtShape(Tensor, Vec<Dim>),
    /// A constant (initializer).
    Const(Tensor),
    /// A shape-arithmetic value.
    Dims(Vec<Dim>, bool),
    Absent,
}

pub fn t1(v: &[f32]) -> Tensor {
    Tensor::new(v, &Device::Cpu).unwrap()
}

pub fn tn(v: &[f32], dims: &[usize]) -> Tensor {
    Tensor::from_vec(v.to_vec(), dims, &Device::Cpu).unwrap()
}

pub fn ti(v: &[i64], dims: &[usize]) -> Tensor {
    Tensor::from_vec(v.to_vec(), dims, &Device::Cpu).unwrap()
}

pub fn fact_of(i: &In) -> Option<Fact> {
    match i {
        In::Rt(t) => Some(Fact::new(
            t.dtype(),
            t.dims().iter().map(|&d| Dim::known(d as i64)).collect(),
        )),
        In::RtShape(t, s) => Some(Fact::new(t.dtype(), s.clone())),
        In::Const(t) => Some(Fact::constant(t.clone())),
        In::Dims(d, scalar) => Some(Fact::dims(d.clone(), *scalar)),
        In::Absent => None,
    }
}

/// Build `op` through the standard registry.
pub fn build(
    op: &str,
    opset: i64,
    attrs: Vec<AttributeProto>,
    inputs: &[In],
    n_outputs: usize,
) -> Result<Built> {
    let reg = Registry::standard();
    let f = reg
        .get("", op)
        .unwrap_or_else(|| panic!("{op} is not registered"));
    let facts: Vec<Option<Fact>> = inputs.iter().map(fact_of).collect();
    crate::ops::with_test_ctx(op, opset, attrs, &facts, n_outputs, f)
}

/// The value a test input stands for at run time (Dims evaluated at `batch`).
fn value_of(i: &In, batch: usize) -> Tensor {
    match i {
        In::Rt(t) | In::RtShape(t, _) | In::Const(t) => t.clone(),
        In::Dims(d, scalar) => {
            let v: Vec<i64> = d.iter().map(|d| d.eval(batch).unwrap()).collect();
            if *scalar {
                Tensor::new(v[0], &Device::Cpu).unwrap()
            } else {
                Tensor::new(v.as_slice(), &Device::Cpu).unwrap()
            }
        }
        In::Absent => panic!("kernel asked for an absent input"),
    }
}

/// Build, then run (or take the folded constants); also returns the facts.
pub fn eval_full(
    op: &str,
    opset: i64,
    attrs: Vec<AttributeProto>,
    inputs: &[In],
    n_outputs: usize,
    batch: usize,
) -> Result<(Vec<Tensor>, Vec<Fact>, bool)> {
    match build(op, opset, attrs, inputs, n_outputs)? {
        Built::Folded(facts) => {
            let ts = facts
                .iter()
                .map(|f| match &f.known {
                    Known::Const(t) => t.clone(),
                    Known::Dims(d) => {
                        let v: Vec<i64> = d.iter().map(|d| d.eval(batch).unwrap()).collect();
                        if f.rank() == Some(0) {
                            Tensor::new(v[0], &Device::Cpu).unwrap()
                        } else {
                            Tensor::new(v.as_slice(), &Device::Cpu).unwrap()
                        }
                    }
                    Known::Nothing => panic!("folded output without a value"),
                })
                .collect();
            Ok((ts, facts, true))
        }
        Built::Kernel {
            kernel,
            inputs: idx,
            outputs,
        } => {
            let args: Vec<Tensor> = idx.iter().map(|&i| value_of(&inputs[i], batch)).collect();
            let outs = kernel
                .run(&args, &RunCtx { batch })
                .map_err(|e| crate::Error::tensor("kernel", e))?;
            assert_eq!(
                outs.len(),
                outputs.len(),
                "kernel output count differs from its facts"
            );
            for (o, f) in outs.iter().zip(&outputs) {
                assert_eq!(o.dtype(), f.dtype, "output dtype differs from its fact");
                if let Some(s) = &f.shape {
                    assert_eq!(
                        o.rank(),
                        s.len(),
                        "output rank differs from its fact {s:?}: {:?}",
                        o.dims()
                    );
                    for (d, &n) in s.iter().zip(o.dims()) {
                        if let Some(v) = d.eval(batch) {
                            assert_eq!(v as usize, n, "output shape {:?} vs fact {s:?}", o.dims());
                        }
                    }
                }
            }
            Ok((outs, outputs, false))
        }
    }
}

pub fn eval(op: &str, opset: i64, attrs: Vec<AttributeProto>, inputs: &[In]) -> Tensor {
    eval_full(op, opset, attrs, inputs, 1, 1).unwrap().0.remove(0)
}

pub fn f32s(t: &Tensor) -> Vec<f32> {
    t.to_dtype(DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

pub fn i64s(t: &Tensor) -> Vec<i64> {
    t.to_dtype(DType::I64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

pub use legible_testing::assert_close_slice as assert_close;
