//! The networks' error: what the two importers below raise (an ONNX node,
//! a checkpoint) and the core errors (a safetensors file that does not fit
//! its architecture is `legible_core::Error::InvalidModel`), unchanged.
//! The nets have no failure kinds of their own; this type joins the two
//! importers' so that a caller matches one type.

use legible_core::{ErrorKind, HasKind};

/// Every error of loading and running a Q-network.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An ONNX model that does not load or run (`legible-onnx`).
    #[error(transparent)]
    Onnx(#[from] legible_onnx::Error),

    /// A PyTorch, SB3 or CleanRL checkpoint that cannot be read
    /// (`legible-torch`).
    #[error(transparent)]
    Torch(#[from] legible_torch::Error),

    /// A file, input, argument, limit or tensor failure (`legible-core`).
    #[error(transparent)]
    Core(#[from] legible_core::Error),
}

/// `std::result::Result` with the networks' [`Error`] as the default.
pub type Result<T, E = Error> = std::result::Result<T, E>;

legible_core::core_constructors!(Error);

impl HasKind for Error {
    fn kind(&self) -> ErrorKind {
        match self {
            Error::Onnx(e) => e.kind(),
            Error::Torch(e) => e.kind(),
            Error::Core(e) => e.kind(),
        }
    }
}
