//! Helpers shared by the integration tests: seeded random data and an independent f64 reference
//! of the paper's formula built with nalgebra (P = F F^+, cos(e, P e)).
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use faer::Mat;
use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayemb_subspace::EmbeddingMap;

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Uniform values in [-1, 1).
pub fn uniform(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random::<f32>() * 2.0 - 1.0).collect()
}

/// A white-noise query map (planar).
pub fn random_map(rng: &mut ChaCha8Rng, h: usize, w: usize, d: usize) -> EmbeddingMap {
    EmbeddingMap::from_planar(h, w, d, uniform(rng, h * w * d)).unwrap()
}

/// A random D x T template matrix.
pub fn random_templates(rng: &mut ChaCha8Rng, d: usize, t: usize) -> Mat<f32> {
    let v = uniform(rng, d * t);
    Mat::from_fn(d, t, |i, j| v[j * d + i])
}

/// The paper's projector in f64 with nalgebra: P = F F^+, with the pinv rank cut of torch for
/// f32 data (sigma > max(D, T) * eps_f32 * sigma_max).
pub fn reference_projector(f: &Mat<f32>) -> DMatrix<f64> {
    let (d, t) = (f.nrows(), f.ncols());
    let m = DMatrix::<f64>::from_fn(d, t, |i, j| f64::from(f[(i, j)]));
    let sigma_max = m.singular_values().max();
    if sigma_max == 0.0 {
        return DMatrix::zeros(d, d);
    }
    let tol = d.max(t) as f64 * f64::from(f32::EPSILON) * sigma_max;
    let pinv = m.clone().pseudo_inverse(tol).unwrap();
    &m * pinv
}

/// cos(e, P e) in f64 (0 when either is zero).
pub fn reference_similarity(p: &DMatrix<f64>, e: &[f32]) -> f64 {
    let e = nalgebra::DVector::<f64>::from_iterator(e.len(), e.iter().map(|&v| f64::from(v)));
    let pe = p * &e;
    let den = e.norm() * pe.norm();
    if den == 0.0 { 0.0 } else { e.dot(&pe) / den }
}

/// The reference heatmap of one template matrix over a map, row-major.
pub fn reference_heatmap(map: &EmbeddingMap, f: &Mat<f32>) -> Vec<f64> {
    let p = reference_projector(f);
    (0..map.height())
        .flat_map(|r| (0..map.width()).map(move |c| (r, c)))
        .map(|(r, c)| reference_similarity(&p, &map.embedding(r, c).unwrap()))
        .collect()
}
