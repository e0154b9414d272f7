//! Intensity matching: the X-ray's grey levels straightened onto a DRR's by a fitted response
//! curve, a power law on the min-max scaled X-ray.
//!
//! NCC forgives an X-ray's unknown scale and offset but not a curve: a detector's response, a
//! display's gamma or a log conversion of the wrong kind make bright and dark bone differ from
//! the DRR's by more than an affine map, and the NCC then prefers a slightly wrong
//! magnification, that is a wrong depth. One exponent is fitted, at the pose a refinement level
//! starts from: on eval-vhf's first 12 views the similarity's optimum along the rays lay
//! 0.75 mm from the true depth on average at the full working resolution, and 0.56 mm with the
//! X-ray straightened by a curve fitted 2 mm off (`examples/depth_profile.rs`). A freer map, the
//! least-squares monotone one, registered no better than none on the views it was tried on.
//!
//! The bone contrast is the other unknown: how much darker bone is than soft tissue depends on
//! the beam, which the CT's conversion cannot know. [`ResponseCurve::fit_with_bone`] fits it
//! with the curve, as a factor on the DRR of the volume's bone part. With each view's recorded
//! gamma and bone multiplier the same 12 views' optimum lay 0.33 mm from the true depth at the
//! full working resolution (0.49 mm at half of it).

use crate::error::RefineError;

/// The percentiles of the X-ray that scale it to `[0, 1]` before the power law (robust to a few
/// noisy extremes).
const SCALE_PERCENTILES: (f64, f64) = (0.005, 0.995);

/// The exponents tried, log-spaced: `GAMMA_RANGE.0` to `GAMMA_RANGE.1` in `GAMMA_STEPS`.
const GAMMA_RANGE: (f64, f64) = (0.4, 2.5);
const GAMMA_STEPS: usize = 43;

/// The bone factors a joint fit may give ([`ResponseCurve::fit_with_bone`]): with a volume made
/// at DiffDRR's middle multiplier 2, bone multipliers 0.5 to 8.
const BONE_FACTOR_RANGE: (f64, f64) = (0.25, 4.0);

/// What a refinement level fitted of its X-ray's contrast before refining
/// ([`Refinement::contrast`](crate::Refinement::contrast)).
///
/// ```
/// let c = rayemb_refine::FittedContrast { gamma: 0.8, bone_factor: Some(1.5) };
/// assert_eq!(c.bone_factor, Some(1.5));
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FittedContrast {
    /// The response curve's exponent on the min-max scaled X-ray ([`ResponseCurve::gamma`]).
    pub gamma: f64,
    /// The factor on the volume's bone part ([`ResponseCurve::fit_with_bone`]); `None` when
    /// the level did not fit it.
    pub bone_factor: Option<f64>,
}

/// A response curve `v -> clamp((v - lo) / (hi - lo), 0, 1)^gamma`, fitted so that the curved
/// X-ray correlates best with a DRR ([`fit`](Self::fit)).
///
/// ```
/// use rayemb_refine::ResponseCurve;
/// // An X-ray whose line integrals went through a gamma of 2 after scaling: the fit undoes it.
/// let drr: Vec<f32> = (0..400).map(|i| 3.0 + (i as f32 * 0.37).sin()).collect();
/// let (lo, hi) = (2.0f32, 4.0f32);
/// let xray: Vec<f32> = drr.iter().map(|v| ((v - lo) / (hi - lo)).powi(2)).collect();
/// let curve = ResponseCurve::fit(&xray, &drr, None)?;
/// assert!((curve.gamma() - 0.5).abs() < 0.03, "{}", curve.gamma());
/// assert!(ResponseCurve::fit(&xray[..3], &drr, None).is_err()); // lengths differ
/// # Ok::<(), rayemb_refine::RefineError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResponseCurve {
    lo: f32,
    hi: f32,
    gamma: f64,
}

impl ResponseCurve {
    /// The exponent (within 0.4-2.5) whose curve of `x` has the highest weighted NCC with `y`,
    /// `x` scaled by its 0.5th and 99.5th percentiles over the pairs used; pairs weighted by `weights`
    /// (`None`: all 1; weight 0 takes no part). Errors: lengths that differ, fewer than 2 pairs
    /// of positive weight, a non-finite value among them, an `x` constant there.
    pub fn fit(x: &[f32], y: &[f32], weights: Option<&[f32]>) -> Result<Self, RefineError> {
        Ok(Self::fit_inner(x, y, None, weights)?.0)
    }

    /// [`fit`](Self::fit) with an unknown bone contrast fitted jointly: the exponent and the
    /// bone factor `k` (within 0.25-4) whose curve of `x` has the highest weighted NCC with
    /// `y + (k - 1) * bone`, where `bone` is the part of `y` that bone contributes (a DRR of a
    /// volume's bone part, [`rayemb_drr::HuConversion::bone_part`]). For each exponent the best
    /// `k` has a closed form (the ratio of the two regression weights of the curve on `y` and
    /// `bone`), so the search stays one-dimensional. Errors as [`fit`](Self::fit)'s, and on a
    /// `bone` of another length or with a non-finite value among the pairs used.
    ///
    /// ```
    /// use rayemb_refine::ResponseCurve;
    /// let soft: Vec<f32> = (0..400).map(|i| 2.0 + (i as f32 * 0.37).sin()).collect();
    /// let bone: Vec<f32> = (0..400).map(|i| if i % 7 < 3 { 1.0 + (i as f32 * 0.11).cos() } else { 0.0 }).collect();
    /// let y: Vec<f32> = soft.iter().zip(&bone).map(|(s, b)| s + b).collect();
    /// // The X-ray shows bone 2.5 times as dense as `y` does, through a gamma of 0.7.
    /// let shown: Vec<f32> = soft.iter().zip(&bone).map(|(s, b)| s + 2.5 * b).collect();
    /// let (lo, hi) = shown.iter().fold((f32::MAX, f32::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
    /// let xray: Vec<f32> = shown.iter().map(|v| ((v - lo) / (hi - lo)).powf(0.7)).collect();
    /// let (curve, k) = ResponseCurve::fit_with_bone(&xray, &y, &bone, None)?;
    /// assert!((k - 2.5).abs() < 0.25 && (curve.gamma() * 0.7 - 1.0).abs() < 0.1, "{k} {}", curve.gamma());
    /// # Ok::<(), rayemb_refine::RefineError>(())
    /// ```
    pub fn fit_with_bone(
        x: &[f32],
        y: &[f32],
        bone: &[f32],
        weights: Option<&[f32]>,
    ) -> Result<(Self, f64), RefineError> {
        let (curve, k) = Self::fit_inner(x, y, Some(bone), weights)?;
        Ok((curve, k.unwrap_or(1.0)))
    }

    fn fit_inner(
        x: &[f32],
        y: &[f32],
        bone: Option<&[f32]>,
        weights: Option<&[f32]>,
    ) -> Result<(Self, Option<f64>), RefineError> {
        let Pairs { used, weight: w, target: t, bone: b } = Pairs::of(x, y, bone, weights)?;
        let mut sorted: Vec<f32> = used.iter().map(|&i| x[i]).collect();
        sorted.sort_by(f32::total_cmp);
        let at = |q: f64| sorted[((sorted.len() - 1) as f64 * q).round() as usize];
        let (lo, hi) = (at(SCALE_PERCENTILES.0), at(SCALE_PERCENTILES.1));
        if hi <= lo {
            return Err(RefineError::Constant { what: "X-ray for intensity matching", std: 0.0 });
        }
        let scaled: Vec<f64> = used.iter().map(|&i| f64::from(((x[i] - lo) / (hi - lo)).clamp(0.0, 1.0))).collect();
        let mut curved = vec![0.0; scaled.len()];
        let mut score = |gamma: f64| -> (f64, Option<f64>) {
            for (c, s) in curved.iter_mut().zip(&scaled) {
                *c = s.powf(gamma);
            }
            match &b {
                Some(b) => {
                    let (ncc, k) = best_bone_factor(&curved, &t, b, &w);
                    (ncc, Some(k))
                }
                None => (weighted_ncc(&curved, &t, &w), None),
            }
        };
        let log = |g: f64| g.ln();
        let step = (log(GAMMA_RANGE.1) - log(GAMMA_RANGE.0)) / (GAMMA_STEPS - 1) as f64;
        let grid: Vec<f64> = (0..GAMMA_STEPS).map(|k| log(GAMMA_RANGE.0) + step * k as f64).collect();
        let scores: Vec<f64> = grid.iter().map(|l| score(l.exp()).0).collect();
        let best = (0..GAMMA_STEPS).max_by(|&a, &b| scores[a].total_cmp(&scores[b])).unwrap_or(GAMMA_STEPS / 2);
        // The vertex of the parabola through the best and its neighbours, in log gamma.
        let log_gamma = if best == 0 || best + 1 == GAMMA_STEPS {
            grid[best]
        } else {
            let (a, b, c) = (scores[best - 1], scores[best], scores[best + 1]);
            let curvature = a - 2.0 * b + c;
            if curvature < 0.0 { grid[best] + 0.5 * step * (a - c) / curvature } else { grid[best] }
        };
        let gamma = log_gamma.exp();
        Ok((Self { lo, hi, gamma }, score(gamma).1))
    }

    /// The fitted exponent.
    ///
    /// See [`ResponseCurve`] for an example.
    pub fn gamma(&self) -> f64 {
        self.gamma
    }

    /// The curved value of `v`.
    ///
    /// See [`ResponseCurve`] for an example.
    pub fn apply(&self, v: f32) -> f32 {
        f64::from(((v - self.lo) / (self.hi - self.lo)).clamp(0.0, 1.0)).powf(self.gamma) as f32
    }
}

/// The bone factor `k` within [`BONE_FACTOR_RANGE`] that maximises the weighted NCC of `z` and
/// `a + (k - 1) * b`, and that NCC. The NCC of `z` with `a + t * b` is
/// `(za + t zb) / sqrt(zz (aa + 2 t ab + t^2 bb))` in the weighted (co)variances; its one
/// stationary point is `t = (za ab - zb aa) / (zb ab - za bb)`, and the range's ends are the
/// other candidates.
fn best_bone_factor(z: &[f64], a: &[f64], b: &[f64], w: &[f64]) -> (f64, f64) {
    let total: f64 = w.iter().sum();
    let mean = |v: &[f64]| v.iter().zip(w).map(|(x, w)| x * w).sum::<f64>() / total;
    let (mz, ma, mb) = (mean(z), mean(a), mean(b));
    let (mut zz, mut za, mut zb, mut aa, mut ab, mut bb) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for i in 0..z.len() {
        let (dz, da, db) = (z[i] - mz, a[i] - ma, b[i] - mb);
        zz += w[i] * dz * dz;
        za += w[i] * dz * da;
        zb += w[i] * dz * db;
        aa += w[i] * da * da;
        ab += w[i] * da * db;
        bb += w[i] * db * db;
    }
    let ncc = |t: f64| {
        let var = aa + 2.0 * t * ab + t * t * bb;
        if zz <= 0.0 || var <= 0.0 { 0.0 } else { (za + t * zb) / (zz * var).sqrt() }
    };
    let (t_lo, t_hi) = (BONE_FACTOR_RANGE.0 - 1.0, BONE_FACTOR_RANGE.1 - 1.0);
    let mut candidates = vec![t_lo, t_hi];
    let den = zb * ab - za * bb;
    if den != 0.0 {
        let t = (za * ab - zb * aa) / den;
        if t > t_lo && t < t_hi {
            candidates.push(t);
        }
    }
    candidates
        .into_iter()
        .map(|t| (ncc(t), 1.0 + t))
        .fold((f64::NEG_INFINITY, 1.0), |a, b| if b.0 > a.0 { b } else { a })
}

/// The weighted NCC of `a` and `b`; 0 when either is constant.
fn weighted_ncc(a: &[f64], b: &[f64], w: &[f64]) -> f64 {
    let total: f64 = w.iter().sum();
    let mean = |v: &[f64]| v.iter().zip(w).map(|(x, w)| x * w).sum::<f64>() / total;
    let (ma, mb) = (mean(a), mean(b));
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for ((x, y), w) in a.iter().zip(b).zip(w) {
        let (da, db) = (x - ma, y - mb);
        sab += w * da * db;
        saa += w * da * da;
        sbb += w * db * db;
    }
    if saa <= 0.0 || sbb <= 0.0 { 0.0 } else { sab / (saa * sbb).sqrt() }
}

/// The pairs a fit uses (weight > 0), checked, as f64.
struct Pairs {
    used: Vec<usize>,
    weight: Vec<f64>,
    target: Vec<f64>,
    bone: Option<Vec<f64>>,
}

impl Pairs {
    fn of(x: &[f32], y: &[f32], bone: Option<&[f32]>, weights: Option<&[f32]>) -> Result<Self, RefineError> {
        let n = x.len();
        for (what, len) in [
            ("intensity matching (DRR)", Some(y.len())),
            ("intensity matching (bone DRR)", bone.map(<[f32]>::len)),
            ("intensity matching (weights)", weights.map(<[f32]>::len)),
        ] {
            if let Some(got) = len
                && got != n
            {
                return Err(RefineError::SizeMismatch { what, expected: n, got });
            }
        }
        let weight = |i: usize| weights.map_or(1.0, |w| w[i]);
        let used: Vec<usize> = (0..n).filter(|&i| weight(i) > 0.0).collect();
        let finite = |i: usize| {
            x[i].is_finite() && y[i].is_finite() && weight(i).is_finite() && bone.is_none_or(|b| b[i].is_finite())
        };
        if let Some(index) = used.iter().copied().find(|&i| !finite(i)) {
            return Err(RefineError::NonFinite { what: "intensity matching input", index });
        }
        if used.len() < 2 {
            return Err(RefineError::Empty { what: "intensity matching (fewer than 2 pixels of positive weight)" });
        }
        Ok(Self {
            weight: used.iter().map(|&i| f64::from(weight(i))).collect(),
            target: used.iter().map(|&i| f64::from(y[i])).collect(),
            bone: bone.map(|b| used.iter().map(|&i| f64::from(b[i])).collect()),
            used,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fit_inverts_a_gamma_within_the_field_of_view() {
        let drr: Vec<f32> =
            (0..900).map(|i| 1.0 + ((i % 30) as f32 * 0.21).cos() * ((i / 30) as f32 * 0.13).sin()).collect();
        let (lo, hi) = drr.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| (a.min(*v), b.max(*v)));
        for g in [0.6f32, 1.0, 1.7] {
            let mut xray: Vec<f32> = drr.iter().map(|v| ((v - lo) / (hi - lo)).powf(g)).collect();
            // Outside the field of view the X-ray is anything; weight 0 keeps it out.
            let mut fov = vec![1.0f32; 900];
            for i in 0..90 {
                xray[i] = f32::NAN;
                fov[i] = 0.0;
            }
            let curve = ResponseCurve::fit(&xray, &drr, Some(&fov)).unwrap();
            // Within 10 %: the scaling at the 0.5th and 99.5th percentiles clips the extremes.
            assert!((curve.gamma() * f64::from(g) - 1.0).abs() < 0.1, "gamma {g}: fitted {}", curve.gamma());
        }
        assert!(ResponseCurve::fit(&[1.0, 1.0, 1.0], &[0.0, 1.0, 2.0], None).is_err());
        assert!(ResponseCurve::fit(&[1.0, 2.0], &[0.0, 1.0], Some(&[1.0, 0.0])).is_err());
    }
}
