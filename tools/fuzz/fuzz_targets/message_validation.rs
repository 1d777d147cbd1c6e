//! Arbitrary bytes as every message type (header forced valid when the first byte is odd) and
//! as a stream of sequence numbers through one tracker; the checks live in the schema's tests.
#![no_main]

#[path = "../../../shm-schema/tests/fuzz_body/mod.rs"]
mod fuzz_body;

libfuzzer_sys::fuzz_target!(|data: &[u8]| fuzz_body::check_bytes(data));
