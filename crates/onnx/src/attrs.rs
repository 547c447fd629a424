//! Typed access to a node's attributes, with errors that name the node.

use candle_onnx::onnx::{attribute_proto::AttributeType, AttributeProto, TensorProto};

use legible_core::error::{Error, Result};

#[derive(Clone, Debug, Default)]
pub struct Attrs {
    list: Vec<AttributeProto>,
}

impl Attrs {
    pub fn new(list: Vec<AttributeProto>) -> Self {
        Attrs { list }
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.list.iter().map(|a| a.name.as_str())
    }

    fn get(&self, name: &str) -> Option<&AttributeProto> {
        self.list.iter().find(|a| a.name == name)
    }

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

    pub fn int(&self, name: &str) -> Result<Option<i64>, String> {
        Ok(self.typed(name, AttributeType::Int)?.map(|a| a.i))
    }

    pub fn float(&self, name: &str) -> Result<Option<f32>, String> {
        Ok(self.typed(name, AttributeType::Float)?.map(|a| a.f))
    }

    pub fn ints(&self, name: &str) -> Result<Option<Vec<i64>>, String> {
        Ok(self.typed(name, AttributeType::Ints)?.map(|a| a.ints.clone()))
    }

    pub fn floats(&self, name: &str) -> Result<Option<Vec<f32>>, String> {
        Ok(self.typed(name, AttributeType::Floats)?.map(|a| a.floats.clone()))
    }

    pub fn string(&self, name: &str) -> Result<Option<String>, String> {
        Ok(self
            .typed(name, AttributeType::String)?
            .map(|a| String::from_utf8_lossy(&a.s).into_owned()))
    }

    pub fn strings(&self, name: &str) -> Result<Option<Vec<String>>, String> {
        Ok(self.typed(name, AttributeType::Strings)?.map(|a| {
            a.strings
                .iter()
                .map(|s| String::from_utf8_lossy(s).into_owned())
                .collect()
        }))
    }

    pub fn tensor(&self, name: &str) -> Result<Option<&TensorProto>, String> {
        Ok(self
            .typed(name, AttributeType::Tensor)?
            .and_then(|a| a.t.as_ref()))
    }
}

/// Attribute getters bound to a node, so ops can write
/// `ctx.attr_int("axis", 1)?` and get an error naming the node.
pub struct NodeAttrs<'a> {
    pub attrs: &'a Attrs,
    pub node: &'a str,
    pub op: &'a str,
}

impl NodeAttrs<'_> {
    fn wrap<T>(&self, r: Result<T, String>) -> Result<T> {
        r.map_err(|reason| Error::node(self.node, self.op, reason))
    }

    pub fn int_or(&self, name: &str, default: i64) -> Result<i64> {
        Ok(self.wrap(self.attrs.int(name))?.unwrap_or(default))
    }

    pub fn int(&self, name: &str) -> Result<Option<i64>> {
        self.wrap(self.attrs.int(name))
    }

    pub fn float_or(&self, name: &str, default: f32) -> Result<f32> {
        Ok(self.wrap(self.attrs.float(name))?.unwrap_or(default))
    }

    pub fn float(&self, name: &str) -> Result<Option<f32>> {
        self.wrap(self.attrs.float(name))
    }

    pub fn ints(&self, name: &str) -> Result<Option<Vec<i64>>> {
        self.wrap(self.attrs.ints(name))
    }

    pub fn floats(&self, name: &str) -> Result<Option<Vec<f32>>> {
        self.wrap(self.attrs.floats(name))
    }

    pub fn string_or(&self, name: &str, default: &str) -> Result<String> {
        Ok(self
            .wrap(self.attrs.string(name))?
            .unwrap_or_else(|| default.to_string()))
    }

    pub fn strings(&self, name: &str) -> Result<Option<Vec<String>>> {
        self.wrap(self.attrs.strings(name))
    }

    pub fn tensor(&self, name: &str) -> Result<Option<&TensorProto>> {
        self.wrap(self.attrs.tensor(name))
    }
}
