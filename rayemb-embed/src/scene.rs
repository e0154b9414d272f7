//! Training scenes: a CT (or phantom) as the trainer renders it, attenuation split into soft
//! tissue and bone, with its bone mask, landmark points and weight, and its anatomy variants.

use std::sync::OnceLock;

use nalgebra::Point3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayemb_drr::{BONE_HU, HuConversion, MU_WATER, Mask, Siddon, Volume};
use rayemb_geom::{Camera, Detector};
use rayemb_image::{Image, IntensityModel, OutsideFov};
use rayemb_physics::{Decomposition, Display, MaterialCt, PhysicsConfig, simulate};
use serde::{Deserialize, Serialize};

use crate::anatomy::{AnatomyAugmentation, AnatomySource, AnatomyTransform, body_mask, variant};
use crate::augment::{Augmentation, degrade, random_view, uniform};
use crate::error::EmbedError;

/// How far [`TrainingScene::physical_view`] continues the body beyond the scan's ends (mm):
/// more than a C-arm's field reaches past any training CT's end.
pub const BODY_EXTENSION_MM: f64 = 200.0;

/// What the bone-contrast augmentation of a CT scene scales (see
/// [`TrainingScene::from_ct`]).
///
/// ```
/// assert_eq!("hu".parse::<rayemb_embed::BoneContrast>()?, rayemb_embed::BoneContrast::Hu);
/// # Ok::<(), rayemb_embed::EmbedError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BoneContrast {
    /// The attenuation of the bone mask's voxels.
    Labels,
    /// DiffDRR's convention (the paper's renderer): the HU of voxels above 350 HU.
    Hu,
}

impl std::str::FromStr for BoneContrast {
    type Err = EmbedError;

    fn from_str(s: &str) -> Result<Self, EmbedError> {
        match s {
            "labels" => Ok(Self::Labels),
            "hu" => Ok(Self::Hu),
            other => Err(EmbedError::Config { reason: format!("bone contrast {other:?}: expected labels or hu") }),
        }
    }
}

/// A CT prepared for training: attenuation split into soft tissue and bone (so that bone contrast
/// can be changed per view for the price of two renders), its bone mask, bone points to use as
/// landmarks, and the scene's weight when a step draws its scene.
///
/// ```
/// use rayemb_drr::{Mask, Phantom};
/// let p = Phantom::builder().dims([32, 32, 32]).build()?;
/// let scene = rayemb_embed::TrainingScene::new(&p.attenuation()?, &p.bone_mask(), 500, 0)?;
/// assert_eq!(scene.bone_points().len(), 500);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone)]
pub struct TrainingScene {
    soft: Volume<f32>,
    bone: Volume<f32>,
    mask: Mask,
    body: OnceLock<Mask>,
    /// The scene as materials, for physically simulated views; built on first use.
    materials: OnceLock<MaterialCt>,
    /// The same with the body continued beyond the scan's ends ([`BODY_EXTENSION_MM`]).
    extended: OnceLock<MaterialCt>,
    pub(crate) points: Vec<Point3<f64>>,
    pub(crate) isocenter: Point3<f64>,
    pub(crate) weight: f64,
}

impl TrainingScene {
    /// From an attenuation volume, its bone mask (same grid) and how many bone points to draw
    /// (CT world, voxel centres jittered within their voxel, seeded).
    ///
    /// See [`TrainingScene`] for an example.
    pub fn new(attenuation: &Volume<f32>, bone: &Mask, n_points: usize, seed: u64) -> Result<Self, EmbedError> {
        attenuation.check_same_grid(bone)?;
        if bone.count() == 0 {
            return Err(EmbedError::Training { reason: "the bone mask is empty".into() });
        }
        let points = bone.sample_points(n_points, seed)?;
        let mut soft = attenuation.clone();
        let mut hard = attenuation.clone();
        for ((s, h), b) in soft.data_mut().iter_mut().zip(hard.data_mut().iter_mut()).zip(bone.data()) {
            if *b {
                *s = 0.0;
            } else {
                *h = 0.0;
            }
        }
        Ok(Self {
            soft,
            bone: hard,
            mask: bone.clone(),
            body: OnceLock::new(),
            materials: OnceLock::new(),
            extended: OnceLock::new(),
            points,
            isocenter: attenuation.center(),
            weight: 1.0,
        })
    }

    /// A CT scene from HU and its bone mask (same grid): physical attenuation, with the bone
    /// contrast that views vary chosen by `contrast`.
    ///
    /// ```
    /// use rayemb_drr::Phantom;
    /// use rayemb_embed::{BoneContrast, TrainingScene};
    /// let p = Phantom::builder().dims([32, 32, 32]).build()?;
    /// let scene = TrainingScene::from_ct(p.hu(), &p.bone_mask(), BoneContrast::Hu, 100, 0)?;
    /// assert_eq!(scene.bone_points().len(), 100);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn from_ct(
        hu: &Volume<f32>,
        bone: &Mask,
        contrast: BoneContrast,
        n_points: usize,
        seed: u64,
    ) -> Result<Self, EmbedError> {
        let mu = HuConversion::physical().apply(hu)?;
        let scene = Self::new(&mu, bone, n_points, seed)?;
        match contrast {
            BoneContrast::Labels => Ok(scene),
            BoneContrast::Hu => {
                // DiffDRR scales HU strictly above its threshold; one HU is MU_WATER / 1000 of `mu`.
                let c = hu.map(|v| if v > BONE_HU { MU_WATER * v / 1000.0 } else { 0.0 });
                scene.with_contrast(&c)
            }
        }
    }

    /// The same scene with another part of the attenuation under the bone-contrast multiplier
    /// `m`: views become `attenuation + (m - 1) contrast` instead of `soft + m bone`. DiffDRR (the
    /// paper's renderer) multiplies the HU of voxels above 350 HU, not the attenuation of the
    /// labelled bones: its convention is `contrast = mu_water HU / 1000` on those voxels
    /// ([`BoneContrast::Hu`]). `contrast` must lie on the scene's grid, within
    /// `[0, attenuation]`. The landmark points stay the bone mask's.
    ///
    /// ```
    /// use rayemb_drr::Phantom;
    /// let p = Phantom::builder().dims([32, 32, 32]).build()?;
    /// let mu = p.attenuation()?;
    /// let scene = rayemb_embed::TrainingScene::new(&mu, &p.bone_mask(), 50, 0)?;
    /// let scene = scene.with_contrast(&mu.map(|v| 0.5 * v))?;
    /// assert_eq!(scene.bone_points().len(), 50);
    /// assert!(scene.with_contrast(&mu.map(|v| 2.0 * v + 1.0)).is_err());
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn with_contrast(mut self, contrast: &Volume<f32>) -> Result<Self, EmbedError> {
        self.soft.check_same_grid(contrast)?;
        let mut soft = self.soft.clone();
        for ((s, b), c) in soft.data_mut().iter_mut().zip(self.bone.data()).zip(contrast.data()) {
            let total = *s + *b;
            // The tolerance absorbs rounding in a contrast computed from the same HU.
            if !c.is_finite() || *c < 0.0 || *c > total * (1.0 + 1e-5) + 1e-12 {
                return Err(EmbedError::Training {
                    reason: format!("contrast voxel {c} is outside [0, attenuation {total}]"),
                });
            }
            *s = total - c.min(total);
        }
        self.soft = soft;
        self.bone = contrast.map(|c| c.max(0.0));
        Ok(self)
    }

    /// The scene's weight when a training step draws its scene (default 1; a scene of weight 2
    /// is drawn twice as often as one of weight 1).
    ///
    /// ```
    /// # use rayemb_drr::Phantom;
    /// # let p = Phantom::builder().dims([32, 32, 32]).build()?;
    /// let scene = rayemb_embed::TrainingScene::new(&p.attenuation()?, &p.bone_mask(), 5, 0)?.with_weight(2.0)?;
    /// assert_eq!(scene.weight(), 2.0);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn with_weight(mut self, weight: f64) -> Result<Self, EmbedError> {
        if !weight.is_finite() || weight <= 0.0 {
            return Err(EmbedError::Config { reason: format!("scene weight {weight} must be finite and > 0") });
        }
        self.weight = weight;
        Ok(self)
    }

    /// See [`with_weight`](Self::with_weight).
    pub fn weight(&self) -> f64 {
        self.weight
    }

    /// The landmark candidates (CT world, mm).
    ///
    /// See [`TrainingScene`] for an example.
    pub fn bone_points(&self) -> &[Point3<f64>] {
        &self.points
    }

    /// The bone mask (on the scene's grid).
    ///
    /// ```
    /// # use rayemb_drr::Phantom;
    /// # let p = Phantom::builder().dims([32, 32, 32]).build()?;
    /// let scene = rayemb_embed::TrainingScene::new(&p.attenuation()?, &p.bone_mask(), 5, 0)?;
    /// assert_eq!(scene.bone_mask().count(), p.bone_mask().count());
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn bone_mask(&self) -> &Mask {
        &self.mask
    }

    /// The centre the scene's views turn about (CT world, mm): the volume's centre.
    ///
    /// ```
    /// # use rayemb_drr::Phantom;
    /// # let p = Phantom::builder().dims([32, 32, 32]).build()?;
    /// let mu = p.attenuation()?;
    /// let scene = rayemb_embed::TrainingScene::new(&mu, &p.bone_mask(), 5, 0)?;
    /// assert_eq!(scene.isocenter(), mu.center());
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn isocenter(&self) -> Point3<f64> {
        self.isocenter
    }

    /// A variant of the scene drawn from `anatomy` by `seed` (another plausible patient: scaled,
    /// deformed, resampled at another spacing, perhaps truncated, with other tissue and bone
    /// densities, with or without what lies outside the body), with `n_points` bone points drawn
    /// from the variant's own bone mask, and the map from this scene's points to the variant's.
    /// A variant that keeps no bone is an error (draw another seed).
    ///
    /// ```
    /// use rayemb_drr::Phantom;
    /// use rayemb_embed::{AnatomyAugmentation, TrainingScene};
    /// let p = Phantom::builder().dims([32, 32, 32]).build()?;
    /// let scene = TrainingScene::new(&p.attenuation()?, &p.bone_mask(), 10, 0)?;
    /// let (v, map) = scene.augmented(&AnatomyAugmentation::default(), 100, 7)?;
    /// assert_eq!(v.bone_points().len(), 100);
    /// let p0 = scene.bone_points()[0];
    /// assert!((map.to_original(&map.to_variant(&p0)) - p0).norm() < 1e-6);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn augmented(
        &self,
        anatomy: &AnatomyAugmentation,
        n_points: usize,
        seed: u64,
    ) -> Result<(TrainingScene, AnatomyTransform), EmbedError> {
        anatomy.validate()?;
        let body = match self.body.get() {
            Some(b) => b,
            None => {
                let mut total = self.soft.clone();
                for (t, b) in total.data_mut().iter_mut().zip(self.bone.data()) {
                    *t += *b;
                }
                let _ = self.body.set(body_mask(&total)?);
                self.body.get().ok_or_else(|| EmbedError::Training { reason: "body mask".into() })?
            }
        };
        let src = AnatomySource { soft: &self.soft, bone: &self.bone, mask: &self.mask, body };
        let v = variant(&src, anatomy, seed)?;
        if v.mask.count() == 0 {
            return Err(EmbedError::Training { reason: format!("anatomy variant {seed} keeps no bone") });
        }
        let points = v.mask.sample_points(n_points, seed ^ 0x0b0e_5eed)?;
        let scene = TrainingScene {
            isocenter: v.soft.center(),
            soft: v.soft,
            bone: v.bone,
            mask: v.mask,
            body: OnceLock::new(),
            materials: OnceLock::new(),
            extended: OnceLock::new(),
            points,
            weight: self.weight,
        };
        Ok((scene, v.transform))
    }

    /// A simulated X-ray for evaluation: a random view of the scene drawn from `augmentation`
    /// (pose, bone contrast, blur, gamma, noise; the training distribution), rendered on
    /// `detector` (any size: blur and noise are in pixels of that size), from `seed`.
    ///
    /// ```
    /// use rayemb_drr::Phantom;
    /// use rayemb_embed::{Augmentation, TrainingScene};
    /// let p = Phantom::builder().dims([32, 32, 32]).build()?;
    /// let scene = TrainingScene::new(&p.attenuation()?, &p.bone_mask(), 10, 0)?;
    /// let det = rayemb_geom::Detector::square(48, 300.0, 1020.0)?;
    /// let (cam, img) = scene.synthetic_view(&Augmentation::default(), &det, 3)?;
    /// assert_eq!((img.height(), cam.detector().width()), (48, 48));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn synthetic_view(
        &self,
        augmentation: &Augmentation,
        detector: &Detector,
        seed: u64,
    ) -> Result<(Camera, Image), EmbedError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let view = random_view(&mut rng, augmentation, self.isocenter);
        let cam = Camera::new(*detector, view.world_to_camera());
        let m = uniform(&mut rng, augmentation.bone_multiplier) as f32;
        let data = degrade(&self.render(&cam, m)?, &mut rng, augmentation)?;
        Ok((cam, Image::new(detector.height(), detector.width(), data)?))
    }

    /// A physically simulated X-ray of `camera` (`rayemb_physics::simulate` under `config`,
    /// noise seeded by `seed`) as registration reads it: converted to line integrals by the
    /// intensity model its display implies, scaled to `[0, 1]` inside its field of view and
    /// filled outside it by `outside` (the encoder's [`EncoderConfig::outside_fov`](crate::EncoderConfig::outside_fov),
    /// as registration fills it), with the field of view's weights. With `body_extension` the body continues
    /// [`BODY_EXTENSION_MM`] beyond both ends of the scan
    /// ([`MaterialCt::with_body_extension`]), as a C-arm sees abdomen and thighs beside a
    /// pelvis CT where the templates show air.
    ///
    /// ```
    /// use rayemb_drr::Phantom;
    /// use rayemb_image::OutsideFov;
    /// use rayemb_physics::PhysicsConfig;
    /// let p = Phantom::builder().dims([32, 32, 32]).build()?;
    /// let scene = rayemb_embed::TrainingScene::new(&p.attenuation()?, &p.bone_mask(), 5, 0)?;
    /// let view = rayemb_geom::CArmPose::new(0.0, 0.0, 0.0, 850.0, scene.isocenter());
    /// let cam = rayemb_geom::Camera::new(rayemb_geom::Detector::square(32, 300.0, 1020.0)?, view.world_to_camera());
    /// let (img, fov) = scene.physical_view(&cam, &PhysicsConfig::default(), false, OutsideFov::Nearest, 1)?;
    /// assert!(img.max() <= 1.0 && img.min() >= 0.0 && fov.max() == 1.0);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn physical_view(
        &self,
        camera: &Camera,
        config: &PhysicsConfig,
        body_extension: bool,
        outside: OutsideFov,
        seed: u64,
    ) -> Result<(Image, Image), EmbedError> {
        let materials = match self.materials.get() {
            Some(m) => m,
            None => {
                // The scene's attenuation is physical (MU_WATER per water): back to HU.
                let total: Vec<f32> = self.soft.data().iter().zip(self.bone.data()).map(|(s, b)| s + b).collect();
                let hu = Volume::new(self.soft.dims(), total, *self.soft.voxel_to_world())?
                    .map(|mu| (mu / MU_WATER - 1.0) * 1000.0);
                let m = MaterialCt::new(&hu, Decomposition::default())?;
                self.materials.get_or_init(|| m)
            }
        };
        let materials = match (body_extension, self.extended.get()) {
            (false, _) => materials,
            (true, Some(m)) => m,
            (true, None) => {
                let m = materials.clone().with_body_extension(BODY_EXTENSION_MM, 3)?;
                self.extended.get_or_init(|| m)
            }
        };
        let xray = simulate(materials, camera, config, seed)?;
        let (h, w) = (xray.image.height(), xray.image.width());
        let fov = xray.field_of_view.weights(h, w)?;
        let model = match config.display {
            Display::Raw => IntensityModel::Raw { air_level: None },
            Display::Processed { invert: true, .. } => IntensityModel::Inverted,
            Display::Processed { .. } => IntensityModel::LineIntegral,
        };
        let lines = model.to_line_integrals(&xray.image, Some(&fov))?;
        let inside: Vec<f32> =
            lines.data().iter().zip(fov.data()).filter(|(_, w)| **w >= 0.5).map(|(v, _)| *v).collect();
        let (lo, hi) = inside.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| (a.min(*v), b.max(*v)));
        let span = (hi - lo).max(1e-6);
        let data = lines.data().iter().map(|v| ((v - lo) / span).clamp(0.0, 1.0)).collect();
        let mut image = Image::new(h, w, data)?;
        outside.fill(&mut image, &fov)?;
        Ok((image, fov))
    }

    /// The DRR `soft + bone_multiplier * bone` of `camera`.
    ///
    /// ```
    /// # use rayemb_drr::Phantom;
    /// # let p = Phantom::builder().dims([32, 32, 32]).build()?;
    /// let scene = rayemb_embed::TrainingScene::new(&p.attenuation()?, &p.bone_mask(), 5, 0)?;
    /// let view = rayemb_geom::CArmPose::new(0.0, 0.0, 0.0, 850.0, scene.isocenter());
    /// let cam = rayemb_geom::Camera::new(rayemb_geom::Detector::square(32, 300.0, 1020.0)?, view.world_to_camera());
    /// assert!(scene.render(&cam, 2.0)?.max() > scene.render(&cam, 1.0)?.max());
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn render(&self, camera: &Camera, bone_multiplier: f32) -> Result<Image, EmbedError> {
        let (soft, bone) = Siddon::default().render_pair(&self.soft, &self.bone, camera)?;
        let data = soft.data().iter().zip(bone.data()).map(|(a, b)| a + bone_multiplier * b).collect();
        Ok(Image::new(soft.height(), soft.width(), data)?)
    }
}
