//! The image type: single-channel f32 pixels, row-major, row 0 at the top.

use crate::error::ImageError;

/// A `height` x `width` f32 image (a DRR or an X-ray), row-major with row 0 at the top: pixel
/// `(r, c)` is `data[r * width + c]` and covers `u in [c, c + 1)`, `v in [r, r + 1)` (the pixel
/// frame of `rayemb_geom`'s crate docs).
///
/// ```
/// use rayemb_image::Image;
/// let img = Image::new(2, 3, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0])?;
/// assert_eq!(img.get(1, 0), 3.0);
/// assert_eq!(img.max(), 5.0);
/// # Ok::<(), rayemb_image::ImageError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    height: usize,
    width: usize,
    data: Vec<f32>,
}

impl Image {
    /// An image from row-major data; an error if a dimension is zero or the length does not
    /// match.
    ///
    /// ```
    /// assert!(rayemb_image::Image::new(0, 3, vec![]).is_err());
    /// assert!(rayemb_image::Image::new(2, 2, vec![0.0; 3]).is_err());
    /// ```
    pub fn new(height: usize, width: usize, data: Vec<f32>) -> Result<Self, ImageError> {
        if height == 0 || width == 0 {
            return Err(ImageError::Empty { height, width });
        }
        let expected = height.saturating_mul(width);
        if data.len() != expected {
            return Err(ImageError::DataLength { height, width, expected, got: data.len() });
        }
        Ok(Self { height, width, data })
    }

    /// An all-zero image.
    pub fn zeros(height: usize, width: usize) -> Result<Self, ImageError> {
        Self::new(height, width, vec![0.0; height.saturating_mul(width)])
    }

    /// Rows.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Columns.
    pub fn width(&self) -> usize {
        self.width
    }

    /// The pixels, row-major.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// Mutable pixels, row-major.
    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    /// Consumes the image, returning its pixels.
    pub fn into_data(self) -> Vec<f32> {
        self.data
    }

    /// Pixel `(row, col)`; panics when out of range, like slice indexing.
    #[inline]
    pub fn get(&self, row: usize, col: usize) -> f32 {
        self.data[row * self.width + col]
    }

    /// The largest pixel, ignoring NaN.
    pub fn max(&self) -> f32 {
        self.data.iter().copied().fold(f32::NEG_INFINITY, f32::max)
    }

    /// The smallest pixel, ignoring NaN.
    pub fn min(&self) -> f32 {
        self.data.iter().copied().fold(f32::INFINITY, f32::min)
    }

    /// Checks that every pixel is finite; the error names the first one that is not.
    ///
    /// ```
    /// let err = rayemb_image::Image::new(2, 2, vec![0.0, 0.0, f32::NAN, 0.0])?.check_finite().unwrap_err();
    /// assert_eq!(err.to_string(), "image contains a non-finite value at pixel 2 (row 1, column 0)");
    /// # Ok::<(), rayemb_image::ImageError>(())
    /// ```
    pub fn check_finite(&self) -> Result<(), ImageError> {
        match self.data.iter().position(|v| !v.is_finite()) {
            Some(index) => Err(ImageError::NonFinite { index, row: index / self.width, col: index % self.width }),
            None => Ok(()),
        }
    }

    /// The image min-max normalised to `[0, 1]` (all zeros when constant).
    ///
    /// ```
    /// let n = rayemb_image::Image::new(1, 3, vec![2.0, 3.0, 4.0])?.normalized();
    /// assert_eq!(n.data(), &[0.0, 0.5, 1.0]);
    /// # Ok::<(), rayemb_image::ImageError>(())
    /// ```
    pub fn normalized(&self) -> Image {
        let (lo, hi) = (self.min(), self.max());
        let range = hi - lo;
        let data = self.data.iter().map(|v| if range > 0.0 { (v - lo) / range } else { 0.0 }).collect();
        Image { height: self.height, width: self.width, data }
    }

    /// The `height x width` window whose top-left pixel is `(row, col)`; it must lie inside the
    /// image. Pair it with `rayemb_geom::Detector::cropped` for the window's detector.
    ///
    /// ```
    /// let img = rayemb_image::Image::new(2, 3, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0])?;
    /// assert_eq!(img.cropped(0, 1, 2, 2)?.data(), &[1.0, 2.0, 4.0, 5.0]);
    /// assert!(img.cropped(1, 0, 2, 2).is_err());
    /// # Ok::<(), rayemb_image::ImageError>(())
    /// ```
    pub fn cropped(&self, row: usize, col: usize, height: usize, width: usize) -> Result<Image, ImageError> {
        if height == 0 || width == 0 {
            return Err(ImageError::Empty { height, width });
        }
        let (bottom, right) = (row.saturating_add(height), col.saturating_add(width));
        if bottom > self.height || right > self.width {
            return Err(ImageError::OutOfBounds {
                what: "crop",
                reason: format!(
                    "rows {row}..{bottom}, columns {col}..{right} of a {} x {} image",
                    self.height, self.width
                ),
            });
        }
        let mut data = Vec::with_capacity(height * width);
        for r in row..bottom {
            data.extend_from_slice(&self.data[r * self.width + col..r * self.width + right]);
        }
        Image::new(height, width, data)
    }
}
