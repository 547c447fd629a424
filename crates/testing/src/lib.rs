//! **legible-testing**: what the workspace's tests share (a dev-dependency
//! only, never published). May use: candle-core, serde_json, and with its
//! features candle-onnx (`onnx`) and ureq (`http`); none of legible's own
//! crates, so a crate's tests never meet two copies of one of its types.
//!
//! - paths: [`workspace_root`], [`fixtures`] (`tests/fixtures`, shared by
//!   every crate), [`fixture_set`], [`models`] (the shipped `models/`);
//! - arrays: [`npy`], [`manifest`] (the ONNX fixtures' index), [`values`];
//! - comparisons: [`max_abs_diff`], [`close`], [`assert_close`],
//!   [`assert_close_slice`];
//! - the CLI: [`legible_command!`] (the root package's `legible` binary,
//!   through `LEGIBLE_TEST_RUNNER` when set), [`command`];
//! - `onnx` feature: `value_info`, `node`, `opset17` for hand-built graphs;
//! - `http` feature: `http`, the server tests' blocking client (`get`,
//!   `post`, `post_binary`, `Reply`).

use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{DType, Tensor};

#[cfg(feature = "http")]
pub mod http;
#[cfg(feature = "onnx")]
mod onnx;
#[cfg(feature = "onnx")]
pub use onnx::{node, opset17, value_info};

// ------------------------------------------------------------------ paths

/// The workspace's root folder (where `tests/fixtures` and `models/` are),
/// whichever crate's tests ask.
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .nth(2)
        .expect("crates/testing lies two folders below the workspace root")
        .to_path_buf()
}

/// `tests/fixtures` at the workspace root: the committed fixtures every
/// crate's tests read (made by `scripts/make_*fixtures.py`).
pub fn fixtures() -> PathBuf {
    workspace_root().join("tests/fixtures")
}

/// The fixture set file `tests/fixtures/sets/NAME.toml`.
pub fn fixture_set(name: &str) -> PathBuf {
    fixtures().join("sets").join(format!("{name}.toml"))
}

/// `models/` at the workspace root: the shipped models and policy sets.
pub fn models() -> PathBuf {
    workspace_root().join("models")
}

// ----------------------------------------------------------------- arrays

/// A `.npy` file read by candle (not by legible's reader), as a tensor.
pub fn npy(path: &Path) -> Tensor {
    Tensor::read_npy(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
}

/// `tests/fixtures/onnx/manifest.json`: one entry per fixture network.
pub fn manifest() -> Vec<serde_json::Value> {
    let p = fixtures().join("onnx/manifest.json");
    serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap()
}

/// The trained checkpoints under `tests/fixtures/checkpoints`, each with
/// its `<stem>.states.npy` and the Q-values its own library computed.
pub const CHECKPOINTS: &[&str] = &[
    "sb3_dqn_cartpole.zip",
    "sb3_dqn_deep_tanh.zip",
    "sb3_qrdqn_acrobot.zip",
    "sb3_dqn_cnn.zip",
    "sb3_qrdqn_cnn.zip",
    "cleanrl_dqn_cartpole.cleanrl_model",
    "cleanrl_dqn_atari.cleanrl_model",
];

/// `tests/fixtures/checkpoints`.
pub fn checkpoints() -> PathBuf {
    fixtures().join("checkpoints")
}

/// A checkpoint file's stem (`sb3_dqn_cartpole` of `sb3_dqn_cartpole.zip`).
pub fn checkpoint_stem(file: &str) -> &str {
    file.split('.').next().unwrap()
}

/// A checkpoint fixture's states (`<stem>.states.npy`), as stored.
pub fn checkpoint_states(file: &str) -> Tensor {
    npy(&checkpoints().join(format!("{}.states.npy", checkpoint_stem(file))))
}

/// The bytes of a `.npy` file of dtype `descr` (`<f4`, `<i8`) whose header
/// declares `shape` (a Python tuple, `(2, 4)`) over `data`, which need not
/// match it: hostile-file tests write headers that lie.
pub fn npy_bytes(descr: &str, shape: &str, data: &[u8]) -> Vec<u8> {
    let mut h = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
    while !(10 + h.len() + 1).is_multiple_of(64) {
        h.push(' ');
    }
    h.push('\n');
    let mut v = b"\x93NUMPY\x01\x00".to_vec();
    v.extend((h.len() as u16).to_le_bytes());
    v.extend(h.as_bytes());
    v.extend(data);
    v
}

/// Two safetensors files hold the same names, and per tensor the same
/// dtype, shape and bytes.
pub fn assert_same_safetensors(out: &Path, reference: &Path) {
    use safetensors::SafeTensors;
    let (a, b) = (std::fs::read(out).unwrap(), std::fs::read(reference).unwrap());
    let (a, b) = (
        SafeTensors::deserialize(&a).unwrap(),
        SafeTensors::deserialize(&b).unwrap(),
    );
    let (mut na, mut nb) = (a.names(), b.names());
    na.sort();
    nb.sort();
    assert_eq!(na, nb, "{} against {}", out.display(), reference.display());
    for n in nb {
        let (x, y) = (a.tensor(n).unwrap(), b.tensor(n).unwrap());
        assert_eq!(x.dtype(), y.dtype(), "{n}");
        assert_eq!(x.shape(), y.shape(), "{n}");
        assert_eq!(x.data(), y.data(), "{n}: data differs");
    }
}

/// Every element of `t`, in row-major order, as f64.
pub fn values(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()
}

// ------------------------------------------------------------ comparisons

/// Largest |a - b| over all elements (in f64), after checking shapes agree.
/// Equal values (infinities included) differ by 0; a NaN on either side
/// adds nothing (`f64::max` skips it).
#[track_caller]
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    values(a)
        .iter()
        .zip(&values(b))
        .map(|(x, y)| if x == y { 0.0 } else { (x - y).abs() })
        .fold(0.0, f64::max)
}

/// The workspace's closeness rule: `|got - want| <= tol * (1 + |want|)`,
/// equal values (infinities) and two NaNs count as close.
pub fn close(got: f64, want: f64, tol: f64) -> bool {
    got == want || (got.is_nan() && want.is_nan()) || (got - want).abs() <= tol * (1.0 + want.abs())
}

/// Asserts `got` and `want` have one shape and every element is [`close`];
/// the message names `what` and the first element that is not.
#[track_caller]
pub fn assert_close(got: &Tensor, want: &Tensor, tol: f64, what: &str) {
    assert_eq!(got.dims(), want.dims(), "{what}: shapes differ");
    for (i, (a, b)) in values(got).iter().zip(&values(want)).enumerate() {
        assert!(close(*a, *b, tol), "{what}: element {i}: got {a}, want {b}");
    }
}

/// [`assert_close`] on plain f32 slices (one length, every element close).
#[track_caller]
pub fn assert_close_slice(got: &[f32], want: &[f32], tol: f64) {
    assert_eq!(got.len(), want.len(), "got {got:?}, want {want:?}");
    for (g, w) in got.iter().zip(want) {
        assert!(close(*g as f64, *w as f64, tol), "got {got:?}, want {want:?}");
    }
}

// -------------------------------------------------------------------- CLI

/// `bin` as a [`Command`]. Under `LEGIBLE_TEST_RUNNER` (words split on
/// white space: an emulator such as `qemu-aarch64-static`, which
/// `scripts/test-aarch64` sets, since a cross-built binary cannot be
/// started directly) it runs through that.
pub fn command(bin: impl AsRef<std::ffi::OsStr>) -> Command {
    let runner = std::env::var("LEGIBLE_TEST_RUNNER").unwrap_or_default();
    let mut words = runner.split_whitespace();
    match words.next() {
        Some(first) => {
            let mut c = Command::new(first);
            c.args(words).arg(bin);
            c
        }
        None => Command::new(bin),
    }
}

/// The `legible` binary this test build made, as a [`Command`] (through
/// `LEGIBLE_TEST_RUNNER` when set: [`command`]). A macro because cargo tells
/// only the root package's own integration tests where the binary is
/// (`CARGO_BIN_EXE_legible`, at their compile time).
#[macro_export]
macro_rules! legible_command {
    () => {
        $crate::command(env!("CARGO_BIN_EXE_legible"))
    };
}
