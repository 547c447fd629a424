//! Stage 3: compile a checked `Graph` into a `Plan`: a flat list of kernel
//! steps over value slots, built once. Constants and shape arithmetic are
//! folded here, Gemm/MatMul/Conv absorb a following bias Add and activation,
//! and every intermediate is freed right after its last use.

use std::time::{Duration, Instant};

use candle_core::{DType, Device, Tensor};

use super::fact::{shape_string, Dim, Fact};
use super::model::{Graph, ValueId};
use super::ops::activation::Activation;
use super::ops::{Kernel, Registry, RunCtx};

mod build;
mod fusion;
mod stages;
use crate::error::{Error, Result};
pub(crate) use build::unsupported_ops;
pub use stages::Stage;

/// An input of a plan, in the order [`Plan::run`] takes them.
#[derive(Debug, Clone)]
pub struct PlanInput {
    /// As the file names it.
    pub name: String,
    /// The dtype the plan computes it in (f32 for a half-precision input).
    pub dtype: DType,
    /// With the symbolic batch dimension as `Dim::batch()`.
    pub shape: Vec<Dim>,
    /// The file's f16/bf16, computed in f32: arrays of it are accepted.
    pub widened_from: Option<DType>,
    slot: usize,
}

/// An output of a plan, in the order [`Plan::run`] returns them.
#[derive(Debug, Clone)]
pub struct PlanOutput {
    /// As the file names it.
    pub name: String,
    /// What the planner inferred of it: dtype, shape with `N` the batch,
    /// and its value when known at plan time (an output folded to a
    /// constant is returned without a kernel running).
    pub fact: Fact,
    source: Source,
}

#[derive(Debug, Clone)]
enum Source {
    Slot(usize),
    Const(Tensor),
    Dims(Vec<Dim>, bool),
}

#[derive(Debug)]
struct Step {
    node: String,
    label: String,
    kernel: Box<dyn Kernel>,
    inputs: Vec<usize>,
    /// `None` for outputs nothing reads.
    outputs: Vec<Option<usize>>,
    /// Slots whose last reader is this step.
    free: Vec<usize>,
}

/// Wall time spent in one kernel step over [`Plan::run_profiled`] calls.
#[derive(Debug, Clone)]
pub struct StepTime {
    /// The node whose kernel the step runs (fused neighbours are folded
    /// into it).
    pub node: String,
    /// The step's label after fusion, e.g. `Gemm+Relu` or `Mul*Conv`.
    pub label: String,
    /// Wall time summed over the calls.
    pub total: Duration,
    /// How many times the step ran: once per chunk of each forward pass.
    pub calls: u64,
}

/// A model compiled for one device, ready to run at any batch size.
#[derive(Debug)]
pub struct Plan {
    /// In the order [`Plan::run`] takes them.
    pub inputs: Vec<PlanInput>,
    /// In the graph's order, as [`Plan::run`] returns them.
    pub outputs: Vec<PlanOutput>,
    device: Device,
    /// Constants read by kernels at run time, placed in their slots per call.
    constants: Vec<(usize, Tensor)>,
    /// Shape values read by kernels at run time, materialised per call.
    dims: Vec<(usize, Vec<Dim>, bool)>,
    steps: Vec<Step>,
    n_slots: usize,
    row_bytes: Option<usize>,
    /// Where a forward pass may be cut into stages (`stages.rs`).
    cuts: Vec<stages::Cut>,
    step_sizes: Vec<stages::StepSize>,
}

/// A kernel step before fusion and liveness.
struct Draft {
    node: String,
    op: String,
    kernel: Box<dyn Kernel>,
    inputs: Vec<ValueId>,
    outputs: Vec<ValueId>,
    /// The activation this node computes, if a producer may absorb it.
    activation: Option<Activation>,
    /// For `Add(x, c)` with a constant `c`: (x, c).
    bias_add: Option<(ValueId, Tensor)>,
    /// For `Mul(x, s)` / `Div(x, 1/s)` with a constant float scalar: (x, s).
    input_scale: Option<(ValueId, f32)>,
}

impl Plan {
    /// Compile `graph` with the standard op registry ([`Registry::standard`]).
    /// Errors on ops no builder exists for (reported together) and on
    /// whatever a builder refuses (attributes, dtypes, shapes), naming the node.
    pub fn build(graph: &Graph, device: &Device) -> Result<Plan> {
        Plan::build_with(graph, device, &Registry::standard())
    }

    /// Compile `graph` with the ops of `registry`, pass by pass
    /// (`build.rs`): check every op is known, build each node (folding
    /// constants), fuse, place constants, schedule and free slots.
    pub fn build_with(graph: &Graph, device: &Device, registry: &Registry) -> Result<Plan> {
        build::build(graph, device, registry)
    }

    /// The largest intermediate value of one batch row, in bytes, when every
    /// value's size is `N x` a known per-row size (`None` otherwise): what
    /// a caller splitting a large batch into cache-sized chunks needs.
    pub fn row_bytes(&self) -> Option<usize> {
        self.row_bytes
    }

    /// Where the constants live and the kernels run; inputs on another
    /// device are copied here.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Kernel labels in execution order (after fusion), for `inspect`.
    pub fn step_labels(&self) -> Vec<String> {
        self.steps.iter().map(|s| s.label.clone()).collect()
    }

    /// The plan as a chain of dense layers (one f32 input `[N, K]`, each
    /// step a `Linear` reading the previous step's output, the last one
    /// the only output; before the first, only steps that give the rows
    /// back unchanged, [`Kernel::keeps_rows`]),
    /// or `None` when it is anything else.
    pub fn dense_chain(&self) -> Option<Vec<legible_core::engine::dense::DenseLayer>> {
        let [input] = self.inputs.as_slice() else {
            return None;
        };
        let [output] = self.outputs.as_slice() else {
            return None;
        };
        let plain_rows = input.dtype == DType::F32
            && input.shape.len() == 2
            && input.shape[0] == Dim::batch()
            && input.shape[1].as_known().is_some();
        if !plain_rows || !self.constants.is_empty() || !self.dims.is_empty() || self.steps.is_empty() {
            return None;
        }
        let features = input.shape[1].as_known()? as usize;
        let mut current = input.slot;
        let mut layers = Vec::with_capacity(self.steps.len());
        for step in &self.steps {
            if step.inputs != [current] || step.outputs.len() != 1 {
                return None;
            }
            // Ops that give the [N, F] rows back unchanged (the legacy
            // exporter's Cast/Flatten) may come before the first layer.
            if layers.is_empty() && step.kernel.keeps_rows(features) {
                current = step.outputs[0]?;
                continue;
            }
            layers.push(step.kernel.as_dense()?);
            current = step.outputs[0]?;
        }
        match output.source {
            Source::Slot(s) if s == current && !layers.is_empty() => Some(layers),
            _ => None,
        }
    }

    /// The batch size the inputs imply, after checking dtype and shape:
    /// an error names the input whose count, dtype or shape does not match
    /// the declaration, or whose batch size differs from another's. 1 for
    /// a model without a batch dimension. A one-element `[1]` array is
    /// taken for an input declared as a scalar (`[]`).
    pub fn bind(&self, inputs: &[Tensor]) -> Result<usize> {
        if inputs.len() != self.inputs.len() {
            return Err(Error::argument(
                "inputs",
                format!(
                    "the model takes {} input(s) ({}), got {}",
                    self.inputs.len(),
                    self.inputs
                        .iter()
                        .map(|i| i.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", "),
                    inputs.len()
                ),
            ));
        }
        let mut batch: Option<usize> = None;
        for (spec, t) in self.inputs.iter().zip(inputs) {
            if t.dtype() != spec.dtype && Some(t.dtype()) != spec.widened_from {
                return Err(Error::input(
                    &spec.name,
                    format!("expected dtype {:?}, got {:?}", spec.dtype, t.dtype()),
                ));
            }
            let dims = t.dims();
            let mismatch = || {
                Error::input(
                    &spec.name,
                    format!(
                        "expected shape {} (N = batch), got {dims:?}",
                        shape_string(&spec.shape)
                    ),
                )
            };
            // A declared scalar given as one element (`[1]`, as numpy code
            // and onnx's own test data hand it over) is that scalar.
            if spec.shape.is_empty() && dims == [1] {
                continue;
            }
            if dims.len() != spec.shape.len() {
                return Err(mismatch());
            }
            for (&actual, want) in dims.iter().zip(&spec.shape) {
                match *want {
                    Dim::Affine { coeff: 0, offset } => {
                        if actual as i64 != offset {
                            return Err(mismatch());
                        }
                    }
                    Dim::Affine { coeff, offset } => {
                        let rest = actual as i64 - offset;
                        if rest % coeff != 0 || rest / coeff < 1 {
                            return Err(mismatch());
                        }
                        let n = (rest / coeff) as usize;
                        match batch {
                            Some(b) if b != n => {
                                return Err(Error::input(
                                    &spec.name,
                                    format!("batch size {n} differs from another input's batch size {b}"),
                                ))
                            }
                            _ => batch = Some(n),
                        }
                    }
                    Dim::Unknown => {}
                }
            }
        }
        Ok(batch.unwrap_or(1))
    }

    /// Run one forward pass. Inputs in the order of `self.inputs`, outputs
    /// in that of `self.outputs`. Errors as [`Plan::bind`] does, or when a
    /// kernel fails (naming its node and input shapes).
    pub fn run(&self, inputs: &[Tensor]) -> Result<Vec<Tensor>> {
        self.run_timed(inputs, None)
    }

    /// Kernel steps in the plan (what `inspect --plan` lists).
    pub fn step_count(&self) -> usize {
        self.steps.len()
    }

    /// One empty [`StepTime`] per kernel step, for [`Self::run_profiled`].
    pub fn step_times(&self) -> Vec<StepTime> {
        self.steps
            .iter()
            .map(|s| StepTime {
                node: s.node.clone(),
                label: s.label.clone(),
                total: Duration::ZERO,
                calls: 0,
            })
            .collect()
    }

    /// [`Self::run`], adding each step's wall time to `times` (from
    /// [`Self::step_times`]): what `bench --profile` reports.
    pub fn run_profiled(&self, inputs: &[Tensor], times: &mut [StepTime]) -> Result<Vec<Tensor>> {
        if times.len() != self.steps.len() {
            return Err(Error::argument(
                "times",
                format!(
                    "{} step timers for a plan of {} steps",
                    times.len(),
                    self.steps.len()
                ),
            ));
        }
        self.run_timed(inputs, Some(times))
    }

    fn run_timed(&self, inputs: &[Tensor], times: Option<&mut [StepTime]>) -> Result<Vec<Tensor>> {
        let batch = self.bind(inputs)?;
        let mut slots = self.fresh_slots(batch)?;
        for (spec, t) in self.inputs.iter().zip(inputs) {
            slots[spec.slot] = Some(self.prepare_input(spec, t)?);
        }
        self.run_steps(0..self.steps.len(), &mut slots, batch, times)?;
        self.outputs
            .iter()
            .map(|o| match &o.source {
                Source::Slot(s) => Ok(slots[*s].clone().expect("graph outputs are kept to the end")),
                Source::Const(t) => Ok(t.clone()),
                Source::Dims(v, scalar) => materialize(v, *scalar, batch, &self.device),
            })
            .collect()
    }

    /// Steps `stage.steps` alone, on `x` in the stage's input slot, giving
    /// the value in its output slot: one stage of a forward pass cut by
    /// [`Plan::stages`] (the first stage takes the plan's input, checked as
    /// [`Plan::run`] checks it).
    pub fn run_stage(&self, stage: &Stage, x: &Tensor, times: Option<&mut [StepTime]>) -> Result<Tensor> {
        let (batch, x) = match self.inputs.iter().find(|i| i.slot == stage.input) {
            Some(spec) => (self.bind(std::slice::from_ref(x))?, self.prepare_input(spec, x)?),
            None => (x.dims().first().copied().unwrap_or(1), x.clone()),
        };
        let mut slots = self.fresh_slots(batch)?;
        slots[stage.input] = Some(x);
        self.run_steps(stage.steps.clone(), &mut slots, batch, times)?;
        Ok(slots[stage.output]
            .take()
            .expect("a stage's output is kept to its end"))
    }

    /// An input as the plan computes it: widened from half precision, on
    /// the plan's device (its dtype and shape checked by `bind`).
    fn prepare_input(&self, spec: &PlanInput, t: &Tensor) -> Result<Tensor> {
        let scalar;
        let t = if spec.shape.is_empty() && t.dims() == [1] {
            scalar = t
                .reshape(())
                .map_err(|e| Error::tensor(format!("input '{}' as the scalar it declares", spec.name), e))?;
            &scalar
        } else {
            t
        };
        let widened;
        let t = if t.dtype() != spec.dtype {
            widened = t
                .to_dtype(spec.dtype)
                .map_err(|e| Error::tensor(format!("widening input '{}' to f32", spec.name), e))?;
            &widened
        } else {
            t
        };
        if t.device().same_device(&self.device) {
            Ok(t.clone())
        } else {
            t.to_device(&self.device)
                .map_err(|e| Error::tensor(format!("moving input '{}' to the device", spec.name), e))
        }
    }

    /// The slots of one call, with the constants and shape values kernels
    /// read placed in them.
    fn fresh_slots(&self, batch: usize) -> Result<Vec<Option<Tensor>>> {
        let mut slots: Vec<Option<Tensor>> = vec![None; self.n_slots];
        for (slot, t) in &self.constants {
            slots[*slot] = Some(t.clone());
        }
        for (slot, values, scalar) in &self.dims {
            slots[*slot] = Some(materialize(values, *scalar, batch, &self.device)?);
        }
        Ok(slots)
    }

    fn run_steps(
        &self,
        steps: std::ops::Range<usize>,
        slots: &mut [Option<Tensor>],
        batch: usize,
        mut times: Option<&mut [StepTime]>,
    ) -> Result<()> {
        let ctx = RunCtx { batch };
        let mut args: Vec<Tensor> = Vec::with_capacity(8);
        for (k, step) in self.steps.iter().enumerate().take(steps.end).skip(steps.start) {
            let started = times.as_ref().map(|_| Instant::now());
            args.clear();
            for &i in &step.inputs {
                args.push(slots[i].clone().expect("planner orders producers before readers"));
            }
            let outs = step.kernel.run(&args, &ctx).map_err(|source| Error::Kernel {
                node: step.node.clone(),
                op: step.label.clone(),
                shapes: args
                    .iter()
                    .map(|a| format!("{:?}", a.dims()))
                    .collect::<Vec<_>>()
                    .join(" "),
                source: Box::new(source),
            })?;
            if outs.len() < step.outputs.iter().filter(|o| o.is_some()).count() {
                return Err(Error::node(
                    &step.node,
                    &step.label,
                    "kernel returned too few outputs",
                ));
            }
            for (slot, t) in step.outputs.iter().zip(outs) {
                if let Some(s) = slot {
                    slots[*s] = Some(t);
                }
            }
            for &f in &step.free {
                slots[f] = None;
            }
            if let (Some(times), Some(started)) = (times.as_deref_mut(), started) {
                times[k].total += started.elapsed();
                times[k].calls += 1;
            }
        }
        Ok(())
    }
}

/// Bytes per batch row of a value shaped `[N, known...]`; 0 for a value
/// without the batch axis (a constant's size does not grow with N); `None`
/// when the size is unknown.
fn batch_row_bytes(f: &Fact) -> Option<usize> {
    let shape = f.shape.as_ref()?;
    let mut per_row = f.dtype.size_in_bytes();
    let mut batched = false;
    for (i, d) in shape.iter().enumerate() {
        match *d {
            Dim::Affine { coeff: 0, offset } => per_row = per_row.checked_mul(offset.max(0) as usize)?,
            // A batch folded into the first axis (`[3N, ...]` after a
            // reshape) holds `coeff` rows' worth per batch row.
            Dim::Affine { coeff, offset: 0 } if i == 0 && coeff > 0 => {
                per_row = per_row.checked_mul(coeff as usize)?;
                batched = true;
            }
            _ => return None,
        }
    }
    Some(if batched { per_row } else { 0 })
}

fn materialize(values: &[Dim], scalar: bool, batch: usize, device: &Device) -> Result<Tensor> {
    let v: Vec<i64> = values
        .iter()
        .map(|d| {
            d.eval(batch)
                .ok_or_else(|| Error::argument("shape", format!("dimension {d} has no value")))
        })
        .collect::<Result<_>>()?;
    let t = if scalar {
        Tensor::new(v[0], device)
    } else {
        Tensor::new(v.as_slice(), device)
    };
    t.map_err(|e| Error::tensor("materialising a shape value", e))
}

// A plan is shared by the threads that serve requests.
const _: fn() = || {
    fn shared<T: Send + Sync>() {}
    shared::<Plan>();
};
