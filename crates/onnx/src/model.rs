//! Stage 1 and 2 of the importer: read an ONNX file (external data
//! included) and check it into a `Graph`: values named by index, nodes in
//! topological order, initializers converted to tensors once, the inputs'
//! symbolic batch dimension identified.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_onnx::onnx::{self, tensor_shape_proto::dimension, type_proto, ModelProto};
use prost::Message;

use super::attrs::Attrs;
use super::fact::Dim;
use super::tensor_proto::{self, candle_dtype, elem_type_name, ExternalData};
use super::widen;
use crate::error::{Error, Result};

/// Index of a value (graph input, initializer or node output) in `Graph::values`.
pub type ValueId = usize;

/// One node of a checked graph, its inputs and outputs named by [`ValueId`].
#[derive(Debug, Clone)]
pub struct Node {
    /// As the file names it, or `OPTYPE_i` (`i` its index in the file) when
    /// the file leaves it empty: what errors name.
    pub name: String,
    /// The ONNX operator, e.g. `Gemm`.
    pub op_type: String,
    /// The operator's domain; `""` is the default one (`ai.onnx` is
    /// written as `""`).
    pub domain: String,
    /// `None` for an omitted optional input (an empty name in the file).
    pub inputs: Vec<Option<ValueId>>,
    /// One per declared output; an omitted optional output gets a private
    /// value named `NODE::unusedK`.
    pub outputs: Vec<ValueId>,
    /// Its attributes, half-precision values widened to f32 (`widen`).
    pub attrs: Attrs,
}

/// A run-time input of the graph (not an initializer the file also lists
/// as an input: that is a constant).
#[derive(Debug, Clone)]
pub struct GraphInput {
    /// As the file names it.
    pub name: String,
    /// The value it fills.
    pub value: ValueId,
    /// The dtype the plan computes it in: f32 for a half-precision input.
    pub dtype: DType,
    /// The ONNX element type as written in the file, for messages.
    pub elem_type: String,
    /// The declared shape: each axis a fixed size, or [`Dim::batch`] for
    /// the symbolic batch dimension (or an anonymous axis 0).
    pub shape: Vec<Dim>,
    /// Declared f16/bf16 in the file, computed in f32 (`onnx::widen`):
    /// arrays of this dtype are accepted and widened on the way in.
    pub widened_from: Option<DType>,
}

/// A graph output, in the order the file declares them.
#[derive(Debug, Clone)]
pub struct GraphOutput {
    /// As the file names it.
    pub name: String,
    /// The value it returns (some node's output, an input or an initializer).
    pub value: ValueId,
}

/// A checked ONNX graph: every value named by a [`ValueId`], the nodes in
/// topological order, initializers converted to tensors once (on the load
/// device, half precision widened to f32), and the inputs' one symbolic
/// dimension, the batch, identified. What [`crate::Plan::build`] compiles.
#[derive(Debug)]
pub struct Graph {
    /// The file it was read from (for [`Graph::from_proto`], the path it
    /// was given, for messages).
    pub path: PathBuf,
    /// The file's `producer_name producer_version`, trimmed (empty when
    /// it names none).
    pub producer: String,
    /// The ONNX IR version the file declares.
    pub ir_version: i64,
    /// (domain, version); the default domain is "".
    pub opsets: Vec<(String, i64)>,
    /// The name of every value, indexed by `ValueId`.
    pub values: Vec<String>,
    /// The run-time inputs, in file order.
    pub inputs: Vec<GraphInput>,
    /// In file order; at least one.
    pub outputs: Vec<GraphOutput>,
    /// The constants, in file order, with the value each fills.
    pub initializers: Vec<(ValueId, Tensor)>,
    /// In topological order.
    pub nodes: Vec<Node>,
    /// The name of the symbolic batch dimension, if the inputs have one.
    pub batch_dim_name: Option<String>,
    /// Whether the file's half-precision values were widened to f32
    /// (`onnx::widen`).
    pub widened: bool,
}

impl Graph {
    /// Read and check an ONNX model file; external data is looked up in
    /// its folder. Errors when the file cannot be read or decoded as an
    /// ONNX model, and as [`Graph::from_proto`] does.
    pub fn load(path: &Path, device: &Device) -> Result<Graph> {
        // A regular file, no larger than the memory limit (`limits`).
        let bytes = legible_core::files::read_regular(path)?;
        let model = ModelProto::decode(bytes.as_slice()).map_err(|e| Error::Decode {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        let base = path.parent().unwrap_or_else(|| Path::new("."));
        Graph::from_proto(model, path, base, device)
    }

    /// Check a decoded model. `path` names it in messages; `base_dir` is
    /// where external data is looked up. Errors when the graph is empty,
    /// a value is read but never produced or produced twice, the nodes form
    /// a cycle, an initializer cannot be converted, or an input is not a
    /// tensor with a declared shape whose only dynamic axis is the batch.
    pub fn from_proto(model: ModelProto, path: &Path, base_dir: &Path, device: &Device) -> Result<Graph> {
        let invalid = |reason: String| Error::invalid_model(path, reason);
        let graph = model
            .graph
            .ok_or_else(|| invalid("the file holds no graph (is it an ONNX model?)".into()))?;
        if graph.node.is_empty() && graph.output.is_empty() {
            return Err(invalid("the graph has no nodes and no outputs".into()));
        }
        let opsets: Vec<(String, i64)> = model
            .opset_import
            .iter()
            .map(|o| {
                let d = if o.domain == "ai.onnx" {
                    String::new()
                } else {
                    o.domain.clone()
                };
                (d, o.version)
            })
            .collect();
        check_opsets(&opsets, &graph.node).map_err(invalid)?;

        let mut names = Names::default();

        let mut external = ExternalData::new(base_dir);
        let mut widened = false;
        let mut initializers = Vec::with_capacity(graph.initializer.len());
        let mut is_init = std::collections::HashSet::new();
        for init in &graph.initializer {
            if init.name.is_empty() {
                return Err(invalid("an initializer has no name".into()));
            }
            let t = tensor_proto::to_tensor(init, &mut external, device)?;
            widened |= widen::is_half(t.dtype());
            let t = widen::tensor(t, &format!("initializer '{}'", init.name))?;
            let id = names.id(&init.name);
            is_init.insert(id);
            initializers.push((id, t));
        }
        if !graph.sparse_initializer.is_empty() {
            return Err(invalid("sparse initializers are not supported".into()));
        }

        // Graph inputs; older exporters also list initializers here (as
        // overridable defaults): those are constants, not inputs.
        let mut batch_dim_name: Option<String> = None;
        let mut inputs = Vec::new();
        for vi in &graph.input {
            let id = names.id(&vi.name);
            if is_init.contains(&id) {
                continue;
            }
            let (dtype, elem_type, shape) =
                input_type(vi, &mut batch_dim_name).map_err(|reason| Error::input(&vi.name, reason))?;
            let widened_from = widen::is_half(dtype).then_some(dtype);
            widened |= widened_from.is_some();
            inputs.push(GraphInput {
                name: vi.name.clone(),
                value: id,
                dtype: if widened_from.is_some() { DType::F32 } else { dtype },
                elem_type,
                shape,
                widened_from,
            });
        }

        let mut produced: Vec<bool> = vec![false; names.values.len()];
        for &(id, _) in &initializers {
            produced[id] = true;
        }
        for inp in &inputs {
            produced[inp.value] = true;
        }

        let mut nodes = Vec::with_capacity(graph.node.len());
        for (i, n) in graph.node.iter().enumerate() {
            let name = if n.name.is_empty() {
                format!("{}_{i}", n.op_type)
            } else {
                n.name.clone()
            };
            let node_inputs = n
                .input
                .iter()
                .map(|s| if s.is_empty() { None } else { Some(names.id(s)) })
                .collect();
            let mut attrs = n.attribute.clone();
            widened |= widen::attributes(&n.op_type, &mut attrs, &mut external, device)
                .map_err(|e| invalid(format!("node '{name}' ({}): {e:#}", n.op_type)))?;
            let mut outs = Vec::with_capacity(n.output.len());
            for o in &n.output {
                if o.is_empty() {
                    // An unused optional output: give it a private name.
                    outs.push(names.id(&format!("{name}::unused{}", outs.len())));
                } else {
                    outs.push(names.id(o));
                }
            }
            let attrs = Attrs::new(attrs);
            if n.domain.is_empty() || n.domain == "ai.onnx" {
                attrs
                    .check_ranges()
                    .map_err(|e| Error::node(&name, &n.op_type, e))?;
            }
            nodes.push(Node {
                name,
                op_type: n.op_type.clone(),
                domain: if n.domain == "ai.onnx" {
                    String::new()
                } else {
                    n.domain.clone()
                },
                inputs: node_inputs,
                outputs: outs,
                attrs,
            });
        }
        produced.resize(names.values.len(), false);

        let nodes = topological_order(nodes, &mut produced, &names.values).map_err(invalid)?;

        let mut outputs = Vec::new();
        for vo in &graph.output {
            let id = names
                .get(&vo.name)
                .ok_or_else(|| invalid(format!("graph output '{}' is never produced", vo.name)))?;
            if !produced[id] {
                return Err(invalid(format!("graph output '{}' is never produced", vo.name)));
            }
            outputs.push(GraphOutput {
                name: vo.name.clone(),
                value: id,
            });
        }
        if outputs.is_empty() {
            return Err(invalid("the graph declares no outputs".into()));
        }

        Ok(Graph {
            path: path.to_path_buf(),
            producer: format!("{} {}", model.producer_name, model.producer_version)
                .trim()
                .to_string(),
            ir_version: model.ir_version,
            opsets,
            values: names.values,
            inputs,
            outputs,
            initializers,
            nodes,
            batch_dim_name,
            widened,
        })
    }

    /// The opset version imported for `domain` ("" is the default domain).
    pub fn opset(&self, domain: &str) -> Option<i64> {
        let domain = if domain == "ai.onnx" { "" } else { domain };
        self.opsets.iter().find(|(d, _)| d == domain).map(|(_, v)| *v)
    }

    /// Number of floating-point values held in initializers (weights;
    /// integer initializers are shapes and indices, not parameters).
    pub fn parameter_count(&self) -> usize {
        self.initializers
            .iter()
            .filter(|(_, t)| t.dtype().is_float())
            .map(|(_, t)| t.elem_count())
            .sum()
    }

    /// (op_type, count), most frequent first.
    pub fn op_histogram(&self) -> Vec<(String, usize)> {
        let mut h: HashMap<&str, usize> = HashMap::new();
        for n in &self.nodes {
            *h.entry(n.op_type.as_str()).or_default() += 1;
        }
        let mut v: Vec<(String, usize)> = h.into_iter().map(|(k, c)| (k.to_string(), c)).collect();
        v.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
        v
    }
}

/// The opset imports: the default domain imported once, in the range the
/// importer implements, when any node uses it; every other import once,
/// at a positive version.
fn check_opsets(opsets: &[(String, i64)], nodes: &[onnx::NodeProto]) -> Result<(), String> {
    for (i, (domain, version)) in opsets.iter().enumerate() {
        let shown = if domain.is_empty() { "ai.onnx" } else { domain };
        if opsets[..i].iter().any(|(d, _)| d == domain) {
            return Err(format!("it imports the {shown} opset twice"));
        }
        if domain.is_empty() && !crate::ops::schema::OPSETS.contains(version) {
            let r = crate::ops::schema::OPSETS;
            return Err(format!(
                "it imports ai.onnx opset {version}, outside the opsets {} to {} legible implements",
                r.start(),
                r.end()
            ));
        }
        if *version < 1 {
            return Err(format!("it imports {shown} opset {version}: versions start at 1"));
        }
    }
    let default_used = nodes.iter().any(|n| n.domain.is_empty() || n.domain == "ai.onnx");
    if default_used && !opsets.iter().any(|(d, _)| d.is_empty()) {
        return Err(match opsets.len() {
            0 => "it imports no opset (opset_import is empty): re-export it with an opset".to_string(),
            _ => "its nodes use the default ai.onnx domain, which it does not import".to_string(),
        });
    }
    Ok(())
}

/// Value names interned to indices.
#[derive(Default)]
struct Names {
    values: Vec<String>,
    ids: HashMap<String, ValueId>,
}

impl Names {
    fn id(&mut self, name: &str) -> ValueId {
        if let Some(&id) = self.ids.get(name) {
            return id;
        }
        self.values.push(name.to_string());
        self.ids.insert(name.to_string(), self.values.len() - 1);
        self.values.len() - 1
    }

    fn get(&self, name: &str) -> Option<ValueId> {
        self.ids.get(name).copied()
    }
}

fn input_type(
    vi: &onnx::ValueInfoProto,
    batch: &mut Option<String>,
) -> Result<(DType, String, Vec<Dim>), String> {
    let tensor = match vi.r#type.as_ref().and_then(|t| t.value.as_ref()) {
        Some(type_proto::Value::TensorType(t)) => t,
        Some(_) => return Err("only tensor inputs are supported (not sequences, maps or optionals)".into()),
        None => return Err("the input declares no type".into()),
    };
    let elem_type = elem_type_name(tensor.elem_type);
    let dtype =
        candle_dtype(tensor.elem_type).ok_or_else(|| format!("element type {elem_type} is not supported"))?;
    let shape_proto = tensor.shape.as_ref().ok_or_else(|| {
        "the input declares no shape (rank unknown); re-export with a fixed rank".to_string()
    })?;
    let mut shape = Vec::with_capacity(shape_proto.dim.len());
    for (axis, d) in shape_proto.dim.iter().enumerate() {
        let dim = match &d.value {
            Some(dimension::Value::DimValue(v)) if *v >= 0 => Dim::known(*v),
            Some(dimension::Value::DimValue(v)) => return Err(format!("dimension {axis} is negative ({v})")),
            Some(dimension::Value::DimParam(p)) if !p.is_empty() => match batch {
                None => {
                    *batch = Some(p.clone());
                    Dim::batch()
                }
                Some(b) if b == p => Dim::batch(),
                Some(b) => {
                    return Err(format!(
                        "dimension {axis} is symbolic '{p}' but the batch dimension is already '{b}': legible supports one symbolic dimension, the batch"
                    ))
                }
            },
            // An anonymous dynamic dimension: accepted as the batch on axis 0.
            _ if axis == 0 => {
                if batch.is_none() {
                    *batch = Some("batch".to_string());
                }
                Dim::batch()
            }
            _ => return Err(format!("dimension {axis} has no size: only the batch (axis 0) may be dynamic")),
        };
        shape.push(dim);
    }
    Ok((dtype, elem_type, shape))
}

/// Kahn's algorithm. ONNX requires topological order; we accept any order
/// but refuse cycles and values nothing produces.
fn topological_order(
    nodes: Vec<Node>,
    produced: &mut [bool],
    values: &[String],
) -> Result<Vec<Node>, String> {
    let mut producer: HashMap<ValueId, usize> = HashMap::new();
    for (i, n) in nodes.iter().enumerate() {
        for &o in &n.outputs {
            if produced[o] || producer.insert(o, i).is_some() {
                return Err(format!(
                    "value '{}' is produced twice (node '{}')",
                    values[o], n.name
                ));
            }
        }
    }
    let mut pending: Vec<usize> = vec![0; nodes.len()];
    let mut consumers: Vec<Vec<usize>> = vec![Vec::new(); nodes.len()];
    for (i, n) in nodes.iter().enumerate() {
        for &inp in n.inputs.iter().flatten() {
            if produced[inp] {
                continue;
            }
            match producer.get(&inp) {
                Some(&p) => {
                    pending[i] += 1;
                    consumers[p].push(i);
                }
                None => {
                    return Err(format!(
                        "node '{}' ({}) reads '{}', which no node, input or initializer produces",
                        n.name, n.op_type, values[inp]
                    ))
                }
            }
        }
    }
    let mut ready: std::collections::VecDeque<usize> =
        (0..nodes.len()).filter(|&i| pending[i] == 0).collect();
    let mut order = Vec::with_capacity(nodes.len());
    while let Some(i) = ready.pop_front() {
        order.push(i);
        for &c in &consumers[i] {
            pending[c] -= 1;
            if pending[c] == 0 {
                ready.push_back(c);
            }
        }
    }
    if order.len() != nodes.len() {
        return Err("the graph has a cycle".into());
    }
    for n in &nodes {
        for &o in &n.outputs {
            produced[o] = true;
        }
    }
    let mut slots: Vec<Option<Node>> = nodes.into_iter().map(Some).collect();
    Ok(order
        .into_iter()
        .map(|i| slots[i].take().expect("each node is ordered once"))
        .collect())
}
