//! View augmentation (the paper's Sec. 4.3): random C-arm poses around a scene and image
//! degradations (bone contrast, gamma, blur, noise, inversion) of the rendered DRRs.

use nalgebra::{Point3, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rayemb_geom::CArmPose;
use rayemb_image::Image;
use serde::{Deserialize, Serialize};

use crate::error::EmbedError;

/// A range `[lo, hi]` sampled uniformly.
pub type Range = [f64; 2];

/// The distribution of query poses and image degradations. Defaults span the paper's template
/// range (±45° LAO/RAO, ±22.5° CRA/CAU) plus ±10° in-plane, 780-920 mm source distance and
/// ±30 mm isocentre shifts (±80 mm for a quarter of the views, which then leave the field of
/// view in part), bone contrast ×1-3, gamma 0.8-1.25, blur σ 0-1.2 px, noise σ 0.005-0.03.
///
/// ```
/// let a = rayemb_embed::Augmentation::default();
/// assert_eq!(a.bone_multiplier, [1.0, 3.0]);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Augmentation {
    /// LAO/RAO (radians).
    pub lao_rao: Range,
    /// CRA/CAU (radians).
    pub cra_cau: Range,
    /// In-plane rotation (radians).
    pub in_plane: Range,
    /// Source-to-isocentre distance (mm).
    pub distance: Range,
    /// Isocentre shift along each axis (mm).
    pub shift: f64,
    /// Fraction of views with the large shift.
    pub large_shift_fraction: f64,
    /// The large shift (mm).
    pub large_shift: f64,
    /// Bone-contrast multiplier `m`: a view is `soft + m bone` (see
    /// [`TrainingScene::with_contrast`](crate::TrainingScene::with_contrast) for what counts as bone).
    pub bone_multiplier: Range,
    /// Gamma on the normalised image.
    pub gamma: Range,
    /// Gaussian blur sigma (px at the training size).
    pub blur: Range,
    /// Additive Gaussian noise sigma (normalised units).
    pub noise: Range,
    /// Probability of inverting the image.
    pub invert: f64,
    /// Probability that a view is simulated physically instead (`rayemb_physics`: every effect
    /// drawn from `PhysicsRandomizer`'s default ranges, then read as the registration reads an
    /// X-ray); 0 by default, as the paper trains.
    #[serde(default)]
    pub physics: f64,
    /// Probability that a physically simulated view shows the body beyond the scan's ends
    /// ([`TrainingScene::physical_view`](crate::TrainingScene::physical_view)'s
    /// `body_extension`); 0 by default.
    #[serde(default)]
    pub body_extension: f64,
}

impl Default for Augmentation {
    fn default() -> Self {
        let deg = |d: f64| d.to_radians();
        Self {
            lao_rao: [deg(-45.0), deg(45.0)],
            cra_cau: [deg(-22.5), deg(22.5)],
            in_plane: [deg(-10.0), deg(10.0)],
            distance: [780.0, 920.0],
            shift: 30.0,
            large_shift_fraction: 0.25,
            large_shift: 80.0,
            bone_multiplier: [1.0, 3.0],
            gamma: [0.8, 1.25],
            blur: [0.0, 1.2],
            noise: [0.005, 0.03],
            invert: 0.0,
            physics: 0.0,
            body_extension: 0.0,
        }
    }
}

/// A draw from `r` (its low end when the range is empty).
pub(crate) fn uniform(rng: &mut ChaCha8Rng, r: Range) -> f64 {
    if r[1] > r[0] { rng.random_range(r[0]..r[1]) } else { r[0] }
}

/// A random query view around `isocenter` (CT world).
pub(crate) fn random_view(rng: &mut ChaCha8Rng, a: &Augmentation, isocenter: Point3<f64>) -> CArmPose {
    let shift = if rng.random::<f64>() < a.large_shift_fraction { a.large_shift } else { a.shift };
    let offset = Vector3::new(
        rng.random_range(-shift..=shift),
        rng.random_range(-shift..=shift),
        rng.random_range(-shift..=shift),
    );
    CArmPose::new(
        uniform(rng, a.lao_rao),
        uniform(rng, a.cra_cau),
        uniform(rng, a.in_plane),
        uniform(rng, a.distance),
        isocenter + offset,
    )
}

/// Min-max normalisation, gamma, blur, noise and inversion of a rendered DRR.
pub(crate) fn degrade(img: &Image, rng: &mut ChaCha8Rng, a: &Augmentation) -> Result<Vec<f32>, EmbedError> {
    let (h, w) = (img.height(), img.width());
    let norm = img.normalized();
    let sigma = uniform(rng, a.blur) as f32;
    let mut v = if sigma > 0.05 { rayemb_image::gaussian_blur(norm.data(), h, w, sigma) } else { norm.data().to_vec() };
    let gamma = uniform(rng, a.gamma) as f32;
    let noise = uniform(rng, a.noise) as f32;
    let invert = rng.random::<f64>() < a.invert;
    for x in &mut v {
        let g = x.max(0.0).powf(gamma);
        // Box-Muller noise; one draw per pixel.
        let (u1, u2): (f32, f32) = (rng.random::<f32>().max(1e-12), rng.random::<f32>());
        let n = (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos();
        let y = g + noise * n;
        *x = if invert { 1.0 - y } else { y };
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn views_stay_in_their_ranges() {
        let a = Augmentation::default();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let iso = Point3::new(10.0, -20.0, 5.0);
        for _ in 0..200 {
            let v = random_view(&mut rng, &a, iso);
            let cam = v.world_to_camera();
            // The isocentre stays within the large shift of the view's axis point at its distance.
            let c = cam.apply(&iso);
            assert!(c.x.abs() <= 80.0 * 3f64.sqrt() + 1e-9 && c.y.abs() <= 80.0 * 3f64.sqrt() + 1e-9, "{c}");
            assert!(c.z > 780.0 - 150.0 && c.z < 920.0 + 150.0, "{c}");
        }
    }

    #[test]
    fn degradation_is_deterministic_per_seed_and_inverts() {
        let img = Image::new(8, 8, (0..64).map(|i| i as f32).collect()).unwrap_or_else(|e| panic!("{e}"));
        let a = Augmentation { noise: [0.0, 0.0], blur: [0.0, 0.0], gamma: [1.0, 1.0], ..Augmentation::default() };
        let run = |seed: u64, a: &Augmentation| {
            degrade(&img, &mut ChaCha8Rng::seed_from_u64(seed), a).unwrap_or_else(|e| panic!("{e}"))
        };
        let plain = run(1, &a);
        assert_eq!(plain, run(1, &a));
        assert!((plain[0] - 0.0).abs() < 1e-6 && (plain[63] - 1.0).abs() < 1e-6, "min-max normalised");
        let inverted = run(1, &Augmentation { invert: 1.0, ..a });
        assert!(plain.iter().zip(&inverted).all(|(p, q)| (p + q - 1.0).abs() < 1e-6));
        let noisy = Augmentation { noise: [0.05, 0.05], ..a };
        assert_eq!(run(4, &noisy), run(4, &noisy));
        assert_ne!(run(4, &noisy), run(5, &noisy));
    }
}
