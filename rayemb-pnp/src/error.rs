//! The one error type of this crate.

use thiserror::Error;

/// Everything that can be wrong with a PnP problem a user passes in, or with its answer.
///
/// ```
/// use rayemb_pnp::{Correspondences, PnpError};
/// use rayemb_pnp::nalgebra::{Point2, Point3};
/// let err = Correspondences::new(&[Point3::origin()], &[Point2::origin(), Point2::origin()]).unwrap_err();
/// assert!(matches!(err, PnpError::MismatchedLengths { left_len: 1, right_len: 2, .. }));
/// ```
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum PnpError {
    /// Fewer correspondences than the solver needs.
    #[error("{got} correspondences given, at least {required} are needed")]
    TooFewCorrespondences {
        /// How many were given.
        got: usize,
        /// How many are needed (4 for EPnP, or the configured sample size).
        required: usize,
    },
    /// A rig solve ([`PnpSolver::solve_rig`](crate::PnpSolver::solve_rig)) was given no views.
    #[error("a rig solve needs at least one view, none were given")]
    NoViews,
    /// Two inputs that must have the same length do not.
    #[error("{left_name} has {left_len} elements but {right_name} has {right_len}")]
    MismatchedLengths {
        /// Name of the first input.
        left_name: &'static str,
        /// Its length.
        left_len: usize,
        /// Name of the second input.
        right_name: &'static str,
        /// Its length.
        right_len: usize,
    },
    /// A NaN or infinite value in the input.
    #[error("{what} {index} is not finite (got {value})")]
    NonFinite {
        /// Which input ("3D point", "2D point", "score", "weight", "camera_from_rig").
        what: &'static str,
        /// Index of the offending element in its input.
        index: usize,
        /// The offending value.
        value: f64,
    },
    /// All 3D points (object frame) coincide: no pose can be recovered.
    #[error("the 3D points coincide: their spread is {spread_mm:.3e} mm")]
    CoincidentPoints {
        /// Root-mean-square distance of the points from their centroid (mm).
        spread_mm: f64,
    },
    /// All 3D points (object frame) lie on one line: the rotation about it is unobservable.
    #[error("the 3D points are collinear: spread {along_mm:.3} mm along their line, {across_mm:.3e} mm across it")]
    CollinearPoints {
        /// Standard deviation along the principal direction (mm).
        along_mm: f64,
        /// Standard deviation across it (mm).
        across_mm: f64,
    },
    /// A geometry error: intrinsics that are not of the pinhole form (validated by
    /// `rayemb_geom::Intrinsics`), a bad pose.
    #[error(transparent)]
    Geom(#[from] rayemb_geom::GeomError),
    /// A configuration value outside its valid range.
    #[error("invalid configuration: {what} = {value} ({reason})")]
    InvalidConfig {
        /// Which setting.
        what: &'static str,
        /// Its value.
        value: f64,
        /// The valid range.
        reason: &'static str,
    },
    /// PROSAC sampling was asked for but the correspondences carry no scores.
    #[error("PROSAC sampling needs a score on every correspondence, none were given")]
    MissingScores,
    /// The correspondences are explained by a pose that puts the points behind the camera (the 2D
    /// points are a mirror image of the 3D points, e.g. a wrong x-flip of the detector), better
    /// than by any pose in front: more correspondences, at a lower loss.
    #[error(
        "the points can only be explained behind the camera: {behind} correspondences fit a pose \
         with every point behind the source, {in_front} the best pose in front (is the detector's \
         x-flip right?)"
    )]
    BehindCamera {
        /// Correspondences the best behind-the-camera pose explains.
        behind: usize,
        /// Correspondences the best pose in front explains.
        in_front: usize,
    },
    /// A solver found no usable solution for a sample or set of points (near-degenerate geometry).
    #[error("{solver} found no solution: the points are too close to a degenerate configuration")]
    Degenerate {
        /// Which solver.
        solver: &'static str,
    },
    /// The only poses with a consensus put the correspondences' centroid outside the configured
    /// depth range ([`PnpConfig::depth_range_mm`](crate::PnpConfig::depth_range_mm)).
    #[error(
        "no pose with the points' centroid {near_mm:.0}-{far_mm:.0} mm deep explains the correspondences; \
         the best pose outside that range explains {outside_inliers} ({rejected} poses dropped): is the \
         camera's geometry (source-to-detector distance, pixel spacing) right?"
    )]
    OutsideDepthRange {
        /// Minimal-sample poses dropped.
        rejected: usize,
        /// Inliers of the best pose dropped.
        outside_inliers: usize,
        /// The range's near end (mm).
        near_mm: f64,
        /// Its far end (mm).
        far_mm: f64,
    },
    /// No pose explains enough correspondences within the threshold.
    #[error(
        "no consensus: the best pose has {inliers} inliers within the threshold, {required} needed, after {iterations} iterations"
    )]
    NoConsensus {
        /// Inliers of the best pose found.
        inliers: usize,
        /// The minimum (the sample size).
        required: usize,
        /// Hypotheses tried.
        iterations: usize,
    },
}
