//! Any bytes given as a training manifest must parse or give an error, never a panic.
//! The body is `rayemb_dev::fuzz::manifest`, which `tests/fuzz_smoke.rs` also runs on stable.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| rayemb_dev::fuzz::manifest(data));
