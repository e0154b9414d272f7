//! Pinhole intrinsics, validated here and only here.

use nalgebra::{Matrix3, Point2, Point3};
use serde::{Deserialize, Serialize};

use crate::detector::Detector;
use crate::error::GeomError;

/// Pinhole intrinsics: a camera point `(x, y, z)` with `z > 0` lands on pixel
/// `(u, v) = (fx x / z + cx, fy y / z + cy)` (rayemb's camera and pixel frames; a negative `fx` is
/// an x-flipped detector; rows grow downwards, so `fy > 0`).
///
/// One rule decides which matrices are intrinsics, for every crate: finite entries, no skew
/// (`|K01| <= 1e-9 |fx|`, `K10 = 0`), last row `[0, 0, 1]`, `fx != 0` and `fy > 0`.
///
/// ```
/// use rayemb_geom::Intrinsics;
/// use rayemb_geom::nalgebra::{Matrix3, Point3};
/// let k = Matrix3::new(761.6, 0.0, 112.0, 0.0, 761.6, 112.0, 0.0, 0.0, 1.0);
/// let intr = Intrinsics::from_matrix(&k)?;
/// let uv = intr.project(&Point3::new(0.0, 0.0, 850.0)).unwrap();
/// assert_eq!((uv.x, uv.y), (112.0, 112.0));
/// # Ok::<(), rayemb_geom::GeomError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Focal length along columns (pixels).
    pub fx: f64,
    /// Focal length along rows (pixels).
    pub fy: f64,
    /// Principal point, column coordinate (pixels).
    pub cx: f64,
    /// Principal point, row coordinate (pixels).
    pub cy: f64,
}

impl Intrinsics {
    /// From the four numbers: all finite, `fx != 0` (negative: x-flipped), `fy > 0`.
    ///
    /// ```
    /// use rayemb_geom::Intrinsics;
    /// assert!(Intrinsics::new(-800.0, 800.0, 64.0, 64.0).is_ok());
    /// assert!(Intrinsics::new(0.0, 800.0, 64.0, 64.0).is_err());
    /// assert!(Intrinsics::new(800.0, -800.0, 64.0, 64.0).is_err());
    /// ```
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64) -> Result<Self, GeomError> {
        let bad = |reason: &str| GeomError::BadIntrinsics { reason: reason.to_string() };
        if ![fx, fy, cx, cy].iter().all(|v| v.is_finite()) {
            return Err(bad("entries must be finite"));
        }
        if fx == 0.0 || fy <= 0.0 {
            return Err(bad("fx must be non-zero and fy positive"));
        }
        Ok(Self { fx, fy, cx, cy })
    }

    /// From `K = [fx 0 cx; 0 fy cy; 0 0 1]` (zero skew).
    ///
    /// ```
    /// use rayemb_geom::Intrinsics;
    /// use rayemb_geom::nalgebra::Matrix3;
    /// let skewed = Matrix3::new(800.0, 1.0, 64.0, 0.0, 800.0, 64.0, 0.0, 0.0, 1.0);
    /// assert!(Intrinsics::from_matrix(&skewed).is_err());
    /// ```
    pub fn from_matrix(k: &Matrix3<f64>) -> Result<Self, GeomError> {
        let bad = |reason: &str| GeomError::BadIntrinsics { reason: reason.to_string() };
        if k.iter().any(|v| !v.is_finite()) {
            return Err(bad("entries must be finite"));
        }
        if k[(0, 1)].abs() > 1e-9 * k[(0, 0)].abs() || k[(1, 0)] != 0.0 {
            return Err(bad("non-zero skew"));
        }
        if k[(2, 0)] != 0.0 || k[(2, 1)] != 0.0 || k[(2, 2)] != 1.0 {
            return Err(bad("last row must be [0, 0, 1]"));
        }
        Self::new(k[(0, 0)], k[(1, 1)], k[(0, 2)], k[(1, 2)])
    }

    /// The intrinsics of a [`Detector`] (its x-flip becomes a negative `fx`).
    ///
    /// ```
    /// use rayemb_geom::Intrinsics;
    /// use rayemb_geom::Detector;
    /// let d = Detector::square(224, 300.0, 1020.0)?;
    /// let intr = Intrinsics::from_detector(&d);
    /// assert!((intr.fx - 761.6).abs() < 1e-9 && intr.cx == 112.0);
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    pub fn from_detector(detector: &Detector) -> Self {
        let [fx, fy] = detector.focal_lengths();
        let [cx, cy] = detector.principal_point();
        Self { fx, fy, cx, cy }
    }

    /// The matrix `K`.
    ///
    /// ```
    /// use rayemb_geom::Intrinsics;
    /// let k = Intrinsics::new(800.0, 700.0, 64.0, 32.0)?.matrix();
    /// assert_eq!((k[(0, 0)], k[(1, 1)], k[(0, 2)], k[(1, 2)]), (800.0, 700.0, 64.0, 32.0));
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Projects a camera-frame point; `None` on or behind the source plane (`z <= 0`).
    ///
    /// ```
    /// use rayemb_geom::Intrinsics;
    /// use rayemb_geom::nalgebra::Point3;
    /// let intr = Intrinsics::new(1000.0, 1000.0, 0.0, 0.0)?;
    /// assert!(intr.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    #[inline]
    pub fn project(&self, p: &Point3<f64>) -> Option<Point2<f64>> {
        // NaN depth is not in front of the camera either.
        if p.z.is_nan() || p.z <= 0.0 {
            return None;
        }
        Some(Point2::new(self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy))
    }
}

impl From<&Detector> for Intrinsics {
    fn from(detector: &Detector) -> Self {
        Self::from_detector(detector)
    }
}

impl TryFrom<&Matrix3<f64>> for Intrinsics {
    type Error = GeomError;

    fn try_from(k: &Matrix3<f64>) -> Result<Self, GeomError> {
        Self::from_matrix(k)
    }
}
