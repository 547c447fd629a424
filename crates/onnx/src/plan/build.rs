//! `Plan::build_with`, pass by pass: each pass is one function here, run in
//! this order by [`build`].
//!
//! 1. [`check_supported`]: every op has a builder, or all the unknown ones
//!    are reported together;
//! 2. [`build_nodes`]: each node's builder on the facts of its inputs, a
//!    kernel whose inputs are all constant run now (constant folding);
//! 3. [`fuse_steps`]: the planner's rewrites (`fusion.rs`);
//! 4. [`place_constants`]: the constants and shape values kernels read,
//!    put in their slots at the start of each call;
//! 5. [`schedule`]: the steps with each slot freed after its last reader;
//! 6. [`plan_io`]: the plan's inputs and outputs.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};

use super::fusion::{fuse, fuse_embedding_convs, fuse_input_scales, fuse_log_sum_exp, prefer_channels_last};
use super::{batch_row_bytes, stages, Draft, Plan, PlanInput, PlanOutput, Source, Step};
use crate::attrs::NodeAttrs;
use crate::error::{Error, Result, UnsupportedOp};
use crate::fact::{Dim, Fact, Known};
use crate::model::{Graph, ValueId};
use crate::ops::{BuildCtx, Built, Kernel, Registry, RunCtx};

pub(super) fn build(graph: &Graph, device: &Device, registry: &Registry) -> Result<Plan> {
    check_supported(graph, registry)?;
    let (mut drafts, facts) = build_nodes(graph, device, registry)?;
    let graph_outputs: Vec<ValueId> = graph.outputs.iter().map(|o| o.value).collect();
    fuse_steps(&mut drafts, &graph_outputs, &facts, device);
    let placed = place_constants(graph, &drafts, &facts, device)?;
    let (steps, row_bytes) = schedule(drafts, graph, &graph_outputs, &facts);
    let input_slots: Vec<usize> = graph.inputs.iter().map(|i| i.value).collect();
    let cuts = stages::find_cuts(&steps, &input_slots, &graph_outputs, &facts);
    let step_sizes = stages::step_sizes(&steps, &facts);
    let (inputs, outputs) = plan_io(graph, &facts, &placed);
    Ok(Plan {
        inputs,
        outputs,
        device: device.clone(),
        constants: placed.constants,
        dims: placed.dims,
        steps,
        n_slots: graph.values.len(),
        row_bytes,
        cuts,
        step_sizes,
    })
}

/// Pass 1: every op has a builder.
fn check_supported(graph: &Graph, registry: &Registry) -> Result<()> {
    let unsupported = unsupported_ops(graph, registry);
    if unsupported.is_empty() {
        Ok(())
    } else {
        Err(Error::Unsupported { ops: unsupported })
    }
}

/// Every node no builder is registered for, reported together.
pub(crate) fn unsupported_ops(graph: &Graph, registry: &Registry) -> Vec<UnsupportedOp> {
    let mut seen = std::collections::HashSet::new();
    graph
        .nodes
        .iter()
        .filter(|n| registry.get(&n.domain, &n.op_type).is_none())
        .filter(|n| seen.insert((n.domain.clone(), n.op_type.clone(), n.name.clone())))
        .map(|n| UnsupportedOp {
            op_type: n.op_type.clone(),
            domain: n.domain.clone(),
            node: n.name.clone(),
            opset: graph.opset(&n.domain).unwrap_or(0),
        })
        .collect()
}

/// Pass 2: build every node in topological order. Returns the kernel steps
/// still to run and the fact of every value (constants folded in).
fn build_nodes(
    graph: &Graph,
    device: &Device,
    registry: &Registry,
) -> Result<(Vec<Draft>, Vec<Option<Fact>>)> {
    let mut facts: Vec<Option<Fact>> = vec![None; graph.values.len()];
    for (id, t) in &graph.initializers {
        facts[*id] = Some(Fact::constant(t.clone()));
    }
    for inp in &graph.inputs {
        facts[inp.value] = Some(Fact::new(inp.dtype, inp.shape.clone()));
    }

    let mut drafts: Vec<Draft> = Vec::new();
    // Bytes of the constants folded so far: together they must fit the
    // memory limit too, not only one by one.
    let mut folded_bytes = 0usize;
    for node in &graph.nodes {
        check_arity(node)?;
        let opset = graph.opset(&node.domain).unwrap_or(1);
        let build = registry
            .get(&node.domain, &node.op_type)
            .expect("checked by unsupported_ops");
        let inputs: Vec<Option<Fact>> = node
            .inputs
            .iter()
            .map(|v| v.map(|id| facts[id].clone().expect("topological order defines inputs first")))
            .collect();
        let ctx = BuildCtx {
            node: &node.name,
            op: &node.op_type,
            opset,
            attrs: NodeAttrs {
                attrs: &node.attrs,
                node: &node.name,
                op: &node.op_type,
            },
            inputs: &inputs,
            n_outputs: node.outputs.len(),
            device,
        };
        let built = build(&ctx)?;
        let outs = match built {
            Built::Folded(outs) => outs,
            Built::Kernel {
                kernel,
                inputs: used,
                outputs,
            } => {
                // Before anything runs, at plan time (folding) or per call.
                for (i, f) in outputs.iter().enumerate() {
                    check_fact_size(&ctx, i, f)?;
                }
                let used_ids: Vec<ValueId> = used
                    .iter()
                    .map(|&i| match node.inputs.get(i).copied().flatten() {
                        Some(id) => Ok(id),
                        None => Err(ctx.err(format!("kernel asked for input {i}, which is absent"))),
                    })
                    .collect::<Result<_>>()?;
                if let Some(folded) = fold_constants(&ctx, kernel.as_ref(), &used_ids, &facts, &outputs)? {
                    folded
                } else {
                    let activation = crate::ops::activation::of_node(&ctx)?;
                    let bias_add = bias_operand(&node.op_type, &node.inputs, &facts);
                    let input_scale = scale_operand(&node.op_type, &node.inputs, &facts);
                    drafts.push(Draft {
                        node: node.name.clone(),
                        op: node.op_type.clone(),
                        kernel,
                        inputs: used_ids,
                        outputs: node.outputs.clone(),
                        activation,
                        bias_add,
                        input_scale,
                    });
                    outputs
                }
            }
        };
        if outs.len() != node.outputs.len() {
            return Err(ctx.err(format!(
                "produced {} outputs for {} declared",
                outs.len(),
                node.outputs.len()
            )));
        }
        for (&id, f) in node.outputs.iter().zip(outs) {
            if let Some(t) = f.as_const() {
                folded_bytes = folded_bytes.saturating_add(t.elem_count() * t.dtype().size_in_bytes());
                legible_core::limits::check_bytes(
                    &format!(
                        "the constants folded up to node '{}' ({})",
                        node.name, node.op_type
                    ),
                    folded_bytes as u64,
                )?;
            }
            facts[id] = Some(f);
        }
    }
    Ok((drafts, facts))
}

/// Pass 3: the rewrites of `fusion.rs`; the embedding and channels-last
/// ones only where the host kernels run.
fn fuse_steps(drafts: &mut Vec<Draft>, graph_outputs: &[ValueId], facts: &[Option<Fact>], device: &Device) {
    fuse_log_sum_exp(drafts, graph_outputs, facts);
    fuse_input_scales(drafts, graph_outputs, facts);
    fuse(drafts, graph_outputs, facts);
    if legible_core::engine::host::is_host(device) {
        fuse_embedding_convs(drafts, graph_outputs, facts);
        prefer_channels_last(drafts, graph_outputs, facts);
    }
}

/// What [`place_constants`] found: the values no step produces.
struct Placed {
    constants: Vec<(usize, Tensor)>,
    dims: Vec<(usize, Vec<Dim>, bool)>,
    /// Per value: written by a step.
    from_kernel: Vec<bool>,
    /// Per value: a graph input.
    is_input: Vec<bool>,
}

/// Pass 4: constants and shape values that steps read get slots filled at
/// the start of each call.
fn place_constants(
    graph: &Graph,
    drafts: &[Draft],
    facts: &[Option<Fact>],
    device: &Device,
) -> Result<Placed> {
    let mut constants = Vec::new();
    let mut dims = Vec::new();
    let mut from_kernel = vec![false; graph.values.len()];
    for d in drafts {
        for &o in &d.outputs {
            from_kernel[o] = true;
        }
    }
    let mut is_input = vec![false; graph.values.len()];
    for i in &graph.inputs {
        is_input[i.value] = true;
    }
    let mut placed = vec![false; graph.values.len()];
    for d in drafts {
        for &i in &d.inputs {
            if from_kernel[i] || is_input[i] || placed[i] {
                continue;
            }
            placed[i] = true;
            match &facts[i].as_ref().expect("every read value has a fact").known {
                Known::Const(t) => constants.push((
                    i,
                    t.to_device(device)
                        .map_err(|e| Error::tensor("moving a constant to the device", e))?,
                )),
                Known::Dims(v) => dims.push((
                    i,
                    v.clone(),
                    facts[i].as_ref().map(|f| f.is_scalar_valued()).unwrap_or(false),
                )),
                Known::Nothing => unreachable!("a value with no producer and no known content"),
            }
        }
    }
    Ok(Placed {
        constants,
        dims,
        from_kernel,
        is_input,
    })
}

/// Pass 5: the steps, each slot freed after its last reader (graph outputs
/// live to the end), and the plan's bytes per batch row.
fn schedule(
    drafts: Vec<Draft>,
    graph: &Graph,
    graph_outputs: &[ValueId],
    facts: &[Option<Fact>],
) -> (Vec<Step>, Option<usize>) {
    let mut last_use: HashMap<usize, usize> = HashMap::new();
    for (s, d) in drafts.iter().enumerate() {
        for &i in &d.inputs {
            last_use.insert(i, s);
        }
    }
    let mut read_later: Vec<bool> = vec![false; graph.values.len()];
    for d in &drafts {
        for &i in &d.inputs {
            read_later[i] = true;
        }
    }
    for &o in graph_outputs {
        read_later[o] = true;
        last_use.remove(&o);
    }
    // The largest intermediate whose size is known; a value of unknown
    // size (a reshape to `[N, -1]` computed at run time) is usually the
    // same bytes as its known producer, so it does not void the estimate.
    let row_bytes = drafts
        .iter()
        .flat_map(|d| d.outputs.iter())
        .filter_map(|&o| facts[o].as_ref())
        .filter_map(batch_row_bytes)
        .max();
    let mut steps: Vec<Step> = drafts
        .into_iter()
        .map(|d| Step {
            label: d.op,
            node: d.node,
            kernel: d.kernel,
            inputs: d.inputs,
            outputs: d.outputs.iter().map(|&o| read_later[o].then_some(o)).collect(),
            free: Vec::new(),
        })
        .collect();
    for (slot, s) in last_use {
        steps[s].free.push(slot);
    }
    (steps, row_bytes)
}

/// Pass 6: the plan's inputs, and its outputs with where each comes from (a
/// slot, or a value known at plan time).
fn plan_io(graph: &Graph, facts: &[Option<Fact>], placed: &Placed) -> (Vec<PlanInput>, Vec<PlanOutput>) {
    let inputs = graph
        .inputs
        .iter()
        .map(|i| PlanInput {
            name: i.name.clone(),
            dtype: i.dtype,
            shape: i.shape.clone(),
            widened_from: i.widened_from,
            slot: i.value,
        })
        .collect();
    let outputs = graph
        .outputs
        .iter()
        .map(|o| {
            let fact = facts[o.value].clone().expect("graph outputs are produced");
            let source = if placed.from_kernel[o.value] || placed.is_input[o.value] {
                Source::Slot(o.value)
            } else {
                match &fact.known {
                    Known::Const(t) => Source::Const(t.clone()),
                    Known::Dims(v) => Source::Dims(v.clone(), fact.is_scalar_valued()),
                    Known::Nothing => unreachable!("an output with no producer"),
                }
            };
            PlanOutput {
                name: o.name.clone(),
                fact,
                source,
            }
        })
        .collect();
    (inputs, outputs)
}

/// Refuse a default-domain node listing more or fewer inputs or outputs
/// than its operator's schema allows (`ops::schema`).
fn check_arity(node: &crate::model::Node) -> Result<()> {
    if !node.domain.is_empty() {
        return Ok(());
    }
    let Some((ins, outs)) = crate::ops::schema::arity(&node.op_type) else {
        return Ok(());
    };
    let (i, o) = (node.inputs.len(), node.outputs.len());
    if !ins.contains(&i) || !outs.contains(&o) {
        return Err(Error::node(
            &node.name,
            &node.op_type,
            format!(
                "lists {i} input(s) and {o} output(s); {} takes {} input(s) and {} output(s)",
                node.op_type,
                crate::ops::schema::describe(&ins),
                crate::ops::schema::describe(&outs)
            ),
        ));
    }
    Ok(())
}

/// Refuse an output whose declared shape (at batch size 1) passes the
/// memory limit or overflows, before a kernel allocates it: the sizes come
/// from the file (a Conv's pads, an Expand's target, a Tile's repeats).
fn check_fact_size(ctx: &BuildCtx, output: usize, fact: &Fact) -> Result<()> {
    let Some(shape) = &fact.shape else {
        return Ok(());
    };
    let dims: Vec<usize> = shape
        .iter()
        .map(|d| d.eval(1).map_or(1, |v| usize::try_from(v).unwrap_or(0)))
        .collect();
    let what = format!("node '{}' ({}) output {output}", ctx.node, ctx.op);
    legible_core::limits::check_elements(&what, &dims, fact.dtype.size_in_bytes())?;
    Ok(())
}

/// Run a kernel at plan time when all it reads is constant and its output
/// shapes do not depend on the batch.
fn fold_constants(
    ctx: &BuildCtx,
    kernel: &dyn Kernel,
    used: &[ValueId],
    facts: &[Option<Fact>],
    outputs: &[Fact],
) -> Result<Option<Vec<Fact>>> {
    let consts: Option<Vec<Tensor>> = used
        .iter()
        .map(|&id| facts[id].as_ref().and_then(|f| f.as_const().cloned()))
        .collect();
    let Some(consts) = consts else { return Ok(None) };
    if outputs.iter().any(|o| o.known_shape().is_none()) {
        return Ok(None);
    }
    let outs = kernel
        .run(&consts, &RunCtx { batch: 1 })
        .map_err(|source| Error::Kernel {
            node: ctx.node.to_string(),
            op: ctx.op.to_string(),
            shapes: consts
                .iter()
                .map(|c| format!("{:?}", c.dims()))
                .collect::<Vec<_>>()
                .join(" "),
            source: Box::new(source),
        })?;
    Ok(Some(outs.into_iter().map(Fact::constant).collect()))
}

fn bias_operand(op: &str, inputs: &[Option<ValueId>], facts: &[Option<Fact>]) -> Option<(ValueId, Tensor)> {
    if op != "Add" || inputs.len() != 2 {
        return None;
    }
    let (a, b) = (inputs[0]?, inputs[1]?);
    let konst = |id: ValueId| facts[id].as_ref().and_then(|f| f.as_const().cloned());
    match (konst(a), konst(b)) {
        (None, Some(c)) => Some((a, c)),
        (Some(c), None) => Some((b, c)),
        _ => None,
    }
}

/// For `Mul(x, s)`, `Mul(s, x)` or `Div(x, d)` with a constant float scalar:
/// (x, s) (`s = 1 / d` for Div). Only when the result keeps x's shape.
fn scale_operand(op: &str, inputs: &[Option<ValueId>], facts: &[Option<Fact>]) -> Option<(ValueId, f32)> {
    if inputs.len() != 2 {
        return None;
    }
    let (a, b) = (inputs[0]?, inputs[1]?);
    let scalar = |id: ValueId| -> Option<f32> {
        let t = facts[id].as_ref()?.as_const()?;
        if t.elem_count() != 1 || !t.dtype().is_float() {
            return None;
        }
        t.flatten_all()
            .ok()?
            .to_dtype(DType::F32)
            .ok()?
            .to_vec1::<f32>()
            .ok()?
            .first()
            .copied()
    };
    let (x, s) = match op {
        "Mul" => match (scalar(a), scalar(b)) {
            (None, Some(s)) => (a, s),
            (Some(s), None) => (b, s),
            _ => return None,
        },
        "Div" => (a, 1.0 / scalar(b).filter(|d| *d != 0.0)?),
        _ => return None,
    };
    let fx = facts[x].as_ref()?;
    (fx.dtype == DType::F32 && s.is_finite()).then_some((x, s))
}
