//! The bottom layer's error type and the idiom every crate's error follows.
//!
//! Each library crate owns one `thiserror` enum for the failures it
//! produces (`legible_onnx::Error` for a node or op, `legible_torch::Error`
//! for a checkpoint, `legible_policy::Error` for a set file), with one
//! transparent variant per crate below it, so `?` lifts a lower error
//! unchanged; a crate with no failures of its own (the head, the
//! experiments, the server's engine) returns the error of the crate below.
//! Every variant names what was wrong (the file, the node and op, the
//! argument, the shapes involved) so that the binary can print it as is and
//! the server can return it in a 4xx body; every error answers
//! [`HasKind::kind`], the one classification the CLI's exit codes, the
//! server's status codes and the Python exception classes are mapped from.

use std::path::PathBuf;

/// The errors every layer can meet: a file, a state array, an argument, a
/// memory limit, a candle tensor call. Its `Display` is one self-contained
/// line naming the file, input or argument at fault; [`chain`] appends the
/// causes.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written: the only variant that is not
    /// the caller's fault ([`ErrorKind::Io`]).
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },

    /// A model file that decodes but is inconsistent (ONNX or safetensors):
    /// a dangling value, a missing or misshapen weight.
    #[error("invalid model {path}: {reason}")]
    InvalidModel {
        /// The model file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },

    /// A model input (a state array) of the wrong shape, dtype or values
    /// ([`Error::input`]).
    #[error("input '{name}': {reason}")]
    Input {
        /// The input's name.
        name: String,
        /// What is wrong with it.
        reason: String,
    },

    /// A bad argument of an API call, CLI flag or request field
    /// ([`Error::argument`]).
    #[error("invalid argument '{arg}': {reason}")]
    Argument {
        /// The argument, as the caller spelled it (`--threads`, `alpha`).
        arg: String,
        /// Why it is refused.
        reason: String,
    },

    /// A size read from a file or a request (a shape, a count, a length)
    /// whose element count overflows or whose bytes pass the memory limit
    /// (`limits`), refused before anything of that size is allocated.
    #[error("{what}: {} is over the memory limit of {limit} bytes (raise it with --max-memory or LEGIBLE_MAX_MEMORY)", size_text(.size, .bytes))]
    TooLarge {
        /// The file, tensor, node or argument the size belongs to.
        what: String,
        /// The size as declared (`shape [1099511627776, 4] of 4-byte elements`);
        /// empty when it is a plain byte count (a file's, a range's), which
        /// `bytes` already says.
        size: String,
        /// Its bytes; `None` when the count overflows.
        bytes: Option<u64>,
        /// The limit in force, in bytes.
        limit: u64,
    },

    /// A path that must be a regular file but is a FIFO, a device, a
    /// directory or a socket: reading it could block forever or never end.
    #[error("{path} is {kind}, not a regular file")]
    NotRegularFile {
        /// The path as given.
        path: PathBuf,
        /// What it is (`a FIFO`, `a character device`).
        kind: &'static str,
    },

    /// A state element a policy refuses to act on unless the caller opts in
    /// (`policy::StateCheck`): NaN or infinite, or an integer that an f32
    /// input cannot hold exactly.
    #[error("input '{input}': element {index} is {value}, {reason}")]
    StateValue {
        /// The input (`states`).
        input: String,
        /// The element's index in the flattened array.
        index: usize,
        /// The value as given.
        value: String,
        /// Why it is refused and how to allow it.
        reason: &'static str,
    },

    /// A candle tensor operation that failed outside a kernel
    /// ([`Error::tensor`]).
    #[error("{context}: {source}")]
    Tensor {
        /// What was being done (`building the batch of states`).
        context: String,
        /// candle's error.
        #[source]
        source: Box<candle_core::Error>,
    },
}

/// The declared size and its bytes, each said once: a plain byte count has
/// no separate declaration (`44691 bytes`, not `44691 bytes (44691 bytes)`).
fn size_text(size: &str, bytes: &Option<u64>) -> String {
    match (size.is_empty(), bytes) {
        (true, Some(b)) => format!("{b} bytes"),
        (false, Some(b)) => format!("{size} ({b} bytes)"),
        (true, None) => "a size whose count overflows".to_string(),
        (false, None) => format!("{size} (its element count overflows)"),
    }
}

/// A kernel's error: candle's message error, which the ONNX plan wraps in
/// `legible_onnx::Error::Kernel` with the node and its input shapes. Kernels run inside
/// candle's tensor code and return its `Result`; they build their own
/// failures with this, [`kernel_bail!`](crate::kernel_bail) or
/// [`kernel_ensure!`](crate::kernel_ensure).
pub fn kernel_error(reason: impl Into<String>) -> candle_core::Error {
    candle_core::Error::Msg(reason.into())
}

/// Return early from a kernel with [`kernel_error`], `format!`-style.
#[macro_export]
macro_rules! kernel_bail {
    ($($arg:tt)+) => {
        return Err($crate::error::kernel_error(format!($($arg)+)))
    };
}

/// [`kernel_bail!`] unless the condition holds.
#[macro_export]
macro_rules! kernel_ensure {
    ($cond:expr, $($arg:tt)+) => {
        if !($cond) {
            $crate::kernel_bail!($($arg)+);
        }
    };
}

/// `std::result::Result` with [`Error`] as the default error type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// An error and its causes on one line, `error: cause: cause`, each cause
/// once: a message that already ends with its cause's text (the I/O variant
/// quotes the OS error) does not repeat it. What the CLI prints and the
/// Python package raises.
pub fn chain(err: &(dyn std::error::Error + 'static)) -> String {
    let mut msg = err.to_string();
    let mut cause = err.source();
    while let Some(c) = cause {
        let text = c.to_string();
        if !msg.ends_with(&text) {
            msg.push_str(": ");
            msg.push_str(&text);
        }
        cause = c.source();
    }
    msg
}

// Results travel through every builder and kernel call: keep the error
// small (candle's own error is boxed inside it).
const _: () = assert!(std::mem::size_of::<Error>() <= 96);

impl Error {
    /// [`Error::Input`] for the model input `name`.
    pub fn input(name: &str, reason: impl Into<String>) -> Self {
        Error::Input {
            name: name.to_string(),
            reason: reason.into(),
        }
    }

    /// [`Error::Argument`] for the argument `arg` (a flag, a field).
    pub fn argument(arg: &str, reason: impl Into<String>) -> Self {
        Error::Argument {
            arg: arg.to_string(),
            reason: reason.into(),
        }
    }

    /// [`Error::InvalidModel`] for the model file `path`.
    pub fn invalid_model(path: &std::path::Path, reason: impl Into<String>) -> Self {
        Error::InvalidModel {
            path: path.to_path_buf(),
            reason: reason.into(),
        }
    }

    /// [`Error::Io`] for `path`.
    pub fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        Error::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// [`Error::Tensor`]: candle's `source` error, boxed, under `context`.
    pub fn tensor(context: impl Into<String>, source: candle_core::Error) -> Self {
        Error::Tensor {
            context: context.into(),
            source: Box::new(source),
        }
    }

    /// Whether the error is the caller's fault (bad model, bad input, bad
    /// argument): every kind but [`ErrorKind::Io`].
    pub fn is_user_error(&self) -> bool {
        self.kind().is_user_error()
    }
}

impl HasKind for Error {
    fn kind(&self) -> ErrorKind {
        match self {
            Error::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => ErrorKind::NotFound,
            Error::Io { .. } => ErrorKind::Io,
            Error::InvalidModel { .. } | Error::NotRegularFile { .. } => ErrorKind::Model,
            Error::Input { .. }
            | Error::Argument { .. }
            | Error::TooLarge { .. }
            | Error::StateValue { .. } => ErrorKind::Request,
            Error::Tensor { .. } => ErrorKind::Engine,
        }
    }
}

/// What kind of failure an error is, whichever crate raised it: the one
/// classification that the CLI's exit code, the server's HTTP and gRPC
/// status and the Python exception class are each mapped from, in one
/// place each.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorKind {
    /// A file that does not exist (Python's `FileNotFoundError`).
    NotFound,
    /// Any other I/O failure of the OS (Python's `OSError`).
    Io,
    /// A model, checkpoint or policy-set file that cannot be used: corrupt,
    /// inconsistent, an unsupported op, a policy that does not fit its set.
    Model,
    /// A bad request: a state array, an argument, a flag or a field, or a
    /// size over the memory limit (the server's 400).
    Request,
    /// A computation that failed on inputs that were accepted (a kernel or a
    /// tensor call): the engine's fault, not the caller's.
    Engine,
}

impl ErrorKind {
    /// Whether the caller can fix it (every kind but [`ErrorKind::Io`]).
    pub fn is_user_error(self) -> bool {
        !matches!(self, ErrorKind::Io)
    }
}

/// The [`ErrorKind`] of a crate's error; every library crate's error type
/// implements it, delegating for the lower errors it wraps.
pub trait HasKind {
    /// The failure's kind.
    fn kind(&self) -> ErrorKind;
}

/// The constructors of [`Error`]'s variants on a crate's own error type
/// that wraps it as `Core(legible_core::Error)`, so that every crate builds
/// a bad input, argument or file failure the same way
/// (`Error::argument("alpha", "must be finite")`) whatever its error type.
#[macro_export]
macro_rules! core_constructors {
    ($ty:ty) => {
        impl $ty {
            /// `legible_core::Error::Input` for the model input `name`.
            pub fn input(name: &str, reason: impl Into<String>) -> Self {
                $crate::Error::input(name, reason).into()
            }
            /// `legible_core::Error::Argument` for the argument `arg`.
            pub fn argument(arg: &str, reason: impl Into<String>) -> Self {
                $crate::Error::argument(arg, reason).into()
            }
            /// `legible_core::Error::InvalidModel` for the model file `path`.
            pub fn invalid_model(path: &::std::path::Path, reason: impl Into<String>) -> Self {
                $crate::Error::invalid_model(path, reason).into()
            }
            /// `legible_core::Error::Io` for `path`.
            pub fn io(path: &::std::path::Path, source: ::std::io::Error) -> Self {
                $crate::Error::io(path, source).into()
            }
            /// `legible_core::Error::Tensor`: candle's `source` under `context`.
            pub fn tensor(context: impl Into<String>, source: $crate::candle_core::Error) -> Self {
                $crate::Error::tensor(context, source).into()
            }
        }
    };
}
