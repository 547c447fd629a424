//! The library's error type. Every variant names what was wrong (the file,
//! the node and op, the argument, the shapes involved) so that the binary can
//! print it as is and the server can return it in a 4xx body.

use std::path::PathBuf;

/// One op the importer cannot run, as reported at load time.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnsupportedOp {
    /// The node's ONNX operator name (`Conv`, `Einsum`).
    pub op_type: String,
    /// The operator's domain; empty for the default `ai.onnx` domain.
    pub domain: String,
    /// The node's name in the graph (may be empty in files that leave it so).
    pub node: String,
    /// The model's opset for that domain; 0 when the model imports none.
    pub opset: i64,
}

impl std::fmt::Display for UnsupportedOp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let domain = if self.domain.is_empty() {
            "ai.onnx"
        } else {
            &self.domain
        };
        write!(
            f,
            "{} (node '{}', {domain} opset {})",
            self.op_type, self.node, self.opset
        )
    }
}

/// Every error of the engine crates, from reading a file to running a
/// kernel. Its `Display` is one self-contained line naming the file, node,
/// input or argument at fault; [`chain`] appends the causes.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written: the only variant that is not
    /// the caller's fault ([`Error::is_user_error`]).
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },

    /// An ONNX file whose protobuf does not decode.
    #[error("{path} is not a valid ONNX model (truncated or corrupt protobuf): {reason}")]
    Decode {
        /// The model file.
        path: PathBuf,
        /// The decoder's message.
        reason: String,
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

    /// An ONNX initializer (a stored weight) that cannot become a tensor.
    #[error("initializer '{name}': {reason}")]
    Initializer {
        /// The initializer's name in the graph.
        name: String,
        /// Why it cannot be read (dtype, size, external data).
        reason: String,
    },

    /// Ops of an ONNX model no kernel is registered for, all of them at
    /// once, reported at load time before anything runs.
    #[error("{} unsupported op(s): {}", .ops.len(), list_ops(.ops))]
    Unsupported {
        /// One entry per distinct (domain, op, node).
        ops: Vec<UnsupportedOp>,
    },

    /// An ONNX node whose attributes or input facts its builder refuses, at
    /// load time ([`Error::node`]).
    #[error("node '{node}' ({op}): {reason}")]
    Node {
        /// The node's name.
        node: String,
        /// Its op type.
        op: String,
        /// What the builder refused.
        reason: String,
    },

    /// A kernel that failed at run time, with the shapes it was given.
    #[error("node '{node}' ({op}) failed on input shapes {shapes}: {source}")]
    Kernel {
        /// The node's name.
        node: String,
        /// The kernel's label (its op type, or the fused ops).
        op: String,
        /// The input dims, space separated (`[64, 4] [4, 120]`).
        shapes: String,
        /// candle's error.
        #[source]
        source: Box<candle_core::Error>,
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

    /// A `torch.save` checkpoint (or SB3 / CleanRL file) that `legible-torch`
    /// cannot read, whichever command reads it (`convert`, `qvalues`, `act`, a
    /// set), or a converted file that cannot be written.
    #[error("checkpoint {path}: {reason}")]
    Convert {
        /// The checkpoint (or the output file, for a write failure).
        path: PathBuf,
        /// Why, in the user's terms.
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

fn list_ops(ops: &[UnsupportedOp]) -> String {
    ops.iter().map(|o| o.to_string()).collect::<Vec<_>>().join(", ")
}

/// A kernel's error: candle's message error, which the ONNX plan wraps in
/// [`Error::Kernel`] with the node and its input shapes. Kernels run inside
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
    /// [`Error::Node`] for the node named `node` of op type `op`.
    pub fn node(node: &str, op: &str, reason: impl Into<String>) -> Self {
        Error::Node {
            node: node.to_string(),
            op: op.to_string(),
            reason: reason.into(),
        }
    }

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

    /// [`Error::Io`] for `path`.
    pub fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        Error::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// [`Error::Initializer`] for the ONNX initializer `name`.
    pub fn initializer(name: &str, reason: impl Into<String>) -> Self {
        Error::Initializer {
            name: name.to_string(),
            reason: reason.into(),
        }
    }

    /// [`Error::Convert`] for the checkpoint (or converted file) `path`.
    pub fn convert(path: &std::path::Path, reason: impl Into<String>) -> Self {
        Error::Convert {
            path: path.to_path_buf(),
            reason: reason.into(),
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
    /// argument): every variant but [`Error::Io`].
    pub fn is_user_error(&self) -> bool {
        !matches!(self, Error::Io { .. })
    }
}
