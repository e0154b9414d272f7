//! Any bytes given as a `--config` file must give a checked config or an error, never a panic
//! or an allocation the config asks for beyond the limits.
//! The body is `rayemb_dev::fuzz::config`, which `tests/fuzz_smoke.rs` also runs on stable.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| rayemb_dev::fuzz::config(data));
