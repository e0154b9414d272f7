//! Any bytes given to the NIfTI readers must give a volume or an error, never a panic.
//! The body is `rayemb_dev::fuzz::nifti`, which `tests/fuzz_smoke.rs` also runs on stable.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| rayemb_dev::fuzz::nifti(data));
