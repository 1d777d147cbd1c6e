//! Arbitrary bytes as a tensors file for a valid manifest: raw, a cut, byte edits or a new
//! header of a valid file, or a fuzzed manifest with its file (the first byte picks).
#![no_main]

#[path = "../../../weights/tests/fuzz_body/mod.rs"]
mod fuzz_body;

libfuzzer_sys::fuzz_target!(|data: &[u8]| fuzz_body::check_load_bytes(data));
