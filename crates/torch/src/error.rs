//! The checkpoint reader's error: a `torch.save` file, an SB3 or CleanRL
//! checkpoint that cannot be read or converted, naming the file and why in
//! the user's terms; and the core errors below unchanged.

use std::path::PathBuf;

use legible_core::{ErrorKind, HasKind};

/// Every error of reading a checkpoint and converting it.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A `torch.save` checkpoint (or SB3 / CleanRL file) that cannot be
    /// read, whichever command reads it (`convert`, `qvalues`, `act`, a
    /// set), or a converted file that cannot be written
    /// ([`Error::convert`]).
    #[error("checkpoint {path}: {reason}")]
    Convert {
        /// The checkpoint (or the output file, for a write failure).
        path: PathBuf,
        /// Why, in the user's terms.
        reason: String,
    },

    /// A file, input, argument, limit or tensor failure (`legible-core`).
    #[error(transparent)]
    Core(#[from] legible_core::Error),
}

/// `std::result::Result` with the checkpoint [`Error`] as the default.
pub type Result<T, E = Error> = std::result::Result<T, E>;

legible_core::core_constructors!(Error);

impl Error {
    /// [`Error::Convert`] for the checkpoint (or converted file) `path`.
    pub fn convert(path: &std::path::Path, reason: impl Into<String>) -> Self {
        Error::Convert {
            path: path.to_path_buf(),
            reason: reason.into(),
        }
    }
}

impl HasKind for Error {
    fn kind(&self) -> ErrorKind {
        match self {
            Error::Convert { .. } => ErrorKind::Model,
            Error::Core(e) => e.kind(),
        }
    }
}
