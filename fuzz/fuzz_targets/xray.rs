//! Any bytes given to the X-ray readers (PNG, TIFF, npy, DICOM, recognised by content) must give
//! an image or an error, never a panic or an allocation the bytes do not back.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(file) = rayemb_image::XrayFile::from_bytes(data) {
        // What a caller does next with a decoded image.
        let _ = file.image.check_finite();
    }
});
