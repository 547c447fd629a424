//! Converting ONNX `TensorProto`s (initializers, `Constant` values, tensor
//! attributes) into candle tensors, once, at load time. Weights stored as
//! external data (PyTorch's dynamo exporter writes them to `NAME.onnx.data`)
//! are resolved next to the model file.

use std::path::{Component, Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_onnx::onnx::{tensor_proto::DataType, TensorProto};

use crate::error::{Error, Result};

/// Where external data is looked up: the model's folder, resolved once.
/// Every location must resolve (symlinks followed) to a regular file inside
/// it, and only the `offset..offset + length` a tensor names is read, after
/// checking it against the file's size and the memory limit.
#[derive(Default)]
pub struct ExternalData {
    base_dir: PathBuf,
    /// `base_dir` with its symlinks resolved, on first use.
    real_base: Option<PathBuf>,
}

impl ExternalData {
    /// Locations resolve against `base_dir`, the model's folder.
    pub fn new(base_dir: &Path) -> Self {
        Self {
            base_dir: base_dir.to_path_buf(),
            real_base: None,
        }
    }

    fn bytes(&mut self, tensor: &TensorProto) -> Result<Vec<u8>> {
        let name = &tensor.name;
        let mut location = None;
        let mut offset = 0u64;
        let mut length = None;
        for entry in &tensor.external_data {
            match entry.key.as_str() {
                "location" => location = Some(entry.value.clone()),
                "offset" => offset = parse_u64(name, "offset", &entry.value)?,
                "length" => length = Some(parse_u64(name, "length", &entry.value)?),
                _ => {}
            }
        }
        let location =
            location.ok_or_else(|| Error::initializer(name, "external data without a location"))?;
        let path = self.resolve(name, &location)?;
        legible_core::files::read_range(&path, offset, length, &format!("initializer '{name}'")).map_err(
            |e| match e {
                legible_core::Error::Argument { reason, .. } => {
                    Error::initializer(name, format!("external data {reason}"))
                }
                legible_core::Error::Io { source, .. } => Error::initializer(
                    name,
                    format!("cannot read external data file {}: {source}", path.display()),
                ),
                other => other.into(),
            },
        )
    }

    /// The real path of `location`, refused unless it lies inside the
    /// model's real folder: the spec resolves locations relative to it, and
    /// a symlink (or a symlinked folder on the way) must not lead out.
    fn resolve(&mut self, name: &str, location: &str) -> Result<PathBuf> {
        let outside = || {
            Error::initializer(
                name,
                format!(
                    "external data location '{location}' must be a relative path inside the model's folder"
                ),
            )
        };
        let rel = Path::new(location);
        if location.is_empty()
            || rel.is_absolute()
            || rel
                .components()
                .any(|c| !matches!(c, Component::Normal(_) | Component::CurDir))
        {
            return Err(outside());
        }
        let cannot = |what: &Path, e: std::io::Error| {
            Error::initializer(
                name,
                format!("cannot read external data file {}: {e}", what.display()),
            )
        };
        if self.real_base.is_none() {
            let base = if self.base_dir.as_os_str().is_empty() {
                Path::new(".")
            } else {
                &self.base_dir
            };
            self.real_base = Some(base.canonicalize().map_err(|e| cannot(base, e))?);
        }
        let base = self.real_base.as_ref().expect("set above");
        let joined = self.base_dir.join(rel);
        let real = joined.canonicalize().map_err(|e| cannot(&joined, e))?;
        if !real.starts_with(base) {
            return Err(Error::initializer(
                name,
                format!(
                    "external data location '{location}' resolves to {}, outside the model's folder {}",
                    real.display(),
                    base.display()
                ),
            ));
        }
        Ok(real)
    }
}

fn parse_u64(name: &str, key: &str, value: &str) -> Result<u64> {
    value
        .parse()
        .map_err(|_| Error::initializer(name, format!("external data {key} '{value}' is not a number")))
}

/// The candle dtype an ONNX element type is held in. Narrow integer types
/// widen to i64 (shape and index arithmetic is done in i64 anyway); bool is u8.
pub fn candle_dtype(elem_type: i32) -> Option<DType> {
    let dt = DataType::try_from(elem_type).ok()?;
    Some(match dt {
        DataType::Float => DType::F32,
        DataType::Double => DType::F64,
        DataType::Float16 => DType::F16,
        DataType::Bfloat16 => DType::BF16,
        DataType::Int64
        | DataType::Int32
        | DataType::Int16
        | DataType::Int8
        | DataType::Uint16
        | DataType::Uint32
        | DataType::Uint64 => DType::I64,
        DataType::Uint8 | DataType::Bool => DType::U8,
        _ => return None,
    })
}

/// An ONNX element type's name as the spec writes it (`FLOAT16`), or
/// `unknown(N)`, for messages.
pub fn elem_type_name(elem_type: i32) -> String {
    DataType::try_from(elem_type)
        .map(|d| d.as_str_name().to_string())
        .unwrap_or_else(|_| format!("unknown({elem_type})"))
}

/// Convert one tensor proto into a candle tensor on `device`.
pub fn to_tensor(tensor: &TensorProto, external: &mut ExternalData, device: &Device) -> Result<Tensor> {
    let name = tensor.name.as_str();
    if let Some(d) = tensor.dims.iter().find(|&&d| d < 0) {
        return Err(Error::initializer(
            name,
            format!("negative dimension {d} in {:?}", tensor.dims),
        ));
    }
    let dtype = DataType::try_from(tensor.data_type)
        .map_err(|_| Error::initializer(name, format!("unknown element type {}", tensor.data_type)))?;
    // Checked before anything is allocated: the count must not wrap, and
    // the tensor (in the dtype it is held in) must fit the memory limit.
    let held = candle_dtype(tensor.data_type).map_or(8, |d| d.size_in_bytes());
    let (dims, count) =
        legible_core::limits::check_dims(&format!("initializer '{name}'"), &tensor.dims, held)?;
    let external_bytes;
    let raw: &[u8] = if tensor.data_location == 1 || !tensor.external_data.is_empty() {
        external_bytes = external.bytes(tensor)?;
        &external_bytes
    } else {
        &tensor.raw_data
    };
    let from_raw = !raw.is_empty() || (count == 0);
    let t = match dtype {
        DataType::Float => build(
            name,
            &dims,
            count,
            from_raw,
            raw,
            &tensor.float_data,
            f32::from_le_bytes,
        )?,
        DataType::Double => build(
            name,
            &dims,
            count,
            from_raw,
            raw,
            &tensor.double_data,
            f64::from_le_bytes,
        )?,
        DataType::Int64 => build(
            name,
            &dims,
            count,
            from_raw,
            raw,
            &tensor.int64_data,
            i64::from_le_bytes,
        )?,
        DataType::Int32 => widen(
            name,
            &dims,
            count,
            from_raw,
            raw,
            &tensor.int32_data,
            |b: [u8; 4]| i32::from_le_bytes(b) as i64,
        )?,
        DataType::Int16 => widen(
            name,
            &dims,
            count,
            from_raw,
            raw,
            &tensor.int32_data,
            |b: [u8; 2]| i16::from_le_bytes(b) as i64,
        )?,
        DataType::Uint16 => widen(
            name,
            &dims,
            count,
            from_raw,
            raw,
            &tensor.int32_data,
            |b: [u8; 2]| u16::from_le_bytes(b) as i64,
        )?,
        DataType::Int8 => widen(
            name,
            &dims,
            count,
            from_raw,
            raw,
            &tensor.int32_data,
            |b: [u8; 1]| b[0] as i8 as i64,
        )?,
        DataType::Uint32 => {
            let v: Vec<i64> = if from_raw {
                decode(name, count, raw, |b: [u8; 4]| u32::from_le_bytes(b) as i64)?
            } else {
                check_len(name, count, tensor.uint64_data.len())?;
                tensor.uint64_data.iter().map(|&x| x as i64).collect()
            };
            Tensor::from_vec(v, dims.as_slice(), &Device::Cpu)
        }
        DataType::Uint64 => {
            let v: Vec<i64> = if from_raw {
                decode(name, count, raw, |b: [u8; 8]| u64::from_le_bytes(b) as i64)?
            } else {
                check_len(name, count, tensor.uint64_data.len())?;
                tensor.uint64_data.iter().map(|&x| x as i64).collect()
            };
            Tensor::from_vec(v, dims.as_slice(), &Device::Cpu)
        }
        DataType::Uint8 | DataType::Bool => {
            let v: Vec<u8> = if from_raw {
                check_len(name, count, raw.len())?;
                raw.to_vec()
            } else {
                check_len(name, count, tensor.int32_data.len())?;
                tensor.int32_data.iter().map(|&x| x as u8).collect()
            };
            Tensor::from_vec(v, dims.as_slice(), &Device::Cpu)
        }
        DataType::Float16 => {
            let v: Vec<half::f16> = if from_raw {
                decode(name, count, raw, |b: [u8; 2]| half::f16::from_le_bytes(b))?
            } else {
                check_len(name, count, tensor.int32_data.len())?;
                tensor
                    .int32_data
                    .iter()
                    .map(|&x| half::f16::from_bits(x as u16))
                    .collect()
            };
            Tensor::from_vec(v, dims.as_slice(), &Device::Cpu)
        }
        DataType::Bfloat16 => {
            let v: Vec<half::bf16> = if from_raw {
                decode(name, count, raw, |b: [u8; 2]| half::bf16::from_le_bytes(b))?
            } else {
                check_len(name, count, tensor.int32_data.len())?;
                tensor
                    .int32_data
                    .iter()
                    .map(|&x| half::bf16::from_bits(x as u16))
                    .collect()
            };
            Tensor::from_vec(v, dims.as_slice(), &Device::Cpu)
        }
        other => {
            return Err(Error::initializer(
                name,
                format!("element type {} is not supported", other.as_str_name()),
            ));
        }
    }
    .map_err(|e| Error::initializer(name, e.to_string()))?;
    t.to_device(device)
        .map_err(|e| Error::initializer(name, e.to_string()))
}

fn check_len(name: &str, want: usize, got: usize) -> Result<()> {
    if want == got {
        Ok(())
    } else {
        Err(Error::initializer(
            name,
            format!("holds {got} values but its shape needs {want}"),
        ))
    }
}

fn decode<T, const N: usize>(
    name: &str,
    count: usize,
    raw: &[u8],
    f: impl Fn([u8; N]) -> T,
) -> Result<Vec<T>> {
    if count.checked_mul(N) != Some(raw.len()) {
        return Err(Error::initializer(
            name,
            format!(
                "holds {} bytes but its shape needs {} ({count} values of {N} bytes)",
                raw.len(),
                count.saturating_mul(N)
            ),
        ));
    }
    Ok(raw
        .chunks_exact(N)
        .map(|c| f(c.try_into().expect("chunks_exact yields N bytes")))
        .collect())
}

fn build<T: candle_core::WithDType + Copy, const N: usize>(
    name: &str,
    dims: &[usize],
    count: usize,
    from_raw: bool,
    raw: &[u8],
    typed: &[T],
    f: impl Fn([u8; N]) -> T,
) -> Result<candle_core::Result<Tensor>> {
    let v = if from_raw {
        decode(name, count, raw, f)?
    } else {
        check_len(name, count, typed.len())?;
        typed.to_vec()
    };
    Ok(Tensor::from_vec(v, dims, &Device::Cpu))
}

fn widen<const N: usize>(
    name: &str,
    dims: &[usize],
    count: usize,
    from_raw: bool,
    raw: &[u8],
    typed: &[i32],
    f: impl Fn([u8; N]) -> i64,
) -> Result<candle_core::Result<Tensor>> {
    let v: Vec<i64> = if from_raw {
        decode(name, count, raw, f)?
    } else {
        check_len(name, count, typed.len())?;
        typed.iter().map(|&x| x as i64).collect()
    };
    Ok(Tensor::from_vec(v, dims, &Device::Cpu))
}
