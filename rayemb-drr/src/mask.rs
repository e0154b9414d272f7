//! Bone masks: from label ids of a label map, from a binary mask file, or from an HU threshold
//! (the paper's ≥ 350 HU).
//!
//! One rule decides what a bone-mask file is ([`Mask::bone_from_labels`]): a file whose voxels are
//! all 0 or 1 is a binary mask (every 1 is bone); any other integer label map is read as
//! TotalSegmentator v2 classes, whose bone ids are [`TOTALSEGMENTATOR_BONES`]. Without a file,
//! [`Mask::from_hu_threshold`] thresholds the CT.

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

/// Where a CT's bone mask comes from: the one choice every entry point (examples, training
/// manifests, the command line) offers.
///
/// ```
/// use rayemb_drr::BoneSource;
/// assert_eq!("hu:250".parse::<BoneSource>()?, BoneSource::HuThreshold(250.0));
/// assert_eq!("data/mask.nii.gz".parse::<BoneSource>()?, BoneSource::File("data/mask.nii.gz".into()));
/// # Ok::<(), rayemb_drr::DrrError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub enum BoneSource {
    /// A NIfTI file on the CT's grid, read by the rule of [`Mask::bone_from_labels`].
    File(std::path::PathBuf),
    /// Voxels at or above this HU.
    HuThreshold(f32),
}

impl std::str::FromStr for BoneSource {
    type Err = DrrError;

    /// `hu:T` is a threshold of `T` HU; anything else is a file path.
    fn from_str(s: &str) -> Result<Self, DrrError> {
        match s.strip_prefix("hu:") {
            Some(t) => match t.trim().parse::<f32>() {
                Ok(v) if v.is_finite() => Ok(Self::HuThreshold(v)),
                _ => Err(DrrError::InvalidParameter {
                    what: "bone HU threshold",
                    reason: format!("{t:?} is not a number"),
                }),
            },
            None => Ok(Self::File(s.into())),
        }
    }
}

impl BoneSource {
    /// The bone mask of `ct` (HU): the file read by the rule of [`Mask::bone_from_labels`] and
    /// checked to lie on the CT's grid, or the threshold applied. An empty result is an error.
    ///
    /// ```
    /// use rayemb_drr::{BoneSource, Volume};
    /// use rayemb_drr::nalgebra::Matrix4;
    /// let ct = Volume::new([3, 1, 1], vec![0.0f32, 300.0, 900.0], Matrix4::identity())?;
    /// assert_eq!(BoneSource::HuThreshold(250.0).mask_for(&ct)?.count(), 2);
    /// assert!(BoneSource::HuThreshold(2000.0).mask_for(&ct).is_err()); // no bone at all
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn mask_for(&self, ct: &Volume<f32>) -> Result<Mask, DrrError> {
        let mask = match self {
            Self::File(path) => {
                let labels = LabelMap::from_nifti_labels(path)?;
                ct.check_same_grid(&labels).map_err(|e| match e {
                    DrrError::GridMismatch { what, left, right } => DrrError::GridMismatch {
                        what: if what == "dimensions" {
                            "bone mask and CT dimensions"
                        } else {
                            "bone mask and CT voxel-to-world affine"
                        },
                        left: format!("{left} ({})", path.display()),
                        right,
                    },
                    other => other,
                })?;
                Mask::bone_from_labels(&labels)?
            }
            Self::HuThreshold(t) => Mask::from_hu_threshold(ct, *t),
        };
        if mask.count() == 0 {
            return Err(DrrError::Empty { what: "bone mask (no voxel is bone)", dims: mask.dims().to_vec() });
        }
        Ok(mask)
    }
}

impl Mask {
    /// The bone of a mask file, by the one rule: when every voxel is 0 or 1 the file is a binary
    /// mask and every 1 is bone; otherwise its labels are TotalSegmentator v2 classes and the bone
    /// is [`TOTALSEGMENTATOR_BONES`]. A label map with no bone label is an error that lists the
    /// labels it has (a binary mask with no 1 is simply empty).
    ///
    /// ```
    /// use rayemb_drr::{LabelMap, Mask};
    /// use rayemb_drr::nalgebra::Matrix4;
    /// let binary = LabelMap::new([3, 1, 1], vec![0u16, 1, 1], Matrix4::identity())?;
    /// assert_eq!(Mask::bone_from_labels(&binary)?.count(), 2);
    /// let classes = LabelMap::new([3, 1, 1], vec![0u16, 44, 5], Matrix4::identity())?; // C7, liver
    /// assert_eq!(Mask::bone_from_labels(&classes)?.data(), &[false, true, false]);
    /// let organs = LabelMap::new([2, 1, 1], vec![5u16, 6], Matrix4::identity())?;
    /// assert!(Mask::bone_from_labels(&organs).unwrap_err().to_string().contains("[5, 6]"));
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn bone_from_labels(labels: &LabelMap) -> Result<Mask, DrrError> {
        if labels.data().iter().all(|l| *l <= 1) {
            return Ok(labels.map(|l| l == 1));
        }
        let mask = Mask::from_labels(labels, TOTALSEGMENTATOR_BONES);
        if mask.count() == 0 {
            let mut present = [false; 65536];
            for l in labels.data() {
                present[*l as usize] = true;
            }
            let ids: Vec<usize> = (1..65536).filter(|i| present[*i]).take(20).collect();
            return Err(DrrError::InvalidParameter {
                what: "bone mask",
                reason: format!(
                    "a label map (not only 0 and 1) with none of TotalSegmentator's bone ids; its labels: {ids:?}"
                ),
            });
        }
        Ok(mask)
    }

    /// The mask block-reduced by integer `factors` per axis, as [`Volume::downsample`] does for
    /// a CT: a coarse voxel is inside when at least half of its block is.
    ///
    /// ```
    /// # use rayemb_drr::Mask; use rayemb_drr::nalgebra::Matrix4;
    /// let m = Mask::new([4, 1, 1], vec![true, true, true, false], Matrix4::identity())?;
    /// assert_eq!(m.downsample_majority([2, 1, 1])?.data(), &[true, true]);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn downsample_majority(&self, factors: [usize; 3]) -> Result<Mask, DrrError> {
        Ok(self.map(|b| f32::from(u8::from(b))).downsample(factors)?.map(|v| v >= 0.5))
    }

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
