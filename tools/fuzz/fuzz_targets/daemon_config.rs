//! Arbitrary bytes as config text (first byte even) or as a document of the real keys with
//! fuzzed values (odd); the checks live in the daemon's tests.
#![no_main]

#[path = "../../../daemon/tests/fuzz_body/mod.rs"]
mod fuzz_body;

libfuzzer_sys::fuzz_target!(|data: &[u8]| fuzz_body::check_config_bytes(data));
