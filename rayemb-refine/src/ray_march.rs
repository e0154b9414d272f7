//! Differentiable trilinear ray marching: DRR pixels and their exact derivatives with respect to
//! a 6-DoF perturbation of the pose, in one pass over the volume.
//!
//! A pixel's value is `I = step * sum_k mu(p_k)`, with `p_k` at the fixed distances
//! `t_k = (k + 1/2) * step` (mm) from the X-ray source along the unit ray through the pixel's
//! centre, and `mu` the trilinear interpolant of the voxels padded with one layer of zeros (so
//! it falls continuously to 0 outside the volume; samples where it is 0 are skipped). Because
//! the `t_k` do not depend on the pose, `dI/dpose = step * sum_k grad mu(p_k) . dp_k/dpose` is
//! the exact derivative of this sum wherever the interpolant is differentiable (everywhere but
//! on voxel-centre planes, a set of measure zero).
//!
//! The voxels are 16-bit codes ([`MarchVolume`]); the samples' positions and the codes'
//! interpolation are f32, their sums f32 over blocks of 16 samples and f64 over the blocks,
//! scaled to values once per ray; neighbouring rays are marched together, sixteen in one
//! AVX-512 register or eight in an AVX2 one (chosen at run time; `RAYEMB_SIMD=avx2` or
//! `baseline` caps it), with the same operations in the same order as the one-ray loop, so all
//! give the same bits.
//!
//! The perturbation is about a pivot `c` (camera frame, mm; the refiner uses the CT's centre at
//! the starting pose) with camera-frame axes: `delta = (v, w)` in se(3) (translation first, as
//! [`rayemb_geom::RigidTransform::exp`]) moves a camera-frame point `x` to
//! `c + exp(delta)(x - c)`, see [`perturb`]. Rotations therefore turn the anatomy about its own
//! centre rather than about the source, which keeps rotation and translation nearly decoupled.

use nalgebra::{Matrix3, Matrix4, Point3, Vector3, Vector6};
use rayemb_drr::Volume;
use rayemb_geom::{Camera, Pose, RigidTransform};
use rayemb_image::Image;
use rayon::prelude::*;

use crate::error::RefineError;

/// A volume prepared for [`RayMarcher`]: cropped to the bounding box of its non-zero voxels
/// (which changes no line integral: the interpolant is zero outside them either way) and padded
/// with one layer of zeros on every side, so that interpolation needs no bounds checks.
///
/// Its voxels are held as 16-bit codes on an even scale from the least value (or 0) to the
/// largest (or 0), zero exactly among them: half the bytes of f32, so that the finest levels'
/// volumes stay in cache, where the marcher would otherwise wait on memory. The step is 1/65535
/// of that range (a CT's density to within about 1e-5 of bone's), far below a CT's noise.
///
/// ```
/// use rayemb_drr::Phantom;
/// use rayemb_refine::MarchVolume;
/// let mu = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
/// let prepared = MarchVolume::new(&mu)?;
/// assert_eq!(prepared.dims(), [32, 32, 32]);
/// assert!(prepared.cropped_dims().iter().all(|d| *d <= 32));
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone)]
pub struct MarchVolume {
    dims: [usize; 3],
    cropped: [usize; 3],
    padded: [usize; 3],
    /// The padded voxels' codes: a value is `scale * (code - zero)`.
    data: Vec<u16>,
    scale: f64,
    zero: u16,
    /// CT world -> padded voxel coordinates (the first non-zero voxel's centre at 1).
    world_to_padded: Matrix4<f64>,
    /// The original volume's box test needs its own map.
    world_to_voxel: Matrix4<f64>,
}

impl MarchVolume {
    /// Crops and pads `volume` (any values; non-finite ones are refused).
    ///
    /// ```
    /// use rayemb_drr::{Volume, nalgebra::Matrix4};
    /// let mut v = Volume::filled([2, 2, 2], 1.0f32, Matrix4::identity())?;
    /// v.data_mut()[3] = f32::NAN;
    /// assert!(rayemb_refine::MarchVolume::new(&v).is_err());
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn new(volume: &Volume<f32>) -> Result<Self, RefineError> {
        volume.check_finite()?;
        let (lo, hi) = support(volume).unwrap_or(([0; 3], [0; 3]));
        Ok(Self::cropped_to(volume, lo, hi))
    }

    /// `volume` and `part` (on the same grid, e.g. a density and its bone part) cropped to the
    /// same box, so that [`mixed`](Self::mixed) can add them voxel by voxel.
    ///
    /// ```
    /// use rayemb_drr::{Volume, nalgebra::Matrix4};
    /// use rayemb_refine::MarchVolume;
    /// let mut v = Volume::filled([6, 4, 5], 0.0f32, Matrix4::identity())?;
    /// let mut part = v.clone();
    /// v.data_mut()[1] = 2.0; // voxel (1, 0, 0)
    /// part.data_mut()[3] = 1.0; // voxel (3, 0, 0)
    /// let (a, b) = MarchVolume::pair(&v, &part)?;
    /// assert_eq!((a.cropped_dims(), b.cropped_dims()), ([3, 1, 1], [3, 1, 1]));
    /// assert_eq!(a.mixed(&b, 0.5)?.cropped_dims(), [3, 1, 1]);
    /// assert!(MarchVolume::pair(&v, &Volume::filled([6, 4, 4], 0.0f32, Matrix4::identity())?).is_err());
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn pair(volume: &Volume<f32>, part: &Volume<f32>) -> Result<(Self, Self), RefineError> {
        volume.check_finite()?;
        part.check_finite()?;
        volume.check_same_grid(part)?;
        let (lo, hi) = match (support(volume), support(part)) {
            (Some((a, b)), Some((c, d))) => {
                (std::array::from_fn(|i| a[i].min(c[i])), std::array::from_fn(|i| b[i].max(d[i])))
            }
            (Some(s), None) | (None, Some(s)) => s,
            (None, None) => ([0; 3], [0; 3]),
        };
        Ok((Self::cropped_to(volume, lo, hi), Self::cropped_to(part, lo, hi)))
    }

    /// `self + weight * part`, voxel by voxel: `part` must be cropped like `self` (a
    /// [`pair`](Self::pair)); otherwise an error.
    pub fn mixed(&self, part: &Self, weight: f32) -> Result<Self, RefineError> {
        if part.padded != self.padded || part.world_to_padded != self.world_to_padded || part.dims != self.dims {
            return Err(RefineError::InvalidParameter {
                what: "volume part",
                reason: format!(
                    "cropped to {:?} of {:?}, the volume to {:?} of {:?}: not made as a pair",
                    part.cropped, part.dims, self.cropped, self.dims
                ),
            });
        }
        if !weight.is_finite() {
            return Err(RefineError::InvalidParameter { what: "part weight", reason: format!("{weight}") });
        }
        let mix = |i: usize| self.value(i) + weight * part.value(i);
        let n = self.data.len();
        let (least, most) = span((0..n).into_par_iter().map(mix));
        let coding = Coding::spanning(least, most);
        let data = (0..n).into_par_iter().map(|i| coding.code(mix(i))).collect();
        let Coding { scale, zero } = coding;
        Ok(Self {
            dims: self.dims,
            cropped: self.cropped,
            padded: self.padded,
            data,
            scale,
            zero,
            world_to_padded: self.world_to_padded,
            world_to_voxel: self.world_to_voxel,
        })
    }

    /// The voxels `lo..=hi` of `volume` with one voxel of zeros around them.
    fn cropped_to(volume: &Volume<f32>, lo: [usize; 3], hi: [usize; 3]) -> Self {
        let (dims, src) = (volume.dims(), volume.data());
        let cropped = [hi[0] + 1 - lo[0], hi[1] + 1 - lo[1], hi[2] + 1 - lo[2]];
        let padded = [cropped[0] + 2, cropped[1] + 2, cropped[2] + 2];
        // The voxels lo..=hi coded straight into the padded grid: no f32 copy of the volume.
        let row = |j: usize, k: usize| {
            let from = lo[0] + dims[0] * (j + lo[1] + dims[1] * (k + lo[2]));
            &src[from..from + cropped[0]]
        };
        let (least, most) = span(
            (0..cropped[2])
                .into_par_iter()
                .flat_map_iter(|k| (0..cropped[1]).flat_map(move |j| row(j, k).iter().copied())),
        );
        let coding = Coding::spanning(least, most);
        let slice = padded[0] * padded[1];
        let mut data = vec![coding.zero; slice * padded[2]];
        data.par_chunks_mut(slice).skip(1).take(cropped[2]).enumerate().for_each(|(k, out)| {
            for j in 0..cropped[1] {
                let to = 1 + padded[0] * (j + 1);
                for (o, v) in out[to..to + cropped[0]].iter_mut().zip(row(j, k)) {
                    *o = coding.code(*v);
                }
            }
        });
        let shift = Matrix4::new_translation(&Vector3::new(1.0 - lo[0] as f64, 1.0 - lo[1] as f64, 1.0 - lo[2] as f64));
        let Coding { scale, zero } = coding;
        Self {
            dims,
            cropped,
            padded,
            data,
            scale,
            zero,
            world_to_padded: shift * volume.world_to_voxel(),
            world_to_voxel: *volume.world_to_voxel(),
        }
    }

    /// Padded voxel `i`'s value, as its code holds it.
    fn value(&self, i: usize) -> f32 {
        (self.scale * (f64::from(self.data[i]) - f64::from(self.zero))) as f32
    }

    /// The dimensions of the volume it was made from.
    ///
    /// ```
    /// # use rayemb_drr::{Volume, nalgebra::Matrix4};
    /// let v = Volume::filled([3, 4, 5], 1.0f32, Matrix4::identity())?;
    /// assert_eq!(rayemb_refine::MarchVolume::new(&v)?.dims(), [3, 4, 5]);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// The dimensions after cropping to the non-zero voxels.
    ///
    /// ```
    /// # use rayemb_drr::{Volume, nalgebra::Matrix4};
    /// let mut v = Volume::filled([6, 4, 5], 0.0f32, Matrix4::identity())?;
    /// v.data_mut()[1] = 2.0; // voxel (1, 0, 0)
    /// assert_eq!(rayemb_refine::MarchVolume::new(&v)?.cropped_dims(), [1, 1, 1]);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn cropped_dims(&self) -> [usize; 3] {
        self.cropped
    }

    /// The pixels of `camera` whose rays the scan covers: 1 where a ray crosses the CT's whole
    /// slab (at least `min_fraction` of its chord through the scan's box continued without end
    /// along the slice axis, the voxel axis nearest world z, lies inside the box) or misses the
    /// scan beside it, 0 where it leaves through the first or last slice early or passes beyond
    /// them. There the X-ray shows the body continuing beyond the scanned range, which the DRR
    /// cannot show (it renders air).
    ///
    /// ```
    /// use rayemb_drr::Phantom;
    /// use rayemb_geom::{CArmPose, Camera, Detector};
    /// use rayemb_refine::MarchVolume;
    /// let mu = Phantom::builder().dims([32, 32, 32]).field_mm(160.0).build()?.attenuation()?;
    /// let vol = MarchVolume::new(&mu)?;
    /// // AP, with a field wider than the scan is long: the rows beyond its ends are not covered.
    /// let cam = Camera::new(Detector::square(64, 400.0, 1020.0)?, CArmPose::ap(850.0, mu.center()).world_to_camera());
    /// let covered = vol.scan_coverage(&cam, 0.9)?;
    /// assert_eq!(covered.get(32, 32), 1.0);
    /// let uncovered = covered.data().iter().filter(|w| **w == 0.0).count();
    /// assert!(uncovered > 64 * 8 && uncovered < 64 * 40, "{uncovered}");
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn scan_coverage(&self, camera: &Camera, min_fraction: f64) -> Result<Image, RefineError> {
        if !(0.0..=1.0).contains(&min_fraction) {
            return Err(RefineError::InvalidParameter {
                what: "scan coverage fraction",
                reason: format!("{min_fraction} is not in [0, 1]"),
            });
        }
        let v2w = self
            .world_to_voxel
            .try_inverse()
            .ok_or(RefineError::InvalidParameter { what: "volume affine", reason: "not invertible".into() })?;
        let axis = (0..3).max_by(|a, b| v2w[(2, *a)].abs().total_cmp(&v2w[(2, *b)].abs())).unwrap_or(2);
        let c2v = self.world_to_voxel * camera.camera_to_world().to_matrix4();
        let m: Matrix3<f64> = c2v.fixed_view::<3, 3>(0, 0).into_owned();
        let origin: Vector3<f64> = c2v.fixed_view::<3, 1>(0, 3).into_owned();
        let det = camera.detector();
        let (h, w) = (det.height(), det.width());
        let dims = self.dims;
        let weights = (0..h * w)
            .into_par_iter()
            .map(|i| {
                let q = camera.detector_point_camera((i % w) as f64 + 0.5, (i / w) as f64 + 0.5).coords;
                let d = m * (q / q.norm());
                // The chord through the box's slabs `axes`; None when the ray misses them.
                let chord = |axes: &mut dyn Iterator<Item = usize>| {
                    let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
                    for a in axes {
                        let (lo, hi) = (-0.5, dims[a] as f64 - 0.5);
                        if d[a].abs() > 1e-12 {
                            let (ta, tb) = ((lo - origin[a]) / d[a], (hi - origin[a]) / d[a]);
                            t0 = t0.max(ta.min(tb));
                            t1 = t1.min(ta.max(tb));
                        } else if origin[a] <= lo || origin[a] >= hi {
                            return None;
                        }
                    }
                    (t0 < t1).then_some(t1 - t0)
                };
                let lateral = chord(&mut (0..3).filter(|a| *a != axis));
                match lateral {
                    None => 1.0,
                    Some(l) => match chord(&mut (0..3)) {
                        Some(c) if c >= min_fraction * l => 1.0,
                        _ => 0.0,
                    },
                }
            })
            .collect();
        Ok(Image::new(h, w, weights)?)
    }

    /// Whether a CT-world point lies in the original volume's box (voxel faces at -0.5, n - 0.5).
    fn contains_world(&self, p: &Point3<f64>) -> bool {
        let v = self.world_to_voxel.transform_point(p);
        (0..3).all(|a| v[a] >= -0.5 && v[a] <= self.dims[a] as f64 - 0.5)
    }
}

/// [`MarchVolume`]'s coding of its voxels: a value is `scale * (code - zero)`, the range from
/// the least value (or 0) to the largest (or 0) in 65535 steps, rounded to the nearest; zero is
/// a code of its own, so that the padding and the air are exactly zero.
#[derive(Debug, Clone, Copy)]
struct Coding {
    scale: f64,
    zero: u16,
}

impl Coding {
    /// The coding of values from `lo` to `hi` (`lo <= 0 <= hi`).
    fn spanning(lo: f32, hi: f32) -> Self {
        let (lo, hi) = (f64::from(lo), f64::from(hi));
        if hi == lo {
            return Self { scale: 1.0, zero: 0 };
        }
        let steps = f64::from(u16::MAX);
        // Zero on a code, and the least scale that keeps the least and the largest value on codes.
        let zero = (-lo / (hi - lo) * steps).round();
        let mut scale = 0.0f64;
        if zero > 0.0 {
            scale = scale.max(-lo / zero);
        }
        if zero < steps {
            scale = scale.max(hi / (steps - zero));
        }
        Self { scale, zero: zero as u16 }
    }

    /// The code nearest `v`.
    fn code(&self, v: f32) -> u16 {
        (f64::from(v) / self.scale + f64::from(self.zero)).round().clamp(0.0, f64::from(u16::MAX)) as u16
    }
}

/// The least and the largest of `values` and 0, the same however rayon splits the work.
fn span(values: impl ParallelIterator<Item = f32>) -> (f32, f32) {
    values
        .fold(|| (0.0f32, 0.0f32), |(lo, hi), v| (lo.min(v), hi.max(v)))
        .reduce(|| (0.0, 0.0), |a, b| (a.0.min(b.0), a.1.max(b.1)))
}

/// The smallest box `(lo, hi)` (voxel indices, inclusive) holding every non-zero voxel; `None`
/// for an all-zero volume (which one zero voxel renders the same).
fn support(volume: &Volume<f32>) -> Option<([usize; 3], [usize; 3])> {
    let dims = volume.dims();
    let src = volume.data();
    let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            let row = &src[dims[0] * (j + dims[1] * k)..][..dims[0]];
            if let (Some(first), Some(last)) = (row.iter().position(|v| *v != 0.0), row.iter().rposition(|v| *v != 0.0))
            {
                for (a, i) in [(0, first), (1, j), (2, k)] {
                    lo[a] = lo[a].min(i);
                }
                for (a, i) in [(0, last), (1, j), (2, k)] {
                    hi[a] = hi[a].max(i);
                }
            }
        }
    }
    (lo[0] != usize::MAX).then_some((lo, hi))
}

/// The pose moved by the perturbation `delta = (v, w)` about `pivot` (camera frame, mm):
/// a CT-world point `X` lands at `c + exp(delta)(pose(X) - c)`.
///
/// ```
/// use rayemb_geom::{nalgebra::{Point3, Vector6}, Pose};
/// use rayemb_refine::perturb;
/// let c = Point3::new(0.0, 0.0, 800.0);
/// let p = perturb(&Pose::identity(), &c, &Vector6::new(0.0, 0.0, 0.0, 0.0, 0.3, 0.0));
/// assert!((p.apply(&c) - c).norm() < 1e-12); // rotations keep the pivot fixed
/// ```
pub fn perturb(pose: &Pose, pivot: &Point3<f64>, delta: &Vector6<f64>) -> Pose {
    let to = RigidTransform::new(Default::default(), -pivot.coords);
    let back = RigidTransform::new(Default::default(), pivot.coords);
    pose.then(&to).then(&RigidTransform::exp(delta)).then(&back)
}

/// Trilinear ray marching with a fixed step, with the pose Jacobian of every pixel.
///
/// ```
/// use rayemb_drr::Phantom;
/// use rayemb_geom::{CArmPose, Camera, Detector};
/// use rayemb_refine::{MarchVolume, RayMarcher};
/// let mu = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
/// let vol = MarchVolume::new(&mu)?;
/// let cam = Camera::new(Detector::square(16, 300.0, 1020.0)?, CArmPose::ap(850.0, mu.center()).world_to_camera());
/// let drr = RayMarcher::default().render(&vol, &cam)?;
/// assert!(drr.get(8, 8) > 0.0 && drr.max() > drr.min());
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RayMarcher {
    step_mm: f64,
}

impl Default for RayMarcher {
    /// 1 mm steps.
    fn default() -> Self {
        Self { step_mm: 1.0 }
    }
}

impl RayMarcher {
    /// Sets the step along the ray (mm, finite and > 0).
    ///
    /// ```
    /// assert!(rayemb_refine::RayMarcher::default().with_step_mm(-1.0).is_err());
    /// ```
    pub fn with_step_mm(mut self, step_mm: f64) -> Result<Self, RefineError> {
        if !step_mm.is_finite() || step_mm <= 0.0 {
            return Err(RefineError::InvalidParameter { what: "ray step", reason: format!("{step_mm} mm") });
        }
        self.step_mm = step_mm;
        Ok(self)
    }

    /// The step (mm).
    ///
    /// ```
    /// assert_eq!(rayemb_refine::RayMarcher::default().step_mm(), 1.0);
    /// ```
    pub fn step_mm(&self) -> f64 {
        self.step_mm
    }

    /// The whole detector's DRR (no Jacobian).
    ///
    /// ```
    /// # use rayemb_drr::Phantom;
    /// # use rayemb_geom::{CArmPose, Camera, Detector};
    /// # use rayemb_refine::{MarchVolume, RayMarcher};
    /// # let mu = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
    /// # let vol = MarchVolume::new(&mu)?;
    /// let cam = Camera::new(Detector::square(8, 300.0, 1020.0)?, CArmPose::ap(850.0, mu.center()).world_to_camera());
    /// assert_eq!(RayMarcher::default().render(&vol, &cam)?.data().len(), 64);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn render(&self, volume: &MarchVolume, camera: &Camera) -> Result<Image, RefineError> {
        let d = camera.detector();
        let mut values = vec![0f32; d.num_pixels()];
        self.render_into(volume, camera, &Point3::origin(), None, &mut values, None)?;
        Ok(Image::new(d.height(), d.width(), values)?)
    }

    /// Renders the pixels `pixels` (flat `row * width + col`; `None`: all, row-major) into
    /// `values`, and with `jacobian` each pixel's derivative with respect to the perturbation
    /// about `pivot` (camera frame, mm) of [`perturb`]: `[dI/dv_x, dI/dv_y, dI/dv_z, dI/dw_x,
    /// dI/dw_y, dI/dw_z]` (per mm and per radian). Parallel over chunks of rays; allocates
    /// nothing.
    ///
    /// ```
    /// # use rayemb_drr::Phantom;
    /// # use rayemb_geom::{CArmPose, Camera, Detector};
    /// # use rayemb_refine::{MarchVolume, RayMarcher, RefineError};
    /// # let mu = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
    /// # let vol = MarchVolume::new(&mu)?;
    /// let cam = Camera::new(Detector::square(8, 300.0, 1020.0)?, CArmPose::ap(850.0, mu.center()).world_to_camera());
    /// let pivot = cam.world_to_camera().apply(&mu.center());
    /// let (mut v, mut j) = (vec![0f32; 2], vec![[0f32; 6]; 2]);
    /// RayMarcher::default().render_into(&vol, &cam, &pivot, Some(&[27, 36]), &mut v, Some(&mut j))?;
    /// // The centre pixels see the phantom; moving it along the beam (z) barely changes them.
    /// assert!(v[0] > 0.0 && j[0][2].abs() < j[0][0].abs().max(j[0][1].abs()) + 1e-3);
    /// let err = RayMarcher::default().render_into(&vol, &cam, &pivot, Some(&[64]), &mut v[..1], None);
    /// assert!(matches!(err, Err(RefineError::InvalidParameter { .. })));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn render_into(
        &self,
        volume: &MarchVolume,
        camera: &Camera,
        pivot: &Point3<f64>,
        pixels: Option<&[usize]>,
        values: &mut [f32],
        jacobian: Option<&mut [[f32; 6]]>,
    ) -> Result<(), RefineError> {
        let det = camera.detector();
        let count = pixels.map_or(det.num_pixels(), <[usize]>::len);
        if values.len() != count {
            return Err(RefineError::SizeMismatch { what: "DRR buffer", expected: count, got: values.len() });
        }
        if let Some(j) = &jacobian
            && j.len() != count
        {
            return Err(RefineError::SizeMismatch { what: "Jacobian buffer", expected: count, got: j.len() });
        }
        if let Some(&p) = pixels.and_then(|p| p.iter().find(|p| **p >= det.num_pixels())) {
            return Err(RefineError::InvalidParameter {
                what: "pixel index",
                reason: format!("{p} is outside the {} x {} detector", det.height(), det.width()),
            });
        }
        if pivot.iter().any(|v| !v.is_finite()) {
            return Err(RefineError::InvalidParameter { what: "pivot", reason: format!("{pivot:?}") });
        }
        let source = camera.source();
        if volume.contains_world(&source) {
            return Err(
                rayemb_drr::DrrError::SourceInsideVolume { source_world: [source.x, source.y, source.z] }.into()
            );
        }
        let kernel = Kernel::new(self.step_mm, volume, camera, pivot);
        const CHUNK: usize = 64;
        let simd = Simd::detect(&kernel);
        // Lane groups of a row's neighbouring pixels, in tiles of BAND rows when the whole
        // detector is rendered: the tile's rays cross the same few slices of the volume, which
        // then stay in cache from one row to the next.
        let width = det.width();
        let (chunk, group_at) = match pixels {
            None => (width * BAND, Groups::Tiles { width }),
            Some(p) => (CHUNK, Groups::Listed(p)),
        };
        let groups = |len: usize| group_at.offsets(len, simd.lanes());
        match jacobian {
            Some(jac) => {
                values.par_chunks_mut(chunk).zip(jac.par_chunks_mut(chunk)).enumerate().for_each(|(ci, (v, j))| {
                    for (off, len) in groups(v.len()) {
                        let at = |l| group_at.pixel(ci * chunk + off + l);
                        let rays = RayGroup::new(&kernel, camera, at, len);
                        let sums = simd.march::<true>(&kernel, &rays);
                        for l in 0..len {
                            (v[off + l], j[off + l]) = kernel.finish::<true>(&rays.rays[l], &sums, l);
                        }
                    }
                })
            }
            None => values.par_chunks_mut(chunk).enumerate().for_each(|(ci, v)| {
                for (off, len) in groups(v.len()) {
                    let at = |l| group_at.pixel(ci * chunk + off + l);
                    let rays = RayGroup::new(&kernel, camera, at, len);
                    let sums = simd.march::<false>(&kernel, &rays);
                    for l in 0..len {
                        v[off + l] = kernel.finish::<false>(&rays.rays[l], &sums, l).0;
                    }
                }
            }),
        }
        Ok(())
    }
}

/// Rows per tile of a whole-detector render.
const BAND: usize = 8;

/// How a render's outputs split into lane groups.
#[derive(Clone, Copy)]
enum Groups<'a> {
    /// Every pixel, row-major, `width` to a row: chunks of [`BAND`] rows, each marched in
    /// tiles as many columns wide as the loop has lanes.
    Tiles { width: usize },
    /// The pixels listed (flat indices): as many consecutive entries to a group as the loop has
    /// lanes.
    Listed(&'a [usize]),
}

impl Groups<'_> {
    /// The pixel of output `i`.
    fn pixel(&self, i: usize) -> usize {
        match self {
            Groups::Tiles { .. } => i,
            Groups::Listed(p) => p[i],
        }
    }

    /// The groups of at most `lanes` rays (offset into the chunk, length) of a chunk of `len`
    /// outputs, in marching order.
    fn offsets(&self, len: usize, lanes: usize) -> impl Iterator<Item = (usize, usize)> {
        let (rows, width) = match *self {
            Groups::Tiles { width } => (len / width.max(1), width),
            Groups::Listed(_) => (1, len),
        };
        (0..width).step_by(lanes).flat_map(move |c0| (0..rows).map(move |r| (r * width + c0, lanes.min(width - c0))))
    }
}

/// The most rays marched together: one per lane of an AVX-512 register ([`Simd::lanes`]).
const LANES: usize = 16;

/// One ray's samples: `n` of them, the `k`-th at `p0 + k * dp` (padded voxels), `t_ref` (mm)
/// from the source along the unit direction `dir` (camera frame) for the first.
#[derive(Clone, Copy, Default)]
struct Ray {
    dir: Vector3<f64>,
    t_ref: f64,
    p0: [f32; 3],
    dp: [f32; 3],
    n: u32,
}

/// Up to [`LANES`] rays, in lane order; lanes past `len` march no samples.
struct RayGroup {
    rays: [Ray; LANES],
}

impl RayGroup {
    fn new(kernel: &Kernel<'_>, camera: &Camera, pixel: impl Fn(usize) -> usize, len: usize) -> Self {
        let width = camera.detector().width();
        let mut rays = [Ray::default(); LANES];
        for (l, ray) in rays.iter_mut().enumerate().take(len) {
            let p = pixel(l);
            *ray = kernel.ray(camera, p / width, p % width);
        }
        Self { rays }
    }

    fn most_samples(&self) -> u32 {
        self.rays.iter().map(|r| r.n).max().unwrap_or(0)
    }
}

/// What marching a [`RayGroup`] sums, per lane: `mu`, its voxel-space gradient, and the
/// gradient weighted by the sample's index (its distance from the first is `k * step`).
///
/// Summed in f32 over blocks of [`BLOCK`] samples, the blocks in f64: the gradient's component
/// along the ray cancels over the ray (mu is 0 at both ends), and what is left of it, the
/// depth derivative the refinement lives on, drowned in an f32 running sum's rounding.
#[derive(Default)]
struct Sums {
    value: [f64; LANES],
    grad: [[f64; LANES]; 3],
    grad_k: [[f64; LANES]; 3],
}

/// Samples summed in f32 before their sum joins the f64 one ([`Sums`]).
const BLOCK: u32 = 16;

impl Sums {
    /// Adds lane `l`'s block sums (`gj`: the gradients weighted by their index within the block,
    /// which starts at sample `k0`).
    #[inline(always)]
    fn flush(&mut self, l: usize, k0: u32, value: f32, g: [f32; 3], gj: [f32; 3]) {
        self.value[l] += f64::from(value);
        for a in 0..3 {
            self.grad[a][l] += f64::from(g[a]);
            self.grad_k[a][l] += f64::from(gj[a]) + f64::from(k0) * f64::from(g[a]);
        }
    }
}

/// How the samples are marched: one lane at a time, eight with AVX2 (a group of sixteen in two
/// halves) or sixteen with AVX-512, decided once per render for this CPU. All do the same f32 operations in
/// the same order, so they give the same bits.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Simd {
    Scalar,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

impl Simd {
    fn detect(kernel: &Kernel<'_>) -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            // The gathers take 32-bit offsets.
            let fits = kernel.data.len() < i32::MAX as usize;
            let cap = simd_cap();
            if fits && cap >= SimdCap::Avx512 && std::is_x86_feature_detected!("avx512f") {
                return Simd::Avx512;
            }
            if fits && cap >= SimdCap::Avx2 && std::is_x86_feature_detected!("avx2") {
                return Simd::Avx2;
            }
        }
        let _ = kernel;
        Simd::Scalar
    }

    /// Rays per group: sixteen for AVX-512; eight for AVX2 and the scalar loop, whose tiles stay
    /// as they were before the AVX-512 loop (sixteen-column tiles were not measured for them).
    fn lanes(self) -> usize {
        match self {
            #[cfg(target_arch = "x86_64")]
            Simd::Avx512 => LANES,
            _ => LANES / 2,
        }
    }

    // The crate's one `unsafe`: calling the AVX2 and AVX-512 loops on a CPU just checked to
    // have them.
    #[allow(unsafe_code)]
    #[inline(always)]
    fn march<const JAC: bool>(self, kernel: &Kernel<'_>, rays: &RayGroup) -> Sums {
        let mut sums = Sums::default();
        match self {
            Simd::Scalar => {
                for (l, ray) in rays.rays.iter().enumerate() {
                    kernel.march_scalar::<JAC>(ray, &mut sums, l);
                }
            }
            #[cfg(target_arch = "x86_64")]
            Simd::Avx2 => {
                // Groups of eight (`lanes`) march in the first half alone.
                for first in (0..LANES).step_by(avx2::WIDTH) {
                    if rays.rays[first..first + avx2::WIDTH].iter().any(|r| r.n > 0) {
                        // SAFETY: `detect` chose `Avx2` only on a CPU with AVX2 and a volume
                        // whose offsets fit the gathers' i32.
                        unsafe { avx2::march::<JAC>(kernel, rays, first, &mut sums) }
                    }
                }
            }
            // SAFETY: `detect` chose `Avx512` only on a CPU with AVX-512F and a volume whose
            // offsets fit the gathers' i32.
            #[cfg(target_arch = "x86_64")]
            Simd::Avx512 => unsafe { avx512::march::<JAC>(kernel, rays, &mut sums) },
        }
        sums
    }
}

/// The widest instruction set the environment lets the marcher use.
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum SimdCap {
    Baseline,
    Avx2,
    Avx512,
}

/// `RAYEMB_SIMD=baseline` or `avx2` caps the instruction set (to measure what a CPU without the
/// wider ones would do), as it does the encoder's kernels; unset, the CPU's widest is used.
fn simd_cap() -> SimdCap {
    static CAP: std::sync::OnceLock<SimdCap> = std::sync::OnceLock::new();
    *CAP.get_or_init(|| match std::env::var("RAYEMB_SIMD").as_deref() {
        Ok("baseline") => SimdCap::Baseline,
        Ok("avx2") => SimdCap::Avx2,
        _ => SimdCap::Avx512,
    })
}

/// Everything a ray needs, computed once per render.
struct Kernel<'a> {
    step: f64,
    data: &'a [u16],
    /// The volume's code scale and code of zero.
    scale: f64,
    zero: f64,
    padded: [usize; 3],
    /// Camera-frame vectors to padded-voxel vectors.
    m: Matrix3<f64>,
    /// The source (camera origin) in padded voxel coordinates.
    origin: Vector3<f64>,
    pivot: Vector3<f64>,
}

impl<'a> Kernel<'a> {
    fn new(step: f64, volume: &'a MarchVolume, camera: &Camera, pivot: &Point3<f64>) -> Self {
        let c2v = volume.world_to_padded * camera.camera_to_world().to_matrix4();
        let m: Matrix3<f64> = c2v.fixed_view::<3, 3>(0, 0).into_owned();
        let origin = c2v.fixed_view::<3, 1>(0, 3).into_owned();
        Self {
            step,
            data: &volume.data,
            scale: volume.scale,
            zero: f64::from(volume.zero),
            padded: volume.padded,
            m,
            origin,
            pivot: pivot.coords,
        }
    }

    /// The samples of the pixel's ray: those inside the padded box, where the interpolant can
    /// be non-zero (none when the ray misses it).
    #[inline(always)]
    fn ray(&self, camera: &Camera, row: usize, col: usize) -> Ray {
        let q = camera.detector_point_camera(col as f64 + 0.5, row as f64 + 0.5).coords;
        let dir = q / q.norm();
        let none = Ray { dir, ..Ray::default() };
        let w = self.m * dir;
        // Where the interpolant can be non-zero: the padded box (0, n + 1) per axis.
        let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
        for a in 0..3 {
            let hi = (self.padded[a] - 1) as f64;
            if w[a].abs() > 1e-12 {
                let (ta, tb) = ((0.0 - self.origin[a]) / w[a], (hi - self.origin[a]) / w[a]);
                t0 = t0.max(ta.min(tb));
                t1 = t1.min(ta.max(tb));
            } else if self.origin[a] <= 0.0 || self.origin[a] >= hi {
                return none;
            }
        }
        // Also catches NaN bounds.
        if t0.partial_cmp(&t1) != Some(std::cmp::Ordering::Less) {
            return none;
        }
        let step = self.step;
        let k0 = (t0 / step - 0.5).ceil().max(0.0);
        let k1 = (t1 / step - 0.5).floor();
        if k1 < k0 {
            return none;
        }
        let t_ref = (k0 + 0.5) * step;
        // The samples in f32, each from the first by a multiple of the step (no drift from adding
        // steps up): within a few 1e-5 voxel of the f64 positions, and eight to a register.
        let p0 = self.origin + w * t_ref;
        let dp = w * step;
        Ray {
            dir,
            t_ref,
            p0: [p0.x as f32, p0.y as f32, p0.z as f32],
            dp: [dp.x as f32, dp.y as f32, dp.z as f32],
            n: (k1 - k0) as u32 + 1,
        }
    }

    /// The largest voxel index of each axis a sample's corner block may start at.
    fn max_index(&self) -> [usize; 3] {
        [self.padded[0] - 2, self.padded[1] - 2, self.padded[2] - 2]
    }

    /// Marches `ray` into lane `l` of `sums`, one sample at a time.
    #[inline(always)]
    fn march_scalar<const JAC: bool>(&self, ray: &Ray, sums: &mut Sums, l: usize) {
        let (nx, nxy) = (self.padded[0], self.padded[0] * self.padded[1]);
        let max = self.max_index();
        let data = self.data;
        let (p0, dp) = (ray.p0, ray.dp);
        let mut k0 = 0;
        while k0 < ray.n {
            let mut sum = 0.0f32;
            let mut g = [0.0f32; 3];
            let mut gj = [0.0f32; 3];
            for k in k0..ray.n.min(k0 + BLOCK) {
                let kf = k as f32;
                let (px, py, pz) = (p0[0] + dp[0] * kf, p0[1] + dp[1] * kf, p0[2] + dp[2] * kf);
                // p > 0 inside the clip, so truncation is the floor; the clamp only guards rounding.
                let ix = (px as usize).min(max[0]);
                let iy = (py as usize).min(max[1]);
                let iz = (pz as usize).min(max[2]);
                let (fx, fy, fz) = (px - ix as f32, py - iy as f32, pz - iz as f32);
                let b = ix + nx * iy + nxy * iz;
                // One bounds check for the eight corners.
                let c = &data[b..b + nxy + nx + 2];
                // The codes interpolated: values are their affine image, applied once per ray.
                let (c000, c100) = (f32::from(c[0]), f32::from(c[1]));
                let (c010, c110) = (f32::from(c[nx]), f32::from(c[nx + 1]));
                let (c001, c101) = (f32::from(c[nxy]), f32::from(c[nxy + 1]));
                let (c011, c111) = (f32::from(c[nxy + nx]), f32::from(c[nxy + nx + 1]));
                let c00 = lerp(c000, c100, fx);
                let c10 = lerp(c010, c110, fx);
                let c01 = lerp(c001, c101, fx);
                let c11 = lerp(c011, c111, fx);
                let c0 = lerp(c00, c10, fy);
                let c1 = lerp(c01, c11, fy);
                sum += lerp(c0, c1, fz);
                if JAC {
                    let dx = lerp(lerp(c100 - c000, c110 - c010, fy), lerp(c101 - c001, c111 - c011, fy), fz);
                    let dy = lerp(c10 - c00, c11 - c01, fz);
                    let dz = c1 - c0;
                    let j = (k - k0) as f32;
                    g[0] += dx;
                    g[1] += dy;
                    g[2] += dz;
                    gj[0] += dx * j;
                    gj[1] += dy * j;
                    gj[2] += dz * j;
                }
            }
            sums.flush(l, k0, sum, g, gj);
            k0 += BLOCK;
        }
    }

    /// Lane `l`'s pixel value and (when `JAC`) its Jacobian from its sums.
    #[inline(always)]
    fn finish<const JAC: bool>(&self, ray: &Ray, sums: &Sums, l: usize) -> (f32, [f32; 6]) {
        if ray.n == 0 {
            return (0.0, [0.0; 6]);
        }
        let step = self.step;
        // Each sample's interpolated code less zero's, times the scale: its value.
        let value = ((sums.value[l] - self.zero * f64::from(ray.n)) * self.scale * step) as f32;
        if !JAC {
            return (value, [0.0; 6]);
        }
        let s = self.scale;
        let g = Vector3::new(sums.grad[0][l], sums.grad[1][l], sums.grad[2][l]) * s;
        let gk = Vector3::new(sums.grad_k[0][l], sums.grad_k[1][l], sums.grad_k[2][l]) * s;
        // Camera-frame gradients of mu, summed: H = M^T sum g, Ht = M^T sum (t - t_ref) g.
        let h = self.m.tr_mul(&g) * step;
        let ht = self.m.tr_mul(&gk) * (step * step);
        // dI/dv = -H; dI/dw = sum h_k x (t_k dir - c) = Ht x dir + H x (t_ref dir - c).
        let dir = ray.dir;
        let rot = ht.cross(&dir) + h.cross(&(dir * ray.t_ref - self.pivot));
        (value, [-h.x as f32, -h.y as f32, -h.z as f32, rot.x as f32, rot.y as f32, rot.z as f32])
    }
}

#[inline(always)]
fn lerp(a: f32, b: f32, t: f32) -> f32 {
    a + (b - a) * t
}

/// The marcher's loop eight rays at a time, on AVX2: the same f32 operations as
/// [`Kernel::march_scalar`], lane by lane (no fused multiply-adds), the eight corners' codes read
/// by four gathers.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx2 {
    use super::{BLOCK, Kernel, RayGroup, Sums};
    use std::arch::x86_64::*;

    /// Lanes of a register.
    pub(super) const WIDTH: usize = 8;

    /// Marches the group's lanes `first..first + WIDTH` into `sums`.
    ///
    /// # Safety
    /// The CPU must have AVX2, and `kernel`'s volume fewer than `i32::MAX` voxels.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn march<const JAC: bool>(kernel: &Kernel<'_>, rays: &RayGroup, first: usize, sums: &mut Sums) {
        let lane = |f: &dyn Fn(usize) -> f32| -> __m256 {
            let v: [f32; WIDTH] = std::array::from_fn(f);
            // SAFETY: an unaligned load of eight f32 from an array of eight.
            unsafe { _mm256_loadu_ps(v.as_ptr()) }
        };
        let r = &rays.rays[first..first + WIDTH];
        let (p0x, p0y, p0z) = (lane(&|l| r[l].p0[0]), lane(&|l| r[l].p0[1]), lane(&|l| r[l].p0[2]));
        let (dpx, dpy, dpz) = (lane(&|l| r[l].dp[0]), lane(&|l| r[l].dp[1]), lane(&|l| r[l].dp[2]));
        let n: [i32; WIDTH] = std::array::from_fn(|l| r[l].n as i32);
        // SAFETY (all intrinsics below): register arithmetic, which AVX2 provides; the gathers
        // read `data` at offsets clamped into the volume (see `offsets`).
        let n = unsafe { _mm256_loadu_si256(n.as_ptr().cast()) };
        let [mx, my, mz] = kernel.max_index().map(|m| _mm256_set1_epi32(m as i32));
        let nx = kernel.padded[0];
        let nxy = nx * kernel.padded[1];
        let (vnx, vnxy) = (_mm256_set1_epi32(nx as i32), _mm256_set1_epi32(nxy as i32));
        let zero_i = _mm256_setzero_si256();
        let data = kernel.data.as_ptr();
        let codes = data.cast::<i32>();
        let low_half = _mm256_set1_epi32(0xFFFF);
        let vnx_nxy = _mm256_set1_epi32((nx + nxy) as i32);
        let most = r.iter().map(|r| r.n).max().unwrap_or(0);
        let mut k0 = 0;
        while k0 < most {
            let mut sum = _mm256_setzero_ps();
            let mut g = [_mm256_setzero_ps(); 3];
            let mut gj = [_mm256_setzero_ps(); 3];
            for k in k0..most.min(k0 + BLOCK) {
                let kf = _mm256_set1_ps(k as f32);
                let jf = _mm256_set1_ps((k - k0) as f32);
                let active = _mm256_castsi256_ps(_mm256_cmpgt_epi32(n, _mm256_set1_epi32(k as i32)));
                let px = _mm256_add_ps(p0x, _mm256_mul_ps(dpx, kf));
                let py = _mm256_add_ps(p0y, _mm256_mul_ps(dpy, kf));
                let pz = _mm256_add_ps(p0z, _mm256_mul_ps(dpz, kf));
                // Truncation, clamped to the volume on both sides: the scalar loop's floor inside
                // the clip, and any lane past its ray's end (masked out below) reads in bounds.
                let clamp =
                    |p: __m256, m: __m256i| _mm256_min_epi32(_mm256_max_epi32(_mm256_cvttps_epi32(p), zero_i), m);
                let (ix, iy, iz) = (clamp(px, mx), clamp(py, my), clamp(pz, mz));
                let fx = _mm256_sub_ps(px, _mm256_cvtepi32_ps(ix));
                let fy = _mm256_sub_ps(py, _mm256_cvtepi32_ps(iy));
                let fz = _mm256_sub_ps(pz, _mm256_cvtepi32_ps(iz));
                // The corner block's offset: at most max + 1 along each axis, inside the volume.
                let b =
                    _mm256_add_epi32(ix, _mm256_add_epi32(_mm256_mullo_epi32(iy, vnx), _mm256_mullo_epi32(iz, vnxy)));
                // Each corner's code and its neighbour's along x are adjacent in memory: one
                // 32-bit gather fetches both, four gathers the eight corners.
                let at = |o: __m256i| unsafe { _mm256_i32gather_epi32::<2>(codes, o) };
                let split = |pair: __m256i| {
                    let low = _mm256_and_si256(pair, low_half);
                    (_mm256_cvtepi32_ps(low), _mm256_cvtepi32_ps(_mm256_srli_epi32::<16>(pair)))
                };
                let (c000, c100) = split(at(b));
                let (c010, c110) = split(at(_mm256_add_epi32(b, vnx)));
                let (c001, c101) = split(at(_mm256_add_epi32(b, vnxy)));
                let (c011, c111) = split(at(_mm256_add_epi32(b, vnx_nxy)));
                let lerp = |a: __m256, b: __m256, t: __m256| _mm256_add_ps(a, _mm256_mul_ps(_mm256_sub_ps(b, a), t));
                let c00 = lerp(c000, c100, fx);
                let c10 = lerp(c010, c110, fx);
                let c01 = lerp(c001, c101, fx);
                let c11 = lerp(c011, c111, fx);
                let c0 = lerp(c00, c10, fy);
                let c1 = lerp(c01, c11, fy);
                // Adding +0.0 where a lane is done leaves its sums' bits as the scalar loop's.
                sum = _mm256_add_ps(sum, _mm256_and_ps(lerp(c0, c1, fz), active));
                if JAC {
                    let sub = _mm256_sub_ps;
                    let dx = lerp(
                        lerp(sub(c100, c000), sub(c110, c010), fy),
                        lerp(sub(c101, c001), sub(c111, c011), fy),
                        fz,
                    );
                    let dy = lerp(sub(c10, c00), sub(c11, c01), fz);
                    let dz = sub(c1, c0);
                    for (a, d) in [dx, dy, dz].into_iter().enumerate() {
                        let d = _mm256_and_ps(d, active);
                        g[a] = _mm256_add_ps(g[a], d);
                        gj[a] = _mm256_add_ps(gj[a], _mm256_mul_ps(d, jf));
                    }
                }
            }
            let lanes = |v: __m256| -> [f32; WIDTH] {
                let mut out = [0f32; WIDTH];
                // SAFETY: an unaligned store of eight f32 into an array of eight.
                unsafe { _mm256_storeu_ps(out.as_mut_ptr(), v) };
                out
            };
            let (sum, g, gj) = (lanes(sum), g.map(lanes), gj.map(lanes));
            for l in 0..WIDTH {
                // A lane past its ray's end adds zeros, as the scalar loop adds no block.
                if k0 < r[l].n {
                    sums.flush(first + l, k0, sum[l], [g[0][l], g[1][l], g[2][l]], [gj[0][l], gj[1][l], gj[2][l]]);
                }
            }
            k0 += BLOCK;
        }
    }
}

/// The marcher's loop sixteen rays at a time, on AVX-512: the AVX2 loop's operations on registers
/// twice as wide, lanes past their ray's end masked.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx512 {
    use super::{BLOCK, Kernel, LANES, RayGroup, Sums};
    use std::arch::x86_64::*;

    /// Marches the group's sixteen lanes into `sums`.
    ///
    /// # Safety
    /// The CPU must have AVX-512F, and `kernel`'s volume fewer than `i32::MAX` voxels.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn march<const JAC: bool>(kernel: &Kernel<'_>, rays: &RayGroup, sums: &mut Sums) {
        let lane = |f: &dyn Fn(usize) -> f32| -> __m512 {
            let v: [f32; LANES] = std::array::from_fn(f);
            // SAFETY: an unaligned load of sixteen f32 from an array of sixteen.
            unsafe { _mm512_loadu_ps(v.as_ptr()) }
        };
        let r = &rays.rays;
        let (p0x, p0y, p0z) = (lane(&|l| r[l].p0[0]), lane(&|l| r[l].p0[1]), lane(&|l| r[l].p0[2]));
        let (dpx, dpy, dpz) = (lane(&|l| r[l].dp[0]), lane(&|l| r[l].dp[1]), lane(&|l| r[l].dp[2]));
        let n: [i32; LANES] = std::array::from_fn(|l| r[l].n as i32);
        // SAFETY (all intrinsics below): register arithmetic, which AVX-512F provides; the
        // gathers read `data` at offsets clamped into the volume, as the AVX2 loop's.
        let n = unsafe { _mm512_loadu_epi32(n.as_ptr()) };
        let [mx, my, mz] = kernel.max_index().map(|m| _mm512_set1_epi32(m as i32));
        let nx = kernel.padded[0];
        let nxy = nx * kernel.padded[1];
        let (vnx, vnxy) = (_mm512_set1_epi32(nx as i32), _mm512_set1_epi32(nxy as i32));
        let zero_i = _mm512_setzero_si512();
        let codes = kernel.data.as_ptr().cast::<i32>();
        let low_half = _mm512_set1_epi32(0xFFFF);
        let vnx_nxy = _mm512_set1_epi32((nx + nxy) as i32);
        let most = rays.most_samples();
        let mut k0 = 0;
        while k0 < most {
            let mut sum = _mm512_setzero_ps();
            let mut g = [_mm512_setzero_ps(); 3];
            let mut gj = [_mm512_setzero_ps(); 3];
            for k in k0..most.min(k0 + BLOCK) {
                let kf = _mm512_set1_ps(k as f32);
                let jf = _mm512_set1_ps((k - k0) as f32);
                let active = _mm512_cmpgt_epi32_mask(n, _mm512_set1_epi32(k as i32));
                let px = _mm512_add_ps(p0x, _mm512_mul_ps(dpx, kf));
                let py = _mm512_add_ps(p0y, _mm512_mul_ps(dpy, kf));
                let pz = _mm512_add_ps(p0z, _mm512_mul_ps(dpz, kf));
                let clamp =
                    |p: __m512, m: __m512i| _mm512_min_epi32(_mm512_max_epi32(_mm512_cvttps_epi32(p), zero_i), m);
                let (ix, iy, iz) = (clamp(px, mx), clamp(py, my), clamp(pz, mz));
                let fx = _mm512_sub_ps(px, _mm512_cvtepi32_ps(ix));
                let fy = _mm512_sub_ps(py, _mm512_cvtepi32_ps(iy));
                let fz = _mm512_sub_ps(pz, _mm512_cvtepi32_ps(iz));
                let b =
                    _mm512_add_epi32(ix, _mm512_add_epi32(_mm512_mullo_epi32(iy, vnx), _mm512_mullo_epi32(iz, vnxy)));
                let at = |o: __m512i| unsafe { _mm512_i32gather_epi32::<2>(o, codes) };
                let split = |pair: __m512i| {
                    let low = _mm512_and_si512(pair, low_half);
                    (_mm512_cvtepi32_ps(low), _mm512_cvtepi32_ps(_mm512_srli_epi32::<16>(pair)))
                };
                let (c000, c100) = split(at(b));
                let (c010, c110) = split(at(_mm512_add_epi32(b, vnx)));
                let (c001, c101) = split(at(_mm512_add_epi32(b, vnxy)));
                let (c011, c111) = split(at(_mm512_add_epi32(b, vnx_nxy)));
                let lerp = |a: __m512, b: __m512, t: __m512| _mm512_add_ps(a, _mm512_mul_ps(_mm512_sub_ps(b, a), t));
                let c00 = lerp(c000, c100, fx);
                let c10 = lerp(c010, c110, fx);
                let c01 = lerp(c001, c101, fx);
                let c11 = lerp(c011, c111, fx);
                let c0 = lerp(c00, c10, fy);
                let c1 = lerp(c01, c11, fy);
                sum = _mm512_add_ps(sum, _mm512_maskz_mov_ps(active, lerp(c0, c1, fz)));
                if JAC {
                    let sub = _mm512_sub_ps;
                    let dx = lerp(
                        lerp(sub(c100, c000), sub(c110, c010), fy),
                        lerp(sub(c101, c001), sub(c111, c011), fy),
                        fz,
                    );
                    let dy = lerp(sub(c10, c00), sub(c11, c01), fz);
                    let dz = sub(c1, c0);
                    for (a, d) in [dx, dy, dz].into_iter().enumerate() {
                        let d = _mm512_maskz_mov_ps(active, d);
                        g[a] = _mm512_add_ps(g[a], d);
                        gj[a] = _mm512_add_ps(gj[a], _mm512_mul_ps(d, jf));
                    }
                }
            }
            let lanes = |v: __m512| -> [f32; LANES] {
                let mut out = [0f32; LANES];
                // SAFETY: an unaligned store of sixteen f32 into an array of sixteen.
                unsafe { _mm512_storeu_ps(out.as_mut_ptr(), v) };
                out
            };
            let (sum, g, gj) = (lanes(sum), g.map(lanes), gj.map(lanes));
            for l in 0..LANES {
                if k0 < r[l].n {
                    sums.flush(l, k0, sum[l], [g[0][l], g[1][l], g[2][l]], [gj[0][l], gj[1][l], gj[2][l]]);
                }
            }
            k0 += BLOCK;
        }
    }
}

/// `sum_i weights_i * jacobian_i`: the gradient of a pixel-wise loss with respect to the pose
/// perturbation, from its gradient `weights` with respect to the pixels.
///
/// ```
/// let j = [[1.0f32, 0.0, 0.0, 0.0, 0.0, 2.0], [0.0, 1.0, 0.0, 0.0, 0.0, 1.0]];
/// let g = rayemb_refine::pose_gradient(&[0.5, -1.0], &j)?;
/// assert_eq!(g.as_slice(), &[0.5, -1.0, 0.0, 0.0, 0.0, 0.0]);
/// # Ok::<(), rayemb_refine::RefineError>(())
/// ```
pub fn pose_gradient(weights: &[f64], jacobian: &[[f32; 6]]) -> Result<Vector6<f64>, RefineError> {
    if weights.len() != jacobian.len() {
        return Err(RefineError::SizeMismatch { what: "pixel gradient", expected: jacobian.len(), got: weights.len() });
    }
    // Chunk sums collected in order and added in order: rayon's `reduce` combines them in an
    // order that depends on how the work was split, and the flat depth of the refinement's
    // objective turns those last bits into different registrations from run to run.
    let partial: Vec<[f64; 6]> = weights
        .par_chunks(1024)
        .zip(jacobian.par_chunks(1024))
        .map(|(w, j)| {
            let mut acc = [0.0f64; 6];
            for (w, j) in w.iter().zip(j) {
                for a in 0..6 {
                    acc[a] += w * j[a] as f64;
                }
            }
            acc
        })
        .collect();
    let g = partial.iter().fold([0.0; 6], |a, b| std::array::from_fn(|i| a[i] + b[i]));
    Ok(Vector6::from_column_slice(&g))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayemb_drr::{Phantom, Renderer, Trilinear};
    use rayemb_geom::{CArmPose, Detector};

    /// The pose gradient is the same to the last bit however rayon splits the work: the
    /// refinement's flat depth turns a last-bit difference into a different registration.
    #[test]
    fn pose_gradient_is_bit_reproducible_across_thread_pools() {
        let n = 200_003;
        let w: Vec<f64> = (0..n).map(|i| ((i as f64) * 0.37).sin() * 1e-3).collect();
        let j: Vec<[f32; 6]> = (0..n).map(|i| std::array::from_fn(|a| ((i * (a + 1)) as f32 * 0.013).cos())).collect();
        let reference = pose_gradient(&w, &j).unwrap();
        for threads in [1, 2, 3, 8] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            for _ in 0..5 {
                let g = pool.install(|| pose_gradient(&w, &j).unwrap());
                assert_eq!(g, reference, "{threads} threads");
            }
        }
    }

    fn setup() -> (MarchVolume, Camera, Point3<f64>, Volume<f32>) {
        let mu = Phantom::builder().seed(2).dims([40, 40, 40]).build().unwrap().attenuation().unwrap();
        let vol = MarchVolume::new(&mu).unwrap();
        let view = CArmPose::new(0.3, -0.2, 0.1, 850.0, mu.center() + Vector3::new(5.0, -3.0, 2.0));
        let cam = Camera::new(Detector::square(24, 300.0, 1020.0).unwrap(), view.world_to_camera());
        let pivot = cam.world_to_camera().apply(&mu.center());
        (vol, cam, pivot, mu)
    }

    #[test]
    fn agrees_with_the_drr_crates_trilinear_renderer() {
        // Same interpolant inside the box; rayemb-drr clamps to the faces where we fall to zero,
        // and the phantom is air at its border, so the images agree up to the quadrature.
        let (vol, cam, _, mu) = setup();
        let ours = RayMarcher::default().with_step_mm(0.25).unwrap().render(&vol, &cam).unwrap();
        let theirs = Trilinear::default().with_step_mm(0.25).unwrap().render(&mu, &cam).unwrap();
        let peak = theirs.max();
        for (a, b) in ours.data().iter().zip(theirs.data()) {
            assert!((a - b).abs() < 0.01 * peak, "{a} vs {b}");
        }
    }

    #[test]
    fn voxel_codes_hold_the_values_to_half_a_step_and_zero_exactly() {
        use nalgebra::Matrix4;
        // Negative and positive values, zeros among them, and a constant volume.
        let values: Vec<f32> =
            (0..5 * 4 * 3).map(|i| if i % 7 == 0 { 0.0 } else { (i as f32 - 20.0) * 0.37 }).collect();
        let (lo, hi) = values.iter().fold((0f32, 0f32), |(a, b), v| (a.min(*v), b.max(*v)));
        let vol = Volume::new([5, 4, 3], values.clone(), Matrix4::identity()).unwrap();
        let m = MarchVolume::new(&vol).unwrap();
        let step = f64::from(hi - lo) / 65535.0;
        assert!(m.scale >= step && m.scale < step * 1.001, "{} vs {step}", m.scale);
        // Every voxel's code, padding included (the volume is all support but its zero corners).
        let p = m.padded;
        let at = |x: usize, y: usize, z: usize| m.value(x + p[0] * (y + p[1] * z));
        for z in 0..3 {
            for y in 0..4 {
                for x in 0..5 {
                    let (v, c) = (values[x + 5 * (y + 4 * z)], at(x + 1, y + 1, z + 1));
                    if v == 0.0 {
                        assert_eq!(c, 0.0);
                    }
                    assert!(f64::from((v - c).abs()) <= 0.5 * m.scale * 1.0001, "{v} coded as {c}");
                }
            }
        }
        assert_eq!((at(0, 0, 0), at(p[0] - 1, p[1] - 1, p[2] - 1)), (0.0, 0.0));
        // Mixing codes its sum anew: the bone part added with weight 0.5.
        let part = Volume::new([5, 4, 3], vec![1.0f32; 60], Matrix4::identity()).unwrap();
        let (a, b) = MarchVolume::pair(&vol, &part).unwrap();
        let mixed = a.mixed(&b, 0.5).unwrap();
        let i = 1 + p[0] * (1 + p[1]);
        assert!((f64::from(mixed.value(i)) - f64::from(values[0] + 0.5)).abs() <= mixed.scale, "{}", mixed.value(i));
        let flat = MarchVolume::new(&Volume::filled([3, 3, 3], 2.5f32, Matrix4::identity()).unwrap()).unwrap();
        assert_eq!(flat.value(1 + flat.padded[0] * (1 + flat.padded[1])), 2.5);
    }

    #[test]
    fn jacobian_matches_central_differences_per_pixel() {
        let (vol, cam, pivot, _) = setup();
        let rm = RayMarcher::default().with_step_mm(0.7).unwrap();
        let pixels: Vec<usize> = (0..24 * 24).step_by(13).collect();
        let mut v = vec![0f32; pixels.len()];
        let mut j = vec![[0f32; 6]; pixels.len()];
        rm.render_into(&vol, &cam, &pivot, Some(&pixels), &mut v, Some(&mut j)).unwrap();
        let (hs, hr) = (0.02, 2e-5); // mm, rad
        let mut checked = 0;
        for axis in 0..6 {
            let h = if axis < 3 { hs } else { hr };
            let mut d = Vector6::zeros();
            d[axis] = h;
            let render = |delta: &Vector6<f64>| {
                let c = cam.with_pose(perturb(cam.world_to_camera(), &pivot, delta));
                let mut out = vec![0f32; pixels.len()];
                // The f32 sums round far below what the small steps h change.
                rm.render_into(&vol, &c, &pivot, Some(&pixels), &mut out, None).unwrap();
                out
            };
            let (plus, minus) = (render(&d), render(&-d));
            let scale = j.iter().map(|r| r[axis].abs()).fold(0f32, f32::max) as f64;
            for i in 0..pixels.len() {
                let fd = (plus[i] as f64 - minus[i] as f64) / (2.0 * h);
                // Rays crossing voxel-centre planes make the function only piecewise smooth.
                assert!(
                    (fd - j[i][axis] as f64).abs() < 0.03 * scale + 1e-3,
                    "axis {axis} pixel {}: fd {fd} vs {}",
                    pixels[i],
                    j[i][axis]
                );
                checked += 1;
            }
        }
        assert!(checked > 200);
    }

    /// The AVX2 and AVX-512 loops do the scalar loop's f32 operations lane by lane, so all give
    /// the same bits: for full groups and a partial one, rays of different lengths and rays that
    /// miss.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_simd_loops_give_the_scalar_loops_bits() {
        let mut wide_loops = Vec::new();
        if std::is_x86_feature_detected!("avx2") {
            wide_loops.push(Simd::Avx2);
        }
        if std::is_x86_feature_detected!("avx512f") {
            wide_loops.push(Simd::Avx512);
        }
        if wide_loops.is_empty() {
            eprintln!("neither AVX2 nor AVX-512 on this CPU: nothing to compare");
            return;
        }
        let (vol, cam, pivot, _) = setup();
        // And a detector wide enough that the phantom leaves its edges.
        let wide = cam.with_detector(Detector::square(24, 1500.0, 1020.0).unwrap());
        let mut misses = 0;
        for cam in [cam, wide] {
            let kernel = Kernel::new(0.7, &vol, &cam, &pivot);
            let n = cam.detector().num_pixels();
            for first in (0..n).step_by(LANES).chain([n - 3, n - 11]) {
                let len = LANES.min(n - first);
                let rays = RayGroup::new(&kernel, &cam, |l| first + l, len);
                misses += rays.rays[..len].iter().filter(|r| r.n == 0).count();
                for jac in [false, true] {
                    let sums = |simd: Simd| {
                        if jac { simd.march::<true>(&kernel, &rays) } else { simd.march::<false>(&kernel, &rays) }
                    };
                    let bits = |s: &Sums| {
                        let mut v: Vec<u64> = s.value.iter().map(|x| x.to_bits()).collect();
                        if jac {
                            v.extend(s.grad.iter().chain(&s.grad_k).flatten().map(|x| x.to_bits()));
                        }
                        v
                    };
                    let reference = bits(&sums(Simd::Scalar));
                    for &simd in &wide_loops {
                        assert_eq!(bits(&sums(simd)), reference, "{simd:?}, pixels {first}.. (Jacobian: {jac})");
                    }
                }
            }
        }
        // The view's corners miss the phantom: the masked lanes were exercised.
        assert!(misses > 0);
    }

    /// A whole-detector render (marched in tiles) equals the same pixels listed one by one.
    #[test]
    fn tiles_and_listed_pixels_render_alike() {
        let (vol, cam, pivot, _) = setup();
        let rm = RayMarcher::default().with_step_mm(0.7).unwrap();
        let n = cam.detector().num_pixels();
        let (mut v, mut j) = (vec![0f32; n], vec![[0f32; 6]; n]);
        rm.render_into(&vol, &cam, &pivot, None, &mut v, Some(&mut j)).unwrap();
        let listed: Vec<usize> = (0..n).rev().collect();
        let (mut lv, mut lj) = (vec![0f32; n], vec![[0f32; 6]; n]);
        rm.render_into(&vol, &cam, &pivot, Some(&listed), &mut lv, Some(&mut lj)).unwrap();
        for (i, &p) in listed.iter().enumerate() {
            assert_eq!(
                (v[p].to_bits(), j[p].map(f32::to_bits)),
                (lv[i].to_bits(), lj[i].map(f32::to_bits)),
                "pixel {p}"
            );
        }
        assert!(v.iter().any(|x| *x > 0.0));
    }
}
