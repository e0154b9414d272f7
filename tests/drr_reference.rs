//! Agreement with DiffDRR 0.6.1 (a peer implementation) on a real chest CT: Siddon DRRs from
//! the same rays and density, our own rays and projections from DiffDRR's poses.

use std::path::Path;

use rayemb_dev::reference;

/// The tolerances, relative to each DRR's maximum.
const MAX_REL: f64 = 1e-3;
const MEAN_REL: f64 = 1e-4;
const PROJ_PX: f64 = 1e-2;
/// DiffDRR stores its targets in float32 (about 1e-4 mm at 1 m).
const TARGET_MM: f64 = 1e-3;

fn check_dir(dir: &Path, ct: &Path) {
    let vj = reference::volume_json(dir).unwrap_or_else(|e| panic!("{e}"));
    let density = reference::diffdrr_density(ct, &vj).unwrap_or_else(|e| panic!("{e}"));
    let cases = reference::case_dirs(dir).unwrap_or_else(|e| panic!("{e}"));
    assert!(cases.len() >= 5, "expected the reference cases in {}", dir.display());
    for case_dir in cases {
        let case = reference::load_case(&case_dir).unwrap_or_else(|e| panic!("{e}"));
        let r = reference::compare(&case, &density, 1).unwrap_or_else(|e| panic!("{e}"));
        assert!(r.max_rel_err <= MAX_REL, "{}: max rel err {}", r.case, r.max_rel_err);
        assert!(r.mean_rel_err <= MEAN_REL, "{}: mean rel err {}", r.case, r.mean_rel_err);
        assert!(r.own_rays_max_rel_err <= MAX_REL, "{}: own rays max rel err {}", r.case, r.own_rays_max_rel_err);
        assert!(r.max_target_err_mm <= TARGET_MM, "{}: target err {} mm", r.case, r.max_target_err_mm);
        assert!(r.euler_target_err_mm <= TARGET_MM, "{}: Euler-pose target err {} mm", r.case, r.euler_target_err_mm);
        assert!(r.max_proj_err_px <= PROJ_PX, "{}: projection err {} px", r.case, r.max_proj_err_px);
    }
}

#[test]
fn siddon_matches_diffdrr_on_the_downsampled_ct() {
    let dir = rayemb_dev::repo_root().join("tests/fixtures/drr-small");
    check_dir(&dir, &dir.join("ct_small.nii.gz"));
}

#[test]
fn siddon_matches_diffdrr_on_the_full_ct() {
    let ct = rayemb_dev::example_ct_path("cxr.nii.gz");
    assert!(
        ct.is_file(),
        "{} is missing: run scripts/fetch-example-ct (or set RAYEMB_DATA to a folder holding cxr.nii.gz)",
        ct.display()
    );
    check_dir(&rayemb_dev::repo_root().join("tests/fixtures/drr-full"), &ct);
}

#[test]
fn the_comparison_detects_a_wrong_density() {
    // The same check must fail when the volume is off: bone 20% denser.
    let dir = rayemb_dev::repo_root().join("tests/fixtures/drr-small");
    let vj = reference::volume_json(&dir).unwrap_or_else(|e| panic!("{e}"));
    let ct = rayemb::drr::Volume::from_nifti(dir.join("ct_small.nii.gz")).unwrap_or_else(|e| panic!("{e}"));
    let affine = rayemb::drr::nalgebra::Matrix4::from_fn(|r, c| vj.voxel_to_world[r][c]);
    let wrong = rayemb::drr::HuConversion::diffdrr()
        .with_bone_multiplier(1.2)
        .apply(&ct)
        .and_then(|d| d.with_affine(affine))
        .unwrap_or_else(|e| panic!("{e}"));
    let case = reference::load_case(&dir.join("case01")).unwrap_or_else(|e| panic!("{e}"));
    let r = reference::compare(&case, &wrong, 1).unwrap_or_else(|e| panic!("{e}"));
    assert!(r.max_rel_err > 10.0 * MAX_REL, "{}", r.max_rel_err);
}
