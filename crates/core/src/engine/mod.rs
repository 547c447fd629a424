//! Engine-wide policies shared by the kernels.

pub mod alloc;
pub mod chunks;
pub mod conv;
pub mod dense;
pub mod gemv;
pub mod host;
pub mod machine;
pub(crate) mod pool;
pub mod simd;
pub mod threads;
pub mod transpose;
pub mod vmath;

/// `simd avx512 (detected avx512), 2 threads, Intel(R) Xeon(R) ...`: what
/// the CLI prints and the server reports.
pub fn summary() -> String {
    format!(
        "simd {} (detected {}), {} threads, {}",
        simd::level(),
        simd::SimdLevel::detect(),
        threads::max_threads(),
        machine::cpu_model().unwrap_or_else(|| "unknown CPU".into())
    )
}
