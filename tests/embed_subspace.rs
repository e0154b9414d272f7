//! The training loss's differentiable subspace (Gram-Schmidt in candle) against the inference
//! subspace (faer's SVD with pinv's rank cut, rayemb-subspace): the same similarities.

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayemb::embed::{gram_schmidt, subspace_similarity};
use rayemb::subspace::Subspace;

#[test]
fn gram_schmidt_similarity_matches_the_svd_subspace() {
    let (n, t, d, p) = (20usize, 4usize, 32usize, 50usize);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut f: Vec<f32> = (0..n * t * d).map(|_| rng.random_range(-1.0..1.0)).collect();
    // Point 3: its last template repeats its first (rank 3); point 4: only two templates seen.
    for k in 0..d {
        f[(3 * t + 3) * d + k] = f[(3 * t) * d + k];
    }
    let mut mask = vec![1f32; n * t];
    mask[4 * t + 2] = 0.0;
    mask[4 * t + 3] = 0.0;
    let e: Vec<f32> = (0..p * d).map(|_| rng.random_range(-1.0..1.0)).collect();
    let dev = Device::Cpu;
    let basis = gram_schmidt(
        &Tensor::from_vec(f.clone(), (n, t, d), &dev).unwrap(),
        &Tensor::from_vec(mask.clone(), (n, t), &dev).unwrap(),
    )
    .unwrap();
    let ours = subspace_similarity(&basis, &Tensor::from_vec(e.clone(), (p, d), &dev).unwrap())
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    for i in 0..n {
        // Columns of the visible templates, D x T' column-major for faer.
        let cols: Vec<usize> = (0..t).filter(|k| mask[i * t + k] > 0.0).collect();
        let mut m = Vec::with_capacity(d * cols.len());
        for k in &cols {
            m.extend_from_slice(&f[(i * t + k) * d..(i * t + k + 1) * d]);
        }
        let sub = Subspace::from_templates(faer::MatRef::from_column_major_slice(&m, d, cols.len())).unwrap();
        for x in 0..p {
            let reference = sub.similarity(&e[x * d..(x + 1) * d]).unwrap();
            assert!((ours[i][x] - reference).abs() < 1e-4, "point {i} pixel {x}: {} vs {reference}", ours[i][x]);
        }
    }
}
