//! Preparing X-rays and DRRs for the encoder: resizing to its input size with the intrinsics kept
//! consistent, an optional log transform for raw intensity images, and normalisation.

use rayemb_geom::Detector;
use rayemb_image::Image;
use serde::{Deserialize, Serialize};

use crate::ensemble::ShiftEnsemble;
use crate::error::EmbedError;

/// How intensities are mapped to about `[0, 1]`.
///
/// ```
/// assert_eq!(rayemb_embed::Normalization::default(), rayemb_embed::Normalization::MinMax);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub enum Normalization {
    /// The minimum to 0 and the maximum to 1.
    #[default]
    MinMax,
    /// The `lo`-th percentile to 0 and the `hi`-th to 1 (0-100), clamped: robust to a few hot
    /// pixels or metal.
    Percentile {
        /// Lower percentile.
        lo: f32,
        /// Upper percentile.
        hi: f32,
    },
}

/// Image preparation for an encoder, and how the prepared image is embedded. The default suits
/// line-integral images (DRRs and the log-converted X-rays of `shared/eval-dev`): no log
/// transform, min-max normalisation, whole images, the default [`ShiftEnsemble`].
///
/// ```
/// use rayemb_image::Image;
/// use rayemb_embed::Preprocess;
/// use rayemb_geom::Detector;
/// let img = Image::new(4, 4, (0..16).map(|v| v as f32).collect())?;
/// let det = Detector::new(4, 4, 1000.0, 1.0, 1.0)?;
/// let (small, det2) = Preprocess::default().apply(&img, &det, 2)?;
/// assert_eq!((small.height(), det2.pixel_spacing()), (2, [2.0, 2.0]));
/// assert_eq!((small.min(), small.max()), (0.0, 1.0));
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Preprocess {
    /// Apply `-ln(I / max I)` first (for raw transmitted-intensity images).
    pub log_transform: bool,
    /// Intensity normalisation.
    pub normalization: Normalization,
    /// The pixel scale the encoder was trained at ([`TrainConfig::zoom`](crate::TrainConfig)):
    /// images are resized to `zoom` times the encoder's input size and embedded in windows of
    /// the input size ([`Encoder::embed_raw_windows`](crate::Encoder::embed_raw_windows)).
    /// Weights saved before the field existed read as 1 (whole images).
    #[serde(default = "whole_images")]
    pub zoom: usize,
    /// The shift ensemble templates and queries are embedded with
    /// ([`ShiftEnsemble`]; default 3 x 3 shifts of 4 px). Weights saved before the field existed
    /// read as the default.
    #[serde(default)]
    pub shift_ensemble: ShiftEnsemble,
}

fn whole_images() -> usize {
    1
}

impl Default for Preprocess {
    fn default() -> Self {
        Self {
            log_transform: false,
            normalization: Normalization::MinMax,
            zoom: 1,
            shift_ensemble: ShiftEnsemble::default(),
        }
    }
}

impl Preprocess {
    /// Sets [`Preprocess::zoom`] (default `1`).
    pub fn with_zoom(mut self, zoom: usize) -> Self {
        self.zoom = zoom;
        self
    }

    /// The side images are resized to for an encoder of input size `input_size`:
    /// `input_size · zoom`.
    ///
    /// ```
    /// assert_eq!(rayemb_embed::Preprocess::default().image_size(128), 128);
    /// ```
    pub fn image_size(&self, input_size: usize) -> usize {
        input_size * self.zoom.max(1)
    }

    /// Sets [`Preprocess::shift_ensemble`] (default `ShiftEnsemble::default()`).
    pub fn with_shift_ensemble(mut self, ensemble: ShiftEnsemble) -> Self {
        self.shift_ensemble = ensemble;
        self
    }

    /// Sets the log transform (default `false`).
    pub fn with_log_transform(mut self, on: bool) -> Self {
        self.log_transform = on;
        self
    }

    /// Sets the normalisation (default `Normalization::MinMax`).
    pub fn with_normalization(mut self, n: Normalization) -> Self {
        self.normalization = n;
        self
    }

    /// Applies the log transform, resamples `image` (taken by `detector`) to `size x size` with
    /// [`Image::resampled`] (area weights when shrinking, linear when enlarging) and normalises; returns
    /// the image and the detector rescaled to match, so poses and projections stay valid.
    ///
    /// See [`Preprocess`] for an example; a non-square image or NaN pixels are errors.
    pub fn apply(&self, image: &Image, detector: &Detector, size: usize) -> Result<(Image, Detector), EmbedError> {
        if image.height() != detector.height() || image.width() != detector.width() {
            return Err(EmbedError::Image {
                reason: format!(
                    "image is {} x {} but the detector has {} x {} pixels",
                    image.height(),
                    image.width(),
                    detector.height(),
                    detector.width()
                ),
            });
        }
        image.check_finite().map_err(|e| EmbedError::Image { reason: e.to_string() })?;
        if size == 0 {
            return Err(EmbedError::Image { reason: "target size is 0".into() });
        }
        let mut data = image.data().to_vec();
        if self.log_transform {
            let max = image.max();
            if max <= 0.0 {
                return Err(EmbedError::Image { reason: "log transform of an image without positive values".into() });
            }
            for v in &mut data {
                *v = -(v.max(max * 1e-6) / max).ln();
            }
        }
        let resized = Image::new(image.height(), image.width(), data)?.resampled(size, size)?;
        let normalized = normalize(resized.into_data(), self.normalization);
        let out = Image::new(size, size, normalized)?;
        Ok((out, detector.rescaled(size, size)?))
    }
}

fn normalize(mut v: Vec<f32>, n: Normalization) -> Vec<f32> {
    let (lo, hi) = match n {
        Normalization::MinMax => v.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), x| (a.min(*x), b.max(*x))),
        Normalization::Percentile { lo, hi } => {
            let mut s = v.clone();
            s.sort_by(f32::total_cmp);
            let at = |q: f32| s[((q.clamp(0.0, 100.0) / 100.0) * (s.len() - 1) as f32).round() as usize];
            (at(lo), at(hi))
        }
    };
    let range = hi - lo;
    for x in &mut v {
        *x = if range > 0.0 { ((*x - lo) / range).clamp(0.0, 1.0) } else { 0.0 };
    }
    v
}

/// The `size x size` window at `(row, col)` of a row-major square image of side `side`, min-max
/// normalised on its own as [`Image::normalized`] does a whole view: training windows and
/// inference windows alike. The window must lie inside the image (callers place it so).
pub(crate) fn window(
    image: &[f32],
    side: usize,
    (row, col): (usize, usize),
    size: usize,
) -> Result<Vec<f32>, EmbedError> {
    let data = (0..size).flat_map(|r| image[(row + r) * side + col..(row + r) * side + col + size].iter().copied());
    Ok(Image::new(size, size, data.collect())?.normalized().into_data())
}
