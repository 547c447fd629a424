//! A safetensors file's header checked before it is memory-mapped: a
//! regular file (no FIFO, no device), a header length inside the file, and
//! no tensor named twice. The safetensors crate already refuses overlapping
//! or gapped data ranges, sizes that disagree with a dtype and shape, and
//! element counts that overflow (`Metadata::validate`), but reads the
//! header into a map, where a repeated key silently replaces the first.

use std::io::Read;
use std::path::Path;

use serde::de::{Deserializer, IgnoredAny, MapAccess, Visitor};

use crate::error::{Error, Result};

/// What the safetensors crate accepts at most (100 MB).
const MAX_HEADER: u64 = 100_000_000;

/// Refuse `path` unless it is a regular file whose header holds each
/// tensor name once.
pub(crate) fn check(path: &Path) -> Result<()> {
    let (mut file, size) = legible_core::files::open_regular(path)?;
    let invalid = |reason: String| Error::invalid_model(path, reason);
    let mut len = [0u8; 8];
    file.read_exact(&mut len).map_err(|_| {
        invalid(format!(
            "not a readable safetensors file: {size} bytes, shorter than its header"
        ))
    })?;
    let n = u64::from_le_bytes(len);
    if n > MAX_HEADER || n > size - 8 {
        return Err(invalid(format!(
            "not a readable safetensors file: its header declares {n} bytes, the file has {size}"
        )));
    }
    let mut header = Vec::with_capacity(n as usize);
    file.take(n)
        .read_to_end(&mut header)
        .map_err(|source| Error::io(path, source))?;
    let mut de = serde_json::Deserializer::from_slice(&header);
    match de.deserialize_map(UniqueKeys) {
        Ok(()) => Ok(()),
        // Not JSON or not an object: the safetensors crate says so in its
        // own words when it parses the file.
        Err(e) if !e.is_data() => Ok(()),
        Err(e) => Err(invalid(format!("not a readable safetensors file: {e}"))),
    }
}

/// Visits the header's top-level object and fails on a repeated key.
struct UniqueKeys;

impl<'de> Visitor<'de> for UniqueKeys {
    type Value = ();

    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("a JSON object")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> std::result::Result<(), A::Error> {
        let mut seen = std::collections::HashSet::new();
        while let Some(key) = map.next_key::<String>()? {
            map.next_value::<IgnoredAny>()?;
            if !seen.insert(key.clone()) {
                return Err(serde::de::Error::custom(format!(
                    "the header names tensor '{key}' twice"
                )));
            }
        }
        Ok(())
    }
}
