//! One error type for the whole stack, for callers of the facade: each
//! layer crate's error as a variant of its own, unchanged, and the error
//! idiom of `legible-core` ([`ErrorKind`], [`HasKind`], [`chain`], the
//! kernel macros) re-exported.
//!
//! A function of a layer crate returns that crate's error; `?` lifts any of
//! them into [`Error`], so code that uses several layers (the CLI, the
//! book's examples) writes one `Result`.

pub use legible_core::error::{chain, kernel_error, ErrorKind, HasKind};
pub use legible_onnx::UnsupportedOp;

/// An error of any layer crate, as that crate raised it.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A policy set's (`legible-policy`).
    #[error(transparent)]
    Policy(#[from] legible_policy::Error),
    /// A network's (`legible-nets`).
    #[error(transparent)]
    Nets(#[from] legible_nets::Error),
    /// An ONNX model's (`legible-onnx`).
    #[error(transparent)]
    Onnx(#[from] legible_onnx::Error),
    /// A checkpoint's (`legible-torch`).
    #[error(transparent)]
    Torch(#[from] legible_torch::Error),
    /// A file, input, argument, limit or tensor failure (`legible-core`),
    /// also what the head and the experiments raise.
    #[error(transparent)]
    Core(#[from] legible_core::Error),
}

legible_core::core_constructors!(Error);

/// `std::result::Result` with the facade's [`Error`] as the default.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl HasKind for Error {
    fn kind(&self) -> ErrorKind {
        match self {
            Error::Policy(e) => e.kind(),
            Error::Nets(e) => e.kind(),
            Error::Onnx(e) => e.kind(),
            Error::Torch(e) => e.kind(),
            Error::Core(e) => e.kind(),
        }
    }
}

/// The kind of `err` when it is one of the workspace's errors (any layer
/// crate's or this one's), `None` for anything else: what the CLI maps its
/// exit code from.
pub fn kind_of(err: &(dyn std::error::Error + 'static)) -> Option<ErrorKind> {
    fn of<E: HasKind + std::error::Error + 'static>(
        err: &(dyn std::error::Error + 'static),
    ) -> Option<ErrorKind> {
        err.downcast_ref::<E>().map(HasKind::kind)
    }
    of::<Error>(err)
        .or_else(|| of::<legible_policy::Error>(err))
        .or_else(|| of::<legible_nets::Error>(err))
        .or_else(|| of::<legible_onnx::Error>(err))
        .or_else(|| of::<legible_torch::Error>(err))
        .or_else(|| of::<legible_core::Error>(err))
}
