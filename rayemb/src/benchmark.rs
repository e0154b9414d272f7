//! Registration benchmarks on disk: simulated X-rays at known poses in the eval-dev format
//! (`../shared/eval-dev`, `eval-vhf`, `eval-abdomen-pelvis`), read into the true cameras
//! [`crate::eval`] scores against.
//!
//! A benchmark directory holds `landmarks.json` (`{"landmarks": [{"name", "world_mm", and
//! optionally "label" (a TotalSegmentator label id) and "voxel_ijk"}, ...]}`, landmarks in CT
//! world mm: the frame of the CT's NIfTI sform, which [`crate::drr::Volume::from_nifti`] uses)
//! and `caseNNN/` directories, each with `image.npy` (height x width f32, row 0 at the top, line
//! integrals scaled to about [0, 1]) and `case.json` (`height`, `width`, `sdd_mm`,
//! `pixel_spacing_mm`, `K`, `world_to_camera`: CT world -> camera with x right, y down, z from
//! the source towards the detector, `landmarks_px`, and `render`: how the view was made and
//! degraded). These are rayemb-geom's conventions, so the true camera is
//! `Camera::new(Detector::from_intrinsics(K, height, width, sdd), world_to_camera)`.
//!
//! ```no_run
//! use rayemb::benchmark::Benchmark;
//! let set = Benchmark::open("../shared/eval-dev")?;
//! let landmarks = set.landmark_points();          // CT world, mm
//! for case in set.cases() {
//!     let case = case?;
//!     let truth = case.camera;                    // detector + true world -> camera pose
//!     let _ = (&case.image, truth.project_all(&landmarks)?);
//! }
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix4, Point2, Point3};
use serde::Deserialize;

use crate::error::RayembError;
use crate::geom::{Camera, Detector, RigidTransform};
use crate::image::{Circle, FieldOfView, Image, IntensityModel, XrayFile};
use crate::xray::Xray;

/// One landmark of `landmarks.json`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct BenchmarkLandmark {
    /// Its name (`vertebrae_T4`, `clavicula_left`, `pelvis_03`, ...).
    pub name: String,
    /// Its TotalSegmentator label id in the CT's label map, when it is a labelled bone's centroid
    /// (eval-dev); the pelvis sets' fixed points have none.
    #[serde(default)]
    pub label: Option<u16>,
    /// Its voxel indices (i, j, k) in the CT, where the set gives them.
    #[serde(default)]
    pub voxel_ijk: Option<[f64; 3]>,
    /// The landmark in CT world (mm).
    pub world_mm: [f64; 3],
}

#[derive(Debug, Deserialize)]
struct LandmarksJson {
    landmarks: Vec<BenchmarkLandmark>,
}

/// How a case's image was rendered and degraded (`case.json`'s `render`). The DiffDRR fields
/// default to an undegraded DRR where a set made otherwise (`rayemb-physics`) leaves them out.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct RenderInfo {
    /// The renderer (`diffdrr 0.6.1 siddon`, `rayemb-physics`).
    pub renderer: String,
    /// DiffDRR's bone attenuation multiplier (1 to 3).
    #[serde(default = "one")]
    pub bone_attenuation_multiplier: f64,
    /// Gaussian blur (pixels).
    #[serde(default)]
    pub blur_sigma_px: f64,
    /// The gamma applied after min-max scaling.
    #[serde(default = "one")]
    pub gamma: f64,
    /// Standard deviation of the added Gaussian noise.
    #[serde(default)]
    pub noise_std: f64,
    /// Whether the view was shifted so that part of the anatomy leaves the field of view.
    #[serde(default)]
    pub partial_view: bool,
    /// The render time on 2 CPU threads (s).
    #[serde(default)]
    pub seconds_cpu_2threads: f64,
}

fn one() -> f64 {
    1.0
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
    /// How the image's values relate to attenuation (`line-integral`, `raw`, `inverted`;
    /// [`IntensityModel`]'s names); absent: line integrals, as DiffDRR's sets.
    #[serde(default)]
    pub intensity: Option<String>,
    /// The field of view's circle `[u, v, radius]` (px), where the image has one (an image
    /// intensifier's).
    #[serde(default)]
    pub fov_circle: Option<[f64; 3]>,
    /// The collimated rectangle `[top, bottom, left, right]` (px: first and one-past-last row
    /// and column inside), where blades close in.
    #[serde(default)]
    pub fov_rect: Option<[usize; 4]>,
    /// A physically simulated view's record (`rayemb::physics::SimulationRecord`), as stored.
    #[serde(default)]
    pub physics: Option<serde_json::Value>,
}

/// One view, loaded.
#[derive(Debug, Clone)]
pub struct BenchmarkCase {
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

/// A benchmark directory: its landmarks and the list of its cases (loaded on demand).
#[derive(Debug, Clone)]
pub struct Benchmark {
    /// The directory.
    pub dir: PathBuf,
    /// The landmarks, in file order.
    pub landmarks: Vec<BenchmarkLandmark>,
    /// The `caseNNN` directories, sorted by name.
    pub case_dirs: Vec<PathBuf>,
}

impl Benchmark {
    /// Reads `landmarks.json` and lists the case directories (those holding a `case.json`).
    /// A missing or malformed `landmarks.json`, or one without landmarks, is a
    /// [`RayembError::Benchmark`] naming the file.
    ///
    /// See the [module](self) for an example.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self, RayembError> {
        let dir = dir.as_ref().to_path_buf();
        let landmarks = read_landmarks(dir.join("landmarks.json"))?;
        let entries =
            std::fs::read_dir(&dir).map_err(|e| RayembError::Benchmark { path: dir.clone(), reason: e.to_string() })?;
        let mut case_dirs: Vec<PathBuf> =
            entries.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.join("case.json").is_file()).collect();
        case_dirs.sort();
        Ok(Self { dir, landmarks, case_dirs })
    }

    /// The landmarks as points (CT world, mm), for [`crate::geom::mtre`] and projection.
    ///
    /// See the [module](self) for an example.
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
    pub fn load(&self, index: usize) -> Result<BenchmarkCase, RayembError> {
        let dir = self.case_dirs.get(index).ok_or_else(|| RayembError::Benchmark {
            path: self.dir.clone(),
            reason: format!("no case {index} (it has {})", self.case_dirs.len()),
        })?;
        let case = load_case(dir)?;
        if case.landmarks_px.len() != self.landmarks.len() {
            return Err(RayembError::Benchmark {
                path: dir.join("case.json"),
                reason: format!("{} landmark pixels for {} landmarks", case.landmarks_px.len(), self.landmarks.len()),
            });
        }
        Ok(case)
    }

    /// Every case, loaded one at a time.
    ///
    /// See the [module](self) for an example.
    pub fn cases(&self) -> impl Iterator<Item = Result<BenchmarkCase, RayembError>> + '_ {
        (0..self.len()).map(|i| self.load(i))
    }
}

/// The angle (radians) between two cameras' viewing axes (CT world -> camera poses).
///
/// ```
/// use rayemb::benchmark::viewing_angle;
/// use rayemb::geom::{CArmPose, nalgebra::Point3};
/// let a = CArmPose::new(-0.6, 0.0, 0.0, 850.0, Point3::origin()).world_to_camera();
/// let b = CArmPose::new(0.8, 0.0, 0.0, 850.0, Point3::origin()).world_to_camera();
/// assert!((viewing_angle(&a, &b) - 1.4).abs() < 1e-9);
/// ```
pub fn viewing_angle(a: &crate::geom::Pose, b: &crate::geom::Pose) -> f64 {
    // The viewing axis (camera z) in CT world is the rotation's third row.
    let (ra, rb) = (a.rotation().matrix(), b.rotation().matrix());
    let cos = (0..3).map(|k| ra[(2, k)] * rb[(2, k)]).sum::<f64>();
    cos.clamp(-1.0, 1.0).acos()
}

/// Every pair of views `(i, j)`, `i < j`, whose viewing axes are `min_rad` to `max_rad` apart,
/// in order: the view pairs of a multi-view evaluation.
///
/// ```
/// use rayemb::benchmark::view_pairs;
/// use rayemb::geom::{CArmPose, nalgebra::Point3};
/// let views: Vec<_> = [-0.7, -0.6, 0.0, 0.7, 0.9]
///     .map(|lao| CArmPose::new(lao, 0.0, 0.0, 850.0, Point3::origin()).world_to_camera())
///     .into();
/// let pairs = view_pairs(&views, 60f64.to_radians(), 110f64.to_radians());
/// // 80, 92, 74 and 86 degrees apart; view 2 is within 60 degrees of every other.
/// assert_eq!(pairs, vec![(0, 3), (0, 4), (1, 3), (1, 4)]);
/// ```
pub fn view_pairs(poses: &[crate::geom::Pose], min_rad: f64, max_rad: f64) -> Vec<(usize, usize)> {
    (0..poses.len())
        .flat_map(|i| (i + 1..poses.len()).map(move |j| (i, j)))
        .filter(|&(i, j)| (min_rad..=max_rad).contains(&viewing_angle(&poses[i], &poses[j])))
        .collect()
}

/// Reads a landmark list (`{"landmarks": [{"name", "world_mm", ...}, ...]}`, a benchmark's
/// `landmarks.json`, also what [`crate::embed::FixedLandmarkTrainer`] is given); an error on a
/// missing, malformed or empty list.
pub fn read_landmarks(path: impl AsRef<Path>) -> Result<Vec<BenchmarkLandmark>, RayembError> {
    let path = path.as_ref();
    let lj: LandmarksJson = read_json(path)?;
    if lj.landmarks.is_empty() {
        return Err(RayembError::Benchmark { path: path.to_path_buf(), reason: "no landmarks".into() });
    }
    Ok(lj.landmarks)
}

/// Loads one case directory (`image.npy` + `case.json`) and builds its true camera.
pub fn load_case(dir: impl AsRef<Path>) -> Result<BenchmarkCase, RayembError> {
    let dir = dir.as_ref();
    let json = dir.join("case.json");
    let meta: CaseJson = read_json(&json)?;
    let bad = |reason: String| RayembError::Benchmark { path: json.clone(), reason };
    let k = Matrix3::from_fn(|r, c| meta.k[r][c]);
    let detector = Detector::from_intrinsics(&k, meta.height, meta.width, meta.sdd_mm)?;
    let spacing = detector.pixel_spacing();
    if (spacing[0] - meta.pixel_spacing_mm[0]).abs() > 1e-6 || (spacing[1] - meta.pixel_spacing_mm[1]).abs() > 1e-6 {
        return Err(bad(format!(
            "K gives pixel spacing {spacing:?}, pixel_spacing_mm says {:?}",
            meta.pixel_spacing_mm
        )));
    }
    let pose = RigidTransform::from_matrix4(&Matrix4::from_fn(|r, c| meta.world_to_camera[r][c]))?;
    // Line integrals as npy (DiffDRR's sets), or a C-arm's image as PNG or TIFF.
    let file = ["image.npy", "image.png", "image.tif", "image.tiff"]
        .iter()
        .map(|f| dir.join(f))
        .find(|p| p.exists())
        .unwrap_or_else(|| dir.join("image.npy"));
    let image = XrayFile::read(&file)?.image;
    if (image.height(), image.width()) != (meta.height, meta.width) {
        return Err(bad(format!(
            "{} is {} x {}, case.json says {} x {}",
            file.display(),
            image.height(),
            image.width(),
            meta.height,
            meta.width
        )));
    }
    Ok(BenchmarkCase {
        name: dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        image,
        camera: Camera::new(detector, pose),
        landmarks_px: meta.landmarks_px.iter().map(|p| Point2::new(p[0], p[1])).collect(),
        meta,
    })
}

impl BenchmarkCase {
    /// The case's X-ray with the intensity model `case.json` names, and (`with_fov`) the field
    /// of view it records; without, the registration must find its own.
    ///
    /// Errors: an intensity name [`IntensityModel`] does not know, a recorded field of view that
    /// does not fit the image.
    pub fn xray(&self, with_fov: bool) -> Result<Xray, RayembError> {
        let intensity = match &self.meta.intensity {
            Some(name) => name.parse::<IntensityModel>()?,
            None => IntensityModel::LineIntegral,
        };
        let mut xray = Xray::new(self.image.clone()).with_intensity(intensity);
        if with_fov {
            let mut fov = FieldOfView::full();
            if let Some([u, v, radius]) = self.meta.fov_circle {
                fov = fov.with_circle(Some(Circle { u, v, radius }));
            }
            if let Some([t, b, l, r]) = self.meta.fov_rect {
                let (h, w) = (self.image.height(), self.image.width());
                let mask = (0..h * w)
                    .map(|i| if (t..b).contains(&(i / w)) && (l..r).contains(&(i % w)) { 1.0 } else { 0.0 })
                    .collect();
                fov = fov.with_mask(Some(Image::new(h, w, mask)?));
            }
            xray = xray.with_fov(fov);
        }
        Ok(xray)
    }
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, RayembError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| RayembError::Benchmark { path: path.to_path_buf(), reason: e.to_string() })?;
    serde_json::from_str(&text).map_err(|e| RayembError::Benchmark { path: path.to_path_buf(), reason: e.to_string() })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    /// A one-case benchmark written from scratch: a camera, an image and its landmarks.
    fn write_set(dir: &Path, landmarks_px: &str) {
        std::fs::write(
            dir.join("landmarks.json"),
            r#"{"landmarks": [{"name": "a", "world_mm": [1, 2, 3]}, {"name": "b", "label": 7, "world_mm": [0, 0, 0]}]}"#,
        )
        .unwrap();
        let case = dir.join("case000");
        std::fs::create_dir_all(&case).unwrap();
        let json = format!(
            r#"{{"height": 2, "width": 3, "sdd_mm": 1000.0, "pixel_spacing_mm": [2.0, 2.0],
              "K": [[500.0, 0, 1.5], [0, 500.0, 1.0], [0, 0, 1]],
              "world_to_camera": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 800], [0, 0, 0, 1]],
              "landmarks_px": {landmarks_px},
              "render": {{"renderer": "test", "bone_attenuation_multiplier": 1, "blur_sigma_px": 0, "gamma": 1,
                          "noise_std": 0, "partial_view": true, "seconds_cpu_2threads": 0}}}}"#
        );
        std::fs::write(case.join("case.json"), json).unwrap();
        std::fs::write(case.join("image.npy"), npy_f32(2, 3, &[0.0, 0.1, 0.2, 0.3, 0.4, 0.5])).unwrap();
    }

    /// A little-endian f32 `.npy` (format 1.0) of `rows x cols`, C order.
    fn npy_f32(rows: usize, cols: usize, data: &[f32]) -> Vec<u8> {
        let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({rows}, {cols}), }}");
        while (10 + header.len() + 1) % 64 != 0 {
            header.push(' ');
        }
        header.push('\n');
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend((header.len() as u16).to_le_bytes());
        bytes.extend(header.as_bytes());
        bytes.extend(data.iter().flat_map(|v| v.to_le_bytes()));
        bytes
    }

    #[test]
    fn a_benchmark_reads_its_landmarks_cameras_and_images() {
        let dir = tempfile::tempdir().unwrap();
        write_set(dir.path(), "[[1.0, 2.0], [3.0, 4.0]]");
        let set = Benchmark::open(dir.path()).unwrap();
        assert_eq!((set.len(), set.landmarks[1].label), (1, Some(7)));
        assert_eq!(set.landmark_points()[0], Point3::new(1.0, 2.0, 3.0));
        let case = set.load(0).unwrap();
        assert_eq!((case.name.as_str(), case.image.data()[4]), ("case000", 0.4));
        assert!(case.meta.render.partial_view);
        // The true camera projects the origin at the principal point from 800 mm.
        let uv = case.camera.project(&Point3::origin()).unwrap();
        assert!((uv.x - 1.5).abs() < 1e-12 && (uv.y - 1.0).abs() < 1e-12);
        assert_eq!(case.landmarks_px[1], Point2::new(3.0, 4.0));
        assert!(matches!(set.load(1), Err(RayembError::Benchmark { .. })));
    }

    #[test]
    fn a_broken_benchmark_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let err = Benchmark::open(dir.path()).unwrap_err();
        assert!(err.to_string().contains("landmarks.json"), "{err}");
        write_set(dir.path(), "[[1.0, 2.0]]"); // one pixel for two landmarks
        let err = Benchmark::open(dir.path()).unwrap().load(0).unwrap_err();
        assert!(err.to_string().contains("1 landmark pixels for 2 landmarks"), "{err}");
    }
}
