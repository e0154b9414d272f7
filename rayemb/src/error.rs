//! The facade's error type.

/// What can go wrong in the facade's pipeline: a bad input, or an error of one of the crates.
///
/// ```
/// let e = rayemb::RayembError::Mismatch { what: "template embeddings", expected: 10, got: 8 };
/// assert_eq!(e.to_string(), "template embeddings: 10 expected, got 8");
/// ```
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RayembError {
    /// A setting of [`RegistrationConfig`](crate::RegistrationConfig) that cannot work.
    #[error("invalid setting {what}: {reason}")]
    Config {
        /// The setting.
        what: &'static str,
        /// Why.
        reason: String,
    },
    /// A multi-view registration given no views.
    #[error("a multi-view registration needs at least one view; none was given")]
    NoViews,
    /// An X-ray whose size is not its detector's.
    #[error("the X-ray is {} x {} px, its detector {} x {}", got[0], got[1], expected[0], expected[1])]
    XraySize {
        /// The detector's rows and columns.
        expected: [usize; 2],
        /// The X-ray's.
        got: [usize; 2],
    },
    /// A bone mask without a voxel of bone: no points to sample.
    #[error("the bone mask has no voxels to sample points from")]
    EmptyMask,
    /// A bone mask on another grid than its CT's.
    #[error("the bone mask must lie on the CT's grid: {0}")]
    MaskGrid(Box<rayemb_drr::DrrError>),
    /// Two things that must agree in count or size do not (template embeddings and their grid,
    /// the bank's and the encoder's embedding dimension, found and true landmarks).
    #[error("{what}: {expected} expected, got {got}")]
    Mismatch {
        /// What was counted.
        what: &'static str,
        /// What the other side asks for.
        expected: usize,
        /// What was given.
        got: usize,
    },
    /// The progress callback cancelled the preparation ([`crate::progress::ProgressFn`]).
    #[error("the preparation was cancelled")]
    Cancelled,
    /// Values that must be finite are not (a pose, template embeddings).
    #[error("{what} has non-finite values")]
    NonFinite {
        /// What holds them.
        what: &'static str,
    },
    /// A registration benchmark directory that cannot be read (`rayemb::benchmark`, feature
    /// `eval`): a missing or malformed `landmarks.json` or `case.json`, an image of another size
    /// than its case says.
    #[cfg(feature = "eval")]
    #[error("benchmark {}: {reason}", path.display())]
    Benchmark {
        /// The file or directory.
        path: std::path::PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A prepared-CT file that cannot be read: not one, another format version, a missing or
    /// misshapen tensor.
    #[error("prepared CT {}: {reason}", path.display())]
    PreparedFile {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A prepared CT used with something it was not prepared for.
    #[error("the prepared CT was made for other {what} (prepared {prepared}, given {given})")]
    PreparedMismatch {
        /// What differs: weights, detector, config, CT, bone mask.
        what: &'static str,
        /// What the file records.
        prepared: String,
        /// What it was used with.
        given: String,
    },
    /// From `rayemb-geom`.
    #[error(transparent)]
    Geom(#[from] rayemb_geom::GeomError),
    /// An image error (size, pixels, files; boxed like [`Drr`](Self::Drr)).
    #[error(transparent)]
    Image(Box<rayemb_image::ImageError>),
    /// From `rayemb-drr` (boxed: its DICOM errors carry several paths, and a small error keeps
    /// every `Result` of the facade small).
    #[error(transparent)]
    Drr(Box<rayemb_drr::DrrError>),
    /// From `rayemb-embed`.
    #[error(transparent)]
    Embed(#[from] rayemb_embed::EmbedError),
    /// From `rayemb-subspace`.
    #[error(transparent)]
    Subspace(#[from] rayemb_subspace::SubspaceError),
    /// From `rayemb-pnp`.
    #[error(transparent)]
    Pnp(#[from] rayemb_pnp::PnpError),
    /// From `rayemb-refine`.
    #[error(transparent)]
    Refine(#[from] rayemb_refine::RefineError),
}

impl From<rayemb_drr::DrrError> for RayembError {
    fn from(e: rayemb_drr::DrrError) -> Self {
        RayembError::Drr(Box::new(e))
    }
}

impl From<rayemb_image::ImageError> for RayembError {
    fn from(e: rayemb_image::ImageError) -> Self {
        RayembError::Image(Box::new(e))
    }
}
