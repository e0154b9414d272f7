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

/// What an encoder is shown outside the field of view: the convention it was trained with,
/// kept in its weights (`EncoderConfig::outside_fov` of `rayemb-embed`) so that registration
/// fills a collimated X-ray the way training filled its views.
///
/// ```
/// use rayemb_image::{Image, OutsideFov};
/// let fov = Image::new(1, 4, vec![0.0, 1.0, 1.0, 0.0])?;
/// let mut flat = Image::new(1, 4, vec![9.0, 2.0, 3.0, 9.0])?;
/// OutsideFov::Lowest.fill(&mut flat, &fov)?;
/// assert_eq!(flat.data(), &[2.0, 2.0, 3.0, 2.0]);
/// let mut near = Image::new(1, 4, vec![9.0, 2.0, 3.0, 9.0])?;
/// OutsideFov::Nearest.fill(&mut near, &fov)?;
/// assert_eq!(near.data(), &[2.0, 2.0, 3.0, 3.0]);
/// # Ok::<(), rayemb_image::ImageError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum OutsideFov {
    /// A flat plateau at the lowest value inside (0 once min-max normalised): what every encoder
    /// trained before this field existed saw. An encoder can read the plateau's edge as the
    /// body's outline, which draws the landmarks of a collimated view toward its middle.
    #[default]
    Lowest,
    /// Each pixel outside takes the value of the nearest pixel inside
    /// ([`fill_outside_nearest`]), so the image runs on past the collimator's edge.
    Nearest,
}

impl OutsideFov {
    /// Fills the pixels of `image` outside the field of view (`weights` below 0.5). Errors:
    /// `weights` of another size or with values outside `[0, 1]`, or no pixel inside.
    pub fn fill(self, image: &mut Image, weights: &Image) -> Result<(), ImageError> {
        match self {
            Self::Nearest => fill_outside_nearest(image, weights),
            Self::Lowest => {
                check_weights(weights, image.height(), image.width())?;
                let low = image
                    .data()
                    .iter()
                    .zip(weights.data())
                    .filter(|(_, w)| **w >= 0.5)
                    .map(|(v, _)| *v)
                    .fold(f32::INFINITY, f32::min);
                if !low.is_finite() {
                    return Err(ImageError::EmptyFieldOfView);
                }
                for (v, w) in image.data_mut().iter_mut().zip(weights.data()) {
                    if *w < 0.5 {
                        *v = low;
                    }
                }
                Ok(())
            }
        }
    }
}

/// Gives every pixel of `image` outside the field of view (`weights` below 0.5, as
/// [`FieldOfView::weights`] makes them) the value of the nearest pixel inside, nearest in steps
/// between 4-neighbours (a breadth-first search from every pixel inside at once, in row-major
/// order, so ties go the same way every time): the image then runs on past the collimator's
/// edge instead of stopping at a flat plateau that an encoder can take for the body's outline.
/// Errors: `weights` of another size or with values outside `[0, 1]`, or no pixel inside.
///
/// ```
/// use rayemb_image::{Image, fill_outside_nearest};
/// let mut img = Image::new(1, 5, vec![9.0, 1.0, 2.0, 3.0, 9.0])?;
/// let fov = Image::new(1, 5, vec![0.0, 1.0, 1.0, 1.0, 0.0])?;
/// fill_outside_nearest(&mut img, &fov)?;
/// assert_eq!(img.data(), &[1.0, 1.0, 2.0, 3.0, 3.0]);
/// # Ok::<(), rayemb_image::ImageError>(())
/// ```
pub fn fill_outside_nearest(image: &mut Image, weights: &Image) -> Result<(), ImageError> {
    let (h, w) = (image.height(), image.width());
    check_weights(weights, h, w)?;
    // The pixel inside whose value each pixel takes (none yet: usize::MAX).
    let mut source = vec![usize::MAX; h * w];
    let mut queue = std::collections::VecDeque::new();
    for (i, v) in weights.data().iter().enumerate() {
        if *v >= 0.5 {
            source[i] = i;
            queue.push_back(i);
        }
    }
    if queue.is_empty() {
        return Err(ImageError::EmptyFieldOfView);
    }
    while let Some(i) = queue.pop_front() {
        let (r, c) = (i / w, i % w);
        let neighbours =
            [(r > 0).then(|| i - w), (r + 1 < h).then(|| i + w), (c > 0).then(|| i - 1), (c + 1 < w).then(|| i + 1)];
        for j in neighbours.into_iter().flatten() {
            if source[j] == usize::MAX {
                source[j] = source[i];
                queue.push_back(j);
            }
        }
    }
    let data = image.data_mut();
    for (i, s) in source.into_iter().enumerate() {
        data[i] = data[s];
    }
    Ok(())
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

    /// Outside a square of 4 x 4 pixels inside a 10 x 10 image: each pixel takes the value of
    /// the pixel of the square nearest it (straight out from an edge, the corner's beyond a
    /// corner), the pixels inside keep theirs, and bad weights are refused.
    #[test]
    fn the_pixels_outside_take_the_nearest_value_inside() {
        let (h, w) = (10, 10);
        let values: Vec<f32> = (0..h * w).map(|i| i as f32).collect();
        let inside = |r: usize, c: usize| (3..7).contains(&r) && (3..7).contains(&c);
        let fov: Vec<f32> = (0..h * w).map(|i| if inside(i / w, i % w) { 1.0 } else { 0.0 }).collect();
        let fov = Image::new(h, w, fov).unwrap();
        let mut img = Image::new(h, w, values.clone()).unwrap();
        fill_outside_nearest(&mut img, &fov).unwrap();
        for r in 0..h {
            for c in 0..w {
                let (nr, nc) = (r.clamp(3, 6), c.clamp(3, 6));
                assert_eq!(img.get(r, c), values[nr * w + nc], "pixel ({r}, {c})");
            }
        }
        let wrong_size = Image::new(h, w + 1, vec![1.0; h * (w + 1)]).unwrap();
        assert!(fill_outside_nearest(&mut img, &wrong_size).is_err());
        let none_inside = Image::new(h, w, vec![0.2; h * w]).unwrap();
        assert!(matches!(fill_outside_nearest(&mut img, &none_inside), Err(ImageError::EmptyFieldOfView)));
        let out_of_range = Image::new(h, w, vec![2.0; h * w]).unwrap();
        assert!(fill_outside_nearest(&mut img, &out_of_range).is_err());
    }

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
