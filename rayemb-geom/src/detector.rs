//! The X-ray detector: its size in pixels, pixel spacing, source-to-detector distance and
//! principal point, and the pinhole intrinsics they define.

use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};

use crate::error::{GeomError, finite, positive};

/// A flat X-ray detector seen from a point source, as a pinhole camera.
///
/// - `height` x `width` pixels, each `delx` (along columns) by `dely` (along rows) millimetres;
/// - the detector plane is `sdd` millimetres from the source (camera `z = sdd`);
/// - the principal point `(cx, cy)` is where the ray along the camera's +z axis meets the image,
///   in pixel coordinates (default: the image centre `(width / 2, height / 2)`);
/// - `x_flip` mirrors the image left-right (columns read in the opposite direction), for
///   detectors whose images are stored mirrored; it is the only place a reflection may enter.
///
/// ```
/// use rayemb_geom::Detector;
/// let d = Detector::new(128, 128, 1020.0, 2.34375, 2.34375)?;
/// let k = d.intrinsics();
/// assert!((k[(0, 0)] - 435.2).abs() < 1e-9 && k[(0, 2)] == 64.0);
/// // Half the resolution, the same field of view.
/// let half = d.rescaled(64, 64)?;
/// assert_eq!(half.pixel_spacing(), [4.6875, 4.6875]);
/// # Ok::<(), rayemb_geom::GeomError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Detector {
    height: usize,
    width: usize,
    sdd: f64,
    delx: f64,
    dely: f64,
    cx: f64,
    cy: f64,
    x_flip: bool,
}

impl Detector {
    /// A detector of `height` x `width` pixels of `delx` x `dely` mm at `sdd` mm from the source,
    /// with the principal point at the image centre and no flip.
    ///
    /// ```
    /// use rayemb_geom::Detector;
    /// assert!(Detector::new(256, 256, 1020.0, 1.171875, 1.171875).is_ok());
    /// assert!(Detector::new(256, 256, -1.0, 1.0, 1.0).is_err());
    /// ```
    pub fn new(height: usize, width: usize, sdd: f64, delx: f64, dely: f64) -> Result<Self, GeomError> {
        if height == 0 || width == 0 {
            return Err(GeomError::EmptyDetector { height, width });
        }
        positive("source-to-detector distance", sdd)?;
        positive("pixel spacing x", delx)?;
        positive("pixel spacing y", dely)?;
        Ok(Self { height, width, sdd, delx, dely, cx: width as f64 / 2.0, cy: height as f64 / 2.0, x_flip: false })
    }

    /// A square detector of `size` x `size` pixels covering `field_mm` x `field_mm` at `sdd`.
    ///
    /// ```
    /// use rayemb_geom::Detector;
    /// let d = Detector::square(256, 300.0, 1020.0)?;
    /// assert_eq!(d.pixel_spacing(), [1.171875, 1.171875]);
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    pub fn square(size: usize, field_mm: f64, sdd: f64) -> Result<Self, GeomError> {
        if size == 0 {
            return Err(GeomError::EmptyDetector { height: size, width: size });
        }
        let spacing = positive("field of view", field_mm)? / size as f64;
        Self::new(size, size, sdd, spacing, spacing)
    }

    /// The detector behind a pinhole intrinsic matrix `K = [fx 0 cx; 0 fy cy; 0 0 1]` of an image
    /// of `height` x `width` pixels, at `sdd` mm: pixel spacing `sdd / |fx|`, `sdd / fy`; a
    /// negative `fx` means an x-flipped detector. Skew must be zero.
    ///
    /// ```
    /// use rayemb_geom::Detector;
    /// use rayemb_geom::nalgebra::Matrix3;
    /// let k = Matrix3::new(870.4, 0.0, 128.0, 0.0, 870.4, 128.0, 0.0, 0.0, 1.0);
    /// let d = Detector::from_intrinsics(&k, 256, 256, 1020.0)?;
    /// assert!((d.pixel_spacing()[0] - 1.171875).abs() < 1e-12);
    /// assert_eq!(d.intrinsics(), k);
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    pub fn from_intrinsics(k: &Matrix3<f64>, height: usize, width: usize, sdd: f64) -> Result<Self, GeomError> {
        let intrinsics = crate::Intrinsics::from_matrix(k)?;
        positive("source-to-detector distance", sdd)?;
        let mut d = Self::new(height, width, sdd, sdd / intrinsics.fx.abs(), sdd / intrinsics.fy)?;
        d.x_flip = intrinsics.fx < 0.0;
        d.cx = intrinsics.cx;
        d.cy = intrinsics.cy;
        Ok(d)
    }

    /// Moves the principal point to `(cx, cy)` (pixel coordinates of the final image).
    ///
    /// ```
    /// use rayemb_geom::Detector;
    /// let d = Detector::new(100, 100, 1000.0, 1.0, 1.0)?.with_principal_point(40.0, 60.0)?;
    /// assert_eq!(d.principal_point(), [40.0, 60.0]);
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    pub fn with_principal_point(mut self, cx: f64, cy: f64) -> Result<Self, GeomError> {
        self.cx = finite("principal point x", cx)?;
        self.cy = finite("principal point y", cy)?;
        Ok(self)
    }

    /// Sets the radiologic x-flip: when `true`, image columns run opposite to the camera's +x
    /// axis (the image is a mirror of what a proper camera sees). DiffDRR's
    /// `reverse_x_axis = False` is `x_flip = true` here.
    ///
    /// ```
    /// use rayemb_geom::Detector;
    /// let d = Detector::new(10, 10, 1000.0, 1.0, 1.0)?.with_x_flip(true);
    /// assert!(d.intrinsics()[(0, 0)] < 0.0);
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    pub fn with_x_flip(mut self, x_flip: bool) -> Self {
        self.x_flip = x_flip;
        self
    }

    /// Rows.
    ///
    /// ```
    /// # let d = rayemb_geom::Detector::new(10, 20, 1000.0, 1.0, 1.0).unwrap();
    /// assert_eq!(d.height(), 10);
    /// ```
    pub fn height(&self) -> usize {
        self.height
    }

    /// Columns.
    ///
    /// ```
    /// # let d = rayemb_geom::Detector::new(10, 20, 1000.0, 1.0, 1.0).unwrap();
    /// assert_eq!(d.width(), 20);
    /// ```
    pub fn width(&self) -> usize {
        self.width
    }

    /// Number of pixels, `height * width`.
    ///
    /// ```
    /// # let d = rayemb_geom::Detector::new(10, 20, 1000.0, 1.0, 1.0).unwrap();
    /// assert_eq!(d.num_pixels(), 200);
    /// ```
    pub fn num_pixels(&self) -> usize {
        self.height * self.width
    }

    /// Source-to-detector distance (mm).
    ///
    /// ```
    /// # let d = rayemb_geom::Detector::new(10, 20, 1000.0, 1.0, 1.0).unwrap();
    /// assert_eq!(d.sdd(), 1000.0);
    /// ```
    pub fn sdd(&self) -> f64 {
        self.sdd
    }

    /// Pixel spacing `[delx, dely]` (mm): along columns, along rows.
    ///
    /// ```
    /// # let d = rayemb_geom::Detector::new(10, 20, 1000.0, 1.0, 2.0).unwrap();
    /// assert_eq!(d.pixel_spacing(), [1.0, 2.0]);
    /// ```
    pub fn pixel_spacing(&self) -> [f64; 2] {
        [self.delx, self.dely]
    }

    /// Principal point `[cx, cy]` (pixels).
    ///
    /// ```
    /// # let d = rayemb_geom::Detector::new(10, 20, 1000.0, 1.0, 1.0).unwrap();
    /// assert_eq!(d.principal_point(), [10.0, 5.0]);
    /// ```
    pub fn principal_point(&self) -> [f64; 2] {
        [self.cx, self.cy]
    }

    /// Whether the image is mirrored left-right (see [`with_x_flip`](Self::with_x_flip)).
    ///
    /// ```
    /// # let d = rayemb_geom::Detector::new(10, 20, 1000.0, 1.0, 1.0).unwrap();
    /// assert!(!d.x_flip());
    /// ```
    pub fn x_flip(&self) -> bool {
        self.x_flip
    }

    /// Focal lengths in pixels `[fx, fy]`, `fx` negative when x-flipped.
    ///
    /// ```
    /// # let d = rayemb_geom::Detector::new(10, 20, 1000.0, 2.0, 4.0).unwrap();
    /// assert_eq!(d.focal_lengths(), [500.0, 250.0]);
    /// ```
    pub fn focal_lengths(&self) -> [f64; 2] {
        let fx = self.sdd / self.delx;
        [if self.x_flip { -fx } else { fx }, self.sdd / self.dely]
    }

    /// The intrinsic matrix `K` mapping camera points to homogeneous pixels:
    /// `(u, v, 1) ~ K (x, y, z)`.
    ///
    /// ```
    /// # let d = rayemb_geom::Detector::new(10, 20, 1000.0, 2.0, 4.0).unwrap();
    /// let k = d.intrinsics();
    /// assert_eq!((k[(0, 0)], k[(1, 1)], k[(0, 2)], k[(1, 2)]), (500.0, 250.0, 10.0, 5.0));
    /// ```
    pub fn intrinsics(&self) -> Matrix3<f64> {
        let [fx, fy] = self.focal_lengths();
        Matrix3::new(fx, 0.0, self.cx, 0.0, fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// The same physical detector sampled at `height` x `width` pixels: the field of view, the
    /// sdd and the principal point's physical position are kept; pixel spacing scales.
    ///
    /// ```
    /// use rayemb_geom::Detector;
    /// let d = Detector::new(256, 256, 1020.0, 1.171875, 1.171875)?;
    /// let s = d.rescaled(224, 224)?;
    /// // The same field of view: 300 mm.
    /// assert!((s.pixel_spacing()[0] * 224.0 - 300.0).abs() < 1e-9);
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    pub fn rescaled(&self, height: usize, width: usize) -> Result<Self, GeomError> {
        if height == 0 || width == 0 {
            return Err(GeomError::EmptyDetector { height, width });
        }
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        Ok(Self {
            height,
            width,
            sdd: self.sdd,
            delx: self.delx / sx,
            dely: self.dely / sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
            x_flip: self.x_flip,
        })
    }

    /// The window of `height x width` pixels whose top-left pixel is `(row, col)` of this
    /// detector: the same pixels (spacing, source distance, flip), with the principal point
    /// moved into the window's pixel frame. A point projects into the window at its pixel in
    /// this detector minus `(col, row)`. The window may reach past this detector's border.
    ///
    /// ```
    /// use rayemb_geom::Detector;
    /// let d = Detector::square(256, 300.0, 1020.0)?;
    /// let w = d.cropped(64, 32, 128, 128)?;
    /// assert_eq!((w.height(), w.width(), w.pixel_spacing()), (128, 128, d.pixel_spacing()));
    /// assert_eq!(w.principal_point(), [128.0 - 32.0, 128.0 - 64.0]);
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    pub fn cropped(&self, row: isize, col: isize, height: usize, width: usize) -> Result<Self, GeomError> {
        if height == 0 || width == 0 {
            return Err(GeomError::EmptyDetector { height, width });
        }
        Ok(Self { height, width, cx: self.cx - col as f64, cy: self.cy - row as f64, ..*self })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_window_sees_its_points_shifted_by_its_corner() {
        use crate::{CArmPose, Camera};
        let pose = CArmPose::new(0.3, -0.2, 0.1, 850.0, nalgebra::Point3::new(5.0, -3.0, 2.0)).world_to_camera();
        for flip in [false, true] {
            let full = Detector::square(256, 300.0, 1020.0).unwrap().with_x_flip(flip);
            let window = full.cropped(-20, 70, 128, 96).unwrap();
            let (a, b) = (Camera::new(full, pose), Camera::new(window, pose));
            for p in [nalgebra::Point3::new(0.0, 0.0, 0.0), nalgebra::Point3::new(40.0, -25.0, 60.0)] {
                let (u, w) = (a.project(&p).unwrap(), b.project(&p).unwrap());
                assert!((u.x - 70.0 - w.x).abs() < 1e-9 && (u.y + 20.0 - w.y).abs() < 1e-9, "{u} {w}");
            }
        }
        assert!(Detector::square(8, 10.0, 100.0).unwrap().cropped(0, 0, 0, 4).is_err());
    }

    #[test]
    fn bad_detectors_are_refused() {
        assert!(matches!(Detector::new(0, 0, 1.0, 1.0, 1.0), Err(GeomError::EmptyDetector { .. })));
        assert!(matches!(
            Detector::new(4, 4, 1000.0, 0.0, 1.0),
            Err(GeomError::NotPositive { what: "pixel spacing x", .. })
        ));
        assert!(matches!(Detector::new(4, 4, f64::NAN, 1.0, 1.0), Err(GeomError::NonFinite { .. })));
        assert!(Detector::new(4, 4, 1000.0, 1.0, 1.0).unwrap().rescaled(0, 3).is_err());
        let skew = Matrix3::new(100.0, 1.0, 5.0, 0.0, 100.0, 5.0, 0.0, 0.0, 1.0);
        assert!(matches!(Detector::from_intrinsics(&skew, 10, 10, 1000.0), Err(GeomError::BadIntrinsics { .. })));
    }

    #[test]
    fn flipped_intrinsics_round_trip() {
        let d = Detector::new(64, 48, 1020.0, 4.0, 5.0)
            .unwrap()
            .with_x_flip(true)
            .with_principal_point(20.0, 30.0)
            .unwrap();
        let back = Detector::from_intrinsics(&d.intrinsics(), 64, 48, 1020.0).unwrap();
        assert_eq!(back, d);
    }

    #[test]
    fn rescaling_keeps_principal_point_physically() {
        let d = Detector::new(100, 200, 1000.0, 1.0, 1.0).unwrap().with_principal_point(50.0, 25.0).unwrap();
        let s = d.rescaled(50, 100).unwrap();
        // The principal point's distance from the top-left corner, in mm, is unchanged.
        assert!((s.principal_point()[0] * s.pixel_spacing()[0] - 50.0).abs() < 1e-12);
        assert!((s.principal_point()[1] * s.pixel_spacing()[1] - 25.0).abs() < 1e-12);
        assert_eq!(s.intrinsics()[(0, 0)], 500.0);
    }
}
