//! Outlier rejection ([`OutlierRejection`]): a phantom X-ray with a K-wire drawn over it, which
//! the CT does not hold, registers as well as the X-ray without it.
#![allow(clippy::unwrap_used, clippy::expect_used)] // helpers outside #[test] functions

use rayemb_drr::{Phantom, Renderer, Siddon, Volume};
use rayemb_geom::nalgebra::Vector6;
use rayemb_geom::{CArmPose, Camera, Detector};
use rayemb_image::Image;
use rayemb_refine::{Level, OutlierRejection, RefineConfig, Refiner, perturb};

fn phantom() -> Volume<f32> {
    Phantom::builder()
        .seed(3)
        .dims([48, 48, 48])
        .build()
        .and_then(|p| p.attenuation())
        .unwrap_or_else(|e| panic!("{e}"))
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
    let truth = Camera::new(
        Detector::square(64, 300.0, 1020.0).unwrap_or_else(|e| panic!("{e}")),
        CArmPose::new(0.2, 0.1, 0.0, 850.0, mu.center()).world_to_camera(),
    );
    let clean = Siddon::default().render(&mu, &truth).unwrap_or_else(|e| panic!("{e}"));
    let wired = with_wires(&clean, 3.0);
    let levels = vec![Level::new(2, [1, 1, 1], 2.0, 40).unwrap(), Level::new(1, [1, 1, 1], 1.5, 40).unwrap()];
    let plain = RefineConfig::default().with_levels(levels).and_then(|c| c.with_learning_rates(7e-3, 1.0)).unwrap();
    let robust = plain.clone().with_outlier_rejection(Some(OutlierRejection::default())).unwrap();
    let (plain, robust) = (Refiner::new(&mu, plain).unwrap(), Refiner::new(&mu, robust).unwrap());
    let err =
        |r: &Refiner, x: &Image, start: &Camera| r.refine(x, start).unwrap().pose.distance(truth.world_to_camera()).1;
    for xi in [Vector6::new(5.0, -4.0, 8.0, 0.03, -0.02, 0.02), Vector6::new(-4.0, 5.0, -6.0, -0.02, 0.03, -0.01)] {
        let p0 = truth.world_to_camera();
        let start = truth.with_pose(perturb(p0, &p0.apply(&mu.center()), &xi));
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
