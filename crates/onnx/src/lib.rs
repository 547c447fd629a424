//! ONNX import, in three stages (see ARCHITECTURE.md):
//! protobuf with external data (`tensor_proto`) -> checked `model::Graph`
//! -> prepared `plan::Plan` of candle kernels (`ops`, one file per family).

pub mod attrs;
pub mod fact;
pub mod model;
pub mod ops;
pub mod plan;
pub mod tensor_proto;
pub mod widen;

use std::path::Path;

use candle_core::{DType, Device, Tensor};

use fact::{shape_string, Dim};
use legible_core::error::{Result, UnsupportedOp};
use model::Graph;
use ops::Registry;
use plan::Plan;

/// A loaded ONNX model: what `inspect` reports, and the plan that runs it.
#[derive(Debug)]
pub struct OnnxModel {
    pub info: ModelInfo,
    pub plan: Plan,
}

/// A value's declared name, dtype and (symbolic) shape.
#[derive(Debug, Clone)]
pub struct ValueSpec {
    pub name: String,
    pub dtype: DType,
    pub shape: Option<Vec<Dim>>,
}

impl ValueSpec {
    pub fn shape_string(&self) -> String {
        self.shape
            .as_deref()
            .map(shape_string)
            .unwrap_or_else(|| "[?]".to_string())
    }
}

#[derive(Debug, Clone)]
pub struct ModelInfo {
    pub path: std::path::PathBuf,
    pub producer: String,
    pub ir_version: i64,
    pub opsets: Vec<(String, i64)>,
    pub inputs: Vec<ValueSpec>,
    /// Output shapes are those the planner inferred (empty before planning).
    pub outputs: Vec<ValueSpec>,
    pub op_histogram: Vec<(String, usize)>,
    pub parameter_count: usize,
    pub unsupported: Vec<UnsupportedOp>,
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
    /// Read, check and compile a model for `device`.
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

    /// A model with one input and one output, both batch-major: `rows`
    /// through the plan in cache-sized chunks (`engine::chunks`), in
    /// parallel when more than one thread is allowed. A stage whose weights
    /// are past the cache (the Nature CNN's dense layer) runs on larger
    /// chunks than the convolutions before it (`Plan::stages`). What a
    /// Q-network's caller wants; `run` is one plan call whatever the batch.
    pub fn forward_rows(&self, rows: &Tensor) -> Result<Tensor> {
        let chunk = self.chunk_rows(rows)?;
        let Some(stages) = self.stages(rows, chunk) else {
            return legible_core::engine::chunks::forward_in_chunks(rows, chunk, |part| {
                Ok(self.plan.run(&[part])?.swap_remove(0))
            });
        };
        let mut x = rows.clone();
        for stage in stages {
            x = legible_core::engine::chunks::forward_in_chunks(&x, stage.chunk(), |part| {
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
                    .map_err(|e| legible_core::Error::tensor("splitting the batch", e))?;
                parts.push(self.plan.run_stage(&stage, &part, Some(&mut *times))?);
            }
            x = match parts.len() {
                1 => parts.swap_remove(0),
                _ => {
                    Tensor::cat(&parts, 0).map_err(|e| legible_core::Error::tensor("joining the batch", e))?
                }
            };
        }
        Ok(x)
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
            return Err(legible_core::Error::argument(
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
