//! Any bytes given to the DICOM CT series reader, as two slice files of one directory (the
//! input's first 4 bytes, little-endian, give the first file's length; the rest is the second),
//! must give a volume or an error, never a panic or an allocation the files do not back.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let dir = std::env::temp_dir().join(format!("rayemb-fuzz-series-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    if std::fs::create_dir_all(&dir).is_err() {
        return;
    }
    let Some((head, rest)) = data.split_first_chunk::<4>() else { return };
    let split = (u32::from_le_bytes(*head) as usize).min(rest.len());
    let (a, b) = rest.split_at(split);
    if std::fs::write(dir.join("a.dcm"), a).is_ok() && std::fs::write(dir.join("b.dcm"), b).is_ok() {
        let _ = rayemb_drr::Volume::from_dicom_series(&dir);
    }
    let _ = std::fs::remove_dir_all(&dir);
});
