//! Joint refinement of one pose from several calibrated X-rays: the similarity of every view's
//! DRR with its X-ray, averaged, maximised over one CT-to-rig pose, each view's gradient chained
//! through its own camera. A single view leaves the depth along its viewing axis nearly free;
//! a second view at an angle sees that depth across its image, so the views together fix it.
//!
//! The rig frame is any frame the cameras are calibrated in (a biplane system's, a tracker's,
//! or the first view's camera). View `v`'s camera pose is `pose.then(&camera_from_rig_v)`.
//! The perturbation is the single-view one ([`perturb`]) in the rig frame about the CT's centre:
//! moved into view `v`'s camera it is the same motion about that centre's image there, its
//! translation and rotation vectors turned by the view's rotation `R_v`
//! (`C_v exp(δ) C_v⁻¹ = exp((R_v ρ, R_v φ))` about the pivot), so each view's gradient with
//! respect to its own perturbation is turned back by `R_vᵀ`.

use nalgebra::{Matrix3, Matrix6, Point3, Vector3, Vector6};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayemb_geom::{Camera, Detector, Pose};
use rayemb_image::Image;

use crate::adam::Adam;
use crate::config::{LevelStep, Settle};
use crate::error::RefineError;
use crate::level::{LevelImage, LevelInputs, LevelWorkspace};
use crate::ncc::Similarity;
use crate::newton::Newton;
use crate::ray_march::perturb;
use crate::refine::{CHECK_MOVES, Refiner, left_jacobian};

/// One X-ray of a joint refinement, with its detector and where its camera is in the rig.
#[derive(Debug, Clone, Copy)]
pub struct RefineView<'a> {
    /// The X-ray: an image of `detector`'s size, as [`Refiner::refine_masked`] takes it.
    pub xray: &'a Image,
    /// Its field-of-view weights (`None`: the whole image), as [`Refiner::refine_masked`] takes them.
    pub fov: Option<&'a Image>,
    /// The detector the X-ray was taken with.
    pub detector: Detector,
    /// The rig frame -> this view's camera (mm).
    pub camera_from_rig: Pose,
}

/// What a joint refinement found in one of its views.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewRefinement {
    /// The view's camera pose at the refined rig pose (CT world -> camera).
    pub pose: Pose,
    /// The objective's similarity of this view at the last level.
    pub similarity: f64,
    /// The default [`Similarity`] at the refined pose, at the last level
    /// ([`Refinement::check_similarity`]: one scale to judge a view by).
    ///
    /// [`Refinement::check_similarity`]: crate::Refinement::check_similarity
    pub check_similarity: f64,
    /// How far [`check_similarity`](Self::check_similarity) falls when the pose moves across
    /// this view ([`Refinement::check_drop`]'s moves, in this view's camera).
    ///
    /// [`Refinement::check_drop`]: crate::Refinement::check_drop
    pub check_drop: f64,
}

/// What a joint refinement of several views found ([`Refiner::refine_views`]).
#[derive(Debug, Clone, PartialEq)]
pub struct JointRefinement {
    /// The best-scoring pose of the last level (CT world -> rig).
    pub pose: Pose,
    /// The objective there: the views' similarities averaged.
    pub similarity: f64,
    /// Each view at that pose, in the order given.
    pub views: Vec<ViewRefinement>,
    /// Iterations run, all levels together (each renders every view once).
    pub iterations: usize,
    /// The objective at every iteration, in order (levels' scores are not comparable).
    pub history: Vec<f64>,
}

/// One view's inputs, ready for the levels.
struct ViewState {
    images: Vec<LevelImage>,
    camera_from_rig: Pose,
    /// The rig-to-camera rotation's transpose: turns the view's perturbation gradient into the rig's.
    rig_from_camera: Matrix3<f64>,
    /// The CT's centre at the starting pose, in this camera.
    pivot: Point3<f64>,
}

impl ViewState {
    fn camera(&self, detector: Detector, rig: &Pose) -> Camera {
        Camera::new(detector, rig.then(&self.camera_from_rig))
    }

    /// The gradient with respect to this view's perturbation as one of the rig's.
    fn to_rig(&self, g: &Vector6<f64>) -> Vector6<f64> {
        let v = self.rig_from_camera * Vector3::new(g[0], g[1], g[2]);
        let w = self.rig_from_camera * Vector3::new(g[3], g[4], g[5]);
        Vector6::new(v.x, v.y, v.z, w.x, w.y, w.z)
    }
}

/// The curvature of the views' mean similarity with respect to a perturbation of the rig
/// (as [`joint_score_and_gradient`]'s gradient), at the pose each view last rendered with its
/// gradient: each view's [`LevelWorkspace::curvature`] turned into the rig's frame.
fn joint_curvature(
    similarity: &Similarity,
    states: &[ViewState],
    inputs: &[LevelInputs<'_>],
    workspaces: &mut [LevelWorkspace],
) -> Result<Matrix6<f64>, RefineError> {
    let n = states.len() as f64;
    let mut total = Matrix6::zeros();
    for ((s, i), ws) in states.iter().zip(inputs).zip(workspaces) {
        let c = ws.curvature(&i.image, i.mask.as_deref(), similarity)?;
        let mut r = Matrix6::zeros();
        r.fixed_view_mut::<3, 3>(0, 0).copy_from(&s.rig_from_camera);
        r.fixed_view_mut::<3, 3>(3, 3).copy_from(&s.rig_from_camera);
        total += r * c * r.transpose() / n;
    }
    Ok(total)
}

/// The views' mean similarity at the rig pose `rig` (level `li`) and its gradient with respect
/// to a perturbation of `rig` in the rig frame about the pivot.
fn joint_score_and_gradient(
    similarity: &Similarity,
    states: &[ViewState],
    inputs: &[LevelInputs<'_>],
    workspaces: &mut [LevelWorkspace],
    li: usize,
    rig: &Pose,
    mut rng: Option<&mut ChaCha8Rng>,
) -> Result<(f64, Vector6<f64>), RefineError> {
    let n = states.len() as f64;
    let (mut score, mut grad) = (0.0, Vector6::zeros());
    for ((s, i), ws) in states.iter().zip(inputs).zip(workspaces) {
        let camera = s.camera(s.images[li].detector, rig);
        let (value, g) = ws.score_and_gradient(
            &i.marcher,
            &i.volume,
            &camera,
            &s.pivot,
            &i.image,
            i.mask.as_deref(),
            similarity,
            rng.as_deref_mut(),
        )?;
        score += value / n;
        grad += s.to_rig(&g) / n;
    }
    Ok((score, grad))
}

impl Refiner {
    /// Refines one pose (CT world -> rig) so that each view's DRR matches its X-ray: the
    /// schedule of [`refine_masked`](Self::refine_masked) (levels, learning rates, early stop,
    /// each level's contrast matching and left-out pixels, set up per view) on the mean of the
    /// views' similarities, from `initial` (CT world -> rig), then `settle`'s falling steps at
    /// the last level ([`Settle`]). No depth search: the other views fix what one view's depth
    /// leaves open.
    ///
    /// Errors: no views; a bad `settle`; each view's as [`refine_masked`](Self::refine_masked)
    /// names them.
    ///
    /// ```
    /// use rayemb_drr::{Phantom, Renderer, Siddon};
    /// use rayemb_geom::{CArmPose, Camera, Detector, Pose, nalgebra::Vector3};
    /// use rayemb_refine::{Level, RefineConfig, RefineView, Refiner, Settle};
    /// let mu = Phantom::builder().dims([48, 48, 48]).build()?.attenuation()?;
    /// let det = Detector::square(48, 300.0, 1020.0)?;
    /// // Two views 90 degrees apart; the rig frame is the first view's camera.
    /// let (a, b) = (CArmPose::ap(850.0, mu.center()).world_to_camera(),
    ///               CArmPose::new(std::f64::consts::FRAC_PI_2, 0.0, 0.0, 850.0, mu.center()).world_to_camera());
    /// let b_from_a = a.inverse().then(&b);
    /// let xa = Siddon::default().render(&mu, &Camera::new(det, a))?;
    /// let xb = Siddon::default().render(&mu, &Camera::new(det, b))?;
    /// let views = [
    ///     RefineView { xray: &xa, fov: None, detector: det, camera_from_rig: Pose::identity() },
    ///     RefineView { xray: &xb, fov: None, detector: det, camera_from_rig: b_from_a },
    /// ];
    /// let start = CArmPose::ap(850.0, mu.center() + Vector3::new(3.0, 2.0, -4.0)).world_to_camera();
    /// let config = RefineConfig::default().with_levels(vec![Level::new(1, [1, 1, 1], 2.0, 60)?]).with_learning_rates(7e-3, 1.0);
    /// let r = Refiner::new(&mu, config)?.refine_views(&views, &start, Some(Settle::default()))?;
    /// let (_, err_mm) = r.pose.distance(&a);
    /// assert!(err_mm < 1.0, "{err_mm}");
    /// assert_eq!(r.views.len(), 2);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn refine_views(
        &self,
        views: &[RefineView<'_>],
        initial: &Pose,
        settle: Option<Settle>,
    ) -> Result<JointRefinement, RefineError> {
        if let Some(s) = &settle {
            s.validate()?;
        }
        if views.is_empty() {
            return Err(RefineError::InvalidParameter {
                what: "views",
                reason: "a joint refinement needs at least one view".into(),
            });
        }
        let pivot = initial.apply(&self.center());
        let states = views
            .iter()
            .map(|v| {
                Ok(ViewState {
                    images: self.level_images(v.xray, v.fov, &v.detector)?,
                    camera_from_rig: v.camera_from_rig,
                    rig_from_camera: v.camera_from_rig.rotation().matrix().transpose(),
                    pivot: v.camera_from_rig.apply(&pivot),
                })
            })
            .collect::<Result<Vec<_>, RefineError>>()?;
        let config = self.config();
        let lr = {
            let (r, t) = (config.lr_rotation, config.lr_translation);
            Vector6::new(t, t, t, r, r, r)
        };
        let mut adam = Adam::new(config.amsgrad);
        let mut rng = config.sparse.map(|s| ChaCha8Rng::seed_from_u64(s.seed));
        let mut history = Vec::with_capacity(config.total_iterations());
        let mut iteration = 0usize;
        let mut best = (f64::NEG_INFINITY, Vector6::zeros());
        let mut finals = Vec::new();
        for (li, level) in config.levels.iter().enumerate() {
            // Each level restarts the search for its best pose from the previous level's best.
            let mut xi = best.1;
            best = (f64::NEG_INFINITY, xi);
            let rig = perturb(initial, &pivot, &xi);
            let inputs = states
                .iter()
                .map(|s| {
                    let camera = s.camera(s.images[li].detector, &rig);
                    self.level_inputs(li, &s.images[li], &camera, &s.pivot)
                })
                .collect::<Result<Vec<LevelInputs<'_>>, RefineError>>()?;
            let mut workspaces: Vec<LevelWorkspace> =
                inputs.iter().map(|i| LevelWorkspace::new(&i.image, i.mask.as_deref(), config.sparse)).collect();
            // The objective at `xi` and its gradient with respect to `xi` itself.
            let objective = |xi: &Vector6<f64>, workspaces: &mut [LevelWorkspace], rng: Option<&mut ChaCha8Rng>| {
                let rig = perturb(initial, &pivot, xi);
                let (score, grad) =
                    joint_score_and_gradient(&config.similarity, &states, &inputs, workspaces, li, &rig, rng)?;
                Ok::<_, RefineError>((score, left_jacobian(xi).transpose() * grad))
            };
            let mut since_best = 0usize;
            let mut newton = Newton::new();
            for n in 0..level.iterations {
                let (score, grad_xi) = objective(&xi, &mut workspaces, rng.as_mut())?;
                history.push(score);
                if score > best.0 + config.early_stop.map_or(0.0, |e| e.min_improvement) {
                    since_best = 0;
                } else {
                    since_best += 1;
                }
                if score > best.0 {
                    best = (score, xi);
                }
                if let Some(e) = config.early_stop
                    && since_best >= e.patience
                {
                    iteration += 1;
                    break;
                }
                match level.step {
                    LevelStep::Adam => {
                        let factor = config.schedule.factor(iteration);
                        xi -= adam.step(&-grad_xi, &(lr * factor));
                    }
                    LevelStep::Newton if n + 1 == level.iterations => {}
                    LevelStep::Newton if newton.keeps(score) => {
                        let l = left_jacobian(&xi);
                        let curvature = joint_curvature(&config.similarity, &states, &inputs, &mut workspaces)?;
                        xi = newton.step_from(xi, score, l.transpose() * curvature * l, grad_xi);
                    }
                    LevelStep::Newton => xi = newton.retry(),
                }
                iteration += 1;
            }
            if li + 1 == config.levels.len()
                && let Some(settle) = settle
            {
                xi = best.1;
                for i in 0..settle.iterations {
                    let (score, grad_xi) = objective(&xi, &mut workspaces, rng.as_mut())?;
                    history.push(score);
                    if score > best.0 {
                        best = (score, xi);
                    }
                    xi -= adam.step(&-grad_xi, &(lr * settle.factor(i)));
                }
            }
            if li + 1 == config.levels.len() {
                let rig = perturb(initial, &pivot, &best.1);
                for ((s, i), ws) in states.iter().zip(&inputs).zip(&mut workspaces) {
                    let detector = s.images[li].detector;
                    let camera = s.camera(detector, &rig);
                    let mut evaluate = |camera: &Camera, similarity: &Similarity| {
                        ws.evaluate(
                            &i.marcher,
                            &i.volume,
                            camera,
                            &s.pivot,
                            &i.image,
                            i.mask.as_deref(),
                            similarity,
                            false,
                        )
                    };
                    let similarity = evaluate(&camera, &config.similarity)?;
                    let check = evaluate(&camera, &Similarity::default())?;
                    let mut moved = 0.0;
                    for delta in CHECK_MOVES {
                        let moved_camera = Camera::new(detector, perturb(camera.world_to_camera(), &s.pivot, &delta));
                        moved += evaluate(&moved_camera, &Similarity::default())?;
                    }
                    finals.push(ViewRefinement {
                        pose: *camera.world_to_camera(),
                        similarity,
                        check_similarity: check,
                        check_drop: check - moved / CHECK_MOVES.len() as f64,
                    });
                }
            }
        }
        Ok(JointRefinement {
            pose: perturb(initial, &pivot, &best.1),
            similarity: best.0,
            views: finals,
            iterations: history.len(),
            history,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Level, RefineConfig};
    use rayemb_drr::{Phantom, Renderer, Siddon, Volume};
    use rayemb_geom::{CArmPose, RigidTransform};

    /// The scene of the joint tests: phantom seed 3 on a 40^3 grid, a 40 px detector, two views
    /// (LAO 0.2, CRA 0.1 and LAO 1.4, CAU 0.2) and the rig frame neither camera's, turned and
    /// shifted (its transform to world); a refiner of one 1 mm level.
    fn two_view_scene() -> (Volume<f32>, Detector, [Pose; 2], RigidTransform, Refiner) {
        let mu = Phantom::builder().seed(3).dims([40, 40, 40]).build().and_then(|p| p.attenuation()).unwrap();
        let det = Detector::square(40, 300.0, 1020.0).unwrap();
        let a = CArmPose::new(0.2, 0.1, 0.0, 850.0, mu.center()).world_to_camera();
        let b = CArmPose::new(1.4, -0.2, 0.1, 850.0, mu.center()).world_to_camera();
        let rig_to_world = RigidTransform::new(
            nalgebra::Rotation3::from_euler_angles(0.4, -0.7, 1.1),
            Vector3::new(30.0, -20.0, 10.0),
        );
        let config = RefineConfig::default().with_levels(vec![Level::new(1, [1, 1, 1], 1.0, 1).unwrap()]);
        let refiner = Refiner::new(&mu, config).unwrap();
        (mu, det, [a, b], rig_to_world, refiner)
    }

    /// The views' states for X-rays seen through cameras `from_rig` (rig to camera), the pivot
    /// in the rig's frame.
    fn view_states(
        refiner: &Refiner,
        xrays: &[Image],
        from_rig: &[Pose],
        det: &Detector,
        pivot: &Point3<f64>,
    ) -> Vec<ViewState> {
        xrays
            .iter()
            .zip(from_rig)
            .map(|(x, c)| ViewState {
                images: refiner.level_images(x, None, det).unwrap(),
                camera_from_rig: *c,
                rig_from_camera: c.rotation().matrix().transpose(),
                pivot: c.apply(pivot),
            })
            .collect()
    }

    /// Level 0's inputs for each view at the rig pose `rig`, and a workspace for each.
    fn level_zero<'a>(
        refiner: &'a Refiner,
        states: &'a [ViewState],
        det: &Detector,
        rig: &Pose,
    ) -> (Vec<LevelInputs<'a>>, Vec<LevelWorkspace>) {
        let inputs: Vec<LevelInputs<'a>> = states
            .iter()
            .map(|s| refiner.level_inputs(0, &s.images[0], &s.camera(*det, rig), &s.pivot).unwrap())
            .collect();
        let ws = inputs.iter().map(|i| LevelWorkspace::new(&i.image, i.mask.as_deref(), None)).collect();
        (inputs, ws)
    }

    /// The chained gradient is the joint objective's: central differences of the mean
    /// similarity along each rig coordinate, for two views whose cameras are turned in the rig.
    #[test]
    fn the_joint_gradient_is_the_objectives() {
        let (mu, det, [a, b], rig_to_world, refiner) = two_view_scene();
        let (a_from_rig, b_from_rig) = (rig_to_world.then(&a), rig_to_world.then(&b));
        let xa = Siddon::default().render(&mu, &Camera::new(det, a)).unwrap();
        let xb = Siddon::default().render(&mu, &Camera::new(det, b)).unwrap();
        // Away from the optimum, where the gradient is large.
        let truth_rig = rig_to_world.inverse();
        let pivot0 = truth_rig.apply(&mu.center());
        let rig = perturb(&truth_rig, &pivot0, &Vector6::new(2.0, -1.5, 3.0, 0.03, -0.02, 0.04));
        let pivot = rig.apply(&mu.center());
        let states = view_states(&refiner, &[xa, xb], &[a_from_rig, b_from_rig], &det, &pivot);
        let (inputs, mut ws) = level_zero(&refiner, &states, &det, &rig);
        let sim = Similarity::default();
        let (_, grad) = joint_score_and_gradient(&sim, &states, &inputs, &mut ws, 0, &rig, None).unwrap();
        let mut worst: f64 = 0.0;
        for k in 0..6 {
            let h = if k < 3 { 1e-3 } else { 1e-5 };
            let mut d = Vector6::zeros();
            d[k] = h;
            let mut at = |d: &Vector6<f64>| {
                joint_score_and_gradient(&sim, &states, &inputs, &mut ws, 0, &perturb(&rig, &pivot, d), None).unwrap().0
            };
            let fd = (at(&d) - at(&-d)) / (2.0 * h);
            // Per part: the rotation's entries are orders of magnitude larger (per rad, not mm).
            let part = if k < 3 { grad.fixed_rows::<3>(0).norm() } else { grad.fixed_rows::<3>(3).norm() };
            worst = worst.max((fd - grad[k]).abs() / part);
        }
        assert!(worst < 2e-2, "worst relative gap {worst}, gradient {grad:?}");
    }

    /// The joint curvature is the joint objective's Hessian in the rig's coordinates where the
    /// views' DRRs are their X-rays (so the term it drops vanishes): central differences of the
    /// chained gradient, for two views turned in the rig.
    #[test]
    fn the_joint_curvature_is_the_objectives_hessian_at_a_perfect_match() {
        let (mu, det, [a, b], rig_to_world, refiner) = two_view_scene();
        let from_rig = [rig_to_world.then(&a), rig_to_world.then(&b)];
        let rig = rig_to_world.inverse();
        let pivot = rig.apply(&mu.center());
        // The X-rays: the level's own DRRs at the true pose.
        let siddon: Vec<Image> =
            [a, b].iter().map(|p| Siddon::default().render(&mu, &Camera::new(det, *p)).unwrap()).collect();
        let first = view_states(&refiner, &siddon, &from_rig, &det, &pivot);
        let xrays: Vec<Image> = first
            .iter()
            .map(|s| {
                let camera = s.camera(det, &rig);
                let i = refiner.level_inputs(0, &s.images[0], &camera, &s.pivot).unwrap();
                i.marcher.render(&i.volume, &camera).unwrap()
            })
            .collect();
        let states = view_states(&refiner, &xrays, &from_rig, &det, &pivot);
        let (inputs, mut ws) = level_zero(&refiner, &states, &det, &rig);
        let sim = Similarity::with_gradient();
        let gradient_at = |ws: &mut [LevelWorkspace], d: &Vector6<f64>| {
            joint_score_and_gradient(&sim, &states, &inputs, ws, 0, &perturb(&rig, &pivot, d), None).unwrap().1
        };
        gradient_at(&mut ws, &Vector6::zeros());
        let curvature = joint_curvature(&sim, &states, &inputs, &mut ws).unwrap();
        let mut hessian = Matrix6::zeros();
        for k in 0..6 {
            let h = if k < 3 { 0.05 } else { 2e-4 };
            let mut d = Vector6::zeros();
            d[k] = h;
            let column = (gradient_at(&mut ws, &d) - gradient_at(&mut ws, &-d)) / (2.0 * h);
            hessian.set_column(k, &column);
        }
        let s = Matrix6::from_diagonal(&Vector6::new(1.0, 1.0, 1.0, 0.01, 0.01, 0.01));
        let (c, h) = (s * curvature * s, -(s * (hessian + hessian.transpose()) * 0.5 * s));
        assert!((c - h).norm() < 0.1 * h.norm(), "{c} against {h}");
    }
}
