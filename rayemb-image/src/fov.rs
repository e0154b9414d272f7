//! The field of view: which pixels of an X-ray saw the patient (a circular image intensifier, a
//! collimated border, or a mask image).

use serde::{Deserialize, Serialize};

use crate::error::ImageError;
use crate::image::Image;

/// A circle in the pixel frame (`u` right, `v` down, pixel `(r, c)` covering `u in [c, c + 1)`,
/// `v in [r, r + 1)`), in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Circle {
    /// Centre, `u` (px).
    pub u: f64,
    /// Centre, `v` (px).
    pub v: f64,
    /// Radius (px).
    pub radius: f64,
}

/// The part of an X-ray that saw the patient: the intersection of a border crop, a circle and a
/// mask image, each optional. Pixels outside take no part in landmark detection (no landmark is
/// found there) nor in the refinement's NCC. Default: the whole image.
///
/// ```
/// use rayemb_image::FieldOfView;
/// let fov = FieldOfView::circle(8.0, 8.0, 6.0).with_border(1);
/// let w = fov.weights(16, 16)?;
/// assert_eq!((w.get(8, 8), w.get(0, 8), w.get(1, 1)), (1.0, 0.0, 0.0));
/// assert!(FieldOfView::default().is_full());
/// # Ok::<(), rayemb_image::ImageError>(())
/// ```
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FieldOfView {
    /// Pixels cut off each edge (collimator blades, a detector's dead border). Default `0`.
    pub border_px: usize,
    /// The image intensifier's or collimator's circle. Default `None`.
    pub circle: Option<Circle>,
    /// A mask of the image's size: values in `[0, 1]`, 0 outside, 1 inside (fractions: partly
    /// covered pixels). Default `None`.
    pub mask: Option<Image>,
}

/// Sub-samples per pixel side where a pixel straddles the circle's edge.
const EDGE_SAMPLES: usize = 4;

impl FieldOfView {
    /// The whole image.
    pub fn full() -> Self {
        Self::default()
    }

    /// The disc of `radius` px about `(u, v)` (pixel frame).
    ///
    /// See [`FieldOfView`] for an example.
    pub fn circle(u: f64, v: f64, radius: f64) -> Self {
        Self::default().with_circle(Some(Circle { u, v, radius }))
    }

    /// Sets [`border_px`](Self::border_px) (default `0`).
    pub fn with_border(mut self, border_px: usize) -> Self {
        self.border_px = border_px;
        self
    }

    /// Sets [`circle`](Self::circle) (default `None`).
    pub fn with_circle(mut self, circle: Option<Circle>) -> Self {
        self.circle = circle;
        self
    }

    /// Sets [`mask`](Self::mask) (default `None`).
    pub fn with_mask(mut self, mask: Option<Image>) -> Self {
        self.mask = mask;
        self
    }

    /// Whether every pixel is inside (nothing set).
    pub fn is_full(&self) -> bool {
        self.border_px == 0 && self.circle.is_none() && self.mask.is_none()
    }

    /// The field of view of an image of `height` x `width` pixels as weights in `[0, 1]`: the
    /// fraction of each pixel inside (pixels on the circle's edge get their covered fraction).
    ///
    /// Errors: a mask of another size or with values outside `[0, 1]`, a circle that is not
    /// finite or has no positive radius, and a field of view with no pixel inside.
    ///
    /// See [`FieldOfView`] for an example.
    pub fn weights(&self, height: usize, width: usize) -> Result<Image, ImageError> {
        let mut w = Image::new(height, width, vec![1.0; height.saturating_mul(width)])?;
        if let Some(mask) = &self.mask {
            check_weights(mask, height, width)?;
            w.data_mut().copy_from_slice(mask.data());
        }
        let b = self.border_px;
        for r in 0..height {
            for c in 0..width {
                if r < b || c < b || r + b >= height || c + b >= width {
                    w.data_mut()[r * width + c] = 0.0;
                }
            }
        }
        if let Some(circle) = self.circle {
            if !(circle.u.is_finite() && circle.v.is_finite() && circle.radius.is_finite() && circle.radius > 0.0) {
                return Err(ImageError::InvalidParameter {
                    what: "field-of-view circle",
                    reason: format!("centre ({}, {}) px, radius {} px", circle.u, circle.v, circle.radius),
                });
            }
            for r in 0..height {
                for c in 0..width {
                    let cover = disc_coverage(&circle, r, c);
                    w.data_mut()[r * width + c] *= cover;
                }
            }
        }
        if !w.data().iter().any(|v| *v >= 0.5) {
            return Err(ImageError::EmptyFieldOfView);
        }
        Ok(w)
    }
}

/// The fraction of pixel `(r, c)` inside the disc: exact 0 or 1 away from its edge, sampled on
/// a 4 x 4 grid where the edge crosses the pixel.
fn disc_coverage(circle: &Circle, r: usize, c: usize) -> f32 {
    let (du, dv) = (c as f64 + 0.5 - circle.u, r as f64 + 0.5 - circle.v);
    let d = (du * du + dv * dv).sqrt();
    // A pixel's half diagonal is 0.71 px.
    if d + 0.71 <= circle.radius {
        return 1.0;
    }
    if d - 0.71 >= circle.radius {
        return 0.0;
    }
    let n = EDGE_SAMPLES;
    let r2 = circle.radius * circle.radius;
    let mut inside = 0usize;
    for i in 0..n {
        for j in 0..n {
            let u = c as f64 + (j as f64 + 0.5) / n as f64 - circle.u;
            let v = r as f64 + (i as f64 + 0.5) / n as f64 - circle.v;
            if u * u + v * v <= r2 {
                inside += 1;
            }
        }
    }
    inside as f32 / (n * n) as f32
}

/// Checks that `weights` is an image of `height` x `width` with values in `[0, 1]`.
pub(crate) fn check_weights(weights: &Image, height: usize, width: usize) -> Result<(), ImageError> {
    if weights.height() != height || weights.width() != width {
        return Err(ImageError::FieldOfViewSize {
            expected: [height, width],
            got: [weights.height(), weights.width()],
        });
    }
    if let Some(index) = weights.data().iter().position(|v| !(0.0..=1.0).contains(v)) {
        return Err(ImageError::FieldOfViewValue { index, value: weights.data()[index] });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_disc_covers_its_area() {
        let (h, w) = (64, 64);
        let fov = FieldOfView::circle(32.0, 30.5, 20.0).weights(h, w).unwrap();
        let area: f64 = fov.data().iter().map(|v| f64::from(*v)).sum();
        let exact = std::f64::consts::PI * 400.0;
        assert!((area - exact).abs() / exact < 0.005, "{area} vs {exact}");
        assert_eq!(fov.get(30, 32), 1.0);
        assert_eq!(fov.get(0, 0), 0.0);
        // Every weight in [0, 1], fractions only on the edge.
        assert!(fov.data().iter().all(|v| (0.0..=1.0).contains(v)));
        assert!(fov.data().iter().any(|v| *v > 0.0 && *v < 1.0));
    }

    #[test]
    fn parts_intersect_and_bad_parts_are_errors() {
        let mask = Image::new(4, 4, (0..16).map(|i| if i % 4 < 2 { 1.0 } else { 0.0 }).collect()).unwrap();
        let fov = FieldOfView::full().with_mask(Some(mask.clone())).with_border(1);
        let w = fov.weights(4, 4).unwrap();
        assert_eq!(w.data(), &[0., 0., 0., 0., 0., 1., 0., 0., 0., 1., 0., 0., 0., 0., 0., 0.]);
        assert!(matches!(fov.weights(5, 4), Err(ImageError::FieldOfViewSize { .. })));
        let bad = Image::new(4, 4, vec![2.0; 16]).unwrap();
        assert!(matches!(
            FieldOfView::full().with_mask(Some(bad)).weights(4, 4),
            Err(ImageError::FieldOfViewValue { .. })
        ));
        assert!(matches!(FieldOfView::full().with_border(2).weights(4, 4), Err(ImageError::EmptyFieldOfView)));
        assert!(FieldOfView::circle(2.0, 2.0, f64::NAN).weights(4, 4).is_err());
        assert!(FieldOfView::circle(2.0, 2.0, 0.0).weights(4, 4).is_err());
        assert!(FieldOfView::full().weights(3, 3).unwrap().data().iter().all(|v| *v == 1.0));
    }
}
