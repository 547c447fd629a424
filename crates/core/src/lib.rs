//! legible-core: the bottom layer of the legible engine.
//!
//! What it is: the library's typed [`Error`], the host kernels every model
//! format runs (the packed dense tile, GEMV helpers, vector maths, batched
//! transposes, convolutions: [`engine`]), the [`activation`] kernels absorb
//! in their epilogue, the thread policy and pool, and `.npy` / `.npz`
//! arrays ([`arrays`]), and the allocation policy every loader follows
//! ([`limits`]: checked sizes under one memory limit; [`files`]: regular
//! files only).
//!
//! What it may use: candle (tensors), gemm, rayon (held to one thread), half,
//! thiserror, libc. Nothing above it: no model formats, no server, no CLI,
//! no training.
//!
//! The main types are re-exported here: [`Error`] and [`Result`],
//! [`Activation`], and the dense layer kernel [`PackedDense`] with its
//! source description [`DenseLayer`].
//!
//! # Example
//!
//! A dense layer `relu(x W + b)` with `W` row-major `[K, M]` = `[3, 2]`,
//! run on two rows held `[rows, K]` row-major, then a `.npy` file read:
//!
//! ```rust
//! use legible_core::engine::dense::{Input, Output};
//! use legible_core::{Activation, PackedDense};
//!
//! let w = vec![1.0, 0.0,
//!              0.0, 1.0,
//!              1.0, -1.0];
//! let layer = PackedDense::new(w, 3, 2, Some(&[0.5, 0.0]), Some(Activation::Relu))?;
//! let x = [1.0, 2.0, 3.0,
//!          -1.0, 0.0, 0.0];
//! let mut out = [0f32; 4]; // [rows, M]
//! // 2 rows of x, K = 3 apart, into out's rows, M = 2 apart
//! layer.run(Input::strided(&x, 3, 2), Output::to(&mut out, 2));
//! assert_eq!(out, [4.5, 0.0, 0.0, 0.0]);
//!
//! let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/cartpole-targets/states.npy");
//! let arrays = legible_core::arrays::read(std::path::Path::new(path))?;
//! let (name, states) = &arrays[0];
//! assert_eq!((name.as_str(), states.dims()), ("", &[64, 4][..]));
//! # Ok::<(), legible_core::Error>(())
//! ```

#![warn(missing_docs)]

pub mod activation;
pub mod arrays;
pub mod engine;
pub mod error;
pub mod files;
pub mod limits;
pub mod logspace;

pub use activation::Activation;
#[doc(hidden)]
pub use candle_core;
pub use engine::dense::{DenseLayer, PackedDense};
pub use error::{Error, ErrorKind, HasKind, Result}; // for `core_constructors!`
