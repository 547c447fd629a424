//! Opening the files a user names (models, external data, arrays, Q-tables,
//! set files): regular files only, and never more bytes than the memory
//! limit allows (`limits`).
//!
//! A FIFO blocks its reader until a writer comes, and a device such as
//! `/dev/zero` never ends: both are refused before a byte is read. The file
//! is opened without blocking (`O_NONBLOCK`, which a regular file ignores)
//! and its type checked on the open handle, so a path swapped between the
//! check and the read cannot slip through.

use std::fs::File;
use std::io::Read;
use std::path::Path;

use crate::error::{Error, Result};
use crate::limits;

/// What a non-regular file is, for [`Error::NotRegularFile`].
fn kind(meta: &std::fs::Metadata) -> &'static str {
    let t = meta.file_type();
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_fifo() {
            return "a FIFO";
        }
        if t.is_char_device() {
            return "a character device";
        }
        if t.is_block_device() {
            return "a block device";
        }
        if t.is_socket() {
            return "a socket";
        }
    }
    if t.is_dir() {
        "a directory"
    } else {
        "not a regular file"
    }
}

/// Open `path` for reading when it is a regular file (symlinks followed),
/// with its size.
pub fn open_regular(path: &Path) -> Result<(File, u64)> {
    let mut options = std::fs::OpenOptions::new();
    options.read(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.custom_flags(libc::O_NONBLOCK);
    }
    let file = options.open(path).map_err(|e| Error::io(path, e))?;
    let meta = file.metadata().map_err(|e| Error::io(path, e))?;
    if !meta.is_file() {
        return Err(Error::NotRegularFile {
            path: path.to_path_buf(),
            kind: kind(&meta),
        });
    }
    Ok((file, meta.len()))
}

/// Refuse `path` unless it is a regular file (for readers that open it
/// themselves, such as a memory map).
pub fn check_regular(path: &Path) -> Result<u64> {
    open_regular(path).map(|(_, len)| len)
}

/// The whole of the regular file `path`, refused when its size passes the
/// memory limit.
pub fn read_regular(path: &Path) -> Result<Vec<u8>> {
    let (file, len) = open_regular(path)?;
    let len = limits::check_bytes(&path.display().to_string(), len)?;
    read_at_most(file, path, len)
}

/// Up to `len` bytes of `file` from where it stands: a file that grows
/// while read is cut at the size it had.
fn read_at_most(file: File, path: &Path, len: usize) -> Result<Vec<u8>> {
    let mut bytes = Vec::with_capacity(len);
    file.take(len as u64)
        .read_to_end(&mut bytes)
        .map_err(|e| Error::io(path, e))?;
    Ok(bytes)
}

/// `length` bytes of the regular file `path` from `offset` (to its end when
/// `length` is `None`), checked against the file's size and the memory
/// limit before reading. `what` names the reader in errors.
pub fn read_range(path: &Path, offset: u64, length: Option<u64>, what: &str) -> Result<Vec<u8>> {
    use std::io::{Seek, SeekFrom};
    let (mut file, size) = open_regular(path)?;
    let end = match length {
        Some(len) => offset.checked_add(len),
        None => Some(size),
    };
    let len = match end {
        Some(end) if end <= size && offset <= end => end - offset,
        _ => {
            return Err(Error::argument(
                what,
                format!(
                    "range offset {offset} length {} lies outside {} ({size} bytes): truncated file?",
                    length.map_or("(to the end)".to_string(), |l| l.to_string()),
                    path.display()
                ),
            ))
        }
    };
    let len = limits::check_bytes(what, len)?;
    file.seek(SeekFrom::Start(offset))
        .map_err(|e| Error::io(path, e))?;
    read_at_most(file, path, len)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(unix)]
    #[test]
    fn devices_and_fifos_are_refused_before_reading() {
        let e = read_regular(Path::new("/dev/zero")).unwrap_err().to_string();
        assert!(e.contains("/dev/zero is a character device"), "{e}");
        let dir = std::env::temp_dir().join(format!("legible-files-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let fifo = dir.join("fifo");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: mkfifo reads the NUL-terminated path `c` owns.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let e = read_regular(&fifo).unwrap_err().to_string();
        assert!(e.contains("is a FIFO"), "{e}");
        let e = read_regular(&dir).unwrap_err().to_string();
        assert!(e.contains("is a directory"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_range_is_checked_against_the_file() {
        let dir = std::env::temp_dir().join(format!("legible-range-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("data");
        std::fs::write(&p, b"0123456789").unwrap();
        assert_eq!(read_range(&p, 2, Some(3), "t").unwrap(), b"234");
        assert_eq!(read_range(&p, 8, None, "t").unwrap(), b"89");
        let e = read_range(&p, 8, Some(3), "t").unwrap_err().to_string();
        assert!(e.contains("offset 8") && e.contains("10 bytes"), "{e}");
        assert!(read_range(&p, u64::MAX, Some(2), "t").is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
