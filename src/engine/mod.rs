//! Engine-wide policies shared by the kernels.

pub mod host;
pub mod threads;
