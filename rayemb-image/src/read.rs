//! Reading X-ray files: DICOM, PNG, TIFF and npy, recognised by their first bytes; pixels as
//! the file stores them, with the acquisition metadata the file carries.
//!
//! Nothing here normalises, inverts or log-converts: whether an image is raw intensity
//! (to be log-converted into line integrals) or already a display image, and whether high
//! values are bright or dark, is decided elsewhere from [`XrayMeta`].

use std::fmt;
use std::path::Path;

use crate::error::ImageError;
use crate::image::Image;
use crate::limit::{MAX_XRAY_FILE_BYTES, check_pixel_count};
use crate::xray_file::{XrayFile, XrayFormat, XrayMeta};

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
    /// A file over [`MAX_XRAY_FILE_BYTES`](crate::MAX_XRAY_FILE_BYTES) is refused before it is
    /// read ([`ImageError::FileTooLarge`]), an image over [`MAX_PIXELS`](crate::MAX_PIXELS) from
    /// its header ([`ImageError::TooLarge`]).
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
        let size = std::fs::metadata(path).map_err(|e| ImageError::io(path, e))?.len();
        if size > MAX_XRAY_FILE_BYTES {
            return Err(ImageError::FileTooLarge { path: path.to_path_buf(), bytes: size, limit: MAX_XRAY_FILE_BYTES });
        }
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

/// PNG and TIFF through the `image` crate, refused above [`MAX_PIXELS`](crate::MAX_PIXELS) from the header.
fn read_raster(bytes: &[u8], path: &Path, format: XrayFormat) -> Result<XrayFile, ImageError> {
    use image::DynamicImage as D;
    let image_format = if format == XrayFormat::Png { image::ImageFormat::Png } else { image::ImageFormat::Tiff };
    let image_error = |e: image::ImageError| match e {
        image::ImageError::Unsupported(u) => {
            ImageError::UnsupportedPixelType { path: path.to_path_buf(), format, pixel_type: u.to_string() }
        }
        other => ImageError::Decode { path: path.to_path_buf(), format, reason: other.to_string() },
    };
    // The dimensions from the header first: a few kilobytes of deflated zeros can claim an
    // image of gigabytes, which the `image` crate's own limit (512 MiB of samples) would let
    // through and the f32 conversion below quadruple.
    let decoder = image::ImageReader::with_format(std::io::Cursor::new(bytes), image_format)
        .into_decoder()
        .map_err(image_error)?;
    let (width, height) = image::ImageDecoder::dimensions(&decoder);
    check_pixel_count(path, format, u64::from(height), u64::from(width))?;
    let decoded = D::from_decoder(decoder).map_err(image_error)?;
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
