//! Any model file to a [`QNetwork`]: ONNX, safetensors, a PyTorch
//! `torch.save` state dict (`.pt`, `.pth`, CleanRL's `.cleanrl_model`) or
//! a stable-baselines3 `.zip`. The stages: [`ModelFile::of`] (which kind,
//! by content), [`Weights::read`] (tensors and what the file says besides,
//! no network yet), [`Weights::build`] (the given spec, or one inferred by
//! [`mod@crate::infer`]), then [`SafetensorsNetwork`]'s build.

use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

use crate::error::{Error, Result};
use candle_core::{DType, Device, Tensor};
use legible_torch::Sb3Info;

use crate::infer::{infer, Inferred};
use crate::models::{ArchSpec, SafetensorsNetwork, Store};
use crate::network::{LogitsNetwork, NormalizedNetwork, OnnxNetwork, Outputs, QNetwork};

/// What kind of file a model is, found from its first bytes (and, for a
/// zip, its entries).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelFile {
    /// An ONNX graph: the file is its own architecture.
    Onnx,
    /// A safetensors file of weights.
    Safetensors,
    /// A `torch.save` file (zip or legacy), an SB3 archive included.
    Torch,
}

impl ModelFile {
    /// The kind of `path`: a safetensors JSON header, a zip or a pickle is
    /// recognised by content, anything else by extension (`.onnx`) or
    /// refused naming the kinds legible reads.
    pub fn of(path: &Path) -> Result<ModelFile> {
        let io = |source| Error::io(path, source);
        let mut head = Vec::with_capacity(16);
        std::fs::File::open(path)
            .map_err(io)?
            .take(16)
            .read_to_end(&mut head)
            .map_err(io)?;
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .unwrap_or("")
            .to_ascii_lowercase();
        if head.starts_with(b"PK\x03\x04") || head.starts_with(b"PK\x05\x06") || head.first() == Some(&0x80) {
            return Ok(ModelFile::Torch);
        }
        if head.len() > 8 && head[8] == b'{' {
            return Ok(ModelFile::Safetensors);
        }
        match ext.as_str() {
            "onnx" => Ok(ModelFile::Onnx),
            "safetensors" => Ok(ModelFile::Safetensors),
            "pt" | "pth" | "bin" | "ckpt" | "zip" | "cleanrl_model" => Ok(ModelFile::Torch),
            // An ONNX file is a protobuf: no magic number to tell it by.
            _ if head.first() == Some(&0x08) => Ok(ModelFile::Onnx),
            _ => Err(Error::invalid_model(
                path,
                "not a model legible reads: expected ONNX, safetensors, a torch.save state dict \
                         (.pt, .pth, .cleanrl_model) or a stable-baselines3 .zip",
            )),
        }
    }
}

/// A weights file read, before a network is built from it.
pub struct Weights {
    /// The tensors.
    store: Store,
    /// What an SB3 archive (or a safetensors file converted from one) says.
    pub sb3: Option<Sb3Info>,
    /// What the reader noted (which networks were left out).
    pub notes: Vec<String>,
    /// How the file is described to the user ("an SB3 DQN archive").
    pub source: String,
}

fn candle_dtype(d: safetensors::Dtype) -> Option<DType> {
    use safetensors::Dtype as S;
    Some(match d {
        S::F32 => DType::F32,
        S::F64 => DType::F64,
        S::F16 => DType::F16,
        S::BF16 => DType::BF16,
        S::I64 => DType::I64,
        S::U8 => DType::U8,
        S::U32 => DType::U32,
        _ => return None,
    })
}

/// The `__metadata__` of a safetensors file's header (empty when absent).
fn safetensors_metadata(path: &Path) -> HashMap<String, String> {
    let read = || -> Option<HashMap<String, String>> {
        let mut f = std::fs::File::open(path).ok()?;
        let mut n = [0u8; 8];
        f.read_exact(&mut n).ok()?;
        let n = u64::from_le_bytes(n);
        // safetensors caps its header at 100 MB.
        if n > 100_000_000 {
            return None;
        }
        let mut header = vec![0u8; n as usize];
        f.read_exact(&mut header).ok()?;
        let json: serde_json::Value = serde_json::from_slice(&header).ok()?;
        let meta = json.get("__metadata__")?.as_object()?;
        Some(
            meta.iter()
                .filter_map(|(k, v)| Some((k.clone(), v.as_str()?.to_string())))
                .collect(),
        )
    };
    read().unwrap_or_default()
}

impl Weights {
    /// Read the tensors of a safetensors or `torch.save` file (for an SB3
    /// archive: its online network). Errors name the file and what is wrong.
    pub fn read(path: &Path, kind: ModelFile) -> Result<Weights> {
        match kind {
            ModelFile::Onnx => Err(Error::invalid_model(
                path,
                "an ONNX graph has no weights to infer an architecture from",
            )),
            ModelFile::Safetensors => {
                let meta = safetensors_metadata(path);
                let sb3 = Sb3Info::from_metadata(|k| meta.get(k).cloned());
                Ok(Weights {
                    store: SafetensorsNetwork::map(path)?,
                    source: match &sb3 {
                        Some(i) => format!(
                            "a safetensors file converted from an SB3 {} archive",
                            i.algorithm.name()
                        ),
                        None => "a safetensors file".into(),
                    },
                    sb3,
                    notes: Vec::new(),
                })
            }
            ModelFile::Torch => {
                let sd = legible_torch::read_state_dict(path, None)?;
                let mut tensors = HashMap::with_capacity(sd.tensors.len());
                let mut skipped = Vec::new();
                for t in sd.tensors {
                    let Some(dtype) = candle_dtype(t.dtype) else {
                        skipped.push(t.name);
                        continue;
                    };
                    let tensor =
                        Tensor::from_raw_buffer(&t.data, dtype, &t.shape, &Device::Cpu).map_err(|e| {
                            Error::tensor(format!("reading tensor '{}' of {}", t.name, path.display()), e)
                        })?;
                    tensors.insert(t.name, tensor);
                }
                let mut notes = sd.notes;
                if !skipped.is_empty() {
                    notes.push(format!(
                        "tensors of other dtypes left out: {}",
                        skipped.join(", ")
                    ));
                }
                let source = match &sd.sb3 {
                    Some(i) => format!("an SB3 {} archive", i.algorithm.name()),
                    None => format!("a PyTorch state dict ({})", sd.format),
                };
                Ok(Weights {
                    store: Store::Memory(tensors),
                    sb3: sd.sb3,
                    notes,
                    source,
                })
            }
        }
    }

    /// Every tensor's name and shape, sorted by name.
    pub fn shapes(&self) -> Vec<(String, Vec<usize>)> {
        self.store.shapes()
    }

    /// The architecture inferred from the tensors (and the SB3 facts).
    pub fn infer(&self, path: &Path) -> Result<Inferred> {
        infer(&self.shapes(), self.sb3.as_ref()).map_err(|reason| Error::invalid_model(path, reason))
    }

    /// The network: `spec` when given (a set file's `arch`), else inferred.
    pub fn build(self, path: &Path, spec: Option<&ArchSpec>, device: &Device) -> Result<SafetensorsNetwork> {
        let spec = match spec {
            Some(s) => s.clone(),
            None => self.infer(path)?.spec,
        };
        SafetensorsNetwork::build(path, self.store, &spec, device)
    }
}

/// Load any model file as a Q-network on `device`: ONNX as its graph says
/// (an `arch` is refused), weights with `arch`, or with the architecture
/// inferred from them when `arch` is None. An ONNX graph whose output is
/// named `logits` (any case, or `action_logits`, ...) is a policy's
/// logits ([`LogitsNetwork`]); [`load_network_as`] says so for any name.
///
/// A `vecnormalize.pkl` beside the model file (SB3's `VecNormalize.save`,
/// as the RL Zoo keeps it) is applied to the states first
/// ([`NormalizedNetwork`]): a policy trained inside `VecNormalize` answers
/// for raw observations as it did in training.
pub fn load_network(path: &Path, arch: Option<&ArchSpec>, device: &Device) -> Result<Box<dyn QNetwork>> {
    load_network_as(path, arch, None, None, device)
}

/// The name SB3's `VecNormalize.save` is given beside a model.
pub const VECNORMALIZE_FILE: &str = "vecnormalize.pkl";

/// [`load_network`], with what the file's output is when the caller knows
/// (a set file's `output = "logits"`): [`Outputs::LogProbs`] wraps an ONNX
/// graph's output in [`LogitsNetwork`]; weights say what they are by their
/// architecture, so an `output` that contradicts it is refused. `normalize`
/// names the `VecNormalize` statistics the states are normalised with (a
/// set file's `normalize`); without it, a [`VECNORMALIZE_FILE`] beside
/// `path` is.
pub fn load_network_as(
    path: &Path,
    arch: Option<&ArchSpec>,
    output: Option<Outputs>,
    normalize: Option<&Path>,
    device: &Device,
) -> Result<Box<dyn QNetwork>> {
    let net: Box<dyn QNetwork> = match ModelFile::of(path)? {
        ModelFile::Onnx if arch.is_some() => {
            return Err(Error::invalid_model(
                path,
                "an ONNX model carries its own architecture: remove `arch`",
            ))
        }
        ModelFile::Onnx => {
            let net = OnnxNetwork::load(path, device)?;
            let named = net.model().info.outputs[0]
                .name
                .to_ascii_lowercase()
                .contains("logits");
            match output {
                Some(Outputs::LogProbs) => Box::new(LogitsNetwork(Box::new(net))),
                None if named => Box::new(LogitsNetwork(Box::new(net))),
                _ => Box::new(net),
            }
        }
        kind => Box::new(Weights::read(path, kind)?.build(path, arch, device)?),
    };
    let beside = path
        .parent()
        .map(|d| d.join(VECNORMALIZE_FILE))
        .filter(|p| p.is_file());
    let net: Box<dyn QNetwork> = match normalize.map(Path::to_path_buf).or(beside) {
        Some(stats) => Box::new(NormalizedNetwork::load(net, &stats)?),
        None => net,
    };
    match output {
        Some(want) if want != net.outputs() => Err(Error::invalid_model(
            path,
            format!(
                "`output` says {} but the file's network gives {} (its architecture decides: \
                 remove `output`)",
                want.describe(),
                net.outputs().describe()
            ),
        )),
        _ => Ok(net),
    }
}
