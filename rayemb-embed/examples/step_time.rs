//! Times the training step of the default encoder and recipe (6 queries and 4 templates at
//! 128 px, 40 points per query, the subspace InfoNCE over all pixels at τ = 1e-4, gradient
//! clipping at 10 and Adam) on a phantom, with nothing rendered meanwhile
//! ([`Trainer::time_steps`]), and prints one JSON line: the median forward, backward, optimiser
//! and whole-step milliseconds and the hand-written kernels' share.
//!
//! `cargo run --release -p rayemb-embed --example step_time -- [REPEATS=20]`; threads follow
//! `RAYON_NUM_THREADS` (default: every core). `scripts/step-time-vs-torch` runs it beside the
//! PyTorch reference of the same step.
use rayemb_drr::Phantom;
use rayemb_embed::{EncoderConfig, TrainConfig, Trainer, TrainingScene, take_kernel_times};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let repeats: usize = match std::env::args().nth(1) {
        Some(s) => s.parse().map_err(|_| format!("REPEATS must be a count, got {s:?}"))?,
        None => 20,
    }
    .max(1);
    let phantom = Phantom::builder().build()?;
    let scene = TrainingScene::new(&phantom.attenuation()?, &phantom.bone_mask(), 20_000, 0)?;
    let config = TrainConfig::default().with_steps(repeats + 3).with_seed(0);
    let mut trainer = Trainer::new(EncoderConfig::default(), config, [scene])?;
    trainer.time_steps(3)?; // warm-up: allocator, thread pools
    take_kernel_times();
    let log = trainer.time_steps(repeats)?;
    let k = take_kernel_times();
    let per = |ms: f64| ms / repeats as f64;
    let total: Vec<f64> = log.iter().map(|r| r.forward_ms + r.backward_ms + r.optimizer_ms).collect();
    let line = serde_json::json!({
        "implementation": "rayemb (candle + hand-written kernels)",
        "threads": rayon::current_num_threads(),
        "parameters": trainer.encoder().num_parameters(),
        "repeats": repeats,
        "step_ms_median": median(total.clone()),
        "step_ms_min": total.iter().copied().fold(f64::INFINITY, f64::min),
        "forward_ms_median": median(log.iter().map(|r| r.forward_ms).collect()),
        "backward_ms_median": median(log.iter().map(|r| r.backward_ms).collect()),
        "optimizer_ms_median": median(log.iter().map(|r| r.optimizer_ms).collect()),
        "kernel_ms_per_step_summed_over_threads": {
            "conv_forward": per(k.conv_forward_ms), "conv_backward": per(k.conv_backward_ms),
            "norm_forward": per(k.norm_forward_ms), "norm_backward": per(k.norm_backward_ms),
            "loss_forward": per(k.loss_forward_ms), "loss_backward": per(k.loss_backward_ms),
        },
        "first_loss": log[0].loss,
        "last_loss": log[log.len() - 1].loss,
    });
    println!("{line}");
    Ok(())
}
