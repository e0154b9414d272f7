//! Test-time augmentation, template selection and top-k.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeSet;

use rayemb_subspace::{
    CoarseToFineConfig, Correspondence, Ranking, SearchConfig, SearchMode, SubspaceError, SubspaceSet, SyntheticConfig,
    SyntheticWorkload, TemplateBank, TemplateSelection, TemplateSubsets, TtaConfig, augment, choose_subsets,
    first_round, run_tta, search, top_k,
};

fn workload(points: usize, seed: u64) -> SyntheticWorkload {
    SyntheticWorkload::generate(&SyntheticConfig::default().with_size(40, 44).with_points(points).with_seed(seed))
        .unwrap()
}

#[test]
fn rounds_draw_different_visible_subsets() {
    let w = workload(20, 1);
    let config = TtaConfig::default();
    let points: Vec<usize> = (0..20).collect();
    let (subsets, owners) = choose_subsets(&w.bank, &points, 0, 10, false, &config).unwrap();
    assert_eq!(subsets.len(), 20 * 11);
    for p in 0..20 {
        let visible: BTreeSet<usize> = w.bank.visible_templates(p).collect();
        let rounds: Vec<Vec<usize>> =
            (0..subsets.len()).filter(|&i| owners[i].0 == p).map(|i| subsets.get(i).1.to_vec()).collect();
        assert_eq!(rounds.len(), 11);
        for r in &rounds {
            assert_eq!(r.len(), 4.min(visible.len()));
            assert!(r.iter().all(|t| visible.contains(t)));
        }
        // With >= 7 visible templates there are >= 35 subsets, so 11 rounds are all different.
        if visible.len() >= 7 {
            let distinct: BTreeSet<&Vec<usize>> = rounds.iter().collect();
            assert_eq!(distinct.len(), 11, "point {p}: {rounds:?}");
        }
    }
}

#[test]
fn subsets_depend_only_on_seed_point_and_round() {
    let w = workload(12, 2);
    let config = TtaConfig::default().with_seed(5);
    let all: Vec<usize> = (0..12).collect();
    let (a, _) = choose_subsets(&w.bank, &all, 0, 4, false, &config).unwrap();
    let (b, _) = choose_subsets(&w.bank, &all, 0, 4, false, &config).unwrap();
    assert_eq!(a, b);
    // Point 7 alone gets the same rounds as inside the full list.
    let (alone, _) = choose_subsets(&w.bank, &[7], 0, 4, false, &config).unwrap();
    for r in 0..5 {
        assert_eq!(alone.get(r), a.get(7 * 5 + r));
    }
    let (other, _) = choose_subsets(&w.bank, &all, 0, 4, false, &config.clone().with_seed(6)).unwrap();
    assert_ne!(a, other);
}

#[test]
fn nearest_selection_takes_the_nearest_visible_templates_first() {
    let w = workload(15, 3);
    let k = w.bank.templates();
    // Template k is k * 0.1 rad from the guess, except template 5, which is nearest of all.
    let mut distances: Vec<f64> = (0..k).map(|t| t as f64 * 0.1).collect();
    distances[5] = -1.0;
    let config =
        TtaConfig::default().with_selection(TemplateSelection::Nearest { distances: distances.clone(), pool: 6 });
    let points: Vec<usize> = (0..15).collect();
    let (subsets, owners) = choose_subsets(&w.bank, &points, 0, 5, false, &config).unwrap();
    for p in 0..15 {
        let mut visible: Vec<usize> = w.bank.visible_templates(p).collect();
        visible.sort_by(|&a, &b| distances[a].total_cmp(&distances[b]));
        let mut nearest4: Vec<usize> = visible.iter().copied().take(4).collect();
        nearest4.sort_unstable();
        let pool: BTreeSet<usize> = visible.iter().copied().take(6).collect();
        for i in (0..subsets.len()).filter(|&i| owners[i].0 == p) {
            let (_, s) = subsets.get(i);
            if owners[i].1 == 0 {
                assert_eq!(s, &nearest4[..], "point {p}");
            } else {
                assert!(s.iter().all(|t| pool.contains(t)), "point {p} round {}: {s:?} not in {pool:?}", owners[i].1);
            }
        }
    }
    let bad = TtaConfig::default().with_selection(TemplateSelection::Nearest { distances: vec![f64::NAN; k], pool: 6 });
    assert!(matches!(first_round(&w.map, &w.bank, &bad), Err(SubspaceError::InvalidConfig { what: "distances", .. })));
}

#[test]
fn augment_keeps_each_points_best_round() {
    let w = workload(25, 4);
    let config = TtaConfig::default().with_rounds(5).with_top_k(8);
    let peaks = first_round(&w.map, &w.bank, &config).unwrap();
    let seeds: Vec<Correspondence> = top_k(&peaks, 8)
        .into_iter()
        .map(|point| Correspondence { point, round: 0, peak: peaks[point].unwrap() })
        .collect();
    let best = augment(&w.map, &w.bank, &seeds, &config).unwrap();
    // Redo every round on its own and take the maximum by hand.
    let points: Vec<usize> = seeds.iter().map(|s| s.point).collect();
    let (subsets, owners) = choose_subsets(&w.bank, &points, 0, 5, false, &config).unwrap();
    for (s, seed) in seeds.iter().enumerate() {
        let mut expected = (f32::MIN, 0);
        for i in (0..subsets.len()).filter(|&i| owners[i].0 == s) {
            let (point, templates) = subsets.get(i);
            let one = TemplateSubsets::from_lists(&w.bank, &[(point, templates.to_vec())]).unwrap();
            let set = SubspaceSet::from_bank(&w.bank, &one).unwrap();
            let peak = search(&w.map, &set, &SearchConfig::default()).unwrap()[0].unwrap();
            if peak.value > expected.0 {
                expected = (peak.value, owners[i].1);
            }
        }
        assert_eq!(best[s].point, seed.point);
        assert_eq!(best[s].round, expected.1, "point {}", seed.point);
        assert!((best[s].peak.value - expected.0).abs() < 1e-6);
    }
    assert!(best.iter().any(|c| c.round > 0), "TTA never changed a peak: {best:?}");
}

#[test]
fn tta_is_deterministic_and_sorted() {
    let w = workload(30, 5);
    let config = TtaConfig::default().with_top_k(10).with_rounds(3).with_seed(9);
    let a = run_tta(&w.map, &w.bank, &config).unwrap();
    let b = run_tta(&w.map, &w.bank, &config).unwrap();
    assert_eq!(a, b);
    assert_eq!(a.len(), 10);
    assert!(a.windows(2).all(|p| p[0].peak.value >= p[1].peak.value));
    let c2f = config.clone().with_mode(SearchMode::CoarseToFine(CoarseToFineConfig::default()));
    let fast = run_tta(&w.map, &w.bank, &c2f).unwrap();
    assert_eq!(fast.len(), 10);
}

#[test]
fn points_with_a_single_subset_skip_repeated_rounds() {
    // Every point is visible in exactly 4 templates: every round is the same subset.
    let w = SyntheticWorkload::generate(
        &SyntheticConfig::default().with_size(16, 16).with_points(3).with_templates(4).with_visibility(1.0),
    )
    .unwrap();
    let config = TtaConfig::default().with_rounds(6);
    let (subsets, _) = choose_subsets(&w.bank, &[0, 1, 2], 1, 6, true, &config).unwrap();
    assert!(subsets.is_empty());
    let peaks = first_round(&w.map, &w.bank, &config).unwrap();
    let seeds: Vec<Correspondence> =
        (0..3).map(|point| Correspondence { point, round: 0, peak: peaks[point].unwrap() }).collect();
    assert_eq!(augment(&w.map, &w.bank, &seeds, &config).unwrap(), seeds);
}

#[test]
fn invisible_points_never_reach_the_top_k() {
    let w = SyntheticWorkload::generate(
        &SyntheticConfig::default().with_size(16, 16).with_points(40).with_visibility(0.05),
    )
    .unwrap();
    let config = TtaConfig::default().with_top_k(40).with_rounds(2);
    let hidden: Vec<usize> = (0..40).filter(|&p| w.bank.visible_templates(p).next().is_none()).collect();
    assert!(!hidden.is_empty());
    let peaks = first_round(&w.map, &w.bank, &config).unwrap();
    for &p in &hidden {
        assert!(peaks[p].is_none());
    }
    let out = run_tta(&w.map, &w.bank, &config).unwrap();
    assert_eq!(out.len(), 40 - hidden.len());
    assert!(out.iter().all(|c| !hidden.contains(&c.point)));
}

#[test]
fn peak_ratio_ranking_keeps_and_orders_the_most_distinctive_points() {
    let w = workload(30, 4);
    let config = TtaConfig::default().with_top_k(10).with_rounds(0).with_ranking(Ranking::PeakRatio);
    let out = run_tta(&w.map, &w.bank, &config).unwrap();
    assert_eq!(out.len(), 10);
    let score = |c: &Correspondence| Ranking::PeakRatio.score(&c.peak);
    assert!(out.windows(2).all(|p| score(&p[0]) >= score(&p[1])));
    // With no augmentation rounds the kept points are the first round's 10 most distinctive.
    let first = first_round(&w.map, &w.bank, &config).unwrap();
    let mut all: Vec<f32> = first.iter().flatten().map(|p| Ranking::PeakRatio.score(p)).collect();
    all.sort_by(|a, b| b.total_cmp(a));
    assert!(out.iter().all(|c| score(c) >= all[9]));
    // And they differ from the similarity ranking's choice on this workload.
    let by_value = run_tta(&w.map, &w.bank, &config.clone().with_ranking(Ranking::Similarity)).unwrap();
    let a: BTreeSet<usize> = out.iter().map(|c| c.point).collect();
    let b: BTreeSet<usize> = by_value.iter().map(|c| c.point).collect();
    assert_ne!(a, b);
}

/// A bank keeping only what the rounds can pick gives every search what the whole bank gives,
/// to the last bit, holds at most (rounds + 1) x T embeddings per point, and refuses another
/// config's subsets.
#[test]
fn a_bank_kept_for_its_tta_searches_as_the_whole_bank() {
    let w = SyntheticWorkload::generate(
        &SyntheticConfig::default().with_size(40, 40).with_points(30).with_templates(60).with_visibility(0.7),
    )
    .unwrap();
    let (k, n, d) = (w.bank.templates(), w.bank.points(), w.bank.dim());
    let visible: Vec<bool> = (0..n * k).map(|j| w.bank.is_visible(j / k, j % k)).collect();
    let fill = |p: usize, t: usize, out: &mut [f32]| out.copy_from_slice(w.bank.embedding(p, t));
    for config in [
        TtaConfig::default().with_top_k(12).with_rounds(3),
        TtaConfig::default().with_top_k(12).with_rounds(5).with_seed(3).with_mode(SearchMode::Exhaustive),
        TtaConfig::default().with_rounds(2).with_selection(TemplateSelection::Nearest {
            distances: (0..k).map(|t| ((t * 37) % k) as f64).collect(),
            pool: 9,
        }),
    ] {
        let kept = TemplateBank::for_tta(d, k, n, visible.clone(), &config, fill).unwrap();
        let per_point = (config.rounds + 1) * config.templates_per_round;
        assert!(kept.held() <= n * per_point && kept.held() < n * k / 2, "{} of {}", kept.held(), n * k);
        assert_eq!(run_tta(&w.map, &kept, &config).unwrap(), run_tta(&w.map, &w.bank, &config).unwrap());
        // The same subsets from another seed, or more rounds, would read embeddings it lacks.
        let other = config.clone().with_seed(config.seed + 1);
        assert!(matches!(run_tta(&w.map, &kept, &other), Err(SubspaceError::InvalidConfig { .. })));
        assert!(other.validate(&w.bank).is_ok());
        assert!(config.clone().with_rounds(config.rounds + 1).validate(&kept).is_err());
    }
    // Bad input: visibility of the wrong length, embeddings that are not finite.
    let config = TtaConfig::default().with_rounds(1);
    assert!(TemplateBank::for_tta(d, k, n, vec![true; 3], &config, fill).is_err());
    assert!(matches!(TemplateBank::for_tta(0, k, n, visible.clone(), &config, fill), Err(SubspaceError::Empty { .. })));
    let nan = |_: usize, _: usize, out: &mut [f32]| out.fill(f32::NAN);
    assert!(matches!(
        TemplateBank::for_tta(d, k, n, visible, &config, nan),
        Err(SubspaceError::NonFiniteTemplate { .. })
    ));
}
