//! Why a registration's pose search (`Refiner::search` over the template grid, as
//! `RegistrationConfig::search_starts` runs it) fails on a view: for each view of a benchmark,
//! the search's hits ranked as the registration ranks them, each hit's mTRE against the true
//! pose, the rank of the hit nearest the truth, and refinements (the registration's refiner)
//! from the true pose, from the nearest hit and from the best-ranked starts (one per basin, as
//! the registration takes them), each with its similarity, peak sharpness (`check_drop`) and
//! tile check.
//!
//! ```text
//! cargo run --release --example search_probe -- data/physics/eval-vhf \
//!     ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz \
//!     --weights weights/patient-wide.safetensors --auto-fov --reject-outliers --cases case005,case022
//! ```
//! One JSON line per view.

use std::path::PathBuf;

use clap::Parser;
use rayemb::drr::{Renderer, Siddon, Volume};
use rayemb::embed::Weights;
use rayemb::geom::{Camera, Pose, mtre};
use rayemb::image::{Image, PngOptions, Window};
use rayemb::refine::OutlierRejection;
use rayemb::registration::same_basin;
use rayemb::{Registration, RegistrationConfig, SearchStarts};
use rayemb_dev::eval_dev::EvalDev;

/// Probe the pose search on a benchmark's views.
#[derive(Parser)]
struct Args {
    /// The benchmark (eval-dev format).
    dataset: PathBuf,
    /// Its CT (NIfTI, HU).
    ct: PathBuf,
    /// Its bone mask.
    mask: Option<String>,
    /// Encoder weights (the templates are prepared with them; no landmarks are found).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Find each view's field of view, as register_eval --auto-fov.
    #[arg(long)]
    auto_fov: bool,
    /// Outlier rejection on every refinement level, as register_eval --reject-outliers.
    #[arg(long)]
    reject_outliers: bool,
    /// Only these views (names, comma-separated).
    #[arg(long, value_delimiter = ',')]
    cases: Vec<String>,
    /// How many of the best-ranked hits to print.
    #[arg(long, default_value_t = 10)]
    top: usize,
    /// How many of the best-ranked hits to refine.
    #[arg(long, default_value_t = 3)]
    refine_top: usize,
    /// Source-to-isocentre distances (mm) of the search's candidates, comma-separated, instead of
    /// the template grid's one.
    #[arg(long, value_delimiter = ',')]
    distances: Vec<f64>,
    /// Write each view's working X-ray, its field of view and DRRs at the true pose and where
    /// the refinement from it ends into this folder (8-bit PNGs, 1-99 % windows).
    #[arg(long)]
    png: Option<PathBuf>,
}

fn main() -> Result<(), rayemb_dev::DevError> {
    let args = Args::parse();
    let weights_path = args.weights.clone().unwrap_or_else(|| rayemb_dev::repo_root().join("weights/cxr.safetensors"));
    let weights = Weights::load(&weights_path)?;
    let set = EvalDev::open(&args.dataset)?;
    let landmarks = set.landmark_points();
    let first = set.load(0)?;
    let ct = Volume::from_nifti(&args.ct)?;
    let bone = rayemb_dev::bone_source(args.mask.as_deref(), None)?.mask_for(&ct)?;
    let mut config = RegistrationConfig::default();
    if args.reject_outliers
        && let Some(r) = config.refine.clone()
    {
        config = config.with_refine(Some(r.with_outlier_rejection(Some(OutlierRejection::default()))));
    }
    let registration = Registration::new(weights, &ct, &bone, first.camera.detector(), config)?;
    let refiner = registration.refiner().ok_or("the default config refines")?;
    let search = registration.config().search_starts.clone().unwrap_or_else(SearchStarts::default);
    let check = registration.config().alignment_check.unwrap_or_default();
    let center = registration.attenuation().center();
    let grid = registration.config().prepare.templates;
    let distances = if args.distances.is_empty() { vec![grid.source_to_isocenter] } else { args.distances.clone() };
    let mut candidates = Vec::new();
    for d in distances {
        let at = rayemb::geom::TemplateGrid { source_to_isocenter: d, ..grid };
        candidates.extend(search.candidates(&at, center)?);
    }
    for i in 0..set.len() {
        let case = set.load(i)?;
        if !args.cases.is_empty() && !args.cases.contains(&case.name) {
            continue;
        }
        let truth = *case.camera.world_to_camera();
        let mut xray = case.xray(false)?;
        if args.auto_fov {
            xray = xray.with_detected_fov()?;
        }
        let working = registration.working_xray(&xray)?;
        let err = |p: &Pose| mtre(&landmarks, &truth, p);
        // A refinement from `pose`, the tile check of where it ends, and that pose.
        let refined = |pose: Pose| -> Result<(serde_json::Value, Option<Pose>), rayemb_dev::DevError> {
            let camera = Camera::new(working.detector, pose);
            let r = match refiner.refine_masked(&working.image, working.fov.as_ref(), &camera) {
                Ok(r) => r,
                Err(e) => return Ok((serde_json::json!({"start_mm": err(&pose)?, "error": e.to_string()}), None)),
            };
            let a = registration.alignment(&working, &r.pose, &check.tiles)?;
            Ok((
                serde_json::json!({
                    "start_mm": err(&pose)?, "mtre_mm": err(&r.pose)?, "similarity": r.similarity,
                    "check_drop": r.check_drop, "aligned": a.aligned, "tiles": a.tiles, "flagged": check.flags(&a),
                }),
                Some(r.pose),
            ))
        };
        let from_truth = refined(truth)?;
        if let Some(dir) = &args.png {
            std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
            let window = PngOptions::default().with_window(Window::Percentile { lo: 1.0, hi: 99.0 });
            let png =
                |what: &str, image: &Image| image.save_png(dir.join(format!("{}-{what}.png", case.name)), &window);
            png("xray", &working.image)?;
            if let Some(f) = &working.fov {
                f.save_png(dir.join(format!("{}-fov.png", case.name)), &PngOptions::default())?;
            }
            let drr =
                |pose: Pose| Siddon::default().render(registration.attenuation(), &Camera::new(working.detector, pose));
            png("drr-truth", &drr(truth)?)?;
            if let Some(end) = from_truth.1 {
                png("drr-from-truth", &drr(end)?)?;
            }
        }
        let hits =
            refiner.search(&working.image, working.fov.as_ref(), &working.detector, &candidates, &search.search)?;
        let errs: Vec<f64> = hits.iter().map(|h| err(&h.pose)).collect::<Result<_, _>>()?;
        let nearest = (0..hits.len()).min_by(|&a, &b| errs[a].total_cmp(&errs[b])).ok_or("no hits")?;
        // The candidate nearest the truth before its shift, and where the search ranked it.
        let raw: Vec<f64> = candidates.iter().map(&err).collect::<Result<_, _>>()?;
        let nearest_candidate = (0..raw.len()).min_by(|&a, &b| raw[a].total_cmp(&raw[b])).ok_or("no candidates")?;
        let candidate_rank = hits.iter().position(|h| h.index == nearest_candidate);
        let top: Vec<serde_json::Value> = hits
            .iter()
            .zip(&errs)
            .take(args.top)
            .map(|(h, e)| {
                // Where the hit puts the CT's centre against the truth, in the true camera's
                // frame: along the beam (depth) and across it.
                let off = h.pose.apply(&center) - truth.apply(&center);
                serde_json::json!({"index": h.index, "evidence": h.evidence(), "score": h.score,
                    "pixels": h.pixels, "mtre_mm": e, "depth_mm": off.z, "across_mm": off.xy().norm(),
                    "rotation_deg": h.pose.distance(&truth).0.to_degrees()})
            })
            .collect();
        // The starts as the registration takes them: one per basin, in rank order.
        let mut basins: Vec<usize> = Vec::new();
        for (k, h) in hits.iter().enumerate() {
            if !basins.iter().any(|&b| same_basin(&hits[b].pose, &h.pose, &center)) {
                basins.push(k);
            }
        }
        let basin_rank = basins.iter().filter(|&&b| b <= nearest).count();
        let from_top: Vec<serde_json::Value> = basins
            .iter()
            .take(args.refine_top)
            .map(|&b| Ok(refined(hits[b].pose)?.0))
            .collect::<Result<_, rayemb_dev::DevError>>()?;
        println!(
            "{}",
            serde_json::json!({
                "case": case.name,
                "truth": from_truth.0,
                "nearest_hit": {"rank": nearest, "basin_rank": basin_rank, "mtre_mm": errs[nearest], "evidence": hits[nearest].evidence(),
                    "refined": refined(hits[nearest].pose)?.0},
                "nearest_candidate": {"mtre_mm": raw[nearest_candidate], "rank": candidate_rank,
                    "hit_mtre_mm": candidate_rank.map(|r| errs[r])},
                "top": top,
                "from_top": from_top,
            })
        );
    }
    Ok(())
}
