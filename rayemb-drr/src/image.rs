//! Single-channel f32 images (DRRs, X-rays): row-major, row 0 at the top, and PNG export.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::DrrError;

/// A `height` x `width` f32 image, row-major with row 0 at the top: pixel `(r, c)` is
/// `data[r * width + c]` and covers `u in [c, c + 1)`, `v in [r, r + 1)`.
///
/// ```
/// use rayemb_drr::Image;
/// let img = Image::new(2, 3, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0])?;
/// assert_eq!(img.get(1, 0), 3.0);
/// assert_eq!(img.max(), 5.0);
/// # Ok::<(), rayemb_drr::DrrError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    height: usize,
    width: usize,
    data: Vec<f32>,
}

/// How image values map to grey levels in a PNG.
///
/// ```
/// use rayemb_drr::Window;
/// assert_eq!(Window::default(), Window::MinMax);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub enum Window {
    /// The image's minimum is black and its maximum white.
    #[default]
    MinMax,
    /// `lo` is black and `hi` white; values outside are clamped.
    Range {
        /// Value shown black.
        lo: f32,
        /// Value shown white.
        hi: f32,
    },
    /// The `lo`-th and `hi`-th percentiles (0-100) are black and white.
    Percentile {
        /// Lower percentile.
        lo: f32,
        /// Upper percentile.
        hi: f32,
    },
}

/// PNG export options.
///
/// ```
/// use rayemb_drr::{PngOptions, Window};
/// let o = PngOptions::default().with_sixteen_bit(true).with_window(Window::Range { lo: 0.0, hi: 2.0 });
/// assert!(o.sixteen_bit);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PngOptions {
    /// 16-bit grey instead of 8-bit.
    pub sixteen_bit: bool,
    /// The intensity window.
    pub window: Window,
    /// Show high values dark (film-like X-ray look).
    pub invert: bool,
}

impl PngOptions {
    /// Sets the bit depth (16 when `true`, else 8).
    ///
    /// ```
    /// assert!(!rayemb_drr::PngOptions::default().with_sixteen_bit(false).sixteen_bit);
    /// ```
    pub fn with_sixteen_bit(mut self, sixteen_bit: bool) -> Self {
        self.sixteen_bit = sixteen_bit;
        self
    }

    /// Sets the window.
    ///
    /// ```
    /// use rayemb_drr::{PngOptions, Window};
    /// assert_eq!(PngOptions::default().with_window(Window::MinMax).window, Window::MinMax);
    /// ```
    pub fn with_window(mut self, window: Window) -> Self {
        self.window = window;
        self
    }

    /// Sets inversion.
    ///
    /// ```
    /// assert!(rayemb_drr::PngOptions::default().with_invert(true).invert);
    /// ```
    pub fn with_invert(mut self, invert: bool) -> Self {
        self.invert = invert;
        self
    }
}

impl Image {
    /// An image from row-major data; errors if the size is zero or does not match.
    ///
    /// ```
    /// assert!(rayemb_drr::Image::new(0, 3, vec![]).is_err());
    /// assert!(rayemb_drr::Image::new(2, 2, vec![0.0; 3]).is_err());
    /// ```
    pub fn new(height: usize, width: usize, data: Vec<f32>) -> Result<Self, DrrError> {
        if height == 0 || width == 0 {
            return Err(DrrError::Empty { what: "image", dims: vec![height, width] });
        }
        let expected = height.saturating_mul(width);
        if data.len() != expected {
            return Err(DrrError::DataLength { what: "image", dims: vec![height, width], expected, got: data.len() });
        }
        Ok(Self { height, width, data })
    }

    /// An all-zero image.
    ///
    /// ```
    /// assert_eq!(rayemb_drr::Image::zeros(2, 2)?.max(), 0.0);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn zeros(height: usize, width: usize) -> Result<Self, DrrError> {
        Self::new(height, width, vec![0.0; height.saturating_mul(width)])
    }

    /// Rows.
    ///
    /// ```
    /// assert_eq!(rayemb_drr::Image::zeros(2, 3)?.height(), 2);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn height(&self) -> usize {
        self.height
    }

    /// Columns.
    ///
    /// ```
    /// assert_eq!(rayemb_drr::Image::zeros(2, 3)?.width(), 3);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn width(&self) -> usize {
        self.width
    }

    /// The pixels, row-major.
    ///
    /// ```
    /// assert_eq!(rayemb_drr::Image::zeros(2, 3)?.data().len(), 6);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// Mutable pixels.
    ///
    /// ```
    /// let mut img = rayemb_drr::Image::zeros(1, 2)?;
    /// img.data_mut()[1] = 4.0;
    /// assert_eq!(img.get(0, 1), 4.0);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    /// Consumes the image, returning its pixels.
    ///
    /// ```
    /// assert_eq!(rayemb_drr::Image::zeros(1, 2)?.into_data(), vec![0.0, 0.0]);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn into_data(self) -> Vec<f32> {
        self.data
    }

    /// Pixel `(row, col)`; panics when out of range (like slice indexing).
    ///
    /// ```
    /// let img = rayemb_drr::Image::new(1, 2, vec![1.0, 2.0])?;
    /// assert_eq!(img.get(0, 1), 2.0);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    #[inline]
    pub fn get(&self, row: usize, col: usize) -> f32 {
        self.data[row * self.width + col]
    }

    /// The largest pixel (NaN-ignoring).
    ///
    /// ```
    /// assert_eq!(rayemb_drr::Image::new(1, 2, vec![1.0, 2.0])?.max(), 2.0);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn max(&self) -> f32 {
        self.data.iter().copied().fold(f32::NEG_INFINITY, f32::max)
    }

    /// The smallest pixel (NaN-ignoring).
    ///
    /// ```
    /// assert_eq!(rayemb_drr::Image::new(1, 2, vec![1.0, 2.0])?.min(), 1.0);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn min(&self) -> f32 {
        self.data.iter().copied().fold(f32::INFINITY, f32::min)
    }

    /// Checks that every pixel is finite.
    ///
    /// ```
    /// assert!(rayemb_drr::Image::new(1, 1, vec![f32::NAN])?.check_finite().is_err());
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn check_finite(&self) -> Result<(), DrrError> {
        match self.data.iter().position(|v| !v.is_finite()) {
            Some(index) => Err(DrrError::NonFinite { what: "image", index }),
            None => Ok(()),
        }
    }

    /// The image min-max normalised to `[0, 1]` (all zeros when constant).
    ///
    /// ```
    /// let n = rayemb_drr::Image::new(1, 3, vec![2.0, 3.0, 4.0])?.normalized();
    /// assert_eq!(n.data(), &[0.0, 0.5, 1.0]);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn normalized(&self) -> Image {
        let (lo, hi) = (self.min(), self.max());
        let range = hi - lo;
        let data = self.data.iter().map(|v| if range > 0.0 { (v - lo) / range } else { 0.0 }).collect();
        Image { height: self.height, width: self.width, data }
    }

    fn window_bounds(&self, window: Window) -> (f32, f32) {
        match window {
            Window::MinMax => (self.min(), self.max()),
            Window::Range { lo, hi } => (lo, hi),
            Window::Percentile { lo, hi } => {
                let mut s = self.data.clone();
                s.sort_by(f32::total_cmp);
                let at = |q: f32| s[((q.clamp(0.0, 100.0) / 100.0) * (s.len() - 1) as f32).round() as usize];
                (at(lo), at(hi))
            }
        }
    }

    /// Grey levels in `[0, 1]` after windowing and optional inversion.
    fn grey(&self, options: &PngOptions) -> Result<Vec<f32>, DrrError> {
        self.check_finite()?;
        let (lo, hi) = self.window_bounds(options.window);
        if !lo.is_finite() || !hi.is_finite() || hi < lo {
            return Err(DrrError::InvalidParameter { what: "PNG window", reason: format!("[{lo}, {hi}]") });
        }
        let range = hi - lo;
        Ok(self
            .data
            .iter()
            .map(|v| {
                let g = if range > 0.0 { ((v - lo) / range).clamp(0.0, 1.0) } else { 0.0 };
                if options.invert { 1.0 - g } else { g }
            })
            .collect())
    }

    /// Writes a grey PNG. The file appears complete or not at all: it is written to a temporary
    /// file in the same directory and renamed. NaN pixels are an error.
    ///
    /// ```
    /// use rayemb_drr::{Image, PngOptions};
    /// let dir = std::env::temp_dir().join("rayemb-doc-png");
    /// std::fs::create_dir_all(&dir)?;
    /// let path = dir.join("ramp.png");
    /// Image::new(1, 3, vec![0.0, 0.5, 1.0])?.save_png(&path, &PngOptions::default())?;
    /// assert!(path.exists());
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn save_png(&self, path: impl AsRef<Path>, options: &PngOptions) -> Result<(), DrrError> {
        let path = path.as_ref();
        let grey = self.grey(options)?;
        let (w, h) = (self.width as u32, self.height as u32);
        let dynimg = if options.sixteen_bit {
            let px: Vec<u16> = grey.iter().map(|g| (g * 65535.0).round() as u16).collect();
            image::DynamicImage::ImageLuma16(
                image::ImageBuffer::from_raw(w, h, px)
                    .ok_or_else(|| DrrError::InvalidParameter { what: "image", reason: "buffer size".into() })?,
            )
        } else {
            let px: Vec<u8> = grey.iter().map(|g| (g * 255.0).round() as u8).collect();
            image::DynamicImage::ImageLuma8(
                image::ImageBuffer::from_raw(w, h, px)
                    .ok_or_else(|| DrrError::InvalidParameter { what: "image", reason: "buffer size".into() })?,
            )
        };
        let file_name = path.file_name().ok_or_else(|| DrrError::InvalidParameter {
            what: "PNG path",
            reason: format!("{} has no file name", path.display()),
        })?;
        let tmp = path.with_file_name(format!(".{}.tmp{}", file_name.to_string_lossy(), std::process::id()));
        let written = dynimg.save_with_format(&tmp, image::ImageFormat::Png);
        if let Err(e) = written {
            let _ = std::fs::remove_file(&tmp);
            return Err(match e {
                image::ImageError::IoError(io) => DrrError::io(path, io),
                other => DrrError::Image(other),
            });
        }
        std::fs::rename(&tmp, path).map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            DrrError::io(path, e)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trip_and_no_partial_files() {
        let dir = tempfile::tempdir().unwrap();
        let img = Image::new(2, 2, vec![0.0, 1.0, 2.0, 3.0]).unwrap();
        let p8 = dir.path().join("a.png");
        img.save_png(&p8, &PngOptions::default()).unwrap();
        let back = image::open(&p8).unwrap().to_luma8();
        assert_eq!(back.as_raw(), &[0, 85, 170, 255]);
        let p16 = dir.path().join("b.png");
        img.save_png(&p16, &PngOptions::default().with_sixteen_bit(true).with_invert(true)).unwrap();
        let back = image::open(&p16).unwrap().to_luma16();
        assert_eq!(back.as_raw()[0], 65535);
        // NaN: an error, and no file left behind.
        let bad = Image::new(1, 2, vec![0.0, f32::NAN]).unwrap();
        let p = dir.path().join("nan.png");
        assert!(bad.save_png(&p, &PngOptions::default()).is_err());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
        // An unwritable location: an error naming the path.
        let err = img.save_png(dir.path().join("missing/dir/x.png"), &PngOptions::default()).unwrap_err();
        assert!(err.to_string().contains("x.png"), "{err}");
    }
}
