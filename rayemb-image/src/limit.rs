//! The largest image the readers take, checked from a file's header before its pixels are
//! decoded.

use std::path::Path;

use crate::error::ImageError;
use crate::format::XrayFormat;

/// The largest image the readers take: 2^26 pixels (8192 x 8192; a flat-panel detector has
/// about 3000 x 3000). Checked from the file's header, before its pixels are decoded or
/// allocated, so that a file claiming more is refused ([`ImageError::TooLarge`]) instead of
/// exhausting memory; reading holds an image a few times over for a moment (the file's bytes,
/// the decoded samples, the `f32` pixels), at most 16 bytes a pixel.
pub const MAX_PIXELS: usize = 1 << 26;

/// The largest X-ray file read: 1 GiB (an image at [`MAX_PIXELS`] takes 128 MiB as 16-bit
/// DICOM, 512 MiB as an f64 npy array). Checked from the file's size before it is read.
pub const MAX_XRAY_FILE_BYTES: u64 = 1 << 30;

/// Refuses an image of more than [`MAX_PIXELS`] pixels.
pub(crate) fn check_pixel_count(path: &Path, format: XrayFormat, height: u64, width: u64) -> Result<(), ImageError> {
    if u128::from(height) * u128::from(width) > MAX_PIXELS as u128 {
        return Err(ImageError::TooLarge { path: path.to_path_buf(), format, height, width, limit: MAX_PIXELS });
    }
    Ok(())
}
