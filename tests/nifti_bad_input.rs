//! The NIfTI reader on good, truncated and corrupt files: volumes or typed errors, never panics.

use proptest::prelude::*;
use rayemb::drr::nalgebra::{Matrix4, Vector3};
use rayemb::drr::{DrrError, LabelMap, Volume, nifti_bytes};

fn fixture(name: &str) -> Vec<u8> {
    let p = rayemb_dev::repo_root().join("tests/fixtures/drr-small").join(name);
    std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn gunzip(bytes: &[u8]) -> Vec<u8> {
    use std::io::Read;
    let mut out = Vec::new();
    flate2::read::GzDecoder::new(bytes).read_to_end(&mut out).unwrap_or_else(|e| panic!("{e}"));
    out
}

fn small_volume() -> Volume<f32> {
    let mut affine = Matrix4::new_nonuniform_scaling(&Vector3::new(-1.5, 2.0, 3.0));
    affine[(0, 3)] = 10.0;
    let data = (0..4 * 3 * 2).map(|i| i as f32 - 7.5).collect();
    Volume::new([4, 3, 2], data, affine).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn reads_the_int16_ct_with_scaling_and_sform() {
    let ct = Volume::from_nifti_bytes(&fixture("ct_small.nii.gz")).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(ct.dims(), [128, 128, 66]);
    let sp = ct.spacing();
    assert!((sp[0] - 2.8125).abs() < 1e-6 && (sp[2] - 5.0).abs() < 1e-6, "{sp:?}");
    // LAS: the first axis runs towards the patient's left (world -x).
    assert!(ct.voxel_to_world()[(0, 0)] < 0.0);
    let (lo, hi) = ct.min_max();
    assert!(lo < -900.0 && hi > 1000.0, "HU range {lo}..{hi}");
    let labels = LabelMap::from_nifti_labels_bytes(&fixture("mask_small.nii.gz")).unwrap_or_else(|e| panic!("{e}"));
    ct.check_same_grid(&labels).unwrap_or_else(|e| panic!("{e}"));
    assert!(labels.data().contains(&44)); // vertebra C7
}

#[test]
fn float32_round_trip_keeps_data_and_affine() {
    let v = small_volume();
    let back = Volume::from_nifti_bytes(&nifti_bytes(&v)).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(back, v);
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let path = dir.path().join("v.nii");
    std::fs::write(&path, nifti_bytes(&v)).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(Volume::from_nifti(&path).unwrap_or_else(|e| panic!("{e}")), v);
}

#[test]
fn truncated_and_corrupt_files_are_errors() {
    let raw = gunzip(&fixture("ct_small.nii.gz"));
    // Truncated voxel data.
    let err = Volume::from_nifti_bytes(&raw[..raw.len() - 10]).unwrap_err();
    assert!(err.to_string().contains("truncated"), "{err}");
    // Truncated header.
    assert!(matches!(Volume::from_nifti_bytes(&raw[..200]), Err(DrrError::Nifti { .. })));
    // Truncated gzip stream.
    let gz = fixture("ct_small.nii.gz");
    let err = Volume::from_nifti_bytes(&gz[..gz.len() / 2]).unwrap_err();
    assert!(err.to_string().contains("gzip"), "{err}");
    // Bad magic.
    let mut bad = raw.clone();
    bad[344..348].copy_from_slice(b"xyz\0");
    assert!(matches!(Volume::from_nifti_bytes(&bad), Err(DrrError::Nifti { .. })));
    // Unsupported datatype (complex64 = 32).
    let mut bad = raw.clone();
    bad[70..72].copy_from_slice(&32i16.to_le_bytes());
    assert!(matches!(Volume::from_nifti_bytes(&bad), Err(DrrError::Nifti { .. })));
    // A 4D file with several volumes.
    let mut bad = raw.clone();
    bad[40..42].copy_from_slice(&4i16.to_le_bytes());
    bad[48..50].copy_from_slice(&3i16.to_le_bytes());
    assert!(Volume::from_nifti_bytes(&bad).unwrap_err().to_string().contains("3D"));
    // A missing file names the path.
    let err = Volume::from_nifti("no/such/file.nii.gz").unwrap_err();
    assert!(matches!(err, DrrError::Io { .. }) && err.to_string().contains("file.nii.gz"));
}

#[test]
fn bad_geometry_is_refused() {
    let good = nifti_bytes(&small_volume());
    // Zero spacing in the sform (a singular affine).
    let mut bad = good.clone();
    for off in [280usize, 284, 288] {
        bad[off..off + 4].copy_from_slice(&0f32.to_le_bytes());
    }
    assert!(matches!(Volume::from_nifti_bytes(&bad), Err(DrrError::BadSpacing { .. })));
    // Two equal sform columns: singular.
    let mut bad = good.clone();
    let col0: Vec<u8> = [280usize, 296, 312].iter().flat_map(|o| good[*o..o + 4].to_vec()).collect();
    for (r, o) in [284usize, 300, 316].iter().enumerate() {
        bad[*o..o + 4].copy_from_slice(&col0[4 * r..4 * r + 4]);
    }
    assert!(matches!(Volume::from_nifti_bytes(&bad), Err(DrrError::BadAffine { .. })));
    // Negative pixdim without an sform.
    let mut bad = good.clone();
    bad[254..256].copy_from_slice(&0i16.to_le_bytes()); // sform_code 0
    bad[80..84].copy_from_slice(&(-1f32).to_le_bytes());
    assert!(matches!(Volume::from_nifti_bytes(&bad), Err(DrrError::BadSpacing { .. })));
    // NaN voxel.
    let mut bad = good.clone();
    bad[352..356].copy_from_slice(&f32::NAN.to_le_bytes());
    assert!(matches!(Volume::from_nifti_bytes(&bad), Err(DrrError::NonFinite { .. })));
    // Zero dimension.
    let mut bad = good;
    bad[42..44].copy_from_slice(&0i16.to_le_bytes());
    assert!(Volume::from_nifti_bytes(&bad).is_err());
}

#[test]
fn label_maps_refuse_non_integer_labels() {
    let v = small_volume(); // holds -7.5 ..
    assert!(LabelMap::from_nifti_labels_bytes(&nifti_bytes(&v)).is_err());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]
    /// A cheap stand-in for the fuzz target that runs in CI: corrupt a valid file at random
    /// places and cut it at random lengths; the readers must return, never panic.
    #[test]
    fn corrupted_files_never_panic(edits in prop::collection::vec((0usize..400, any::<u8>()), 1..12), cut in 0usize..500) {
        let mut bytes = nifti_bytes(&small_volume());
        for (at, value) in edits {
            if at < bytes.len() { bytes[at] = value; }
        }
        bytes.truncate(bytes.len().saturating_sub(cut % 100 * (cut % 2)));
        let _ = Volume::from_nifti_bytes(&bytes);
        let _ = LabelMap::from_nifti_labels_bytes(&bytes);
    }
}

/// A NIfTI file whose header claims `dims` (f32) followed by `data` bytes.
fn claiming(dims: [i16; 3], data: usize) -> Vec<u8> {
    let mut bytes = nifti_bytes(&small_volume());
    bytes.truncate(352);
    for (a, d) in dims.iter().enumerate() {
        bytes[42 + 2 * a..44 + 2 * a].copy_from_slice(&d.to_le_bytes());
    }
    bytes.resize(352 + data, 0);
    bytes
}

#[test]
fn a_file_claiming_more_voxels_than_the_limit_is_refused_before_they_are_read() {
    // 2^45 voxels claimed by a 352-byte file; 2^30 by a gzip bomb of 1 GiB of zeros (1 MB packed).
    let err = Volume::from_nifti_bytes(&claiming([32767, 32767, 32767], 0)).unwrap_err();
    assert!(err.to_string().contains("more than the 536870912"), "{err}");
    let bomb = {
        use std::io::Write;
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        gz.write_all(&claiming([1024, 1024, 1024], 0)).unwrap_or_else(|e| panic!("{e}"));
        let zeros = vec![0u8; 1 << 24];
        for _ in 0..64 {
            gz.write_all(&zeros).unwrap_or_else(|e| panic!("{e}"));
        }
        gz.finish().unwrap_or_else(|e| panic!("{e}"))
    };
    assert!(bomb.len() < 8 << 20, "{} bytes packed", bomb.len());
    let before = rayemb_dev::resident_bytes();
    let err = Volume::from_nifti_bytes(&bomb).unwrap_err();
    assert!(err.to_string().contains("claims 1073741824 voxels"), "{err}");
    if let (Some(a), Some(b)) = (before, rayemb_dev::resident_bytes()) {
        assert!(b < a + (64 << 20), "reading the bomb took {} MiB", (b.saturating_sub(a)) >> 20);
    }
    // Just under the limit, a header with too few voxel bytes is the truncation error it was.
    let err = Volume::from_nifti_bytes(&claiming([1024, 1024, 512], 16)).unwrap_err();
    assert!(err.to_string().contains("truncated"), "{err}");
}

#[test]
fn a_file_larger_than_any_volume_is_refused_before_it_is_read() {
    // A sparse file of 4 GiB + 1 MiB + 1 byte: more than MAX_VOXELS f64 voxels and a header.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("huge.nii");
    let file = std::fs::File::create(&path).unwrap();
    file.set_len((rayemb::drr::MAX_VOXELS as u64) * 8 + (1 << 20) + 1).unwrap();
    // The message comes from the size alone: reading the zeros would give a header error.
    for err in [Volume::from_nifti(&path).unwrap_err(), LabelMap::from_nifti_labels(&path).unwrap_err()] {
        let msg = err.to_string();
        assert!(msg.contains("huge.nii") && msg.contains("MAX_VOXELS"), "{msg}");
    }
}
