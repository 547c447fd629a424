//! `.npy` from bytes, and the same bytes as a `.npz` file.
#![no_main]

mod common;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    common::init();
    let _ = legible_core::arrays::parse_npy(data, "fuzz.npy");
    let p = common::file("fuzz.npz", data);
    let _ = legible_core::arrays::read(&p);
});
