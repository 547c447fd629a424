//! Inputs the cargo-fuzz campaign (`fuzz/`, README "Fuzzing") found, kept
//! minimised under `tests/fixtures/fuzz/<target>/` and replayed through the
//! same calls the fuzz targets make, under the same 256 MiB memory limit, so
//! stable CI keeps them fixed without nightly or libFuzzer. A named test pins
//! what each crash was; `every_committed_fuzz_input_is_refused_or_loaded`
//! replays them all (and any added later) and only asks for no panic.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_onnx::onnx::ModelProto;
use legible_onnx::model::Graph;
use legible_onnx::plan::Plan;
use prost::Message;

/// The fuzz targets' memory limit (`fuzz/fuzz_targets/common.rs`).
const LIMIT: usize = 256 << 20;

fn dir(target: &str) -> PathBuf {
    legible_testing::fixtures().join("fuzz").join(target)
}

fn scratch(name: &str, bytes: &[u8]) -> PathBuf {
    let d = std::env::temp_dir().join(format!("legible-fuzzreg-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// What the `onnx` target does: decode, load, plan, then one run at batch
/// 2 of a single f32 input. `Err` with the first refusal, `Ok` when it ran
/// (or stopped where the target stops).
fn onnx(data: &[u8]) -> Result<(), String> {
    let model = ModelProto::decode(data).map_err(|e| e.to_string())?;
    let dir = std::env::temp_dir();
    let graph =
        Graph::from_proto(model, "fuzz.onnx".as_ref(), &dir, &Device::Cpu).map_err(|e| e.to_string())?;
    let plan = Plan::build(&graph, &Device::Cpu).map_err(|e| e.to_string())?;
    let [input] = plan.inputs.as_slice() else {
        return Ok(());
    };
    let dims: Option<Vec<usize>> = input
        .shape
        .iter()
        .map(|d| d.eval(2).and_then(|v| usize::try_from(v).ok()))
        .collect();
    let Some(dims) = dims else { return Ok(()) };
    let n = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    if n.is_none_or(|n| n > 1 << 16) || input.dtype != DType::F32 {
        return Ok(());
    }
    let x = Tensor::zeros(dims, input.dtype, &Device::Cpu).map_err(|e| e.to_string())?;
    plan.run(&[x]).map(|_| ()).map_err(|e| e.to_string())
}

/// What the `npy` target does: the bytes as `.npy`, then as a `.npz` file.
fn npy(data: &[u8]) -> Result<(), String> {
    let a = legible_core::arrays::parse_npy(data, "fuzz.npy").map(|_| ());
    let p = scratch("fuzz.npz", data);
    let b = legible_core::arrays::read(&p).map(|_| ());
    a.and(b).map_err(|e| e.to_string())
}

/// What the `safetensors` target does: a spec line, then the file.
fn safetensors(data: &[u8]) -> Result<(), String> {
    let split = data.iter().position(|&b| b == b'\n').unwrap_or(data.len());
    let (spec, file) = (&data[..split], data.get(split + 1..).unwrap_or(&[]));
    let spec = std::str::from_utf8(spec).map_err(|e| e.to_string())?;
    let line: toml::Table = toml::from_str(spec).map_err(|e| e.to_string())?;
    let spec: legible_nets::models::ArchSpec = line
        .get("arch")
        .cloned()
        .ok_or("no arch")?
        .try_into()
        .map_err(|e: toml::de::Error| e.to_string())?;
    let p = scratch("fuzz.safetensors", file);
    legible_nets::models::SafetensorsNetwork::load(&p, &spec, &Device::Cpu)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

/// What the `pickle` target does: a `torch.save` file through `convert`'s reader.
fn pickle(data: &[u8]) -> Result<(), String> {
    let p = scratch("fuzz.pt", data);
    legible_torch::read_state_dict(&p, None)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

/// What the `set_toml` target does: a set file beside the set fixtures.
fn set_toml(data: &[u8]) -> Result<(), String> {
    let text = std::str::from_utf8(data).map_err(|e| e.to_string())?;
    let path = legible_testing::fixtures().join("sets/fuzz.toml");
    let cfg = legible_policy::PolicySetConfig::parse(text, &path).map_err(|e| e.to_string())?;
    legible_policy::PolicySet::from_config(cfg, &path, &Device::Cpu)
        .map(|_| ())
        .map_err(|e| e.to_string())
}

fn replay(target: &str, path: &Path) -> Result<(), String> {
    legible_core::limits::set_max_memory(LIMIT);
    let data = std::fs::read(path).unwrap();
    match target {
        "onnx" => onnx(&data),
        "npy" => npy(&data),
        "safetensors" => safetensors(&data),
        "pickle" => pickle(&data),
        "set_toml" => set_toml(&data),
        t => panic!("unknown fuzz target folder {t}"),
    }
}

#[test]
fn every_committed_fuzz_input_is_refused_or_loaded() {
    let mut n = 0;
    for target in ["onnx", "npy", "safetensors", "pickle", "set_toml"] {
        let Ok(entries) = std::fs::read_dir(dir(target)) else {
            continue;
        };
        for e in entries {
            let p = e.unwrap().path();
            // Refused or loaded are both fine; a panic fails the test.
            let _ = replay(target, &p);
            n += 1;
        }
    }
    eprintln!("{n} fuzz inputs replayed");
}
