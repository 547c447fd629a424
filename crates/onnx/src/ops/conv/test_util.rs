//! Test helpers for the conv family: build nodes with a BuildCtx, run
//! kernels, random data; comparisons from `legible-testing`.

use candle_core::{DType, Device, Tensor};
use candle_onnx::onnx::{attribute_proto::AttributeType, AttributeProto};

use crate::error::Result;
use crate::fact::{Dim, Fact};
use crate::ops::{BuildCtx, Built, Kernel, Registry, RunCtx};

pub fn ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Ints as i32,
        ints: v.to_vec(),
        ..Default::default()
    }
}

pub fn int(name: &str, i: i64) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Int as i32,
        i,
        ..Default::default()
    }
}

pub fn float(name: &str, f: f32) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::Float as i32,
        f,
        ..Default::default()
    }
}

pub fn string(name: &str, s: &str) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: AttributeType::String as i32,
        s: s.as_bytes().to_vec(),
        ..Default::default()
    }
}

pub fn tensor(v: &[f32], dims: &[usize]) -> Tensor {
    Tensor::from_vec(v.to_vec(), dims, &Device::Cpu).unwrap()
}

/// 0, 1, 2, ... as f32 with the given shape.
pub fn iota(dims: &[usize]) -> Tensor {
    let n: usize = dims.iter().product();
    tensor(&(0..n).map(|v| v as f32).collect::<Vec<_>>(), dims)
}

/// Deterministic pseudo-random values in [-1, 1).
pub fn random(dims: &[usize], seed: u64) -> Tensor {
    let n: usize = dims.iter().product();
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let v: Vec<f32> = (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect();
    tensor(&v, dims)
}

pub fn known(dims: &[usize]) -> Vec<Dim> {
    dims.iter().map(|&d| Dim::known(d as i64)).collect()
}

/// A run-time input fact for `t`.
pub fn rt(t: &Tensor) -> Option<Fact> {
    Some(Fact::new(t.dtype(), known(t.dims())))
}

pub fn cst(t: &Tensor) -> Option<Fact> {
    Some(Fact::constant(t.clone()))
}

/// Call `f` with a BuildCtx for `op`.
pub fn with_ctx<R>(
    op: &str,
    opset: i64,
    attrs: Vec<AttributeProto>,
    inputs: &[Option<Fact>],
    n_outputs: usize,
    f: impl FnOnce(&BuildCtx) -> R,
) -> R {
    crate::ops::with_test_ctx(op, opset, attrs, inputs, n_outputs, f)
}

/// Build `op` through the standard registry.
pub fn build_node(
    op: &str,
    opset: i64,
    attrs: Vec<AttributeProto>,
    inputs: &[Option<Fact>],
) -> Result<Built> {
    let reg = Registry::standard();
    let f = reg
        .get("", op)
        .unwrap_or_else(|| panic!("{op} is not registered"));
    with_ctx(op, opset, attrs, inputs, 1, f)
}

/// Run a built kernel on the node's inputs (all of them, in node order;
/// the kernel gets the ones it asked for). Returns outputs and their facts.
pub fn run(built: &Built, all: &[Tensor]) -> (Vec<Tensor>, Vec<Fact>) {
    match built {
        Built::Kernel {
            kernel,
            inputs,
            outputs,
        } => {
            let ins: Vec<Tensor> = inputs.iter().map(|&i| all[i].clone()).collect();
            (
                kernel
                    .run(
                        &ins,
                        &RunCtx {
                            batch: all[0].dim(0).unwrap_or(1),
                        },
                    )
                    .unwrap(),
                outputs.clone(),
            )
        }
        Built::Folded(_) => panic!("unexpectedly folded"),
    }
}

pub fn run_kernel(k: &dyn Kernel, ins: &[Tensor]) -> Tensor {
    k.run(
        ins,
        &RunCtx {
            batch: ins[0].dim(0).unwrap_or(1),
        },
    )
    .unwrap()
    .remove(0)
}

pub fn run1(k: &dyn Kernel, x: &Tensor) -> Tensor {
    run_kernel(k, std::slice::from_ref(x))
}

pub fn values(t: &Tensor) -> Vec<f32> {
    t.to_dtype(DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

// The comparisons are the workspace's (`legible-testing`, a dev-dependency:
// crates above take `max_abs_diff` from it directly).
#[cfg(test)]
pub use legible_testing::{assert_close, max_abs_diff};

#[cfg(test)]
pub fn assert_values(got: &Tensor, dims: &[usize], want: &[f32]) {
    assert_close(got, &tensor(want, dims), 1e-5, "values");
}
