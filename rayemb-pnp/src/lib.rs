//! Pose from 2D-3D correspondences with many outliers, as RayEmb needs it: hand-written EPnP
//! (Lepetit et al. 2009) inside MAGSAC++ (Barath et al. 2020), with PROSAC ordering as an option,
//! a sequential probability ratio test to drop bad hypotheses early, σ-consensus++ local
//! optimisation, an adaptive iteration count, and a final iteratively reweighted
//! Levenberg-Marquardt polish of the reprojection error.
//!
//! **The final fit.** MAGSAC++ marginalises over the noise scale, so its weights fall with the
//! residual even well inside the noise; as a final fit that costs accuracy. The default
//! ([`FinalFit::MaximumLikelihood`]) estimates the noise scale instead: EM on Gaussian inliers
//! against uniform outliers, whose weights are the inliers' posterior probabilities. On OpenCV's
//! reference problems it lands within a few percent of least squares on the true inliers;
//! [`FinalFit::SigmaConsensus`] keeps MAGSAC++'s own.
//!
//! **Frames.** 3D points are in the object frame (the CT world frame in rayemb, mm); pixels are
//! `(u, v)`, `u` along columns and `v` along rows, pixel centres at `c + 0.5`; the answer is a
//! [`Pose`] from the object frame to the camera (x along columns, y along rows, z towards the
//! detector), so a point `p` is seen at `(fx x / z + cx, fy y / z + cy)` with `(x, y, z) =
//! pose.apply(p)`. [`Intrinsics`] come from a `K` matrix or a [`rayemb_geom::Detector`].
//!
//! **Pieces.**
//! - [`epnp`], [`epnp_weighted`]: the closed-form solver, planar and non-planar, `n >= 4`.
//! - [`MagsacLoss`]: the MAGSAC++ loss and IRLS weight of a residual.
//! - [`refine_pose`]: Levenberg-Marquardt on se(3), weighted.
//! - [`PnpSolver`] / [`solve_pnp`]: the robust loop, configured by [`PnpConfig`] (defaults: the
//!   paper's 10 px, 10000 iterations, confidence 0.9999), returning a [`PnpResult`] (pose, inlier
//!   weights, RMSE, iterations). Seeded: the same inputs and seed give the same answer.
//! - [`rig`]: [`PnpSolver::solve_rig`], the same robust loop for a calibrated rig of cameras
//!   ([`RigView`]s, e.g. a biplane C-arm), one object -> rig pose fitted to every view at once
//!   ([`RigPnpResult`]); a second view fixes the depth one camera sees poorly.
//! - Bad input is a typed [`PnpError`]: fewer than 4 correspondences, NaN or infinite values,
//!   coincident or collinear 3D points, mirrored input that only a camera looking backwards
//!   would see, no consensus.
//!
//! # Example
//! ```
//! use rayemb_pnp::{Correspondences, Intrinsics, PnpConfig, PnpSolver};
//! use rayemb_geom::{Detector, Pose};
//! use rayemb_pnp::nalgebra::{Point2, Point3, Vector3};
//!
//! // A 224 x 224 C-arm image, 300 mm detector at 1020 mm.
//! let intr = Intrinsics::from_detector(&Detector::square(224, 300.0, 1020.0)?);
//! let truth = Pose::from_axis_angle(Vector3::new(0.1, 0.5, -0.05), Vector3::new(-8.0, 12.0, 860.0));
//! let (mut points, mut pixels, mut scores) = (Vec::new(), Vec::new(), Vec::new());
//! for i in 0..300 {
//!     let t = i as f64;
//!     let p = Point3::new(100.0 * (0.61 * t).sin(), 80.0 * (0.29 * t).cos(), 70.0 * (1.7 * t).sin());
//!     let good = i % 2 == 0;
//!     let uv = if good {
//!         intr.project(&truth.apply(&p)).unwrap()
//!     } else {
//!         Point2::new((53.0 * t) % 224.0, (29.0 * t) % 224.0) // a wrong match
//!     };
//!     points.push(p);
//!     pixels.push(uv);
//!     scores.push(if good { 0.9 } else { 0.5 } + 0.001 * (t % 7.0)); // e.g. ray-embedding similarity
//! }
//! let correspondences = Correspondences::new(&points, &pixels)?.with_scores(&scores)?;
//! let config = PnpConfig::default()
//!     .with_threshold_px(4.0)
//!     .with_sampling(rayemb_pnp::Sampling::Prosac)
//!     .with_seed(42);
//! let result = PnpSolver::new(config)?.solve(&correspondences, &intr)?;
//! // Rotation gap as |R - R_true| (an acos of the trace loses precision near 0).
//! let rot = (result.pose.rotation().matrix() - truth.rotation().matrix()).norm();
//! let trans = (result.pose.translation() - truth.translation()).norm();
//! assert!(rot < 1e-4 && trans < 0.1, "{rot} rad, {trans} mm");
//! assert!(result.num_inliers >= 150);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(missing_docs)]
// `!(x > 0.0)` is deliberate throughout: it rejects NaN together with the out-of-range values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

mod config;
mod correspondence;
mod epnp;
mod error;
mod lm;
mod magsac;
mod p3p;
mod problem;
pub mod rig;
mod sampler;
mod solver;

pub use config::{FinalFit, PnpConfig, Sampling};
pub use correspondence::{Correspondence, Correspondences};
pub use epnp::{epnp, epnp_weighted};
pub use error::PnpError;
pub use lm::{LmOutcome, refine_pose};
pub use magsac::{MagsacLoss, SIGMA_QUANTILE};
/// Re-exported from `rayemb-geom`, which validates intrinsics for every crate.
pub use rayemb_geom::Intrinsics;
pub use rig::{RigPnpResult, RigView, RigViewFit};
pub use solver::{PnpResult, PnpSolver, solve_pnp};

/// The pose type: object (CT world) frame to camera.
pub use rayemb_geom::Pose;
/// Re-exported so users name the same point and matrix types.
pub use rayemb_geom::nalgebra;
