//! candle's pickle objects turned into what a checkpoint means: dicts,
//! tensors (a view into a storage), and everything else by description.
//! Nothing here calls anything: a pickled call stays a name.

use candle_core::pickle::Object;
use safetensors::Dtype;

/// One tensor as `torch.save` describes it: a strided view into a storage.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorRef {
    /// The storage's key: the zip entry `data/<key>`, or the legacy file's record.
    pub storage: String,
    /// The storage's element type (`torch.FloatStorage` is F32).
    pub dtype: Dtype,
    /// Elements in the whole storage (other tensors may share it).
    pub storage_numel: usize,
    /// Where the view starts, in elements.
    pub offset: usize,
    /// PyTorch's `size()`.
    pub shape: Vec<usize>,
    /// In elements, as PyTorch's `stride()`.
    pub stride: Vec<usize>,
}

/// A pickled object, read as far as a checkpoint needs.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// A tensor or `nn.Parameter`: its view, not yet its data.
    Tensor(TensorRef),
    /// A dict (`OrderedDict` too), in no particular order: candle's reader
    /// does not keep it.
    Dict(Vec<(Key, Value)>),
    /// A pickled call of `module.name` that is not a tensor (never run).
    Call(String),
    /// A pickled instance of the class `module.name` with its state (never built).
    Instance(String),
    /// Something a tensor was meant to be rebuilt from, that cannot be read.
    BadTensor(String),
    /// Anything else, described: "an int", "a list of 3", "a str".
    Other(String),
}

/// A dict key; its `Display` is the key as written.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Key {
    /// A str key: what state dicts use.
    Str(String),
    /// A non-string key (an optimizer's parameter index), as written.
    Other(String),
}

impl std::fmt::Display for Key {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Key::Str(s) | Key::Other(s) => f.write_str(s),
        }
    }
}

impl Value {
    /// What the value is, for messages: "a tensor", "a dict of 3", "an int".
    pub fn describe(&self) -> String {
        match self {
            Value::Tensor(_) => "a tensor".into(),
            Value::Dict(d) => {
                // Not counting the `_metadata` that state_dict() attaches.
                let meta = |(k, v): &&(Key, Value)| matches!((k, v), (Key::Str(s), Value::Dict(_)) if s == "_metadata");
                format!("a dict of {}", d.iter().filter(|e| !meta(e)).count())
            }
            Value::Call(name) => format!("a pickled call to {name} (never run)"),
            Value::Instance(name) => format!("a pickled {name} object (never built)"),
            Value::BadTensor(reason) => format!("an unreadable tensor: {reason}"),
            Value::Other(d) => d.clone(),
        }
    }
}

/// Modules whose objects are plain data in checkpoints (numbers, bytes,
/// containers, dtypes): harmless to skip. A call to anything else inside a
/// state dict is refused rather than skipped.
pub(crate) fn is_data_module(name: &str) -> bool {
    let module = name.rsplit_once('.').map_or(name, |(m, _)| m);
    let root = module.split('.').next().unwrap_or(module);
    matches!(
        root,
        "torch" | "numpy" | "collections" | "builtins" | "__builtin__" | "_codecs"
    )
}

fn int(o: &Object) -> Option<i64> {
    match o {
        Object::Int(i) => Some(*i as i64),
        Object::Long(i) => Some(*i),
        _ => None,
    }
}

fn usize_of(o: &Object, what: &str) -> Result<usize, String> {
    int(o)
        .and_then(|i| usize::try_from(i).ok())
        .ok_or_else(|| format!("{what} is {o:?}, not a non-negative integer"))
}

fn usizes(o: &Object, what: &str) -> Result<Vec<usize>, String> {
    match o {
        Object::Tuple(v) | Object::List(v) => v.iter().map(|x| usize_of(x, what)).collect(),
        other => Err(format!("{what} is {other:?}, not a tuple")),
    }
}

fn storage_dtype(module: &str, class: &str) -> Result<Dtype, String> {
    if module != "torch" {
        return Err(format!("storage class {module}.{class} is not torch's"));
    }
    Ok(match class {
        "FloatStorage" => Dtype::F32,
        "DoubleStorage" => Dtype::F64,
        "HalfStorage" => Dtype::F16,
        "BFloat16Storage" => Dtype::BF16,
        "LongStorage" => Dtype::I64,
        "IntStorage" => Dtype::I32,
        "ShortStorage" => Dtype::I16,
        "CharStorage" => Dtype::I8,
        "ByteStorage" => Dtype::U8,
        "BoolStorage" => Dtype::BOOL,
        other => return Err(format!("storage type torch.{other} is not supported")),
    })
}

/// `_rebuild_tensor_v2(storage, storage_offset, size, stride, ...)`, the
/// storage being the persistent id
/// `('storage', torch.FloatStorage, key, location, numel[, view_metadata])`.
fn tensor(args: &Object) -> Result<TensorRef, String> {
    let Object::Tuple(args) = args else {
        return Err(format!("tensor arguments are {args:?}, not a tuple"));
    };
    if args.len() < 4 {
        return Err(format!(
            "tensor arguments have {} items, expected at least 4",
            args.len()
        ));
    }
    let Object::PersistentLoad(id) = &args[0] else {
        return Err(format!("tensor storage is {:?}, not a persistent id", args[0]));
    };
    let id = match &**id {
        Object::Tuple(id) if id.len() >= 5 && id[0] == Object::Unicode("storage".into()) => id,
        other => {
            return Err(format!(
                "storage id {other:?} is not ('storage', type, key, location, size)"
            ))
        }
    };
    let dtype = match &id[1] {
        Object::Class {
            module_name,
            class_name,
        } => storage_dtype(module_name, class_name)?,
        other => return Err(format!("storage type is {other:?}")),
    };
    let storage = match &id[2] {
        Object::Unicode(k) => k.clone(),
        other => return Err(format!("storage key is {other:?}")),
    };
    if id.len() > 5 && id[5] != Object::None {
        return Err("a legacy storage view (torch < 1.0 view_metadata) is not supported".into());
    }
    let t = TensorRef {
        storage,
        dtype,
        storage_numel: usize_of(&id[4], "storage size")?,
        offset: usize_of(&args[1], "storage offset")?,
        shape: usizes(&args[2], "size")?,
        stride: usizes(&args[3], "stride")?,
    };
    if t.shape.len() != t.stride.len() {
        return Err(format!(
            "size {:?} and stride {:?} differ in rank",
            t.shape, t.stride
        ));
    }
    Ok(t)
}

fn args_tuple(args: Object) -> Vec<Object> {
    match args {
        Object::Tuple(v) => v,
        other => vec![other],
    }
}

fn call(callable: Object, args: Object) -> Value {
    let (module, name) = match callable {
        Object::Class {
            module_name,
            class_name,
        } => (module_name, class_name),
        other => return Value::Other(format!("a pickled call of {}", describe_object(&other))),
    };
    match (module.as_str(), name.as_str()) {
        ("torch._utils", "_rebuild_tensor_v2" | "_rebuild_tensor") => match tensor(&args) {
            Ok(t) => Value::Tensor(t),
            Err(reason) => Value::BadTensor(reason),
        },
        // nn.Parameter: (data, requires_grad, hooks[, state])
        ("torch._utils", "_rebuild_parameter" | "_rebuild_parameter_with_state") => {
            match args_tuple(args).into_iter().next() {
                Some(data) => from_object(data),
                None => Value::BadTensor("a Parameter without data".into()),
            }
        }
        // Tensor subclasses: (func, type, args, state)
        ("torch._tensor", "_rebuild_from_type_v2" | "_rebuild_from_type") => {
            let mut a = args_tuple(args).into_iter();
            match (a.next(), a.next(), a.next()) {
                (Some(func), Some(_), Some(args)) => call(func, args),
                _ => Value::BadTensor("a tensor subclass without its rebuild arguments".into()),
            }
        }
        ("torch._utils", other) if other.starts_with("_rebuild") => Value::BadTensor(format!(
            "rebuilt by torch._utils.{other} (a quantized, sparse, meta, nested or wrapper-subclass \
             tensor), which legible does not read"
        )),
        _ => Value::Call(format!("{module}.{name}")),
    }
}

/// What a raw pickle object is, for messages: "an int", "a list of 3".
pub(crate) fn describe_object(o: &Object) -> String {
    match o {
        Object::Class {
            module_name,
            class_name,
        } => format!("the class {module_name}.{class_name}"),
        Object::Int(_) | Object::Long(_) => "an int".into(),
        Object::Float(_) => "a float".into(),
        Object::Unicode(_) => "a str".into(),
        Object::Bool(_) => "a bool".into(),
        Object::None => "None".into(),
        Object::Tuple(v) => format!("a tuple of {}", v.len()),
        Object::List(v) => format!("a list of {}", v.len()),
        Object::Mark => "a pickle MARK".into(),
        Object::Dict(d) => format!("a dict of {}", d.len()),
        Object::Reduce { callable, .. } | Object::Build { callable, .. } => match &**callable {
            Object::Class {
                module_name,
                class_name,
            } => format!("a pickled {module_name}.{class_name} object"),
            inner => describe_object(inner),
        },
        Object::PersistentLoad(_) => "a bare storage".into(),
    }
}

/// Turn candle's object into a [`Value`], consuming it.
pub(crate) fn from_object(o: Object) -> Value {
    match o {
        Object::Reduce { callable, args } => call(*callable, *args),
        Object::Dict(items) => Value::Dict(
            items
                .into_iter()
                .map(|(k, v)| {
                    let key = match k {
                        Object::Unicode(s) => Key::Str(s),
                        Object::Int(i) => Key::Other(i.to_string()),
                        Object::Long(i) => Key::Other(i.to_string()),
                        other => Key::Other(format!("<{}>", describe_object(&other))),
                    };
                    (key, from_object(v))
                })
                .collect(),
        ),
        // A pickled object with state: `torch.save(model)` (a whole module)
        // or any class instance. The class is named, never instantiated.
        Object::Build { callable, .. } => match *callable {
            Object::Reduce { callable, .. } => match *callable {
                Object::Class {
                    module_name,
                    class_name,
                } => Value::Instance(format!("{module_name}.{class_name}")),
                other => Value::Other(describe_object(&other)),
            },
            other => Value::Other(describe_object(&other)),
        },
        other => Value::Other(describe_object(&other)),
    }
}
