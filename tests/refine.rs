//! rayemb-refine end to end: the pose gradient of the similarity against central differences,
//! recovery of perturbed poses on the phantom, the eval-dev loader's frames, and bad input.
//!
//! The slow check on the example CT is ignored by default:
//! `cargo test --release --test refine -- --ignored` (needs `scripts/fetch-example-ct`).

use rayemb::drr::nalgebra::{Point3, Vector3, Vector6};
use rayemb::drr::{HuConversion, Phantom, Renderer, Siddon, Volume};
use rayemb::geom::{CArmPose, Camera, Detector, mtre};
use rayemb::image::Image;
use rayemb::refine::{
    Level, MarchVolume, RayMarcher, RefineConfig, RefineError, Refiner, Similarity, Sparse, perturb, pose_gradient,
};
use rayemb_dev::eval_dev::{EvalDev, perturbed_pose};

fn phantom() -> Volume<f32> {
    Phantom::builder()
        .seed(3)
        .dims([64, 64, 64])
        .build()
        .and_then(|p| p.attenuation())
        .unwrap_or_else(|e| panic!("{e}"))
}

fn fixtures() -> std::path::PathBuf {
    rayemb_dev::repo_root().join("tests/fixtures/eval-dev")
}

/// Corners of a 100 mm cube about `c`: mTRE targets spread like anatomy.
fn targets(c: Point3<f64>) -> Vec<Point3<f64>> {
    (0..8)
        .map(|i| c + Vector3::new(((i & 1) * 2) as f64 - 1.0, (i & 2) as f64 - 1.0, ((i & 4) / 2) as f64 - 1.0) * 50.0)
        .collect()
}

#[test]
fn similarity_pose_gradient_matches_central_differences() {
    let mu = phantom();
    let vol = MarchVolume::new(&mu).unwrap();
    let truth = Camera::new(
        Detector::square(40, 300.0, 1020.0).unwrap(),
        CArmPose::new(0.2, 0.1, 0.0, 850.0, mu.center()).world_to_camera(),
    );
    let xray = Siddon::default().render(&mu, &truth).unwrap();
    let cam = truth.with_pose(perturbed_pose(truth.world_to_camera(), &mu.center(), 0.04, 6.0, 1));
    let pivot = cam.world_to_camera().apply(&mu.center());
    let rm = RayMarcher::default().with_step_mm(1.0).unwrap();
    for sim in [
        Similarity::default(),
        Similarity::default().with_weights(0.0, 0.0, 1.0).unwrap(), // gradient NCC
    ] {
        let score = |delta: &Vector6<f64>| {
            let c = cam.with_pose(perturb(cam.world_to_camera(), &pivot, delta));
            let d = rm.render(&vol, &c).unwrap();
            sim.evaluate(d.data(), xray.data(), 40, 40, None).unwrap()
        };
        let n = 40 * 40;
        let (mut v, mut j, mut g) = (vec![0f32; n], vec![[0f32; 6]; n], vec![0.0; n]);
        rm.render_into(&vol, &cam, &pivot, None, &mut v, Some(&mut j)).unwrap();
        sim.evaluate(&v, xray.data(), 40, 40, Some(&mut g)).unwrap();
        let grad = pose_gradient(&g, &j).unwrap();
        for axis in 0..6 {
            let h = if axis < 3 { 0.05 } else { 5e-5 };
            let mut d = Vector6::zeros();
            d[axis] = h;
            let fd = (score(&d) - score(&-d)) / (2.0 * h);
            let scale = if axis < 3 { grad.rows(0, 3).abs().max() } else { grad.rows(3, 3).abs().max() };
            assert!(
                (fd - grad[axis]).abs() < 0.03 * fd.abs().max(grad[axis].abs()) + 0.01 * scale,
                "{sim:?} axis {axis}: fd {fd} vs {}",
                grad[axis]
            );
        }
        // A perturbed start is not a stationary point: the test has something to compare.
        assert!(grad.norm() > 1e-4);
    }
}

#[test]
fn refinement_recovers_a_perturbed_pose_on_the_phantom() {
    let mu = phantom();
    let truth = Camera::new(
        Detector::square(128, 300.0, 1020.0).unwrap(),
        CArmPose::new(0.3, -0.1, 0.05, 850.0, mu.center()).world_to_camera(),
    );
    let xray = Siddon::default().render(&mu, &truth).unwrap();
    let config = RefineConfig::default()
        .with_levels(vec![Level::new(4, [2, 2, 2], 2.0, 60).unwrap(), Level::new(2, [1, 1, 1], 1.0, 40).unwrap()]);
    let refiner = Refiner::new(&mu, config).unwrap();
    let pts = targets(mu.center());
    for seed in 0..2 {
        let start = perturbed_pose(truth.world_to_camera(), &mu.center(), 4f64.to_radians(), 10.0, seed);
        let r = refiner.refine(&xray, &truth.with_pose(start)).unwrap();
        let (before, after) = (
            mtre(&pts, truth.world_to_camera(), &start).unwrap(),
            mtre(&pts, truth.world_to_camera(), &r.pose).unwrap(),
        );
        assert!(after < 2.0 && after < before / 4.0, "seed {seed}: {before} -> {after} mm");
        // The returned similarity is a score the last level reached, and no worse than its last one
        // (levels' scores are not comparable, so the whole history is not bounded by it).
        assert!(r.history.contains(&r.similarity), "{} is not in the history", r.similarity);
        assert!(r.similarity >= *r.history.last().unwrap_or(&f64::INFINITY));
        // Determinism: the same inputs give the same pose.
        let again = refiner.refine(&xray, &truth.with_pose(start)).unwrap();
        assert_eq!(again.pose, r.pose);
    }
}

#[test]
fn intensity_matching_undoes_an_xray_response_curve() {
    // An X-ray whose grey levels went through a gamma curve after min-max scaling, as a
    // detector's response or a display LUT would bend them.
    let mu = phantom();
    let truth = Camera::new(
        Detector::square(64, 300.0, 1020.0).unwrap(),
        CArmPose::new(0.3, -0.1, 0.05, 850.0, mu.center()).world_to_camera(),
    );
    let xray = Siddon::default().render(&mu, &truth).unwrap();
    let (lo, hi) = (xray.min(), xray.max());
    let curved = Image::new(64, 64, xray.data().iter().map(|v| ((v - lo) / (hi - lo)).powf(2.5)).collect()).unwrap();
    // One iteration: the score at the pose the level starts from.
    let score = |image: &Image, matching: bool, start: &Camera| {
        let level = Level::new(1, [1, 1, 1], 1.0, 1).unwrap().with_intensity_matching(matching);
        let refiner = Refiner::new(&mu, RefineConfig::default().with_levels(vec![level])).unwrap();
        refiner.refine(image, start).unwrap().similarity
    };
    let (straight, bent, matched) =
        (score(&xray, false, &truth), score(&curved, false, &truth), score(&curved, true, &truth));
    assert!(straight > 0.99, "{straight}");
    assert!(bent < straight - 0.01, "the curve costs NCC: {bent} against {straight}");
    assert!(matched > straight - 0.002, "matched {matched} against {straight}");
    // Where the similarity peaks along the ray through the centre: with the curved X-ray off
    // the true depth, with the X-ray straightened by a curve fitted 2 mm off nearer to it.
    let pivot = truth.world_to_camera().apply(&mu.center());
    let ray = pivot.coords.normalize();
    let at = |d: f64| {
        truth.with_pose(truth.world_to_camera().then(&rayemb::geom::RigidTransform::new(Default::default(), ray * d)))
    };
    let drr_off = Siddon::default().render(&mu, &at(2.0)).unwrap();
    let curve = rayemb::refine::ResponseCurve::fit(curved.data(), drr_off.data(), None).unwrap();
    let straightened = Image::new(64, 64, curved.data().iter().map(|v| curve.apply(*v)).collect()).unwrap();
    let peak = |image: &Image| {
        let samples: Vec<(f64, f64)> =
            (-12..=12).map(|k| f64::from(k) * 0.5).map(|d| (d, score(image, false, &at(d)))).collect();
        samples.iter().max_by(|a, b| a.1.total_cmp(&b.1)).map_or(f64::NAN, |s| s.0)
    };
    let (plain, straight) = (peak(&curved), peak(&straightened));
    eprintln!("peak: {plain} mm curved, {straight} mm straightened, gamma {}", curve.gamma());
    assert!(straight.abs() < plain.abs(), "peak {plain} mm curved, {straight} mm straightened");
}

#[test]
fn bone_matching_recovers_the_xrays_bone_contrast() {
    // A phantom X-ray whose bone is 2.5 times as dense as in the refiner's volume (DiffDRR's
    // multiplier 5 against 2), through a response curve: what a harder or softer beam and a
    // detector would give.
    let p = Phantom::builder().seed(3).dims([64, 64, 64]).build().unwrap();
    let conversion = HuConversion::diffdrr().with_bone_multiplier(2.0);
    let (density, bone) = (conversion.apply(p.hu()).unwrap(), conversion.bone_part(p.hu()).unwrap());
    let denser = HuConversion::diffdrr().with_bone_multiplier(5.0).apply(p.hu()).unwrap();
    let truth = Camera::new(
        Detector::square(64, 300.0, 1020.0).unwrap(),
        CArmPose::new(0.3, -0.1, 0.05, 850.0, density.center()).world_to_camera(),
    );
    let drr = Siddon::default().render(&denser, &truth).unwrap();
    let (lo, hi) = (drr.min(), drr.max());
    let xray = Image::new(64, 64, drr.data().iter().map(|v| ((v - lo) / (hi - lo)).powf(1.5)).collect()).unwrap();
    let refine = |bone_matching: bool, start: &Camera| {
        let level = Level::new(1, [1, 1, 1], 1.0, 1).unwrap().with_intensity_matching(true);
        let level = level.with_bone_matching(bone_matching);
        let config = RefineConfig::default().with_levels(vec![level]);
        Refiner::with_bone_part(&density, &bone, config).unwrap().refine(&xray, start).unwrap()
    };
    let (curve_only, both) = (refine(false, &truth), refine(true, &truth));
    let fitted = both.contrast.and_then(|c| c.bone_factor).unwrap_or(f64::NAN);
    assert!((fitted - 2.5).abs() < 0.25, "bone factor {fitted}");
    assert_eq!(curve_only.contrast.and_then(|c| c.bone_factor), None);
    assert!(both.similarity > curve_only.similarity + 0.01, "{both:?} {curve_only:?}");
    // Where the similarity peaks along the ray through the centre, from starts along it: at
    // the truth with the bone matched, off it with the curve alone.
    let pivot = truth.world_to_camera().apply(&density.center());
    let ray = pivot.coords.normalize();
    let at = |d: f64| {
        truth.with_pose(truth.world_to_camera().then(&rayemb::geom::RigidTransform::new(Default::default(), ray * d)))
    };
    let peak = |bone_matching: bool| {
        let samples: Vec<(f64, f64)> =
            (-12..=12).map(|k| f64::from(k) * 0.5).map(|d| (d, refine(bone_matching, &at(d)).similarity)).collect();
        samples.iter().max_by(|a, b| a.1.total_cmp(&b.1)).map_or(f64::NAN, |s| s.0)
    };
    let (curve_peak, both_peak) = (peak(false), peak(true));
    eprintln!("depth peak: {curve_peak} mm with the curve alone, {both_peak} mm with the bone matched");
    assert!(both_peak.abs() <= 0.5 && both_peak.abs() < curve_peak.abs(), "{curve_peak} vs {both_peak}");
    // Without the bone part a bone-matching level is refused, not silently dropped.
    let level = Level::new(1, [1, 1, 1], 1.0, 1).unwrap().with_bone_matching(true);
    let config = RefineConfig::default().with_levels(vec![level]);
    assert!(matches!(Refiner::new(&density, config), Err(RefineError::InvalidParameter { .. })));
}

#[test]
fn the_depth_search_moves_a_pose_back_along_the_ray() {
    let mu = phantom();
    let truth = Camera::new(
        Detector::square(64, 300.0, 1020.0).unwrap(),
        CArmPose::new(0.3, -0.1, 0.05, 850.0, mu.center()).world_to_camera(),
    );
    let xray = Siddon::default().render(&mu, &truth).unwrap();
    let ray = truth.world_to_camera().apply(&mu.center()).coords.normalize();
    // 2 mm too far from the source; one iteration, so the level's best pose is the start.
    let start = truth.world_to_camera().then(&rayemb::geom::RigidTransform::new(Default::default(), ray * 2.0));
    let level = Level::new(1, [1, 1, 1], 1.0, 1).unwrap();
    let plain = RefineConfig::default().with_levels(vec![level]);
    let searched = plain.clone().with_depth_search(Some(rayemb::refine::DepthSearch::default()));
    let r0 = Refiner::new(&mu, plain).unwrap().refine(&xray, &truth.with_pose(start)).unwrap();
    let r = Refiner::new(&mu, searched).unwrap().refine(&xray, &truth.with_pose(start)).unwrap();
    let depth =
        |pose: &rayemb::geom::Pose| (pose.apply(&mu.center()) - truth.world_to_camera().apply(&mu.center())).dot(&ray);
    assert_eq!(r0.depth_shift_mm, None);
    assert!((depth(&r0.pose) - 2.0).abs() < 1e-6);
    let shift = r.depth_shift_mm.unwrap_or(f64::NAN);
    assert!((shift + 2.0).abs() < 0.3 && depth(&r.pose).abs() < 0.3, "shift {shift}, depth {}", depth(&r.pose));
    assert!(r.similarity > r0.similarity, "{} vs {}", r.similarity, r0.similarity);
}

#[test]
fn sparse_refinement_also_converges() {
    let mu = phantom();
    let truth = Camera::new(
        Detector::square(64, 300.0, 1020.0).unwrap(),
        CArmPose::new(-0.2, 0.1, 0.0, 850.0, mu.center()).world_to_camera(),
    );
    let xray = Siddon::default().render(&mu, &truth).unwrap();
    let config = RefineConfig::default()
        .with_levels(vec![Level::new(1, [1, 1, 1], 1.5, 80).unwrap()])
        .with_sparse(Some(Sparse { fraction: 0.3, seed: 5 }));
    let start = perturbed_pose(truth.world_to_camera(), &mu.center(), 3f64.to_radians(), 8.0, 9);
    let r = Refiner::new(&mu, config).unwrap().refine(&xray, &truth.with_pose(start)).unwrap();
    let pts = targets(mu.center());
    let (before, after) =
        (mtre(&pts, truth.world_to_camera(), &start).unwrap(), mtre(&pts, truth.world_to_camera(), &r.pose).unwrap());
    assert!(after < before / 3.0, "{before} -> {after} mm");
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let mu = phantom();
    let refiner = Refiner::new(&mu, RefineConfig::default()).unwrap();
    let cam =
        Camera::new(Detector::square(64, 300.0, 1020.0).unwrap(), CArmPose::ap(850.0, mu.center()).world_to_camera());
    let mut data: Vec<f32> = (0..64 * 64).map(|i| (i % 17) as f32).collect();
    data[100] = f32::NAN;
    let nan = Image::new(64, 64, data).unwrap();
    assert!(matches!(refiner.refine(&nan, &cam), Err(RefineError::NonFinite { index: 100, .. })));
    let small = Image::new(32, 64, (0..32 * 64).map(|i| i as f32).collect()).unwrap();
    assert!(matches!(refiner.refine(&small, &cam), Err(RefineError::SizeMismatch { .. })));
    let flat = Image::new(64, 64, vec![1.0; 64 * 64]).unwrap();
    assert!(matches!(refiner.refine(&flat, &cam), Err(RefineError::Constant { .. })));
    assert!(matches!(Similarity::default().evaluate(&[], &[], 0, 0, None), Err(RefineError::Empty { .. })));
    // A source inside the volume.
    let inside = Camera::new(*cam.detector(), CArmPose::ap(1.0, mu.center()).world_to_camera());
    let ok = Image::new(64, 64, (0..64 * 64).map(|i| (i % 17) as f32).collect()).unwrap();
    assert!(refiner.refine(&ok, &inside).is_err());
}

#[test]
fn eval_dev_cameras_reproduce_the_landmark_pixels() {
    let set = EvalDev::open(fixtures()).unwrap();
    assert_eq!(set.len(), 2);
    let pts = set.landmark_points();
    assert_eq!(pts.len(), 14);
    for case in set.cases() {
        let case = case.unwrap();
        assert_eq!((case.image.height(), case.image.width()), (256, 256));
        assert!(case.camera.world_to_camera().rotation().matrix().determinant() > 0.999);
        let proj = case.camera.project_all(&pts).unwrap();
        for (p, q) in proj.iter().zip(&case.landmarks_px) {
            // case.json stores the pixels to ~1e-6 px.
            assert!((p - q).norm() < 1e-4, "{}: {p} vs {q}", case.name);
        }
        // An AP-like view: the patient's head (world +z) is up in the image (smaller v).
        let head = case.camera.project(&(pts[7] + Vector3::new(0.0, 0.0, 100.0))).unwrap();
        assert!(head.y < case.camera.project(&pts[7]).unwrap().y);
    }
    assert!(EvalDev::open(fixtures().join("case000")).is_err()); // no landmarks.json there
}

/// Loads the example CT's DiffDRR density; fails, naming the fix, when it has not been fetched
/// (the README's test command fetches it first).
fn example_density(downsample: [usize; 3]) -> Volume<f32> {
    let path = rayemb_dev::example_ct_path("cxr.nii.gz");
    let ct = Volume::from_nifti(&path)
        .unwrap_or_else(|e| panic!("{} ({e}): run scripts/fetch-example-ct first", path.display()));
    let d = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(&ct).unwrap_or_else(|e| panic!("{e}"));
    d.downsample(downsample).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn drrs_at_the_true_pose_match_the_eval_dev_images() {
    // The frames check that matters: our DRR of the CT at case.json's pose looks like the image.
    let density = example_density([4, 4, 2]);
    let vol = MarchVolume::new(&density).unwrap();
    let set = EvalDev::open(fixtures()).unwrap();
    for case in set.cases() {
        let case = case.unwrap();
        let cam = case.camera;
        let drr = RayMarcher::default().with_step_mm(2.0).unwrap().render(&vol, &cam).unwrap();
        let s = rayemb::refine::global_ncc(drr.data(), case.image.data(), None).unwrap();
        let off = cam.with_pose(perturbed_pose(cam.world_to_camera(), &density.center(), 0.1, 20.0, 0));
        let drr_off = RayMarcher::default().with_step_mm(2.0).unwrap().render(&vol, &off).unwrap();
        let s_off = rayemb::refine::global_ncc(drr_off.data(), case.image.data(), None).unwrap();
        assert!(s > 0.9 && s > s_off + 0.02, "{}: NCC {s} at the truth, {s_off} off it", case.name);
    }
}

#[test]
#[ignore = "slow in debug: run with --release -- --ignored"]
fn refinement_on_the_example_ct_reaches_two_millimetres() {
    let path = rayemb_dev::example_ct_path("cxr.nii.gz");
    let ct =
        Volume::from_nifti(&path).unwrap_or_else(|e| panic!("{}: {e}; run scripts/fetch-example-ct", path.display()));
    let density = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(&ct).unwrap();
    let refiner = Refiner::new(&density, RefineConfig::default()).unwrap();
    let set = EvalDev::open(fixtures()).unwrap();
    let pts = set.landmark_points();
    let case = set.load(0).unwrap();
    let truth = *case.camera.world_to_camera();
    let start = perturbed_pose(&truth, &density.center(), 5f64.to_radians(), 15.0, 0);
    let r = refiner.refine(&case.image, &case.camera.with_pose(start)).unwrap();
    let err = mtre(&pts, &truth, &r.pose).unwrap();
    assert!(err < 2.0, "mTRE {err} mm (from {})", mtre(&pts, &truth, &start).unwrap());
}
