//! `.npz` files: a zip of `.npy` entries, each read whole after its
//! declared size is checked against the memory limit, then parsed by
//! [`super::npy::parse`] (which checks the array's own header).

use std::io::Read;
use std::path::Path;

use crate::error::{Error, Result};
use crate::files;
use crate::limits;

use candle_core::Tensor;

/// Every array of the `.npz` at `path` (`what` names it), in file order.
pub(crate) fn read(path: &Path, what: &str) -> Result<Vec<(String, Tensor)>> {
    let (file, file_len) = files::open_regular(path)?;
    let bad = |reason: String| Error::argument(what, format!("not a readable numpy array file: {reason}"));
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file)).map_err(|e| bad(e.to_string()))?;
    let mut arrays = Vec::with_capacity(zip.len().min(1024));
    for i in 0..zip.len() {
        let mut entry = zip.by_index(i).map_err(|e| bad(e.to_string()))?;
        let name = entry.name().map_err(|e| bad(e.to_string()))?.to_string();
        let entry_what = format!("{what} entry {name}");
        let size = limits::check_bytes(&entry_what, entry.size())?;
        // A stored entry cannot be larger than the file; a deflated one is
        // bounded by its declared size (read no further than it).
        let mut bytes = Vec::with_capacity(size.min(file_len as usize));
        (&mut entry)
            .take(size as u64)
            .read_to_end(&mut bytes)
            .map_err(|e| bad(format!("entry {name}: {e}")))?;
        let t = super::npy::parse(&bytes, &entry_what)?;
        let name = name.strip_suffix(".npy").unwrap_or(&name).to_string();
        arrays.push((name, t));
    }
    Ok(arrays)
}
