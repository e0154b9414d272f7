//! Coarse-to-fine search against the exhaustive one.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use rayemb_subspace::{
    CoarseToFineConfig, EmbeddingMap, SearchConfig, SubspaceError, SubspaceSet, SyntheticConfig, SyntheticWorkload,
    TemplateSubsets, coarse_to_fine, search,
};

fn set_of(w: &SyntheticWorkload) -> SubspaceSet {
    let lists: Vec<_> = (0..w.bank.points()).map(|i| (i, w.bank.visible_templates(i).take(4).collect())).collect();
    SubspaceSet::from_bank(&w.bank, &TemplateSubsets::from_lists(&w.bank, &lists).unwrap()).unwrap()
}

/// Fraction of coarse-to-fine peaks within 1 px (Euclidean) of the exhaustive ones, and the
/// fraction on exactly the same pixel.
fn agreement(map: &EmbeddingMap, set: &SubspaceSet, config: &CoarseToFineConfig) -> (f64, f64) {
    let full = search(map, set, &SearchConfig::default()).unwrap();
    let fast = coarse_to_fine(map, &map.downsample(config.factor).unwrap(), set, config).unwrap();
    let (mut near, mut same, mut n) = (0, 0, 0);
    for (a, b) in fast.iter().zip(&full) {
        let (a, b) = (a.unwrap(), b.unwrap());
        n += 1;
        let (dr, dc) = (a.row as f64 - b.row as f64, a.col as f64 - b.col as f64);
        near += usize::from(dr * dr + dc * dc <= 1.0);
        same += usize::from((a.row, a.col) == (b.row, b.col));
        // Whatever it finds is scored exactly: never above the exhaustive maximum.
        assert!(a.value <= b.value + 1e-6);
    }
    (near as f64 / n as f64, same as f64 / n as f64)
}

#[test]
fn finds_the_exhaustive_peak_on_smooth_random_maps() {
    let w = SyntheticWorkload::generate(&SyntheticConfig::default().with_size(96, 104).with_points(400).with_seed(7))
        .unwrap();
    let set = set_of(&w);
    let (near, same) = agreement(&w.map, &set, &CoarseToFineConfig::default().with_factor(4));
    assert!(near >= 0.98, "within 1 px: {near}");
    assert!(same >= 0.95, "same pixel: {same}");
}

#[test]
fn default_factor_keeps_the_peak_on_sharper_maps() {
    let w = SyntheticWorkload::generate(
        &SyntheticConfig::default().with_size(80, 80).with_points(300).with_smoothness(1.0).with_seed(10),
    )
    .unwrap();
    let (near, _) = agreement(&w.map, &set_of(&w), &CoarseToFineConfig::default());
    assert!(near >= 0.98, "within 1 px: {near}");
}

#[test]
fn factor_one_is_exhaustive() {
    let w = SyntheticWorkload::generate(&SyntheticConfig::default().with_size(30, 33).with_points(50).with_seed(8))
        .unwrap();
    let set = set_of(&w);
    let config = CoarseToFineConfig::default().with_factor(1).with_margin(1);
    let full = search(&w.map, &set, &SearchConfig::default()).unwrap();
    let fast = coarse_to_fine(&w.map, &w.map.downsample(1).unwrap(), &set, &config).unwrap();
    for (a, b) in fast.iter().zip(&full) {
        let (a, b) = (a.unwrap(), b.unwrap());
        assert_eq!((a.row, a.col), (b.row, b.col));
        assert!((a.value - b.value).abs() < 1e-6);
        assert!((a.u - b.u).abs() < 1e-9 && (a.v - b.v).abs() < 1e-9);
    }
}

#[test]
fn more_candidates_do_not_hurt() {
    let w = SyntheticWorkload::generate(
        &SyntheticConfig::default().with_size(64, 64).with_points(300).with_smoothness(1.5).with_seed(9),
    )
    .unwrap();
    let set = set_of(&w);
    let (one, _) = agreement(&w.map, &set, &CoarseToFineConfig::default().with_candidates(1));
    let (four, _) = agreement(&w.map, &set, &CoarseToFineConfig::default().with_candidates(4));
    assert!(four >= one, "1 candidate: {one}, 4 candidates: {four}");
}

#[test]
fn rejects_a_coarse_map_of_the_wrong_size() {
    let w = SyntheticWorkload::generate(&SyntheticConfig::default().with_size(20, 20).with_points(2)).unwrap();
    let set = set_of(&w);
    let config = CoarseToFineConfig::default().with_factor(2);
    let err = coarse_to_fine(&w.map, &w.map.downsample(4).unwrap(), &set, &config).unwrap_err();
    assert!(matches!(err, SubspaceError::LengthMismatch { what: "coarse map rows", expected: 10, got: 5 }));
}
