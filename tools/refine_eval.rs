//! Pose refinement on a registration benchmark in the `shared/eval-dev` format: every view starts
//! from its true pose perturbed by a seeded random 5 deg rotation (about the CT's centre) and
//! 15 mm translation, and is refined by rayemb-refine.
//!
//! ```text
//! cargo run --release --example refine_eval -- ../shared/eval-dev data/cxr.nii.gz
//! cargo run --release --example refine_eval -- ../shared/eval-dev data/cxr.nii.gz --baseline
//! ```
//! Prints one JSON line per view `{"case", "mtre_init_mm", "mtre_mm", "ms", ...}` and a summary
//! last: `{"cases", "median_mtre_mm", "success_2mm", "median_ms", ...}`. `ms` is the refinement
//! alone; preparing the CT's volumes (once per CT, before surgery) is reported on stderr.
//! `--baseline` is the paper's "DiffDRR-only" baseline: 150 iterations from a standard AP pose.

use std::path::PathBuf;
use std::time::Instant;

use clap::Parser;
use rayemb::drr::{HuConversion, Volume};
use rayemb::eval::{MethodSummary, ViewMetrics};
use rayemb::geom::{CArmPose, mean, median, mtre};
use rayemb::refine::{RefineConfig, Refiner, Sparse};
use rayemb_dev::eval_dev::{EvalDev, perturbed_pose};

/// Refine perturbed poses on an eval-dev dataset.
#[derive(Parser)]
struct Args {
    /// A dataset directory (landmarks.json and caseNNN/).
    dataset: PathBuf,
    /// The CT the views were rendered from (NIfTI, HU).
    ct: PathBuf,
    /// The "DiffDRR-only" baseline: start from an AP view at 850 mm, 150 iterations.
    #[arg(long)]
    baseline: bool,
    /// Seed of the starting-pose perturbations (case i uses seed + i).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Bone multiplier of the DiffDRR density the DRRs integrate (one value for every view: the
    /// views' own multipliers are unknown to a real registration).
    #[arg(long, default_value_t = 2.0)]
    bone_multiplier: f32,
    /// Perturbation: rotation (degrees).
    #[arg(long, default_value_t = 5.0)]
    rotation_deg: f64,
    /// Perturbation: translation (mm).
    #[arg(long, default_value_t = 15.0)]
    translation_mm: f64,
    /// Only the first N cases.
    #[arg(long)]
    cases: Option<usize>,
    /// Sparse rendering of this fraction of pixels (global NCC only).
    #[arg(long)]
    sparse: Option<f64>,
    /// A refinement config as JSON (RefineConfig's serde form) instead of the default.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print the default config as JSON and exit.
    #[arg(long)]
    print_config: bool,
}

fn main() -> Result<(), rayemb_dev::DevError> {
    let args = Args::parse();
    let mut config = match &args.config {
        Some(p) => serde_json::from_str(&std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?)?,
        None if args.baseline => RefineConfig::diffdrr_only(),
        None => RefineConfig::default(),
    };
    if let Some(f) = args.sparse {
        config = config.with_sparse(Some(Sparse { fraction: f, seed: args.seed }));
    }
    if args.print_config {
        println!("{}", serde_json::to_string_pretty(&config)?);
        return Ok(());
    }
    let set = EvalDev::open(&args.dataset)?;
    let landmarks = set.landmark_points();
    let t0 = Instant::now();
    let ct = Volume::from_nifti(&args.ct)?;
    let density = HuConversion::diffdrr().with_bone_multiplier(args.bone_multiplier).apply(&ct)?;
    let center = density.center();
    let refiner = Refiner::new(&density, config)?;
    eprintln!("CT read, converted and prepared in {:.0} ms", t0.elapsed().as_secs_f64() * 1e3);

    let n = args.cases.map_or(set.len(), |c| c.min(set.len()));
    let (mut views, mut times) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for i in 0..n {
        let case = set.load(i)?;
        let truth = *case.camera.world_to_camera();
        let start = if args.baseline {
            CArmPose::ap(850.0, center).world_to_camera()
        } else {
            perturbed_pose(
                &truth,
                &center,
                args.rotation_deg.to_radians(),
                args.translation_mm,
                args.seed.wrapping_add(i as u64),
            )
        };
        let initial = case.camera.with_pose(start);
        let t = Instant::now();
        let r = refiner.refine(&case.image, &initial)?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let init = mtre(&landmarks, &truth, &start)?;
        let view = ViewMetrics::new(&landmarks, &case.camera, &r.pose)?;
        println!(
            "{}",
            serde_json::json!({
                "case": case.name, "mtre_init_mm": init, "mtre_mm": view.mtre_mm, "mpd_mm": view.mpd_mm, "ms": ms,
                "iterations": r.iterations, "similarity": r.similarity,
                "rot_err_deg": view.rotation_err_rad.to_degrees(), "trans_err_mm": view.translation_err_mm,
                "partial_view": case.meta.render.partial_view,
            })
        );
        views.push(view);
        times.push(ms);
    }
    let views: Vec<Option<ViewMetrics>> = views.into_iter().map(Some).collect();
    let summary = MethodSummary::new(&views, mean(&times)?)?;
    println!(
        "{}",
        serde_json::json!({
            "cases": summary.cases, "median_mtre_mm": summary.mtre_p50, "success_2mm": summary.success_2mm,
            "median_ms": median(&times)?, "mean_mtre_mm": mean(&views.iter().flatten().map(|v| v.mtre_mm).collect::<Vec<_>>())?,
            "baseline": args.baseline, "bone_multiplier": args.bone_multiplier, "summary": summary,
        })
    );
    Ok(())
}
