//! The two containers `torch.save` writes: the zip archive (the default
//! since PyTorch 1.6: `NAME/data.pkl` plus one `NAME/data/<key>` entry per
//! storage) and the legacy stream (`_use_new_zipfile_serialization=False`:
//! five pickles back to back, then the raw storages). Both pickles go
//! through [`super::scan`] and then candle's interpreter.

use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use candle_core::pickle::{Object, Stack};
use safetensors::Dtype;

use super::value::{from_object, Value};
use crate::error::{Error, Result};

/// The magic number pickle a legacy `torch.save` file starts with.
const LEGACY_MAGIC: [u8; 15] = [
    0x80, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19, 0x2e,
];

/// Which of the two containers a file is; its `Display` names it for the
/// user ("torch.save zip archive").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// A zip of `NAME/data.pkl` and one `NAME/data/<key>` entry per storage
    /// (`torch.save`'s default since PyTorch 1.6).
    Zip,
    /// Pickles back to back followed by the raw storages
    /// (`_use_new_zipfile_serialization=False`).
    Legacy,
}

impl std::fmt::Display for Format {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Format::Zip => "torch.save zip archive",
            Format::Legacy => "legacy torch.save file",
        })
    }
}

/// What a zip archive is read from: the file, or the bytes of a
/// `torch.save` file nested in another archive (an SB3 `policy.pth`).
pub(crate) trait Source: Read + std::io::Seek + Send {}
impl<T: Read + std::io::Seek + Send> Source for T {}

enum Storages {
    Zip {
        zip: Box<zip::ZipArchive<Box<dyn Source>>>,
        prefix: String,
        file_len: u64,
        cache: HashMap<String, Vec<u8>>,
    },
    Legacy(HashMap<String, Vec<u8>>),
}

/// A `torch.save` file with its object tree; storages are read on demand.
pub struct Archive {
    /// The file it was opened from, for error messages.
    pub path: PathBuf,
    /// Zip or legacy.
    pub format: Format,
    /// The unpickled top-level object (`data.pkl`): for a state dict, a
    /// [`Value::Dict`] of [`Value::Tensor`] views.
    pub root: Value,
    /// Every class or function the pickle names, as `module.name`.
    pub globals: Vec<String>,
    storages: Storages,
}

/// Check a pickle stream, then let candle build it. Returns the object and
/// the bytes consumed.
fn unpickle(data: &[u8], what: &str, globals: &mut Vec<String>) -> Result<(Object, usize), String> {
    let scan = super::scan::scan(data).map_err(|e| format!("{what}: {e}"))?;
    globals.extend(scan.globals);
    let mut r = &data[..scan.len];
    let mut stack = Stack::empty();
    stack
        .read_loop(&mut r)
        .and_then(|()| stack.finalize())
        .map(|o| (o, scan.len))
        .map_err(|e| format!("{what}: {e}"))
}

fn first_bytes(path: &Path) -> Result<(Vec<u8>, u64)> {
    let io = |source| Error::io(path, source);
    let mut f = std::fs::File::open(path).map_err(io)?;
    let len = f.metadata().map_err(io)?.len();
    let mut head = Vec::with_capacity(16);
    f.by_ref().take(16).read_to_end(&mut head).map_err(io)?;
    Ok((head, len))
}

/// Whether `head` starts a zip archive.
pub(crate) fn is_zip(head: &[u8]) -> bool {
    head.starts_with(b"PK\x03\x04") || head.starts_with(b"PK\x05\x06")
}

impl Archive {
    /// Open a `torch.save` file: check and unpickle its object tree (a
    /// legacy file's storages are read too, a zip's wait for
    /// [`Archive::storage`]). [`Error::Convert`] with the reason for what is
    /// not a readable `torch.save` file (a TorchScript archive, a plain
    /// pickle, a safetensors file, a truncated one), [`legible_core::Error::Io`] when it
    /// cannot be read.
    pub fn open(path: &Path) -> Result<Archive> {
        let (head, len) = first_bytes(path)?;
        if is_zip(&head) {
            let file = std::fs::File::open(path).map_err(|source| Error::io(path, source))?;
            Self::open_zip(path, Box::new(std::io::BufReader::new(file)), len)
        } else if head.starts_with(&LEGACY_MAGIC[..4]) {
            let data = std::fs::read(path).map_err(|source| Error::io(path, source))?;
            Self::open_legacy(path, data)
        } else if head.is_empty() {
            Err(Error::convert(path, "the file is empty"))
        } else if head[0] == 0x80 {
            Err(Error::convert(
                path,
                "a pickle without PyTorch's magic number: a plain pickle.dump, not torch.save \
                 (legible reads what torch.save writes)",
            ))
        } else if head.len() > 8 && head[8] == b'{' {
            Err(Error::convert(
                path,
                "it looks like a safetensors file already (a JSON header)",
            ))
        } else {
            let shown: String = head.iter().take(8).map(|b| format!("{b:02x} ")).collect();
            Err(Error::convert(
                path,
                format!(
                    "not a PyTorch file: it starts with bytes {}, neither a zip archive \
                     (torch.save since 1.6) nor a legacy torch.save pickle",
                    shown.trim_end()
                ),
            ))
        }
    }

    /// [`Archive::open`] on the bytes of a `torch.save` file held in
    /// memory (an entry of another archive); `path` names it in messages.
    pub fn from_bytes(path: &Path, data: Vec<u8>) -> Result<Archive> {
        if is_zip(&data) {
            let len = data.len() as u64;
            Self::open_zip(path, Box::new(std::io::Cursor::new(data)), len)
        } else if data.starts_with(&LEGACY_MAGIC[..4]) {
            Self::open_legacy(path, data)
        } else {
            Err(Error::convert(
                path,
                "neither a zip archive (torch.save since 1.6) nor a legacy torch.save pickle",
            ))
        }
    }

    fn open_zip(path: &Path, source: Box<dyn Source>, file_len: u64) -> Result<Archive> {
        let mut zip = zip::ZipArchive::new(source)
            .map_err(|e| Error::convert(path, format!("truncated or corrupt zip archive: {e}")))?;
        let names: Vec<String> = zip
            .file_names()
            .filter_map(|n| n.ok().map(|n| n.into_owned()))
            .collect();
        if names
            .iter()
            .any(|n| n.ends_with("/constants.pkl") || n.contains("/code/"))
        {
            return Err(Error::convert(
                path,
                "a TorchScript archive (torch.jit.save / torch.jit.script), not a state dict: \
                 save model.state_dict() with torch.save, or export ONNX (scripts/export_onnx.py)",
            ));
        }
        let pkls: Vec<&String> = names.iter().filter(|n| n.ends_with("data.pkl")).collect();
        let pkl = match pkls.as_slice() {
            [one] => (*one).clone(),
            [] if names.iter().any(|n| n == "policy.pth") => {
                return Err(Error::convert(
                    path,
                    "a stable-baselines3 model archive, not a torch.save file: \
                     legible_torch::read_state_dict reads it (its policy.pth)",
                ))
            }
            [] => {
                let some: Vec<&str> = names.iter().take(6).map(|s| s.as_str()).collect();
                return Err(Error::convert(
                    path,
                    format!(
                        "a zip archive without data.pkl, not a torch.save file (entries: {})",
                        some.join(", ")
                    ),
                ));
            }
            many => {
                return Err(Error::convert(
                    path,
                    format!("{} data.pkl entries in one archive", many.len()),
                ))
            }
        };
        let prefix = pkl.strip_suffix("data.pkl").unwrap_or("").to_string();
        let mut read_entry = |name: &str| -> Result<Vec<u8>> {
            let mut e = zip
                .by_name(name)
                .map_err(|e| Error::convert(path, format!("zip entry {name}: {e}")))?;
            if e.size() > file_len {
                return Err(Error::convert(
                    path,
                    format!("zip entry {name} claims {} bytes", e.size()),
                ));
            }
            let mut buf = Vec::with_capacity(e.size() as usize);
            e.read_to_end(&mut buf).map_err(|err| {
                Error::convert(path, format!("zip entry {name}: {err} (truncated or corrupt?)"))
            })?;
            Ok(buf)
        };
        if names.contains(&format!("{prefix}byteorder")) {
            let order = read_entry(&format!("{prefix}byteorder"))?;
            if order.trim_ascii() != b"little" {
                return Err(Error::convert(
                    path,
                    format!(
                        "saved on a {} machine: only little-endian storages are read",
                        String::from_utf8_lossy(&order).trim()
                    ),
                ));
            }
        }
        let data = read_entry(&pkl)?;
        let mut globals = Vec::new();
        let (obj, _) = unpickle(&data, &pkl, &mut globals).map_err(|e| Error::convert(path, e))?;
        Ok(Archive {
            path: path.to_path_buf(),
            format: Format::Zip,
            root: from_object(obj),
            globals,
            storages: Storages::Zip {
                zip: Box::new(zip),
                prefix,
                file_len,
                cache: HashMap::new(),
            },
        })
    }

    fn open_legacy(path: &Path, data: Vec<u8>) -> Result<Archive> {
        let err = |e: String| Error::convert(path, format!("legacy torch.save file: {e}"));
        if !data.starts_with(&LEGACY_MAGIC) {
            return Err(err("it starts like one but its magic number is wrong".into()));
        }
        let mut pos = LEGACY_MAGIC.len();
        let mut globals = Vec::new();
        let mut next = |what: &str, pos: &mut usize| -> Result<Object> {
            let (obj, n) = unpickle(&data[*pos..], what, &mut globals).map_err(err)?;
            *pos += n;
            Ok(obj)
        };
        match next("protocol version", &mut pos)? {
            Object::Int(1001) => {}
            other => return Err(err(format!("protocol version is {other:?}, expected 1001"))),
        }
        if let Object::Dict(info) = next("system info", &mut pos)? {
            let little = Object::Unicode("little_endian".into());
            if info
                .iter()
                .any(|(k, v)| *k == little && *v == Object::Bool(false))
            {
                return Err(err(
                    "saved on a big-endian machine: only little-endian storages are read".into(),
                ));
            }
        }
        let root = from_object(next("data.pkl", &mut pos)?);
        let keys = match next("storage keys", &mut pos)? {
            Object::List(keys) => keys,
            other => return Err(err(format!("storage key list is {other:?}"))),
        };
        let mut dtypes = HashMap::new();
        super::select::each_tensor(&root, &mut |t| {
            dtypes.insert(t.storage.clone(), t.dtype);
        });
        let mut storages = HashMap::new();
        for key in keys {
            let Object::Unicode(key) = key else {
                return Err(err(format!("storage key {key:?} is not a str")));
            };
            let Some(dtype) = dtypes.get(&key) else {
                return Err(err(format!(
                    "storage '{key}' is used by no tensor legible can read, so its element size is unknown"
                )));
            };
            let numel = data
                .get(pos..pos + 8)
                .map(|b| u64::from_le_bytes(b.try_into().unwrap()))
                .ok_or_else(|| err(format!("truncated before storage '{key}'")))?;
            pos += 8;
            let need = numel.saturating_mul((dtype.bitsize() / 8) as u64);
            let left = (data.len() - pos) as u64;
            if need > left {
                return Err(err(format!(
                    "truncated: storage '{key}' needs {need} bytes, {left} are left"
                )));
            }
            storages.insert(key, data[pos..pos + need as usize].to_vec());
            pos += need as usize;
        }
        Ok(Archive {
            path: path.to_path_buf(),
            format: Format::Legacy,
            root,
            globals,
            storages: Storages::Legacy(storages),
        })
    }

    /// The bytes of storage `key`, at least `numel` elements of `dtype`.
    pub fn storage(&mut self, key: &str, dtype: Dtype, numel: usize) -> std::result::Result<&[u8], String> {
        let need = numel
            .checked_mul(dtype.bitsize() / 8)
            .ok_or_else(|| format!("storage '{key}' of {numel} elements overflows"))?;
        let bytes = match &mut self.storages {
            Storages::Legacy(map) => map
                .get(key)
                .ok_or_else(|| format!("storage '{key}' is not in the file"))?,
            Storages::Zip {
                zip,
                prefix,
                file_len,
                cache,
            } => {
                if !cache.contains_key(key) {
                    let name = format!("{prefix}data/{key}");
                    let mut e = zip
                        .by_name(&name)
                        .map_err(|e| format!("storage '{key}' (zip entry {name}): {e}"))?;
                    // torch.save writes each storage whole: an entry of
                    // another size was cut or swapped, and its bytes are not
                    // the weights.
                    if e.size() != need as u64 {
                        return Err(format!(
                            "storage '{key}' (zip entry {name}) holds {} bytes but the pickle declares \
                             {numel} {dtype:?} elements ({need} bytes): the file is truncated or corrupt",
                            e.size()
                        ));
                    }
                    if e.size() > *file_len {
                        return Err(format!(
                            "storage '{key}' (zip entry {name}) claims {} bytes, more than the file",
                            e.size()
                        ));
                    }
                    // Read to the end, so the zip reader checks the entry's CRC.
                    let mut buf = Vec::with_capacity(need);
                    e.read_to_end(&mut buf)
                        .map_err(|err| format!("storage '{key}': {err} (truncated or corrupt?)"))?;
                    if buf.len() != need {
                        return Err(format!(
                            "storage '{key}' (zip entry {name}) ends after {} of its {need} bytes: the file is truncated",
                            buf.len()
                        ));
                    }
                    cache.insert(key.to_string(), buf);
                }
                &cache[key]
            }
        };
        if bytes.len() != need {
            return Err(format!(
                "storage '{key}' holds {} bytes but the pickle declares {numel} {dtype:?} elements \
                 ({need} bytes): the file is truncated or corrupt",
                bytes.len()
            ));
        }
        Ok(&bytes[..need])
    }
}
