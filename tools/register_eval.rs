//! The whole registration on a benchmark in the `shared/eval-dev` format: for each X-ray,
//! landmarks by ray embeddings, the pose by EPnP inside MAGSAC++, refinement by multi-scale NCC
//! (`rayemb::Registration` with its defaults, the paper's), against the true pose.
//!
//! ```text
//! cargo run --release --example register_eval -- ../shared/eval-dev data/cxr.nii.gz data/mask.nii.gz
//! cargo run --release --example register_eval -- ../shared/eval-dev data/cxr.nii.gz data/mask.nii.gz \
//!     --weights weights/cxr-long-stage2.safetensors
//! ```
//! One JSON line per view `{"case", "mtre_pnp_mm", "mtre_mm", "pnp_inliers", "landmark_median_px",
//! "ms", ...}`, then a summary last: `{"cases", "median_mtre_mm", "gfr_10mm", "success_2mm",
//! "median_mtre_pnp_mm", "gfr_10mm_pnp", "median_ms", "registered": {..}, "pnp": {..}}`, the last two
//! `rayemb::eval::MethodSummary`s (mTRE and mPD percentiles, GFR at 10 and 5 mm) of the registered
//! and the PnP poses. mTRE is over the dataset's 3D landmarks; GFR@10mm is the fraction of views
//! with mTRE above 10 mm (the paper's gross failure rate). `ms` is one `register` call; preparing the CT (templates, points, refinement
//! volumes: once per CT) is `prepare_ms`.

use std::path::PathBuf;
use std::time::Instant;

use clap::Parser;
use rayemb::drr::Volume;
use rayemb::embed::Weights;
use rayemb::eval::{MethodSummary, RegisteredView};
use rayemb::geom::{mean, median};
use rayemb::{Registration, RegistrationConfig};
use rayemb_dev::eval_dev::EvalDev;

/// Register every view of an eval-dev dataset and compare with the true poses.
#[derive(Parser)]
struct Args {
    /// A dataset directory in the eval-dev format.
    dataset: PathBuf,
    /// Give the registration each view's recorded field of view (`case.json`'s `fov_circle`,
    /// `fov_rect`), as a user passing `--fov-circle` would; otherwise none.
    #[arg(long, conflicts_with = "auto_fov")]
    recorded_fov: bool,
    /// Let the registration find each view's field of view (`Xray::with_detected_fov`).
    #[arg(long)]
    auto_fov: bool,
    /// Outlier rejection on every refinement level (`rayemb::refine::OutlierRejection`).
    #[arg(long)]
    reject_outliers: bool,
    /// Leave the pixels beyond the CT's scanned range out of the refinement
    /// (`RefineConfig::with_scan_coverage(1.0)`; the default's `precise` does already).
    #[arg(long, conflicts_with = "keep_beyond_scan")]
    mask_beyond_scan: bool,
    /// Keep them (`with_scan_coverage(None)`), as before the default left them out.
    #[arg(long)]
    keep_beyond_scan: bool,
    /// No search over the template grid's poses (`RegistrationConfig::search_starts` off), as
    /// before the default searched when a refined pose sits on a flat similarity peak.
    #[arg(long)]
    no_search: bool,
    /// Its CT (NIfTI, HU).
    ct: PathBuf,
    /// The CT's bone mask: a TotalSegmentator label map or a binary 0/1 mask (all 0 and 1:
    /// binary), or `hu:T`; or leave it out and give `--bone-hu`.
    mask: Option<String>,
    /// Bone = voxels at or above this HU, instead of a mask file.
    #[arg(long)]
    bone_hu: Option<f32>,
    /// Encoder weights (default: the shipped example-CT weights).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Stop at the PnP pose.
    #[arg(long)]
    no_refine: bool,
    /// Refine at the X-ray's full working resolution too (`RefineConfig::full_resolution`: a
    /// fourth level on the unbinned image and the full CT; about 4x the time per view).
    #[arg(long, conflicts_with = "no_refine")]
    full_resolution: bool,
    /// Straighten the X-ray's intensity curve before a last level
    /// (`RefineConfig::intensity_matched`).
    #[arg(long, conflicts_with_all = ["no_refine", "full_resolution"])]
    match_intensity: bool,
    /// `--match-intensity` with the X-ray's bone contrast fitted too
    /// (`RefineConfig::contrast_matched`).
    #[arg(long, conflicts_with_all = ["no_refine", "full_resolution", "match_intensity"])]
    match_contrast: bool,
    /// Newton steps at the finest level (`RefineConfig::newton_finish`).
    #[arg(long, conflicts_with_all = ["no_refine", "full_resolution", "match_intensity", "match_contrast"])]
    newton_finish: bool,
    /// PnP inlier threshold (px of the X-ray); default: the paper's 10.
    #[arg(long)]
    threshold_px: Option<f64>,
    /// Only the first N views.
    #[arg(long)]
    cases: Option<usize>,
    /// Seed of the points, template subsets and minimal samples.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// A registration config as JSON (RegistrationConfig's serde form; missing fields are the
    /// defaults) instead of the default; the flags above still apply on top.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print the config as JSON and exit.
    #[arg(long)]
    print_config: bool,
}

fn main() -> Result<(), rayemb_dev::DevError> {
    let args = Args::parse();
    let weights_path = args.weights.clone().unwrap_or_else(|| rayemb_dev::repo_root().join("weights/cxr.safetensors"));
    let mut config = match &args.config {
        Some(p) => serde_json::from_str(&std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?)?,
        None => RegistrationConfig::default(),
    }
    .with_seed(args.seed);
    if let Some(t) = args.threshold_px {
        let pnp = config.pnp.with_threshold_px(t);
        config = config.with_pnp(pnp);
    }
    if args.no_refine {
        config = config.without_refinement();
    }
    if args.full_resolution {
        config = config.with_refine(Some(rayemb::refine::RefineConfig::full_resolution()));
    }
    if args.match_intensity {
        config = config.with_refine(Some(rayemb::refine::RefineConfig::intensity_matched()));
    }
    if args.match_contrast {
        config = config.with_refine(Some(rayemb::refine::RefineConfig::contrast_matched()));
    }
    if args.newton_finish {
        config = config.with_refine(Some(rayemb::refine::RefineConfig::newton_finish()));
    }
    if args.reject_outliers
        && let Some(r) = config.refine.clone()
    {
        let robust = r.with_outlier_rejection(Some(rayemb::refine::OutlierRejection::default()));
        config = config.with_refine(Some(robust));
    }
    if (args.mask_beyond_scan || args.keep_beyond_scan)
        && let Some(r) = config.refine.clone()
    {
        let coverage = if args.keep_beyond_scan { None } else { Some(1.0) };
        config = config.with_refine(Some(r.with_scan_coverage(coverage)));
    }
    if args.no_search {
        config = config.with_search_starts(None);
    }
    if args.print_config {
        println!("{}", serde_json::to_string_pretty(&config)?);
        return Ok(());
    }
    let weights = Weights::load(&weights_path)?;
    let set = EvalDev::open(&args.dataset)?;
    let landmarks = set.landmark_points();
    let first = set.load(0)?;
    let t0 = Instant::now();
    let ct = Volume::from_nifti(&args.ct)?;
    let bone = rayemb_dev::bone_source(args.mask.as_deref(), args.bone_hu)?.mask_for(&ct)?;
    let registration = Registration::new(weights, &ct, &bone, first.camera.detector(), config)?;
    let prepare_ms = t0.elapsed().as_secs_f64() * 1e3;

    let n = args.cases.map_or(set.len(), |c| c.min(set.len()));
    let (mut refined, mut pnp, mut times) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..n {
        let case = set.load(i)?;
        let t = Instant::now();
        let xray = case.xray(args.recorded_fov).and_then(|x| if args.auto_fov { x.with_detected_fov() } else { Ok(x) });
        let view = xray.and_then(|x| RegisteredView::with_xray(&registration, &case, &x, &landmarks));
        let ms = t.elapsed().as_secs_f64() * 1e3;
        times.push(ms);
        // A view the pipeline cannot register counts as a gross failure, as in the paper.
        let RegisteredView { result: r, pnp: at_pnp, registered: at_end, found_px, true_px, .. } = match view {
            Ok(v) => v,
            Err(e) => {
                println!("{}", serde_json::json!({"case": case.name, "error": e.to_string(), "ms": ms}));
                refined.push(None);
                pnp.push(None);
                continue;
            }
        };
        let scale = spread(&found_px) / spread(&true_px);
        println!(
            "{}",
            serde_json::json!({
                "case": case.name, "mtre_pnp_mm": at_pnp.mtre_mm, "mtre_mm": at_end.mtre_mm,
                "mpd_pnp_mm": at_pnp.mpd_mm, "mpd_mm": at_end.mpd_mm,
                "rot_err_deg": at_end.rotation_err_rad.to_degrees(), "trans_err_mm": at_end.translation_err_mm,
                "pnp_inliers": r.estimate.pnp.num_inliers, "pnp_rmse_px": r.estimate.pnp.rmse_px,
                "landmark_median_px": median(&at_pnp.landmark_errors_px).ok(),
                // Where PnP's error lies: along the viewing axis or across it (camera frame).
                "pnp_depth_err_mm": at_pnp.depth_err_mm, "pnp_lateral_err_mm": at_pnp.lateral_err_mm,
                "landmark_scale": scale, "agreement": r.estimate.agreement,
                "hypothesis": r.estimate.hypothesis.index(), "finest_level_starts": r.estimate.finest_level_starts,
                "refine_similarity": r.estimate.refinement.as_ref().map(|f| f.similarity),
                "check_similarity": r.estimate.refinement.as_ref().map(|f| f.check_similarity),
                "check_drop": r.estimate.refinement.as_ref().map(|f| f.check_drop),
                "alignment_tiles": r.estimate.alignment.map(|a| a.tiles),
                "alignment_aligned": r.estimate.alignment.map(|a| a.aligned),
                "check_ms": r.timings.check_ms,
                "warnings": r.warnings.iter().map(rayemb::Warning::name).collect::<Vec<_>>(),
                "fitted_gamma": r.estimate.refinement.as_ref().and_then(|f| f.contrast).map(|c| c.gamma),
                "fitted_bone_factor": r.estimate.refinement.as_ref().and_then(|f| f.contrast).and_then(|c| c.bone_factor),
                "depth_shift_mm": r.estimate.refinement.as_ref().and_then(|f| f.depth_shift_mm),
                "ms": ms, "landmarks_ms": r.timings.landmarks_ms, "pnp_ms": r.timings.pnp_ms,
                "refine_ms": r.timings.refine_ms, "partial_view": case.meta.render.partial_view,
                // The registered pose (CT world -> camera, 4x4 rows), for checks run afterwards.
                "pose": rows(&r.estimate.pose),
            })
        );
        refined.push(Some(at_end));
        pnp.push(Some(at_pnp));
    }
    let ms_per_image = mean(&times)?;
    let end = MethodSummary::new(&refined, ms_per_image)?;
    let start = MethodSummary::new(&pnp, ms_per_image)?;
    println!(
        "{}",
        serde_json::json!({
            "cases": end.cases,
            "median_mtre_mm": end.mtre_p50,
            "gfr_10mm": end.gfr10,
            "success_2mm": end.success_2mm,
            "median_mtre_pnp_mm": start.mtre_p50,
            "gfr_10mm_pnp": start.gfr10,
            "median_ms": median(&times)?,
            "prepare_ms": prepare_ms,
            "refine": registration.config().refine.is_some(),
            "weights": weights_path.display().to_string(),
            "registered": end,
            "pnp": start,
        })
    );
    Ok(())
}

/// A pose's 4x4 matrix as rows.
fn rows(pose: &rayemb::geom::Pose) -> [[f64; 4]; 4] {
    let m = pose.to_matrix4();
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

/// Root-mean-square distance of pixels from their mean.
fn spread(px: &[nalgebra::Point2<f64>]) -> f64 {
    let n = px.len().max(1) as f64;
    let m = px.iter().fold(nalgebra::Vector2::zeros(), |a, p| a + p.coords) / n;
    (px.iter().map(|p| (p.coords - m).norm_squared()).sum::<f64>() / n).sqrt()
}
