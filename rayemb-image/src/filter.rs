//! The one Gaussian filter: separable, edges clamped (the border pixel repeats), used for a
//! detector's blur, scatter kernels, unsharp masking and training augmentation.

use crate::image::Image;

/// `data` (row-major, `height` x `width`) convolved with a normalised Gaussian of `sigma` px,
/// truncated at 3 sigma; a `sigma` at or below 0.05 px (or not finite) returns the input.
///
/// ```
/// let spike: Vec<f32> = (0..49).map(|i| if i == 24 { 1.0 } else { 0.0 }).collect();
/// let b = rayemb_image::gaussian_blur(&spike, 7, 7, 1.0);
/// assert!((b.iter().sum::<f32>() - 1.0).abs() < 1e-5 && b[24] < 0.2 && b[24] > b[23]);
/// ```
pub fn gaussian_blur(data: &[f32], height: usize, width: usize, sigma: f32) -> Vec<f32> {
    if !(sigma > 0.05 && sigma.is_finite()) || data.len() != height * width || data.is_empty() {
        return data.to_vec();
    }
    let r = (3.0 * sigma).ceil() as isize;
    let k: Vec<f32> = (-r..=r).map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp()).collect();
    let s: f32 = k.iter().sum();
    let k: Vec<f32> = k.iter().map(|x| x / s).collect();
    let (h, w) = (height as isize, width as isize);
    let mut tmp = vec![0f32; data.len()];
    for y in 0..h {
        let row = &data[(y * w) as usize..((y + 1) * w) as usize];
        for x in 0..w {
            let mut acc = 0.0;
            for (t, kk) in k.iter().enumerate() {
                acc += kk * row[(x + t as isize - r).clamp(0, w - 1) as usize];
            }
            tmp[(y * w + x) as usize] = acc;
        }
    }
    let mut out = vec![0f32; data.len()];
    for y in 0..h {
        for (t, kk) in k.iter().enumerate() {
            let src = (y + t as isize - r).clamp(0, h - 1);
            let (o, s) = ((y * w) as usize, (src * w) as usize);
            for x in 0..width {
                out[o + x] += kk * tmp[s + x];
            }
        }
    }
    out
}

impl Image {
    /// The image blurred by a Gaussian of `sigma` px ([`gaussian_blur`]).
    ///
    /// ```
    /// use rayemb_image::Image;
    /// let flat = Image::new(4, 5, vec![0.7; 20])?;
    /// assert!(flat.gaussian_blurred(1.5).data().iter().all(|v| (v - 0.7).abs() < 1e-6));
    /// # Ok::<(), rayemb_image::ImageError>(())
    /// ```
    pub fn gaussian_blurred(&self, sigma: f32) -> Image {
        let data = gaussian_blur(self.data(), self.height(), self.width(), sigma);
        let mut out = self.clone();
        out.data_mut().copy_from_slice(&data);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blur_keeps_constants_and_mass() {
        let (h, w) = (9, 11);
        let flat = vec![0.7f32; h * w];
        assert!(gaussian_blur(&flat, h, w, 1.3).iter().all(|v| (v - 0.7).abs() < 1e-6));
        let mut spike = vec![0f32; h * w];
        spike[4 * w + 5] = 1.0;
        let b = gaussian_blur(&spike, h, w, 1.0);
        assert!((b.iter().sum::<f32>() - 1.0).abs() < 1e-4 && b[4 * w + 5] < 0.5 && b[4 * w + 6] > 0.05);
    }
}
