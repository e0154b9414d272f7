//! Bone masks: from label ids of a label map, or from an HU threshold (the paper's ≥ 350 HU).

use crate::error::DrrError;
use crate::volume::{LabelMap, Volume};

/// TotalSegmentator v2 label ids of bones, as in `cxr.nii.gz`'s `mask.nii.gz`
/// (`structures.csv`): vertebrae 25-50, skeleton 69-78 and 91, ribs and sternum 92-116, costal
/// cartilages 118.
///
/// ```
/// assert!(rayemb_drr::TOTALSEGMENTATOR_BONES.contains(&44)); // vertebra C7
/// ```
pub const TOTALSEGMENTATOR_BONES: &[u16] = &[
    25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50, 69, 70, 71,
    72, 73, 74, 75, 76, 77, 78, 91, 92, 93, 94, 95, 96, 97, 98, 99, 100, 101, 102, 103, 104, 105, 106, 107, 108, 109,
    110, 111, 112, 113, 114, 115, 116, 118,
];

/// A binary mask on a volume's grid (`true` = inside).
///
/// ```
/// use rayemb_drr::{Mask, Volume};
/// use rayemb_drr::nalgebra::Matrix4;
/// let ct = Volume::new([3, 1, 1], vec![0.0f32, 400.0, 1200.0], Matrix4::identity())?;
/// let bone = Mask::from_hu_threshold(&ct, 350.0);
/// assert_eq!(bone.count(), 2);
/// # Ok::<(), rayemb_drr::DrrError>(())
/// ```
pub type Mask = Volume<bool>;

impl Mask {
    /// Voxels at or above `threshold_hu`.
    ///
    /// ```
    /// # use rayemb_drr::{Mask, Volume}; use rayemb_drr::nalgebra::Matrix4;
    /// let ct = Volume::new([2, 1, 1], vec![349.0f32, 350.0], Matrix4::identity())?;
    /// assert_eq!(Mask::from_hu_threshold(&ct, 350.0).data(), &[false, true]);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn from_hu_threshold(hu: &Volume<f32>, threshold_hu: f32) -> Mask {
        hu.map(|v| v >= threshold_hu)
    }

    /// Voxels whose label is one of `labels`.
    ///
    /// ```
    /// # use rayemb_drr::{LabelMap, Mask}; use rayemb_drr::nalgebra::Matrix4;
    /// let l = LabelMap::new([3, 1, 1], vec![0u16, 5, 9], Matrix4::identity())?;
    /// assert_eq!(Mask::from_labels(&l, &[9]).data(), &[false, false, true]);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn from_labels(labels: &LabelMap, ids: &[u16]) -> Mask {
        let mut lut = vec![false; 65536];
        for id in ids {
            lut[*id as usize] = true;
        }
        labels.map(|l| lut[l as usize])
    }

    /// Number of voxels inside.
    ///
    /// ```
    /// # use rayemb_drr::Mask; use rayemb_drr::nalgebra::Matrix4;
    /// let m = Mask::filled([2, 2, 2], true, Matrix4::identity())?;
    /// assert_eq!(m.count(), 8);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn count(&self) -> usize {
        self.data().iter().filter(|b| **b).count()
    }

    /// Voxels inside both masks; the grids must match.
    ///
    /// ```
    /// # use rayemb_drr::Mask; use rayemb_drr::nalgebra::Matrix4;
    /// let a = Mask::new([2, 1, 1], vec![true, true], Matrix4::identity())?;
    /// let b = Mask::new([2, 1, 1], vec![false, true], Matrix4::identity())?;
    /// assert_eq!(a.and(&b)?.count(), 1);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn and(&self, other: &Mask) -> Result<Mask, DrrError> {
        self.check_same_grid(other)?;
        let data = self.data().iter().zip(other.data()).map(|(a, b)| *a && *b).collect();
        Mask::new(self.dims(), data, *self.voxel_to_world())
    }

    /// The flat indices of the voxels inside, in storage order.
    ///
    /// ```
    /// # use rayemb_drr::Mask; use rayemb_drr::nalgebra::Matrix4;
    /// let m = Mask::new([3, 1, 1], vec![false, true, true], Matrix4::identity())?;
    /// assert_eq!(m.indices(), vec![1, 2]);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn indices(&self) -> Vec<usize> {
        self.data().iter().enumerate().filter(|(_, b)| **b).map(|(i, _)| i).collect()
    }

    /// `n` points (CT world, mm) drawn uniformly from the mask's voxels, each jittered
    /// uniformly within its voxel, from `seed`: the candidate landmarks of training and
    /// detection. An empty mask is an error.
    ///
    /// ```
    /// # use rayemb_drr::Mask; use rayemb_drr::nalgebra::Matrix4;
    /// let m = Mask::new([3, 1, 1], vec![false, true, false], Matrix4::identity())?;
    /// let pts = m.sample_points(5, 0)?;
    /// assert!(pts.iter().all(|p| (p.x - 1.0).abs() <= 0.5));
    /// assert_eq!(pts, m.sample_points(5, 0)?);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn sample_points(&self, n: usize, seed: u64) -> Result<Vec<nalgebra::Point3<f64>>, DrrError> {
        use rand::{Rng, SeedableRng};
        let idx = self.indices();
        if idx.is_empty() {
            return Err(DrrError::Empty {
                what: "mask to sample points from (no voxel set)",
                dims: self.dims().to_vec(),
            });
        }
        let [nx, ny, _] = self.dims();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        Ok((0..n)
            .map(|_| {
                let i = idx[rng.random_range(0..idx.len())];
                let v = nalgebra::Point3::new(
                    (i % nx) as f64 + rng.random_range(-0.5..0.5),
                    ((i / nx) % ny) as f64 + rng.random_range(-0.5..0.5),
                    (i / (nx * ny)) as f64 + rng.random_range(-0.5..0.5),
                );
                self.voxel_to_world_point(&v)
            })
            .collect())
    }
}
