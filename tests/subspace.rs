//! rayemb-subspace through the facade: configs and results survive JSON, and the paper's default
//! pipeline runs end to end on a small synthetic workload.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use rayemb::subspace::{
    CoarseToFineConfig, Correspondence, Peak, SearchConfig, SearchMode, SyntheticConfig, SyntheticWorkload,
    TemplateSelection, TtaConfig, run_tta,
};

#[test]
fn defaults_are_the_papers_settings() {
    let tta = TtaConfig::default();
    assert_eq!((tta.templates_per_round, tta.top_k, tta.rounds), (4, 600, 10));
    // Ours, not the paper's: the coarse-to-fine search finds the exhaustive one's landmarks.
    assert!(matches!(tta.mode, SearchMode::CoarseToFine(_)));
    let w = SyntheticConfig::default();
    assert_eq!((w.points, w.dim, w.height, w.width), (3000, 32, 224, 224));
}

#[test]
fn configs_and_results_round_trip_through_json() {
    let tta = TtaConfig::default()
        .with_seed(3)
        .with_selection(TemplateSelection::Nearest { distances: vec![0.5, 0.25, 1.0], pool: 6 })
        .with_mode(SearchMode::CoarseToFine(CoarseToFineConfig::default().with_factor(2)))
        .with_search(SearchConfig::default().with_exclusion_radius(3.0));
    let back: TtaConfig = serde_json::from_str(&serde_json::to_string(&tta).unwrap()).unwrap();
    assert_eq!(back, tta);
    let c =
        Correspondence { point: 7, round: 2, peak: Peak { row: 3, col: 4, value: 0.9, second: 0.4, u: 4.6, v: 3.2 } };
    let back: Correspondence = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
    assert_eq!(back, c);
}

#[test]
fn paper_pipeline_finds_the_planted_pixels() {
    let w = SyntheticWorkload::generate(&SyntheticConfig::default().with_size(64, 64).with_points(200).with_seed(4))
        .unwrap();
    let matches = run_tta(&w.map, &w.bank, &TtaConfig::default().with_top_k(40).with_rounds(3)).unwrap();
    assert_eq!(matches.len(), 40);
    // Each point's template embeddings are noisy copies of the query embedding at its true pixel.
    let near = matches
        .iter()
        .filter(|m| {
            let (r, c) = w.truth[m.point];
            let (du, dv) = (m.peak.u - (c as f64 + 0.5), m.peak.v - (r as f64 + 0.5));
            du.hypot(dv) <= 2.0
        })
        .count();
    assert!(near >= 38, "{near} of 40 within 2 px of the planted pixel");
}
