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

use crate::error::RefineError;

/// The percentiles of the X-ray that scale it to `[0, 1]` before the power law (robust to a few
/// noisy extremes).
const SCALE_PERCENTILES: (f64, f64) = (0.005, 0.995);

/// The exponents tried, log-spaced: `GAMMA_RANGE.0` to `GAMMA_RANGE.1` in `GAMMA_STEPS`.
const GAMMA_RANGE: (f64, f64) = (0.4, 2.5);
const GAMMA_STEPS: usize = 43;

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
        let n = x.len();
        if y.len() != n || weights.is_some_and(|w| w.len() != n) {
            return Err(RefineError::SizeMismatch {
                what: "intensity matching (x, y and weights)",
                expected: n,
                got: if y.len() != n { y.len() } else { weights.map_or(n, <[f32]>::len) },
            });
        }
        let weight = |i: usize| weights.map_or(1.0, |w| w[i]);
        let used: Vec<usize> = (0..n).filter(|&i| weight(i) > 0.0).collect();
        if let Some(index) =
            used.iter().copied().find(|&i| !(x[i].is_finite() && y[i].is_finite() && weight(i).is_finite()))
        {
            return Err(RefineError::NonFinite { what: "intensity matching input", index });
        }
        if used.len() < 2 {
            return Err(RefineError::Empty { what: "intensity matching (fewer than 2 pixels of positive weight)" });
        }
        let mut sorted: Vec<f32> = used.iter().map(|&i| x[i]).collect();
        sorted.sort_by(f32::total_cmp);
        let at = |q: f64| sorted[((sorted.len() - 1) as f64 * q).round() as usize];
        let (lo, hi) = (at(SCALE_PERCENTILES.0), at(SCALE_PERCENTILES.1));
        if hi <= lo {
            return Err(RefineError::Constant { what: "X-ray for intensity matching", std: 0.0 });
        }
        let scaled: Vec<f64> = used.iter().map(|&i| f64::from(((x[i] - lo) / (hi - lo)).clamp(0.0, 1.0))).collect();
        let w: Vec<f64> = used.iter().map(|&i| f64::from(weight(i))).collect();
        let t: Vec<f64> = used.iter().map(|&i| f64::from(y[i])).collect();
        let ncc = |gamma: f64| weighted_ncc(scaled.iter().map(|s| s.powf(gamma)), &t, &w);
        let log = |g: f64| g.ln();
        let step = (log(GAMMA_RANGE.1) - log(GAMMA_RANGE.0)) / (GAMMA_STEPS - 1) as f64;
        let grid: Vec<f64> = (0..GAMMA_STEPS).map(|k| log(GAMMA_RANGE.0) + step * k as f64).collect();
        let scores: Vec<f64> = grid.iter().map(|l| ncc(l.exp())).collect();
        let best = (0..GAMMA_STEPS).max_by(|&a, &b| scores[a].total_cmp(&scores[b])).unwrap_or(GAMMA_STEPS / 2);
        // The vertex of the parabola through the best and its neighbours, in log gamma.
        let log_gamma = if best == 0 || best + 1 == GAMMA_STEPS {
            grid[best]
        } else {
            let (a, b, c) = (scores[best - 1], scores[best], scores[best + 1]);
            let curvature = a - 2.0 * b + c;
            if curvature < 0.0 { grid[best] + 0.5 * step * (a - c) / curvature } else { grid[best] }
        };
        Ok(Self { lo, hi, gamma: log_gamma.exp() })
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

/// The weighted NCC of `a` (an iterator over the pairs) and `b`; 0 when either is constant.
fn weighted_ncc(a: impl Iterator<Item = f64>, b: &[f64], w: &[f64]) -> f64 {
    let a: Vec<f64> = a.collect();
    let total: f64 = w.iter().sum();
    let mean = |v: &[f64]| v.iter().zip(w).map(|(x, w)| x * w).sum::<f64>() / total;
    let (ma, mb) = (mean(&a), mean(b));
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for ((x, y), w) in a.iter().zip(b).zip(w) {
        let (da, db) = (x - ma, y - mb);
        sab += w * da * db;
        saa += w * da * da;
        sbb += w * db * db;
    }
    if saa <= 0.0 || sbb <= 0.0 { 0.0 } else { sab / (saa * sbb).sqrt() }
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
