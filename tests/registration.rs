//! The whole pipeline (`rayemb::Registration`): landmarks, PnP and refinement on the example CT's
//! eval-dev fixture views, from nothing but the X-ray; and its errors on bad input.

use rayemb::drr::{LabelMap, Mask, Phantom, TOTALSEGMENTATOR_BONES, Volume};
use rayemb::embed::Weights;
use rayemb::geom::{Detector, TemplateGrid, mtre};
use rayemb::image::Image;
use rayemb::{RayembError, Registration, RegistrationConfig};
use rayemb_dev::eval_dev::EvalDev;

fn weights(name: &str) -> Weights {
    let path = rayemb_dev::repo_root().join("weights").join(name);
    Weights::load(&path, &candle_core::Device::Cpu).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn registration_on_the_example_ct_reaches_two_millimetres_from_the_xray_alone() {
    let (ct_path, mask_path) = (rayemb_dev::example_ct_path("cxr.nii.gz"), rayemb_dev::example_ct_path("mask.nii.gz"));
    let (ct, labels) = match (Volume::from_nifti(&ct_path), LabelMap::from_nifti_labels(&mask_path)) {
        (Ok(ct), Ok(labels)) => (ct, labels),
        (Err(e), _) | (_, Err(e)) => panic!("{e}: run scripts/fetch-example-ct first"),
    };
    let bone = Mask::from_labels(&labels, TOTALSEGMENTATOR_BONES);
    let set = EvalDev::open(rayemb_dev::repo_root().join("tests/fixtures/eval-dev")).unwrap();
    let landmarks = set.landmark_points();
    let first = set.load(0).unwrap();
    // A coarser template grid and fewer points than the paper's keep the debug build quick.
    let config =
        RegistrationConfig::default().with_templates(TemplateGrid::default().with_steps(9, 9)).with_points(1500);
    let reg = Registration::new(weights("cxr.safetensors"), &ct, &bone, first.camera.detector(), config).unwrap();
    for i in 0..set.len() {
        let case = set.load(i).unwrap();
        let truth = *case.camera.world_to_camera();
        let r = reg.register(&case.image).unwrap();
        let (err, err_pnp) =
            (mtre(&landmarks, &truth, &r.pose).unwrap(), mtre(&landmarks, &truth, &r.pnp.pose).unwrap());
        eprintln!("{}: mTRE {err:.2} mm (PnP {err_pnp:.2} mm, {} inliers)", case.name, r.pnp.num_inliers);
        assert!(err < 2.0, "{}: mTRE {err:.2} mm after refinement (PnP {err_pnp:.2} mm)", case.name);
        assert!(err_pnp < 100.0, "{}: PnP mTRE {err_pnp:.2} mm", case.name);
        assert_eq!(r.landmarks.len(), 600);
        assert!(r.pnp.num_inliers >= 100, "{}: {} PnP inliers", case.name, r.pnp.num_inliers);
        assert!(r.refinement.is_some() && r.timings.refine_ms > 0.0);
    }

    // Same inputs and seed, same pose.
    let case = set.load(0).unwrap();
    let (a, b) = (reg.register(&case.image).unwrap(), reg.register(&case.image).unwrap());
    assert_eq!(a.pose, b.pose);

    // Bad X-rays are errors that name the problem.
    let small = Image::new(64, 64, vec![0.5; 64 * 64]).unwrap();
    let e = reg.register(&small).unwrap_err();
    assert!(matches!(&e, RayembError::Input { reason } if reason.contains("64 x 64")), "{e}");
    let mut data = case.image.data().to_vec();
    data[300] = f32::NAN;
    let nan = Image::new(case.image.height(), case.image.width(), data).unwrap();
    let e = reg.register(&nan).unwrap_err();
    assert!(matches!(&e, RayembError::Input { reason } if reason.contains("pixel 300")), "{e}");
}

#[test]
fn registration_of_a_phantom_xray_recovers_its_pose() {
    // Needs no data: the built-in phantom, the shipped phantom weights, a view off the template grid.
    use rayemb::drr::{HuConversion, Renderer, Siddon};
    use rayemb::geom::{CArmPose, Camera};
    let phantom = Phantom::builder().build().unwrap();
    let density = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(phantom.hu()).unwrap();
    let det = Detector::square(256, 300.0, 1020.0).unwrap();
    let truth = CArmPose::new(0.4, -0.19, 0.07, 880.0, density.center()).world_to_camera();
    let xray = Siddon::default().render(&density, &Camera::new(det, truth)).unwrap();
    let config =
        RegistrationConfig::default().with_templates(TemplateGrid::default().with_steps(6, 6)).with_points(1000);
    let reg =
        Registration::new(weights("phantoms.safetensors"), phantom.hu(), &phantom.bone_mask(), &det, config).unwrap();
    let r = reg.register(&xray).unwrap();
    let check = rayemb::landmarks::sample_points(&phantom.bone_mask(), 100, 7).unwrap();
    let (err, err_pnp) = (mtre(&check, &truth, &r.pose).unwrap(), mtre(&check, &truth, &r.pnp.pose).unwrap());
    eprintln!("phantom: mTRE {err:.2} mm (PnP {err_pnp:.2} mm, {} inliers)", r.pnp.num_inliers);
    assert!(err < 1.0, "mTRE {err:.2} mm after refinement (PnP {err_pnp:.2} mm)");
    assert!(err < err_pnp, "refinement made it worse: {err_pnp:.2} -> {err:.2} mm");
}

#[test]
fn bad_registration_settings_are_errors_before_any_rendering() {
    let phantom = Phantom::builder().dims([32, 32, 32]).build().unwrap();
    let ct = phantom.hu();
    let det = Detector::square(64, 300.0, 1020.0).unwrap();
    let w = weights("phantoms.safetensors");
    let too_few = RegistrationConfig::default().with_points(3);
    let e = Registration::new(w.clone(), ct, &phantom.bone_mask(), &det, too_few).unwrap_err();
    assert!(matches!(&e, RayembError::Input { reason } if reason.contains("at least 4 points")), "{e}");
    let bad_bone = RegistrationConfig::default().with_bone_multiplier(f32::NAN);
    let e = Registration::new(w.clone(), ct, &phantom.bone_mask(), &det, bad_bone).unwrap_err();
    assert!(matches!(&e, RayembError::Input { reason } if reason.contains("bone multiplier")), "{e}");
    let bad_pnp = RegistrationConfig::default().with_pnp(rayemb::pnp::PnpConfig::default().with_confidence(1.5));
    let e = Registration::new(w.clone(), ct, &phantom.bone_mask(), &det, bad_pnp).unwrap_err();
    assert!(matches!(e, RayembError::Pnp(_)), "{e}");
    let nothing = Mask::from_labels(phantom.labels(), &[]);
    let e = Registration::new(w, ct, &nothing, &det, RegistrationConfig::default()).unwrap_err();
    assert!(matches!(&e, RayembError::Input { reason } if reason.contains("no voxels")), "{e}");
}
