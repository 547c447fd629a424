//! The book cannot drift: every shell example in `docs/src/*.md` (and in
//! `README.md`) runs against the `legible` binary cargo built for this test.
//!
//! The convention (CONTRIBUTING.md, "Examples in the book are tests"):
//! shell examples are ```` ```console ```` blocks. A line starting with `$ `
//! is a command (a trailing `\` continues it on the next line); the lines
//! after it, up to the next `$ ` line, are its expected output. Each block
//! runs in one `bash` (so `$ F=...` holds for the block's later commands),
//! in a fresh temporary folder that links every top-level entry of the
//! repository, so paths read as from the repository root and outputs land
//! in the temporary folder. Every command must exit 0, and every expected
//! line except `...` must appear in its output (stdout and stderr
//! together), in order, compared with surrounding blanks trimmed.
//! ```` ```console,no-run ```` blocks are skipped; their first line says why
//! (`# no-run: ...`).
//!
//! The other checks keep the fences honest: every block names its language
//! (rustdoc compiles a bare fence as Rust), the book has no `sh` blocks that
//! would escape this test, every page is in `SUMMARY.md`, and every page
//! with Rust blocks is a doctest of the `legible` crate (`src/lib.rs`).

#![cfg(unix)]

use std::fs;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");
const BIN: &str = env!("CARGO_BIN_EXE_legible");
/// The longest one block may run: the book's commands take well under a
/// second each; anything slower belongs in a `no-run` block.
const BLOCK_TIMEOUT: Duration = Duration::from_secs(120);

/// The fence languages a page may use, and what may follow them.
const LANGUAGES: &[&str] = &["console", "python", "rust", "toml", "json", "text"];

/// A fenced code block of a page.
struct Block {
    /// The page, relative to the repository root.
    page: String,
    /// The 1-based line of the opening fence.
    line: usize,
    /// The fence's language (`console` of `console,no-run`).
    lang: String,
    /// What follows the language (`no-run`), if anything.
    attrs: Vec<String>,
    /// The lines between the fences, the fence's indentation removed.
    body: Vec<String>,
}

impl Block {
    fn no_run(&self) -> bool {
        self.attrs.iter().any(|a| a == "no-run")
    }

    fn at(&self) -> String {
        format!("{}:{}", self.page, self.line)
    }
}

/// `docs/src/*.md` (sorted) and `README.md`.
fn pages() -> Vec<PathBuf> {
    let src = Path::new(ROOT).join("docs/src");
    let mut pages: Vec<PathBuf> = fs::read_dir(&src)
        .unwrap_or_else(|e| panic!("{}: {e}", src.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "md") && p.is_file())
        .collect();
    pages.sort();
    pages.push(Path::new(ROOT).join("README.md"));
    pages
}

fn relative(path: &Path) -> String {
    path.strip_prefix(ROOT).unwrap_or(path).display().to_string()
}

/// The fenced blocks of one page (backtick fences, as the book uses).
fn blocks(path: &Path) -> Vec<Block> {
    let text = fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let page = relative(path);
    let mut out = Vec::new();
    let mut open: Option<(Block, usize, usize)> = None; // (block, indent, fence length)
    for (i, raw) in text.lines().enumerate() {
        let trimmed = raw.trim_start();
        let indent = raw.len() - trimmed.len();
        let ticks = trimmed.chars().take_while(|&c| c == '`').count();
        match open.take() {
            None if ticks >= 3 => {
                let info = trimmed[ticks..].trim();
                let mut parts = info.split([',', ' ']).filter(|s| !s.is_empty());
                let lang = parts.next().unwrap_or("").to_string();
                let attrs = parts.map(str::to_string).collect();
                let block = Block {
                    page: page.clone(),
                    line: i + 1,
                    lang,
                    attrs,
                    body: Vec::new(),
                };
                open = Some((block, indent, ticks));
            }
            None => {}
            Some((block, _, fence)) if ticks >= fence && trimmed[ticks..].trim().is_empty() => {
                out.push(block)
            }
            Some((mut block, indent_open, fence)) => {
                let cut = raw.len() - raw.trim_start_matches(' ').len();
                block.body.push(raw[cut.min(indent_open)..].to_string());
                open = Some((block, indent_open, fence));
            }
        }
    }
    if let Some((block, _, _)) = open {
        panic!("{}: a fence that is never closed", block.at());
    }
    out
}

fn all_blocks() -> Vec<Block> {
    pages().iter().flat_map(|p| blocks(p)).collect()
}

#[test]
fn every_fence_names_its_language() {
    let mut problems = Vec::new();
    for b in all_blocks() {
        let readme = b.page == "README.md";
        // The README keeps its two set-up commands as plain `sh` blocks: the
        // first is the same command the book runs, the second is `scripts/test`.
        if readme && b.lang == "sh" && b.attrs.is_empty() {
            continue;
        }
        if b.lang.is_empty() {
            problems.push(format!(
                "{}: a fence without a language (rustdoc would compile it as Rust)",
                b.at()
            ));
        } else if ["sh", "bash", "shell", "shell-session"].contains(&b.lang.as_str()) {
            problems.push(format!(
                "{}: a `{}` block: write shell examples as ```console with `$ ` lines, so that tests/book.rs runs them",
                b.at(),
                b.lang
            ));
        } else if !LANGUAGES.contains(&b.lang.as_str()) {
            problems.push(format!(
                "{}: unknown fence language `{}` (one of {LANGUAGES:?})",
                b.at(),
                b.lang
            ));
        }
        for a in &b.attrs {
            if a != "no-run" || !["console", "python"].contains(&b.lang.as_str()) {
                problems.push(format!(
                    "{}: `{}` does not take `{a}` (only console and python take no-run)",
                    b.at(),
                    b.lang
                ));
            }
        }
        if b.no_run() {
            let why = b.body.first().map(|l| l.trim()).unwrap_or("");
            let reason = why.strip_prefix("# no-run:").map(str::trim).unwrap_or("");
            if reason.is_empty() {
                problems.push(format!(
                    "{}: a no-run block's first line says why: `# no-run: <reason>`",
                    b.at()
                ));
            }
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

#[test]
fn every_page_is_in_the_summary() {
    let summary = fs::read_to_string(Path::new(ROOT).join("docs/src/SUMMARY.md")).unwrap();
    let missing: Vec<String> = pages()
        .iter()
        .filter(|p| p.parent() == Some(&Path::new(ROOT).join("docs/src")))
        .filter_map(|p| p.file_name()?.to_str().map(str::to_string))
        .filter(|name| name != "SUMMARY.md" && !summary.contains(&format!("]({name})")))
        .collect();
    assert!(
        missing.is_empty(),
        "pages not listed in docs/src/SUMMARY.md (mdbook would skip them): {missing:?}"
    );
}

#[test]
fn every_page_with_rust_blocks_is_a_doctest() {
    let lib = fs::read_to_string(Path::new(ROOT).join("src/lib.rs")).unwrap();
    let mut missing = Vec::new();
    for b in all_blocks().iter().filter(|b| b.lang == "rust") {
        let name = b.page.trim_start_matches("docs/src/");
        let include = format!("include_str!(\"../docs/src/{name}\")");
        if !b.page.starts_with("docs/src/") || !lib.contains(&include) {
            missing.push(format!(
                "{}: a rust block, but src/lib.rs's `book` module has no {include}",
                b.at()
            ));
        }
    }
    missing.dedup();
    assert!(missing.is_empty(), "{}", missing.join("\n"));
}

/// One command of a console block and the output lines it shows.
struct Step {
    command: String,
    expected: Vec<String>,
}

fn steps(b: &Block) -> Vec<Step> {
    let mut steps: Vec<Step> = Vec::new();
    let mut continued = false;
    for line in &b.body {
        if continued {
            let s = steps.last_mut().unwrap();
            s.command.push('\n');
            s.command.push_str(line);
            continued = line.trim_end().ends_with('\\');
        } else if let Some(cmd) = line.strip_prefix("$ ") {
            steps.push(Step {
                command: cmd.to_string(),
                expected: Vec::new(),
            });
            continued = cmd.trim_end().ends_with('\\');
        } else if let Some(s) = steps.last_mut() {
            s.expected.push(line.clone());
        } else if !line.trim().is_empty() {
            panic!(
                "{}: a console block's first line must be a `$ ` command, got {line:?}",
                b.at()
            );
        }
    }
    steps
}

/// A fresh folder that links every top-level entry of the repository but
/// the build output and scratch folders.
fn scratch(n: usize) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("legible-book-{}-{n}", std::process::id()));
    let _ = fs::remove_dir_all(&dir);
    fs::create_dir_all(dir.join(".bin")).unwrap();
    for entry in fs::read_dir(ROOT).unwrap() {
        let entry = entry.unwrap();
        let name = entry.file_name();
        if [".git", "target", "runs"].iter().any(|skip| name == *skip) {
            continue;
        }
        std::os::unix::fs::symlink(entry.path(), dir.join(&name)).unwrap();
    }
    std::os::unix::fs::symlink(BIN, dir.join(".bin/legible")).unwrap();
    dir
}

/// Marks the start of command `i`'s output and the end with its status.
const MARK: char = '\u{1e}';

/// Runs one block; `Err` says what went wrong.
fn run_block(b: &Block, n: usize) -> Result<(), String> {
    let steps = steps(b);
    let dir = scratch(n);
    let mut script = String::from("exec 2>&1\n");
    for (i, s) in steps.iter().enumerate() {
        script.push_str(&format!(
            "printf '{MARK}cmd {i}\\n'\n{}\n__rc=$?\nprintf '{MARK}rc %d\\n' \"$__rc\"\n[ \"$__rc\" -eq 0 ] || exit \"$__rc\"\n",
            s.command
        ));
    }
    let path = format!(
        "{}:{}",
        dir.join(".bin").display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let mut child = Command::new("bash")
        .arg("-c")
        .arg(&script)
        .current_dir(&dir)
        .env("PATH", path)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .map_err(|e| format!("cannot start bash: {e}"))?;
    let mut stdout = child.stdout.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut out = Vec::new();
        let _ = stdout.read_to_end(&mut out);
        out
    });
    let start = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().map_err(|e| e.to_string())? {
            break status;
        }
        if start.elapsed() > BLOCK_TIMEOUT {
            let _ = child.kill();
            let _ = child.wait();
            return Err(format!(
                "still running after {} s: a long-running command goes in a ```console,no-run block",
                BLOCK_TIMEOUT.as_secs()
            ));
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let out = String::from_utf8_lossy(&reader.join().unwrap()).into_owned();

    // Each command's output and status, by the markers.
    let mut outputs: Vec<(Vec<String>, Option<i32>)> = Vec::new();
    for line in out.lines() {
        if let Some(mark) = line.strip_prefix(MARK) {
            if mark.starts_with("cmd ") {
                outputs.push((Vec::new(), None));
            } else if let Some(rc) = mark.strip_prefix("rc ") {
                if let Some(last) = outputs.last_mut() {
                    last.1 = rc.trim().parse().ok();
                }
            }
        } else if let Some(last) = outputs.last_mut() {
            last.0.push(line.to_string());
        }
    }
    for (i, s) in steps.iter().enumerate() {
        let Some((lines, rc)) = outputs.get(i) else {
            return Err(format!("`$ {}` never ran (bash exited with {status})", s.command));
        };
        let shown = || lines.join("\n");
        match rc {
            Some(0) => {}
            Some(rc) => {
                return Err(format!(
                    "`$ {}` exited with {rc}; its output:\n{}",
                    s.command,
                    shown()
                ))
            }
            None => {
                return Err(format!(
                    "`$ {}` did not finish ({status}); its output:\n{}",
                    s.command,
                    shown()
                ))
            }
        }
        let mut rest = lines.iter().map(|l| l.trim());
        for want in s
            .expected
            .iter()
            .map(|l| l.trim())
            .filter(|l| !l.is_empty() && *l != "...")
        {
            if !rest.any(|got| got == want) {
                return Err(format!(
                    "`$ {}`: the book shows the line\n    {want}\nwhich its output does not have (in this order); the output:\n{}",
                    s.command,
                    shown()
                ));
            }
        }
    }
    let _ = fs::remove_dir_all(&dir);
    Ok(())
}

#[test]
fn console_blocks_run() {
    let blocks: Vec<Block> = all_blocks().into_iter().filter(|b| b.lang == "console").collect();
    let (skipped, run): (Vec<&Block>, Vec<&Block>) = blocks.iter().partition(|b| b.no_run());
    assert!(
        run.len() >= 10,
        "only {} console blocks to run: is the parser right?",
        run.len()
    );
    let mut failures = Vec::new();
    for (n, b) in run.iter().enumerate() {
        if let Err(why) = run_block(b, n) {
            failures.push(format!("{}: {why}", b.at()));
        }
    }
    eprintln!(
        "book: ran {} console blocks, skipped {} no-run blocks",
        run.len(),
        skipped.len()
    );
    assert!(
        failures.is_empty(),
        "{} of {} console blocks failed:\n\n{}",
        failures.len(),
        run.len(),
        failures.join("\n\n")
    );
}
