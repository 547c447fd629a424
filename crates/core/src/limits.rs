//! The allocation policy: every size read from a file or a request is
//! checked before anything of that size is allocated.
//!
//! Element counts are computed with checked arithmetic (a shape whose count
//! overflows is refused, never wrapped to a small number), and the bytes
//! are compared with one process-wide memory limit: what a single model
//! load, constant fold, array or call may allocate at once. The limit is
//! `--max-memory` on the CLI ([`set_max_memory`]), else the environment
//! variable [`ENV_VAR`], else [`default_max_memory`]: a quarter of the
//! smaller of the machine's memory and the process's address-space limit,
//! so that an allocation the limit lets through (and the copy or two an
//! operation makes of it) still fits.

use std::sync::atomic::{AtomicUsize, Ordering};

use crate::error::{Error, Result};

/// The environment variable read for the memory limit when no flag sets it
/// (`LEGIBLE_MAX_MEMORY=2G`, see [`parse_size`]).
pub const ENV_VAR: &str = "LEGIBLE_MAX_MEMORY";

/// Used where the machine's memory cannot be read (16 GiB).
const FALLBACK_MEMORY: u64 = 16 << 30;

/// 0 until set or first read.
static MAX_MEMORY: AtomicUsize = AtomicUsize::new(0);

/// The memory limit in bytes: [`set_max_memory`]'s value, else
/// [`ENV_VAR`]'s (an unparsable value is ignored here; the CLI reports it),
/// else [`default_max_memory`].
pub fn max_memory() -> usize {
    match MAX_MEMORY.load(Ordering::Relaxed) {
        0 => {
            let limit = std::env::var(ENV_VAR)
                .ok()
                .and_then(|v| parse_size(&v).ok())
                .unwrap_or_else(default_max_memory);
            // A racing `set_max_memory` wins over the environment.
            let _ = MAX_MEMORY.compare_exchange(0, limit, Ordering::Relaxed, Ordering::Relaxed);
            MAX_MEMORY.load(Ordering::Relaxed)
        }
        limit => limit,
    }
}

/// Set the memory limit for the rest of the process (the CLI's
/// `--max-memory`); 0 is taken as 1 byte, refusing every sized allocation.
pub fn set_max_memory(bytes: usize) {
    MAX_MEMORY.store(bytes.max(1), Ordering::Relaxed);
}

/// A quarter of the smaller of the machine's physical memory and the
/// process's address-space limit (`RLIMIT_AS`), when they can be read.
pub fn default_max_memory() -> usize {
    let memory = physical_memory().unwrap_or(FALLBACK_MEMORY);
    let memory = match address_space_limit() {
        Some(limit) => memory.min(limit),
        None => memory,
    };
    usize::try_from(memory / 4).unwrap_or(usize::MAX).max(1 << 20)
}

#[cfg(unix)]
fn physical_memory() -> Option<u64> {
    // SAFETY: sysconf reads a configuration value; no memory is passed.
    let pages = unsafe { libc::sysconf(libc::_SC_PHYS_PAGES) };
    // SAFETY: as above.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    (pages > 0 && page > 0).then(|| (pages as u64).saturating_mul(page as u64))
}

#[cfg(not(unix))]
fn physical_memory() -> Option<u64> {
    None
}

#[cfg(unix)]
// rlim_t is u64 on Linux, not on every unix.
#[allow(clippy::unnecessary_cast)]
fn address_space_limit() -> Option<u64> {
    let mut limit = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit writes one rlimit struct, which `limit` is.
    let ok = unsafe { libc::getrlimit(libc::RLIMIT_AS, &mut limit) } == 0;
    (ok && limit.rlim_cur != libc::RLIM_INFINITY).then_some(limit.rlim_cur as u64)
}

#[cfg(not(unix))]
fn address_space_limit() -> Option<u64> {
    None
}

/// A size in bytes as a user writes it: `1073741824`, `512M`, `2G`, `1.5GiB`
/// (K, M, G, T are powers of 1024, with or without `i` and `B`). Errors name
/// the value.
pub fn parse_size(text: &str) -> Result<usize> {
    let bad = || {
        Error::argument(
            "--max-memory",
            format!("'{text}' is not a size in bytes (e.g. 4G, 512M, 1073741824)"),
        )
    };
    let t = text.trim();
    let t = t
        .strip_suffix("iB")
        .or_else(|| t.strip_suffix('B'))
        .or_else(|| t.strip_suffix('b'))
        .unwrap_or(t);
    let (number, scale) = match t.char_indices().last() {
        Some((i, c)) if c.is_ascii_alphabetic() => {
            let shift = match c.to_ascii_uppercase() {
                'K' => 10,
                'M' => 20,
                'G' => 30,
                'T' => 40,
                _ => return Err(bad()),
            };
            (&t[..i], (1u64 << shift) as f64)
        }
        _ => (t, 1.0),
    };
    let value: f64 = number.trim().parse().map_err(|_| bad())?;
    let bytes = value * scale;
    if !bytes.is_finite() || bytes < 1.0 || bytes > usize::MAX as f64 {
        return Err(bad());
    }
    Ok(bytes as usize)
}

/// The element count of `dims`, refused when it overflows or when
/// `count * elem_size` bytes pass the memory limit. `what` names the tensor
/// or array (`initializer 'w'`, `node 'r' (Range) output`, `x.npy`) in the
/// error.
pub fn check_elements(what: &str, dims: &[usize], elem_size: usize) -> Result<usize> {
    let count = dims.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
    let bytes = count.and_then(|n| n.checked_mul(elem_size));
    match (count, bytes) {
        (Some(n), Some(b)) if b <= max_memory() => Ok(n),
        _ => Err(too_large(
            what,
            format!("shape {dims:?} of {elem_size}-byte elements"),
            bytes.map(|b| b as u64),
        )),
    }
}

/// [`check_elements`] for dimensions as a file stores them (`i64`, `u64`):
/// a negative dimension is refused too.
pub fn check_dims<T: Copy + std::fmt::Debug + TryInto<usize>>(
    what: &str,
    dims: &[T],
    elem_size: usize,
) -> Result<(Vec<usize>, usize)> {
    let sizes: Option<Vec<usize>> = dims.iter().map(|&d| d.try_into().ok()).collect();
    let Some(sizes) = sizes else {
        return Err(too_large(
            what,
            format!("shape {dims:?}, which has a negative or oversized dimension,"),
            None,
        ));
    };
    let count = check_elements(what, &sizes, elem_size)?;
    Ok((sizes, count))
}

/// Refuse `bytes` (of `what`) when they pass the memory limit.
pub fn check_bytes(what: &str, bytes: u64) -> Result<usize> {
    match usize::try_from(bytes) {
        Ok(b) if b <= max_memory() => Ok(b),
        // The size is the byte count itself: leave `size` empty so the
        // message says it once.
        _ => Err(too_large(what, String::new(), Some(bytes))),
    }
}

fn too_large(what: &str, size: String, bytes: Option<u64>) -> Error {
    Error::TooLarge {
        what: what.to_string(),
        size,
        bytes,
        limit: max_memory() as u64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_with_binary_suffixes() {
        assert_eq!(parse_size("1024").unwrap(), 1024);
        assert_eq!(parse_size("4K").unwrap(), 4096);
        assert_eq!(parse_size("512M").unwrap(), 512 << 20);
        assert_eq!(parse_size("2G").unwrap(), 2 << 30);
        assert_eq!(parse_size("2GiB").unwrap(), 2 << 30);
        assert_eq!(parse_size("1.5g").unwrap(), 3 << 29);
        for bad in ["", "G", "-1G", "x", "1Q", "nan", "0"] {
            assert!(parse_size(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn an_overflowing_count_is_refused_not_wrapped() {
        let e = check_elements("t", &[1 << 32, 1 << 32], 4)
            .unwrap_err()
            .to_string();
        assert!(e.contains("t") && e.contains("4294967296"), "{e}");
        assert!(check_elements("t", &[1 << 40], 4).is_err());
        assert_eq!(check_elements("t", &[3, 4], 4).unwrap(), 12);
        assert_eq!(check_elements("t", &[], 4).unwrap(), 1);
        assert!(check_dims("t", &[-1i64, 2], 4).is_err());
        assert_eq!(check_dims("t", &[2i64, 3], 8).unwrap(), (vec![2, 3], 6));
    }

    #[test]
    fn a_byte_count_is_said_once() {
        // u64::MAX passes any limit the process can have, so the test does
        // not touch the global limit other tests share.
        let e = check_bytes("f.onnx", u64::MAX).unwrap_err().to_string();
        let n = u64::MAX.to_string();
        assert!(
            e.starts_with(&format!("f.onnx: {n} bytes is over the memory limit")),
            "{e}"
        );
        assert_eq!(e.matches(&n).count(), 1, "{e}");
    }

    #[test]
    fn the_default_is_under_the_machine() {
        let d = default_max_memory() as u64;
        assert!(d >= 1 << 20);
        if let Some(m) = physical_memory() {
            assert!(d <= m / 4 + (1 << 20));
        }
    }
}
