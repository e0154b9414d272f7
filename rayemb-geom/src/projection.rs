//! Projection of CT-world points to pixels, and back-projection of pixels to rays.

use nalgebra::{Point2, Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::detector::Detector;
use crate::error::GeomError;
use crate::rigid::Pose;

/// A detector and a pose: everything needed to project and to cast rays.
///
/// ```
/// use rayemb_geom::{CArmPose, Camera, Detector};
/// use rayemb_geom::nalgebra::Point3;
/// let cam = Camera::new(Detector::new(64, 64, 1020.0, 4.6875, 4.6875)?,
///                       CArmPose::ap(850.0, Point3::origin()).world_to_camera());
/// // The ray through a pixel centre projects back onto that pixel centre.
/// let ray = cam.pixel_center_ray(10, 20);
/// let uv = cam.project(&ray.point_at(0.5)).unwrap();
/// assert!((uv.x - 20.5).abs() < 1e-9 && (uv.y - 10.5).abs() < 1e-9);
/// # Ok::<(), rayemb_geom::GeomError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    detector: Detector,
    world_to_camera: Pose,
    camera_to_world: Pose,
}

/// A ray in **CT world** coordinates (mm) from `origin` (the X-ray source) to `target` (its
/// point on the detector plane). The parameter `α` runs from 0 at the source to 1 at the target.
///
/// ```
/// use rayemb_geom::Ray;
/// use rayemb_geom::nalgebra::Point3;
/// let r = Ray::new(Point3::origin(), Point3::new(0.0, 0.0, 10.0));
/// assert_eq!(r.point_at(0.5), Point3::new(0.0, 0.0, 5.0));
/// assert_eq!(r.length(), 10.0);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Ray {
    /// The source (world mm).
    pub origin: Point3<f64>,
    /// The ray's point on the detector plane (world mm).
    pub target: Point3<f64>,
}

impl Ray {
    /// A ray from `origin` to `target`.
    ///
    /// ```
    /// # use rayemb_geom::Ray; use rayemb_geom::nalgebra::Point3;
    /// let r = Ray::new(Point3::origin(), Point3::new(1.0, 0.0, 0.0));
    /// assert_eq!(r.direction().x, 1.0);
    /// ```
    pub fn new(origin: Point3<f64>, target: Point3<f64>) -> Self {
        Self { origin, target }
    }

    /// `target - origin`.
    ///
    /// ```
    /// # use rayemb_geom::Ray; use rayemb_geom::nalgebra::Point3;
    /// assert_eq!(Ray::new(Point3::origin(), Point3::new(0.0, 2.0, 0.0)).direction().y, 2.0);
    /// ```
    pub fn direction(&self) -> Vector3<f64> {
        self.target - self.origin
    }

    /// Source-to-target length (mm).
    ///
    /// ```
    /// # use rayemb_geom::Ray; use rayemb_geom::nalgebra::Point3;
    /// assert_eq!(Ray::new(Point3::origin(), Point3::new(3.0, 4.0, 0.0)).length(), 5.0);
    /// ```
    pub fn length(&self) -> f64 {
        self.direction().norm()
    }

    /// The point `origin + α (target - origin)`.
    ///
    /// ```
    /// # use rayemb_geom::Ray; use rayemb_geom::nalgebra::Point3;
    /// let r = Ray::new(Point3::origin(), Point3::new(2.0, 0.0, 0.0));
    /// assert_eq!(r.point_at(0.25).x, 0.5);
    /// ```
    pub fn point_at(&self, alpha: f64) -> Point3<f64> {
        self.origin + self.direction() * alpha
    }
}

impl Camera {
    /// A camera from a detector and its pose (CT world to camera).
    ///
    /// ```
    /// use rayemb_geom::{Camera, Detector, Pose};
    /// let cam = Camera::new(Detector::new(8, 8, 1000.0, 1.0, 1.0)?, Pose::identity());
    /// assert_eq!(cam.source().z, 0.0);
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    pub fn new(detector: Detector, world_to_camera: Pose) -> Self {
        Self { detector, world_to_camera, camera_to_world: world_to_camera.inverse() }
    }

    /// The detector.
    ///
    /// ```
    /// # use rayemb_geom::{Camera, Detector, Pose};
    /// # let cam = Camera::new(Detector::new(8, 8, 1000.0, 1.0, 1.0).unwrap(), Pose::identity());
    /// assert_eq!(cam.detector().height(), 8);
    /// ```
    pub fn detector(&self) -> &Detector {
        &self.detector
    }

    /// The pose: CT world to camera.
    ///
    /// ```
    /// # use rayemb_geom::{Camera, Detector, Pose};
    /// # let cam = Camera::new(Detector::new(8, 8, 1000.0, 1.0, 1.0).unwrap(), Pose::identity());
    /// assert_eq!(*cam.world_to_camera(), Pose::identity());
    /// ```
    pub fn world_to_camera(&self) -> &Pose {
        &self.world_to_camera
    }

    /// Camera to CT world (the inverse pose).
    ///
    /// ```
    /// # use rayemb_geom::{Camera, Detector, Pose};
    /// # let cam = Camera::new(Detector::new(8, 8, 1000.0, 1.0, 1.0).unwrap(), Pose::identity());
    /// assert_eq!(*cam.camera_to_world(), Pose::identity());
    /// ```
    pub fn camera_to_world(&self) -> &Pose {
        &self.camera_to_world
    }

    /// The same pose with another detector (for example a rescaled one).
    ///
    /// ```
    /// # use rayemb_geom::{Camera, Detector, Pose};
    /// # let cam = Camera::new(Detector::new(8, 8, 1000.0, 1.0, 1.0).unwrap(), Pose::identity());
    /// let small = cam.with_detector(cam.detector().rescaled(4, 4)?);
    /// assert_eq!(small.detector().width(), 4);
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    pub fn with_detector(&self, detector: Detector) -> Self {
        Self { detector, ..*self }
    }

    /// The same detector at another pose.
    ///
    /// ```
    /// # use rayemb_geom::{Camera, Detector, Pose};
    /// # let cam = Camera::new(Detector::new(8, 8, 1000.0, 1.0, 1.0).unwrap(), Pose::identity());
    /// let moved = cam.with_pose(Pose::identity());
    /// assert_eq!(moved, cam);
    /// ```
    pub fn with_pose(&self, world_to_camera: Pose) -> Self {
        Self::new(self.detector, world_to_camera)
    }

    /// The X-ray source in CT world coordinates.
    ///
    /// ```
    /// # use rayemb_geom::{CArmPose, Camera, Detector};
    /// # use rayemb_geom::nalgebra::Point3;
    /// let cam = Camera::new(Detector::new(8, 8, 1000.0, 1.0, 1.0)?,
    ///                       CArmPose::ap(800.0, Point3::origin()).world_to_camera());
    /// assert!((cam.source() - Point3::origin()).norm() - 800.0 < 1e-9);
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    pub fn source(&self) -> Point3<f64> {
        Point3::from(*self.camera_to_world.translation())
    }

    /// Projects a camera-frame point to pixel coordinates `(u, v)`; `None` when the point is on or
    /// behind the source plane (`z <= 0`).
    ///
    /// ```
    /// # use rayemb_geom::{Camera, Detector, Pose};
    /// # use rayemb_geom::nalgebra::Point3;
    /// let cam = Camera::new(Detector::new(10, 10, 1000.0, 1.0, 1.0)?, Pose::identity());
    /// let uv = cam.project_camera(&Point3::new(1.0, 0.0, 500.0)).unwrap();
    /// assert_eq!((uv.x, uv.y), (7.0, 5.0));
    /// assert!(cam.project_camera(&Point3::new(0.0, 0.0, -1.0)).is_none());
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    #[inline]
    pub fn project_camera(&self, p: &Point3<f64>) -> Option<Point2<f64>> {
        if p.z <= 0.0 || !p.z.is_finite() {
            return None;
        }
        let [fx, fy] = self.detector.focal_lengths();
        let [cx, cy] = self.detector.principal_point();
        Some(Point2::new(fx * p.x / p.z + cx, fy * p.y / p.z + cy))
    }

    /// Projects a CT-world point to pixel coordinates `(u, v)` (see the crate's pixel convention);
    /// `None` when it is on or behind the source plane.
    ///
    /// ```
    /// # use rayemb_geom::{CArmPose, Camera, Detector};
    /// # use rayemb_geom::nalgebra::Point3;
    /// let cam = Camera::new(Detector::new(64, 64, 1020.0, 4.6875, 4.6875)?,
    ///                       CArmPose::ap(850.0, Point3::origin()).world_to_camera());
    /// let uv = cam.project(&Point3::new(0.0, 0.0, 100.0)).unwrap(); // 100 mm towards the head
    /// assert!(uv.y < 32.0); // the head is at the top of the image
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    #[inline]
    pub fn project(&self, p: &Point3<f64>) -> Option<Point2<f64>> {
        self.project_camera(&self.world_to_camera.apply(p))
    }

    /// Projects many CT-world points, failing on the first one behind the source.
    ///
    /// ```
    /// # use rayemb_geom::{CArmPose, Camera, Detector};
    /// # use rayemb_geom::nalgebra::Point3;
    /// # let cam = Camera::new(Detector::new(64, 64, 1020.0, 4.6875, 4.6875)?,
    /// #                       CArmPose::ap(850.0, Point3::origin()).world_to_camera());
    /// let uv = cam.project_all(&[Point3::origin(), Point3::new(10.0, 0.0, 0.0)])?;
    /// assert_eq!(uv.len(), 2);
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    pub fn project_all(&self, points: &[Point3<f64>]) -> Result<Vec<Point2<f64>>, GeomError> {
        points
            .iter()
            .enumerate()
            .map(|(index, p)| {
                let c = self.world_to_camera.apply(p);
                self.project_camera(&c).ok_or(GeomError::BehindSource { index, z: c.z })
            })
            .collect()
    }

    /// The camera-frame point on the detector plane (`z = sdd`) at pixel coordinates `(u, v)`.
    ///
    /// ```
    /// # use rayemb_geom::{Camera, Detector, Pose};
    /// let cam = Camera::new(Detector::new(10, 10, 1000.0, 2.0, 2.0)?, Pose::identity());
    /// let p = cam.detector_point_camera(6.0, 5.0);
    /// assert_eq!((p.x, p.y, p.z), (2.0, 0.0, 1000.0));
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    #[inline]
    pub fn detector_point_camera(&self, u: f64, v: f64) -> Point3<f64> {
        let [fx, fy] = self.detector.focal_lengths();
        let [cx, cy] = self.detector.principal_point();
        let sdd = self.detector.sdd();
        Point3::new((u - cx) / fx * sdd, (v - cy) / fy * sdd, sdd)
    }

    /// The ray (CT world) from the source through pixel coordinates `(u, v)`, ending on the
    /// detector plane.
    ///
    /// ```
    /// # use rayemb_geom::{Camera, Detector, Pose};
    /// let cam = Camera::new(Detector::new(10, 10, 1000.0, 1.0, 1.0)?, Pose::identity());
    /// let r = cam.pixel_ray(5.0, 5.0);
    /// assert_eq!(r.target.z, 1000.0);
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    #[inline]
    pub fn pixel_ray(&self, u: f64, v: f64) -> Ray {
        Ray::new(self.source(), self.camera_to_world.apply(&self.detector_point_camera(u, v)))
    }

    /// The ray through the centre of pixel `(row, col)`: `u = col + 0.5`, `v = row + 0.5`.
    ///
    /// ```
    /// # use rayemb_geom::{Camera, Detector, Pose};
    /// let cam = Camera::new(Detector::new(10, 10, 1000.0, 1.0, 1.0)?, Pose::identity());
    /// assert_eq!(cam.pixel_center_ray(0, 0).target.x, -4.5);
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    #[inline]
    pub fn pixel_center_ray(&self, row: usize, col: usize) -> Ray {
        self.pixel_ray(col as f64 + 0.5, row as f64 + 0.5)
    }

    /// The detector-plane targets of every pixel centre, row-major (row 0 first), in CT world.
    ///
    /// ```
    /// # use rayemb_geom::{Camera, Detector, Pose};
    /// let cam = Camera::new(Detector::new(3, 4, 1000.0, 1.0, 1.0)?, Pose::identity());
    /// assert_eq!(cam.pixel_targets().len(), 12);
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    pub fn pixel_targets(&self) -> Vec<Point3<f64>> {
        let (h, w) = (self.detector.height(), self.detector.width());
        let mut out = Vec::with_capacity(h * w);
        for r in 0..h {
            for c in 0..w {
                out.push(self.pixel_center_ray(r, c).target);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::carm::CArmPose;
    use proptest::prelude::*;

    fn camera(flip: bool) -> Camera {
        let d = Detector::new(96, 128, 1020.0, 2.0, 2.5)
            .unwrap()
            .with_x_flip(flip)
            .with_principal_point(60.0, 50.0)
            .unwrap();
        let pose = CArmPose::new(0.4, -0.2, 0.1, 850.0, Point3::new(10.0, -20.0, 30.0)).world_to_camera();
        Camera::new(d, pose)
    }

    proptest! {
        #[test]
        fn project_backproject_round_trip(u in -50.0..200.0f64, v in -50.0..150.0f64, a in 0.05..1.0f64, flip in any::<bool>()) {
            let cam = camera(flip);
            let ray = cam.pixel_ray(u, v);
            let uv = cam.project(&ray.point_at(a)).unwrap();
            prop_assert!((uv.x - u).abs() < 1e-8 && (uv.y - v).abs() < 1e-8);
        }
    }

    #[test]
    fn flip_mirrors_columns() {
        let (a, b) = (camera(false), camera(true));
        let p = Point3::new(30.0, 10.0, -5.0);
        let (pa, pb) = (a.project(&p).unwrap(), b.project(&p).unwrap());
        // Mirrored about the principal point's column.
        assert!((pa.x - 60.0 + (pb.x - 60.0)).abs() < 1e-9);
        assert!((pa.y - pb.y).abs() < 1e-12);
    }

    #[test]
    fn behind_source_is_reported() {
        let cam = camera(false);
        let behind = cam.source() + (cam.source() - Point3::new(10.0, -20.0, 30.0));
        assert!(matches!(
            cam.project_all(&[Point3::new(10.0, -20.0, 30.0), behind]),
            Err(GeomError::BehindSource { index: 1, .. })
        ));
    }

    #[test]
    fn rays_meet_detector_plane_at_sdd() {
        let cam = camera(false);
        let r = cam.pixel_center_ray(3, 7);
        let t = cam.world_to_camera().apply(&r.target);
        assert!((t.z - 1020.0).abs() < 1e-9);
        assert!((r.origin - cam.source()).norm() < 1e-12);
    }
}
