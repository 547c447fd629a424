//! Zero-copy access to host (CPU) tensor memory, for kernels whose fast
//! path calls `gemm` or a hand-written loop instead of a chain of candle ops.

use candle_core::{Device, Storage, Tensor};

/// Call `f` on the f32 data of `t` if it is a contiguous f32 CPU tensor;
/// `None` otherwise (the caller then takes its candle-op path).
pub fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Option<R> {
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(cpu) => {
            let data = cpu.as_slice::<f32>().ok()?;
            let (start, end) = layout.contiguous_offsets()?;
            Some(f(&data[start..end]))
        }
        _ => None,
    }
}

/// Whether `t` can take a host fast path: an f32 tensor on the CPU (of any
/// layout: [`with_contiguous_f32`] needs `.contiguous()` first).
pub fn is_cpu_f32(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == candle_core::DType::F32
}

/// Run `f` on the host f32 data of `t`, which must be a contiguous CPU
/// tensor (call `.contiguous()` first); an error otherwise ([`with_f32`]
/// says `None` instead).
pub fn with_contiguous_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> candle_core::Result<R> {
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(cpu) => {
            let data = cpu.as_slice::<f32>()?;
            let (start, end) = layout
                .contiguous_offsets()
                .ok_or_else(|| candle_core::Error::Msg("host fast path needs a contiguous tensor".into()))?;
            Ok(f(&data[start..end]))
        }
        _ => Err(candle_core::Error::Msg(
            "host fast path needs a CPU tensor".into(),
        )),
    }
}

/// Copy a tensor's values to a host `Vec<f32>` (any device, any layout).
pub fn to_f32_vec(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()
}

/// Whether kernels on `device` may take the host fast path.
pub fn is_host(device: &Device) -> bool {
    matches!(device, Device::Cpu)
}
