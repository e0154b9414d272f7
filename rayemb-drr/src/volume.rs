//! Voxel volumes on a grid with a voxel-to-world affine: CTs (`Volume<f32>`) and label maps
//! (`Volume<u16>`).

use std::sync::OnceLock;

use nalgebra::{Matrix3, Matrix4, Point3, Vector3};

use crate::bricks::Bricks;
use crate::error::DrrError;

/// The largest volume read: 2^29 voxels (a 1024 x 1024 x 512 CT, 2 GiB as `f32`). The NIfTI
/// reader checks it from the header, before the voxels are decompressed or allocated, and the
/// DICOM series reader from the slices' headers, so that a file claiming more is refused
/// instead of exhausting memory (reading holds the voxels about four times over for a moment:
/// the file's bytes, their values, the volume).
pub const MAX_VOXELS: usize = 1 << 29;

/// A 3D grid of voxels with its voxel-to-world affine.
///
/// Data is stored with the first axis fastest: voxel `(i, j, k)` is at
/// `i + nx * (j + ny * k)` (NIfTI's and DiffDRR's order). Voxel indices are *CT voxel*
/// coordinates (voxel centres at integers); the affine maps them to *CT world* millimetres
/// (see `rayemb_geom`'s crate docs).
///
/// The first Siddon render of a volume builds a second, cache-friendly copy of its voxels
/// (16³ bricks, about as large as the volume) and keeps it with the volume for later renders;
/// [`data_mut`](Self::data_mut) drops it.
///
/// ```
/// use rayemb_drr::Volume;
/// use rayemb_drr::nalgebra::{Matrix4, Point3};
/// let v = Volume::new([2, 3, 4], vec![1.0f32; 24], Matrix4::new_scaling(2.0))?;
/// assert_eq!(v.spacing(), [2.0, 2.0, 2.0]);
/// assert_eq!(v.center(), Point3::new(1.0, 2.0, 3.0));
/// # Ok::<(), rayemb_drr::DrrError>(())
/// ```
#[derive(Clone)]
pub struct Volume<T = f32> {
    dims: [usize; 3],
    data: Vec<T>,
    voxel_to_world: Matrix4<f64>,
    world_to_voxel: Matrix4<f64>,
    bricks: OnceLock<Bricks<T>>,
}

impl<T> std::fmt::Debug for Volume<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Volume")
            .field("dims", &self.dims)
            .field("type", &std::any::type_name::<T>())
            .field("voxel_to_world", &self.voxel_to_world)
            .finish_non_exhaustive()
    }
}

/// Equal grids and equal voxels (the render cache does not count).
impl<T: PartialEq> PartialEq for Volume<T> {
    fn eq(&self, other: &Self) -> bool {
        self.dims == other.dims && self.voxel_to_world == other.voxel_to_world && self.data == other.data
    }
}

/// A label map: one `u16` label per voxel (0 is background).
///
/// ```
/// use rayemb_drr::LabelMap;
/// use rayemb_drr::nalgebra::Matrix4;
/// let labels = LabelMap::new([2, 1, 1], vec![0u16, 7], Matrix4::identity())?;
/// assert_eq!(labels.get(1, 0, 0), 7);
/// # Ok::<(), rayemb_drr::DrrError>(())
/// ```
pub type LabelMap = Volume<u16>;

fn check_affine(m: &Matrix4<f64>) -> Result<Matrix4<f64>, DrrError> {
    if m.iter().any(|v| !v.is_finite()) {
        return Err(DrrError::BadAffine { reason: "non-finite entry".into() });
    }
    let row = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
    if row != [0.0, 0.0, 0.0, 1.0] {
        return Err(DrrError::BadAffine { reason: format!("last row is {row:?}, expected [0, 0, 0, 1]") });
    }
    let spacing = spacing_of(m);
    if spacing.iter().any(|s| s.is_nan() || *s <= 0.0) {
        return Err(DrrError::BadSpacing { spacing });
    }
    let linear: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    // Relative to the spacing so that sub-millimetre voxels are not mistaken for singular ones.
    let det = linear.determinant() / (spacing[0] * spacing[1] * spacing[2]);
    if det.abs() < 1e-6 {
        return Err(DrrError::BadAffine { reason: format!("singular (normalised determinant {det:.2e})") });
    }
    m.try_inverse().ok_or_else(|| DrrError::BadAffine { reason: "not invertible".into() })
}

fn spacing_of(m: &Matrix4<f64>) -> [f64; 3] {
    let c = |j: usize| Vector3::new(m[(0, j)], m[(1, j)], m[(2, j)]).norm();
    [c(0), c(1), c(2)]
}

impl<T: Copy> Volume<T> {
    /// A volume from dimensions `[nx, ny, nz]`, data (first axis fastest) and a voxel-to-world
    /// affine (mm). The affine must be finite, non-singular and have `[0, 0, 0, 1]` as last row.
    ///
    /// ```
    /// use rayemb_drr::{DrrError, Volume};
    /// use rayemb_drr::nalgebra::Matrix4;
    /// let bad = Volume::new([2, 2, 2], vec![0.0f32; 7], Matrix4::identity());
    /// assert!(matches!(bad, Err(DrrError::DataLength { expected: 8, got: 7, .. })));
    /// ```
    pub fn new(dims: [usize; 3], data: Vec<T>, voxel_to_world: Matrix4<f64>) -> Result<Self, DrrError> {
        if dims.contains(&0) {
            return Err(DrrError::Empty { what: "volume", dims: dims.to_vec() });
        }
        let expected = dims[0].checked_mul(dims[1]).and_then(|v| v.checked_mul(dims[2])).ok_or_else(|| {
            DrrError::InvalidParameter { what: "volume dimensions", reason: format!("{dims:?} overflow") }
        })?;
        if data.len() != expected {
            return Err(DrrError::DataLength { what: "volume", dims: dims.to_vec(), expected, got: data.len() });
        }
        let world_to_voxel = check_affine(&voxel_to_world)?;
        Ok(Self { dims, data, voxel_to_world, world_to_voxel, bricks: OnceLock::new() })
    }

    /// A volume of `value` everywhere.
    ///
    /// ```
    /// use rayemb_drr::Volume;
    /// use rayemb_drr::nalgebra::Matrix4;
    /// let v = Volume::filled([4, 4, 4], 0.5f32, Matrix4::identity())?;
    /// assert_eq!(v.get(3, 3, 3), 0.5);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn filled(dims: [usize; 3], value: T, voxel_to_world: Matrix4<f64>) -> Result<Self, DrrError> {
        let n = dims.iter().try_fold(1usize, |a, d| a.checked_mul(*d)).unwrap_or(usize::MAX);
        if n == usize::MAX {
            return Err(DrrError::InvalidParameter { what: "volume dimensions", reason: format!("{dims:?} overflow") });
        }
        Self::new(dims, vec![value; n], voxel_to_world)
    }

    /// `[nx, ny, nz]`.
    ///
    /// ```
    /// # let v = rayemb_drr::Volume::filled([4, 5, 6], 0f32, rayemb_drr::nalgebra::Matrix4::identity()).unwrap();
    /// assert_eq!(v.dims(), [4, 5, 6]);
    /// ```
    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// Number of voxels.
    ///
    /// ```
    /// # let v = rayemb_drr::Volume::filled([4, 5, 6], 0f32, rayemb_drr::nalgebra::Matrix4::identity()).unwrap();
    /// assert_eq!(v.len(), 120);
    /// ```
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// Always `false`: volumes have at least one voxel.
    ///
    /// ```
    /// # let v = rayemb_drr::Volume::filled([1, 1, 1], 0f32, rayemb_drr::nalgebra::Matrix4::identity()).unwrap();
    /// assert!(!v.is_empty());
    /// ```
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The voxel data, first axis fastest.
    ///
    /// ```
    /// # let v = rayemb_drr::Volume::filled([2, 2, 2], 1f32, rayemb_drr::nalgebra::Matrix4::identity()).unwrap();
    /// assert_eq!(v.data().iter().sum::<f32>(), 8.0);
    /// ```
    pub fn data(&self) -> &[T] {
        &self.data
    }

    /// Mutable voxel data (the grid cannot change).
    ///
    /// ```
    /// # let mut v = rayemb_drr::Volume::filled([2, 2, 2], 1f32, rayemb_drr::nalgebra::Matrix4::identity()).unwrap();
    /// v.data_mut()[0] = 5.0;
    /// assert_eq!(v.get(0, 0, 0), 5.0);
    /// ```
    pub fn data_mut(&mut self) -> &mut [T] {
        self.bricks = OnceLock::new();
        &mut self.data
    }

    /// The flat index of voxel `(i, j, k)`.
    ///
    /// ```
    /// # let v = rayemb_drr::Volume::filled([4, 5, 6], 0f32, rayemb_drr::nalgebra::Matrix4::identity()).unwrap();
    /// assert_eq!(v.index(1, 2, 3), 1 + 4 * (2 + 5 * 3));
    /// ```
    #[inline]
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.dims[0] * (j + self.dims[1] * k)
    }

    /// The value of voxel `(i, j, k)`; panics if out of range (like slice indexing).
    ///
    /// ```
    /// # let v = rayemb_drr::Volume::filled([4, 5, 6], 2f32, rayemb_drr::nalgebra::Matrix4::identity()).unwrap();
    /// assert_eq!(v.get(3, 4, 5), 2.0);
    /// ```
    #[inline]
    pub fn get(&self, i: usize, j: usize, k: usize) -> T {
        self.data[self.index(i, j, k)]
    }

    /// The voxel-to-world affine (CT voxel to CT world, mm).
    ///
    /// ```
    /// # let v = rayemb_drr::Volume::filled([1, 1, 1], 0f32, rayemb_drr::nalgebra::Matrix4::identity()).unwrap();
    /// assert_eq!(v.voxel_to_world()[(3, 3)], 1.0);
    /// ```
    pub fn voxel_to_world(&self) -> &Matrix4<f64> {
        &self.voxel_to_world
    }

    /// The world-to-voxel affine (inverse of [`voxel_to_world`](Self::voxel_to_world)).
    ///
    /// ```
    /// # let v = rayemb_drr::Volume::filled([1, 1, 1], 0f32, rayemb_drr::nalgebra::Matrix4::new_scaling(2.0)).unwrap();
    /// assert_eq!(v.world_to_voxel()[(0, 0)], 0.5);
    /// ```
    pub fn world_to_voxel(&self) -> &Matrix4<f64> {
        &self.world_to_voxel
    }

    /// The same data on another affine (for example DiffDRR's centred world).
    ///
    /// ```
    /// use rayemb_drr::nalgebra::{Matrix4, Vector3};
    /// let v = rayemb_drr::Volume::filled([3, 3, 3], 0f32, Matrix4::identity())?;
    /// let moved = v.with_affine(Matrix4::new_translation(&Vector3::new(-1.0, -1.0, -1.0)))?;
    /// assert_eq!(moved.center().coords.norm(), 0.0);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn with_affine(self, voxel_to_world: Matrix4<f64>) -> Result<Self, DrrError> {
        let world_to_voxel = check_affine(&voxel_to_world)?;
        Ok(Self { voxel_to_world, world_to_voxel, ..self })
    }

    /// Voxel spacing (mm): the lengths of the affine's first three columns.
    ///
    /// ```
    /// # let v = rayemb_drr::Volume::filled([1, 1, 1], 0f32, rayemb_drr::nalgebra::Matrix4::new_scaling(0.5)).unwrap();
    /// assert_eq!(v.spacing(), [0.5, 0.5, 0.5]);
    /// ```
    pub fn spacing(&self) -> [f64; 3] {
        spacing_of(&self.voxel_to_world)
    }

    /// The CT-world position of continuous voxel coordinates.
    ///
    /// ```
    /// use rayemb_drr::nalgebra::{Matrix4, Point3};
    /// let v = rayemb_drr::Volume::filled([2, 2, 2], 0f32, Matrix4::new_scaling(3.0))?;
    /// assert_eq!(v.voxel_to_world_point(&Point3::new(1.0, 0.0, 0.0)), Point3::new(3.0, 0.0, 0.0));
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    #[inline]
    pub fn voxel_to_world_point(&self, p: &Point3<f64>) -> Point3<f64> {
        self.voxel_to_world.transform_point(p)
    }

    /// The continuous voxel coordinates of a CT-world point.
    ///
    /// ```
    /// use rayemb_drr::nalgebra::{Matrix4, Point3};
    /// let v = rayemb_drr::Volume::filled([2, 2, 2], 0f32, Matrix4::new_scaling(3.0))?;
    /// assert_eq!(v.world_to_voxel_point(&Point3::new(3.0, 0.0, 0.0)), Point3::new(1.0, 0.0, 0.0));
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    #[inline]
    pub fn world_to_voxel_point(&self, p: &Point3<f64>) -> Point3<f64> {
        self.world_to_voxel.transform_point(p)
    }

    /// The CT-world position of the grid's centre, voxel `(dims - 1) / 2` (DiffDRR's isocentre).
    ///
    /// ```
    /// # let v = rayemb_drr::Volume::filled([3, 5, 7], 0f32, rayemb_drr::nalgebra::Matrix4::identity()).unwrap();
    /// assert_eq!(v.center().coords.as_slice(), &[1.0, 2.0, 3.0]);
    /// ```
    pub fn center(&self) -> Point3<f64> {
        let c = |d: usize| (d as f64 - 1.0) / 2.0;
        self.voxel_to_world_point(&Point3::new(c(self.dims[0]), c(self.dims[1]), c(self.dims[2])))
    }

    /// Whether a CT-world point lies inside the grid's box (voxel faces at `-0.5` and `n - 0.5`).
    ///
    /// ```
    /// use rayemb_drr::nalgebra::{Matrix4, Point3};
    /// let v = rayemb_drr::Volume::filled([2, 2, 2], 0f32, Matrix4::identity())?;
    /// assert!(v.contains_world(&Point3::new(1.4, 0.0, -0.4)));
    /// assert!(!v.contains_world(&Point3::new(1.6, 0.0, 0.0)));
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn contains_world(&self, p: &Point3<f64>) -> bool {
        let v = self.world_to_voxel_point(p);
        (0..3).all(|a| v[a] >= -0.5 && v[a] <= self.dims[a] as f64 - 0.5)
    }

    /// Checks that `other` lies on the same grid (dimensions and affine within 1e-4 mm).
    ///
    /// ```
    /// use rayemb_drr::nalgebra::Matrix4;
    /// let a = rayemb_drr::Volume::filled([2, 2, 2], 0f32, Matrix4::identity())?;
    /// let b = rayemb_drr::Volume::filled([2, 2, 3], 0u16, Matrix4::identity())?;
    /// assert!(a.check_same_grid(&b).is_err());
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn check_same_grid<U: Copy>(&self, other: &Volume<U>) -> Result<(), DrrError> {
        if self.dims != other.dims {
            return Err(DrrError::GridMismatch {
                what: "dimensions",
                left: format!("{:?}", self.dims),
                right: format!("{:?}", other.dims),
            });
        }
        if (self.voxel_to_world - other.voxel_to_world).abs().max() > 1e-4 {
            return Err(DrrError::GridMismatch {
                what: "voxel-to-world affine",
                left: format!("{}", self.voxel_to_world),
                right: format!("{}", other.voxel_to_world),
            });
        }
        Ok(())
    }

    /// A volume on the same grid with `f` applied to every voxel.
    ///
    /// ```
    /// # let v = rayemb_drr::Volume::filled([2, 2, 2], 3u16, rayemb_drr::nalgebra::Matrix4::identity()).unwrap();
    /// let w = v.map(|x| x as f32 * 0.5);
    /// assert_eq!(w.get(0, 0, 0), 1.5);
    /// ```
    pub fn map<U: Copy, F: Fn(T) -> U>(&self, f: F) -> Volume<U> {
        Volume {
            dims: self.dims,
            data: self.data.iter().map(|v| f(*v)).collect(),
            voxel_to_world: self.voxel_to_world,
            world_to_voxel: self.world_to_voxel,
            bricks: OnceLock::new(),
        }
    }
}

impl<T: Copy + Default> Volume<T> {
    /// The bricked copy of the voxels for ray casting, built on first use.
    pub(crate) fn bricks(&self) -> &Bricks<T> {
        self.bricks.get_or_init(|| Bricks::new(self.dims, &self.data))
    }
}

impl Volume<f32> {
    /// The volume block-averaged by integer `factors` per axis (the trailing voxels that do not
    /// fill a block are dropped); the affine places each coarse voxel at the centre of its block,
    /// so CT-world positions are unchanged.
    ///
    /// ```
    /// use rayemb_drr::Volume;
    /// use rayemb_drr::nalgebra::{Matrix4, Point3};
    /// let v = Volume::new([4, 2, 1], vec![1.0, 3.0, 5.0, 7.0, 1.0, 3.0, 5.0, 7.0], Matrix4::identity())?;
    /// let d = v.downsample([2, 2, 1])?;
    /// assert_eq!((d.dims(), d.data()), ([2, 1, 1], &[2.0f32, 6.0][..]));
    /// assert_eq!(d.voxel_to_world_point(&Point3::origin()), Point3::new(0.5, 0.5, 0.0));
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn downsample(&self, factors: [usize; 3]) -> Result<Volume<f32>, DrrError> {
        if factors.contains(&0) {
            return Err(DrrError::InvalidParameter { what: "downsampling factors", reason: format!("{factors:?}") });
        }
        let nd = [self.dims[0] / factors[0], self.dims[1] / factors[1], self.dims[2] / factors[2]];
        if nd.contains(&0) {
            return Err(DrrError::Empty { what: "downsampled volume", dims: nd.to_vec() });
        }
        let mut data = vec![0f32; nd[0] * nd[1] * nd[2]];
        let norm = 1.0 / (factors[0] * factors[1] * factors[2]) as f32;
        for k in 0..nd[2] * factors[2] {
            for j in 0..nd[1] * factors[1] {
                let row = &self.data[self.index(0, j, k)..][..nd[0] * factors[0]];
                let out = &mut data[nd[0] * (j / factors[1] + nd[1] * (k / factors[2]))..][..nd[0]];
                for (i, v) in row.iter().enumerate() {
                    out[i / factors[0]] += v * norm;
                }
            }
        }
        let mut affine = self.voxel_to_world;
        for a in 0..3 {
            let col: Vector3<f64> = self.voxel_to_world.fixed_view::<3, 1>(0, a).into_owned();
            for r in 0..3 {
                affine[(r, a)] = col[r] * factors[a] as f64;
                affine[(r, 3)] += col[r] * (factors[a] as f64 - 1.0) / 2.0;
            }
        }
        Volume::new(nd, data, affine)
    }

    /// Checks that every voxel is finite.
    ///
    /// ```
    /// # let mut v = rayemb_drr::Volume::filled([2, 2, 2], 0f32, rayemb_drr::nalgebra::Matrix4::identity()).unwrap();
    /// v.data_mut()[3] = f32::NAN;
    /// assert!(v.check_finite().is_err());
    /// ```
    pub fn check_finite(&self) -> Result<(), DrrError> {
        match self.data.iter().position(|v| !v.is_finite()) {
            Some(index) => Err(DrrError::NonFinite { what: "volume", index }),
            None => Ok(()),
        }
    }

    /// The smallest and largest voxel values.
    ///
    /// ```
    /// # let mut v = rayemb_drr::Volume::filled([2, 2, 2], 1f32, rayemb_drr::nalgebra::Matrix4::identity()).unwrap();
    /// v.data_mut()[0] = -3.0;
    /// assert_eq!(v.min_max(), (-3.0, 1.0));
    /// ```
    pub fn min_max(&self) -> (f32, f32) {
        self.data.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), v| (lo.min(*v), hi.max(*v)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_affines_are_refused() {
        let mut zero = Matrix4::identity();
        zero[(1, 1)] = 0.0;
        assert!(matches!(Volume::filled([2, 2, 2], 0f32, zero), Err(DrrError::BadSpacing { .. })));
        let mut degenerate = Matrix4::identity();
        degenerate[(0, 1)] = 1.0;
        degenerate[(1, 1)] = 0.0; // column 1 equals column 0
        assert!(matches!(Volume::filled([2, 2, 2], 0f32, degenerate), Err(DrrError::BadAffine { .. })));
        let mut nan = Matrix4::identity();
        nan[(0, 3)] = f64::NAN;
        assert!(matches!(Volume::filled([2, 2, 2], 0f32, nan), Err(DrrError::BadAffine { .. })));
        assert!(matches!(Volume::filled([0, 2, 2], 0f32, Matrix4::identity()), Err(DrrError::Empty { .. })));
        // Small voxels are fine.
        assert!(Volume::filled([2, 2, 2], 0f32, Matrix4::new_scaling(0.01)).is_ok());
    }
}
