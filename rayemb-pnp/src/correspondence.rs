//! 2D-3D correspondences: a 3D point in the object (CT world) frame, the pixel it is seen at, and
//! optionally a score saying how much it is trusted (RayEmb's ray-embedding similarity).

use nalgebra::{Point2, Point3};
use serde::{Deserialize, Serialize};

use crate::error::PnpError;

/// One correspondence: `point` (object / CT world frame, mm) is seen at `pixel` (`u` along
/// columns, `v` along rows, pixel centres at `c + 0.5`), with an optional `score` (higher is more
/// trusted; only its order matters, for PROSAC sampling).
///
/// ```
/// use rayemb_pnp::Correspondence;
/// use rayemb_pnp::nalgebra::{Point2, Point3};
/// let c = Correspondence::new(Point3::new(0.0, 0.0, 10.0), Point2::new(112.5, 80.5)).with_score(0.9);
/// assert_eq!(c.score, Some(0.9));
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Correspondence {
    /// The 3D point, object (CT world) frame, mm.
    pub point: Point3<f64>,
    /// Where it is seen, pixel coordinates `(u, v)`.
    pub pixel: Point2<f64>,
    /// How much the match is trusted (higher is better); `None` when unknown.
    pub score: Option<f64>,
}

impl Correspondence {
    /// A correspondence without a score.
    ///
    /// ```
    /// # use rayemb_pnp::Correspondence;
    /// # use rayemb_pnp::nalgebra::{Point2, Point3};
    /// assert!(Correspondence::new(Point3::origin(), Point2::origin()).score.is_none());
    /// ```
    pub fn new(point: Point3<f64>, pixel: Point2<f64>) -> Self {
        Self { point, pixel, score: None }
    }

    /// The same correspondence with a score.
    ///
    /// ```
    /// # use rayemb_pnp::Correspondence;
    /// # use rayemb_pnp::nalgebra::{Point2, Point3};
    /// let c = Correspondence::new(Point3::origin(), Point2::origin()).with_score(2.0);
    /// assert_eq!(c.score, Some(2.0));
    /// ```
    pub fn with_score(mut self, score: f64) -> Self {
        self.score = Some(score);
        self
    }
}

/// A validated set of correspondences: same lengths, every value finite, scores on all or none.
///
/// The 3D points are in the object (CT world) frame in mm; the 2D points are pixel coordinates
/// `(u, v)`, `u` along columns and `v` along rows, pixel centres at `c + 0.5`.
///
/// ```
/// use rayemb_pnp::Correspondences;
/// use rayemb_pnp::nalgebra::{Point2, Point3};
/// let c = Correspondences::new(&[Point3::origin(); 5], &[Point2::origin(); 5])?.with_scores(&[1.0; 5])?;
/// assert_eq!(c.len(), 5);
/// assert!(c.scores().is_some());
/// # Ok::<(), rayemb_pnp::PnpError>(())
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Correspondences {
    points: Vec<Point3<f64>>,
    pixels: Vec<Point2<f64>>,
    scores: Option<Vec<f64>>,
}

impl Correspondences {
    /// From parallel slices of 3D points (object frame, mm) and pixels.
    ///
    /// ```
    /// use rayemb_pnp::{Correspondences, PnpError};
    /// use rayemb_pnp::nalgebra::{Point2, Point3};
    /// let bad = Correspondences::new(&[Point3::new(f64::NAN, 0.0, 0.0)], &[Point2::origin()]);
    /// assert!(matches!(bad, Err(PnpError::NonFinite { what: "3D point", index: 0, .. })));
    /// ```
    pub fn new(points: &[Point3<f64>], pixels: &[Point2<f64>]) -> Result<Self, PnpError> {
        if points.len() != pixels.len() {
            return Err(PnpError::MismatchedLengths {
                left_name: "3D points",
                left_len: points.len(),
                right_name: "2D points",
                right_len: pixels.len(),
            });
        }
        for (index, p) in points.iter().enumerate() {
            if let Some(value) = p.iter().find(|v| !v.is_finite()) {
                return Err(PnpError::NonFinite { what: "3D point", index, value: *value });
            }
        }
        for (index, p) in pixels.iter().enumerate() {
            if let Some(value) = p.iter().find(|v| !v.is_finite()) {
                return Err(PnpError::NonFinite { what: "2D point", index, value: *value });
            }
        }
        Ok(Self { points: points.to_vec(), pixels: pixels.to_vec(), scores: None })
    }

    /// From a slice of [`Correspondence`]s: scores must be on all of them or on none.
    ///
    /// ```
    /// use rayemb_pnp::{Correspondence, Correspondences};
    /// use rayemb_pnp::nalgebra::{Point2, Point3};
    /// let one = Correspondence::new(Point3::origin(), Point2::origin());
    /// assert!(Correspondences::from_slice(&[one, one.with_score(1.0)]).is_err());
    /// assert_eq!(Correspondences::from_slice(&[one, one])?.len(), 2);
    /// # Ok::<(), rayemb_pnp::PnpError>(())
    /// ```
    pub fn from_slice(correspondences: &[Correspondence]) -> Result<Self, PnpError> {
        let points: Vec<_> = correspondences.iter().map(|c| c.point).collect();
        let pixels: Vec<_> = correspondences.iter().map(|c| c.pixel).collect();
        let out = Self::new(&points, &pixels)?;
        let scored = correspondences.iter().filter(|c| c.score.is_some()).count();
        if scored == 0 {
            return Ok(out);
        }
        if scored != correspondences.len() {
            return Err(PnpError::MismatchedLengths {
                left_name: "correspondences",
                left_len: correspondences.len(),
                right_name: "scores",
                right_len: scored,
            });
        }
        let scores: Vec<f64> = correspondences.iter().map(|c| c.score.unwrap_or(f64::NAN)).collect();
        out.with_scores(&scores)
    }

    /// Attaches a score to every correspondence (higher is more trusted).
    ///
    /// ```
    /// use rayemb_pnp::Correspondences;
    /// use rayemb_pnp::nalgebra::{Point2, Point3};
    /// let c = Correspondences::new(&[Point3::origin(); 2], &[Point2::origin(); 2])?;
    /// assert!(c.with_scores(&[1.0]).is_err());
    /// # Ok::<(), rayemb_pnp::PnpError>(())
    /// ```
    pub fn with_scores(mut self, scores: &[f64]) -> Result<Self, PnpError> {
        if scores.len() != self.points.len() {
            return Err(PnpError::MismatchedLengths {
                left_name: "correspondences",
                left_len: self.points.len(),
                right_name: "scores",
                right_len: scores.len(),
            });
        }
        if let Some((index, value)) = scores.iter().enumerate().find(|(_, s)| !s.is_finite()) {
            return Err(PnpError::NonFinite { what: "score", index, value: *value });
        }
        self.scores = Some(scores.to_vec());
        Ok(self)
    }

    /// Number of correspondences.
    ///
    /// ```
    /// # use rayemb_pnp::Correspondences;
    /// assert_eq!(Correspondences::new(&[], &[])?.len(), 0);
    /// # Ok::<(), rayemb_pnp::PnpError>(())
    /// ```
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether there are none.
    ///
    /// ```
    /// # use rayemb_pnp::Correspondences;
    /// assert!(Correspondences::new(&[], &[])?.is_empty());
    /// # Ok::<(), rayemb_pnp::PnpError>(())
    /// ```
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The 3D points (object frame, mm).
    ///
    /// ```
    /// # use rayemb_pnp::Correspondences;
    /// # use rayemb_pnp::nalgebra::{Point2, Point3};
    /// let c = Correspondences::new(&[Point3::new(1.0, 2.0, 3.0)], &[Point2::origin()])?;
    /// assert_eq!(c.points()[0].y, 2.0);
    /// # Ok::<(), rayemb_pnp::PnpError>(())
    /// ```
    pub fn points(&self) -> &[Point3<f64>] {
        &self.points
    }

    /// The 2D points (pixels).
    ///
    /// ```
    /// # use rayemb_pnp::Correspondences;
    /// # use rayemb_pnp::nalgebra::{Point2, Point3};
    /// let c = Correspondences::new(&[Point3::origin()], &[Point2::new(5.5, 6.5)])?;
    /// assert_eq!(c.pixels()[0].x, 5.5);
    /// # Ok::<(), rayemb_pnp::PnpError>(())
    /// ```
    pub fn pixels(&self) -> &[Point2<f64>] {
        &self.pixels
    }

    /// The scores, when given.
    ///
    /// ```
    /// # use rayemb_pnp::Correspondences;
    /// # use rayemb_pnp::nalgebra::{Point2, Point3};
    /// let c = Correspondences::new(&[Point3::origin()], &[Point2::origin()])?;
    /// assert!(c.scores().is_none());
    /// # Ok::<(), rayemb_pnp::PnpError>(())
    /// ```
    pub fn scores(&self) -> Option<&[f64]> {
        self.scores.as_deref()
    }

    /// The `i`-th correspondence.
    ///
    /// ```
    /// # use rayemb_pnp::Correspondences;
    /// # use rayemb_pnp::nalgebra::{Point2, Point3};
    /// let c = Correspondences::new(&[Point3::origin()], &[Point2::origin()])?;
    /// assert!(c.get(0).is_some() && c.get(1).is_none());
    /// # Ok::<(), rayemb_pnp::PnpError>(())
    /// ```
    pub fn get(&self, i: usize) -> Option<Correspondence> {
        Some(Correspondence {
            point: *self.points.get(i)?,
            pixel: *self.pixels.get(i)?,
            score: self.scores.as_ref().and_then(|s| s.get(i).copied()),
        })
    }
}
