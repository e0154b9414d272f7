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
//! EPnP + LM) on the true inliers next to `opencv_epnp_true_inliers`; then a summary line: the
//! fraction of cases within the target, the same fraction for least squares on the true inliers
//! (the oracle: no estimator can expect more), percentiles of our mTRE over OpenCV's, misses per
//! (inlier ratio, noise) group and the time ratio.
//!
//! The large set of issue 21 (300 cases, seeds 1000-1019, nested `seedS/caseNN`):
//!
//! ```text
//! scripts/make-pnp-set target/pnp-set 20
//! cargo run --release --example pnp_reference -- target/pnp-set
//! ```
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
    inlier_ratio: f64,
    noise_px: f64,
    mtre_mm: f64,
    rot_err_deg: f64,
    trans_err_mm: f64,
    /// Median wall time of the repeated solves.
    ms: f64,
    inliers: usize,
    true_inliers: usize,
    /// The final fit's total weight on true outliers, and its mean weight on true inliers: where
    /// the fit departs from least squares on the true inliers.
    outlier_weight_sum: f64,
    inlier_weight_mean: f64,
    rmse_px: f64,
    iterations: usize,
    opencv_usac_mtre_mm: Option<f64>,
    /// `1.1 x OpenCV USAC-MAGSAC + 0.1 mm`.
    target_mtre_mm: Option<f64>,
    meets_target: bool,
    /// Our mTRE over OpenCV USAC-MAGSAC's.
    mtre_ratio: Option<f64>,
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
    /// `meets_target / cases`.
    meets_target_fraction: f64,
    /// The fraction of cases on which least squares on the true inliers (EPnP + LM on them: the
    /// maximum-likelihood pose of an estimator told which points are outliers) meets the same
    /// target: what any estimator can expect.
    oracle_meets_target_fraction: f64,
    /// The fraction of cases on which our mTRE is within `1.1 x` that oracle's `+ 0.1 mm`.
    within_oracle_target_fraction: f64,
    /// Median and 95th percentile of our mTRE over OpenCV USAC-MAGSAC's.
    mtre_ratio_p50: f64,
    mtre_ratio_p95: f64,
    /// Cases per (inlier ratio, noise) group that miss the target, `"ratio/noise": misses`.
    misses_by_group: std::collections::BTreeMap<String, usize>,
    epnp_matches_opencv: usize,
    median_ms: f64,
    opencv_usac_median_ms_case_json: f64,
    /// Our total solve time over OpenCV USAC-MAGSAC's total in the `case.json` files (a guide
    /// when the set was made on another machine or under load).
    time_ratio_total: f64,
    threshold_px: f64,
    max_iterations: usize,
    confidence: f64,
    repeats: usize,
}

fn median(values: &[f64]) -> f64 {
    rayemb::geom::median(values).unwrap_or(f64::NAN)
}

fn percentile(values: &[f64], p: f64) -> f64 {
    rayemb::geom::percentile(values, p).unwrap_or(f64::NAN)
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
    let (mut oracle_met, mut within_oracle) = (0, 0);
    let mut ratios = Vec::new();
    let mut misses_by_group = std::collections::BTreeMap::new();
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

        let (mut outlier_weight_sum, mut inlier_weight_sum) = (0.0, 0.0);
        for (w, &inlier) in result.weights.iter().zip(&case.inliers) {
            if inlier {
                inlier_weight_sum += w;
            } else {
                outlier_weight_sum += w;
            }
        }
        let usac = &case.meta.results.opencv_usac_magsac;
        let cv_epnp = case.meta.results.opencv_epnp_true_inliers.mtre_mm;
        let target = case.target_mtre_mm();
        let meets = target.is_some_and(|t| errors.mtre_mm <= t);
        met += usize::from(meets);
        oracle_met += usize::from(target.is_some_and(|t| lm_mtre <= t));
        within_oracle += usize::from(errors.mtre_mm <= rayemb_dev::pnp_reference::target_mtre_mm(lm_mtre));
        let group = format!("{:.2}/{:.1}", case.meta.inlier_ratio, case.meta.noise_px);
        *misses_by_group.entry(group).or_insert(0) += usize::from(!meets);
        let ratio = usac.mtre_mm.filter(|&m| m > 0.0).map(|m| errors.mtre_mm / m);
        if let Some(r) = ratio {
            ratios.push(r);
        }
        // EPnP is deterministic: it should agree with OpenCV's to well within the noise.
        let epnp_agrees = cv_epnp.is_some_and(|c| (epnp_mtre - c).abs() <= 0.02 * c + 0.01);
        epnp_matches += usize::from(epnp_agrees);
        ours_ms.push(ms);
        if let Some(t) = usac.ms {
            opencv_ms.push(t);
        }
        let line = CaseLine {
            case: case.name.clone(),
            inlier_ratio: case.meta.inlier_ratio,
            noise_px: case.meta.noise_px,
            mtre_mm: errors.mtre_mm,
            rot_err_deg: errors.rot_err_deg,
            trans_err_mm: errors.trans_err_mm,
            ms,
            inliers: result.num_inliers,
            true_inliers: case.num_true_inliers(),
            outlier_weight_sum,
            inlier_weight_mean: inlier_weight_sum / case.num_true_inliers().max(1) as f64,
            rmse_px: result.rmse_px,
            iterations: result.iterations,
            opencv_usac_mtre_mm: usac.mtre_mm,
            target_mtre_mm: target,
            meets_target: meets,
            mtre_ratio: ratio,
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
        meets_target_fraction: met as f64 / ours_ms.len().max(1) as f64,
        oracle_meets_target_fraction: oracle_met as f64 / ours_ms.len().max(1) as f64,
        within_oracle_target_fraction: within_oracle as f64 / ours_ms.len().max(1) as f64,
        mtre_ratio_p50: percentile(&ratios, 50.0),
        mtre_ratio_p95: percentile(&ratios, 95.0),
        misses_by_group,
        epnp_matches_opencv: epnp_matches,
        median_ms: median(&ours_ms),
        opencv_usac_median_ms_case_json: median(&opencv_ms),
        time_ratio_total: ours_ms.iter().sum::<f64>() / opencv_ms.iter().sum::<f64>(),
        threshold_px: config.threshold_px,
        max_iterations: config.max_iterations,
        confidence: config.confidence,
        repeats: args.repeats,
    };
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}
