//! Times one forward + backward pass of the default encoder on a batch of 128 x 128 images.
use candle_core::{DType, Device, Tensor};
use rayemb_embed::{Encoder, EncoderConfig};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dev = Device::Cpu;
    let enc = Encoder::new(EncoderConfig::default(), 0, &dev)?;
    println!("params {}", enc.num_parameters());
    let b: usize = std::env::args().nth(1).map(|s| s.parse().unwrap_or(30)).unwrap_or(30);
    let x = Tensor::rand(0f32, 1f32, (b, 128, 128), &dev)?;
    for _ in 0..3 {
        let t0 = Instant::now();
        let y = enc.forward(&x)?;
        let t1 = Instant::now();
        let up = Encoder::upsample_to_pixels(&y, 128, 128)?;
        let loss = up.sqr()?.mean_all()?;
        let t2 = Instant::now();
        let g = loss.backward()?;
        let t3 = Instant::now();
        println!(
            "B={b}: forward {:.0} ms, upsample+loss {:.0} ms, backward {:.0} ms, grads {}",
            (t1 - t0).as_secs_f64() * 1e3,
            (t2 - t1).as_secs_f64() * 1e3,
            (t3 - t2).as_secs_f64() * 1e3,
            g.get_ids().count()
        );
        let _ = DType::F32;
        let t = rayemb_embed::take_kernel_times();
        println!(
            "  conv fwd {:.0} bwd {:.0}, gn fwd {:.0} bwd {:.0} ms",
            t.conv_forward_ms, t.conv_backward_ms, t.norm_forward_ms, t.norm_backward_ms
        );
    }
    Ok(())
}
