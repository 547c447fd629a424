//! Shared by the targets: a small memory limit (a mutant may declare any
//! size; the loaders must refuse it, not allocate it) and a scratch folder
//! per process for the loaders that read paths.

#![allow(dead_code)] // each target uses part of it

use std::path::PathBuf;

/// Every target runs under a 256 MiB limit.
pub fn init() {
    legible_core::limits::set_max_memory(256 << 20);
}

/// `bytes` written to `name` in this process's scratch folder.
pub fn file(name: &str, bytes: &[u8]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("legible-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// The repository's test fixtures.
pub fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}
