//! DRRs as numpy arrays (`rayemb.render`), poses to and from DiffDRR's C-arm parameters
//! (`rayemb.to_diffdrr`, `rayemb.from_diffdrr`), and the built-in phantom (`rayemb.phantom`).

use numpy::{PyArray2, PyReadonlyArray2, ToPyArray};
use pyo3::prelude::*;
use rayemb::drr::{HuConversion, Phantom, Renderer, Siddon};
use rayemb::geom::nalgebra::{Point3, Vector3};
use rayemb::geom::{CArmPose, Camera, EulerConvention, Pose};

use crate::error;
use crate::registration::PyDetector;
use crate::volume::{PyMask, PyVolume, array4, matrix4};

/// Three coordinates or angles, as Python tuples.
type Vec3 = (f64, f64, f64);

fn pose_from(a: &PyReadonlyArray2<'_, f64>) -> PyResult<Pose> {
    Pose::from_matrix4(&matrix4(a, "pose")?).map_err(error)
}

/// A DRR of `ct` at `world_to_camera` (4 x 4, CT world -> camera, mm) on `detector`: Siddon line
/// integrals of DiffDRR's density (bone scaled by `bone_multiplier`), float32 `[row, column]`.
/// The GIL is released meanwhile.
#[pyfunction]
#[pyo3(signature = (ct, world_to_camera, detector, bone_multiplier=1.0))]
pub(crate) fn render<'py>(
    py: Python<'py>,
    ct: &PyVolume,
    world_to_camera: PyReadonlyArray2<'_, f64>,
    detector: &PyDetector,
    bone_multiplier: f32,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let camera = Camera::new(detector.inner, pose_from(&world_to_camera)?);
    let image = py
        .detach(|| {
            let density = HuConversion::diffdrr().with_bone_multiplier(bone_multiplier).apply(&ct.inner)?;
            Siddon::default().render(&density, &camera)
        })
        .map_err(error)?;
    let (h, w) = (image.height(), image.width());
    let a = numpy::ndarray::Array2::from_shape_fn((h, w), |(r, c)| image.get(r, c));
    Ok(a.to_pyarray(py))
}

/// DiffDRR 0.6.1's C-arm parameters of `world_to_camera` (4 x 4): `(rotation, translation)`, the
/// `euler_angles` `"ZXY"` rotation (rad) and the translation (mm) that
/// `DRR(..., orientation="AP", reverse_x_axis=True)` renders as this pose, with DiffDRR's world
/// centred at `volume_center` (CT world, mm; DiffDRR centres it on the volume: `ct.center`).
#[pyfunction]
pub(crate) fn to_diffdrr(world_to_camera: PyReadonlyArray2<'_, f64>, volume_center: Vec3) -> PyResult<(Vec3, Vec3)> {
    let pose = pose_from(&world_to_camera)?;
    let center = Point3::new(volume_center.0, volume_center.1, volume_center.2);
    // The isocentre is the foot of the perpendicular from the centre onto the central ray:
    // DiffDRR's translation has no component along the beam but the source distance.
    let c2w = pose.inverse();
    let source = Point3::from(*c2w.translation());
    let beam = c2w.apply_vector(&Vector3::z());
    let sid = (center - source).dot(&beam);
    if sid.is_nan() || sid <= 0.0 {
        return Err(error("the volume centre lies behind the source at this pose"));
    }
    let view = CArmPose::from_pose(&pose, sid);
    let r = EulerConvention::ZXY.to_rotation([view.lao_rao, view.cra_cau, view.in_plane]);
    let t = r.inverse() * (view.isocenter - center);
    Ok(((view.lao_rao, view.cra_cau, view.in_plane), (t.x, sid, t.z)))
}

/// The pose (4 x 4, CT world -> camera) DiffDRR 0.6.1 renders for `rotation` (`"ZXY"` Euler
/// angles, rad) and `translation` (mm) with `orientation="AP"` and `reverse_x_axis=True`, its
/// world centred at `volume_center` (CT world, mm).
#[pyfunction]
pub(crate) fn from_diffdrr<'py>(
    py: Python<'py>,
    rotation: Vec3,
    translation: Vec3,
    volume_center: Vec3,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let center = Point3::new(volume_center.0, volume_center.1, volume_center.2);
    let view = CArmPose::from_diffdrr(
        [rotation.0, rotation.1, rotation.2],
        [translation.0, translation.1, translation.2],
        center,
    )
    .map_err(error)?;
    Ok(array4(py, &view.world_to_camera().to_matrix4()))
}

/// DiffDRR's camera axes against rayemb's: x and y reversed (a half turn about the beam).
fn diffdrr_flip() -> rayemb::geom::nalgebra::Matrix4<f64> {
    rayemb::geom::nalgebra::Matrix4::from_diagonal(&rayemb::geom::nalgebra::Vector4::new(-1.0, -1.0, 1.0, 1.0))
}

/// DiffDRR 0.6.1's pose matrix (its `RigidTransform`, camera -> world, 4 x 4, mm) of
/// `world_to_camera`, in the same world: DiffDRR's camera has x and y reversed against rayemb's
/// (a half turn about the beam; `reverse_x_axis=True` reads its detector out mirrored back).
#[pyfunction]
pub(crate) fn to_diffdrr_matrix<'py>(
    py: Python<'py>,
    world_to_camera: PyReadonlyArray2<'_, f64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let c2w = pose_from(&world_to_camera)?.inverse().to_matrix4();
    Ok(array4(py, &(c2w * diffdrr_flip())))
}

/// The pose (4 x 4, world -> camera) of DiffDRR 0.6.1's pose matrix `camera_to_world` (its
/// `RigidTransform`, 4 x 4, mm), the inverse of [`to_diffdrr_matrix`].
#[pyfunction]
pub(crate) fn from_diffdrr_matrix<'py>(
    py: Python<'py>,
    camera_to_world: PyReadonlyArray2<'_, f64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let m = matrix4(&camera_to_world, "camera_to_world")? * diffdrr_flip();
    let pose = Pose::from_matrix4(&m).map_err(error)?.inverse();
    Ok(array4(py, &pose.to_matrix4()))
}

/// rayemb's built-in phantom (a seeded synthetic body with bones, HU) and its bone mask: a CT
/// to try the package on without data.
#[pyfunction]
#[pyo3(signature = (seed=0))]
pub(crate) fn phantom(seed: u64) -> PyResult<(PyVolume, PyMask)> {
    let p = Phantom::builder().seed(seed).build().map_err(error)?;
    Ok((PyVolume { inner: p.hu().clone() }, PyMask { inner: p.bone_mask() }))
}
