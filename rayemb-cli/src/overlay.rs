//! `--overlay`: the X-ray with the registered DRR's bone outline and the landmarks over it.

use std::path::Path;

use rayemb::drr::{Renderer, Siddon};
use rayemb::geom::Camera;
use rayemb::{Registration, RegistrationResult, Xray};

/// Bone thicker than this (mm along the ray) counts as bone in the outline.
const BONE_MM: f32 = 3.0;

/// Writes an RGB PNG at the working resolution: the X-ray's line integrals in grey (bone
/// bright), the outline of the CT's bone projected at the found pose in green, and the
/// landmarks, PnP inliers in red and the rest in yellow. Written whole or not at all.
pub fn write(
    path: &Path,
    registration: &Registration,
    xray: &Xray,
    result: &RegistrationResult,
) -> Result<(), Box<dyn std::error::Error>> {
    let working = registration.working_xray(xray)?;
    let (h, w) = (working.detector.height(), working.detector.width());
    // The DRR of the bone fraction is the bone's thickness along each ray (mm).
    let drr = Siddon::default().render(registration.bone_fraction(), &Camera::new(working.detector, result.pose))?;
    let grey = working.image.normalized();
    let mut rgb = image::RgbImage::new(w as u32, h as u32);
    for r in 0..h {
        for c in 0..w {
            let g = (grey.get(r, c) * 255.0).round() as u8;
            rgb.put_pixel(c as u32, r as u32, image::Rgb([g, g, g]));
        }
    }
    let is_bone = |r: usize, c: usize| drr.get(r, c) > BONE_MM;
    for r in 1..h.saturating_sub(1) {
        for c in 1..w.saturating_sub(1) {
            let b = is_bone(r, c);
            if b != is_bone(r - 1, c) || b != is_bone(r + 1, c) || b != is_bone(r, c - 1) || b != is_bone(r, c + 1) {
                rgb.put_pixel(c as u32, r as u32, image::Rgb([40, 220, 60]));
            }
        }
    }
    // Landmarks are reported in the X-ray's own pixels; the overlay is at the working size.
    let (sx, sy) = (w as f64 / xray.image().width() as f64, h as f64 / xray.image().height() as f64);
    for (i, l) in result.landmarks.iter().enumerate() {
        let inlier = result.pnp.weights.get(i).is_some_and(|w| *w > 0.0);
        let colour = if inlier { image::Rgb([230, 40, 40]) } else { image::Rgb([240, 210, 40]) };
        let (u, v) = (l.pixel.x * sx, l.pixel.y * sy);
        if u >= 0.0 && v >= 0.0 && (u as usize) < w && (v as usize) < h {
            rgb.put_pixel(u as u32, v as u32, colour);
        }
    }
    // Written whole or not at all, as every file rayemb writes.
    rayemb::image::write_atomically(path, "overlay path", |tmp| {
        Ok(rgb.save_with_format(tmp, image::ImageFormat::Png)?)
    })?;
    Ok(())
}
