//! Trains a ray-embedding encoder, self-supervised, on the phantom or on a CT.
//!
//! ```text
//! # the phantom (seed 0), 128 x 128 DRRs:
//! cargo run --release --example train_encoder -- --out weights/phantom.safetensors --steps 3000
//! # the example CT, 2 x 2 x 1 block-averaged (1.4 mm voxels, finer than the 128 px query's
//! # 1.95 mm pixels at the isocentre), landmarks from its label map's bones, bone contrast varied
//! # as DiffDRR does (HU above 350 scaled), cosine decay of the rate:
//! cargo run --release --example train_encoder -- --ct data/cxr.nii.gz --mask data/mask.nii.gz \
//!     --downsample 2,2,1 --contrast hu --lr 1e-3 --final-lr-fraction 0.05 --out weights/cxr-stage1.safetensors --steps 3400
//! # ... then the shipped weights: 500 more steps with 80 bone points per query
//! cargo run --release --example train_encoder -- --ct data/cxr.nii.gz --mask data/mask.nii.gz \
//!     --downsample 2,2,1 --contrast hu --init weights/cxr-stage1.safetensors --points 80 --lr 3e-4 \
//!     --final-lr-fraction 0.05 --steps 500 --out weights/cxr.safetensors
//! ```
//! `--init W` fine-tunes existing weights instead of starting fresh; `--output-stride 2` adds a
//! stride-2 pyramid level (finer cells, about 20 % more time per step); `--zoom 2` renders views
//! at 256 px over the same 300 mm field and trains on 128 px windows of them (1.17 mm pixels, each
//! window half the field, placed around a bone point the step's queries and templates share),
//! for an encoder that sees 256 px images in 128 px windows (its weights' preprocessing says so).
//! `--points N` sets the bone points per query (the paper's 40).
//! Writes the weights (safetensors with the hyper-parameters as metadata, the training record
//! including `--downsample`, which `correspondence_eval` reads to render templates the same way), a
//! checkpoint next to them every `--checkpoint-every` steps (`--resume` continues from it) and a
//! JSON-lines metrics log (`<out>.metrics.jsonl`: step, loss, validation error in px, times).
//! With `RAYEMB_PROFILE=1` it also prints, per step, the milliseconds spent in each hand-written
//! kernel (convolution, group norm and fused loss, forward and backward).

use std::io::Write;
use std::path::PathBuf;

use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use rayemb::drr::{BONE_HU, BoneSource, Phantom, Volume};
use rayemb::embed::{
    AnatomyAugmentation, BoneContrast, EncoderConfig, SceneManifest, TrainConfig, Trainer, TrainingScene, Weights,
};

// Training frees and reallocates tens of megabytes of tensors per step; glibc's allocator hands
// blocks that large back to the kernel each time and faults them in again (about a tenth of the
// CPU time went to the kernel). mimalloc keeps them: 0.96-0.97 -> 0.88-0.91 s per step of the
// CT recipe over 60 steps, the same weights bit for bit.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Train a ray-embedding encoder.
#[derive(Parser)]
struct Args {
    /// Output weights file.
    #[arg(long)]
    out: PathBuf,
    /// A CT (NIfTI, HU) instead of the phantom.
    #[arg(long)]
    ct: Option<PathBuf>,
    /// Its bone mask: a TotalSegmentator label map or a binary 0/1 mask (all 0 and 1: binary),
    /// or `hu:T`; without it (and without --bone-hu) bones are voxels >= 350 HU.
    #[arg(long)]
    mask: Option<String>,
    /// Bone = voxels at or above this HU, instead of --mask.
    #[arg(long)]
    bone_hu: Option<f32>,
    /// Train on the scenes of this manifest (JSON: `{"scenes": [{"ct", "mask", "downsample",
    /// "contrast", "weight"} or {"phantom_seed", "weight"}, ...]}`, paths relative to it)
    /// instead of --ct or the phantoms.
    #[arg(long)]
    manifest: Option<PathBuf>,
    /// Vary each scene's anatomy (AnatomyAugmentation's defaults: scaling, smooth deformation,
    /// HU gain/offset, bone density, truncation, table and limbs removed, 1-3 mm spacing).
    #[arg(long)]
    anatomy: bool,
    /// Block-average the CT by these factors first (for example 4,4,2).
    #[arg(long, value_delimiter = ',')]
    downsample: Option<Vec<usize>>,
    /// What the bone-contrast augmentation scales: `labels` (the attenuation of the bone mask's
    /// voxels) or `hu` (DiffDRR's convention: the HU of voxels above 350 HU). CT only.
    #[arg(long, default_value = "labels")]
    contrast: String,
    /// Start from these weights (fine-tuning) instead of a fresh encoder; their architecture
    /// (output stride included) is kept.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Phantom seeds to train on (one scene each, alternating by step).
    #[arg(long, value_delimiter = ',', default_value = "0")]
    phantom_seeds: Vec<u64>,
    /// Optimiser steps.
    #[arg(long, default_value_t = 3000)]
    steps: usize,
    /// Seed of the run.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Learning rate (the paper: 1e-4).
    #[arg(long, default_value_t = 1e-4)]
    lr: f64,
    /// Cosine-decay the learning rate to this fraction of --lr at the last step (1: constant).
    #[arg(long, default_value_t = 1.0)]
    final_lr_fraction: f64,
    /// InfoNCE temperature (the paper: 1e-4).
    #[arg(long, default_value_t = 1e-4)]
    temperature: f64,
    /// Pixels per embedding cell of the encoder's raw output: 4 or 2 (one more pyramid level).
    #[arg(long, default_value_t = 4)]
    output_stride: usize,
    /// Queries per step.
    #[arg(long, default_value_t = 6)]
    queries: usize,
    /// Pixel scale: render views at `zoom` x 128 px over the 300 mm field and train on 128 px
    /// windows of them (finer pixels, smaller field per window).
    #[arg(long, default_value_t = 1)]
    zoom: usize,
    /// Bone points per query (the paper: 40).
    #[arg(long, default_value_t = 40)]
    points: usize,
    /// Validate every this many steps.
    #[arg(long, default_value_t = 100)]
    validate_every: usize,
    /// Checkpoint every this many steps.
    #[arg(long, default_value_t = 250)]
    checkpoint_every: usize,
    /// Stop after this many minutes (validating and saving as at the last step).
    #[arg(long)]
    minutes: Option<f64>,
    /// With --minutes: decay the learning rate over the minutes too (whichever of --steps and
    /// --minutes ends first ends the schedule), for fine-tuning a new CT under a time budget.
    #[arg(long, requires = "minutes")]
    decay_over_minutes: bool,
    /// Continue from the checkpoint (--checkpoint, or the one next to --out).
    #[arg(long)]
    resume: bool,
    /// Where checkpoints go (default: next to --out, `<out>.checkpoint.safetensors`).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
}

fn scenes(args: &Args) -> Result<(Vec<TrainingScene>, String), rayemb_dev::DevError> {
    if let Some(path) = &args.manifest {
        if args.ct.is_some() || args.mask.is_some() || args.bone_hu.is_some() || args.downsample.is_some() {
            return Err(
                "--manifest lists its own CTs, masks and downsampling: drop --ct/--mask/--bone-hu/--downsample".into(),
            );
        }
        let manifest = SceneManifest::load(path)?;
        let base = path.parent().unwrap_or(std::path::Path::new("."));
        let loaded = manifest.scenes(base, 50_000, args.seed)?;
        let names: Vec<String> = loaded.iter().map(|(n, s)| format!("{n} x{}", s.weight())).collect();
        return Ok((loaded.into_iter().map(|(_, s)| s).collect(), names.join("; ")));
    }
    match &args.ct {
        Some(path) => {
            let mut hu = Volume::from_nifti(path)?;
            let source = match (&args.mask, args.bone_hu) {
                (None, None) => BoneSource::HuThreshold(BONE_HU),
                (m, t) => rayemb_dev::bone_source(m.as_deref(), t)?,
            };
            let mut bone = source.mask_for(&hu)?;
            if let Some(f) = &args.downsample {
                let f: [usize; 3] = f.as_slice().try_into().map_err(|_| "--downsample takes three factors")?;
                hu = hu.downsample(f)?;
                bone = bone.downsample_majority(f)?;
            }
            let contrast: BoneContrast = args.contrast.parse()?;
            let scene = TrainingScene::from_ct(&hu, &bone, contrast, 50_000, args.seed)?;
            Ok((vec![scene], format!("{} ({:?} voxels)", path.display(), hu.dims())))
        }
        None => {
            if args.contrast != "labels" {
                return Err(format!("--contrast {} needs --ct: the phantom has no HU", args.contrast).into());
            }
            let mut scenes = Vec::with_capacity(args.phantom_seeds.len());
            for (i, seed) in args.phantom_seeds.iter().enumerate() {
                let p = Phantom::builder().seed(*seed).build()?;
                scenes.push(TrainingScene::new(
                    &p.attenuation()?,
                    &p.bone_mask(),
                    50_000,
                    args.seed.wrapping_add(i as u64),
                )?);
            }
            Ok((scenes, format!("phantom seeds {:?}", args.phantom_seeds)))
        }
    }
}

fn main() -> Result<(), rayemb_dev::DevError> {
    let args = Args::parse();
    let (scenes, data) = scenes(&args)?;
    let mut config =
        TrainConfig::default().with_steps(args.steps).with_seed(args.seed).with_optimiser(args.lr, args.temperature);
    config.final_lr_fraction = args.final_lr_fraction;
    config.queries_per_step = args.queries;
    config.points_per_query = args.points;
    config.zoom = args.zoom;
    config.validate_every = args.validate_every;
    config.checkpoint_every = args.checkpoint_every;
    config.time_budget_s = args.minutes.map(|m| m * 60.0);
    config.decay_over_time_budget = args.decay_over_minutes;
    config.anatomy = args.anatomy.then(AnatomyAugmentation::default);
    let checkpoint = args.checkpoint.clone().unwrap_or_else(|| args.out.with_extension("checkpoint.safetensors"));
    if let Some(dir) = checkpoint.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let init = args.init.as_ref().map(|p| Weights::load(p, &candle_core::Device::Cpu)).transpose()?;
    let mut trainer = if args.resume {
        Trainer::resume(&checkpoint, config, scenes)?
    } else {
        match &init {
            Some(start) => Trainer::with_encoder(start.encoder.clone(), config, scenes)?,
            None => Trainer::new(EncoderConfig::default().with_output_stride(args.output_stride), config, scenes)?,
        }
    };
    if let Some(dir) = args.out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let log_path = args.out.with_extension("metrics.jsonl");
    // A sitting cut off after its last checkpoint logged steps that the resumed run repeats: keep
    // only the records up to the checkpoint's step so the log has each step once.
    // Written whole and renamed, so a crash here leaves the old log, not half of it.
    let kept = if args.resume { log_up_to(&log_path, trainer.steps_done()) } else { String::new() };
    let tmp = log_path.with_extension("metrics.jsonl.tmp");
    std::fs::write(&tmp, kept)?;
    std::fs::rename(&tmp, &log_path)?;
    let mut log = std::fs::OpenOptions::new().append(true).open(&log_path)?;
    let bar = ProgressBar::new(args.steps as u64);
    bar.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} {elapsed_precise} eta {eta} {msg}")?);
    bar.set_position(trainer.steps_done() as u64);
    let mut io_error = None;
    trainer.run(Some(&checkpoint), |rec| {
        bar.set_position(rec.step as u64);
        if std::env::var_os("RAYEMB_PROFILE").is_some() {
            let t = rayemb::embed::take_kernel_times();
            eprintln!(
                "step {} kernel ms: conv {:.0}/{:.0}, norm {:.0}/{:.0}, loss {:.0}/{:.0} (forward/backward)",
                rec.step,
                t.conv_forward_ms,
                t.conv_backward_ms,
                t.norm_forward_ms,
                t.norm_backward_ms,
                t.loss_forward_ms,
                t.loss_backward_ms
            );
        }
        let val = rec.val_median_px.map(|v| format!(" val {v:.2} px")).unwrap_or_default();
        bar.set_message(format!("loss {:.3}{val}", rec.loss));
        let line = serde_json::to_string(rec).unwrap_or_default();
        if let Err(e) = writeln!(log, "{line}") {
            io_error = Some(e);
        }
    })?;
    bar.finish();
    if let Some(e) = io_error {
        return Err(format!("{}: {e}", log_path.display()).into());
    }
    let mut weights = trainer.weights(&data);
    // Templates must be rendered from the CT as the encoder saw it (correspondence_eval reads it).
    // (An encoder trained on anatomy variants records its spacing instead: Trainer::weights.)
    if let (Some(f), Some(record), false) = (&args.downsample, weights.training.as_object_mut(), args.anatomy) {
        record.insert("downsample".into(), serde_json::json!(f));
    }
    if let Some(record) = weights.training.as_object_mut() {
        if args.manifest.is_none() {
            record.insert("contrast".into(), serde_json::json!(args.contrast));
        } else if let Some(m) = &args.manifest {
            record.insert("manifest".into(), serde_json::json!(std::fs::read_to_string(m)?));
        }
        if let (Some(path), Some(start)) = (&args.init, &init) {
            // A fine-tuned encoder's training includes its starting weights' (their record).
            record.insert(
                "init".into(),
                serde_json::json!({"path": path.display().to_string(), "training": start.training}),
            );
        }
    }
    weights.save(&args.out)?;
    println!(
        "{}",
        serde_json::json!({"weights": args.out.display().to_string(), "steps": trainer.steps_done(), "data": data})
    );
    Ok(())
}

/// The lines of the metrics log at `path` whose `step` is at most `last_step` (all of them, with
/// a newline each; nothing if the file is missing).
fn log_up_to(path: &std::path::Path, last_step: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let mut kept = String::new();
    for line in text.lines() {
        let step = serde_json::from_str::<serde_json::Value>(line)
            .ok()
            .and_then(|v| v.get("step").and_then(serde_json::Value::as_u64));
        if step.is_some_and(|s| s as usize <= last_step) {
            kept.push_str(line);
            kept.push('\n');
        }
    }
    kept
}
