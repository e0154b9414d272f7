//! The image of rayemb: a DRR or an X-ray as single-channel f32 pixels.
//!
//! - [`Image`]: row-major, row 0 at the top; pixel `(r, c)` covers `u in [c, c + 1)`,
//!   `v in [r, r + 1)`, the pixel frame written down in `rayemb_geom`'s crate docs;
//! - [`Image::resampled`] and [`Image::binned`], the one resampler every crate uses (area
//!   weights when shrinking, linear when enlarging), with [`Image::cropped`];
//! - PNG export ([`Image::save_png`], [`PngOptions`], [`Window`]);
//! - X-ray readers: [`XrayFile::read`] recognises DICOM, PNG, TIFF and npy files by their
//!   content and returns the pixels as stored (DICOM rescale applied, never normalised or
//!   inverted) with the [`XrayMeta`] the file carries: pixel spacing, source distances,
//!   photometric interpretation, pixel intensity relationship (raw `LIN` or `LOG`), bits
//!   stored; a file claiming more than [`MAX_PIXELS`] is refused from its header;
//! - the [`IntensityModel`] that converts an X-ray to line integrals once (line integrals as
//!   they are, raw intensities by `-ln(I / I0)`, display-inverted images by a flip), with
//!   [`IntensityModel::from_meta`] for what a file's tags imply, and the [`FieldOfView`] (a
//!   border, a circle, a mask) as per-pixel weights;
//! - the DICOM layer every reader of rayemb opens files through ([`dicom`]), and, with the
//!   feature `dicom-write`, a writer for tests and examples (`Image::save_dicom`).
//!
//! The crate sits at the bottom of the workspace, beside `rayemb-geom`, and depends on neither
//! of them: an image knows its pixels, a `rayemb_geom::Detector` knows their geometry, and
//! `Detector::rescaled` / `Detector::cropped` follow the image through the same operations.
//!
//! ```
//! use rayemb_image::Image;
//! let xray = Image::new(4, 4, (0..16).map(|v| v as f32).collect())?;
//! let small = xray.resampled(2, 2)?;
//! assert_eq!(small.data(), &[2.5, 4.5, 10.5, 12.5]);
//! # Ok::<(), rayemb_image::ImageError>(())
//! ```
#![deny(missing_docs)]

mod atomic;
pub mod dicom;
mod error;
mod filter;
mod format;
mod fov;
mod fov_detect;
mod image;
mod intensity;
mod limit;
mod npy;
mod png;
mod read;
mod resample;
mod xray_file;

pub use atomic::write_atomically;
#[cfg(feature = "dicom-write")]
pub use dicom::DicomXrayOptions;
pub use dicom::check_dicom_lengths;
pub use error::ImageError;
pub use filter::gaussian_blur;
pub use fov::{Circle, FieldOfView, OutsideFov, fill_outside_nearest};
pub use fov_detect::{DetectedFov, detect_fov};
pub use image::Image;
pub use intensity::IntensityModel;
pub use limit::{MAX_PIXELS, MAX_XRAY_FILE_BYTES};
pub use png::{PngOptions, Window};
pub use xray_file::{IntensityRelationship, Photometric, XrayFile, XrayFormat, XrayMeta};
