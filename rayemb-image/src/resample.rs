//! The one resampler: an image to any other size, each axis on its own.
//!
//! Pixel `c` of an `n`-pixel axis covers `[c, c + 1)`; resampled to `m` pixels, output pixel `j`
//! covers `[j n / m, (j + 1) n / m)` of the input, so the image keeps its field of view and
//! `rayemb_geom::Detector::rescaled` gives the matching detector. Shrinking averages the input
//! over each output pixel's footprint (area weights: an exact block mean for integer factors,
//! no aliasing for others); enlarging interpolates linearly between the input pixel centres.

use crate::error::ImageError;
use crate::image::Image;

/// One axis's taps: output pixel `j` is `sum_k weights[offsets[j] + k] * input[starts[j] + k]`
/// for `k < offsets[j + 1] - offsets[j]`.
struct Taps {
    starts: Vec<usize>,
    offsets: Vec<usize>,
    weights: Vec<f32>,
}

impl Taps {
    fn new(n: usize, m: usize) -> Self {
        let scale = n as f64 / m as f64;
        let (mut starts, mut offsets, mut weights) = (Vec::with_capacity(m), vec![0], Vec::new());
        for j in 0..m {
            if scale >= 1.0 {
                // Area weights over [a, b).
                let (a, b) = (j as f64 * scale, (j + 1) as f64 * scale);
                let first = a.floor() as usize;
                let last = (b.ceil() as usize).min(n);
                starts.push(first);
                for i in first..last {
                    let overlap = (b.min((i + 1) as f64) - a.max(i as f64)).max(0.0);
                    weights.push((overlap / scale) as f32);
                }
            } else {
                // Linear between input centres, clamped at the border.
                let x = ((j as f64 + 0.5) * scale - 0.5).clamp(0.0, (n - 1) as f64);
                let i0 = x.floor() as usize;
                let f = x - i0 as f64;
                starts.push(i0);
                weights.push((1.0 - f) as f32);
                if i0 + 1 < n {
                    weights.push(f as f32);
                }
            }
            offsets.push(weights.len());
        }
        Self { starts, offsets, weights }
    }

    #[inline]
    fn apply(&self, j: usize, sample: impl Fn(usize) -> f32) -> f32 {
        let w = &self.weights[self.offsets[j]..self.offsets[j + 1]];
        w.iter().enumerate().map(|(k, w)| w * sample(self.starts[j] + k)).sum()
    }
}

impl Image {
    /// This image resampled to `height x width` over the same field of view (see the module
    /// docs for the filter). Resampling to the image's own size returns it unchanged.
    ///
    /// ```
    /// use rayemb_image::Image;
    /// let img = Image::new(2, 4, vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 14.0])?;
    /// // 2 x 2 blocks: their means.
    /// assert_eq!(img.resampled(1, 2)?.data(), &[5.0, 9.0]);
    /// // A factor of 4/3 weighs each input pixel by its overlap.
    /// let third = img.resampled(2, 3)?;
    /// assert!((third.get(0, 1) - 3.0).abs() < 1e-6);
    /// assert!(img.resampled(0, 2).is_err());
    /// # Ok::<(), rayemb_image::ImageError>(())
    /// ```
    pub fn resampled(&self, height: usize, width: usize) -> Result<Image, ImageError> {
        if height == 0 || width == 0 {
            return Err(ImageError::Empty { height, width });
        }
        if (height, width) == (self.height(), self.width()) {
            return Ok(self.clone());
        }
        let (h, w) = (self.height(), self.width());
        let (rows, cols) = (Taps::new(h, height), Taps::new(w, width));
        let src = self.data();
        // Columns first, on every input row; then rows.
        let mut across = vec![0f32; h * width];
        for r in 0..h {
            let line = &src[r * w..(r + 1) * w];
            for (c, out) in across[r * width..(r + 1) * width].iter_mut().enumerate() {
                *out = cols.apply(c, |i| line[i]);
            }
        }
        let mut out = vec![0f32; height * width];
        for r in 0..height {
            for c in 0..width {
                out[r * width + c] = rows.apply(r, |i| across[i * width + c]);
            }
        }
        Image::new(height, width, out)
    }

    /// This image averaged over `factor x factor` blocks; trailing rows and columns that do not
    /// fill a block are dropped (`rayemb_geom::Detector::cropped` then `rescaled` give the
    /// matching detector).
    ///
    /// ```
    /// use rayemb_image::Image;
    /// let img = Image::new(3, 3, (0..9).map(|v| v as f32).collect())?;
    /// assert_eq!(img.binned(2)?.data(), &[2.0]);
    /// assert!(img.binned(4).is_err());
    /// # Ok::<(), rayemb_image::ImageError>(())
    /// ```
    pub fn binned(&self, factor: usize) -> Result<Image, ImageError> {
        if factor == 0 {
            return Err(ImageError::InvalidParameter { what: "binning factor", reason: "0".into() });
        }
        let (h, w) = (self.height() / factor, self.width() / factor);
        if h == 0 || w == 0 {
            return Err(ImageError::OutOfBounds {
                what: "binning",
                reason: format!("{factor} x {factor} blocks do not fit a {} x {} image", self.height(), self.width()),
            });
        }
        if (h * factor, w * factor) == (self.height(), self.width()) {
            self.resampled(h, w)
        } else {
            self.cropped(0, 0, h * factor, w * factor)?.resampled(h, w)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn ramp(h: usize, w: usize) -> Image {
        Image::new(h, w, (0..h * w).map(|i| ((i % w) as f32) * 0.5 + (i / w) as f32 * 2.0).collect()).unwrap()
    }

    #[test]
    fn integer_factors_are_block_means() {
        let img = ramp(6, 9);
        let out = img.resampled(2, 3).unwrap();
        for r in 0..2 {
            for c in 0..3 {
                let mut s = 0.0;
                for y in 3 * r..3 * r + 3 {
                    for x in 3 * c..3 * c + 3 {
                        s += img.get(y, x);
                    }
                }
                assert!((out.get(r, c) - s / 9.0).abs() < 1e-5, "{r} {c}");
            }
        }
    }

    #[test]
    fn enlarging_interpolates_between_centres() {
        let img = Image::new(1, 2, vec![0.0, 4.0]).unwrap();
        // Output centres at input 0.25 - 0.5 -> clamped 0, 0.75 - 0.5 = 0.25, 0.75, 1.25 -> 1.
        assert_eq!(img.resampled(1, 4).unwrap().data(), &[0.0, 1.0, 3.0, 4.0]);
    }

    proptest! {
        /// Shrinking by any factor keeps the mean (area weights sum to one and cover the input
        /// once); by integer factors a linear ramp stays the same ramp.
        #[test]
        fn shrinking_keeps_the_mean(h in 2usize..40, w in 2usize..40, fh in 1usize..40, fw in 1usize..40) {
            let (oh, ow) = (fh.min(h), fw.min(w));
            let img = ramp(h, w);
            let out = img.resampled(oh, ow).unwrap();
            let mean = |i: &Image| i.data().iter().map(|v| *v as f64).sum::<f64>() / i.data().len() as f64;
            prop_assert!((mean(&img) - mean(&out)).abs() < 1e-3 * (1.0 + mean(&img).abs()));
            if h % oh != 0 || w % ow != 0 {
                return Ok(());
            }
            // The ramp's value at each output pixel is its value at the footprint's centre.
            for r in 0..oh {
                for c in 0..ow {
                    let (y, x) = ((r as f64 + 0.5) * h as f64 / oh as f64 - 0.5, (c as f64 + 0.5) * w as f64 / ow as f64 - 0.5);
                    let expected = x * 0.5 + y * 2.0;
                    prop_assert!((out.get(r, c) as f64 - expected).abs() < 1e-3 * (1.0 + expected.abs()));
                }
            }
        }
    }
}
