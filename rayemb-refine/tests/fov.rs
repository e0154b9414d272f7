//! Refinement within a field-of-view mask ([`Refiner::refine_masked`]): a phantom X-ray behind
//! a circular collimator (outside the disc the log-converted image is a huge constant, as a raw
//! X-ray's black border converts) refined from a perturbed start with and without the mask; the
//! values outside the mask having no effect at all; bad masks; and outlier rejection
//! ([`OutlierRejection`]): a phantom X-ray with K-wires drawn over it, which the CT does not hold,
//! registering as well as the X-ray without them.

mod common;

use common::{config, phantom, start, truth};
use rayemb_drr::{Renderer, Siddon, Volume};
use rayemb_geom::nalgebra::Vector6;
use rayemb_geom::{Camera, Pose};
use rayemb_image::Image;
use rayemb_refine::{Level, OutlierRejection, RefineError, Refiner, Sparse};

struct Scene {
    truth: Camera,
    clean: Image,
    collimated: Image,
    fov: Image,
    start: Camera,
}

/// The pixels of a `size x size` image whose centre lies within `radius` px of its centre.
fn disc(size: usize, radius: f64) -> Image {
    let c = size as f64 / 2.0;
    let data = (0..size * size)
        .map(|i| {
            let (r, col) = ((i / size) as f64 + 0.5 - c, (i % size) as f64 + 0.5 - c);
            if r.hypot(col) <= radius { 1.0 } else { 0.0 }
        })
        .collect();
    Image::new(size, size, data).unwrap_or_else(|e| panic!("{e}"))
}

/// `image` with every pixel outside `fov` replaced by `outside(index)`.
fn outside_set(image: &Image, fov: &Image, outside: impl Fn(usize) -> f32) -> Image {
    let data =
        image.data().iter().zip(fov.data()).enumerate().map(|(i, (v, w))| if *w > 0.0 { *v } else { outside(i) });
    Image::new(image.height(), image.width(), data.collect()).unwrap_or_else(|e| panic!("{e}"))
}

/// A `size`-pixel view of the phantom, collimated to a disc of 0.36 of its width, and a start
/// perturbed by `xi` (mm, rad; camera frame, about the phantom's centre).
fn scene(mu: &Volume<f32>, size: usize, xi: Vector6<f64>) -> Scene {
    let truth = truth(mu, size);
    let clean = Siddon::default().render(mu, &truth).unwrap_or_else(|e| panic!("{e}"));
    let fov = disc(size, 0.36 * size as f64);
    let blocked = 10.0 * clean.max();
    let collimated = outside_set(&clean, &fov, |_| blocked);
    let start = start(&truth, mu, &xi);
    Scene { truth, clean, collimated, fov, start }
}

/// The translation error (mm) of `pose`.
fn error_mm(s: &Scene, pose: &Pose) -> f64 {
    pose.distance(s.truth.world_to_camera()).1
}

#[test]
fn masked_refinement_recovers_the_pose_behind_a_collimator() {
    let mu = phantom();
    let levels = vec![Level::new(2, [1, 1, 1], 2.0, 40).unwrap(), Level::new(1, [1, 1, 1], 1.5, 40).unwrap()];
    let refiner = Refiner::new(&mu, config(levels)).unwrap();
    for xi in [Vector6::new(5.0, -4.0, 8.0, 0.03, -0.02, 0.02), Vector6::new(-4.0, 5.0, -6.0, -0.02, 0.03, -0.01)] {
        let s = scene(&mu, 64, xi);
        let start = error_mm(&s, s.start.world_to_camera());
        let masked = error_mm(&s, &refiner.refine_masked(&s.collimated, Some(&s.fov), &s.start).unwrap().pose);
        let clean = error_mm(&s, &refiner.refine(&s.clean, &s.start).unwrap().pose);
        let unmasked = error_mm(&s, &refiner.refine(&s.collimated, &s.start).unwrap().pose);
        println!(
            "start {start:.2} mm: masked, collimated {masked:.2}; unmasked, clean {clean:.2}; unmasked, collimated {unmasked:.2}"
        );
        assert!(start > 8.0, "the start must be off: {start}");
        assert!(masked < 2.0, "{start} -> {masked} mm");
        // As good as the whole un-collimated image, which shows more anatomy (measured: 0.10 and
        // 0.08 mm against 0.28 and 0.55 mm; a little slack for rounding).
        assert!(masked < clean + 0.2, "masked {masked} mm vs clean {clean} mm");
        // Without the mask the collimator's edge drags the pose away (measured: 77 and 95 mm).
        assert!(unmasked > 10.0 && unmasked > 5.0 * masked, "unmasked {unmasked} mm vs masked {masked} mm");
    }
}

#[test]
fn values_outside_the_mask_change_nothing() {
    let mu = phantom();
    let s = scene(&mu, 32, Vector6::new(3.0, -2.0, 4.0, 0.02, 0.0, -0.01));
    // Binning 2 then 1: the mask and the X-ray are binned too.
    let levels = vec![Level::new(2, [1, 1, 1], 2.0, 12).unwrap(), Level::new(1, [1, 1, 1], 2.0, 8).unwrap()];
    for sparse in [None, Some(Sparse { fraction: 0.5, seed: 4 })] {
        let refiner = Refiner::new(&mu, config(levels.clone()).with_sparse(sparse)).unwrap();
        let base = refiner.refine_masked(&s.collimated, Some(&s.fov), &s.start).unwrap();
        for outside in [f32::NAN, f32::INFINITY, -3.0e30, 0.0] {
            let other = outside_set(&s.clean, &s.fov, |i| if i % 3 == 0 { outside } else { (i % 17) as f32 * 1e3 });
            let r = refiner.refine_masked(&other, Some(&s.fov), &s.start).unwrap();
            assert_eq!((r.pose, &r.history), (base.pose, &base.history), "{sparse:?}, outside {outside}");
        }
        // Not vacuous: the refinement moved, and pixels inside do count.
        assert!(base.pose != *s.start.world_to_camera());
        let mut inside = s.collimated.clone();
        inside.data_mut()[16 * 32 + 16] += 1.0;
        assert_ne!(refiner.refine_masked(&inside, Some(&s.fov), &s.start).unwrap().history, base.history);
    }
}

#[test]
fn an_all_ones_mask_is_no_mask() {
    let mu = phantom();
    let s = scene(&mu, 32, Vector6::new(3.0, -2.0, 4.0, 0.02, 0.0, -0.01));
    let ones = Image::new(32, 32, vec![1.0; 32 * 32]).unwrap();
    let levels = vec![Level::new(2, [1, 1, 1], 2.0, 12).unwrap(), Level::new(1, [1, 1, 1], 2.0, 8).unwrap()];
    for sparse in [None, Some(Sparse { fraction: 0.5, seed: 4 })] {
        let refiner = Refiner::new(&mu, config(levels.clone()).with_sparse(sparse)).unwrap();
        let plain = refiner.refine(&s.clean, &s.start).unwrap();
        let masked = refiner.refine_masked(&s.clean, Some(&ones), &s.start).unwrap();
        let (rot, mm) = masked.pose.distance(&plain.pose);
        assert!(rot < 1e-9 && mm < 1e-7, "{sparse:?}: {rot} rad, {mm} mm apart");
        for (a, b) in plain.history.iter().zip(&masked.history) {
            assert!((a - b).abs() < 1e-9, "{sparse:?}: {a} vs {b}");
        }
        assert_eq!(plain.history.len(), masked.history.len());
    }
}

#[test]
fn bad_masks_are_errors() {
    let mu = phantom();
    let s = scene(&mu, 32, Vector6::zeros());
    let levels = vec![Level::new(4, [1, 1, 1], 2.0, 3).unwrap(), Level::new(1, [1, 1, 1], 2.0, 3).unwrap()];
    let refiner = Refiner::new(&mu, config(levels)).unwrap();
    let run = |xray: &Image, fov: &Image| refiner.refine_masked(xray, Some(fov), &s.start);
    let wide = Image::new(32, 64, vec![1.0; 32 * 64]).unwrap();
    assert!(matches!(run(&s.collimated, &wide), Err(RefineError::MaskSize { expected: [32, 32], got: [32, 64] })));
    for bad in [1.01f32, -0.5, f32::NAN] {
        let mut m = s.fov.clone();
        m.data_mut()[40] = bad;
        assert!(matches!(run(&s.collimated, &m), Err(RefineError::InvalidMask { index: 40, .. })), "{bad}");
    }
    // Nothing inside, a handful of pixels, or enough at full size but too few at binning 4
    // (40 px there are 2.5 coarse pixels).
    let few = |k: usize| Image::new(32, 32, (0..32 * 32).map(|i| if i < k { 1.0 } else { 0.0 }).collect()).unwrap();
    assert!(matches!(run(&s.collimated, &few(0)), Err(RefineError::MaskTooSmall { binning: 1, .. })));
    assert!(matches!(run(&s.collimated, &few(10)), Err(RefineError::MaskTooSmall { binning: 1, .. })));
    assert!(matches!(run(&s.clean, &few(40)), Err(RefineError::MaskTooSmall { binning: 4, .. })));
    // Constant inside the mask, whatever lies outside.
    let flat = outside_set(&Image::new(32, 32, vec![0.7; 32 * 32]).unwrap(), &s.fov, |i| i as f32);
    assert!(matches!(run(&flat, &s.fov), Err(RefineError::Constant { .. })));
    assert!(refiner.refine(&flat, &s.start).is_ok()); // unmasked, the image has contrast
    // Non-finite pixels: an error inside the mask, ignored outside.
    let mut nan = s.collimated.clone();
    nan.data_mut()[16 * 32 + 16] = f32::NAN;
    assert!(matches!(run(&nan, &s.fov), Err(RefineError::NonFinite { index, .. }) if index == 16 * 32 + 16));
    assert!(run(&outside_set(&s.clean, &s.fov, |_| f32::NAN), &s.fov).is_ok());
    assert!(matches!(
        refiner.refine(&outside_set(&s.clean, &s.fov, |_| f32::NAN), &s.start),
        Err(RefineError::NonFinite { .. })
    ));
}

/// `clean` with two steel wires across it: bands 2 px wide adding `strength` times the image's
/// maximum (a steel wire's optical depth is several times the body's).
fn with_wires(clean: &Image, strength: f32) -> Image {
    let (h, w) = (clean.height(), clean.width());
    let add = strength * clean.max();
    let data = (0..h * w)
        .map(|i| {
            let (r, c) = ((i / w) as f64, (i % w) as f64);
            let on_a = (r - (0.3 * c + 20.0)).abs() < 1.0;
            let on_b = (c - (-0.5 * r + 50.0)).abs() < 1.0;
            clean.data()[i] + if on_a || on_b { add } else { 0.0 }
        })
        .collect();
    Image::new(h, w, data).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn a_kwire_over_the_xray_registers_as_well_as_without_it() {
    let mu = phantom();
    let truth = truth(&mu, 64);
    let clean = Siddon::default().render(&mu, &truth).unwrap_or_else(|e| panic!("{e}"));
    let wired = with_wires(&clean, 3.0);
    let plain = config(vec![Level::new(2, [1, 1, 1], 2.0, 40).unwrap(), Level::new(1, [1, 1, 1], 1.5, 40).unwrap()]);
    let robust = plain.clone().with_outlier_rejection(Some(OutlierRejection::default()));
    let (plain, robust) = (Refiner::new(&mu, plain).unwrap(), Refiner::new(&mu, robust).unwrap());
    let err =
        |r: &Refiner, x: &Image, start: &Camera| r.refine(x, start).unwrap().pose.distance(truth.world_to_camera()).1;
    for xi in [Vector6::new(5.0, -4.0, 8.0, 0.03, -0.02, 0.02), Vector6::new(-4.0, 5.0, -6.0, -0.02, 0.03, -0.01)] {
        let start = start(&truth, &mu, &xi);
        let (clean_plain, wired_plain, wired_robust, clean_robust) = (
            err(&plain, &clean, &start),
            err(&plain, &wired, &start),
            err(&robust, &wired, &start),
            err(&robust, &clean, &start),
        );
        // Measured: clean 0.28 and 0.54 mm; with the wires 0.87 and 0.82 mm without rejection,
        // 0.30 and 0.37 mm with it; clean with rejection 0.16 and 0.65 mm.
        println!(
            "clean {clean_plain:.2} mm, wired {wired_plain:.2}, wired with rejection {wired_robust:.2}, clean with rejection {clean_robust:.2}"
        );
        assert!(wired_robust < 2.0 && wired_robust < clean_plain + 0.3, "{wired_robust} vs clean {clean_plain}");
        // Without rejection the wires pull the pose (or at least cost accuracy).
        assert!(wired_plain > wired_robust, "{wired_plain} vs {wired_robust}");
        // Rejection costs nothing on the clean X-ray.
        assert!(clean_robust < clean_plain + 0.3, "{clean_robust} vs {clean_plain}");
    }
}

/// The slices `k0..k1` of `mu` (its long axis, world z): a scan shorter than the body.
fn slab(mu: &Volume<f32>, k0: usize, k1: usize) -> Volume<f32> {
    let [nx, ny, _] = mu.dims();
    let data = mu.data()[nx * ny * k0..nx * ny * k1].to_vec();
    let mut affine = *mu.voxel_to_world();
    let shift = affine.fixed_view::<3, 1>(0, 2) * k0 as f64;
    for r in 0..3 {
        affine[(r, 3)] += shift[r];
    }
    Volume::new([nx, ny, k1 - k0], data, affine).unwrap_or_else(|e| panic!("{e}"))
}

/// The body continuing beyond the scan ([`RefineConfig::with_scan_coverage`]): the X-ray is a
/// view of the whole phantom, the CT only its middle slices; left alone, the rows beyond the
/// scan (tissue in the X-ray, air in the DRR) pull the pose, and leaving them out recovers it.
#[test]
fn the_body_beyond_the_scan_does_not_pull_the_pose() {
    let body = phantom();
    let ct = slab(&body, 14, 34);
    let truth = truth(&ct, 64);
    let xray = Siddon::default().render(&body, &truth).unwrap_or_else(|e| panic!("{e}"));
    let levels = || vec![Level::new(2, [1, 1, 1], 2.0, 40).unwrap(), Level::new(1, [1, 1, 1], 1.5, 40).unwrap()];
    let plain = Refiner::new(&ct, config(levels())).unwrap();
    let covered = Refiner::new(&ct, config(levels()).with_scan_coverage(Some(1.0))).unwrap();
    // The scan's own view: what coverage must not cost.
    let scan_only = Siddon::default().render(&ct, &truth).unwrap_or_else(|e| panic!("{e}"));
    let err = |r: &Refiner, x: &Image, s: &Camera| r.refine(x, s).unwrap().pose.distance(truth.world_to_camera()).1;
    for xi in [Vector6::new(5.0, -4.0, 8.0, 0.03, -0.02, 0.02), Vector6::new(-4.0, 5.0, -6.0, -0.02, 0.03, -0.01)] {
        let start = start(&truth, &ct, &xi);
        let (pulled, kept, own, own_covered) = (
            err(&plain, &xray, &start),
            err(&covered, &xray, &start),
            err(&plain, &scan_only, &start),
            err(&covered, &scan_only, &start),
        );
        println!(
            "beyond the scan: {pulled:.2} mm plain, {kept:.2} masked; the scan alone {own:.2} plain, {own_covered:.2} masked"
        );
        assert!(kept < 2.0, "{kept} mm with the coverage mask");
        assert!(pulled > 2.0 * kept, "the body beyond the scan should pull the plain refinement: {pulled} vs {kept}");
        assert!(own_covered < own + 1.0, "{own_covered} vs {own}");
    }
}
