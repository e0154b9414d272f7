//! The image of rayemb: a DRR or an X-ray as single-channel f32 pixels.
//!
//! - [`Image`]: row-major, row 0 at the top; pixel `(r, c)` covers `u in [c, c + 1)`,
//!   `v in [r, r + 1)`, the pixel frame written down in `rayemb_geom`'s crate docs;
//! - [`Image::resampled`] and [`Image::binned`], the one resampler every crate uses (area
//!   weights when shrinking, linear when enlarging), with [`Image::cropped`];
//! - PNG export ([`Image::save_png`], [`PngOptions`], [`Window`]).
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

mod error;
mod image;
mod png;
mod resample;

pub use error::ImageError;
pub use image::Image;
pub use png::{PngOptions, Window};
