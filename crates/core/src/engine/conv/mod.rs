//! The convolution host kernels: what the ONNX Conv kernel
//! (`onnx::ops::conv`) and the safetensors architectures' frozen conv
//! layers ([`HostConv2d`]) run on f32 CPU tensors.
//!
//! - [`HostConv`] (`host.rs`): receptive fields read in place by the packed
//!   dense kernel (`rows.rs`, `in_place.rs`) for ungrouped convs, at every
//!   SIMD level, im2col + `gemm` otherwise (`im2col.rs`); and
//!   [`HostConv2d`] (`conv2d.rs`), the same behind candle-nn's
//!   `Conv2dConfig`;
//! - [`HostEmbeddingConv`] (`embedding.rs`): a conv over embedded integer
//!   cells, folded into per-tap table lookups;
//! - the sliding-window geometry both share ([`Window`], [`Axis`]:
//!   `geometry.rs`), which the ONNX pools use too.

mod conv2d;
mod embedding;
mod geometry;
mod host;
mod im2col;
mod in_place;
mod layout;
mod rows;

pub use conv2d::HostConv2d;
pub use embedding::HostEmbeddingConv;
pub use geometry::{AutoPad, Axis, Window};
pub use host::{is_channels_last, HostConv};
