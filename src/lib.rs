//! legible: serve pretrained reinforcement-learning policies legibly.

pub mod arrays;
pub mod bench;
pub mod engine;
pub mod error;
pub mod experiments;
pub mod legibility;
pub mod models;
pub mod onnx;
pub mod policy;

pub use error::{Error, Result};
