//! Runs rayemb-pnp on OpenCV 5.1's reference PnP problems (`shared/reference/pnp`, or the copy in
//! `tests/fixtures/pnp`) and compares with OpenCV's answers.
//!
//! ```text
//! cargo run --release --example pnp_reference -- ../shared/reference/pnp
//! ```
//!
//! Prints one JSON line per case, `{"case", "mtre_mm", "rot_err_deg", "trans_err_mm", "ms", ..}`
//! (`ms`: the median wall time of `--repeats` solves of that case, one thread), with OpenCV's
//! USAC-MAGSAC mTRE and the target `1.1 x OpenCV + 0.1 mm` next to ours, and EPnP alone (and
//! EPnP + LM) on the true inliers next to `opencv_epnp_true_inliers`; then a summary line.
//!
//! Every setting is `PnpConfig::default()`, the paper's: threshold 10 px (above `k sigma = 3.035 x
//! 2 px`, the largest inlier noise of the reference data), 10000 iterations, confidence 0.9999,
//! the maximum-likelihood final fit, seed 0 for every case. OpenCV solved them with 4 px, 1000
//! iterations and confidence 0.999 (`shared/tools/make_pnp_refs.py`); `--threshold-px` and the
//! other flags change ours.

use std::path::PathBuf;
use std::time::Instant;

use clap::Parser;
use rayemb::pnp::{FinalFit, PnpConfig, PnpSolver, epnp, refine_pose};
use rayemb_dev::pnp_reference::load_cases;
use serde::Serialize;

type Error = rayemb_dev::DevError;

#[derive(Parser, Debug)]
#[command(about = "rayemb-pnp on OpenCV's reference PnP problems")]
struct Args {
    /// The reference directory (with case00, case01, ...).
    dir: PathBuf,
    /// Inlier threshold (px); default: the crate's (the paper's 10 px).
    #[arg(long)]
    threshold_px: Option<f64>,
    /// Solves per case; the reported time is their median.
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Sampler seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Maximum iterations (default: the paper's 10000).
    #[arg(long)]
    max_iterations: Option<usize>,
    /// Confidence (default: the paper's 0.9999).
    #[arg(long)]
    confidence: Option<f64>,
    /// The final fit: the crate's default (maximum likelihood) or MAGSAC++'s σ-consensus++.
    #[arg(long)]
    sigma_consensus: bool,
    /// Reweighting rounds of the final polish (default: the crate's).
    #[arg(long)]
    polish_iterations: Option<usize>,
}

/// One output line, keys in this order.
#[derive(Serialize)]
struct CaseLine {
    case: String,
    mtre_mm: f64,
    rot_err_deg: f64,
    trans_err_mm: f64,
    /// Median wall time of the repeated solves.
    ms: f64,
    inliers: usize,
    true_inliers: usize,
    rmse_px: f64,
    iterations: usize,
    opencv_usac_mtre_mm: Option<f64>,
    /// `1.1 x OpenCV USAC-MAGSAC + 0.1 mm`.
    target_mtre_mm: Option<f64>,
    meets_target: bool,
    /// OpenCV's time in `case.json` (another machine, another run: a guide only).
    opencv_usac_ms_case_json: Option<f64>,
    epnp_true_inliers_mtre_mm: f64,
    opencv_epnp_true_inliers_mtre_mm: Option<f64>,
    epnp_matches_opencv: bool,
    epnp_lm_true_inliers_mtre_mm: f64,
}

/// The last line.
#[derive(Serialize)]
struct Summary {
    summary: bool,
    cases: usize,
    meets_target: usize,
    epnp_matches_opencv: usize,
    median_ms: f64,
    opencv_usac_median_ms_case_json: f64,
    threshold_px: f64,
    max_iterations: usize,
    confidence: f64,
    repeats: usize,
}

fn median(values: &[f64]) -> f64 {
    rayemb::geom::median(values).unwrap_or(f64::NAN)
}

fn main() -> Result<(), Error> {
    let args = Args::parse();
    let mut config = PnpConfig::default().with_seed(args.seed);
    if let Some(t) = args.threshold_px {
        config = config.with_threshold_px(t);
    }
    if let Some(m) = args.max_iterations {
        config = config.with_max_iterations(m);
    }
    if let Some(c) = args.confidence {
        config = config.with_confidence(c);
    }
    if args.sigma_consensus {
        config = config.with_final_fit(FinalFit::SigmaConsensus);
    }
    if let Some(p) = args.polish_iterations {
        config = config.with_polish_iterations(p);
    }
    let solver = PnpSolver::new(config)?;

    let cases = load_cases(&args.dir)?;

    let (mut ours_ms, mut opencv_ms) = (Vec::new(), Vec::new());
    let (mut met, mut epnp_matches) = (0, 0);
    for case in &cases {
        let correspondences = case.correspondences()?;
        let mut times = Vec::with_capacity(args.repeats);
        let mut result = None;
        for _ in 0..args.repeats.max(1) {
            let start = Instant::now();
            let r = solver.solve(&correspondences, &case.intrinsics)?;
            times.push(start.elapsed().as_secs_f64() * 1e3);
            result = Some(r);
        }
        let Some(result) = result else { continue };
        let ms = median(&times);
        let errors = case.errors(&result.pose)?;

        // EPnP alone, and EPnP then Levenberg-Marquardt, on the true inliers.
        let true_inliers = case.true_inliers()?;
        let epnp_pose = epnp(&true_inliers, &case.intrinsics)?;
        let epnp_mtre = case.errors(&epnp_pose)?.mtre_mm;
        let lm = refine_pose(&true_inliers, &case.intrinsics, &epnp_pose, None, 50)?;
        let lm_mtre = case.errors(&lm.pose)?.mtre_mm;

        let usac = &case.meta.results.opencv_usac_magsac;
        let cv_epnp = case.meta.results.opencv_epnp_true_inliers.mtre_mm;
        let target = case.target_mtre_mm();
        let meets = target.is_some_and(|t| errors.mtre_mm <= t);
        met += usize::from(meets);
        // EPnP is deterministic: it should agree with OpenCV's to well within the noise.
        let epnp_agrees = cv_epnp.is_some_and(|c| (epnp_mtre - c).abs() <= 0.02 * c + 0.01);
        epnp_matches += usize::from(epnp_agrees);
        ours_ms.push(ms);
        if let Some(t) = usac.ms {
            opencv_ms.push(t);
        }
        let line = CaseLine {
            case: case.name.clone(),
            mtre_mm: errors.mtre_mm,
            rot_err_deg: errors.rot_err_deg,
            trans_err_mm: errors.trans_err_mm,
            ms,
            inliers: result.num_inliers,
            true_inliers: case.num_true_inliers(),
            rmse_px: result.rmse_px,
            iterations: result.iterations,
            opencv_usac_mtre_mm: usac.mtre_mm,
            target_mtre_mm: target,
            meets_target: meets,
            opencv_usac_ms_case_json: usac.ms,
            epnp_true_inliers_mtre_mm: epnp_mtre,
            opencv_epnp_true_inliers_mtre_mm: cv_epnp,
            epnp_matches_opencv: epnp_agrees,
            epnp_lm_true_inliers_mtre_mm: lm_mtre,
        };
        println!("{}", serde_json::to_string(&line)?);
    }
    let summary = Summary {
        summary: true,
        cases: ours_ms.len(),
        meets_target: met,
        epnp_matches_opencv: epnp_matches,
        median_ms: median(&ours_ms),
        opencv_usac_median_ms_case_json: median(&opencv_ms),
        threshold_px: config.threshold_px,
        max_iterations: config.max_iterations,
        confidence: config.confidence,
        repeats: args.repeats,
    };
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}
