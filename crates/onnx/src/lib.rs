//! **legible-onnx**: the ONNX importer, stage by stage. May use: legible-core (kernels, error), candle, candle-onnx (the protobuf types), prost. Nothing above it: no network architectures, policy sets, server or CLI.
//!
//! ONNX import, in three stages (see ARCHITECTURE.md):
//! protobuf with external data (`tensor_proto`) -> checked [`Graph`]
//! -> prepared [`Plan`] of candle kernels ([`ops`], one file per family).
//!
//! [`OnnxModel::load`] runs all three and is what most callers want: one
//! plan serves every batch size, the batch being the inputs' symbolic first
//! dimension (`N` in shapes). [`OnnxModel::inspect`] reports a model even
//! when some of its ops are unsupported.
//!
//! ```rust
//! use candle_core::{Device, Tensor};
//! use legible_onnx::OnnxModel;
//!
//! // A CartPole DQN: obs [N, 4] -> q [N, 2].
//! let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/cartpole/cartpole.onnx");
//! let model = OnnxModel::load(path.as_ref(), &Device::Cpu)?;
//! assert_eq!(model.info.inputs[0].shape_string(), "[N, 4]");
//!
//! // Three states: cart position, cart velocity, pole angle, pole angular velocity.
//! let states = Tensor::new(
//!     &[[0.0f32, 0.0, 0.0, 0.0], [0.02, 0.4, -0.05, -0.6], [-0.1, -0.3, 0.08, 0.5]],
//!     &Device::Cpu,
//! )?;
//! let q = model.forward_rows(&states)?;
//! assert_eq!(q.dims(), &[3, 2]);
//! let actions: Vec<u32> = q.argmax(1)?.to_vec1()?; // 0 = push left, 1 = push right
//! assert_eq!(actions.len(), 3);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

#![warn(missing_docs)]

pub mod attrs;
pub mod error;
pub mod fact;
pub mod model;
pub mod ops;
pub mod plan;
pub(crate) mod tensor_proto;
pub(crate) mod widen;

pub use error::{Error, Result, UnsupportedOp};
pub use fact::Dim;
pub use model::Graph;
pub use ops::Registry;
pub use plan::{Plan, PlanInput, PlanOutput, Stage, StepTime};

use std::path::Path;

use candle_core::{DType, Device, Tensor};

use fact::shape_string;

/// A loaded ONNX model: what `inspect` reports, and the plan that runs it.
#[derive(Debug)]
pub struct OnnxModel {
    /// What the file declares and the planner inferred (inputs, output
    /// shapes, op counts, parameters), for `inspect` and for callers that
    /// check a model's interface before running it.
    pub info: ModelInfo,
    /// The compiled model; [`OnnxModel::run`] and
    /// [`OnnxModel::forward_rows`] run it.
    pub plan: Plan,
}

/// A graph input's or output's name, dtype and (symbolic) shape.
#[derive(Debug, Clone)]
pub struct ValueSpec {
    /// The name the file gives it (`obs`, `q`, ...).
    pub name: String,
    /// The dtype the plan takes or gives: f32 for a half-precision input
    /// of a widened file (which still accepts f16/bf16 arrays).
    pub dtype: DType,
    /// Axis sizes with the batch as [`Dim::batch`] (`N`); `None` when
    /// the planner could not infer an output's rank, or did not run.
    pub shape: Option<Vec<Dim>>,
}

impl ValueSpec {
    /// The shape as `inspect` prints it, e.g. `[N, 4]`; `[?]` when unknown.
    pub fn shape_string(&self) -> String {
        self.shape
            .as_deref()
            .map(shape_string)
            .unwrap_or_else(|| "[?]".to_string())
    }
}

/// What `legible inspect` reports of a model file: its header, interface,
/// ops and size, gathered from the checked [`Graph`] and the [`Plan`].
#[derive(Debug, Clone)]
pub struct ModelInfo {
    /// The file it was read from.
    pub path: std::path::PathBuf,
    /// The file's `producer_name producer_version` (e.g. `pytorch 2.5.1`);
    /// empty when the file names none.
    pub producer: String,
    /// The ONNX IR version the file declares.
    pub ir_version: i64,
    /// `(domain, version)` per imported opset; the default domain
    /// (`ai.onnx`) is `""`.
    pub opsets: Vec<(String, i64)>,
    /// The run-time inputs, in the order [`OnnxModel::run`] takes them
    /// (initializers the file also lists as inputs are left out).
    pub inputs: Vec<ValueSpec>,
    /// In the order [`OnnxModel::run`] returns them. Dtypes and shapes are
    /// those the planner inferred; without a plan (an unsupported op,
    /// [`OnnxModel::inspect`]) every output reads f32 with no shape.
    pub outputs: Vec<ValueSpec>,
    /// `(op_type, node count)`, most frequent first, ties by name.
    pub op_histogram: Vec<(String, usize)>,
    /// Floating-point values held in initializers (the weights; integer
    /// initializers are shapes and indices).
    pub parameter_count: usize,
    /// Every node no builder exists for; empty for a model that loads.
    pub unsupported: Vec<UnsupportedOp>,
    /// The symbolic batch dimension's name as the inputs declare it
    /// (`batch_size`, or `batch` for an anonymous axis 0); `None` when every
    /// input has a fixed shape.
    pub batch_dim_name: Option<String>,
    /// The file's f16/bf16 values are computed in f32 (`widen`).
    pub widened: bool,
}

impl ModelInfo {
    fn of(graph: &Graph, registry: &Registry) -> ModelInfo {
        ModelInfo {
            path: graph.path.clone(),
            producer: graph.producer.clone(),
            ir_version: graph.ir_version,
            opsets: graph.opsets.clone(),
            inputs: graph
                .inputs
                .iter()
                .map(|i| ValueSpec {
                    name: i.name.clone(),
                    dtype: i.dtype,
                    shape: Some(i.shape.clone()),
                })
                .collect(),
            outputs: graph
                .outputs
                .iter()
                .map(|o| ValueSpec {
                    name: o.name.clone(),
                    dtype: DType::F32,
                    shape: None,
                })
                .collect(),
            op_histogram: graph.op_histogram(),
            parameter_count: graph.parameter_count(),
            unsupported: plan::unsupported_ops(graph, registry),
            batch_dim_name: graph.batch_dim_name.clone(),
            widened: graph.widened,
        }
    }
}

impl OnnxModel {
    /// Read, check and compile a model for `device`. External data
    /// (`NAME.onnx.data`) is read from the model's folder. Errors when the
    /// file cannot be read or decoded, fails the graph checks, or uses an op
    /// no builder exists for (all such ops reported together).
    pub fn load(path: &Path, device: &Device) -> Result<OnnxModel> {
        let graph = Graph::load(path, device)?;
        let registry = Registry::standard();
        let mut info = ModelInfo::of(&graph, &registry);
        let plan = Plan::build_with(&graph, device, &registry)?;
        info.outputs = plan
            .outputs
            .iter()
            .map(|o| ValueSpec {
                name: o.name.clone(),
                dtype: o.fact.dtype,
                shape: o.fact.shape.clone(),
            })
            .collect();
        Ok(OnnxModel { info, plan })
    }

    /// Read and check a model without failing on unsupported ops, for
    /// `inspect`: the plan is `Err` when it cannot be built.
    pub fn inspect(path: &Path, device: &Device) -> Result<(ModelInfo, Result<Plan>)> {
        let graph = Graph::load(path, device)?;
        let registry = Registry::standard();
        let mut info = ModelInfo::of(&graph, &registry);
        let plan = Plan::build_with(&graph, device, &registry);
        if let Ok(p) = &plan {
            info.outputs = p
                .outputs
                .iter()
                .map(|o| ValueSpec {
                    name: o.name.clone(),
                    dtype: o.fact.dtype,
                    shape: o.fact.shape.clone(),
                })
                .collect();
        }
        Ok((info, plan))
    }

    /// One plan call on the whole batch, whatever its size: `inputs` in the
    /// order of `info.inputs`, each shaped as declared with `N` the batch,
    /// outputs in the order of `info.outputs`. Errors on a wrong input
    /// count, dtype or shape, or batch sizes that differ between inputs.
    pub fn run(&self, inputs: &[Tensor]) -> Result<Vec<Tensor>> {
        self.plan.run(inputs)
    }

    /// [`Self::forward_rows`] for a one-input, one-output model, else [`Self::run`].
    pub fn run_batched(&self, inputs: &[Tensor]) -> Result<Vec<Tensor>> {
        match inputs {
            [x] if self.plan.outputs.len() == 1 && self.plan.inputs.len() == 1 => {
                Ok(vec![self.forward_rows(x)?])
            }
            _ => self.run(inputs),
        }
    }

    /// `rows` (`[N, ...]`) through a model with one input and one output,
    /// in cache-sized chunks of rows (`engine::chunks`), in parallel when
    /// more than one thread is allowed, the chunks' outputs joined along
    /// axis 0. A stage whose weights are past the cache (the Nature CNN's
    /// dense layer) runs on larger chunks than the convolutions before it
    /// (`Plan::stages`); an output whose first axis is not the batch is
    /// computed in one chunk. What a Q-network's caller wants; `run` is one
    /// plan call whatever the batch. Errors for a model with more inputs or
    /// outputs, and where [`Self::run`] would.
    pub fn forward_rows(&self, rows: &Tensor) -> Result<Tensor> {
        if let Some(k) = self.fixed_batch() {
            return self.forward_fixed(rows, k);
        }
        let chunk = self.chunk_rows(rows)?;
        let Some(stages) = self.stages(rows, chunk) else {
            let macs = self.plan.macs_per_row(0..self.plan.step_count());
            return legible_core::engine::chunks::forward_in_chunks(rows, chunk, macs, |part| {
                Ok(self.plan.run(&[part])?.swap_remove(0))
            });
        };
        let mut x = rows.clone();
        for stage in stages {
            let macs = self.plan.macs_per_row(stage.steps());
            x = legible_core::engine::chunks::forward_in_chunks(&x, stage.chunk(), macs, |part| {
                self.plan.run_stage(&stage, &part, None)
            })?;
        }
        Ok(x)
    }

    /// [`Self::forward_rows`] on the calling thread, chunk after chunk,
    /// adding each plan step's time to `times` (`Plan::step_times`): where
    /// a forward pass spends its time (`bench --profile`).
    pub fn forward_rows_profiled(&self, rows: &Tensor, times: &mut [plan::StepTime]) -> Result<Tensor> {
        let chunk = self.chunk_rows(rows)?;
        let Some(stages) = self.stages(rows, chunk) else {
            return Ok(self
                .plan
                .run_profiled(std::slice::from_ref(rows), times)?
                .swap_remove(0));
        };
        let mut x = rows.clone();
        for stage in stages {
            let n = x.dims().first().copied().unwrap_or(0);
            // The chunk sizes `forward_in_chunks` uses on one thread.
            let size = n.div_ceil(n.div_ceil(stage.chunk().max(1)).max(1)).max(1);
            let mut parts = Vec::with_capacity(n.div_ceil(size));
            for start in (0..n).step_by(size) {
                let part = x
                    .narrow(0, start, size.min(n - start))
                    .map_err(|e| Error::tensor("splitting the batch", e))?;
                parts.push(self.plan.run_stage(&stage, &part, Some(&mut *times))?);
            }
            x = match parts.len() {
                1 => parts.swap_remove(0),
                _ => Tensor::cat(&parts, 0).map_err(|e| Error::tensor("joining the batch", e))?,
            };
        }
        Ok(x)
    }

    /// The batch a graph exported with a static batch takes: `k` when its
    /// one input's axis 0 is fixed at `k` and its one output's is too (a
    /// `[1, 4] -> [1, 2]` export); None for a symbolic batch.
    pub fn fixed_batch(&self) -> Option<usize> {
        let first = |v: &ValueSpec| v.shape.as_ref()?.first().copied()?.as_known();
        match (self.info.inputs.as_slice(), self.info.outputs.as_slice()) {
            ([i], [o]) => match (first(i), first(o)) {
                (Some(k), Some(ko)) if k == ko && k > 0 => Some(k as usize),
                _ => None,
            },
            _ => None,
        }
    }

    /// `rows` through a static-batch graph in chunks of its `k` rows, the
    /// last chunk padded with copies of its last row and the padding's
    /// outputs dropped: any batch size, as with a symbolic batch.
    fn forward_fixed(&self, rows: &Tensor, k: usize) -> Result<Tensor> {
        let n = rows.dims().first().copied().unwrap_or(0);
        if n == k {
            return Ok(self.plan.run(std::slice::from_ref(rows))?.swap_remove(0));
        }
        let err = |e| Error::tensor("splitting the batch into the graph's fixed batch", e);
        let mut parts = Vec::with_capacity(n.div_ceil(k));
        for start in (0..n).step_by(k) {
            let take = k.min(n - start);
            let mut part = rows.narrow(0, start, take).map_err(err)?;
            if take < k {
                let last = part.narrow(0, take - 1, 1).map_err(err)?;
                let pad: Vec<&Tensor> = std::iter::once(&part)
                    .chain(std::iter::repeat_n(&last, k - take))
                    .collect();
                part = Tensor::cat(&pad, 0).map_err(err)?;
            }
            let out = self.plan.run(&[part])?.swap_remove(0);
            parts.push(out.narrow(0, 0, take).map_err(err)?);
        }
        match parts.len() {
            0 => Err(Error::input("states", "an empty batch")),
            1 => Ok(parts.swap_remove(0)),
            _ => Tensor::cat(&parts, 0).map_err(err),
        }
    }

    /// The stages `forward_rows` runs `rows` through, each with its chunk
    /// size (`Plan::stages`), or `None` to run the whole plan over chunks
    /// of `chunk` rows (an output that is not batch-major: one chunk).
    fn stages(&self, rows: &Tensor, chunk: usize) -> Option<Vec<plan::Stage>> {
        let n = rows.dims().first().copied().unwrap_or(0);
        // No stage runs on fewer rows than `chunk`: a batch within it is
        // one stage in one chunk.
        if n <= chunk {
            return None;
        }
        let device = rows.device();
        self.plan.stages(n, |row_bytes| {
            legible_core::engine::chunks::chunk_rows(row_bytes, device)
        })
    }

    /// The rows per chunk `forward_rows` splits `rows` into, after checking
    /// that the model has one input and one output.
    fn chunk_rows(&self, rows: &Tensor) -> Result<usize> {
        if self.plan.inputs.len() != 1 || self.plan.outputs.len() != 1 {
            return Err(Error::argument(
                "model",
                format!(
                    "forward_rows needs one input and one output; this model has {} and {}",
                    self.plan.inputs.len(),
                    self.plan.outputs.len()
                ),
            ));
        }
        // Only an output whose first axis is the batch may be split and joined.
        let batch_major = self.info.outputs[0]
            .shape
            .as_ref()
            .and_then(|s| s.first())
            .is_some_and(|d| *d == fact::Dim::batch());
        Ok(match batch_major {
            true => legible_core::engine::chunks::chunk_rows(self.plan.row_bytes(), rows.device()),
            false => usize::MAX,
        })
    }
}
