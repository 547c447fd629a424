//! The ONNX stage's error: a file that does not decode, a weight that
//! cannot become a tensor, ops no kernel is registered for, a node its
//! builder refuses, a kernel that fails at run time, each naming the node
//! and op; and the core errors below (files, inputs, arguments, limits)
//! unchanged.

use std::path::PathBuf;

use legible_core::{ErrorKind, HasKind};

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

/// Every error of loading, planning and running an ONNX model.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An ONNX file whose protobuf does not decode.
    #[error("{path} is not a valid ONNX model (truncated or corrupt protobuf): {reason}")]
    Decode {
        /// The model file.
        path: PathBuf,
        /// The decoder's message.
        reason: String,
    },

    /// An ONNX initializer (a stored weight) that cannot become a tensor
    /// ([`Error::initializer`]).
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

    /// A node whose attributes or input facts its builder refuses, at load
    /// time ([`Error::node`]).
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

    /// A file, input, argument, limit or tensor failure (`legible-core`).
    #[error(transparent)]
    Core(#[from] legible_core::Error),
}

/// `std::result::Result` with the ONNX [`Error`] as the default error type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

fn list_ops(ops: &[UnsupportedOp]) -> String {
    ops.iter().map(|o| o.to_string()).collect::<Vec<_>>().join(", ")
}

legible_core::core_constructors!(Error);

impl Error {
    /// [`Error::Node`] for the node named `node` of op type `op`.
    pub fn node(node: &str, op: &str, reason: impl Into<String>) -> Self {
        Error::Node {
            node: node.to_string(),
            op: op.to_string(),
            reason: reason.into(),
        }
    }

    /// [`Error::Initializer`] for the initializer `name`.
    pub fn initializer(name: &str, reason: impl Into<String>) -> Self {
        Error::Initializer {
            name: name.to_string(),
            reason: reason.into(),
        }
    }
}

impl HasKind for Error {
    fn kind(&self) -> ErrorKind {
        match self {
            Error::Decode { .. }
            | Error::Initializer { .. }
            | Error::Unsupported { .. }
            | Error::Node { .. } => ErrorKind::Model,
            Error::Kernel { .. } => ErrorKind::Engine,
            Error::Core(e) => e.kind(),
        }
    }
}

// Results travel through every builder and kernel call: keep the error
// small (candle's own error is boxed inside it).
const _: () = assert!(std::mem::size_of::<Error>() <= 104);
