//! Measures landmark detection: for each view of a dataset in the eval-dev format (or of
//! simulated views of a phantom), sample points in the bone mask, find them with the encoder,
//! the template subspaces and test-time augmentation, keep the top 600, and compare each with
//! its true projection.
//!
//! ```text
//! cargo run --release --example correspondence_eval -- ../shared/eval-dev data/cxr.nii.gz data/mask.nii.gz
//! # a phantom never trained on, 20 simulated 256 x 256 views:
//! cargo run --release --example correspondence_eval -- --phantom-seed 9 --views 20 --weights weights/phantoms.safetensors
//! ```
//! One JSON line per view, then a summary line last:
//! `{"cases", "median_err_px", "p90_err_px", "frac_within_5px", "ms_per_image", ...}`, errors in
//! pixels of the dataset's images, `ms_per_image` the per-view time (preprocessing, encoder,
//! search and TTA; the templates are rendered and embedded once per CT, `template_ms`).

use std::path::PathBuf;
use std::time::Instant;

use clap::Parser;
use rayemb::drr::{HuConversion, Mask, Phantom, Volume};
use rayemb::embed::{Augmentation, TrainingScene, Weights};
use rayemb::geom::{Camera, Detector, TemplateGrid, median, percentile};
use rayemb::landmarks::{Templates, detect, sample_points};
use rayemb::subspace::{Ranking, TtaConfig};
use rayemb_dev::eval_dev::EvalDev;

/// Measure 2D landmark detection against the true projections.
#[derive(Parser)]
struct Args {
    /// A dataset directory in the eval-dev format.
    dataset: Option<PathBuf>,
    /// Its CT (NIfTI, HU).
    ct: Option<PathBuf>,
    /// The CT's bone mask: a TotalSegmentator label map or a binary 0/1 mask (all 0 and 1:
    /// binary), or `hu:T`; or leave it out and give `--bone-hu`.
    mask: Option<String>,
    /// Bone = voxels at or above this HU, instead of a mask file.
    #[arg(long)]
    bone_hu: Option<f32>,
    /// Encoder weights (default: the shipped example-CT weights).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Evaluate on simulated views of this phantom instead of a dataset.
    #[arg(long)]
    phantom_seed: Option<u64>,
    /// Simulated views (with --phantom-seed).
    #[arg(long, default_value_t = 20)]
    views: usize,
    /// Side of the simulated views (px, 300 mm detector at 1020 mm).
    #[arg(long, default_value_t = 256)]
    size: usize,
    /// Block-average the CT by these factors before rendering templates (default: as
    /// `Registration::new` chooses, `RegistrationConfig::template_downsample_for`).
    #[arg(long, value_delimiter = ',')]
    downsample: Option<Vec<usize>>,
    /// Points sampled in the bone mask per view.
    #[arg(long, default_value_t = 3000)]
    points: usize,
    /// Points kept by peak similarity.
    #[arg(long, default_value_t = 600)]
    top_k: usize,
    /// Test-time-augmentation rounds.
    #[arg(long, default_value_t = 10)]
    rounds: usize,
    /// How the kept points are chosen: by peak similarity (the paper) or by peak ratio.
    #[arg(long, value_enum, default_value = "similarity")]
    ranking: RankBy,
    /// Shift ensemble radius (0: the encoder alone); default: the weights'.
    #[arg(long)]
    shift_radius: Option<usize>,
    /// Shift ensemble step (px of the encoder's input); default: the weights'.
    #[arg(long)]
    shift_step: Option<usize>,
    /// Seed of the points and the template subsets.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// [`Ranking`] on the command line.
#[derive(Clone, Copy, clap::ValueEnum)]
enum RankBy {
    Similarity,
    PeakRatio,
}

/// One view to evaluate: its image, its true camera.
struct View {
    name: String,
    image: rayemb::image::Image,
    camera: Camera,
}

/// The CT's attenuation for rendering templates and its bone mask (full resolution, for points).
fn ct_scene(
    args: &Args,
    weights: &Weights,
    ct: &PathBuf,
    mask: Option<&str>,
) -> Result<(Volume<f32>, Mask), rayemb_dev::DevError> {
    let hu = Volume::from_nifti(ct)?;
    let bone = rayemb_dev::bone_source(mask, args.bone_hu)?.mask_for(&hu)?;
    let explicit: Option<[usize; 3]> = match &args.downsample {
        Some(f) => Some(f.as_slice().try_into().map_err(|_| "--downsample takes three factors")?),
        None => None,
    };
    // The same choice as `Registration::new`.
    let f = rayemb::RegistrationConfig::default()
        .with_template_downsample(explicit)
        .prepare
        .template_downsample_for(weights, hu.spacing());
    let coarse = if f == [1, 1, 1] { hu } else { hu.downsample(f)? };
    Ok((HuConversion::physical().apply(&coarse)?, bone))
}

fn main() -> Result<(), rayemb_dev::DevError> {
    let args = Args::parse();
    let weights_path = args.weights.clone().unwrap_or_else(|| rayemb_dev::repo_root().join("weights/cxr.safetensors"));
    let mut weights = Weights::load(&weights_path)?;
    let ensemble = &mut weights.preprocess.shift_ensemble;
    ensemble.radius = args.shift_radius.unwrap_or(ensemble.radius);
    ensemble.step = args.shift_step.unwrap_or(ensemble.step);
    let (attenuation, bone, views) = match (&args.phantom_seed, &args.dataset, &args.ct, &args.mask) {
        (Some(seed), _, _, _) => {
            let p = Phantom::builder().seed(*seed).build()?;
            let (mu, bone) = (p.attenuation()?, p.bone_mask());
            let scene = TrainingScene::new(&mu, &bone, 1, *seed)?;
            let det = Detector::square(args.size, 300.0, 1020.0)?;
            let views = (0..args.views)
                .map(|i| {
                    let (camera, image) =
                        scene.synthetic_view(&Augmentation::default(), &det, 1_000_003 * (i as u64 + 1))?;
                    Ok(View { name: format!("phantom{seed}-view{i:03}"), image, camera })
                })
                .collect::<Result<Vec<_>, rayemb_dev::DevError>>()?;
            (mu, bone, views)
        }
        (None, Some(dir), Some(ct), mask) => {
            let (mu, bone) = ct_scene(&args, &weights, ct, mask.as_deref())?;
            let data = EvalDev::open(dir)?;
            let views = data
                .cases()
                .map(|c| c.map(|c| View { name: c.name, image: c.image, camera: c.camera }))
                .collect::<Result<Vec<_>, _>>()?;
            (mu, bone, views)
        }
        _ => return Err("give <dataset> <ct> <mask> (or --bone-hu T for the mask), or --phantom-seed".into()),
    };
    let first = views.first().ok_or("no views")?;
    let t0 = Instant::now();
    let templates = Templates::render(&weights, &attenuation, &TemplateGrid::default(), first.camera.detector())?;
    let template_ms = t0.elapsed().as_secs_f64() * 1e3;
    let ranking = match args.ranking {
        RankBy::Similarity => Ranking::Similarity,
        RankBy::PeakRatio => Ranking::PeakRatio,
    };
    let tta =
        TtaConfig::default().with_top_k(args.top_k).with_rounds(args.rounds).with_seed(args.seed).with_ranking(ranking);
    let mut all = Vec::new();
    let mut times = Vec::new();
    for (i, view) in views.iter().enumerate() {
        let points = sample_points(&bone, args.points, args.seed.wrapping_add(i as u64))?;
        let bank = templates.bank(&points)?;
        let t = Instant::now();
        let found = detect(&weights, &bank, &view.image, view.camera.detector(), &tta)?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let offsets: Vec<_> =
            found.iter().filter_map(|l| view.camera.project(&points[l.point]).map(|uv| l.pixel - uv)).collect();
        let errors: Vec<f64> = offsets.iter().map(|d| d.norm()).collect();
        if errors.is_empty() {
            println!("{}", serde_json::json!({"case": view.name, "points": 0}));
            continue;
        }
        println!(
            "{}",
            serde_json::json!({
                "case": view.name,
                "points": errors.len(),
                "median_err_px": median(&errors)?,
                "frac_within_5px": errors.iter().filter(|e| **e <= 5.0).count() as f64 / errors.len() as f64,
                "median_offset_px": [
                    median(&offsets.iter().map(|d| d.x).collect::<Vec<_>>())?,
                    median(&offsets.iter().map(|d| d.y).collect::<Vec<_>>())?,
                ],
                "ms": ms,
            })
        );
        all.extend(errors);
        times.push(ms);
    }
    if all.is_empty() {
        return Err("no view gave correspondences".into());
    }
    println!(
        "{}",
        serde_json::json!({
            "cases": times.len(),
            "median_err_px": median(&all)?,
            "p90_err_px": percentile(&all, 90.0)?,
            "frac_within_5px": all.iter().filter(|e| **e <= 5.0).count() as f64 / all.len() as f64,
            "ms_per_image": median(&times)?,
            "template_ms": template_ms,
            "templates": templates.len(),
            "points": args.points,
            "top_k": args.top_k,
            "rounds": args.rounds,
            "ranking": format!("{ranking:?}"),
            "zoom": weights.preprocess.zoom,
            "shift_ensemble": weights.preprocess.shift_ensemble,
            "weights": weights_path.display().to_string(),
        })
    );
    Ok(())
}
