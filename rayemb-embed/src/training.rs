//! Self-supervised training (the paper's Sec. 3 and 4.3): DRRs of a CT at random C-arm poses are
//! the queries, DRRs at the 18 x 18 template grid are the templates, bone points visible in the
//! query are the landmarks, and InfoNCE over all query pixels is the loss.

use std::path::Path;
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayemb_geom::{Camera, Detector, TemplateGrid};
use rayemb_physics::PhysicsRandomizer;
use serde::{Deserialize, Serialize};

use crate::anatomy::AnatomyAugmentation;
use crate::augment::{Augmentation, degrade, random_view, uniform};
use crate::encoder::{Encoder, EncoderConfig};
use crate::error::EmbedError;
use crate::loss::{gram_schmidt, subspace_info_nce_queries, subspace_similarity};
use crate::ops::SampleCells;
use crate::preprocess::Preprocess;
use crate::scene::TrainingScene;
use crate::weights::Weights;

mod adam;
mod checkpoint;
mod fixed_landmark;

pub use fixed_landmark::{FixedDetection, FixedLandmark, FixedLandmarkDetector, FixedLandmarkTrainer};

use adam::Adam;

/// Training settings. Defaults are the paper's where it says (4 templates per point, 40 points
/// per query, temperature 1e-4, Adam at 1e-4, gradient-norm clipping at 10) and this machine's
/// otherwise (6 queries per step, 128 x 128 images of a 300 mm detector at 1020 mm).
///
/// ```
/// let c = rayemb_embed::TrainConfig::default().with_steps(100).with_seed(3);
/// assert_eq!((c.steps, c.points_per_query, c.temperature), (100, 40, 1e-4));
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct TrainConfig {
    /// Optimiser steps.
    pub steps: usize,
    /// Queries per step.
    pub queries_per_step: usize,
    /// Bone points per query.
    pub points_per_query: usize,
    /// Templates per query (T).
    pub templates: usize,
    /// InfoNCE temperature.
    pub temperature: f64,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// The learning rate at the last step as a fraction of `learning_rate`, reached by cosine
    /// decay over `steps` (1: constant, the paper's setting). Records written before the field
    /// existed read as 1.
    #[serde(default = "constant_rate")]
    pub final_lr_fraction: f64,
    /// Gradient-norm clipping.
    pub grad_clip: f64,
    /// Seed of every random choice.
    pub seed: u64,
    /// Image side (must equal the encoder's input size).
    pub image_size: usize,
    /// Detector field of view (mm) and source-to-detector distance (mm).
    pub field_mm: f64,
    /// Source-to-detector distance (mm).
    pub sdd: f64,
    /// The template grid.
    pub grid: TemplateGrid,
    /// Query poses and degradations.
    pub augmentation: Augmentation,
    /// Validate every this many steps (0: never).
    pub validate_every: usize,
    /// Held-out validation views.
    pub validation_views: usize,
    /// Write a checkpoint every this many steps (0: only at the end).
    pub checkpoint_every: usize,
    /// Largest gap allowed between a point's projection and the image border for it to count
    /// as visible (px).
    pub margin_px: f64,
    /// Stop after this much wall time of this run (s), validating and checkpointing as at the
    /// last step; `None`: run all `steps`.
    pub time_budget_s: Option<f64>,
    /// Decay the learning rate over the time budget as well as over the steps: the cosine's
    /// progress is the larger of `step / steps` and `elapsed / time_budget_s`, so a run that its
    /// budget stops still ends at the final rate (fine-tuning a new CT "for 10 minutes"). The
    /// rates then depend on the machine's speed, so runs are repeatable only in their steps'
    /// data, not in their rates. Records written before the field existed read as `false`.
    #[serde(default)]
    pub decay_over_time_budget: bool,
    /// Pixel scale: views are rendered on a detector of `image_size · zoom` pixels over
    /// `field_mm`, and the encoder sees `image_size` windows of them (1: whole views; 2: pixels
    /// half the size, windows of half the field, placed around a random bone point that the
    /// step's queries and templates share). Records written before the field existed read as 1.
    #[serde(default = "whole_views")]
    pub zoom: usize,
    /// Anatomy augmentation (varied patients from each scene; see [`AnatomyAugmentation`]);
    /// `None`: the scenes as they are (the patient-specific recipe). Records written before the
    /// field existed read as `None`.
    #[serde(default)]
    pub anatomy: Option<AnatomyAugmentation>,
}

fn constant_rate() -> f64 {
    1.0
}

fn whole_views() -> usize {
    1
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: 1000,
            queries_per_step: 6,
            points_per_query: 40,
            templates: 4,
            temperature: 1e-4,
            learning_rate: 1e-4,
            final_lr_fraction: 1.0,
            grad_clip: 10.0,
            seed: 0,
            image_size: 128,
            field_mm: 300.0,
            sdd: 1020.0,
            grid: TemplateGrid::default(),
            augmentation: Augmentation::default(),
            validate_every: 100,
            validation_views: 8,
            checkpoint_every: 500,
            margin_px: 2.0,
            time_budget_s: None,
            decay_over_time_budget: false,
            zoom: 1,
            anatomy: None,
        }
    }
}

impl TrainConfig {
    /// Sets the number of steps (default `1000`).
    pub fn with_steps(mut self, steps: usize) -> Self {
        self.steps = steps;
        self
    }

    /// Sets the seed (default `0`).
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }

    /// Sets the learning rate and the temperature.
    ///
    /// ```
    /// let c = rayemb_embed::TrainConfig::default().with_optimiser(1e-3, 0.01);
    /// assert_eq!((c.learning_rate, c.temperature), (1e-3, 0.01));
    /// ```
    pub fn with_optimiser(mut self, learning_rate: f64, temperature: f64) -> Self {
        self.learning_rate = learning_rate;
        self.temperature = temperature;
        self
    }

    /// Sets the cosine decay's final fraction of the learning rate.
    ///
    /// ```
    /// let c = rayemb_embed::TrainConfig::default().with_steps(100).with_final_lr_fraction(0.1);
    /// assert!((c.learning_rate_at(0) - 1e-4).abs() < 1e-12 && (c.learning_rate_at(100) - 1e-5).abs() < 1e-12);
    /// ```
    pub fn with_final_lr_fraction(mut self, fraction: f64) -> Self {
        self.final_lr_fraction = fraction;
        self
    }

    /// Sets [`TrainConfig::zoom`] (default `1`).
    pub fn with_zoom(mut self, zoom: usize) -> Self {
        self.zoom = zoom;
        self
    }

    /// Sets [`TrainConfig::anatomy`] (default `None`).
    pub fn with_anatomy(mut self, anatomy: Option<AnatomyAugmentation>) -> Self {
        self.anatomy = anatomy;
        self
    }

    /// The learning rate of step `step` (0-based): cosine from `learning_rate` at 0 to
    /// `learning_rate · final_lr_fraction` at `steps`.
    ///
    /// ```
    /// let c = rayemb_embed::TrainConfig::default();
    /// assert_eq!(c.learning_rate_at(500), c.learning_rate); // constant by default
    /// ```
    pub fn learning_rate_at(&self, step: usize) -> f64 {
        self.learning_rate_at_progress(step as f64 / self.steps.max(1) as f64)
    }

    /// The learning rate at `progress` (0: start, 1: end of the schedule, clamped to [0, 1]).
    ///
    /// ```
    /// let c = rayemb_embed::TrainConfig::default().with_final_lr_fraction(0.1);
    /// assert!((c.learning_rate_at_progress(0.5) - c.learning_rate * 0.55).abs() < 1e-12);
    /// assert!((c.learning_rate_at_progress(2.0) - c.learning_rate * 0.1).abs() < 1e-12);
    /// ```
    pub fn learning_rate_at_progress(&self, progress: f64) -> f64 {
        let progress = if progress.is_nan() { 0.0 } else { progress.clamp(0.0, 1.0) };
        let f = self.final_lr_fraction;
        self.learning_rate * (f + (1.0 - f) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()))
    }

    /// The whole detector (`image_size · zoom` pixels over `field_mm`).
    /// Whether a run that began at `start` ends after step `step`: the schedule's last step,
    /// or the time budget spent.
    fn ends_at(&self, step: usize, start: Instant) -> bool {
        step == self.steps || self.time_budget_s.is_some_and(|b| start.elapsed().as_secs_f64() >= b)
    }

    /// Whether step `step` validates: every `validate_every` steps, and the run's last.
    fn validates_at(&self, step: usize, last: bool) -> bool {
        (self.validate_every > 0 && step.is_multiple_of(self.validate_every)) || last
    }

    fn detector(&self) -> Result<Detector, EmbedError> {
        Ok(Detector::square(self.image_size * self.zoom, self.field_mm, self.sdd)?)
    }
}

/// One query's supervision: its image, its points' true pixels in it, and each point's pixel in
/// each of the query's templates (or `None` where the template does not see it).
struct Sample {
    image: Vec<f32>,
    /// Which scene or anatomy variant the sample shows (distinct templates are told apart by
    /// it, their view and their window).
    source: u64,
    targets: Vec<(f64, f64)>,
    templates: Vec<TemplateWindow>,
    template_uv: Vec<Vec<Option<(f64, f64)>>>,
}

/// A step's queries and the milliseconds drawing them took.
type Drawn = (Vec<Sample>, f64);

/// A step's loss, its gradients and the forward and backward passes' milliseconds.
type Passes = (f64, GradStore, [f64; 2]);

/// A template that supervises queries: view `index` of the scene's grid and the window of it
/// the encoder sees, `origin` (row, col) being the window's top-left pixel in the whole view
/// ((0, 0) and the whole view without zoom), with the window's camera.
#[derive(Debug, Clone)]
struct TemplateWindow {
    index: usize,
    origin: (isize, isize),
    camera: Camera,
    /// The window's normalised pixels (`image_size` squared).
    pixels: Arc<Vec<f32>>,
}

/// A scene's template grid: the cameras, and the normalised DRRs, each rendered the first time a
/// step uses it (rendering all 324 up front costs minutes for a 1 mm CT, and anatomy variants
/// live for a few steps only).
struct SceneTemplates {
    cameras: Vec<Camera>,
    images: Vec<OnceLock<Arc<Vec<f32>>>>,
}

impl SceneTemplates {
    fn new(scene: &TrainingScene, grid: &TemplateGrid, detector: Detector) -> Result<Self, EmbedError> {
        let cameras: Vec<Camera> =
            grid.views(scene.isocenter)?.iter().map(|v| Camera::new(detector, v.world_to_camera())).collect();
        let images = cameras.iter().map(|_| OnceLock::new()).collect();
        Ok(Self { cameras, images })
    }

    fn image(&self, scene: &TrainingScene, index: usize) -> Result<Arc<Vec<f32>>, EmbedError> {
        if let Some(img) = self.images[index].get() {
            return Ok(img.clone());
        }
        let img = Arc::new(scene.render(&self.cameras[index], 1.0)?.normalized().into_data());
        // Another thread may have rendered the same template meanwhile: the same pixels.
        Ok(self.images[index].get_or_init(|| img).clone())
    }
}

/// A scene as a step sees it: a base scene or an anatomy variant of one, with its templates.
struct Prepared {
    source: u64,
    scene: TrainingScene,
    templates: SceneTemplates,
}

/// The anatomy variant in use: its index (steps `index · every ..`) and the variant.
type CurrentVariant = Option<(usize, Arc<Prepared>)>;

/// One JSON line of the metrics log.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StepRecord {
    /// Optimiser steps done.
    pub step: usize,
    /// Mean InfoNCE of this step.
    pub loss: f64,
    /// Median 2D error (px at the training size) of the validation views' points, when
    /// validated at this step.
    pub val_median_px: Option<f64>,
    /// Fraction of validation points within 5 px.
    pub val_within_5px: Option<f64>,
    /// Wall time since the start of this run (s).
    pub elapsed_s: f64,
    /// Time spent rendering and degrading this step's images (ms); after the first step of a
    /// run they are drawn on another thread during the previous step's passes, so this time
    /// overlaps theirs rather than adding to the step's.
    pub render_ms: f64,
    /// Time in the forward pass: encoder and loss (ms).
    pub forward_ms: f64,
    /// Time in the backward pass (ms).
    pub backward_ms: f64,
    /// Time in gradient clipping and the optimiser (ms).
    pub optimizer_ms: f64,
    /// The learning rate of this step's update. Records written before the field existed
    /// read as 0.
    #[serde(default)]
    pub learning_rate: f64,
}

/// Gradient-norm clipping at `config.grad_clip`, then one Adam step of `vars` at the schedule's
/// rate for step `step` of a run that began at `started` (the time budget's origin).
fn clipped_step(
    vars: &[Var],
    grads: &GradStore,
    adam: &mut Adam,
    config: &TrainConfig,
    step: usize,
    started: Option<Instant>,
) -> Result<(), EmbedError> {
    let mut g: Vec<Tensor> = Vec::with_capacity(vars.len());
    let mut norm2 = 0.0f64;
    for v in vars {
        let gi = match grads.get(v.as_tensor()) {
            Some(t) => t.detach(),
            None => v.as_tensor().zeros_like()?,
        };
        norm2 += gi.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        g.push(gi);
    }
    let norm = norm2.sqrt();
    if norm > config.grad_clip {
        let scale = config.grad_clip / norm;
        g = g.into_iter().map(|t| t * scale).collect::<candle_core::Result<_>>()?;
    }
    let mut progress = step as f64 / config.steps.max(1) as f64;
    if let (true, Some(budget), Some(started)) = (config.decay_over_time_budget, config.time_budget_s, started) {
        progress = progress.max(started.elapsed().as_secs_f64() / budget);
    }
    adam.lr = config.learning_rate_at_progress(progress);
    adam.step(vars, &g)
}

/// Trains an encoder on one or more scenes (CTs or phantoms): each step draws its queries and
/// templates from one scene, chosen at random.
///
/// ```no_run
/// use rayemb_drr::Phantom;
/// use rayemb_embed::{EncoderConfig, TrainConfig, Trainer, TrainingScene};
/// let p = Phantom::builder().build()?;
/// let scene = TrainingScene::new(&p.attenuation()?, &p.bone_mask(), 20_000, 0)?;
/// let mut t = Trainer::new(EncoderConfig::default(), TrainConfig::default().with_steps(10), [scene])?;
/// let log = t.run(None, |_| {})?;
/// assert_eq!(log.len(), 10);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub struct Trainer {
    encoder: Encoder,
    config: TrainConfig,
    scenes: Vec<Prepared>,
    detector: Detector,
    variant: Mutex<CurrentVariant>,
    validation: Vec<Sample>,
    vars: Vec<Var>,
    names: Vec<String>,
    adam: Adam,
    step: usize,
    device: Device,
    /// When the current [`Trainer::run`] began (the time budget's origin).
    started: Option<Instant>,
}

impl Trainer {
    /// A trainer with a freshly initialised encoder; renders the template grid once.
    ///
    /// See [`Trainer`] for an example.
    pub fn new(
        encoder: EncoderConfig,
        config: TrainConfig,
        scenes: impl IntoIterator<Item = TrainingScene>,
    ) -> Result<Self, EmbedError> {
        if config.templates == 0 || config.points_per_query == 0 || config.queries_per_step == 0 {
            return Err(EmbedError::Config { reason: "templates, points and queries per step must be > 0".into() });
        }
        let device = Device::Cpu;
        let encoder = Encoder::new(encoder, config.seed, &device)?;
        Self::with_encoder(encoder, config, scenes)
    }

    /// A trainer that continues from an existing encoder (fine-tuning), with fresh optimiser
    /// state.
    ///
    /// See [`Trainer`] for an example.
    pub fn with_encoder(
        encoder: Encoder,
        config: TrainConfig,
        scenes: impl IntoIterator<Item = TrainingScene>,
    ) -> Result<Self, EmbedError> {
        let input = encoder.config().input_size;
        if input != config.image_size {
            return Err(EmbedError::Config {
                reason: format!("encoder input {input} != training image size {}", config.image_size),
            });
        }
        let scenes: Vec<TrainingScene> = scenes.into_iter().collect();
        let rates = [config.learning_rate, config.final_lr_fraction];
        if rates.iter().any(|r| !r.is_finite() || *r < 0.0) {
            return Err(EmbedError::Config {
                reason: format!(
                    "learning_rate {} and final_lr_fraction {} must be finite and >= 0",
                    config.learning_rate, config.final_lr_fraction
                ),
            });
        }
        if scenes.is_empty() {
            return Err(EmbedError::Config { reason: "training needs at least one scene".into() });
        }
        if config.zoom == 0 {
            return Err(EmbedError::Config { reason: "zoom must be >= 1".into() });
        }
        if let Some(a) = &config.anatomy {
            a.validate()?;
        }
        let device = encoder.device();
        let detector = config.detector()?;
        let scenes = scenes
            .into_iter()
            .enumerate()
            .map(|(i, scene)| {
                let templates = SceneTemplates::new(&scene, &config.grid, detector)?;
                Ok(Prepared { source: i as u64, scene, templates })
            })
            .collect::<Result<Vec<_>, EmbedError>>()?;
        let (names, vars): (Vec<String>, Vec<Var>) =
            encoder.params.vars.iter().map(|(n, v)| (n.clone(), v.clone())).unzip();
        let adam = Adam::new(&vars, config.learning_rate)?;
        let mut t = Self {
            encoder,
            config,
            scenes,
            detector,
            variant: Mutex::new(None),
            validation: vec![],
            vars,
            names,
            adam,
            step: 0,
            device,
            started: None,
        };
        // Held-out views from a seed no training step uses.
        let mut rng = ChaCha8Rng::seed_from_u64(t.config.seed ^ 0x005e_ed0f_7a11_da7a);
        t.validation = (0..t.config.validation_views)
            .map(|i| {
                let scene = &t.scenes[i % t.scenes.len()];
                let templates = t.pick_templates(&mut rng, scene);
                let (focus, windows) = t.windows(&mut rng, scene, &templates)?;
                t.sample(&mut rng, scene, focus, &windows)
            })
            .collect::<Result<_, _>>()?;
        Ok(t)
    }

    /// The encoder being trained.
    ///
    /// See [`Trainer`] for an example.
    pub fn encoder(&self) -> &Encoder {
        &self.encoder
    }

    /// Steps done so far.
    ///
    /// See [`Trainer`] for an example.
    pub fn steps_done(&self) -> usize {
        self.step
    }

    fn visible(&self, uv: &nalgebra::Point2<f64>) -> bool {
        let (s, m) = (self.config.image_size as f64, self.config.margin_px);
        uv.x >= m && uv.y >= m && uv.x < s - m && uv.y < s - m
    }

    /// `templates` distinct random template views.
    fn pick_templates(&self, rng: &mut ChaCha8Rng, scene: &Prepared) -> Vec<usize> {
        let mut templates = Vec::with_capacity(self.config.templates);
        let n = scene.templates.cameras.len();
        while templates.len() < self.config.templates.min(n) {
            let t = rng.random_range(0..n);
            if !templates.contains(&t) {
                templates.push(t);
            }
        }
        templates
    }

    /// The windows of `templates` that a step's queries see; with zoom, also the bone point
    /// (CT world) they are placed around, which the queries' windows share.
    fn windows(
        &self,
        rng: &mut ChaCha8Rng,
        scene: &Prepared,
        templates: &[usize],
    ) -> Result<(Option<Point3<f64>>, Vec<TemplateWindow>), EmbedError> {
        let cameras = &scene.templates.cameras;
        if self.config.zoom == 1 {
            let whole = |&index: &usize| {
                let pixels = scene.templates.image(&scene.scene, index)?;
                Ok(TemplateWindow { index, origin: (0, 0), camera: cameras[index], pixels })
            };
            return Ok((None, templates.iter().map(whole).collect::<Result<_, EmbedError>>()?));
        }
        let points = &scene.scene.points;
        let focus = points[rng.random_range(0..points.len())];
        let windows = templates
            .iter()
            .map(|&index| {
                let (camera, origin) = self.window_around(rng, &cameras[index], &focus)?;
                let whole = scene.templates.image(&scene.scene, index)?;
                let w = self.config.image_size * self.config.zoom;
                let (row, col) = (origin.0 as usize, origin.1 as usize);
                let pixels = Arc::new(crate::preprocess::window(&whole, w, (row, col), self.config.image_size)?);
                Ok(TemplateWindow { index, origin, camera, pixels })
            })
            .collect::<Result<_, EmbedError>>()?;
        Ok((Some(focus), windows))
    }

    /// A window of `whole` (a camera of the whole detector) placed around `focus`'s projection,
    /// jittered by up to a quarter of the window and kept inside the detector; its camera and
    /// origin (row, col).
    fn window_around(
        &self,
        rng: &mut ChaCha8Rng,
        whole: &Camera,
        focus: &Point3<f64>,
    ) -> Result<(Camera, (isize, isize)), EmbedError> {
        let s = self.config.image_size as f64;
        let last = (self.config.image_size * (self.config.zoom - 1)) as f64;
        let centre = whole.project(focus).map_or((last / 2.0 + s / 2.0, last / 2.0 + s / 2.0), |uv| (uv.x, uv.y));
        let mut corner =
            |c: f64| (c - s / 2.0 + rng.random_range(-s / 4.0..=s / 4.0)).round().clamp(0.0, last) as isize;
        let col = corner(centre.0);
        let row = corner(centre.1);
        let size = self.config.image_size;
        let det = whole.detector().cropped(row, col, size, size)?;
        Ok((Camera::new(det, *whole.world_to_camera()), (row, col)))
    }

    /// Draws one query: pose, image, visible points; `templates` are its template windows and
    /// `focus` (with zoom) the bone point its window is placed around.
    fn sample(
        &self,
        rng: &mut ChaCha8Rng,
        scene: &Prepared,
        focus: Option<Point3<f64>>,
        templates: &[TemplateWindow],
    ) -> Result<Sample, EmbedError> {
        let a = &self.config.augmentation;
        let data = &scene.scene;
        for _attempt in 0..20 {
            let view = random_view(rng, a, data.isocenter);
            let whole = Camera::new(self.detector, view.world_to_camera());
            let cam = match &focus {
                None => whole,
                Some(f) => self.window_around(rng, &whole, f)?.0,
            };
            // A physically simulated view is rendered first: its points must lie in its field
            // of view. (Only drawn for when asked, so that runs without physics stay as they were.)
            let physical = if a.physics > 0.0 && rng.random::<f64>() < a.physics {
                let config = PhysicsRandomizer::default().sample(&data.points, cam.detector().width(), rng.random())?;
                let extended = a.body_extension > 0.0 && rng.random::<f64>() < a.body_extension;
                let outside = self.encoder.config().outside_fov;
                Some(data.physical_view(&cam, &config, extended, outside, rng.random())?)
            } else {
                None
            };
            let in_fov = |uv: &nalgebra::Point2<f64>| {
                physical.as_ref().is_none_or(|(_, fov)| {
                    let (r, c) = (uv.y.max(0.0) as usize, uv.x.max(0.0) as usize);
                    fov.get(r.min(fov.height() - 1), c.min(fov.width() - 1)) >= 0.5
                })
            };
            let mut targets = Vec::new();
            let mut points = Vec::new();
            let pts = &data.points;
            for _ in 0..self.config.points_per_query * 20 {
                if targets.len() == self.config.points_per_query {
                    break;
                }
                let p = pts[rng.random_range(0..pts.len())];
                if let Some(uv) = cam.project(&p).filter(|uv| self.visible(uv) && in_fov(uv)) {
                    targets.push((uv.x, uv.y));
                    points.push(p);
                }
            }
            if targets.len() < self.config.points_per_query {
                continue;
            }
            let image = match physical {
                Some((image, _)) => image.into_data(),
                None => {
                    let m = uniform(rng, a.bone_multiplier) as f32;
                    degrade(&data.render(&cam, m)?, rng, a)?
                }
            };
            let templates = templates.to_vec();
            let template_uv = points
                .iter()
                .map(|p| {
                    templates
                        .iter()
                        .map(|t| t.camera.project(p).filter(|uv| self.visible(uv)).map(|uv| (uv.x, uv.y)))
                        .collect()
                })
                .collect();
            return Ok(Sample { image, source: scene.source, targets, templates, template_uv });
        }
        Err(EmbedError::Training { reason: "no view with enough visible bone points in 20 tries".into() })
    }

    /// The raw embeddings of a batch of images (`B x h x w x D`).
    fn embed_batch(&self, images: &[&[f32]]) -> Result<Tensor, EmbedError> {
        let s = self.config.image_size;
        let flat: Vec<f32> = images.iter().flat_map(|i| i.iter().copied()).collect();
        let x = Tensor::from_vec(flat, (images.len(), s, s), &self.device)?;
        Ok(self.encoder.forward(&x)?)
    }

    /// The mean InfoNCE of `samples` (a differentiable scalar) and, per sample, the similarity
    /// maps (`N x P`) for measuring localisation.
    fn loss(&self, samples: &[Sample], with_similarity: bool) -> Result<(Tensor, Vec<Tensor>), EmbedError> {
        let s = self.config.image_size;
        let mut images: Vec<&[f32]> = samples.iter().map(|x| x.image.as_slice()).collect();
        // Each distinct template is embedded once, however many queries use it.
        let mut distinct: Vec<(u64, usize, (isize, isize))> =
            samples.iter().flat_map(|x| x.templates.iter().map(|t| (x.source, t.index, t.origin))).collect();
        distinct.sort_unstable();
        distinct.dedup();
        for key in &distinct {
            let pixels = samples
                .iter()
                .filter(|x| x.source == key.0)
                .flat_map(|x| x.templates.iter())
                .find(|t| (t.index, t.origin) == (key.1, key.2))
                .map(|t| t.pixels.as_slice())
                .ok_or_else(|| EmbedError::Training { reason: "template window lost".into() })?;
            images.push(pixels);
        }
        let raw = self.embed_batch(&images)?;
        let (_, h, w, d) = raw.dims4()?;
        let stride = (s / h) as f64;
        let (nq, tpl) = (samples.len(), self.config.templates);
        // Every query's points in one batch: their template reads, bases and losses are each
        // one graph node (per-query narrows of `raw` each cost a zero-filled gradient of it).
        let total_points: usize = samples.iter().map(|x| x.targets.len()).sum();
        let mut reads = Vec::with_capacity(total_points * tpl);
        let mut mask = Vec::with_capacity(total_points * tpl);
        let (mut slots, mut targets, mut weights) = (vec![], vec![], vec![]);
        for (q, x) in samples.iter().enumerate() {
            let template_slots = x
                .templates
                .iter()
                .map(|t| {
                    distinct
                        .binary_search(&(x.source, t.index, t.origin))
                        .map(|i| nq + i)
                        .map_err(|_| EmbedError::Training { reason: "template index".into() })
                })
                .collect::<Result<Vec<_>, _>>()?;
            let visible: Vec<bool> = x.template_uv.iter().map(|p| p.iter().any(Option::is_some)).collect();
            let count = visible.iter().filter(|v| **v).count().max(1) as f32;
            for (p, vis) in x.template_uv.iter().zip(&visible) {
                for k in 0..tpl {
                    let read = template_slots.get(k).zip(p.get(k).copied().flatten());
                    mask.push(f32::from(u8::from(read.is_some())));
                    reads.push(read.map(|(slot, uv)| (*slot, uv)));
                }
                weights.push(f32::from(u8::from(*vis)) / (count * nq as f32));
            }
            slots.extend(std::iter::repeat_n(q as u32, x.targets.len()));
            targets.extend(
                x.targets
                    .iter()
                    .map(|(u, v)| ((v.floor() as usize).min(s - 1) * s + (u.floor() as usize).min(s - 1)) as u32),
            );
        }
        let n = targets.len();
        let f = raw.apply_op1(SampleCells::new(&reads, (n, tpl), (h, w), stride))?; // N x T x D
        let basis = gram_schmidt(&f, &Tensor::from_vec(mask, (n, tpl), &self.device)?)?;
        let per_point = subspace_info_nce_queries(&basis, &raw, &slots, (s, s), &targets, self.config.temperature)?;
        let total = (per_point * Tensor::from_vec(weights, n, &self.device)?)?.sum_all()?;
        let mut sims = Vec::new();
        if with_similarity {
            let mut start = 0;
            for (q, x) in samples.iter().enumerate() {
                let cells = raw.narrow(0, q, 1)?;
                let query = Encoder::upsample_to_pixels(&cells, s, s)?.reshape((s * s, d))?;
                sims.push(subspace_similarity(&basis.narrow(0, start, x.targets.len())?, &query)?);
                start += x.targets.len();
            }
        }
        Ok((total, sims))
    }

    /// The mean InfoNCE on the held-out validation views (fixed for a run's seed).
    ///
    /// See [`Trainer`] for an example.
    pub fn validation_loss(&self) -> Result<f64, EmbedError> {
        let mut total = 0.0;
        for chunk in self.validation.chunks(2) {
            total += self.loss(chunk, false)?.0.to_scalar::<f32>()? as f64 * chunk.len() as f64;
        }
        Ok(total / self.validation.len().max(1) as f64)
    }

    /// Median 2D error (px) and fraction within 5 px of the argmax on the validation views.
    ///
    /// See [`Trainer`] for an example.
    pub fn validate(&self) -> Result<(f64, f64), EmbedError> {
        let s = self.config.image_size;
        let mut errors = Vec::new();
        for chunk in self.validation.chunks(2) {
            let (_, sims) = self.loss(chunk, true)?;
            for (x, sim) in chunk.iter().zip(&sims) {
                let rows = sim.to_vec2::<f32>()?;
                for (row, (u, v)) in rows.iter().zip(&x.targets) {
                    let best = row
                        .iter()
                        .enumerate()
                        .fold((0, f32::NEG_INFINITY), |b, (i, v)| if *v > b.1 { (i, *v) } else { b })
                        .0;
                    let (bu, bv) = ((best % s) as f64 + 0.5, (best / s) as f64 + 0.5);
                    errors.push(((bu - u).powi(2) + (bv - v).powi(2)).sqrt());
                }
            }
        }
        errors.sort_by(f64::total_cmp);
        let median = errors.get(errors.len() / 2).copied().unwrap_or(f64::NAN);
        let within = errors.iter().filter(|e| **e <= 5.0).count() as f64 / errors.len().max(1) as f64;
        Ok((median, within))
    }

    /// Draws step `step`'s queries (their poses, images and points) and the time it took (ms).
    /// Each step's randomness depends only on (seed, step), so a resumed run draws the same
    /// queries, and the next step's can be drawn while this one's passes run.
    fn draw(&self, step: usize) -> Result<Drawn, EmbedError> {
        let t0 = Instant::now();
        let mut rng = ChaCha8Rng::seed_from_u64(self.config.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ step as u64);
        let variant;
        let scene = match &self.config.anatomy {
            None => &self.scenes[self.pick_scene(&mut rng)],
            Some(a) => {
                variant = self.variant_for(a, step / a.every)?;
                &*variant
            }
        };
        // One set of templates for the step's queries: each query still sees T random templates,
        // and the encoder runs on T images instead of T per query.
        let templates = self.pick_templates(&mut rng, scene);
        let (focus, windows) = self.windows(&mut rng, scene, &templates)?;
        let samples = (0..self.config.queries_per_step)
            .map(|_| self.sample(&mut rng, scene, focus, &windows))
            .collect::<Result<Vec<_>, _>>()?;
        Ok((samples, t0.elapsed().as_secs_f64() * 1e3))
    }

    /// A scene index drawn by the scenes' weights (uniformly when they are equal, with the draw
    /// runs before weights existed made).
    fn pick_scene(&self, rng: &mut ChaCha8Rng) -> usize {
        let w0 = self.scenes[0].scene.weight;
        if self.scenes.iter().all(|s| s.scene.weight == w0) {
            return rng.random_range(0..self.scenes.len());
        }
        let total: f64 = self.scenes.iter().map(|s| s.scene.weight).sum();
        let mut r = rng.random_range(0.0..total);
        for (i, s) in self.scenes.iter().enumerate() {
            if r < s.scene.weight {
                return i;
            }
            r -= s.scene.weight;
        }
        self.scenes.len() - 1
    }

    /// Anatomy variant `index` (shared by `every` consecutive steps): its scene and its anatomy
    /// depend only on (seed, index), so a resumed run rebuilds the same one.
    fn variant_for(&self, a: &AnatomyAugmentation, index: usize) -> Result<Arc<Prepared>, EmbedError> {
        let mut current =
            self.variant.lock().map_err(|_| EmbedError::Training { reason: "variant lock poisoned".into() })?;
        if let Some((i, v)) = current.as_ref()
            && *i == index
        {
            return Ok(v.clone());
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.config.seed.wrapping_mul(0xa076_1d64_78bd_642f) ^ index as u64);
        let base = &self.scenes[self.pick_scene(&mut rng)];
        let n_points = base.scene.points.len().max(1000);
        let mut last = None;
        // A variant can crop all bone out of view; a few seeds in a row all doing so is rare.
        for _attempt in 0..8 {
            match base.scene.augmented(a, n_points, rng.random()) {
                Ok((scene, _)) => {
                    let templates = SceneTemplates::new(&scene, &self.config.grid, self.detector)?;
                    let v = Arc::new(Prepared { source: (1 << 40) + index as u64, scene, templates });
                    *current = Some((index, v.clone()));
                    return Ok(v);
                }
                Err(e) => last = Some(e),
            }
        }
        Err(last.unwrap_or_else(|| EmbedError::Training { reason: "no anatomy variant".into() }))
    }

    /// The forward and backward passes of one step's queries: the loss, its gradients and the
    /// two passes' times (ms).
    fn passes(&self, samples: &[Sample]) -> Result<Passes, EmbedError> {
        let t1 = Instant::now();
        let (loss, _) = self.loss(samples, false)?;
        let value = loss.to_scalar::<f32>()? as f64;
        if !value.is_finite() {
            return Err(EmbedError::Training { reason: format!("loss is {value} at step {}", self.step) });
        }
        let t2 = Instant::now();
        let grads = loss.backward()?;
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        Ok((value, grads, [ms(t1, t2), ms(t2, Instant::now())]))
    }

    /// Gradient-norm clipping and the optimiser step; returns its time (ms).
    fn apply(&mut self, grads: &GradStore) -> Result<f64, EmbedError> {
        let t3 = Instant::now();
        clipped_step(&self.vars, grads, &mut self.adam, &self.config, self.step, self.started)?;
        self.step += 1;
        Ok(t3.elapsed().as_secs_f64() * 1e3)
    }

    /// One step's passes with the next step's queries drawn meanwhile on another thread
    /// (rendering then fills the cores the passes leave idle); returns the passes' result and
    /// the next step's queries (`None` after the last step).
    fn passes_drawing_next(&self, samples: &[Sample]) -> Result<(Passes, Option<Drawn>), EmbedError> {
        let next = self.step + 1;
        std::thread::scope(|scope| {
            let drawing = (next < self.config.steps).then(|| scope.spawn(|| self.draw(next)));
            let passes = self.passes(samples)?;
            let drawn = match drawing {
                Some(h) => Some(h.join().map_err(|_| EmbedError::Training {
                    reason: format!("the thread drawing step {next}'s queries panicked"),
                })??),
                None => None,
            };
            Ok((passes, drawn))
        })
    }

    /// Runs until `config.steps` steps are done, validating and checkpointing as configured
    /// (checkpoints to `checkpoint` when given), calling `on_step` with every record.
    ///
    /// See [`Trainer`] for an example.
    pub fn run(
        &mut self,
        checkpoint: Option<&Path>,
        mut on_step: impl FnMut(&StepRecord),
    ) -> Result<Vec<StepRecord>, EmbedError> {
        let start = Instant::now();
        self.started = Some(start);
        let mut log = Vec::new();
        let mut drawn = if self.step < self.config.steps { Some(self.draw(self.step)?) } else { None };
        while let Some((samples, render_ms)) = drawn.take() {
            let ((loss, grads, [forward_ms, backward_ms]), next) = self.passes_drawing_next(&samples)?;
            drawn = next;
            let optimizer_ms = self.apply(&grads)?;
            let mut rec = self.record(start, loss, [render_ms, forward_ms, backward_ms, optimizer_ms]);
            let last = self.config.ends_at(self.step, start);
            if self.config.validates_at(self.step, last) {
                let (m, w) = self.validate()?;
                rec.val_median_px = Some(m);
                rec.val_within_5px = Some(w);
            }
            let ce = self.config.checkpoint_every;
            if let Some(path) = checkpoint
                && ((ce > 0 && self.step.is_multiple_of(ce)) || last)
            {
                self.save_checkpoint(path)?;
            }
            on_step(&rec);
            log.push(rec);
            if last {
                break;
            }
        }
        Ok(log)
    }

    /// The record of the step just applied, without validation: `ms` are the rendering,
    /// forward, backward and optimiser times.
    fn record(
        &self,
        start: Instant,
        loss: f64,
        [render_ms, forward_ms, backward_ms, optimizer_ms]: [f64; 4],
    ) -> StepRecord {
        StepRecord {
            step: self.step,
            loss,
            val_median_px: None,
            val_within_5px: None,
            elapsed_s: start.elapsed().as_secs_f64(),
            render_ms,
            forward_ms,
            backward_ms,
            optimizer_ms,
            learning_rate: self.adam.lr,
        }
    }

    /// Times the training step alone: draws one step's queries and templates, then runs the
    /// forward pass, the backward pass and the optimiser on them `repeats` times (updating the
    /// weights each time), with nothing drawn meanwhile, so the records' `forward_ms`,
    /// `backward_ms` and `optimizer_ms` are the step's own cost on an otherwise idle machine
    /// (in [`run`](Self::run) the next step's rendering shares the cores). For comparing the
    /// step with other implementations (`scripts/step-time-vs-torch`); not for training.
    ///
    /// ```no_run
    /// # use rayemb_drr::Phantom;
    /// # use rayemb_embed::{EncoderConfig, TrainConfig, Trainer, TrainingScene};
    /// # let p = Phantom::builder().build()?;
    /// # let scene = TrainingScene::new(&p.attenuation()?, &p.bone_mask(), 20_000, 0)?;
    /// let mut t = Trainer::new(EncoderConfig::default(), TrainConfig::default(), [scene])?;
    /// let records = t.time_steps(5)?;
    /// assert!(records.iter().all(|r| r.forward_ms > 0.0 && r.backward_ms > 0.0));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn time_steps(&mut self, repeats: usize) -> Result<Vec<StepRecord>, EmbedError> {
        let start = Instant::now();
        self.started = Some(start);
        let (samples, render_ms) = self.draw(self.step)?;
        let mut log = Vec::with_capacity(repeats);
        for _ in 0..repeats {
            let (loss, grads, [forward_ms, backward_ms]) = self.passes(&samples)?;
            let optimizer_ms = self.apply(&grads)?;
            log.push(self.record(start, loss, [render_ms, forward_ms, backward_ms, optimizer_ms]));
        }
        Ok(log)
    }

    /// The trained weights, with a record of the training.
    ///
    /// See [`Trainer`] for an example.
    pub fn weights(&self, data: &str) -> Weights {
        Weights {
            encoder: self.encoder.clone(),
            preprocess: Preprocess::default().with_zoom(self.config.zoom),
            training: {
                let mut record = serde_json::json!({
                    "data": data,
                    "steps": self.step,
                    "config": self.config,
                });
                // An encoder trained on varied resolutions renders its templates from any CT at
                // about the middle of that range (Weights::template_downsample_for).
                if let (Some(a), Some(r)) = (&self.config.anatomy, record.as_object_mut()) {
                    r.insert(
                        "template_spacing_mm".into(),
                        serde_json::json!(0.5 * (a.spacing_mm[0] + a.spacing_mm[1])),
                    );
                }
                record
            },
        }
    }
}
