//! Embeds the git commit the binary is built from, so results can name it
//! (`eval tunnel --json`, `legible --version`): `LEGIBLE_COMMIT` is
//! `git rev-parse HEAD`, or "unknown" outside a git checkout (a crates
//! tarball, git missing); `LEGIBLE_DIRTY` is "true" when the sources that
//! build the binary have uncommitted changes, "false", or "unknown".

use std::path::{Path, PathBuf};
use std::process::Command;

/// What builds the binary: a change under these reruns this script, and
/// only changes under these make the build dirty.
const SOURCES: [&str; 5] = ["src", "crates", "Cargo.toml", "Cargo.lock", "build.rs"];

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    for s in SOURCES {
        println!("cargo:rerun-if-changed={s}");
    }
    // Only this package's own repository: a tarball unpacked inside some
    // other checkout must not take that checkout's commit.
    let here = std::env::var("CARGO_MANIFEST_DIR")
        .ok()
        .and_then(|d| Path::new(&d).canonicalize().ok());
    let top = git(&["rev-parse", "--show-toplevel"]).and_then(|t| Path::new(&t).canonicalize().ok());
    let commit = git(&["rev-parse", "HEAD"]).filter(|c| !c.is_empty() && here.is_some() && here == top);
    if commit.is_some() {
        // A commit or checkout moves HEAD or the branch it names; `git add`
        // rewrites the index. Paths that do not exist are left out (cargo
        // would rerun every build).
        let mut watched = vec!["HEAD".to_string(), "index".to_string(), "packed-refs".to_string()];
        if let Some(branch) = git(&["symbolic-ref", "-q", "HEAD"]) {
            watched.push(branch);
        }
        for name in watched {
            if let Some(p) = git(&["rev-parse", "--git-path", &name]).map(PathBuf::from) {
                if Path::new(&p).exists() {
                    println!("cargo:rerun-if-changed={}", p.display());
                }
            }
        }
    }
    let dirty = match &commit {
        Some(_) => {
            let mut args = vec!["status", "--porcelain", "--untracked-files=no", "--"];
            args.extend(SOURCES);
            git(&args).map(|s| (!s.is_empty()).to_string())
        }
        None => None,
    };
    println!(
        "cargo:rustc-env=LEGIBLE_COMMIT={}",
        commit.as_deref().unwrap_or("unknown")
    );
    println!(
        "cargo:rustc-env=LEGIBLE_DIRTY={}",
        dirty.as_deref().unwrap_or("unknown")
    );
    // The same for people, in `legible --version`.
    let word = match dirty.as_deref() {
        Some("true") => "modified",
        Some(_) => "clean",
        None => "unknown",
    };
    println!("cargo:rustc-env=LEGIBLE_DIRTY_WORD={word}");
}
