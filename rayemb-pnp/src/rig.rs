//! Robust PnP for a calibrated rig of cameras: one object (CT world) -> rig pose explaining every
//! view's correspondences at once, e.g. a biplane C-arm's two images.
//!
//! One camera fixes depth (along its optical axis) far less well than the two directions across
//! it; a second camera at an angle sees that depth across its own image, so a joint fit is much
//! more accurate than either view alone.
//!
//! **Frames.** Each [`RigView`] carries `camera_from_rig` (rig frame -> that camera, mm); the
//! answer is the pose from the object frame to the rig, and view `v`'s camera pose is
//! `pose.then(&camera_from_rig_v)` ([`RigPnpResult::camera_pose`]).
//!
//! **Algorithm.** [`PnpSolver::solve_rig`] runs the single-camera loop of
//! [`PnpSolver::solve`] over all views together:
//!
//! 1. Every view is laid out once. A view with at least `sample_size` correspondences in general
//!    position gives minimal samples; one with fewer (or coincident or collinear points) cannot,
//!    but its points are scored and enter every fit all the same.
//! 2. Each iteration picks a sampling view with probability proportional to its correspondence
//!    count, draws a minimal sample in it (uniform, or PROSAC on that view's scores), solves EPnP
//!    in that camera (flat samples, degenerate and mirrored solutions are skipped) and carries
//!    the pose to the rig frame. It must put each view's centroid within
//!    [`depth_range_mm`](crate::PnpConfig::depth_range_mm) of that view's camera, and is scored
//!    by the MAGSAC++ loss summed over every view's correspondences, projected through that
//!    view's camera; scoring stops as soon as the running sum reaches the best loss.
//! 3. Every new best pose gets σ-consensus++ local optimisation: MAGSAC++ weights in every view,
//!    then Levenberg-Marquardt steps on the rig pose over all views at once (the first refit
//!    starts from a weighted EPnP of the sampled view's consensus set). With the left update
//!    `P <- exp(δ) P` of the rig pose, view `v`'s camera pose `C_v exp(δ) P` is
//!    `exp(Ad(C_v) δ) C_v P`, so each view's Gauss-Newton system, computed at its camera pose,
//!    enters the joint one as `Ad^T H_v Ad`, `Ad^T g_v`, with `Ad = [R, [t]x R; 0, R]` for
//!    `C_v = (R, t)` and `δ = [ρ; φ]`.
//! 4. The iteration count adapts to the best pose's inliers over all correspondences.
//! 5. The final fit ([`FinalFit`]) is the single-camera one made joint: maximum-likelihood EM
//!    with one noise scale shared by all views (the same detector physics) and an inlier ratio
//!    and outlier area per view, or σ-consensus++ IRLS; either steps with the joint
//!    Levenberg-Marquardt. A polish that leaves the depth range keeps the consensus pose.
//!
//! Unlike [`PnpSolver::solve`], there is no sequential probability ratio test (scoring stops at
//! the best loss instead), PROSAC does not shorten the run with its own termination rule, and
//! mirrored input is not reported as [`PnpError::BehindCamera`]: a mirror image in one camera is
//! none in another, so such samples simply fail to gather a consensus.

use nalgebra::{Matrix3, Matrix6, Point3, Vector6};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayemb_geom::{Intrinsics, Pose};
use serde::{Deserialize, Serialize};

use crate::config::{FinalFit, PnpConfig, Sampling};
use crate::correspondence::Correspondences;
use crate::epnp::solve_kernel;
use crate::error::PnpError;
use crate::lm::{LmOutcome, cost, levenberg_marquardt, normal_equations};
use crate::magsac::MagsacLoss;
use crate::problem::{Problem, pose_gap};
use crate::sampler::{Prosac, Sampler, required_iterations};
use crate::solver::{
    LO_LM_STEPS, LO_MIN_GAIN, MIN_REFIT_POINTS, NoiseModel, PnpSolver, Points, SIGMA_FLOOR_RATIO, Scored, consensus,
    fill_weights, flat_sample, score_points, squared_residuals, weighted,
};

/// One calibrated camera of a rig: what it sees and where it is.
///
/// ```
/// use rayemb_pnp::{Correspondences, Intrinsics, Pose, RigView};
/// use rayemb_pnp::nalgebra::{Point2, Point3};
/// let c = Correspondences::new(&[Point3::origin()], &[Point2::new(64.0, 64.0)])?;
/// let view = RigView { correspondences: &c, intrinsics: Intrinsics::new(800.0, 800.0, 64.0, 64.0)?,
///                      camera_from_rig: Pose::identity() };
/// assert_eq!(view.correspondences.len(), 1);
/// # Ok::<(), rayemb_pnp::PnpError>(())
/// ```
#[derive(Debug, Clone, Copy)]
pub struct RigView<'a> {
    /// Its correspondences (object / CT world points, its pixels).
    pub correspondences: &'a Correspondences,
    /// Its intrinsics.
    pub intrinsics: Intrinsics,
    /// The rig frame -> this camera (mm).
    pub camera_from_rig: Pose,
}

/// What the rig solve found for one view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RigViewFit {
    /// The final fit's weight of each of the view's correspondences, in input order, in `[0, 1]`;
    /// 0 for outliers (as [`PnpResult::weights`](crate::PnpResult::weights)).
    pub weights: Vec<f64>,
    /// Its correspondences with a positive weight (within the threshold of the final pose).
    pub num_inliers: usize,
    /// Root-mean-square reprojection error of those inliers (px); NaN when there are none.
    pub rmse_px: f64,
}

/// What the rig solve found.
///
/// ```
/// # use rayemb_pnp::RigPnpResult;
/// fn summary(r: &RigPnpResult) -> String {
///     let per_view: Vec<String> = r.views.iter().map(|v| format!("{:.2} px", v.rmse_px)).collect();
///     format!("{} inliers, RMSE {}", r.num_inliers, per_view.join(" / "))
/// }
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RigPnpResult {
    /// The pose: object (CT world) frame to rig frame.
    pub pose: Pose,
    /// Each view's fit, in input order.
    pub views: Vec<RigViewFit>,
    /// Correspondences with a positive weight, all views together.
    pub num_inliers: usize,
    /// The MAGSAC++ loss of `pose`, summed over the views (lower is better).
    pub loss: f64,
    /// Minimal samples drawn.
    pub iterations: usize,
    /// σ-consensus++ runs (one per new best pose).
    pub local_optimisations: usize,
}

impl RigPnpResult {
    /// The pose of a view's camera, object -> camera: `camera_from_rig ∘ pose`.
    ///
    /// ```
    /// # use rayemb_pnp::{Pose, RigPnpResult};
    /// # use rayemb_pnp::nalgebra::{Point3, Vector3};
    /// let r = RigPnpResult { pose: Pose::from_axis_angle(Vector3::zeros(), Vector3::new(0.0, 0.0, 850.0)),
    ///     views: Vec::new(), num_inliers: 0, loss: 0.0, iterations: 0, local_optimisations: 0 };
    /// let camera_from_rig = Pose::from_axis_angle(Vector3::zeros(), Vector3::new(10.0, 0.0, 0.0));
    /// let p = r.camera_pose(&camera_from_rig).apply(&Point3::origin());
    /// assert_eq!(p, Point3::new(10.0, 0.0, 850.0));
    /// ```
    pub fn camera_pose(&self, camera_from_rig: &Pose) -> Pose {
        self.pose.then(camera_from_rig)
    }
}

/// A view laid out for the loop, with its buffers.
struct View {
    problem: Problem,
    camera_from_rig: Pose,
    rig_from_camera: Pose,
    /// `Ad(camera_from_rig)`: carries a left perturbation of the rig pose to the camera pose.
    adjoint: Matrix6<f64>,
    /// `None` when the view cannot give minimal samples.
    sampler: Option<Sampler>,
    weights: Vec<f64>,
    residuals: Vec<f64>,
}

impl View {
    fn camera_pose(&self, rig_pose: &Pose) -> Pose {
        rig_pose.then(&self.camera_from_rig)
    }
}

impl PnpSolver {
    /// The one object (CT world) -> rig pose that best explains every view's correspondences
    /// (see the [module docs](crate::rig) for the algorithm). Every view with at least
    /// `sample_size` correspondences in general position gives minimal samples; the others are
    /// scored and fitted all the same.
    ///
    /// Errors: no views ([`PnpError::NoViews`]), a `camera_from_rig` that is not finite
    /// ([`PnpError::NonFinite`]), no view that can give a minimal sample (too few correspondences
    /// everywhere: [`PnpError::TooFewCorrespondences`] with the largest count; else the largest
    /// view's geometry error), PROSAC without scores on a sampling view, no pose within the depth
    /// range ([`PnpError::OutsideDepthRange`]) and no pose with `sample_size` inliers
    /// ([`PnpError::NoConsensus`]).
    ///
    /// ```
    /// use rayemb_pnp::{Correspondences, Intrinsics, PnpConfig, PnpSolver, Pose, RigView};
    /// use rayemb_pnp::nalgebra::{Matrix3, Point2, Point3, Vector3};
    ///
    /// let intr = Intrinsics::new(870.0, 870.0, 128.0, 128.0)?;
    /// // Camera 1 looks at the rig's point (0, 0, 850) from the side: its axis is the rig's -x.
    /// let r = Matrix3::new(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0);
    /// let side = Pose::from_matrix3(&r, -(r * Vector3::new(850.0, 0.0, 850.0)))?;
    /// let truth = Pose::from_axis_angle(Vector3::new(0.1, 0.3, 0.0), Vector3::new(5.0, -3.0, 850.0));
    /// let mut sets = Vec::new();
    /// for (cam, phase) in [(Pose::identity(), 0.0), (side, 0.5)] {
    ///     let pts: Vec<_> = (0..40).map(|i| { let t = i as f64 + phase;
    ///         Point3::new(60.0 * (0.7 * t).sin(), 50.0 * (1.3 * t).cos(), 40.0 * (0.4 * t).sin()) }).collect();
    ///     let px: Vec<_> = pts.iter().map(|p| intr.project(&truth.then(&cam).apply(p)).unwrap()).collect();
    ///     sets.push((Correspondences::new(&pts, &px)?, cam));
    /// }
    /// let views: Vec<_> = sets.iter()
    ///     .map(|(c, cam)| RigView { correspondences: c, intrinsics: intr, camera_from_rig: *cam })
    ///     .collect();
    /// let result = PnpSolver::new(PnpConfig::default())?.solve_rig(&views)?;
    /// assert!((result.pose.translation() - truth.translation()).norm() < 1e-6);
    /// assert_eq!((result.num_inliers, result.views[1].num_inliers), (80, 40));
    /// # Ok::<(), rayemb_pnp::PnpError>(())
    /// ```
    pub fn solve_rig(&self, views: &[RigView<'_>]) -> Result<RigPnpResult, PnpError> {
        let cfg = self.config();
        let mut rig = lay_out(views, cfg)?;
        let m = cfg.sample_size;
        let magsac = MagsacLoss::new(cfg.threshold_px)?;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let mut sample = vec![0usize; m];
        // Running totals of the sampling views' counts (0 for the others), for a view choice
        // proportional to them: every correspondence is as likely to be drawn as in one pooled set.
        let mut cumulative = Vec::with_capacity(rig.len());
        let mut running = 0;
        for view in &rig {
            running += if view.sampler.is_some() { view.problem.len() } else { 0 };
            cumulative.push(running);
        }
        let total: usize = rig.iter().map(|v| v.problem.len()).sum();

        let mut best: Option<Scored> = None;
        let mut outside: Option<Scored> = None;
        let mut out_of_range = 0;
        let mut max_iterations = cfg.max_iterations;
        let (mut iterations, mut local_optimisations) = (0, 0);
        while iterations < max_iterations {
            iterations += 1;
            let pick = rng.random_range(0..running);
            let v = cumulative.partition_point(|&c| c <= pick);
            let Some(sampler) = rig[v].sampler.as_mut() else { continue };
            sampler.sample(&mut rng, &mut sample);
            let view = &rig[v];
            if m == 4 && flat_sample(&view.problem, &sample) {
                continue;
            }
            // Mirrored solutions are dropped with the degenerate ones (see the module docs).
            let Ok(camera_pose) = solve_kernel(&view.problem, sample.iter().map(|&i| (i, 1.0)), true) else {
                continue;
            };
            let pose = camera_pose.then(&view.rig_from_camera);
            if !in_depth_range(&rig, &pose, cfg.depth_range_mm) {
                out_of_range += 1;
                // Scored only to tell a wrong range from no consensus at the end.
                let bound = outside.map_or(f64::INFINITY, |o| o.loss);
                if let Some(s) = score(&rig, &magsac, &pose, bound) {
                    outside = Some(s);
                }
                continue;
            }
            let bound = best.map_or(f64::INFINITY, |b| b.loss);
            let Some(mut candidate) = score(&rig, &magsac, &pose, bound) else { continue };
            if cfg.local_optimisation_iterations > 0 {
                local_optimisations += 1;
                candidate = local_optimisation(
                    &mut rig,
                    &magsac,
                    candidate,
                    v,
                    cfg.local_optimisation_iterations,
                    cfg.depth_range_mm,
                );
            }
            best = Some(candidate);
            max_iterations = required_iterations(candidate.inliers, total, m, cfg.confidence, cfg.max_iterations);
        }

        let found = consensus(best, outside, cfg.depth_range_mm, m, out_of_range, iterations)?;
        let (polished, mut fits) = match cfg.final_fit {
            FinalFit::MaximumLikelihood => polish_likelihood(&mut rig, &magsac, found, cfg),
            FinalFit::SigmaConsensus => {
                let p = polish_sigma_consensus(&mut rig, &magsac, found, cfg);
                (p, view_fits(&mut rig, &magsac, &p.pose))
            }
        };
        let polished = if in_depth_range(&rig, &polished.pose, cfg.depth_range_mm) {
            polished
        } else {
            // The polish left the range: keep the consensus pose.
            fits = view_fits(&mut rig, &magsac, &found.pose);
            found
        };
        let views: Vec<RigViewFit> = rig
            .into_iter()
            .zip(fits)
            .map(|(view, (num_inliers, rmse_px))| RigViewFit { weights: view.weights, num_inliers, rmse_px })
            .collect();
        Ok(RigPnpResult {
            pose: polished.pose,
            num_inliers: views.iter().map(|v| v.num_inliers).sum(),
            views,
            loss: polished.loss,
            iterations,
            local_optimisations,
        })
    }
}

/// Validates the views and lays each out with its sampler and buffers.
fn lay_out(views: &[RigView<'_>], cfg: &PnpConfig) -> Result<Vec<View>, PnpError> {
    if views.is_empty() {
        return Err(PnpError::NoViews);
    }
    let required = cfg.sample_size.max(4);
    let mut rig = Vec::with_capacity(views.len());
    // The largest view that has enough correspondences but cannot sample, and why.
    let mut unusable: Option<(usize, PnpError)> = None;
    for (index, view) in views.iter().enumerate() {
        let camera_from_rig = view.camera_from_rig;
        let matrix = camera_from_rig.to_matrix4();
        if let Some(value) = matrix.iter().find(|x| !x.is_finite()) {
            return Err(PnpError::NonFinite { what: "camera_from_rig", index, value: *value });
        }
        let c = view.correspondences;
        let (problem, sampler) = match Problem::new(c, &view.intrinsics, cfg.sample_size) {
            Ok(problem) => {
                let sampler = match cfg.sampling {
                    Sampling::Uniform => Sampler::Uniform { n: problem.len() },
                    Sampling::Prosac => {
                        Sampler::Prosac(Prosac::new(c.scores().ok_or(PnpError::MissingScores)?, cfg.sample_size))
                    }
                };
                (problem, Some(sampler))
            }
            Err(e) => {
                if c.len() >= required && unusable.as_ref().is_none_or(|(n, _)| c.len() > *n) {
                    unusable = Some((c.len(), e));
                }
                (Problem::scoring_only(c, &view.intrinsics), None)
            }
        };
        let n = problem.len();
        rig.push(View {
            problem,
            camera_from_rig,
            rig_from_camera: camera_from_rig.inverse(),
            adjoint: adjoint(&camera_from_rig),
            sampler,
            weights: vec![0.0; n],
            residuals: vec![0.0; n],
        });
    }
    if rig.iter().all(|v| v.sampler.is_none()) {
        if let Some((_, e)) = unusable {
            return Err(e);
        }
        let got = views.iter().map(|v| v.correspondences.len()).max().unwrap_or(0);
        return Err(PnpError::TooFewCorrespondences { got, required });
    }
    Ok(rig)
}

/// The adjoint of `t = (R, p)` for `δ = [ρ; φ]`: `t exp(δ) t⁻¹ = exp(Ad δ)`, `Ad = [R, [p]x R; 0, R]`.
fn adjoint(t: &Pose) -> Matrix6<f64> {
    let r = t.rotation().matrix();
    let p = t.translation();
    let px = Matrix3::new(0.0, -p.z, p.y, p.z, 0.0, -p.x, -p.y, p.x, 0.0);
    let mut ad = Matrix6::zeros();
    ad.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
    ad.fixed_view_mut::<3, 3>(0, 3).copy_from(&(px * r));
    ad.fixed_view_mut::<3, 3>(3, 3).copy_from(r);
    ad
}

/// Whether the rig pose puts every non-empty view's centroid at a depth within `range` (mm) of
/// that view's camera; any depth is when there is no range.
fn in_depth_range(rig: &[View], pose: &Pose, range: Option<[f64; 2]>) -> bool {
    range.is_none_or(|[near, far]| {
        rig.iter().filter(|v| v.problem.len() > 0).all(|v| {
            let [x, y, z] = v.problem.frame.cw[0];
            let depth = v.camera_from_rig.apply(&pose.apply(&Point3::new(x, y, z))).z;
            (near..=far).contains(&depth)
        })
    })
}

/// The MAGSAC++ loss of the rig pose summed over every view, and the inlier count; `None` as soon
/// as the running sum reaches `bound`. Each view through the single camera's hot loop.
fn score(rig: &[View], magsac: &MagsacLoss, pose: &Pose, bound: f64) -> Option<Scored> {
    let (mut loss, mut inliers) = (0.0, 0);
    for view in rig {
        let p = &view.problem;
        let points = Points { x: &p.x, y: &p.y, z: &p.z, u: &p.u, v: &p.v };
        let (l, k) = score_points(points, &p.intrinsics, magsac, &view.camera_pose(pose), bound - loss, None, 1.0)?;
        loss += l;
        inliers += k;
    }
    Some(Scored { pose: *pose, loss, inliers })
}

/// Fills every view's weights with the MAGSAC++ weights at the rig pose; returns the inlier count.
fn fill_rig_weights(rig: &mut [View], magsac: &MagsacLoss, pose: &Pose) -> usize {
    rig.iter_mut().map(|v| fill_weights(&v.problem, magsac, &v.camera_pose(pose), &mut v.weights).0).sum()
}

/// Every view's MAGSAC++ weights at the rig pose, with its inlier count and RMSE (px).
fn view_fits(rig: &mut [View], magsac: &MagsacLoss, pose: &Pose) -> Vec<(usize, f64)> {
    rig.iter_mut().map(|v| fill_weights(&v.problem, magsac, &v.camera_pose(pose), &mut v.weights)).collect()
}

/// The weighted squared reprojection error (px^2) of the rig pose over every view, each view's
/// correspondences weighted by its `weights`.
fn joint_cost(rig: &[View], pose: &Pose) -> f64 {
    rig.iter().map(|v| cost(&v.problem, &v.camera_pose(pose), weighted(&v.weights))).sum()
}

/// The joint Gauss-Newton system for the left update of the rig pose: each view's system at its
/// camera pose, carried through the adjoint of its `camera_from_rig`.
fn joint_normal_equations(rig: &[View], pose: &Pose) -> (Matrix6<f64>, Vector6<f64>) {
    let (mut h, mut g) = (Matrix6::zeros(), Vector6::zeros());
    for v in rig {
        let (hv, gv) = normal_equations(&v.problem, &v.camera_pose(pose), weighted(&v.weights));
        let at = v.adjoint.transpose();
        h += at * hv * v.adjoint;
        g += at * gv;
    }
    (h, g)
}

/// Levenberg-Marquardt on the rig pose over every view at once, with the views' weights.
fn joint_refine(rig: &[View], initial: Pose, max_iterations: usize) -> LmOutcome {
    levenberg_marquardt(initial, max_iterations, |p| joint_cost(rig, p), |p| joint_normal_equations(rig, p))
}

/// Joint σ-consensus++: reweight every view with the MAGSAC++ weights of the current rig pose and
/// refit over all of them, keeping the refit while it lowers the summed loss. The first refit
/// starts from a weighted EPnP of the sampled view's consensus set (a fresh, global estimate; the
/// other views cannot enter a single-camera EPnP), falling back to the current pose when that
/// start does not lower the loss.
fn local_optimisation(
    rig: &mut [View],
    magsac: &MagsacLoss,
    start: Scored,
    sampled: usize,
    iterations: usize,
    depth_range: Option<[f64; 2]>,
) -> Scored {
    let mut current = start;
    for it in 0..iterations {
        if fill_rig_weights(rig, magsac, &current.pose) < MIN_REFIT_POINTS {
            break;
        }
        let attempt = |from: Pose| {
            let refined = joint_refine(rig, from, LO_LM_STEPS);
            if !in_depth_range(rig, &refined.pose, depth_range) {
                return None;
            }
            score(rig, magsac, &refined.pose, current.loss)
        };
        let fresh = if it == 0 {
            let view = &rig[sampled];
            solve_kernel(&view.problem, weighted(&view.weights), false)
                .ok()
                .and_then(|camera_pose| attempt(camera_pose.then(&view.rig_from_camera)))
        } else {
            None
        };
        let Some(next) = fresh.or_else(|| attempt(current.pose)) else { break };
        let gain = current.loss - next.loss;
        current = next;
        if gain < LO_MIN_GAIN {
            break;
        }
    }
    current
}

/// An inlier ratio's estimate from a posterior sum `sw` over `n` correspondences, kept off 0 and
/// 1 so that neither class vanishes (one half when `n < 2` says nothing).
fn inlier_ratio(sw: f64, n: usize) -> f64 {
    if n < 2 {
        return 0.5;
    }
    let n = n as f64;
    (sw / n).clamp(1.0 / n, 1.0 - 1.0 / n)
}

/// The joint maximum-likelihood polish ([`FinalFit::MaximumLikelihood`]): EM on truncated Gaussian
/// inliers, with one noise scale for all views, against uniform outliers over each view's own
/// pixel area with each view's own inlier ratio; each M-step a joint Levenberg-Marquardt fit.
/// Leaves the final posteriors in the views' weights and returns each view's count and RMSE.
fn polish_likelihood(
    rig: &mut [View],
    magsac: &MagsacLoss,
    start: Scored,
    cfg: &PnpConfig,
) -> (Scored, Vec<(usize, f64)>) {
    let tau2 = magsac.threshold() * magsac.threshold();
    let floor2 = (SIGMA_FLOOR_RATIO * magsac.threshold()).powi(2);
    let total: usize = rig.iter().map(|v| v.problem.len()).sum();
    let mut pose = start.pose;
    for v in rig.iter_mut() {
        squared_residuals(&v.problem, &v.camera_pose(&pose), &mut v.residuals);
    }
    // Start from the median residual within the threshold over all views (a Rayleigh median is
    // 1.1774 sigma).
    let mut within: Vec<f64> = rig.iter().flat_map(|v| v.residuals.iter().copied().filter(|r| *r < tau2)).collect();
    let median2 = if within.is_empty() {
        tau2
    } else {
        let k = within.len() / 2;
        *within.select_nth_unstable_by(k, f64::total_cmp).1
    };
    let mut sigma2 = (median2 / (2.0 * std::f64::consts::LN_2)).max(floor2);
    let mut ratios: Vec<f64> = rig
        .iter()
        .map(|v| inlier_ratio(v.residuals.iter().filter(|r| **r < tau2).count() as f64, v.problem.len()))
        .collect();
    let e_step = |rig: &mut [View], sigma2: f64, ratios: &[f64]| -> Vec<(usize, f64)> {
        rig.iter_mut()
            .zip(ratios)
            .map(|(v, &inlier_ratio)| {
                let area = v.problem.pixel_area.max(4.0 * tau2);
                NoiseModel { sigma2, inlier_ratio }.posteriors(&v.residuals, tau2, area, &mut v.weights)
            })
            .collect()
    };
    for _ in 0..cfg.polish_iterations {
        let count: usize = e_step(rig, sigma2, &ratios).iter().map(|c| c.0).sum();
        if count < MIN_REFIT_POINTS {
            break;
        }
        let refined = joint_refine(rig, pose, cfg.lm_iterations);
        let (rot, trans) = pose_gap(&pose, &refined.pose);
        pose = refined.pose;
        let (mut sw, mut swr) = (0.0, 0.0);
        for (v, ratio) in rig.iter_mut().zip(ratios.iter_mut()) {
            squared_residuals(&v.problem, &v.camera_pose(&pose), &mut v.residuals);
            let (mut sw_v, mut swr_v) = (0.0, 0.0);
            for (w, r2) in v.weights.iter().zip(&v.residuals) {
                if *w > 0.0 {
                    sw_v += w;
                    swr_v += w * r2;
                }
            }
            *ratio = inlier_ratio(sw_v, v.problem.len());
            sw += sw_v;
            swr += swr_v;
        }
        let before = sigma2;
        if sw > 0.0 {
            sigma2 = NoiseModel { sigma2, inlier_ratio: 0.5 }.sigma2_estimate(sw, swr, tau2, floor2);
        }
        if rot < 1e-10 && trans < 1e-8 && (sigma2 - before).abs() <= 1e-9 * before {
            break;
        }
    }
    let fits = e_step(rig, sigma2, &ratios);
    let count: usize = fits.iter().map(|c| c.0).sum();
    if count < MIN_REFIT_POINTS.min(total) {
        // The fit collapsed: keep the consensus pose.
        return (start, view_fits(rig, magsac, &start.pose));
    }
    let scored = score(rig, magsac, &pose, f64::INFINITY).unwrap_or(Scored { pose, loss: f64::INFINITY, inliers: 0 });
    (scored, fits)
}

/// The joint σ-consensus++ polish ([`FinalFit::SigmaConsensus`]): iteratively reweighted joint
/// Levenberg-Marquardt on the MAGSAC++ weights, kept only if it does not raise the summed loss.
fn polish_sigma_consensus(rig: &mut [View], magsac: &MagsacLoss, start: Scored, cfg: &PnpConfig) -> Scored {
    let mut pose = start.pose;
    for _ in 0..cfg.polish_iterations {
        if fill_rig_weights(rig, magsac, &pose) < MIN_REFIT_POINTS {
            break;
        }
        let refined = joint_refine(rig, pose, cfg.lm_iterations);
        let (rot, trans) = pose_gap(&pose, &refined.pose);
        pose = refined.pose;
        if rot < 1e-10 && trans < 1e-8 {
            break;
        }
    }
    match score(rig, magsac, &pose, f64::INFINITY) {
        Some(s) if s.loss <= start.loss + 1e-9 => s,
        _ => start,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point2, Vector3};
    use rayemb_geom::Detector;

    /// A biplane-like rig: camera 0 is the rig frame, looking along +z at the object 850 mm away;
    /// camera 1 looks at the same point along the rig's -x from `side_mm` away, 90 degrees round.
    fn cameras(side_mm: f64) -> Vec<Pose> {
        let r = Matrix3::new(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0);
        let side = Pose::from_matrix3(&r, -(r * Vector3::new(side_mm, 0.0, 850.0))).unwrap_or_else(|e| panic!("{e}"));
        vec![Pose::identity(), side]
    }

    fn intrinsics() -> Intrinsics {
        Intrinsics::from_detector(&Detector::square(256, 300.0, 1020.0).unwrap_or_else(|e| panic!("{e}")))
    }

    /// One view's correspondences of points in a 120 mm cube about the object origin: a fraction
    /// `outliers` uniform over the 256 px image, the rest seen by `camera ∘ truth` with Gaussian
    /// noise `noise` px. Returns them (scored, inliers higher) and the inlier mask.
    fn view(
        n: usize,
        outliers: f64,
        noise: f64,
        truth: &Pose,
        camera: &Pose,
        rng: &mut ChaCha8Rng,
    ) -> (Correspondences, Vec<bool>) {
        let intr = intrinsics();
        let seen_by = truth.then(camera);
        let (mut pts, mut px, mut mask) = (Vec::new(), Vec::new(), Vec::new());
        while pts.len() < n {
            let p = Point3::new(
                rng.random_range(-60.0..60.0),
                rng.random_range(-60.0..60.0),
                rng.random_range(-60.0..60.0),
            );
            let Some(uv) = intr.project(&seen_by.apply(&p)) else { continue };
            if !(0.0..256.0).contains(&uv.x) || !(0.0..256.0).contains(&uv.y) {
                continue;
            }
            let good = rng.random_range(0.0..1.0) >= outliers;
            // Box-Muller for the Gaussian noise.
            let (a, b): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random_range(0.0..1.0));
            let g = (-2.0 * a.ln()).sqrt();
            let (dx, dy) = (g * (std::f64::consts::TAU * b).cos(), g * (std::f64::consts::TAU * b).sin());
            px.push(if good {
                Point2::new(uv.x + noise * dx, uv.y + noise * dy)
            } else {
                Point2::new(rng.random_range(0.0..256.0), rng.random_range(0.0..256.0))
            });
            pts.push(p);
            mask.push(good);
        }
        let scores: Vec<f64> =
            mask.iter().map(|g| if *g { 0.8 } else { 0.3 } + 0.3 * rng.random_range(0.0..1.0)).collect();
        let c = Correspondences::new(&pts, &px).and_then(|c| c.with_scores(&scores));
        (c.unwrap_or_else(|e| panic!("{e}")), mask)
    }

    /// A seeded truth (object -> rig) and `n` correspondences per camera.
    fn scene(
        n: usize,
        outliers: f64,
        noise: f64,
        cams: &[Pose],
        seed: u64,
    ) -> (Pose, Vec<(Correspondences, Vec<bool>)>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let truth = Pose::from_axis_angle(
            Vector3::new(rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5)),
            Vector3::new(
                rng.random_range(-10.0..10.0),
                rng.random_range(-10.0..10.0),
                850.0 + rng.random_range(-10.0..10.0),
            ),
        );
        let views = cams.iter().map(|cam| view(n, outliers, noise, &truth, cam, &mut rng)).collect();
        (truth, views)
    }

    fn rig_views<'a>(views: &'a [(Correspondences, Vec<bool>)], cams: &[Pose]) -> Vec<RigView<'a>> {
        views
            .iter()
            .zip(cams)
            .map(|((c, _), cam)| RigView { correspondences: c, intrinsics: intrinsics(), camera_from_rig: *cam })
            .collect()
    }

    /// Depth error (mm) of the object origin along camera 0's (the rig's) optical axis.
    fn depth_error(truth: &Pose, pose: &Pose) -> f64 {
        (truth.apply(&Point3::origin()).z - pose.apply(&Point3::origin()).z).abs()
    }

    #[test]
    fn a_second_view_fixes_the_depth_one_camera_sees_poorly() -> Result<(), PnpError> {
        let cams = cameras(850.0);
        let solver = PnpSolver::new(PnpConfig::default())?;
        let (mut single2, mut rig2) = (0.0, 0.0);
        const SEEDS: u64 = 4;
        for seed in 0..SEEDS {
            let (truth, views) = scene(300, 0.4, 0.5, &cams, seed);
            let single = solver.solve(&views[0].0, &intrinsics())?;
            let rig = solver.solve_rig(&rig_views(&views, &cams))?;
            let (ds, dr) = (depth_error(&truth, &single.pose), depth_error(&truth, &rig.pose));
            eprintln!(
                "seed {seed}: depth error single {ds:.4} mm, rig {dr:.4} mm; lateral {:.4}",
                (truth.translation() - rig.pose.translation()).xy().norm()
            );
            single2 += ds * ds;
            rig2 += dr * dr;
            for (k, ((_, mask), fit)) in views.iter().zip(&rig.views).enumerate() {
                let mean = |want: bool| {
                    let w: Vec<f64> =
                        mask.iter().zip(&fit.weights).filter(|(m, _)| **m == want).map(|(_, w)| *w).collect();
                    w.iter().sum::<f64>() / w.len() as f64
                };
                let (inlier_weight, outlier_weight) = (mean(true), mean(false));
                eprintln!(
                    "  view {k}: mean weight inliers {inlier_weight:.4}, outliers {outlier_weight:.4}, rmse {:.3}",
                    fit.rmse_px
                );
                assert!(
                    inlier_weight > 0.9 && outlier_weight < 0.02,
                    "seed {seed} view {k}: {inlier_weight} vs {outlier_weight}"
                );
                assert!(fit.rmse_px < 3.0 * 0.5, "seed {seed} view {k}: {} px", fit.rmse_px);
            }
        }
        let n = SEEDS as f64;
        let (single, rig) = ((single2 / n).sqrt(), (rig2 / n).sqrt());
        eprintln!("RMS depth error: single {single:.4} mm, rig {rig:.4} mm");
        assert!(rig < 0.3 && rig < single / 5.0, "RMS depth error: single {single} mm, rig {rig} mm");
        Ok(())
    }

    #[test]
    fn one_view_as_a_rig_matches_the_single_camera_solve() -> Result<(), PnpError> {
        let cams = cameras(850.0);
        for (seed, final_fit) in [(5, FinalFit::MaximumLikelihood), (6, FinalFit::SigmaConsensus)] {
            let (truth, views) = scene(300, 0.4, 0.5, &cams[..1], seed);
            let solver = PnpSolver::new(PnpConfig::default().with_final_fit(final_fit))?;
            let single = solver.solve(&views[0].0, &intrinsics())?;
            let rig = solver.solve_rig(&rig_views(&views, &cams[..1]))?;
            let (rot, trans) = pose_gap(&single.pose, &rig.pose);
            let (_, off) = pose_gap(&truth, &single.pose);
            eprintln!("{final_fit:?}: rig vs single {rot:.2e} rad {trans:.2e} mm (single vs truth {off:.3} mm)");
            // Both converge to the same optimum of the same cost: far closer than either is to the truth.
            assert!(rot < 1e-6 && trans < 1e-3 && trans < 1e-2 * off, "{final_fit:?}: {rot} rad, {trans} mm");
            assert_eq!(rig.num_inliers, single.num_inliers);
            assert_eq!(rig.views[0].num_inliers, single.num_inliers);
            let gap = rig.views[0].weights.iter().zip(&single.weights).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            assert!(gap < 1e-4, "{final_fit:?}: weights differ by {gap}");
            assert!((rig.loss - single.loss).abs() < 1e-3 * single.loss, "{} vs {}", rig.loss, single.loss);
        }
        Ok(())
    }

    #[test]
    fn a_view_too_small_to_sample_still_counts() -> Result<(), PnpError> {
        let cams = cameras(850.0);
        let (truth, views) = scene(300, 0.4, 0.5, &cams, 7);
        // Two exact correspondences in camera 1: too few to sample, still scored and fitted.
        let tiny_points = [Point3::new(30.0, -20.0, 10.0), Point3::new(-40.0, 25.0, -15.0)];
        let project = |p: &Point3<f64>| intrinsics().project(&truth.then(&cams[1]).apply(p));
        let tiny_pixels: Vec<Point2<f64>> = tiny_points.iter().filter_map(project).collect();
        let tiny = Correspondences::new(&tiny_points, &tiny_pixels)?;
        let rig = [
            RigView { correspondences: &views[0].0, intrinsics: intrinsics(), camera_from_rig: cams[0] },
            RigView { correspondences: &tiny, intrinsics: intrinsics(), camera_from_rig: cams[1] },
        ];
        let solver = PnpSolver::new(PnpConfig::default())?;
        let r = solver.solve_rig(&rig)?;
        assert_eq!(r.views.len(), 2);
        assert_eq!(r.views[1].weights.len(), 2);
        assert_eq!(r.views[1].num_inliers, 2, "{:?}", r.views[1]);
        assert_eq!(r.num_inliers, r.views[0].num_inliers + 2);
        let (_, trans) = pose_gap(&truth, &r.pose);
        assert!(trans < 2.0, "{trans} mm");

        // Nothing to sample anywhere: the largest view's count is named.
        let few = Correspondences::new(&views[0].0.points()[..3], &views[0].0.pixels()[..3])?;
        let small = [rig[1], RigView { correspondences: &few, ..rig[0] }];
        assert_eq!(solver.solve_rig(&small).unwrap_err(), PnpError::TooFewCorrespondences { got: 3, required: 4 });
        let cfg = PnpConfig::default().with_sample_size(6);
        let small = [RigView { correspondences: &views[0].0, ..rig[0] }];
        assert!(PnpSolver::new(cfg)?.solve_rig(&small).is_ok());
        assert_eq!(solver.solve_rig(&[]).unwrap_err(), PnpError::NoViews);
        // A line of points cannot sample; alone, its geometry error is reported.
        let line: Vec<_> = (0..8).map(|i| Point3::new(i as f64, 2.0 * i as f64, 3.0)).collect();
        let line = Correspondences::new(&line, &[Point2::new(10.0, 20.0); 8])?;
        let err = solver.solve_rig(&[RigView { correspondences: &line, ..rig[0] }]).unwrap_err();
        assert!(matches!(err, PnpError::CollinearPoints { .. }), "{err:?}");
        Ok(())
    }

    #[test]
    fn bad_rig_inputs_give_typed_errors() -> Result<(), PnpError> {
        let cams = cameras(850.0);
        let (_, views) = scene(50, 0.0, 0.0, &cams, 8);
        let mut rig = rig_views(&views, &cams);
        rig[1].camera_from_rig = Pose::from_axis_angle(Vector3::zeros(), Vector3::new(0.0, f64::NAN, 0.0));
        let solver = PnpSolver::new(PnpConfig::default())?;
        let err = solver.solve_rig(&rig).unwrap_err();
        assert!(matches!(err, PnpError::NonFinite { what: "camera_from_rig", index: 1, .. }), "{err:?}");
        let unscored = Correspondences::new(views[0].0.points(), views[0].0.pixels())?;
        let rig = [RigView { correspondences: &unscored, ..rig_views(&views, &cams)[0] }];
        let prosac = PnpSolver::new(PnpConfig::default().with_sampling(Sampling::Prosac))?;
        assert_eq!(prosac.solve_rig(&rig).unwrap_err(), PnpError::MissingScores);
        Ok(())
    }

    #[test]
    fn prosac_sampling_in_each_view_finds_the_pose() -> Result<(), PnpError> {
        let cams = cameras(850.0);
        let (truth, views) = scene(300, 0.7, 0.5, &cams, 9);
        let rig = rig_views(&views, &cams);
        let uniform = PnpSolver::new(PnpConfig::default())?.solve_rig(&rig)?;
        let prosac = PnpSolver::new(PnpConfig::default().with_sampling(Sampling::Prosac))?.solve_rig(&rig)?;
        for r in [&uniform, &prosac] {
            let (rot, trans) = pose_gap(&truth, &r.pose);
            eprintln!(
                "{rot:.2e} rad {trans:.3} mm, {} iterations, {} local optimisations",
                r.iterations, r.local_optimisations
            );
            assert!(rot < 5e-3 && trans < 0.5, "{rot} rad, {trans} mm");
        }
        let (rot, trans) = pose_gap(&uniform.pose, &prosac.pose);
        assert!(rot < 1e-6 && trans < 1e-3, "{rot} rad, {trans} mm");
        // PROSAC's first samples come from each view's best-scored matches, all inliers here: the
        // best pose is found at once, where uniform samples keep improving on it.
        assert!(
            prosac.local_optimisations <= 2 && prosac.local_optimisations < uniform.local_optimisations,
            "{} vs {}",
            prosac.local_optimisations,
            uniform.local_optimisations
        );
        Ok(())
    }

    #[test]
    fn the_depth_range_holds_in_every_camera() -> Result<(), PnpError> {
        // Camera 1 is 1200 mm from the object, camera 0 850 mm.
        let cams = cameras(1200.0);
        let (truth, views) = scene(200, 0.3, 0.5, &cams, 10);
        let rig = rig_views(&views, &cams);
        let solve = |range| PnpSolver::new(PnpConfig::default().with_depth_range_mm(range))?.solve_rig(&rig);
        let free = solve(None)?;
        let r = solve(Some([700.0, 1300.0]))?;
        let (_, trans) = pose_gap(&truth, &r.pose);
        assert!(trans < 0.5 && r.num_inliers == free.num_inliers, "{trans} mm");
        // Camera 0's depth fits [800, 900] and camera 1's [1100, 1300], never both: what comes
        // back keeps each view's centroid within the range, far from the truth.
        for range @ [near, far] in [[800.0, 900.0], [1100.0, 1300.0]] {
            match solve(Some(range)) {
                Ok(r) => {
                    for ((c, _), cam) in views.iter().zip(&cams) {
                        let n = c.len() as f64;
                        let centroid = Point3::from(c.points().iter().map(|p| p.coords).sum::<Vector3<f64>>() / n);
                        let depth = r.camera_pose(cam).apply(&centroid).z;
                        assert!((near..=far).contains(&depth), "{range:?}: depth {depth}");
                    }
                    assert!(2 * r.num_inliers < free.num_inliers, "{range:?}: {} inliers", r.num_inliers);
                }
                Err(err) => assert!(matches!(err, PnpError::OutsideDepthRange { .. }), "{range:?}: {err:?}"),
            }
        }
        let err = solve(Some([0.0, 500.0])).unwrap_err();
        assert!(matches!(err, PnpError::OutsideDepthRange { outside_inliers, .. } if outside_inliers > 200), "{err:?}");
        // Camera 0 alone is within [800, 900].
        let cfg = PnpConfig::default().with_depth_range_mm(Some([800.0, 900.0]));
        let alone = PnpSolver::new(cfg)?.solve_rig(&rig[..1])?;
        assert!(alone.num_inliers > 100);
        Ok(())
    }

    #[test]
    fn the_same_seed_gives_the_same_answer() -> Result<(), PnpError> {
        let cams = cameras(850.0);
        let (_, views) = scene(200, 0.5, 1.0, &cams, 11);
        let rig = rig_views(&views, &cams);
        let solver = PnpSolver::new(PnpConfig::default().with_seed(3))?;
        let (a, b) = (solver.solve_rig(&rig)?, solver.solve_rig(&rig)?);
        assert_eq!(a, b);
        let other = PnpSolver::new(PnpConfig::default().with_seed(4))?.solve_rig(&rig)?;
        let (rot, trans) = pose_gap(&a.pose, &other.pose);
        assert!(rot < 1e-4 && trans < 0.1, "seeds must agree on the answer, if not bit for bit: {rot} {trans}");
        Ok(())
    }

    #[test]
    fn the_adjoint_carries_a_perturbation_to_the_camera() {
        let c = Pose::from_axis_angle(Vector3::new(0.3, -1.2, 0.4), Vector3::new(850.0, -30.0, 900.0));
        let d = Vector6::new(2.0, -1.0, 0.5, 0.05, -0.02, 0.03);
        // C exp(δ) C⁻¹ = exp(Ad δ), exactly.
        let conjugated = c.inverse().then(&Pose::exp(&d)).then(&c);
        let (rot, trans) = pose_gap(&conjugated, &Pose::exp(&(adjoint(&c) * d)));
        assert!(rot < 1e-12 && trans < 1e-9, "{rot} {trans}");
    }

    #[test]
    fn the_joint_gradient_matches_finite_differences() -> Result<(), PnpError> {
        let cams = cameras(850.0);
        let (truth, views) = scene(60, 0.0, 0.5, &cams, 12);
        let mut rig = lay_out(&rig_views(&views, &cams), &PnpConfig::default())?;
        for (k, v) in rig.iter_mut().enumerate() {
            for (i, w) in v.weights.iter_mut().enumerate() {
                *w = 0.5 + 0.01 * ((i + 7 * k) % 50) as f64;
            }
        }
        let pose = truth.then(&Pose::exp(&Vector6::new(1.0, -2.0, 3.0, 0.01, -0.02, 0.015)));
        let (h, g) = joint_normal_equations(&rig, &pose);
        for k in 0..6 {
            // g = J^T W r = ½ d(cost)/dδ for the left update.
            let step = if k < 3 { 1e-4 } else { 1e-7 };
            let mut d = Vector6::zeros();
            d[k] = step;
            let plus = joint_cost(&rig, &pose.then(&Pose::exp(&d)));
            let minus = joint_cost(&rig, &pose.then(&Pose::exp(&(-d))));
            let numeric = (plus - minus) / (4.0 * step);
            assert!((numeric - g[k]).abs() < 1e-4 * g[k].abs().max(1.0), "{k}: {numeric} vs {}", g[k]);
        }
        // Summing the views' gradients without the adjoints gives another one: the check above
        // sees the transform.
        let (_, g1) = normal_equations(&rig[1].problem, &rig[1].camera_pose(&pose), weighted(&rig[1].weights));
        let (_, g0) = normal_equations(&rig[0].problem, &rig[0].camera_pose(&pose), weighted(&rig[0].weights));
        assert!((g0 + g1 - g).norm() > 1e-3 * g.norm(), "the adjoint must matter here");
        assert!(h.symmetric_eigenvalues().min() > 0.0);
        Ok(())
    }
}
