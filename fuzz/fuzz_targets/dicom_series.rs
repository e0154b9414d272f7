//! Any bytes given to the DICOM CT series reader, as two slice files of one directory (the
//! input's first 4 bytes, little-endian, give the first file's length; the rest is the second),
//! must give a volume or an error, never a panic or an allocation the files do not back.
//! The body is `rayemb_dev::fuzz::dicom_series`, which `tests/fuzz_smoke.rs` also runs on stable.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| rayemb_dev::fuzz::dicom_series(data));
