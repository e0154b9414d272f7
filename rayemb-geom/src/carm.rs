//! The C-arm parametrisation: LAO/RAO, CRA/CAU and in-plane angles, source-to-isocentre
//! distance and isocentre, as in DiffDRR and the RayEmb paper.

use nalgebra::{Matrix3, Point3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{GeomError, finite, positive};
use crate::rigid::{EulerConvention, Pose, RigidTransform};

/// A C-arm view in **CT world** coordinates.
///
/// The C-arm rotation is `R = Rz(lao_rao) · Rx(cra_cau) · Ry(in_plane)` (intrinsic ZXY, DiffDRR's
/// convention): `lao_rao` turns the arm about the patient's cranio-caudal axis (world +z,
/// positive moves the source towards the patient's left), `cra_cau` tilts it about the turned
/// left-right axis, and `in_plane` spins the image about the beam. At zero angles the view is
/// anterior-posterior: the source sits `source_to_isocenter` mm anterior (+y) of the isocentre,
/// the beam runs posterior, the head is at the top of the image and the patient's right on the
/// image's left. The isocentre is on the principal ray.
///
/// ```
/// use rayemb_geom::CArmPose;
/// use rayemb_geom::nalgebra::Point3;
/// let view = CArmPose::new(0.5, -0.2, 0.0, 850.0, Point3::new(1.0, 2.0, 3.0));
/// let pose = view.world_to_camera();
/// let iso = pose.apply(&Point3::new(1.0, 2.0, 3.0));
/// assert!(iso.x.abs() < 1e-9 && iso.y.abs() < 1e-9 && (iso.z - 850.0).abs() < 1e-9);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CArmPose {
    /// Rotation about world +z (radians); the paper's templates span ±45°.
    pub lao_rao: f64,
    /// Cranial/caudal tilt (radians); the paper's templates span ±22.5°.
    pub cra_cau: f64,
    /// Rotation about the beam axis (radians).
    pub in_plane: f64,
    /// Distance from the source to the isocentre (mm).
    pub source_to_isocenter: f64,
    /// The isocentre (CT world, mm).
    pub isocenter: Point3<f64>,
}

/// Camera axes in world coordinates at zero angles: columns are camera x (towards the patient's
/// left), camera y (towards the feet) and camera z (the beam, posterior). DiffDRR's "AP"
/// reorientation followed by its 180-degree turn of x and y (`reverse_x_axis`).
fn ap_axes() -> Matrix3<f64> {
    Matrix3::new(-1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, -1.0, 0.0)
}

impl CArmPose {
    /// A view from its three angles (radians), the source-to-isocentre distance (mm) and the
    /// isocentre (CT world).
    ///
    /// ```
    /// # use rayemb_geom::CArmPose; use rayemb_geom::nalgebra::Point3;
    /// let v = CArmPose::new(0.1, 0.2, 0.3, 800.0, Point3::origin());
    /// assert_eq!(v.cra_cau, 0.2);
    /// ```
    pub fn new(lao_rao: f64, cra_cau: f64, in_plane: f64, source_to_isocenter: f64, isocenter: Point3<f64>) -> Self {
        Self { lao_rao, cra_cau, in_plane, source_to_isocenter, isocenter }
    }

    /// The anterior-posterior view at `source_to_isocenter` mm.
    ///
    /// ```
    /// # use rayemb_geom::CArmPose; use rayemb_geom::nalgebra::Point3;
    /// assert_eq!(CArmPose::ap(850.0, Point3::origin()).lao_rao, 0.0);
    /// ```
    pub fn ap(source_to_isocenter: f64, isocenter: Point3<f64>) -> Self {
        Self::new(0.0, 0.0, 0.0, source_to_isocenter, isocenter)
    }

    /// Checks that every field is finite and the distance positive.
    ///
    /// ```
    /// # use rayemb_geom::CArmPose; use rayemb_geom::nalgebra::Point3;
    /// assert!(CArmPose::ap(-5.0, Point3::origin()).validate().is_err());
    /// ```
    pub fn validate(&self) -> Result<(), GeomError> {
        finite("lao_rao", self.lao_rao)?;
        finite("cra_cau", self.cra_cau)?;
        finite("in_plane", self.in_plane)?;
        positive("source_to_isocenter", self.source_to_isocenter)?;
        for v in self.isocenter.iter() {
            finite("isocenter", *v)?;
        }
        Ok(())
    }

    /// The C-arm rotation `Rz(lao_rao) Rx(cra_cau) Ry(in_plane)` (world frame).
    ///
    /// ```
    /// # use rayemb_geom::CArmPose; use rayemb_geom::nalgebra::Point3;
    /// assert_eq!(CArmPose::ap(850.0, Point3::origin()).rotation().angle(), 0.0);
    /// ```
    pub fn rotation(&self) -> Rotation3<f64> {
        EulerConvention::ZXY.to_rotation([self.lao_rao, self.cra_cau, self.in_plane])
    }

    /// The source position (CT world).
    ///
    /// ```
    /// # use rayemb_geom::CArmPose; use rayemb_geom::nalgebra::Point3;
    /// let s = CArmPose::ap(850.0, Point3::origin()).source();
    /// assert!((s - Point3::new(0.0, 850.0, 0.0)).norm() < 1e-12);
    /// ```
    pub fn source(&self) -> Point3<f64> {
        self.isocenter + self.rotation() * Vector3::new(0.0, self.source_to_isocenter, 0.0)
    }

    /// Camera to CT world.
    ///
    /// ```
    /// # use rayemb_geom::CArmPose; use rayemb_geom::nalgebra::Point3;
    /// let c2w = CArmPose::ap(850.0, Point3::origin()).camera_to_world();
    /// assert!((c2w.apply(&Point3::origin()).y - 850.0).abs() < 1e-12);
    /// ```
    pub fn camera_to_world(&self) -> RigidTransform {
        let r = self.rotation();
        let axes = Rotation3::from_matrix_unchecked(r.matrix() * ap_axes());
        RigidTransform::new(axes, self.source().coords)
    }

    /// The pose (CT world to camera) of this view.
    ///
    /// ```
    /// # use rayemb_geom::CArmPose; use rayemb_geom::nalgebra::Point3;
    /// let pose = CArmPose::ap(850.0, Point3::origin()).world_to_camera();
    /// assert!((pose.rotation().matrix().determinant() - 1.0).abs() < 1e-12);
    /// ```
    pub fn world_to_camera(&self) -> Pose {
        self.camera_to_world().inverse()
    }

    /// The view of a pose, with its isocentre placed `source_to_isocenter` mm along the
    /// principal ray. Inverse of [`world_to_camera`](Self::world_to_camera).
    ///
    /// ```
    /// # use rayemb_geom::CArmPose; use rayemb_geom::nalgebra::Point3;
    /// let v = CArmPose::new(0.3, -0.1, 0.05, 900.0, Point3::new(5.0, 6.0, 7.0));
    /// let back = CArmPose::from_pose(&v.world_to_camera(), 900.0);
    /// assert!((back.lao_rao - 0.3).abs() < 1e-12 && (back.isocenter - v.isocenter).norm() < 1e-9);
    /// ```
    pub fn from_pose(world_to_camera: &Pose, source_to_isocenter: f64) -> Self {
        let c2w = world_to_camera.inverse();
        let r = Rotation3::from_matrix_unchecked(c2w.rotation().matrix() * ap_axes().transpose());
        let [lao_rao, cra_cau, in_plane] = EulerConvention::ZXY.from_rotation(&r);
        let source = Point3::from(*c2w.translation());
        let beam = c2w.apply_vector(&Vector3::z());
        Self { lao_rao, cra_cau, in_plane, source_to_isocenter, isocenter: source + beam * source_to_isocenter }
    }

    /// The view DiffDRR 0.6.1 renders for `convert(rotation, translation, "euler_angles", "ZXY")`
    /// with `orientation="AP"` and `reverse_x_axis=True`. DiffDRR's world is the CT world moved so
    /// that `volume_center` (CT world) is its origin; its camera centre is `R · translation`.
    ///
    /// ```
    /// # use rayemb_geom::CArmPose; use rayemb_geom::nalgebra::Point3;
    /// let v = CArmPose::from_diffdrr([0.0, 0.0, 0.0], [0.0, 850.0, 0.0], Point3::origin())?;
    /// assert_eq!(v, CArmPose::ap(850.0, Point3::origin()));
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    pub fn from_diffdrr(
        euler_zxy: [f64; 3],
        translation: [f64; 3],
        volume_center: Point3<f64>,
    ) -> Result<Self, GeomError> {
        let r = EulerConvention::ZXY.to_rotation(euler_zxy);
        let offset = r * Vector3::new(translation[0], 0.0, translation[2]);
        let view = Self {
            lao_rao: euler_zxy[0],
            cra_cau: euler_zxy[1],
            in_plane: euler_zxy[2],
            source_to_isocenter: translation[1],
            isocenter: volume_center + offset,
        };
        view.validate()?;
        Ok(view)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ap_view_orientation() {
        // Patient's right (world +x) on the image's left (camera -x); head (world +z) up (camera -y).
        let pose = CArmPose::ap(850.0, Point3::origin()).world_to_camera();
        let right = pose.apply(&Point3::new(100.0, 0.0, 0.0));
        let head = pose.apply(&Point3::new(0.0, 0.0, 100.0));
        assert!(right.x < -99.0 && head.y < -99.0);
        // Beam runs posterior: an anterior point is nearer the source.
        assert!(pose.apply(&Point3::new(0.0, 100.0, 0.0)).z < 800.0);
    }

    #[test]
    fn positive_lao_rao_moves_source_to_patient_left() {
        let s = CArmPose::new(0.5, 0.0, 0.0, 850.0, Point3::origin()).source();
        assert!(s.x < -100.0, "{s:?}"); // world -x is the patient's left
    }

    #[test]
    fn diffdrr_camera_matches_reference_matrix() {
        // camera_to_world of DiffDRR's case01 in reference/drr-small (rotation part, DiffDRR's
        // camera frame) times diag(-1, -1, 1) must equal our camera_to_world rotation.
        let rot = [-0.4137100628916926, -0.3651603186951906, 0.0943207050828343];
        let tr = [27.021279783400757, 811.6747000578785, -20.240918101757536];
        let v = CArmPose::from_diffdrr(rot, tr, Point3::origin()).unwrap();
        let r = EulerConvention::ZXY.to_rotation(rot);
        let reorient = Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0);
        let diffdrr_c2w = r.matrix() * reorient;
        let ours = diffdrr_c2w * Matrix3::from_diagonal(&Vector3::new(-1.0, -1.0, 1.0));
        let c2w = v.camera_to_world();
        assert!((c2w.rotation().matrix() - ours).norm() < 1e-12);
        let source = r * Vector3::from(tr);
        assert!((c2w.translation() - source).norm() < 1e-9);
    }
}
