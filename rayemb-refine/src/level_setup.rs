//! What a level fits at the pose it starts from, before its first iteration: the X-ray's contrast
//! onto the DRR ([`match_contrast`]) and the pixels its similarity leaves out, those the CT
//! cannot explain ([`reject_outliers`]) and those beyond the scanned range ([`within_scan`]).
//! Why each is worth it is on its setting: [`Level::with_intensity_matching`],
//! [`OutlierRejection`], [`RefineConfig::with_scan_coverage`].
//!
//! [`Level::with_intensity_matching`]: crate::Level::with_intensity_matching
//! [`RefineConfig::with_scan_coverage`]: crate::RefineConfig::with_scan_coverage

use nalgebra::Point3;
use rayemb_geom::Camera;
use rayemb_image::Image;

use crate::config::OutlierRejection;
use crate::error::RefineError;
use crate::intensity::{FittedContrast, ResponseCurve};
use crate::ray_march::{MarchVolume, RayMarcher};

/// The field-of-view weights of a level with [`OutlierRejection`]'s pixels set to 0 (see there),
/// the DRR rendered at `camera`'s pose. A rejection that would leave fewer than a quarter of the
/// field keeps the field as it was: the start is too far off to tell outliers from anatomy.
pub(crate) fn reject_outliers(
    marcher: &RayMarcher,
    volume: &MarchVolume,
    camera: &Camera,
    pivot: &Point3<f64>,
    image: &Image,
    mask: Option<&Image>,
    o: OutlierRejection,
) -> Result<Image, RefineError> {
    let (h, w) = (image.height(), image.width());
    let n = h * w;
    let mut drr = vec![0.0f32; n];
    marcher.render_into(volume, camera, pivot, None, &mut drr, None)?;
    let weight = |i: usize| mask.map_or(1.0, |m| m.data()[i]);
    let inside: Vec<usize> = (0..n).filter(|i| weight(*i) > 0.0).collect();
    // Median and MAD, not mean and deviation: the outliers themselves (steel is many times the
    // body's optical depth) would set the scale and hide among the compressed anatomy.
    let median_mad = |v: &mut Vec<f64>| -> (f64, f64) {
        v.sort_by(f64::total_cmp);
        let m = v[v.len() / 2];
        let mut d: Vec<f64> = v.iter().map(|x| (x - m).abs()).collect();
        d.sort_by(f64::total_cmp);
        (m, d[d.len() / 2].max(1e-12))
    };
    let standardise = |v: &[f32]| -> Vec<f64> {
        let mut inner: Vec<f64> = inside.iter().map(|i| v[*i] as f64).collect();
        if inner.is_empty() {
            return vec![0.0; v.len()];
        }
        let (m, s) = median_mad(&mut inner);
        v.iter().map(|x| (*x as f64 - m) / s).collect()
    };
    let (x, d) = (standardise(image.data()), standardise(&drr));
    let mut r: Vec<f64> = inside.iter().map(|i| x[*i] - d[*i]).collect();
    let mut out: Vec<f32> = (0..n).map(weight).collect();
    if r.len() < 16 {
        return Ok(Image::new(h, w, out)?);
    }
    r.sort_by(f64::total_cmp);
    let med = r[r.len() / 2];
    let mut dev: Vec<f64> = r.iter().map(|v| (v - med).abs()).collect();
    dev.sort_by(f64::total_cmp);
    let sigma = 1.4826 * dev[dev.len() / 2];
    let limit = o.k_sigma * sigma.max(1e-9);
    let bad: Vec<usize> = inside.iter().copied().filter(|i| (x[*i] - d[*i] - med).abs() > limit).collect();
    let dl = o.dilate_px;
    for &i in &bad {
        let (rr, cc) = (i / w, i % w);
        for a in rr.saturating_sub(dl)..(rr + dl + 1).min(h) {
            for b in cc.saturating_sub(dl)..(cc + dl + 1).min(w) {
                out[a * w + b] = 0.0;
            }
        }
    }
    let kept = out.iter().filter(|v| **v > 0.0).count();
    if 4 * kept < inside.len() {
        return Ok(Image::new(h, w, (0..n).map(weight).collect())?);
    }
    Ok(Image::new(h, w, out)?)
}

/// The field-of-view weights `mask` (all 1 when `None`) times the scan's `coverage` of the
/// level's pixels; the field as it was when the product keeps fewer than a quarter of it.
pub(crate) fn within_scan(coverage: Image, mask: Option<&Image>) -> Image {
    let field = |i: usize| mask.map_or(1.0, |m| m.data()[i]);
    let inside = (0..coverage.data().len()).filter(|&i| field(i) > 0.0).count();
    let mut out = coverage;
    for (i, c) in out.data_mut().iter_mut().enumerate() {
        *c *= field(i);
    }
    if 4 * out.data().iter().filter(|v| **v > 0.0).count() < inside {
        for (i, c) in out.data_mut().iter_mut().enumerate() {
            *c = field(i);
        }
    }
    out
}

/// A level's X-ray straightened by [`match_contrast`], and what was fitted.
pub(crate) struct MatchedImage {
    pub(crate) image: Image,
    pub(crate) contrast: FittedContrast,
}

/// `image` (a level's X-ray) through the response curve fitted to the DRR of `camera`'s pose
/// inside `mask` ([`Level::with_intensity_matching`]), with the bone factor fitted jointly
/// when `bone` (the volume's bone part) is given ([`Level::with_bone_matching`]); pixels
/// outside the mask keep their values.
///
/// [`Level::with_intensity_matching`]: crate::Level::with_intensity_matching
/// [`Level::with_bone_matching`]: crate::Level::with_bone_matching
pub(crate) fn match_contrast(
    marcher: &RayMarcher,
    volume: &MarchVolume,
    bone: Option<&MarchVolume>,
    camera: &Camera,
    pivot: &Point3<f64>,
    image: &Image,
    mask: Option<&Image>,
) -> Result<MatchedImage, RefineError> {
    let n = image.data().len();
    let mut drr = vec![0.0f32; n];
    marcher.render_into(volume, camera, pivot, None, &mut drr, None)?;
    let weights = mask.map(Image::data);
    let (curve, bone_factor) = match bone {
        Some(b) => {
            let mut bone_drr = vec![0.0f32; n];
            marcher.render_into(b, camera, pivot, None, &mut bone_drr, None)?;
            let (curve, k) = ResponseCurve::fit_with_bone(image.data(), &drr, &bone_drr, weights)?;
            (curve, Some(k))
        }
        None => (ResponseCurve::fit(image.data(), &drr, weights)?, None),
    };
    let inside = |i: usize| mask.is_none_or(|m| m.data()[i] > 0.0);
    let data = image.data().iter().enumerate().map(|(i, &v)| if inside(i) { curve.apply(v) } else { v }).collect();
    Ok(MatchedImage {
        image: Image::new(image.height(), image.width(), data)?,
        contrast: FittedContrast { gamma: curve.gamma(), bone_factor },
    })
}
