//! ONNX conformance: the onnx package's backend node test cases through the
//! engine, all in this one process, as `legible qvalues` runs a model
//! (load -> checked graph -> plan -> run).
//!
//! The cases are not committed: `scripts/onnx_node_cases.py DIR` writes them
//! (onnx from PyPI), and this test reads `DIR` from `LEGIBLE_ONNX_CASES`.
//! It is `#[ignore]`d so that a plain `cargo test` (no Python, no cases)
//! says "ignored" rather than passing on nothing; `scripts/test` runs it
//! with `--ignored`, and then a missing or empty folder fails loudly.
//!
//! Each case is classified pass / refused (an error: its reason is kept) /
//! wrong (the run succeeded and an output's dtype, shape or values differ
//! beyond the case's own rtol/atol; NaN equals NaN) / panicked. The test
//! fails on any wrong value and any panic, and on any case whose ops are
//! all in `legible ops` that does not pass and is not listed in
//! `tests/conformance/expected-refusals.toml` (each group of cases with its
//! reason, and a piece of the error it must show). A listed case that now
//! passes fails too, so the file only shrinks. The per-op table goes to
//! `LEGIBLE_ONNX_REPORT` (default `DIR/conformance.md`): what the book's
//! conformance page publishes, with onnxruntime's verdicts when the
//! script measured them (`--onnxruntime`).

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use legible_onnx::{OnnxModel, Registry};

#[derive(Debug, Clone, PartialEq)]
enum Verdict {
    Pass,
    /// Values within tolerance in a wider dtype than the case declares
    /// (f16/bf16 computed and returned in f32, narrow integers in i64).
    Widened(String),
    Refused(String),
    Wrong(String),
    Panicked(String),
}

impl Verdict {
    fn kind(&self) -> &'static str {
        match self {
            Verdict::Pass => "pass",
            Verdict::Widened(_) => "widened",
            Verdict::Refused(_) => "refused",
            Verdict::Wrong(_) => "wrong",
            Verdict::Panicked(_) => "panicked",
        }
    }
    fn reason(&self) -> &str {
        match self {
            Verdict::Pass => "",
            Verdict::Widened(r) | Verdict::Refused(r) | Verdict::Wrong(r) | Verdict::Panicked(r) => r,
        }
    }
}

struct Case {
    name: String,
    op: String,
    ops: Vec<String>,
    rtol: f64,
    atol: f64,
    inputs: Vec<String>,
    outputs: usize,
    data_sets: usize,
    skip: Option<String>,
    onnxruntime: Option<String>,
}

fn read_manifest(dir: &Path) -> (serde_json::Value, Vec<Case>) {
    let path = dir.join("manifest.json");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "cannot read {}: {e}; write the cases with scripts/onnx_node_cases.py {}",
            path.display(),
            dir.display()
        )
    });
    let meta: serde_json::Value = serde_json::from_str(&text).expect("manifest.json is JSON");
    let strs = |v: &serde_json::Value| -> Vec<String> {
        v.as_array()
            .expect("a list")
            .iter()
            .map(|s| s.as_str().expect("a string").to_string())
            .collect()
    };
    let cases = meta["cases"]
        .as_array()
        .expect("manifest.json has cases")
        .iter()
        .map(|c| Case {
            name: c["name"].as_str().unwrap().to_string(),
            op: c["op"].as_str().unwrap().to_string(),
            ops: strs(&c["ops"]),
            rtol: c["rtol"].as_f64().unwrap(),
            atol: c["atol"].as_f64().unwrap(),
            inputs: strs(&c["inputs"]),
            outputs: c["outputs"].as_array().expect("outputs").len(),
            data_sets: c["data_sets"].as_u64().unwrap() as usize,
            skip: c["skip"].as_str().map(str::to_string),
            onnxruntime: c.get("onnxruntime").and_then(|v| v.as_str()).map(str::to_string),
        })
        .collect();
    (meta, cases)
}

/// The error and its sources on one line, as the CLI prints it.
fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(next) = src {
        let t = next.to_string();
        if !s.contains(&t) {
            s.push_str(": ");
            s.push_str(&t);
        }
        src = next.source();
    }
    s.replace('\n', " ")
}

fn npy(path: &Path) -> Result<Tensor, String> {
    let mut arrays = legible_core::arrays::read(path).map_err(|e| chain(&e))?;
    Ok(arrays.remove(0).1)
}

fn f64s(t: &Tensor) -> Vec<f64> {
    t.flatten_all()
        .and_then(|t| t.to_dtype(DType::F64))
        .and_then(|t| t.to_vec1::<f64>())
        .expect("a tensor converts to f64")
}

/// Whether the engine computes `want` in `got`, a wider dtype that holds
/// every value of it (f16/bf16 files are computed in f32, `widen`).
fn widens(want: DType, got: DType) -> bool {
    matches!(
        (want, got),
        (DType::F16 | DType::BF16, DType::F32)
            | (DType::U8 | DType::I16 | DType::I32 | DType::U32, DType::I64)
    )
}

/// `None` when `got` matches `want` (numpy's `assert_allclose` rule, with
/// the dtype and shape checked first as onnx's backend runner does; a
/// wider dtype's values are compared, `widens`).
fn mismatch(got: &Tensor, want: &Tensor, rtol: f64, atol: f64) -> Option<String> {
    if got.dtype() != want.dtype() && !widens(want.dtype(), got.dtype()) {
        return Some(format!("dtype {:?}, expected {:?}", got.dtype(), want.dtype()));
    }
    // numpy's rule: a 0-d array against one element of any shape (onnx's
    // `Size` and 1-D `MatMul` cases expect `[1]` of a declared scalar).
    let scalar_vs_one =
        (got.rank() == 0 || want.rank() == 0) && got.elem_count() == 1 && want.elem_count() == 1;
    if got.dims() != want.dims() && !scalar_vs_one {
        return Some(format!("shape {:?}, expected {:?}", got.dims(), want.dims()));
    }
    // i64 values past 2^53 compare exactly through their bits.
    if want.dtype() == DType::I64 && got.dtype() == DType::I64 {
        let g = got.flatten_all().and_then(|t| t.to_vec1::<i64>()).unwrap();
        let w = want.flatten_all().and_then(|t| t.to_vec1::<i64>()).unwrap();
        return (g != w).then(|| "integer values differ".to_string());
    }
    // A half-precision output computed in f32 is what the caller gets
    // rounded to the declared type: compare that (the case's reference is
    // computed in f16, so the f32 value can sit one f16 step away).
    let got = &match (want.dtype(), got.dtype()) {
        (DType::F16 | DType::BF16, DType::F32) => got.to_dtype(want.dtype()).expect("f32 to f16"),
        _ => got.clone(),
    };
    let (g, w) = (f64s(got), f64s(want));
    let mut bad = 0;
    let mut worst = (0.0f64, 0.0, 0.0);
    for (&g, &w) in g.iter().zip(&w) {
        let ok = if w.is_nan() {
            g.is_nan()
        } else if w.is_infinite() {
            g == w
        } else {
            (g - w).abs() <= atol + rtol * w.abs()
        };
        if !ok {
            bad += 1;
            let d = if g.is_finite() {
                (g - w).abs()
            } else {
                f64::INFINITY
            };
            if d >= worst.0 {
                worst = (d, g, w);
            }
        }
    }
    (bad > 0).then(|| {
        format!(
            "{bad} of {} values outside rtol {rtol} atol {atol} (e.g. {} for {})",
            w.len(),
            worst.1,
            worst.2
        )
    })
}

fn run_case(dir: &Path, case: &Case) -> Verdict {
    if let Some(skip) = &case.skip {
        return Verdict::Refused(format!("not given as .npy arrays: {skip}"));
    }
    let folder = dir.join(&case.name);
    let model = match OnnxModel::load(&folder.join("model.onnx"), &Device::Cpu) {
        Ok(m) => m,
        Err(e) => return Verdict::Refused(chain(&e)),
    };
    let mut widened = None;
    for k in 0..case.data_sets {
        let set = folder.join(k.to_string());
        let mut given = Vec::new();
        for (i, name) in case.inputs.iter().enumerate() {
            match npy(&set.join(format!("input_{i}.npy"))) {
                Ok(t) => given.push((name.clone(), t)),
                Err(e) => return Verdict::Refused(format!("input {name}: {e}")),
            }
        }
        // As `legible qvalues` pairs an .npz's arrays with the plan's inputs.
        let mut inputs = Vec::new();
        for spec in &model.plan.inputs {
            let Some(pos) = given.iter().position(|(n, _)| n == &spec.name) else {
                return Verdict::Refused(format!(
                    "the plan takes an input {} the case does not give",
                    spec.name
                ));
            };
            let (_, t) = given.remove(pos);
            match legible_core::arrays::coerce(&spec.name, t, spec.dtype) {
                Ok(t) => inputs.push(t),
                Err(e) => return Verdict::Refused(chain(&e)),
            }
        }
        let got = match model.run_batched(&inputs) {
            Ok(g) => g,
            Err(e) => return Verdict::Refused(chain(&e)),
        };
        let expected: Vec<Tensor> = (0..case.outputs)
            .map(|i| {
                let path = set.join(format!("output_{i}.npy"));
                npy(&path).unwrap_or_else(|e| panic!("the case's own {}: {e}", path.display()))
            })
            .collect();
        if got.len() != expected.len() {
            return Verdict::Wrong(format!("{} outputs, expected {}", got.len(), expected.len()));
        }
        for (i, (g, w)) in got.iter().zip(&expected).enumerate() {
            if let Some(why) = mismatch(g, w, case.rtol, case.atol) {
                return Verdict::Wrong(format!("data set {k}, output {i}: {why}"));
            }
            if g.dtype() != w.dtype() && widened.is_none() {
                widened = Some(format!(
                    "output {i} computed in {:?}, declared {:?}",
                    g.dtype(),
                    w.dtype()
                ));
            }
        }
    }
    match widened {
        Some(w) => Verdict::Widened(w),
        None => Verdict::Pass,
    }
}

/// The reviewed refusals: groups of case names, each with its reason and
/// a piece of the error every case of the group must show.
struct Expected {
    groups: Vec<(String, String, BTreeSet<String>)>,
}

impl Expected {
    fn read(path: &Path) -> Expected {
        let text =
            std::fs::read_to_string(path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
        let doc: toml::Value = text
            .parse()
            .unwrap_or_else(|e| panic!("{} is not TOML: {e}", path.display()));
        let groups = doc
            .get("refusal")
            .and_then(|v| v.as_array())
            .map(|a| a.as_slice())
            .unwrap_or_default()
            .iter()
            .map(|g| {
                let s = |k: &str| {
                    g.get(k)
                        .and_then(|v| v.as_str())
                        .unwrap_or_else(|| panic!("{}: every [[refusal]] needs a `{k}`", path.display()))
                        .to_string()
                };
                let cases = g
                    .get("cases")
                    .and_then(|v| v.as_array())
                    .unwrap_or_else(|| panic!("{}: every [[refusal]] needs `cases`", path.display()))
                    .iter()
                    .map(|c| c.as_str().expect("case names are strings").to_string())
                    .collect();
                (s("reason"), s("error"), cases)
            })
            .collect();
        Expected { groups }
    }

    fn group_of(&self, case: &str) -> Option<&(String, String, BTreeSet<String>)> {
        self.groups.iter().find(|g| g.2.contains(case))
    }
}

fn cases_dir() -> PathBuf {
    let dir = std::env::var_os("LEGIBLE_ONNX_CASES").unwrap_or_else(|| {
        panic!(
            "LEGIBLE_ONNX_CASES is not set: write the onnx node test cases with \
             `python scripts/onnx_node_cases.py target/onnx-node-cases` and run \
             `LEGIBLE_ONNX_CASES=target/onnx-node-cases cargo test --release -p legible-onnx \
             --test conformance -- --ignored` (scripts/test does both)"
        )
    });
    // cargo runs tests in the crate's folder: a relative path is read from
    // the workspace root, where scripts/test writes the cases.
    let dir = PathBuf::from(dir);
    let dir = match dir.is_relative() {
        true => Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(dir),
        false => dir,
    };
    assert!(
        dir.is_dir(),
        "LEGIBLE_ONNX_CASES={} is not a folder",
        dir.display()
    );
    dir
}

#[test]
#[ignore = "needs the onnx node test cases: scripts/test writes them and runs this with --ignored"]
fn onnx_backend_node_cases() {
    let dir = cases_dir();
    let (meta, cases) = read_manifest(&dir);
    assert!(
        cases.len() >= 1000,
        "{} holds only {} cases: the collection went wrong",
        dir.display(),
        cases.len()
    );
    let registry = Registry::standard();
    let listed: BTreeSet<String> = registry.op_types().into_iter().map(str::to_string).collect();
    let expected = Expected::read(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/conformance/expected-refusals.toml"),
    );

    // Kernels may panic on hostile shapes; the panic is caught per case, and
    // counted, so that one does not hide the rest of the table.
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let verdicts: Vec<Verdict> = cases
        .iter()
        .map(|c| {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run_case(&dir, c))).unwrap_or_else(|p| {
                let msg = p
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                Verdict::Panicked(msg)
            })
        })
        .collect();
    std::panic::set_hook(hook);

    let is_listed = |c: &Case| c.ops.iter().all(|o| listed.contains(o));
    let mut failures = Vec::new();
    for (c, v) in cases.iter().zip(&verdicts) {
        match v {
            Verdict::Pass => {
                if expected.group_of(&c.name).is_some() {
                    failures.push(format!(
                        "{}: passes now; remove it from expected-refusals.toml",
                        c.name
                    ));
                }
            }
            Verdict::Wrong(r) => failures.push(format!("{}: WRONG VALUES: {r}", c.name)),
            Verdict::Panicked(r) => failures.push(format!("{}: panicked: {r}", c.name)),
            Verdict::Refused(r) | Verdict::Widened(r) if is_listed(c) => match expected.group_of(&c.name) {
                None => failures.push(format!(
                    "{}: refused, and not in expected-refusals.toml: {r}",
                    c.name
                )),
                Some((_, needle, _)) if !r.contains(needle.as_str()) => failures.push(format!(
                    "{}: refused for another reason than expected-refusals.toml gives (`{needle}`): {r}",
                    c.name
                )),
                Some(_) => {}
            },
            Verdict::Refused(_) | Verdict::Widened(_) => {}
        }
    }

    let suggested = dir.join("expected-refusals.suggested.toml");
    std::fs::write(&suggested, suggest(&cases, &verdicts, &is_listed))
        .unwrap_or_else(|e| panic!("cannot write {}: {e}", suggested.display()));
    if !failures.is_empty() {
        failures.push(format!(
            "(every listed op's case that does not pass, grouped by reason: {}; review it before \
             it replaces tests/conformance/expected-refusals.toml)",
            suggested.display()
        ));
    }

    let report = report(&dir.to_string_lossy(), &meta, &cases, &verdicts, &listed);
    let out = std::env::var_os("LEGIBLE_ONNX_REPORT")
        .map(PathBuf::from)
        .unwrap_or_else(|| dir.join("conformance.md"));
    std::fs::write(&out, &report).unwrap_or_else(|e| panic!("cannot write {}: {e}", out.display()));
    let summary: String = report
        .lines()
        .take_while(|l| !l.starts_with("## Per op"))
        .collect::<Vec<_>>()
        .join("\n");
    eprintln!("{summary}\nthe per-op table: {}", out.display());
    assert!(
        failures.is_empty(),
        "{} conformance failures:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

/// A reason with what varies per case (quoted names, shapes, numbers,
/// paths) replaced by `_`, so that one reason is one group.
fn reason_class(reason: &str) -> String {
    let mut out = String::new();
    let mut chars = reason.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '\'' | '[' => {
                let close = if c == '[' { ']' } else { '\'' };
                for d in chars.by_ref() {
                    if d == close {
                        break;
                    }
                }
                out.push('_');
            }
            '0'..='9' => {
                while chars.peek().is_some_and(|d| d.is_ascii_digit()) {
                    chars.next();
                }
                out.push('_');
            }
            '/' => {
                while chars.peek().is_some_and(|d| !d.is_whitespace() && *d != ':') {
                    chars.next();
                }
                out.push('_');
            }
            _ => out.push(c),
        }
    }
    out
}

/// The longest run of a class without a `_`: the piece of the error that
/// every case of the group shows.
fn needle(class: &str) -> String {
    class
        .split('_')
        .map(str::trim)
        .max_by_key(|s| s.len())
        .unwrap_or_default()
        .to_string()
}

/// The expected-refusals file this run would need: every listed op's case
/// that does not pass, grouped by its reason's class.
fn suggest(cases: &[Case], verdicts: &[Verdict], is_listed: &dyn Fn(&Case) -> bool) -> String {
    // Grouped by needle: one group per piece of error text, its reason the
    // first class seen (a maintainer rewrites it for people).
    let mut groups: BTreeMap<String, (String, Vec<&str>)> = BTreeMap::new();
    for (c, v) in cases.iter().zip(verdicts) {
        if let (true, Verdict::Refused(r) | Verdict::Widened(r)) = (is_listed(c), v) {
            let class = reason_class(r);
            let g = groups
                .entry(needle(&class))
                .or_insert_with(|| (format!("{}: {class}", v.kind()), Vec::new()));
            g.1.push(&c.name);
        }
    }
    let mut groups: Vec<_> = groups.into_iter().collect();
    groups.sort_by_key(|(_, (_, names))| std::cmp::Reverse(names.len()));
    let mut s = String::new();
    for (needle, (reason, names)) in groups {
        let _ = writeln!(s, "[[refusal]]");
        let _ = writeln!(s, "reason = {}", toml::Value::String(reason));
        let _ = writeln!(s, "error = {}", toml::Value::String(needle));
        let _ = writeln!(s, "cases = [");
        for n in names {
            let _ = writeln!(s, "    {},", toml::Value::String(n.to_string()));
        }
        let _ = writeln!(s, "]\n");
    }
    s
}

#[derive(Default, Clone, Copy)]
struct Counts {
    cases: usize,
    pass: usize,
    widened: usize,
    refused: usize,
    wrong: usize,
    ort_pass: usize,
    ort_refused: usize,
    ort_wrong: usize,
}

impl Counts {
    fn add(&mut self, v: &Verdict, ort: Option<&str>) {
        self.cases += 1;
        match v {
            Verdict::Pass => self.pass += 1,
            Verdict::Widened(_) => self.widened += 1,
            Verdict::Refused(_) => self.refused += 1,
            Verdict::Wrong(_) | Verdict::Panicked(_) => self.wrong += 1,
        }
        match ort {
            Some("pass") => self.ort_pass += 1,
            Some(r) if r.starts_with("wrong") => self.ort_wrong += 1,
            Some(_) => self.ort_refused += 1,
            None => {}
        }
    }
}

fn report(
    dir: &str,
    meta: &serde_json::Value,
    cases: &[Case],
    verdicts: &[Verdict],
    listed: &BTreeSet<String>,
) -> String {
    let ort = meta["onnxruntime"].as_str();
    let mut all = Counts::default();
    let mut sub = Counts::default();
    let mut per_op: BTreeMap<&str, (Counts, bool, BTreeMap<String, usize>)> = BTreeMap::new();
    for (c, v) in cases.iter().zip(verdicts) {
        let o = c.onnxruntime.as_deref();
        all.add(v, o);
        let in_ops = c.ops.iter().all(|o| listed.contains(o));
        if in_ops {
            sub.add(v, o);
        }
        let e = per_op.entry(c.op.as_str()).or_default();
        e.0.add(v, o);
        e.1 = listed.contains(&c.op);
        if !matches!(v, Verdict::Pass) {
            // The reason without the case's own names and shapes, so that
            // one reason counts once.
            let r: String = v.reason().replace(dir, "$CASES").chars().take(140).collect();
            *e.2.entry(format!("{}: {r}", v.kind())).or_default() += 1;
        }
    }
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# ONNX backend node tests\n\nonnx {}, {} cases; onnxruntime {}.\n",
        meta["onnx"].as_str().unwrap_or("?"),
        cases.len(),
        ort.unwrap_or("not measured")
    );
    let _ = writeln!(
        s,
        "| cases | count | legible pass | widened | refused | wrong | onnxruntime pass | refused | wrong |"
    );
    let _ = writeln!(s, "|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    for (what, c) in [("all", all), ("ops all in `legible ops`", sub)] {
        let ort_counts = match ort {
            Some(_) => format!("{} | {} | {}", c.ort_pass, c.ort_refused, c.ort_wrong),
            None => "- | - | -".to_string(),
        };
        let _ = writeln!(
            s,
            "| {what} | {} | {} | {} | {} | {} | {ort_counts} |",
            c.cases, c.pass, c.widened, c.refused, c.wrong
        );
    }
    let _ = writeln!(
        s,
        "\n## Per op\n\n`listed`: in `legible ops`. A function expansion counts under the op it expands.\n"
    );
    let _ = writeln!(
        s,
        "| op | listed | cases | pass | widened | refused | wrong | onnxruntime pass | most common reason |"
    );
    let _ = writeln!(s, "|---|---|---:|---:|---:|---:|---:|---:|---|");
    for (op, (c, l, reasons)) in &per_op {
        let first = reasons
            .iter()
            .max_by_key(|(_, n)| **n)
            .map(|(r, _)| r.replace('|', "\\|"))
            .unwrap_or_default();
        let _ = writeln!(
            s,
            "| {op} | {} | {} | {} | {} | {} | {} | {} | {first} |",
            if *l { "yes" } else { "" },
            c.cases,
            c.pass,
            c.widened,
            c.refused,
            c.wrong,
            if ort.is_some() {
                c.ort_pass.to_string()
            } else {
                "-".into()
            },
        );
    }
    let _ = writeln!(s, "\n## Every case that does not pass\n");
    for (c, v) in cases.iter().zip(verdicts) {
        if !matches!(v, Verdict::Pass) {
            let r = v.reason().replace(dir, "$CASES");
            let _ = writeln!(s, "- `{}` ({}): {}: {r}", c.name, c.op, v.kind());
        }
    }
    s
}
