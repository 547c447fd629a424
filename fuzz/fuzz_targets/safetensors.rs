//! A safetensors file and its architecture spec: the input's first line
//! is the spec as a set file writes it (`arch = { kind = "mlp", ... }`),
//! the rest the file.
#![no_main]

mod common;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    common::init();
    let split = data.iter().position(|&b| b == b'\n').unwrap_or(data.len());
    let (spec, file) = (&data[..split], data.get(split + 1..).unwrap_or(&[]));
    let Ok(spec) = std::str::from_utf8(spec) else { return };
    let Ok(line) = toml::from_str::<toml::Table>(spec) else { return };
    let Some(Ok(spec)) = line.get("arch").cloned().map(|v| v.try_into::<legible_nets::models::ArchSpec>()) else {
        return;
    };
    let p = common::file("fuzz.safetensors", file);
    let _ = legible_nets::models::SafetensorsNetwork::load(&p, &spec, &candle_core::Device::Cpu);
});
