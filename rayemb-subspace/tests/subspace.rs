//! Subspaces: the projector of Eq. 5, the rank cut, rank-deficient and degenerate templates.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use faer::Mat;
use rayemb_subspace::naive::projector;
use rayemb_subspace::{
    SearchConfig, Subspace, SubspaceError, SubspaceSet, TemplateBank, TemplateSubsets, heatmap, search, top_k,
};

#[test]
fn u_ut_equals_f_f_pinv() {
    let mut rng = rng(10);
    for (d, t) in [(32, 4), (32, 1), (8, 8), (5, 9)] {
        let f = random_templates(&mut rng, d, t);
        let s = Subspace::from_templates(f.as_ref()).unwrap();
        assert_eq!(s.rank(), d.min(t));
        let p = s.projector();
        let reference = reference_projector(&f);
        let paper = projector(f.as_ref()).unwrap();
        for i in 0..d {
            for j in 0..d {
                assert!((p[(i, j)] - reference[(i, j)]).abs() < 1e-6, "({d}, {t}) P[{i},{j}]");
                assert!((f64::from(paper[(i, j)]) - reference[(i, j)]).abs() < 1e-5);
            }
        }
        // U is orthonormal.
        let u = s.basis();
        for a in 0..s.rank() {
            for b in 0..s.rank() {
                let dot: f64 = (0..d).map(|i| f64::from(u[(i, a)]) * f64::from(u[(i, b)])).sum();
                assert!((dot - f64::from(u8::from(a == b))).abs() < 1e-6);
            }
        }
    }
}

#[test]
fn rank_deficient_templates_span_their_column_space() {
    let mut rng = rng(11);
    let d = 32;
    let ab = random_templates(&mut rng, d, 2);
    // [a, b, a + b, 2 a, 0]: rank 2, the same span as [a, b].
    let f = Mat::<f32>::from_fn(d, 5, |i, j| match j {
        0 => ab[(i, 0)],
        1 => ab[(i, 1)],
        2 => ab[(i, 0)] + ab[(i, 1)],
        3 => 2.0 * ab[(i, 0)],
        _ => 0.0,
    });
    let s = Subspace::from_templates(f.as_ref()).unwrap();
    assert_eq!(s.rank(), 2);
    let map = random_map(&mut rng, 7, 9, d);
    let full = heatmap(&map, &s).unwrap();
    let two = heatmap(&map, &Subspace::from_templates(ab.as_ref()).unwrap()).unwrap();
    let reference = reference_heatmap(&map, &f);
    for ((x, y), r) in full.iter().zip(&two).zip(&reference) {
        assert!((x - y).abs() < 1e-6);
        assert!((f64::from(*x) - r).abs() < 1e-5);
    }
}

#[test]
fn rank_cut_is_torchs_pinv_tolerance_for_f32() {
    let d = 32;
    let a: Vec<f32> = (0..d).map(|i| (i as f32 * 0.37).sin() + 0.1).collect();
    let b: Vec<f32> = (0..d).map(|i| (i as f32 * 1.91).cos()).collect();
    let norm_a = a.iter().map(|x| x * x).sum::<f32>().sqrt();
    // Column 2 = a + eps * b: its second singular value is about eps |b| / sqrt(2) (relative to
    // sigma_max ~ sqrt(2) |a|), kept above 32 * f32::EPSILON * sigma_max and cut below.
    for (eps, rank) in [(1e-2f32, 2), (1e-3, 2), (1e-8, 1), (0.0, 1)] {
        let f = Mat::<f32>::from_fn(d, 2, |i, j| if j == 0 { a[i] } else { a[i] + eps * b[i] });
        let s = Subspace::from_templates(f.as_ref()).unwrap();
        assert_eq!(s.rank(), rank, "eps {eps} (|a| = {norm_a}): singular values {:?}", s.singular_values());
    }
}

#[test]
fn degenerate_templates_give_invalid_subspaces_that_never_win() {
    let d = 4;
    let zero = Subspace::from_templates(Mat::<f32>::zeros(d, 4).as_ref()).unwrap();
    assert!(!zero.is_valid());
    let none = Subspace::from_templates(Mat::<f32>::zeros(d, 0).as_ref()).unwrap();
    assert!(!none.is_valid());
    assert_eq!(zero.similarity(&[1.0, 2.0, 3.0, 4.0]).unwrap(), 0.0);
    let nan = Mat::<f32>::from_fn(d, 2, |i, j| if (i, j) == (2, 1) { f32::NAN } else { 1.0 });
    assert!(matches!(
        Subspace::from_templates(nan.as_ref()),
        Err(SubspaceError::NonFiniteTemplate { point: 0, template: 1, channel: 2, .. })
    ));
    assert!(matches!(Subspace::from_templates(Mat::<f32>::zeros(0, 3).as_ref()), Err(SubspaceError::Empty { .. })));

    let mut rng = rng(12);
    let map = random_map(&mut rng, 6, 6, d);
    let good = Subspace::from_templates(random_templates(&mut rng, d, 2).as_ref()).unwrap();
    let set = SubspaceSet::new(d, &[zero.clone(), good, zero]).unwrap();
    let peaks = search(&map, &set, &SearchConfig::default()).unwrap();
    assert!(peaks[0].is_none() && peaks[2].is_none() && peaks[1].is_some());
    assert_eq!(top_k(&peaks, 3), vec![1]);
}

#[test]
fn bank_ignores_hidden_entries_and_rejects_nan_in_visible_ones() {
    let d = 3;
    // Point 0: template 0 visible, template 1 hidden (NaN); point 1: both visible, one NaN.
    let data = vec![1.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, 0.0, 1.0, 0.0, 0.0, f32::NAN, 1.0];
    let err = TemplateBank::new(d, 2, 2, data.clone(), vec![true, false, true, true]).unwrap_err();
    assert!(matches!(err, SubspaceError::NonFiniteTemplate { point: 1, template: 1, channel: 1, .. }));
    let bank = TemplateBank::new(d, 2, 2, data, vec![true, false, true, false]).unwrap();
    assert_eq!(bank.embedding(0, 1), &[0.0, 0.0, 0.0]);
    let subsets = TemplateSubsets::from_lists(&bank, &[(0, vec![0]), (1, vec![0]), (1, vec![])]).unwrap();
    let set = SubspaceSet::from_bank(&bank, &subsets).unwrap();
    assert_eq!((set.rank(0), set.rank(1), set.rank(2)), (1, 1, 0));
    assert!(matches!(
        TemplateSubsets::from_lists(&bank, &[(0, vec![1])]),
        Err(SubspaceError::InvalidSubset { point: 0, .. })
    ));
    assert!(matches!(
        TemplateSubsets::from_lists(&bank, &[(0, vec![5])]),
        Err(SubspaceError::TemplateOutOfRange { point: 0, template: 5, templates: 2 })
    ));
    assert!(matches!(
        TemplateSubsets::from_lists(&bank, &[(2, vec![0])]),
        Err(SubspaceError::PointOutOfRange { index: 2, len: 2 })
    ));
    assert!(matches!(
        TemplateBank::new(d, 2, 2, vec![0.0; 11], vec![true; 4]),
        Err(SubspaceError::LengthMismatch { expected: 12, got: 11, .. })
    ));
}

#[test]
fn mixed_ranks_share_one_stacked_basis() {
    let mut rng = rng(13);
    let d = 16;
    let fs: Vec<Mat<f32>> = [1, 4, 2, 3].iter().map(|&t| random_templates(&mut rng, d, t)).collect();
    let subspaces: Vec<Subspace> = fs.iter().map(|f| Subspace::from_templates(f.as_ref()).unwrap()).collect();
    let set = SubspaceSet::new(d, &subspaces).unwrap();
    assert_eq!(set.cols_per_point(), 4);
    let map = random_map(&mut rng, 12, 10, d);
    let peaks = search(&map, &set, &SearchConfig::default().with_tile_points(1)).unwrap();
    for (f, p) in fs.iter().zip(&peaks) {
        let max = reference_heatmap(&map, f).into_iter().fold(f64::MIN, f64::max);
        assert!((f64::from(p.unwrap().value) - max).abs() < 1e-5);
    }
}
