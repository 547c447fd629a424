//! ONNX operators, one file per family, registered by name.
//!
//! Each op has a *builder*, run once at plan time: it reads the node's
//! attributes, looks at what is known of its inputs (dtype, symbolic shape,
//! constant or shape-arithmetic value), validates everything, and returns
//! either the outputs' values outright (`Built::Folded`: shape arithmetic and
//! ops on constants) or a `Kernel` plus the facts of its outputs. Kernels
//! capture constant inputs (weights, axes, target shapes) at build time and
//! receive only the inputs listed in `Built::Kernel::inputs` at run time.

use std::collections::HashMap;
use std::fmt::Debug;

use candle_core::{DType, Device, Tensor};

use super::attrs::NodeAttrs;
use super::fact::{Dim, Fact};
use crate::error::{Error, Result};

pub mod activation;
pub mod conv;
pub(crate) mod elementwise;
pub(crate) mod linear;
pub(crate) mod recurrent;
pub(crate) mod reduce;
pub mod schema;
pub(crate) mod shape;

/// Per-call context handed to kernels.
#[derive(Clone, Copy, Debug)]
pub struct RunCtx {
    /// The batch size N that symbolic dimensions resolve to in this call.
    pub batch: usize,
}

impl RunCtx {
    /// Resolve a shape template (with symbolic dims) to concrete sizes.
    pub fn resolve(&self, dims: &[Dim]) -> candle_core::Result<Vec<usize>> {
        dims.iter()
            .map(|d| match d.eval(self.batch) {
                Some(v) if v >= 0 => Ok(v as usize),
                _ => Err(candle_core::Error::Msg(format!(
                    "dimension {d} does not resolve to a size at batch {}",
                    self.batch
                ))),
            })
            .collect()
    }
}

/// A compiled operation. `run` gets exactly the inputs the builder asked for,
/// in that order.
pub trait Kernel: Send + Sync + Debug {
    /// Compute one output per node output, in order, from the run-time
    /// inputs the builder listed; `ctx` gives the call's batch size. The
    /// plan wraps an error in `Error::Kernel` with the node and the input
    /// shapes.
    fn run(&self, inputs: &[Tensor], ctx: &RunCtx) -> candle_core::Result<Vec<Tensor>>;

    /// What the planner's passes may ask about this kernel (`KernelInfo`:
    /// the channels-last, embedding and staging passes read it). The default
    /// says nothing.
    fn info(&self) -> KernelInfo {
        KernelInfo::default()
    }

    /// Absorb a neighbouring computation the planner found ([`Absorb`]: a
    /// bias, an input scale, an activation, a channels-last output). Returns
    /// false when the kernel cannot, leaving it unchanged.
    fn absorb(&mut self, _what: Absorb) -> bool {
        false
    }

    /// A kernel computing this one in a different way the planner found
    /// ([`Rewrite`]), or `None`.
    fn rewrite(&self, _how: Rewrite) -> Option<Box<dyn Kernel>> {
        None
    }

    /// Whether the kernel gives its one run-time input back unchanged when
    /// that is an f32 `[N, features]` tensor (Identity, a Cast to f32,
    /// Flatten at axis 1, a Reshape to `[N, features]`): the legacy
    /// exporter puts such ops before an MLP's first Gemm, and a dense chain
    /// ([`crate::plan::Plan::dense_chain`]) may start after them.
    fn keeps_rows(&self, _features: usize) -> bool {
        false
    }

    /// The kernel as a dense layer `act(x W + b)`, if that is what it is:
    /// lets a policy set stack the layers of several models.
    fn as_dense(&self) -> Option<legible_core::engine::dense::DenseLayer> {
        None
    }

    /// A short label for `inspect` and profiling, e.g. "Gemm+Relu".
    fn label(&self) -> String {
        format!("{self:?}")
    }
}

/// What the planning passes may learn about a kernel ([`Kernel::info`]).
#[derive(Debug)]
pub struct KernelInfo {
    /// Multiply-adds per output value: `K` for a dense layer, `Cg x kh x
    /// kw` for a conv; 0 (the default) for an op of a few operations per
    /// value; `None` where it depends on run-time operands (a product of
    /// two run-time tensors, a recurrence). The plan sums it into a
    /// network's work per row, which decides whether a batch is worth
    /// splitting across threads (`engine::chunks`).
    pub macs_per_output: Option<usize>,
    /// The kernel reads input 0 without a copy when it is a channels-last
    /// view (an NCHW-shaped tensor over NHWC memory).
    pub reads_channels_last: bool,
    /// Bytes of constant weights read on every call. The plan runs a step
    /// whose weights are past the cache on more rows at a time than the
    /// cache-sized chunks its convolutions want, so that the weights stream
    /// from memory fewer times (`Plan::stages`).
    pub weight_bytes: usize,
    /// For a Gather of rows of a constant 2-D f32 table (axis 0) by its one
    /// run-time input: the table `[V, D]`. What an embedding lookup is.
    pub embedding_table: Option<Tensor>,
    /// For a Transpose of its one run-time input: the permutation.
    pub permutation: Option<Vec<usize>>,
}

impl Default for KernelInfo {
    fn default() -> Self {
        KernelInfo {
            macs_per_output: Some(0),
            reads_channels_last: false,
            weight_bytes: 0,
            embedding_table: None,
            permutation: None,
        }
    }
}

/// A computation next to a kernel that the planner offers it
/// ([`Kernel::absorb`]).
#[derive(Debug, Clone, Copy)]
pub enum Absorb<'a> {
    /// `output + bias`, the bias broadcastable to the output.
    Bias(&'a Tensor),
    /// Input 0 multiplied by a constant scalar first (`x / 255` before the
    /// first layer of an Atari network): linear kernels scale their weights
    /// once instead of the input on every call.
    InputScale(f32),
    /// An elementwise activation applied to the kernel's only output.
    Activation(activation::Activation),
    /// Return output 0 as a channels-last view from now on, because every
    /// reader prefers it (see [`KernelInfo::reads_channels_last`]).
    ChannelsLastOutput,
    /// Input 0 is `Exp(x)` and the only reader of the output is `Log`:
    /// compute `Log(self(Exp(x)))` from `x` (a `ReduceSum` becomes a
    /// `ReduceLogSumExp`, whose stable form keeps a tiny `ln(1 + s)`).
    LogOfExpSum,
}

/// Another way to compute a kernel that the planner found
/// ([`Kernel::rewrite`]).
#[derive(Clone, Copy)]
pub enum Rewrite<'a> {
    /// The kernel's input is `Transpose(Gather(table, cells) + offset)`
    /// (`conv::EmbeddingLookup`): compute from the integer cells instead of
    /// their NCHW embedding.
    FromEmbedding(&'a conv::EmbeddingLookup<'a>),
}

/// What a builder produced.
pub enum Built {
    /// Every output is known at plan time (a constant or dimension
    /// expressions): no run-time step.
    Folded(Vec<Fact>),
    /// A run-time step.
    Kernel {
        /// The step the plan runs on every call.
        kernel: Box<dyn Kernel>,
        /// Indices into the node's inputs that `run` receives, in order.
        inputs: Vec<usize>,
        /// One fact per node output.
        outputs: Vec<Fact>,
    },
}

impl Built {
    /// [`Built::Kernel`] with `kernel` boxed.
    pub fn kernel(kernel: impl Kernel + 'static, inputs: Vec<usize>, outputs: Vec<Fact>) -> Self {
        Built::Kernel {
            kernel: Box::new(kernel),
            inputs,
            outputs,
        }
    }
}

/// Everything a builder may look at.
pub struct BuildCtx<'a> {
    /// The node's name, as errors give it.
    pub node: &'a str,
    /// The node's `op_type` (one builder may serve several ops).
    pub op: &'a str,
    /// The opset version of the node's domain in this model.
    pub opset: i64,
    /// The node's attributes; a wrong type is an error naming the node.
    pub attrs: NodeAttrs<'a>,
    /// One per node input; `None` for an absent optional input (empty name).
    pub inputs: &'a [Option<Fact>],
    /// How many outputs the node declares: the builder gives one fact each.
    pub n_outputs: usize,
    /// Where the plan runs: a kernel puts the constants it captures there.
    pub device: &'a Device,
}

impl<'a> BuildCtx<'a> {
    /// An error naming this node.
    pub fn err(&self, reason: impl Into<String>) -> Error {
        Error::node(self.node, self.op, reason)
    }

    /// The node's input count as written, absent optional ones included.
    pub fn n_inputs(&self) -> usize {
        self.inputs.len()
    }

    /// A required input.
    pub fn input(&self, i: usize) -> Result<&'a Fact> {
        match self.inputs.get(i) {
            Some(Some(f)) => Ok(f),
            _ => Err(self.err(format!("input {i} is required but missing"))),
        }
    }

    /// An optional input: `None` when absent or beyond the node's inputs.
    pub fn opt_input(&self, i: usize) -> Option<&'a Fact> {
        self.inputs.get(i).and_then(|f| f.as_ref())
    }

    /// A required input's shape (rank must be known).
    pub fn shape(&self, i: usize) -> Result<&'a [Dim]> {
        self.input(i)?
            .shape
            .as_deref()
            .ok_or_else(|| self.err(format!("input {i} has unknown rank")))
    }

    /// A required input that must be constant at plan time, as i64 values.
    /// Used for opset >= 13 style inputs that older opsets had as attributes
    /// (axes, split sizes, pads ...).
    pub fn const_ints(&self, i: usize, what: &str) -> Result<Vec<i64>> {
        let f = self.input(i)?;
        let t = f.as_const().ok_or_else(|| {
            self.err(format!("input {i} ({what}) must be a constant (initializer or folded): computing it at run time is not supported"))
        })?;
        const_to_i64(t).map_err(|e| self.err(format!("input {i} ({what}): {e}")))
    }

    /// [`Self::const_ints`] for an optional input: `Ok(None)` when absent.
    pub fn opt_const_ints(&self, i: usize, what: &str) -> Result<Option<Vec<i64>>> {
        match self.opt_input(i) {
            None => Ok(None),
            Some(_) => self.const_ints(i, what).map(Some),
        }
    }

    /// Normalise a possibly negative axis against `rank` (ONNX allows
    /// `-rank..rank-1`).
    pub fn axis(&self, axis: i64, rank: usize) -> Result<usize> {
        normalize_axis(axis, rank)
            .ok_or_else(|| self.err(format!("axis {axis} is out of range for rank {rank}")))
    }
}

/// `axis` in ONNX's `-rank..rank` as an index in `0..rank`; `None` when
/// out of range.
pub fn normalize_axis(axis: i64, rank: usize) -> Option<usize> {
    let r = rank as i64;
    let a = if axis < 0 { axis + r } else { axis };
    (0..r).contains(&a).then_some(a as usize)
}

/// Flatten any integer constant into i64 values.
pub fn const_to_i64(t: &Tensor) -> candle_core::Result<Vec<i64>> {
    let t = t.flatten_all()?;
    match t.dtype() {
        DType::I64 => t.to_vec1::<i64>(),
        DType::U8 | DType::U32 | DType::I16 | DType::I32 => t.to_dtype(DType::I64)?.to_vec1::<i64>(),
        other => Err(candle_core::Error::Msg(format!(
            "expected an integer tensor, got {other:?}"
        ))),
    }
}

/// Numpy-style (multidirectional) broadcasting of two symbolic shapes.
pub fn broadcast_shapes(a: &[Dim], b: &[Dim]) -> std::result::Result<Vec<Dim>, String> {
    let rank = a.len().max(b.len());
    let mut out = Vec::with_capacity(rank);
    for i in 0..rank {
        let da = if i + a.len() >= rank {
            a[i + a.len() - rank]
        } else {
            Dim::known(1)
        };
        let db = if i + b.len() >= rank {
            b[i + b.len() - rank]
        } else {
            Dim::known(1)
        };
        let d = match (da.as_known(), db.as_known()) {
            (Some(1), _) => db,
            (_, Some(1)) => da,
            _ if da == db => da,
            (Some(x), Some(y)) => {
                return Err(format!(
                    "shapes {} and {} cannot be broadcast ({x} vs {y})",
                    super::fact::shape_string(a),
                    super::fact::shape_string(b)
                ))
            }
            // Two different symbolic expressions: trust the model, the
            // run-time op checks the concrete sizes.
            _ => Dim::Unknown,
        };
        out.push(d);
    }
    Ok(out)
}

/// An op's builder, run once per node at plan time: it validates the node
/// against its input facts and returns a [`Built`], or an error naming the
/// node ([`BuildCtx::err`]).
pub type BuildFn = fn(&BuildCtx) -> Result<Built>;

/// Op builders by (domain, op_type).
pub struct Registry {
    builders: HashMap<(&'static str, &'static str), BuildFn>,
}

impl Registry {
    /// Register `build` for `op_type` in the default domain, replacing any
    /// builder it had.
    pub fn add(&mut self, op_type: &'static str, build: BuildFn) {
        self.builders.insert(("", op_type), build);
    }

    /// The builder of `op_type` in `domain` (`""` or `"ai.onnx"` for the
    /// default one); `None` for an op the plan will report as unsupported.
    pub fn get(&self, domain: &str, op_type: &str) -> Option<BuildFn> {
        let domain = if domain == "ai.onnx" { "" } else { domain };
        self.builders.get(&(domain, op_type)).copied()
    }

    /// Every registered op type, sorted: what `legible ops` lists.
    pub fn op_types(&self) -> Vec<&'static str> {
        let mut v: Vec<_> = self.builders.keys().map(|(_, op)| *op).collect();
        v.sort_unstable();
        v
    }

    /// Every op this crate implements.
    pub fn standard() -> Self {
        let mut r = Registry {
            builders: HashMap::new(),
        };
        activation::register(&mut r);
        elementwise::register(&mut r);
        linear::register(&mut r);
        conv::register(&mut r);
        recurrent::register(&mut r);
        reduce::register(&mut r);
        shape::register(&mut r);
        r
    }
}

/// Refuse, before a kernel allocates it, an `op` output of `dims` in
/// `dtype` whose element count overflows or whose bytes pass the memory
/// limit (`legible_core::limits`): the sizes come from the model file.
pub(crate) fn check_alloc(op: &str, dims: &[usize], dtype: DType) -> candle_core::Result<()> {
    legible_core::limits::check_elements(&format!("{op} output"), dims, dtype.size_in_bytes())
        .map(|_| ())
        .map_err(|e| candle_core::Error::Msg(e.to_string()))
}

/// Build `Built::Folded` with the outputs of running `kernel` on constants,
/// for builders that want to fold eagerly.
pub fn fold_with(kernel: &dyn Kernel, inputs: &[Tensor]) -> candle_core::Result<Built> {
    let outs = kernel.run(inputs, &RunCtx { batch: 0 })?;
    Ok(Built::Folded(outs.into_iter().map(Fact::constant).collect()))
}

/// Tests of every op family: call `f` with a `BuildCtx` for a node named
/// "n" of type `op` on the CPU.
#[cfg(any(test, feature = "test-util"))]
pub(crate) fn with_test_ctx<R>(
    op: &str,
    opset: i64,
    attrs: Vec<candle_onnx::onnx::AttributeProto>,
    inputs: &[Option<Fact>],
    n_outputs: usize,
    f: impl FnOnce(&BuildCtx) -> R,
) -> R {
    let attrs = super::attrs::Attrs::new(attrs);
    let ctx = BuildCtx {
        node: "n",
        op,
        opset,
        attrs: NodeAttrs {
            attrs: &attrs,
            node: "n",
            op,
        },
        inputs,
        n_outputs,
        device: &Device::Cpu,
    };
    f(&ctx)
}
