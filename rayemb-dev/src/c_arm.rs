//! A line-integral image made into what a C-arm delivers: more pixels, raw detector counts with
//! photon noise, a circular collimator with no photons outside it. Issue 19's benchmark of the
//! X-ray input path uses it on every eval-dev view.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayemb::image::{FieldOfView, Image};

use crate::DevError;

/// How [`simulate`] degrades an image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CArmStyle {
    /// Side of the square output in pixels (the input is interpolated bilinearly to it).
    pub size: usize,
    /// Counts of an unattenuated pixel: `I = photons * exp(-x)`.
    pub photons: f32,
    /// The collimator's radius as a fraction of the side (centred).
    pub collimator_radius: f64,
    /// Seed of the noise.
    pub seed: u64,
}

impl Default for CArmStyle {
    /// 1536 px, 30,000 counts in air (a 16-bit detector with headroom), a circle of 0.49 of the
    /// side, seed 0.
    fn default() -> Self {
        Self { size: 1536, photons: 30_000.0, collimator_radius: 0.49, seed: 0 }
    }
}

/// The C-arm version of `lines` (line integrals): returns the raw counts (`0` outside the
/// collimator, Gaussian-approximated Poisson noise `N(I, I)` inside, clamped to `[0, 65535]` and
/// rounded like a 16-bit detector) and the collimator as a [`FieldOfView`] in the output's pixels.
pub fn simulate(lines: &Image, style: &CArmStyle) -> Result<(Image, FieldOfView), DevError> {
    let n = style.size;
    let positive = |x: f64| x.is_finite() && x > 0.0;
    if n == 0 || !positive(f64::from(style.photons)) || !positive(style.collimator_radius) {
        return Err(format!("bad C-arm style {style:?}").into());
    }
    let centre = n as f64 / 2.0;
    let fov = FieldOfView::circle(centre, centre, style.collimator_radius * n as f64);
    let inside = fov.weights(n, n)?;
    let (h, w) = (lines.height(), lines.width());
    let mut rng = ChaCha8Rng::seed_from_u64(style.seed);
    let mut out = vec![0f32; n * n];
    for (i, (o, inside)) in out.iter_mut().zip(inside.data()).enumerate() {
        // Draw for every pixel so that the noise of a pixel does not depend on the collimator.
        let z = standard_normal(&mut rng);
        if *inside < 0.5 {
            continue;
        }
        let (r, c) = (i / n, i % n);
        // Pixel centres of the output in the input's pixel frame (pixel r covers [r, r+1)).
        let y = (r as f64 + 0.5) * h as f64 / n as f64 - 0.5;
        let x = (c as f64 + 0.5) * w as f64 / n as f64 - 0.5;
        let mean = style.photons * (-bilinear(lines, y, x)).exp();
        *o = (mean + mean.sqrt() * z).round().clamp(0.0, 65535.0);
    }
    Ok((Image::new(n, n, out)?, fov))
}

/// Bilinear interpolation at pixel-centre coordinates `(y, x)`, clamped at the borders.
fn bilinear(img: &Image, y: f64, x: f64) -> f32 {
    let (h, w) = (img.height(), img.width());
    let y = y.clamp(0.0, (h - 1) as f64);
    let x = x.clamp(0.0, (w - 1) as f64);
    let (r0, c0) = (y.floor() as usize, x.floor() as usize);
    let (r1, c1) = ((r0 + 1).min(h - 1), (c0 + 1).min(w - 1));
    let (fy, fx) = ((y - r0 as f64) as f32, (x - c0 as f64) as f32);
    let top = img.get(r0, c0) * (1.0 - fx) + img.get(r0, c1) * fx;
    let bottom = img.get(r1, c0) * (1.0 - fx) + img.get(r1, c1) * fx;
    top * (1.0 - fy) + bottom * fy
}

/// A standard normal draw (Box-Muller).
fn standard_normal(rng: &mut ChaCha8Rng) -> f32 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random();
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_follow_the_line_integrals_inside_and_vanish_outside() {
        // Left half air (x = 0), right half x = 3.
        let lines = Image::new(8, 8, (0..64).map(|i| if i % 8 < 4 { 0.0 } else { 3.0 }).collect()).unwrap();
        let style = CArmStyle { size: 64, photons: 10_000.0, collimator_radius: 0.45, seed: 3 };
        let (raw, fov) = simulate(&lines, &style).unwrap();
        let inside = fov.weights(64, 64).unwrap();
        assert_eq!(raw.get(0, 0), 0.0);
        assert!(inside.get(0, 0) < 0.5);
        let air = raw.get(32, 8);
        assert!((air - 10_000.0).abs() < 500.0, "{air}");
        // -ln(I / I0) gives the line integral back within the noise.
        let x = -(raw.get(32, 56) / 10_000.0).ln();
        assert!((x - 3.0).abs() < 0.15, "{x}");
        // Deterministic for a seed, different for another.
        assert_eq!(simulate(&lines, &style).unwrap().0, raw);
        assert_ne!(simulate(&lines, &CArmStyle { seed: 4, ..style }).unwrap().0, raw);
    }
}
