//! **rayemb**: intra-operative 2D/3D registration with ray embeddings.
//!
//! Given a pre-operative CT and an intra-operative X-ray, rayemb finds the pose of the C-arm, as
//! RayEmb (Shrestha et al., ACCV 2024) does. This facade re-exports the workspace's crates, one
//! module each:
//!
//! | module | crate | what it holds |
//! |---|---|---|
//! | [`geom`] | `rayemb-geom` | poses, detector, projection, C-arm and template grids, metrics |
//! | [`drr`] | `rayemb-drr` | volumes, NIfTI, Siddon and trilinear DRRs, the phantom |
//! | [`physics`] | `rayemb-physics` | physical X-ray simulation: materials, spectra, scatter, noise, detector, tools, display |
//! | [`embed`] | `rayemb-embed` | ray-embedding encoders in candle, self-supervised training, safetensors weights |
//! | [`subspace`] | `rayemb-subspace` | subspaces, fused similarity search, peaks, top-k, TTA, coarse-to-fine |
//! | [`pnp`] | `rayemb-pnp` | EPnP, MAGSAC++ with PROSAC, LM polish |
//! | [`refine`] | `rayemb-refine` | NCC similarities, exact pose gradients of trilinear DRRs, Adam refinement |
//!
//! and [`landmarks`] joins them into the paper's landmark detection (templates, subspaces, TTA),
//! [`registration`] into the whole pipeline: landmarks, PnP, refinement ([`Registration`]), and
//! [`xray`] holds the X-ray as a C-arm delivers it (any size, intensity model, field of view).
//!
//! Features, all off by default (registration needs none of them):
//! - `eval`: the research harness that measures it: `benchmark` (benchmark folders), `eval`
//!   (per-view metrics, the paper's tables) and `fixed_landmark` (the paper's Fixed Landmark
//!   baseline); turns on `train`;
//! - `train`: self-supervised training of encoders (`embed::Trainer` and what it uses);
//! - `dicom-write`: `image::Image::save_dicom`, a writer of Digital X-Ray files for tests.
//!
//! The frames and units every module uses are written once, in [`geom`]'s crate docs.
//!
//! ```
//! use rayemb::drr::{Phantom, Renderer, Siddon};
//! use rayemb::geom::{CArmPose, Camera, Detector};
//!
//! let phantom = Phantom::builder().dims([48, 48, 48]).build()?;
//! let volume = phantom.attenuation()?;
//! let camera = Camera::new(Detector::square(32, 300.0, 1020.0)?,
//!                          CArmPose::ap(850.0, volume.center()).world_to_camera());
//! let drr = Siddon::default().render(&volume, &camera)?;
//! assert_eq!((drr.height(), drr.width()), (32, 32));
//! assert!(drr.max() > 0.0);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(missing_docs)]

#[cfg(feature = "eval")]
pub mod benchmark;
mod config;
mod error;
#[cfg(feature = "eval")]
pub mod eval;
#[cfg(feature = "eval")]
pub mod fixed_landmark;
pub mod landmarks;
pub mod prepared;
pub mod progress;
pub mod registration;
mod result;
pub mod xray;

pub use error::RayembError;
pub use rayemb_drr as drr;
pub use rayemb_embed as embed;
pub use rayemb_geom as geom;
pub use rayemb_image as image;
pub use rayemb_physics as physics;
pub use rayemb_pnp as pnp;
pub use rayemb_refine as refine;
pub use rayemb_subspace as subspace;
pub use registration::{
    AlignmentCheck, Hypothesis, MAX_BANK_ENTRIES, MultiViewResult, PoseEstimate, PrepareConfig, Registration,
    RegistrationConfig, RegistrationResult, SearchStarts, View, ViewResult, Warning,
};
pub use xray::Xray;
