//! PNG export: windowing, bit depth, inversion, and files that appear whole or not at all.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::atomic::write_atomically;
use crate::error::ImageError;
use crate::image::Image;

/// How image values map to grey levels in a PNG. Default: [`Window::MinMax`].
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

/// PNG export options. Default: 8-bit, [`Window::MinMax`], high values white.
///
/// ```
/// use rayemb_image::{PngOptions, Window};
/// let o = PngOptions::default().with_sixteen_bit(true).with_window(Window::Range { lo: 0.0, hi: 2.0 });
/// assert!(o.sixteen_bit && !o.invert);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PngOptions {
    /// 16-bit grey instead of 8-bit. Default `false`.
    pub sixteen_bit: bool,
    /// The intensity window. Default [`Window::MinMax`].
    pub window: Window,
    /// Show high values dark (the film-like X-ray look). Default `false`.
    pub invert: bool,
}

impl PngOptions {
    /// Sets [`sixteen_bit`](Self::sixteen_bit) (default `false`).
    pub fn with_sixteen_bit(mut self, sixteen_bit: bool) -> Self {
        self.sixteen_bit = sixteen_bit;
        self
    }

    /// Sets [`window`](Self::window) (default [`Window::MinMax`]).
    pub fn with_window(mut self, window: Window) -> Self {
        self.window = window;
        self
    }

    /// Sets [`invert`](Self::invert) (default `false`).
    pub fn with_invert(mut self, invert: bool) -> Self {
        self.invert = invert;
        self
    }
}

impl Image {
    fn window_bounds(&self, window: Window) -> (f32, f32) {
        match window {
            Window::MinMax => (self.min(), self.max()),
            Window::Range { lo, hi } => (lo, hi),
            Window::Percentile { lo, hi } => {
                let mut s = self.data().to_vec();
                s.sort_by(f32::total_cmp);
                let at = |q: f32| s[((q.clamp(0.0, 100.0) / 100.0) * (s.len() - 1) as f32).round() as usize];
                (at(lo), at(hi))
            }
        }
    }

    /// Grey levels in `[0, 1]` after windowing and optional inversion.
    fn grey(&self, options: &PngOptions) -> Result<Vec<f32>, ImageError> {
        self.check_finite()?;
        let (lo, hi) = self.window_bounds(options.window);
        if !lo.is_finite() || !hi.is_finite() || hi < lo {
            return Err(ImageError::InvalidParameter { what: "PNG window", reason: format!("[{lo}, {hi}]") });
        }
        let range = hi - lo;
        Ok(self
            .data()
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
    /// use rayemb_image::{Image, PngOptions};
    /// let dir = std::env::temp_dir().join("rayemb-doc-png");
    /// std::fs::create_dir_all(&dir)?;
    /// let path = dir.join("ramp.png");
    /// Image::new(1, 3, vec![0.0, 0.5, 1.0])?.save_png(&path, &PngOptions::default())?;
    /// assert!(path.exists());
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn save_png(&self, path: impl AsRef<Path>, options: &PngOptions) -> Result<(), ImageError> {
        let path = path.as_ref();
        let grey = self.grey(options)?;
        let (w, h) = (self.width() as u32, self.height() as u32);
        let buffer_error = || ImageError::InvalidParameter { what: "image", reason: "buffer size".into() };
        let dynimg = if options.sixteen_bit {
            let px: Vec<u16> = grey.iter().map(|g| (g * 65535.0).round() as u16).collect();
            image::DynamicImage::ImageLuma16(image::ImageBuffer::from_raw(w, h, px).ok_or_else(buffer_error)?)
        } else {
            let px: Vec<u8> = grey.iter().map(|g| (g * 255.0).round() as u8).collect();
            image::DynamicImage::ImageLuma8(image::ImageBuffer::from_raw(w, h, px).ok_or_else(buffer_error)?)
        };
        write_atomically(path, "PNG path", |tmp| {
            dynimg.save_with_format(tmp, image::ImageFormat::Png).map_err(|e| match e {
                image::ImageError::IoError(io) => ImageError::io(path, io),
                other => ImageError::Codec(other),
            })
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
