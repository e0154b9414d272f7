//! The fused search against the paper's formula, planted peaks and synthetic bumps.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use faer::Mat;
use proptest::prelude::*;
use rayemb_subspace::naive::{naive_heatmap, naive_search};
use rayemb_subspace::{
    EmbeddingMap, SearchConfig, SearchScratch, Subspace, SubspaceError, SubspaceSet, SyntheticConfig,
    SyntheticWorkload, TemplateSubsets, heatmap, search, search_into,
};

/// Small tiles so that a small image spans several pixel tiles, point tiles and a partial cell.
fn small_tiles() -> SearchConfig {
    SearchConfig::default().with_tile_pixels(64).with_tile_points(3).with_cell_pixels(16)
}

#[test]
fn heatmap_equals_the_papers_formula_on_random_data() {
    let mut rng = rng(1);
    let map = random_map(&mut rng, 13, 17, 32);
    for t in [1, 2, 4, 7] {
        let f = random_templates(&mut rng, 32, t);
        let reference = reference_heatmap(&map, &f);
        let ours = heatmap(&map, &Subspace::from_templates(f.as_ref()).unwrap()).unwrap();
        let naive = naive_heatmap(&map, f.as_ref()).unwrap();
        for ((r, o), n) in reference.iter().zip(&ours).zip(&naive) {
            assert!((f64::from(*o) - r).abs() < 1e-5, "T = {t}: ours {o} vs reference {r}");
            assert!((f64::from(*n) - r).abs() < 1e-5, "T = {t}: naive {n} vs reference {r}");
        }
    }
}

#[test]
fn search_peaks_equal_the_papers_formula_on_random_data() {
    let mut rng = rng(2);
    let (h, w, d) = (23, 19, 32);
    let map = random_map(&mut rng, h, w, d);
    let templates: Vec<Mat<f32>> = (0..11).map(|_| random_templates(&mut rng, d, 4)).collect();
    let subspaces: Vec<Subspace> = templates.iter().map(|f| Subspace::from_templates(f.as_ref()).unwrap()).collect();
    let set = SubspaceSet::new(d, &subspaces).unwrap();
    for config in [SearchConfig::default(), small_tiles(), small_tiles().with_parallel(false)] {
        let peaks = search(&map, &set, &config).unwrap();
        for (f, peak) in templates.iter().zip(&peaks) {
            let reference = reference_heatmap(&map, f);
            let (arg, max) =
                reference.iter().enumerate().fold((0, f64::MIN), |a, (i, &v)| if v > a.1 { (i, v) } else { a });
            let peak = peak.unwrap();
            assert!((f64::from(peak.value) - max).abs() < 1e-5, "peak {} vs reference max {max}", peak.value);
            // The argmax is the reference's, or ties it within rounding.
            let ours = reference[peak.row * w + peak.col];
            assert!((ours - max).abs() < 1e-5, "argmax {:?} scores {ours}, reference argmax {arg} scores {max}", peak);
        }
    }
}

#[test]
fn naive_search_agrees_with_the_fused_search() {
    let w = SyntheticWorkload::generate(&SyntheticConfig::default().with_size(40, 36).with_points(30)).unwrap();
    let lists: Vec<_> = (0..30).map(|i| (i, w.bank.visible_templates(i).take(4).collect())).collect();
    let subsets = TemplateSubsets::from_lists(&w.bank, &lists).unwrap();
    let naive = naive_search(&w.map, &w.bank, &subsets).unwrap();
    let fast = search(&w.map, &SubspaceSet::from_bank(&w.bank, &subsets).unwrap(), &small_tiles()).unwrap();
    for (n, f) in naive.iter().zip(&fast) {
        let ((flat, value), f) = (n.unwrap(), f.unwrap());
        assert!((value - f.value).abs() < 1e-5, "naive {value} vs fused {}", f.value);
        assert_eq!(flat, f.row * 36 + f.col);
    }
}

#[test]
fn a_pixel_in_the_subspace_scores_one_and_wins() {
    let mut rng = rng(3);
    let (h, w, d) = (9, 14, 32);
    let f = random_templates(&mut rng, d, 4);
    let mut data = uniform(&mut rng, h * w * d);
    // Pixel (6, 11) = 0.7 f_0 - 1.3 f_2 + 0.2 f_3, inside span(F).
    let target = 6 * w + 11;
    for c in 0..d {
        data[c * h * w + target] = 0.7 * f[(c, 0)] - 1.3 * f[(c, 2)] + 0.2 * f[(c, 3)];
    }
    let map = EmbeddingMap::from_planar(h, w, d, data).unwrap();
    let s = Subspace::from_templates(f.as_ref()).unwrap();
    assert!((heatmap(&map, &s).unwrap()[target] - 1.0).abs() < 1e-5);
    let peak = search(&map, &SubspaceSet::new(d, &[s]).unwrap(), &small_tiles()).unwrap()[0].unwrap();
    assert_eq!((peak.row, peak.col), (6, 11));
    assert!((peak.value - 1.0).abs() < 1e-5, "in-subspace pixel scored {}", peak.value);
}

/// A map whose similarity to span(q) is `cos(alpha |x - x0|)` for every bump centre `x0`
/// nearest to `x`: `e(x) = cos(theta) q + sin(theta) q_perp`.
fn bump_map(h: usize, w: usize, centres: &[(f64, f64)], alpha: f64) -> (EmbeddingMap, Subspace) {
    let d = 8;
    let mut data = vec![0.0f32; h * w * d];
    for r in 0..h {
        for c in 0..w {
            let (u, v) = (c as f64 + 0.5, r as f64 + 0.5);
            let dist =
                centres.iter().map(|&(cu, cv)| ((u - cu).powi(2) + (v - cv).powi(2)).sqrt()).fold(f64::MAX, f64::min);
            let theta = (alpha * dist).min(std::f64::consts::FRAC_PI_2);
            data[r * w + c] = theta.cos() as f32;
            data[h * w + r * w + c] = theta.sin() as f32;
            data[2 * h * w + r * w + c] = 0.0;
        }
    }
    let map = EmbeddingMap::from_planar(h, w, d, data).unwrap();
    let q = Mat::<f32>::from_fn(d, 1, |i, _| if i == 0 { 2.0 } else { 0.0 });
    (map, Subspace::from_templates(q.as_ref()).unwrap())
}

#[test]
fn argmax_and_subpixel_peaks_on_synthetic_bumps() {
    // Peak centres in pixel-frame coordinates, off the pixel centres by various amounts.
    for &(cu, cv) in &[(20.5, 10.5), (20.8, 10.3), (7.15, 15.9), (33.6, 4.45), (12.0, 12.0)] {
        let (map, s) = bump_map(21, 41, &[(cu, cv)], 0.3);
        let peak = search(&map, &SubspaceSet::new(8, &[s]).unwrap(), &small_tiles()).unwrap()[0].unwrap();
        // The argmax pixel is the one whose centre is nearest to the bump centre.
        let (ec, er) = ((cu - 0.5).round() as usize, (cv - 0.5).round() as usize);
        if (cu - 0.5).fract() != 0.5 && (cv - 0.5).fract() != 0.5 {
            assert_eq!((peak.row, peak.col), (er, ec), "bump at ({cu}, {cv})");
        }
        assert!(
            (peak.u - cu).abs() < 0.05 && (peak.v - cv).abs() < 0.05,
            "bump at ({cu}, {cv}): sub-pixel ({}, {})",
            peak.u,
            peak.v
        );
        let (pu, pv) = peak.center();
        let expected = (0.3 * ((pu - cu).powi(2) + (pv - cv).powi(2)).sqrt()).cos();
        assert!((f64::from(peak.value) - expected).abs() < 1e-5, "value {} vs {expected}", peak.value);
    }
}

#[test]
fn subpixel_peak_on_the_image_border_stays_in_its_pixel() {
    // Bump centre left of the image: the argmax is in column 0 and the fit has no left neighbour.
    let (map, s) = bump_map(15, 20, &[(-0.3, 7.7)], 0.3);
    let peak = search(&map, &SubspaceSet::new(8, &[s]).unwrap(), &SearchConfig::default()).unwrap()[0].unwrap();
    assert_eq!((peak.row, peak.col), (7, 0));
    assert!((0.0..1.0).contains(&peak.u));
    assert!((peak.v - 7.7).abs() < 0.05, "v = {}", peak.v);
}

#[test]
fn second_peak_is_the_best_pixel_outside_the_radius() {
    // Two bumps: the far one is lower because the map there is pulled towards a third axis.
    let (h, w) = (30, 45);
    let (map, s) = bump_map(h, w, &[(10.5, 10.5), (35.5, 20.5)], 0.25);
    let mut data = map.planar().to_vec();
    let p = h * w;
    for r in 15..h {
        for c in 28..w {
            data[2 * p + r * w + c] = 0.6;
        }
    }
    let map = EmbeddingMap::from_planar(h, w, 8, data).unwrap();
    let hm = heatmap(&map, &s).unwrap();
    for radius in [0.0, 1.0, 3.0, 5.5, 12.0] {
        let config = small_tiles().with_exclusion_radius(radius);
        let peak = search(&map, &SubspaceSet::new(8, std::slice::from_ref(&s)).unwrap(), &config).unwrap()[0].unwrap();
        assert_eq!((peak.row, peak.col), (10, 10));
        let brute = brute_second(&hm, w, peak.row, peak.col, radius);
        assert!((peak.second - brute).abs() < 1e-5, "radius {radius}: {} vs {brute}", peak.second);
    }
    let far = search(&map, &SubspaceSet::new(8, &[s]).unwrap(), &small_tiles().with_exclusion_radius(12.0)).unwrap()[0];
    let far = far.unwrap();
    let expected = 1.0 / (1.0f32 + 0.36).sqrt();
    assert!((far.second - expected).abs() < 1e-3, "second bump {} vs {expected}", far.second);
    assert!((far.peak_ratio() - expected).abs() < 1e-3);
}

fn brute_second(hm: &[f32], w: usize, row: usize, col: usize, radius: f64) -> f32 {
    hm.iter()
        .enumerate()
        .filter(|(i, _)| {
            let (dr, dc) = ((i / w) as f64 - row as f64, (i % w) as f64 - col as f64);
            dr * dr + dc * dc > radius * radius
        })
        .map(|(_, &v)| v)
        .fold(0.0, f32::max)
}

#[test]
fn zero_query_embeddings_score_zero() {
    let mut rng = rng(4);
    let (h, w, d) = (5, 6, 16);
    let mut data = uniform(&mut rng, h * w * d);
    for c in 0..d {
        data[c * h * w + 7] = 0.0;
    }
    let map = EmbeddingMap::from_planar(h, w, d, data).unwrap();
    let s = Subspace::from_templates(random_templates(&mut rng, d, 4).as_ref()).unwrap();
    assert_eq!(heatmap(&map, &s).unwrap()[7], 0.0);
    assert!(search(&map, &SubspaceSet::new(d, &[s]).unwrap(), &small_tiles()).unwrap()[0].is_some());
}

#[test]
fn tiny_and_thin_images() {
    let mut rng = rng(5);
    for (h, w) in [(1, 1), (1, 9), (11, 1), (2, 3)] {
        let map = random_map(&mut rng, h, w, 4);
        let f = random_templates(&mut rng, 4, 2);
        let reference = reference_heatmap(&map, &f);
        let max = reference.iter().copied().fold(f64::MIN, f64::max);
        let peak = search(
            &map,
            &SubspaceSet::new(4, &[Subspace::from_templates(f.as_ref()).unwrap()]).unwrap(),
            &small_tiles(),
        )
        .unwrap()[0]
            .unwrap();
        assert!((f64::from(peak.value) - max).abs() < 1e-5, "{h} x {w}");
        assert!(peak.row < h && peak.col < w);
        assert!(peak.u >= peak.col as f64 && peak.u < peak.col as f64 + 1.0);
    }
}

#[test]
fn mismatched_inputs_are_errors() {
    let mut rng = rng(6);
    let map = random_map(&mut rng, 4, 4, 8);
    let set = SubspaceSet::new(6, &[Subspace::invalid(6)]).unwrap();
    let err = search(&map, &set, &SearchConfig::default()).unwrap_err();
    assert_eq!(err, SubspaceError::DimensionMismatch { what: "subspace set", expected: 8, got: 6 });
    let set = SubspaceSet::new(8, &[Subspace::invalid(8)]).unwrap();
    let mut out = vec![None; 2];
    let err = search_into(&map, &set, &SearchConfig::default(), &mut SearchScratch::new(), &mut out).unwrap_err();
    assert!(matches!(err, SubspaceError::LengthMismatch { what: "search output", expected: 1, got: 2 }));
    let bad = SearchConfig::default().with_exclusion_radius(f64::NAN);
    assert!(matches!(search(&map, &set, &bad), Err(SubspaceError::InvalidConfig { what: "exclusion_radius", .. })));
    let mut data = uniform(&mut rng, 3 * 4 * 2);
    data[2 * 12 - 1] = f32::NAN;
    let err = EmbeddingMap::from_planar(3, 4, 2, data).unwrap_err();
    assert!(
        matches!(err, SubspaceError::NonFiniteEmbedding { row: 2, col: 3, channel: 1, value } if value.is_nan()),
        "{err:?}"
    );
}

#[test]
fn overflowing_query_norms_are_errors() {
    let err = EmbeddingMap::from_planar(1, 2, 2, vec![0.0, 3e19, 0.0, 3e19]).unwrap_err();
    assert_eq!(err, SubspaceError::NormOverflow { row: 0, col: 1 });
}

#[test]
fn results_are_deterministic_and_independent_of_threads_and_tiles() {
    let w = SyntheticWorkload::generate(&SyntheticConfig::default().with_size(37, 41).with_points(40)).unwrap();
    let lists: Vec<_> = (0..40).map(|i| (i, w.bank.visible_templates(i).take(4).collect())).collect();
    let set = SubspaceSet::from_bank(&w.bank, &TemplateSubsets::from_lists(&w.bank, &lists).unwrap()).unwrap();
    let a = search(&w.map, &set, &SearchConfig::default()).unwrap();
    let b = search(&w.map, &set, &SearchConfig::default()).unwrap();
    let seq = search(&w.map, &set, &SearchConfig::default().with_parallel(false)).unwrap();
    assert_eq!(a, b);
    assert_eq!(a, seq);
    // Other tilings sum the same products in the same order, so the peaks agree to rounding.
    let tiled = search(&w.map, &set, &small_tiles()).unwrap();
    for (x, y) in a.iter().zip(&tiled) {
        let (x, y) = (x.unwrap(), y.unwrap());
        assert_eq!((x.row, x.col), (y.row, y.col));
        assert!((x.value - y.value).abs() < 1e-6);
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(40))]

    /// Any size, dimension, rank and tiling: the peak is the heatmap's maximum, at a pixel that
    /// attains it, and the second peak is the brute-force best outside the radius.
    #[test]
    fn fused_search_matches_the_heatmap(
        seed in 0u64..1000,
        h in 1usize..20,
        w in 1usize..30,
        d in 1usize..12,
        t in 1usize..6,
        n in 1usize..7,
        tile_cells in 1usize..4,
        radius in 0.0f64..6.0,
    ) {
        let mut rng = rng(seed);
        let map = random_map(&mut rng, h, w, d);
        let subspaces: Vec<Subspace> =
            (0..n).map(|_| Subspace::from_templates(random_templates(&mut rng, d, t).as_ref()).unwrap()).collect();
        let set = SubspaceSet::new(d, &subspaces).unwrap();
        let config = SearchConfig::default()
            .with_cell_pixels(8)
            .with_tile_pixels(8 * tile_cells)
            .with_tile_points(2)
            .with_exclusion_radius(radius);
        let peaks = search(&map, &set, &config).unwrap();
        for (s, peak) in subspaces.iter().zip(&peaks) {
            let hm = heatmap(&map, s).unwrap();
            let max = hm.iter().copied().fold(0.0f32, f32::max);
            let peak = peak.unwrap();
            prop_assert!((peak.value - max).abs() < 1e-5);
            prop_assert!((hm[peak.row * w + peak.col] - max).abs() < 1e-5);
            let brute = brute_second(&hm, w, peak.row, peak.col, radius);
            prop_assert!((peak.second - brute).abs() < 1e-5, "second {} vs {}", peak.second, brute);
            prop_assert!((peak.u - peak.col as f64 - 0.5).abs() <= 0.5 && (peak.v - peak.row as f64 - 0.5).abs() <= 0.5);
        }
    }
}
