use std::path::PathBuf;

use thiserror::Error;

use crate::format::XrayFormat;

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
    /// A file that is none of the formats [`XrayFile::read`](crate::XrayFile::read) knows by
    /// its first bytes (DICOM with its 128-byte preamble, PNG, TIFF, npy).
    #[error("{path}: not a recognised X-ray file format (expected DICOM, PNG, TIFF or npy)")]
    UnknownFormat {
        /// The file (`<bytes>` for [`XrayFile::from_bytes`](crate::XrayFile::from_bytes)).
        path: PathBuf,
    },
    /// A file of a known format that cannot be decoded: truncated, corrupt, or malformed.
    #[error("{path}: cannot decode {format} file: {reason}")]
    Decode {
        /// The file (`<bytes>` for [`XrayFile::from_bytes`](crate::XrayFile::from_bytes)).
        path: PathBuf,
        /// Its format, recognised from its first bytes.
        format: XrayFormat,
        /// What the decoder reported.
        reason: String,
    },
    /// A file larger than its reader takes, refused from its size before it is read.
    #[error("{path}: the file is {bytes} bytes, more than the {limit} rayemb reads")]
    FileTooLarge {
        /// The file.
        path: PathBuf,
        /// Its size.
        bytes: u64,
        /// The limit ([`MAX_XRAY_FILE_BYTES`](crate::MAX_XRAY_FILE_BYTES) for X-rays).
        limit: u64,
    },
    /// An image larger than the readers take ([`MAX_PIXELS`](crate::MAX_PIXELS)), refused from
    /// its header before its pixels are decoded or allocated.
    #[error(
        "{path}: {format} image of {height} x {width} pixels is larger than the {limit} pixels rayemb reads (MAX_PIXELS)"
    )]
    TooLarge {
        /// The file (`<bytes>` for [`XrayFile::from_bytes`](crate::XrayFile::from_bytes)).
        path: PathBuf,
        /// Its format.
        format: XrayFormat,
        /// The rows the header claims.
        height: u64,
        /// The columns the header claims.
        width: u64,
        /// [`MAX_PIXELS`](crate::MAX_PIXELS).
        limit: usize,
    },
    /// A file that could not be encoded.
    #[error("{path}: cannot encode {format} file: {reason}")]
    Encode {
        /// The file.
        path: PathBuf,
        /// Its format.
        format: XrayFormat,
        /// What the encoder reported.
        reason: String,
    },
    /// A colour image where an X-ray must be greyscale.
    #[error("{path}: {format} image is in colour ({detail}); an X-ray image must be greyscale")]
    Colour {
        /// The file (`<bytes>` for [`XrayFile::from_bytes`](crate::XrayFile::from_bytes)).
        path: PathBuf,
        /// Its format.
        format: XrayFormat,
        /// Which channels differ where, or which DICOM attributes say colour.
        detail: String,
    },
    /// A sample type the readers do not convert (e.g. an npy `<c8`, DICOM `BitsAllocated` 32,
    /// a grey 32-bit float TIFF, which the `image` crate does not decode).
    #[error("{path}: unsupported {format} pixel type: {pixel_type}")]
    UnsupportedPixelType {
        /// The file (`<bytes>` for [`XrayFile::from_bytes`](crate::XrayFile::from_bytes)).
        path: PathBuf,
        /// Its format.
        format: XrayFormat,
        /// The pixel type as the file names it.
        pixel_type: String,
    },
    /// An npy array that is not 2-D (rows, columns).
    #[error("{path}: npy array of shape {shape:?} is not a 2-D (rows, columns) image")]
    UnsupportedShape {
        /// The file (`<bytes>` for [`XrayFile::from_bytes`](crate::XrayFile::from_bytes)).
        path: PathBuf,
        /// The shape in the npy header.
        shape: Vec<u64>,
    },
    /// A DICOM file whose transfer syntax this crate cannot decode: only uncompressed pixel
    /// data is read (Implicit VR Little Endian, Explicit VR Little and Big Endian,
    /// Encapsulated Uncompressed); JPEG, JPEG-LS, JPEG 2000, RLE and video syntaxes are not.
    #[error(
        "{path}: DICOM transfer syntax {uid} ({name}) is not supported; \
         only uncompressed pixel data can be read (convert the file, e.g. `dcmdjpeg` or \
         `gdcmconv --raw`)"
    )]
    UnsupportedTransferSyntax {
        /// The file (`<bytes>` for [`XrayFile::from_bytes`](crate::XrayFile::from_bytes)).
        path: PathBuf,
        /// The transfer syntax UID of the file meta group, e.g. `1.2.840.10008.1.2.4.50`.
        uid: String,
        /// Its name in DICOM PS3.6, e.g. `JPEG Baseline (Process 1)`.
        name: String,
    },
    /// A DICOM file without an element the reader needs.
    #[error("{path}: DICOM element {name} ({:04X},{:04X}) is missing", tag.0, tag.1)]
    MissingElement {
        /// The file (`<bytes>` for [`XrayFile::from_bytes`](crate::XrayFile::from_bytes)).
        path: PathBuf,
        /// The element's keyword, e.g. `PixelData`.
        name: &'static str,
        /// Its (group, element) tag, e.g. `(0x7FE0, 0x0010)`.
        tag: (u16, u16),
    },
    /// A DICOM element whose value cannot be used (unparsable, out of range, or a value the
    /// standard does not define).
    #[error("{path}: DICOM element {name} has an invalid value {value:?}: {reason}")]
    InvalidElement {
        /// The file (`<bytes>` for [`XrayFile::from_bytes`](crate::XrayFile::from_bytes)).
        path: PathBuf,
        /// The element's keyword, e.g. `PixelIntensityRelationshipSign`.
        name: &'static str,
        /// The value as read.
        value: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A multi-frame DICOM (a cine run); [`XrayFile::read`](crate::XrayFile::read) reads
    /// single images only.
    #[error("{path}: DICOM has {frames} frames; only single-frame images can be read")]
    MultiFrame {
        /// The file (`<bytes>` for [`XrayFile::from_bytes`](crate::XrayFile::from_bytes)).
        path: PathBuf,
        /// `NumberOfFrames`.
        frames: u32,
    },
    /// A raw-intensity pixel below zero: intensities count photons.
    #[error("raw intensity {value} at pixel {index} (row {row}, column {col}) is negative")]
    NegativeIntensity {
        /// The first offending flat index.
        index: usize,
        /// Its row.
        row: usize,
        /// Its column.
        col: usize,
        /// Its value.
        value: f32,
    },
    /// An air level (unattenuated intensity) that is not positive and finite.
    #[error("air level I0 must be positive and finite, got {value}")]
    AirLevel {
        /// The level given or estimated.
        value: f32,
    },
    /// A field of view with no pixel inside.
    #[error("the field of view holds no pixel of the image")]
    EmptyFieldOfView,
    /// A field-of-view mask of another size than its image.
    #[error("field-of-view mask is {} x {} px, the image {} x {}", got[0], got[1], expected[0], expected[1])]
    FieldOfViewSize {
        /// The image's rows and columns.
        expected: [usize; 2],
        /// The mask's.
        got: [usize; 2],
    },
    /// A field-of-view weight outside `[0, 1]`.
    #[error("field-of-view weight {value} at pixel {index} is outside [0, 1]")]
    FieldOfViewValue {
        /// The first offending flat index.
        index: usize,
        /// Its value.
        value: f32,
    },
}

impl ImageError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        ImageError::Io { path: path.into(), source }
    }
}
