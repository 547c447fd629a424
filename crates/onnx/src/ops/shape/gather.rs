//! Gather: `out = data.shape[:axis] + indices.shape + data.shape[axis+1:]`.
//!
//! Three paths: a constant scalar index is a `narrow` (a view); other
//! constant indices are normalised once and fed to `index_select`; run-time
//! indices into a constant CPU table (an embedding lookup) are gathered row
//! by row on the host, which for a small table is much cheaper than the
//! candle ops; everything else normalises the indices at run time and uses
//! `index_select` on the flattened indices, then reshapes.

use crate::ops::KernelInfo;
use candle_core::{CpuStorage, DType, Device, Storage, StridedBlocks, Tensor, WithDType};
use legible_core::error::kernel_error;

use super::{out_fact, Operands, Src};
use crate::error::Result;
use crate::fact::{Dim, Fact, Known};
use crate::ops::{const_to_i64, normalize_axis, BuildCtx, Built, Kernel, Registry, RunCtx};

pub(super) fn register(r: &mut Registry) {
    r.add("Gather", build_gather);
}

/// Indices known at build time, already normalised against the axis size.
#[derive(Debug)]
enum Fixed {
    Scalar(usize),
    List { flat: Tensor, shape: Vec<usize> },
}

#[derive(Debug)]
struct GatherKernel {
    data: Src,
    indices: Src,
    /// As given; normalised at run time when the data's rank was unknown.
    axis: i64,
    fixed: Option<Fixed>,
    /// `data` is a constant on the CPU and `axis` is 0: gather its rows on
    /// the host.
    host_table: bool,
}

fn out_dims(data: &[usize], axis: usize, idx: &[usize]) -> Vec<usize> {
    let mut v = data[..axis].to_vec();
    v.extend_from_slice(idx);
    v.extend_from_slice(&data[axis + 1..]);
    v
}

fn normalize_index(i: i64, n: usize) -> candle_core::Result<i64> {
    let j = if i < 0 { i + n as i64 } else { i };
    if (0..n as i64).contains(&j) {
        Ok(j)
    } else {
        Err(kernel_error(format!(
            "Gather index {i} is out of range for an axis of size {n}"
        )))
    }
}

/// Rows `idx` of a contiguous `[n, row]` buffer; the indices come in
/// blocks (the contiguous runs of a possibly strided tensor).
fn gather_rows<T: WithDType>(src: &[T], n: usize, blocks: &[&[i64]]) -> candle_core::Result<Vec<T>> {
    let row = src.len().checked_div(n).unwrap_or(0);
    let count: usize = blocks.iter().map(|b| b.len()).sum();
    if row == 0 {
        for &i in blocks.iter().flat_map(|b| b.iter()) {
            normalize_index(i, n)?;
        }
        return Ok(Vec::new());
    }
    // Faster than `extend_from_slice` per row: fixed-size copies into a
    // buffer allocated once.
    let mut out = vec![T::zero(); count * row];
    for (dst, &i) in out
        .chunks_exact_mut(row)
        .zip(blocks.iter().flat_map(|b| b.iter()))
    {
        let j = normalize_index(i, n)? as usize;
        dst.copy_from_slice(&src[j * row..(j + 1) * row]);
    }
    Ok(out)
}

/// Call `f` on the i64 values of a CPU tensor, read in place when it is
/// i64 (contiguous or strided: `Gather(obs, c, axis=1)` hands over a view),
/// copied otherwise.
pub(crate) fn with_host_indices<R>(idx: &Tensor, f: impl FnOnce(&[&[i64]]) -> R) -> candle_core::Result<R> {
    if idx.dtype() == DType::I64 {
        let (storage, _) = idx.storage_and_layout();
        if let Storage::Cpu(CpuStorage::I64(v)) = &*storage {
            let blocks: Vec<&[i64]> = match idx.strided_blocks() {
                StridedBlocks::SingleBlock { start_offset, len } => {
                    vec![&v[start_offset..start_offset + len]]
                }
                StridedBlocks::UniformBlocks {
                    start_offset,
                    block_len,
                    count,
                    src_stride,
                } => (0..count)
                    .map(|i| &v[start_offset + i * src_stride..start_offset + i * src_stride + block_len])
                    .collect(),
                StridedBlocks::MultipleBlocks {
                    block_start_index,
                    block_len,
                } => block_start_index.map(|s| &v[s..s + block_len]).collect(),
            };
            return Ok(f(&blocks));
        }
    }
    let v = idx.to_dtype(DType::I64)?.flatten_all()?.to_vec1::<i64>()?;
    Ok(f(&[v.as_slice()]))
}

/// Rows of a constant CPU table (`axis` 0) picked by host indices, or
/// `None` when the table is not a contiguous CPU tensor of a handled dtype.
fn host_gather(table: &Tensor, idx: &Tensor) -> candle_core::Result<Option<Tensor>> {
    let n = table.dims()[0];
    let mut shape = idx.dims().to_vec();
    shape.extend_from_slice(&table.dims()[1..]);
    let (storage, layout) = table.storage_and_layout();
    let Some((a, b)) = layout.contiguous_offsets() else {
        return Ok(None);
    };
    let cpu = Device::Cpu;
    let t = match &*storage {
        Storage::Cpu(CpuStorage::F32(v)) => with_host_indices(idx, |i| gather_rows(&v[a..b], n, i))?
            .and_then(|out| Tensor::from_vec(out, shape, &cpu))?,
        Storage::Cpu(CpuStorage::F64(v)) => with_host_indices(idx, |i| gather_rows(&v[a..b], n, i))?
            .and_then(|out| Tensor::from_vec(out, shape, &cpu))?,
        Storage::Cpu(CpuStorage::I64(v)) => with_host_indices(idx, |i| gather_rows(&v[a..b], n, i))?
            .and_then(|out| Tensor::from_vec(out, shape, &cpu))?,
        Storage::Cpu(CpuStorage::U8(v)) => with_host_indices(idx, |i| gather_rows(&v[a..b], n, i))?
            .and_then(|out| Tensor::from_vec(out, shape, &cpu))?,
        _ => return Ok(None),
    };
    Ok(Some(t))
}

/// Normalised run-time indices as a host vector (the generic path).
fn normalized_indices(idx: &Tensor, n: usize) -> candle_core::Result<Vec<i64>> {
    with_host_indices(idx, |blocks| {
        blocks
            .iter()
            .flat_map(|b| b.iter())
            .map(|&i| normalize_index(i, n))
            .collect()
    })?
}

impl Kernel for GatherKernel {
    fn run(&self, inputs: &[Tensor], rc: &RunCtx) -> candle_core::Result<Vec<Tensor>> {
        let data = self.data.get(inputs, rc)?;
        let axis = normalize_axis(self.axis, data.rank()).ok_or_else(|| {
            kernel_error(format!(
                "Gather axis {} is out of range for shape {:?}",
                self.axis,
                data.dims()
            ))
        })?;
        match &self.fixed {
            Some(Fixed::Scalar(i)) => return Ok(vec![data.narrow(axis, *i, 1)?.squeeze(axis)?]),
            Some(Fixed::List { flat, shape }) => {
                let out = data.contiguous()?.index_select(flat, axis)?;
                return Ok(vec![out.reshape(out_dims(data.dims(), axis, shape))?]);
            }
            None => {}
        }
        let idx = self.indices.get(inputs, rc)?;
        if self.host_table && idx.device().is_cpu() {
            if let Some(t) = host_gather(&data, &idx)? {
                return Ok(vec![t]);
            }
        }
        let n = data.dims()[axis];
        let flat = if idx.device().is_cpu() {
            let v = normalized_indices(&idx, n)?;
            let len = v.len();
            Tensor::from_vec(v, len, data.device())?
        } else {
            let flat = idx.flatten_all()?.to_dtype(DType::I64)?;
            let wrapped = flat.broadcast_add(&Tensor::new(n as i64, flat.device())?)?;
            flat.lt(0f64)?.where_cond(&wrapped, &flat)?
        };
        let out = data.contiguous()?.index_select(&flat, axis)?;
        Ok(vec![out.reshape(out_dims(data.dims(), axis, idx.dims()))?])
    }

    fn label(&self) -> String {
        match (&self.fixed, self.host_table) {
            (Some(Fixed::Scalar(i)), _) => format!("Gather(axis={}, index={i})", self.axis),
            (_, true) => format!("Gather(axis={}, table)", self.axis),
            _ => format!("Gather(axis={})", self.axis),
        }
    }

    fn info(&self) -> KernelInfo {
        KernelInfo {
            embedding_table: self.embedding_table(),
            ..KernelInfo::default()
        }
    }
}

impl GatherKernel {
    pub(crate) fn embedding_table(&self) -> Option<Tensor> {
        match (&self.data, &self.indices, &self.fixed) {
            (Src::Const(t), Src::Input(0), None)
                if self.host_table && t.rank() == 2 && t.dtype() == DType::F32 =>
            {
                Some(t.clone())
            }
            _ => None,
        }
    }
}

fn build_gather(ctx: &BuildCtx) -> Result<Built> {
    let data = ctx.input(0)?;
    let indices = ctx.input(1)?;
    if !super::is_int(indices.dtype) {
        return Err(ctx.err(format!("indices must be integers, got {:?}", indices.dtype)));
    }
    let axis_attr = ctx.attrs.int_or("axis", 0)?;
    let axis = match data.rank() {
        Some(0) => return Err(ctx.err("data must have rank >= 1, got a scalar")),
        Some(r) => Some(ctx.axis(axis_attr, r)?),
        None => None,
    };
    let axis_dim = match (&data.shape, axis) {
        (Some(s), Some(a)) => Some(s[a]),
        _ => None,
    };
    // Constant indices, normalised and checked now when the axis size is known.
    let const_idx = match indices.as_const() {
        Some(t) => {
            let v = const_to_i64(t).map_err(|e| ctx.err(format!("indices: {e}")))?;
            let v = match axis_dim.and_then(|d| d.as_known()) {
                Some(n) => v
                    .iter()
                    .map(|&i| normalize_index(i, n as usize))
                    .collect::<candle_core::Result<Vec<_>>>()
                    .map_err(|e| ctx.err(format!("{e} (data {})", data.shape_string())))?,
                None => v,
            };
            Some((v, t.dims().to_vec()))
        }
        None => None,
    };

    // Shape arithmetic: picking entries of a dims vector.
    if let (Known::Dims(dims), Some((idx, idx_shape))) = (&data.known, &const_idx) {
        if idx_shape.len() <= 1 {
            let picked: Vec<Dim> = idx
                .iter()
                .map(|&i| {
                    let j = if i < 0 { i + dims.len() as i64 } else { i };
                    usize::try_from(j)
                        .ok()
                        .and_then(|j| dims.get(j).copied())
                        .ok_or_else(|| {
                            ctx.err(format!(
                                "index {i} is out of range for a shape value of {} dims",
                                dims.len()
                            ))
                        })
                })
                .collect::<Result<_>>()?;
            return Ok(Built::Folded(vec![Fact::dims(picked, idx_shape.is_empty())]));
        }
    }

    let out_shape = match (&data.shape, axis, &indices.shape) {
        (Some(s), Some(a), Some(q)) => {
            let mut v = s[..a].to_vec();
            v.extend_from_slice(q);
            v.extend_from_slice(&s[a + 1..]);
            Some(v)
        }
        _ => None,
    };

    let fixed = match &const_idx {
        Some((v, shape)) if v.iter().all(|&i| i >= 0) => Some(if shape.is_empty() {
            Fixed::Scalar(v[0] as usize)
        } else {
            let flat = Tensor::new(v.as_slice(), ctx.device).map_err(|e| ctx.err(e.to_string()))?;
            Fixed::List {
                flat,
                shape: shape.clone(),
            }
        }),
        _ => None,
    };
    let mut ops = Operands::default();
    let data_src = ops.take(ctx, 0)?;
    let idx_src = ops.take(ctx, 1)?;
    let host_table = fixed.is_none() && axis == Some(0) && data.as_const().is_some() && ctx.device.is_cpu();
    let kernel = GatherKernel {
        data: data_src,
        indices: idx_src,
        axis: axis_attr,
        fixed,
        host_table,
    };
    Ok(Built::kernel(
        kernel,
        ops.runtime,
        vec![out_fact(data.dtype, out_shape)],
    ))
}
