//! [`Refiner::search`]: the coarse search over candidate poses finds the candidate nearest the
//! truth and the shift across the beam that the candidates leave open, also under a fog and a
//! gain that change every pixel, and inside a field of view.

mod common;

use common::{phantom, start};
use rayemb_drr::{Renderer, Siddon, Volume};
use rayemb_geom::nalgebra::Vector6;
use rayemb_geom::{CArmPose, Camera, Pose};
use rayemb_image::Image;
use rayemb_refine::{Level, PoseSearch, RefineConfig, Refiner};

/// A 7 x 5 grid of C-arm views around the phantom's centre, 0.2 rad apart, the truth's
/// rotation (LAO 0.2, CRA 0.1) among them. (0.1 rad apart, the smooth phantom's 32 px DRRs of
/// neighbouring views correlate with the X-ray within 0.01 of each other.)
fn candidates(mu: &Volume<f32>) -> Vec<Pose> {
    let mut out = Vec::new();
    for i in -3..=3 {
        for j in -2..=2 {
            out.push(
                CArmPose::new(0.2 + 0.2 * f64::from(i), 0.1 + 0.2 * f64::from(j), 0.0, 850.0, mu.center())
                    .world_to_camera(),
            );
        }
    }
    out
}

/// A refinement whose first (the search's) volume is the phantom's own: the default's coarsest
/// volume, 8 x 8 x 4 voxels in one, would leave a 48^3 phantom a few voxels wide.
fn fine() -> RefineConfig {
    RefineConfig::default().with_levels(vec![Level::new(1, [1, 1, 1], 1.0, 10).unwrap_or_else(|e| panic!("{e}"))])
}

/// The truth moved 30 mm right and 20 mm down across the beam.
fn shifted_truth(mu: &Volume<f32>) -> Camera {
    start(&common::truth(mu, 64), mu, &Vector6::new(30.0, 20.0, 0.0, 0.0, 0.0, 0.0))
}

fn search(mu: &Volume<f32>, xray: &Image, fov: Option<&Image>, truth: &Camera) -> (f64, f64) {
    let refiner = Refiner::new(mu, fine()).unwrap_or_else(|e| panic!("{e}"));
    let hits = refiner
        .search(xray, fov, truth.detector(), &candidates(mu), &PoseSearch::default())
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(hits.len(), 35);
    assert!(hits.windows(2).all(|w| w[0].evidence() >= w[1].evidence()));
    assert!(hits.iter().all(|h| h.pixels >= 16 && h.score.abs() <= 1.0));
    let (rot, mm) = hits[0].pose.distance(truth.world_to_camera());
    (rot.to_degrees(), mm)
}

#[test]
fn the_search_finds_the_nearest_candidate_and_the_shift_across_the_beam() {
    let mu = phantom();
    let truth = shifted_truth(&mu);
    let xray = Siddon::default().render(&mu, &truth).unwrap_or_else(|e| panic!("{e}"));
    let (rot, mm) = search(&mu, &xray, None, &truth);
    // The candidate is the truth's rotation, 36 mm away before the shift; one search pixel is
    // about 8 mm at the phantom.
    assert!(rot < 0.5 && mm < 8.0, "{rot:.2} deg, {mm:.1} mm");
}

#[test]
fn the_search_holds_under_a_fog_a_gain_and_a_field_of_view() {
    let mu = phantom();
    let truth = shifted_truth(&mu);
    let lines = Siddon::default().render(&mu, &truth).unwrap_or_else(|e| panic!("{e}"));
    let (h, w) = (lines.height(), lines.width());
    // A smooth fog as scatter makes it (the transmission plus a blurred share of itself, three
    // times the primary on average) and a gain: every pixel changes.
    let t: Vec<f32> = lines.data().iter().map(|l| (-l).exp()).collect();
    let spread = rayemb_image::gaussian_blur(&t, h, w, w as f32 / 4.0);
    let k = 3.0 * t.iter().sum::<f32>() / spread.iter().sum::<f32>();
    let fogged: Vec<f32> = t.iter().zip(&spread).map(|(t, s)| -2.0 * (t + k * s).ln()).collect();
    let xray = Image::new(h, w, fogged).unwrap_or_else(|e| panic!("{e}"));
    // A circle of 40 % of the side around the centre; the rest is black.
    let fov: Vec<f32> = (0..h * w)
        .map(|i| {
            let (r, c) = ((i / w) as f64 - 31.5, (i % w) as f64 - 31.5);
            f32::from(r * r + c * c < 26.0 * 26.0)
        })
        .collect();
    let fov = Image::new(h, w, fov).unwrap_or_else(|e| panic!("{e}"));
    let (rot, mm) = search(&mu, &xray, Some(&fov), &truth);
    assert!(rot < 0.5 && mm < 8.0, "{rot:.2} deg, {mm:.1} mm");
}

#[test]
fn the_search_refuses_bad_settings_and_an_xray_of_another_size() {
    let mu = phantom();
    let truth = common::truth(&mu, 64);
    let refiner = Refiner::new(&mu, fine()).unwrap_or_else(|e| panic!("{e}"));
    let xray = Image::new(32, 32, vec![0.5; 1024]).unwrap_or_else(|e| panic!("{e}"));
    let c = candidates(&mu);
    assert!(refiner.search(&xray, None, truth.detector(), &c, &PoseSearch::default()).is_err());
    let xray = Image::new(64, 64, vec![0.5; 4096]).unwrap_or_else(|e| panic!("{e}"));
    for bad in [
        PoseSearch { size: 300, ..Default::default() },
        PoseSearch { max_shift: 0.7, ..Default::default() },
        PoseSearch { step_mm: f64::NAN, ..Default::default() },
    ] {
        assert!(refiner.search(&xray, None, truth.detector(), &c, &bad).is_err(), "{bad:?}");
    }
    // A field of view of another size, or non-finite pixels, are errors that name them.
    let small = Image::new(32, 32, vec![1.0; 1024]).unwrap_or_else(|e| panic!("{e}"));
    let e = refiner.search(&xray, Some(&small), truth.detector(), &c, &PoseSearch::default()).unwrap_err();
    assert!(matches!(e, rayemb_refine::RefineError::MaskSize { .. }), "{e}");
    let mut data = vec![0.5; 4096];
    data[100] = f32::NAN;
    let nan = Image::new(64, 64, data).unwrap_or_else(|e| panic!("{e}"));
    let e = refiner.search(&nan, None, truth.detector(), &c, &PoseSearch::default()).unwrap_err();
    assert!(e.to_string().contains("pose search"), "{e}");
    // An empty field of view leaves nothing to compare.
    let none = Image::new(64, 64, vec![0.0; 4096]).unwrap_or_else(|e| panic!("{e}"));
    assert!(refiner.search(&xray, Some(&none), truth.detector(), &c, &PoseSearch::default()).is_err());
}
