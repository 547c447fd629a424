//! The policy set's error: a set file that does not parse or is
//! inconsistent, a policy that does not load or fit the others, each naming
//! the file (and the policy); and what the layers below raise (a network's
//! importer, a state array, an argument), unchanged.

use std::path::PathBuf;

use legible_core::{ErrorKind, HasKind};

/// Every error of loading a policy set and querying it.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A policy-set TOML file that does not parse or is inconsistent
    /// ([`Error::config`]).
    #[error("policy set {file}: {reason}")]
    Config {
        /// The set file.
        file: PathBuf,
        /// What is wrong with it.
        reason: String,
    },

    /// One policy of a set that does not load or does not fit the others
    /// ([`Error::policy`]).
    #[error("policy '{policy}' ({file}): {reason}")]
    Policy {
        /// The policy's name in the set.
        policy: String,
        /// Its model file.
        file: PathBuf,
        /// Why it was refused.
        reason: String,
    },

    /// A network that does not load or run (`legible-nets`, which carries
    /// the ONNX and checkpoint importers' errors).
    #[error(transparent)]
    Nets(#[from] legible_nets::Error),

    /// A file, input, argument, limit or tensor failure (`legible-core`).
    #[error(transparent)]
    Core(#[from] legible_core::Error),
}

/// `std::result::Result` with the policy set's [`Error`] as the default.
pub type Result<T, E = Error> = std::result::Result<T, E>;

legible_core::core_constructors!(Error);

impl From<legible_onnx::Error> for Error {
    fn from(e: legible_onnx::Error) -> Self {
        Error::Nets(e.into())
    }
}

impl Error {
    /// [`Error::Config`] for the policy-set file `file`.
    pub fn config(file: &std::path::Path, reason: impl Into<String>) -> Self {
        Error::Config {
            file: file.to_path_buf(),
            reason: reason.into(),
        }
    }

    /// [`Error::Policy`] for the set's policy `policy`, loaded from `file`.
    pub fn policy(policy: &str, file: &std::path::Path, reason: impl Into<String>) -> Self {
        Error::Policy {
            policy: policy.to_string(),
            file: file.to_path_buf(),
            reason: reason.into(),
        }
    }
}

impl HasKind for Error {
    fn kind(&self) -> ErrorKind {
        match self {
            Error::Config { .. } | Error::Policy { .. } => ErrorKind::Model,
            Error::Nets(e) => e.kind(),
            Error::Core(e) => e.kind(),
        }
    }
}
