//! Any bytes given to the X-ray readers (PNG, TIFF, npy, DICOM, recognised by content) must give
//! an image or an error, never a panic or an allocation the bytes do not back.
//! The body is `rayemb_dev::fuzz::xray`, which `tests/fuzz_smoke.rs` also runs on stable.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| rayemb_dev::fuzz::xray(data));
