//! Registration error metrics: mTRE and mPD (the paper's Eq. 9 and 10), the gross failure rate,
//! and percentiles.

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::error::GeomError;
use crate::projection::Camera;
use crate::rigid::Pose;

/// Mean target registration error (mm), Eq. 9: the mean 3D distance between the landmarks
/// (CT world) carried by the true and by the estimated pose.
///
/// ```
/// use rayemb_geom::{mtre, Pose, RigidTransform};
/// use rayemb_geom::nalgebra::{Point3, Vector3};
/// let truth = Pose::identity();
/// let est = RigidTransform::from_axis_angle(Vector3::zeros(), Vector3::new(3.0, 4.0, 0.0));
/// assert_eq!(mtre(&[Point3::origin(), Point3::new(1.0, 1.0, 1.0)], &truth, &est)?, 5.0);
/// # Ok::<(), rayemb_geom::GeomError>(())
/// ```
pub fn mtre(landmarks: &[Point3<f64>], truth: &Pose, estimate: &Pose) -> Result<f64, GeomError> {
    if landmarks.is_empty() {
        return Err(GeomError::Empty { what: "landmarks" });
    }
    let sum: f64 = landmarks.iter().map(|p| (truth.apply(p) - estimate.apply(p)).norm()).sum();
    Ok(sum / landmarks.len() as f64)
}

/// Mean projection distance (mm on the detector), Eq. 10: the mean distance between the
/// landmarks' projections under the true and the estimated camera, pixel offsets scaled by the
/// true detector's pixel spacing. Landmarks behind either source are an error.
///
/// ```
/// use rayemb_geom::{mpd, CArmPose, Camera, Detector};
/// use rayemb_geom::nalgebra::Point3;
/// let d = Detector::new(100, 100, 1000.0, 2.0, 2.0)?;
/// let a = Camera::new(d, CArmPose::ap(800.0, Point3::origin()).world_to_camera());
/// assert_eq!(mpd(&[Point3::origin()], &a, &a)?, 0.0);
/// # Ok::<(), rayemb_geom::GeomError>(())
/// ```
pub fn mpd(landmarks: &[Point3<f64>], truth: &Camera, estimate: &Camera) -> Result<f64, GeomError> {
    if landmarks.is_empty() {
        return Err(GeomError::Empty { what: "landmarks" });
    }
    let a = truth.project_all(landmarks)?;
    let b = estimate.project_all(landmarks)?;
    let [sx, sy] = truth.detector().pixel_spacing();
    let sum: f64 = a.iter().zip(&b).map(|(p, q)| ((p.x - q.x) * sx).hypot((p.y - q.y) * sy)).sum();
    Ok(sum / landmarks.len() as f64)
}

/// Gross failure rate: the fraction of `errors` strictly above `threshold` (the paper's GFR at
/// 10 mm). NaN errors count as failures.
///
/// ```
/// assert_eq!(rayemb_geom::gfr(&[1.0, 5.0, 12.0, f64::NAN], 10.0)?, 0.5);
/// # Ok::<(), rayemb_geom::GeomError>(())
/// ```
pub fn gfr(errors: &[f64], threshold: f64) -> Result<f64, GeomError> {
    if errors.is_empty() {
        return Err(GeomError::Empty { what: "errors" });
    }
    let failed = errors.iter().filter(|e| e.is_nan() || **e > threshold).count();
    Ok(failed as f64 / errors.len() as f64)
}

/// The `q`-th percentile (`q` in `[0, 100]`) with linear interpolation between order statistics,
/// as `numpy.percentile`'s default. NaN values are an error.
///
/// ```
/// assert_eq!(rayemb_geom::percentile(&[4.0, 1.0, 3.0, 2.0], 50.0)?, 2.5);
/// assert_eq!(rayemb_geom::percentile(&[4.0, 1.0, 3.0, 2.0], 100.0)?, 4.0);
/// # Ok::<(), rayemb_geom::GeomError>(())
/// ```
pub fn percentile(values: &[f64], q: f64) -> Result<f64, GeomError> {
    if values.is_empty() {
        return Err(GeomError::Empty { what: "values" });
    }
    if !(0.0..=100.0).contains(&q) {
        return Err(GeomError::InvalidRange { what: "percentile", reason: format!("{q} is outside [0, 100]") });
    }
    if let Some(v) = values.iter().find(|v| v.is_nan()) {
        return Err(GeomError::NonFinite { what: "percentile input", value: *v });
    }
    let mut s = values.to_vec();
    s.sort_by(f64::total_cmp);
    let pos = q / 100.0 * (s.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    if s[hi] == s[lo] {
        // Also keeps two infinite order statistics (failed views) from making NaN.
        return Ok(s[lo]);
    }
    Ok(s[lo] + (s[hi] - s[lo]) * (pos - lo as f64))
}

/// The median (50th percentile).
///
/// ```
/// assert_eq!(rayemb_geom::median(&[3.0, 1.0, 2.0])?, 2.0);
/// # Ok::<(), rayemb_geom::GeomError>(())
/// ```
pub fn median(values: &[f64]) -> Result<f64, GeomError> {
    percentile(values, 50.0)
}

/// The arithmetic mean.
///
/// ```
/// assert_eq!(rayemb_geom::mean(&[1.0, 2.0, 6.0])?, 3.0);
/// # Ok::<(), rayemb_geom::GeomError>(())
/// ```
pub fn mean(values: &[f64]) -> Result<f64, GeomError> {
    if values.is_empty() {
        return Err(GeomError::Empty { what: "values" });
    }
    Ok(values.iter().sum::<f64>() / values.len() as f64)
}

/// A summary of a set of errors, as the paper's tables report them.
///
/// ```
/// use rayemb_geom::ErrorSummary;
/// let s = ErrorSummary::new(&[1.0, 2.0, 3.0, 20.0], 10.0)?;
/// assert_eq!((s.count, s.median, s.gfr), (4, 2.5, 0.25));
/// # Ok::<(), rayemb_geom::GeomError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ErrorSummary {
    /// Number of values.
    pub count: usize,
    /// Mean.
    pub mean: f64,
    /// Median.
    pub median: f64,
    /// 90th percentile.
    pub p90: f64,
    /// Fraction above `gfr_threshold`.
    pub gfr: f64,
    /// The threshold used for `gfr`.
    pub gfr_threshold: f64,
}

impl ErrorSummary {
    /// Summarises `errors` with a gross-failure threshold.
    ///
    /// ```
    /// # use rayemb_geom::ErrorSummary;
    /// assert!(ErrorSummary::new(&[], 10.0).is_err());
    /// ```
    pub fn new(errors: &[f64], gfr_threshold: f64) -> Result<Self, GeomError> {
        Ok(Self {
            count: errors.len(),
            mean: mean(errors)?,
            median: median(errors)?,
            p90: percentile(errors, 90.0)?,
            gfr: gfr(errors, gfr_threshold)?,
            gfr_threshold,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{CArmPose, Detector};

    #[test]
    fn mpd_scales_by_pixel_spacing() {
        let d = Detector::new(100, 100, 1000.0, 2.0, 2.0).unwrap();
        let iso = Point3::origin();
        let a = Camera::new(d, CArmPose::ap(500.0, iso).world_to_camera());
        // Shift the landmark 1 mm along world x at magnification 2: 2 mm on the detector.
        let b = Camera::new(d, CArmPose::ap(500.0, Point3::new(1.0, 0.0, 0.0)).world_to_camera());
        let e = mpd(&[iso], &a, &b).unwrap();
        assert!((e - 2.0).abs() < 1e-9, "{e}");
    }

    #[test]
    fn empty_and_nan_inputs() {
        assert!(mtre(&[], &Pose::identity(), &Pose::identity()).is_err());
        assert!(percentile(&[1.0, f64::NAN], 50.0).is_err());
        assert!(percentile(&[1.0], 101.0).is_err());
        assert_eq!(percentile(&[7.0], 30.0).unwrap(), 7.0);
        assert_eq!(percentile(&[1.0, f64::INFINITY, f64::INFINITY], 90.0).unwrap(), f64::INFINITY);
    }
}
