//! Landmark detection end to end with the shipped phantom weights: on a simulated view of the
//! built-in phantom the trained encoder finds bone points far better than a freshly initialised
//! one, and detection is deterministic.
#![allow(clippy::unwrap_used)] // the helper outside #[test] functions

use rayemb::drr::Phantom;
use rayemb::embed::{Augmentation, Encoder, TrainingScene, Weights};
use rayemb::geom::{Camera, Detector, TemplateGrid, median};
use rayemb::landmarks::{Templates, detect, sample_points};
use rayemb::subspace::TtaConfig;

fn median_error(weights: &Weights, phantom: &Phantom, camera: &Camera, image: &rayemb::drr::Image) -> f64 {
    let mu = phantom.attenuation().unwrap();
    let grid = TemplateGrid::default().with_steps(6, 6);
    let templates = Templates::render(weights, &mu, &grid, camera.detector()).unwrap();
    let points = sample_points(&phantom.bone_mask(), 400, 1).unwrap();
    let bank = templates.bank(&points).unwrap();
    let tta = TtaConfig::default().with_top_k(100).with_rounds(3);
    let found = detect(weights, &bank, image, camera.detector(), &tta).unwrap();
    assert_eq!(found.len(), 100);
    let again = detect(weights, &bank, image, camera.detector(), &tta).unwrap();
    assert_eq!(found, again, "detection is not deterministic");
    let errors: Vec<f64> =
        found.iter().filter_map(|l| camera.project(&points[l.point]).map(|uv| (uv - l.pixel).norm())).collect();
    median(&errors).unwrap()
}

#[test]
fn shipped_phantom_weights_find_bone_points() {
    let path = rayemb_dev::repo_root().join("weights/phantoms.safetensors");
    let trained = Weights::load(&path, &candle_core::Device::Cpu).unwrap();
    let untrained = Weights {
        encoder: Encoder::new(trained.encoder.config().clone(), 123, &candle_core::Device::Cpu).unwrap(),
        preprocess: trained.preprocess,
        training: serde_json::Value::Null,
    };
    let phantom = Phantom::builder().build().unwrap();
    let scene = TrainingScene::new(&phantom.attenuation().unwrap(), &phantom.bone_mask(), 1, 0).unwrap();
    let det = Detector::square(256, 300.0, 1020.0).unwrap();
    let mut trained_errors = Vec::new();
    let mut untrained_errors = Vec::new();
    for seed in [11, 12] {
        let (camera, image) = scene.synthetic_view(&Augmentation::default(), &det, seed).unwrap();
        trained_errors.push(median_error(&trained, &phantom, &camera, &image));
        untrained_errors.push(median_error(&untrained, &phantom, &camera, &image));
    }
    let (t, u) = (median(&trained_errors).unwrap(), median(&untrained_errors).unwrap());
    assert!(t < 0.5 * u, "trained median {t:.1} px vs untrained {u:.1} px (256 px views)");
    assert!(t < 20.0, "trained median {t:.1} px");
}
