//! The facade's error type.

/// What can go wrong in the facade's pipeline: a bad input, or an error of one of the crates.
///
/// ```
/// let e = rayemb::RayembError::Input { reason: "empty image".into() };
/// assert!(e.to_string().contains("empty image"));
/// ```
#[derive(Debug, thiserror::Error)]
pub enum RayembError {
    /// An input the pipeline cannot use.
    #[error("invalid input: {reason}")]
    Input {
        /// What is wrong.
        reason: String,
    },
    /// From `rayemb-geom`.
    #[error(transparent)]
    Geom(#[from] rayemb_geom::GeomError),
    /// An image error (size, pixels, PNG export).
    #[error(transparent)]
    Image(#[from] rayemb_image::ImageError),
    /// From `rayemb-drr`.
    #[error(transparent)]
    Drr(#[from] rayemb_drr::DrrError),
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
