//! Any bytes given to the NIfTI readers must give a volume or an error, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = rayemb_drr::Volume::from_nifti_bytes(data);
    let _ = rayemb_drr::LabelMap::from_nifti_labels_bytes(data);
});
