use std::path::PathBuf;

use thiserror::Error;

/// Everything that can be wrong with an image a user passes in or asks for.
///
/// ```
/// use rayemb_image::{Image, ImageError};
/// assert!(matches!(Image::new(2, 2, vec![0.0; 3]), Err(ImageError::DataLength { expected: 4, got: 3, .. })));
/// ```
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ImageError {
    /// An image with a zero dimension.
    #[error("image is empty: {height} x {width}")]
    Empty {
        /// Rows.
        height: usize,
        /// Columns.
        width: usize,
    },
    /// Pixel data whose length does not match the dimensions.
    #[error("image: {height} x {width} needs {expected} values, got {got}")]
    DataLength {
        /// Rows.
        height: usize,
        /// Columns.
        width: usize,
        /// `height * width`.
        expected: usize,
        /// The number of values given.
        got: usize,
    },
    /// NaN or infinite pixels where finite ones are required.
    #[error("image contains a non-finite value at pixel {index} (row {row}, column {col})")]
    NonFinite {
        /// The first offending flat index.
        index: usize,
        /// Its row.
        row: usize,
        /// Its column.
        col: usize,
    },
    /// A window or size outside the image.
    #[error("{what}: {reason}")]
    OutOfBounds {
        /// Which request.
        what: &'static str,
        /// What does not fit.
        reason: String,
    },
    /// An invalid parameter value.
    #[error("invalid {what}: {reason}")]
    InvalidParameter {
        /// Which parameter.
        what: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// An image could not be encoded or decoded.
    #[error("image encoding failed: {0}")]
    Codec(#[from] image::ImageError),
}

impl ImageError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        ImageError::Io { path: path.into(), source }
    }
}
