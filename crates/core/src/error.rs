//! The library's error type. Every variant names what was wrong (the file,
//! the node and op, the argument, the shapes involved) so that the binary can
//! print it as is and the server can return it in a 4xx body.

use std::path::PathBuf;

/// One op the importer cannot run, as reported at load time.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnsupportedOp {
    pub op_type: String,
    pub domain: String,
    pub node: String,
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

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{path} is not a valid ONNX model (truncated or corrupt protobuf): {reason}")]
    Decode { path: PathBuf, reason: String },

    #[error("invalid model {path}: {reason}")]
    InvalidModel { path: PathBuf, reason: String },

    #[error("initializer '{name}': {reason}")]
    Initializer { name: String, reason: String },

    #[error("{} unsupported op(s): {}", .ops.len(), list_ops(.ops))]
    Unsupported { ops: Vec<UnsupportedOp> },

    #[error("node '{node}' ({op}): {reason}")]
    Node {
        node: String,
        op: String,
        reason: String,
    },

    #[error("node '{node}' ({op}) failed on input shapes {shapes}: {source}")]
    Kernel {
        node: String,
        op: String,
        shapes: String,
        #[source]
        source: Box<candle_core::Error>,
    },

    #[error("input '{name}': {reason}")]
    Input { name: String, reason: String },

    #[error("invalid argument '{arg}': {reason}")]
    Argument { arg: String, reason: String },

    #[error("policy set {file}: {reason}")]
    Config { file: PathBuf, reason: String },

    #[error("policy '{policy}' ({file}): {reason}")]
    Policy {
        policy: String,
        file: PathBuf,
        reason: String,
    },

    #[error("cannot convert {path}: {reason}")]
    Convert { path: PathBuf, reason: String },

    #[error("{context}: {source}")]
    Tensor {
        context: String,
        #[source]
        source: Box<candle_core::Error>,
    },
}

fn list_ops(ops: &[UnsupportedOp]) -> String {
    ops.iter().map(|o| o.to_string()).collect::<Vec<_>>().join(", ")
}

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
    pub fn node(node: &str, op: &str, reason: impl Into<String>) -> Self {
        Error::Node {
            node: node.to_string(),
            op: op.to_string(),
            reason: reason.into(),
        }
    }

    pub fn input(name: &str, reason: impl Into<String>) -> Self {
        Error::Input {
            name: name.to_string(),
            reason: reason.into(),
        }
    }

    pub fn argument(arg: &str, reason: impl Into<String>) -> Self {
        Error::Argument {
            arg: arg.to_string(),
            reason: reason.into(),
        }
    }

    pub fn config(file: &std::path::Path, reason: impl Into<String>) -> Self {
        Error::Config {
            file: file.to_path_buf(),
            reason: reason.into(),
        }
    }

    pub fn policy(policy: &str, file: &std::path::Path, reason: impl Into<String>) -> Self {
        Error::Policy {
            policy: policy.to_string(),
            file: file.to_path_buf(),
            reason: reason.into(),
        }
    }

    pub fn tensor(context: impl Into<String>, source: candle_core::Error) -> Self {
        Error::Tensor {
            context: context.into(),
            source: Box::new(source),
        }
    }

    /// Whether the error is the caller's fault (bad model, bad input, bad
    /// argument) rather than an I/O failure; the CLI maps both to exit 2 but
    /// the server uses it to pick 4xx against 5xx.
    pub fn is_user_error(&self) -> bool {
        !matches!(self, Error::Io { .. })
    }
}
