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
