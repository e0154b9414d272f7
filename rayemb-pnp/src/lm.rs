//! Levenberg-Marquardt on the weighted reprojection error, over se(3).
//!
//! The pose (object / CT world to camera) is updated on the left, `T <- exp(δ) T` with
//! `δ = [ρ; φ]` ([`RigidTransform::exp`]'s ordering), so the Jacobian of a camera point `P` is
//! `[I, -[P]x]` at `δ = 0` and the step is solved in a 6x6 system with Marquardt's diagonal
//! damping.

use nalgebra::{Matrix6, Vector6};
use rayemb_geom::{Pose, RigidTransform};
use serde::{Deserialize, Serialize};

use crate::correspondence::Correspondences;
use crate::error::PnpError;
use crate::problem::Problem;
use rayemb_geom::Intrinsics;

/// Cost (px^2) of a point that lands behind the camera, so that steps never push inliers there.
const BEHIND_PENALTY: f64 = 1e8;

/// What a Levenberg-Marquardt run ended with.
///
/// ```
/// use rayemb_pnp::LmOutcome;
/// let o = LmOutcome { pose: rayemb_geom::Pose::identity(), cost: 0.0, iterations: 0, converged: true };
/// assert!(o.converged);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LmOutcome {
    /// The refined pose (object / CT world frame to camera).
    pub pose: Pose,
    /// The final weighted sum of squared reprojection errors (px^2).
    pub cost: f64,
    /// Accepted steps.
    pub iterations: usize,
    /// Whether it stopped because the cost stopped decreasing (rather than at the iteration cap).
    pub converged: bool,
}

/// Weighted squared reprojection error (px^2) of `pose` over `points`.
pub(crate) fn cost<I>(problem: &Problem, pose: &Pose, points: I) -> f64
where
    I: Iterator<Item = (usize, f64)>,
{
    let r = pose.rotation().matrix();
    let t = pose.translation();
    let intr = &problem.intrinsics;
    let mut sum = 0.0;
    for (i, w) in points {
        let (x, y, z) = (problem.x[i], problem.y[i], problem.z[i]);
        let pz = r[(2, 0)] * x + r[(2, 1)] * y + r[(2, 2)] * z + t.z;
        if !(pz > 0.0) {
            sum += w * BEHIND_PENALTY;
            continue;
        }
        let px = r[(0, 0)] * x + r[(0, 1)] * y + r[(0, 2)] * z + t.x;
        let py = r[(1, 0)] * x + r[(1, 1)] * y + r[(1, 2)] * z + t.y;
        let du = intr.fx * px / pz + intr.cx - problem.u[i];
        let dv = intr.fy * py / pz + intr.cy - problem.v[i];
        sum += w * (du * du + dv * dv);
    }
    sum
}

/// The Gauss-Newton system `J^T W J`, `J^T W r` at `pose`, for the left update `exp(δ) pose`.
pub(crate) fn normal_equations<I>(problem: &Problem, pose: &Pose, points: I) -> (Matrix6<f64>, Vector6<f64>)
where
    I: Iterator<Item = (usize, f64)>,
{
    let r = pose.rotation().matrix();
    let t = pose.translation();
    let intr = &problem.intrinsics;
    let (fx, fy) = (intr.fx, intr.fy);
    // Upper triangle of J^T W J accumulated in a flat array: the compiler keeps it in registers.
    let mut h = [0.0f64; 21];
    let mut g = [0.0f64; 6];
    for (i, w) in points {
        let (x, y, z) = (problem.x[i], problem.y[i], problem.z[i]);
        let pz = r[(2, 0)] * x + r[(2, 1)] * y + r[(2, 2)] * z + t.z;
        if !(pz > 0.0) {
            continue;
        }
        let px = r[(0, 0)] * x + r[(0, 1)] * y + r[(0, 2)] * z + t.x;
        let py = r[(1, 0)] * x + r[(1, 1)] * y + r[(1, 2)] * z + t.y;
        let iz = 1.0 / pz;
        let (xz, yz) = (px * iz, py * iz);
        let ru = fx * xz + intr.cx - problem.u[i];
        let rv = fy * yz + intr.cy - problem.v[i];
        let ju = [fx * iz, 0.0, -fx * xz * iz, -fx * xz * yz, fx * (1.0 + xz * xz), -fx * yz];
        let jv = [0.0, fy * iz, -fy * yz * iz, -fy * (1.0 + yz * yz), fy * xz * yz, fy * xz];
        let mut k = 0;
        for a in 0..6 {
            g[a] += w * (ju[a] * ru + jv[a] * rv);
            for b in a..6 {
                h[k] += w * (ju[a] * ju[b] + jv[a] * jv[b]);
                k += 1;
            }
        }
    }
    let mut hm = Matrix6::zeros();
    let mut k = 0;
    for a in 0..6 {
        for b in a..6 {
            hm[(a, b)] = h[k];
            hm[(b, a)] = h[k];
            k += 1;
        }
    }
    (hm, Vector6::from_column_slice(&g))
}

/// The allocation-free kernel: Levenberg-Marquardt from `initial` over `points` as
/// `(index, weight)`, at most `max_iterations` accepted steps.
pub(crate) fn refine_kernel<I>(problem: &Problem, initial: Pose, points: I, max_iterations: usize) -> LmOutcome
where
    I: Iterator<Item = (usize, f64)> + Clone,
{
    levenberg_marquardt(
        initial,
        max_iterations,
        |pose| cost(problem, pose, points.clone()),
        |pose| normal_equations(problem, pose, points.clone()),
    )
}

/// Levenberg-Marquardt with the left update `exp(δ) pose` on any weighted least-squares cost whose
/// Gauss-Newton system `normal` gives (`J^T W J`, `J^T W r`, with `cost = r^T W r`): one loop for
/// a single camera and for a rig of them.
pub(crate) fn levenberg_marquardt<C, N>(initial: Pose, max_iterations: usize, cost: C, normal: N) -> LmOutcome
where
    C: Fn(&Pose) -> f64,
    N: Fn(&Pose) -> (Matrix6<f64>, Vector6<f64>),
{
    let mut pose = initial;
    let mut current = cost(&pose);
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let mut converged = false;
    'outer: while iterations < max_iterations {
        if current == 0.0 {
            converged = true;
            break;
        }
        let (h, g) = normal(&pose);
        loop {
            let mut a = h;
            for d in 0..6 {
                a[(d, d)] += lambda * h[(d, d)].max(1e-12);
            }
            let Some(chol) = a.cholesky() else {
                lambda *= 10.0;
                if lambda > 1e12 {
                    converged = true;
                    break 'outer;
                }
                continue;
            };
            let step = -chol.solve(&g);
            let candidate = pose.then(&RigidTransform::exp(&step));
            let c = cost(&candidate);
            if c < current {
                let decrease = current - c;
                pose = candidate;
                current = c;
                iterations += 1;
                lambda = (lambda * 0.1).max(1e-12);
                // Stop once a step changes the cost by less than a part in 1e12 or moves the pose
                // by less than 1e-10 (rad, or mm).
                if decrease <= 1e-12 * current || step.amax() < 1e-10 {
                    converged = true;
                    break 'outer;
                }
                break;
            }
            lambda *= 10.0;
            if lambda > 1e12 {
                converged = true;
                break 'outer;
            }
        }
    }
    LmOutcome { pose, cost: current, iterations, converged }
}

/// Levenberg-Marquardt polish of a pose (object / CT world frame to camera) on the reprojection
/// error, each correspondence weighted (`None`: all 1; a zero weight leaves it out).
///
/// ```
/// use rayemb_pnp::{refine_pose, Correspondences, Intrinsics};
/// use rayemb_geom::Pose;
/// use rayemb_pnp::nalgebra::{Point3, Vector3};
///
/// let intr = Intrinsics::new(761.6, 761.6, 112.0, 112.0)?;
/// let truth = Pose::from_axis_angle(Vector3::new(0.2, 0.1, 0.0), Vector3::new(0.0, 10.0, 850.0));
/// let pts: Vec<_> = (0..30).map(|i| { let t = i as f64; Point3::new(80.0 * t.sin(), 70.0 * t.cos(), 3.0 * t - 45.0) }).collect();
/// let px: Vec<_> = pts.iter().map(|p| intr.project(&truth.apply(p)).unwrap()).collect();
/// let start = Pose::from_axis_angle(Vector3::new(0.25, 0.05, 0.02), Vector3::new(5.0, 5.0, 900.0));
/// let out = refine_pose(&Correspondences::new(&pts, &px)?, &intr, &start, None, 50)?;
/// // Rotation gap as |R - R_true| (an acos of the trace loses precision near 0).
/// let rot = (out.pose.rotation().matrix() - truth.rotation().matrix()).norm();
/// let trans = (out.pose.translation() - truth.translation()).norm();
/// assert!(rot < 1e-7 && trans < 1e-6 && out.cost < 1e-12);
/// # Ok::<(), rayemb_pnp::PnpError>(())
/// ```
pub fn refine_pose(
    correspondences: &Correspondences,
    intrinsics: &Intrinsics,
    initial: &Pose,
    weights: Option<&[f64]>,
    max_iterations: usize,
) -> Result<LmOutcome, PnpError> {
    let problem = Problem::new(correspondences, intrinsics, 4)?;
    match weights {
        None => Ok(refine_kernel(&problem, *initial, (0..problem.len()).map(|i| (i, 1.0)), max_iterations)),
        Some(w) => {
            if w.len() != problem.len() {
                return Err(PnpError::MismatchedLengths {
                    left_name: "correspondences",
                    left_len: problem.len(),
                    right_name: "weights",
                    right_len: w.len(),
                });
            }
            if let Some((index, value)) = w.iter().enumerate().find(|(_, w)| !w.is_finite() || **w < 0.0) {
                return Err(PnpError::NonFinite { what: "weight (finite, >= 0)", index, value: *value });
            }
            let points = w.iter().copied().enumerate().filter(|(_, w)| *w > 0.0);
            Ok(refine_kernel(&problem, *initial, points, max_iterations))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point2, Point3, Vector3};

    fn problem_at(truth: &Pose) -> Result<(Problem, Intrinsics), PnpError> {
        let intr = Intrinsics::new(800.0, 760.0, 100.0, 120.0)?;
        let pts: Vec<_> = (0..25)
            .map(|i| {
                let t = i as f64;
                Point3::new(60.0 * (0.7 * t).sin(), 50.0 * (1.1 * t).cos(), 40.0 * (0.3 * t).sin())
            })
            .collect();
        let px: Vec<_> = pts.iter().map(|p| intr.project(&truth.apply(p)).unwrap_or_else(Point2::origin)).collect();
        Ok((Problem::new(&Correspondences::new(&pts, &px)?, &intr, 4)?, intr))
    }

    #[test]
    fn jacobian_matches_finite_differences() -> Result<(), PnpError> {
        let truth = Pose::from_axis_angle(Vector3::new(0.1, 0.2, -0.1), Vector3::new(3.0, -2.0, 700.0));
        let (problem, _) = problem_at(&truth)?;
        let pose = Pose::from_axis_angle(Vector3::new(0.12, 0.17, -0.08), Vector3::new(5.0, 0.0, 690.0));
        let all = || (0..problem.len()).map(|i| (i, 1.0));
        let (_, g) = normal_equations(&problem, &pose, all());
        // g = J^T r = ½ d(cost)/dδ.
        for k in 0..6 {
            let h = 1e-6;
            let mut d = Vector6::zeros();
            d[k] = h;
            let plus = cost(&problem, &pose.then(&RigidTransform::exp(&d)), all());
            let minus = cost(&problem, &pose.then(&RigidTransform::exp(&(-d))), all());
            let numeric = (plus - minus) / (4.0 * h);
            assert!((numeric - g[k]).abs() < 1e-4 * (1.0 + g[k].abs()), "{k}: {numeric} vs {}", g[k]);
        }
        Ok(())
    }

    #[test]
    fn converges_from_a_distant_start() -> Result<(), PnpError> {
        let truth = Pose::from_axis_angle(Vector3::new(-0.3, 0.5, 0.1), Vector3::new(-20.0, 15.0, 820.0));
        let (problem, _) = problem_at(&truth)?;
        let start = Pose::from_axis_angle(Vector3::new(-0.1, 0.3, 0.0), Vector3::new(0.0, 0.0, 1000.0));
        let out = refine_kernel(&problem, start, (0..problem.len()).map(|i| (i, 1.0)), 100);
        let (rot, trans) = crate::problem::pose_gap(&out.pose, &truth);
        assert!(out.converged && rot < 1e-9 && trans < 1e-6, "{rot} {trans} {out:?}");
        Ok(())
    }
}
