//! Which build this is: the git commit it was made from, embedded by
//! `build.rs`, so a result can name the code that produced it.

/// `git rev-parse HEAD` at build time, or `"unknown"` when built outside a
/// git checkout (a crates tarball) or without git.
pub const COMMIT: &str = env!("LEGIBLE_COMMIT");

/// Whether the sources that build the binary (`src`, `crates`, the
/// manifests, `build.rs`) had uncommitted changes at build time; `None`
/// when unknown (no git).
pub fn dirty() -> Option<bool> {
    match env!("LEGIBLE_DIRTY") {
        "true" => Some(true),
        "false" => Some(false),
        _ => None,
    }
}

/// `0.1.0 (commit 8ceca02..., sources clean)`: the version `legible --version` prints.
pub const VERSION: &str = concat!(
    env!("CARGO_PKG_VERSION"),
    " (commit ",
    env!("LEGIBLE_COMMIT"),
    ", sources ",
    env!("LEGIBLE_DIRTY_WORD"),
    ")"
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_commit_is_a_hash_or_unknown() {
        assert!(
            COMMIT == "unknown" || (COMMIT.len() == 40 && COMMIT.bytes().all(|b| b.is_ascii_hexdigit())),
            "{COMMIT}"
        );
        assert_eq!(dirty().is_none(), COMMIT == "unknown");
    }
}
