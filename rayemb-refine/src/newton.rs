//! A level's Newton steps ([`LevelStep::Newton`]): Levenberg-Marquardt on the similarity's
//! curvature along the DRR's pose Jacobian.
//!
//! The similarity `S` depends on the pose only through the DRR `I`, whose pose Jacobian `J`
//! (pixels x 6) the marcher computes with every render. So `S`'s Hessian in the pose is
//! `Jᵀ (∇²_I S) J` plus a term in the render's second derivatives, which Gauss-Newton drops.
//! The first term costs no render: each of its six columns is `Jᵀ` times the change of the
//! similarity's pixel gradient along one column of `J`, a forward difference of six more
//! similarity evaluations on the rendered pixels ([`LevelWorkspace::curvature`]). A step
//! solves that curvature, damped; a step that lowers the score is taken back and retried
//! shorter from where it started, without a render (the curvature and gradient there are
//! kept), so every iteration is one render, as an Adam iteration is.
//!
//! [`LevelStep::Newton`]: crate::LevelStep::Newton
//! [`LevelWorkspace::curvature`]: crate::level::LevelWorkspace::curvature

use nalgebra::{Matrix6, SymmetricEigen, Vector6};

/// Millimetres per radian when the curvature's eigenvalues are compared: a rotation of 0.01 rad
/// moves a point 100 mm from the pivot by 1 mm.
const MM_PER_RAD: f64 = 100.0;

/// The least eigenvalue of the scaled curvature kept, as a share of the largest: directions
/// the similarity barely curves along (or curves the wrong way, far from an optimum) take
/// steps no longer than the damping allows instead of unbounded ones.
const MIN_EIGEN_SHARE: f64 = 1e-4;

/// The first damping (Marquardt's: a share of the curvature's diagonal added to it; see
/// [`solve`]).
const LAMBDA_START: f64 = 0.1;

/// The damping after a step that raised the score is divided by this; after one that lowered
/// it, multiplied by [`LAMBDA_UP`].
const LAMBDA_DOWN: f64 = 3.0;

/// See [`LAMBDA_DOWN`].
const LAMBDA_UP: f64 = 4.0;

/// The damping stays within these bounds.
const LAMBDA_RANGE: (f64, f64) = (1e-4, 1e4);

/// A kept step whose score rose by more than this multiple of the gain the quadratic model
/// predicted for it doubles the next step's reach; by less than [`REACH_DOWN`] of it, halves
/// the reach (to no less than 1). On a slope the curvature overstates (flat over millimetres,
/// bent at the pixel scale) a step gains up to twice what the model predicts; where the model
/// holds, about what it predicts, and the steps stay Newton's. A step past the model's own
/// optimum predicts no gain and leaves the reach as it is.
const REACH_UP: f64 = 1.5;

/// See [`REACH_UP`].
const REACH_DOWN: f64 = 0.25;

/// The most the damped step is multiplied by.
const MAX_REACH: f64 = 8.0;

/// The longest step: translation (mm) and rotation (rad) about the pivot; a longer one is
/// shortened as a whole.
const MAX_STEP: (f64, f64) = (5.0, 0.03);

/// The last pose a step was taken from: the search's log parameters there, their score, and the
/// curvature (`-Hessian`) and gradient of the score in those parameters.
struct Accepted {
    xi: Vector6<f64>,
    score: f64,
    curvature: Matrix6<f64>,
    gradient: Vector6<f64>,
}

/// The state of a level's Levenberg-Marquardt search.
pub(crate) struct Newton {
    lambda: f64,
    /// The multiple of the damped step taken ([`MAX_REACH`]).
    reach: f64,
    accepted: Option<Accepted>,
    /// The gain the curvature predicted for the last step from `accepted`.
    predicted: f64,
}

impl Newton {
    pub(crate) fn new() -> Self {
        Self { lambda: LAMBDA_START, reach: 1.0, accepted: None, predicted: 0.0 }
    }

    /// Whether a pose scoring `score` is kept (the first always is): then its curvature is
    /// needed ([`step_from`](Self::step_from)); otherwise [`retry`](Self::retry).
    pub(crate) fn keeps(&self, score: f64) -> bool {
        self.accepted.as_ref().is_none_or(|a| score >= a.score)
    }

    /// The next log parameters from a kept pose `xi` with its score, curvature (`-Hessian`,
    /// symmetric) and gradient (both in `xi`'s parameters).
    pub(crate) fn step_from(
        &mut self,
        xi: Vector6<f64>,
        score: f64,
        curvature: Matrix6<f64>,
        gradient: Vector6<f64>,
    ) -> Vector6<f64> {
        if let Some(last) = &self.accepted {
            self.lambda = (self.lambda / LAMBDA_DOWN).max(LAMBDA_RANGE.0);
            // The score rose by more than the curvature predicted: the objective is less
            // curved over the step's length than at its start (a long slope, which a
            // C-arm image's depth often is), so the next step reaches further.
            if self.predicted > 0.0 {
                let ratio = (score - last.score) / self.predicted;
                if ratio > REACH_UP {
                    self.reach = (self.reach * 2.0).min(MAX_REACH);
                } else if ratio < REACH_DOWN {
                    self.reach = (self.reach / 2.0).max(1.0);
                }
            }
        }
        let curvature = positive_definite(&curvature);
        let step = solve(&curvature, &gradient, self.lambda, self.reach);
        self.predicted = gain(&curvature, &gradient, &step);
        self.accepted = Some(Accepted { xi, score, curvature, gradient });
        xi + step
    }

    /// The next log parameters after a pose that scored below the last kept one: a shorter
    /// step from the kept one.
    pub(crate) fn retry(&mut self) -> Vector6<f64> {
        self.lambda = (self.lambda * LAMBDA_UP).min(LAMBDA_RANGE.1);
        self.reach = 1.0;
        match &self.accepted {
            Some(a) => {
                let step = solve(&a.curvature, &a.gradient, self.lambda, self.reach);
                self.predicted = gain(&a.curvature, &a.gradient, &step);
                a.xi + step
            }
            // `keeps` is true before the first kept pose, so this is not reached.
            None => Vector6::zeros(),
        }
    }
}

/// The gain in score the quadratic model predicts for `step`: `gᵀd - dᵀCd / 2`.
fn gain(curvature: &Matrix6<f64>, gradient: &Vector6<f64>, step: &Vector6<f64>) -> f64 {
    gradient.dot(step) - 0.5 * (step.transpose() * curvature * step)[0]
}

/// Translation and rotation in comparable units (mm, and mm at [`MM_PER_RAD`]).
fn scale() -> Vector6<f64> {
    Vector6::new(1.0, 1.0, 1.0, MM_PER_RAD, MM_PER_RAD, MM_PER_RAD)
}

/// `curvature` with its eigenvalues (in [`scale`]d units) raised to at least
/// [`MIN_EIGEN_SHARE`] of the largest's magnitude: positive definite.
fn positive_definite(curvature: &Matrix6<f64>) -> Matrix6<f64> {
    let s = Matrix6::from_diagonal(&scale().map(|v| 1.0 / v));
    let scaled = s * curvature * s;
    let eig = SymmetricEigen::new((scaled + scaled.transpose()) * 0.5);
    let top = eig.eigenvalues.amax();
    let floor = if top > 0.0 && top.is_finite() { top * MIN_EIGEN_SHARE } else { 1.0 };
    let values = eig.eigenvalues.map(|v| if v.is_finite() { v.max(floor) } else { floor });
    let fixed = eig.eigenvectors * Matrix6::from_diagonal(&values) * eig.eigenvectors.transpose();
    let inv = Matrix6::from_diagonal(&scale());
    inv * fixed * inv
}

/// The damped step `(C + λ diag C)⁻¹ g` (Marquardt's) for a positive definite `C`, no longer
/// than [`MAX_STEP`]. In a camera's frame the weakly curved direction, depth, is one axis, so
/// damping by the diagonal holds it back no more than the others; the Newton step shortened
/// as a whole, or damped by a multiple of the identity, reached the phantom tests' optimum
/// more slowly (the frame a rig turns does mix depth into every axis).
fn solve(curvature: &Matrix6<f64>, gradient: &Vector6<f64>, lambda: f64, reach: f64) -> Vector6<f64> {
    let mut damped = *curvature;
    for i in 0..6 {
        damped[(i, i)] *= 1.0 + lambda;
    }
    let step = match damped.cholesky() {
        Some(c) => c.solve(gradient) * reach,
        None => Vector6::zeros(),
    };
    let t = step.fixed_rows::<3>(0).norm() / MAX_STEP.0;
    let r = step.fixed_rows::<3>(3).norm() / MAX_STEP.1;
    let over = t.max(r);
    if over > 1.0 && over.is_finite() {
        step / over
    } else if over.is_finite() {
        step
    } else {
        Vector6::zeros()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A quadratic score `-(x - m)ᵀ C (x - m) / 2`, with translation and rotation coupled.
    fn quadratic() -> (Matrix6<f64>, Vector6<f64>) {
        let mut c = Matrix6::from_diagonal(&Vector6::new(2.0, 1.0, 0.05, 4e3, 6e3, 1e3));
        c[(0, 4)] = 40.0;
        c[(4, 0)] = 40.0;
        (c, Vector6::new(1.5, -2.0, 3.0, 0.01, -0.005, 0.02))
    }

    fn score(c: &Matrix6<f64>, m: &Vector6<f64>, x: &Vector6<f64>) -> f64 {
        -0.5 * ((x - m).transpose() * c * (x - m))[0]
    }

    #[test]
    fn newton_steps_reach_a_quadratics_peak() {
        let (c, m) = quadratic();
        let mut newton = Newton::new();
        let mut x = Vector6::zeros();
        for _ in 0..8 {
            let s = score(&c, &m, &x);
            x = if newton.keeps(s) { newton.step_from(x, s, c, c * (m - x)) } else { newton.retry() };
        }
        // Damped steps close in geometrically; eight of them get within a hundredth.
        assert!((x - m).norm() < 1e-2 * m.norm(), "{x} against {m}");
    }

    #[test]
    fn a_step_that_lowers_the_score_is_retried_shorter_from_the_kept_pose() {
        let (c, m) = quadratic();
        let mut newton = Newton::new();
        let x0 = Vector6::zeros();
        let first = newton.step_from(x0, score(&c, &m, &x0), c, c * m);
        // Whatever the step reached, a lower score sends the search back along the same direction.
        assert!(!newton.keeps(score(&c, &m, &x0) - 1.0));
        let retry = newton.retry();
        let (d1, d2) = (first - x0, retry - x0);
        assert!(d2.norm() < d1.norm(), "{d1} then {d2}");
        assert!(d1.dot(&d2) > 0.0);
    }

    #[test]
    fn a_curvature_with_negative_directions_still_steps_uphill_and_boundedly() {
        let c = Matrix6::from_diagonal(&Vector6::new(1.0, -3.0, 0.0, 1e3, -1e3, 0.0));
        let g = Vector6::new(1.0, 1.0, 1.0, 0.1, 0.1, 0.1);
        let step = solve(&positive_definite(&c), &g, 0.1, 1.0);
        assert!(step.dot(&g) > 0.0);
        assert!(step.fixed_rows::<3>(0).norm() <= MAX_STEP.0 + 1e-9);
        assert!(step.fixed_rows::<3>(3).norm() <= MAX_STEP.1 + 1e-12);
    }

    #[test]
    fn steps_reach_further_along_a_slope_the_curvature_overstates() {
        // The score rises linearly along x (a long slope), while the curvature measured at each
        // pose says it bends: the plain damped steps would crawl at one length.
        let g = Vector6::new(0.01, 0.0, 0.0, 0.0, 0.0, 0.0);
        let c = Matrix6::identity();
        let mut newton = Newton::new();
        let mut x = Vector6::zeros();
        let mut lengths = Vec::new();
        for _ in 0..5 {
            let next = newton.step_from(x, g.dot(&x), c, g);
            lengths.push((next - x).norm());
            x = next;
        }
        // The reach doubles while the quadratic model still predicts a gain for the step: to
        // four times the damped step here, where the model's own optimum is at once.
        assert!(lengths[2] > 3.9 * lengths[0] && lengths[4] > 3.9 * lengths[0], "{lengths:?}");
        // A step that lowers the score starts again at the plain length.
        assert!(!newton.keeps(-1.0));
        let retry = newton.retry() - newton.accepted.as_ref().map_or(x, |a| a.xi);
        assert!(retry.norm() < 1.5 * lengths[0], "{} against {}", retry.norm(), lengths[0]);
    }
}
