//! CT volumes and digitally reconstructed radiographs (DRRs).
//!
//! - [`Volume`] (CT voxels with their voxel-to-world affine), [`LabelMap`] and [`Mask`], read
//!   from NIfTI-1 (`.nii`, `.nii.gz`) with [`Volume::from_nifti`]; CTs also from a directory of
//!   uncompressed DICOM slices with [`Volume::from_dicom_series`] (or one series of several with
//!   [`Volume::from_dicom_series_uid`]), and from either with [`Volume::open`]. Both readers
//!   give CT world in RAS+ mm (DICOM's LPS patient frame is flipped in x and y), so a DICOM
//!   series and its NIfTI conversion read as the same volume;
//! - [`HuConversion`]: Hounsfield units to DiffDRR's density (to match the peer) or to physical
//!   attenuation;
//! - renderers behind one [`Renderer`] trait: exact incremental [`Siddon`] tracing and
//!   [`Trilinear`] ray marching, over whole detectors, pixel subsets or explicit rays, in
//!   parallel; per-label channels with [`Siddon::render_channels`];
//! - DRRs as `rayemb_image::Image` (f32, row-major, row 0 at the top);
//! - a procedural [`Phantom`], the embedded default that needs no download.
//!
//! Frames and units follow `rayemb_geom`'s crate docs: CT voxel coordinates have voxel centres
//! at integers; CT world is the affine's frame in mm; a DRR pixel is `∑ value × length (mm)`.
//!
//! ```
//! use rayemb_drr::{Phantom, Renderer, Siddon};
//! use rayemb_image::PngOptions;
//! use rayemb_geom::{CArmPose, Camera, Detector};
//!
//! let phantom = Phantom::builder().seed(0).dims([48, 48, 48]).build()?;
//! let mu = phantom.attenuation()?;
//! let view = CArmPose::new(30f64.to_radians(), 0.0, 0.0, 850.0, mu.center());
//! let camera = Camera::new(Detector::square(64, 300.0, 1020.0)?, view.world_to_camera());
//! let drr = Siddon::default().render(&mu, &camera)?;
//! assert!(drr.max() > 1.0); // optical depth through the torso
//! drr.save_png(std::env::temp_dir().join("rayemb-lib-doc.png"), &PngOptions::default())?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(missing_docs)]

mod attenuation;
mod bricks;
mod dicom;
mod error;
mod mask;
mod nifti;
mod phantom;
mod render;
mod siddon;
mod trilinear;
mod volume;

pub use attenuation::{BONE_HU, HuConversion, MU_WATER};
pub use error::DrrError;
pub use mask::{BoneSource, Mask, TOTALSEGMENTATOR_BONES};
pub use nifti::nifti_bytes;
pub use phantom::{Phantom, PhantomBuilder, PhantomLabel};
pub use render::{RayExtent, Renderer};
pub use siddon::Siddon;
pub use trilinear::Trilinear;
pub use volume::{LabelMap, MAX_VOXELS, Volume};

/// Re-exported so users name the same matrix types as rayemb.
pub use nalgebra;
