//! What every DRR renderer shares: the [`Renderer`] trait (one line integral per ray) and the
//! parallel loops over a detector's pixels, a subset of them, or arbitrary rays.

use nalgebra::{Matrix4, Point3};
use rayemb_geom::Camera;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::DrrError;
use crate::volume::Volume;
use rayemb_image::Image;

/// A DRR renderer: the line integral of a volume along rays from the X-ray source.
///
/// Implementors provide [`integrate`](Renderer::integrate) for one ray in CT voxel coordinates;
/// the provided methods render whole detectors, pixel subsets and ray lists in parallel (rayon,
/// one task per image row or chunk of rays). DRR pixels are `∑ value × length (mm)`: with a
/// density in mm⁻¹ they are optical depths.
///
/// ```
/// use rayemb_drr::{Phantom, Renderer, Siddon};
/// use rayemb_geom::{CArmPose, Camera, Detector};
/// let volume = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
/// let camera = Camera::new(Detector::square(16, 300.0, 1020.0)?,
///                          CArmPose::ap(850.0, volume.center()).world_to_camera());
/// let drr = Siddon::default().render(&volume, &camera)?;
/// let some = Siddon::default().render_pixels(&volume, &camera, &[0, 136])?;
/// assert_eq!(some[1], drr.get(8, 8));
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub trait Renderer: Sync {
    /// The line integral of `volume` from `source` to `target`, both in CT voxel coordinates,
    /// where `length_mm` is the world length of that segment. Zero when the ray misses.
    fn integrate(&self, volume: &Volume<f32>, source: &[f64; 3], target: &[f64; 3], length_mm: f64) -> f32;

    /// Renders every pixel of `camera`'s detector (rays through pixel centres).
    ///
    /// ```
    /// # use rayemb_drr::{Phantom, Renderer, Trilinear};
    /// # use rayemb_geom::{CArmPose, Camera, Detector};
    /// # let volume = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
    /// # let camera = Camera::new(Detector::square(16, 300.0, 1020.0)?, CArmPose::ap(850.0, volume.center()).world_to_camera());
    /// let drr = Trilinear::default().render(&volume, &camera)?;
    /// assert_eq!(drr.data().len(), 256);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    fn render(&self, volume: &Volume<f32>, camera: &Camera) -> Result<Image, DrrError> {
        let frame = RayFrame::new(volume, camera)?;
        let (h, w) = (camera.detector().height(), camera.detector().width());
        // Square tiles of neighbouring rays walk through the same voxels close in time, so
        // they share cache lines; each tile is one rayon task.
        const TILE: usize = 8;
        let (th, tw) = (h.div_ceil(TILE), w.div_ceil(TILE));
        let tiles: Vec<Vec<f32>> = (0..th * tw)
            .into_par_iter()
            .map(|t| {
                let (r0, c0) = ((t / tw) * TILE, (t % tw) * TILE);
                let mut out = Vec::with_capacity(TILE * TILE);
                for r in r0..(r0 + TILE).min(h) {
                    for c in c0..(c0 + TILE).min(w) {
                        let (target, len) = frame.pixel_target(camera, r * w + c);
                        out.push(self.integrate(volume, &frame.source, &target, len));
                    }
                }
                out
            })
            .collect();
        let mut data = vec![0f32; h * w];
        for (t, tile) in tiles.iter().enumerate() {
            let (r0, c0) = ((t / tw) * TILE, (t % tw) * TILE);
            let cols = (c0 + TILE).min(w) - c0;
            for (i, row) in tile.chunks(cols).enumerate() {
                data[(r0 + i) * w + c0..][..cols].copy_from_slice(row);
            }
        }
        Ok(Image::new(h, w, data)?)
    }

    /// Renders the pixels with flat indices `pixels` (`row * width + col`), in that order: for
    /// sparse losses that need a fraction of the image.
    ///
    /// ```
    /// # use rayemb_drr::{Phantom, Renderer, Siddon};
    /// # use rayemb_geom::{CArmPose, Camera, Detector};
    /// # let volume = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
    /// # let camera = Camera::new(Detector::square(16, 300.0, 1020.0)?, CArmPose::ap(850.0, volume.center()).world_to_camera());
    /// assert!(Siddon::default().render_pixels(&volume, &camera, &[256]).is_err()); // out of range
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    fn render_pixels(&self, volume: &Volume<f32>, camera: &Camera, pixels: &[usize]) -> Result<Vec<f32>, DrrError> {
        let frame = RayFrame::new(volume, camera)?;
        let d = camera.detector();
        if let Some(&index) = pixels.iter().find(|p| **p >= d.num_pixels()) {
            return Err(DrrError::PixelOutOfRange { index, height: d.height(), width: d.width() });
        }
        let mut out = vec![0f32; pixels.len()];
        out.par_chunks_mut(256).zip(pixels.par_chunks(256)).for_each(|(o, p)| {
            for (o, p) in o.iter_mut().zip(p) {
                let (t, len) = frame.pixel_target(camera, *p);
                *o = self.integrate(volume, &frame.source, &t, len);
            }
        });
        Ok(out)
    }

    /// Renders rays from `source` to each of `targets` (all CT world, mm), as DiffDRR's
    /// `(source, target)` pairs.
    ///
    /// ```
    /// # use rayemb_drr::{Phantom, Renderer, Siddon};
    /// # use rayemb_geom::nalgebra::{Point3, Vector3};
    /// # let volume = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
    /// let s = volume.center() + Vector3::new(0.0, 500.0, 0.0);
    /// let t = volume.center() - Vector3::new(0.0, 500.0, 0.0);
    /// let v = Siddon::default().render_rays(&volume, &s, &[t])?;
    /// assert!(v[0] > 0.0);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    fn render_rays(
        &self,
        volume: &Volume<f32>,
        source: &Point3<f64>,
        targets: &[Point3<f64>],
    ) -> Result<Vec<f32>, DrrError> {
        check_source(volume, source)?;
        let w2v = volume.world_to_voxel();
        let s = to_arr(&w2v.transform_point(source));
        let mut out = vec![0f32; targets.len()];
        out.par_chunks_mut(256).zip(targets.par_chunks(256)).for_each(|(o, t)| {
            for (o, t) in o.iter_mut().zip(t) {
                let tv = to_arr(&w2v.transform_point(t));
                *o = self.integrate(volume, &s, &tv, (t - source).norm());
            }
        });
        Ok(out)
    }
}

/// How far a ray runs.
///
/// ```
/// use rayemb_drr::RayExtent;
/// assert_eq!(RayExtent::default(), RayExtent::BeyondDetector);
/// assert_eq!(RayExtent::SourceToDetector.alpha_max(), 1.0);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum RayExtent {
    /// The half-line from the source through the detector pixel: a detector plane that cuts the
    /// CT's box does not stop the ray. DiffDRR's behaviour, and the same as `SourceToDetector`
    /// whenever the detector is outside the box.
    #[default]
    BeyondDetector,
    /// Only the segment from the source to the detector.
    SourceToDetector,
}

impl RayExtent {
    /// The largest ray parameter integrated (the detector is at 1).
    ///
    /// ```
    /// assert!(rayemb_drr::RayExtent::BeyondDetector.alpha_max().is_infinite());
    /// ```
    pub fn alpha_max(self) -> f64 {
        match self {
            RayExtent::BeyondDetector => f64::INFINITY,
            RayExtent::SourceToDetector => 1.0,
        }
    }
}

#[inline]
pub(crate) fn to_arr(p: &Point3<f64>) -> [f64; 3] {
    [p.x, p.y, p.z]
}

/// Refuses a source inside (or on the faces of) the volume's box.
pub(crate) fn check_source(volume: &Volume<f32>, source: &Point3<f64>) -> Result<(), DrrError> {
    if source.iter().any(|v| !v.is_finite()) {
        return Err(DrrError::InvalidParameter { what: "X-ray source", reason: format!("{source:?} is not finite") });
    }
    if volume.contains_world(source) {
        return Err(DrrError::SourceInsideVolume { source_world: to_arr(source) });
    }
    Ok(())
}

/// A camera's rays in CT voxel coordinates: the source, and the map from camera-frame detector
/// points to voxel coordinates (so each pixel costs one affine map).
pub(crate) struct RayFrame {
    pub(crate) source: [f64; 3],
    camera_to_voxel: Matrix4<f64>,
}

impl RayFrame {
    pub(crate) fn new(volume: &Volume<f32>, camera: &Camera) -> Result<Self, DrrError> {
        let source_world = camera.source();
        check_source(volume, &source_world)?;
        let camera_to_voxel = volume.world_to_voxel() * camera.camera_to_world().to_matrix4();
        Ok(Self { source: to_arr(&volume.world_to_voxel_point(&source_world)), camera_to_voxel })
    }

    /// The voxel-space target of pixel `index` (flat, row-major) and the ray's world length.
    #[inline]
    pub(crate) fn pixel_target(&self, camera: &Camera, index: usize) -> ([f64; 3], f64) {
        let w = camera.detector().width();
        let (r, c) = (index / w, index % w);
        let p = camera.detector_point_camera(c as f64 + 0.5, r as f64 + 0.5);
        // The source is the camera origin, so the ray's length is |p|.
        (to_arr(&self.camera_to_voxel.transform_point(&p)), p.coords.norm())
    }
}
