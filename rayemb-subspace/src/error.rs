use thiserror::Error;

/// Everything that can be wrong with the embeddings, templates, configs and buffers a user passes
/// in.
///
/// ```
/// use rayemb_subspace::{EmbeddingMap, SubspaceError};
/// let err = EmbeddingMap::from_planar(2, 2, 3, vec![0.0; 11]).unwrap_err();
/// assert!(matches!(err, SubspaceError::LengthMismatch { what: "planar embedding data", expected: 12, got: 11 }));
/// ```
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum SubspaceError {
    /// An input that must not be empty was (no pixels, no channels, no points).
    #[error("{what} is empty")]
    Empty {
        /// Which input.
        what: &'static str,
    },
    /// A buffer whose length follows from other inputs has another length.
    #[error("{what} has {got} elements, expected {expected}")]
    LengthMismatch {
        /// Which buffer.
        what: &'static str,
        /// The length the other inputs imply.
        expected: usize,
        /// Its actual length.
        got: usize,
    },
    /// Two inputs disagree on the embedding dimension `D`.
    #[error("embedding dimension mismatch: {what} has D = {got}, expected D = {expected}")]
    DimensionMismatch {
        /// Which input has the unexpected dimension.
        what: &'static str,
        /// The dimension of the reference input (usually the query embedding map).
        expected: usize,
        /// Its dimension.
        got: usize,
    },
    /// A query embedding is NaN or infinite.
    #[error("query embedding at pixel (row {row}, col {col}), channel {channel} is not finite: {value}")]
    NonFiniteEmbedding {
        /// Pixel row.
        row: usize,
        /// Pixel column.
        col: usize,
        /// Channel (embedding component).
        channel: usize,
        /// The offending value.
        value: f32,
    },
    /// A query embedding whose squared norm overflows `f32`, so its similarity is undefined.
    #[error("query embedding at pixel (row {row}, col {col}) has a squared norm that overflows f32")]
    NormOverflow {
        /// Pixel row.
        row: usize,
        /// Pixel column.
        col: usize,
    },
    /// A template embedding (a column of a subspace's template matrix) is NaN or infinite.
    #[error("template embedding of point {point}, template {template}, channel {channel} is not finite: {value}")]
    NonFiniteTemplate {
        /// The 3D point (0 for a lone [`Subspace`](crate::Subspace)).
        point: usize,
        /// The template (column).
        template: usize,
        /// Channel (embedding component).
        channel: usize,
        /// The offending value.
        value: f32,
    },
    /// A point index outside the bank or set it indexes.
    #[error("point index {index} is out of range for {len} points")]
    PointOutOfRange {
        /// The index.
        index: usize,
        /// The number of points.
        len: usize,
    },
    /// A template index outside the bank.
    #[error("template index {template} (point {point}) is out of range for {templates} templates")]
    TemplateOutOfRange {
        /// The point whose subset names it.
        point: usize,
        /// The index.
        template: usize,
        /// The number of templates in the bank.
        templates: usize,
    },
    /// A template subset names an invisible template or the same template twice.
    #[error("template subset of point {point} is invalid: {reason}")]
    InvalidSubset {
        /// The point.
        point: usize,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// A config value outside its valid range.
    #[error("invalid config `{what}`: {reason}")]
    InvalidConfig {
        /// Which setting.
        what: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// A scratch buffer too small for the problem passed with it.
    #[error("scratch too small for {what}: needs {needed} floats, has {got}")]
    ScratchTooSmall {
        /// Which part of the scratch.
        what: &'static str,
        /// Floats needed.
        needed: usize,
        /// Floats available.
        got: usize,
    },
    /// faer's SVD did not converge.
    #[error("SVD of the template matrix of point {point} did not converge")]
    SvdFailed {
        /// The point.
        point: usize,
    },
}

/// Checks a length, naming the buffer in the error.
pub(crate) fn check_len(what: &'static str, expected: usize, got: usize) -> Result<(), SubspaceError> {
    if expected == got { Ok(()) } else { Err(SubspaceError::LengthMismatch { what, expected, got }) }
}

/// Checks an embedding dimension against the reference one.
pub(crate) fn check_dim(what: &'static str, expected: usize, got: usize) -> Result<(), SubspaceError> {
    if expected == got { Ok(()) } else { Err(SubspaceError::DimensionMismatch { what, expected, got }) }
}

/// An [`SubspaceError::InvalidConfig`] unless `ok`.
pub(crate) fn config(ok: bool, what: &'static str, reason: impl FnOnce() -> String) -> Result<(), SubspaceError> {
    if ok { Ok(()) } else { Err(SubspaceError::InvalidConfig { what, reason: reason() }) }
}
