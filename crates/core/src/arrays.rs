//! Arrays in numpy's `.npy` and `.npz` formats, for the CLI's inputs and
//! outputs, with the dtype conversions a user expects (float64 states for a
//! float32 model; integer-valued floats for an int64 model).

use std::path::Path;

use candle_core::{DType, Tensor};

use crate::error::{Error, Result};
use crate::files;

mod npy;
mod npz;

fn is_npz(path: &Path) -> bool {
    path.extension()
        .map(|e| e.eq_ignore_ascii_case("npz"))
        .unwrap_or(false)
}

/// Read every array in a `.npy` (one array, named "") or `.npz` file
/// (sorted by name). The file must be a regular file, and every array's
/// declared shape is checked against the memory limit (`limits`) before
/// its data is read: a header may declare any size.
pub fn read(path: &Path) -> Result<Vec<(String, Tensor)>> {
    let file = path.display().to_string();
    if is_npz(path) {
        let mut v = npz::read(path, &file)?;
        v.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(v)
    } else {
        let bytes = files::read_regular(path)?;
        Ok(vec![(String::new(), npy::parse(&bytes, &file)?)])
    }
}

/// The array of a whole `.npy` file held in `bytes` (`what` names it in
/// errors), under the same checks as [`read`].
pub fn parse_npy(bytes: &[u8], what: &str) -> Result<Tensor> {
    npy::parse(bytes, what)
}

/// Write arrays: one to `.npy`, any number (by name) to `.npz`.
pub fn write(path: &Path, arrays: &[(String, Tensor)]) -> Result<()> {
    let ctx = |e: candle_core::Error| Error::tensor(format!("writing {}", path.display()), e);
    if is_npz(path) {
        let named: Vec<(&str, &Tensor)> = arrays.iter().map(|(n, t)| (n.as_str(), t)).collect();
        Tensor::write_npz(&named, path).map_err(ctx)
    } else {
        match arrays {
            [(_, t)] => t.write_npy(path).map_err(ctx),
            _ => Err(Error::argument(
                &path.display().to_string(),
                format!("{} arrays to write: use a .npz output", arrays.len()),
            )),
        }
    }
}

/// Convert `t` to the dtype a model input wants, when that loses nothing:
/// float to float, integer to integer, or integer-valued floats to int64.
pub fn coerce(name: &str, t: Tensor, want: DType) -> Result<Tensor> {
    let have = t.dtype();
    if have == want {
        return Ok(t);
    }
    let err = |e: candle_core::Error| Error::input(name, e.to_string());
    let is_float = |d: DType| d.is_float();
    if is_float(have) && is_float(want) {
        return t.to_dtype(want).map_err(err);
    }
    if !is_float(have) && !is_float(want) {
        return t.to_dtype(want).map_err(err);
    }
    if is_float(have) && want == DType::I64 {
        let f = t
            .to_dtype(DType::F64)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f64>())
            .map_err(err)?;
        if let Some(bad) = f.iter().find(|v| v.fract() != 0.0 || !v.is_finite()) {
            return Err(Error::input(
                name,
                format!("the model takes integers (int64) but the array holds {have:?} values such as {bad}"),
            ));
        }
        return t.to_dtype(DType::I64).map_err(err);
    }
    if !is_float(have) && is_float(want) {
        return t.to_dtype(want).map_err(err);
    }
    Err(Error::input(
        name,
        format!("the model takes {want:?}, the array is {have:?}"),
    ))
}
