//! Intensity-based pose refinement: the last stage of RayEmb's pipeline, which turns a pose
//! within a few millimetres (from PnP on the landmark correspondences) into a precise one by
//! gradient ascent on the similarity between DRRs and the X-ray.
//!
//! - [`ncc`](global_ncc): global NCC, patch NCC ([`local_ncc`], box sums over every window),
//!   gradient NCC and the paper's weighted multi-scale sum ([`Similarity`]), each with its exact
//!   gradient with respect to the DRR's pixels, and each also within a field-of-view mask
//!   ([`global_ncc_masked`], [`Similarity::evaluate_masked`]: per-pixel weights in `[0, 1]`,
//!   pixels of weight 0 take no part whatever their values);
//! - [`RayMarcher`]: trilinear ray marching at a fixed step whose pose Jacobian is exact, computed
//!   in the same pass as the DRR;
//! - [`Refiner`]: Adam (AMSGrad) on the se(3) log parameters of a perturbation of the pose, with
//!   separate rotation and translation learning rates, StepLR, best-pose tracking, early
//!   stopping, a coarse-to-fine schedule ([`Level`]) and optional sparse rendering ([`Sparse`]);
//!   or, level by level, Newton steps ([`LevelStep::Newton`]: Levenberg-Marquardt on the
//!   similarity's curvature along the DRR's pose Jacobian, six similarity evaluations and no
//!   render more per iteration);
//!   [`Refiner::refine_masked`] scores only the X-ray's field of view (a collimated or circular
//!   C-arm image);
//! - contrast matching ([`ResponseCurve`], [`Level::with_intensity_matching`],
//!   [`Level::with_bone_matching`]): a level first fits the X-ray's response curve and bone
//!   contrast to the DRR at the pose it starts from, and an optional last search along the
//!   viewing direction ([`DepthSearch`]);
//! - a check of a registered pose tile by tile ([`tile_alignment`]): whether the DRR's edges
//!   sit where the X-ray's are, whatever the contrast;
//! - joint refinement of several calibrated views ([`Refiner::refine_views`]): one CT-to-rig
//!   pose, the views' similarities averaged, each view's gradient through its own camera.
//!
//! Frames follow `rayemb_geom`'s crate docs: poses map CT world to camera (mm, rad); images are
//! row-major `f32` with row 0 at the top. Perturbations ([`perturb`]) are in the camera frame,
//! about a pivot (the CT's centre at the starting pose).
//!
//! ```
//! use rayemb_drr::{Phantom, Renderer, Siddon};
//! use rayemb_geom::{CArmPose, Camera, Detector, mtre};
//! use rayemb_refine::{Level, RefineConfig, Refiner};
//!
//! let mu = Phantom::builder().dims([48, 48, 48]).build()?.attenuation()?;
//! let truth = Camera::new(Detector::square(64, 300.0, 1020.0)?,
//!                         CArmPose::new(0.2, 0.0, 0.0, 850.0, mu.center()).world_to_camera());
//! let xray = Siddon::default().render(&mu, &truth)?;           // the "X-ray"
//! let start = truth.with_pose(CArmPose::new(0.23, 0.02, 0.0, 850.0, mu.center()).world_to_camera());
//! let config = RefineConfig::default()
//!     .with_levels(vec![Level::new(2, [1, 1, 1], 2.0, 60)?])
//!     .with_learning_rates(7e-3, 1.0);
//! let refined = Refiner::new(&mu, config)?.refine(&xray, &start)?;
//! let corners = [mu.center(), mu.center() + rayemb_geom::nalgebra::Vector3::new(50.0, 50.0, 50.0)];
//! let before = mtre(&corners, truth.world_to_camera(), start.world_to_camera())?;
//! let after = mtre(&corners, truth.world_to_camera(), &refined.pose)?;
//! assert!(after < before / 3.0, "{before} -> {after}");
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(missing_docs)]

mod adam;
mod alignment;
mod config;
mod depth;
mod error;
mod intensity;
mod level;
mod level_setup;
mod multi_view;
mod ncc;
mod newton;
mod pyramid;
mod ray_march;
mod refine;
mod search;

pub use adam::{Adam, StepLr};
pub use alignment::{Alignment, TileAlignment, tile_alignment};
pub use config::{DepthSearch, EarlyStop, Level, LevelStep, OutlierRejection, RefineConfig, Settle, Sparse};
pub use error::RefineError;
pub use intensity::{FittedContrast, ResponseCurve};
pub use multi_view::{JointRefinement, RefineView, ViewRefinement};
pub use ncc::{PatchSize, Similarity, SimilarityWorkspace, global_ncc, global_ncc_masked, local_ncc};
pub use pyramid::RefinePyramid;
pub use ray_march::{MarchVolume, RayMarcher, perturb, pose_gradient};
pub use refine::{RefineRun, Refinement, Refiner};
pub use search::{PoseSearch, SearchHit};
