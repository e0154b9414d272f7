//! The DICOM layer every reader of rayemb goes through: the X-ray reader of this crate and the
//! CT series reader of `rayemb-drr` open files, check transfer syntaxes and read attributes
//! here, so that both refuse the same files with the same errors.
//!
//! - [`DicomFile::open`] / [`DicomFile::from_bytes`]: the whole file read (with a size cap),
//!   every element's declared length checked against the bytes that follow
//!   ([`check_dicom_lengths`]) before dicom-object allocates what a length field claims, then
//!   parsed by dicom-rs.
//! - [`check_transfer_syntax`]: the rule of dicom-rs's own transfer-syntax registry, in the
//!   build rayemb uses (no codec features): a syntax is read when dicom-rs decodes both its
//!   data set and its pixel data, so uncompressed pixel data only.
//! - Attribute access ([`DicomFile::text`], [`DicomFile::floats`], ...) that turns absent and
//!   unusable values into [`ImageError::MissingElement`] and [`ImageError::InvalidElement`],
//!   naming the file, the keyword and the tag.
//!
//! Decoding goes through `dicom-object` and `dicom-pixeldata` without codec features. Every
//! attribute the decoder relies on is checked by the readers first: `dicom-pixeldata` asserts
//! on some of them (a zero `BitsStored` panics in its LUT) and answers others with untyped
//! errors, where rayemb owes a typed one.

mod guard;
#[cfg(feature = "dicom-write")]
mod write;
mod xray;

use std::path::{Path, PathBuf};

use dicom_core::Tag;
use dicom_core::value::Value as DicomValue;
use dicom_object::file::ReadPreamble;
use dicom_object::mem::InMemElement;
use dicom_object::{DefaultDicomObject, OpenFileOptions, ReadError};
use dicom_transfer_syntax_registry::{TransferSyntaxIndex, TransferSyntaxRegistry};

use crate::error::ImageError;
use crate::xray_file::XrayFormat;

pub use guard::check_dicom_lengths;
#[cfg(feature = "dicom-write")]
pub use write::DicomXrayOptions;
pub(crate) use xray::read_dicom;

/// An attribute as the readers name it: its tag and its keyword, so that errors carry both.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attr {
    /// The (group, element) tag.
    pub tag: Tag,
    /// The DICOM keyword, e.g. `PixelSpacing`.
    pub keyword: &'static str,
}

impl Attr {
    /// The error for a required attribute that `path` lacks (absent or empty).
    pub fn missing_in(self, path: &Path) -> ImageError {
        ImageError::MissingElement {
            path: path.to_path_buf(),
            name: self.keyword,
            tag: (self.tag.group(), self.tag.element()),
        }
    }
}

/// The attributes rayemb's readers and writer use.
pub mod attr {
    use super::Attr;
    use dicom_dictionary_std::tags;

    macro_rules! attrs {
        ($($name:ident = $tag:ident, $keyword:literal;)*) => {
            $(
                #[doc = concat!("`", $keyword, "`.")]
                pub const $name: Attr = Attr { tag: tags::$tag, keyword: $keyword };
            )*
        };
    }

    attrs! {
        ROWS = ROWS, "Rows";
        COLUMNS = COLUMNS, "Columns";
        SAMPLES_PER_PIXEL = SAMPLES_PER_PIXEL, "SamplesPerPixel";
        PHOTOMETRIC = PHOTOMETRIC_INTERPRETATION, "PhotometricInterpretation";
        NUMBER_OF_FRAMES = NUMBER_OF_FRAMES, "NumberOfFrames";
        BITS_ALLOCATED = BITS_ALLOCATED, "BitsAllocated";
        BITS_STORED = BITS_STORED, "BitsStored";
        HIGH_BIT = HIGH_BIT, "HighBit";
        PIXEL_REPRESENTATION = PIXEL_REPRESENTATION, "PixelRepresentation";
        PIXEL_DATA = PIXEL_DATA, "PixelData";
        IMAGER_PIXEL_SPACING = IMAGER_PIXEL_SPACING, "ImagerPixelSpacing";
        PIXEL_SPACING = PIXEL_SPACING, "PixelSpacing";
        SOURCE_TO_DETECTOR = DISTANCE_SOURCE_TO_DETECTOR, "DistanceSourceToDetector";
        SOURCE_TO_PATIENT = DISTANCE_SOURCE_TO_PATIENT, "DistanceSourceToPatient";
        POSITIONER_PRIMARY_ANGLE = POSITIONER_PRIMARY_ANGLE, "PositionerPrimaryAngle";
        POSITIONER_SECONDARY_ANGLE = POSITIONER_SECONDARY_ANGLE, "PositionerSecondaryAngle";
        INTENSITY_RELATIONSHIP = PIXEL_INTENSITY_RELATIONSHIP, "PixelIntensityRelationship";
        INTENSITY_SIGN = PIXEL_INTENSITY_RELATIONSHIP_SIGN, "PixelIntensityRelationshipSign";
        RESCALE_SLOPE = RESCALE_SLOPE, "RescaleSlope";
        RESCALE_INTERCEPT = RESCALE_INTERCEPT, "RescaleIntercept";
        SERIES_INSTANCE_UID = SERIES_INSTANCE_UID, "SeriesInstanceUID";
        IMAGE_ORIENTATION_PATIENT = IMAGE_ORIENTATION_PATIENT, "ImageOrientationPatient";
        IMAGE_POSITION_PATIENT = IMAGE_POSITION_PATIENT, "ImagePositionPatient";
        SLICE_THICKNESS = SLICE_THICKNESS, "SliceThickness";
        SPACING_BETWEEN_SLICES = SPACING_BETWEEN_SLICES, "SpacingBetweenSlices";
    }
}

/// The name of a transfer syntax UID in dicom-rs's registry (DICOM PS3.6's names), for error
/// messages; `"an unknown transfer syntax"` for a UID the registry does not hold.
///
/// ```
/// use rayemb_image::dicom::transfer_syntax_name;
/// assert_eq!(transfer_syntax_name("1.2.840.10008.1.2.4.50"), "JPEG Baseline (Process 1)");
/// assert_eq!(transfer_syntax_name("1.2.3"), "an unknown transfer syntax");
/// ```
pub fn transfer_syntax_name(uid: &str) -> &'static str {
    TransferSyntaxRegistry.get(uid.trim_matches(['\0', ' '])).map_or("an unknown transfer syntax", |ts| ts.name())
}

/// `Ok` when the pixel data of files in this transfer syntax is read:
/// [`ImageError::UnsupportedTransferSyntax`] naming it otherwise. The rule is dicom-rs's
/// (`can_decode_all` of its registry entry) in the build rayemb uses, which has no codec
/// features: native syntaxes and Encapsulated Uncompressed pass; JPEG, JPEG-LS, JPEG 2000,
/// RLE, video and (without dicom-rs's `deflate` feature) Deflated do not.
///
/// ```
/// use rayemb_image::dicom::check_transfer_syntax;
/// let path = std::path::Path::new("slice.dcm");
/// assert!(check_transfer_syntax("1.2.840.10008.1.2.1", path).is_ok());
/// let err = check_transfer_syntax("1.2.840.10008.1.2.5", path).unwrap_err();
/// assert!(err.to_string().contains("RLE Lossless"), "{err}");
/// ```
pub fn check_transfer_syntax(uid: &str, path: &Path) -> Result<(), ImageError> {
    let uid = uid.trim_matches(['\0', ' ']);
    match TransferSyntaxRegistry.get(uid) {
        Some(ts) if ts.can_decode_all() => Ok(()),
        _ => Err(unsupported_transfer_syntax(uid, path)),
    }
}

fn unsupported_transfer_syntax(uid: &str, path: &Path) -> ImageError {
    ImageError::UnsupportedTransferSyntax {
        path: path.to_path_buf(),
        uid: uid.to_string(),
        name: transfer_syntax_name(uid).to_string(),
    }
}

/// The error message of `e` followed by those of its sources: dicom-rs errors say "could not
/// read data set token" and keep the cause ("failed to fill whole buffer at position 812")
/// in the chain. A source whose text its parent already quotes is not repeated.
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        let text = s.to_string();
        if !out.contains(&text) {
            out.push_str(": ");
            out.push_str(&text);
        }
        source = s.source();
    }
    out
}

/// A DICOM Part 10 file, opened through the length guard and parsed, with typed access to its
/// attributes. Errors name [`path`](Self::path).
#[derive(Debug)]
pub struct DicomFile {
    obj: DefaultDicomObject,
    path: PathBuf,
}

impl DicomFile {
    /// Reads the file at `path` whole (refused above `max_bytes`, before reading), checks every
    /// element's length ([`check_dicom_lengths`]) and parses it. A file without the `DICM`
    /// magic at byte 128 is an [`ImageError::Decode`].
    pub fn open(path: &Path, max_bytes: u64) -> Result<Self, ImageError> {
        Self::from_bytes(&Self::read_checked(path, max_bytes)?, path)
    }

    /// The bytes of the file at `path`, read whole (refused above `max_bytes`, before reading)
    /// and through the length guard ([`check_dicom_lengths`]), for a reader that parses part of
    /// them itself (the CT series reader reads the file meta group first) before
    /// [`from_bytes`](Self::from_bytes).
    pub fn read_checked(path: &Path, max_bytes: u64) -> Result<Vec<u8>, ImageError> {
        let size = std::fs::metadata(path).map_err(|e| ImageError::io(path, e))?.len();
        if size > max_bytes {
            return Err(decode_error(path, format!("{size} bytes, more than the {max_bytes} allowed for this file")));
        }
        let bytes = std::fs::read(path).map_err(|e| ImageError::io(path, e))?;
        check_magic_and_lengths(&bytes, path)?;
        Ok(bytes)
    }

    /// Parses a file from its bytes (the 128-byte preamble and `DICM` included); `path` names it
    /// in errors. The length guard runs first, as in [`open`](Self::open).
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, ImageError> {
        check_magic_and_lengths(bytes, path)?;
        // Parse from the magic on, whatever the preamble holds.
        let obj = OpenFileOptions::new().read_preamble(ReadPreamble::Never).from_reader(&bytes[128..]).map_err(
            |e| match &e {
                // Syntaxes that compress the data set itself (deflate without the feature) fail here.
                ReadError::ReadUnsupportedTransferSyntax { uid, .. }
                | ReadError::ReadUnsupportedTransferSyntaxWithSuggestion { uid, .. } => {
                    unsupported_transfer_syntax(uid, path)
                }
                ReadError::ReadUnrecognizedTransferSyntax { uid, .. } => unsupported_transfer_syntax(uid, path),
                _ => decode_error(path, error_chain(&e)),
            },
        )?;
        Ok(DicomFile { obj, path: path.to_path_buf() })
    }

    /// The parsed data set, for what the accessors here do not cover (pixel decoding).
    pub fn object(&self) -> &DefaultDicomObject {
        &self.obj
    }

    /// The file, as errors name it.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The transfer syntax UID of the file meta group.
    pub fn transfer_syntax(&self) -> &str {
        self.obj.meta().transfer_syntax().trim_matches(['\0', ' '])
    }

    /// [`check_transfer_syntax`] of this file's transfer syntax.
    pub fn check_transfer_syntax(&self) -> Result<(), ImageError> {
        check_transfer_syntax(self.transfer_syntax(), &self.path)
    }

    /// The element, `None` when absent or empty (type 2 attributes may be present and empty).
    pub fn get(&self, attr: Attr) -> Option<&InMemElement> {
        self.obj.get(attr.tag).filter(|e| match e.value() {
            DicomValue::Primitive(p) => !p.to_str().trim_matches(['\0', ' ']).is_empty(),
            _ => true,
        })
    }

    /// The error for a required attribute that is absent or empty.
    pub fn missing(&self, attr: Attr) -> ImageError {
        attr.missing_in(&self.path)
    }

    /// The error for an attribute whose value cannot be used; the value is quoted from the file.
    pub fn invalid(&self, attr: Attr, reason: impl Into<String>) -> ImageError {
        let value = match self.obj.get(attr.tag).map(|e| e.value()) {
            Some(DicomValue::Primitive(p)) => p.to_str().trim_matches(['\0', ' ']).to_string(),
            Some(_) => "<sequence>".into(),
            None => "<absent>".into(),
        };
        ImageError::InvalidElement { path: self.path.clone(), name: attr.keyword, value, reason: reason.into() }
    }

    /// The value as text without DICOM's padding, `None` when absent or empty.
    pub fn text(&self, attr: Attr) -> Option<String> {
        self.get(attr).and_then(|e| e.to_str().ok()).map(|s| s.trim_matches(['\0', ' ']).to_string())
    }

    /// A required, non-empty text value.
    pub fn required_text(&self, attr: Attr) -> Result<String, ImageError> {
        self.text(attr).filter(|t| !t.is_empty()).ok_or_else(|| self.missing(attr))
    }

    /// A required unsigned 16-bit value (`US` attributes such as Rows).
    pub fn required_u16(&self, attr: Attr) -> Result<u16, ImageError> {
        let e = self.get(attr).ok_or_else(|| self.missing(attr))?;
        e.to_int::<u16>().map_err(|err| self.invalid(attr, error_chain(&err)))
    }

    /// An optional non-negative integer, `None` when absent or empty.
    pub fn uint(&self, attr: Attr) -> Result<Option<u32>, ImageError> {
        let Some(e) = self.get(attr) else { return Ok(None) };
        e.to_int::<u32>()
            .map(Some)
            .map_err(|err| self.invalid(attr, format!("not a non-negative integer ({})", error_chain(&err))))
    }

    /// The finite numbers of a multi-valued attribute, `None` when absent or empty.
    pub fn floats(&self, attr: Attr) -> Result<Option<Vec<f64>>, ImageError> {
        let Some(e) = self.get(attr) else { return Ok(None) };
        let v =
            e.to_multi_float64().map_err(|err| self.invalid(attr, format!("not numbers ({})", error_chain(&err))))?;
        if v.iter().any(|x| !x.is_finite()) {
            return Err(self.invalid(attr, "not finite"));
        }
        Ok(Some(v))
    }

    /// Exactly `N` finite numbers, required.
    pub fn floats_n<const N: usize>(&self, attr: Attr) -> Result<[f64; N], ImageError> {
        let v = self.floats(attr)?.ok_or_else(|| self.missing(attr))?;
        <[f64; N]>::try_from(v.as_slice())
            .map_err(|_| self.invalid(attr, format!("expected {N} values, got {}", v.len())))
    }

    /// One finite number, `None` when absent or empty.
    pub fn finite(&self, attr: Attr) -> Result<Option<f64>, ImageError> {
        let Some(e) = self.get(attr) else { return Ok(None) };
        match e.to_float64() {
            Ok(v) if v.is_finite() => Ok(Some(v)),
            Ok(_) => Err(self.invalid(attr, "not finite")),
            Err(err) => Err(self.invalid(attr, error_chain(&err))),
        }
    }

    /// An angle in degrees within `[-180, 180]`, `None` when absent.
    pub fn angle_deg(&self, attr: Attr) -> Result<Option<f64>, ImageError> {
        match self.finite(attr)? {
            Some(v) if !(-180.0..=180.0).contains(&v) => {
                Err(self.invalid(attr, "an angle must lie in [-180, 180] degrees"))
            }
            v => Ok(v),
        }
    }

    /// A positive finite length in mm, `None` when absent.
    pub fn length_mm(&self, attr: Attr) -> Result<Option<f64>, ImageError> {
        match self.finite(attr)? {
            Some(v) if v <= 0.0 => Err(self.invalid(attr, "a distance must be positive and finite")),
            v => Ok(v),
        }
    }

    /// `[row spacing, column spacing]` in mm, both positive and finite, `None` when absent.
    pub fn spacing_mm(&self, attr: Attr) -> Result<Option<[f64; 2]>, ImageError> {
        let Some(v) = self.floats(attr)? else { return Ok(None) };
        match v.as_slice() {
            &[r, c] if r > 0.0 && c > 0.0 => Ok(Some([r, c])),
            _ => Err(self.invalid(attr, "expected two positive spacings, rows then columns")),
        }
    }

    /// `Ok` for an image of `rows` x `cols` pixels, at most [`MAX_PIXELS`](crate::MAX_PIXELS):
    /// [`ImageError::TooLarge`] naming this file otherwise.
    pub fn check_pixel_count(&self, rows: u32, cols: u32) -> Result<(), ImageError> {
        crate::limit::check_pixel_count(&self.path, XrayFormat::Dicom, u64::from(rows), u64::from(cols))
    }

    /// `Ok` when `pixel_data` (this file's PixelData element) holds at least the bytes of a
    /// `rows` x `cols` image of `bits_allocated`-bit samples: a [`Decode`](ImageError::Decode)
    /// error saying both otherwise, before the decoder allocates the image the header claims.
    pub fn check_pixel_data_holds(
        &self,
        pixel_data: &InMemElement,
        rows: u32,
        cols: u32,
        bits_allocated: u16,
    ) -> Result<(), ImageError> {
        let needed = u64::from(rows) * u64::from(cols) * u64::from(bits_allocated).div_ceil(8);
        let held = match pixel_data.value() {
            DicomValue::Primitive(p) => p.calculate_byte_len() as u64,
            DicomValue::PixelSequence(s) => s.fragments().iter().map(|f| f.len() as u64).sum(),
            DicomValue::Sequence(_) => return Err(self.decode_error("PixelData is a sequence of items")),
        };
        if held < needed {
            return Err(self.decode_error(format!(
                "PixelData holds {held} bytes, a {rows} x {cols} image of {bits_allocated}-bit samples needs {needed}"
            )));
        }
        Ok(())
    }

    /// An [`ImageError::Decode`] naming this file.
    pub fn decode_error(&self, reason: impl Into<String>) -> ImageError {
        decode_error(&self.path, reason)
    }
}

/// The `DICM` magic at byte 128, then the length guard.
fn check_magic_and_lengths(bytes: &[u8], path: &Path) -> Result<(), ImageError> {
    if bytes.get(128..132) != Some(b"DICM".as_slice()) {
        return Err(decode_error(path, "no \"DICM\" magic at byte 128 (truncated, or not a DICOM Part 10 file)"));
    }
    check_dicom_lengths(bytes).map_err(|reason| decode_error(path, reason))
}

fn decode_error(path: &Path, reason: impl Into<String>) -> ImageError {
    ImageError::Decode { path: path.to_path_buf(), format: XrayFormat::Dicom, reason: reason.into() }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transfer_syntax_names_follow_the_standard() {
        assert_eq!(transfer_syntax_name("1.2.840.10008.1.2.4.50"), "JPEG Baseline (Process 1)");
        assert_eq!(transfer_syntax_name("1.2.840.10008.1.2.5"), "RLE Lossless");
        assert_eq!(transfer_syntax_name("1.2.840.10008.1.2.1\0"), "Explicit VR Little Endian");
        assert_eq!(transfer_syntax_name("1.2.3"), "an unknown transfer syntax");
    }

    #[test]
    fn only_uncompressed_pixel_data_is_read() {
        let p = Path::new("x.dcm");
        for uid in ["1.2.840.10008.1.2", "1.2.840.10008.1.2.1", "1.2.840.10008.1.2.2", "1.2.840.10008.1.2.1.98"] {
            assert!(check_transfer_syntax(uid, p).is_ok(), "{uid}");
        }
        for uid in ["1.2.840.10008.1.2.4.50", "1.2.840.10008.1.2.4.90", "1.2.840.10008.1.2.5", "1.2.3"] {
            assert!(
                matches!(check_transfer_syntax(uid, p), Err(ImageError::UnsupportedTransferSyntax { .. })),
                "{uid}"
            );
        }
    }

    #[test]
    fn error_chain_keeps_sources_once() {
        let inner = std::io::Error::other("disk on fire");
        let outer = std::io::Error::new(std::io::ErrorKind::InvalidData, inner);
        assert_eq!(error_chain(&outer).matches("disk on fire").count(), 1);
    }

    #[test]
    fn a_file_without_the_magic_is_refused() {
        let err = DicomFile::from_bytes(&[0u8; 200], Path::new("a.dcm")).unwrap_err();
        assert!(matches!(err, ImageError::Decode { .. }) && err.to_string().contains("DICM"), "{err}");
    }
}
