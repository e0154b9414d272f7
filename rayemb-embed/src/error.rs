use std::path::PathBuf;

use thiserror::Error;

/// Everything that can go wrong building, running, training or loading an encoder.
///
/// ```
/// use rayemb_embed::{EmbedError, EncoderConfig};
/// let err = EncoderConfig::default().with_input_size(30).validate().unwrap_err();
/// assert!(matches!(err, EmbedError::Config { .. }));
/// ```
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum EmbedError {
    /// A candle device other than the CPU: the encoder's convolution, group norm and InfoNCE are
    /// custom ops with CPU kernels only.
    #[error(
        "the encoder runs on the CPU only (its convolution, group norm and InfoNCE kernels are CPU custom ops), got {device}; use candle_core::Device::Cpu"
    )]
    UnsupportedDevice {
        /// The device asked for.
        device: String,
    },
    /// Inconsistent hyper-parameters.
    #[error("invalid encoder configuration: {reason}")]
    Config {
        /// What does not fit.
        reason: String,
    },
    /// An image the encoder cannot take.
    #[error("invalid image: {reason}")]
    Image {
        /// What is wrong with it.
        reason: String,
    },
    /// Weights that do not match the encoder they are loaded into, or a malformed weights file.
    #[error("weights {path}: {reason}")]
    Weights {
        /// The file.
        path: PathBuf,
        /// What does not match.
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
    /// Training could not go on (for example a non-finite loss).
    #[error("training: {reason}")]
    Training {
        /// What happened.
        reason: String,
    },
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// Rendering a DRR failed.
    #[error(transparent)]
    Drr(#[from] rayemb_drr::DrrError),
    /// A geometry error.
    #[error(transparent)]
    Geom(#[from] rayemb_geom::GeomError),
    /// An image error (size, pixels, PNG export).
    #[error(transparent)]
    ImageData(#[from] rayemb_image::ImageError),
    #[cfg(feature = "train")]
    /// Simulating a physical X-ray failed.
    #[error(transparent)]
    Physics(#[from] rayemb_physics::PhysicsError),
}
