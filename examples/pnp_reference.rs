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

use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::Parser;
use nalgebra::{Matrix3, Point2, Point3, Vector3};
use rayemb::geom::Pose;
use rayemb::pnp::{Correspondences, FinalFit, Intrinsics, PnpConfig, PnpSolver, epnp, refine_pose};
use serde::{Deserialize, Serialize};

type Error = Box<dyn std::error::Error>;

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

#[derive(Deserialize)]
struct CaseJson {
    #[serde(rename = "K")]
    k: [[f64; 3]; 3],
    #[serde(rename = "R_true")]
    r_true: [[f64; 3]; 3],
    t_true: [f64; 3],
    results: Results,
}

#[derive(Deserialize)]
struct Results {
    opencv_usac_magsac: OpenCvResult,
    opencv_epnp_true_inliers: OpenCvResult,
}

#[derive(Deserialize)]
struct OpenCvResult {
    mtre_mm: Option<f64>,
    ms: Option<f64>,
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

struct Case {
    name: String,
    points: Vec<Point3<f64>>,
    pixels: Vec<Point2<f64>>,
    inliers: Vec<bool>,
    intrinsics: Intrinsics,
    truth: Pose,
    json: CaseJson,
}

fn read_npy<T: npyz::Deserialize>(path: &Path) -> Result<(Vec<u64>, Vec<T>), Error> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let file = npyz::NpyFile::new(&bytes[..])?;
    let shape = file.shape().to_vec();
    if shape.len() > 1 && matches!(file.order(), npyz::Order::Fortran) {
        return Err(format!("{}: Fortran order is not supported", path.display()).into());
    }
    Ok((shape, file.into_vec()?))
}

fn read_case(dir: &Path) -> Result<Case, Error> {
    let json: CaseJson = serde_json::from_str(&std::fs::read_to_string(dir.join("case.json"))?)?;
    let (s3, p3) = read_npy::<f64>(&dir.join("points3d.npy"))?;
    let (s2, p2) = read_npy::<f64>(&dir.join("points2d.npy"))?;
    let (_, inliers) = read_npy::<bool>(&dir.join("inlier_truth.npy"))?;
    if s3.get(1) != Some(&3) || s2.get(1) != Some(&2) {
        return Err(format!("{}: expected n x 3 and n x 2 arrays, got {s3:?} and {s2:?}", dir.display()).into());
    }
    let points = p3.chunks_exact(3).map(|c| Point3::new(c[0], c[1], c[2])).collect();
    let pixels = p2.chunks_exact(2).map(|c| Point2::new(c[0], c[1])).collect();
    let k = Matrix3::from_fn(|r, c| json.k[r][c]);
    let r = Matrix3::from_fn(|i, j| json.r_true[i][j]);
    let truth = Pose::from_matrix3(&r, Vector3::from(json.t_true))?;
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(Case { name, points, pixels, inliers, intrinsics: Intrinsics::from_matrix(&k)?, truth, json })
}

/// Rotation error (deg, as `make_pnp_refs.py` computes it), translation error (mm) and mTRE over
/// all the case's object points (mm).
fn errors(pose: &Pose, truth: &Pose, points: &[Point3<f64>]) -> (f64, f64, f64) {
    let rel = pose.rotation().matrix().transpose() * truth.rotation().matrix();
    let rot = ((rel.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
    let trans = (pose.translation() - truth.translation()).norm();
    let mtre = points.iter().map(|p| (pose.apply(p) - truth.apply(p)).norm()).sum::<f64>() / points.len() as f64;
    (rot, trans, mtre)
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        values[n / 2]
    } else {
        (values[n / 2 - 1] + values[n / 2]) / 2.0
    }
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

    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&args.dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("case.json").is_file())
        .collect();
    dirs.sort();
    if dirs.is_empty() {
        return Err(format!("no caseNN/case.json under {}", args.dir.display()).into());
    }

    let (mut ours_ms, mut opencv_ms) = (Vec::new(), Vec::new());
    let (mut met, mut epnp_matches) = (0, 0);
    for dir in &dirs {
        let case = read_case(dir)?;
        let correspondences = Correspondences::new(&case.points, &case.pixels)?;
        let mut times = Vec::with_capacity(args.repeats);
        let mut result = None;
        for _ in 0..args.repeats.max(1) {
            let start = Instant::now();
            let r = solver.solve(&correspondences, &case.intrinsics)?;
            times.push(start.elapsed().as_secs_f64() * 1e3);
            result = Some(r);
        }
        let Some(result) = result else { continue };
        let ms = median(&mut times);
        let (rot, trans, mtre) = errors(&result.pose, &case.truth, &case.points);

        // EPnP alone, and EPnP then Levenberg-Marquardt, on the true inliers.
        let (inl_pts, inl_px): (Vec<_>, Vec<_>) = case
            .points
            .iter()
            .zip(&case.pixels)
            .zip(&case.inliers)
            .filter(|(_, inlier)| **inlier)
            .map(|((p, q), _)| (*p, *q))
            .unzip();
        let true_inliers = Correspondences::new(&inl_pts, &inl_px)?;
        let epnp_pose = epnp(&true_inliers, &case.intrinsics)?;
        let (_, _, epnp_mtre) = errors(&epnp_pose, &case.truth, &case.points);
        let lm = refine_pose(&true_inliers, &case.intrinsics, &epnp_pose, None, 50)?;
        let (_, _, lm_mtre) = errors(&lm.pose, &case.truth, &case.points);

        let usac = &case.json.results.opencv_usac_magsac;
        let cv_epnp = case.json.results.opencv_epnp_true_inliers.mtre_mm;
        let target = usac.mtre_mm.map(|m| 1.1 * m + 0.1);
        let meets = target.is_some_and(|t| mtre <= t);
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
            mtre_mm: mtre,
            rot_err_deg: rot,
            trans_err_mm: trans,
            ms,
            inliers: result.num_inliers,
            true_inliers: inl_pts.len(),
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
        median_ms: median(&mut ours_ms),
        opencv_usac_median_ms_case_json: median(&mut opencv_ms),
        threshold_px: config.threshold_px,
        max_iterations: config.max_iterations,
        confidence: config.confidence,
        repeats: args.repeats,
    };
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}
