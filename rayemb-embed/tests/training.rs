//! Training on a tiny phantom: the loss falls, runs are deterministic, checkpoints resume the same
//! run, and weights round-trip and refuse a mismatch.
#![allow(clippy::unwrap_used, clippy::expect_used)] // helpers outside #[test] functions

use candle_core::{DType, Device, Tensor};
use rayemb_drr::Phantom;
use rayemb_embed::{EmbedError, Encoder, EncoderConfig, TrainConfig, Trainer, TrainingScene, Weights};
use rayemb_geom::TemplateGrid;
use rayemb_image::OutsideFov;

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

/// The weights file `bytes` with the last byte of the header's JSON `key` (escaped, as it sits in
/// the metadata string) replaced by `value`: byte for byte, because the tensor data is not UTF-8
/// and the header length must not change.
fn patch_header(bytes: &[u8], key: &[u8], value: u8) -> Vec<u8> {
    let at = bytes.windows(key.len()).position(|w| w == key).expect("the key is in the header");
    let mut patched = bytes.to_vec();
    patched[at + key.len() - 1] = value;
    patched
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
    let back = Weights::load(&path).unwrap();
    assert_eq!(outputs(&back.encoder), outputs(&enc));
    assert_eq!(back.training["x"], 1);

    // A configuration that does not match the tensors (D = 16 but 8-wide output weights).
    let bytes = std::fs::read(&path).unwrap();
    let patched = patch_header(&bytes, b"\\\"embedding_dim\\\":8", b'9');
    let err = Weights::from_bytes(&patched, "patched".as_ref()).unwrap_err();
    assert!(matches!(err, EmbedError::Weights { .. }) && err.to_string().contains("head.out"), "{err}");
    // Truncated and foreign files.
    assert!(Weights::from_bytes(&bytes[..bytes.len() / 2], "cut".as_ref()).is_err());
    assert!(Weights::from_bytes(b"not safetensors", "junk".as_ref()).is_err());
    // Nothing half-written: saving into a missing directory fails and leaves no file.
    assert!(w.save(dir.path().join("missing/w.safetensors")).is_err());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    let _ = DType::F32;
}

#[test]
fn a_stride_two_encoder_trains_and_its_weights_say_so() {
    let config = tiny_encoder().with_output_stride(2);
    let mut t = Trainer::new(config.clone(), tiny_config(40), [scene()]).unwrap();
    let before = t.validation_loss().unwrap();
    t.run(None, |_| {}).unwrap();
    let after = t.validation_loss().unwrap();
    assert!(after < 0.9 * before, "validation InfoNCE {before} -> {after}");
    let x = Tensor::zeros((1, 32, 32), DType::F32, &Device::Cpu).unwrap();
    assert_eq!(t.encoder().forward(&x).unwrap().dims(), &[1, 16, 16, 8]);

    let w = Weights { encoder: t.encoder().clone(), preprocess: Default::default(), training: serde_json::Value::Null };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("w.safetensors");
    w.save(&path).unwrap();
    let back = Weights::load(&path).unwrap();
    assert_eq!(back.encoder.config(), &config);
    assert_eq!(outputs(&back.encoder), outputs(t.encoder()));
    // The same tensors under a stride-4 configuration: the extra level is named as unexpected.
    let patched = patch_header(&std::fs::read(&path).unwrap(), b"\\\"output_stride\\\":2", b'4');
    let err = Weights::from_bytes(&patched, "patched".as_ref()).unwrap_err();
    assert!(err.to_string().contains("fpn.lateral2"), "{err}");
    // A configuration written before the field existed reads as stride 4; other strides are refused.
    let old = r#"{"embedding_dim":32,"input_size":128,"widths":[16,32,64,128],"fpn_width":64,"groups":4}"#;
    assert_eq!(serde_json::from_str::<EncoderConfig>(old).unwrap().output_stride(), 4);
    assert!(Encoder::new(tiny_encoder().with_output_stride(8), 0, &Device::Cpu).is_err());
}

#[test]
fn the_contrast_volume_decides_what_the_bone_multiplier_scales() {
    let p = Phantom::builder().seed(2).dims([40, 40, 40]).build().unwrap();
    let (mu, bone) = (p.attenuation().unwrap(), p.bone_mask());
    let labels = TrainingScene::new(&mu, &bone, 200, 1).unwrap();
    let mut bone_part = mu.clone();
    for (v, b) in bone_part.data_mut().iter_mut().zip(bone.data()) {
        if !*b {
            *v = 0.0;
        }
    }
    // Naming the labelled bones' attenuation as the contrast is the default scene.
    let same = labels.clone().with_contrast(&bone_part).unwrap();
    // Half of it: the multiplier acts half as strongly.
    let half = labels.clone().with_contrast(&bone_part.map(|v| 0.5 * v)).unwrap();
    let det = rayemb_geom::Detector::square(32, 300.0, 1020.0).unwrap();
    let aug = rayemb_embed::Augmentation {
        noise: [0.0, 0.0],
        blur: [0.0, 0.0],
        gamma: [1.0, 1.0],
        bone_multiplier: [3.0, 3.0],
        ..Default::default()
    };
    let view = |s: &TrainingScene| s.synthetic_view(&aug, &det, 4).unwrap().1.into_data();
    let (a, b, c) = (view(&labels), view(&same), view(&half));
    let gap = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
    assert!(gap(&a, &b) < 1e-4, "same contrast differs by {}", gap(&a, &b));
    assert!(gap(&a, &c) > 1e-2, "half the contrast changed nothing ({})", gap(&a, &c));
    // Contrast beyond the attenuation or negative is refused.
    assert!(labels.clone().with_contrast(&mu.map(|v| v + 1.0)).is_err());
    assert!(labels.with_contrast(&mu.map(|v| -v - 1.0)).is_err());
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

#[test]
fn a_time_budget_can_end_the_decay_of_the_rate() {
    // A budget far shorter than one step: the run stops after its first step, and with the
    // decay tied to the budget that step already uses the final rate.
    let mut c = tiny_config(1000).with_final_lr_fraction(0.1);
    c.time_budget_s = Some(1e-9);
    let steps_only = Trainer::new(tiny_encoder(), c.clone(), [scene()]).unwrap().run(None, |_| {}).unwrap();
    assert_eq!(steps_only.len(), 1);
    assert!((steps_only[0].learning_rate - c.learning_rate).abs() < 1e-12, "{:?}", steps_only[0]);
    c.decay_over_time_budget = true;
    let by_time = Trainer::new(tiny_encoder(), c.clone(), [scene()]).unwrap().run(None, |_| {}).unwrap();
    assert_eq!(by_time.len(), 1);
    assert!((by_time[0].learning_rate - 0.1 * c.learning_rate).abs() < 1e-12, "{:?}", by_time[0]);
}

#[test]
fn a_zoomed_trainer_learns_on_windows_and_its_weights_embed_in_windows() {
    let config = tiny_config(40).with_zoom(2);
    let mut t = Trainer::new(tiny_encoder(), config.clone(), [scene()]).unwrap();
    let before = t.validation_loss().unwrap();
    t.run(None, |_| {}).unwrap();
    let after = t.validation_loss().unwrap();
    assert!(after < 0.9 * before, "validation InfoNCE {before} -> {after}");
    let w = t.weights("phantom");
    assert_eq!((w.preprocess.zoom, w.preprocess.image_size(32)), (2, 64));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("w.safetensors");
    w.save(&path).unwrap();
    assert_eq!(Weights::load(&path).unwrap().preprocess.zoom, 2);
    // Preprocessing written before the field existed reads as whole images.
    let old: rayemb_embed::Preprocess =
        serde_json::from_str(r#"{"log_transform":false,"normalization":"MinMax"}"#).unwrap();
    assert_eq!(old.zoom, 1);
    assert!(Trainer::new(tiny_encoder(), tiny_config(1).with_zoom(0), [scene()]).is_err());

    // A 64 px image in 32 px windows (3 x 3, overlapping by half): each cell comes from the
    // window it lies most centrally in, as that window alone (min-max normalised) embeds it.
    let enc = t.encoder();
    let img: Vec<f32> = (0..64 * 64).map(|i| (((i % 64) * 7 + (i / 64) * 3) % 23) as f32).collect();
    let raw = enc.embed_raw_windows(&[&img], 64, 4).unwrap();
    let (d, big, h) = (8, 16, 8);
    assert_eq!(raw.len(), big * big * d);
    let window = |r0: usize, c0: usize| {
        let mut v: Vec<f32> = (0..32).flat_map(|r| img[(r0 + r) * 64 + c0..(r0 + r) * 64 + c0 + 32].to_vec()).collect();
        let (lo, hi) = v.iter().fold((f32::MAX, f32::MIN), |(a, b), x| (a.min(*x), b.max(*x)));
        v.iter_mut().for_each(|x| *x = (*x - lo) / (hi - lo));
        enc.embed_raw(&[&v], 1).unwrap()
    };
    let cell = |raw: &[f32], n: usize, r: usize, c: usize| raw[(r * n + c) * d..(r * n + c + 1) * d].to_vec();
    let (top_left, centre, bottom_right) = (window(0, 0), window(16, 16), window(32, 32));
    assert_eq!(cell(&raw, big, 0, 0), cell(&top_left, h, 0, 0));
    assert_eq!(cell(&raw, big, 5, 2), cell(&top_left, h, 5, 2));
    assert_eq!(cell(&raw, big, 7, 8), cell(&centre, h, 3, 4));
    assert_eq!(cell(&raw, big, 15, 15), cell(&bottom_right, h, 7, 7));
    assert_ne!(cell(&raw, big, 7, 8), cell(&top_left, h, 7, 7)); // not the window's border cell
    // The input size itself is plain embedding; other sides are refused.
    assert_eq!(enc.embed_raw_windows(&[&img[..1024]], 32, 1).unwrap(), enc.embed_raw(&[&img[..1024]], 1).unwrap());
    assert!(enc.embed_raw_windows(&[&img], 48, 1).is_err());
}

/// Physically simulated views (`Augmentation::physics`): training on them runs, is seeded, and
/// the loss stays finite; a share of 0 leaves a run exactly as it was.
#[test]
fn training_on_physically_simulated_views_runs_and_is_seeded() {
    let mut physics = tiny_config(6);
    physics.augmentation.physics = 1.0;
    let run = |c: &TrainConfig| {
        let mut t = Trainer::new(tiny_encoder(), c.clone(), [scene()]).unwrap();
        let log = t.run(None, |_| {}).unwrap();
        (log.iter().map(|r| r.loss).collect::<Vec<_>>(), outputs(t.encoder()))
    };
    let (a, b) = (run(&physics), run(&physics));
    assert!(a.0.iter().all(|l| l.is_finite()), "{:?}", a.0);
    assert_eq!(a, b);
    let plain = run(&tiny_config(6));
    assert_ne!(plain.0, a.0, "physics changes the views");
    let mut zero = tiny_config(6);
    zero.augmentation.physics = 0.0;
    assert_eq!(run(&zero), plain);
    // The body beyond the scan: a share of 0 leaves a physics run as it was, 1 changes it.
    let mut extended = physics.clone();
    extended.augmentation.body_extension = 0.0;
    assert_eq!(run(&extended), a);
    extended.augmentation.body_extension = 1.0;
    let c = run(&extended);
    assert!(c.0.iter().all(|l| l.is_finite()), "{:?}", c.0);
    assert_ne!(c.0, a.0, "the body beyond the scan changes the views");
}

/// `TrainingScene::physical_view` with the body extended: a view across the scan's end sees
/// tissue where the scan alone leaves air, and the scan's own middle is unchanged.
#[test]
fn physical_view_continues_the_body_beyond_the_scan() {
    use rayemb_physics::{Display, PhysicsConfig};
    // A short scan (160 mm across) in a field that reaches past its ends.
    let p = Phantom::builder().seed(2).dims([32, 32, 32]).field_mm(160.0).build().unwrap();
    let s = TrainingScene::new(&p.attenuation().unwrap(), &p.bone_mask(), 200, 1).unwrap();
    let mut config = PhysicsConfig { scatter: None, display: Display::Raw, ..PhysicsConfig::default() };
    config.exposure.noise = false;
    config.detector.saturation = None;
    // Lateral, so that the long axis (world z) runs across the detector's rows.
    let view = rayemb_geom::CArmPose::new(std::f64::consts::FRAC_PI_2, 0.0, 0.0, 850.0, s.isocenter());
    let cam =
        rayemb_geom::Camera::new(rayemb_geom::Detector::square(48, 400.0, 1020.0).unwrap(), view.world_to_camera());
    let (plain, _) = s.physical_view(&cam, &config, false, OutsideFov::Lowest, 1).unwrap();
    let (longer, _) = s.physical_view(&cam, &config, true, OutsideFov::Lowest, 1).unwrap();
    // Normalised line integrals: count the pixels that see any matter at all.
    let with_matter = |img: &rayemb_image::Image| img.data().iter().filter(|v| **v > 0.05).count();
    let (a, b) = (with_matter(&plain), with_matter(&longer));
    assert!(b as f64 > 1.1 * a as f64, "{a} pixels see matter without the extension, {b} with it");
    assert!(longer.data().iter().all(|v| v.is_finite()));
}

/// `TrainingScene::physical_view` behind collimator blades: with `OutsideFov::Lowest` the pixels
/// outside are 0, with `Nearest` each repeats a pixel inside next to the field's edge; inside the
/// field the two are the same image. And a trainer fills its physical views as its encoder says.
#[test]
fn physical_view_fills_outside_the_field_of_view_as_the_encoder_was_trained() {
    use rayemb_physics::{Collimator, PhysicsConfig};
    let p = Phantom::builder().seed(3).dims([32, 32, 32]).build().unwrap();
    let s = TrainingScene::new(&p.attenuation().unwrap(), &p.bone_mask(), 200, 1).unwrap();
    let mut config = PhysicsConfig {
        scatter: None,
        collimator: Some(Collimator { blades: [0.3, 0.0, 0.25, 0.0], leakage: 0.01 }),
        ..PhysicsConfig::default()
    };
    config.exposure.noise = false;
    let view = rayemb_geom::CArmPose::new(0.0, 0.0, 0.0, 850.0, s.isocenter());
    let cam =
        rayemb_geom::Camera::new(rayemb_geom::Detector::square(48, 300.0, 1020.0).unwrap(), view.world_to_camera());
    let (flat, fov) = s.physical_view(&cam, &config, false, OutsideFov::Lowest, 1).unwrap();
    let (near, fov2) = s.physical_view(&cam, &config, false, OutsideFov::Nearest, 1).unwrap();
    assert_eq!(fov.data(), fov2.data());
    let outside: Vec<usize> = (0..fov.data().len()).filter(|i| fov.data()[*i] < 0.5).collect();
    assert!(outside.len() > 48 * 20, "the blades cover {} pixels", outside.len());
    let inside = |img: &rayemb_image::Image| -> Vec<f32> {
        img.data().iter().zip(fov.data()).filter(|(_, w)| **w >= 0.5).map(|(v, _)| *v).collect()
    };
    assert_eq!(inside(&flat), inside(&near));
    assert!(outside.iter().all(|i| flat.data()[*i] == 0.0));
    // Along the first row inside the top blade's edge, the rows above it repeat it.
    let first = (0..48).find(|r| fov.get(*r, 47) >= 0.5).unwrap();
    assert!(first > 0);
    for c in 0..48 {
        if fov.get(first, c) >= 0.5 {
            assert_eq!(near.get(0, c), near.get(first, c), "column {c}");
        }
    }
    assert!(outside.iter().any(|i| near.data()[*i] > 0.0));

    // A trainer with a `Nearest` encoder trains on other images than one with `Lowest`
    // (physical views only, so some are collimated).
    let mut physics = tiny_config(4);
    physics.augmentation.physics = 1.0;
    let losses = |fill: OutsideFov| {
        let mut t = Trainer::new(tiny_encoder().with_outside_fov(fill), physics.clone(), [scene()]).unwrap();
        t.run(None, |_| {}).unwrap().iter().map(|r| r.loss).collect::<Vec<_>>()
    };
    assert_ne!(losses(OutsideFov::Lowest), losses(OutsideFov::Nearest));
}

#[test]
fn a_weights_file_larger_than_the_limit_is_refused_before_it_is_read() {
    // A sparse file of 1 GiB + 1 byte.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("huge.safetensors");
    std::fs::File::create(&path).unwrap().set_len((1 << 30) + 1).unwrap();
    let err = Weights::load(&path).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, EmbedError::Weights { .. }) && msg.contains("1073741825 bytes"), "{msg}");
}
