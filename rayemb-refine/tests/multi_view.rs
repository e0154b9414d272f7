//! Joint refinement of calibrated views ([`Refiner::refine_views`]): one view in a rig that
//! only shifts its camera refines exactly as alone (the chain through the rig adds nothing), two
//! views 90 degrees apart fix the depth one view leaves open, and bad input is refused.

mod common;

use common::{config, phantom, start, truth};
use rayemb_drr::{Renderer, Siddon, Volume};
use rayemb_geom::nalgebra::{Vector3, Vector6};
use rayemb_geom::{CArmPose, Camera, Pose, RigidTransform};
use rayemb_image::Image;
use rayemb_refine::{Level, RefineError, RefineView, Refiner, Settle};

fn render(mu: &Volume<f32>, camera: &Camera) -> Image {
    Siddon::default().render(mu, camera).unwrap_or_else(|e| panic!("{e}"))
}

/// `image` with seeded Gaussian noise of `fraction` of its range: depth moves a DRR's pixels
/// little (a magnification change), so noise hides it where a lateral shift still shows.
fn noisy(image: &Image, fraction: f32, seed: u64) -> Image {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let sigma = fraction * (image.max() - image.min());
    let data = image
        .data()
        .iter()
        .map(|v| {
            // Box-Muller.
            let (u1, u2): (f32, f32) = (rng.random_range(1e-7..1.0), rng.random());
            v + sigma * (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
        })
        .collect();
    Image::new(image.height(), image.width(), data).unwrap_or_else(|e| panic!("{e}"))
}

/// Two views 90 degrees apart (the true view and one turned a quarter about the patient), their
/// X-rays with a tenth of their range in noise, and a start mostly along view a's axis, where one
/// view sees little: 15 mm deeper, 1.5 mm across. (Without the noise one view gets there too, to
/// 0.3 mm.)
fn two_noisy_views(mu: &Volume<f32>) -> (Camera, Camera, Image, Image, Camera) {
    let a = truth(mu, 48);
    let b =
        a.with_pose(CArmPose::new(0.2 + std::f64::consts::FRAC_PI_2, 0.1, 0.0, 850.0, mu.center()).world_to_camera());
    let (xa, xb) = (noisy(&render(mu, &a), 0.1, 1), noisy(&render(mu, &b), 0.1, 2));
    let from = start(&a, mu, &Vector6::new(1.5, -1.0, 15.0, 0.01, -0.01, 0.0));
    (a, b, xa, xb, from)
}

fn refiner(mu: &Volume<f32>) -> Refiner {
    let levels = vec![
        Level::new(2, [2, 2, 2], 2.0, 40).unwrap_or_else(|e| panic!("{e}")),
        Level::new(1, [1, 1, 1], 1.0, 40).unwrap_or_else(|e| panic!("{e}")),
    ];
    Refiner::new(mu, config(levels)).unwrap_or_else(|e| panic!("{e}"))
}

/// The CT centre's error along and across `camera`'s viewing axis (mm) at `pose`.
fn depth_and_lateral(mu: &Volume<f32>, camera: &Camera, pose: &Pose) -> (f64, f64) {
    let d = pose.apply(&mu.center()) - camera.world_to_camera().apply(&mu.center());
    (d.z.abs(), d.x.hypot(d.y))
}

#[test]
fn one_view_in_a_shifted_rig_refines_as_alone() {
    let mu = phantom();
    let truth = truth(&mu, 48);
    let xray = render(&mu, &truth);
    let start = start(&truth, &mu, &Vector6::new(3.0, -2.0, 6.0, 0.02, -0.01, 0.015));
    let refiner = refiner(&mu);
    let alone = refiner.refine(&xray, &start).unwrap_or_else(|e| panic!("{e}"));
    // The rig frame is the camera's shifted: a pure translation turns no gradient.
    let camera_from_rig = RigidTransform::new(Default::default(), Vector3::new(20.0, -10.0, 5.0));
    let rig_start = start.world_to_camera().then(&camera_from_rig.inverse());
    let view = RefineView { xray: &xray, fov: None, detector: *truth.detector(), camera_from_rig };
    let joint = refiner.refine_views(&[view], &rig_start, None).unwrap_or_else(|e| panic!("{e}"));
    let (rotation, translation) = joint.views[0].pose.distance(&alone.pose);
    assert!(rotation < 1e-9 && translation < 1e-6, "{rotation} rad, {translation} mm apart");
    assert!((joint.similarity - alone.similarity).abs() < 1e-9);
    assert_eq!(joint.iterations, alone.iterations);
    // And the refinement did move: the test would pass on a no-op otherwise.
    let (_, moved) = alone.pose.distance(start.world_to_camera());
    assert!(moved > 2.0, "{moved} mm");
}

#[test]
fn two_views_fix_the_depth_one_leaves_open() {
    let mu = phantom();
    let (a, b, xa, xb, start) = two_noisy_views(&mu);
    let refiner = refiner(&mu);
    let alone = refiner.refine(&xa, &start).unwrap_or_else(|e| panic!("{e}"));
    let b_from_a = a.world_to_camera().inverse().then(b.world_to_camera());
    let views = [
        RefineView { xray: &xa, fov: None, detector: *a.detector(), camera_from_rig: Pose::identity() },
        RefineView { xray: &xb, fov: None, detector: *b.detector(), camera_from_rig: b_from_a },
    ];
    let joint = refiner
        .refine_views(&views, start.world_to_camera(), Some(Settle::default()))
        .unwrap_or_else(|e| panic!("{e}"));
    let (depth_alone, lateral_alone) = depth_and_lateral(&mu, &a, &alone.pose);
    let (depth_joint, lateral_joint) = depth_and_lateral(&mu, &a, &joint.pose);
    eprintln!(
        "alone: depth {depth_alone:.3} mm, lateral {lateral_alone:.3} mm; joint: {depth_joint:.3}, {lateral_joint:.3}"
    );
    assert!(depth_joint < 1.0 && depth_joint < depth_alone / 4.0, "depth {depth_alone} -> {depth_joint} mm");
    assert!(lateral_joint < 1.0, "lateral {lateral_joint} mm");
    // Each view's camera pose is the rig pose through its calibration.
    let b_pose = joint.pose.then(&b_from_a);
    assert!(joint.views[1].pose.distance(&b_pose).1 < 1e-9);
    assert!(joint.views.iter().all(|v| v.check_similarity > 0.3 && v.check_drop > 0.0), "{:?}", joint.views);
}

#[test]
fn bad_views_are_refused() {
    let mu = phantom();
    let truth = truth(&mu, 48);
    let refiner = refiner(&mu);
    let err = refiner.refine_views(&[], truth.world_to_camera(), None).unwrap_err();
    assert!(matches!(err, RefineError::InvalidParameter { what: "views", .. }), "{err}");
    let small = Image::new(32, 32, (0..1024).map(|i| i as f32).collect()).unwrap_or_else(|e| panic!("{e}"));
    let xray = render(&mu, &truth);
    let views = [
        RefineView { xray: &xray, fov: None, detector: *truth.detector(), camera_from_rig: Pose::identity() },
        RefineView { xray: &small, fov: None, detector: *truth.detector(), camera_from_rig: Pose::identity() },
    ];
    let err = refiner.refine_views(&views, truth.world_to_camera(), None).unwrap_err();
    assert!(matches!(err, RefineError::SizeMismatch { .. }), "{err}");
}

#[test]
fn two_views_fix_the_depth_in_newton_steps_too() {
    use rayemb_refine::LevelStep;
    let mu = phantom();
    let (a, b, xa, xb, start) = two_noisy_views(&mu);
    // The rig frame is view b's camera, turned 90 degrees from a's: the views' curvatures must
    // be carried into it as their gradients are.
    let a_from_b = b.world_to_camera().inverse().then(a.world_to_camera());
    let views = [
        RefineView { xray: &xa, fov: None, detector: *a.detector(), camera_from_rig: a_from_b },
        RefineView { xray: &xb, fov: None, detector: *b.detector(), camera_from_rig: Pose::identity() },
    ];
    let rig_start = start.world_to_camera().then(&a_from_b.inverse());
    let levels = vec![
        Level::new(2, [2, 2, 2], 2.0, 40).unwrap_or_else(|e| panic!("{e}")),
        Level::new(1, [1, 1, 1], 1.0, 8).unwrap_or_else(|e| panic!("{e}")).with_step(LevelStep::Newton),
    ];
    let refiner = Refiner::new(&mu, config(levels)).unwrap_or_else(|e| panic!("{e}"));
    let joint = refiner.refine_views(&views, &rig_start, None).unwrap_or_else(|e| panic!("{e}"));
    let (depth, lateral) = depth_and_lateral(&mu, &a, &joint.views[0].pose);
    assert!(depth < 1.0 && lateral < 1.0, "depth {depth} mm, lateral {lateral} mm (from 15 mm deep)");
}
