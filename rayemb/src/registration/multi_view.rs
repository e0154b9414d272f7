//! Registration from several calibrated X-rays at once ([`Registration::register_views`]): the
//! landmarks found in every view, one robust pose from all correspondences together (a rig PnP:
//! minimal samples in each view, MAGSAC++ scoring over every view, one Levenberg-Marquardt over
//! all reprojections, [`PnpSolver::solve_rig`]), and one joint refinement of the views'
//! similarities ([`Refiner::refine_views`]). One view's error is nearly all depth, along its
//! viewing axis; a second view at an angle sees that depth across its image.
//!
//! The rig frame is any frame the cameras are calibrated in: a biplane system's, a tracker's,
//! the C-arm's isocentre frame for views given by their angles ([`View::from_c_arm`]), or the
//! first view's camera. The answer is one CT world -> rig pose, and each view's camera pose is
//! that pose through the view's calibration.
//!
//! [`PnpSolver::solve_rig`]: crate::pnp::PnpSolver::solve_rig
//! [`Refiner::refine_views`]: crate::refine::Refiner::refine_views

use std::time::Instant;

use nalgebra::{Point2, Point3};

use super::{INLIER_WARNING, Registration, ms_since};
use crate::error::RayembError;
use crate::geom::{CArmPose, Detector, Pose};
use crate::landmarks::{Landmark, detect};
use crate::pnp::{Correspondences, Intrinsics, RigPnpResult, RigView};
use crate::refine::{JointRefinement, RefineView, ViewRefinement};
use crate::result::{Timings, Warning};
use crate::xray::{WorkingXray, Xray};

/// One X-ray of a multi-view registration: the image (with its intensity model and field of
/// view), the detector it was taken with, and where its camera sits in the rig frame.
///
/// ```
/// use rayemb::geom::{CArmPose, Detector, Pose};
/// use rayemb::image::Image;
/// use rayemb::{View, Xray};
/// let det = Detector::square(64, 300.0, 1020.0)?;
/// let xray = Xray::new(Image::new(64, 64, vec![0.0; 64 * 64])?);
/// // Calibrated: the rig frame -> camera (mm), e.g. from XMALab or a biplane system's file.
/// let a = View::new(xray.clone(), det, Pose::identity());
/// // From the C-arm's angles: the rig frame is the C-arm's isocentre frame.
/// let b = View::from_c_arm(xray, det, 0.5, -0.1, 850.0);
/// assert!(b.camera_from_rig.apply(&Default::default()).z > 849.0); // the isocentre lies 850 mm down the beam
/// # let _ = a;
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone)]
pub struct View {
    /// The X-ray, with its intensity model and field of view.
    pub xray: Xray,
    /// The detector it was taken with (any size; it is brought to the working resolution).
    pub detector: Detector,
    /// The rig frame -> this view's camera (mm; camera x along columns, y along rows, z from the
    /// source towards the detector).
    pub camera_from_rig: Pose,
}

impl View {
    /// A view whose camera is `camera_from_rig` (rig frame -> camera, mm).
    ///
    /// See [`View`] for an example.
    pub fn new(xray: Xray, detector: Detector, camera_from_rig: Pose) -> Self {
        Self { xray, detector, camera_from_rig }
    }

    /// A view taken at the C-arm angles `lao_rao` and `cra_cau` (radians, [`CArmPose`]'s
    /// convention) with the source `source_to_isocenter` mm from the isocentre: the rig frame is
    /// the C-arm's, its origin the isocentre, its axes the patient's at zero angles
    /// ([`CArmPose`]).
    ///
    /// See [`View`] for an example.
    pub fn from_c_arm(xray: Xray, detector: Detector, lao_rao: f64, cra_cau: f64, source_to_isocenter: f64) -> Self {
        Self { xray, detector, camera_from_rig: Self::c_arm_camera(lao_rao, cra_cau, source_to_isocenter) }
    }

    /// The camera of [`from_c_arm`](Self::from_c_arm)'s view: the C-arm's isocentre frame ->
    /// camera.
    ///
    /// See [`Registration::register_views`] for an example.
    pub fn c_arm_camera(lao_rao: f64, cra_cau: f64, source_to_isocenter: f64) -> Pose {
        CArmPose::new(lao_rao, cra_cau, 0.0, source_to_isocenter, Point3::origin()).world_to_camera()
    }
}

/// What a multi-view registration found in one view.
#[derive(Debug, Clone)]
pub struct ViewResult {
    /// The view's camera pose at the found rig pose (CT world -> camera), as a single-view
    /// registration reports it.
    pub world_to_camera: Pose,
    /// The landmarks found in this view (pixels of the X-ray as given).
    pub landmarks: Vec<Landmark>,
    /// The rig PnP's inliers among them.
    pub inliers: usize,
    /// The joint refinement's scores of this view (`None` without refinement).
    pub refinement: Option<ViewRefinement>,
    /// The tile check at [`world_to_camera`](Self::world_to_camera)
    /// ([`RegistrationConfig::alignment_check`](crate::RegistrationConfig::alignment_check);
    /// `None` when off).
    pub alignment: Option<crate::refine::Alignment>,
    /// What looks wrong in this view.
    pub warnings: Vec<Warning>,
}

/// What [`Registration::register_views`] found.
#[derive(Debug, Clone)]
pub struct MultiViewResult {
    /// The pose: CT world -> rig.
    pub ct_to_rig: Pose,
    /// The rig PnP's pose and its fit in every view.
    pub pnp: RigPnpResult,
    /// The joint refinement (`None` when the config refines nothing).
    pub refinement: Option<JointRefinement>,
    /// Each view, in the order given.
    pub views: Vec<ViewResult>,
    /// The stages' times, all views together.
    pub timings: Timings,
}

impl MultiViewResult {
    /// Every view's warnings, with the view's index.
    ///
    /// See [`Registration::register_views`] for an example.
    pub fn warnings(&self) -> impl Iterator<Item = (usize, &Warning)> {
        self.views.iter().enumerate().flat_map(|(i, v)| v.warnings.iter().map(move |w| (i, w)))
    }
}

impl Registration {
    /// Finds one pose (CT world -> rig) from several X-rays whose cameras are calibrated in one
    /// rig frame ([`View`]): landmarks in every view, a rig PnP on all correspondences, and a
    /// joint refinement of the views' similarities (the config's refinement schedule). Each
    /// view's detector may differ from the one the registration was prepared with; its X-ray is
    /// brought to the working resolution as [`register_xray`](Self::register_xray) does.
    ///
    /// Warnings are per view: few inliers there, and the refinement's low or flat similarity
    /// in that view ([`RegistrationConfig::low_similarity`], [`RegistrationConfig::flat_similarity`]).
    ///
    /// Errors: no views; a view's X-ray of the wrong size or with bad pixels; too few landmarks
    /// in every view for a minimal sample; no consensus; a refinement that cannot run.
    ///
    /// ```
    /// use rayemb::drr::{HuConversion, Phantom, Renderer, Siddon};
    /// use rayemb::embed::Weights;
    /// use rayemb::geom::{Camera, Detector, Pose, TemplateGrid, mtre, nalgebra::Vector3};
    /// use rayemb::{Registration, RegistrationConfig, View, Xray};
    ///
    /// let phantom = Phantom::builder().build()?;
    /// let weights = Weights::load("../weights/phantoms.safetensors")?;
    /// let detector = Detector::square(128, 300.0, 1020.0)?;
    /// let config = RegistrationConfig::default().with_templates(TemplateGrid::default().with_steps(4, 4)).with_points(400);
    /// let reg = Registration::new(weights, phantom.hu(), &phantom.bone_mask(), &detector, config)?;
    ///
    /// // Two shots of one C-arm, 80 degrees apart; the CT's centre 5 mm off the isocentre.
    /// let density = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(phantom.hu())?;
    /// let ct_to_rig = Pose::new(Default::default(), Vector3::new(3.0, 0.0, -4.0) - density.center().coords);
    /// let angles = [(-0.7, 0.1), (0.7, -0.05)];
    /// let mut views = Vec::new();
    /// for (lao, cra) in angles {
    ///     let camera_from_rig = View::c_arm_camera(lao, cra, 860.0);
    ///     let xray = Siddon::default().render(&density, &Camera::new(detector, ct_to_rig.then(&camera_from_rig)))?;
    ///     views.push(View::new(Xray::new(xray), detector, camera_from_rig));
    /// }
    /// let result = reg.register_views(&views)?;
    /// let err = mtre(reg.points(), &ct_to_rig, &result.ct_to_rig)?;
    /// assert!(err < 1.0, "mTRE {err} mm");
    /// assert_eq!(result.warnings().count(), 0);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    ///
    /// [`RegistrationConfig::low_similarity`]: crate::RegistrationConfig::low_similarity
    /// [`RegistrationConfig::flat_similarity`]: crate::RegistrationConfig::flat_similarity
    pub fn register_views(&self, views: &[View]) -> Result<MultiViewResult, RayembError> {
        if views.is_empty() {
            return Err(RayembError::NoViews);
        }
        let t = Instant::now();
        let working = views
            .iter()
            .map(|v| WorkingXray::new(&v.xray, &v.detector, self.config.prepare.working_size))
            .collect::<Result<Vec<_>, RayembError>>()?;
        let input_ms = ms_since(t);

        let t = Instant::now();
        let mut landmarks = Vec::with_capacity(views.len());
        for w in &working {
            let mut found =
                detect(&self.weights, &self.bank, &*w.encoder_image(self.outside_fov())?, &w.detector, &self.tta)?;
            found.retain(|l| w.sees(l.pixel.x, l.pixel.y));
            landmarks.push(found);
        }
        let landmarks_ms = ms_since(t);

        let t = Instant::now();
        let correspondences = landmarks
            .iter()
            .map(|found| {
                let points: Vec<Point3<f64>> = found.iter().map(|l| self.points[l.point]).collect();
                let pixels: Vec<Point2<f64>> = found.iter().map(|l| l.pixel).collect();
                let scores: Vec<f64> = found.iter().map(|l| f64::from(l.similarity)).collect();
                Ok(Correspondences::new(&points, &pixels)?.with_scores(&scores)?)
            })
            .collect::<Result<Vec<_>, RayembError>>()?;
        let rig_views: Vec<RigView<'_>> = correspondences
            .iter()
            .zip(&working)
            .zip(views)
            .map(|((c, w), v)| RigView {
                correspondences: c,
                intrinsics: Intrinsics::from_detector(&w.detector),
                camera_from_rig: v.camera_from_rig,
            })
            .collect();
        let pnp = self.solver.solve_rig(&rig_views)?;
        let pnp_ms = ms_since(t);

        let t = Instant::now();
        let refinement = match &self.refiner {
            Some(r) => {
                let refine_views: Vec<RefineView<'_>> = working
                    .iter()
                    .zip(views)
                    .map(|(w, v)| RefineView {
                        xray: &w.image,
                        fov: w.fov.as_ref(),
                        detector: w.detector,
                        camera_from_rig: v.camera_from_rig,
                    })
                    .collect();
                Some(r.refine_views(&refine_views, &pnp.pose, self.config.views_settle)?)
            }
            None => None,
        };
        let refine_ms = ms_since(t);
        let ct_to_rig = refinement.as_ref().map_or(pnp.pose, |r| r.pose);

        let t = Instant::now();
        let alignments = match &self.config.alignment_check {
            Some(c) => working
                .iter()
                .zip(views)
                .map(|(w, v)| self.alignment(w, &ct_to_rig.then(&v.camera_from_rig), &c.tiles).map(Some))
                .collect::<Result<Vec<_>, _>>()?,
            None => vec![None; views.len()],
        };
        let check_ms = ms_since(t);

        let results = views
            .iter()
            .zip(&working)
            .zip(landmarks)
            .enumerate()
            .map(|(i, ((v, w), mut found))| {
                let fit = &pnp.views[i];
                let view_refinement = refinement.as_ref().map(|r| r.views[i].clone());
                let mut warnings = Vec::new();
                if (fit.num_inliers as f64) < INLIER_WARNING * found.len() as f64 {
                    warnings.push(Warning::FewInliers { inliers: fit.num_inliers, landmarks: found.len() });
                }
                let checked = view_refinement.as_ref().map(|r| (r.check_similarity, r.check_drop));
                let alignment = alignments[i];
                warnings.extend(super::confidence_warnings(&self.config, checked, alignment.as_ref()));
                let (sx, sy) = w.scale_to(&v.detector);
                for l in &mut found {
                    l.pixel = Point2::new(l.pixel.x * sx, l.pixel.y * sy);
                }
                ViewResult {
                    world_to_camera: ct_to_rig.then(&v.camera_from_rig),
                    landmarks: found,
                    inliers: fit.num_inliers,
                    refinement: view_refinement,
                    alignment,
                    warnings,
                }
            })
            .collect();
        Ok(MultiViewResult {
            ct_to_rig,
            pnp,
            refinement,
            views: results,
            timings: Timings { input_ms, landmarks_ms, pnp_ms, refine_ms, check_ms },
        })
    }
}
