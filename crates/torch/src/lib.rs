//! **legible-torch**: the PyTorch checkpoint reader. May use: legible-core (error), candle (tensors, its pickle reader), safetensors, zip, serde_json (SB3's `data`). Nothing above it.
//!
//! PyTorch `torch.save` files to safetensors, without Python.
//!
//! What it reads: the zip archive `torch.save` writes by default (since
//! PyTorch 1.6) and the legacy stream (`_use_new_zipfile_serialization=False`),
//! pickle protocol 2 (torch's default), holding a state dict at the top level
//! or under a key (`{"model": sd, "epoch": 3, ...}`, `{"policy": {"q_net":
//! sd}}`). Tensors are f32, f64, f16, bf16, i64, i32, i16, i8, u8 or bool,
//! any strides and offsets (views of shared storages, transposed weights).
//!
//! How: `scan` checks the pickle's opcodes (sizes, depth, memo copies:
//! see there), candle's `pickle::Stack` builds the objects, [`value`] reads
//! them as dicts, tensor views and named-but-never-called code, [`select`]
//! picks the state dict, [`tensor`] copies each view out of its storage.
//! Nothing in the file is ever executed: a pickle that calls `os.system`
//! yields the name "posix.system", which is refused inside a state dict and
//! ignored outside it.
//!
//! What it refuses, with the reason: TorchScript archives, opcodes beyond
//! protocol 2 (`pickle_protocol=4`; protocol 3's BINBYTES), whole pickled
//! modules (`torch.save(model)`), quantized / sparse / meta tensors,
//! big-endian files, and anything truncated or whose storages do not hold
//! the bytes the pickle declares.
//!
//! A stable-baselines3 model archive (`model.zip`) is read too ([`sb3`]):
//! its `policy.pth` state dict, restricted to the online network (`q_net.*`
//! for DQN, `quantile_net.*` for QR-DQN; the whole policy for PPO and A2C), with what its `data` says about
//! the spaces and `policy_kwargs` in [`StateDict::sb3`].
//!
//! The entry points are [`convert`] (what `legible convert` runs) and
//! [`read_state_dict`], for the tensors without writing them.
//!
//! # Example
//!
//! Read a CleanRL-style `QNetwork` state dict, then write it as safetensors:
//!
//! ```rust
//! use legible_torch::{convert, read_state_dict, Options};
//! use std::path::Path;
//!
//! let pt = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/pytorch/qnet.pt"));
//! let sd = read_state_dict(pt, None)?;
//! assert_eq!(sd.key, None); // the state dict is the top-level object
//! assert_eq!(sd.tensors[0].name, "network.0.bias"); // sorted by name
//!
//! let out = std::env::temp_dir().join(format!("legible-torch-doc-{}.safetensors", std::process::id()));
//! let summary = convert(pt, &out, &Options::default())?;
//! assert_eq!(summary.tensors, 6); // network.{0,2,4}.{weight,bias}
//! assert_eq!(summary.dtypes["F32"], 6);
//! std::fs::remove_file(&out).unwrap();
//! # Ok::<(), legible_torch::Error>(())
//! ```

#![warn(missing_docs)]

mod archive;
pub mod error;
pub mod sb3;
mod scan;
pub mod select;
pub mod tensor;
pub mod value;
pub mod vecnormalize;

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

pub use archive::{Archive, Format};
pub use error::{Error, Result};
pub use sb3::{Sb3Algorithm, Sb3Info};
pub use tensor::{parse_float_dtype, RawTensor};
pub use value::{Key, TensorRef, Value};
pub use vecnormalize::{read_vecnormalize, ObsNormalization};

/// A state dict read out of a checkpoint.
#[derive(Debug)]
pub struct StateDict {
    /// The container the file is.
    pub format: Format,
    /// The dotted key it was under; None for the top level.
    pub key: Option<String>,
    /// Sorted by name (candle's reader does not keep a dict's order), names
    /// as in the state dict.
    pub tensors: Vec<RawTensor>,
    /// For the user: which key was picked, what was skipped or ignored.
    pub notes: Vec<String>,
    /// What an SB3 archive's `data` says (spaces, `policy_kwargs`); None
    /// for a plain `torch.save` file.
    pub sb3: Option<Sb3Info>,
}

/// Read the state dict of `path`: under the dotted `key`, or found as
/// [`select::select`] describes, tensors copied out contiguous; for an SB3
/// archive, its online network's tensors (names kept: `q_net.q_net.0.weight`)
/// and [`StateDict::sb3`]. An
/// [`Error::Convert`] that says why for a file it refuses (see the crate
/// docs), a key that is not there, an ambiguous choice, pickled code inside
/// the state dict, or a view past its storage; [`legible_core::Error::Io`] when the file
/// cannot be read.
pub fn read_state_dict(path: &Path, key: Option<&str>) -> Result<StateDict> {
    if let Some((info, policy)) = open_sb3(path)? {
        if key.is_some() {
            return Err(Error::argument(
                "--key",
                "an SB3 archive's network is found by its algorithm: drop --key",
            ));
        }
        let inner = path.join("policy.pth");
        let archive = Archive::from_bytes(&inner, policy)?;
        let mut sd = state_dict_of(archive, path, None)?;
        match info.algorithm.online_prefix() {
            Some(prefix) => {
                sd.tensors = filter_prefix(sd.tensors, prefix, false).map_err(|e| Error::convert(path, e))?;
                sd.notes.push(format!(
                    "an SB3 {} archive: its online network ({prefix}.*), the target network left out",
                    info.algorithm.name()
                ));
            }
            None => sd.notes.push(format!(
                "an SB3 {} archive: its actor-critic policy (logits and value head)",
                info.algorithm.name()
            )),
        }
        sd.sb3 = Some(info);
        return Ok(sd);
    }
    state_dict_of(Archive::open(path)?, path, key)
}

/// An SB3 archive's `data` and `policy.pth` bytes; None for any other file.
fn open_sb3(path: &Path) -> Result<Option<(Sb3Info, Vec<u8>)>> {
    let io = |source| Error::io(path, source);
    let mut file = std::fs::File::open(path).map_err(io)?;
    let len = file.metadata().map_err(io)?.len();
    let mut head = Vec::with_capacity(4);
    std::io::Read::by_ref(&mut file)
        .take(4)
        .read_to_end(&mut head)
        .map_err(io)?;
    if !archive::is_zip(&head) {
        return Ok(None);
    }
    let Ok(mut zip) = zip::ZipArchive::new(std::io::BufReader::new(std::fs::File::open(path).map_err(io)?))
    else {
        // Archive::open says what is wrong with it.
        return Ok(None);
    };
    let names: Vec<String> = zip
        .file_names()
        .filter_map(|n| n.ok().map(|n| n.into_owned()))
        .collect();
    if !sb3::is_sb3(&names) {
        return Ok(None);
    }
    sb3::read(path, &mut zip, len).map(Some)
}

/// [`read_state_dict`] on an opened archive; `path` names the file.
fn state_dict_of(mut archive: Archive, path: &Path, key: Option<&str>) -> Result<StateDict> {
    let (key, value, note) = select::select(&archive.root, key).map_err(|e| Error::convert(path, e))?;
    let mut refs = Vec::new();
    let mut skipped = Vec::new();
    select::flatten(value, "", &mut refs, &mut skipped).map_err(|e| Error::convert(path, e))?;
    if refs.is_empty() {
        let under = key
            .as_deref()
            .map_or("at the top level".to_string(), |k| format!("under key '{k}'"));
        let keys = match value {
            value::Value::Dict(d) => select::list_keys(d),
            _ => "none".into(),
        };
        return Err(Error::convert(
            path,
            format!("no tensors {under}; keys found: {keys}"),
        ));
    }
    let mut refs: Vec<(String, value::TensorRef)> = refs.into_iter().map(|(n, t)| (n, t.clone())).collect();
    refs.sort_by(|a, b| a.0.cmp(&b.0));
    if let Some(w) = refs.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(Error::convert(
            path,
            format!(
                "two tensors are named '{}' once nested dicts are flattened",
                w[0].0
            ),
        ));
    }
    let mut notes: Vec<String> = note.into_iter().collect();
    if !skipped.is_empty() {
        notes.push(format!("skipped what is not a tensor: {}", skipped.join(", ")));
    }
    let code: Vec<&String> = archive
        .globals
        .iter()
        .filter(|g| !value::is_data_module(g))
        .collect();
    if !code.is_empty() {
        let mut code: Vec<&str> = code.iter().map(|s| s.as_str()).collect();
        code.sort();
        code.dedup();
        notes.push(format!(
            "the file also names code outside the state dict, ignored and never run: {}",
            code.join(", ")
        ));
    }
    let mut tensors = Vec::with_capacity(refs.len());
    for (name, t) in refs {
        let bad = |reason: String| Error::convert(path, format!("tensor '{name}': {reason}"));
        let extent = tensor::extent(&t).ok_or_else(|| bad("its size and strides overflow".into()))?;
        if extent > t.storage_numel {
            return Err(bad(format!(
                "the view (offset {}, size {:?}, stride {:?}) reads {extent} elements of a \
                 storage of {}",
                t.offset, t.shape, t.stride, t.storage_numel
            )));
        }
        let numel = t.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        // A view reads no more than its storage unless it repeats elements
        // (stride 0); cap what such a broadcast may expand to.
        let out_bytes = numel.and_then(|n| n.checked_mul(tensor::elem_size(t.dtype)));
        if out_bytes.is_none_or(|b| b > (1 << 30) && numel.unwrap_or(0) > t.storage_numel) {
            return Err(bad(format!(
                "a broadcast view of size {:?} is too large to write out",
                t.shape
            )));
        }
        let storage = archive
            .storage(&t.storage, t.dtype, t.storage_numel)
            .map_err(bad)?;
        tensors.push(RawTensor {
            data: tensor::gather(&t, storage),
            name,
            dtype: t.dtype,
            shape: t.shape,
        });
    }
    Ok(StateDict {
        format: archive.format,
        key,
        tensors,
        notes,
        sb3: None,
    })
}

/// Options of [`convert`], as `legible convert` takes them.
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// Dotted key of the state dict (`model`, `policy.q_net`).
    pub key: Option<String>,
    /// Cast every float tensor to this dtype; integers are kept.
    pub dtype: Option<safetensors::Dtype>,
    /// Keep only the tensors under this key prefix (`q_net` keeps `q_net.*`).
    pub prefix: Option<String>,
    /// Drop the prefix from the kept names.
    pub strip_prefix: bool,
}

/// What [`convert`] wrote.
#[derive(Debug)]
pub struct Summary {
    /// The container the input file is.
    pub format: Format,
    /// The dotted key the state dict was under; None for the top level.
    pub key: Option<String>,
    /// Tensors written (after `--prefix`).
    pub tensors: usize,
    /// Elements over all tensors written.
    pub parameters: usize,
    /// Tensor count per dtype, `F32` -> 6.
    pub dtypes: BTreeMap<String, usize>,
    /// The safetensors file written.
    pub out: PathBuf,
    /// [`StateDict::notes`]: which key was picked, what was skipped.
    pub notes: Vec<String>,
    /// [`StateDict::sb3`]: what an SB3 archive's `data` says.
    pub sb3: Option<Sb3Info>,
}

/// Keep the tensors under `prefix` (a dotted key prefix: `q_net` keeps
/// `q_net.0.weight`, not `q_net_target.0.weight`), optionally renamed.
pub(crate) fn filter_prefix(
    tensors: Vec<RawTensor>,
    prefix: &str,
    strip: bool,
) -> std::result::Result<Vec<RawTensor>, String> {
    let p = format!("{}.", prefix.trim_end_matches('.'));
    let mut roots: Vec<String> = tensors
        .iter()
        .map(|t| t.name.split('.').next().unwrap_or("").to_string())
        .collect();
    roots.sort();
    roots.dedup();
    let kept: Vec<RawTensor> = tensors
        .into_iter()
        .filter(|t| t.name.starts_with(&p))
        .map(|mut t| {
            if strip {
                t.name = t.name[p.len()..].to_string();
            }
            t
        })
        .collect();
    if kept.is_empty() {
        return Err(format!(
            "no tensor names start with '{p}'; they start with: {}",
            roots.join(", ")
        ));
    }
    Ok(kept)
}

/// Write tensors as safetensors (all at once, so a failure leaves no partial file).
pub(crate) fn write_safetensors(
    tensors: &[RawTensor],
    out: &Path,
    metadata: BTreeMap<String, String>,
) -> Result<()> {
    let views = tensors
        .iter()
        .map(|t| {
            safetensors::tensor::TensorView::new(t.dtype, t.shape.clone(), &t.data)
                .map(|v| (t.name.as_str(), v))
                .map_err(|e| Error::convert(out, format!("tensor '{}': {e}", t.name)))
        })
        .collect::<Result<Vec<_>>>()?;
    let bytes = safetensors::tensor::serialize(views, Some(metadata.into_iter().collect()))
        .map_err(|e| Error::convert(out, format!("cannot serialize: {e}")))?;
    std::fs::write(out, bytes).map_err(|source| Error::io(out, source))
}

/// Read `input`'s state dict and write it to `out` as safetensors, with
/// `{"format": "pt"}` (and `source_key`) in its metadata; `out` is
/// overwritten. The errors of [`read_state_dict`], and
/// [`legible_core::Error::Argument`] for `strip_prefix` without `prefix`, an `out` that
/// is the input file, or a `prefix` no tensor name has.
pub fn convert(input: &Path, out: &Path, opts: &Options) -> Result<Summary> {
    if opts.strip_prefix && opts.prefix.is_none() {
        return Err(Error::argument("--strip-prefix", "needs --prefix"));
    }
    if let (Ok(a), Ok(b)) = (input.canonicalize(), out.canonicalize()) {
        if a == b {
            return Err(Error::argument("--out", "is the input file"));
        }
    }
    let sd = read_state_dict(input, opts.key.as_deref())?;
    let mut tensors = sd.tensors;
    if let Some(p) = &opts.prefix {
        tensors = filter_prefix(tensors, p, opts.strip_prefix).map_err(|e| Error::argument("--prefix", e))?;
    }
    if let Some(to) = opts.dtype {
        tensors = tensors.into_iter().map(|t| tensor::cast(t, to)).collect();
    }
    let mut dtypes = BTreeMap::new();
    for t in &tensors {
        *dtypes.entry(t.dtype.to_string()).or_insert(0) += 1;
    }
    let mut metadata = BTreeMap::from([("format".to_string(), "pt".to_string())]);
    if let Some(k) = &sd.key {
        metadata.insert("source_key".into(), k.clone());
    }
    // What the weights alone do not say (the observation space, SB3's
    // image scaling), for the loader to infer the architecture from.
    if let Some(info) = &sd.sb3 {
        metadata.extend(info.to_metadata());
    }
    write_safetensors(&tensors, out, metadata)?;
    Ok(Summary {
        format: sd.format,
        key: sd.key,
        tensors: tensors.len(),
        parameters: tensors.iter().map(|t| t.numel()).sum(),
        dtypes,
        out: out.to_path_buf(),
        notes: sd.notes,
        sb3: sd.sb3,
    })
}
