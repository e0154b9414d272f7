//! Registration of two calibrated views at once (`Registration::register_views`) on the
//! phantom: views 90 degrees apart fix the depth that each view alone leaves open, in the rig
//! PnP and after the joint refinement; and bad input.

use rayemb::drr::{HuConversion, Phantom, Renderer, Siddon, Volume};
use rayemb::embed::Weights;
use rayemb::eval::ViewMetrics;
use rayemb::geom::nalgebra::{Point3, Rotation3, Vector3};
use rayemb::geom::{Camera, Detector, Pose, TemplateGrid};
use rayemb::image::Image;
use rayemb::{RayembError, Registration, RegistrationConfig, View, Xray};

struct Scene {
    reg: Registration,
    density: Volume<f32>,
    detector: Detector,
    /// The CT's bone points the errors are measured on (CT world).
    check: Vec<Point3<f64>>,
    /// CT world -> rig (the C-arm's isocentre frame).
    ct_to_rig: Pose,
}

fn scene() -> Scene {
    let phantom = Phantom::builder().build().unwrap_or_else(|e| panic!("{e}"));
    let density =
        HuConversion::diffdrr().with_bone_multiplier(2.0).apply(phantom.hu()).unwrap_or_else(|e| panic!("{e}"));
    let path = rayemb_dev::repo_root().join("weights/phantoms.safetensors");
    let weights = Weights::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let detector = Detector::square(256, 300.0, 1020.0).unwrap_or_else(|e| panic!("{e}"));
    let config =
        RegistrationConfig::default().with_templates(TemplateGrid::default().with_steps(6, 6)).with_points(600);
    let reg = Registration::new(weights, phantom.hu(), &phantom.bone_mask(), &detector, config)
        .unwrap_or_else(|e| panic!("{e}"));
    let check = rayemb::landmarks::sample_points(&phantom.bone_mask(), 100, 11).unwrap_or_else(|e| panic!("{e}"));
    // The CT's centre lies 11 mm off the isocentre and the patient is turned a little, as on a table.
    let turn = Rotation3::from_euler_angles(0.02, -0.03, 0.05);
    let ct_to_rig = Pose::new(turn, Vector3::new(8.0, -5.0, 6.0) - turn * density.center().coords);
    Scene { reg, density, detector, check, ct_to_rig }
}

impl Scene {
    /// The view at these C-arm angles (radians) and its truth (CT world -> camera).
    fn view(&self, lao: f64, cra: f64) -> (View, Camera) {
        let camera_from_rig = View::c_arm_camera(lao, cra, 860.0);
        let truth = Camera::new(self.detector, self.ct_to_rig.then(&camera_from_rig));
        let xray = Siddon::default().render(&self.density, &truth).unwrap_or_else(|e| panic!("{e}"));
        (View::new(Xray::new(xray), self.detector, camera_from_rig), truth)
    }

    fn metrics(&self, truth: &Camera, found: &Pose) -> ViewMetrics {
        ViewMetrics::new(&self.check, truth, found).unwrap_or_else(|e| panic!("{e}"))
    }
}

#[test]
fn two_views_ninety_degrees_apart_fix_the_depth_one_view_leaves_open() {
    let s = scene();
    let (a, truth_a) = s.view(-0.78, 0.04);
    let (b, truth_b) = s.view(0.78, -0.02);
    let angle = rayemb::benchmark::viewing_angle(truth_a.world_to_camera(), truth_b.world_to_camera());
    assert!((angle.to_degrees() - 90.0).abs() < 3.0, "{} degrees apart", angle.to_degrees());

    let mut alone = Vec::new();
    for (view, truth) in [(&a, &truth_a), (&b, &truth_b)] {
        let r = s.reg.register_xray(&view.xray).unwrap_or_else(|e| panic!("{e}"));
        let (m, pnp) = (s.metrics(truth, &r.pose()), s.metrics(truth, &r.estimate.pnp.pose));
        eprintln!(
            "alone: mTRE {:.3} mm (depth {:.3}, lateral {:.3}); PnP {:.2} mm (depth {:.2})",
            m.mtre_mm, m.depth_err_mm, m.lateral_err_mm, pnp.mtre_mm, pnp.depth_err_mm
        );
        alone.push((m, pnp));
    }
    let joint = s.reg.register_views(&[a.clone(), b.clone()]).unwrap_or_else(|e| panic!("{e}"));
    let pnp_a = s.metrics(&truth_a, &joint.pnp.camera_pose(&a.camera_from_rig));
    for (i, truth) in [&truth_a, &truth_b].into_iter().enumerate() {
        let m = s.metrics(truth, &joint.views[i].world_to_camera);
        eprintln!(
            "together, in view {i}: mTRE {:.3} mm (depth {:.3}, lateral {:.3}); rig PnP in view a {:.2} mm (depth {:.2})",
            m.mtre_mm, m.depth_err_mm, m.lateral_err_mm, pnp_a.mtre_mm, pnp_a.depth_err_mm
        );
        let (single, single_pnp) = &alone[i];
        // Each view alone leaves depth open (millimetres); together it is fixed.
        assert!(single.depth_err_mm.abs() > 0.5 || single_pnp.depth_err_mm.abs() > 2.0, "{single:?}");
        assert!(m.depth_err_mm.abs() < 0.1, "view {i}: depth {:.3} mm together", m.depth_err_mm);
        let mean_alone = 0.5 * (alone[0].0.mtre_mm + alone[1].0.mtre_mm);
        assert!(m.mtre_mm < mean_alone && m.mtre_mm < 0.3, "view {i}: {:.3} mm together", m.mtre_mm);
    }
    // The rig PnP alone already beats each view's PnP in depth.
    assert!(pnp_a.depth_err_mm.abs() < alone[0].1.depth_err_mm.abs(), "{pnp_a:?}");
    // The views' poses are the rig pose through their cameras; nothing warns on clean views.
    let b_pose = joint.ct_to_rig.then(&b.camera_from_rig);
    assert!(joint.views[1].world_to_camera.distance(&b_pose).1 < 1e-9);
    assert_eq!(joint.warnings().count(), 0, "{:?}", joint.warnings().collect::<Vec<_>>());
    assert!(joint.views.iter().all(|v| v.inliers > 100 && v.landmarks.len() > 300));
    // Each view's tile check ran at its own pose, and passed.
    assert!(joint.views.iter().all(|v| v.alignment.is_some_and(|a| a.tiles >= 4 && 2 * a.aligned >= a.tiles)));
    assert!(joint.timings.landmarks_ms > 0.0 && joint.timings.refine_ms > 0.0);

    // Seeded: the same views give the same pose.
    let again = s.reg.register_views(&[a, b]).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(again.ct_to_rig, joint.ct_to_rig);
}

#[test]
fn bad_views_are_refused() {
    let s = scene();
    assert!(matches!(s.reg.register_views(&[]), Err(RayembError::NoViews)));
    let (a, _) = s.view(-0.78, 0.04);
    let small = View::new(
        Xray::new(Image::new(64, 64, vec![0.5; 64 * 64]).unwrap_or_else(|e| panic!("{e}"))),
        s.detector,
        a.camera_from_rig,
    );
    let err = s.reg.register_views(&[a, small]).unwrap_err();
    assert!(matches!(err, RayembError::XraySize { got: [64, 64], .. }), "{err}");
}
