//! `torch.save` files (zip or legacy pickles) through the state-dict
//! reader `legible convert` uses.
#![no_main]

mod common;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    common::init();
    let p = common::file("fuzz.pt", data);
    let _ = legible_torch::read_state_dict(&p, None);
});
