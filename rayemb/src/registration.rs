//! 2D/3D registration, the paper's whole pipeline: ray-embedding landmarks of bone points
//! ([`crate::landmarks`]), the C-arm pose from them by EPnP inside MAGSAC++ ([`crate::pnp`]), and
//! multi-scale NCC refinement of that pose against DRRs ([`crate::refine`]).
//!
//! [`Registration::new`] does the per-CT work once, before surgery (templates, the points'
//! template embeddings, the refinement volumes); [`Registration::register`] then takes one X-ray
//! and returns the pose.

use std::time::Instant;

use nalgebra::Point3;

use crate::drr::{HuConversion, Mask, Volume};
use crate::embed::Weights;
use crate::error::RayembError;
use crate::geom::{Camera, Detector, Pose, TemplateGrid};
use crate::image::Image;
use crate::landmarks::{Landmark, Templates, detect, sample_points};
use crate::pnp::{Correspondences, Intrinsics, PnpConfig, PnpResult, PnpSolver};
use crate::refine::{RefineConfig, Refinement, Refiner};
use crate::subspace::{TemplateBank, TtaConfig};

/// Settings of [`Registration`]. The defaults are the paper's: the 18 x 18 template grid, 3000
/// points in the bone mask, the top 600 by similarity over 10 test-time-augmentation rounds of 4
/// templates, MAGSAC++ with a 10 px threshold, 10000 iterations and confidence 0.9999; then the
/// paper's multi-scale NCC refinement on a schedule of ours, [`RefineConfig::precise`] (32, 64
/// and 128 px levels of a 256 px X-ray).
///
/// ```
/// use rayemb::registration::RegistrationConfig;
/// let c = RegistrationConfig::default();
/// assert_eq!((c.points, c.tta.top_k, c.tta.rounds, c.pnp.threshold_px), (3000, 600, 10, 10.0));
/// assert_eq!(c.refine, Some(rayemb::refine::RefineConfig::precise()));
/// let fast = c.with_points(1000).with_seed(7).without_refinement();
/// assert!(fast.refine.is_none() && fast.points == 1000 && fast.seed == 7);
/// // Stored as JSON; missing fields read as the defaults.
/// let json = serde_json::to_string(&fast).unwrap();
/// assert_eq!(serde_json::from_str::<RegistrationConfig>(&json).unwrap(), fast);
/// assert_eq!(serde_json::from_str::<RegistrationConfig>(r#"{"points": 500}"#).unwrap().tta.top_k, 600);
/// ```
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct RegistrationConfig {
    /// The template views (rendered once per CT).
    pub templates: TemplateGrid,
    /// Block-averaging of the CT before the templates are rendered; `None`: as the weights'
    /// training record says ([`Weights::template_downsample_for`]: its CT's factors, or a
    /// patient-wide encoder's spacing), else the full CT. Templates should look like the
    /// encoder's training views.
    pub template_downsample: Option<[usize; 3]>,
    /// Points sampled in the bone mask (once per CT, seeded by [`seed`](Self::seed)).
    pub points: usize,
    /// Landmark search and test-time augmentation; its seed is replaced by [`seed`](Self::seed).
    pub tta: TtaConfig,
    /// The robust PnP solver; its seed is replaced by [`seed`](Self::seed).
    pub pnp: PnpConfig,
    /// Refinement of the PnP pose; `None` stops at PnP.
    pub refine: Option<RefineConfig>,
    /// The bone multiplier of the DiffDRR-style density that refinement's DRRs integrate
    /// ([`HuConversion::with_bone_multiplier`]): one value for every X-ray, since a real X-ray's
    /// bone contrast is unknown. 2 is the middle of the range DiffDRR's users draw from.
    pub bone_multiplier: f32,
    /// Seed of every random choice: points, template subsets, minimal samples.
    pub seed: u64,
}

impl Default for RegistrationConfig {
    fn default() -> Self {
        Self {
            templates: TemplateGrid::default(),
            template_downsample: None,
            points: 3000,
            tta: TtaConfig::default(),
            pnp: PnpConfig::default(),
            refine: Some(RefineConfig::precise()),
            bone_multiplier: 2.0,
            seed: 0,
        }
    }
}

impl RegistrationConfig {
    /// Sets [`templates`](Self::templates) (default `TemplateGrid::default()`).
    pub fn with_templates(mut self, templates: TemplateGrid) -> Self {
        self.templates = templates;
        self
    }

    /// The block-averaging factors the templates of a CT with voxel `spacing` (mm) are rendered
    /// at: [`template_downsample`](Self::template_downsample) when set, else what `weights`
    /// record ([`Weights::template_downsample_for`]), else none (`[1, 1, 1]`).
    ///
    /// ```
    /// # use rayemb::embed::{Device, Encoder, EncoderConfig, Preprocess, Weights};
    /// # let enc = Encoder::new(EncoderConfig::default().with_input_size(16).with_widths([4, 4, 4, 4], 4), 1, &Device::Cpu)?;
    /// let weights = Weights { encoder: enc, preprocess: Preprocess::default(), training: serde_json::Value::Null };
    /// let config = rayemb::RegistrationConfig::default();
    /// assert_eq!(config.template_downsample_for(&weights, [1.0, 1.0, 1.0]), [1, 1, 1]);
    /// let config = config.with_template_downsample(Some([2, 2, 1]));
    /// assert_eq!(config.template_downsample_for(&weights, [1.0, 1.0, 1.0]), [2, 2, 1]);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn template_downsample_for(&self, weights: &Weights, spacing: [f64; 3]) -> [usize; 3] {
        self.template_downsample.or_else(|| weights.template_downsample_for(spacing)).unwrap_or([1, 1, 1])
    }

    /// Sets [`template_downsample`](Self::template_downsample) (default `None`).
    pub fn with_template_downsample(mut self, factors: Option<[usize; 3]>) -> Self {
        self.template_downsample = factors;
        self
    }

    /// Sets [`points`](Self::points) (default `3000`).
    pub fn with_points(mut self, points: usize) -> Self {
        self.points = points;
        self
    }

    /// Sets [`tta`](Self::tta) (default `TtaConfig::default()`).
    pub fn with_tta(mut self, tta: TtaConfig) -> Self {
        self.tta = tta;
        self
    }

    /// Sets [`pnp`](Self::pnp) (default `PnpConfig::default()`).
    pub fn with_pnp(mut self, pnp: PnpConfig) -> Self {
        self.pnp = pnp;
        self
    }

    /// Sets [`refine`](Self::refine) (default `Some(RefineConfig::precise())`).
    pub fn with_refine(mut self, refine: Option<RefineConfig>) -> Self {
        self.refine = refine;
        self
    }

    /// Stops at the PnP pose (no refinement).
    ///
    /// ```
    /// assert!(rayemb::registration::RegistrationConfig::default().without_refinement().refine.is_none());
    /// ```
    pub fn without_refinement(self) -> Self {
        self.with_refine(None)
    }

    /// Sets [`bone_multiplier`](Self::bone_multiplier) (default `2.0`).
    pub fn with_bone_multiplier(mut self, multiplier: f32) -> Self {
        self.bone_multiplier = multiplier;
        self
    }

    /// Sets [`seed`](Self::seed) (default `0`).
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }
}

/// Wall time of each stage of one [`Registration::register`] call, in milliseconds.
///
/// ```
/// let t = rayemb::registration::Timings { landmarks_ms: 300.0, pnp_ms: 2.0, refine_ms: 400.0 };
/// assert_eq!(t.total_ms(), 702.0);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Timings {
    /// Preprocessing, the encoder, the similarity search and TTA.
    pub landmarks_ms: f64,
    /// The robust PnP solve.
    pub pnp_ms: f64,
    /// Refinement (0 without it).
    pub refine_ms: f64,
}

impl Timings {
    /// All stages together.
    ///
    /// See [`Timings`] for an example.
    pub fn total_ms(&self) -> f64 {
        self.landmarks_ms + self.pnp_ms + self.refine_ms
    }
}

/// What [`Registration::register`] found.
///
/// ```
/// # use rayemb::registration::RegistrationResult;
/// fn report(r: &RegistrationResult) -> String {
///     format!("{} landmarks, {} PnP inliers, {:.0} ms", r.landmarks.len(), r.pnp.num_inliers, r.timings.total_ms())
/// }
/// ```
#[derive(Debug, Clone)]
pub struct RegistrationResult {
    /// The C-arm pose: CT world (the NIfTI affine's frame, mm) to camera; the refined pose, or
    /// the PnP pose without refinement.
    pub pose: Pose,
    /// The landmarks the pose was solved from, best first (the top `tta.top_k` of the points
    /// the X-ray's view holds, fewer when it holds fewer); `landmarks[i]` is correspondence `i`
    /// of [`pnp`](Self::pnp)'s weights, and its `point` indexes [`Registration::points`].
    pub landmarks: Vec<Landmark>,
    /// The PnP solve (its pose is the refinement's start).
    pub pnp: PnpResult,
    /// The refinement, when configured.
    pub refinement: Option<Refinement>,
    /// Time per stage.
    pub timings: Timings,
}

/// Registration against one CT: the templates, the bone points' template embeddings and the
/// refinement volumes, prepared once; then one pose per X-ray.
///
/// On the built-in phantom with the shipped phantom weights (a coarse template grid and fewer
/// points than the paper's, to keep the example quick):
///
/// ```
/// use rayemb::drr::{HuConversion, Phantom, Renderer, Siddon};
/// use rayemb::embed::Weights;
/// use rayemb::geom::{CArmPose, Camera, Detector, TemplateGrid, mtre};
/// use rayemb::{Registration, RegistrationConfig};
///
/// let phantom = Phantom::builder().build()?;
/// let weights = Weights::load("../weights/phantoms.safetensors", &candle_core::Device::Cpu)?;
/// let detector = Detector::square(128, 300.0, 1020.0)?;
/// let config = RegistrationConfig::default().with_templates(TemplateGrid::default().with_steps(4, 4)).with_points(400);
/// let reg = Registration::new(weights, phantom.hu(), &phantom.bone_mask(), &detector, config)?;
/// assert_eq!((reg.templates().len(), reg.points().len(), reg.detector().width()), (16, 400, 128));
///
/// // An X-ray the registration knows nothing about: a DRR at a pose off the template grid.
/// let density = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(phantom.hu())?;
/// let truth = CArmPose::new(0.3, 0.1, 0.05, 870.0, density.center()).world_to_camera();
/// let xray = Siddon::default().render(&density, &Camera::new(detector, truth))?;
/// let result = reg.register(&xray)?;
/// assert!(result.landmarks.len() > 300 && result.landmarks.len() <= 400); // the points the view shows
/// let err = mtre(reg.points(), &truth, &result.pose)?;
/// assert!(err < 2.0, "mTRE {err} mm");
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
///
/// On a CT and its bone labels:
///
/// ```no_run
/// use rayemb::drr::{LabelMap, Mask, TOTALSEGMENTATOR_BONES, Volume};
/// use rayemb::image::Image;
/// use rayemb::embed::Weights;
/// use rayemb::geom::Detector;
/// use rayemb::registration::{Registration, RegistrationConfig};
///
/// let ct = Volume::from_nifti("data/cxr.nii.gz")?;                        // HU
/// let bone = Mask::from_labels(&LabelMap::from_nifti_labels("data/mask.nii.gz")?, TOTALSEGMENTATOR_BONES);
/// let weights = Weights::load("weights/cxr.safetensors", &candle_core::Device::Cpu)?;
/// let detector = Detector::square(256, 300.0, 1020.0)?;                     // the C-arm's
/// let reg = Registration::new(weights, &ct, &bone, &detector, RegistrationConfig::default())?;
/// # let xray = Image::new(256, 256, vec![0.0; 256 * 256])?;
/// let result = reg.register(&xray)?;                                       // line integrals, row 0 at the top
/// println!("CT world -> camera: {:?}", result.pose);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug)]
pub struct Registration {
    weights: Weights,
    detector: Detector,
    templates: Templates,
    points: Vec<Point3<f64>>,
    bank: TemplateBank,
    /// The config's search and solver with its seed, built once.
    tta: TtaConfig,
    solver: PnpSolver,
    refiner: Option<Refiner>,
    config: RegistrationConfig,
}

impl Registration {
    /// Prepares registration of X-rays taken with `detector` to `ct` (HU, CT-world affine):
    /// renders and embeds the template grid with `weights` (the CT block-averaged as
    /// [`RegistrationConfig::template_downsample`] says, physical attenuation), samples the
    /// bone points in `bone` (a mask on any grid; points in CT world) and reads their template
    /// embeddings, and prepares refinement's volumes (DiffDRR's density). Once per CT: with the
    /// default settings 43-80 s for the example CT on 2 cores, most of it the templates.
    ///
    /// See [`Registration`] for an example.
    pub fn new(
        weights: Weights,
        ct: &Volume<f32>,
        bone: &Mask,
        detector: &Detector,
        config: RegistrationConfig,
    ) -> Result<Self, RayembError> {
        if config.points < 4 {
            return Err(RayembError::Input {
                reason: format!("registration needs at least 4 points, the config asks for {}", config.points),
            });
        }
        if !config.bone_multiplier.is_finite() || config.bone_multiplier <= 0.0 {
            return Err(RayembError::Input {
                reason: format!("bone multiplier must be positive and finite, got {}", config.bone_multiplier),
            });
        }
        ct.check_same_grid(bone)
            .map_err(|e| RayembError::Input { reason: format!("the bone mask must lie on the CT's grid: {e}") })?;
        // A bad solver config fails here, not at the first X-ray.
        let solver = PnpSolver::new(config.pnp.with_seed(config.seed))?;
        let tta = config.tta.clone().with_seed(config.seed);
        let points = sample_points(bone, config.points, config.seed)?;
        let factors = config.template_downsample_for(&weights, ct.spacing());
        let coarse = if factors == [1, 1, 1] { ct.clone() } else { ct.downsample(factors)? };
        let attenuation = HuConversion::physical().apply(&coarse)?;
        let templates = Templates::render(&weights, &attenuation, &config.templates, detector)?;
        let bank = templates.bank(&points)?;
        let refiner = match &config.refine {
            Some(rc) => {
                let density = HuConversion::diffdrr().with_bone_multiplier(config.bone_multiplier).apply(ct)?;
                Some(Refiner::new(&density, rc.clone())?)
            }
            None => None,
        };
        Ok(Self { weights, detector: *detector, templates, points, bank, tta, solver, refiner, config })
    }

    /// Finds the pose of `xray`, an image of the detector given to [`new`](Self::new) (row 0 at
    /// the top, brighter where more attenuating: line integrals or log-converted intensities).
    ///
    /// Errors name the stage: an image of the wrong size or with non-finite pixels, too few
    /// landmarks for PnP, a solve that finds no pose, a refinement that cannot run.
    ///
    /// See [`Registration`] for an example.
    pub fn register(&self, xray: &Image) -> Result<RegistrationResult, RayembError> {
        let (h, w) = (self.detector.height(), self.detector.width());
        if xray.height() != h || xray.width() != w {
            return Err(RayembError::Input {
                reason: format!("the X-ray is {} x {} px, the detector {h} x {w}", xray.height(), xray.width()),
            });
        }
        if let Some(i) = xray.data().iter().position(|v| !v.is_finite()) {
            return Err(RayembError::Input {
                reason: format!("X-ray pixel {i} (row {}, column {}) is not finite", i / w, i % w),
            });
        }
        let t0 = Instant::now();
        let landmarks = detect(&self.weights, &self.bank, xray, &self.detector, &self.tta)?;
        let landmarks_ms = ms_since(t0);

        let t1 = Instant::now();
        let points: Vec<Point3<f64>> = landmarks.iter().map(|l| self.points[l.point]).collect();
        let pixels: Vec<_> = landmarks.iter().map(|l| l.pixel).collect();
        let scores: Vec<f64> = landmarks.iter().map(|l| f64::from(l.similarity)).collect();
        let correspondences = Correspondences::new(&points, &pixels)?.with_scores(&scores)?;
        let pnp = self.solver.solve(&correspondences, &Intrinsics::from_detector(&self.detector))?;
        let pnp_ms = ms_since(t1);

        let t2 = Instant::now();
        let refinement = match &self.refiner {
            Some(r) => Some(r.refine(xray, &Camera::new(self.detector, pnp.pose))?),
            None => None,
        };
        let refine_ms = if refinement.is_some() { ms_since(t2) } else { 0.0 };
        let pose = refinement.as_ref().map_or(pnp.pose, |r| r.pose);
        Ok(RegistrationResult {
            pose,
            landmarks,
            pnp,
            refinement,
            timings: Timings { landmarks_ms, pnp_ms, refine_ms },
        })
    }

    /// The bone points (CT world, mm) landmarks index.
    ///
    /// See [`Registration`] for an example.
    pub fn points(&self) -> &[Point3<f64>] {
        &self.points
    }

    /// The rendered templates.
    ///
    /// See [`Registration`] for an example.
    pub fn templates(&self) -> &Templates {
        &self.templates
    }

    /// The detector X-rays must come from.
    ///
    /// See [`Registration`] for an example.
    pub fn detector(&self) -> &Detector {
        &self.detector
    }

    /// The settings.
    ///
    /// See [`Registration`] for an example.
    pub fn config(&self) -> &RegistrationConfig {
        &self.config
    }
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
