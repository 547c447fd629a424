//! The `.npy` format read from bytes already in memory, header first: the
//! declared shape is checked (`limits::check_dims`) and compared with the
//! bytes present before anything of its size is allocated. candle's own
//! reader allocates what the header declares, so a 2^40-row header aborted
//! the process; this one refuses it with the file's name.
//!
//! Accepts what candle's reader did: versions 1 to 3, little-endian or
//! byte-order-free descriptors `f2 f4 f8 i2 i4 i8 u1 u4 b1` (bool as u8), C
//! order.

use candle_core::{DType, Device, Tensor};

use crate::error::{Error, Result};
use crate::limits;

const MAGIC: &[u8] = b"\x93NUMPY";

fn bad(what: &str, reason: impl std::fmt::Display) -> Error {
    Error::argument(what, format!("not a readable numpy array file: {reason}"))
}

/// The array in `bytes`, a whole `.npy` file; `what` names it in errors.
pub(crate) fn parse(bytes: &[u8], what: &str) -> Result<Tensor> {
    let rest = bytes
        .strip_prefix(MAGIC)
        .ok_or_else(|| bad(what, "it does not start with the .npy magic string"))?;
    let (len, rest) = match rest {
        [1, _, a, b, rest @ ..] => (u16::from_le_bytes([*a, *b]) as usize, rest),
        [2 | 3, _, a, b, c, d, rest @ ..] => (u32::from_le_bytes([*a, *b, *c, *d]) as usize, rest),
        [v, ..] => return Err(bad(what, format!("unsupported .npy version {v}"))),
        [] => return Err(bad(what, "the header is cut short")),
    };
    if len > rest.len() {
        return Err(bad(
            what,
            format!("the header declares {len} bytes but {} follow", rest.len()),
        ));
    }
    let (header, data) = rest.split_at(len);
    let header = std::str::from_utf8(header).map_err(|_| bad(what, "the header is not text"))?;
    let header = Header::parse(header).map_err(|reason| bad(what, reason))?;
    if header.fortran_order {
        return Err(bad(what, "Fortran-ordered arrays are not supported"));
    }
    let size = header.dtype.size_in_bytes();
    let (dims, count) = limits::check_dims(what, &header.shape, size)?;
    let need = count * size; // checked by check_dims
    if data.len() < need {
        return Err(bad(
            what,
            format!(
                "its header declares shape {dims:?} ({need} bytes of data) but {} bytes follow",
                data.len()
            ),
        ));
    }
    let data = &data[..need];
    let t = match header.dtype {
        DType::F16 => from_le(data, &dims, |b: [u8; 2]| half::f16::from_le_bytes(b)),
        DType::F32 => from_le(data, &dims, f32::from_le_bytes),
        DType::F64 => from_le(data, &dims, f64::from_le_bytes),
        DType::I16 => from_le(data, &dims, i16::from_le_bytes),
        DType::I32 => from_le(data, &dims, i32::from_le_bytes),
        DType::I64 => from_le(data, &dims, i64::from_le_bytes),
        DType::U32 => from_le(data, &dims, u32::from_le_bytes),
        _ => Tensor::from_vec(data.to_vec(), dims.as_slice(), &Device::Cpu),
    };
    t.map_err(|e| bad(what, e))
}

fn from_le<T: candle_core::WithDType, const N: usize>(
    data: &[u8],
    dims: &[usize],
    f: impl Fn([u8; N]) -> T,
) -> candle_core::Result<Tensor> {
    let v: Vec<T> = data
        .chunks_exact(N)
        .map(|c| f(c.try_into().expect("chunks_exact yields N bytes")))
        .collect();
    Tensor::from_vec(v, dims, &Device::Cpu)
}

struct Header {
    dtype: DType,
    fortran_order: bool,
    /// As written: u64 so that any number the header holds is read and
    /// then refused by size, not by parse error.
    shape: Vec<u64>,
}

impl Header {
    /// `{'descr': '<f4', 'fortran_order': False, 'shape': (64, 4), }`.
    fn parse(header: &str) -> std::result::Result<Header, String> {
        let body = header
            .trim_matches(|c: char| c == '{' || c == '}' || c == '\n' || c.is_whitespace())
            .to_string();
        let mut parts = Vec::new();
        let mut depth = 0i32;
        let mut start = 0;
        for (i, c) in body.char_indices() {
            match c {
                '(' => depth += 1,
                ')' => depth -= 1,
                ',' if depth == 0 => {
                    parts.push(&body[start..i]);
                    start = i + 1;
                }
                _ => {}
            }
        }
        parts.push(&body[start..]);
        let mut descr = None;
        let mut fortran = None;
        let mut shape = None;
        for part in parts.iter().map(|p| p.trim()).filter(|p| !p.is_empty()) {
            let Some((key, value)) = part.split_once(':') else {
                return Err(format!("cannot parse the header {header:?}"));
            };
            let key = key.trim().trim_matches(|c| c == '\'' || c == '"');
            let value = value.trim().trim_matches(|c| c == '\'' || c == '"');
            match key {
                "descr" => descr = Some(value),
                "fortran_order" => fortran = Some(value),
                "shape" => shape = Some(value),
                _ => {}
            }
        }
        let fortran_order = match fortran {
            None | Some("False") => false,
            Some("True") => true,
            Some(other) => return Err(format!("unknown fortran_order {other}")),
        };
        let descr = descr.ok_or("the header has no descr")?;
        if descr.starts_with('>') {
            return Err(format!("big-endian dtype {descr} is not supported"));
        }
        let dtype = match descr.trim_matches(|c: char| c == '=' || c == '<' || c == '|') {
            "e" | "f2" => DType::F16,
            "f" | "f4" => DType::F32,
            "d" | "f8" => DType::F64,
            "i" | "i4" => DType::I32,
            "q" | "i8" => DType::I64,
            "h" | "i2" => DType::I16,
            "B" | "u1" | "?" | "b1" => DType::U8,
            "I" | "u4" => DType::U32,
            other => return Err(format!("unsupported dtype {other}")),
        };
        let shape = shape.ok_or("the header has no shape")?;
        let shape = shape.trim_matches(|c: char| c == '(' || c == ')' || c == ',');
        let shape = if shape.trim().is_empty() {
            vec![]
        } else {
            shape
                .split(',')
                .map(|v| v.trim().parse::<u64>())
                .collect::<std::result::Result<Vec<_>, _>>()
                .map_err(|_| format!("the shape ({shape}) is not a tuple of sizes"))?
        };
        Ok(Header {
            dtype,
            fortran_order,
            shape,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn npy(header: &str, data: &[u8]) -> Vec<u8> {
        let mut h = header.to_string();
        while !(MAGIC.len() + 4 + h.len() + 1).is_multiple_of(64) {
            h.push(' ');
        }
        h.push('\n');
        let mut v = MAGIC.to_vec();
        v.extend([1, 0]);
        v.extend((h.len() as u16).to_le_bytes());
        v.extend(h.as_bytes());
        v.extend(data);
        v
    }

    #[test]
    fn a_small_array_reads_back() {
        let data: Vec<u8> = [1f32, 2.0, 3.0, 4.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let b = npy(
            "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 2), }",
            &data,
        );
        let t = parse(&b, "x.npy").unwrap();
        assert_eq!(t.to_vec2::<f32>().unwrap(), [[1.0, 2.0], [3.0, 4.0]]);
        let b = npy(
            "{'descr': '<i8', 'fortran_order': False, 'shape': (), }",
            &7i64.to_le_bytes(),
        );
        assert_eq!(parse(&b, "x.npy").unwrap().to_scalar::<i64>().unwrap(), 7);
    }

    #[test]
    fn a_huge_declared_shape_is_refused_before_allocating() {
        for shape in [
            "(2147483648, 4)",
            "(9223372036854775808,)",
            "(4294967296, 4294967296)",
        ] {
            let h = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}");
            let e = parse(&npy(&h, &[0; 16]), "big.npy").unwrap_err().to_string();
            assert!(e.contains("big.npy"), "{e}");
        }
        let h = "{'descr': '<f4', 'fortran_order': False, 'shape': (5,), }";
        let e = parse(&npy(h, &[0; 16]), "short.npy").unwrap_err().to_string();
        assert!(
            e.contains("20 bytes of data") && e.contains("16 bytes follow"),
            "{e}"
        );
    }

    #[test]
    fn a_header_longer_than_the_file_is_refused() {
        let mut v = MAGIC.to_vec();
        v.extend([2, 0]);
        v.extend(u32::MAX.to_le_bytes());
        let e = parse(&v, "h.npy").unwrap_err().to_string();
        assert!(e.contains("4294967295 bytes"), "{e}");
    }
}
