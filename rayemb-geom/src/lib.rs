//! Geometry of intra-operative 2D/3D registration: rigid poses, the X-ray detector, projection,
//! the C-arm parametrisation and its template grid, and the paper's error metrics.
//!
//! # Conventions (every rayemb crate follows them)
//!
//! **Units.** Millimetres and radians in every API. Geometry is `f64`; images and embeddings are
//! `f32`.
//!
//! **Frames.**
//! - *CT voxel*: continuous voxel indices `(i, j, k)` along the volume's first, second and third
//!   axes; the centre of voxel `(i, j, k)` is at the integer point, so the voxel covers
//!   `[i - 0.5, i + 0.5) x [j - 0.5, j + 0.5) x [k - 0.5, k + 0.5)`.
//! - *CT world*: millimetres in the frame of the volume's voxel-to-world affine (the NIfTI sform,
//!   else qform). NIfTI world space is RAS+: +x towards the patient's right, +y anterior,
//!   +z superior (head). The C-arm angles ([`CArmPose`]) are defined in this frame.
//! - *Camera*: origin at the X-ray source; +x along image columns (to the right), +y along image
//!   rows (down), +z from the source towards the detector. A [`Pose`] maps CT world to camera and
//!   is always a proper rotation (determinant +1): a mirrored image is a property of the
//!   [`Detector`] (`with_x_flip`), never of the pose.
//! - *Pixel*: `(u, v)` with `u` along columns and `v` along rows, origin at the image's top-left
//!   corner. Pixel `(row r, col c)` covers `u in [c, c + 1)`, `v in [r, r + 1)`, so its centre is
//!   `(c + 0.5, r + 0.5)`. Images are stored row-major with row 0 at the top.
//!
//! **Projection.** A camera point `X = (x, y, z)` with `z > 0` lands on pixel
//! `(u, v) = (fx x / z + cx, fy y / z + cy)` with `fx = sdd / delx`, `fy = sdd / dely`
//! ([`Detector::intrinsics`]). The detector plane is `z = sdd`.
//!
//! This is the convention of DiffDRR 0.6.1 with `reverse_x_axis = True` (its default), folded into a
//! proper camera frame: DiffDRR's camera has x and y reversed relative to columns and rows, a
//! 180-degree turn about z (see [`CArmPose::from_diffdrr`]).
//!
//! # Example
//! ```
//! use rayemb_geom::{CArmPose, Camera, Detector};
//! use nalgebra::Point3;
//!
//! let detector = Detector::new(256, 256, 1020.0, 1.171875, 1.171875)?;
//! let pose = CArmPose::ap(850.0, Point3::origin()).world_to_camera();
//! let camera = Camera::new(detector, pose);
//! // The isocentre lands on the principal point, the centre of the image.
//! let uv = camera.project(&Point3::origin()).unwrap();
//! assert!((uv.x - 128.0).abs() < 1e-9 && (uv.y - 128.0).abs() < 1e-9);
//! # Ok::<(), rayemb_geom::GeomError>(())
//! ```
#![deny(missing_docs)]

mod carm;
mod detector;
mod error;
mod intrinsics;
mod metrics;
mod projection;
mod rigid;
mod template_grid;

pub use carm::CArmPose;
pub use detector::Detector;
pub use error::GeomError;
pub use intrinsics::Intrinsics;
pub use metrics::{ErrorSummary, gfr, mean, median, mpd, mtre, percentile};
pub use projection::{Camera, Ray};
pub use rigid::{Axis, EulerConvention, Pose, RigidTransform};
pub use template_grid::{MAX_TEMPLATES, TemplateGrid};

/// Re-exported so users name the same point and matrix types as rayemb.
pub use nalgebra;
