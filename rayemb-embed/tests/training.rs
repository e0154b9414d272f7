//! Training on a tiny phantom: the loss falls, runs are deterministic, checkpoints resume the same
//! run, and weights round-trip and refuse a mismatch.
#![allow(clippy::unwrap_used, clippy::expect_used)] // helpers outside #[test] functions

use candle_core::{DType, Device, Tensor};
use rayemb_drr::Phantom;
use rayemb_embed::{EmbedError, Encoder, EncoderConfig, TrainConfig, Trainer, TrainingScene, Weights};
use rayemb_geom::TemplateGrid;

fn tiny_encoder() -> EncoderConfig {
    EncoderConfig::default().with_input_size(32).with_widths([4, 8, 8, 8], 8).with_embedding_dim(8)
}

fn tiny_config(steps: usize) -> TrainConfig {
    let mut c = TrainConfig::default().with_steps(steps).with_seed(5).with_optimiser(3e-3, 0.05);
    c.image_size = 32;
    c.queries_per_step = 2;
    c.points_per_query = 12;
    c.validate_every = 0;
    c.validation_views = 4;
    c.checkpoint_every = 0;
    c.grid = TemplateGrid::default().with_steps(4, 3);
    c
}

fn scene() -> TrainingScene {
    let p = Phantom::builder().seed(2).dims([40, 40, 40]).build().unwrap();
    TrainingScene::new(&p.attenuation().unwrap(), &p.bone_mask(), 2000, 1).unwrap()
}

#[test]
fn a_few_steps_reduce_the_validation_loss() {
    let mut t = Trainer::new(tiny_encoder(), tiny_config(40), [scene()]).unwrap();
    let before = t.validation_loss().unwrap();
    let log = t.run(None, |_| {}).unwrap();
    let after = t.validation_loss().unwrap();
    assert_eq!(log.len(), 40);
    assert!(log.iter().all(|r| r.loss.is_finite()));
    assert!(after < 0.9 * before, "validation InfoNCE {before} -> {after}");
}

fn outputs(enc: &Encoder) -> Vec<f32> {
    let x = Tensor::arange(0f32, (2 * 32 * 32) as f32, &Device::Cpu).unwrap().reshape((2, 32, 32)).unwrap();
    let x = (x / 2048.0).unwrap();
    enc.forward(&x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn training_is_deterministic_and_resumes_exactly() {
    let mut a = Trainer::new(tiny_encoder(), tiny_config(4), [scene()]).unwrap();
    a.run(None, |_| {}).unwrap();
    let mut b = Trainer::new(tiny_encoder(), tiny_config(4), [scene()]).unwrap();
    b.run(None, |_| {}).unwrap();
    assert_eq!(outputs(a.encoder()), outputs(b.encoder()));

    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("c.safetensors");
    let mut c = Trainer::new(tiny_encoder(), tiny_config(2), [scene()]).unwrap();
    c.run(Some(&ckpt), |_| {}).unwrap();
    let mut d = Trainer::resume(&ckpt, tiny_config(4), [scene()]).unwrap();
    assert_eq!(d.steps_done(), 2);
    d.run(None, |_| {}).unwrap();
    let (x, y) = (outputs(a.encoder()), outputs(d.encoder()));
    let worst = x.iter().zip(&y).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
    assert!(worst < 1e-5, "resumed run differs by {worst}");
}

#[test]
fn weights_round_trip_and_refuse_mismatches() {
    let enc = Encoder::new(tiny_encoder(), 3, &Device::Cpu).unwrap();
    let w = Weights { encoder: enc.clone(), preprocess: Default::default(), training: serde_json::json!({"x": 1}) };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("w.safetensors");
    w.save(&path).unwrap();
    let back = Weights::load(&path, &Device::Cpu).unwrap();
    assert_eq!(outputs(&back.encoder), outputs(&enc));
    assert_eq!(back.training["x"], 1);

    // A configuration that does not match the tensors (D = 16 but 8-wide output weights).
    let bytes = std::fs::read(&path).unwrap();
    // Patched byte for byte: the tensor data is not UTF-8, and the header length must not change.
    let key = b"\\\"embedding_dim\\\":8";
    let at = bytes.windows(key.len()).position(|w| w == key).expect("the config is in the header");
    let mut patched = bytes.clone();
    patched[at + key.len() - 1] = b'9';
    let err = Weights::from_bytes(&patched, "patched".as_ref(), &Device::Cpu).unwrap_err();
    assert!(matches!(err, EmbedError::Weights { .. }) && err.to_string().contains("head.out"), "{err}");
    // Truncated and foreign files.
    assert!(Weights::from_bytes(&bytes[..bytes.len() / 2], "cut".as_ref(), &Device::Cpu).is_err());
    assert!(Weights::from_bytes(b"not safetensors", "junk".as_ref(), &Device::Cpu).is_err());
    // Nothing half-written: saving into a missing directory fails and leaves no file.
    assert!(w.save(dir.path().join("missing/w.safetensors")).is_err());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    let _ = DType::F32;
}

#[test]
fn the_learning_rate_decays_by_cosine_and_bad_rates_are_refused() {
    let c = tiny_config(10).with_final_lr_fraction(0.1);
    let rates: Vec<f64> = (0..=10).map(|s| c.learning_rate_at(s)).collect();
    assert!(rates.windows(2).all(|w| w[1] < w[0]), "{rates:?}");
    assert!((rates[5] - 0.55 * c.learning_rate).abs() < 1e-12); // halfway: the mean of the ends
    assert!((rates[10] - 0.1 * c.learning_rate).abs() < 1e-12);
    for bad in [-0.5, f64::NAN] {
        let r = Trainer::new(tiny_encoder(), tiny_config(2).with_final_lr_fraction(bad), [scene()]);
        assert!(matches!(r, Err(EmbedError::Config { .. })), "{bad}");
    }
}
