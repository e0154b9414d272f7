//! 2D/3D registration, the paper's whole pipeline: ray-embedding landmarks of bone points
//! ([`crate::landmarks`]), the C-arm pose from them by EPnP inside MAGSAC++ ([`crate::pnp`]), and
//! multi-scale NCC refinement of that pose against DRRs ([`crate::refine`]).
//!
//! [`Registration::new`] does the per-CT work once, before surgery (templates, the points'
//! template embeddings, the refinement volumes); [`Registration::register`] then takes one X-ray
//! and returns the pose.

use std::time::Instant;

use nalgebra::{Point2, Point3};

use crate::drr::{Mask, Renderer, Siddon, Volume};
use crate::embed::Weights;
use crate::error::RayembError;
use crate::geom::{Camera, Detector, Pose};
use crate::image::Image;
use crate::landmarks::{SimilarityMap, Templates, detect, similarity_maps};
use crate::pnp::{Correspondences, Intrinsics, PnpError, PnpResult, PnpSolver};
use crate::prepared::PreparedCt;
use crate::refine::{Alignment, RefineRun, Refinement, Refiner, global_ncc};
use crate::subspace::{TemplateBank, TtaConfig};
use crate::xray::{WorkingXray, Xray};

mod multi_view;

pub use crate::config::{AlignmentCheck, MAX_BANK_ENTRIES, PrepareConfig, RegistrationConfig, SearchStarts};
pub use crate::result::{Hypothesis, PoseEstimate, RegistrationResult, Timings, Warning};
pub use multi_view::{MultiViewResult, View, ViewResult};

/// A PnP start carried through refinement.
struct Finished {
    refinement: Option<Refinement>,
    pose: Pose,
    /// The agreement check, run at once only when there is no refinement to judge the pose by
    /// (otherwise only for the pose chosen).
    agreement: Option<f64>,
}

/// Whether hypothesis `a` fits the X-ray better than `b`: by the similarity of their refined
/// poses at the finest refinement level (the objective itself, at a finer resolution than the
/// agreement check's), by agreement when not refined.
fn better(a: &Finished, b: &Finished) -> bool {
    match (&a.refinement, &b.refinement) {
        (Some(ra), Some(rb)) => ra.similarity > rb.similarity,
        _ => a.agreement > b.agreement,
    }
}

/// The warnings of the confidence checks that `config` turns on, for a pose whose refinement
/// ended at `checked` (its check similarity and drop; `None` without refinement) and whose tile
/// check found `alignment`: [`Warning::LowSimilarity`], [`Warning::FlatSimilarity`],
/// [`Warning::Misaligned`], in that order. One view's and each view of several alike.
fn confidence_warnings(
    config: &RegistrationConfig,
    checked: Option<(f64, f64)>,
    alignment: Option<&Alignment>,
) -> Vec<Warning> {
    let mut warnings = Vec::new();
    if let Some((similarity, drop)) = checked {
        if let Some(threshold) = config.low_similarity
            && similarity < threshold
        {
            warnings.push(Warning::LowSimilarity { similarity, threshold });
        }
        if let Some(threshold) = config.flat_similarity
            && drop < threshold
        {
            warnings.push(Warning::FlatSimilarity { drop, threshold });
        }
    }
    if let (Some(check), Some(a)) = (&config.alignment_check, alignment)
        && check.flags(a)
    {
        warnings.push(Warning::Misaligned {
            aligned: a.aligned,
            tiles: a.tiles,
            min_aligned: check.min_aligned,
            min_tiles: check.min_tiles,
        });
    }
    warnings
}

/// A refined start and its tile check (`None` when the check is off).
type Checked = (Finished, Option<Alignment>);

/// [`better`], except that a pose on a sharp similarity peak beats one on a flat peak
/// (`flat`: [`RegistrationConfig::flat_similarity`]) whatever their similarities: on X-rays
/// unlike the CT's DRRs (scatter, the body beyond the scan), a wrong pose that fits the fog or
/// the outline can score higher than the right one, but not as sharply.
fn sharper_or_better(a: &Finished, b: &Finished, flat: Option<f64>) -> bool {
    if let (Some(t), Some(ra), Some(rb)) = (flat, &a.refinement, &b.refinement) {
        let (sharp_a, sharp_b) = (ra.check_drop >= t, rb.check_drop >= t);
        if sharp_a != sharp_b {
            return sharp_a;
        }
    }
    better(a, b)
}

/// Two refinement starts whose best poses after the coarse levels put the CT's centre closer
/// than this (mm, camera frame) and differ by less than [`SAME_BASIN_RAD`] in rotation have
/// found one optimum: a restart rather than a rival ([`RegistrationConfig::prune_hypotheses`]).
/// Wide enough for the depth the coarse levels leave open (a few millimetres), far below the
/// tens of millimetres and degrees between a wrong consensus and the right one.
const SAME_BASIN_MM: f64 = 10.0;

/// See [`SAME_BASIN_MM`]: 2 degrees.
const SAME_BASIN_RAD: f64 = 2.0 * std::f64::consts::PI / 180.0;

/// Whether poses `a` and `b` (CT world -> camera) are one optimum, as registration counts its
/// refinement starts and the pose search's: they put `center` (CT world, mm; registration uses
/// the CT's centre) within 10 mm of each other in the camera frame and differ by less than 2
/// degrees in rotation.
///
/// ```
/// use rayemb::geom::{Pose, nalgebra::{Point3, Vector3}};
/// let a = Pose::from_axis_angle(Vector3::zeros(), Vector3::new(0.0, 0.0, 850.0));
/// let b = Pose::from_axis_angle(Vector3::new(0.0, 0.01, 0.0), Vector3::new(4.0, 0.0, 850.0));
/// assert!(rayemb::registration::same_basin(&a, &b, &Point3::origin()));
/// let far = Pose::from_axis_angle(Vector3::zeros(), Vector3::new(0.0, 0.0, 870.0));
/// assert!(!rayemb::registration::same_basin(&a, &far, &Point3::origin()));
/// ```
pub fn same_basin(a: &Pose, b: &Pose, center: &Point3<f64>) -> bool {
    let (rotation, _) = a.distance(b);
    (a.apply(center) - b.apply(center)).norm() < SAME_BASIN_MM && rotation < SAME_BASIN_RAD
}

/// `result`, a solve on the landmarks `subset` (indices into `n` landmarks), with its weights
/// spread back to landmark order.
fn in_landmark_order(mut result: PnpResult, subset: &[usize], n: usize) -> PnpResult {
    let mut weights = vec![0.0; n];
    for (w, &i) in result.weights.iter().zip(subset) {
        weights[i] = *w;
    }
    result.weights = weights;
    result
}

/// Agreement below this is a [`Warning::NegativeAgreement`].
const AGREEMENT_WARNING: f64 = 0.0;

/// Fewer PnP inliers than this fraction of the landmarks is a [`Warning::FewInliers`].
const INLIER_WARNING: f64 = 0.2;

/// The agreement check renders at this fraction of the working resolution.
const CHECK_SCALE: usize = 4;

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
/// let weights = Weights::load("../weights/phantoms.safetensors")?;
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
/// let err = mtre(reg.points(), &truth, &result.pose())?;
/// assert!(err < 2.0, "mTRE {err} mm");
///
/// // A landmark of the first TTA round lies at the peak of its point's similarity map.
/// let l = result.landmarks.iter().find(|l| l.round == 0).expect("a first-round landmark");
/// let map = &reg.similarity_maps(&rayemb::Xray::new(xray.clone()), &[l.point])?[0];
/// let (peak, value) = map.peak().expect("a non-empty map");
/// assert!((peak - l.pixel).norm() < 3.0 && (value - l.similarity).abs() < 0.05);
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
/// let weights = Weights::load("weights/cxr.safetensors")?;
/// let detector = Detector::square(256, 300.0, 1020.0)?;                     // the C-arm's
/// let reg = Registration::new(weights, &ct, &bone, &detector, RegistrationConfig::default())?;
/// # let xray = Image::new(256, 256, vec![0.0; 256 * 256])?;
/// let result = reg.register(&xray)?;                                       // line integrals, row 0 at the top
/// println!("CT world -> camera: {:?}", result.pose());
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug)]
pub struct Registration {
    weights: Weights,
    /// The X-rays' detector, as given.
    detector: Detector,
    /// The same detector at the working resolution.
    working: Detector,
    templates: Templates,
    /// The templates' physical attenuation: the agreement check's DRRs.
    attenuation: Volume<f32>,
    /// The bone fraction of each voxel of `attenuation`'s grid.
    bone: Volume<f32>,
    points: Vec<Point3<f64>>,
    bank: TemplateBank,
    /// The config's search and solver with its seed, built once.
    tta: TtaConfig,
    solver: PnpSolver,
    refiner: Option<Refiner>,
    config: RegistrationConfig,
}

impl Registration {
    /// What the encoder expects outside an X-ray's field of view, as it was trained.
    fn outside_fov(&self) -> crate::image::OutsideFov {
        self.weights.encoder.config().outside_fov
    }

    /// Prepares registration of X-rays taken with `detector` (the C-arm's: any size; X-rays are
    /// resampled to [`PrepareConfig::working_size`]) to `ct` (HU, CT-world affine):
    /// renders and embeds the template grid with `weights` (the CT block-averaged as
    /// [`PrepareConfig::template_downsample`] says, physical attenuation), samples the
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
        Self::new_with_progress(weights, ct, bone, detector, config, &crate::progress::ignore)
    }

    /// [`new`](Self::new), telling `progress` how far the preparation is and letting it cancel
    /// ([`PreparedCt::new_with_progress`], which has an example).
    pub fn new_with_progress(
        weights: Weights,
        ct: &Volume<f32>,
        bone: &Mask,
        detector: &Detector,
        config: RegistrationConfig,
        progress: &crate::progress::ProgressFn<'_>,
    ) -> Result<Self, RayembError> {
        // A depth range that cannot be met fails before the templates are rendered.
        config.pnp_depth_range_mm(detector)?;
        let prepared = PreparedCt::new_with_progress(&weights, ct, bone, detector, &config, progress)?;
        Self::from_prepared(weights, prepared, detector, config)
    }

    /// Registration from a prepared CT ([`PreparedCt`], from [`PreparedCt::load`] in a second or
    /// so, or [`PreparedCt::new`]) for X-rays of `detector`: any detector whose working
    /// resolution is the one prepared (the same C-arm at another binning), with the weights
    /// and the preparation settings it was made with ([`PreparedCt::check`]); the search, the
    /// solver and refinement follow `config`.
    ///
    /// See [`crate::prepared`] for an example.
    pub fn from_prepared(
        weights: Weights,
        prepared: PreparedCt,
        detector: &Detector,
        config: RegistrationConfig,
    ) -> Result<Self, RayembError> {
        config.validate()?;
        prepared.check(&weights, detector, &config)?;
        // A bad solver config fails here, not at the first X-ray.
        let solver = PnpSolver::new(config.pnp.with_depth_range_mm(config.pnp_depth_range_mm(detector)?))?;
        let tta = config.tta.clone();
        let working = prepared.info.working_detector;
        let templates = Templates::from_raw(
            &weights,
            prepared.attenuation.center(),
            &config.prepare.templates,
            &working,
            config.prepare.template_ensemble_for(&weights),
            prepared.templates,
        )?;
        let bank = templates.bank_for(&prepared.points, &tta)?;
        let refiner = match &config.refine {
            Some(rc) => Some(Refiner::from_pyramid(&prepared.refinement, rc.clone())?),
            None => None,
        };
        Ok(Self {
            weights,
            detector: *detector,
            working,
            templates,
            attenuation: prepared.attenuation,
            bone: prepared.bone,
            points: prepared.points,
            bank,
            tta,
            solver,
            refiner,
            config,
        })
    }

    /// Finds the pose of `xray`, line integrals of the whole detector given to
    /// [`new`](Self::new) (row 0 at the top, brighter where more attenuating); for raw or
    /// inverted intensities and collimated images use [`register_xray`](Self::register_xray).
    ///
    /// Errors name the stage: an image of the wrong size or with non-finite pixels, too few
    /// landmarks for PnP, a solve that finds no pose, a refinement that cannot run.
    ///
    /// See [`Registration`] for an example.
    pub fn register(&self, xray: &Image) -> Result<RegistrationResult, RayembError> {
        self.register_xray(&Xray::new(xray.clone()))
    }

    /// Finds the pose of `xray`, an image of the detector given to [`new`](Self::new) with its
    /// intensity model and field of view: converted to line integrals once, resampled to the
    /// working resolution, then landmarks (none outside the field of view), PnP, refinement
    /// (NCC inside the field of view) and the agreement check, which warns when the X-ray
    /// anti-correlates with the CT at the found pose.
    ///
    /// See [`Registration`] for an example.
    pub fn register_xray(&self, xray: &Xray) -> Result<RegistrationResult, RayembError> {
        let t = Instant::now();
        let working = self.working_xray(xray)?;
        let input_ms = ms_since(t);

        let t = Instant::now();
        let mut landmarks = detect(
            &self.weights,
            &self.bank,
            &*working.encoder_image(self.outside_fov())?,
            &working.detector,
            &self.tta,
        )?;
        landmarks.retain(|l| working.sees(l.pixel.x, l.pixel.y));
        let landmarks_ms = ms_since(t);

        let points: Vec<Point3<f64>> = landmarks.iter().map(|l| self.points[l.point]).collect();
        let pixels: Vec<_> = landmarks.iter().map(|l| l.pixel).collect();
        let scores: Vec<f64> = landmarks.iter().map(|l| f64::from(l.similarity)).collect();
        let estimate = self.pose_from_correspondences(&working, &points, &pixels, &scores)?;
        let (agreement, pnp, refinement) = (estimate.agreement, &estimate.pnp, &estimate.refinement);

        let mut warnings = Vec::new();
        if agreement < AGREEMENT_WARNING {
            warnings.push(Warning::NegativeAgreement { ncc: agreement });
        }
        // Judged on the solve from all the landmarks: a second hypothesis has few by construction.
        if (pnp.num_inliers as f64) < INLIER_WARNING * landmarks.len() as f64 {
            warnings.push(Warning::FewInliers { inliers: pnp.num_inliers, landmarks: landmarks.len() });
        }
        let checked = refinement.as_ref().map(|r| (r.check_similarity, r.check_drop));
        warnings.extend(confidence_warnings(&self.config, checked, estimate.alignment.as_ref()));
        // Landmarks are reported in the pixels of the X-ray as given.
        let (sx, sy) = working.scale_to(&self.detector);
        for l in &mut landmarks {
            l.pixel = Point2::new(l.pixel.x * sx, l.pixel.y * sy);
        }
        let (pnp_ms, refine_ms, check_ms) = (estimate.pnp_ms, estimate.refine_ms, estimate.check_ms);
        Ok(RegistrationResult {
            estimate,
            landmarks,
            warnings,
            timings: Timings { input_ms, landmarks_ms, pnp_ms, refine_ms, check_ms },
        })
    }

    /// The pose of `xray` from correspondences found some other way (fiducials, another
    /// detector's landmarks): `points[i]` (CT world, mm) is seen at `pixels[i]` (the X-ray's
    /// pixel frame, as given), weighted in the solve by `scores[i]` (higher: more trusted). The
    /// pose is found as [`register_xray`](Self::register_xray) finds it from its ray-embedding
    /// landmarks: robust PnP, the second hypothesis, refinement against the X-ray and the
    /// agreement check. Errors: fewer than 4 correspondences, mismatched lengths, non-finite
    /// values, no consensus, an X-ray of the wrong size.
    ///
    /// ```
    /// use rayemb::drr::{HuConversion, Phantom, Renderer, Siddon};
    /// use rayemb::embed::Weights;
    /// use rayemb::geom::{CArmPose, Camera, Detector, TemplateGrid, mtre};
    /// use rayemb::{Registration, RegistrationConfig, Xray};
    ///
    /// let phantom = Phantom::builder().build()?;
    /// let weights = Weights::load("../weights/phantoms.safetensors")?;
    /// let detector = Detector::square(128, 300.0, 1020.0)?;
    /// let config = RegistrationConfig::default().with_templates(TemplateGrid::default().with_steps(2, 2)).with_points(50);
    /// let reg = Registration::new(weights, phantom.hu(), &phantom.bone_mask(), &detector, config)?;
    /// let density = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(phantom.hu())?;
    /// let truth = CArmPose::new(0.2, -0.1, 0.0, 880.0, density.center()).world_to_camera();
    /// let camera = Camera::new(detector, truth);
    /// let xray = Xray::new(Siddon::default().render(&density, &camera)?);
    ///
    /// // Ten markers seen 1.5 px off, and three mismatched.
    /// let points: Vec<_> = reg.points()[..13].to_vec();
    /// let mut pixels: Vec<_> = points.iter().map(|p| camera.project(p).unwrap() + nalgebra::Vector2::new(1.5, -1.0)).collect();
    /// pixels.swap(10, 12);
    /// pixels[11].x += 40.0;
    /// let found = reg.register_correspondences(&xray, &points, &pixels, &[1.0; 13])?;
    /// assert!(found.pnp.num_inliers >= 10);
    /// assert!(mtre(reg.points(), &truth, &found.pose)? < 2.0);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn register_correspondences(
        &self,
        xray: &Xray,
        points: &[Point3<f64>],
        pixels: &[Point2<f64>],
        scores: &[f64],
    ) -> Result<PoseEstimate, RayembError> {
        let working = self.working_xray(xray)?;
        let (sx, sy) = working.scale_to(&self.detector);
        let at_working: Vec<Point2<f64>> = pixels.iter().map(|p| Point2::new(p.x / sx, p.y / sy)).collect();
        self.pose_from_correspondences(&working, points, &at_working, scores)
    }

    /// The pose from correspondences between bone points (CT world, mm) and pixels of `working`
    /// (its working resolution), each with a score that weights it in the solve: robust PnP on
    /// all of them, PnP again on those its consensus leaves out
    /// ([`RegistrationConfig::second_hypothesis`]), each start refined, the better kept, and the
    /// agreement check on the pose kept. [`register_xray`](Self::register_xray) calls it with its
    /// ray-embedding landmarks, `rayemb::fixed_landmark` with a heatmap network's, so both
    /// methods find the pose from their landmarks the same way.
    pub(crate) fn pose_from_correspondences(
        &self,
        working: &WorkingXray,
        points: &[Point3<f64>],
        pixels: &[Point2<f64>],
        scores: &[f64],
    ) -> Result<PoseEstimate, RayembError> {
        let t = Instant::now();
        let intrinsics = Intrinsics::from_detector(&working.detector);
        let correspondences = Correspondences::new(points, pixels)?.with_scores(scores)?;
        // Poor correspondences can fit a mirror pose behind the source better than any pose in
        // front (what a wrong x-flip of the detector looks like). Where the X-ray can judge a
        // pose (refinement, the pose search and the tile check), registration goes on from the
        // best pose in front, and the mirror is reported only if no pose it reaches lines up.
        let judged =
            self.refiner.is_some() && self.config.search_starts.is_some() && self.config.alignment_check.is_some();
        let (pnp, mirrored) = match self.solver.solve(&correspondences, &intrinsics) {
            Ok(pnp) => (pnp, None),
            Err(e @ PnpError::BehindCamera { .. }) if judged => {
                (self.solver.solve_in_front(&correspondences, &intrinsics)?, Some(e))
            }
            Err(e) => return Err(e.into()),
        };
        // The second consensus: PnP again on the correspondences the first pose leaves out.
        let second_pnp = if self.config.second_hypothesis {
            let rest: Vec<usize> = (0..points.len()).filter(|&i| !pnp.is_inlier(i)).collect();
            let p: Vec<_> = rest.iter().map(|&i| points[i]).collect();
            let x: Vec<_> = rest.iter().map(|&i| pixels[i]).collect();
            let s: Vec<_> = rest.iter().map(|&i| scores[i]).collect();
            // Too few or degenerate leftovers, or no consensus among them: no second hypothesis.
            Correspondences::new(&p, &x)
                .and_then(|c| c.with_scores(&s))
                .and_then(|c| self.solver.solve(&c, &intrinsics))
                .ok()
                .map(|r| in_landmark_order(r, &rest, points.len()))
        } else {
            None
        };
        let pnp_ms = ms_since(t);

        let (mut refine_ms, mut check_ms) = (0.0, 0.0);
        let mut finest_level_starts = 0;
        // The levels of pruned starts run before `finish`, timed apart from it, and the starts
        // that ran the finest level but lost (never finished).
        let mut coarse_ms = 0.0;
        let mut unfinished_starts = 0;
        let mut finish = |pnp: &PnpResult, run: Option<RefineRun<'_>>| -> Result<Finished, RayembError> {
            let t = Instant::now();
            let refinement = match (run, &self.refiner) {
                (Some(run), _) => Some(run.finish()?),
                (None, Some(r)) => Some(r.refine_masked(
                    &working.image,
                    working.fov.as_ref(),
                    &Camera::new(working.detector, pnp.pose),
                )?),
                (None, None) => None,
            };
            refine_ms += if refinement.is_some() { ms_since(t) } else { 0.0 };
            finest_level_starts += usize::from(refinement.is_some());
            let pose = refinement.as_ref().map_or(pnp.pose, |r| r.pose);
            let agreement = if refinement.is_some() {
                None
            } else {
                let t = Instant::now();
                let a = self.agreement(working, &pose)?;
                check_ms += ms_since(t);
                Some(a)
            };
            Ok(Finished { refinement, pose, agreement })
        };
        let mut hypothesis = Hypothesis::First;
        let pruned = match (&self.refiner, &second_pnp) {
            (Some(r), Some(second)) if self.config.prune_hypotheses && r.config().levels.len() > 1 => {
                // Both starts through every level but the finest; then the better alone, unless
                // both ended at one optimum.
                let t = Instant::now();
                let levels = r.config().levels.len();
                let coarse = levels - 1;
                let start = |pnp: &PnpResult| {
                    let mut run =
                        r.start(&working.image, working.fov.as_ref(), &Camera::new(working.detector, pnp.pose))?;
                    run.run_levels(coarse)?;
                    Ok::<_, RayembError>(run)
                };
                // The two starts side by side: the coarse levels' small DRRs keep two cores busy
                // only when each has its own (each start computes as it would alone).
                let (first, other) = rayon::join(|| start(&pnp), || start(second));
                let mut first = first?;
                // A second start the refinement cannot take (a pose far off, whose DRR misses the
                // field of view) is dropped: the first hypothesis stands.
                let other = other.ok();
                coarse_ms = ms_since(t);
                match other {
                    // Two starts in one basin are a restart: both run the finest level, where
                    // the better of two nearly equal optima is worth its cost; only the better
                    // is finished (its confidence check), as the other's would be thrown away.
                    Some(mut other)
                        if self.config.restart_in_basin
                            && same_basin(&first.best_pose(), &other.best_pose(), &self.attenuation.center()) =>
                    {
                        let t = Instant::now();
                        let (ran, other_ran) = rayon::join(|| first.run_levels(levels), || other.run_levels(levels));
                        ran?;
                        // As above, a second start the finest level cannot take is dropped.
                        let other_ran = other_ran.is_ok();
                        coarse_ms += ms_since(t);
                        let won = other_ran && other.best_similarity() > first.best_similarity();
                        // A check the second start cannot take leaves the first, as before.
                        match won.then(|| finish(second, Some(other))) {
                            Some(Ok(b)) => {
                                unfinished_starts = 1;
                                hypothesis = Hypothesis::Second;
                                Some(b)
                            }
                            _ => {
                                unfinished_starts = usize::from(other_ran);
                                Some(finish(&pnp, Some(first))?)
                            }
                        }
                    }
                    Some(other) if other.best_similarity() > first.best_similarity() => {
                        hypothesis = Hypothesis::Second;
                        Some(finish(second, Some(other))?)
                    }
                    _ => Some(finish(&pnp, Some(first))?),
                }
            }
            _ => None,
        };
        let chosen = match pruned {
            Some(chosen) => chosen,
            None => {
                let mut chosen = finish(&pnp, None)?;
                if let Some(second) = &second_pnp {
                    // A second start the refinement cannot take is dropped, as above.
                    if let Ok(other) = finish(second, None)
                        && better(&other, &chosen)
                    {
                        chosen = other;
                        hypothesis = Hypothesis::Second;
                    }
                }
                chosen
            }
        };
        refine_ms += coarse_ms;
        finest_level_starts += unfinished_starts;
        let t = Instant::now();
        let alignment = match self.config.alignment_check {
            Some(c) => Some(self.alignment(working, &chosen.pose, &c.tiles)?),
            None => None,
        };
        check_ms += ms_since(t);
        let t = Instant::now();
        let (found, searched) = self.search_start(working, &chosen, alignment.as_ref())?;
        finest_level_starts += searched;
        let (chosen, alignment) = match found {
            Some((found, a)) => {
                hypothesis = Hypothesis::Search;
                (found, a)
            }
            None => (chosen, alignment),
        };
        refine_ms += ms_since(t);
        if let (Some(e), Some(check), Some(a)) = (mirrored, self.config.alignment_check, alignment.as_ref())
            && check.flags(a)
        {
            return Err(e.into());
        }
        let Finished { refinement, pose, agreement } = chosen;
        let agreement = match agreement {
            Some(a) => a,
            None => {
                let t = Instant::now();
                let a = self.agreement(working, &pose)?;
                check_ms += ms_since(t);
                a
            }
        };
        Ok(PoseEstimate {
            pnp,
            second_pnp,
            hypothesis,
            finest_level_starts,
            refinement,
            pose,
            agreement,
            alignment,
            pnp_ms,
            refine_ms,
            check_ms,
        })
    }

    /// The refined start of [`RegistrationConfig::search_starts`] that replaces `chosen`, the
    /// refined PnP start whose tile check is `alignment`, under [`SearchStarts::only_when_flat`]'s
    /// rule, with its own tile check (`None` when none replaces it, or the search is off or
    /// there is no refinement), and how many starts it refined.
    ///
    /// With [`SearchStarts::when_misaligned`] and the tile check on, a start the check flags is
    /// searched from too, though its peak is sharp; a search start the check passes is then
    /// preferred to one it flags, and replaces a sharp `chosen` only then.
    ///
    /// [`SearchStarts::only_when_flat`]: crate::SearchStarts::only_when_flat
    /// [`SearchStarts::when_misaligned`]: crate::SearchStarts::when_misaligned
    fn search_start(
        &self,
        working: &WorkingXray,
        chosen: &Finished,
        alignment: Option<&Alignment>,
    ) -> Result<(Option<Checked>, usize), RayembError> {
        let (Some(s), Some(refiner), Some(r)) = (&self.config.search_starts, &self.refiner, &chosen.refinement) else {
            return Ok((None, 0));
        };
        let flat = self.config.flat_similarity;
        let sharp = |r: &Refinement| flat.is_none_or(|t| r.check_drop >= t);
        let check = self.config.alignment_check.filter(|_| s.when_misaligned);
        let misaligned = |a: Option<&Alignment>| matches!((check, a), (Some(c), Some(a)) if c.flags(a));
        let chosen_flat = flat.is_some() && !sharp(r);
        if s.only_when_flat && !chosen_flat && !misaligned(alignment) {
            return Ok((None, 0));
        }
        let center = self.attenuation.center();
        let candidates = s.candidates(&self.config.prepare.templates, center)?;
        // A search the X-ray cannot take (a field of view too small at its size) leaves the PnP
        // start, as a second PnP start the refinement cannot take is dropped.
        let Ok(hits) = refiner.search(&working.image, working.fov.as_ref(), &working.detector, &candidates, &s.search)
        else {
            return Ok((None, 0));
        };
        let mut taken: Vec<Pose> = Vec::new();
        let mut best: Option<Checked> = None;
        for hit in hits {
            if taken.len() == s.starts {
                break;
            }
            if taken.iter().any(|p| same_basin(p, &hit.pose, &center)) {
                continue;
            }
            taken.push(hit.pose);
            let camera = Camera::new(working.detector, hit.pose);
            // A start the refinement cannot take is passed over, as a second PnP start is.
            let Ok(refinement) = refiner.refine_masked(&working.image, working.fov.as_ref(), &camera) else {
                continue;
            };
            let found = Finished { pose: refinement.pose, refinement: Some(refinement), agreement: None };
            if s.only_when_flat && !found.refinement.as_ref().is_some_and(sharp) {
                continue;
            }
            // A start the check cannot judge is passed over too.
            let a = match self.config.alignment_check {
                Some(c) => match self.alignment(working, &found.pose, &c.tiles) {
                    Ok(a) => Some(a),
                    Err(_) => continue,
                },
                None => None,
            };
            let beats = |b: &Checked| match (misaligned(a.as_ref()), misaligned(b.1.as_ref())) {
                (false, true) => true,
                (true, false) => false,
                _ => sharper_or_better(&found, &b.0, flat),
            };
            if best.as_ref().is_none_or(beats) {
                best = Some((found, a));
            }
        }
        let refined = taken.len();
        let keep = |b: &Checked| {
            if s.only_when_flat {
                // A sharp start is replaced only by one the tile check passes.
                chosen_flat || !misaligned(b.1.as_ref())
            } else {
                sharper_or_better(&b.0, chosen, flat)
            }
        };
        Ok((best.filter(keep), refined))
    }

    /// `xray` as registration sees it: line integrals at the working resolution, with its
    /// field of view and detector there.
    ///
    /// See [`Registration`] for an example.
    pub fn working_xray(&self, xray: &Xray) -> Result<WorkingXray, RayembError> {
        WorkingXray::new(xray, &self.detector, self.config.prepare.working_size)
    }

    /// The NCC of the working X-ray and a DRR of the templates' attenuation at `pose`, inside the
    /// field of view, at a quarter of the working resolution.
    fn agreement(&self, working: &WorkingXray, pose: &crate::geom::Pose) -> Result<f64, RayembError> {
        let (h, w) = (working.detector.height(), working.detector.width());
        let (ch, cw) = ((h / CHECK_SCALE).max(8), (w / CHECK_SCALE).max(8));
        let detector = working.detector.rescaled(ch, cw)?;
        let drr = Siddon::default().render(&self.attenuation, &Camera::new(detector, *pose))?;
        let xray = working.image.resampled(ch, cw)?;
        let fov = match &working.fov {
            Some(f) => Some(f.resampled(ch, cw)?),
            None => None,
        };
        let inside = |i: usize| fov.as_ref().is_none_or(|f| f.data()[i] >= 0.5);
        let (a, b): (Vec<f32>, Vec<f32>) =
            (0..ch * cw).filter(|i| inside(*i)).map(|i| (drr.data()[i], xray.data()[i])).unzip();
        Ok(global_ncc(&a, &b, None)?)
    }

    /// The tile check at `pose` (CT world -> camera) with `tiles`, as
    /// [`RegistrationConfig::alignment_check`] runs it on a found pose: a DRR of the templates'
    /// attenuation at the working resolution against `working` ([`working_xray`](Self::working_xray)),
    /// inside the pixels the refinement compares (the field of view and the scan's coverage).
    /// [`AlignmentCheck::flags`](crate::AlignmentCheck::flags) says whether a pose fails it.
    pub fn alignment(
        &self,
        working: &WorkingXray,
        pose: &crate::geom::Pose,
        tiles: &crate::refine::TileAlignment,
    ) -> Result<crate::refine::Alignment, RayembError> {
        let camera = Camera::new(working.detector, *pose);
        let drr = Siddon::default().render(&self.attenuation, &camera)?;
        let mask = match &self.refiner {
            Some(r) => r.comparison_mask(&camera, working.fov.as_ref())?,
            None => working.fov.clone(),
        };
        Ok(crate::refine::tile_alignment(&drr, &working.image, mask.as_ref(), tiles)?)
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

    /// The templates' attenuation volume (the CT block-averaged for the templates, physical
    /// attenuation per mm; CT world affine).
    ///
    /// See [`Registration`] for an example.
    pub fn attenuation(&self) -> &Volume<f32> {
        &self.attenuation
    }

    /// The bone fraction (0 to 1) of each voxel of [`attenuation`](Self::attenuation)'s grid:
    /// a DRR of it is the bone's thickness along each ray in voxels of that grid.
    ///
    /// See [`Registration`] for an example.
    pub fn bone_fraction(&self) -> &Volume<f32> {
        &self.bone
    }

    /// The detector X-rays must come from.
    ///
    /// See [`Registration`] for an example.
    pub fn detector(&self) -> &Detector {
        &self.detector
    }

    /// The detector at the working resolution (what landmarks, PnP and refinement use).
    ///
    /// See [`Registration`] for an example.
    pub fn working_detector(&self) -> &Detector {
        &self.working
    }

    /// The similarity maps of some of [`points`](Self::points) (indices) over `xray` at the
    /// working resolution, each from the point's first template subset, the one detection
    /// searches first; their [`SimilarityMap::to_image`] scales to the pixels of `xray` as given,
    /// like [`RegistrationResult::landmarks`]. For figures and for debugging a detection.
    ///
    /// See [`Registration`] for an example.
    pub fn similarity_maps(&self, xray: &Xray, points: &[usize]) -> Result<Vec<SimilarityMap>, RayembError> {
        let working = self.working_xray(xray)?;
        let mut maps =
            similarity_maps(&self.weights, &self.bank, &working.image, &working.detector, &self.tta, points)?;
        let (sx, sy) = working.scale_to(&self.detector);
        for m in &mut maps {
            m.to_image = (m.to_image.0 * sx, m.to_image.1 * sy);
        }
        Ok(maps)
    }

    /// The settings.
    ///
    /// See [`Registration`] for an example.
    pub fn config(&self) -> &RegistrationConfig {
        &self.config
    }

    /// The refinement registration runs (`None` when [`RegistrationConfig::refine`] is off):
    /// its volumes and config, for refining or searching from poses of one's own.
    ///
    /// See [`Registration`] for an example.
    pub fn refiner(&self) -> Option<&Refiner> {
        self.refiner.as_ref()
    }
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
