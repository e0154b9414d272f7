use thiserror::Error;

/// Everything that can be wrong with geometry a user passes in.
///
/// ```
/// use rayemb_geom::{Detector, GeomError};
/// let err = Detector::new(0, 256, 1020.0, 1.0, 1.0).unwrap_err();
/// assert!(matches!(err, GeomError::EmptyDetector { height: 0, width: 256 }));
/// ```
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum GeomError {
    /// A value that must be finite was NaN or infinite.
    #[error("{what} must be finite, got {value}")]
    NonFinite {
        /// Which input.
        what: &'static str,
        /// The offending value.
        value: f64,
    },
    /// A value that must be strictly positive was not.
    #[error("{what} must be > 0, got {value}")]
    NotPositive {
        /// Which input.
        what: &'static str,
        /// The offending value.
        value: f64,
    },
    /// A detector with no pixels.
    #[error("detector has no pixels: {height} x {width}")]
    EmptyDetector {
        /// Rows.
        height: usize,
        /// Columns.
        width: usize,
    },
    /// A 3x3 block that should be a rotation is not orthonormal or is a reflection.
    #[error(
        "not a proper rotation: det = {det:.6}, max |R^T R - I| = {orthogonality_error:.2e} \
         (a mirrored image belongs in the Detector's x-flip, not in the pose)"
    )]
    NotARotation {
        /// Determinant of the block.
        det: f64,
        /// Largest entry of `R^T R - I` in absolute value.
        orthogonality_error: f64,
    },
    /// The last row of a homogeneous rigid transform is not `[0, 0, 0, 1]`.
    #[error("not a rigid transform: last row is {row:?}, expected [0, 0, 0, 1]")]
    NotRigid {
        /// The offending last row.
        row: [f64; 4],
    },
    /// An intrinsic matrix that is not of the pinhole form this crate supports.
    #[error("unsupported intrinsic matrix: {reason}")]
    BadIntrinsics {
        /// What is wrong with it.
        reason: String,
    },
    /// An input that must not be empty was.
    #[error("{what} is empty")]
    Empty {
        /// Which input.
        what: &'static str,
    },
    /// A point lies on or behind the source plane, so it has no projection.
    #[error("point {index} lies behind the X-ray source (camera z = {z:.3} mm)")]
    BehindSource {
        /// Index of the point in its input.
        index: usize,
        /// Its camera-frame depth.
        z: f64,
    },
    /// A range whose lower end exceeds its upper end, or a grid with zero steps.
    #[error("invalid {what}: {reason}")]
    InvalidRange {
        /// Which range.
        what: &'static str,
        /// What is wrong with it.
        reason: String,
    },
}

/// Checks that `value` is finite, naming it in the error.
pub(crate) fn finite(what: &'static str, value: f64) -> Result<f64, GeomError> {
    if value.is_finite() { Ok(value) } else { Err(GeomError::NonFinite { what, value }) }
}

/// Checks that `value` is finite and strictly positive, naming it in the error.
pub(crate) fn positive(what: &'static str, value: f64) -> Result<f64, GeomError> {
    finite(what, value)?;
    if value > 0.0 { Ok(value) } else { Err(GeomError::NotPositive { what, value }) }
}
