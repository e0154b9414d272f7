//! Any bytes given as encoder weights must give weights or an error, never a panic or an
//! allocation the bytes do not back.
//! The body is `rayemb_dev::fuzz::weights`, which `tests/fuzz_smoke.rs` also runs on stable.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| rayemb_dev::fuzz::weights(data));
