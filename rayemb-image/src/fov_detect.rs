//! Finding an X-ray's field of view from its pixels: an image intensifier's circle, collimator
//! blades, and the plateaus of saturated or clipped pixels, none of which the CT can explain.

use serde::{Deserialize, Serialize};

use crate::error::ImageError;
use crate::fov::{Circle, FieldOfView};
use crate::image::Image;

/// What [`detect_fov`] found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectedFov {
    /// The circle of an image intensifier (pixel frame), when the image is dark outside one.
    pub circle: Option<Circle>,
    /// Rows and columns behind collimator blades: the first and one-past-last row and column
    /// inside `[top, bottom, left, right]` (the whole image when none).
    pub blades: [usize; 4],
    /// Pixels on a plateau of the image's extreme values (saturated, or clipped by a display
    /// window), each taken out with its neighbours.
    pub plateau_pixels: usize,
}

impl DetectedFov {
    /// As a [`FieldOfView`]: the circle, and a mask of the blades and plateaus (none if the
    /// mask would hold every pixel).
    pub fn to_fov(&self, mask: Option<Image>) -> FieldOfView {
        FieldOfView::default().with_circle(self.circle).with_mask(mask)
    }
}

/// A plateau counts when it holds at least this share of the pixels (a few saturated pixels in
/// a bright spot are information, a saturated open field is not).
const MIN_PLATEAU_SHARE: f64 = 0.002;
/// Values within this share of the range from the minimum count as the outside of a circle: C-arms
/// store it as one constant black, where collimated or dense regions still carry noise.
const DARK_TOLERANCE: f32 = 1e-4;
/// Boundary points farther than this (px) from the fitted circle are dropped and the fit redone.
const CIRCLE_INLIER_PX: f64 = 2.0;

/// Finds the field of view of `stored` (the pixels as the C-arm stored them) and
/// `line_integrals` (the same image converted, brighter where more attenuating; the blades are
/// found there, as the brightest straight-edged bands along an edge): returns what was found
/// and the mask of the pixels outside the blades and the plateaus (`None` if nothing was).
///
/// - A circle: the dark region connected to the image's border (values within 0.01 % of the range
///   from the minimum), when its inner boundary fits a circle (least squares, outliers beyond
///   2 px dropped) with most of its points.
/// - Plateaus: the pixels equal to the image's minimum or maximum, when they are at least 0.2 %
///   of the image, dilated by one pixel: on the open field's side (their mean line integral below
///   the median) all of them (a saturated open field, or a window clipping it), on the dense
///   side the part connected to the field's edge (blades clipped by a window); the rest of a
///   dense plateau (bone or metal a window clipped) stays in view.
/// - Blades: along each edge, the row or column (within 45 % of the side) across which the
///   trimmed mean of the line integrals drops most, when that drop is large (a quarter of the
///   usable pixels' 1st-99th percentile range) and far above the profile's other steps (8 times
///   their median). Blades a display window clipped are plateaus already.
///
/// Errors: images of different sizes, non-finite pixels.
///
/// ```
/// use rayemb_image::{Image, detect_fov};
/// // A raw 64 x 64 disc of radius 24 on black, its open field saturated in a patch.
/// let data: Vec<f32> = (0..64 * 64)
///     .map(|i| {
///         let (r, c) = ((i / 64) as f64 + 0.5 - 32.0, (i % 64) as f64 + 0.5 - 32.0);
///         if r * r + c * c > 24.0 * 24.0 { 0.0 } else if r.abs() < 6.0 && c.abs() < 8.0 { 4095.0 } else { 1000.0 + (i % 7) as f32 }
///     })
///     .collect();
/// let img = Image::new(64, 64, data)?;
/// let lines = Image::new(64, 64, img.data().iter().map(|v| -(v.max(1.0) / 4095.0).ln()).collect())?;
/// let (found, mask) = detect_fov(&img, &lines)?;
/// let circle = found.circle.unwrap();
/// assert!((circle.radius - 24.0).abs() < 1.0 && (circle.u - 32.0).abs() < 1.0);
/// assert!(found.plateau_pixels > 50 && mask.is_some());
/// // The same patch as the densest part of a line-integral display, clipped inside the field:
/// // still in view.
/// let (found, _) = detect_fov(&img, &img)?;
/// assert_eq!(found.plateau_pixels, 0);
/// # Ok::<(), rayemb_image::ImageError>(())
/// ```
pub fn detect_fov(stored: &Image, line_integrals: &Image) -> Result<(DetectedFov, Option<Image>), ImageError> {
    stored.check_finite()?;
    line_integrals.check_finite()?;
    let (h, w) = (stored.height(), stored.width());
    if (line_integrals.height(), line_integrals.width()) != (h, w) {
        return Err(ImageError::InvalidParameter {
            what: "field-of-view detection",
            reason: format!(
                "stored {h} x {w}, line integrals {} x {}",
                line_integrals.height(),
                line_integrals.width()
            ),
        });
    }
    let n = h * w;
    let (lo, hi) = (stored.min(), stored.max());
    let data = stored.data();

    // The dark outside of a circle, connected to the border.
    let dark_max = lo + DARK_TOLERANCE * (hi - lo);
    let outside = flood_from_border(h, w, |i| data[i] <= dark_max);
    let circle = if outside.iter().filter(|o| **o).count() as f64 >= 0.02 * n as f64 {
        fit_circle(&outside, h, w)
    } else {
        None
    };
    let in_circle = |r: usize, c: usize| {
        circle.is_none_or(|ci| {
            let (dr, dc) = (r as f64 + 0.5 - ci.v, c as f64 + 0.5 - ci.u);
            dr * dr + dc * dc <= ci.radius * ci.radius
        })
    };

    // Plateaus at the extremes, inside the circle: on the open field's side (where the line
    // integrals are below their median) all of them; on the dense side only what reaches the
    // field's edge (collimator blades a display window clipped). The rest of a dense plateau is
    // anatomy (or metal) that a window clipped: still in view, and what landmarks are taken on.
    let li = line_integrals.data();
    let median_li = {
        let mut v: Vec<f32> = (0..n).filter(|i| in_circle(i / w, i % w)).map(|i| li[i]).collect();
        v.sort_by(f32::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(0.0)
    };
    let mut out = vec![false; n];
    let mut plateau = 0usize;
    for extreme in [lo, hi] {
        let hits: Vec<usize> = (0..n).filter(|i| data[*i] == extreme && in_circle(i / w, i % w)).collect();
        let open_field = !hits.is_empty() && {
            let mean = hits.iter().map(|i| li[*i] as f64).sum::<f64>() / hits.len() as f64;
            mean < median_li as f64
        };
        let hits = if open_field {
            hits
        } else {
            let mut on = vec![false; n];
            for &i in &hits {
                on[i] = true;
            }
            let reached = flood_from_border(h, w, |i| on[i] || !in_circle(i / w, i % w));
            hits.into_iter().filter(|i| reached[*i]).collect()
        };
        if hits.len() as f64 >= MIN_PLATEAU_SHARE * n as f64 && hi > lo {
            for &i in &hits {
                let (r, c) = (i / w, i % w);
                for rr in r.saturating_sub(1)..(r + 2).min(h) {
                    for cc in c.saturating_sub(1)..(c + 2).min(w) {
                        out[rr * w + cc] = true;
                    }
                }
            }
            plateau += hits.len();
        }
    }

    // Blades, on the line integrals, inside the circle and off the plateaus.
    let usable = |i: usize| in_circle(i / w, i % w) && !out[i];
    let blades = find_blades(li, h, w, &usable);
    let [t, b, l, r] = blades;
    let mut any = plateau > 0;
    for (i, o) in out.iter_mut().enumerate() {
        let (rr, cc) = (i / w, i % w);
        if rr < t || rr >= b || cc < l || cc >= r {
            *o = true;
            any = true;
        }
    }
    let mask =
        if any { Some(Image::new(h, w, out.iter().map(|o| if *o { 0.0 } else { 1.0 }).collect())?) } else { None };
    Ok((DetectedFov { circle, blades, plateau_pixels: plateau }, mask))
}

/// The pixels satisfying `inside` that connect (4-neighbours) to the image's border.
fn flood_from_border(h: usize, w: usize, inside: impl Fn(usize) -> bool) -> Vec<bool> {
    let mut seen = vec![false; h * w];
    let mut stack: Vec<usize> = Vec::new();
    for r in 0..h {
        for c in 0..w {
            if (r == 0 || c == 0 || r + 1 == h || c + 1 == w) && inside(r * w + c) {
                seen[r * w + c] = true;
                stack.push(r * w + c);
            }
        }
    }
    while let Some(i) = stack.pop() {
        let (r, c) = (i / w, i % w);
        let mut visit = |j: usize| {
            if !seen[j] && inside(j) {
                seen[j] = true;
                stack.push(j);
            }
        };
        if r > 0 {
            visit(i - w);
        }
        if r + 1 < h {
            visit(i + w);
        }
        if c > 0 {
            visit(i - 1);
        }
        if c + 1 < w {
            visit(i + 1);
        }
    }
    seen
}

/// A circle through the inner boundary of `outside` (inside pixels with an outside
/// 4-neighbour, off the image's edge): the circle through three boundary points that most
/// points lie within 2 px of (deterministic samples), refined by least squares on those points.
/// Clipped dark regions inside the field merge with the outside, so only part of the boundary
/// is the circle; it must hold at least a third of the points and span most directions.
fn fit_circle(outside: &[bool], h: usize, w: usize) -> Option<Circle> {
    let mut pts: Vec<(f64, f64)> = Vec::new();
    for r in 1..h.saturating_sub(1) {
        for c in 1..w.saturating_sub(1) {
            let i = r * w + c;
            if !outside[i] && (outside[i - 1] || outside[i + 1] || outside[i - w] || outside[i + w]) {
                pts.push((c as f64 + 0.5, r as f64 + 0.5));
            }
        }
    }
    if pts.len() < 20 {
        return None;
    }
    let near = |(u, v, r): (f64, f64, f64)| -> Vec<(f64, f64)> {
        pts.iter()
            .copied()
            .filter(|(x, y)| (((x - u).powi(2) + (y - v).powi(2)).sqrt() - r).abs() <= CIRCLE_INLIER_PX)
            .collect()
    };
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = |n: usize| {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((state >> 33) as usize) % n
    };
    let mut best: Option<((f64, f64, f64), usize)> = None;
    for _ in 0..300 {
        let tri = [pts[next(pts.len())], pts[next(pts.len())], pts[next(pts.len())]];
        let Some(c) = kasa(&tri) else { continue };
        if c.2 < 0.2 * h.min(w) as f64 || c.2 > h.max(w) as f64 {
            continue;
        }
        let count = near(c).len();
        if best.is_none_or(|(_, b)| count > b) {
            best = Some((c, count));
        }
    }
    let (c, count) = best?;
    if (count as f64) < pts.len() as f64 / 3.0 {
        return None;
    }
    let inliers = near(c);
    let (u, v, rad) = kasa(&inliers)?;
    // The inliers must go round: points in at least 24 of 36 directions from the centre.
    let mut sectors = [false; 36];
    for (x, y) in &inliers {
        let a = (y - v).atan2(x - u) + std::f64::consts::PI;
        sectors[((a / std::f64::consts::TAU * 36.0) as usize).min(35)] = true;
    }
    // Boundary pixels' centres lie half a pixel inside the edge on average.
    (sectors.iter().filter(|s| **s).count() >= 24).then_some(Circle { u, v, radius: rad + 0.5 })
}

/// Kåsa's fit: the circle minimising `∑ (x² + y² + D x + E y + F)²`.
fn kasa(pts: &[(f64, f64)]) -> Option<(f64, f64, f64)> {
    let mut m = [[0.0f64; 3]; 3];
    let mut rhs = [0.0f64; 3];
    for &(x, y) in pts {
        let row = [x, y, 1.0];
        let z = -(x * x + y * y);
        for a in 0..3 {
            for b in 0..3 {
                m[a][b] += row[a] * row[b];
            }
            rhs[a] += row[a] * z;
        }
    }
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let d = det(&m);
    if d.abs() < 1e-12 {
        return None;
    }
    let solve = |k: usize| {
        let mut mk = m;
        for a in 0..3 {
            mk[a][k] = rhs[a];
        }
        det(&mk) / d
    };
    let (dd, ee, ff) = (solve(0), solve(1), solve(2));
    let (u, v) = (-dd / 2.0, -ee / 2.0);
    let r2 = u * u + v * v - ff;
    (r2 > 0.0).then(|| (u, v, r2.sqrt()))
}

/// Blade edges along each side of the line integrals: `[top, bottom, left, right]` as first and
/// one-past-last inside rows and columns.
fn find_blades(li: &[f32], h: usize, w: usize, usable: &dyn Fn(usize) -> bool) -> [usize; 4] {
    // Trimmed means of each row and each column over the usable pixels.
    let profile = |count: usize, len: usize, at: &dyn Fn(usize, usize) -> usize| -> Vec<Option<f32>> {
        (0..count)
            .map(|k| {
                let mut v: Vec<f32> = (0..len).map(|j| at(k, j)).filter(|i| usable(*i)).map(|i| li[i]).collect();
                // Rows cut short by the circle say little about a straight edge.
                if v.len() < 8.max(len / 4) {
                    return None;
                }
                v.sort_by(f32::total_cmp);
                let cut = v.len() / 10;
                let core = &v[cut..v.len() - cut];
                Some(core.iter().sum::<f32>() / core.len() as f32)
            })
            .collect()
    };
    let rows = profile(h, w, &|r, c| r * w + c);
    let cols = profile(w, h, &|c, r| r * w + c);
    // The step a blade must make: a quarter of the usable pixels' 1st-99th percentile range (a
    // raw image's blades leave a few per cent of the beam: a step of 3.5-5 in line integrals).
    let mut all: Vec<f32> = (0..h * w).filter(|i| usable(*i)).map(|i| li[i]).collect();
    if all.len() < 16 {
        return [0, h, 0, w];
    }
    all.sort_by(f32::total_cmp);
    let min_step = 0.25 * (all[all.len() * 99 / 100] - all[all.len() / 100]);
    let top = edge(&rows, false, min_step).unwrap_or(0);
    let bottom = edge(&rows, true, min_step).map_or(h, |k| h - k);
    let left = edge(&cols, false, min_step).unwrap_or(0);
    let right = edge(&cols, true, min_step).map_or(w, |k| w - k);
    if top >= bottom || left >= right {
        return [0, h, 0, w];
    }
    [top, bottom, left, right]
}

/// From one end of a profile (`from_end`: the far end), the index (counted from that end) of the
/// first position inside a blade edge, or `None` where no blade is.
///
/// A blade's edge is a penumbra a few pixels wide (the focal spot, the detector's blur), so the
/// step is measured across a gap of [`penumbra`] values: the mean over the 3 values before it
/// minus the 3 after it, largest where the gap spans the penumbra. That step must be at least
/// `min_step` and 8 times the median such step along the profile; the edge is then the
/// steepest single drop inside the gap (the penumbra's middle).
fn edge(profile: &[Option<f32>], from_end: bool, min_step: f32) -> Option<usize> {
    let p: Vec<Option<f32>> = if from_end { profile.iter().rev().copied().collect() } else { profile.to_vec() };
    let n = p.len();
    let gap = penumbra(n);
    let limit = (0.45 * n as f64) as usize;
    let mean = |a: usize, b: usize| -> Option<f32> {
        let v: Vec<f32> = p[a..b].iter().flatten().copied().collect();
        (v.len() == b - a).then(|| v.iter().sum::<f32>() / v.len() as f32)
    };
    let mut steps = Vec::new();
    let mut best: Option<(usize, f32)> = None;
    for k in 3..limit.min(n.saturating_sub(3 + gap)) {
        let (Some(before), Some(after)) = (mean(k - 3, k), mean(k + gap, k + gap + 3)) else { continue };
        let step = before - after;
        steps.push(step.abs());
        if best.is_none_or(|(_, s)| step > s) {
            best = Some((k, step));
        }
    }
    if steps.is_empty() {
        return None;
    }
    steps.sort_by(f32::total_cmp);
    let median = steps[steps.len() / 2];
    let (k, s) = best?;
    if !(s >= min_step && s > 0.0 && s >= 8.0 * median) {
        return None;
    }
    // The steepest drop from one value to the next between the two windows; `k + j` is then the
    // first value past it.
    let drop = |j: usize| match (p[k + j - 1], p[k + j]) {
        (Some(a), Some(b)) => a - b,
        _ => f32::NEG_INFINITY,
    };
    (0..=gap).max_by(|a, b| drop(*a).total_cmp(&drop(*b))).map(|j| k + j)
}

/// The values between the two windows of a blade's step along a profile of `n` values: the
/// penumbra of a blade is about a pixel at 256 px and grows with the detector's pixel count.
fn penumbra(n: usize) -> usize {
    (n / 128).max(2)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 512 px view: open field on the left, the body on the right, and a bottom blade whose
    /// edge is a 5 px penumbra, its step a third of the image's range; a small deterministic
    /// noise keeps the extremes from forming plateaus.
    fn blurred_blade(blade_step: f32) -> (Image, Image) {
        let (h, w) = (512, 512);
        let noise = |i: usize| ((i.wrapping_mul(2_654_435_761) >> 7) % 1000) as f32 * 1e-5;
        let li: Vec<f32> = (0..h * w)
            .map(|i| {
                let (r, c) = (i / w, i % w);
                let body = if c < 100 { 0.2 } else { 3.0 + 0.001 * c as f32 };
                // The penumbra: rows 438-442 climb linearly to the blade's full step.
                let blade = blade_step * ((r as f32 - 437.0) / 5.0).clamp(0.0, 1.0);
                body + blade + noise(i)
            })
            .collect();
        let stored = li.iter().map(|l| 60000.0 * (-l).exp()).collect();
        (Image::new(h, w, stored).unwrap(), Image::new(h, w, li).unwrap())
    }

    #[test]
    fn a_blade_with_a_penumbra_is_found_at_its_middle() {
        let (stored, li) = blurred_blade(1.1);
        let (found, mask) = detect_fov(&stored, &li).unwrap();
        let [top, bottom, left, right] = found.blades;
        assert_eq!((top, left, right), (0, 0, 512), "{found:?}");
        // The penumbra's middle is row 440: one past the last inside row is within 2 px of it.
        assert!(bottom.abs_diff(440) <= 2, "{found:?}");
        let mask = mask.expect("the blade is masked");
        assert_eq!((mask.get(300, 300), mask.get(480, 300)), (1.0, 0.0));
    }

    #[test]
    fn a_step_below_a_quarter_of_the_range_is_no_blade() {
        // The same penumbra with a step too small for a blade (a tenth of the range): an edge of
        // the anatomy, not a collimator.
        let (stored, li) = blurred_blade(0.35);
        let (found, _) = detect_fov(&stored, &li).unwrap();
        assert_eq!(found.blades, [0, 512, 0, 512], "{found:?}");
    }
}
