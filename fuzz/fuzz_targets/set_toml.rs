//! Policy set files, parsed and loaded as if they sat beside the committed
//! set fixtures (so their relative model and table paths resolve).
#![no_main]

mod common;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    common::init();
    let Ok(text) = std::str::from_utf8(data) else { return };
    let path = common::fixtures().join("sets/fuzz.toml");
    let Ok(cfg) = legible_policy::PolicySetConfig::parse(text, &path) else {
        return;
    };
    let _ = legible_policy::PolicySet::from_config(cfg, &path, &candle_core::Device::Cpu);
});
