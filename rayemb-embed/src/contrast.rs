//! Local contrast: a second input channel that a smooth background changes little.
//!
//! Scatter adds a smooth fog to a C-arm's image and squeezes the bone's contrast under it by
//! `P / (P + S)`; the body beyond a CT's ends adds a smooth layer of tissue the templates lack.
//! Min-max normalisation cannot undo either (one scale for the whole view), and an encoder that
//! reads only intensities loses the landmarks under them. The local-contrast channel divides the
//! image's detail by its local spread, `(x - G x) / sqrt(G (x - G x)² + floor²)` for a Gaussian
//! `G`, so bone edges read about the same in the fog as beside it and a linear offset leaves no trace.
//! The encoder sees it beside the intensities ([`EncoderConfig::local_contrast`]), so absolute
//! density stays available where it helps.
//!
//! [`EncoderConfig::local_contrast`]: crate::EncoderConfig::local_contrast

use candle_core::{Device, Result, Tensor};
use serde::{Deserialize, Serialize};

/// The local-contrast channel's settings ([`EncoderConfig::local_contrast`](crate::EncoderConfig::local_contrast)).
///
/// ```
/// let c = rayemb_embed::LocalContrast::default();
/// assert_eq!((c.sigma_px, c.floor), (8.0, 0.005));
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LocalContrast {
    /// The Gaussian's sigma in input pixels (8 px of 128 over a 300 mm field: about 19 mm,
    /// below the 20-80 mm of a scatter kernel and above a cortex's width).
    pub sigma_px: f32,
    /// The spread below which detail is not amplified (intensities normalised to `[0, 1]`;
    /// below the training views' noise, so flat regions stay noise and not signal).
    pub floor: f32,
}

impl Default for LocalContrast {
    fn default() -> Self {
        Self { sigma_px: 8.0, floor: 0.005 }
    }
}

impl Eq for LocalContrast {}

impl LocalContrast {
    /// Checks that sigma and the floor are positive and finite.
    ///
    /// ```
    /// let bad = rayemb_embed::LocalContrast { sigma_px: 0.0, floor: 0.01 };
    /// assert!(bad.validate().is_err());
    /// ```
    pub fn validate(&self) -> std::result::Result<(), crate::EmbedError> {
        if !(self.sigma_px.is_finite() && self.sigma_px > 0.0 && self.floor.is_finite() && self.floor > 0.0) {
            return Err(crate::EmbedError::Config {
                reason: format!(
                    "local contrast sigma {} px and floor {} must be positive and finite",
                    self.sigma_px, self.floor
                ),
            });
        }
        Ok(())
    }

    /// The local contrast of `images` (`B x H x W`): the same shape, about zero mean and unit
    /// spread wherever there is detail above the floor.
    ///
    /// ```
    /// use candle_core::{Device, Tensor};
    /// use rayemb_embed::LocalContrast;
    /// // A step edge, once alone and once on a strong smooth ramp (a fog) with a tenth of the
    /// // contrast: the channel reads them alike.
    /// let n = 32;
    /// let edge = |r: usize, c: usize, gain: f32, ramp: f32| {
    ///     gain * f32::from(u8::from(c >= n / 2)) + ramp * (r + c) as f32 / (2 * n) as f32
    /// };
    /// let a: Vec<f32> = (0..n * n).map(|i| edge(i / n, i % n, 0.5, 0.0)).collect();
    /// let b: Vec<f32> = (0..n * n).map(|i| edge(i / n, i % n, 0.05, 0.5)).collect();
    /// let lc = LocalContrast { sigma_px: 4.0, floor: 0.001 };
    /// let at = |v: Vec<f32>| -> Vec<f32> {
    ///     let x = Tensor::from_vec(v, (1, n, n), &Device::Cpu).unwrap();
    ///     lc.apply(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap()
    /// };
    /// let (la, lb) = (at(a), at(b));
    /// let beside = n * n / 2 + n / 2; // the pixel right of the edge, mid-image
    /// assert!(la[beside] > 0.5 && (la[beside] - lb[beside]).abs() < 0.1 * la[beside]);
    /// ```
    pub fn apply(&self, images: &Tensor) -> Result<Tensor> {
        let (_, h, w) = images.dims3()?;
        let dev = images.device();
        let gh = gaussian_matrix(h, self.sigma_px, dev)?;
        let gw_t = gaussian_matrix(w, self.sigma_px, dev)?.t()?.contiguous()?;
        let blur = |x: &Tensor| -> Result<Tensor> { gh.broadcast_matmul(x)?.broadcast_matmul(&gw_t) };
        let detail = (images - blur(images)?)?;
        let spread = (blur(&detail.sqr()?)? + f64::from(self.floor * self.floor))?.sqrt()?;
        detail / spread
    }
}

/// The `n x n` matrix of a Gaussian blur along one axis, each row normalised over the pixels
/// inside the image (a normalised convolution: the border is not darkened by zero padding).
fn gaussian_matrix(n: usize, sigma: f32, device: &Device) -> Result<Tensor> {
    let radius = (3.0 * sigma).ceil() as isize;
    let mut m = vec![0f32; n * n];
    for i in 0..n {
        let row = &mut m[i * n..(i + 1) * n];
        let lo = (i as isize - radius).max(0) as usize;
        let hi = ((i as isize + radius) as usize).min(n - 1);
        for (j, v) in row.iter_mut().enumerate().take(hi + 1).skip(lo) {
            let d = (i as f32 - j as f32) / sigma;
            *v = (-0.5 * d * d).exp();
        }
        let s: f32 = row.iter().sum();
        row.iter_mut().for_each(|v| *v /= s);
    }
    Tensor::from_vec(m, (n, n), device)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn a_smooth_background_and_a_gain_leave_it_unchanged() {
        let (n, dev) = (48, Device::Cpu);
        let tex: Vec<f32> = (0..n * n).map(|i| ((i * 7919) % 97) as f32 / 97.0).collect();
        let fogged: Vec<f32> = tex
            .iter()
            .enumerate()
            .map(|(i, v)| 0.2 * v + 0.6 * ((i / n) as f32 / n as f32) + 0.3 * ((i % n) as f32 / n as f32).powi(2))
            .collect();
        let lc = LocalContrast { sigma_px: 6.0, floor: 1e-4 };
        let get = |v: &[f32]| -> Vec<f32> {
            let x = Tensor::from_vec(v.to_vec(), (1, n, n), &dev).unwrap();
            lc.apply(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap()
        };
        let (a, b) = (get(&tex), get(&fogged));
        // Correlation over the interior (the normalised blur is exact for linear trends; the
        // quadratic term and the border cost a little).
        let interior = |v: &[f32]| -> Vec<f32> {
            (12..n - 12).flat_map(|r| (12..n - 12).map(move |c| r * n + c)).map(|i| v[i]).collect()
        };
        let corr = |x: &[f32], y: &[f32]| {
            let (mx, my) = (x.iter().sum::<f32>() / x.len() as f32, y.iter().sum::<f32>() / y.len() as f32);
            let sxy: f32 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
            let sxx: f32 = x.iter().map(|a| (a - mx).powi(2)).sum();
            let syy: f32 = y.iter().map(|b| (b - my).powi(2)).sum();
            sxy / (sxx * syy).sqrt()
        };
        let local = corr(&interior(&a), &interior(&b));
        let plain = corr(&interior(&tex), &interior(&fogged));
        assert!(local > 0.97, "local contrast correlation {local}");
        assert!(plain < 0.6, "the plain intensities were already alike: {plain}");
        let a_std = (a.iter().map(|v| v * v).sum::<f32>() / a.len() as f32).sqrt();
        assert!(a_std > 0.5, "unit spread expected, got {a_std}");
    }

    #[test]
    fn a_flat_image_gives_zero_and_rows_are_normalised() {
        let dev = Device::Cpu;
        let x = Tensor::full(0.7f32, (2, 16, 20), &dev).unwrap();
        let y: Vec<f32> = LocalContrast::default().apply(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert!(y.iter().all(|v| v.abs() < 1e-3));
        let g: Vec<f32> = gaussian_matrix(10, 3.0, &dev).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        for r in g.chunks(10) {
            assert!((r.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        }
    }
}
