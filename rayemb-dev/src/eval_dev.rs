//! The `shared/eval-dev` registration benchmark format: simulated X-rays of the example CT at
//! known poses.
//!
//! A dataset directory holds `landmarks.json` (landmarks in CT scanner world, mm: the frame of
//! the CT's NIfTI sform, which [`rayemb::drr::Volume::from_nifti`] uses) and `caseNNN/`
//! directories, each with `image.npy` (height x width f32, row 0 at the top, a line-integral
//! image scaled to about [0, 1]) and `case.json` (`K`, `world_to_camera`: CT world -> camera
//! with x right, y down, z from the source towards the detector, `landmarks_px`, and how the
//! image was degraded). These are exactly rayemb-geom's conventions, so the true camera is
//! `Camera::new(Detector::from_intrinsics(K, height, width, sdd), world_to_camera)`.
//!
//! ```no_run
//! use rayemb_dev::eval_dev::EvalDev;
//! let set = EvalDev::open("../shared/eval-dev")?;
//! let landmarks = set.landmark_points();          // CT world, mm
//! for case in set.cases() {
//!     let case = case?;
//!     let truth = case.camera;                    // detector + true world -> camera pose
//!     let _ = (&case.image, truth.project_all(&landmarks)?);
//! }
//! # Ok::<(), rayemb_dev::DevError>(())
//! ```

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix4, Point2, Point3};
use rayemb::geom::{Camera, Detector, RigidTransform};
use rayemb::image::Image;
use serde::Deserialize;

use crate::{DevError, npy};

/// One landmark of `landmarks.json`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Landmark {
    /// Its name (`vertebrae_T4`, `clavicula_left`, `pelvis_03`, ...).
    pub name: String,
    /// Its TotalSegmentator label id in the CT's label map, when it is a labelled bone's centroid
    /// (eval-dev); the pelvis sets' fixed points have none.
    #[serde(default)]
    pub label: Option<u16>,
    /// Its voxel indices (i, j, k) in the CT, where the set gives them.
    #[serde(default)]
    pub voxel_ijk: Option<[f64; 3]>,
    /// The landmark in CT scanner world (mm).
    pub world_mm: [f64; 3],
}

#[derive(Debug, Deserialize)]
struct LandmarksJson {
    landmarks: Vec<Landmark>,
}

/// How a case's image was rendered and degraded (`case.json`'s `render`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct RenderInfo {
    /// The renderer (`diffdrr 0.6.1 siddon`).
    pub renderer: String,
    /// DiffDRR's bone attenuation multiplier (1 to 3).
    pub bone_attenuation_multiplier: f64,
    /// Gaussian blur (pixels).
    pub blur_sigma_px: f64,
    /// The gamma applied after min-max scaling.
    pub gamma: f64,
    /// Standard deviation of the added Gaussian noise.
    pub noise_std: f64,
    /// Whether the view was shifted so that part of the anatomy leaves the field of view.
    pub partial_view: bool,
    /// DiffDRR's render time on 2 CPU threads (s).
    pub seconds_cpu_2threads: f64,
}

/// `case.json`, as stored.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct CaseJson {
    /// Image rows.
    pub height: usize,
    /// Image columns.
    pub width: usize,
    /// Source-to-detector distance (mm).
    pub sdd_mm: f64,
    /// Pixel spacing `[along columns, along rows]` (mm).
    pub pixel_spacing_mm: [f64; 2],
    /// Intrinsics: `(u, v) = (K X)[..2] / (K X)[2]` for camera points `X`.
    #[serde(rename = "K")]
    pub k: [[f64; 3]; 3],
    /// CT world -> camera (4 x 4, rows).
    pub world_to_camera: [[f64; 4]; 4],
    /// The landmarks' true pixel positions `(u, v)`, in `landmarks.json`'s order.
    pub landmarks_px: Vec<[f64; 2]>,
    /// Rendering and degradation.
    pub render: RenderInfo,
}

/// One view, loaded.
#[derive(Debug, Clone)]
pub struct EvalCase {
    /// The directory name (`case000`).
    pub name: String,
    /// The X-ray (height x width, row 0 at the top).
    pub image: Image,
    /// The true camera: the detector from `K` and the true CT world -> camera pose.
    pub camera: Camera,
    /// The landmarks' true pixel positions `(u, v)`.
    pub landmarks_px: Vec<Point2<f64>>,
    /// Everything in `case.json`.
    pub meta: CaseJson,
}

/// A dataset directory: its landmarks and the list of its cases (loaded on demand).
#[derive(Debug, Clone)]
pub struct EvalDev {
    /// The dataset directory.
    pub dir: PathBuf,
    /// The landmarks, in file order.
    pub landmarks: Vec<Landmark>,
    /// The `caseNNN` directories, sorted by name.
    pub case_dirs: Vec<PathBuf>,
}

impl EvalDev {
    /// Reads `landmarks.json` and lists the case directories (those holding a `case.json`).
    pub fn open(dir: impl AsRef<Path>) -> Result<Self, DevError> {
        let dir = dir.as_ref().to_path_buf();
        let lj: LandmarksJson = read_json(&dir.join("landmarks.json"))?;
        if lj.landmarks.is_empty() {
            return Err(format!("{}: no landmarks", dir.display()).into());
        }
        let mut case_dirs: Vec<PathBuf> = std::fs::read_dir(&dir)
            .map_err(|e| format!("{}: {e}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join("case.json").is_file())
            .collect();
        case_dirs.sort();
        Ok(Self { dir, landmarks: lj.landmarks, case_dirs })
    }

    /// The landmarks as points (CT world, mm), for `rayemb::geom::mtre` and projection.
    pub fn landmark_points(&self) -> Vec<Point3<f64>> {
        self.landmarks.iter().map(|l| Point3::from(l.world_mm)).collect()
    }

    /// The number of cases.
    pub fn len(&self) -> usize {
        self.case_dirs.len()
    }

    /// Whether there are no cases.
    pub fn is_empty(&self) -> bool {
        self.case_dirs.is_empty()
    }

    /// Loads case `index` (in sorted order); also checks that it has one pixel position per
    /// landmark.
    pub fn load(&self, index: usize) -> Result<EvalCase, DevError> {
        let dir = self.case_dirs.get(index).ok_or_else(|| format!("no case {index} in {}", self.dir.display()))?;
        let case = load_case(dir)?;
        if case.landmarks_px.len() != self.landmarks.len() {
            return Err(format!(
                "{}: {} landmark pixels for {} landmarks",
                dir.display(),
                case.landmarks_px.len(),
                self.landmarks.len()
            )
            .into());
        }
        Ok(case)
    }

    /// Every case, loaded one at a time.
    pub fn cases(&self) -> impl Iterator<Item = Result<EvalCase, DevError>> + '_ {
        (0..self.len()).map(|i| self.load(i))
    }
}

/// Loads one case directory (`image.npy` + `case.json`) and builds its true camera.
pub fn load_case(dir: impl AsRef<Path>) -> Result<EvalCase, DevError> {
    let dir = dir.as_ref();
    let meta: CaseJson = read_json(&dir.join("case.json"))?;
    let k = Matrix3::from_fn(|r, c| meta.k[r][c]);
    let detector = Detector::from_intrinsics(&k, meta.height, meta.width, meta.sdd_mm)?;
    let spacing = detector.pixel_spacing();
    if (spacing[0] - meta.pixel_spacing_mm[0]).abs() > 1e-6 || (spacing[1] - meta.pixel_spacing_mm[1]).abs() > 1e-6 {
        return Err(format!(
            "{}: K gives pixel spacing {spacing:?}, case.json says {:?}",
            dir.display(),
            meta.pixel_spacing_mm
        )
        .into());
    }
    let pose = RigidTransform::from_matrix4(&Matrix4::from_fn(|r, c| meta.world_to_camera[r][c]))?;
    let img = npy::read_f32(&dir.join("image.npy"))?;
    if img.shape != [meta.height, meta.width] {
        return Err(format!(
            "{}: image.npy is {:?}, case.json says {} x {}",
            dir.display(),
            img.shape,
            meta.height,
            meta.width
        )
        .into());
    }
    Ok(EvalCase {
        name: dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        image: Image::new(meta.height, meta.width, img.data)?,
        camera: Camera::new(detector, pose),
        landmarks_px: meta.landmarks_px.iter().map(|p| Point2::new(p[0], p[1])).collect(),
        meta,
    })
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, DevError> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?)
}

/// `truth` (CT world -> camera) moved by a rotation of exactly `rotation_rad` about a uniformly
/// random axis through `center` (CT world, mm) and a translation of exactly `translation_mm` in a
/// uniformly random direction (CT world), both drawn from `seed`: the starting poses of the
/// refinement benchmark (5 deg and 15 mm there).
pub fn perturbed_pose(
    truth: &rayemb::geom::Pose,
    center: &Point3<f64>,
    rotation_rad: f64,
    translation_mm: f64,
    seed: u64,
) -> rayemb::geom::Pose {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut unit = || -> nalgebra::Vector3<f64> {
        loop {
            // Rejection sampling in the unit ball gives a uniform direction.
            let v = nalgebra::Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            let n = v.norm();
            if n > 1e-3 && n <= 1.0 {
                return v / n;
            }
        }
    };
    let axis = unit();
    let dir = unit();
    let rot = nalgebra::Rotation3::new(axis * rotation_rad);
    // X -> center + R (X - center) + t, then the true pose.
    let moved = RigidTransform::new(rot, center.coords - rot * center.coords + dir * translation_mm);
    moved.then(truth)
}
