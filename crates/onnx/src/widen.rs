//! Half-precision models computed in f32.
//!
//! A model exported after `model.half()` (or with bf16 weights) declares
//! float16 inputs, initializers, constants and casts. The engine's kernels
//! run f32, so the checked graph widens all of them once at load: every
//! f16/bf16 initializer and constant becomes f32, `Cast(to = FLOAT16 /
//! BFLOAT16)` becomes `Cast(to = FLOAT)`, and a half-precision graph input
//! is declared f32 while still accepting f16/bf16 arrays (converted on the
//! way in, `Plan::run`). Outputs come out f32. Widening is exact (every
//! f16 and bf16 value is an f32), and the arithmetic is then at least as
//! precise as the file's.

use candle_core::{DType, Device, Tensor};
use candle_onnx::onnx::{tensor_proto::DataType, AttributeProto, TensorProto};

use super::tensor_proto::{self, ExternalData};
use crate::error::{Error, Result};

/// Whether `dtype` is one of the half-precision types widened at load.
pub fn is_half(dtype: DType) -> bool {
    matches!(dtype, DType::F16 | DType::BF16)
}

/// `t` as f32 if it is f16 or bf16, else unchanged.
pub fn tensor(t: Tensor, what: &str) -> Result<Tensor> {
    if !is_half(t.dtype()) {
        return Ok(t);
    }
    t.to_dtype(DType::F32)
        .map_err(|e| Error::tensor(format!("widening {what} to f32"), e))
}

/// Rewrite a node's half-precision attributes to f32; whether any changed.
pub fn attributes(
    op_type: &str,
    attrs: &mut [AttributeProto],
    external: &mut ExternalData,
    device: &Device,
) -> Result<bool> {
    let half = |t: i32| t == DataType::Float16 as i32 || t == DataType::Bfloat16 as i32;
    let mut changed = false;
    for a in attrs.iter_mut() {
        match (op_type, a.name.as_str()) {
            ("Cast", "to") if half(a.i as i32) => {
                a.i = DataType::Float as i64;
                changed = true;
            }
            ("Constant" | "ConstantOfShape", "value") => {
                if let Some(t) = a.t.as_mut().filter(|t| half(t.data_type)) {
                    *t = widened_proto(t, external, device)?;
                    changed = true;
                }
            }
            _ => {}
        }
    }
    Ok(changed)
}

/// A float16/bfloat16 tensor proto as a float one with the same values.
fn widened_proto(t: &TensorProto, external: &mut ExternalData, device: &Device) -> Result<TensorProto> {
    let wide = tensor(tensor_proto::to_tensor(t, external, device)?, &t.name)?;
    let float_data = wide
        .flatten_all()
        .and_then(|v| v.to_vec1::<f32>())
        .map_err(|e| Error::tensor(format!("reading constant '{}'", t.name), e))?;
    Ok(TensorProto {
        name: t.name.clone(),
        dims: t.dims.clone(),
        data_type: DataType::Float as i32,
        float_data,
        ..Default::default()
    })
}
