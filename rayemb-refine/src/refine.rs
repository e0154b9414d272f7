//! The refiner: Adam on the se(3) log parameters of a pose perturbation, maximising the image
//! similarity between DRRs and the X-ray, over a coarse-to-fine schedule of resolutions. Here are
//! the [`Refiner`] (one CT's volumes prepared for a config's levels), a run of it level by level
//! ([`RefineRun`]) and what it finds ([`Refinement`]).

use std::borrow::Cow;

use nalgebra::{Point3, Vector6};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayemb_drr::Volume;
use rayemb_geom::{Camera, Detector, Pose, RigidTransform};
use rayemb_image::Image;

use crate::adam::Adam;
use crate::config::{LevelStep, RefineConfig};
use crate::depth::search_depth;
use crate::error::{RefineError, check_finite, check_weights};
use crate::intensity::FittedContrast;
use crate::level::{LevelImage, LevelInputs, LevelWorkspace, bin, check_inside_weight};
use crate::level_setup::{match_contrast, reject_outliers, within_scan};
use crate::ncc::{Similarity, std_of};
use crate::newton::Newton;
use crate::pyramid::{RefinePyramid, derive};
use crate::ray_march::{MarchVolume, RayMarcher, perturb};

/// What a refinement found.
///
/// ```
/// # use rayemb_drr::{Phantom, Renderer, Siddon};
/// # use rayemb_geom::{CArmPose, Camera, Detector};
/// # use rayemb_refine::{Level, RefineConfig, Refiner};
/// # let mu = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
/// # let cam = Camera::new(Detector::square(32, 300.0, 1020.0)?, CArmPose::ap(850.0, mu.center()).world_to_camera());
/// # let xray = Siddon::default().render(&mu, &cam)?;
/// # let config = RefineConfig::default().with_levels(vec![Level::new(1, [1, 1, 1], 2.0, 3)?]);
/// let r = Refiner::new(&mu, config)?.refine(&xray, &cam)?;
/// assert!(r.iterations <= 3 && r.similarity > 0.9 && r.history.len() == r.iterations);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Refinement {
    /// The best-scoring pose of the last level, moved by the
    /// [`DepthSearch`](crate::DepthSearch) when there is one (CT world -> camera).
    pub pose: Pose,
    /// Its similarity at the last level's resolution, or with a
    /// [`DepthSearch`](crate::DepthSearch) at the search's (refinements of one configuration
    /// compare by it).
    pub similarity: f64,
    /// The default [`Similarity`] (global and patch NCC, 0.5 each) at [`pose`](Self::pose), at
    /// the last level's resolution and mask, whatever the objective: one scale to judge a pose
    /// by (`rayemb`'s `LowSimilarity` warning) when the objective changes. In sparse mode,
    /// global NCC on the pixels drawn last.
    pub check_similarity: f64,
    /// How far [`check_similarity`](Self::check_similarity) falls, on average, when the pose
    /// moves 5 mm across the view (either way along the camera's x and y) or rolls 3 degrees
    /// about the viewing axis: a pose that explains the X-ray's structures sits on a sharp
    /// peak, one that fits only the body's outline or a fog on a flat one, whatever the image's
    /// contrast sets the similarity's level to.
    pub check_drop: f64,
    /// Iterations run, all levels together.
    pub iterations: usize,
    /// The similarity at every iteration, in order (levels' scores are not comparable).
    pub history: Vec<f64>,
    /// What the last level that matched intensities fitted ([`Level::with_intensity_matching`],
    /// [`Level::with_bone_matching`]); `None` when no level did.
    ///
    /// [`Level::with_intensity_matching`]: crate::Level::with_intensity_matching
    /// [`Level::with_bone_matching`]: crate::Level::with_bone_matching
    pub contrast: Option<FittedContrast>,
    /// How far the [`DepthSearch`] moved the last level's best pose along the ray through the
    /// CT's centre (mm, positive away from the source); `None` without a search.
    ///
    /// [`DepthSearch`]: crate::DepthSearch
    pub depth_shift_mm: Option<f64>,
}

/// The moves of [`Refinement::check_drop`] (`(v, w)` about the pivot, camera frame: mm, rad).
pub(crate) const CHECK_MOVES: [Vector6<f64>; 6] = {
    const ROLL: f64 = 3.0 * std::f64::consts::PI / 180.0;
    [
        Vector6::new(5.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        Vector6::new(-5.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        Vector6::new(0.0, 5.0, 0.0, 0.0, 0.0, 0.0),
        Vector6::new(0.0, -5.0, 0.0, 0.0, 0.0, 0.0),
        Vector6::new(0.0, 0.0, 0.0, 0.0, 0.0, ROLL),
        Vector6::new(0.0, 0.0, 0.0, 0.0, 0.0, -ROLL),
    ]
};

/// Pose refinement against one CT: holds the ray-marching volumes of every level, prepared once.
///
/// ```
/// use rayemb_drr::{Phantom, Renderer, Siddon};
/// use rayemb_geom::{CArmPose, Camera, Detector, nalgebra::Vector3};
/// use rayemb_refine::{Level, RefineConfig, Refiner};
/// let mu = Phantom::builder().dims([48, 48, 48]).build()?.attenuation()?;
/// let truth = Camera::new(Detector::square(48, 300.0, 1020.0)?, CArmPose::ap(850.0, mu.center()).world_to_camera());
/// let xray = Siddon::default().render(&mu, &truth)?;
/// let start = truth.with_pose(CArmPose::ap(850.0, mu.center() + Vector3::new(4.0, 0.0, -3.0)).world_to_camera());
/// let config = RefineConfig::default().with_levels(vec![Level::new(1, [1, 1, 1], 2.0, 60)?]).with_learning_rates(7e-3, 1.0);
/// let r = Refiner::new(&mu, config)?.refine(&xray, &start)?;
/// let (_, err_mm) = r.pose.distance(truth.world_to_camera());
/// assert!(err_mm < 2.0, "{err_mm}");
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone)]
pub struct Refiner {
    config: RefineConfig,
    /// One prepared volume per level (levels with equal factors share the index).
    volumes: Vec<MarchVolume>,
    /// The bone part of each volume that a bone-matching level uses, cropped like it.
    bones: Vec<Option<MarchVolume>>,
    level_volume: Vec<usize>,
    center: Point3<f64>,
}

impl Refiner {
    /// Prepares `volume` (what the DRR integrates, e.g. a density from
    /// [`rayemb_drr::HuConversion`]; CT world affine) for every level of `config`.
    ///
    /// ```
    /// use rayemb_drr::{Volume, nalgebra::Matrix4};
    /// use rayemb_refine::{RefineConfig, Refiner};
    /// let tiny = Volume::filled([2, 2, 2], 1.0f32, Matrix4::identity())?;
    /// assert!(Refiner::new(&tiny, RefineConfig::default()).is_err()); // cannot be downsampled 4x
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn new(volume: &Volume<f32>, config: RefineConfig) -> Result<Self, RefineError> {
        Self::build(config, volume.center(), |f, bone| {
            if bone {
                return Err(no_bone_part(f));
            }
            let v = if f == [1, 1, 1] { MarchVolume::new(volume)? } else { MarchVolume::new(&volume.downsample(f)?)? };
            Ok((v, None))
        })
    }

    /// [`new`](Self::new) with the bone part of `volume` (on its grid:
    /// [`rayemb_drr::HuConversion::bone_part`] of the conversion that made it), for levels
    /// that fit the X-ray's bone contrast ([`Level::with_bone_matching`]).
    ///
    /// ```
    /// use rayemb_drr::{HuConversion, Phantom};
    /// use rayemb_refine::{RefineConfig, Refiner};
    /// let p = Phantom::builder().dims([32, 32, 32]).build()?;
    /// let c = HuConversion::diffdrr().with_bone_multiplier(2.0);
    /// let r = Refiner::with_bone_part(&c.apply(p.hu())?, &c.bone_part(p.hu())?, RefineConfig::contrast_matched())?;
    /// assert_eq!(r.config().levels.len(), 4);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    ///
    /// [`Level::with_bone_matching`]: crate::Level::with_bone_matching
    pub fn with_bone_part(
        volume: &Volume<f32>,
        bone_part: &Volume<f32>,
        config: RefineConfig,
    ) -> Result<Self, RefineError> {
        volume.check_same_grid(bone_part)?;
        Self::build(config, volume.center(), |f, bone| {
            if f == [1, 1, 1] {
                return if bone {
                    let (v, b) = MarchVolume::pair(volume, bone_part)?;
                    Ok((v, Some(b)))
                } else {
                    Ok((MarchVolume::new(volume)?, None))
                };
            }
            let v = volume.downsample(f)?;
            if bone {
                let (v, b) = MarchVolume::pair(&v, &bone_part.downsample(f)?)?;
                Ok((v, Some(b)))
            } else {
                Ok((MarchVolume::new(&v)?, None))
            }
        })
    }

    /// A refiner for `config` from volumes block-averaged before (a [`RefinePyramid`], e.g. one
    /// read back from a file): nothing is downsampled again where the pyramid has a level's
    /// factors, and it refines exactly like [`new`](Self::new) on the volume the pyramid was made
    /// from ([`with_bone_part`](Self::with_bone_part) where the pyramid holds bone parts). A
    /// level whose factors are not in the pyramid is made from a level whose factors divide
    /// them; with none, an error names them. A level that fits the bone contrast needs the
    /// pyramid's bone part of its factors, or of factors dividing them.
    ///
    /// ```
    /// # use rayemb_drr::Phantom;
    /// use rayemb_refine::{RefineConfig, RefinePyramid, Refiner};
    /// # let mu = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
    /// let config = RefineConfig::default();
    /// let pyramid = RefinePyramid::new(&mu, config.volume_factors())?;
    /// assert_eq!(pyramid.levels().len(), 2);
    /// let refiner = Refiner::from_pyramid(&pyramid, config)?;
    /// assert!(Refiner::from_pyramid(&pyramid, RefineConfig::precise()).is_err()); // 2 x 2 x 1 is finer than any
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn from_pyramid(pyramid: &RefinePyramid, config: RefineConfig) -> Result<Self, RefineError> {
        Self::build(config, pyramid.center(), |f, bone| {
            if !bone {
                return Ok((MarchVolume::new(&*pyramid.derived(f)?)?, None));
            }
            if !pyramid.provides_bone(f) {
                return Err(no_bone_part(f));
            }
            let (v, b) = MarchVolume::pair(&*pyramid.derived(f)?, &*derive(pyramid.bone_levels(), f, "bone part")?)?;
            Ok((v, Some(b)))
        })
    }

    /// Prepares one volume per distinct factors of `config`'s levels with `volume_for(factors,
    /// bone)`, `bone` telling whether a level of those factors fits the bone contrast (and
    /// so needs the bone part, cropped like the volume).
    fn build(
        config: RefineConfig,
        center: Point3<f64>,
        mut volume_for: impl FnMut([usize; 3], bool) -> Result<(MarchVolume, Option<MarchVolume>), RefineError>,
    ) -> Result<Self, RefineError> {
        config.validate()?;
        let bone_factors = config.bone_factors();
        let mut factors: Vec<[usize; 3]> = Vec::new();
        let mut volumes = Vec::new();
        let mut bones = Vec::new();
        let mut level_volume = Vec::new();
        for l in &config.levels {
            let idx = match factors.iter().position(|f| *f == l.volume_downsample) {
                Some(i) => i,
                None => {
                    let (v, b) = volume_for(l.volume_downsample, bone_factors.contains(&l.volume_downsample))?;
                    volumes.push(v);
                    bones.push(b);
                    factors.push(l.volume_downsample);
                    volumes.len() - 1
                }
            };
            level_volume.push(idx);
        }
        Ok(Self { config, volumes, bones, level_volume, center })
    }

    /// The settings.
    ///
    /// ```
    /// # use rayemb_drr::Phantom;
    /// # let mu = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
    /// let r = rayemb_refine::Refiner::new(&mu, Default::default())?;
    /// assert_eq!(r.config().total_iterations(), 100);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn config(&self) -> &RefineConfig {
        &self.config
    }

    /// The CT's centre (CT world, mm): the pivot of the perturbations at the starting pose.
    pub(crate) fn center(&self) -> Point3<f64> {
        self.center
    }

    /// The volume of the first (coarsest) level.
    pub(crate) fn coarsest_volume(&self) -> &MarchVolume {
        &self.volumes[self.level_volume[0]]
    }

    /// The weights of the pixels of `camera` the refinement compares: the field of view `fov`
    /// (every pixel when `None`) times, when [`RefineConfig::scan_coverage`] is set, the scan's
    /// coverage ([`MarchVolume::scan_coverage`]), or the field alone where the coverage would
    /// keep under a quarter of it (as every level does). `None` when every pixel counts. The
    /// scan's box is the same at every level, so the coarsest volume answers for all of them.
    ///
    /// Errors: a field of view of another size than `camera`'s detector, weights outside
    /// `[0, 1]`.
    pub fn comparison_mask(&self, camera: &Camera, fov: Option<&Image>) -> Result<Option<Image>, RefineError> {
        let (h, w) = (camera.detector().height(), camera.detector().width());
        if let Some(f) = fov {
            if (f.height(), f.width()) != (h, w) {
                return Err(RefineError::MaskSize { expected: [h, w], got: [f.height(), f.width()] });
            }
            crate::error::check_weights("FOV mask", f.data())?;
        }
        match self.config.scan_coverage {
            Some(fraction) => {
                let coverage = self.coarsest_volume().scan_coverage(camera, fraction)?;
                Ok(Some(crate::level_setup::within_scan(coverage, fov)))
            }
            None => Ok(fov.cloned()),
        }
    }

    /// Refines `initial`'s pose (CT world -> camera) so that DRRs match `xray`, an image of
    /// `initial`'s detector size (row 0 at the top; any intensity scale: line integrals or
    /// log-converted X-rays, brighter where more attenuating).
    ///
    /// ```
    /// # use rayemb_drr::Phantom;
    /// # use rayemb_image::Image;
    /// # use rayemb_geom::{CArmPose, Camera, Detector};
    /// # use rayemb_refine::{RefineError, Refiner};
    /// # let mu = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
    /// let r = Refiner::new(&mu, Default::default())?;
    /// let cam = Camera::new(Detector::square(64, 300.0, 1020.0)?, CArmPose::ap(850.0, mu.center()).world_to_camera());
    /// let flat = Image::new(64, 64, vec![0.5; 64 * 64])?;
    /// assert!(matches!(r.refine(&flat, &cam), Err(RefineError::Constant { .. })));
    /// let small = Image::new(32, 32, (0..1024).map(|i| i as f32).collect())?;
    /// assert!(matches!(r.refine(&small, &cam), Err(RefineError::SizeMismatch { .. })));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn refine(&self, xray: &Image, initial: &Camera) -> Result<Refinement, RefineError> {
        self.refine_masked(xray, None, initial)
    }

    /// [`refine`](Self::refine) within the X-ray's field of view. `fov` (`None`: the whole
    /// image, [`refine`](Self::refine)) is an image of the X-ray's size holding per-pixel
    /// weights in `[0, 1]`: 0 outside the field of view (beyond a collimator or the image
    /// intensifier's circle, where a real X-ray is black, or huge after log conversion, while
    /// the DRR still shows anatomy), 1 inside, fractions for partly covered pixels. The
    /// similarity is the masked one ([`Similarity::evaluate_masked`]; sparse mode draws only
    /// pixels of weight > 0 and weighs them), so pixels outside take no part at all: the
    /// X-ray's values there may be anything, even NaN or infinite (inside they must be finite).
    ///
    /// Each level bins the X-ray as [`refine`](Self::refine) does (block means,
    /// [`Image::binned`]) and the mask by the least weight in each block: a coarse pixel counts
    /// only as much as its least-covered pixel, so a block reaching outside the field of view
    /// gets weight 0 (and its mean, which may have read anything, is never used). The covered
    /// fraction (the mask's block mean) would be the obvious weight, but a partly covered
    /// block pairs the mean of the X-ray's inside part with a DRR of the whole block: a bias
    /// along the field of view's edge that pulls the pose (on a collimated 64-pixel phantom
    /// view refined at 32 pixels, 2.5 to 4 mm from the truth instead of 0.35 to 1.2 mm). With
    /// an all-ones mask the refinement is [`refine`](Self::refine)'s.
    ///
    /// Errors, besides [`refine`](Self::refine)'s: a mask of another size
    /// ([`RefineError::MaskSize`]), a weight outside `[0, 1]` or NaN
    /// ([`RefineError::InvalidMask`]), a mask whose weights sum to fewer than 16 pixels at the
    /// X-ray's resolution or at any level's binning (of that level's pixels;
    /// [`RefineError::MaskTooSmall`]), and an X-ray that is constant inside the mask
    /// ([`RefineError::Constant`]); a mask too thin for the similarity (no patch-NCC window a
    /// quarter covered at some level, see [`Similarity::evaluate_masked`]) fails at that
    /// level's first iteration.
    ///
    /// ```
    /// use rayemb_drr::{Phantom, Renderer, Siddon};
    /// use rayemb_geom::{CArmPose, Camera, Detector, nalgebra::Vector3};
    /// use rayemb_image::Image;
    /// use rayemb_refine::{Level, RefineConfig, RefineError, Refiner};
    /// let mu = Phantom::builder().dims([48, 48, 48]).build()?.attenuation()?;
    /// let truth = Camera::new(Detector::square(48, 300.0, 1020.0)?, CArmPose::ap(850.0, mu.center()).world_to_camera());
    /// let mut xray = Siddon::default().render(&mu, &truth)?;
    /// // A circular collimator: outside the disc the log-converted X-ray is a huge constant.
    /// let inside = |i: usize| ((i / 48) as f64 - 23.5).hypot((i % 48) as f64 - 23.5) < 20.0;
    /// let fov = Image::new(48, 48, (0..48 * 48).map(|i| if inside(i) { 1.0 } else { 0.0 }).collect())?;
    /// let blocked = 10.0 * xray.max();
    /// xray.data_mut().iter_mut().enumerate().filter(|(i, _)| !inside(*i)).for_each(|(_, v)| *v = blocked);
    /// let start = truth.with_pose(CArmPose::ap(850.0, mu.center() + Vector3::new(4.0, 0.0, -3.0)).world_to_camera());
    /// let config = RefineConfig::default().with_levels(vec![Level::new(1, [1, 1, 1], 2.0, 60)?]).with_learning_rates(7e-3, 1.0);
    /// let refiner = Refiner::new(&mu, config)?;
    /// let r = refiner.refine_masked(&xray, Some(&fov), &start)?;
    /// let (_, err_mm) = r.pose.distance(truth.world_to_camera());
    /// assert!(err_mm < 2.0, "{err_mm}");
    /// let small = Image::new(24, 24, vec![1.0; 24 * 24])?;
    /// assert!(matches!(refiner.refine_masked(&xray, Some(&small), &start), Err(RefineError::MaskSize { .. })));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn refine_masked(
        &self,
        xray: &Image,
        fov: Option<&Image>,
        initial: &Camera,
    ) -> Result<Refinement, RefineError> {
        self.start(xray, fov, initial)?.finish()
    }
}

/// A refinement under way, level by level ([`Refiner::start`]).
pub struct RefineRun<'r> {
    refiner: &'r Refiner,
    images: Vec<LevelImage>,
    p0: Pose,
    pivot: Point3<f64>,
    adam: Adam,
    history: Vec<f64>,
    iteration: usize,
    best: (f64, Vector6<f64>),
    rng: Option<ChaCha8Rng>,
    contrast: Option<FittedContrast>,
    /// The X-ray as the depth search compares it, when it bins the X-ray otherwise than the
    /// last level.
    depth_image: Option<LevelImage>,
    /// What the confidence check of [`finish`](RefineRun::finish) reuses of the last level,
    /// once it has run.
    last: Option<LastLevel>,
    /// The levels run so far.
    done: usize,
}

/// The last level's inputs and workspace, kept so that [`RefineRun::finish`] checks the pose
/// on exactly what the level compared (in sparse mode, on its last draw of pixels) without
/// setting the level up again; starts that run the last level and lose to another are never
/// finished, and their check is never rendered.
struct LastLevel {
    image: Image,
    mask: Option<Image>,
    /// The volume with the fitted bone factor, when the level fitted one (else the refiner's).
    mixed: Option<MarchVolume>,
    marcher: RayMarcher,
    detector: Detector,
    workspace: LevelWorkspace,
}

impl std::fmt::Debug for RefineRun<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RefineRun")
            .field("levels_done", &self.done)
            .field("best_similarity", &self.best.0)
            .field("iterations", &self.history.len())
            .finish()
    }
}

impl Refiner {
    /// A refinement of `xray` from `initial` that runs level by level
    /// ([`RefineRun::run_levels`]), so that several starts can be compared at a coarse level
    /// and only the best refined further ([`RefineRun::finish`]); running every level and
    /// finishing is [`refine_masked`](Self::refine_masked), with the same checks of the
    /// X-ray and the mask, made here.
    ///
    /// ```
    /// use rayemb_drr::{Phantom, Renderer, Siddon};
    /// use rayemb_geom::{CArmPose, Camera, Detector, nalgebra::Vector3};
    /// use rayemb_refine::{Level, RefineConfig, Refiner};
    /// let mu = Phantom::builder().dims([48, 48, 48]).build()?.attenuation()?;
    /// let truth = Camera::new(Detector::square(48, 300.0, 1020.0)?, CArmPose::ap(850.0, mu.center()).world_to_camera());
    /// let xray = Siddon::default().render(&mu, &truth)?;
    /// let levels = vec![Level::new(2, [2, 2, 2], 2.0, 40)?, Level::new(1, [1, 1, 1], 2.0, 30)?];
    /// let config = RefineConfig::default().with_levels(levels).with_learning_rates(7e-3, 1.0);
    /// let refiner = Refiner::new(&mu, config)?;
    /// let near = truth.with_pose(CArmPose::ap(850.0, mu.center() + Vector3::new(3.0, 0.0, -2.0)).world_to_camera());
    /// let far = truth.with_pose(CArmPose::ap(850.0, mu.center() + Vector3::new(40.0, 0.0, 30.0)).world_to_camera());
    /// let (mut a, mut b) = (refiner.start(&xray, None, &near)?, refiner.start(&xray, None, &far)?);
    /// // Both through the first level; only the better goes on.
    /// a.run_levels(1)?;
    /// b.run_levels(1)?;
    /// assert_eq!((a.levels_done(), b.levels_done()), (1, 1));
    /// assert!(a.best_similarity() > b.best_similarity());
    /// let r = a.finish()?;
    /// let (_, err_mm) = r.pose.distance(truth.world_to_camera());
    /// assert!(err_mm < 2.0, "{err_mm}");
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn start(&self, xray: &Image, fov: Option<&Image>, initial: &Camera) -> Result<RefineRun<'_>, RefineError> {
        let images = self.level_images(xray, fov, initial.detector())?;
        let depth_image = match self.config.depth_search.and_then(|d| d.image_binning) {
            Some(b) if Some(b) != self.config.levels.last().map(|l| l.image_binning) => {
                let li = bin(xray, fov, initial.detector(), b)?;
                if let Some(m) = &li.mask {
                    check_inside_weight(m, b)?;
                }
                Some(li)
            }
            _ => None,
        };
        let p0 = *initial.world_to_camera();
        let pivot = p0.apply(&self.center);
        Ok(RefineRun {
            refiner: self,
            images,
            p0,
            pivot,
            adam: Adam::new(self.config.amsgrad),
            history: Vec::with_capacity(self.config.total_iterations()),
            iteration: 0,
            best: (f64::NEG_INFINITY, Vector6::zeros()),
            rng: self.config.sparse.map(|s| ChaCha8Rng::seed_from_u64(s.seed)),
            contrast: None,
            depth_image,
            last: None,
            done: 0,
        })
    }

    /// Checks `xray` (of `det`'s size) and its field-of-view mask as [`refine_masked`](Self::refine_masked)
    /// documents, and bins both for every level: a mask too small for some level fails before
    /// any work.
    pub(crate) fn level_images(
        &self,
        xray: &Image,
        fov: Option<&Image>,
        det: &Detector,
    ) -> Result<Vec<LevelImage>, RefineError> {
        if xray.height() != det.height() || xray.width() != det.width() {
            return Err(RefineError::SizeMismatch {
                what: "X-ray (pixels, detector height x width)",
                expected: det.num_pixels(),
                got: xray.data().len(),
            });
        }
        if xray.data().is_empty() {
            return Err(RefineError::Empty { what: "X-ray" });
        }
        match fov {
            None => {
                check_finite("X-ray", xray.data())?;
                let (std, constant) = std_of(xray.data(), None);
                if constant {
                    return Err(RefineError::Constant { what: "X-ray", std });
                }
            }
            Some(mask) => {
                if (mask.height(), mask.width()) != (xray.height(), xray.width()) {
                    return Err(RefineError::MaskSize {
                        expected: [xray.height(), xray.width()],
                        got: [mask.height(), mask.width()],
                    });
                }
                check_weights("FOV mask", mask.data())?;
                check_inside_weight(mask, 1)?;
                let (x, w) = (xray.data(), mask.data());
                if let Some(index) = (0..x.len()).find(|&i| w[i] > 0.0 && !x[i].is_finite()) {
                    return Err(RefineError::NonFinite { what: "X-ray (inside the FOV mask)", index });
                }
                let (std, constant) = std_of(x, Some(w));
                if constant {
                    return Err(RefineError::Constant { what: "X-ray inside the FOV mask", std });
                }
            }
        }
        // Every level's images first: a mask too small for some level fails before any work.
        self.config
            .levels
            .iter()
            .map(|l| {
                let li = bin(xray, fov, det, l.image_binning)?;
                if let Some(m) = &li.mask {
                    check_inside_weight(m, l.image_binning)?;
                }
                Ok(li)
            })
            .collect::<Result<Vec<_>, RefineError>>()
    }

    /// Level `li`'s X-ray, volume and mask as its similarity sees them, set up at `camera` (the
    /// pose the level starts from) about `pivot` (camera frame): the contrast matched, the
    /// outliers and the pixels beyond the scan left out, as the level's settings ask.
    pub(crate) fn level_inputs<'a>(
        &'a self,
        li: usize,
        level_image: &'a LevelImage,
        camera: &Camera,
        pivot: &Point3<f64>,
    ) -> Result<LevelInputs<'a>, RefineError> {
        let config = &self.config;
        let level = &config.levels[li];
        let marcher = RayMarcher::default().with_step_mm(level.step_mm)?;
        let volume = &self.volumes[self.level_volume[li]];
        let LevelImage { image, mask, .. } = level_image;
        let mut inputs = LevelInputs {
            image: Cow::Borrowed(image),
            volume: Cow::Borrowed(volume),
            mask: mask.as_ref().map(Cow::Borrowed),
            contrast: None,
            marcher,
        };
        if level.match_intensity {
            let bone = if level.match_bone { self.bones[self.level_volume[li]].as_ref() } else { None };
            let fit = match_contrast(&marcher, volume, bone, camera, pivot, image, mask.as_ref())?;
            inputs.contrast = Some(fit.contrast);
            inputs.image = Cow::Owned(fit.image);
            if let (Some(b), Some(k)) = (bone, fit.contrast.bone_factor) {
                inputs.volume = Cow::Owned(volume.mixed(b, (k - 1.0) as f32)?);
            }
        }
        if let Some(o) = config.outlier_rejection {
            let rejected =
                reject_outliers(&marcher, &inputs.volume, camera, pivot, &inputs.image, inputs.mask.as_deref(), o)?;
            inputs.mask = Some(Cow::Owned(rejected));
        }
        if let Some(f) = config.scan_coverage {
            let covered = within_scan(inputs.volume.scan_coverage(camera, f)?, inputs.mask.as_deref());
            inputs.mask = Some(Cow::Owned(covered));
        }
        Ok(inputs)
    }
}

impl RefineRun<'_> {
    /// The levels run so far.
    pub fn levels_done(&self) -> usize {
        self.done
    }

    /// The best similarity of the last level run (`-inf` before any): starts compare by it at
    /// the same level (the scores of different levels do not compare), also after every level,
    /// before any is finished; the depth search runs in [`finish`](Self::finish).
    pub fn best_similarity(&self) -> f64 {
        self.best.0
    }

    /// The best pose of the last level run (CT world -> camera; the start before any).
    pub fn best_pose(&self) -> Pose {
        perturb(&self.p0, &self.pivot, &self.best.1)
    }

    /// Runs the levels up to `levels` (of the schedule's; fewer than already run: nothing).
    pub fn run_levels(&mut self, levels: usize) -> Result<(), RefineError> {
        let config = &self.refiner.config;
        let levels = levels.min(config.levels.len());
        while self.done < levels {
            self.run_level(self.done)?;
            self.done += 1;
        }
        Ok(())
    }

    /// Runs the remaining levels, the depth search ([`RefineConfig::depth_search`]), then the
    /// confidence check of the pose found (one DRR there and one at each of six small moves,
    /// compared by the default [`Similarity`], global and patch NCC, on the last level's
    /// pixels): run every level first with [`run_levels`](Self::run_levels) to compare starts by
    /// [`best_similarity`](Self::best_similarity) and finish only the better, which gives the
    /// same refinement without the other's search and check.
    pub fn finish(mut self) -> Result<Refinement, RefineError> {
        let n = self.refiner.config.levels.len();
        self.run_levels(n)?;
        let RefineRun { refiner, p0, pivot, best, history, contrast, depth_image, mut rng, last, .. } = self;
        let LastLevel { image, mask, mixed, marcher, detector, workspace: mut ws } =
            last.ok_or(RefineError::InvalidParameter { what: "levels", reason: "no level was run".into() })?;
        let volume = mixed.as_ref().unwrap_or(&refiner.volumes[refiner.level_volume[n - 1]]);
        let (image, mask) = (&image, mask.as_ref());
        let found = perturb(&p0, &pivot, &best.1);
        let (pose, similarity, depth_shift_mm) = match refiner.config.depth_search {
            None => (found, best.0, None),
            Some(search) => {
                let similarity = &refiner.config.similarity;
                let (pose, score, shift) = match &depth_image {
                    // The last level's inputs, as it compared them.
                    None => {
                        if let Some(rng) = rng.as_mut() {
                            // One draw for every sample of the search, so that their scores compare.
                            ws.draw(rng, image, mask);
                        }
                        search_depth(&search, &found, &refiner.center, |pose| {
                            let camera = Camera::new(detector, *pose);
                            ws.evaluate(&marcher, volume, &camera, &pivot, image, mask, similarity, false)
                        })?
                    }
                    // The X-ray binned as the search asks, set up as the last level sets up its own.
                    Some(level_image) => {
                        let start = Camera::new(level_image.detector, found);
                        let inputs = refiner.level_inputs(n - 1, level_image, &start, &pivot)?;
                        let (d_image, d_volume, d_mask) = (&*inputs.image, &*inputs.volume, inputs.mask.as_deref());
                        let mut d_ws = LevelWorkspace::new(d_image, d_mask, refiner.config.sparse);
                        if let Some(rng) = rng.as_mut() {
                            d_ws.draw(rng, d_image, d_mask);
                        }
                        search_depth(&search, &found, &refiner.center, |pose| {
                            let camera = Camera::new(level_image.detector, *pose);
                            d_ws.evaluate(
                                &inputs.marcher,
                                d_volume,
                                &camera,
                                &pivot,
                                d_image,
                                d_mask,
                                similarity,
                                false,
                            )
                        })?
                    }
                };
                (pose, score, Some(shift))
            }
        };
        let camera = Camera::new(detector, pose);
        let check_similarity =
            ws.evaluate(&marcher, volume, &camera, &pivot, image, mask, &Similarity::default(), false)?;
        let mut moved = 0.0;
        for delta in CHECK_MOVES {
            let camera = Camera::new(detector, perturb(&pose, &pivot, &delta));
            moved += ws.evaluate(&marcher, volume, &camera, &pivot, image, mask, &Similarity::default(), false)?;
        }
        Ok(Refinement {
            pose,
            similarity,
            check_similarity,
            check_drop: check_similarity - moved / CHECK_MOVES.len() as f64,
            iterations: history.len(),
            history,
            contrast,
            depth_shift_mm,
        })
    }

    /// Runs level `li`. A run whose level returned an error is spent: it holds that level's
    /// partial state.
    fn run_level(&mut self, li: usize) -> Result<(), RefineError> {
        let RefineRun { refiner, images, p0, pivot, adam, history, iteration, best, rng, contrast, last, .. } = self;
        let (refiner, p0, pivot): (&Refiner, Pose, Point3<f64>) = (refiner, *p0, *pivot);
        let config = &refiner.config;
        let level = &config.levels[li];
        let detector = images[li].detector;
        let lr = {
            let (r, t) = (config.lr_rotation, config.lr_translation);
            Vector6::new(t, t, t, r, r, r)
        };
        // Scores of different levels are not comparable: each level restarts the search
        // for its best pose from the previous level's best.
        let mut xi = best.1;
        *best = (f64::NEG_INFINITY, xi);
        let start = Camera::new(detector, perturb(&p0, &pivot, &xi));
        let inputs = refiner.level_inputs(li, &images[li], &start, &pivot)?;
        if inputs.contrast.is_some() {
            *contrast = inputs.contrast;
        }
        let (image, volume, mask, marcher) = (&*inputs.image, &*inputs.volume, inputs.mask.as_deref(), inputs.marcher);
        // After the matching and the rejection: the workspace follows the level's mask.
        let mut ws = LevelWorkspace::new(image, mask, config.sparse);
        let mut since_best = 0usize;
        let mut newton = Newton::new();
        for n in 0..level.iterations {
            let pose = perturb(&p0, &pivot, &xi);
            let camera = Camera::new(detector, pose);
            let (score, grad_delta) = ws.score_and_gradient(
                &marcher,
                volume,
                &camera,
                &pivot,
                image,
                mask,
                &config.similarity,
                rng.as_mut(),
            )?;
            history.push(score);
            if score > best.0 + config.early_stop.map_or(0.0, |e| e.min_improvement) {
                since_best = 0;
            } else {
                since_best += 1;
            }
            if score > best.0 {
                *best = (score, xi);
            }
            if let Some(e) = config.early_stop
                && since_best >= e.patience
            {
                *iteration += 1;
                break;
            }
            // Chain the perturbation's derivatives to the log parameters.
            let l = left_jacobian(&xi);
            let grad_xi = l.transpose() * grad_delta;
            match level.step {
                LevelStep::Adam => {
                    // Minimise -similarity.
                    let factor = config.schedule.factor(*iteration);
                    xi -= adam.step(&-grad_xi, &(lr * factor));
                }
                // The last iteration's step would not be scored: its curvature is not needed.
                LevelStep::Newton if n + 1 == level.iterations => {}
                LevelStep::Newton if newton.keeps(score) => {
                    let curvature = ws.curvature(image, mask, &config.similarity)?;
                    xi = newton.step_from(xi, score, l.transpose() * curvature * l, grad_xi);
                }
                LevelStep::Newton => xi = newton.retry(),
            }
            *iteration += 1;
        }
        if li + 1 == config.levels.len() {
            let LevelInputs { image, volume, mask, marcher, .. } = inputs;
            *last = Some(LastLevel {
                image: image.into_owned(),
                mask: mask.map(Cow::into_owned),
                mixed: match volume {
                    Cow::Owned(v) => Some(v),
                    Cow::Borrowed(_) => None,
                },
                marcher,
                detector,
                workspace: ws,
            });
        }
        Ok(())
    }
}

/// The error of a bone-matching level whose refiner has no bone part.
fn no_bone_part(factors: [usize; 3]) -> RefineError {
    RefineError::InvalidParameter {
        what: "levels",
        reason: format!(
            "a level on the volume downsampled {factors:?} fits the bone contrast, but the refiner has no bone part \
             there (Refiner::with_bone_part, RefinePyramid::with_bone_part)"
        ),
    }
}

/// The left Jacobian of SE(3)'s exponential at `xi`: `exp(xi + d) = exp(J d) exp(xi)` to first
/// order, by central differences of exp and log (exact to ~1e-9, and only 12 exps per call).
pub(crate) fn left_jacobian(xi: &Vector6<f64>) -> nalgebra::Matrix6<f64> {
    let inv = RigidTransform::exp(xi).inverse();
    let h = 1e-6;
    let mut j = nalgebra::Matrix6::zeros();
    for a in 0..6 {
        let mut d = Vector6::zeros();
        d[a] = h;
        let plus = inv.then(&RigidTransform::exp(&(xi + d))).log();
        let minus = inv.then(&RigidTransform::exp(&(xi - d))).log();
        j.set_column(a, &((plus - minus) / (2.0 * h)));
    }
    j
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn left_jacobian_is_first_order_exact() {
        let xi = Vector6::new(3.0, -8.0, 12.0, 0.05, -0.08, 0.03);
        let d = Vector6::new(0.01, 0.02, -0.01, 1e-4, 2e-4, -1e-4);
        let j = left_jacobian(&xi);
        let lhs = RigidTransform::exp(&(xi + d));
        let rhs = RigidTransform::exp(&xi).then(&RigidTransform::exp(&(j * d))).inverse();
        let err = lhs.then(&rhs).log().norm();
        assert!(err < 1e-6, "{err}");
        // Not the identity away from 0: the test would pass vacuously otherwise.
        assert!((j - nalgebra::Matrix6::identity()).norm() > 1.0);
    }
}
