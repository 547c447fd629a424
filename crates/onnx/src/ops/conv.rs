//! Convolution and pooling: `Conv` (1-D and 2-D), `MaxPool`, `AveragePool`,
//! `GlobalAveragePool`, `GlobalMaxPool`, and `BatchNormalization` in
//! inference mode.
//!
//! Conv has CPU fast paths, the engine's host kernels
//! (`legible_core::engine::conv`: receptive fields read in place by the
//! packed dense kernel, or im2col of a chunk of images into a reused buffer
//! and one `gemm` call per chunk and group, then bias, a fused activation
//! and the copy into NCHW); pooling and batch normalisation have host loops
//! on contiguous f32 data. Every op keeps a candle-op path for
//! other devices and dtypes, and the tests check the two paths agree.
//!
//! A 1-D op is run as a 2-D one whose first spatial axis has size 1.

mod batchnorm;
mod convolution;
mod embedding;
mod geometry;
mod pool;
#[cfg(any(test, feature = "test-util"))]
#[doc(hidden)]
pub mod test_util;

pub use embedding::EmbeddingLookup;

use candle_core::{DType, Tensor};

use super::Registry;

/// Register the conv, pooling and batch-normalisation ops.
pub(crate) fn register(r: &mut Registry) {
    r.add("Conv", convolution::build);
    r.add("MaxPool", pool::build_max);
    r.add("AveragePool", pool::build_avg);
    r.add("GlobalAveragePool", pool::build_global);
    r.add("GlobalMaxPool", pool::build_global);
    r.add("BatchNormalization", batchnorm::build);
}

fn is_float(dt: DType) -> bool {
    matches!(dt, DType::F32 | DType::F64 | DType::F16 | DType::BF16)
}

/// A host copy of a (constant) tensor as f32 values, row-major.
fn to_host_f32(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.to_device(&candle_core::Device::Cpu)?
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()
}

/// A host copy of a (constant) tensor as f64 values, row-major.
fn to_host_f64(t: &Tensor) -> candle_core::Result<Vec<f64>> {
    t.to_device(&candle_core::Device::Cpu)?
        .to_dtype(DType::F64)?
        .flatten_all()?
        .to_vec1::<f64>()
}
