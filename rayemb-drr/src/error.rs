use std::path::PathBuf;

use rayemb_geom::GeomError;
use rayemb_image::ImageError;
use thiserror::Error;

/// Everything that can be wrong with the volumes, images and files a user passes in.
///
/// ```
/// use rayemb_drr::{DrrError, Volume};
/// let err = Volume::from_nifti_bytes(b"not a nifti file").unwrap_err();
/// assert!(matches!(err, DrrError::Nifti { .. }));
/// ```
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum DrrError {
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A NIfTI file or byte buffer is malformed, truncated or unsupported.
    #[error("invalid NIfTI: {reason}")]
    Nifti {
        /// What is wrong with it.
        reason: String,
    },
    /// Voxel or pixel data whose length does not match its dimensions.
    #[error("{what}: dimensions {dims:?} need {expected} values, got {got}")]
    DataLength {
        /// Which input.
        what: &'static str,
        /// The declared dimensions.
        dims: Vec<usize>,
        /// `product(dims)`.
        expected: usize,
        /// The number of values given.
        got: usize,
    },
    /// A volume or image with a zero dimension.
    #[error("{what} is empty: dimensions {dims:?}")]
    Empty {
        /// Which input.
        what: &'static str,
        /// Its dimensions.
        dims: Vec<usize>,
    },
    /// A voxel-to-world affine that is not finite or is singular (zero spacing).
    #[error("voxel-to-world affine is unusable: {reason}")]
    BadAffine {
        /// What is wrong with it.
        reason: String,
    },
    /// A voxel spacing that is zero, negative or not finite.
    #[error("voxel spacing must be finite and > 0, got {spacing:?}")]
    BadSpacing {
        /// The spacing found (mm).
        spacing: [f64; 3],
    },
    /// NaN or infinite values where finite ones are required.
    #[error("{what} contains a non-finite value at index {index}")]
    NonFinite {
        /// Which input.
        what: &'static str,
        /// The first offending index.
        index: usize,
    },
    /// Two grids that must match do not (for example a label map and its CT).
    #[error("{what}: {left:?} vs {right:?}")]
    GridMismatch {
        /// What differs.
        what: &'static str,
        /// The first grid's value.
        left: String,
        /// The second grid's value.
        right: String,
    },
    /// The X-ray source lies inside the CT volume, where a line integral is meaningless.
    #[error("the X-ray source {source_world:?} (CT world, mm) lies inside the volume")]
    SourceInsideVolume {
        /// The source position.
        source_world: [f64; 3],
    },
    /// A pixel index outside the detector.
    #[error("pixel {index} is outside the {height} x {width} detector")]
    PixelOutOfRange {
        /// The flat pixel index given.
        index: usize,
        /// Detector rows.
        height: usize,
        /// Detector columns.
        width: usize,
    },
    /// An invalid parameter value.
    #[error("invalid {what}: {reason}")]
    InvalidParameter {
        /// Which parameter.
        what: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// A file that claims to be DICOM (the `DICM` magic, or a `.dcm` name) but cannot be parsed,
    /// is truncated, or holds something a CT slice cannot be (several frames, colour samples).
    #[error("{path}: invalid DICOM: {reason}")]
    Dicom {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// A directory with no DICOM image file in it (files without the DICOM magic and
    /// DICOMDIR index files are not counted).
    #[error("{dir}: no DICOM files")]
    NoDicomFiles {
        /// The directory.
        dir: PathBuf,
    },
    /// A directory that holds slices of more than one series; pick one with
    /// [`Volume::from_dicom_series_uid`](crate::Volume::from_dicom_series_uid).
    #[error("{dir}: {} DICOM series ({}); pick one by its SeriesInstanceUID", .uids.len(), .uids.join(", "))]
    MultipleSeries {
        /// The directory.
        dir: PathBuf,
        /// Every SeriesInstanceUID found, sorted.
        uids: Vec<String>,
    },
    /// The series asked for is not in the directory.
    #[error("{dir}: no DICOM series {uid:?}; the directory holds {}", .available.join(", "))]
    SeriesNotFound {
        /// The directory.
        dir: PathBuf,
        /// The SeriesInstanceUID asked for.
        uid: String,
        /// The SeriesInstanceUIDs found, sorted.
        available: Vec<String>,
    },
    /// A slice whose grid differs from the rest of its series (rows, columns, pixel spacing,
    /// orientation, or a position off the line through the others).
    #[error("{file}: {what} is {got}, but {} has {expected}", reference.display())]
    InconsistentSlices {
        /// The slice that differs.
        file: PathBuf,
        /// The slice it was compared with (boxed to keep the error, and every `Result` that
        /// holds it, small).
        reference: Box<PathBuf>,
        /// Which attribute differs.
        what: &'static str,
        /// The reference's value.
        expected: String,
        /// This slice's value.
        got: String,
    },
    /// Slices that are not evenly spaced along the slice normal (a missing slice, or a series
    /// of several stacks).
    #[error(
        "{dir}: slices are not evenly spaced: {gap_mm} mm between {first} and {second}, the other gaps are {expected_mm} mm"
    )]
    UnevenSlices {
        /// The directory.
        dir: PathBuf,
        /// The slice before the gap (along the normal).
        first: PathBuf,
        /// The slice after the gap.
        second: PathBuf,
        /// The gap found (mm, along the slice normal).
        gap_mm: f64,
        /// The median gap of the series (mm).
        expected_mm: f64,
    },
    /// Two slices of one series at the same position.
    #[error("{first} and {second} are both at {position_mm} mm along the slice normal")]
    DuplicateSlices {
        /// One slice.
        first: PathBuf,
        /// The other.
        second: PathBuf,
        /// Their position along the slice normal (mm, DICOM patient frame).
        position_mm: f64,
    },
    /// An image error (size, pixels, PNG export), and the errors of a DICOM file that the DICOM
    /// layer ([`rayemb_image::dicom`]) reports: an unsupported transfer syntax, a missing or
    /// unusable attribute, a length field larger than the file.
    #[error(transparent)]
    Image(#[from] ImageError),
    /// A geometry error (detector, pose).
    #[error(transparent)]
    Geom(#[from] GeomError),
}

impl DrrError {
    pub(crate) fn nifti(reason: impl Into<String>) -> Self {
        DrrError::Nifti { reason: reason.into() }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DrrError::Io { path: path.into(), source }
    }
}
