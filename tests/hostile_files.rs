//! Hostile files (issue 21): external data that leads out of the model's
//! folder or never ends, FIFOs where files belong, array and safetensors
//! headers that lie about their sizes, and set files whose parts contradict
//! each other. Each is refused with an error naming what is wrong, never a
//! hang, a panic or an abort.

mod common;

use std::path::{Path, PathBuf};

use candle_core::Device;
use candle_onnx::onnx::ModelProto;
use legible::onnx::OnnxModel;
use legible::policy::PolicySet;
use prost::Message;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("legible-hostile-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn mkfifo(path: &Path) {
    let c = std::ffi::CString::new(path.to_str().unwrap()).unwrap();
    // SAFETY: mkfifo reads the NUL-terminated path `c` owns.
    let made = unsafe { libc::mkfifo(c.as_ptr(), 0o600) };
    assert_eq!(made, 0, "mkfifo {}", path.display());
}

/// The CartPole export whose weights live in `dynamo.onnx.data`, copied to
/// `dir` with every external location replaced by `location`.
fn with_location(dir: &Path, location: &str) -> PathBuf {
    let src = common::fixtures().join("onnx/cartpole_mlp");
    let mut m = ModelProto::decode(std::fs::read(src.join("dynamo.onnx")).unwrap().as_slice()).unwrap();
    let mut n = 0;
    for init in &mut m.graph.as_mut().unwrap().initializer {
        for e in &mut init.external_data {
            if e.key == "location" {
                e.value = location.to_string();
                n += 1;
            }
        }
    }
    assert!(n > 0, "the fixture keeps its weights outside");
    let p = dir.join("model.onnx");
    std::fs::write(&p, m.encode_to_vec()).unwrap();
    p
}

fn load_err(p: &Path) -> String {
    OnnxModel::load(p, &Device::Cpu).unwrap_err().to_string()
}

#[test]
fn external_data_must_stay_inside_the_models_folder() {
    let root = scratch("escape");
    let dir = root.join("model");
    let outside = root.join("outside");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::create_dir_all(&outside).unwrap();
    let data = common::fixtures().join("onnx/cartpole_mlp/dynamo.onnx.data");
    std::fs::copy(&data, outside.join("w.data")).unwrap();
    std::fs::copy(&data, dir.join("w.data")).unwrap();

    // A symlink inside the folder to a file inside it: fine.
    std::os::unix::fs::symlink(dir.join("w.data"), dir.join("inside.data")).unwrap();
    OnnxModel::load(&with_location(&dir, "inside.data"), &Device::Cpu).unwrap();

    std::os::unix::fs::symlink(outside.join("w.data"), dir.join("link.data")).unwrap();
    let e = load_err(&with_location(&dir, "link.data"));
    assert!(e.contains("outside the model's folder"), "{e}");

    std::os::unix::fs::symlink(&outside, dir.join("sub")).unwrap();
    let e = load_err(&with_location(&dir, "sub/w.data"));
    assert!(e.contains("outside the model's folder"), "{e}");

    std::os::unix::fs::symlink("/dev/zero", dir.join("zero.data")).unwrap();
    let e = load_err(&with_location(&dir, "zero.data"));
    assert!(e.contains("outside the model's folder"), "{e}");

    for bad in ["../outside/w.data", "/etc/passwd", ""] {
        let e = load_err(&with_location(&dir, bad));
        assert!(e.contains("inside the model's folder"), "{bad}: {e}");
    }
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn fifos_are_refused_not_read() {
    let dir = scratch("fifo");
    mkfifo(&dir.join("w.data"));
    let e = load_err(&with_location(&dir, "w.data"));
    assert!(e.contains("is a FIFO"), "{e}");
    mkfifo(&dir.join("m.onnx"));
    let e = load_err(&dir.join("m.onnx"));
    assert!(e.contains("is a FIFO"), "{e}");
    mkfifo(&dir.join("set.toml"));
    let e = PolicySet::load(&dir.join("set.toml"), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains("is a FIFO"), "{e}");
    mkfifo(&dir.join("t.npy"));
    let set = dir.join("tables.toml");
    std::fs::write(&set, "[[policy]]\nname = \"a\"\ntable = \"t.npy\"\n").unwrap();
    let e = PolicySet::load(&set, &Device::Cpu).unwrap_err().to_string();
    assert!(e.contains("is a FIFO"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn only_the_declared_range_of_external_data_is_read() {
    let dir = scratch("range");
    let p = with_location(&dir, "w.data");
    std::fs::copy(
        common::fixtures().join("onnx/cartpole_mlp/dynamo.onnx.data"),
        dir.join("w.data"),
    )
    .unwrap();
    OnnxModel::load(&p, &Device::Cpu).unwrap();
    // Cut the data file: the declared ranges now lie past its end.
    let f = std::fs::OpenOptions::new()
        .write(true)
        .open(dir.join("w.data"))
        .unwrap();
    f.set_len(16).unwrap();
    let e = load_err(&p);
    assert!(e.contains("lies outside") && e.contains("16 bytes"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A float32 `.npy` whose header declares `shape` over `data`.
fn npy(shape: &str, data: &[u8]) -> Vec<u8> {
    npy_typed("<f4", shape, data)
}

/// A `.npy` of dtype `descr` whose header declares `shape` over `data`.
fn npy_typed(descr: &str, shape: &str, data: &[u8]) -> Vec<u8> {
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

#[test]
fn array_headers_declaring_huge_shapes_are_refused() {
    let dir = scratch("npy");
    for (i, shape) in ["(1099511627776, 4)", "(2147483648,)", "(9223372036854775807, 2)"]
        .iter()
        .enumerate()
    {
        let p = dir.join(format!("big{i}.npy"));
        std::fs::write(&p, npy(shape, &[0; 64])).unwrap();
        let e = legible::arrays::read(&p).unwrap_err().to_string();
        assert!(e.contains(&format!("big{i}.npy")), "{e}");
        // The same file as a Q-table.
        let set = dir.join(format!("set{i}.toml"));
        std::fs::write(
            &set,
            format!("[[policy]]\nname = \"a\"\ntable = \"big{i}.npy\"\n"),
        )
        .unwrap();
        let e = PolicySet::load(&set, &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains(&format!("big{i}.npy")), "{e}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_safetensors_header_naming_a_tensor_twice_is_refused() {
    let dir = scratch("st");
    let header = br#"{"w":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"w":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#;
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend(header);
    bytes.extend([0u8; 8]);
    let p = dir.join("dup.safetensors");
    std::fs::write(&p, &bytes).unwrap();
    let spec: legible::models::ArchSpec =
        toml::from_str("kind = \"mlp\"\ninput = 2\nhidden = []\nactions = 2\n").unwrap();
    let e = legible::models::SafetensorsNetwork::load(&p, &spec, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains("'w' twice"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn contradictory_set_files_are_refused() {
    let sets = common::fixtures().join("sets");
    let dir = scratch("toml");
    for f in ["grid_left.npy", "grid_right.npy"] {
        std::fs::copy(sets.join(f), dir.join(f)).unwrap();
    }
    let tables = "[[policy]]\nname = \"l\"\ntable = \"grid_left.npy\"\n[[policy]]\nname = \"r\"\ntable = \"grid_right.npy\"\n";
    let cases = [
        (
            format!("{tables}[observer]\nkind = \"greedy\"\ntau = 0.5\n"),
            "remove `tau`",
        ),
        (
            format!("[state]\nshape = []\ndtype = \"f32\"\n{tables}"),
            "Q-tables take one integer",
        ),
        (
            format!("[state]\nshape = [3, 3]\ndtype = \"i64\"\n{tables}"),
            "Q-tables take one integer",
        ),
        (
            format!("[state]\nshape = [1099511627776]\n{tables}"),
            "memory limit",
        ),
    ];
    for (i, (text, want)) in cases.iter().enumerate() {
        let p = dir.join(format!("s{i}.toml"));
        std::fs::write(&p, text).unwrap();
        let e = PolicySet::load(&p, &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains(want), "{text}: {e}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `legible act` on the CartPole set with `states` (`[2, 4]`, as `.npy`
/// bytes) and `flags`: (exit code, stderr).
fn act(name: &str, states: &[u8], flags: &[&str]) -> (Option<i32>, String) {
    let dir = scratch(name);
    let p = dir.join("s.npy");
    std::fs::write(&p, states).unwrap();
    let set = common::fixtures().join("sets/cartpole.toml");
    let out = common::legible_command()
        .args([
            "act",
            "--policies",
            set.to_str().unwrap(),
            "--policy",
            "trained",
            "--input",
        ])
        .arg(&p)
        .args(flags)
        .output()
        .unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn npy_of(descr: &str, data: &[u8]) -> Vec<u8> {
    npy_typed(descr, "(2, 4)", data)
}

#[test]
fn act_refuses_non_finite_and_inexact_states_unless_allowed() {
    let mut x = [0f32; 8];
    x[6] = f32::NAN;
    let nan: Vec<u8> = x.iter().flat_map(|v| v.to_le_bytes()).collect();
    let (code, err) = act("nan", &npy_of("<f4", &nan), &[]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("element 6 is NaN") && err.contains("--allow-non-finite"),
        "{err}"
    );
    let (_, err) = act("nan-ok", &npy_of("<f4", &nan), &["--allow-non-finite"]);
    assert!(!err.contains("not a finite number"), "{err}");

    let mut big = [0i64; 8];
    big[1] = 1 << 40;
    let big: Vec<u8> = big.iter().flat_map(|v| v.to_le_bytes()).collect();
    let (code, err) = act("big", &npy_of("<i8", &big), &[]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("element 1 is 1099511627776") && err.contains("2^24"),
        "{err}"
    );
    let (code, err) = act("big-ok", &npy_of("<i8", &big), &["--allow-inexact"]);
    assert_eq!(code, Some(0), "{err}");
}

/// `legible qvalues MODEL --input s.npy --output q.npy` plus `flags`: the
/// exit code and stderr.
fn qvalues(name: &str, model: &Path, states: &[u8], flags: &[&str]) -> (Option<i32>, String) {
    let dir = scratch(name);
    let p = dir.join("s.npy");
    std::fs::write(&p, states).unwrap();
    let out = common::legible_command()
        .arg("qvalues")
        .arg(model)
        .arg("--input")
        .arg(&p)
        .arg("--output")
        .arg(dir.join("q.npy"))
        .args(flags)
        .output()
        .unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn qvalues_refuses_inexact_integer_states_unless_allowed() {
    // The rule `act` applies: an integer past 2^24 would be rounded by the
    // conversion to an f32 input, so it is refused unless asked for.
    let mut big = [0i64; 8];
    big[1] = (1 << 24) + 1;
    let big: Vec<u8> = big.iter().flat_map(|v| v.to_le_bytes()).collect();
    let small: Vec<u8> = [3i64; 8].iter().flat_map(|v| v.to_le_bytes()).collect();
    let f = common::fixtures();
    for model in [
        f.join("onnx/cartpole_mlp/dynamo.onnx"),
        f.join("onnx/cartpole_mlp/state_dict.safetensors"),
        f.join("sets/cartpole.toml"),
    ] {
        let m = model.display();
        let (code, err) = qvalues("qv-big", &model, &npy_of("<i8", &big), &[]);
        assert_eq!(code, Some(2), "{m}: {err}");
        assert!(
            err.contains("element 1 is 16777217") && err.contains("--allow-inexact"),
            "{m}: {err}"
        );
        let (code, err) = qvalues("qv-big-ok", &model, &npy_of("<i8", &big), &["--allow-inexact"]);
        assert_eq!(code, Some(0), "{m}: {err}");
        let (code, err) = qvalues("qv-small", &model, &npy_of("<i8", &small), &[]);
        assert_eq!(code, Some(0), "{m}: {err}");
    }
}

#[test]
fn a_file_over_the_limit_says_its_size_once() {
    let model = common::fixtures().join("onnx/cartpole_mlp/legacy.onnx");
    let size = std::fs::metadata(&model).unwrap().len().to_string();
    let out = common::legible_command()
        .args(["--max-memory", "1K", "inspect"])
        .arg(&model)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains(&format!("{size} bytes is over the memory limit of 1024 bytes")),
        "{err}"
    );
    assert_eq!(err.matches(&size).count(), 1, "{err}");
}
