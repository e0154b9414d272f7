//! Times the fused cell-resolution subspace InfoNCE at training sizes.
use candle_core::{Device, Tensor, Var};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dev = Device::Cpu;
    let spread: f32 = std::env::args().nth(1).map(|s| s.parse().unwrap_or(1.0)).unwrap_or(1.0);
    let (n, t, d, h) = (40, 4, 32, 32);
    let f = (Tensor::rand(-1f32, 1f32, (n, t, d), &dev)? * spread as f64)?;
    let mask = Tensor::ones((n, t), candle_core::DType::F32, &dev)?;
    let basis = rayemb_embed::gram_schmidt(&(f + 1.0)?, &mask)?;
    let raw = Var::from_tensor(&((Tensor::rand(-1f32, 1f32, (h, h, d), &dev)? * spread as f64)? + 1.0)?)?;
    let targets: Vec<u32> = (0..n as u32).map(|i| i * 300).collect();
    for _ in 0..3 {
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
