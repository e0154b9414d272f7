//! The whole pipeline (`rayemb::Registration`): landmarks, PnP and refinement on the example CT's
//! eval-dev fixture views, from nothing but the X-ray; and its errors on bad input.

use rayemb::drr::{LabelMap, Mask, Phantom, TOTALSEGMENTATOR_BONES, Volume};
use rayemb::embed::Weights;
use rayemb::geom::{Detector, TemplateGrid, mtre};
use rayemb::image::Image;
use rayemb::prepared::PreparedCt;
use rayemb::{Hypothesis, RayembError, Registration, RegistrationConfig};
use rayemb_dev::eval_dev::EvalDev;

fn weights(name: &str) -> Weights {
    let path = rayemb_dev::repo_root().join("weights").join(name);
    Weights::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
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
        let (err, err_pnp) = (
            mtre(&landmarks, &truth, &r.estimate.pose).unwrap(),
            mtre(&landmarks, &truth, &r.estimate.pnp.pose).unwrap(),
        );
        eprintln!("{}: mTRE {err:.2} mm (PnP {err_pnp:.2} mm, {} inliers)", case.name, r.estimate.pnp.num_inliers);
        assert!(err < 2.0, "{}: mTRE {err:.2} mm after refinement (PnP {err_pnp:.2} mm)", case.name);
        assert!(err_pnp < 100.0, "{}: PnP mTRE {err_pnp:.2} mm", case.name);
        assert_eq!(r.landmarks.len(), 600);
        assert!(r.estimate.pnp.num_inliers >= 100, "{}: {} PnP inliers", case.name, r.estimate.pnp.num_inliers);
        assert!(r.estimate.refinement.is_some() && r.timings.refine_ms > 0.0);
    }

    // Same inputs and seed, same pose.
    let case = set.load(0).unwrap();
    let (a, b) = (reg.register(&case.image).unwrap(), reg.register(&case.image).unwrap());
    assert_eq!(a.estimate.pose, b.estimate.pose);

    // Bad X-rays are errors that name the problem.
    let small = Image::new(64, 64, vec![0.5; 64 * 64]).unwrap();
    let e = reg.register(&small).unwrap_err();
    assert!(matches!(&e, RayembError::XraySize { got: [64, 64], .. }), "{e}");
    let mut data = case.image.data().to_vec();
    data[300] = f32::NAN;
    let nan = Image::new(case.image.height(), case.image.width(), data).unwrap();
    let e = reg.register(&nan).unwrap_err();
    assert!(e.to_string().contains("pixel 300"), "{e}");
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
    let w = weights("phantoms.safetensors");
    let prepared = rayemb::prepared::PreparedCt::new(&w, phantom.hu(), &phantom.bone_mask(), &det, &config).unwrap();
    let reg = Registration::from_prepared(w.clone(), prepared.clone(), &det, config.clone()).unwrap();
    let r = reg.register(&xray).unwrap();
    let check = rayemb::landmarks::sample_points(&phantom.bone_mask(), 100, 7).unwrap();
    let (err, err_pnp) =
        (mtre(&check, &truth, &r.estimate.pose).unwrap(), mtre(&check, &truth, &r.estimate.pnp.pose).unwrap());
    eprintln!("phantom: mTRE {err:.2} mm (PnP {err_pnp:.2} mm, {} inliers)", r.estimate.pnp.num_inliers);
    assert!(err < 1.0, "mTRE {err:.2} mm after refinement (PnP {err_pnp:.2} mm)");
    assert!(err < err_pnp, "refinement made it worse: {err_pnp:.2} -> {err:.2} mm");
    assert!(
        r.estimate.agreement > 0.5 && r.warnings.is_empty(),
        "agreement {}, {:?}",
        r.estimate.agreement,
        r.warnings
    );

    // The second hypothesis is solved from the first one's outliers only, and the pose is the
    // one of the two that agrees better with the X-ray.
    if let Some(second) = &r.estimate.second_pnp {
        assert_eq!(second.weights.len(), r.landmarks.len());
        assert!((0..r.landmarks.len()).all(|i| !(r.estimate.pnp.is_inlier(i) && second.is_inlier(i))));
    }
    let mut single = config.clone().with_second_hypothesis(false);
    // Confidence thresholds no similarity reaches flag the result, and only with them.
    single.low_similarity = Some(1.01);
    single.flat_similarity = Some(1.0);
    single.alignment_check = Some(rayemb::AlignmentCheck { min_tiles: 100_000, ..Default::default() });
    let one = Registration::from_prepared(w.clone(), prepared.clone(), &det, single).unwrap().register(&xray).unwrap();
    assert!(one.estimate.second_pnp.is_none() && one.estimate.hypothesis == Hypothesis::First);
    assert!(
        matches!(
            one.warnings[..],
            [
                rayemb::Warning::LowSimilarity { threshold: 1.01, .. },
                rayemb::Warning::FlatSimilarity { threshold: 1.0, drop },
                rayemb::Warning::Misaligned { min_tiles: 100_000, aligned, tiles, .. },
            ] if drop > RegistrationConfig::default().flat_similarity.unwrap() && aligned == tiles && tiles > 0
        ),
        "{:?}",
        one.warnings
    );
    assert_eq!(one.estimate.pnp.pose, r.estimate.pnp.pose);
    // The first start's refinement is the same, so the pose kept scores at least as high.
    let similarity = |r: &rayemb::RegistrationResult| r.estimate.refinement.as_ref().map_or(f64::NAN, |f| f.similarity);
    assert!(similarity(&r) >= similarity(&one), "{} < {}", similarity(&r), similarity(&one));

    // The phantom is 880 mm from the source; a bone depth prior of at most half the 1020 mm
    // source-to-detector distance leaves the solver no pose there: an error, or a pose within it.
    let near = config.with_bone_depth(Some([0.0, 0.5])).without_refinement();
    let reg = Registration::from_prepared(w, prepared, &det, near).unwrap();
    match reg.register(&xray) {
        Err(RayembError::Pnp(rayemb::pnp::PnpError::OutsideDepthRange { near_mm, far_mm, .. })) => {
            assert_eq!((near_mm, far_mm), (0.0, 510.0));
        }
        Ok(r) => {
            let points: Vec<_> = r.landmarks.iter().map(|l| reg.points()[l.point].coords).collect();
            let centroid = points.iter().sum::<rayemb::pnp::nalgebra::Vector3<f64>>() / points.len() as f64;
            let depth = r.estimate.pose.apply(&centroid.into()).z;
            assert!((0.0..=510.0).contains(&depth), "the PnP pose puts the bone {depth:.0} mm deep");
        }
        Err(e) => panic!("{e}"),
    }
}

#[test]
fn correspondences_from_two_poses_register_to_the_one_the_xray_shows() {
    // Correspondences from elsewhere (fiducials, the Fixed Landmark network): 12 consistent with
    // a wrong pose, 8 with the X-ray's. The first consensus is the wrong pose's; the second
    // hypothesis, solved from its outliers, is the X-ray's, and the refinement scores it higher.
    use rayemb::drr::{HuConversion, Renderer, Siddon};
    use rayemb::geom::{CArmPose, Camera};
    let phantom = Phantom::builder().build().unwrap();
    let density = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(phantom.hu()).unwrap();
    let det = Detector::square(128, 300.0, 1020.0).unwrap();
    let truth = CArmPose::new(0.2, -0.1, 0.0, 880.0, density.center()).world_to_camera();
    let decoy = CArmPose::new(0.75, 0.2, 0.0, 880.0, density.center()).world_to_camera();
    let xray = rayemb::Xray::new(Siddon::default().render(&density, &Camera::new(det, truth)).unwrap());
    let config = RegistrationConfig::default().with_templates(TemplateGrid::default().with_steps(2, 2)).with_points(60);
    let w = weights("phantoms.safetensors");
    let prepared = rayemb::prepared::PreparedCt::new(&w, phantom.hu(), &phantom.bone_mask(), &det, &config).unwrap();
    let reg = Registration::from_prepared(w.clone(), prepared.clone(), &det, config.clone()).unwrap();
    let points: Vec<_> = reg.points()[..20].to_vec();
    let pixels: Vec<_> = points
        .iter()
        .enumerate()
        .map(|(i, p)| Camera::new(det, if i < 12 { decoy } else { truth }).project(p).unwrap())
        .collect();
    let scores = [1.0; 20];
    let found = reg.register_correspondences(&xray, &points, &pixels, &scores).unwrap();
    assert!((0..12).all(|i| found.pnp.is_inlier(i)) && (12..20).all(|i| !found.pnp.is_inlier(i)));
    let second = found.second_pnp.as_ref().expect("a second solve on the 8 outliers");
    assert!((12..20).all(|i| second.is_inlier(i)));
    let check = rayemb::landmarks::sample_points(&phantom.bone_mask(), 100, 7).unwrap();
    let err = mtre(&check, &truth, &found.pose).unwrap();
    assert_eq!(found.hypothesis, Hypothesis::Second, "mTRE {err:.2} mm");
    // The benchmarks' success threshold. What is left is depth along the beam, where the
    // similarity is nearly flat and the last bits of the DRRs' rounding decide where the
    // optimiser stops: 0.4, 1.2, 1.3 and 1.8 mm here with four roundings of the ray marcher's
    // sums, against the decoy's 31 degrees.
    assert!(err < 2.0, "mTRE {err:.2} mm");
    // The same correspondences registered under another config.
    let with = |config: RegistrationConfig, pixels: &[rayemb::geom::nalgebra::Point2<f64>]| {
        Registration::from_prepared(w.clone(), prepared.clone(), &det, config)
            .unwrap()
            .register_correspondences(&xray, &points, pixels, &scores)
            .unwrap()
    };
    // Both starts refined through every level choose the same one, and its refinement is the
    // same computation as the pruned run's: the same bits.
    let full = with(config.clone().with_prune_hypotheses(false), &pixels);
    assert_eq!((full.hypothesis, full.pose), (found.hypothesis, found.pose));
    // Unpruned, both starts ran the finest level; pruned, one did unless both ended in one basin.
    assert_eq!(full.finest_level_starts, 2);
    assert!((1..=2).contains(&found.finest_level_starts), "{}", found.finest_level_starts);
    // Without the restart, one start runs the finest level whatever the basins; with it, the
    // start not finished ran it all the same, so both runs agree with each other when the
    // starts parted.
    let once = with(config.clone().with_restart_in_basin(false), &pixels);
    assert_eq!(once.finest_level_starts, 1);
    if found.finest_level_starts == 1 {
        assert_eq!((once.hypothesis, once.pose), (found.hypothesis, found.pose));
    }
    // Two starts in one basin: eight landmarks a few pixels off the truth's projections, a
    // consensus of their own near the truth.
    let near: Vec<_> = points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let x = Camera::new(det, truth).project(p).unwrap();
            if i < 12 { x } else { rayemb::geom::nalgebra::Point2::new(x.x + 12.0, x.y) }
        })
        .collect();
    let both = reg.register_correspondences(&xray, &points, &near, &scores).unwrap();
    assert!(both.second_pnp.is_some());
    assert_eq!(both.finest_level_starts, 2, "the starts should end the coarse levels in one basin");
    let restart = both.refinement.as_ref().map(|r| r.similarity);
    let once = with(config.clone().with_restart_in_basin(false), &near);
    assert_eq!(once.finest_level_starts, 1);
    // The restart keeps the better of the two finest levels: never below the one run alone.
    let alone = once.refinement.as_ref().map(|r| r.similarity);
    assert!(restart >= alone, "{restart:?} < {alone:?}");
    // Without the second hypothesis the refinement starts from the wrong pose's consensus only
    // (on this simple phantom it may still get close), and scores no higher than the kept pose.
    let single = config.with_second_hypothesis(false);
    let reg = Registration::from_prepared(w, prepared, &det, single).unwrap();
    let one = reg.register_correspondences(&xray, &points, &pixels, &scores).unwrap();
    assert!(one.second_pnp.is_none() && one.hypothesis == Hypothesis::First && one.pnp.pose == found.pnp.pose);
    assert_eq!(one.finest_level_starts, 1);
    let similarity = |e: &rayemb::PoseEstimate| e.refinement.as_ref().map_or(f64::NAN, |r| r.similarity);
    assert!(similarity(&found) > similarity(&one), "{} <= {}", similarity(&found), similarity(&one));
    // Correspondences it cannot use are errors, not panics.
    assert!(reg.register_correspondences(&xray, &points[..3], &pixels[..3], &scores[..3]).is_err());
    assert!(reg.register_correspondences(&xray, &points, &pixels[..19], &scores).is_err());
}

#[test]
fn a_c_arm_style_xray_registers_like_its_line_integrals() {
    // The same view as a C-arm delivers it: 4x the pixels, raw intensities with noise, a
    // circular collimator (no photons outside); and the 256 px line integrals it came from.
    use rayemb::Xray;
    use rayemb::drr::{HuConversion, Renderer, Siddon};
    use rayemb::geom::{CArmPose, Camera};
    use rayemb::image::{FieldOfView, IntensityModel};
    let phantom = Phantom::builder().build().unwrap();
    let density = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(phantom.hu()).unwrap();
    let small = Detector::square(256, 300.0, 1020.0).unwrap();
    let large = small.rescaled(1024, 1024).unwrap();
    let truth = CArmPose::new(-0.3, 0.15, -0.05, 870.0, density.center()).world_to_camera();
    let lines = Siddon::default().render(&density, &Camera::new(large, truth)).unwrap();
    let scale = 4.0 / lines.max();
    let fov = FieldOfView::circle(512.0, 512.0, 470.0);
    let inside = fov.weights(1024, 1024).unwrap();
    let mut state = 0x9e3779b97f4a7c15u64;
    let raw: Vec<f32> = lines
        .data()
        .iter()
        .zip(inside.data())
        .map(|(x, w)| {
            // A 1 % multiplicative noise from a small deterministic generator.
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let noise = 1.0 + 0.01 * ((state >> 11) as f64 / (1u64 << 53) as f64 - 0.5) as f32;
            if *w < 0.5 { 0.0 } else { 60000.0 * (-x * scale).exp() * noise }
        })
        .collect();
    let raw = rayemb::image::Image::new(1024, 1024, raw).unwrap();
    let config =
        RegistrationConfig::default().with_templates(TemplateGrid::default().with_steps(6, 6)).with_points(1000);
    let check = rayemb::landmarks::sample_points(&phantom.bone_mask(), 100, 7).unwrap();

    let reg_large =
        Registration::new(weights("phantoms.safetensors"), phantom.hu(), &phantom.bone_mask(), &large, config.clone())
            .unwrap();
    assert_eq!(reg_large.working_detector().width(), 256);
    let xray = Xray::new(raw.clone()).with_intensity(IntensityModel::Raw { air_level: None }).with_fov(fov.clone());
    let r = reg_large.register_xray(&xray).unwrap();
    let err = mtre(&check, &truth, &r.estimate.pose).unwrap();
    eprintln!("C-arm style: mTRE {err:.2} mm, agreement {:.2}, {:?}", r.estimate.agreement, r.timings);
    assert!(err < 1.0, "mTRE {err:.2} mm");
    assert!(
        r.estimate.agreement > 0.5 && r.warnings.is_empty(),
        "agreement {}, {:?}",
        r.estimate.agreement,
        r.warnings
    );
    // Landmarks come back in the 1024 px frame, inside the collimator.
    assert!(r.landmarks.iter().all(|l| (l.pixel.x - 512.0).hypot(l.pixel.y - 512.0) < 470.0 + 4.0));

    // Weights trained with the nearest pixel inside outside the collimator
    // (`EncoderConfig::outside_fov`) are shown the X-ray filled so: other landmarks, still
    // inside the collimator.
    let mut nearest = weights("phantoms.safetensors");
    nearest.encoder = nearest.encoder.with_outside_fov(rayemb::image::OutsideFov::Nearest);
    let reg_nearest = Registration::new(nearest, phantom.hu(), &phantom.bone_mask(), &large, config.clone()).unwrap();
    let n = reg_nearest.register_xray(&xray).unwrap();
    let pixels =
        |r: &rayemb::RegistrationResult| r.landmarks.iter().map(|l| (l.pixel.x, l.pixel.y)).collect::<Vec<_>>();
    assert_ne!(pixels(&n), pixels(&r));
    assert!(n.landmarks.iter().all(|l| (l.pixel.x - 512.0).hypot(l.pixel.y - 512.0) < 470.0 + 4.0));

    // The same raw image given as line integrals: bone dark, and the result says so. (The
    // refinement maximises NCC and can find a wrong pose that correlates, 0.82 here, so the
    // landmarks' disagreement is what gives it away.)
    let wrong = reg_large.register_xray(&Xray::new(raw).with_fov(fov));
    if let Ok(w) = wrong {
        eprintln!("raw as line integrals: agreement {:.2}, {:?}", w.estimate.agreement, w.warnings);
        assert!(w.warnings.iter().any(|w| w.to_string().contains("intensity model")), "{:?}", w.warnings);
    }
}

#[test]
fn bad_registration_settings_are_errors_before_any_rendering() {
    let phantom = Phantom::builder().dims([32, 32, 32]).build().unwrap();
    let ct = phantom.hu();
    let det = Detector::square(64, 300.0, 1020.0).unwrap();
    let w = weights("phantoms.safetensors");
    let too_few = RegistrationConfig::default().with_points(3);
    let e = Registration::new(w.clone(), ct, &phantom.bone_mask(), &det, too_few).unwrap_err();
    assert!(
        matches!(&e, RayembError::Config { what: "points", reason } if reason.contains("at least 4 points")),
        "{e}"
    );
    let bad_bone = RegistrationConfig::default().with_bone_multiplier(f32::NAN);
    let e = Registration::new(w.clone(), ct, &phantom.bone_mask(), &det, bad_bone).unwrap_err();
    assert!(matches!(&e, RayembError::Config { what: "bone_multiplier", .. }), "{e}");
    let tiny = RegistrationConfig::default().with_working_size(8);
    let e = Registration::new(w.clone(), ct, &phantom.bone_mask(), &det, tiny).unwrap_err();
    assert!(matches!(&e, RayembError::Config { what: "working_size", .. }), "{e}");
    let bad_pnp = RegistrationConfig::default().with_pnp(rayemb::pnp::PnpConfig::default().with_confidence(1.5));
    let e = Registration::new(w.clone(), ct, &phantom.bone_mask(), &det, bad_pnp).unwrap_err();
    assert!(matches!(e, RayembError::Pnp(_)), "{e}");
    let no_depth = RegistrationConfig::default().with_bone_depth(Some([0.5, f64::NAN]));
    let e = Registration::new(w.clone(), ct, &phantom.bone_mask(), &det, no_depth).unwrap_err();
    assert!(matches!(&e, RayembError::Config { what: "bone_depth", .. }), "{e}");
    let apart = RegistrationConfig::default()
        .with_bone_depth(Some([0.0, 0.5]))
        .with_pnp(rayemb::pnp::PnpConfig::default().with_depth_range_mm(Some([600.0, 2000.0])));
    let e = Registration::new(w.clone(), ct, &phantom.bone_mask(), &det, apart).unwrap_err();
    assert!(matches!(&e, RayembError::Config { what: "bone_depth", reason } if reason.contains("overlap")), "{e}");
    for (search, what) in [
        (rayemb::SearchStarts { starts: 0, ..Default::default() }, "search_starts.starts"),
        (rayemb::SearchStarts { in_plane: vec![0.1, f64::INFINITY], ..Default::default() }, "search_starts.in_plane"),
        (rayemb::SearchStarts { in_plane: Vec::new(), ..Default::default() }, "search_starts.in_plane"),
    ] {
        let bad = RegistrationConfig::default().with_search_starts(Some(search));
        let e = Registration::new(w.clone(), ct, &phantom.bone_mask(), &det, bad).unwrap_err();
        assert!(matches!(&e, RayembError::Config { what: w, .. } if *w == what), "{e}");
    }
    for (check, what) in [
        (rayemb::AlignmentCheck { min_aligned: 1.5, ..Default::default() }, "alignment_check.min_aligned"),
        (rayemb::AlignmentCheck { min_tiles: 0, ..Default::default() }, "alignment_check.min_tiles"),
    ] {
        let bad = RegistrationConfig::default().with_alignment_check(Some(check));
        let e = Registration::new(w.clone(), ct, &phantom.bone_mask(), &det, bad).unwrap_err();
        assert!(matches!(&e, RayembError::Config { what: w, .. } if *w == what), "{e}");
    }
    let tiles = rayemb::refine::TileAlignment { reach: f64::NAN, ..Default::default() };
    let bad = RegistrationConfig::default()
        .with_alignment_check(Some(rayemb::AlignmentCheck { tiles, ..Default::default() }));
    let e = Registration::new(w.clone(), ct, &phantom.bone_mask(), &det, bad).unwrap_err();
    assert!(e.to_string().contains("tile alignment's reach"), "{e}");
    let coarse = rayemb::refine::PoseSearch { size: 2, ..Default::default() };
    let bad = RegistrationConfig::default()
        .with_search_starts(Some(rayemb::SearchStarts { search: coarse, ..Default::default() }));
    let e = Registration::new(w.clone(), ct, &phantom.bone_mask(), &det, bad).unwrap_err();
    assert!(e.to_string().contains("pose search size"), "{e}");
    let nothing = Mask::from_labels(phantom.labels(), &[]);
    let e = Registration::new(w, ct, &nothing, &det, RegistrationConfig::default()).unwrap_err();
    assert!(matches!(&e, RayembError::EmptyMask), "{e}");
}

/// Navigation software keeps one `Registration` per CT and calls it from several threads.
#[test]
fn a_registration_and_a_prepared_ct_can_be_shared_across_threads() {
    fn shared<T: Send + Sync>() {}
    shared::<Registration>();
    shared::<PreparedCt>();
}

/// A preparation tells its callback of every template rendered and embedded and of the
/// refinement volumes, each stage reaching its total, and succeeds when not cancelled.
#[test]
fn a_preparation_reports_its_progress_to_the_end() {
    use rayemb::progress::{PrepareStage, Progress};
    use std::sync::Mutex;
    let phantom = Phantom::builder().dims([48, 48, 48]).build().unwrap();
    let config =
        RegistrationConfig::default().with_templates(TemplateGrid::default().with_steps(3, 3)).with_points(200);
    let det = Detector::square(128, 300.0, 1020.0).unwrap();
    let seen = Mutex::new(Vec::new());
    let watch = |p: Progress| {
        seen.lock().unwrap().push(p);
        std::ops::ControlFlow::Continue(())
    };
    let reg = Registration::new_with_progress(
        weights("phantoms.safetensors"),
        phantom.hu(),
        &phantom.bone_mask(),
        &det,
        config,
        &watch,
    );
    assert!(reg.is_ok(), "{:?}", reg.err());
    let seen = seen.into_inner().unwrap();
    let last = |stage| seen.iter().filter(|p| p.stage == stage).map(|p| (p.done, p.total)).max();
    assert_eq!(last(PrepareStage::RenderingTemplates), Some((9, 9)));
    assert_eq!(last(PrepareStage::EmbeddingTemplates), Some((9, 9)));
    assert_eq!(last(PrepareStage::RefinementVolumes), Some((1, 1)));
    assert_eq!(seen.iter().filter(|p| p.stage == PrepareStage::RenderingTemplates).count(), 9);
}

/// The phantom seen near the grid's view at LAO 22.5 degrees, rolled 5 degrees, 20 mm across the
/// beam, on a 128 px detector, and the phantom prepared on a 5 x 3 template grid with 60 points:
/// the scene of the tests of the pose search.
struct SearchScene {
    phantom: Phantom,
    density: Volume<f32>,
    det: Detector,
    truth: rayemb::geom::Pose,
    xray: rayemb::Xray,
    config: RegistrationConfig,
    weights: Weights,
    prepared: PreparedCt,
}

fn search_scene() -> SearchScene {
    use rayemb::drr::{HuConversion, Renderer, Siddon};
    use rayemb::geom::{CArmPose, Camera};
    fn ok<T, E: std::fmt::Display>(r: Result<T, E>) -> T {
        r.unwrap_or_else(|e| panic!("the search scene: {e}"))
    }
    let phantom = ok(Phantom::builder().build());
    let density = ok(HuConversion::diffdrr().with_bone_multiplier(2.0).apply(phantom.hu()));
    let det = ok(Detector::square(128, 300.0, 1020.0));
    let truth = CArmPose::new(0.37, 0.03, 0.09, 880.0, density.center() + nalgebra::Vector3::new(20.0, 0.0, 0.0))
        .world_to_camera();
    let xray = rayemb::Xray::new(ok(Siddon::default().render(&density, &Camera::new(det, truth))));
    let config = RegistrationConfig::default().with_templates(TemplateGrid::default().with_steps(5, 3)).with_points(60);
    let weights = weights("phantoms.safetensors");
    let prepared = ok(PreparedCt::new(&weights, phantom.hu(), &phantom.bone_mask(), &det, &config));
    SearchScene { phantom, density, det, truth, xray, config, weights, prepared }
}

#[test]
fn a_pose_search_rescues_a_start_that_correspondences_put_far_off() {
    // Every correspondence is consistent with a decoy 50 degrees off the X-ray's view (lost
    // landmarks that agree with each other): PnP, and both of its hypotheses, start there. The
    // search over the template grid's poses (`search_starts`) finds the X-ray's.
    use rayemb::SearchStarts;
    use rayemb::geom::{CArmPose, Camera};
    let SearchScene { phantom, density, det, truth, xray, config, weights: w, prepared } = search_scene();
    let decoy = CArmPose::new(-0.5, 0.38, -0.25, 760.0, density.center() + nalgebra::Vector3::new(-40.0, 30.0, 0.0))
        .world_to_camera();
    let points: Vec<_> = prepared.points()[..20].to_vec();
    let pixels: Vec<_> = points.iter().map(|p| Camera::new(det, decoy).project(p).unwrap()).collect();
    let check = rayemb::landmarks::sample_points(&phantom.bone_mask(), 100, 7).unwrap();
    let register = |config: RegistrationConfig| {
        let reg = Registration::from_prepared(w.clone(), prepared.clone(), &det, config).unwrap();
        let found = reg.register_correspondences(&xray, &points, &pixels, &[1.0; 20]).unwrap();
        let err = mtre(&check, &truth, &found.pose).unwrap();
        eprintln!(
            "{:?}: mTRE {err:.2} mm, drop {:?}, {:?}",
            found.hypothesis,
            found.refinement.as_ref().map(|r| r.check_drop),
            found.alignment
        );
        (found, err)
    };
    let (lost, lost_err) = register(config.clone().with_search_starts(None));
    assert!(lost_err > 10.0 && lost.hypothesis != Hypothesis::Search, "mTRE {lost_err:.2} mm");
    let always = SearchStarts { only_when_flat: false, ..SearchStarts::default() };
    let (found, err) = register(config.clone().with_search_starts(Some(always)));
    assert_eq!(found.hypothesis, Hypothesis::Search, "mTRE {err:.2} mm");
    assert!(err < 2.0, "mTRE {err:.2} mm");
    // The tile check (on by default) flags the decoy's pose and passes the rescued one.
    let check = config.alignment_check.unwrap();
    let (at_decoy, at_truth) = (lost.alignment.unwrap(), found.alignment.unwrap());
    assert!(check.flags(&at_decoy) && !check.flags(&at_truth), "{at_decoy:?} {at_truth:?}");
    assert!(at_truth.tiles >= check.min_tiles && at_truth.fraction() >= 0.8, "{at_truth:?}");
    assert!(found.finest_level_starts > lost.finest_level_starts);
    // The default rule (on by default) searches only when the pose from the correspondences
    // sits on a flat peak, and then keeps a search start only on a sharp one.
    let flat = lost.refinement.as_ref().unwrap().check_drop < config.flat_similarity.unwrap();
    assert_eq!(config.search_starts, Some(SearchStarts::default()));
    let (when_flat, err) = register(config.clone());
    assert_eq!(when_flat.hypothesis == Hypothesis::Search, flat, "mTRE {err:.2} mm");
    if flat {
        assert!(err < 2.0 && when_flat.refinement.as_ref().unwrap().check_drop >= 0.03, "mTRE {err:.2} mm");
    } else {
        assert_eq!(when_flat.pose, lost.pose);
    }
    // Without the flatness check nothing calls the decoy's pose a failure but the tile check:
    // the search runs from it only with `when_misaligned` (the default), and then keeps a start
    // the check passes.
    let mut unflagged = config.clone();
    unflagged.flat_similarity = None;
    let only_flat = SearchStarts { when_misaligned: false, ..SearchStarts::default() };
    let (kept, _) = register(unflagged.clone().with_search_starts(Some(only_flat)));
    assert_eq!(kept.pose, lost.pose);
    let (rescued, err) = register(unflagged);
    assert_eq!(rescued.hypothesis, Hypothesis::Search, "mTRE {err:.2} mm");
    assert!(err < 2.0 && !check.flags(&rescued.alignment.unwrap()), "mTRE {err:.2} mm, {:?}", rescued.alignment);
}

#[test]
fn mirrored_correspondences_register_where_the_x_ray_can_judge_the_pose() {
    // Correspondences mirrored left to right (what a wrong x-flip gives, or landmarks that fit
    // a mirror by chance): PnP explains them better behind the source than in front. Without
    // the pose search that is an error naming the mirror; with it (the default) registration
    // goes on from the best pose in front, and the search finds the X-ray's pose, which the tile
    // check passes.
    use rayemb::geom::Camera;
    use rayemb::pnp::PnpError;
    let SearchScene { phantom, det, truth, xray, config, weights: w, prepared, .. } = search_scene();
    let points: Vec<_> = prepared.points()[..40].to_vec();
    let width = det.width() as f64;
    let pixels: Vec<_> = points
        .iter()
        .map(|p| {
            let px = Camera::new(det, truth).project(p).unwrap();
            nalgebra::Point2::new(width - px.x, px.y)
        })
        .collect();
    let register = |config: RegistrationConfig| {
        let reg = Registration::from_prepared(w.clone(), prepared.clone(), &det, config).unwrap();
        reg.register_correspondences(&xray, &points, &pixels, &[1.0; 40])
    };
    let without_search = register(config.clone().with_search_starts(None));
    assert!(
        matches!(without_search, Err(rayemb::RayembError::Pnp(PnpError::BehindCamera { .. }))),
        "{without_search:?}"
    );
    let found = register(config.clone()).unwrap();
    let check = rayemb::landmarks::sample_points(&phantom.bone_mask(), 100, 7).unwrap();
    let err = mtre(&check, &truth, &found.pose).unwrap();
    assert_eq!(found.hypothesis, Hypothesis::Search, "mTRE {err:.2} mm");
    assert!(err < 2.0, "mTRE {err:.2} mm");
    assert!(!config.alignment_check.unwrap().flags(&found.alignment.unwrap()), "{:?}", found.alignment);
}
