//! The pelvis CTs of other people in `../shared/data` read in their own frames (RAS int32, LPS
//! int16), their binary bone masks read as bone, and their benchmarks' true cameras see the
//! landmarks where the sets say. These files cannot be fetched on a fresh machine, so the tests
//! are ignored by default; `.ci/run` runs them with `cargo test --test shared_data -- --ignored`
//! when `../shared` is there.

use rayemb::drr::{BoneSource, Volume};
use rayemb_dev::eval_dev::EvalDev;

fn shared(path: &str) -> std::path::PathBuf {
    rayemb_dev::repo_root().join("..").join("shared").join(path)
}

fn check_ct(ct: &str, bone: &str, set: &str) {
    let hu = Volume::from_nifti(shared(ct)).unwrap_or_else(|e| panic!("{ct}: {e}"));
    let mask = BoneSource::File(shared(bone)).mask_for(&hu).unwrap_or_else(|e| panic!("{bone}: {e}"));
    let eval = EvalDev::open(shared(set)).unwrap_or_else(|e| panic!("{set}: {e}"));
    assert_eq!(eval.landmarks.len(), 14);
    for l in &eval.landmarks {
        let ijk = l.voxel_ijk.unwrap_or_else(|| panic!("{set}: {} has no voxel_ijk", l.name));
        let world = hu.voxel_to_world_point(&ijk.into());
        let err = (world - nalgebra::Point3::from(l.world_mm)).norm();
        assert!(err < 1e-3, "{set} {}: voxel {ijk:?} is at {world}, the set says {:?}", l.name, l.world_mm);
        let [i, j, k] = ijk.map(|v| v.round() as usize);
        assert!(mask.get(i, j, k), "{set} {}: the landmark's voxel is not in {bone}", l.name);
    }
    let case = eval.load(0).unwrap_or_else(|e| panic!("{set}: {e}"));
    let projected = case.camera.project_all(&eval.landmark_points()).unwrap_or_else(|e| panic!("{e}"));
    for (p, truth) in projected.iter().zip(&case.landmarks_px) {
        assert!((p - truth).norm() < 1e-3, "{set} case 0: {p} vs {truth}");
    }
}

#[test]
#[ignore = "needs ../shared/data and ../shared/eval-vhf (CI runs it with --ignored)"]
fn vhf_reads_in_lps_with_its_bone() {
    check_ct("data/vhf.nii.gz", "data/vhf_bone.nii.gz", "eval-vhf");
}

#[test]
#[ignore = "needs ../shared/data and ../shared/eval-abdomen-pelvis (CI runs it with --ignored)"]
fn abdomen_pelvis_reads_in_ras_int32_with_its_bone() {
    check_ct("data/abdomen_pelvis.nii.gz", "data/abdomen_pelvis_bone.nii.gz", "eval-abdomen-pelvis");
}

/// The field of view found in the pixels (`Xray::with_detected_fov`) takes nothing from the
/// DiffDRR benchmarks' views, which have no circle, blades or plateaus (their partial views
/// included): detection on by default in `rayemb register` must not cost them pixels.
#[test]
#[ignore = "needs ../shared/eval-dev, eval-vhf and eval-abdomen-pelvis (CI runs it with --ignored)"]
fn no_field_of_view_is_found_on_the_diffdrr_benchmarks() {
    for set in ["eval-dev", "eval-vhf", "eval-abdomen-pelvis"] {
        let eval = EvalDev::open(shared(set)).unwrap_or_else(|e| panic!("{set}: {e}"));
        for case in eval.cases() {
            let case = case.unwrap_or_else(|e| panic!("{set}: {e}"));
            let xray = case.xray(false).and_then(|x| x.with_detected_fov()).unwrap_or_else(|e| panic!("{e}"));
            let fov = xray.fov();
            let masked = fov.mask.as_ref().map_or(0, |m| m.data().iter().filter(|v| **v < 0.5).count());
            assert!(
                fov.circle.is_none() && masked == 0,
                "{set} {}: circle {:?}, {masked} px masked",
                case.name,
                fov.circle
            );
        }
    }
}
