//! Landmark-detection speed with the shipped phantom weights on a 256 x 256 simulated view: the
//! query's pixel embeddings and one whole detection (embeddings, 3000-point search, 10 TTA
//! rounds, top 600; the search exhaustive, or coarse to fine), each with the encoder alone and
//! with the default 3 x 3 shift ensemble. The templates' rendering and embedding (tens of seconds, once per CT) is timed by
//! `correspondence_eval` (`template_ms`).
//!
//! ```text
//! cargo bench --bench landmarks
//! ```

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use rayemb::drr::Phantom;
use rayemb::embed::{Augmentation, ShiftEnsemble, TrainingScene, Weights};
use rayemb::geom::{Detector, TemplateGrid};
use rayemb::landmarks::{Templates, detect, sample_points};
use rayemb::subspace::{CoarseToFineConfig, SearchMode, TtaConfig};

fn or_die<T, E: std::fmt::Display>(r: Result<T, E>, what: &str) -> T {
    r.unwrap_or_else(|e| panic!("{what}: {e}"))
}

fn landmarks(c: &mut Criterion) {
    let path = rayemb_dev::repo_root().join("weights/phantoms.safetensors");
    let shipped = or_die(Weights::load(&path), "weights");
    let phantom = or_die(Phantom::builder().seed(9).build(), "phantom");
    let (mu, bone) = (or_die(phantom.attenuation(), "attenuation"), phantom.bone_mask());
    let scene = or_die(TrainingScene::new(&mu, &bone, 1, 9), "scene");
    let det = or_die(Detector::square(256, 300.0, 1020.0), "detector");
    let (camera, xray) = or_die(scene.synthetic_view(&Augmentation::default(), &det, 1), "view");
    let points = or_die(sample_points(&bone, 3000, 0), "points");
    let tta = TtaConfig::default().with_mode(SearchMode::Exhaustive);
    let mut group = c.benchmark_group("landmarks");
    group.sample_size(10);
    for (name, ensemble) in [("alone", ShiftEnsemble::none()), ("ensemble3x3", ShiftEnsemble::default())] {
        let mut weights = shipped.clone();
        weights.preprocess.shift_ensemble = ensemble;
        let size = weights.encoder.config().input_size;
        let (small, _) = or_die(weights.preprocess.apply(&xray, camera.detector(), size), "preprocess");
        group.bench_function(BenchmarkId::new("query_embedding", name), |b| {
            b.iter(|| or_die(weights.encoder.embed_pixels_ensemble(small.data(), size, ensemble), "embed"))
        });
        let templates =
            or_die(Templates::render(&weights, &mu, &TemplateGrid::default(), camera.detector()), "templates");
        let bank = or_die(templates.bank(&points), "bank");
        group.bench_function(BenchmarkId::new("detect", name), |b| {
            b.iter(|| or_die(detect(&weights, &bank, &xray, camera.detector(), &tta), "detect"))
        });
        let c2f = tta.clone().with_mode(SearchMode::CoarseToFine(CoarseToFineConfig::default()));
        group.bench_function(BenchmarkId::new("detect_coarse_to_fine", name), |b| {
            b.iter(|| or_die(detect(&weights, &bank, &xray, camera.detector(), &c2f), "detect"))
        });
    }
    group.finish();
}

criterion_group!(benches, landmarks);
criterion_main!(benches);
