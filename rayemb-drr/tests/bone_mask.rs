//! Every form of a bone mask (a binary file, a TotalSegmentator label map, an HU threshold) gives
//! the same bone and the same points for the same bone; a mask on another grid and an empty one are
//! clear errors.

use rayemb_drr::{BoneSource, DrrError, LabelMap, Mask, Phantom, Volume, nifti_bytes};

fn write(dir: &std::path::Path, name: &str, labels: &LabelMap) -> std::path::PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, nifti_bytes(&labels.map(f32::from))).unwrap_or_else(|e| panic!("{e}"));
    path
}

#[test]
fn every_mask_form_gives_the_same_bone_and_points() {
    let p = Phantom::builder().seed(3).dims([40, 36, 32]).build().unwrap_or_else(|e| panic!("{e}"));
    let ct = p.hu();
    let threshold = 250.0;
    let bone = ct.map(|v| v >= threshold);
    assert!(bone.count() > 100, "the phantom has bone above {threshold} HU");
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let binary = write(dir.path(), "binary.nii", &bone.map(u16::from));
    // TotalSegmentator classes: vertebra C7 (44) and a rib (92) on the bone, liver (5) elsewhere.
    let classes = ct.map(|v| {
        if v >= threshold {
            if v > 700.0 { 44 } else { 92 }
        } else if v > -200.0 {
            5
        } else {
            0
        }
    });
    let classes = write(dir.path(), "classes.nii", &classes);
    let forms = [BoneSource::File(binary), BoneSource::File(classes), BoneSource::HuThreshold(threshold)];
    let masks: Vec<Mask> = forms.iter().map(|f| f.mask_for(ct).unwrap_or_else(|e| panic!("{f:?}: {e}"))).collect();
    for (form, mask) in forms.iter().zip(&masks) {
        assert_eq!(mask.data(), bone.data(), "{form:?}");
        assert_eq!(
            mask.sample_points(500, 9).unwrap_or_else(|e| panic!("{e}")),
            bone.sample_points(500, 9).unwrap_or_else(|e| panic!("{e}"))
        );
    }
    // "hu:T" on a command line is the threshold form.
    assert_eq!("hu:250".parse::<BoneSource>().unwrap_or_else(|e| panic!("{e}")), forms[2]);
}

#[test]
fn a_mask_on_another_grid_or_without_bone_is_refused() {
    let p = Phantom::builder().seed(1).dims([24, 24, 24]).build().unwrap_or_else(|e| panic!("{e}"));
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let other = Phantom::builder().seed(1).dims([24, 24, 20]).build().unwrap_or_else(|e| panic!("{e}"));
    let wrong = write(dir.path(), "wrong.nii", &other.bone_mask().map(u16::from));
    let err = BoneSource::File(wrong).mask_for(p.hu()).unwrap_err();
    assert!(matches!(err, DrrError::GridMismatch { .. }), "{err}");
    assert!(err.to_string().contains("bone mask") && err.to_string().contains("wrong.nii"), "{err}");

    let empty = write(dir.path(), "empty.nii", &p.labels().map(|_| 0u16));
    let err = BoneSource::File(empty).mask_for(p.hu()).unwrap_err();
    assert!(err.to_string().contains("no voxel is bone"), "{err}");
    let organs = write(dir.path(), "organs.nii", &p.labels().map(|_| 5u16));
    let err = BoneSource::File(organs).mask_for(p.hu()).unwrap_err();
    assert!(err.to_string().contains("none of TotalSegmentator's bone ids"), "{err}");
    assert!(BoneSource::HuThreshold(5000.0).mask_for(p.hu()).is_err());
    assert!("hu:lots".parse::<BoneSource>().is_err());
    let missing = BoneSource::File(dir.path().join("missing.nii")).mask_for(p.hu()).unwrap_err();
    assert!(missing.to_string().contains("missing.nii"), "{missing}");
}

#[test]
fn int32_ras_volumes_read_with_their_affine_and_values() {
    // The abdomen-pelvis CT of ../shared is int32 in RAS with only an sform: the same layout,
    // made here from a float file by rewriting its datatype and voxels.
    let affine = rayemb_drr::nalgebra::Matrix4::new(
        3.0, 0.0, 0.0, -180.0, 0.0, 3.0, 0.0, -150.0, 0.0, 0.0, 3.0, -200.0, 0.0, 0.0, 0.0, 1.0,
    );
    let values: Vec<f32> = (0..60).map(|i| (i * 97 % 2300) as f32 - 1000.0).collect();
    let v = Volume::new([5, 4, 3], values.clone(), affine).unwrap_or_else(|e| panic!("{e}"));
    let mut bytes = nifti_bytes(&v);
    bytes[70..72].copy_from_slice(&8i16.to_le_bytes()); // NIFTI_TYPE_INT32
    for (i, x) in values.iter().enumerate() {
        bytes[352 + 4 * i..356 + 4 * i].copy_from_slice(&(*x as i32).to_le_bytes());
    }
    let back = Volume::from_nifti_bytes(&bytes).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(back.voxel_to_world(), v.voxel_to_world());
    assert_eq!(back.data(), &values[..]);
    assert!(back.voxel_to_world()[(0, 0)] > 0.0, "RAS: +x is kept");
}
