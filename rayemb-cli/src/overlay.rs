//! `--overlay`: the X-ray with the registered DRR's bone outline and the landmarks over it.

use std::path::Path;

use rayemb::drr::{Renderer, Siddon};
use rayemb::geom::Camera;
use rayemb::xray::WorkingXray;
use rayemb::{Registration, RegistrationResult, Xray};

/// Bone thicker than this (mm along the ray) counts as bone in the outline.
const BONE_MM: f32 = 3.0;

/// Writes an RGB PNG at the X-ray's own resolution: its line integrals in grey (bone bright),
/// the outline of the CT's bone projected at the found pose in green, and the landmarks as
/// small crosses, PnP inliers in red and the rest in yellow. Written whole or not at all.
pub fn write(
    path: &Path,
    registration: &Registration,
    xray: &Xray,
    result: &RegistrationResult,
) -> Result<(), Box<dyn std::error::Error>> {
    let (h, w) = (xray.image().height(), xray.image().width());
    // A working size of the X-ray's long side keeps its pixels: the conversion to line
    // integrals and the field of view's fill only.
    let full = WorkingXray::new(xray, registration.detector(), h.max(w))?;
    // The DRR of the bone fraction is the bone's thickness along each ray (mm).
    let drr =
        Siddon::default().render(registration.bone_fraction(), &Camera::new(full.detector, result.estimate.pose))?;
    let grey = full.image.normalized();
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
    // Crosses a 256th of the long side in arm length, so they show at any resolution.
    let arm = (h.max(w) / 256).max(1) as i64;
    for (i, l) in result.landmarks.iter().enumerate() {
        let inlier = result.estimate.pnp.weights.get(i).is_some_and(|w| *w > 0.0);
        let colour = if inlier { image::Rgb([230, 40, 40]) } else { image::Rgb([240, 210, 40]) };
        let (u, v) = (l.pixel.x.floor() as i64, l.pixel.y.floor() as i64);
        for d in -arm..=arm {
            for (x, y) in [(u + d, v), (u, v + d)] {
                if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
                    rgb.put_pixel(x as u32, y as u32, colour);
                }
            }
        }
    }
    // Written whole or not at all, as every file rayemb writes.
    rayemb::image::write_atomically(path, "overlay path", |tmp| {
        Ok(rgb.save_with_format(tmp, image::ImageFormat::Png)?)
    })?;
    Ok(())
}
