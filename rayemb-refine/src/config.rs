//! What a refinement is asked to do: the coarse-to-fine schedule ([`Level`]), early stopping,
//! sparse rendering, the pixels left out and the last depth search, gathered in
//! [`RefineConfig`] with its presets. Plain serialisable data, apart from the refiner that reads
//! it, so that a schedule can be built, checked and stored without a CT.

use crate::adam::StepLr;
use crate::error::RefineError;
use crate::ncc::Similarity;
use crate::ray_march::RayMarcher;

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
    ///
    /// [`Volume::downsample`]: rayemb_drr::Volume::downsample
    pub volume_downsample: [usize; 3],
    /// Ray-marching step (mm).
    pub step_mm: f64,
    /// At most this many iterations (early stopping may end the level sooner).
    pub iterations: usize,
    /// Whether the level first maps the X-ray's intensities onto the DRR at the pose it starts
    /// from ([`ResponseCurve`]), so that an unknown intensity curve of the X-ray does not bias the
    /// pose; see [`with_intensity_matching`](Self::with_intensity_matching). Default `false`.
    ///
    /// [`ResponseCurve`]: crate::ResponseCurve
    #[serde(default)]
    pub match_intensity: bool,
    /// Whether the intensity matching also fits the X-ray's bone contrast: a factor on the
    /// volume's bone part ([`ResponseCurve::fit_with_bone`]), the level then integrating the
    /// volume with its bone reweighted; see [`with_bone_matching`](Self::with_bone_matching).
    /// Needs [`match_intensity`](Self::match_intensity) and a refiner that has the bone part.
    /// Default `false`.
    ///
    /// [`ResponseCurve::fit_with_bone`]: crate::ResponseCurve::fit_with_bone
    #[serde(default)]
    pub match_bone: bool,
    /// How the level's iterations step ([`LevelStep`]). Default [`LevelStep::Adam`].
    #[serde(default)]
    pub step: LevelStep,
}

/// How a level's iterations move the pose. Each iteration is one render of the DRR with its
/// pose Jacobian either way.
///
/// ```
/// use rayemb_refine::{Level, LevelStep};
/// let l = Level::new(2, [2, 2, 1], 1.25, 6)?.with_step(LevelStep::Newton);
/// assert_eq!(l.step, LevelStep::Newton);
/// assert_eq!(Level::new(2, [2, 2, 1], 1.25, 15)?.step, LevelStep::Adam);
/// # Ok::<(), rayemb_refine::RefineError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LevelStep {
    /// Adam (AMSGrad as [`RefineConfig::amsgrad`] says) at the configured learning rates and
    /// schedule: the paper's optimiser, one state carried across the levels.
    #[default]
    Adam,
    /// Levenberg-Marquardt on the similarity's curvature along the DRR's pose Jacobian (the
    /// similarity's exact second derivatives in the DRR's pixels, the render's own dropped, as
    /// Gauss-Newton drops them), a step that lowers the score retried shorter from the pose it
    /// left. Near an optimum it takes steps of the right length in every direction, where
    /// Adam's fixed learning rates need many small ones; the learning rates and schedule do not
    /// apply. With [`Sparse`] rendering each iteration scores other pixels, so whether a step is
    /// kept compares two draws (not measured on the benchmarks).
    Newton,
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
        let l = level(image_binning, volume_downsample, step_mm, iterations);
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
    ///
    /// [`ResponseCurve`]: crate::ResponseCurve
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
    ///
    /// [`Refiner::with_bone_part`]: crate::Refiner::with_bone_part
    /// [`RefinePyramid`]: crate::RefinePyramid
    /// [`RefinePyramid::with_bone_part`]: crate::RefinePyramid::with_bone_part
    pub fn with_bone_matching(mut self, match_bone: bool) -> Self {
        self.match_bone = match_bone;
        self.match_intensity |= match_bone;
        self
    }

    /// Sets [`step`](Self::step).
    ///
    /// ```
    /// use rayemb_refine::{Level, LevelStep};
    /// assert_eq!(Level::new(4, [4, 4, 2], 2.5, 20)?.with_step(LevelStep::Newton).step, LevelStep::Newton);
    /// # Ok::<(), rayemb_refine::RefineError>(())
    /// ```
    pub fn with_step(mut self, step: LevelStep) -> Self {
        self.step = step;
        self
    }

    pub(crate) fn validate(&self) -> Result<(), RefineError> {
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
    Level {
        image_binning,
        volume_downsample,
        step_mm,
        iterations,
        match_intensity: false,
        match_bone: false,
        step: LevelStep::Adam,
    }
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
///
/// [`Refiner::refine_masked`]: crate::Refiner::refine_masked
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
/// assert_eq!((c.lr_rotation, c.lr_translation), (7e-3, 7.0));
/// assert_eq!(RefineConfig::diffdrr_only().total_iterations(), 150);
/// ```
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[non_exhaustive]
pub struct RefineConfig {
    /// The coarse-to-fine schedule: at least one level, each valid ([`Level::new`]'s rules).
    pub levels: Vec<Level>,
    /// The similarity each level maximises.
    pub similarity: Similarity,
    /// The base learning rate of the rotation (rad), finite and > 0.
    pub lr_rotation: f64,
    /// The base learning rate of the translation (mm), finite and > 0.
    pub lr_translation: f64,
    /// The learning-rate schedule (`gamma` finite and > 0).
    pub schedule: StepLr,
    /// Whether Adam runs with AMSGrad.
    pub amsgrad: bool,
    /// Early stopping; `None` runs every level's iterations.
    pub early_stop: Option<EarlyStop>,
    /// Sparse rendering (a fraction in `(0, 1]` of the pixels); `None` renders every pixel.
    pub sparse: Option<Sparse>,
    /// See [`DepthSearch`] (a finite positive step and range, at most 100 samples); `None`
    /// (the default) ends at the last level's best pose.
    #[serde(default)]
    pub depth_search: Option<DepthSearch>,
    /// See [`OutlierRejection`] (a finite positive threshold); `None` (the default) compares
    /// every pixel in the field of view.
    #[serde(default)]
    pub outlier_rejection: Option<OutlierRejection>,
    /// Leaves out of each level's similarity the pixels whose rays the CT's scanned range does
    /// not cover at the level's starting pose ([`MarchVolume::scan_coverage`] with this
    /// fraction, in `[0, 1]`; 1 leaves out every ray that meets an end face): there a C-arm
    /// shows the body continuing beyond the scan while the DRR shows air. A coverage that would
    /// leave fewer than a quarter of the field keeps the field as it was. `None` (the default;
    /// not [`precise`](Self::precise)'s) keeps every pixel.
    ///
    /// [`MarchVolume::scan_coverage`]: crate::MarchVolume::scan_coverage
    #[serde(default)]
    pub scan_coverage: Option<f64>,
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

/// A joint refinement's last phase ([`Refiner::refine_views`]): after the schedule, more
/// iterations at the last level from its best pose, the learning rate starting at `start` of
/// the configured one and halved every `halve_every` iterations. Several views fix the depth
/// one view leaves open, so what remains is each view's lateral precision, which the
/// schedule's millimetre-sized steps limit (0.2-0.3 mm on the phantom); the falling steps settle
/// into the optimum.
///
/// ```
/// let s = rayemb_refine::Settle::default();
/// assert_eq!((s.iterations, s.start, s.halve_every), (25, 0.05, 5));
/// ```
///
/// [`Refiner::refine_views`]: crate::Refiner::refine_views
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Settle {
    /// Iterations after the schedule.
    pub iterations: usize,
    /// The learning rate's first factor (of [`RefineConfig::lr_rotation`] and
    /// [`RefineConfig::lr_translation`]).
    pub start: f64,
    /// Iterations between halvings (>= 1).
    pub halve_every: usize,
}

impl Default for Settle {
    fn default() -> Self {
        Self { iterations: 25, start: 0.05, halve_every: 5 }
    }
}

impl Settle {
    /// Refuses a factor outside `(0, 1]` and `halve_every` 0.
    ///
    /// ```
    /// use rayemb_refine::Settle;
    /// assert!(Settle { halve_every: 0, ..Settle::default() }.validate().is_err());
    /// assert!(Settle { start: 2.0, ..Settle::default() }.validate().is_err());
    /// ```
    pub fn validate(&self) -> Result<(), RefineError> {
        if !(self.start > 0.0 && self.start <= 1.0) {
            return Err(RefineError::InvalidParameter {
                what: "settle start",
                reason: format!("{} (a factor in (0, 1] of the learning rates)", self.start),
            });
        }
        if self.halve_every == 0 {
            return Err(RefineError::InvalidParameter { what: "settle halve_every", reason: "0 (at least 1)".into() });
        }
        Ok(())
    }

    /// The learning-rate factor at settle iteration `i`.
    pub(crate) fn factor(&self, i: usize) -> f64 {
        self.start * 0.5f64.powi((i / self.halve_every) as i32)
    }
}

/// A last search along the viewing direction: after the last level, the similarity at its best
/// pose moved along the ray from the source through the CT's centre by multiples of `step_mm`,
/// climbing from no shift towards the better neighbour while the score rises (within
/// `half_range_mm`), the vertex of the parabola through the best sample and its neighbours
/// scored too, the best of them kept. Where the score along the range has one peak the climb
/// keeps what scoring every multiple would, in fewer DRRs; of two peaks it keeps the nearer.
/// It runs when a refinement is finished ([`RefineRun::finish`]), on the start that is kept,
/// and compares the X-ray binned `image_binning` times (`None`: as the last level does) with
/// DRRs of the last level's volume and ray step, its pixels left out as that level leaves them
/// (outliers, the scan's coverage).
///
/// A registration's remaining error is almost all depth: moving the CT along the beam changes
/// the DRR only by a slight magnification (1 mm at 850 mm from the source scales it by 0.12 %),
/// so the similarity is flat there and the optimiser's last iterates, steps of millimetres
/// that keep the best-scoring one, end wherever along the valley the best sample fell. Twice the
/// pixels across the image see a magnification twice as small, so the search can compare a
/// finer image than the last level optimises on for the cost of a few DRRs. The joint refinement
/// of several views ([`Refiner::refine_views`](crate::Refiner::refine_views)) needs none (the
/// views fix each other's depth) and runs none.
///
/// ```
/// let d = rayemb_refine::DepthSearch::default();
/// assert_eq!((d.half_range_mm, d.step_mm, d.image_binning), (3.0, 0.5, None));
/// let w = rayemb_refine::DepthSearch::at_working_resolution();
/// assert_eq!((w.half_range_mm, w.step_mm, w.image_binning), (4.0, 2.0, Some(1)));
/// ```
///
/// [`RefineRun::finish`]: crate::RefineRun::finish
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DepthSearch {
    /// How far each way along the ray (mm).
    pub half_range_mm: f64,
    /// The spacing of the samples (mm).
    pub step_mm: f64,
    /// The binning of the X-ray the search compares (at least 1); `None`: the last level's.
    #[serde(default)]
    pub image_binning: Option<usize>,
}

impl Default for DepthSearch {
    fn default() -> Self {
        Self { half_range_mm: 3.0, step_mm: 0.5, image_binning: None }
    }
}

impl DepthSearch {
    /// [`RefineConfig::precise`]'s search: 4 mm each way in 2 mm steps on the X-ray as given
    /// (not binned), four or five DRRs with the vertex's. The 128 px level leaves depth errors
    /// of a few tenths of a millimetre on DRR benchmarks and of 1-5 mm on X-rays made by
    /// physics, which the working resolution's finer magnification resolves better; 1 mm steps
    /// registered no better (docs/physics.md, "A depth search at the working resolution").
    pub fn at_working_resolution() -> Self {
        Self { half_range_mm: 4.0, step_mm: 2.0, image_binning: Some(1) }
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
    /// It ends with a depth search on the X-ray at the working resolution
    /// ([`DepthSearch::at_working_resolution`]): the 128 px level leaves most of a
    /// registration's error along the beam, where one view's image barely changes.
    ///
    /// ```
    /// let c = rayemb_refine::RefineConfig::precise();
    /// assert_eq!(c.depth_search, Some(rayemb_refine::DepthSearch::at_working_resolution()));
    /// assert_eq!(c.levels.len(), 3);
    /// assert_eq!((c.levels[2].image_binning, c.levels[2].iterations), (2, 15));
    /// assert_eq!(&c.levels[..2], rayemb_refine::RefineConfig::default().levels);
    /// assert_eq!(c.scan_coverage, Some(1.0));
    /// assert_eq!(c.similarity.weights(), [0.25, 0.5, 0.25]);
    /// ```
    pub fn precise() -> Self {
        let mut c = Self::default();
        c.levels.push(level(2, [2, 2, 1], 1.25, 15));
        c.scan_coverage = Some(1.0);
        c.similarity = Similarity::with_gradient();
        c.depth_search = Some(DepthSearch::at_working_resolution());
        c
    }

    /// [`precise`](Self::precise) whose finest level takes 6 Newton steps ([`LevelStep::Newton`])
    /// in place of 15 Adam steps: 6 renders of that level instead of 15, the rest the same. On
    /// DRR-like X-rays it lands as close or closer; on C-arm images of a pelvis, whose
    /// similarity at that level is flat along the rays over millimetres, more views end a few
    /// millimetres off in depth than with Adam, whose normalised steps walk such a slope
    /// further (docs/speed.md in the repository, "Session 31").
    ///
    /// ```
    /// use rayemb_refine::{LevelStep, RefineConfig};
    /// let c = RefineConfig::newton_finish();
    /// let (fine, precise) = (c.levels[2], RefineConfig::precise().levels[2]);
    /// assert_eq!((fine.step, fine.iterations), (LevelStep::Newton, 6));
    /// assert_eq!((fine.image_binning, fine.volume_downsample), (precise.image_binning, precise.volume_downsample));
    /// assert_eq!(&c.levels[..2], &RefineConfig::precise().levels[..2]);
    /// ```
    pub fn newton_finish() -> Self {
        let mut c = Self::precise();
        let last = c.levels.len() - 1;
        c.levels[last] = Level { iterations: 6, ..c.levels[last] }.with_step(LevelStep::Newton);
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
    /// assert_eq!(&c.levels[..3], RefineConfig::precise().levels);
    /// let last = c.levels[3];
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
    /// let levels = c.levels;
    /// assert_eq!(&levels[..3], rayemb_refine::RefineConfig::precise().levels);
    /// assert_eq!(levels[3], levels[2].with_intensity_matching(true));
    /// ```
    ///
    /// [`ResponseCurve`]: crate::ResponseCurve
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
    /// assert_eq!(&c.levels[..3], &full.levels[..3]);
    /// assert_eq!(c.levels[3], full.levels[3].with_bone_matching(true));
    /// let mu = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
    /// assert!(Refiner::new(&mu, c).is_err()); // no bone part
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    ///
    /// [`Refiner::with_bone_part`]: crate::Refiner::with_bone_part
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
    ///
    /// [`RefinePyramid`]: crate::RefinePyramid
    pub fn bone_factors(&self) -> Vec<[usize; 3]> {
        distinct_factors(self.levels.iter().filter(|l| l.match_bone))
    }

    /// The paper's "DiffDRR-only" baseline: the same optimiser run for 150 iterations (the
    /// default schedule's levels stretched by 1.5), meant to start from a standard AP pose
    /// rather than from a landmark-based estimate.
    ///
    /// ```
    /// let c = rayemb_refine::RefineConfig::diffdrr_only();
    /// assert_eq!(c.levels[0].iterations, 60);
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
    ///
    /// [`RefinePyramid`]: crate::RefinePyramid
    pub fn volume_factors(&self) -> Vec<[usize; 3]> {
        distinct_factors(&self.levels)
    }

    /// Checks every setting: at least one level and each valid, finite positive learning
    /// rates and schedule `gamma`, a sparse fraction in `(0, 1]`, a finite positive depth
    /// search of at most 100 samples, a finite positive outlier threshold, a scan-coverage
    /// fraction in `[0, 1]`. The setters do not check; [`Refiner::new`] and
    /// `rayemb::RegistrationConfig::validate` call this.
    ///
    /// ```
    /// use rayemb_refine::{DepthSearch, Level, RefineConfig, Sparse, StepLr};
    /// assert!(RefineConfig::precise().validate().is_ok());
    /// assert!(RefineConfig::default().with_levels(vec![]).validate().is_err());
    /// assert!(RefineConfig::default().with_learning_rates(0.0, 1.0).validate().is_err());
    /// assert!(RefineConfig::default().with_schedule(StepLr { step_size: 10, gamma: -1.0 }).validate().is_err());
    /// assert!(RefineConfig::default().with_sparse(Some(Sparse { fraction: 0.0, seed: 1 })).validate().is_err());
    /// let flat = DepthSearch { half_range_mm: 3.0, step_mm: 0.0, image_binning: None };
    /// assert!(RefineConfig::default().with_depth_search(Some(flat)).validate().is_err());
    /// assert!(RefineConfig::default().with_scan_coverage(Some(1.5)).validate().is_err());
    /// let one = RefineConfig::default().with_levels(vec![Level::new(1, [1, 1, 1], 1.0, 100)?]);
    /// assert!(one.validate().is_ok() && one.levels.len() == 1);
    /// # Ok::<(), rayemb_refine::RefineError>(())
    /// ```
    ///
    /// [`Refiner::new`]: crate::Refiner::new
    pub fn validate(&self) -> Result<(), RefineError> {
        let bad = |what, reason: String| Err(RefineError::InvalidParameter { what, reason });
        if self.levels.is_empty() {
            return bad("levels", "no level".into());
        }
        for l in &self.levels {
            l.validate()?;
        }
        let (rotation, translation) = (self.lr_rotation, self.lr_translation);
        if [rotation, translation].iter().any(|v| !v.is_finite() || *v <= 0.0) {
            return bad("learning rates", format!("rotation {rotation}, translation {translation}"));
        }
        if !self.schedule.gamma.is_finite() || self.schedule.gamma <= 0.0 {
            return bad("StepLR gamma", format!("{}", self.schedule.gamma));
        }
        if let Some(s) = self.sparse
            && !(s.fraction > 0.0 && s.fraction <= 1.0)
        {
            return bad("sparse fraction", format!("{}", s.fraction));
        }
        if let Some(d) = self.depth_search {
            let ok = d.step_mm.is_finite()
                && d.step_mm > 0.0
                && d.half_range_mm.is_finite()
                && d.half_range_mm > 0.0
                && d.half_range_mm / d.step_mm <= 50.0;
            if !ok || d.image_binning == Some(0) {
                return bad("depth search", format!("{d:?}"));
            }
        }
        if let Some(o) = self.outlier_rejection
            && !(o.k_sigma.is_finite() && o.k_sigma > 0.0)
        {
            return bad("outlier rejection", format!("threshold {} must be finite and positive", o.k_sigma));
        }
        if let Some(f) = self.scan_coverage
            && !(0.0..=1.0).contains(&f)
        {
            return bad("scan coverage fraction", format!("{f} is not in [0, 1]"));
        }
        Ok(())
    }

    /// Sets [`levels`](Self::levels).
    pub fn with_levels(mut self, levels: Vec<Level>) -> Self {
        self.levels = levels;
        self
    }

    /// Sets [`similarity`](Self::similarity).
    ///
    /// ```
    /// use rayemb_refine::{RefineConfig, Similarity};
    /// let c = RefineConfig::default().with_similarity(Similarity::default().with_weights(1.0, 0.0, 0.0)?);
    /// assert_eq!(c.similarity.weights()[0], 1.0);
    /// # Ok::<(), rayemb_refine::RefineError>(())
    /// ```
    pub fn with_similarity(mut self, similarity: Similarity) -> Self {
        self.similarity = similarity;
        self
    }

    /// Sets [`lr_rotation`](Self::lr_rotation) (rad) and [`lr_translation`](Self::lr_translation) (mm).
    pub fn with_learning_rates(mut self, rotation: f64, translation: f64) -> Self {
        (self.lr_rotation, self.lr_translation) = (rotation, translation);
        self
    }

    /// Sets [`schedule`](Self::schedule).
    pub fn with_schedule(mut self, schedule: StepLr) -> Self {
        self.schedule = schedule;
        self
    }

    /// Sets [`amsgrad`](Self::amsgrad).
    pub fn with_amsgrad(mut self, amsgrad: bool) -> Self {
        self.amsgrad = amsgrad;
        self
    }

    /// Sets [`early_stop`](Self::early_stop).
    pub fn with_early_stop(mut self, early_stop: Option<EarlyStop>) -> Self {
        self.early_stop = early_stop;
        self
    }

    /// Sets [`sparse`](Self::sparse).
    pub fn with_sparse(mut self, sparse: Option<Sparse>) -> Self {
        self.sparse = sparse;
        self
    }

    /// Sets [`depth_search`](Self::depth_search).
    ///
    /// ```
    /// use rayemb_refine::{DepthSearch, RefineConfig};
    /// let c = RefineConfig::precise().with_depth_search(Some(DepthSearch::default()));
    /// assert_eq!(c.depth_search, Some(DepthSearch::default()));
    /// ```
    pub fn with_depth_search(mut self, depth_search: Option<DepthSearch>) -> Self {
        self.depth_search = depth_search;
        self
    }

    /// Sets [`outlier_rejection`](Self::outlier_rejection).
    pub fn with_outlier_rejection(mut self, rejection: Option<OutlierRejection>) -> Self {
        self.outlier_rejection = rejection;
        self
    }

    /// Sets [`scan_coverage`](Self::scan_coverage).
    pub fn with_scan_coverage(mut self, min_fraction: Option<f64>) -> Self {
        self.scan_coverage = min_fraction;
        self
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
