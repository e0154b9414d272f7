//! The scene the refinement's integration tests share: a seeded phantom, its view off the
//! template grid, starts perturbed about its centre, and a refinement config of given levels.
#![allow(dead_code)]

use rayemb_drr::{Phantom, Volume};
use rayemb_geom::nalgebra::Vector6;
use rayemb_geom::{CArmPose, Camera, Detector};
use rayemb_refine::{Level, RefineConfig, perturb};

/// Phantom seed 3 on a 48^3 grid, as attenuation.
pub fn phantom() -> Volume<f32> {
    Phantom::builder()
        .seed(3)
        .dims([48, 48, 48])
        .build()
        .and_then(|p| p.attenuation())
        .unwrap_or_else(|e| panic!("{e}"))
}

/// The true view: a `size`-pixel square detector (300 mm, 1020 mm source-to-detector) at LAO
/// 0.2 rad, CRA 0.1 rad, 850 mm from the source to the phantom's centre.
pub fn truth(mu: &Volume<f32>, size: usize) -> Camera {
    Camera::new(
        Detector::square(size, 300.0, 1020.0).unwrap_or_else(|e| panic!("{e}")),
        CArmPose::new(0.2, 0.1, 0.0, 850.0, mu.center()).world_to_camera(),
    )
}

/// `truth` perturbed by `xi` (translation mm, then rotation rad; camera frame, about the
/// phantom's centre).
pub fn start(truth: &Camera, mu: &Volume<f32>, xi: &Vector6<f64>) -> Camera {
    let p0 = truth.world_to_camera();
    truth.with_pose(perturb(p0, &p0.apply(&mu.center()), xi))
}

/// The default refinement with these levels and the tests' learning rates.
pub fn config(levels: Vec<Level>) -> RefineConfig {
    RefineConfig::default().with_levels(levels).with_learning_rates(7e-3, 1.0)
}
