//! The refiner: Adam on the se(3) log parameters of a pose perturbation, maximising the image
//! similarity between DRRs and the X-ray, over a coarse-to-fine schedule of resolutions.

use std::borrow::Cow;

use nalgebra::{Point3, Vector6};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayemb_drr::Volume;
use rayemb_geom::{Camera, Detector, Pose, RigidTransform};
use rayemb_image::Image;

use crate::adam::{Adam, StepLr};
use crate::error::{RefineError, check_finite, check_weights};
use crate::intensity::{FittedContrast, ResponseCurve};
use crate::ncc::{Similarity, SimilarityWorkspace, global_ncc, global_ncc_drawn, std_of};
use crate::ray_march::{MarchVolume, RayMarcher, perturb, pose_gradient};

/// One resolution of the coarse-to-fine schedule.
///
/// ```
/// use rayemb_refine::Level;
/// let l = Level::new(2, [2, 2, 1], 1.5, 40)?;
/// assert_eq!((l.image_binning, l.iterations), (2, 40));
/// assert!(Level::new(0, [1, 1, 1], 1.0, 10).is_err());
/// # Ok::<(), rayemb_refine::RefineError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Level {
    /// The X-ray is averaged over `b x b` pixel blocks and the DRR rendered on the matching
    /// coarser detector (1: the X-ray's own resolution).
    pub image_binning: usize,
    /// The volume is block-averaged by these factors per axis ([`Volume::downsample`]).
    pub volume_downsample: [usize; 3],
    /// Ray-marching step (mm).
    pub step_mm: f64,
    /// At most this many iterations (early stopping may end the level sooner).
    pub iterations: usize,
    /// Whether the level first maps the X-ray's intensities onto the DRR at the pose it starts
    /// from ([`ResponseCurve`]), so that an unknown intensity curve of the X-ray does not bias the
    /// pose; see [`with_intensity_matching`](Self::with_intensity_matching). Default `false`.
    #[serde(default)]
    pub match_intensity: bool,
    /// Whether the intensity matching also fits the X-ray's bone contrast: a factor on the
    /// volume's bone part ([`ResponseCurve::fit_with_bone`]), the level then integrating the
    /// volume with its bone reweighted; see [`with_bone_matching`](Self::with_bone_matching).
    /// Needs [`match_intensity`](Self::match_intensity) and a refiner that has the bone part.
    /// Default `false`.
    #[serde(default)]
    pub match_bone: bool,
}

impl Level {
    /// A level; binning and factors >= 1, a finite step > 0.
    ///
    /// ```
    /// assert!(rayemb_refine::Level::new(1, [1, 0, 1], 1.0, 5).is_err());
    /// ```
    pub fn new(
        image_binning: usize,
        volume_downsample: [usize; 3],
        step_mm: f64,
        iterations: usize,
    ) -> Result<Self, RefineError> {
        let l =
            Self { image_binning, volume_downsample, step_mm, iterations, match_intensity: false, match_bone: false };
        l.validate()?;
        Ok(l)
    }

    /// Sets [`match_intensity`](Self::match_intensity): before its first iteration the level
    /// renders the DRR at its starting pose and replaces its X-ray by the power law of the
    /// min-max scaled X-ray that correlates best with that DRR ([`ResponseCurve`], fitted inside
    /// the field of view). Meant for fine levels, whose start is already close.
    ///
    /// ```
    /// let l = rayemb_refine::Level::new(2, [2, 2, 1], 1.25, 15)?.with_intensity_matching(true);
    /// assert!(l.match_intensity);
    /// # Ok::<(), rayemb_refine::RefineError>(())
    /// ```
    pub fn with_intensity_matching(mut self, match_intensity: bool) -> Self {
        self.match_intensity = match_intensity;
        self
    }

    /// Sets [`match_bone`](Self::match_bone) (and with it
    /// [`match_intensity`](Self::match_intensity), which it is part of): the level fits the
    /// X-ray's bone contrast together with its response curve, as a factor `k` on the bone part
    /// of the volume ([`rayemb_drr::HuConversion::bone_part`]), and refines against the volume
    /// with its bone part times `k`. A C-arm's beam energy, filtration and scatter change how
    /// much darker bone is than soft tissue, which a single conversion of the CT cannot know;
    /// like a response curve, a wrong contrast moves the similarity's optimum along the rays.
    /// The refiner needs the bone part: [`Refiner::with_bone_part`], or a [`RefinePyramid`]
    /// with [`RefinePyramid::with_bone_part`].
    ///
    /// ```
    /// let l = rayemb_refine::Level::new(2, [2, 2, 1], 1.25, 15)?.with_bone_matching(true);
    /// assert!(l.match_bone && l.match_intensity);
    /// # Ok::<(), rayemb_refine::RefineError>(())
    /// ```
    pub fn with_bone_matching(mut self, match_bone: bool) -> Self {
        self.match_bone = match_bone;
        self.match_intensity |= match_bone;
        self
    }

    fn validate(&self) -> Result<(), RefineError> {
        if self.image_binning == 0 || self.volume_downsample.contains(&0) {
            return Err(RefineError::InvalidParameter {
                what: "level",
                reason: format!("{self:?}: factors must be >= 1"),
            });
        }
        if self.match_bone && !self.match_intensity {
            return Err(RefineError::InvalidParameter {
                what: "level",
                reason: format!("{self:?}: bone matching is part of intensity matching, which is off"),
            });
        }
        RayMarcher::default().with_step_mm(self.step_mm)?;
        Ok(())
    }
}

/// A level of the built-in schedules (valid by construction, so no [`Level::new`] check), without
/// intensity matching.
const fn level(image_binning: usize, volume_downsample: [usize; 3], step_mm: f64, iterations: usize) -> Level {
    Level { image_binning, volume_downsample, step_mm, iterations, match_intensity: false, match_bone: false }
}

/// When a level stops early: after `patience` iterations without the best score improving by
/// more than `min_improvement`.
///
/// ```
/// let e = rayemb_refine::EarlyStop::default();
/// assert_eq!((e.patience, e.min_improvement), (15, 1e-5));
/// ```
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EarlyStop {
    /// Iterations without improvement before the level ends.
    pub patience: usize,
    /// The smallest gain in similarity that counts as an improvement.
    pub min_improvement: f64,
}

impl Default for EarlyStop {
    fn default() -> Self {
        Self { patience: 15, min_improvement: 1e-5 }
    }
}

/// Sparse rendering: each iteration renders a fresh seeded random `fraction` of the pixels and
/// scores them by global NCC (patch terms need whole neighbourhoods, so they are dropped). With
/// a field-of-view mask ([`Refiner::refine_masked`]) only pixels of weight > 0 are drawn (the
/// fraction is of those) and their weights enter the NCC.
///
/// ```
/// let s = rayemb_refine::Sparse { fraction: 0.25, seed: 7 };
/// assert_eq!(s.fraction, 0.25);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Sparse {
    /// The fraction of pixels rendered per iteration, in (0, 1].
    pub fraction: f64,
    /// Seed of the pixel draws.
    pub seed: u64,
}

/// The distinct volume factors of `levels`, in their order.
fn distinct_factors<'a>(levels: impl IntoIterator<Item = &'a Level>) -> Vec<[usize; 3]> {
    let mut out: Vec<[usize; 3]> = Vec::new();
    for l in levels {
        if !out.contains(&l.volume_downsample) {
            out.push(l.volume_downsample);
        }
    }
    out
}

/// Whether block-averaging by `g` and then by a whole factor per axis gives block-averaging by `f`.
fn divides(g: [usize; 3], f: [usize; 3]) -> bool {
    (0..3).all(|a| f[a].is_multiple_of(g[a]))
}

/// Settings of the refiner. The defaults are the paper's optimiser: Adam with AMSGrad at
/// learning rates 7e-3 (rotation, rad) and 7 (translation, mm), StepLR(25, 0.9), 100 iterations,
/// multi-scale NCC (0.5 global + 0.5 patch), keeping the best-scoring pose, plus what makes it fast:
/// a coarse-to-fine schedule (40 iterations at an eighth of the X-ray's resolution on an
/// 8 x 8 x 4 block-averaged volume with 5 mm steps, then 60 at a quarter on 4 x 4 x 2 with
/// 2.5 mm steps: 32 and 64 pixels for a 256-pixel X-ray) and early stopping. Each finer level
/// costs about 4 times more per iteration than the last; the presets below add them where the
/// error they take out is worth it (docs/refinement.md in the repository has the measurements).
///
/// ```
/// use rayemb_refine::RefineConfig;
/// let c = RefineConfig::default();
/// assert_eq!(c.total_iterations(), 100);
/// assert_eq!(c.learning_rates(), (7e-3, 7.0));
/// assert_eq!(RefineConfig::diffdrr_only().total_iterations(), 150);
/// ```
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[non_exhaustive]
pub struct RefineConfig {
    levels: Vec<Level>,
    similarity: Similarity,
    lr_rotation: f64,
    lr_translation: f64,
    schedule: StepLr,
    amsgrad: bool,
    early_stop: Option<EarlyStop>,
    sparse: Option<Sparse>,
    /// See [`DepthSearch`]; `None` (the default) ends at the last level's best pose.
    #[serde(default)]
    depth_search: Option<DepthSearch>,
    /// See [`OutlierRejection`]; `None` (the default) compares every pixel in the field of view.
    #[serde(default)]
    outlier_rejection: Option<OutlierRejection>,
    /// See [`with_scan_coverage`](Self::with_scan_coverage); `None` (the default) compares
    /// every pixel in the field of view.
    #[serde(default)]
    scan_coverage: Option<f64>,
}

/// Pixels the CT cannot explain left out of the similarity: at the start of each level, the
/// X-ray and the DRR at the level's starting pose are standardised inside the field of view
/// (median and median absolute deviation) and the pixels whose difference lies more than `k_sigma` robust standard deviations (1.4826
/// times the median absolute deviation) from the median difference, with their neighbours
/// within `dilate_px`, are masked out for that level. Steel (K-wires, screws, plates), cables,
/// contrast and anything else in the X-ray but not in the CT is such a pixel; the anatomy, even
/// a few millimetres misaligned, is not.
///
/// ```
/// let o = rayemb_refine::OutlierRejection::default();
/// assert_eq!((o.k_sigma, o.dilate_px), (3.5, 1));
/// ```
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OutlierRejection {
    /// The threshold, in robust standard deviations of the difference.
    pub k_sigma: f64,
    /// How far (px, at the level's resolution) a rejected pixel takes its neighbours with it.
    pub dilate_px: usize,
}

impl Default for OutlierRejection {
    fn default() -> Self {
        OutlierRejection { k_sigma: 3.5, dilate_px: 1 }
    }
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self {
            levels: vec![level(8, [8, 8, 4], 5.0, 40), level(4, [4, 4, 2], 2.5, 60)],
            similarity: Similarity::default(),
            lr_rotation: 7e-3,
            lr_translation: 7.0,
            schedule: StepLr::default(),
            amsgrad: true,
            early_stop: Some(EarlyStop::default()),
            sparse: None,
            depth_search: None,
            outlier_rejection: None,
            scan_coverage: None,
        }
    }
}

/// A last search along the viewing direction: after the last level, the similarity at its best
/// pose moved along the ray from the source through the CT's centre by every multiple of
/// `step_mm` within `half_range_mm`, the vertex of the parabola through the best sample and
/// its neighbours scored too, the best of them kept.
///
/// A registration's remaining error is almost all depth: moving the CT along the beam changes
/// the DRR only by a slight magnification (1 mm at 850 mm from the source scales it by 0.12 %),
/// so the similarity is flat there and the optimiser's last iterates, steps of millimetres
/// that keep the best-scoring one, end wherever along the valley the best sample fell.
///
/// ```
/// let d = rayemb_refine::DepthSearch::default();
/// assert_eq!((d.half_range_mm, d.step_mm), (3.0, 0.5));
/// ```
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DepthSearch {
    /// How far each way along the ray (mm).
    pub half_range_mm: f64,
    /// The spacing of the samples (mm).
    pub step_mm: f64,
}

impl Default for DepthSearch {
    fn default() -> Self {
        Self { half_range_mm: 3.0, step_mm: 0.5 }
    }
}

impl RefineConfig {
    /// The default schedule with a third, finer level: the X-ray binned 2 x 2, the volume
    /// block-averaged 2 x 2 x 1, 1.25 mm steps, 15 iterations; `rayemb::Registration` uses it
    /// by default. The third level is what brings views whose anatomy partly leaves the field
    /// of view to the right pose after a PnP start; 15 iterations because it starts at the
    /// previous level's best pose, and twice as many registered no better.
    ///
    /// It leaves the pixels beyond the CT's scanned range out
    /// ([`with_scan_coverage`](Self::with_scan_coverage)`(Some(1.0))`): where a C-arm shows the
    /// body continuing there it would pull the pose, and where the X-ray shows air there (a
    /// DRR benchmark) the scan's cut ends mislead the similarity too.
    ///
    /// Its similarity is [`Similarity::with_gradient`]: on an X-ray made by physics (scatter,
    /// a polychromatic beam) the whole-image NCC with a DRR is biased by a smooth background
    /// the DRR lacks, which gradient NCC ignores; on DRR benchmarks it changes little.
    ///
    /// ```
    /// let c = rayemb_refine::RefineConfig::precise();
    /// assert_eq!(c.levels().len(), 3);
    /// assert_eq!((c.levels()[2].image_binning, c.levels()[2].iterations), (2, 15));
    /// assert_eq!(&c.levels()[..2], rayemb_refine::RefineConfig::default().levels());
    /// assert_eq!(c.scan_coverage(), Some(1.0));
    /// assert_eq!(c.similarity().weights(), [0.25, 0.5, 0.25]);
    /// ```
    pub fn precise() -> Self {
        let mut c = Self::default();
        c.levels.push(level(2, [2, 2, 1], 1.25, 15));
        c.scan_coverage = Some(1.0);
        c.similarity = Similarity::with_gradient();
        c
    }

    /// [`precise`](Self::precise) with a fourth level at the resolution of the image it is
    /// given (`rayemb::Registration`'s working image): no binning, the full CT, 0.625 mm
    /// steps, 15 iterations. A registration's remaining error is mostly
    /// along the rays (depth), where a DRR changes only by a slight magnification, so it is
    /// the finest pixels that resolve it; the level costs several times the rest of the
    /// refinement. Smaller learning rates at the finer levels, with or without restarting Adam
    /// there, did no better.
    ///
    /// ```
    /// use rayemb_refine::RefineConfig;
    /// let c = RefineConfig::full_resolution();
    /// assert_eq!(&c.levels()[..3], RefineConfig::precise().levels());
    /// let last = c.levels()[3];
    /// assert_eq!((last.image_binning, last.volume_downsample, last.iterations), (1, [1, 1, 1], 15));
    /// ```
    pub fn full_resolution() -> Self {
        let mut c = Self::precise();
        c.levels.push(level(1, [1, 1, 1], 0.625, 15));
        c
    }

    /// [`precise`](Self::precise) with a fourth level like its third (the X-ray binned 2 x 2,
    /// the volume 2 x 2 x 1, 1.25 mm steps, 15 iterations) that first straightens the X-ray's
    /// intensities onto the DRR at the third level's pose ([`Level::with_intensity_matching`],
    /// [`ResponseCurve`]). A registration's remaining error is mostly depth, and an X-ray
    /// whose grey levels went through a response curve moves the similarity's optimum along
    /// the rays. On the DRR benchmarks it mends the views such a curve had pushed far off and
    /// adds a little depth error to those it had not (each start of a registration gets the
    /// level); those benchmarks' X-rays were curved by exactly such a power law, so what it
    /// gains there is an upper bound for a C-arm whose response is another curve.
    ///
    /// ```
    /// let c = rayemb_refine::RefineConfig::intensity_matched();
    /// let levels = c.levels();
    /// assert_eq!(&levels[..3], rayemb_refine::RefineConfig::precise().levels());
    /// assert_eq!(levels[3], levels[2].with_intensity_matching(true));
    /// ```
    pub fn intensity_matched() -> Self {
        let mut c = Self::precise();
        let last = c.levels[c.levels.len() - 1];
        c.levels.push(last.with_intensity_matching(true));
        c
    }

    /// [`full_resolution`](Self::full_resolution) whose fourth level, at the working
    /// resolution on the full CT, first fits the X-ray's contrast at the third level's pose: its
    /// response curve and its bone contrast ([`Level::with_bone_matching`]); the refiner needs
    /// the volume's bone part ([`Refiner::with_bone_part`]). The bone contrast and the response
    /// curve both move the similarity's optimum along the rays, and only the finest pixels
    /// resolve depth: fitted on a level binned 2 x 2 instead, the same fit registered no better
    /// than the curve alone. It is the most accurate preset on the DRR benchmarks and the
    /// slowest (the full-resolution level runs once for each start); their X-rays were rendered
    /// with exactly this model of contrast (a bone multiplier and a power law), so the gain is
    /// an upper bound for a real C-arm.
    ///
    /// ```
    /// use rayemb_drr::Phantom;
    /// use rayemb_refine::{RefineConfig, Refiner};
    /// let c = RefineConfig::contrast_matched();
    /// let full = RefineConfig::full_resolution();
    /// assert_eq!(&c.levels()[..3], &full.levels()[..3]);
    /// assert_eq!(c.levels()[3], full.levels()[3].with_bone_matching(true));
    /// let mu = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
    /// assert!(Refiner::new(&mu, c).is_err()); // no bone part
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn contrast_matched() -> Self {
        let mut c = Self::full_resolution();
        let last = c.levels.len() - 1;
        c.levels[last] = c.levels[last].with_bone_matching(true);
        c
    }

    /// The distinct volume block-averaging factors of the levels that fit the bone contrast
    /// ([`Level::match_bone`]): the bone parts a [`RefinePyramid`] for this schedule holds.
    ///
    /// ```
    /// let c = rayemb_refine::RefineConfig::contrast_matched();
    /// assert_eq!(c.bone_factors(), vec![[1, 1, 1]]);
    /// assert!(rayemb_refine::RefineConfig::precise().bone_factors().is_empty());
    /// ```
    pub fn bone_factors(&self) -> Vec<[usize; 3]> {
        distinct_factors(self.levels.iter().filter(|l| l.match_bone))
    }

    /// The paper's "DiffDRR-only" baseline: the same optimiser run for 150 iterations (the
    /// default schedule's levels stretched by 1.5), meant to start from a standard AP pose
    /// rather than from a landmark-based estimate.
    ///
    /// ```
    /// let c = rayemb_refine::RefineConfig::diffdrr_only();
    /// assert_eq!(c.levels()[0].iterations, 60);
    /// ```
    pub fn diffdrr_only() -> Self {
        let mut c = Self::default();
        for l in &mut c.levels {
            l.iterations = l.iterations * 3 / 2;
        }
        c
    }

    /// The distinct volume block-averaging factors of the levels, coarse to fine as the levels
    /// come: the volumes a [`RefinePyramid`] for this schedule holds.
    ///
    /// ```
    /// let c = rayemb_refine::RefineConfig::precise();
    /// assert_eq!(c.volume_factors(), vec![[8, 8, 4], [4, 4, 2], [2, 2, 1]]);
    /// ```
    pub fn volume_factors(&self) -> Vec<[usize; 3]> {
        distinct_factors(&self.levels)
    }

    /// Sets the coarse-to-fine schedule (at least one level, each valid).
    ///
    /// ```
    /// use rayemb_refine::{Level, RefineConfig};
    /// assert!(RefineConfig::default().with_levels(vec![]).is_err());
    /// let one = RefineConfig::default().with_levels(vec![Level::new(1, [1, 1, 1], 1.0, 100)?])?;
    /// assert_eq!(one.levels().len(), 1);
    /// # Ok::<(), rayemb_refine::RefineError>(())
    /// ```
    pub fn with_levels(mut self, levels: Vec<Level>) -> Result<Self, RefineError> {
        if levels.is_empty() {
            return Err(RefineError::InvalidParameter { what: "levels", reason: "no level".into() });
        }
        for l in &levels {
            l.validate()?;
        }
        self.levels = levels;
        Ok(self)
    }

    /// Sets the similarity.
    ///
    /// ```
    /// use rayemb_refine::{RefineConfig, Similarity};
    /// let c = RefineConfig::default().with_similarity(Similarity::default().with_weights(1.0, 0.0, 0.0)?);
    /// assert_eq!(c.similarity().weights()[0], 1.0);
    /// # Ok::<(), rayemb_refine::RefineError>(())
    /// ```
    pub fn with_similarity(mut self, similarity: Similarity) -> Self {
        self.similarity = similarity;
        self
    }

    /// Sets the base learning rates: rotation (rad) and translation (mm), finite and > 0.
    ///
    /// ```
    /// assert!(rayemb_refine::RefineConfig::default().with_learning_rates(0.0, 1.0).is_err());
    /// ```
    pub fn with_learning_rates(mut self, rotation: f64, translation: f64) -> Result<Self, RefineError> {
        if [rotation, translation].iter().any(|v| !v.is_finite() || *v <= 0.0) {
            return Err(RefineError::InvalidParameter {
                what: "learning rates",
                reason: format!("rotation {rotation}, translation {translation}"),
            });
        }
        (self.lr_rotation, self.lr_translation) = (rotation, translation);
        Ok(self)
    }

    /// Sets the learning-rate schedule (`gamma` finite and > 0).
    ///
    /// ```
    /// use rayemb_refine::{RefineConfig, StepLr};
    /// assert!(RefineConfig::default().with_schedule(StepLr { step_size: 10, gamma: -1.0 }).is_err());
    /// ```
    pub fn with_schedule(mut self, schedule: StepLr) -> Result<Self, RefineError> {
        if !schedule.gamma.is_finite() || schedule.gamma <= 0.0 {
            return Err(RefineError::InvalidParameter { what: "StepLR gamma", reason: format!("{}", schedule.gamma) });
        }
        self.schedule = schedule;
        Ok(self)
    }

    /// AMSGrad on or off.
    ///
    /// ```
    /// assert!(!rayemb_refine::RefineConfig::default().with_amsgrad(false).amsgrad());
    /// ```
    pub fn with_amsgrad(mut self, amsgrad: bool) -> Self {
        self.amsgrad = amsgrad;
        self
    }

    /// Early stopping (`None`: run every level's iterations).
    ///
    /// ```
    /// assert!(rayemb_refine::RefineConfig::default().with_early_stop(None).early_stop().is_none());
    /// ```
    pub fn with_early_stop(mut self, early_stop: Option<EarlyStop>) -> Self {
        self.early_stop = early_stop;
        self
    }

    /// Sparse rendering (`None`: dense). The fraction must be in (0, 1].
    ///
    /// ```
    /// use rayemb_refine::{RefineConfig, Sparse};
    /// assert!(RefineConfig::default().with_sparse(Some(Sparse { fraction: 0.0, seed: 1 })).is_err());
    /// ```
    pub fn with_sparse(mut self, sparse: Option<Sparse>) -> Result<Self, RefineError> {
        if let Some(s) = sparse
            && !(s.fraction > 0.0 && s.fraction <= 1.0)
        {
            return Err(RefineError::InvalidParameter { what: "sparse fraction", reason: format!("{}", s.fraction) });
        }
        self.sparse = sparse;
        Ok(self)
    }

    /// Sets the [`DepthSearch`] after the last level (`None`: none). Errors on a step or range
    /// that is not finite and positive, or more than 100 samples.
    ///
    /// ```
    /// use rayemb_refine::{DepthSearch, RefineConfig};
    /// let c = RefineConfig::precise().with_depth_search(Some(DepthSearch::default()))?;
    /// assert_eq!(c.depth_search(), Some(DepthSearch::default()));
    /// assert!(RefineConfig::precise().with_depth_search(Some(DepthSearch { half_range_mm: 3.0, step_mm: 0.0 })).is_err());
    /// # Ok::<(), rayemb_refine::RefineError>(())
    /// ```
    pub fn with_depth_search(mut self, depth_search: Option<DepthSearch>) -> Result<Self, RefineError> {
        if let Some(d) = depth_search {
            let ok = d.step_mm.is_finite()
                && d.step_mm > 0.0
                && d.half_range_mm.is_finite()
                && d.half_range_mm > 0.0
                && d.half_range_mm / d.step_mm <= 50.0;
            if !ok {
                return Err(RefineError::InvalidParameter { what: "depth search", reason: format!("{d:?}") });
            }
        }
        self.depth_search = depth_search;
        Ok(self)
    }

    /// The [`DepthSearch`] after the last level, if any.
    ///
    /// ```
    /// assert!(rayemb_refine::RefineConfig::default().depth_search().is_none());
    /// ```
    pub fn depth_search(&self) -> Option<DepthSearch> {
        self.depth_search
    }

    /// Sets [`OutlierRejection`] (default `None`). Errors: a threshold that is not finite and
    /// positive.
    ///
    /// ```
    /// use rayemb_refine::{OutlierRejection, RefineConfig};
    /// let c = RefineConfig::precise().with_outlier_rejection(Some(OutlierRejection::default()))?;
    /// assert!(c.outlier_rejection().is_some());
    /// # Ok::<(), rayemb_refine::RefineError>(())
    /// ```
    pub fn with_outlier_rejection(mut self, rejection: Option<OutlierRejection>) -> Result<Self, RefineError> {
        if let Some(o) = rejection
            && !(o.k_sigma.is_finite() && o.k_sigma > 0.0)
        {
            return Err(RefineError::InvalidParameter {
                what: "outlier rejection",
                reason: format!("threshold {} must be finite and positive", o.k_sigma),
            });
        }
        self.outlier_rejection = rejection;
        Ok(self)
    }

    /// Leaves out of each level's similarity the pixels whose rays the CT's scanned range does
    /// not cover at the level's starting pose ([`MarchVolume::scan_coverage`] with
    /// `min_fraction`; 1 leaves out every ray that meets an end face): there a C-arm shows the
    /// body continuing beyond the scan while the DRR shows air. A coverage that would leave
    /// fewer than a quarter of the field keeps the field as it was. `None` (the default; not
    /// [`precise`](Self::precise)'s) keeps every pixel. Errors: a fraction outside `[0, 1]`.
    ///
    /// ```
    /// let c = rayemb_refine::RefineConfig::default().with_scan_coverage(Some(1.0))?;
    /// assert_eq!(c.scan_coverage(), Some(1.0));
    /// assert!(rayemb_refine::RefineConfig::default().with_scan_coverage(Some(1.5)).is_err());
    /// # Ok::<(), rayemb_refine::RefineError>(())
    /// ```
    pub fn with_scan_coverage(mut self, min_fraction: Option<f64>) -> Result<Self, RefineError> {
        if let Some(f) = min_fraction
            && !(0.0..=1.0).contains(&f)
        {
            return Err(RefineError::InvalidParameter {
                what: "scan coverage fraction",
                reason: format!("{f} is not in [0, 1]"),
            });
        }
        self.scan_coverage = min_fraction;
        Ok(self)
    }

    /// The scan coverage's fraction, if the pixels beyond the scan are left out.
    pub fn scan_coverage(&self) -> Option<f64> {
        self.scan_coverage
    }

    /// The outlier rejection, if any.
    pub fn outlier_rejection(&self) -> Option<OutlierRejection> {
        self.outlier_rejection
    }

    /// The schedule.
    ///
    /// ```
    /// assert_eq!(rayemb_refine::RefineConfig::default().levels().len(), 2);
    /// ```
    pub fn levels(&self) -> &[Level] {
        &self.levels
    }

    /// The similarity.
    ///
    /// ```
    /// assert_eq!(rayemb_refine::RefineConfig::default().similarity().weights(), [0.5, 0.5, 0.0]);
    /// ```
    pub fn similarity(&self) -> &Similarity {
        &self.similarity
    }

    /// `(rotation, translation)` base learning rates.
    ///
    /// ```
    /// assert_eq!(rayemb_refine::RefineConfig::default().learning_rates().1, 7.0);
    /// ```
    pub fn learning_rates(&self) -> (f64, f64) {
        (self.lr_rotation, self.lr_translation)
    }

    /// The learning-rate schedule.
    ///
    /// ```
    /// assert_eq!(rayemb_refine::RefineConfig::default().schedule().step_size, 25);
    /// ```
    pub fn schedule(&self) -> StepLr {
        self.schedule
    }

    /// Whether AMSGrad is on.
    ///
    /// ```
    /// assert!(rayemb_refine::RefineConfig::default().amsgrad());
    /// ```
    pub fn amsgrad(&self) -> bool {
        self.amsgrad
    }

    /// Early stopping.
    ///
    /// ```
    /// assert!(rayemb_refine::RefineConfig::default().early_stop().is_some());
    /// ```
    pub fn early_stop(&self) -> Option<EarlyStop> {
        self.early_stop
    }

    /// Sparse rendering.
    ///
    /// ```
    /// assert!(rayemb_refine::RefineConfig::default().sparse().is_none());
    /// ```
    pub fn sparse(&self) -> Option<Sparse> {
        self.sparse
    }

    /// The sum of the levels' iteration budgets.
    ///
    /// ```
    /// assert_eq!(rayemb_refine::RefineConfig::default().total_iterations(), 100);
    /// ```
    pub fn total_iterations(&self) -> usize {
        self.levels.iter().map(|l| l.iterations).sum()
    }
}

/// What a refinement found.
///
/// ```
/// # use rayemb_drr::{Phantom, Renderer, Siddon};
/// # use rayemb_geom::{CArmPose, Camera, Detector};
/// # use rayemb_refine::{Level, RefineConfig, Refiner};
/// # let mu = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
/// # let cam = Camera::new(Detector::square(32, 300.0, 1020.0)?, CArmPose::ap(850.0, mu.center()).world_to_camera());
/// # let xray = Siddon::default().render(&mu, &cam)?;
/// # let config = RefineConfig::default().with_levels(vec![Level::new(1, [1, 1, 1], 2.0, 3)?])?;
/// let r = Refiner::new(&mu, config)?.refine(&xray, &cam)?;
/// assert!(r.iterations <= 3 && r.similarity > 0.9 && r.history.len() == r.iterations);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Refinement {
    /// The best-scoring pose of the last level (CT world -> camera).
    pub pose: Pose,
    /// Its similarity at the last level's resolution.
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
    pub contrast: Option<FittedContrast>,
    /// How far the [`DepthSearch`] moved the last level's best pose along the ray through the
    /// CT's centre (mm, positive away from the source); `None` without a search.
    pub depth_shift_mm: Option<f64>,
}

/// The moves of [`Refinement::check_drop`] (`(v, w)` about the pivot, camera frame: mm, rad).
const CHECK_MOVES: [Vector6<f64>; 6] = {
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

/// The least weight a field-of-view mask must keep at every level (the sum of its binned
/// weights, in that level's pixels).
const MIN_INSIDE_PIXELS: f64 = 16.0;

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
    fn derived(&self, factors: [usize; 3]) -> Result<Cow<'_, Volume<f32>>, RefineError> {
        derive(&self.levels, factors, "volume")
    }
}

/// The volume of `factors` from `held`: the held one, or one block-averaged from the coarsest
/// held level whose factors divide them.
fn derive<'a>(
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
/// let config = RefineConfig::default().with_levels(vec![Level::new(1, [1, 1, 1], 2.0, 60)?])?.with_learning_rates(7e-3, 1.0)?;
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
    /// assert_eq!(r.config().levels().len(), 4);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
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
        Self::build(config, pyramid.center, |f, bone| {
            if !bone {
                return Ok((MarchVolume::new(&*pyramid.derived(f)?)?, None));
            }
            if !pyramid.provides_bone(f) {
                return Err(no_bone_part(f));
            }
            let (v, b) = MarchVolume::pair(&*pyramid.derived(f)?, &*derive(&pyramid.bone, f, "bone part")?)?;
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
        let bone_factors = config.bone_factors();
        let mut factors: Vec<[usize; 3]> = Vec::new();
        let mut volumes = Vec::new();
        let mut bones = Vec::new();
        let mut level_volume = Vec::new();
        for l in &config.levels {
            l.validate()?;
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
    /// let config = RefineConfig::default().with_levels(vec![Level::new(1, [1, 1, 1], 2.0, 60)?])?.with_learning_rates(7e-3, 1.0)?;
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
    searched: Option<(Pose, f64, f64)>,
    check: f64,
    check_drop: f64,
    /// The levels run so far.
    done: usize,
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
    /// let config = RefineConfig::default().with_levels(levels)?.with_learning_rates(7e-3, 1.0)?;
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
        let det = *initial.detector();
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
        let images = self
            .config
            .levels
            .iter()
            .map(|l| {
                let li = bin(xray, fov, &det, l.image_binning)?;
                if let Some(m) = &li.mask {
                    check_inside_weight(m, l.image_binning)?;
                }
                Ok(li)
            })
            .collect::<Result<Vec<_>, RefineError>>()?;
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
            searched: None,
            check: f64::NEG_INFINITY,
            check_drop: 0.0,
            done: 0,
        })
    }
}

impl RefineRun<'_> {
    /// The levels run so far.
    pub fn levels_done(&self) -> usize {
        self.done
    }

    /// The best similarity of the last level run (`-inf` before any): starts compare by it at
    /// the same level (the scores of different levels do not compare).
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

    /// Runs the remaining levels, the last one's depth search and the confidence check.
    pub fn finish(mut self) -> Result<Refinement, RefineError> {
        let n = self.refiner.config.levels.len();
        self.run_levels(n)?;
        let RefineRun { p0, pivot, best, searched, history, check, check_drop, contrast, .. } = self;
        let (pose, similarity, depth_shift_mm) = match searched {
            Some((pose, score, shift)) => (pose, score, Some(shift)),
            None => (perturb(&p0, &pivot, &best.1), best.0, None),
        };
        Ok(Refinement {
            pose,
            similarity,
            check_similarity: check,
            check_drop,
            iterations: history.len(),
            history,
            contrast,
            depth_shift_mm,
        })
    }

    /// Runs level `li`. A run whose level returned an error is spent: it holds that level's
    /// partial state.
    fn run_level(&mut self, li: usize) -> Result<(), RefineError> {
        let RefineRun {
            refiner,
            images,
            p0,
            pivot,
            adam,
            history,
            iteration,
            best,
            rng,
            contrast,
            searched,
            check,
            check_drop,
            ..
        } = self;
        let (refiner, p0, pivot): (&Refiner, Pose, Point3<f64>) = (refiner, *p0, *pivot);
        let config = &refiner.config;
        let level = &config.levels[li];
        let LevelImage { image, mask, detector } = &images[li];
        let lr = {
            let (r, t) = (config.lr_rotation, config.lr_translation);
            Vector6::new(t, t, t, r, r, r)
        };
        let (mask, detector) = (mask.as_ref(), *detector);
        let marcher = RayMarcher::default().with_step_mm(level.step_mm)?;
        let volume = &refiner.volumes[refiner.level_volume[li]];
        // Scores of different levels are not comparable: each level restarts the search
        // for its best pose from the previous level's best.
        let mut xi = best.1;
        *best = (f64::NEG_INFINITY, xi);
        let (matched, mixed);
        let (image, volume) = if level.match_intensity {
            let camera = Camera::new(detector, perturb(&p0, &pivot, &xi));
            let bone = if level.match_bone { refiner.bones[refiner.level_volume[li]].as_ref() } else { None };
            let fit = match_contrast(&marcher, volume, bone, &camera, &pivot, image, mask)?;
            *contrast = Some(fit.contrast);
            matched = fit.image;
            match (bone, fit.contrast.bone_factor) {
                (Some(b), Some(k)) => {
                    mixed = volume.mixed(b, (k - 1.0) as f32)?;
                    (&matched, &mixed)
                }
                _ => (&matched, volume),
            }
        } else {
            (image, volume)
        };
        let rejected;
        let mask = match config.outlier_rejection {
            None => mask,
            Some(o) => {
                let camera = Camera::new(detector, perturb(&p0, &pivot, &xi));
                rejected = reject_outliers(&marcher, volume, &camera, &pivot, image, mask, o)?;
                Some(&rejected)
            }
        };
        let covered;
        let mask = match config.scan_coverage {
            None => mask,
            Some(f) => {
                let camera = Camera::new(detector, perturb(&p0, &pivot, &xi));
                covered = within_scan(volume.scan_coverage(&camera, f)?, mask);
                Some(&covered)
            }
        };
        // After the matching and the rejection: the workspace follows the level's mask.
        let mut ws = LevelWorkspace::new(image, mask, config.sparse);
        let mut since_best = 0usize;
        for _ in 0..level.iterations {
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
            // Minimise -similarity; chain the perturbation gradient to the log parameters.
            let grad_xi = left_jacobian(&xi).transpose() * grad_delta;
            let factor = config.schedule.factor(*iteration);
            xi -= adam.step(&-grad_xi, &(lr * factor));
            *iteration += 1;
        }
        if li + 1 == config.levels.len()
            && let Some(search) = config.depth_search
        {
            if let Some(rng) = rng.as_mut() {
                // One draw for every sample of the search, so that their scores compare.
                ws.draw(rng, image, mask);
            }
            let similarity = &config.similarity;
            let base = perturb(&p0, &pivot, &best.1);
            let (pose, score, shift) = search_depth(&search, &base, &refiner.center, |pose| {
                let camera = Camera::new(detector, *pose);
                ws.evaluate(&marcher, volume, &camera, &pivot, image, mask, similarity, false)
            })?;
            *searched = Some((pose, score, shift));
        }
        if li + 1 == config.levels.len() {
            let pose = searched.as_ref().map_or_else(|| perturb(&p0, &pivot, &best.1), |s| s.0);
            let camera = Camera::new(detector, pose);
            *check = ws.evaluate(&marcher, volume, &camera, &pivot, image, mask, &Similarity::default(), false)?;
            let mut moved = 0.0;
            for delta in CHECK_MOVES {
                let camera = Camera::new(detector, perturb(&pose, &pivot, &delta));
                moved += ws.evaluate(&marcher, volume, &camera, &pivot, image, mask, &Similarity::default(), false)?;
            }
            *check_drop = *check - moved / CHECK_MOVES.len() as f64;
        }
        Ok(())
    }
}

/// The field-of-view weights of a level with [`OutlierRejection`]'s pixels set to 0 (see there),
/// the DRR rendered at `camera`'s pose. A rejection that would leave fewer than a quarter of the
/// field keeps the field as it was: the start is too far off to tell outliers from anatomy.
fn reject_outliers(
    marcher: &RayMarcher,
    volume: &MarchVolume,
    camera: &Camera,
    pivot: &Point3<f64>,
    image: &Image,
    mask: Option<&Image>,
    o: OutlierRejection,
) -> Result<Image, RefineError> {
    let (h, w) = (image.height(), image.width());
    let n = h * w;
    let mut drr = vec![0.0f32; n];
    marcher.render_into(volume, camera, pivot, None, &mut drr, None)?;
    let weight = |i: usize| mask.map_or(1.0, |m| m.data()[i]);
    let inside: Vec<usize> = (0..n).filter(|i| weight(*i) > 0.0).collect();
    // Median and MAD, not mean and deviation: the outliers themselves (steel is many times the
    // body's optical depth) would set the scale and hide among the compressed anatomy.
    let median_mad = |v: &mut Vec<f64>| -> (f64, f64) {
        v.sort_by(f64::total_cmp);
        let m = v[v.len() / 2];
        let mut d: Vec<f64> = v.iter().map(|x| (x - m).abs()).collect();
        d.sort_by(f64::total_cmp);
        (m, d[d.len() / 2].max(1e-12))
    };
    let standardise = |v: &[f32]| -> Vec<f64> {
        let mut inner: Vec<f64> = inside.iter().map(|i| v[*i] as f64).collect();
        if inner.is_empty() {
            return vec![0.0; v.len()];
        }
        let (m, s) = median_mad(&mut inner);
        v.iter().map(|x| (*x as f64 - m) / s).collect()
    };
    let (x, d) = (standardise(image.data()), standardise(&drr));
    let mut r: Vec<f64> = inside.iter().map(|i| x[*i] - d[*i]).collect();
    let mut out: Vec<f32> = (0..n).map(weight).collect();
    if r.len() < 16 {
        return Ok(Image::new(h, w, out)?);
    }
    r.sort_by(f64::total_cmp);
    let med = r[r.len() / 2];
    let mut dev: Vec<f64> = r.iter().map(|v| (v - med).abs()).collect();
    dev.sort_by(f64::total_cmp);
    let sigma = 1.4826 * dev[dev.len() / 2];
    let limit = o.k_sigma * sigma.max(1e-9);
    let bad: Vec<usize> = inside.iter().copied().filter(|i| (x[*i] - d[*i] - med).abs() > limit).collect();
    let dl = o.dilate_px;
    for &i in &bad {
        let (rr, cc) = (i / w, i % w);
        for a in rr.saturating_sub(dl)..(rr + dl + 1).min(h) {
            for b in cc.saturating_sub(dl)..(cc + dl + 1).min(w) {
                out[a * w + b] = 0.0;
            }
        }
    }
    let kept = out.iter().filter(|v| **v > 0.0).count();
    if 4 * kept < inside.len() {
        return Ok(Image::new(h, w, (0..n).map(weight).collect())?);
    }
    Ok(Image::new(h, w, out)?)
}

/// The field-of-view weights `mask` (all 1 when `None`) times the scan's `coverage` of the
/// level's pixels; the field as it was when the product keeps fewer than a quarter of it.
fn within_scan(coverage: Image, mask: Option<&Image>) -> Image {
    let field = |i: usize| mask.map_or(1.0, |m| m.data()[i]);
    let inside = (0..coverage.data().len()).filter(|&i| field(i) > 0.0).count();
    let mut out = coverage;
    for (i, c) in out.data_mut().iter_mut().enumerate() {
        *c *= field(i);
    }
    if 4 * out.data().iter().filter(|v| **v > 0.0).count() < inside {
        for (i, c) in out.data_mut().iter_mut().enumerate() {
            *c = field(i);
        }
    }
    out
}

/// A level's X-ray straightened by [`match_contrast`], and what was fitted.
struct MatchedImage {
    image: Image,
    contrast: FittedContrast,
}

/// `image` (a level's X-ray) through the response curve fitted to the DRR of `camera`'s pose
/// inside `mask` ([`Level::with_intensity_matching`]), with the bone factor fitted jointly
/// when `bone` (the volume's bone part) is given ([`Level::with_bone_matching`]); pixels
/// outside the mask keep their values.
fn match_contrast(
    marcher: &RayMarcher,
    volume: &MarchVolume,
    bone: Option<&MarchVolume>,
    camera: &Camera,
    pivot: &Point3<f64>,
    image: &Image,
    mask: Option<&Image>,
) -> Result<MatchedImage, RefineError> {
    let n = image.data().len();
    let mut drr = vec![0.0f32; n];
    marcher.render_into(volume, camera, pivot, None, &mut drr, None)?;
    let weights = mask.map(Image::data);
    let (curve, bone_factor) = match bone {
        Some(b) => {
            let mut bone_drr = vec![0.0f32; n];
            marcher.render_into(b, camera, pivot, None, &mut bone_drr, None)?;
            let (curve, k) = ResponseCurve::fit_with_bone(image.data(), &drr, &bone_drr, weights)?;
            (curve, Some(k))
        }
        None => (ResponseCurve::fit(image.data(), &drr, weights)?, None),
    };
    let inside = |i: usize| mask.is_none_or(|m| m.data()[i] > 0.0);
    let data = image.data().iter().enumerate().map(|(i, &v)| if inside(i) { curve.apply(v) } else { v }).collect();
    Ok(MatchedImage {
        image: Image::new(image.height(), image.width(), data)?,
        contrast: FittedContrast { gamma: curve.gamma(), bone_factor },
    })
}

/// [`DepthSearch`] from `base` (CT world -> camera): the best-scoring of `base` moved along the
/// ray from the source through `center` (CT world) by the search's samples and the vertex of
/// the parabola through the best sample and its neighbours; returns that pose, its score and
/// its shift (mm).
fn search_depth(
    search: &DepthSearch,
    base: &Pose,
    center: &Point3<f64>,
    mut score: impl FnMut(&Pose) -> Result<f64, RefineError>,
) -> Result<(Pose, f64, f64), RefineError> {
    let ray = base.apply(center).coords.normalize();
    let shifted = |d: f64| base.then(&RigidTransform::new(Default::default(), ray * d));
    let n = (search.half_range_mm / search.step_mm + 1e-9).floor() as i32;
    let mut samples = Vec::with_capacity(2 * n as usize + 1);
    for k in -n..=n {
        let d = f64::from(k) * search.step_mm;
        samples.push((d, score(&shifted(d))?));
    }
    let (i, &(d, s)) = samples.iter().enumerate().max_by(|a, b| a.1.1.total_cmp(&b.1.1)).unwrap_or((0, &(0.0, 0.0)));
    let mut best = (d, s);
    if i > 0 && i + 1 < samples.len() {
        let (a, b, c) = (samples[i - 1].1, s, samples[i + 1].1);
        let curvature = a - 2.0 * b + c;
        if curvature < 0.0 {
            let vertex = d + 0.5 * search.step_mm * (a - c) / curvature;
            let at_vertex = score(&shifted(vertex))?;
            if at_vertex > best.1 {
                best = (vertex, at_vertex);
            }
        }
    }
    Ok((shifted(best.0), best.1, best.0))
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
fn left_jacobian(xi: &Vector6<f64>) -> nalgebra::Matrix6<f64> {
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

/// Refuses a (binned) mask whose weights sum to fewer than [`MIN_INSIDE_PIXELS`].
fn check_inside_weight(mask: &Image, binning: usize) -> Result<(), RefineError> {
    let weight = mask.data().iter().map(|v| f64::from(*v)).sum::<f64>();
    if weight < MIN_INSIDE_PIXELS {
        return Err(RefineError::MaskTooSmall { what: "FOV mask", binning, weight, required: MIN_INSIDE_PIXELS });
    }
    Ok(())
}

/// One level's X-ray, its field-of-view weights (if masked) and the detector whose pixels they
/// are.
struct LevelImage {
    image: Image,
    mask: Option<Image>,
    detector: Detector,
}

/// `xray` averaged over `b x b` blocks ([`Image::binned`]: trailing rows and columns that do not
/// fill a block are dropped) and the detector whose pixels are those blocks. With a mask, each
/// block's weight is the least weight of its pixels (see [`Refiner::refine_masked`] for why
/// not their mean), and blocks of weight 0, whose means may have read anything, are set to 0.
fn bin(xray: &Image, fov: Option<&Image>, det: &Detector, b: usize) -> Result<LevelImage, RefineError> {
    if b == 1 {
        return Ok(LevelImage { image: xray.clone(), mask: fov.cloned(), detector: *det });
    }
    let mut image =
        xray.binned(b).map_err(|e| RefineError::InvalidParameter { what: "image binning", reason: e.to_string() })?;
    let (h, w) = (image.height(), image.width());
    let mask = match fov {
        None => None,
        Some(fov) => {
            let mut weight = vec![f32::INFINITY; h * w];
            for r in 0..h * b {
                for c in 0..w * b {
                    let o = (r / b) * w + c / b;
                    weight[o] = weight[o].min(fov.get(r, c));
                }
            }
            for (v, wt) in image.data_mut().iter_mut().zip(&weight) {
                if *wt <= 0.0 {
                    *v = 0.0;
                }
            }
            Some(Image::new(h, w, weight)?)
        }
    };
    let detector = det.cropped(0, 0, h * b, w * b)?.rescaled(h, w)?;
    Ok(LevelImage { image, mask, detector })
}

/// Buffers of one level, allocated once per level and reused every iteration.
struct LevelWorkspace {
    values: Vec<f32>,
    jacobian: Vec<[f32; 6]>,
    grad: Vec<f64>,
    similarity: SimilarityWorkspace,
    /// Sparse mode: a permutation of all pixels (with a mask: of those of weight > 0) whose
    /// prefix is the current draw, and the X-ray's values and the mask's weights at those pixels.
    permutation: Vec<usize>,
    subset: Vec<usize>,
    fixed: Vec<f32>,
    fixed_weights: Vec<f32>,
}

impl LevelWorkspace {
    fn new(image: &Image, mask: Option<&Image>, sparse: Option<Sparse>) -> Self {
        let n = image.data().len();
        let permutation: Vec<usize> = match (sparse, mask) {
            (None, _) => Vec::new(),
            (Some(_), None) => (0..n).collect(),
            (Some(_), Some(m)) => (0..n).filter(|i| m.data()[*i] > 0.0).collect(),
        };
        let drawable = if sparse.is_some() { permutation.len() } else { n };
        let k =
            sparse.map_or(n, |s| ((s.fraction * drawable as f64).round() as usize).clamp(2.min(drawable), drawable));
        let sparse_len = if sparse.is_some() { k } else { 0 };
        Self {
            values: vec![0.0; k],
            jacobian: vec![[0.0; 6]; k],
            grad: vec![0.0; k],
            similarity: SimilarityWorkspace::new(image.height(), image.width()),
            permutation,
            subset: vec![0; sparse_len],
            fixed: vec![0.0; sparse_len],
            fixed_weights: vec![0.0; if mask.is_some() { sparse_len } else { 0 }],
        }
    }

    /// Sparse mode: draws the next subset of pixels and gathers the X-ray's values (and the
    /// mask's weights) there.
    fn draw(&mut self, rng: &mut ChaCha8Rng, image: &Image, mask: Option<&Image>) {
        // A partial Fisher-Yates shuffle draws k distinct pixels without allocating.
        let (n, k) = (self.permutation.len(), self.subset.len());
        for i in 0..k {
            let j = rng.random_range(i..n);
            self.permutation.swap(i, j);
        }
        self.subset.copy_from_slice(&self.permutation[..k]);
        // Sorted, neighbouring rays run one after another through the same voxels.
        self.subset.sort_unstable();
        for (f, p) in self.fixed.iter_mut().zip(&self.subset) {
            *f = image.data()[*p];
        }
        if let Some(m) = mask {
            for (f, p) in self.fixed_weights.iter_mut().zip(&self.subset) {
                *f = m.data()[*p];
            }
        }
    }

    /// The similarity at `camera` and its gradient with respect to the pose perturbation; in
    /// sparse mode on a fresh draw of pixels.
    #[allow(clippy::too_many_arguments)]
    fn score_and_gradient(
        &mut self,
        marcher: &RayMarcher,
        volume: &MarchVolume,
        camera: &Camera,
        pivot: &Point3<f64>,
        image: &Image,
        mask: Option<&Image>,
        similarity: &Similarity,
        rng: Option<&mut ChaCha8Rng>,
    ) -> Result<(f64, Vector6<f64>), RefineError> {
        if let Some(rng) = rng {
            self.draw(rng, image, mask);
        }
        let score = self.evaluate(marcher, volume, camera, pivot, image, mask, similarity, true)?;
        Ok((score, pose_gradient(&self.grad, &self.jacobian)?))
    }

    /// The similarity at `camera` (in sparse mode on the pixels drawn last, global NCC, so that
    /// the scores of one depth search compare), with the pixels' gradient and the pose Jacobian
    /// filled in when `gradient`.
    #[allow(clippy::too_many_arguments)]
    fn evaluate(
        &mut self,
        marcher: &RayMarcher,
        volume: &MarchVolume,
        camera: &Camera,
        pivot: &Point3<f64>,
        image: &Image,
        mask: Option<&Image>,
        similarity: &Similarity,
        gradient: bool,
    ) -> Result<f64, RefineError> {
        let sparse = !self.subset.is_empty();
        let pixels = sparse.then_some(self.subset.as_slice());
        let jacobian = gradient.then_some(self.jacobian.as_mut_slice());
        marcher.render_into(volume, camera, pivot, pixels, &mut self.values, jacobian)?;
        let grad = gradient.then_some(self.grad.as_mut_slice());
        match (sparse, mask) {
            (true, None) => global_ncc(&self.values, &self.fixed, grad),
            (true, Some(_)) => global_ncc_drawn(&self.values, &self.fixed, &self.fixed_weights, grad),
            (false, _) => similarity.evaluate_masked_with(
                &mut self.similarity,
                &self.values,
                image.data(),
                mask.map(Image::data),
                image.height(),
                image.width(),
                grad,
            ),
        }
    }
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

    #[test]
    fn binning_keeps_projections() {
        let det = Detector::new(10, 12, 1000.0, 1.0, 1.5).unwrap().with_principal_point(5.5, 4.0).unwrap();
        let img = Image::new(10, 12, (0..120).map(|i| i as f32).collect()).unwrap();
        let LevelImage { image: b, mask, detector: d } = bin(&img, None, &det, 2).unwrap();
        assert!(mask.is_none());
        assert_eq!((b.height(), b.width()), (5, 6));
        assert_eq!(b.get(0, 0), (0.0 + 1.0 + 12.0 + 13.0) / 4.0);
        let p = Point3::new(30.0, -20.0, 800.0);
        let pose = Pose::identity();
        let (fine, coarse) = (Camera::new(det, pose).project(&p).unwrap(), Camera::new(d, pose).project(&p).unwrap());
        assert!((fine.x / 2.0 - coarse.x).abs() < 1e-12 && (fine.y / 2.0 - coarse.y).abs() < 1e-12);
    }

    #[test]
    fn masked_binning_takes_each_blocks_least_weight_and_never_reads_outside() {
        let det = Detector::new(4, 6, 1000.0, 1.0, 1.0).unwrap();
        let mut img = Image::new(4, 6, (0..24).map(|i| i as f32).collect()).unwrap();
        // Block (0, 2) (pixels 4, 5, 10, 11) has one pixel outside, which holds NaN.
        let mut fov = Image::new(4, 6, vec![1.0; 24]).unwrap();
        fov.data_mut()[5] = 0.0;
        img.data_mut()[5] = f32::NAN;
        fov.data_mut()[18] = 0.5; // a partly covered pixel in block (1, 0)
        let LevelImage { image, mask, .. } = bin(&img, Some(&fov), &det, 2).unwrap();
        let mask = mask.unwrap();
        assert_eq!(mask.data(), &[1.0, 1.0, 0.0, 0.5, 1.0, 1.0]);
        assert_eq!(image.get(0, 0), (0.0 + 1.0 + 6.0 + 7.0) / 4.0); // an inside block: its plain mean
        assert_eq!(image.get(0, 2), 0.0); // the block reaching outside: not its NaN mean
        assert!(image.data().iter().all(|v| v.is_finite()));
    }

    #[test]
    fn sparse_draws_only_pixels_inside_the_mask() {
        let (h, w) = (8, 8);
        let img = Image::new(h, w, (0..h * w).map(|i| i as f32).collect()).unwrap();
        let fov = Image::new(h, w, (0..h * w).map(|i| if i % w < 3 { 0.0 } else { 0.75 }).collect()).unwrap();
        let sparse = Sparse { fraction: 0.5, seed: 1 };
        let mut ws = LevelWorkspace::new(&img, Some(&fov), Some(sparse));
        // Half of the 40 inside pixels.
        assert_eq!(ws.subset.len(), 20);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut seen = vec![false; h * w];
        for _ in 0..20 {
            ws.draw(&mut rng, &img, Some(&fov));
            for (k, p) in ws.subset.iter().enumerate() {
                assert!(fov.data()[*p] > 0.0, "pixel {p} is outside");
                assert_eq!((ws.fixed[k], ws.fixed_weights[k]), (img.data()[*p], 0.75));
                seen[*p] = true;
            }
        }
        // The draws vary and reach every inside pixel.
        assert_eq!(seen.iter().filter(|s| **s).count(), 40);
    }
}
