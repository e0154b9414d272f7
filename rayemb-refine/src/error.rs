use rayemb_drr::DrrError;
use rayemb_geom::GeomError;
use thiserror::Error;

/// Everything that can be wrong with the volumes, images, poses and settings given to the
/// refiner.
///
/// ```
/// use rayemb_refine::{global_ncc, RefineError};
/// let err = global_ncc(&[1.0, 2.0], &[1.0], None).unwrap_err();
/// assert!(matches!(err, RefineError::SizeMismatch { .. }));
/// ```
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum RefineError {
    /// An image or volume with no pixels.
    #[error("{what} is empty")]
    Empty {
        /// Which input.
        what: &'static str,
    },
    /// Two inputs whose sizes must agree do not.
    #[error("{what}: expected {expected} values, got {got}")]
    SizeMismatch {
        /// Which input.
        what: &'static str,
        /// The size it must have.
        expected: usize,
        /// The size given.
        got: usize,
    },
    /// NaN or infinite values where finite ones are required.
    #[error("{what} contains a non-finite value at index {index}")]
    NonFinite {
        /// Which input.
        what: &'static str,
        /// The first offending index.
        index: usize,
    },
    /// An image with (numerically) no contrast, whose normalised cross-correlation is undefined.
    #[error("{what} is constant (standard deviation {std:.3e}); NCC is undefined")]
    Constant {
        /// Which input.
        what: &'static str,
        /// Its standard deviation.
        std: f64,
    },
    /// A field-of-view mask with a weight outside `[0, 1]` (or NaN). Weights are 0 outside the
    /// field of view, 1 inside, fractions for partly covered pixels.
    #[error("{what}: weight {value} at index {index} is not in [0, 1]")]
    InvalidMask {
        /// Which input.
        what: &'static str,
        /// The first offending index (row-major).
        index: usize,
        /// Its value.
        value: f32,
    },
    /// A field-of-view mask whose size differs from the X-ray's.
    #[error("FOV mask is {got:?} pixels (height, width), the X-ray {expected:?}")]
    MaskSize {
        /// The X-ray's height and width.
        expected: [usize; 2],
        /// The mask's height and width.
        got: [usize; 2],
    },
    /// A field-of-view mask with (almost) nothing inside: its weights sum to fewer pixels than
    /// the similarity needs.
    #[error("{what} holds {weight:.3} pixels' worth of weight at binning {binning}; at least {required} needed")]
    MaskTooSmall {
        /// Which mask (or which part of a similarity found too little of it).
        what: &'static str,
        /// The image binning it was seen at (1: the image as given).
        binning: usize,
        /// The weights' sum found (for a patch window: the best-covered window's).
        weight: f64,
        /// The least sum accepted.
        required: f64,
    },
    /// An invalid setting.
    #[error("invalid {what}: {reason}")]
    InvalidParameter {
        /// Which setting.
        what: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// A DRR or volume error.
    #[error(transparent)]
    Drr(#[from] DrrError),
    /// A geometry error (detector, pose).
    #[error(transparent)]
    Geom(#[from] GeomError),
    /// An image error (size, pixels, PNG export).
    #[error(transparent)]
    Image(#[from] rayemb_image::ImageError),
}

/// The index of the first non-finite value, as an error naming `what`.
pub(crate) fn check_finite(what: &'static str, values: &[f32]) -> Result<(), RefineError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(RefineError::NonFinite { what, index }),
        None => Ok(()),
    }
}

/// Refuses an empty slice or one of the wrong length.
pub(crate) fn check_len(what: &'static str, values: &[f32], expected: usize) -> Result<(), RefineError> {
    if values.is_empty() {
        return Err(RefineError::Empty { what });
    }
    if values.len() != expected {
        return Err(RefineError::SizeMismatch { what, expected, got: values.len() });
    }
    Ok(())
}

/// Refuses a mask weight outside `[0, 1]` (NaN included).
pub(crate) fn check_weights(what: &'static str, weights: &[f32]) -> Result<(), RefineError> {
    match weights.iter().position(|v| !(0.0..=1.0).contains(v)) {
        Some(index) => Err(RefineError::InvalidMask { what, index, value: weights[index] }),
        None => Ok(()),
    }
}
