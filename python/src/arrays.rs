//! numpy arrays in and out. States are read in place (a C-contiguous array
//! of the set's dtype is borrowed, never copied or cast); anything else is a
//! `TypeError` / `ValueError` that names the expected dtype and shape.

use candle_core::{DType, Tensor};
use numpy::{
    Element, IntoPyArray, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::prelude::*;

use crate::errors::{LegibleTypeError, LegibleValueError};

/// numpy's name for a dtype the engine reads.
pub fn dtype_name(d: DType) -> &'static str {
    match d {
        DType::F32 => "float32",
        DType::F64 => "float64",
        DType::I64 => "int64",
        DType::U32 => "uint32",
        DType::U8 => "uint8",
        DType::F16 => "float16",
        DType::BF16 => "bfloat16",
        _ => "unsupported",
    }
}

/// `[B, d1, ...]` for printing.
pub fn shape_text(batch: Option<&str>, dims: &[usize]) -> String {
    let mut parts: Vec<String> = batch.iter().map(|b| b.to_string()).collect();
    parts.extend(dims.iter().map(|d| d.to_string()));
    format!("[{}]", parts.join(", "))
}

/// A borrowed, C-contiguous array of one of the dtypes states come in.
pub enum Borrowed<'py> {
    F32(PyReadonlyArrayDyn<'py, f32>),
    I64(PyReadonlyArrayDyn<'py, i64>),
}

impl Borrowed<'_> {
    pub fn dims(&self) -> Vec<usize> {
        match self {
            Borrowed::F32(a) => a.shape().to_vec(),
            Borrowed::I64(a) => a.shape().to_vec(),
        }
    }
}

/// Borrow `obj` as an array of `dtype` (f32 or i64), C-contiguous, without
/// a copy. `what` names the argument in errors.
pub fn borrow<'py>(obj: &Bound<'py, PyAny>, dtype: DType, what: &str) -> PyResult<Borrowed<'py>> {
    match dtype {
        DType::F32 => Ok(Borrowed::F32(borrow_as(obj, dtype, what)?)),
        DType::I64 => Ok(Borrowed::I64(borrow_as(obj, dtype, what)?)),
        other => Err(LegibleTypeError::new_err(format!(
            "the model takes {other:?} inputs, which the Python package cannot pass yet"
        ))),
    }
}

/// Borrow `obj` as a C-contiguous numpy array of element type `T` (numpy's
/// `dtype`), without a copy or a cast. `what` names the argument in errors.
pub fn borrow_as<'py, T: Element>(
    obj: &Bound<'py, PyAny>,
    dtype: DType,
    what: &str,
) -> PyResult<PyReadonlyArrayDyn<'py, T>> {
    let Ok(arr) = obj.cast::<PyUntypedArray>() else {
        let ty = obj
            .get_type()
            .name()
            .map(|n| n.to_string())
            .unwrap_or_else(|_| "?".into());
        return Err(LegibleTypeError::new_err(format!(
            "{what} must be a numpy.ndarray of dtype {}, got {ty} (use np.asarray({what}, dtype=np.{}))",
            dtype_name(dtype),
            dtype_name(dtype)
        )));
    };
    if !arr.is_c_contiguous() {
        return Err(LegibleValueError::new_err(format!(
            "{what} must be C-contiguous (shape {:?}, strides {:?}); pass np.ascontiguousarray({what})",
            arr.shape(),
            arr.strides()
        )));
    }
    let wrong = || {
        let got = arr.dtype().to_string();
        LegibleTypeError::new_err(format!(
            "{what} must have dtype {} (the model's), got {got}; legible never casts silently: \
             convert with {what}.astype(np.{}) if the conversion is exact for your data",
            dtype_name(dtype),
            dtype_name(dtype)
        ))
    };
    Ok(obj.cast::<PyArrayDyn<T>>().map_err(|_| wrong())?.readonly())
}

/// The values of a [`Borrowed`] array, which can cross into an engine call
/// made without the GIL.
#[derive(Clone, Copy)]
pub enum HostView<'a> {
    F32(&'a [f32]),
    I64(&'a [i64]),
}

impl Borrowed<'_> {
    /// The values in place.
    pub fn view(&self) -> PyResult<HostView<'_>> {
        Ok(match self {
            Borrowed::F32(a) => HostView::F32(slice(a)?),
            Borrowed::I64(a) => HostView::I64(slice(a)?),
        })
    }
}

/// The array as a candle tensor (one copy: candle owns its storage).
pub fn to_tensor(a: &Borrowed<'_>) -> PyResult<Tensor> {
    let dims = a.dims();
    let t = match a {
        Borrowed::F32(x) => Tensor::from_slice(slice(x)?, dims, &candle_core::Device::Cpu),
        Borrowed::I64(x) => Tensor::from_slice(slice(x)?, dims, &candle_core::Device::Cpu),
    };
    t.map_err(|e| LegibleValueError::new_err(format!("input: {e}")))
}

/// The array's values in place.
pub fn slice<'a, T: Element>(a: &'a PyReadonlyArrayDyn<'_, T>) -> PyResult<&'a [T]> {
    a.as_slice()
        .map_err(|e| LegibleValueError::new_err(format!("input is not contiguous: {e}")))
}

/// A `Vec` as a numpy array of shape `dims` (moved, not copied).
pub fn array<'py, T: Element>(py: Python<'py>, v: Vec<T>, dims: &[usize]) -> PyResult<Bound<'py, PyAny>> {
    Ok(v.into_pyarray(py).reshape(dims.to_vec())?.into_any())
}

/// Q-values `[B, C, A]` (the engine's order) as `[C, B, A]` (the Python
/// API's: `q[c]` is policy c's).
pub fn policy_major(q: &[f32], (b, c, a): (usize, usize, usize)) -> Vec<f32> {
    let mut out = Vec::with_capacity(q.len());
    for pi in 0..c {
        for row in 0..b {
            out.extend_from_slice(&q[(row * c + pi) * a..][..a]);
        }
    }
    out
}

/// A tensor's values on the host, converted to f32.
pub fn tensor_f32(t: &Tensor) -> legible_policy::Result<Vec<f32>> {
    legible_core::engine::host::to_f32_vec(t).map_err(|e| legible_policy::Error::tensor("output", e))
}

/// A tensor as a numpy array of its own dtype (f32 or i64; others as f32).
pub fn tensor_array<'py>(py: Python<'py>, t: &Tensor) -> PyResult<Bound<'py, PyAny>> {
    let dims = t.dims().to_vec();
    let flat = t
        .flatten_all()
        .map_err(|e| LegibleValueError::new_err(e.to_string()))?;
    match t.dtype() {
        DType::I64 => {
            let v = flat
                .to_vec1::<i64>()
                .map_err(|e| LegibleValueError::new_err(e.to_string()))?;
            array(py, v, &dims)
        }
        _ => {
            let v = tensor_f32(t).map_err(crate::errors::to_py)?;
            array(py, v, &dims)
        }
    }
}
