//! The `rayemb` command: from a CT and a C-arm's X-ray file to the C-arm pose, as JSON.
//!
//! ```text
//! rayemb register --ct CT.nii.gz --mask MASK.nii.gz --xray FILE --sdd 1020 --pixel-spacing 0.1953125 \
//!     --intensity raw [--weights W.safetensors] [--overlay out.png]
//! rayemb prepare --ct CT.nii.gz --mask MASK.nii.gz --xray FILE --sdd 1020 --pixel-spacing 0.1953125 \
//!     --out CT.prepared.safetensors
//! rayemb register --prepared CT.prepared.safetensors --xray FILE --sdd 1020 --pixel-spacing 0.1953125
//! rayemb render --ct CT.nii.gz --view 20,-10,0,850 --out drr.png
//! rayemb render --ct CT.nii.gz --view 20,-10,0,850 --physics --kvp 90 --spr 1.5 --out xray.png --record xray.json
//! rayemb evaluate ../shared/eval-dev data/cxr.nii.gz data/mask.nii.gz --weights weights/cxr.safetensors
//! rayemb train --ct CT.nii.gz --mask MASK.nii.gz --downsample 2,2,1 --contrast hu --lr 1e-3 \
//!     --final-lr-fraction 0.05 --steps 1500 --out W.safetensors
//! ```
//!
//! JSON goes to stdout (one object), messages and progress to stderr. Exit codes: 0 a pose was
//! found (read its `warnings`), 2 bad arguments, 3 an input that cannot be read or used (a file,
//! a geometry, a mask on another grid), 4 the registration found no pose (or training failed).

mod evaluate;
mod evaluate_pairs;
mod figures;
mod multi_view;
mod overlay;
mod plot;
mod render;
mod train;

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::{Parser, Subcommand};
use rayemb::drr::{BoneSource, Mask, Volume};
use rayemb::embed::Weights;
use rayemb::geom::{CArmPose, Detector, Pose};
use rayemb::image::{Circle, FieldOfView, Image, IntensityModel, XrayFile, XrayMeta};
use rayemb::prepared::PreparedCt;
use rayemb::progress::{PrepareStage, Progress};
use rayemb::refine::{OutlierRejection, RefineConfig};
use rayemb::{RayembError, Registration, RegistrationConfig, Xray};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Tells the allocator never to hand freed memory back to the system while `register` runs.
/// By default mimalloc returns it soon after it is freed, and the next buffer of that size
/// faults fresh pages in again, each zeroed by the kernel (in huge pages, with compaction
/// stalls on a busy host): on a virtual machine such stalls added 0.3-0.5 s to some
/// `register --prepared` calls (docs/speed.md). One registration lives a second or two and
/// holds no more at its end than at its peak; the longer commands (`prepare` held a third more
/// at its peak this way) keep the default.
#[allow(unsafe_code)]
fn keep_freed_memory() {
    // SAFETY: mi_option_set only stores an option's value (a delay of -1: never purge); it is
    // called in main before the command starts any other thread.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
}

/// mimalloc.h's `mi_option_purge_delay` (`reset_delay` before) in the pinned libmimalloc-sys
/// 0.1.49, whose bindings do not name it; `strace` shows no `MADV_DONTNEED` once it is set.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// 2D/3D registration of C-arm X-rays to a CT with ray embeddings (RayEmb, ACCV 2024).
#[derive(Parser)]
#[command(name = "rayemb", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Find the C-arm pose of an X-ray (PNG, TIFF, npy or DICOM) relative to a CT; prints JSON.
    #[command(
        after_help = "Examples:\n  rayemb register --prepared ct.prepared.safetensors --xray shot.dcm --overlay overlay.png\n  rayemb register --ct ct.nii.gz --mask hu:250 --xray shot.png --sdd 1020 --pixel-spacing 0.3 --intensity raw"
    )]
    Register(Box<RegisterArgs>),
    /// Prepare a CT once (templates, bone points, refinement volumes) for X-rays of one C-arm and
    /// save it, so that `register --prepared` starts in a second instead of a minute.
    #[command(
        after_help = "Example:\n  rayemb prepare --ct ct.nii.gz --mask mask.nii.gz --xray shot.dcm --out ct.prepared.safetensors"
    )]
    Prepare(Box<PrepareArgs>),
    /// Render a DRR of a CT at a C-arm view as a PNG.
    #[command(
        after_help = "Example (LAO 20, CAU 10, no roll, 850 mm source to isocentre):\n  rayemb render --ct ct.nii.gz --view 20,-10,0,850 --out drr.png"
    )]
    Render(Box<RenderArgs>),
    /// Train a ray-embedding encoder on DRRs of the phantom, a CT or a manifest of CTs
    /// (self-supervised; resumable with --resume); prints JSON when done.
    #[command(
        after_help = "Examples:\n  rayemb train --phantom-seeds 0,1,2 --steps 2200 --lr 1e-3 --final-lr-fraction 0.05 --out phantoms.safetensors\n  rayemb train --manifest cts.manifest.json --anatomy --steps 4000 --out patient-wide.safetensors\n  rayemb train --resume --out patient-wide.safetensors   # continue from its checkpoint"
    )]
    Train(Box<train::TrainArgs>),
    /// Fine-tune the default encoder (or --init) on one CT for a few minutes, with the recipe
    /// that registers an unseen patient best; prints JSON when done.
    #[command(
        after_help = "Example (ten minutes on a new patient's CT, then register with the result):\n  rayemb finetune --ct ct.nii.gz --mask mask.nii.gz --out patient.safetensors\n  rayemb register --ct ct.nii.gz --mask mask.nii.gz --weights patient.safetensors --xray shot.dcm"
    )]
    Finetune(Box<train::FinetuneArgs>),
    /// Score every method (RayEmb's PnP pose, RayEmb refined, the DiffDRR-only baseline from an
    /// AP view) on a benchmark of X-rays at known poses: JSON lines, the paper's tables on stderr.
    #[command(
        after_help = "Example (a benchmark folder in the eval-dev format):\n  rayemb evaluate eval-dev/ ct.nii.gz mask.nii.gz --tables tables.md --figures figures/"
    )]
    Evaluate(Box<evaluate::EvaluateArgs>),
    /// Box plots of a per-view error (mTRE by default) from JSON lines, one box per file or per
    /// group of views; prints each group's median.
    #[command(after_help = "Example:\n  rayemb plot default.jsonl contrast.jsonl --out mtre.png")]
    Plot(Box<plot::PlotArgs>),
}

/// The CT and its bone.
#[derive(clap::Args)]
struct CtArgs {
    /// The CT: a NIfTI file (HU) or a directory holding one DICOM series. With `register
    /// --prepared`, optional: then checked to be the CT the file was prepared from.
    #[arg(long)]
    ct: Option<PathBuf>,
    /// The bone mask on the CT's grid: a binary 0/1 NIfTI (every 1 is bone), a TotalSegmentator
    /// label map (any other labels), or `hu:T` (voxels at or above T HU).
    #[arg(long)]
    mask: Option<String>,
    /// Bone = voxels at or above this HU (instead of --mask).
    #[arg(long, conflicts_with = "mask")]
    bone_hu: Option<f32>,
}

/// The detector's geometry where the X-ray file does not say it.
#[derive(clap::Args)]
struct GeometryArgs {
    /// Source-to-detector distance (mm); default: the DICOM's DistanceSourceToDetector.
    #[arg(long)]
    sdd: Option<f64>,
    /// Pixel spacing on the detector (mm): one value, or `column,row` spacings; default: the
    /// DICOM's ImagerPixelSpacing.
    #[arg(long, value_parser = spacing)]
    pixel_spacing: Option<[f64; 2]>,
    /// Principal point `u,v` (px, pixel frame: (0, 0) the top-left corner); default: the image
    /// centre.
    #[arg(long, value_parser = list::<f64, 2>)]
    principal_point: Option<[f64; 2]>,
}

#[derive(clap::Args)]
struct RegisterArgs {
    #[command(flatten)]
    ct: CtArgs,
    /// A prepared CT (`rayemb prepare`) instead of preparing the CT now; its settings are the
    /// default config.
    #[arg(long, alias = "cache")]
    prepared: Option<PathBuf>,
    /// The X-ray: PNG or TIFF (8/16 bit grey), .npy (2-D) or DICOM. Given two or more times,
    /// the views are registered together to one pose (each view's camera from --calibration,
    /// or from its C-arm angles).
    #[arg(long, required = true)]
    xray: Vec<PathBuf>,
    #[command(flatten)]
    geometry: GeometryArgs,
    #[command(flatten)]
    views: multi_view::ViewArgs,
    /// What the X-ray's values are: `line-integral` (brighter where more attenuating),
    /// `raw` (detector intensities, converted with -ln(I / I0), I0 estimated), `raw:I0`, or
    /// `inverted` (display image, bone dark); `auto`: from the DICOM's
    /// PixelIntensityRelationship, else line-integral.
    #[arg(long, default_value = "auto")]
    intensity: String,
    /// Field of view: a circle `u,v,r` (px).
    #[arg(long, value_parser = list::<f64, 3>)]
    fov_circle: Option<[f64; 3]>,
    /// Field of view: pixels cut off each edge.
    #[arg(long, default_value_t = 0)]
    fov_border: usize,
    /// Field of view: a mask image of the X-ray's size (non-zero inside).
    #[arg(long)]
    fov_mask: Option<PathBuf>,
    /// Do not look for the field of view in the pixels. Without this, and with no --fov-*
    /// given, an image intensifier's circle, collimator blades and saturated or clipped
    /// plateaus are found and left out (`Xray::with_detected_fov`).
    #[arg(long)]
    no_auto_fov: bool,
    #[command(flatten)]
    setup: SetupArgs,
    /// Stop at the PnP pose.
    #[arg(long)]
    no_refine: bool,
    /// Write the X-ray with the registered DRR's bone edges and the landmarks over it (PNG).
    #[arg(long)]
    overlay: Option<PathBuf>,
}

/// The encoder and the settings.
#[derive(clap::Args)]
struct SetupArgs {
    /// Encoder weights (default: the embedded patient-wide encoder).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Settings as JSON (`RegistrationConfig`; missing fields are the paper's defaults).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Seed of every random choice (overrides the config's).
    #[arg(long)]
    seed: Option<u64>,
    /// Refine at the X-ray's full working resolution too (`RefineConfig::full_resolution`: a
    /// fourth level on the unbinned image and the full CT, about 4x the time per view; replaces
    /// the config's refinement; a prepared CT must have been prepared with it; `--no-refine`
    /// still stops at PnP).
    #[arg(long)]
    full_resolution: bool,
    /// Straighten the X-ray's intensity curve onto the DRR's before a last refinement level
    /// (`RefineConfig::intensity_matched`: a fourth level at the third's resolution, 0.8-1.5 s
    /// more per view; replaces the config's refinement; a prepared CT needs no other volumes).
    #[arg(long, conflicts_with = "full_resolution")]
    match_intensity: bool,
    /// Fit the X-ray's contrast (its intensity curve and how dense its bone looks) before a
    /// last refinement level at the full working resolution (`RefineConfig::contrast_matched`:
    /// the most accurate refinement, about 4-5x the time per view; replaces the config's
    /// refinement; a prepared CT must have been prepared with it).
    #[arg(long, conflicts_with_all = ["full_resolution", "match_intensity"])]
    match_contrast: bool,
    /// Newton steps at the finest refinement level (`RefineConfig::newton_finish`: 6 renders of
    /// that level in place of 15; replaces the config's refinement; a prepared CT needs no
    /// other volumes). As close or closer on DRR-like X-rays, more views a few mm off in depth
    /// on C-arm images of a pelvis.
    #[arg(long, conflicts_with_all = ["full_resolution", "match_intensity", "match_contrast"])]
    newton_finish: bool,
    /// Leave the pixels the CT cannot explain (steel, cables) out of the refinement's
    /// similarity (`OutlierRejection` on every level), over whichever refinement is chosen.
    #[arg(long)]
    reject_outliers: bool,
    /// Keep the pixels whose rays pass beyond the CT's first or last slice in the refinement's
    /// similarity (by default they are left out, `RefineConfig::with_scan_coverage`: a C-arm
    /// shows the body continuing there, the CT's DRR shows air).
    #[arg(long)]
    keep_beyond_scan: bool,
    /// Never search the template grid's poses for a refinement start (by default a refined
    /// pose on a flat similarity peak, a likely failure, is searched for again from there:
    /// `RegistrationConfig::search_starts`).
    #[arg(long)]
    no_search: bool,
}

#[derive(clap::Args)]
struct PrepareArgs {
    #[command(flatten)]
    ct: CtArgs,
    /// An X-ray of the C-arm (any reader format): its size and tags give the detector.
    #[arg(long, required_unless_present = "detector_size")]
    xray: Option<PathBuf>,
    /// Or the detector's size `rows,columns` (px), with `--sdd` and `--pixel-spacing`.
    #[arg(long, value_parser = list::<usize, 2>, conflicts_with = "xray")]
    detector_size: Option<[usize; 2]>,
    #[command(flatten)]
    geometry: GeometryArgs,
    #[command(flatten)]
    setup: SetupArgs,
    /// The file to write (safetensors).
    #[arg(long)]
    out: PathBuf,
}

#[derive(clap::Args)]
pub(crate) struct RenderArgs {
    /// The CT: a NIfTI file (HU) or a directory holding one DICOM series.
    #[arg(long)]
    ct: PathBuf,
    /// The view: LAO (+) / RAO (-), CRA (+) / CAU (-), in-plane rotation (degrees) and
    /// source-to-isocentre distance (mm); the isocentre is the CT's centre.
    #[arg(long, value_parser = list::<f64, 4>, allow_hyphen_values = true, default_value = "0,0,0,850")]
    view: [f64; 4],
    /// Detector side (px, square).
    #[arg(long, default_value_t = 256)]
    size: usize,
    /// Detector field of view (mm, square).
    #[arg(long, default_value_t = 300.0)]
    field: f64,
    /// Source-to-detector distance (mm).
    #[arg(long, default_value_t = 1020.0)]
    sdd: f64,
    /// The PNG to write: 8-bit with bone bright for a DRR; with the physics, the stored values
    /// as a 16-bit PNG (raw counts or processed, as the physics says).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    physics: render::PhysicsArgs,
}

/// Why the command failed, with the exit code scripts see.
#[derive(Debug, thiserror::Error)]
enum CliError {
    /// An input that cannot be read or used.
    #[error("{0}")]
    Input(String),
    /// The registration ran and found no pose.
    #[error("registration failed: {0}")]
    Failed(String),
}

impl CliError {
    fn code(&self) -> u8 {
        match self {
            CliError::Input(_) => 3,
            CliError::Failed(_) => 4,
        }
    }
}

fn input<E: std::fmt::Display>(context: impl std::fmt::Display) -> impl FnOnce(E) -> CliError {
    move |e| CliError::Input(format!("{context}: {e}"))
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if matches!(cli.command, Command::Register(_)) {
        keep_freed_memory();
    }
    let result = match cli.command {
        Command::Register(args) => register(*args),
        Command::Prepare(args) => prepare(*args),
        Command::Render(args) => render::render(*args),
        Command::Train(args) => train::train(*args),
        Command::Finetune(args) => train::finetune(*args),
        Command::Evaluate(args) => evaluate::evaluate(*args),
        Command::Plot(args) => plot::plot(*args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("rayemb: {e}");
            ExitCode::from(e.code())
        }
    }
}

fn load_ct(args: &CtArgs) -> Result<(Volume<f32>, Mask), CliError> {
    let ct = load_volume(args)?;
    let bone = load_bone(args, &ct)?
        .ok_or_else(|| CliError::Input("give the CT's bone: --mask FILE, --mask hu:T or --bone-hu T".into()))?;
    Ok((ct, bone))
}

fn load_volume(args: &CtArgs) -> Result<Volume<f32>, CliError> {
    let path = args.ct.as_ref().ok_or_else(|| CliError::Input("give the CT: --ct FILE or DIR".into()))?;
    Volume::open(path).map_err(input(format!("CT {}", path.display())))
}

/// The bone mask of `--mask` / `--bone-hu` on `ct`'s grid, if one is given.
fn load_bone(args: &CtArgs, ct: &Volume<f32>) -> Result<Option<Mask>, CliError> {
    let source = match (&args.mask, args.bone_hu) {
        (Some(m), _) => m.parse::<BoneSource>().map_err(input("--mask"))?,
        (None, Some(t)) => BoneSource::HuThreshold(t),
        (None, None) => return Ok(None),
    };
    Ok(Some(source.mask_for(ct).map_err(input("bone mask"))?))
}

/// clap's parser of `a,b,...`: exactly `N` comma-separated values. (`value_delimiter` with
/// `num_args = N` would count the unsplit `a,b,c` as one value and refuse it.)
pub(crate) fn list<T: std::str::FromStr, const N: usize>(s: &str) -> Result<[T; N], String>
where
    T::Err: std::fmt::Display,
{
    let values = s
        .split(',')
        .map(|v| v.trim().parse::<T>().map_err(|e| format!("'{v}': {e}")))
        .collect::<Result<Vec<T>, String>>()?;
    let n = values.len();
    values.try_into().map_err(|_| format!("{N} comma-separated values expected, got {n}"))
}

/// `--pixel-spacing`: one spacing for both directions or `column,row`.
fn spacing(s: &str) -> Result<[f64; 2], String> {
    match list::<f64, 1>(s) {
        Ok([v]) => Ok([v, v]),
        Err(_) => list::<f64, 2>(s).map_err(|e| format!("one spacing or column,row: {e}")),
    }
}

/// The detector of an X-ray of `height` x `width` px: flags first, then the file's tags.
fn detector_for(height: usize, width: usize, meta: &XrayMeta, g: &GeometryArgs) -> Result<Detector, CliError> {
    let sdd = g.sdd.or(meta.source_to_detector_mm).ok_or_else(|| {
        CliError::Input("no source-to-detector distance: the X-ray file does not give one, pass --sdd MM".into())
    })?;
    let [delx, dely] = match g.pixel_spacing {
        Some(spacing) => spacing,
        None => match meta.pixel_spacing_mm {
            // DICOM's order: between rows, then between columns.
            Some([row, col]) => [col, row],
            None => {
                return Err(CliError::Input(
                    "no pixel spacing: the X-ray file does not give one, pass --pixel-spacing MM".into(),
                ));
            }
        },
    };
    let det = Detector::new(height, width, sdd, delx, dely).map_err(input("detector"))?;
    match g.principal_point {
        Some([u, v]) => det.with_principal_point(u, v).map_err(input("--principal-point")),
        None => Ok(det),
    }
}

/// The intensity model of `--intensity`; `auto` reads the file's tags.
fn intensity_for(flag: &str, meta: &XrayMeta) -> Result<IntensityModel, CliError> {
    if flag != "auto" {
        return flag.parse().map_err(input("--intensity"));
    }
    Ok(match IntensityModel::from_meta(meta) {
        Some(m) => {
            eprintln!("rayemb: intensity model {} (from the file's tags)", m.name());
            m
        }
        None => {
            eprintln!(
                "rayemb: the file does not say what its values are; reading them as line integrals (bone bright). \
                 Pass --intensity raw or --intensity inverted otherwise."
            );
            IntensityModel::LineIntegral
        }
    })
}

fn fov_for(args: &RegisterArgs, height: usize, width: usize) -> Result<FieldOfView, CliError> {
    let mut fov = FieldOfView::full().with_border(args.fov_border);
    if let Some([u, v, radius]) = args.fov_circle {
        fov = fov.with_circle(Some(Circle { u, v, radius }));
    }
    if let Some(path) = &args.fov_mask {
        let mask = XrayFile::read(path).map_err(input(format!("--fov-mask {}", path.display())))?.image;
        if (mask.height(), mask.width()) != (height, width) {
            return Err(CliError::Input(format!(
                "--fov-mask {} is {} x {} px, the X-ray {height} x {width}",
                path.display(),
                mask.height(),
                mask.width()
            )));
        }
        let data = mask.data().iter().map(|v| if *v > 0.0 { 1.0 } else { 0.0 }).collect();
        fov = fov.with_mask(Some(Image::new(height, width, data).map_err(input("--fov-mask"))?));
    }
    Ok(fov)
}

fn load_weights(path: Option<&Path>) -> Result<Weights, CliError> {
    match path {
        Some(p) => Weights::load(p).map_err(input(format!("weights {}", p.display()))),
        None => Weights::default_patient_wide().map_err(input("embedded weights")),
    }
}

/// `--config` (or `base`), then `--seed`, `--full-resolution` or `--match-intensity`, and the
/// flags that change one setting (`--reject-outliers`, `--no-search`, `--keep-beyond-scan`) over it.
fn config_for(setup: &SetupArgs, base: RegistrationConfig) -> Result<RegistrationConfig, CliError> {
    let config = match &setup.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(input(format!("--config {}", p.display())))?;
            serde_json::from_str::<RegistrationConfig>(&text).map_err(input(format!("--config {}", p.display())))?
        }
        None => base,
    };
    let config = match setup.seed {
        Some(seed) => config.with_seed(seed),
        None => config,
    };
    let config = if setup.full_resolution {
        config.with_refine(Some(RefineConfig::full_resolution()))
    } else if setup.match_intensity {
        config.with_refine(Some(RefineConfig::intensity_matched()))
    } else if setup.match_contrast {
        config.with_refine(Some(RefineConfig::contrast_matched()))
    } else if setup.newton_finish {
        config.with_refine(Some(RefineConfig::newton_finish()))
    } else {
        config
    };
    let config = match (&config.refine, setup.reject_outliers) {
        (Some(r), true) => {
            let r = r.clone().with_outlier_rejection(Some(OutlierRejection::default()));
            config.with_refine(Some(r))
        }
        _ => config,
    };
    let config = if setup.no_search { config.with_search_starts(None) } else { config };
    Ok(match (&config.refine, setup.keep_beyond_scan) {
        (Some(r), true) => {
            let r = r.clone().with_scan_coverage(None);
            config.with_refine(Some(r))
        }
        _ => config,
    })
}

fn rows(pose: &Pose) -> [[f64; 4]; 4] {
    let m = pose.to_matrix4();
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

fn spinner(message: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new_spinner().with_message(message.to_string());
    bar.enable_steady_tick(std::time::Duration::from_millis(200));
    bar
}

/// A warning as the command prints it: the library's text, with the flag that acts on it.
fn warning_text(w: &rayemb::Warning) -> String {
    match w {
        rayemb::Warning::NegativeAgreement { .. } | rayemb::Warning::FewInliers { .. } => {
            format!("{w} [--intensity raw or --intensity inverted]")
        }
        _ => w.to_string(),
    }
}

/// A CT's preparation shown on `bar`: which stage, how many templates of how many.
fn show_preparation(bar: &indicatif::ProgressBar) -> impl Fn(Progress) -> ControlFlow<()> + Sync + '_ {
    move |p: Progress| {
        let stage = match p.stage {
            PrepareStage::RenderingTemplates => "rendering templates",
            PrepareStage::EmbeddingTemplates => "embedding templates",
            _ => "refinement volumes",
        };
        bar.set_message(format!("preparing the CT: {stage} {}/{}", p.done, p.total));
        ControlFlow::Continue(())
    }
}

/// A registration ready for X-rays of `detector`, from `--prepared` or from the CT prepared now.
struct Prepared {
    registration: Registration,
    /// The CT's centre (CT world, mm).
    ct_center: nalgebra::Point3<f64>,
    prepare_ms: f64,
    /// From `start` until the inputs were read.
    read_ms: f64,
}

fn prepared_registration(args: &RegisterArgs, detector: &Detector, start: Instant) -> Result<Prepared, CliError> {
    let weights = load_weights(args.setup.weights.as_deref())?;
    match &args.prepared {
        Some(path) => {
            let prepared = PreparedCt::load(path).map_err(input("--prepared"))?;
            if args.ct.ct.is_some() {
                let ct = load_volume(&args.ct)?;
                prepared.check_ct(&ct).map_err(input("--ct"))?;
                if let Some(bone) = load_bone(&args.ct, &ct)? {
                    prepared.check_mask(&bone).map_err(input("--mask"))?;
                }
            }
            let base = prepared.info().config.clone();
            let mut config = config_for(&args.setup, base)?;
            if args.no_refine {
                config = config.without_refinement();
            }
            let ct_center = nalgebra::Point3::from(prepared.info().ct_center_mm);
            let read_ms = ms(start);
            let t = Instant::now();
            let registration =
                Registration::from_prepared(weights, prepared, detector, config).map_err(input("--prepared"))?;
            Ok(Prepared { registration, ct_center, prepare_ms: ms(t), read_ms })
        }
        None => {
            let (ct, bone) = load_ct(&args.ct)?;
            let mut config = config_for(&args.setup, RegistrationConfig::default())?;
            if args.no_refine {
                config = config.without_refinement();
            }
            let read_ms = ms(start);
            let t = Instant::now();
            let bar = spinner("preparing the CT (templates, bone points, refinement volumes)");
            let prepared =
                Registration::new_with_progress(weights, &ct, &bone, detector, config, &show_preparation(&bar));
            bar.finish_and_clear();
            let registration = prepared.map_err(input("preparing the CT"))?;
            Ok(Prepared { registration, ct_center: ct.center(), prepare_ms: ms(t), read_ms })
        }
    }
}

fn register(args: RegisterArgs) -> Result<(), CliError> {
    if args.xray.len() > 1 || args.views.calibration.is_some() {
        return multi_view::register_views(&args);
    }
    let start = Instant::now();
    let path = &args.xray[0];
    let file = XrayFile::read(path).map_err(input(format!("X-ray {}", path.display())))?;
    // Checked before the CT is prepared, which takes the time.
    file.image.check_finite().map_err(input(format!("X-ray {}", path.display())))?;
    let (h, w) = (file.image.height(), file.image.width());
    let detector = detector_for(h, w, &file.meta, &args.geometry)?;
    let intensity = intensity_for(&args.intensity, &file.meta)?;
    let fov = fov_for(&args, h, w)?;
    let Prepared { registration, ct_center, prepare_ms, read_ms } = prepared_registration(&args, &detector, start)?;

    let given_fov = !fov.is_full();
    let mut xray = Xray::new(file.image.clone()).with_intensity(intensity).with_fov(fov);
    if !given_fov && !args.no_auto_fov {
        xray = xray.with_detected_fov().map_err(input("X-ray field of view"))?;
    }
    let result = registration.register_xray(&xray).map_err(|e| match e {
        RayembError::Image(_) | RayembError::XraySize { .. } => CliError::Input(format!("X-ray: {e}")),
        other => CliError::Failed(other.to_string()),
    })?;
    for warning in &result.warnings {
        eprintln!("rayemb: warning: {}", warning_text(warning));
    }
    if let Some(path) = &args.overlay {
        overlay::write(path, &registration, &xray, &result).map_err(input(format!("--overlay {}", path.display())))?;
    }
    let sid = (result.estimate.pose.inverse().translation() - ct_center.coords).norm();
    let carm = CArmPose::from_pose(&result.estimate.pose, sid);
    let json = serde_json::json!({
        "world_to_camera": rows(&result.estimate.pose),
        "pnp_world_to_camera": rows(&result.estimate.pnp.pose),
        "carm": {
            "lao_rao_deg": carm.lao_rao.to_degrees(),
            "cra_cau_deg": carm.cra_cau.to_degrees(),
            "in_plane_deg": carm.in_plane.to_degrees(),
            "source_to_isocenter_mm": sid,
            "isocenter_mm": [carm.isocenter.x, carm.isocenter.y, carm.isocenter.z],
        },
        "landmarks": result.landmarks.len(),
        "pnp_inliers": result.estimate.pnp.num_inliers,
        "pnp_rmse_px": result.estimate.pnp.rmse_px,
        "refined": result.estimate.refinement.is_some(),
        "hypothesis": result.estimate.hypothesis.index(),
        "finest_level_starts": result.estimate.finest_level_starts,
        "check_similarity": result.estimate.refinement.as_ref().map(|r| r.check_similarity),
        "check_drop": result.estimate.refinement.as_ref().map(|r| r.check_drop),
        "agreement": result.estimate.agreement,
        "alignment": result.estimate.alignment.map(|a| serde_json::json!({"tiles": a.tiles, "aligned": a.aligned})),
        "warnings": result.warnings.iter().map(warning_text).collect::<Vec<_>>(),
        "intensity": intensity.name(),
        "fov": {
            "circle": xray.fov().circle.map(|c| [c.u, c.v, c.radius]),
            "masked_pixels": xray.fov().mask.as_ref().map(|m| m.data().iter().filter(|v| **v < 0.5).count()),
            "found_in_pixels": !given_fov && !args.no_auto_fov,
        },
        "detector": {
            "height": h,
            "width": w,
            "sdd_mm": detector.sdd(),
            "pixel_spacing_mm": detector.pixel_spacing(),
            "principal_point_px": detector.principal_point(),
        },
        "timings_ms": timings_json(read_ms, prepare_ms, &result.timings, start),
    });
    println!("{json}");
    Ok(())
}

fn prepare(args: PrepareArgs) -> Result<(), CliError> {
    let start = Instant::now();
    let detector = match (&args.xray, args.detector_size) {
        (Some(path), _) => {
            let file = XrayFile::read(path).map_err(input(format!("X-ray {}", path.display())))?;
            detector_for(file.image.height(), file.image.width(), &file.meta, &args.geometry)?
        }
        (None, Some([h, w])) => detector_for(h, w, &XrayMeta::new(rayemb::image::XrayFormat::Npy), &args.geometry)?,
        _ => return Err(CliError::Input("give --xray FILE or --detector-size ROWS,COLUMNS".into())),
    };
    let (ct, bone) = load_ct(&args.ct)?;
    let weights = load_weights(args.setup.weights.as_deref())?;
    let config = config_for(&args.setup, RegistrationConfig::default())?;
    let bar = spinner("preparing the CT (templates, bone points, refinement volumes)");
    let prepared = PreparedCt::new_with_progress(&weights, &ct, &bone, &detector, &config, &show_preparation(&bar));
    bar.finish_and_clear();
    let prepared = prepared.map_err(input("preparing the CT"))?;
    prepared.save(&args.out).map_err(input(format!("--out {}", args.out.display())))?;
    let info = prepared.info();
    println!(
        "{}",
        serde_json::json!({
            "out": args.out,
            "ct_sha256": info.ct_sha256,
            "mask_sha256": info.mask_sha256,
            "weights_sha256": info.weights_sha256,
            "points": prepared.points().len(),
            "templates": info.config.prepare.templates.len(),
            "working_detector": info.working_detector,
            "ms": ms(start),
        })
    );
    Ok(())
}

/// The `timings_ms` of `register`'s JSON: reading, preparing, each registration stage, and in all.
fn timings_json(
    read_ms: f64,
    prepare_ms: f64,
    register: &rayemb::registration::Timings,
    start: Instant,
) -> serde_json::Value {
    serde_json::json!({"read": read_ms, "prepare": prepare_ms, "register": register, "total": ms(start)})
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

#[cfg(test)]
mod tests {
    use super::{list, spacing};

    #[test]
    fn comma_lists_take_exactly_their_length() {
        assert_eq!(list::<f64, 4>("-10,5,0,850"), Ok([-10.0, 5.0, 0.0, 850.0]));
        assert_eq!(list::<usize, 3>("2, 2, 1"), Ok([2, 2, 1]));
        assert!(list::<usize, 3>("2,2").unwrap_err().contains("got 2"));
        assert!(list::<usize, 3>("2,x,1").unwrap_err().contains("'x'"));
        assert_eq!(spacing("0.2"), Ok([0.2, 0.2]));
        assert_eq!(spacing("0.2,0.3"), Ok([0.2, 0.3]));
        assert!(spacing("1,2,3").is_err());
    }
}
