//! `--output FILE`: the format is the file's extension. `.npy` (one array),
//! `.npz` (named arrays), `.csv` (one row per state: a column per value,
//! named `name` or `name[i]` / `name[i][j]`), `.json` (an object of nested
//! arrays by name). Any other extension is refused before anything runs.

use std::fmt::Write as _;
use std::path::Path;

use candle_core::{DType, Tensor};
use legible::{arrays, Error};

/// The formats `--output` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Npy,
    Npz,
    Csv,
    Json,
}

impl Format {
    /// The format of `path`, or an error naming the extensions accepted.
    pub fn of(path: &Path) -> Result<Format, Error> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("npy") => Ok(Format::Npy),
            Some("npz") => Ok(Format::Npz),
            Some("csv") => Ok(Format::Csv),
            Some("json") => Ok(Format::Json),
            other => Err(Error::argument(
                "output",
                format!(
                    "{}: unknown output format {}; use .npy, .npz, .csv or .json",
                    path.display(),
                    other.map_or("(no extension)".to_string(), |e| format!("'.{e}'"))
                ),
            )),
        }
    }
}

/// Writes `arrays` to `path` in the format of its extension. `.npy` takes
/// the first array only when `first_for_npy` (the CLI's documented
/// shortcut: `act --output a.npy` writes the actions), else exactly one.
pub fn write(path: &Path, named: &[(String, Tensor)], first_for_npy: bool) -> Result<(), Error> {
    let format = Format::of(path)?;
    // `--output runs/q.csv` in a fresh clone: make the folder, as `train` does.
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| Error::io(dir, source))?;
    }
    match format {
        Format::Npy if first_for_npy => Ok(arrays::write(path, &named[..1.min(named.len())])?),
        Format::Npy | Format::Npz => Ok(arrays::write(path, named)?),
        Format::Csv => save(path, &csv(named)?),
        Format::Json => save(path, &json(named)?),
    }
}

fn save(path: &Path, text: &str) -> Result<(), Error> {
    std::fs::write(path, text).map_err(|source| Error::io(path, source))
}

/// How a column's values print.
#[derive(Clone, Copy)]
enum Kind {
    Int,
    /// Shortest text that reads back as the same f32.
    F32,
    F64,
}

/// A tensor's values as f64 with its dims (integers exactly up to 2^53).
fn values(name: &str, t: &Tensor) -> Result<(Vec<usize>, Vec<f64>, Kind), Error> {
    let ctx = |e| Error::tensor(format!("output '{name}'"), e);
    let kind = match t.dtype() {
        DType::F64 => Kind::F64,
        d if d.is_float() => Kind::F32,
        _ => Kind::Int,
    };
    let flat = t
        .flatten_all()
        .and_then(|f| f.to_dtype(DType::F64))
        .map_err(ctx)?;
    Ok((t.dims().to_vec(), flat.to_vec1::<f64>().map_err(ctx)?, kind))
}

fn number(v: f64, kind: Kind) -> String {
    if let Kind::Int = kind {
        format!("{}", v as i64)
    } else if v.is_finite() {
        match kind {
            Kind::F32 => format!("{}", v as f32),
            _ => format!("{v}"),
        }
    } else if v.is_nan() {
        "NaN".into()
    } else if v > 0.0 {
        "Infinity".into()
    } else {
        "-Infinity".into()
    }
}

/// One row per index of the first axis, which every array shares.
fn csv(named: &[(String, Tensor)]) -> Result<String, Error> {
    let cols: Vec<(String, Vec<usize>, Vec<f64>, Kind)> = named
        .iter()
        .map(|(n, t)| values(n, t).map(|(d, v, i)| (n.clone(), d, v, i)))
        .collect::<Result<_, _>>()?;
    let rows = cols.first().map_or(0, |c| c.1.first().copied().unwrap_or(1));
    let mut header = Vec::new();
    for (name, dims, _, _) in &cols {
        if dims.first().copied().unwrap_or(1) != rows {
            return Err(Error::argument(
                "output",
                format!("a .csv needs arrays with the same first axis; '{name}' has shape {dims:?}, not [{rows}, ...]"),
            ));
        }
        let inner = &dims[1.min(dims.len())..];
        let width: usize = inner.iter().product();
        for k in 0..width {
            let mut col = name.clone();
            let mut rest = k;
            let mut idx = vec![0; inner.len()];
            for (a, &d) in inner.iter().enumerate().rev() {
                idx[a] = rest % d;
                rest /= d;
            }
            for i in idx {
                let _ = write!(col, "[{i}]");
            }
            header.push(col);
        }
    }
    let mut out = header.join(",") + "\n";
    for r in 0..rows {
        let mut fields = Vec::new();
        for (_, dims, v, kind) in &cols {
            let width: usize = dims[1.min(dims.len())..].iter().product();
            fields.extend(v[r * width..(r + 1) * width].iter().map(|&x| number(x, *kind)));
        }
        out += &fields.join(",");
        out.push('\n');
    }
    Ok(out)
}

/// `{"name": nested arrays, ...}`; non-finite floats as null.
fn json(named: &[(String, Tensor)]) -> Result<String, Error> {
    fn nest(dims: &[usize], v: &[f64], kind: Kind) -> serde_json::Value {
        match dims {
            [] => match (v.first(), kind) {
                (Some(&x), Kind::Int) => serde_json::json!(x as i64),
                // Through f32's shortest text, so 0.1f32 is 0.1, not 0.10000000149.
                (Some(&x), Kind::F32) if x.is_finite() => {
                    serde_json::from_str(&format!("{}", x as f32)).unwrap_or(serde_json::Value::Null)
                }
                (Some(&x), _) => {
                    serde_json::Number::from_f64(x).map_or(serde_json::Value::Null, serde_json::Value::Number)
                }
                (None, _) => serde_json::Value::Null,
            },
            [n, rest @ ..] => {
                let step: usize = rest.iter().product();
                serde_json::Value::Array(
                    (0..*n)
                        .map(|i| nest(rest, &v[i * step..(i + 1) * step], kind))
                        .collect(),
                )
            }
        }
    }
    let mut obj = serde_json::Map::new();
    for (name, t) in named {
        let (dims, v, kind) = values(name, t)?;
        obj.insert(name.clone(), nest(&dims, &v, kind));
    }
    Ok(serde_json::Value::Object(obj).to_string() + "\n")
}
