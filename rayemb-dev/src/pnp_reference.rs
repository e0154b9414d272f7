//! OpenCV 5.1's reference PnP problems (`shared/reference/pnp` format, copied to
//! `tests/fixtures/pnp`; made by `shared/tools/make_pnp_refs.py`) and the errors of a pose against
//! their ground truth, computed as that script computes them.
//!
//! Each `caseNN` directory holds `points3d.npy` (n x 3, mm, object frame), `points2d.npy` (n x 2,
//! pixels, centres at `c + 0.5`), `inlier_truth.npy` (n booleans) and `case.json` (`K`, the true
//! object-to-camera pose, and OpenCV's answers with their errors and times).
//!
//! ```
//! use rayemb_dev::pnp_reference::{fixtures_dir, load_cases};
//! let cases = load_cases(&fixtures_dir())?;
//! assert_eq!(cases.len(), 15);
//! let case = &cases[0];
//! // The truth has no error, and the target is 1.1 x OpenCV's USAC-MAGSAC mTRE + 0.1 mm.
//! let e = case.errors(&case.truth)?;
//! assert_eq!((e.rot_err_deg, e.trans_err_mm, e.mtre_mm), (0.0, 0.0, 0.0));
//! assert!(case.target_mtre_mm().is_some_and(|t| t > 0.1));
//! # Ok::<(), rayemb_dev::DevError>(())
//! ```

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Point2, Point3, Vector3};
use rayemb::geom::Pose;
use rayemb::pnp::{Correspondences, Intrinsics};
use serde::{Deserialize, Serialize};

use crate::{DevError, npy};

/// The issue's accuracy target on a case: our mTRE may be at most `TARGET_RATIO` times OpenCV's
/// USAC-MAGSAC mTRE plus [`TARGET_SLACK_MM`].
pub const TARGET_RATIO: f64 = 1.1;
/// The additive slack of the accuracy target (mm).
pub const TARGET_SLACK_MM: f64 = 0.1;

/// The accuracy target (mm) for a case on which OpenCV's USAC-MAGSAC has mTRE `opencv_mtre_mm`.
///
/// ```
/// assert!((rayemb_dev::pnp_reference::target_mtre_mm(1.0) - 1.2).abs() < 1e-12);
/// ```
pub fn target_mtre_mm(opencv_mtre_mm: f64) -> f64 {
    TARGET_RATIO * opencv_mtre_mm + TARGET_SLACK_MM
}

/// `caseNN/case.json` of a reference directory.
#[derive(Debug, Clone, Deserialize)]
pub struct CaseJson {
    /// The intrinsic matrix (pixels).
    #[serde(rename = "K")]
    pub k: [[f64; 3]; 3],
    /// Image width (px).
    pub width: usize,
    /// Image height (px).
    pub height: usize,
    /// The true rotation, object to camera.
    #[serde(rename = "R_true")]
    pub r_true: [[f64; 3]; 3],
    /// The true translation, object to camera (mm).
    pub t_true: [f64; 3],
    /// The probability of each correspondence being an inlier.
    pub inlier_ratio: f64,
    /// The inliers' Gaussian noise per axis (px).
    pub noise_px: f64,
    /// Number of correspondences.
    pub n: usize,
    /// The OpenCV version that solved the case.
    pub opencv_version: String,
    /// OpenCV's answers.
    pub results: Results,
}

/// OpenCV's answers on a case (threshold 4 px, 1000 iterations, confidence 0.999, one thread).
#[derive(Debug, Clone, Deserialize)]
pub struct Results {
    /// Classic RANSAC with the EPnP minimal solver.
    pub opencv_ransac_epnp: OpenCvResult,
    /// USAC with MAGSAC scoring and σ local optimisation.
    pub opencv_usac_magsac: OpenCvResult,
    /// EPnP on the true inliers only.
    pub opencv_epnp_true_inliers: OpenCvResult,
}

/// One of OpenCV's answers: its errors against the truth (absent when it failed) and its time.
#[derive(Debug, Clone, Default, Deserialize)]
pub struct OpenCvResult {
    /// Whether OpenCV found no pose.
    #[serde(default)]
    pub failed: bool,
    /// Rotation error (degrees).
    pub rot_err_deg: Option<f64>,
    /// Translation error (mm).
    pub trans_err_mm: Option<f64>,
    /// Mean 3D error over all the case's object points (mm).
    pub mtre_mm: Option<f64>,
    /// Wall time on the machine that made the case (ms; not for the EPnP on the true inliers).
    pub ms: Option<f64>,
    /// The inliers it reported (not for the EPnP on the true inliers).
    pub n_inliers: Option<usize>,
}

/// One reference case, loaded.
#[derive(Debug, Clone)]
pub struct Case {
    /// Directory name (`caseNN`).
    pub name: String,
    /// 3D points (object frame, mm).
    pub points: Vec<Point3<f64>>,
    /// Their observations (pixels), inliers and outliers.
    pub pixels: Vec<Point2<f64>>,
    /// Whether each correspondence is an inlier.
    pub inliers: Vec<bool>,
    /// The camera, from `K`.
    pub intrinsics: Intrinsics,
    /// The true pose, object to camera.
    pub truth: Pose,
    /// Its case.json.
    pub meta: CaseJson,
}

/// The errors of a pose against a case's truth, as `make_pnp_refs.py` computes them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PoseErrors {
    /// Angle of the relative rotation (degrees).
    pub rot_err_deg: f64,
    /// Distance between the translations (mm).
    pub trans_err_mm: f64,
    /// Mean 3D error over all the case's object points, inliers and outliers (mm).
    pub mtre_mm: f64,
}

impl Case {
    /// All the correspondences.
    pub fn correspondences(&self) -> Result<Correspondences, DevError> {
        Ok(Correspondences::new(&self.points, &self.pixels)?)
    }

    /// The true inliers only.
    pub fn true_inliers(&self) -> Result<Correspondences, DevError> {
        let (points, pixels): (Vec<_>, Vec<_>) = self
            .points
            .iter()
            .zip(&self.pixels)
            .zip(&self.inliers)
            .filter(|(_, inlier)| **inlier)
            .map(|((p, q), _)| (*p, *q))
            .unzip();
        Ok(Correspondences::new(&points, &pixels)?)
    }

    /// How many correspondences are inliers.
    pub fn num_true_inliers(&self) -> usize {
        self.inliers.iter().filter(|i| **i).count()
    }

    /// The errors of `pose` (object to camera) against the truth.
    pub fn errors(&self, pose: &Pose) -> Result<PoseErrors, DevError> {
        let (rot, trans) = pose.distance(&self.truth);
        Ok(PoseErrors {
            rot_err_deg: rot.to_degrees(),
            trans_err_mm: trans,
            mtre_mm: rayemb::geom::mtre(&self.points, &self.truth, pose)?,
        })
    }

    /// The accuracy target (mm): [`target_mtre_mm`] of OpenCV's USAC-MAGSAC mTRE; `None` where
    /// OpenCV failed.
    pub fn target_mtre_mm(&self) -> Option<f64> {
        self.meta.results.opencv_usac_magsac.mtre_mm.map(target_mtre_mm)
    }
}

/// The copy of the reference problems in the repository, `tests/fixtures/pnp`.
pub fn fixtures_dir() -> PathBuf {
    crate::repo_root().join("tests").join("fixtures").join("pnp")
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, DevError> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?)
}

/// Loads one case directory.
pub fn load_case(dir: &Path) -> Result<Case, DevError> {
    let meta: CaseJson = read_json(&dir.join("case.json"))?;
    let points: Vec<_> =
        npy::read_points3(dir.join("points3d.npy"))?.into_iter().map(|p| Point3::new(p[0], p[1], p[2])).collect();
    let pixels: Vec<_> =
        npy::read_points2(dir.join("points2d.npy"))?.into_iter().map(|q| Point2::new(q[0], q[1])).collect();
    let inliers = npy::read::<bool>(dir.join("inlier_truth.npy"))?.data;
    if points.is_empty() || pixels.len() != points.len() || inliers.len() != points.len() || meta.n != points.len() {
        return Err(format!(
            "{}: {} 3D points, {} pixels, {} inlier flags, case.json says n = {}",
            dir.display(),
            points.len(),
            pixels.len(),
            inliers.len(),
            meta.n
        )
        .into());
    }
    let k = Matrix3::from_fn(|r, c| meta.k[r][c]);
    let r = Matrix3::from_fn(|r, c| meta.r_true[r][c]);
    let truth = Pose::from_matrix3(&r, Vector3::from(meta.t_true)).map_err(|e| format!("{}: {e}", dir.display()))?;
    Ok(Case {
        name: dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        points,
        pixels,
        inliers,
        intrinsics: Intrinsics::from_matrix(&k).map_err(|e| format!("{}: {e}", dir.display()))?,
        truth,
        meta,
    })
}

/// Loads every `caseNN` directory of a reference directory, sorted by name, or, where it has none,
/// of each of its subdirectories (a set made by `scripts/make-pnp-set`: `seedS/caseNN`, named so);
/// an error if there is none.
pub fn load_cases(dir: &Path) -> Result<Vec<Case>, DevError> {
    let mut dirs = crate::reference::case_dirs(dir)?;
    if dirs.is_empty() {
        let mut subdirs: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| format!("{}: {e}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir())
            .collect();
        subdirs.sort();
        for sub in subdirs {
            dirs.extend(crate::reference::case_dirs(&sub)?);
        }
    }
    if dirs.is_empty() {
        return Err(format!("no caseNN/case.json under {} or its subdirectories", dir.display()).into());
    }
    dirs.iter()
        .map(|d| {
            let mut case = load_case(d)?;
            if let Ok(rel) = d.strip_prefix(dir) {
                case.name = rel.to_string_lossy().into_owned();
            }
            Ok(case)
        })
        .collect()
}
