//! Arbitrary bytes as manifest text (first byte even) or as edits of a valid manifest (odd);
//! the checks live in the weights crate's tests.
#![no_main]

#[path = "../../../weights/tests/fuzz_body/mod.rs"]
mod fuzz_body;

libfuzzer_sys::fuzz_target!(|data: &[u8]| fuzz_body::check_manifest_bytes(data));
