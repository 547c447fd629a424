//! From a strided view into a storage to contiguous bytes, and float casts.

use half::{bf16, f16};
use safetensors::Dtype;

use super::value::TensorRef;

/// A tensor with its data laid out contiguously (row-major), little-endian.
#[derive(Debug, Clone, PartialEq)]
pub struct RawTensor {
    /// Its dotted name in the state dict (`network.0.weight`).
    pub name: String,
    /// The element type, as safetensors names it.
    pub dtype: Dtype,
    /// Dims, outermost first; empty for a 0-d scalar.
    pub shape: Vec<usize>,
    /// `numel() * dtype size` bytes.
    pub data: Vec<u8>,
}

impl RawTensor {
    /// Elements: the product of `shape` (1 for a scalar).
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// Bytes per element (1 for bool).
pub(crate) fn elem_size(dtype: Dtype) -> usize {
    dtype.bitsize() / 8
}

/// The lowest storage element count that holds the view, checked against
/// overflow: `offset + sum((size - 1) * stride) + 1`, or 0 when empty.
pub(crate) fn extent(t: &TensorRef) -> Option<usize> {
    if t.shape.contains(&0) {
        return Some(0);
    }
    let mut last = t.offset;
    for (&d, &s) in t.shape.iter().zip(&t.stride) {
        last = last.checked_add((d - 1).checked_mul(s)?)?;
    }
    last.checked_add(1)
}

/// Copy the view `t` out of `storage` (the storage's bytes, at least
/// [`extent`] elements) into row-major order. Handles any strides: a
/// transposed weight, a slice of a shared storage, a broadcast (stride 0).
pub(crate) fn gather(t: &TensorRef, storage: &[u8]) -> Vec<u8> {
    let es = elem_size(t.dtype);
    let numel: usize = t.shape.iter().product();
    if numel == 0 {
        return Vec::new();
    }
    let rank = t.shape.len();
    // Row-major strides of the output: contiguous views are one copy.
    let mut contiguous = true;
    let mut expect = 1;
    for i in (0..rank).rev() {
        if t.shape[i] != 1 && t.stride[i] != expect {
            contiguous = false;
        }
        expect *= t.shape[i];
    }
    if contiguous {
        return storage[t.offset * es..(t.offset + numel) * es].to_vec();
    }
    let mut out = Vec::with_capacity(numel * es);
    // Innermost run: a row of the last axis when it is unit-stride.
    let (inner, inner_len) = if rank > 0 && t.stride[rank - 1] == 1 {
        (rank - 1, t.shape[rank - 1])
    } else {
        (rank, 1)
    };
    let mut index = vec![0usize; inner];
    loop {
        let at = t.offset + index.iter().zip(&t.stride).map(|(i, s)| i * s).sum::<usize>();
        out.extend_from_slice(&storage[at * es..(at + inner_len) * es]);
        // Next index over the outer axes, last fastest.
        let mut axis = inner;
        loop {
            if axis == 0 {
                return out;
            }
            axis -= 1;
            index[axis] += 1;
            if index[axis] < t.shape[axis] {
                break;
            }
            index[axis] = 0;
        }
    }
}

/// F16, BF16, F32 or F64: the dtypes [`cast`] converts.
pub(crate) fn is_float(dtype: Dtype) -> bool {
    matches!(dtype, Dtype::F16 | Dtype::BF16 | Dtype::F32 | Dtype::F64)
}

fn decode(dtype: Dtype, b: &[u8]) -> f64 {
    match dtype {
        Dtype::F16 => f16::from_le_bytes([b[0], b[1]]).to_f64(),
        Dtype::BF16 => bf16::from_le_bytes([b[0], b[1]]).to_f64(),
        Dtype::F32 => f32::from_le_bytes(b.try_into().unwrap()) as f64,
        _ => f64::from_le_bytes(b.try_into().unwrap()),
    }
}

/// Cast a float tensor to another float dtype (round to nearest even, as
/// PyTorch's `.to()`); anything else is returned as is.
pub(crate) fn cast(t: RawTensor, to: Dtype) -> RawTensor {
    if t.dtype == to || !is_float(t.dtype) || !is_float(to) {
        return t;
    }
    let from = t.dtype;
    let mut data = Vec::with_capacity(t.numel() * elem_size(to));
    for b in t.data.chunks_exact(elem_size(from)) {
        // f16 and bf16 widen exactly; from f32 go through f32 so that
        // rounding to 16 bits happens once.
        match to {
            Dtype::F64 => data.extend_from_slice(&decode(from, b).to_le_bytes()),
            Dtype::F32 => data.extend_from_slice(&(decode(from, b) as f32).to_le_bytes()),
            Dtype::F16 if from == Dtype::F64 => {
                data.extend_from_slice(&f16::from_f64(decode(from, b)).to_le_bytes())
            }
            Dtype::F16 => data.extend_from_slice(&f16::from_f32(decode(from, b) as f32).to_le_bytes()),
            _ if from == Dtype::F64 => data.extend_from_slice(&bf16::from_f64(decode(from, b)).to_le_bytes()),
            _ => data.extend_from_slice(&bf16::from_f32(decode(from, b) as f32).to_le_bytes()),
        }
    }
    RawTensor { data, dtype: to, ..t }
}

/// `f32`, `float16`, `bf16`, ...: the float dtypes `--dtype` accepts.
pub fn parse_float_dtype(s: &str) -> Option<Dtype> {
    Some(match s.to_ascii_lowercase().as_str() {
        "f32" | "float32" | "float" => Dtype::F32,
        "f16" | "float16" | "half" => Dtype::F16,
        "bf16" | "bfloat16" => Dtype::BF16,
        "f64" | "float64" | "double" => Dtype::F64,
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view(shape: &[usize], stride: &[usize], offset: usize) -> TensorRef {
        TensorRef {
            storage: "0".into(),
            dtype: Dtype::U8,
            storage_numel: 64,
            offset,
            shape: shape.to_vec(),
            stride: stride.to_vec(),
        }
    }

    #[test]
    fn gathers_transposed_sliced_and_broadcast_views() {
        let s: Vec<u8> = (0..64).collect();
        // [[0,1,2],[3,4,5]] transposed: [[0,3],[1,4],[2,5]]
        assert_eq!(gather(&view(&[3, 2], &[1, 3], 0), &s), vec![0, 3, 1, 4, 2, 5]);
        // Every second column of a 2x4 at offset 8.
        assert_eq!(gather(&view(&[2, 2], &[4, 2], 8), &s), vec![8, 10, 12, 14]);
        // A row broadcast to 3 rows.
        assert_eq!(gather(&view(&[3, 2], &[0, 1], 5), &s), vec![5, 6, 5, 6, 5, 6]);
        // A scalar and an empty tensor.
        assert_eq!(gather(&view(&[], &[], 7), &s), vec![7]);
        assert!(gather(&view(&[0, 3], &[3, 1], 0), &s).is_empty());
        assert_eq!(extent(&view(&[3, 2], &[1, 3], 0)), Some(6));
        assert_eq!(extent(&view(&[usize::MAX, 2], &[usize::MAX, 1], 0)), None);
    }

    #[test]
    fn casts_round_to_nearest_even() {
        let t = RawTensor {
            name: "x".into(),
            dtype: Dtype::F32,
            shape: vec![2],
            data: [1.0f32 + f32::EPSILON, -2.5]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
        };
        let h = cast(t.clone(), Dtype::F16);
        assert_eq!(
            h.data,
            [f16::from_f32(1.0), f16::from_f32(-2.5)]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect::<Vec<_>>()
        );
        let back = cast(h, Dtype::F32);
        assert_eq!(back.data[4..], (-2.5f32).to_le_bytes());
    }
}
