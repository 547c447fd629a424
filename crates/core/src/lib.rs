//! legible-core: the bottom layer of the legible engine.
//!
//! What it is: the library's typed [`Error`], the host kernels every model
//! format runs (the packed dense tile, GEMV helpers, vector maths, batched
//! transposes, convolutions: [`engine`]), the [`activation`] kernels absorb
//! in their epilogue, the thread policy and pool, and `.npy` / `.npz`
//! arrays ([`arrays`]).
//!
//! What it may use: candle (tensors), gemm, rayon (held to one thread), half,
//! thiserror, libc. Nothing above it: no model formats, no server, no CLI,
//! no training.

pub mod activation;
pub mod arrays;
pub mod engine;
pub mod error;

pub use error::{Error, Result};
