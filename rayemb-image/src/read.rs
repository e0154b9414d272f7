//! Reading X-ray files: DICOM, PNG, TIFF and npy, recognised by their first bytes; pixels as
//! the file stores them, with the acquisition metadata the file carries.
//!
//! Nothing here normalises, inverts or log-converts: whether an image is raw intensity
//! (to be log-converted into line integrals) or already a display image, and whether high
//! values are bright or dark, is decided elsewhere from [`XrayMeta`].

use std::fmt;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::ImageError;
use crate::image::Image;

/// The file format an [`XrayFile`] was read from.
///
/// The default is [`Npy`](Self::Npy), the format that carries no metadata, so that
/// [`XrayMeta::default()`] is exactly the metadata of an npy file: nothing known.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[non_exhaustive]
pub enum XrayFormat {
    /// PNG, 8- or 16-bit grey.
    Png,
    /// TIFF, 8- or 16-bit grey (or 32-bit float RGB with equal channels).
    Tiff,
    /// A NumPy `.npy` 2-D array.
    #[default]
    Npy,
    /// DICOM (Part 10 file: 128-byte preamble, `DICM`, file meta group, data set).
    Dicom,
}

impl XrayFormat {
    /// The format a file's first bytes announce: `DICM` at byte 128 (DICOM), the PNG
    /// signature, a TIFF or BigTIFF header (`II`/`MM`), or `\x93NUMPY`; `None` for anything
    /// else (including a DICOM data set without its preamble).
    ///
    /// ```
    /// use rayemb_image::XrayFormat;
    /// assert_eq!(XrayFormat::from_magic(b"\x93NUMPY\x01\x00"), Some(XrayFormat::Npy));
    /// assert_eq!(XrayFormat::from_magic(b"II*\0"), Some(XrayFormat::Tiff));
    /// assert_eq!(XrayFormat::from_magic(b"hello"), None);
    /// ```
    pub fn from_magic(bytes: &[u8]) -> Option<XrayFormat> {
        const PNG: &[u8] = b"\x89PNG\r\n\x1a\n";
        const TIFF: [&[u8]; 4] = [b"II*\0", b"MM\0*", b"II+\0", b"MM\0+"];
        if bytes.get(128..132) == Some(b"DICM") {
            Some(XrayFormat::Dicom)
        } else if bytes.starts_with(PNG) {
            Some(XrayFormat::Png)
        } else if TIFF.iter().any(|m| bytes.starts_with(m)) {
            Some(XrayFormat::Tiff)
        } else if bytes.starts_with(b"\x93NUMPY") {
            Some(XrayFormat::Npy)
        } else {
            None
        }
    }
}

impl fmt::Display for XrayFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            XrayFormat::Png => "PNG",
            XrayFormat::Tiff => "TIFF",
            XrayFormat::Npy => "npy",
            XrayFormat::Dicom => "DICOM",
        })
    }
}

/// DICOM Photometric Interpretation (0028,0004) of a greyscale image: which way the grey
/// scale runs. The readers never invert; this says whether the caller has to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum Photometric {
    /// `MONOCHROME1`: the lowest value is displayed white, i.e. low values are bright (common
    /// in radiographs from CR and DX systems).
    Monochrome1,
    /// `MONOCHROME2`: the lowest value is displayed black, i.e. high values are bright.
    #[default]
    Monochrome2,
}

impl Photometric {
    /// The DICOM defined term, `"MONOCHROME1"` or `"MONOCHROME2"`.
    pub fn as_dicom(self) -> &'static str {
        match self {
            Photometric::Monochrome1 => "MONOCHROME1",
            Photometric::Monochrome2 => "MONOCHROME2",
        }
    }
}

/// DICOM Pixel Intensity Relationship (0028,1040): how stored values relate to the X-ray
/// beam intensity reaching the detector. Together with the sign (0028,1041) it tells whether
/// an image still has to be log-converted into attenuation line integrals.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum IntensityRelationship {
    /// `LIN`: approximately proportional to the beam intensity (raw, "for processing" data);
    /// line integrals are `-ln(I / I0)`.
    Lin,
    /// `LOG`: logarithmic in the beam intensity, i.e. already proportional to attenuation
    /// (up to sign, offset and scale).
    Log,
    /// `DISP`: processed for display (e.g. a presentation LUT applied); only approximately
    /// related to the physics.
    Disp,
}

impl IntensityRelationship {
    /// The DICOM defined term: `"LIN"`, `"LOG"` or `"DISP"`.
    pub fn as_dicom(self) -> &'static str {
        match self {
            IntensityRelationship::Lin => "LIN",
            IntensityRelationship::Log => "LOG",
            IntensityRelationship::Disp => "DISP",
        }
    }
}

/// What a file says about its image, beyond the pixels. Every field but
/// [`format`](Self::format) is `None` when the file does not say; only DICOM carries more
/// than [`bits_stored`](Self::bits_stored).
///
/// ```
/// use rayemb_image::{XrayFormat, XrayMeta};
/// let meta = XrayMeta::new(XrayFormat::Png);
/// assert_eq!(meta.pixel_spacing_mm, None);
/// assert_eq!(XrayMeta::default().format, XrayFormat::Npy);
/// ```
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[non_exhaustive]
pub struct XrayMeta {
    /// The format the file was read as.
    pub format: XrayFormat,
    /// `[row spacing, column spacing]` in mm, in DICOM order: the distance between the centres
    /// of adjacent rows, then of adjacent columns. From Imager Pixel Spacing (0018,1164), the
    /// spacing in the detector plane, else from Pixel Spacing (0028,0030), which in projection
    /// radiography may be calibrated to the patient (i.e. divided by the magnification).
    pub pixel_spacing_mm: Option<[f64; 2]>,
    /// Distance Source to Detector (0018,1110), in mm: the source-to-image distance (SID).
    pub source_to_detector_mm: Option<f64>,
    /// Distance Source to Patient (0018,1111), in mm: source to the isocentre or the patient's
    /// entrance surface, as the modality defines it.
    pub source_to_patient_mm: Option<f64>,
    /// Photometric Interpretation (0028,0004): which way the grey scale runs.
    pub photometric: Option<Photometric>,
    /// Pixel Intensity Relationship (0028,1040): raw (`LIN`), logarithmic (`LOG`) or display
    /// (`DISP`) values.
    pub intensity_relationship: Option<IntensityRelationship>,
    /// Pixel Intensity Relationship Sign (0028,1041): `+1` when stored values increase with
    /// the beam intensity, `-1` when they decrease (high values = more attenuation).
    pub intensity_sign: Option<i8>,
    /// The bits used per integer sample: DICOM Bits Stored (0028,0101), which may be fewer
    /// than allocated (a 12-bit detector in 16-bit words); the bit depth of an integer PNG or
    /// TIFF. `None` for float data and for npy arrays.
    pub bits_stored: Option<u16>,
    /// DICOM `(slope, intercept)` from Rescale Slope (0028,1053) and Rescale Intercept
    /// (0028,1052), as read; they have already been applied to the pixels (`value = slope *
    /// stored + intercept`, e.g. Hounsfield units for CT). `None` when the file has none.
    pub rescale: Option<(f64, f64)>,
}

impl XrayMeta {
    /// Metadata that knows only its format.
    pub fn new(format: XrayFormat) -> Self {
        XrayMeta { format, ..XrayMeta::default() }
    }
}

/// An X-ray image read from a file, with what the file says about it.
///
/// Pixels are returned as the file stores them, converted to f32 but neither normalised nor
/// inverted: an 8-bit PNG pixel of 200 reads `200.0`, a 16-bit one of 40000 reads `40000.0`;
/// DICOM pixels have the modality rescale applied (see [`XrayMeta::rescale`]).
#[derive(Debug, Clone, PartialEq)]
pub struct XrayFile {
    /// The pixels, row-major, row 0 at the top (the file's first row).
    pub image: Image,
    /// What the file says about them.
    pub meta: XrayMeta,
}

impl XrayFile {
    /// Reads an X-ray file, recognising its format by content (see
    /// [`XrayFormat::from_magic`]), not by its extension:
    ///
    /// - DICOM: single-frame, greyscale (`MONOCHROME1`/`MONOCHROME2`), 8- or 16-bit,
    ///   uncompressed transfer syntaxes (Implicit VR Little Endian, Explicit VR Little and
    ///   Big Endian, Encapsulated Uncompressed); the modality rescale is applied. Compressed
    ///   syntaxes (JPEG, JPEG-LS, JPEG 2000, RLE) give
    ///   [`ImageError::UnsupportedTransferSyntax`], several frames [`ImageError::MultiFrame`];
    /// - PNG and TIFF: 8- and 16-bit grey; colour images whose channels are equal in every
    ///   pixel are read as grey, others give [`ImageError::Colour`]; an alpha channel must be
    ///   opaque. 32-bit float TIFF is read when the `image` crate decodes it (RGB, not grey);
    ///   PNGs of fewer than 8 bits come as the `image` crate widens them to 8 bits;
    /// - npy: 2-D arrays of `f32`, `f64`, `u8`, `u16`, `i16` or `i32`, C or Fortran order
    ///   (`f64` and `i32` are rounded to the nearest f32).
    ///
    /// ```no_run
    /// use rayemb_image::{IntensityRelationship, XrayFile};
    /// let xray = XrayFile::read("fluoro.dcm")?;
    /// println!("{} x {}, spacing {:?} mm", xray.image.height(), xray.image.width(), xray.meta.pixel_spacing_mm);
    /// if xray.meta.intensity_relationship == Some(IntensityRelationship::Lin) {
    ///     // raw intensities: log-convert before comparing with a DRR
    /// }
    /// # Ok::<(), rayemb_image::ImageError>(())
    /// ```
    pub fn read(path: impl AsRef<Path>) -> Result<XrayFile, ImageError> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| ImageError::io(path, e))?;
        decode(&bytes, path)
    }

    /// [`read`](Self::read) from bytes in memory; errors name the input `<bytes>`.
    ///
    /// ```
    /// let err = rayemb_image::XrayFile::from_bytes(b"GIF89a").unwrap_err();
    /// assert!(matches!(err, rayemb_image::ImageError::UnknownFormat { .. }));
    /// ```
    pub fn from_bytes(bytes: &[u8]) -> Result<XrayFile, ImageError> {
        decode(bytes, Path::new("<bytes>"))
    }
}

/// Dispatches on the magic bytes; `path` only names the input in errors.
fn decode(bytes: &[u8], path: &Path) -> Result<XrayFile, ImageError> {
    match XrayFormat::from_magic(bytes) {
        Some(XrayFormat::Dicom) => crate::dicom::read_dicom(bytes, path),
        Some(format @ (XrayFormat::Png | XrayFormat::Tiff)) => read_raster(bytes, path, format),
        Some(XrayFormat::Npy) => crate::npy::read_npy(bytes, path),
        None => Err(ImageError::UnknownFormat { path: path.to_path_buf() }),
    }
}

/// PNG and TIFF through the `image` crate (whose default limits bound the memory a crafted
/// header can ask for).
fn read_raster(bytes: &[u8], path: &Path, format: XrayFormat) -> Result<XrayFile, ImageError> {
    use image::DynamicImage as D;
    let image_format = if format == XrayFormat::Png { image::ImageFormat::Png } else { image::ImageFormat::Tiff };
    let decoded = image::load_from_memory_with_format(bytes, image_format).map_err(|e| match e {
        image::ImageError::Unsupported(u) => {
            ImageError::UnsupportedPixelType { path: path.to_path_buf(), format, pixel_type: u.to_string() }
        }
        other => ImageError::Decode { path: path.to_path_buf(), format, reason: other.to_string() },
    })?;
    let (height, width) = (decoded.height() as usize, decoded.width() as usize);
    let colour = decoded.color();
    let (data, bits) = match &decoded {
        D::ImageLuma8(b) => (b.as_raw().iter().map(|&v| f32::from(v)).collect(), Some(8)),
        D::ImageLuma16(b) => (b.as_raw().iter().map(|&v| f32::from(v)).collect(), Some(16)),
        D::ImageLumaA8(b) => (to_grey(b.as_raw(), width, 2, true, path, format, colour)?, Some(8)),
        D::ImageRgb8(b) => (to_grey(b.as_raw(), width, 3, false, path, format, colour)?, Some(8)),
        D::ImageRgba8(b) => (to_grey(b.as_raw(), width, 4, true, path, format, colour)?, Some(8)),
        D::ImageLumaA16(b) => (to_grey(b.as_raw(), width, 2, true, path, format, colour)?, Some(16)),
        D::ImageRgb16(b) => (to_grey(b.as_raw(), width, 3, false, path, format, colour)?, Some(16)),
        D::ImageRgba16(b) => (to_grey(b.as_raw(), width, 4, true, path, format, colour)?, Some(16)),
        D::ImageRgb32F(b) => (to_grey(b.as_raw(), width, 3, false, path, format, colour)?, None),
        D::ImageRgba32F(b) => (to_grey(b.as_raw(), width, 4, true, path, format, colour)?, None),
        _ => {
            return Err(ImageError::UnsupportedPixelType {
                path: path.to_path_buf(),
                format,
                pixel_type: format!("{colour:?}"),
            });
        }
    };
    let image = Image::new(height, width, data)?;
    Ok(XrayFile { image, meta: XrayMeta { bits_stored: bits, ..XrayMeta::new(format) } })
}

/// A sample type of the `image` crate's buffers.
trait Sample: Copy + fmt::Debug {
    /// Whether an alpha sample is fully opaque.
    fn is_opaque(self) -> bool;
    /// Equality that counts two NaNs as equal, so a grey float image with holes stays grey.
    fn same(self, other: Self) -> bool;
    /// The value as f32.
    fn value(self) -> f32;
}

impl Sample for u8 {
    fn is_opaque(self) -> bool {
        self == u8::MAX
    }
    fn same(self, other: Self) -> bool {
        self == other
    }
    fn value(self) -> f32 {
        f32::from(self)
    }
}

impl Sample for u16 {
    fn is_opaque(self) -> bool {
        self == u16::MAX
    }
    fn same(self, other: Self) -> bool {
        self == other
    }
    fn value(self) -> f32 {
        f32::from(self)
    }
}

impl Sample for f32 {
    fn is_opaque(self) -> bool {
        self >= 1.0
    }
    fn same(self, other: Self) -> bool {
        self == other || (self.is_nan() && other.is_nan())
    }
    fn value(self) -> f32 {
        self
    }
}

/// The grey values of interleaved pixels of `channels` samples (the last one alpha when
/// `alpha`): the colour samples must agree in every pixel and alpha must be opaque, since an
/// X-ray has one value per pixel and dropping a channel or a mask silently would be a guess.
fn to_grey<T: Sample>(
    raw: &[T],
    width: usize,
    channels: usize,
    alpha: bool,
    path: &Path,
    format: XrayFormat,
    colour: image::ColorType,
) -> Result<Vec<f32>, ImageError> {
    let colours = if alpha { channels - 1 } else { channels };
    let mut out = Vec::with_capacity(raw.len() / channels);
    for (i, px) in raw.chunks_exact(channels).enumerate() {
        let (row, col) = (i / width.max(1), i % width.max(1));
        if alpha && !px[channels - 1].is_opaque() {
            return Err(ImageError::UnsupportedPixelType {
                path: path.to_path_buf(),
                format,
                pixel_type: format!(
                    "{colour:?} with transparent pixels (first at row {row}, column {col}: {:?})",
                    &px[channels - 1]
                ),
            });
        }
        if px[1..colours].iter().any(|s| !s.same(px[0])) {
            return Err(ImageError::Colour {
                path: path.to_path_buf(),
                format,
                detail: format!("{colour:?}; channels differ at row {row}, column {col}: {:?}", &px[..colours]),
            });
        }
        out.push(px[0].value());
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn magic_bytes_pick_the_format() {
        let mut dicom = vec![0u8; 128];
        dicom.extend_from_slice(b"DICM");
        assert_eq!(XrayFormat::from_magic(&dicom), Some(XrayFormat::Dicom));
        assert_eq!(XrayFormat::from_magic(&dicom[..131]), None);
        assert_eq!(XrayFormat::from_magic(b"\x89PNG\r\n\x1a\nrest"), Some(XrayFormat::Png));
        assert_eq!(XrayFormat::from_magic(b"MM\0*"), Some(XrayFormat::Tiff));
        assert_eq!(XrayFormat::from_magic(b"\x93NUMPY"), Some(XrayFormat::Npy));
        assert_eq!(XrayFormat::from_magic(b"\x93NUMP"), None);
        assert_eq!(XrayFormat::from_magic(b""), None);
    }

    #[test]
    fn grey_accepts_equal_channels_and_rejects_colour_and_transparency() {
        let p = Path::new("x.png");
        let c = image::ColorType::Rgba8;
        let ok = to_grey(&[7u8, 7, 7, 255, 9, 9, 9, 255], 2, 4, true, p, XrayFormat::Png, c).unwrap();
        assert_eq!(ok, vec![7.0, 9.0]);
        let colour = to_grey(&[7u8, 7, 7, 255, 9, 8, 9, 255], 2, 4, true, p, XrayFormat::Png, c).unwrap_err();
        let msg = colour.to_string();
        assert!(matches!(colour, ImageError::Colour { .. }) && msg.contains("row 0, column 1"), "{msg}");
        let clear = to_grey(&[7u8, 7, 7, 0], 1, 4, true, p, XrayFormat::Png, c).unwrap_err();
        assert!(matches!(clear, ImageError::UnsupportedPixelType { .. }), "{clear}");
        let nan = to_grey(&[f32::NAN, f32::NAN, f32::NAN], 1, 3, false, p, XrayFormat::Tiff, c).unwrap();
        assert!(nan[0].is_nan());
    }
}
