//! The robust solver: EPnP on minimal samples (uniform or PROSAC), scored by MAGSAC++ behind a
//! sequential probability ratio test, with σ-consensus++ local optimisation on every new best pose,
//! an adaptive iteration count, and a final iteratively reweighted Levenberg-Marquardt polish
//! ([`FinalFit`]).

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rayemb_geom::Pose;
use serde::{Deserialize, Serialize};

use crate::config::{FinalFit, PnpConfig, Sampling};
use crate::correspondence::Correspondences;
use crate::epnp::{EpnpFailure, solve_kernel};
use crate::error::PnpError;
use crate::lm::refine_kernel;
use crate::magsac::MagsacLoss;
use crate::problem::{Mode, Problem, pose_gap};
use crate::sampler::{Prosac, Sampler, required_iterations};
use rayemb_geom::Intrinsics;

/// Levenberg-Marquardt steps inside one σ-consensus++ iteration: the weights change at every
/// iteration, so a few steps suffice.
pub(crate) const LO_LM_STEPS: usize = 5;
/// σ-consensus++ stops when an iteration lowers the loss by less than this (in outlier units).
pub(crate) const LO_MIN_GAIN: f64 = 1e-4;
/// Fewest correspondences with a positive weight for a non-minimal refit.
pub(crate) const MIN_REFIT_POINTS: usize = 6;
/// The final fit's smallest noise scale, as a fraction of the threshold: exact data must not shrink
/// the inlier cut to nothing.
pub(crate) const SIGMA_FLOOR_RATIO: f64 = 1e-3;
/// The sequential test's decision threshold on the likelihood ratio (Wald's `A`).
const SPRT_DECISION: f64 = 1000.0;
/// A minimal sample whose tetrahedron is flatter than this (relative to the point cloud's
/// principal spreads) cannot fix the pose.
const FLAT_SAMPLE_RATIO: f64 = 1e-6;

/// What the robust solver found.
///
/// ```
/// # use rayemb_pnp::PnpResult;
/// fn summary(r: &PnpResult) -> String {
///     format!("{} inliers, {:.2} px RMSE after {} iterations", r.num_inliers, r.rmse_px, r.iterations)
/// }
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PnpResult {
    /// The pose: object (CT world) frame to camera.
    pub pose: Pose,
    /// The final fit's weight of every correspondence, in input order, in `[0, 1]`; 0 for
    /// outliers. With [`FinalFit::MaximumLikelihood`] the posterior probability of being an inlier,
    /// with [`FinalFit::SigmaConsensus`] the MAGSAC++ weight (1 for a perfect fit, falling to 0 at
    /// the threshold).
    pub weights: Vec<f64>,
    /// Correspondences with a positive weight (all within the threshold of `pose`).
    pub num_inliers: usize,
    /// Root-mean-square reprojection error of those inliers (px).
    pub rmse_px: f64,
    /// The MAGSAC++ loss of `pose`: the number of outliers plus each inlier's fraction (lower is
    /// better).
    pub loss: f64,
    /// Minimal samples drawn.
    pub iterations: usize,
    /// σ-consensus++ runs (one per new best pose).
    pub local_optimisations: usize,
}

impl PnpResult {
    /// Whether correspondence `i` is an inlier (positive weight).
    ///
    /// ```
    /// # use rayemb_pnp::PnpResult;
    /// # let r = PnpResult { pose: rayemb_geom::Pose::identity(), weights: vec![0.5, 0.0], num_inliers: 1,
    /// #     rmse_px: 1.0, loss: 1.5, iterations: 1, local_optimisations: 0 };
    /// assert!(r.is_inlier(0) && !r.is_inlier(1) && !r.is_inlier(7));
    /// ```
    pub fn is_inlier(&self, i: usize) -> bool {
        self.weights.get(i).is_some_and(|w| *w > 0.0)
    }
}

/// The robust PnP solver with its configuration.
///
/// ```
/// use rayemb_pnp::{Correspondences, Intrinsics, PnpConfig, PnpSolver};
/// use rayemb_geom::Pose;
/// use rayemb_pnp::nalgebra::{Point2, Point3, Vector3};
///
/// let intr = Intrinsics::new(761.6, 761.6, 112.0, 112.0)?;
/// let truth = Pose::from_axis_angle(Vector3::new(0.2, -0.4, 0.1), Vector3::new(10.0, -5.0, 850.0));
/// let mut points = Vec::new();
/// let mut pixels = Vec::new();
/// for i in 0..200 {
///     let t = i as f64;
///     let p = Point3::new(120.0 * (0.37 * t).sin(), 90.0 * (0.73 * t).cos(), 80.0 * (1.31 * t).sin());
///     let uv = intr.project(&truth.apply(&p)).unwrap();
///     // Every third match is wrong.
///     let uv = if i % 3 == 0 { Point2::new((37.0 * t) % 224.0, (91.0 * t) % 224.0) } else { uv };
///     points.push(p);
///     pixels.push(uv);
/// }
/// let solver = PnpSolver::new(PnpConfig::default().with_threshold_px(4.0))?;
/// let result = solver.solve(&Correspondences::new(&points, &pixels)?, &intr)?;
/// // Rotation gap as |R - R_true| (an acos of the trace loses precision near 0).
/// let rot = (result.pose.rotation().matrix() - truth.rotation().matrix()).norm();
/// let trans = (result.pose.translation() - truth.translation()).norm();
/// assert!(rot < 1e-6 && trans < 1e-3);
/// assert!(result.num_inliers >= 133 && !result.is_inlier(3));
/// # Ok::<(), rayemb_pnp::PnpError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PnpSolver {
    config: PnpConfig,
}

/// A pose with its MAGSAC++ loss and inlier count.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Scored {
    pub(crate) pose: Pose,
    pub(crate) loss: f64,
    pub(crate) inliers: usize,
}

impl PnpSolver {
    /// A solver with a validated configuration.
    ///
    /// ```
    /// use rayemb_pnp::{PnpConfig, PnpSolver};
    /// assert!(PnpSolver::new(PnpConfig::default().with_sample_size(3)).is_err());
    /// ```
    pub fn new(config: PnpConfig) -> Result<Self, PnpError> {
        config.validate()?;
        Ok(Self { config })
    }

    /// The configuration.
    ///
    /// ```
    /// use rayemb_pnp::{PnpConfig, PnpSolver};
    /// assert_eq!(PnpSolver::new(PnpConfig::default())?.config().max_iterations, 10_000);
    /// # Ok::<(), rayemb_pnp::PnpError>(())
    /// ```
    pub fn config(&self) -> &PnpConfig {
        &self.config
    }

    /// The pose (object / CT world to camera) best explaining the correspondences.
    ///
    /// Errors: too few correspondences, coincident or collinear 3D points, PROSAC without scores,
    /// points that only a camera looking backwards would see ([`PnpError::BehindCamera`]: a
    /// mirror pose that explains more correspondences than any pose in front, at a lower loss),
    /// and no pose with at least `sample_size` inliers ([`PnpError::NoConsensus`]).
    ///
    /// ```
    /// use rayemb_pnp::{Correspondences, Intrinsics, PnpConfig, PnpError, PnpSolver};
    /// use rayemb_pnp::nalgebra::{Point2, Point3};
    /// let c = Correspondences::new(&[Point3::origin(); 3], &[Point2::origin(); 3])?;
    /// let intr = Intrinsics::new(800.0, 800.0, 0.0, 0.0)?;
    /// let err = PnpSolver::new(PnpConfig::default())?.solve(&c, &intr).unwrap_err();
    /// assert!(matches!(err, PnpError::TooFewCorrespondences { got: 3, required: 4 }));
    /// # Ok::<(), PnpError>(())
    /// ```
    pub fn solve(&self, correspondences: &Correspondences, intrinsics: &Intrinsics) -> Result<PnpResult, PnpError> {
        self.solve_checked(correspondences, intrinsics, true)
    }

    /// [`solve`](Self::solve) without the mirror check: the pose in front that best explains the
    /// correspondences, even where a pose behind the camera explains them better (which
    /// [`solve`](Self::solve) reports as [`PnpError::BehindCamera`]). For a caller that can
    /// judge the pose by other means: a registration checks it against the X-ray's pixels.
    /// Where no mirror explains the points better, it is [`solve`](Self::solve).
    ///
    /// ```
    /// use rayemb_pnp::{Correspondences, Intrinsics, PnpConfig, PnpSolver, Pose};
    /// use rayemb_pnp::nalgebra::{Point3, Vector3};
    /// let truth = Pose::from_axis_angle(Vector3::new(0.1, -0.2, 0.05), Vector3::new(5.0, -8.0, 900.0));
    /// let intr = Intrinsics::new(800.0, 800.0, 128.0, 128.0)?;
    /// let spread = |i: usize, k: usize| ((i * k) % 97) as f64 / 96.0 - 0.5;
    /// let points: Vec<_> = (0..60).map(|i| Point3::new(200.0 * spread(i, 31), 160.0 * spread(i, 57), 150.0 * spread(i, 71))).collect();
    /// let pixels: Vec<_> = points.iter().map(|p| intr.project(&truth.apply(p)).unwrap()).collect();
    /// let c = Correspondences::new(&points, &pixels)?;
    /// let solver = PnpSolver::new(PnpConfig::default())?;
    /// let (a, b) = (solver.solve(&c, &intr)?, solver.solve_in_front(&c, &intr)?);
    /// assert_eq!(a.pose, b.pose);
    /// assert!(b.pose.distance(&truth).1 < 1.0);
    /// # Ok::<(), rayemb_pnp::PnpError>(())
    /// ```
    pub fn solve_in_front(
        &self,
        correspondences: &Correspondences,
        intrinsics: &Intrinsics,
    ) -> Result<PnpResult, PnpError> {
        self.solve_checked(correspondences, intrinsics, false)
    }

    fn solve_checked(
        &self,
        correspondences: &Correspondences,
        intrinsics: &Intrinsics,
        mirror_check: bool,
    ) -> Result<PnpResult, PnpError> {
        let cfg = &self.config;
        let problem = Problem::new(correspondences, intrinsics, cfg.sample_size)?;
        let sampler = match cfg.sampling {
            Sampling::Uniform => Sampler::Uniform { n: problem.len() },
            Sampling::Prosac => {
                Sampler::Prosac(Prosac::new(correspondences.scores().ok_or(PnpError::MissingScores)?, cfg.sample_size))
            }
        };
        self.solve_problem(&problem, sampler, mirror_check)
    }

    fn solve_problem(
        &self,
        problem: &Problem,
        mut sampler: Sampler,
        mirror_check: bool,
    ) -> Result<PnpResult, PnpError> {
        let cfg = &self.config;
        let n = problem.len();
        let m = cfg.sample_size;
        let magsac = MagsacLoss::new(cfg.threshold_px)?;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        // Every buffer the loop needs, allocated once.
        let mut sample = vec![0usize; m];
        let mut weights = vec![0.0f64; n];
        let mut residuals = vec![0.0f64; n];
        let mut inlier_mask = vec![false; n];

        let points = Shuffled::new(problem, &mut rng);
        // A wrong pose puts a point within the threshold about as often as the threshold's disc
        // covers the image (at least 1 %).
        let delta = (std::f64::consts::PI * magsac.threshold().powi(2) / problem.pixel_area.max(1.0)).max(0.01);
        let mut sprt: Option<Sprt> = None;
        let mut best: Option<Scored> = None;
        let mut max_iterations = cfg.max_iterations;
        let (mut iterations, mut local_optimisations) = (0, 0);
        // The best explanation with every point behind the camera, to recognise mirrored input.
        let mut behind: Option<Scored> = None;
        // The best pose the depth range dropped, and how many it dropped.
        let mut outside: Option<Scored> = None;
        let mut out_of_range = 0;
        while iterations < max_iterations {
            iterations += 1;
            sampler.sample(&mut rng, &mut sample);
            if m == 4 && flat_sample(problem, &sample) {
                continue;
            }
            let pose = match solve_kernel(problem, sample.iter().map(|&i| (i, 1.0)), true) {
                Ok(pose) if !in_depth_range(problem, &pose, cfg.depth_range_mm) => {
                    out_of_range += 1;
                    // Scored only to tell mirrored input and a wrong range apart at the end.
                    let bound = outside.map_or(f64::INFINITY, |b| b.loss);
                    if let Some(s) = score(&points, problem, &magsac, &pose, bound, None, 1.0) {
                        outside = Some(s);
                    }
                    continue;
                }
                Ok(pose) => pose,
                Err(EpnpFailure::Mirrored(pose)) => {
                    let bound = behind.map_or(f64::INFINITY, |b| b.loss);
                    if let Some(s) = score(&points, problem, &magsac, &pose, bound, sprt.as_ref(), -1.0) {
                        behind = Some(s);
                    }
                    continue;
                }
                Err(EpnpFailure::Degenerate) => continue,
            };
            let bound = best.map_or(f64::INFINITY, |b| b.loss);
            let Some(mut candidate) = score(&points, problem, &magsac, &pose, bound, sprt.as_ref(), 1.0) else {
                continue;
            };
            if cfg.local_optimisation_iterations > 0 {
                local_optimisations += 1;
                candidate = local_optimisation(
                    &points,
                    problem,
                    &magsac,
                    candidate,
                    &mut weights,
                    cfg.local_optimisation_iterations,
                    cfg.depth_range_mm,
                );
            }
            best = Some(candidate);
            sprt = Sprt::new(candidate.inliers as f64 / n as f64, delta);
            max_iterations = required_iterations(candidate.inliers, n, m, cfg.confidence, cfg.max_iterations);
            if let Sampler::Prosac(prosac) = &sampler {
                squared_residuals(problem, &candidate.pose, &mut residuals);
                let tau2 = magsac.threshold() * magsac.threshold();
                for (flag, r2) in inlier_mask.iter_mut().zip(&residuals) {
                    *flag = *r2 < tau2;
                }
                let k = prosac.required_iterations(&inlier_mask, cfg.confidence, delta, cfg.max_iterations);
                max_iterations = max_iterations.min(k);
            }
        }

        // Mirrored input is judged against every pose in front, the range's or not.
        let front = [best, outside].into_iter().flatten().min_by(|a, b| a.loss.total_cmp(&b.loss));
        let in_front = front.map_or(0, |b| b.inliers);
        let front_loss = front.map_or(f64::INFINITY, |f| f.loss);
        // Mirrored input is told by a mirror that explains the points better on both counts:
        // poor correspondences fit a mirror about as well as the pose in front, and only the pose
        // in front can be a camera's.
        if let Some(b) =
            behind.filter(|b| mirror_check && b.inliers >= m && b.loss < front_loss && b.inliers > in_front)
        {
            return Err(PnpError::BehindCamera { behind: b.inliers, in_front });
        }
        let found = consensus(best, outside, cfg.depth_range_mm, m, out_of_range, iterations)?;
        let (polished, num_inliers, rmse_px) = match cfg.final_fit {
            FinalFit::MaximumLikelihood => {
                polish_likelihood(&points, problem, &magsac, found, &mut weights, &mut residuals, cfg)
            }
            FinalFit::SigmaConsensus => {
                let p = polish_sigma_consensus(&points, problem, &magsac, found, &mut weights, cfg);
                let (count, rmse) = fill_weights(problem, &magsac, &p.pose, &mut weights);
                (p, count, rmse)
            }
        };
        let (polished, num_inliers, rmse_px) = if in_depth_range(problem, &polished.pose, cfg.depth_range_mm) {
            (polished, num_inliers, rmse_px)
        } else {
            // The polish left the range: keep the consensus pose.
            let (count, rmse) = fill_weights(problem, &magsac, &found.pose, &mut weights);
            (found, count, rmse)
        };
        Ok(PnpResult {
            pose: polished.pose,
            weights,
            num_inliers,
            rmse_px,
            loss: polished.loss,
            iterations,
            local_optimisations,
        })
    }
}

/// [`PnpSolver::solve`] in one call.
///
/// ```
/// use rayemb_pnp::{solve_pnp, Correspondences, Intrinsics, PnpConfig};
/// use rayemb_geom::Pose;
/// use rayemb_pnp::nalgebra::{Point3, Vector3};
/// let intr = Intrinsics::new(800.0, 800.0, 64.0, 64.0)?;
/// let truth = Pose::from_axis_angle(Vector3::new(0.0, 0.3, 0.0), Vector3::new(0.0, 0.0, 600.0));
/// let pts: Vec<_> = (0..12).map(|i| { let t = i as f64; Point3::new(50.0 * t.sin(), 40.0 * t.cos(), 5.0 * t) }).collect();
/// let px: Vec<_> = pts.iter().map(|p| intr.project(&truth.apply(p)).unwrap()).collect();
/// let r = solve_pnp(&Correspondences::new(&pts, &px)?, &intr, &PnpConfig::default())?;
/// assert_eq!(r.num_inliers, 12);
/// assert!(r.rmse_px < 1e-6);
/// # Ok::<(), rayemb_pnp::PnpError>(())
/// ```
pub fn solve_pnp(
    correspondences: &Correspondences,
    intrinsics: &Intrinsics,
    config: &PnpConfig,
) -> Result<PnpResult, PnpError> {
    PnpSolver::new(*config)?.solve(correspondences, intrinsics)
}

/// The consensus pose a robust loop found: the best pose with at least `m` inliers, else the
/// error that says why there is none (the depth range dropped the poses that had them, or none
/// had them).
pub(crate) fn consensus(
    best: Option<Scored>,
    outside: Option<Scored>,
    depth_range_mm: Option<[f64; 2]>,
    m: usize,
    out_of_range: usize,
    iterations: usize,
) -> Result<Scored, PnpError> {
    match (best, outside, depth_range_mm) {
        (Some(found), _, _) if found.inliers >= m => Ok(found),
        (_, Some(o), Some([near_mm, far_mm])) if o.inliers >= m => {
            Err(PnpError::OutsideDepthRange { rejected: out_of_range, outside_inliers: o.inliers, near_mm, far_mm })
        }
        (best, _, _) => {
            let inliers = best.map_or(0, |b| b.inliers);
            Err(PnpError::NoConsensus { inliers, required: m, iterations })
        }
    }
}

/// Whether the four sampled points are (numerically) coplanar while the cloud is not.
pub(crate) fn flat_sample(problem: &Problem, sample: &[usize]) -> bool {
    if problem.frame.mode == Mode::Planar {
        return false;
    }
    let p = |k: usize| {
        let i = sample[k];
        nalgebra::Vector3::new(problem.x[i], problem.y[i], problem.z[i])
    };
    let (a, b, c, d) = (p(0), p(1), p(2), p(3));
    let volume = (b - a).cross(&(c - a)).dot(&(d - a)).abs();
    let s = &problem.frame.spread;
    !(volume > FLAT_SAMPLE_RATIO * s[0] * s[1] * s[2])
}

/// Whether `pose` puts the points' centroid at a camera-frame depth within `range` (mm); any
/// depth is when there is no range.
fn in_depth_range(problem: &Problem, pose: &Pose, range: Option<[f64; 2]>) -> bool {
    range.is_none_or(|[near, far]| {
        let [x, y, z] = problem.frame.cw[0];
        let depth = pose.apply(&nalgebra::Point3::new(x, y, z)).z;
        (near..=far).contains(&depth)
    })
}

/// The points in a seeded random order, structure of arrays: the sequential test below is only
/// valid when the order says nothing about which points are inliers (RayEmb's come sorted by
/// similarity).
struct Shuffled {
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
    u: Vec<f64>,
    v: Vec<f64>,
}

impl Shuffled {
    fn new(problem: &Problem, rng: &mut ChaCha8Rng) -> Self {
        let mut order: Vec<usize> = (0..problem.len()).collect();
        order.shuffle(rng);
        let pick = |a: &[f64]| order.iter().map(|&i| a[i]).collect::<Vec<f64>>();
        Self { x: pick(&problem.x), y: pick(&problem.y), z: pick(&problem.z), u: pick(&problem.u), v: pick(&problem.v) }
    }
}

/// Wald's sequential probability ratio test (Matas & Chum 2005) on the inlier indicators: a
/// hypothesis is dropped once the likelihood ratio of "bad model" (a point is within the
/// threshold with probability `delta`) to "as good as the best" (probability `epsilon`) exceeds
/// `SPRT_DECISION`; a good model is wrongly dropped with probability below `1 / SPRT_DECISION`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Sprt {
    log_inlier: f64,
    log_outlier: f64,
    log_decision: f64,
}

impl Sprt {
    /// The test against a best pose with inlier ratio `epsilon`, for points falling within the
    /// threshold of a wrong pose with probability `delta`; `None` when it cannot discriminate.
    fn new(epsilon: f64, delta: f64) -> Option<Self> {
        (epsilon > 1.5 * delta && epsilon < 1.0).then(|| Self {
            log_inlier: (delta / epsilon).ln(),
            log_outlier: ((1.0 - delta) / (1.0 - epsilon)).ln(),
            log_decision: SPRT_DECISION.ln(),
        })
    }
}

/// The MAGSAC++ loss and inlier count of `pose`; `None` as soon as the loss reaches `bound` or the
/// sequential test rejects it. `side` is 1 for a pose in front, -1 for one from
/// [`EpnpFailure::Mirrored`] (points behind the source).
fn score(
    points: &Shuffled,
    problem: &Problem,
    magsac: &MagsacLoss,
    pose: &Pose,
    bound: f64,
    sprt: Option<&Sprt>,
    side: f64,
) -> Option<Scored> {
    let points = Points { x: &points.x, y: &points.y, z: &points.z, u: &points.u, v: &points.v };
    let (loss, inliers) = score_points(points, &problem.intrinsics, magsac, pose, bound, sprt, side)?;
    Some(Scored { pose: *pose, loss, inliers })
}

/// Points (object frame) and their pixels, structure of arrays: what [`score_points`] reads.
#[derive(Clone, Copy)]
pub(crate) struct Points<'a> {
    pub(crate) x: &'a [f64],
    pub(crate) y: &'a [f64],
    pub(crate) z: &'a [f64],
    pub(crate) u: &'a [f64],
    pub(crate) v: &'a [f64],
}

/// The MAGSAC++ loss and inlier count of `points` seen through `intr` at `pose` (object ->
/// camera); `None` as soon as the loss reaches `bound` or `sprt` rejects the pose. `side` is 1
/// for points in front of the camera, -1 for a mirrored pose. The hot loop of the robust
/// solvers (one camera and the rig): no allocation, one pass over the points.
#[inline]
pub(crate) fn score_points(
    points: Points<'_>,
    intr: &Intrinsics,
    magsac: &MagsacLoss,
    pose: &Pose,
    bound: f64,
    sprt: Option<&Sprt>,
    side: f64,
) -> Option<(f64, usize)> {
    let n = points.x.len();
    let (xs, ys, zs, us, vs) = (&points.x[..n], &points.y[..n], &points.z[..n], &points.u[..n], &points.v[..n]);
    let r = pose.rotation().matrix();
    let t = pose.translation();
    let tau2 = magsac.threshold() * magsac.threshold();
    let (log_in, log_out, log_decision) =
        sprt.map_or((0.0, 0.0, f64::INFINITY), |s| (s.log_inlier, s.log_outlier, s.log_decision));
    let mut loss = 0.0;
    let mut inliers = 0;
    let mut llr = 0.0;
    for i in 0..n {
        let (x, y, z) = (xs[i], ys[i], zs[i]);
        let pz = r[(2, 0)] * x + r[(2, 1)] * y + r[(2, 2)] * z + t.z;
        let mut l = 1.0;
        let mut step = log_out;
        if side * pz > 0.0 {
            let iz = 1.0 / pz;
            let du = intr.fx * (r[(0, 0)] * x + r[(0, 1)] * y + r[(0, 2)] * z + t.x) * iz + intr.cx - us[i];
            let dv = intr.fy * (r[(1, 0)] * x + r[(1, 1)] * y + r[(1, 2)] * z + t.y) * iz + intr.cy - vs[i];
            let r2 = du * du + dv * dv;
            if r2 < tau2 {
                l = magsac.loss_fast(r2);
                inliers += 1;
                step = log_in;
            }
        }
        loss += l;
        llr += step;
        if loss >= bound || llr > log_decision {
            return None;
        }
    }
    Some((loss, inliers))
}

/// Fills `weights` with the MAGSAC++ weights at `pose`; returns the inlier count and their
/// reprojection RMSE (px).
pub(crate) fn fill_weights(problem: &Problem, magsac: &MagsacLoss, pose: &Pose, weights: &mut [f64]) -> (usize, f64) {
    let intr = &problem.intrinsics;
    let tau2 = magsac.threshold() * magsac.threshold();
    let (mut count, mut sum) = (0, 0.0);
    for (i, w) in weights.iter_mut().enumerate() {
        let p = pose.apply(&nalgebra::Point3::new(problem.x[i], problem.y[i], problem.z[i]));
        *w = 0.0;
        if let Some(uv) = intr.project(&p) {
            let r2 = (uv.x - problem.u[i]).powi(2) + (uv.y - problem.v[i]).powi(2);
            if r2 < tau2 {
                *w = magsac.weight_fast(r2);
                count += 1;
                sum += r2;
            }
        }
    }
    (count, if count > 0 { (sum / count as f64).sqrt() } else { f64::NAN })
}

/// The weighted correspondences, as the kernels take them.
pub(crate) fn weighted(weights: &[f64]) -> impl Iterator<Item = (usize, f64)> + Clone + '_ {
    weights.iter().copied().enumerate().filter(|(_, w)| *w > 0.0)
}

/// σ-consensus++ (MAGSAC++'s local optimisation): reweight with the MAGSAC++ weights of the current
/// pose and refit, keeping the refit while it lowers the loss. The first refit is a weighted EPnP
/// (a fresh, global estimate from the consensus set), the later ones Levenberg-Marquardt steps.
fn local_optimisation(
    points: &Shuffled,
    problem: &Problem,
    magsac: &MagsacLoss,
    start: Scored,
    weights: &mut [f64],
    iterations: usize,
    depth_range: Option<[f64; 2]>,
) -> Scored {
    let mut current = start;
    for it in 0..iterations {
        let (count, _) = fill_weights(problem, magsac, &current.pose, weights);
        if count < MIN_REFIT_POINTS {
            break;
        }
        let from = if it == 0 {
            solve_kernel(problem, weighted(weights), false).unwrap_or(current.pose)
        } else {
            current.pose
        };
        let refined = refine_kernel(problem, from, weighted(weights), LO_LM_STEPS);
        if !in_depth_range(problem, &refined.pose, depth_range) {
            break;
        }
        let Some(next) = score(points, problem, magsac, &refined.pose, current.loss, None, 1.0) else {
            break;
        };
        let gain = current.loss - next.loss;
        current = next;
        if gain < LO_MIN_GAIN {
            break;
        }
    }
    current
}

/// Squared reprojection errors (px^2) at `pose`, infinite behind the camera.
pub(crate) fn squared_residuals(problem: &Problem, pose: &Pose, out: &mut [f64]) {
    let intr = &problem.intrinsics;
    for (i, r) in out.iter_mut().enumerate() {
        let p = pose.apply(&nalgebra::Point3::new(problem.x[i], problem.y[i], problem.z[i]));
        *r = match intr.project(&p) {
            Some(uv) => (uv.x - problem.u[i]).powi(2) + (uv.y - problem.v[i]).powi(2),
            None => f64::INFINITY,
        };
    }
}

/// The noise model of the maximum-likelihood fit: inlier residuals 2D Gaussian with `sigma` per
/// axis, truncated at the threshold `tau`; outliers uniform over the observations' bounding box.
#[derive(Debug, Clone, Copy)]
pub(crate) struct NoiseModel {
    /// Inlier noise per axis (px), squared.
    pub(crate) sigma2: f64,
    /// Inlier fraction.
    pub(crate) inlier_ratio: f64,
}

impl NoiseModel {
    /// E-step: each correspondence's posterior probability of being an inlier, zero beyond `tau`;
    /// returns how many are positive and their RMSE (px).
    pub(crate) fn posteriors(
        &self,
        residuals: &[f64],
        tau2: f64,
        pixel_area: f64,
        weights: &mut [f64],
    ) -> (usize, f64) {
        let kept = -(-tau2 / (2.0 * self.sigma2)).exp_m1(); // Gaussian mass inside tau
        let inlier_norm = self.inlier_ratio / (2.0 * std::f64::consts::PI * self.sigma2 * kept);
        let outlier_density = (1.0 - self.inlier_ratio) / pixel_area;
        let (mut count, mut sum) = (0, 0.0);
        for (w, &r2) in weights.iter_mut().zip(residuals) {
            *w = 0.0;
            if r2 < tau2 {
                let g = inlier_norm * (-r2 / (2.0 * self.sigma2)).exp();
                *w = g / (g + outlier_density);
                count += 1;
                sum += r2;
            }
        }
        (count, if count > 0 { (sum / count as f64).sqrt() } else { f64::NAN })
    }

    /// M-step for the noise: `sigma^2` and the inlier ratio from the posteriors. Truncated at
    /// `x_t = tau^2 / (2 sigma^2)`, the mean of `r^2 / (2 sigma^2)` is
    /// `1 - x_t e^-x_t / (1 - e^-x_t)`, not 1.
    fn update(&mut self, residuals: &[f64], weights: &[f64], tau2: f64, floor2: f64) {
        let (mut sw, mut swr) = (0.0, 0.0);
        for (w, r2) in weights.iter().zip(residuals) {
            if *w > 0.0 {
                sw += w;
                swr += w * r2;
            }
        }
        if sw > 0.0 {
            self.sigma2 = self.sigma2_estimate(sw, swr, tau2, floor2);
            let n = weights.len() as f64;
            self.inlier_ratio = (sw / n).clamp(1.0 / n, 1.0 - 1.0 / n);
        }
    }

    /// The M-step's `sigma^2` from the posteriors' sum `sw` and their weighted sum of squared
    /// residuals `swr` (px^2), however many cameras they were gathered over.
    pub(crate) fn sigma2_estimate(&self, sw: f64, swr: f64, tau2: f64, floor2: f64) -> f64 {
        let xt = tau2 / (2.0 * self.sigma2);
        let truncated_mean = if xt > 40.0 { 1.0 } else { 1.0 + xt * (-xt).exp() / (-xt).exp_m1() };
        (swr / (2.0 * sw * truncated_mean.max(0.05))).max(floor2)
    }
}

/// The maximum-likelihood polish ([`FinalFit::MaximumLikelihood`]): EM on truncated Gaussian
/// inliers against uniform outliers, each M-step a weighted Levenberg-Marquardt fit. Returns the
/// pose with its loss, leaving the final posteriors in `weights`, and their count and RMSE.
fn polish_likelihood(
    points: &Shuffled,
    problem: &Problem,
    magsac: &MagsacLoss,
    start: Scored,
    weights: &mut [f64],
    residuals: &mut [f64],
    cfg: &PnpConfig,
) -> (Scored, usize, f64) {
    let n = problem.len();
    let tau2 = magsac.threshold() * magsac.threshold();
    let floor2 = (SIGMA_FLOOR_RATIO * magsac.threshold()).powi(2);
    let area = problem.pixel_area.max(4.0 * tau2);
    let mut pose = start.pose;
    squared_residuals(problem, &pose, residuals);
    // Start from the median residual within the threshold (a Rayleigh median is 1.1774 sigma).
    let mut within = 0;
    for &r2 in residuals.iter() {
        if r2 < tau2 {
            weights[within] = r2;
            within += 1;
        }
    }
    let median2 = if within > 0 {
        let (_, m, _) = weights[..within].select_nth_unstable_by(within / 2, f64::total_cmp);
        *m
    } else {
        tau2
    };
    let mut noise = NoiseModel {
        sigma2: (median2 / (2.0 * std::f64::consts::LN_2)).max(floor2),
        inlier_ratio: (within as f64 / n as f64).clamp(1.0 / n as f64, 1.0 - 1.0 / n as f64),
    };
    for _ in 0..cfg.polish_iterations {
        let (count, _) = noise.posteriors(residuals, tau2, area, weights);
        if count < MIN_REFIT_POINTS {
            break;
        }
        let refined = refine_kernel(problem, pose, weighted(weights), cfg.lm_iterations);
        let (rot, trans) = pose_gap(&pose, &refined.pose);
        pose = refined.pose;
        squared_residuals(problem, &pose, residuals);
        let before = noise.sigma2;
        noise.update(residuals, weights, tau2, floor2);
        if rot < 1e-10 && trans < 1e-8 && (noise.sigma2 - before).abs() <= 1e-9 * before {
            break;
        }
    }
    let (count, rmse) = noise.posteriors(residuals, tau2, area, weights);
    let scored = score(points, problem, magsac, &pose, f64::INFINITY, None, 1.0).unwrap_or(Scored {
        pose,
        loss: f64::INFINITY,
        inliers: 0,
    });
    if count < MIN_REFIT_POINTS.min(n) {
        // The fit collapsed: keep the consensus pose.
        let (count, rmse) = fill_weights(problem, magsac, &start.pose, weights);
        return (start, count, rmse);
    }
    (scored, count, rmse)
}

/// The σ-consensus++ polish ([`FinalFit::SigmaConsensus`]): iteratively reweighted
/// Levenberg-Marquardt on the MAGSAC++ weights, kept only if it does not raise the loss.
fn polish_sigma_consensus(
    points: &Shuffled,
    problem: &Problem,
    magsac: &MagsacLoss,
    start: Scored,
    weights: &mut [f64],
    cfg: &PnpConfig,
) -> Scored {
    let (rounds, lm_iterations) = (cfg.polish_iterations, cfg.lm_iterations);
    let mut pose = start.pose;
    for _ in 0..rounds {
        let (count, _) = fill_weights(problem, magsac, &pose, weights);
        if count < MIN_REFIT_POINTS {
            break;
        }
        let refined = refine_kernel(problem, pose, weighted(weights), lm_iterations);
        let (rot, trans) = pose_gap(&pose, &refined.pose);
        pose = refined.pose;
        if rot < 1e-10 && trans < 1e-8 {
            break;
        }
    }
    match score(points, problem, magsac, &pose, f64::INFINITY, None, 1.0) {
        Some(s) if s.loss <= start.loss + 1e-9 => s,
        _ => start,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point2, Point3, Vector3};
    use rand::Rng;

    /// A reference-like problem: `n` points in a pelvis-sized box 780-920 mm in front of a 224 px
    /// C-arm camera, a fraction `inliers` seen with Gaussian noise `noise` px, the rest uniform.
    /// Returns the correspondences, the truth and the inlier mask.
    fn scene(
        n: usize,
        inliers: f64,
        noise: f64,
        planar: bool,
        seed: u64,
    ) -> (Correspondences, Intrinsics, Pose, Vec<bool>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let intr = Intrinsics { fx: 761.6, fy: 761.6, cx: 112.0, cy: 112.0 };
        let truth = Pose::from_axis_angle(
            Vector3::new(rng.random_range(-0.4..0.4), rng.random_range(-0.8..0.8), rng.random_range(-0.2..0.2)),
            Vector3::new(rng.random_range(-30.0..30.0), rng.random_range(-30.0..30.0), rng.random_range(780.0..920.0)),
        );
        let (mut pts, mut px, mut mask) = (Vec::new(), Vec::new(), Vec::new());
        while pts.len() < n {
            let z = if planar { 0.0 } else { rng.random_range(-100.0..100.0) };
            let p = Point3::new(rng.random_range(-140.0..140.0), rng.random_range(-110.0..110.0), z);
            let Some(uv) = intr.project(&truth.apply(&p)) else { continue };
            if !(0.0..224.0).contains(&uv.x) || !(0.0..224.0).contains(&uv.y) {
                continue;
            }
            let good = rng.random_range(0.0..1.0) < inliers;
            // Box-Muller for the Gaussian noise.
            let (a, b): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random_range(0.0..1.0));
            let g = (-2.0 * a.ln()).sqrt();
            let (dx, dy) = (g * (std::f64::consts::TAU * b).cos(), g * (std::f64::consts::TAU * b).sin());
            let seen = if good {
                Point2::new(uv.x + noise * dx, uv.y + noise * dy)
            } else {
                Point2::new(rng.random_range(0.0..224.0), rng.random_range(0.0..224.0))
            };
            pts.push(p);
            px.push(seen);
            mask.push(good);
        }
        let scores: Vec<f64> =
            mask.iter().map(|g| if *g { 0.8 } else { 0.3 } + 0.1 * rng.random_range(0.0..1.0)).collect();
        let c = Correspondences::new(&pts, &px).and_then(|c| c.with_scores(&scores));
        (c.unwrap_or_else(|e| panic!("{e}")), intr, truth, mask)
    }

    fn mtre(c: &Correspondences, truth: &Pose, pose: &Pose) -> f64 {
        c.points().iter().map(|p| (truth.apply(p) - pose.apply(p)).norm()).sum::<f64>() / c.len() as f64
    }

    #[test]
    fn recovers_the_pose_through_outliers() -> Result<(), PnpError> {
        for (seed, ratio, noise, planar) in
            [(1, 0.9, 0.5, false), (2, 0.5, 1.0, false), (3, 0.3, 1.0, false), (4, 0.5, 1.0, true)]
        {
            let (c, intr, truth, mask) = scene(600, ratio, noise, planar, seed);
            let r = PnpSolver::new(PnpConfig::default())?.solve(&c, &intr)?;
            let err = mtre(&c, &truth, &r.pose);
            assert!(err < 1.5, "seed {seed}: mTRE {err} mm");
            let caught = mask.iter().zip(&r.weights).filter(|(m, w)| **m && **w > 0.0).count();
            let true_inliers = mask.iter().filter(|m| **m).count();
            assert!(caught as f64 > 0.95 * true_inliers as f64, "seed {seed}: {caught} of {true_inliers}");
            assert!(r.rmse_px < 3.0 * noise && r.iterations >= 1 && r.local_optimisations >= 1);
        }
        Ok(())
    }

    #[test]
    fn exact_data_gives_the_exact_pose() -> Result<(), PnpError> {
        for final_fit in [FinalFit::MaximumLikelihood, FinalFit::SigmaConsensus] {
            let (c, intr, truth, _) = scene(100, 1.0, 0.0, false, 5);
            let r = solve_pnp(&c, &intr, &PnpConfig::default().with_final_fit(final_fit))?;
            let (rot, trans) = pose_gap(&r.pose, &truth);
            assert!(rot < 1e-9 && trans < 1e-6, "{final_fit:?}: {rot} {trans}");
            assert_eq!(r.num_inliers, 100);
        }
        Ok(())
    }

    #[test]
    fn the_same_seed_gives_the_same_answer() -> Result<(), PnpError> {
        let (c, intr, _, _) = scene(400, 0.4, 1.0, false, 6);
        let solver = PnpSolver::new(PnpConfig::default().with_seed(11))?;
        let (a, b) = (solver.solve(&c, &intr)?, solver.solve(&c, &intr)?);
        assert_eq!(a, b);
        let other = PnpSolver::new(PnpConfig::default().with_seed(12))?.solve(&c, &intr)?;
        assert!(mtre(&c, &a.pose, &other.pose) < 0.5, "seeds must agree on the answer, if not bit for bit");
        Ok(())
    }

    #[test]
    fn prosac_uses_the_scores() -> Result<(), PnpError> {
        let (c, intr, truth, _) = scene(600, 0.25, 1.0, false, 7);
        let uniform = PnpSolver::new(PnpConfig::default())?.solve(&c, &intr)?;
        let prosac = PnpSolver::new(PnpConfig::default().with_sampling(Sampling::Prosac))?.solve(&c, &intr)?;
        assert!(mtre(&c, &truth, &prosac.pose) < 1.5);
        // The first PROSAC samples come from the best-scored matches, all inliers here, so the
        // consensus is found at once, and its termination sees that the top of the order is clean.
        assert!(4 * prosac.iterations < uniform.iterations, "{} vs {}", prosac.iterations, uniform.iterations);
        let unscored = Correspondences::new(c.points(), c.pixels())?;
        let err = PnpSolver::new(PnpConfig::default().with_sampling(Sampling::Prosac))?.solve(&unscored, &intr);
        assert_eq!(err.unwrap_err(), PnpError::MissingScores);
        Ok(())
    }

    #[test]
    fn bad_inputs_give_typed_errors() -> Result<(), PnpError> {
        let intr = Intrinsics::new(800.0, 800.0, 64.0, 64.0)?;
        let solver = PnpSolver::new(PnpConfig::default())?;
        let px = vec![Point2::new(10.0, 20.0); 8];
        let line: Vec<_> = (0..8).map(|i| Point3::new(i as f64, 2.0 * i as f64, 3.0)).collect();
        let err = solver.solve(&Correspondences::new(&line, &px)?, &intr).unwrap_err();
        assert!(matches!(err, PnpError::CollinearPoints { .. }), "{err:?}");
        let same = vec![Point3::new(5.0, 5.0, 5.0); 8];
        let err = solver.solve(&Correspondences::new(&same, &px)?, &intr).unwrap_err();
        assert!(matches!(err, PnpError::CoincidentPoints { .. }), "{err:?}");
        let err = solver.solve(&Correspondences::new(&line[..3], &px[..3])?, &intr).unwrap_err();
        assert_eq!(err, PnpError::TooFewCorrespondences { got: 3, required: 4 });
        let mut nan = line.clone();
        nan[2].y = f64::NAN;
        assert!(matches!(Correspondences::new(&nan, &px), Err(PnpError::NonFinite { what: "3D point", index: 2, .. })));
        let mut inf = px.clone();
        inf[5].x = f64::INFINITY;
        assert!(matches!(
            Correspondences::new(&line, &inf),
            Err(PnpError::NonFinite { what: "2D point", index: 5, .. })
        ));
        assert!(matches!(
            PnpSolver::new(PnpConfig::default().with_threshold_px(f64::NAN)),
            Err(PnpError::InvalidConfig { .. })
        ));
        assert!(matches!(
            PnpSolver::new(PnpConfig::default().with_max_iterations(0)),
            Err(PnpError::InvalidConfig { .. })
        ));
        Ok(())
    }

    /// `c`'s points moved 900 mm behind the source (object frame = camera frame) and their pixels
    /// there: the mirror image, which no rotation in front produces exactly (from far away one
    /// nearly does).
    fn mirrored(c: &Correspondences, intr: &Intrinsics) -> (Vec<Point3<f64>>, Vec<Point2<f64>>) {
        let behind: Vec<_> = c.points().iter().map(|p| Point3::new(p.x, p.y, p.z - 900.0)).collect();
        let px =
            behind.iter().map(|p| Point2::new(intr.fx * p.x / p.z + intr.cx, intr.fy * p.y / p.z + intr.cy)).collect();
        (behind, px)
    }

    #[test]
    fn points_behind_the_camera_are_reported() -> Result<(), PnpError> {
        // Every point behind the source (`mirrored`).
        let (c, intr, _, _) = scene(200, 1.0, 0.0, false, 8);
        let (behind, px) = mirrored(&c, &intr);
        for threshold in [1.0, 10.0] {
            let cfg = PnpConfig::default().with_threshold_px(threshold);
            let err = PnpSolver::new(cfg)?.solve(&Correspondences::new(&behind, &px)?, &intr).unwrap_err();
            assert!(matches!(err, PnpError::BehindCamera { behind: 200, .. }), "{err:?}");
        }
        Ok(())
    }

    #[test]
    fn solving_in_front_returns_the_best_pose_in_front_of_mirrored_input() -> Result<(), PnpError> {
        // The mirrored input above: `solve` reports it, `solve_in_front` returns a pose that puts
        // every point in front of the source.
        let (c, intr, _, _) = scene(200, 1.0, 0.0, false, 8);
        let (behind, px) = mirrored(&c, &intr);
        let c = Correspondences::new(&behind, &px)?;
        let solver = PnpSolver::new(PnpConfig::default().with_threshold_px(1.0))?;
        assert!(matches!(solver.solve(&c, &intr), Err(PnpError::BehindCamera { .. })));
        let front = solver.solve_in_front(&c, &intr)?;
        assert!(behind.iter().all(|p| front.pose.apply(p).z > 0.0));
        Ok(())
    }

    #[test]
    fn a_mirror_explaining_fewer_points_than_the_pose_in_front_is_not_reported() -> Result<(), PnpError> {
        // 200 correspondences of a pose in front with 7 px of noise and 100 exact ones of a
        // mirror (points behind the source, as above), the mirror's scored higher so that PROSAC
        // samples them first: the mirror's MAGSAC loss is the lower (the rule before reported
        // it: 90 behind, 130 in front), but it explains fewer points.
        let (front, intr, truth, _) = scene(200, 1.0, 7.0, false, 12);
        let (mirror, ..) = scene(100, 1.0, 0.0, false, 13);
        let (behind, seen) = mirrored(&mirror, &intr);
        let mut points = front.points().to_vec();
        let mut pixels = front.pixels().to_vec();
        points.extend(&behind);
        pixels.extend(&seen);
        let scores: Vec<f64> = (0..points.len()).map(|i| if i < 200 { 0.8 } else { 0.95 }).collect();
        let c = Correspondences::new(&points, &pixels)?.with_scores(&scores)?;
        let r = PnpSolver::new(PnpConfig::default().with_threshold_px(10.0))?.solve(&c, &intr)?;
        let (rotation, translation) = r.pose.distance(&truth);
        assert!(rotation < 0.02 && translation < 10.0, "{rotation} rad, {translation} mm");
        assert!(r.num_inliers >= 110, "{}", r.num_inliers);
        Ok(())
    }

    #[test]
    fn the_depth_range_drops_a_deeper_pose_with_more_inliers() -> Result<(), PnpError> {
        // 40 % of the pixels fit the truth, 50 % a pose 1 m deeper (the same points seen from twice
        // as far, a shrunken copy of the view): unconstrained, the deeper pose wins on inliers.
        let (c, intr, truth, _) = scene(400, 1.0, 0.5, false, 11);
        let decoy =
            Pose::from_axis_angle(Vector3::new(0.1, 0.5, 0.0), *truth.translation() + Vector3::new(0.0, 0.0, 1000.0));
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let pixels: Vec<_> = c
            .points()
            .iter()
            .zip(c.pixels())
            .map(|(p, seen)| match rng.random_range(0.0..1.0) {
                r if r < 0.4 => *seen,
                r if r < 0.9 => intr.project(&decoy.apply(p)).unwrap_or(*seen),
                _ => Point2::new(rng.random_range(0.0..224.0), rng.random_range(0.0..224.0)),
            })
            .collect();
        let c = Correspondences::new(c.points(), &pixels)?;
        let free = PnpSolver::new(PnpConfig::default().with_threshold_px(3.0))?.solve(&c, &intr)?;
        assert!(
            mtre(&c, &decoy, &free.pose) < 1.5,
            "unconstrained: {} mm from the decoy",
            mtre(&c, &decoy, &free.pose)
        );
        let cfg = PnpConfig::default().with_threshold_px(3.0).with_depth_range_mm(Some([0.0, 1020.0]));
        let bounded = PnpSolver::new(cfg)?.solve(&c, &intr)?;
        assert!(
            mtre(&c, &truth, &bounded.pose) < 1.5,
            "bounded: {} mm from the truth",
            mtre(&c, &truth, &bounded.pose)
        );
        assert!(bounded.num_inliers < free.num_inliers);
        Ok(())
    }

    #[test]
    fn a_depth_range_no_pose_reaches_is_reported() -> Result<(), PnpError> {
        // Exact data 780-920 mm deep; every sample gives that pose, none is nearer than 500 mm.
        let (c, intr, _, _) = scene(100, 1.0, 0.0, false, 13);
        let cfg = PnpConfig::default().with_depth_range_mm(Some([0.0, 500.0])).with_max_iterations(200);
        let err = PnpSolver::new(cfg)?.solve(&c, &intr).unwrap_err();
        // Flat samples are skipped before a pose is solved.
        assert!(matches!(err, PnpError::OutsideDepthRange { rejected, .. } if rejected > 150), "{err:?}");
        assert!(matches!(err, PnpError::OutsideDepthRange { outside_inliers: 100, .. }), "{err:?}");
        assert!(err.to_string().contains("0-500 mm"), "{err}");
        let cfg = PnpConfig::default().with_depth_range_mm(Some([700.0, 1000.0]));
        assert_eq!(PnpSolver::new(cfg)?.solve(&c, &intr)?.num_inliers, 100);
        Ok(())
    }

    #[test]
    fn no_consensus_is_reported() -> Result<(), PnpError> {
        // Random pixels: a six-point sample almost never fits all six within 0.5 px.
        let (c, intr, _, _) = scene(100, 0.0, 0.0, false, 9);
        let cfg = PnpConfig::default().with_sample_size(6).with_threshold_px(0.5).with_max_iterations(300);
        let err = PnpSolver::new(cfg)?.solve(&c, &intr).unwrap_err();
        assert!(matches!(err, PnpError::NoConsensus { required: 6, iterations: 300, .. }), "{err:?}");
        Ok(())
    }

    #[test]
    fn sequential_test_rejects_bad_and_keeps_good_poses() -> Result<(), PnpError> {
        let (c, intr, truth, _) = scene(600, 0.3, 1.0, false, 10);
        let problem = Problem::new(&c, &intr, 4)?;
        let magsac = MagsacLoss::new(10.0)?;
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let points = Shuffled::new(&problem, &mut rng);
        let good = score(&points, &problem, &magsac, &truth, f64::INFINITY, None, 1.0).map(|s| s.inliers).unwrap_or(0);
        let sprt = Sprt::new(good as f64 / 600.0, 0.01);
        assert!(score(&points, &problem, &magsac, &truth, f64::INFINITY, sprt.as_ref(), 1.0).is_some());
        let wrong =
            Pose::from_axis_angle(Vector3::new(0.3, 0.2, 0.1), *truth.translation() + Vector3::new(20.0, 0.0, 0.0));
        assert!(score(&points, &problem, &magsac, &wrong, f64::INFINITY, sprt.as_ref(), 1.0).is_none());
        assert!(score(&points, &problem, &magsac, &wrong, f64::INFINITY, None, 1.0).is_some());
        Ok(())
    }
}
