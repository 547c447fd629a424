//! Hostile files (issue 21): external data that leads out of the model's
//! folder or never ends, FIFOs where files belong, array and safetensors
//! headers that lie about their sizes, and set files whose parts contradict
//! each other. Each is refused with an error naming what is wrong, never a
//! hang, a panic or an abort. Through the CLI: tests/cli_hostile.rs.

use std::path::{Path, PathBuf};

use candle_core::Device;
use candle_onnx::onnx::ModelProto;
use legible_onnx::OnnxModel;
use legible_policy::PolicySet;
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
    let src = legible_testing::fixtures().join("onnx/cartpole_mlp");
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
    let data = legible_testing::fixtures().join("onnx/cartpole_mlp/dynamo.onnx.data");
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
        legible_testing::fixtures().join("onnx/cartpole_mlp/dynamo.onnx.data"),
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
    legible_testing::npy_bytes("<f4", shape, data)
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
        let e = legible_core::arrays::read(&p).unwrap_err().to_string();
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
    let spec: legible_nets::models::ArchSpec =
        toml::from_str("kind = \"mlp\"\ninput = 2\nhidden = []\nactions = 2\n").unwrap();
    let e = legible_nets::models::SafetensorsNetwork::load(&p, &spec, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains("'w' twice"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn contradictory_set_files_are_refused() {
    let sets = legible_testing::fixtures().join("sets");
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
