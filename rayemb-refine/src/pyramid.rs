//! The block-averaged volumes a refinement integrates ([`RefinePyramid`]), made once per CT so
//! that later runs, and a file that stores them, skip the downsampling.

use std::borrow::Cow;

use nalgebra::Point3;
use rayemb_drr::Volume;

use crate::error::RefineError;

/// The volumes a [`Refiner`] integrates, block-averaged once: the refinement's share of a
/// prepared CT, which a later run hands to [`Refiner::from_pyramid`] instead of downsampling the
/// CT again. Each level is `(factors, volume)`: the full-resolution volume block-averaged by
/// `factors` ([`Volume::downsample`]); the centre is the full volume's (the pivot of the pose's
/// perturbations).
///
/// ```
/// # use rayemb_drr::Phantom;
/// use rayemb_refine::RefinePyramid;
/// # let mu = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
/// let pyramid = RefinePyramid::new(&mu, [[4, 4, 2], [2, 2, 1], [4, 4, 2]])?;
/// assert_eq!(pyramid.levels()[1].1.dims(), [16, 16, 32]); // repeated factors kept once
/// assert_eq!(pyramid.levels().len(), 2);
/// assert!(RefinePyramid::new(&mu, [[0, 1, 1]]).is_err());
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
///
/// [`Refiner`]: crate::Refiner
/// [`Refiner::from_pyramid`]: crate::Refiner::from_pyramid
#[derive(Debug, Clone, PartialEq)]
pub struct RefinePyramid {
    center: Point3<f64>,
    levels: Vec<([usize; 3], Volume<f32>)>,
    /// The bone part of some levels' volumes ([`with_bone_part`](Self::with_bone_part)).
    bone: Vec<([usize; 3], Volume<f32>)>,
}

impl RefinePyramid {
    /// `volume` (what the DRR integrates; CT world affine) block-averaged by each of `factors`
    /// (repeats kept once; `[1, 1, 1]` is the volume itself).
    ///
    /// See [`RefinePyramid`] for an example.
    pub fn new(volume: &Volume<f32>, factors: impl IntoIterator<Item = [usize; 3]>) -> Result<Self, RefineError> {
        let mut levels: Vec<([usize; 3], Volume<f32>)> = Vec::new();
        for f in factors {
            if levels.iter().any(|(g, _)| *g == f) {
                continue;
            }
            let v = if f == [1, 1, 1] { volume.clone() } else { volume.downsample(f)? };
            levels.push((f, v));
        }
        Ok(Self { center: volume.center(), levels, bone: Vec::new() })
    }

    /// Adds the bone part of the volume the pyramid was made from (`bone_part`, on its grid:
    /// [`rayemb_drr::HuConversion::bone_part`] of the conversion that made it), block-averaged
    /// by each of `factors` (held levels' factors; repeats kept once), for the levels that fit
    /// the bone contrast ([`Level::with_bone_matching`], [`RefineConfig::bone_factors`]).
    /// Errors on factors the pyramid does not hold and on a part whose averages are not on
    /// those levels' grids.
    ///
    /// ```
    /// # use rayemb_drr::{HuConversion, Phantom};
    /// use rayemb_refine::{RefineConfig, RefinePyramid, Refiner};
    /// # let p = Phantom::builder().dims([32, 32, 32]).build()?;
    /// let c = HuConversion::diffdrr().with_bone_multiplier(2.0);
    /// let (density, bone) = (c.apply(p.hu())?, c.bone_part(p.hu())?);
    /// let config = RefineConfig::contrast_matched();
    /// let plain = RefinePyramid::new(&density, config.volume_factors())?;
    /// assert!(Refiner::from_pyramid(&plain, config.clone()).is_err()); // no bone part
    /// let pyramid = plain.with_bone_part(&bone, config.bone_factors())?;
    /// assert_eq!(pyramid.bone_levels()[0].1.dims(), pyramid.levels()[3].1.dims()); // the full resolution
    /// assert!(Refiner::from_pyramid(&pyramid, config).is_ok());
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    ///
    /// [`Level::with_bone_matching`]: crate::Level::with_bone_matching
    /// [`RefineConfig::bone_factors`]: crate::RefineConfig::bone_factors
    pub fn with_bone_part(
        self,
        bone_part: &Volume<f32>,
        factors: impl IntoIterator<Item = [usize; 3]>,
    ) -> Result<Self, RefineError> {
        let mut bone: Vec<([usize; 3], Volume<f32>)> = Vec::new();
        for f in factors {
            if !bone.iter().any(|(g, _)| *g == f) {
                bone.push((f, if f == [1, 1, 1] { bone_part.clone() } else { bone_part.downsample(f)? }));
            }
        }
        self.with_bone_levels(bone)
    }

    /// Sets the bone parts as [`bone_levels`](Self::bone_levels) returned them (read back from
    /// a file). Errors on factors the pyramid does not hold or repeated, a part not on its
    /// level's grid, and non-finite voxels.
    pub fn with_bone_levels(mut self, bone: Vec<([usize; 3], Volume<f32>)>) -> Result<Self, RefineError> {
        for (i, (f, v)) in bone.iter().enumerate() {
            let Some((_, level)) = self.levels.iter().find(|(g, _)| g == f) else {
                return Err(RefineError::InvalidParameter {
                    what: "pyramid bone part",
                    reason: format!(
                        "factors {f:?}: the pyramid holds {:?}",
                        self.levels.iter().map(|(g, _)| *g).collect::<Vec<_>>()
                    ),
                });
            };
            if bone[..i].iter().any(|(g, _)| g == f) {
                return Err(RefineError::InvalidParameter {
                    what: "pyramid bone part",
                    reason: format!("factors {f:?} repeated"),
                });
            }
            level.check_same_grid(v)?;
            v.check_finite()?;
        }
        self.bone = bone;
        Ok(self)
    }

    /// The bone parts held: block-averaging factors and the bone part averaged by them.
    pub fn bone_levels(&self) -> &[([usize; 3], Volume<f32>)] {
        &self.bone
    }

    /// A pyramid from its parts as [`center`](Self::center) and [`levels`](Self::levels)
    /// returned them (read back from a file). Errors on a level with a zero factor, repeated
    /// factors, or non-finite voxels.
    ///
    /// ```
    /// # use rayemb_drr::Phantom;
    /// use rayemb_refine::RefinePyramid;
    /// # let mu = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
    /// let p = RefinePyramid::new(&mu, [[2, 2, 2]])?;
    /// let back = RefinePyramid::from_parts(p.center(), p.levels().to_vec())?;
    /// assert_eq!(back, p);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn from_parts(center: Point3<f64>, levels: Vec<([usize; 3], Volume<f32>)>) -> Result<Self, RefineError> {
        for (i, (f, v)) in levels.iter().enumerate() {
            if f.contains(&0) || levels[..i].iter().any(|(g, _)| g == f) {
                return Err(RefineError::InvalidParameter {
                    what: "pyramid levels",
                    reason: format!("factors {f:?} are zero or repeated"),
                });
            }
            v.check_finite()?;
        }
        Ok(Self { center, levels, bone: Vec::new() })
    }

    /// The full volume's centre (CT world, mm).
    pub fn center(&self) -> Point3<f64> {
        self.center
    }

    /// The levels: block-averaging factors and the volume averaged by them.
    pub fn levels(&self) -> &[([usize; 3], Volume<f32>)] {
        &self.levels
    }

    /// Whether a level with block-averaging `factors` can be had: held, or made from a held
    /// level whose factors divide them.
    ///
    /// ```
    /// # use rayemb_drr::Phantom;
    /// # let mu = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
    /// let p = rayemb_refine::RefinePyramid::new(&mu, [[2, 2, 1]])?;
    /// assert!(p.provides([2, 2, 1]) && p.provides([8, 8, 4]) && !p.provides([3, 3, 1]) && !p.provides([1, 1, 1]));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn provides(&self, factors: [usize; 3]) -> bool {
        self.levels.iter().any(|(g, _)| divides(*g, factors))
    }

    /// [`provides`](Self::provides) for the bone parts ([`bone_levels`](Self::bone_levels)):
    /// whether a level that fits the bone contrast at `factors` can be had.
    ///
    /// ```
    /// # use rayemb_drr::{HuConversion, Phantom};
    /// # let p = Phantom::builder().dims([32, 32, 32]).build()?;
    /// # let c = HuConversion::diffdrr();
    /// let plain = rayemb_refine::RefinePyramid::new(&c.apply(p.hu())?, [[2, 2, 1]])?;
    /// assert!(!plain.provides_bone([2, 2, 1]));
    /// let with_bone = plain.with_bone_part(&c.bone_part(p.hu())?, [[2, 2, 1]])?;
    /// assert!(with_bone.provides_bone([4, 4, 2]) && !with_bone.provides_bone([1, 1, 1]));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn provides_bone(&self, factors: [usize; 3]) -> bool {
        self.bone.iter().any(|(g, _)| divides(*g, factors))
    }

    /// A level the pyramid does not hold, block-averaged from the coarsest held level whose
    /// factors divide `factors`.
    pub(crate) fn derived(&self, factors: [usize; 3]) -> Result<Cow<'_, Volume<f32>>, RefineError> {
        derive(&self.levels, factors, "volume")
    }
}

/// The volume of `factors` from `held`: the held one, or one block-averaged from the coarsest
/// held level whose factors divide them.
pub(crate) fn derive<'a>(
    held: &'a [([usize; 3], Volume<f32>)],
    factors: [usize; 3],
    what: &str,
) -> Result<Cow<'a, Volume<f32>>, RefineError> {
    if let Some((_, v)) = held.iter().find(|(g, _)| *g == factors) {
        return Ok(Cow::Borrowed(v));
    }
    let source = held.iter().filter(|(g, _)| divides(*g, factors)).max_by_key(|(g, _)| g[0] * g[1] * g[2]);
    match source {
        Some((g, v)) => Ok(Cow::Owned(v.downsample([factors[0] / g[0], factors[1] / g[1], factors[2] / g[2]])?)),
        None => Err(RefineError::InvalidParameter {
            what: "levels",
            reason: format!(
                "{what} downsampling {factors:?}: the pyramid holds {:?}, none of which divides it",
                held.iter().map(|(g, _)| *g).collect::<Vec<_>>()
            ),
        }),
    }
}

/// Whether block-averaging by `g` and then by a whole factor per axis gives block-averaging by `f`.
fn divides(g: [usize; 3], f: [usize; 3]) -> bool {
    (0..3).all(|a| f[a].is_multiple_of(g[a]))
}
