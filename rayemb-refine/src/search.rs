//! A coarse search over candidate poses: starts for the refinement that do not come from
//! landmarks.
//!
//! When the landmarks are lost (an X-ray unlike anything the encoder was trained on: heavy
//! scatter, the body continuing beyond the scan), PnP's start can be far outside the
//! refinement's basin. A C-arm's views are few in kind, though: the template grid's poses cover
//! them to within a few degrees. [`Refiner::search`] renders a small DRR at each candidate pose
//! with the refinement's coarsest volume, finds the in-plane shift at which its gradients best
//! match the X-ray's, and ranks the candidates, each moved by its shift. Image gradients ignore
//! what a smooth fog or a gain does to the X-ray, and the shift covers the translation across
//! the beam that the candidates leave open.

use nalgebra::Vector3;
use rayemb_geom::{Camera, Detector, Intrinsics, Pose};
use rayemb_image::Image;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{RefineError, check_finite, check_weights};
use crate::ray_march::RayMarcher;
use crate::refine::Refiner;

/// Settings of [`Refiner::search`].
///
/// ```
/// let s = rayemb_refine::PoseSearch::default();
/// assert_eq!((s.size, s.max_shift), (32, 0.35));
/// assert!(s.validate().is_ok());
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoseSearch {
    /// The longer side of the images compared (px, 8-256).
    pub size: usize,
    /// The largest shift tried along each image axis, as a fraction of that axis (0-0.5):
    /// benchmark views are shifted by up to a third of the field.
    pub max_shift: f64,
    /// The ray step of the search's DRRs (mm, > 0): coarse, like the coarsest volume.
    pub step_mm: f64,
}

impl Default for PoseSearch {
    /// 32 px, shifts up to 35 % of each side, 4 mm steps.
    fn default() -> Self {
        Self { size: 32, max_shift: 0.35, step_mm: 4.0 }
    }
}

impl PoseSearch {
    /// Checks the ranges documented on the fields.
    ///
    /// ```
    /// let bad = rayemb_refine::PoseSearch { size: 4, ..Default::default() };
    /// assert!(bad.validate().is_err());
    /// ```
    pub fn validate(&self) -> Result<(), RefineError> {
        let bad = |what: &'static str, reason: String| Err(RefineError::InvalidParameter { what, reason });
        if !(8..=256).contains(&self.size) {
            return bad("pose search size", format!("{} px (8-256)", self.size));
        }
        if !(0.0..=0.5).contains(&self.max_shift) {
            return bad("pose search shift", format!("{} (0-0.5 of the side)", self.max_shift));
        }
        if !self.step_mm.is_finite() || self.step_mm <= 0.0 {
            return bad("pose search ray step", format!("{} mm", self.step_mm));
        }
        Ok(())
    }
}

/// One candidate of [`Refiner::search`], moved by its best shift.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SearchHit {
    /// Its index among the candidates given.
    pub index: usize,
    /// The candidate pose (CT world -> camera) moved across the beam by the shift found.
    pub pose: Pose,
    /// The gradient correlation at that shift (the mean of the NCCs of the two image
    /// gradients, in `[-1, 1]`).
    pub score: f64,
    /// The pixels compared there: inside the X-ray's field of view, and the DRR's where the
    /// refinement leaves out the pixels beyond the scan.
    pub pixels: usize,
    /// The shift found (search pixels: columns, rows).
    pub shift_px: (isize, isize),
}

impl SearchHit {
    /// What the hits are ranked by: [`score`](Self::score) times the square root of
    /// [`pixels`](Self::pixels), about the correlation's z-score. A correlation over few pixels
    /// is weak evidence: a candidate whose DRR covers a corner of the X-ray can match a few of
    /// its edges by chance.
    ///
    /// ```
    /// # use rayemb_geom::Pose;
    /// let hit = rayemb_refine::SearchHit { index: 0, pose: Pose::identity(), score: 0.5, pixels: 400, shift_px: (0, 0) };
    /// assert_eq!(hit.evidence(), 10.0);
    /// ```
    pub fn evidence(&self) -> f64 {
        evidence(self.score, self.pixels)
    }
}

/// [`SearchHit::evidence`] of a correlation `score` over `pixels`.
fn evidence(score: f64, pixels: usize) -> f64 {
    score * (pixels as f64).sqrt()
}

/// The fewest pixels a shift must compare.
const MIN_PIXELS: usize = 16;

/// Central differences of `img` along columns and rows where both neighbours are inside
/// `valid`, as `[gx, gy, weight]` planes (weight 1 where the differences exist, 0 elsewhere,
/// with the differences 0 there).
pub(crate) fn gradients(img: &[f32], valid: &[bool], h: usize, w: usize) -> [Vec<f32>; 3] {
    let (mut gx, mut gy, mut m) = (vec![0f32; h * w], vec![0f32; h * w], vec![0f32; h * w]);
    for r in 1..h.saturating_sub(1) {
        for c in 1..w.saturating_sub(1) {
            let i = r * w + c;
            if valid[i - 1] && valid[i + 1] && valid[i - w] && valid[i + w] {
                gx[i] = img[i + 1] - img[i - 1];
                gy[i] = img[i + w] - img[i - w];
                m[i] = 1.0;
            }
        }
    }
    [gx, gy, m]
}

/// The sums of one shift's two NCCs: `[n, Σa, Σb, Σab, Σa², Σb²]` for the column gradients,
/// then the same five for the row gradients' (without `n` again).
type ShiftSums = [f64; 11];

/// The X-ray's gradient planes `q` at `(r, c)` against the DRR's `d` at `(r - dy, c - dx)`,
/// summed over the pixels where both have gradients. Branch-free over each row's overlap, in
/// `f32` within a row (at most a few hundred terms), `f64` across rows.
fn shift_sums(q: &[Vec<f32>; 3], d: &[Vec<f32>; 3], h: usize, w: usize, dx: isize, dy: isize) -> ShiftSums {
    let mut t = [0f64; 11];
    let (c0, c1) = (dx.max(0) as usize, (w as isize + dx.min(0)) as usize);
    for r in (dy.max(0) as usize)..((h as isize + dy.min(0)) as usize) {
        let (qi, di) = (r * w, ((r as isize - dy) as usize) * w);
        let mut row = [0f32; 11];
        for c in c0..c1 {
            let (i, j) = (qi + c, (di as isize + c as isize - dx) as usize);
            let m = q[2][i] * d[2][j];
            let (ax, bx, ay, by) = (q[0][i] * m, d[0][j] * m, q[1][i] * m, d[1][j] * m);
            for (a, v) in row.iter_mut().zip([m, ax, bx, ax * bx, ax * ax, bx * bx, ay, by, ay * by, ay * ay, by * by])
            {
                *a += v;
            }
        }
        for (t, v) in t.iter_mut().zip(row) {
            *t += f64::from(v);
        }
    }
    t
}

/// The NCC from `n` and its five sums; 0 where either side is constant.
fn ncc(n: f64, s: &[f64]) -> f64 {
    let cov = s[2] - s[0] * s[1] / n;
    let va = s[3] - s[0] * s[0] / n;
    let vb = s[4] - s[1] * s[1] / n;
    if va <= 1e-12 || vb <= 1e-12 { 0.0 } else { cov / (va * vb).sqrt() }
}

impl Refiner {
    /// Ranks `candidates` (poses, CT world -> camera, of `detector`, the X-ray's) by how well
    /// their DRRs match `xray` (an image of `detector`'s size, brighter where more attenuating)
    /// inside `fov` (weights in `[0, 1]`, kept where at least 0.5): each candidate's DRR,
    /// rendered from the coarsest level's volume at [`PoseSearch::size`], is shifted across the
    /// image by up to [`PoseSearch::max_shift`], and the shift with the highest gradient
    /// correlation's evidence ([`SearchHit::evidence`]) moves the candidate across the beam (by
    /// the shift times the CT centre's depth over the focal length). Best first; a candidate none
    /// of whose shifts compares at least 16 pixels (its DRR misses the field of view) is left
    /// out.
    ///
    /// ```
    /// use rayemb_drr::{Phantom, Renderer, Siddon};
    /// use rayemb_geom::{CArmPose, Camera, Detector};
    /// use rayemb_refine::{PoseSearch, RefineConfig, Refiner};
    /// let mu = Phantom::builder().dims([48, 48, 48]).build()?.attenuation()?;
    /// let detector = Detector::square(64, 300.0, 1020.0)?;
    /// let truth = CArmPose::new(0.3, 0.1, 0.0, 850.0, mu.center()).world_to_camera();
    /// let xray = Siddon::default().render(&mu, &Camera::new(detector, truth))?;
    /// let candidates: Vec<_> = [-0.6, -0.3, 0.0, 0.3, 0.6]
    ///     .iter()
    ///     .map(|a| CArmPose::new(*a, 0.1, 0.0, 850.0, mu.center()).world_to_camera())
    ///     .collect();
    /// let refiner = Refiner::new(&mu, RefineConfig::default())?;
    /// let hits = refiner.search(&xray, None, &detector, &candidates, &PoseSearch::default())?;
    /// assert_eq!(hits[0].index, 3);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn search(
        &self,
        xray: &Image,
        fov: Option<&Image>,
        detector: &Detector,
        candidates: &[Pose],
        search: &PoseSearch,
    ) -> Result<Vec<SearchHit>, RefineError> {
        search.validate()?;
        let (h0, w0) = (detector.height(), detector.width());
        if xray.height() != h0 || xray.width() != w0 {
            return Err(RefineError::SizeMismatch {
                what: "X-ray for the pose search",
                expected: h0 * w0,
                got: xray.data().len(),
            });
        }
        check_finite("X-ray for the pose search", xray.data())?;
        if let Some(f) = fov {
            if (f.height(), f.width()) != (h0, w0) {
                return Err(RefineError::MaskSize { expected: [h0, w0], got: [f.height(), f.width()] });
            }
            check_weights("FOV mask for the pose search", f.data())?;
        }
        let scale = search.size as f64 / h0.max(w0) as f64;
        let (h, w) = (((h0 as f64 * scale).round() as usize).max(8), ((w0 as f64 * scale).round() as usize).max(8));
        let small = detector.rescaled(h, w)?;
        let query = xray.resampled(h, w)?;
        let inside: Vec<bool> = match fov {
            Some(f) => f.resampled(h, w)?.data().iter().map(|v| *v >= 0.5).collect(),
            None => vec![true; h * w],
        };
        let q = gradients(query.data(), &inside, h, w);
        let q_count = q[2].iter().filter(|m| **m > 0.0).count();
        if q_count < 16 {
            return Err(RefineError::Empty { what: "the field of view at the pose search's size" });
        }
        let (mx, my) = ((search.max_shift * w as f64) as isize, (search.max_shift * h as f64) as isize);
        let intrinsics = Intrinsics::from_detector(&small);
        let marcher = RayMarcher::default().with_step_mm(search.step_mm)?;
        let volume = self.coarsest_volume();
        let center = self.center();
        let all_valid = vec![true; h * w];
        let coverage = self.config().scan_coverage;
        let mut hits = candidates
            .par_iter()
            .enumerate()
            .map(|(index, pose)| {
                let camera = Camera::new(small, *pose);
                let drr = marcher.render(volume, &camera)?;
                // Where the refinement leaves out the pixels beyond the scan, so does the search:
                // the DRR's cut ends are edges no X-ray has.
                let d = match coverage {
                    Some(f) => {
                        let covered: Vec<bool> =
                            volume.scan_coverage(&camera, f)?.data().iter().map(|v| *v >= 0.5).collect();
                        gradients(drr.data(), &covered, h, w)
                    }
                    None => gradients(drr.data(), &all_valid, h, w),
                };
                // (evidence, correlation, pixels compared, shift)
                let mut best = (f64::NEG_INFINITY, f64::NEG_INFINITY, 0usize, (0isize, 0isize));
                let score_at = |dx: isize, dy: isize| {
                    let t = shift_sums(&q, &d, h, w, dx, dy);
                    let n = t[0].round() as usize;
                    (n >= MIN_PIXELS).then(|| {
                        let score = 0.5 * (ncc(t[0], &t[1..6]) + ncc(t[0], &t[6..11]));
                        (evidence(score, n), score, n, (dx, dy))
                    })
                };
                for dy in -my..=my {
                    for dx in -mx..=mx {
                        if let Some(f) = score_at(dx, dy)
                            && f.0 > best.0
                        {
                            best = f;
                        }
                    }
                }
                let (_, score, pixels, (dx, dy)) = best;
                let depth = pose.apply(&center).z;
                let across = Vector3::new(dx as f64 * depth / intrinsics.fx, dy as f64 * depth / intrinsics.fy, 0.0);
                let moved = Pose::new(*pose.rotation(), pose.translation() + across);
                Ok(SearchHit { index, pose: moved, score, pixels, shift_px: (dx, dy) })
            })
            .collect::<Result<Vec<_>, RefineError>>()?;
        // Candidates no shift of which compared enough pixels keep their initial -inf.
        hits.retain(|h| h.score.is_finite());
        hits.sort_by(|a, b| b.evidence().total_cmp(&a.evidence()));
        Ok(hits)
    }
}
