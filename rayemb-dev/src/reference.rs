//! DiffDRR 0.6.1 reference DRRs (`shared/reference/drr-*` format) and the comparison of our
//! Siddon renderer and projection against them.

use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::{Matrix3, Matrix4, Point3, Vector3};
use rayemb::drr::{HuConversion, Renderer, Siddon, Volume};
use rayemb::geom::{CArmPose, Camera, Detector, RigidTransform};
use serde::{Deserialize, Serialize};

use crate::{DevError, npy};

/// `volume.json` of a reference directory.
#[derive(Debug, Clone, Deserialize)]
pub struct VolumeJson {
    /// `[nx, ny, nz]`.
    pub volume_shape: [usize; 3],
    /// The affine DiffDRR used (the file's affine moved so the volume centre is the origin).
    pub voxel_to_world: [[f64; 4]; 4],
}

/// `caseNN/case.json` of a reference directory.
#[derive(Debug, Clone, Deserialize)]
pub struct CaseJson {
    /// The X-ray source (DiffDRR world, mm).
    pub source: [f64; 3],
    /// DiffDRR's camera-to-world matrix (its camera frame).
    pub camera_to_world: [[f64; 4]; 4],
    /// DiffDRR's intrinsic matrix.
    pub intrinsic: [[f64; 3]; 3],
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// Source-to-detector distance (mm).
    pub sdd: f64,
    /// Pixel spacing along columns (mm).
    pub delx: f64,
    /// Pixel spacing along rows (mm).
    pub dely: f64,
    /// DiffDRR's `reverse_x_axis`.
    pub reverse_x_axis: bool,
    /// DiffDRR's pose: ZXY Euler angles (radians).
    pub euler_zxy_rad: [f64; 3],
    /// DiffDRR's pose: translation (mm).
    pub translation_mm: [f64; 3],
    /// DiffDRR's CPU time for this DRR on 2 threads.
    pub diffdrr_cpu_render_seconds_2threads: f64,
}

/// One reference case, loaded.
#[derive(Debug, Clone)]
pub struct Case {
    /// Directory name (`caseNN`).
    pub name: String,
    /// Its case.json.
    pub meta: CaseJson,
    /// Ray targets (DiffDRR world), row-major.
    pub targets: Vec<Point3<f64>>,
    /// DiffDRR's DRR, row-major.
    pub drr: Vec<f32>,
    /// 3D points (DiffDRR world).
    pub points3d: Vec<Point3<f64>>,
    /// DiffDRR's projections of `points3d`.
    pub points2d: Vec<[f64; 2]>,
}

/// Our numbers for one case.
#[derive(Debug, Clone, Serialize)]
pub struct CaseResult {
    /// Case name.
    pub case: String,
    /// max |ours - theirs| / max(theirs), rendering DiffDRR's own rays.
    pub max_rel_err: f64,
    /// mean |ours - theirs| / max(theirs), rendering DiffDRR's own rays.
    pub mean_rel_err: f64,
    /// The same max, rendering rays from our own camera.
    pub own_rays_max_rel_err: f64,
    /// Largest distance between our pixel-centre targets and DiffDRR's (mm).
    pub max_target_err_mm: f64,
    /// Largest distance between our projections and DiffDRR's (px).
    pub max_proj_err_px: f64,
    /// Our camera built from DiffDRR's Euler angles vs from its matrix: largest target distance (mm).
    pub euler_target_err_mm: f64,
    /// Median wall time of our Siddon render of the whole detector (ms).
    pub median_ms: f64,
    /// DiffDRR's time for the same DRR on this machine (ms).
    pub diffdrr_ms: f64,
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, DevError> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?)
}

fn pts3(v: Vec<[f64; 3]>) -> Vec<Point3<f64>> {
    v.into_iter().map(|p| Point3::new(p[0], p[1], p[2])).collect()
}

/// The reference directory's affine.
pub fn volume_json(dir: &Path) -> Result<VolumeJson, DevError> {
    read_json(&dir.join("volume.json"))
}

/// The `caseNN` directories of a reference directory, sorted.
pub fn case_dirs(dir: &Path) -> Result<Vec<PathBuf>, DevError> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("case.json").is_file())
        .collect();
    v.sort();
    Ok(v)
}

/// Loads one case.
pub fn load_case(dir: &Path) -> Result<Case, DevError> {
    let meta: CaseJson = read_json(&dir.join("case.json"))?;
    let targets = pts3(npy::read_points3(dir.join("ray_targets.npy"))?);
    let drr = npy::read_f32(&dir.join("drr.npy"))?;
    if drr.data.len() != meta.height * meta.width || targets.len() != drr.data.len() {
        return Err(format!("{}: sizes disagree", dir.display()).into());
    }
    Ok(Case {
        name: dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        targets,
        drr: drr.data,
        points3d: pts3(npy::read_points3(dir.join("points3d.npy"))?),
        points2d: npy::read_points2(dir.join("points2d.npy"))?,
        meta,
    })
}

/// DiffDRR's density of a CT on DiffDRR's (centred) affine from `volume.json`.
pub fn diffdrr_density(ct_path: &Path, vj: &VolumeJson) -> Result<Volume<f32>, DevError> {
    let ct = Volume::from_nifti(ct_path)?;
    if ct.dims() != vj.volume_shape {
        return Err(
            format!("{}: dims {:?}, volume.json says {:?}", ct_path.display(), ct.dims(), vj.volume_shape).into()
        );
    }
    let affine = Matrix4::from_fn(|r, c| vj.voxel_to_world[r][c]);
    Ok(HuConversion::diffdrr().apply(&ct)?.with_affine(affine)?)
}

/// Our camera for a case: DiffDRR's camera frame turned 180° about z (x and y reversed), the
/// mirrored readout (`reverse_x_axis = False`) as a detector flip.
pub fn camera_from_matrix(meta: &CaseJson) -> Result<Camera, DevError> {
    let m = Matrix4::from_fn(|r, c| meta.camera_to_world[r][c]);
    let flip = Matrix4::from_diagonal(&nalgebra::Vector4::new(-1.0, -1.0, 1.0, 1.0));
    let c2w = RigidTransform::from_matrix4(&(m * flip))?;
    let detector =
        Detector::new(meta.height, meta.width, meta.sdd, meta.delx, meta.dely)?.with_x_flip(!meta.reverse_x_axis);
    let k = Matrix3::from_fn(|r, c| meta.intrinsic[r][c]);
    let ours = detector.with_x_flip(false).intrinsics();
    if (k - ours).abs().max() > 1e-3 {
        return Err(format!("intrinsics differ: DiffDRR {k}, ours {ours}").into());
    }
    Ok(Camera::new(detector, c2w.inverse()))
}

/// Our camera for a case from DiffDRR's Euler angles and translation, through [`CArmPose`].
pub fn camera_from_euler(meta: &CaseJson) -> Result<Camera, DevError> {
    let view = CArmPose::from_diffdrr(meta.euler_zxy_rad, meta.translation_mm, Point3::origin())?;
    let detector =
        Detector::new(meta.height, meta.width, meta.sdd, meta.delx, meta.dely)?.with_x_flip(!meta.reverse_x_axis);
    Ok(Camera::new(detector, view.world_to_camera()))
}

/// Our Siddon DRR of the case's own rays (DiffDRR's source and targets), row-major.
pub fn render_reference_rays(case: &Case, density: &Volume<f32>) -> Result<Vec<f32>, DevError> {
    let source = Point3::from(Vector3::from(case.meta.source));
    Ok(Siddon::default().render_rays(density, &source, &case.targets)?)
}

/// Compares one case: renders DiffDRR's rays and our own, projects its points, times ours.
pub fn compare(case: &Case, density: &Volume<f32>, timing_reps: usize) -> Result<CaseResult, DevError> {
    let ours = render_reference_rays(case, density)?;
    let peak = case.drr.iter().copied().fold(0f32, f32::max) as f64;
    let diffs: Vec<f64> = ours.iter().zip(&case.drr).map(|(a, b)| (*a as f64 - *b as f64).abs()).collect();
    let max_rel_err = diffs.iter().copied().fold(0.0, f64::max) / peak;
    let mean_rel_err = diffs.iter().sum::<f64>() / diffs.len() as f64 / peak;

    let camera = camera_from_matrix(&case.meta)?;
    let own_targets = camera.pixel_targets();
    let max_target_err_mm = own_targets.iter().zip(&case.targets).map(|(a, b)| (a - b).norm()).fold(0.0, f64::max);
    let euler = camera_from_euler(&case.meta)?;
    let euler_target_err_mm =
        euler.pixel_targets().iter().zip(&case.targets).map(|(a, b)| (a - b).norm()).fold(0.0, f64::max);
    let proj = camera.project_all(&case.points3d)?;
    let max_proj_err_px =
        proj.iter().zip(&case.points2d).map(|(p, q)| (p.x - q[0]).hypot(p.y - q[1])).fold(0.0, f64::max);

    let mut times = Vec::with_capacity(timing_reps);
    let mut own = None;
    for _ in 0..timing_reps.max(1) {
        let t0 = Instant::now();
        own = Some(Siddon::default().render(density, &camera)?);
        times.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    let own = own.ok_or("no render")?;
    let own_rays_max_rel_err =
        own.data().iter().zip(&case.drr).map(|(a, b)| (*a as f64 - *b as f64).abs()).fold(0.0, f64::max) / peak;
    Ok(CaseResult {
        case: case.name.clone(),
        max_rel_err,
        mean_rel_err,
        own_rays_max_rel_err,
        max_target_err_mm,
        max_proj_err_px,
        euler_target_err_mm,
        median_ms: rayemb::geom::median(&times)?,
        diffdrr_ms: case.meta.diffdrr_cpu_render_seconds_2threads * 1e3,
    })
}
