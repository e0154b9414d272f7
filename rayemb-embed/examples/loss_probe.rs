//! Times the fused subspace InfoNCE of one query (`subspace_info_nce_cells`) at training sizes:
//! 40 points, 4 templates, D = 32, 32 x 32 cells scored at 128 x 128 pixels, τ = 1e-4; a
//! training step runs it for 6 queries at once.
//!
//! `cargo run --release -p rayemb-embed --example loss_probe -- [SPREAD]`: embeddings are
//! `1 + SPREAD · u` with `u` seeded uniform in [-1, 1]; a small spread (0.01) makes the logits
//! nearly equal, as early in training, so that every pixel's exponential counts. `REPS` (default
//! 3) sets the number of timed passes (more for a profiler).
use candle_core::{Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dev = Device::Cpu;
    let spread: f32 = std::env::args().nth(1).map(|s| s.parse().unwrap_or(1.0)).unwrap_or(1.0);
    let (n, t, d, h) = (40, 4, 32, 32);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut near_one =
        |len: usize| -> Vec<f32> { (0..len).map(|_| 1.0 + spread * rng.random_range(-1f32..1f32)).collect() };
    let f = Tensor::from_vec(near_one(n * t * d), (n, t, d), &dev)?;
    let mask = Tensor::ones((n, t), candle_core::DType::F32, &dev)?;
    let basis = rayemb_embed::gram_schmidt(&f, &mask)?;
    let raw = Var::from_tensor(&Tensor::from_vec(near_one(h * h * d), (h, h, d), &dev)?)?;
    let targets: Vec<u32> = (0..n as u32).map(|i| i * 300).collect();
    for _ in 0..std::env::var("REPS").ok().and_then(|s| s.parse().ok()).unwrap_or(3) {
        let t0 = Instant::now();
        let l =
            rayemb_embed::subspace_info_nce_cells(&basis, raw.as_tensor(), (128, 128), &targets, 1e-4)?.sum_all()?;
        let v = l.to_scalar::<f32>()?;
        let t1 = Instant::now();
        let _g = l.backward()?;
        let t2 = Instant::now();
        println!(
            "spread {spread}: loss {v:.1} fwd {:.1} ms bwd {:.1} ms",
            (t1 - t0).as_secs_f64() * 1e3,
            (t2 - t1).as_secs_f64() * 1e3
        );
    }
    Ok(())
}
