//! `rayemb train`: self-supervised training of a ray-embedding encoder on DRRs of the phantom,
//! of one CT, or of the scenes of a manifest (the patient-wide encoders), resumable from its
//! checkpoint.

use std::ffi::OsString;
use std::io::Write;
use std::path::{Path, PathBuf};

use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use rayemb::benchmark::read_landmarks;
use rayemb::drr::{BONE_HU, BoneSource, Phantom};
use rayemb::embed::{
    AnatomyAugmentation, BoneContrast, EmbedError, EncoderConfig, FixedLandmarkTrainer, LocalContrast, SceneManifest,
    StepRecord, TrainConfig, Trainer, TrainingScene, Weights,
};

use rayemb::image::OutsideFov;

use crate::{CliError, CtArgs, input, load_bone, load_volume};

/// `--outside-fov`'s values ([`OutsideFov`]).
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum OutsideFovArg {
    /// A flat plateau at the lowest value inside.
    Lowest,
    /// The value of the nearest pixel inside.
    Nearest,
}

impl From<OutsideFovArg> for OutsideFov {
    fn from(arg: OutsideFovArg) -> Self {
        match arg {
            OutsideFovArg::Lowest => OutsideFov::Lowest,
            OutsideFovArg::Nearest => OutsideFov::Nearest,
        }
    }
}

/// The arguments of `rayemb train`; the defaults are the paper's where it gives one.
#[derive(clap::Args)]
pub(crate) struct TrainArgs {
    /// Output weights file (safetensors; written whole or not at all).
    #[arg(long)]
    out: PathBuf,
    /// A CT (with --mask or --bone-hu; without either, bone is voxels >= 350 HU) instead of the
    /// phantom.
    #[command(flatten)]
    ct: CtArgs,
    /// Train on the scenes of this manifest (JSON: `{"scenes": [{"ct", "mask", "downsample",
    /// "contrast", "weight"} or {"phantom_seed", "weight"}, ...]}`, paths relative to it)
    /// instead of --ct or the phantoms.
    #[arg(long, conflicts_with_all = ["ct", "mask", "bone_hu", "downsample"])]
    manifest: Option<PathBuf>,
    /// Vary each scene's anatomy (AnatomyAugmentation's defaults: scaling, smooth deformation,
    /// HU gain/offset, bone density, truncation, table and limbs removed, 1-3 mm spacing).
    #[arg(long)]
    anatomy: bool,
    /// The share of training views simulated physically (`rayemb::physics`, every effect
    /// drawn from `PhysicsRandomizer`'s ranges) instead of rendered as DRRs (0 to 1).
    #[arg(long, default_value_t = 0.0)]
    physics: f64,
    /// The share of physically simulated views that show the body beyond the scan's ends (0 to
    /// 1), as a C-arm's field does beside a short CT.
    #[arg(long, default_value_t = 0.0)]
    body_extension: f64,
    /// Block-average the CT by these factors first (for example 2,2,1).
    #[arg(long, value_parser = crate::list::<usize, 3>)]
    downsample: Option<[usize; 3]>,
    /// What the bone-contrast augmentation scales: `labels` (the attenuation of the bone mask's
    /// voxels) or `hu` (DiffDRR's convention: the HU of voxels above 350 HU). CT only.
    #[arg(long, default_value = "labels")]
    contrast: String,
    /// Start from these weights (fine-tuning) instead of a fresh encoder; their architecture
    /// (output stride included) is kept, with the local-contrast channel added by
    /// --local-contrast.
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
    /// Give the encoder a second input channel, the local contrast of the intensities
    /// (`LocalContrast`'s defaults: sigma 8 px, floor 0.005), which scatter and the body beyond
    /// the scan change little. With --init the channel starts unused (zero weights).
    #[arg(long, conflicts_with_all = ["resume", "fixed_landmarks"])]
    local_contrast: bool,
    /// What the encoder is shown outside a physical view's field of view: `lowest`, a flat
    /// plateau at the lowest value inside (every encoder trained before), or `nearest`, each pixel
    /// the value of the nearest pixel inside. Kept in the weights, so registration fills
    /// collimated X-rays alike. Unset: a fresh encoder's `lowest`, or what --init's encoder has.
    #[arg(long, value_enum, conflicts_with_all = ["resume", "fixed_landmarks"])]
    outside_fov: Option<OutsideFovArg>,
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
    /// Train the paper's Fixed Landmark baseline instead: a heatmap network for the landmarks of
    /// this file (`{"landmarks": [{"name", "world_mm"}, ...]}`, e.g. a benchmark's
    /// landmarks.json) on the same views, schedule and seeds; not resumable.
    #[arg(long, conflicts_with_all = ["resume", "init", "anatomy"])]
    fixed_landmarks: Option<PathBuf>,
    /// Start from the default encoder when `init` is `None` (`rayemb finetune`).
    #[arg(skip)]
    init_default: bool,
}

/// The trainer the arguments ask for.
enum Job {
    RayEmbedding(Trainer),
    FixedLandmark(FixedLandmarkTrainer),
}

impl Job {
    fn steps_done(&self) -> usize {
        match self {
            Job::RayEmbedding(t) => t.steps_done(),
            Job::FixedLandmark(t) => t.steps_done(),
        }
    }

    fn run(&mut self, checkpoint: &Path, on_step: impl FnMut(&StepRecord)) -> Result<Vec<StepRecord>, EmbedError> {
        match self {
            Job::RayEmbedding(t) => t.run(Some(checkpoint), on_step),
            Job::FixedLandmark(t) => t.run(on_step),
        }
    }

    fn weights(&self, data: &str) -> Weights {
        match self {
            Job::RayEmbedding(t) => t.weights(data),
            Job::FixedLandmark(t) => t.weights(data),
        }
    }
}

/// The training scenes the arguments name, and a line describing them for the weights' record.
fn scenes(args: &TrainArgs) -> Result<(Vec<TrainingScene>, String), CliError> {
    if let Some(path) = &args.manifest {
        let manifest = SceneManifest::load(path).map_err(input(format!("--manifest {}", path.display())))?;
        let base = path.parent().unwrap_or(Path::new("."));
        let loaded =
            manifest.scenes(base, 50_000, args.seed).map_err(input(format!("--manifest {}", path.display())))?;
        let names: Vec<String> = loaded.iter().map(|(n, s)| format!("{n} x{}", s.weight())).collect();
        return Ok((loaded.into_iter().map(|(_, s)| s).collect(), names.join("; ")));
    }
    if args.ct.ct.is_some() {
        let mut hu = load_volume(&args.ct)?;
        let mut bone = match load_bone(&args.ct, &hu)? {
            Some(b) => b,
            None => BoneSource::HuThreshold(BONE_HU).mask_for(&hu).map_err(input("bone mask"))?,
        };
        if let Some(f) = &args.downsample {
            let f = [f[0], f[1], f[2]];
            hu = hu.downsample(f).map_err(input("--downsample"))?;
            bone = bone.downsample_majority(f).map_err(input("--downsample"))?;
        }
        let contrast: BoneContrast = args.contrast.parse().map_err(input("--contrast"))?;
        let scene = TrainingScene::from_ct(&hu, &bone, contrast, 50_000, args.seed).map_err(input("training scene"))?;
        let name = args.ct.ct.as_ref().map_or(String::new(), |p| p.display().to_string());
        return Ok((vec![scene], format!("{name} ({:?} voxels)", hu.dims())));
    }
    if args.contrast != "labels" {
        return Err(CliError::Input(format!("--contrast {} needs --ct: the phantom has no HU", args.contrast)));
    }
    let mut scenes = Vec::with_capacity(args.phantom_seeds.len());
    for (i, seed) in args.phantom_seeds.iter().enumerate() {
        let p = Phantom::builder().seed(*seed).build().map_err(input("phantom"))?;
        let mu = p.attenuation().map_err(input("phantom"))?;
        scenes.push(
            TrainingScene::new(&mu, &p.bone_mask(), 50_000, args.seed.wrapping_add(i as u64))
                .map_err(input("training scene"))?,
        );
    }
    Ok((scenes, format!("phantom seeds {:?}", args.phantom_seeds)))
}

/// Trains (or resumes), writing the metrics log as it goes, then the weights and one JSON line.
pub(crate) fn train(args: TrainArgs) -> Result<(), CliError> {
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
    if !(0.0..=1.0).contains(&args.physics) {
        return Err(CliError::Input(format!("--physics {} is not a share in [0, 1]", args.physics)));
    }
    config.augmentation.physics = args.physics;
    if !(0.0..=1.0).contains(&args.body_extension) {
        return Err(CliError::Input(format!("--body-extension {} is not a share in [0, 1]", args.body_extension)));
    }
    config.augmentation.body_extension = args.body_extension;
    let checkpoint = args.checkpoint.clone().unwrap_or_else(|| args.out.with_extension("checkpoint.safetensors"));
    for dir in [checkpoint.parent(), args.out.parent()].into_iter().flatten() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir).map_err(input(format!("directory {}", dir.display())))?;
        }
    }
    let init = match &args.init {
        Some(p) => Some(Weights::load(p).map_err(input(format!("--init {}", p.display())))?),
        None if args.init_default => Some(Weights::default_patient_wide().map_err(input("the default weights"))?),
        None => None,
    };
    let failed = |e: EmbedError| CliError::Failed(format!("training: {e}"));
    let contrast = args.local_contrast.then(LocalContrast::default);
    let outside = args.outside_fov.map(OutsideFov::from);
    let encoder = EncoderConfig::default()
        .with_output_stride(args.output_stride)
        .with_local_contrast(contrast)
        .with_outside_fov(outside.unwrap_or_default());
    let mut trainer = if let Some(path) = &args.fixed_landmarks {
        let list = read_landmarks(path).map_err(input("--fixed-landmarks"))?;
        let landmarks = list.into_iter().map(|l| (l.name, nalgebra::Point3::from(l.world_mm))).collect();
        Job::FixedLandmark(FixedLandmarkTrainer::new(encoder, config, scenes, landmarks).map_err(failed)?)
    } else if args.resume {
        Job::RayEmbedding(
            Trainer::resume(&checkpoint, config, scenes)
                .map_err(input(format!("checkpoint {}", checkpoint.display())))?,
        )
    } else {
        Job::RayEmbedding(match &init {
            Some(start) => {
                let encoder = match contrast {
                    Some(lc) if start.encoder.config().local_contrast.is_none() => {
                        start.encoder.with_local_contrast(lc).map_err(failed)?
                    }
                    _ => start.encoder.clone(),
                };
                let encoder = match outside {
                    Some(fill) => encoder.with_outside_fov(fill),
                    None => encoder,
                };
                Trainer::with_encoder(encoder, config, scenes).map_err(failed)?
            }
            None => Trainer::new(encoder, config, scenes).map_err(failed)?,
        })
    };
    let log_path = args.out.with_extension("metrics.jsonl");
    // A sitting cut off after its last checkpoint logged steps that the resumed run repeats: keep
    // only the records up to the checkpoint's step so the log has each step once. Written whole
    // and renamed, so a crash here leaves the old log, not half of it.
    let kept = if args.resume { log_up_to(&log_path, trainer.steps_done()) } else { String::new() };
    let tmp = log_path.with_extension("metrics.jsonl.tmp");
    let log_error = input(format!("metrics log {}", log_path.display()));
    std::fs::write(&tmp, kept).and_then(|()| std::fs::rename(&tmp, &log_path)).map_err(log_error)?;
    let mut log = std::fs::OpenOptions::new()
        .append(true)
        .open(&log_path)
        .map_err(input(format!("metrics log {}", log_path.display())))?;
    let bar = ProgressBar::new(args.steps as u64);
    // A run the minutes end counts its steps; one the steps end shows how far it is.
    let template = if args.decay_over_minutes {
        "step {pos} {elapsed_precise} {msg}"
    } else {
        "{bar:40} {pos}/{len} {elapsed_precise} eta {eta} {msg}"
    };
    if let Ok(style) = ProgressStyle::with_template(template) {
        bar.set_style(style);
    }
    bar.set_position(trainer.steps_done() as u64);
    let mut io_error = None;
    let profile = std::env::var_os("RAYEMB_PROFILE").is_some();
    trainer
        .run(&checkpoint, |rec| {
            bar.set_position(rec.step as u64);
            if profile {
                let t = rayemb::embed::take_kernel_times();
                bar.println(format!(
                    "step {} kernel ms: conv {:.0}/{:.0}, norm {:.0}/{:.0}, loss {:.0}/{:.0} (forward/backward)",
                    rec.step,
                    t.conv_forward_ms,
                    t.conv_backward_ms,
                    t.norm_forward_ms,
                    t.norm_backward_ms,
                    t.loss_forward_ms,
                    t.loss_backward_ms
                ));
            }
            let val = rec.val_median_px.map(|v| format!(" val {v:.2} px")).unwrap_or_default();
            bar.set_message(format!("loss {:.3}{val}", rec.loss));
            let line = serde_json::to_string(rec).unwrap_or_default();
            if let Err(e) = writeln!(log, "{line}") {
                io_error = Some(e);
            }
        })
        .map_err(failed)?;
    bar.finish();
    if let Some(e) = io_error {
        return Err(CliError::Input(format!("metrics log {}: {e}", log_path.display())));
    }
    let mut weights = trainer.weights(&data);
    if let Some(record) = weights.training.as_object_mut() {
        // Templates must be rendered from the CT as the encoder saw it (an encoder trained on
        // anatomy variants records its spacing instead: Trainer::weights).
        if let (Some(f), false) = (&args.downsample, args.anatomy) {
            record.insert("downsample".into(), serde_json::json!(f));
        }
        match &args.manifest {
            Some(m) => {
                let text = std::fs::read_to_string(m).map_err(input(format!("--manifest {}", m.display())))?;
                record.insert("manifest".into(), serde_json::json!(text));
            }
            None => {
                record.insert("contrast".into(), serde_json::json!(args.contrast));
            }
        }
        if let Some(start) = &init {
            // A fine-tuned encoder's training includes its starting weights' (their record).
            let path = args.init.as_ref().map_or_else(|| DEFAULT_INIT.to_string(), |p| p.display().to_string());
            record.insert("init".into(), serde_json::json!({"path": path, "training": start.training}));
        }
    }
    weights.save(&args.out).map_err(input(format!("--out {}", args.out.display())))?;
    println!(
        "{}",
        serde_json::json!({"weights": args.out.display().to_string(), "steps": trainer.steps_done(), "data": data})
    );
    Ok(())
}

/// How a fine-tune from the default encoder names its start in the training record.
const DEFAULT_INIT: &str = "<default patient-wide weights>";

/// The arguments of `rayemb finetune`: fine-tuning an encoder on one CT under a time budget,
/// whose defaults are the recipe measured on an unseen pelvis (docs/patient-wide.md).
#[derive(clap::Args)]
pub(crate) struct FinetuneArgs {
    /// Output weights file (safetensors; written whole or not at all).
    #[arg(long)]
    out: PathBuf,
    /// The CT to fine-tune on, and its bone.
    #[command(flatten)]
    ct: CtArgs,
    /// Minutes of training; the learning rate decays over them.
    #[arg(long, default_value_t = 10.0)]
    minutes: f64,
    /// Start from these weights instead of the default patient-wide encoder.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Block-average the CT by these factors first (the recipe's 2,2,1 suits voxels of about
    /// 1 mm in-plane or finer; give 1,1,1 for coarser ones).
    #[arg(long, value_parser = crate::list::<usize, 3>, default_value = "2,2,1")]
    downsample: [usize; 3],
    /// Seed of the run.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Continue an interrupted fine-tune from its checkpoint (next to --out).
    #[arg(long)]
    resume: bool,
}

/// `rayemb finetune`: `rayemb train` with the fine-tuning recipe (80 bone points per query,
/// Adam at 3e-4 cosine-decayed to 5 % over the minutes, DiffDRR's bone contrast on the HU).
pub(crate) fn finetune(args: FinetuneArgs) -> Result<(), CliError> {
    if args.ct.ct.is_none() {
        return Err(CliError::Input("finetune needs --ct".into()));
    }
    if !(args.minutes.is_finite() && args.minutes > 0.0) {
        return Err(CliError::Input(format!("--minutes {} is not a positive number of minutes", args.minutes)));
    }
    // `rayemb train`'s own defaults for everything the recipe does not set.
    let argv = [OsString::from("train"), OsString::from("--out"), args.out.clone().into_os_string()];
    let mut train_args = TrainCommand::try_parse_from(argv).map_err(|e| CliError::Input(e.to_string()))?.args;
    train_args.ct = args.ct;
    train_args.downsample = Some(args.downsample);
    train_args.contrast = "hu".into();
    train_args.init_default = args.init.is_none() && !args.resume;
    train_args.init = if args.resume { None } else { args.init };
    // The minutes end the schedule, not the steps.
    train_args.steps = 1_000_000;
    train_args.seed = args.seed;
    train_args.lr = 3e-4;
    train_args.final_lr_fraction = 0.05;
    train_args.points = 80;
    train_args.minutes = Some(args.minutes);
    train_args.decay_over_minutes = true;
    train_args.resume = args.resume;
    train(train_args)
}

/// `rayemb train`'s arguments parsed on their own, for their defaults.
#[derive(clap::Parser)]
struct TrainCommand {
    #[command(flatten)]
    args: TrainArgs,
}

/// The lines of the metrics log at `path` whose `step` is at most `last_step` (all of them, with
/// a newline each; nothing if the file is missing).
fn log_up_to(path: &Path, last_step: usize) -> String {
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
