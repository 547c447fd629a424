//! Typed access to a node's attributes, with errors that name the node.

use candle_onnx::onnx::{attribute_proto::AttributeType, AttributeProto, TensorProto};

use crate::error::{Error, Result};

/// A node's attributes as the file gives them, looked up by name. The
/// typed getters return `Ok(None)` for an attribute the node omits and
/// `Err` (a message that names the expected and actual ONNX types, not the
/// node: [`NodeAttrs`] adds it) for one of another type.
#[derive(Clone, Debug, Default)]
pub struct Attrs {
    list: Vec<AttributeProto>,
}

impl Attrs {
    /// Wrap a node's attribute protos (after `widen` rewrote any
    /// half-precision ones).
    pub fn new(list: Vec<AttributeProto>) -> Self {
        Attrs { list }
    }

    /// The attribute names, in file order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.list.iter().map(|a| a.name.as_str())
    }

    /// Refuse integer attributes out of every schema's range, whichever op
    /// reads them: a flag (`transA`, `keepdims`, ...) that is not 0 or 1,
    /// or a size, axis or count past 2^31 - 1 in magnitude (no real model
    /// needs one; a hostile one would be allocated or overflow). Slice's
    /// `starts` / `ends` (INT64_MAX means "to the end") and Constant's
    /// values are data, not sizes, and pass.
    pub fn check_ranges(&self) -> Result<(), String> {
        const FLAGS: &[&str] = &[
            "transA",
            "transB",
            "keepdims",
            "select_last_index",
            "ceil_mode",
            "count_include_pad",
            "noop_with_empty_axes",
            "layout",
            "linear_before_reset",
            "input_forget",
            "allowzero",
            "is_test",
            "training_mode",
            "spatial",
            "storage_order",
        ];
        const DATA: &[&str] = &["starts", "ends", "start", "end", "value_int", "value_ints"];
        let limit = i32::MAX as i64;
        for a in &self.list {
            let values: &[i64] = match AttributeType::try_from(a.r#type) {
                Ok(AttributeType::Int) => std::slice::from_ref(&a.i),
                Ok(AttributeType::Ints) => &a.ints,
                _ => continue,
            };
            let name = a.name.as_str();
            if FLAGS.contains(&name) {
                if let Some(v) = values.iter().find(|&&v| v != 0 && v != 1) {
                    return Err(format!("attribute '{name}' is {v}: it must be 0 or 1"));
                }
            } else if !DATA.contains(&name) {
                if let Some(v) = values.iter().find(|&&v| v.unsigned_abs() > limit as u64) {
                    return Err(format!(
                        "attribute '{name}' holds {v}, out of range (at most {limit} in magnitude)"
                    ));
                }
            }
        }
        Ok(())
    }

    fn get(&self, name: &str) -> Option<&AttributeProto> {
        self.list.iter().find(|a| a.name == name)
    }

    /// Whether the node sets `name`, whatever its type.
    pub fn has(&self, name: &str) -> bool {
        self.get(name).is_some()
    }

    fn typed(&self, name: &str, ty: AttributeType) -> Result<Option<&AttributeProto>, String> {
        match self.get(name) {
            None => Ok(None),
            Some(a) if a.r#type == ty as i32 => Ok(Some(a)),
            Some(a) => Err(format!(
                "attribute '{name}' should be {} but is {}",
                ty.as_str_name(),
                AttributeType::try_from(a.r#type)
                    .map(|t| t.as_str_name())
                    .unwrap_or("of unknown type")
            )),
        }
    }

    /// An `INT` attribute.
    pub fn int(&self, name: &str) -> Result<Option<i64>, String> {
        Ok(self.typed(name, AttributeType::Int)?.map(|a| a.i))
    }

    /// A `FLOAT` attribute.
    pub fn float(&self, name: &str) -> Result<Option<f32>, String> {
        Ok(self.typed(name, AttributeType::Float)?.map(|a| a.f))
    }

    /// An `INTS` attribute (axes, pads, kernel shapes ...).
    pub fn ints(&self, name: &str) -> Result<Option<Vec<i64>>, String> {
        Ok(self.typed(name, AttributeType::Ints)?.map(|a| a.ints.clone()))
    }

    /// A `FLOATS` attribute.
    pub fn floats(&self, name: &str) -> Result<Option<Vec<f32>>, String> {
        Ok(self.typed(name, AttributeType::Floats)?.map(|a| a.floats.clone()))
    }

    /// A `STRING` attribute, decoded as UTF-8 (invalid bytes replaced).
    pub fn string(&self, name: &str) -> Result<Option<String>, String> {
        Ok(self
            .typed(name, AttributeType::String)?
            .map(|a| String::from_utf8_lossy(&a.s).into_owned()))
    }

    /// A `STRINGS` attribute (an RNN's `activations`), each decoded as
    /// UTF-8 (invalid bytes replaced).
    pub fn strings(&self, name: &str) -> Result<Option<Vec<String>>, String> {
        Ok(self.typed(name, AttributeType::Strings)?.map(|a| {
            a.strings
                .iter()
                .map(|s| String::from_utf8_lossy(s).into_owned())
                .collect()
        }))
    }

    /// A `TENSOR` attribute (`Constant`'s `value`) as its unconverted
    /// proto; `Ok(None)` also when the attribute carries no tensor.
    pub fn tensor(&self, name: &str) -> Result<Option<&TensorProto>, String> {
        Ok(self
            .typed(name, AttributeType::Tensor)?
            .and_then(|a| a.t.as_ref()))
    }
}

/// Attribute getters bound to a node, so builders can write
/// `ctx.attrs.int_or("axis", 1)?` and get an error naming the node: each is
/// its [`Attrs`] namesake with a wrong type reported as [`Error::Node`];
/// the `_or` ones fill in the op's default for an omitted attribute.
pub struct NodeAttrs<'a> {
    /// The node's attributes.
    pub attrs: &'a Attrs,
    /// The node's name, as errors give it.
    pub node: &'a str,
    /// The node's `op_type`, as errors give it.
    pub op: &'a str,
}

impl NodeAttrs<'_> {
    fn wrap<T>(&self, r: Result<T, String>) -> Result<T> {
        r.map_err(|reason| Error::node(self.node, self.op, reason))
    }

    /// An `INT` attribute, `default` when omitted.
    pub fn int_or(&self, name: &str, default: i64) -> Result<i64> {
        Ok(self.wrap(self.attrs.int(name))?.unwrap_or(default))
    }

    /// An `INT` attribute, `None` when omitted.
    pub fn int(&self, name: &str) -> Result<Option<i64>> {
        self.wrap(self.attrs.int(name))
    }

    /// A `FLOAT` attribute, `default` when omitted.
    pub fn float_or(&self, name: &str, default: f32) -> Result<f32> {
        Ok(self.wrap(self.attrs.float(name))?.unwrap_or(default))
    }

    /// A `FLOAT` attribute, `None` when omitted.
    pub fn float(&self, name: &str) -> Result<Option<f32>> {
        self.wrap(self.attrs.float(name))
    }

    /// An `INTS` attribute, `None` when omitted.
    pub fn ints(&self, name: &str) -> Result<Option<Vec<i64>>> {
        self.wrap(self.attrs.ints(name))
    }

    /// A `FLOATS` attribute, `None` when omitted.
    pub fn floats(&self, name: &str) -> Result<Option<Vec<f32>>> {
        self.wrap(self.attrs.floats(name))
    }

    /// A `STRING` attribute (UTF-8, lossy), `default` when omitted.
    pub fn string_or(&self, name: &str, default: &str) -> Result<String> {
        Ok(self
            .wrap(self.attrs.string(name))?
            .unwrap_or_else(|| default.to_string()))
    }

    /// A `STRINGS` attribute (UTF-8, lossy), `None` when omitted.
    pub fn strings(&self, name: &str) -> Result<Option<Vec<String>>> {
        self.wrap(self.attrs.strings(name))
    }

    /// A `TENSOR` attribute's proto, unconverted; `None` when omitted.
    pub fn tensor(&self, name: &str) -> Result<Option<&TensorProto>> {
        self.wrap(self.attrs.tensor(name))
    }
}
