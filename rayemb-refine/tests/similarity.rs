//! The refinement's similarity under a smooth fog: a phantom X-ray with scatter added the way a
//! kernel model adds it (transmission plus a heavily blurred share of itself, then the log) is
//! refined from perturbed starts with the old default similarity (0.5 global + 0.5 patch NCC)
//! and with [`Similarity::with_gradient`]; and [`Refinement::check_similarity`], the old
//! similarity at the found pose whatever the objective, and [`Refinement::check_drop`], how
//! sharply it peaks there.

mod common;

use common::{phantom, start};
use rayemb_drr::{Renderer, Siddon, Volume};
use rayemb_geom::Camera;
use rayemb_geom::nalgebra::Vector6;
use rayemb_image::Image;
use rayemb_refine::{Level, RefineConfig, Refiner, Similarity};

fn truth(mu: &Volume<f32>) -> Camera {
    common::truth(mu, 64)
}

/// Line integrals `-ln(T + S)`: `T = exp(-L)` and a scatter `S` that is `spr` times `T`'s mean,
/// spread by a Gaussian of a quarter of the image.
fn fogged(lines: &Image, spr: f32) -> Image {
    let t: Vec<f32> = lines.data().iter().map(|l| (-l).exp()).collect();
    let (h, w) = (lines.height(), lines.width());
    let spread = rayemb_image::gaussian_blur(&t, h, w, w as f32 / 4.0);
    let mean_t = t.iter().sum::<f32>() / t.len() as f32;
    let mean_s = spread.iter().sum::<f32>() / spread.len() as f32;
    let data = t.iter().zip(&spread).map(|(t, s)| -(t + spr * mean_t / mean_s * s).ln()).collect();
    Image::new(h, w, data).unwrap_or_else(|e| panic!("{e}"))
}

fn config(similarity: Similarity) -> RefineConfig {
    let levels = vec![
        Level::new(2, [1, 1, 1], 2.0, 40).unwrap_or_else(|e| panic!("{e}")),
        Level::new(1, [1, 1, 1], 1.5, 40).unwrap_or_else(|e| panic!("{e}")),
    ];
    common::config(levels).with_similarity(similarity)
}

/// Median translation error (mm) of refinements of `xray` from four perturbed starts (5-10 mm,
/// 1-2 degrees).
fn median_error(refiner: &Refiner, mu: &Volume<f32>, xray: &Image) -> f64 {
    let truth = truth(mu);
    let p0 = truth.world_to_camera();
    // Translation (mm) then rotation (rad), camera frame.
    let starts = [
        Vector6::new(5.0, -4.0, 8.0, 0.03, -0.02, 0.02),
        Vector6::new(-4.0, 5.0, -6.0, -0.02, 0.03, -0.01),
        Vector6::new(4.0, 5.0, 10.0, 0.02, 0.02, 0.03),
        Vector6::new(-5.0, -4.0, -8.0, -0.03, -0.02, 0.01),
    ];
    let mut errors: Vec<f64> = starts
        .iter()
        .map(|xi| {
            let start = start(&truth, mu, xi);
            let found = refiner.refine(xray, &start).unwrap_or_else(|e| panic!("{e}")).pose;
            found.distance(p0).1
        })
        .collect();
    errors.sort_by(f64::total_cmp);
    (errors[1] + errors[2]) / 2.0
}

#[test]
fn gradient_ncc_keeps_the_pose_under_a_fog_that_pulls_the_whole_image_ncc() {
    let mu = phantom();
    let clean = Siddon::default().render(&mu, &truth(&mu)).unwrap_or_else(|e| panic!("{e}"));
    // Measured: clean 0.37 mm; under the fog 18.5 mm with the old similarity and 2.6 mm with
    // gradient NCC. (At SPR 1 neither is pulled, 0.29 and 0.41 mm; at 3, 2.4 and 3.0 mm: on a
    // phantom only a heavy fog moves the whole-image NCC's optimum.)
    let fog = fogged(&clean, 10.0);
    let old = Refiner::new(&mu, config(Similarity::default())).unwrap_or_else(|e| panic!("{e}"));
    let new = Refiner::new(&mu, config(Similarity::with_gradient())).unwrap_or_else(|e| panic!("{e}"));
    let old_clean = median_error(&old, &mu, &clean);
    let (old_fog, new_fog) = (median_error(&old, &mu, &fog), median_error(&new, &mu, &fog));
    eprintln!("clean (old similarity) {old_clean:.2} mm; fog: old {old_fog:.2} mm, with gradient {new_fog:.2} mm");
    assert!(old_clean < 1.0, "the clean X-ray registers: {old_clean:.2} mm");
    assert!(new_fog < 0.5 * old_fog, "with gradient NCC {new_fog:.2} mm, without {old_fog:.2} mm under the fog");
}

#[test]
fn the_check_similarity_is_the_old_similarity_whatever_the_objective() {
    let mu = phantom();
    let truth = truth(&mu);
    let clean = Siddon::default().render(&mu, &truth).unwrap_or_else(|e| panic!("{e}"));
    let start = start(&truth, &mu, &Vector6::new(3.0, -2.0, 5.0, 0.02, 0.0, 0.0));
    let old = Refiner::new(&mu, config(Similarity::default())).unwrap_or_else(|e| panic!("{e}"));
    let r = old.refine(&clean, &start).unwrap_or_else(|e| panic!("{e}"));
    // With the old similarity as the objective, the check is the objective at the pose found.
    assert!((r.check_similarity - r.similarity).abs() < 1e-9, "{} vs {}", r.check_similarity, r.similarity);
    let grad_only = Similarity::default().with_weights(0.0, 0.0, 1.0).unwrap_or_else(|e| panic!("{e}"));
    let new = Refiner::new(&mu, config(grad_only)).unwrap_or_else(|e| panic!("{e}"));
    let g = new.refine(&clean, &start).unwrap_or_else(|e| panic!("{e}"));
    assert!((g.check_similarity - g.similarity).abs() > 1e-3, "{} vs {}", g.check_similarity, g.similarity);
    assert!(g.check_similarity > 0.9, "a good pose scores high on the check: {}", g.check_similarity);
}

/// [`Refinement::check_drop`]: the similarity's peak is sharp at the pose that explains the
/// X-ray and flat at one far off, where the refinement is stopped before it can get anywhere.
#[test]
fn the_check_similarity_drops_around_the_true_pose_more_than_around_a_wrong_one() {
    let mu = phantom();
    let truth = truth(&mu);
    let xray = Siddon::default().render(&mu, &truth).unwrap_or_else(|e| panic!("{e}"));
    let p0 = truth.world_to_camera();
    let near = start(&truth, &mu, &Vector6::new(3.0, -2.0, 5.0, 0.01, 0.0, 0.01));
    let far = start(&truth, &mu, &Vector6::new(25.0, -20.0, 40.0, 0.15, -0.1, 0.2));
    let converged = Refiner::new(&mu, config(Similarity::default()))
        .and_then(|r| r.refine(&xray, &near))
        .unwrap_or_else(|e| panic!("{e}"));
    let one_step =
        RefineConfig::default().with_levels(vec![Level::new(1, [1, 1, 1], 1.5, 1).unwrap_or_else(|e| panic!("{e}"))]);
    let stuck = Refiner::new(&mu, one_step).and_then(|r| r.refine(&xray, &far)).unwrap_or_else(|e| panic!("{e}"));
    assert!(converged.pose.distance(p0).1 < 1.0, "{:?}", converged.pose.distance(p0));
    assert!(stuck.pose.distance(p0).1 > 20.0);
    assert!(
        converged.check_drop > 0.02 && converged.check_drop > 3.0 * stuck.check_drop.max(0.0),
        "drop at the truth {:.4}, far off {:.4}",
        converged.check_drop,
        stuck.check_drop
    );
}
