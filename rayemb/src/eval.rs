//! Evaluation against known poses, as the paper reports it: per-view metrics (mTRE, mPD,
//! rotation and translation error, PnP's depth and lateral error, landmark 2D errors), their
//! aggregation per method (25th / 50th / 95th percentiles, GFR at 10 and 5 mm, success under
//! 2 mm), the paper's two tables (Table 1: mTRE, Table 2: mPD) as data, Markdown and JSON, and
//! how well a confidence check flags a method's gross failures and spares its good poses
//! ([`FlagRates`]).
//!
//! ```
//! use rayemb::eval::{MethodSummary, Table, ViewMetrics};
//! use rayemb::geom::nalgebra::{Point3, Vector3};
//! use rayemb::geom::{CArmPose, Camera, Detector, RigidTransform};
//!
//! let truth = Camera::new(Detector::square(256, 300.0, 1020.0)?, CArmPose::ap(850.0, Point3::origin()).world_to_camera());
//! let landmarks = [Point3::new(-30.0, 0.0, 0.0), Point3::new(30.0, 10.0, -20.0)];
//! // A found pose 2 mm off along the camera's x axis.
//! let found = truth.world_to_camera().then(&RigidTransform::from_axis_angle(Vector3::zeros(), Vector3::new(2.0, 0.0, 0.0)));
//! let view = ViewMetrics::new(&landmarks, &truth, &found)?;
//! assert!((view.mtre_mm - 2.0).abs() < 1e-9 && (view.lateral_err_mm - 2.0).abs() < 1e-9);
//! let summary = MethodSummary::new(&[Some(view), None], 1500.0)?; // the second view failed
//! assert_eq!((summary.cases, summary.gfr10), (2, 0.5));
//! let table = Table::new().with_method("rayemb", summary);
//! assert!(table.mtre_markdown().contains("| rayemb |"));
//! # Ok::<(), rayemb::RayembError>(())
//! ```

use nalgebra::{Point2, Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::RayembError;
use crate::benchmark::BenchmarkCase;
use crate::drr::{HuConversion, Volume};
use crate::geom::{CArmPose, Detector};
use crate::refine::{RefineConfig, Refinement, Refiner};
use crate::registration::{Registration, RegistrationResult};
use crate::xray::{WorkingXray, Xray};
use rayemb_geom::{Camera, Pose, gfr, mpd, mtre, percentile};

/// How one registered view compares with its true pose. Distances in mm, angles in radians;
/// landmarks in CT world coordinates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewMetrics {
    /// Mean target registration error over the landmarks (the paper's Eq. 9).
    pub mtre_mm: f64,
    /// Mean projection distance on the detector (Eq. 10); infinite when the found pose puts a
    /// landmark behind its source (a gross failure by any measure).
    pub mpd_mm: f64,
    /// Angle of the rotation between the found and the true pose.
    pub rotation_err_rad: f64,
    /// Distance between their translations (world to camera).
    pub translation_err_mm: f64,
    /// The landmarks' centroid in the found camera frame minus in the true one, along the
    /// viewing axis (the error a single view constrains least).
    pub depth_err_mm: f64,
    /// The same offset across the viewing axis.
    pub lateral_err_mm: f64,
    /// Distances (px) between found and true 2D landmarks, when the method finds landmarks
    /// ([`ViewMetrics::with_landmark_errors`]); empty otherwise.
    pub landmark_errors_px: Vec<f64>,
}

impl ViewMetrics {
    /// The metrics of a found `world_to_camera` pose against the true camera `truth`, over
    /// `landmarks` (CT world, mm). Errors on no landmarks or non-finite poses.
    ///
    /// See the [module](self) example.
    pub fn new(landmarks: &[Point3<f64>], truth: &Camera, found: &Pose) -> Result<Self, RayembError> {
        let true_pose = truth.world_to_camera();
        if !found.to_matrix4().iter().all(|v| v.is_finite()) {
            return Err(RayembError::NonFinite { what: "the found pose" });
        }
        let mtre_mm = mtre(landmarks, true_pose, found)?;
        let mpd_mm = mpd(landmarks, truth, &truth.with_pose(*found)).unwrap_or(f64::INFINITY);
        let (rotation_err_rad, translation_err_mm) = found.distance(true_pose);
        let centroid = landmarks.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / landmarks.len() as f64;
        let c = Point3::from(centroid);
        let gap = found.apply(&c) - true_pose.apply(&c);
        Ok(Self {
            mtre_mm,
            mpd_mm,
            rotation_err_rad,
            translation_err_mm,
            depth_err_mm: gap.z,
            lateral_err_mm: gap.xy().norm(),
            landmark_errors_px: Vec::new(),
        })
    }

    /// Adds the 2D landmark errors: `found` and `truth` are the same landmarks' pixels (pixel
    /// frame), pairwise.
    ///
    /// ```
    /// # use rayemb::eval::ViewMetrics;
    /// # use rayemb::geom::nalgebra::Point2;
    /// let e = ViewMetrics::landmark_errors(&[Point2::new(3.0, 4.0)], &[Point2::origin()])?;
    /// assert_eq!(e, vec![5.0]);
    /// # Ok::<(), rayemb::RayembError>(())
    /// ```
    pub fn with_landmark_errors(mut self, found: &[Point2<f64>], truth: &[Point2<f64>]) -> Result<Self, RayembError> {
        self.landmark_errors_px = Self::landmark_errors(found, truth)?;
        Ok(self)
    }

    /// Distances (px) between pairs of found and true pixels; an error if the counts differ.
    ///
    /// See [`ViewMetrics::with_landmark_errors`].
    pub fn landmark_errors(found: &[Point2<f64>], truth: &[Point2<f64>]) -> Result<Vec<f64>, RayembError> {
        if found.len() != truth.len() {
            return Err(RayembError::Mismatch {
                what: "found landmarks (one per true one)",
                expected: truth.len(),
                got: found.len(),
            });
        }
        Ok(found.iter().zip(truth).map(|(f, t)| (f - t).norm()).collect())
    }
}

/// A benchmark view registered by [`Registration::register`], measured at the PnP pose (the
/// paper's "RayEmb" row, with each landmark's 2D error against its point's true projection) and
/// at the refined one ("RayEmb" + refinement).
#[derive(Debug, Clone)]
pub struct RegisteredView {
    /// What the registration returned.
    pub result: RegistrationResult,
    /// The metrics of the PnP pose, with the landmarks' 2D errors (px).
    pub pnp: ViewMetrics,
    /// The metrics of the final pose.
    pub registered: ViewMetrics,
    /// The landmarks whose points project into the true view: indices into
    /// `result.landmarks`, in order; `found_px` and `true_px` follow them.
    pub seen: Vec<usize>,
    /// Those landmarks (pixel frame of the X-ray) and their points' true projections, pair by
    /// pair (what `pnp`'s landmark errors measure).
    pub found_px: Vec<Point2<f64>>,
    /// See [`found_px`](Self::found_px).
    pub true_px: Vec<Point2<f64>>,
}

impl RegisteredView {
    /// Registers `case`'s X-ray (with the intensity model its `case.json` names, its whole
    /// detector, no field of view given: [`BenchmarkCase::xray`]) and measures the poses
    /// over `landmarks` (CT world, mm). An error is the registration's: the paper counts such a
    /// view as a gross failure ([`MethodSummary::new`] takes it as `None`).
    ///
    /// ```no_run
    /// # use rayemb::{Registration, benchmark::Benchmark, eval::RegisteredView};
    /// # fn run(registration: &Registration) -> Result<(), rayemb::RayembError> {
    /// let set = Benchmark::open("../shared/eval-dev")?;
    /// let view = RegisteredView::new(registration, &set.load(0)?, &set.landmark_points())?;
    /// println!("PnP {:.1} mm, refined {:.2} mm", view.pnp.mtre_mm, view.registered.mtre_mm);
    /// # Ok(()) }
    /// ```
    pub fn new(
        registration: &Registration,
        case: &BenchmarkCase,
        landmarks: &[Point3<f64>],
    ) -> Result<Self, RayembError> {
        Self::with_xray(registration, case, &case.xray(false)?, landmarks)
    }

    /// [`new`](Self::new) with the X-ray given: `case`'s image with another intensity model
    /// or field of view.
    pub fn with_xray(
        registration: &Registration,
        case: &BenchmarkCase,
        xray: &Xray,
        landmarks: &[Point3<f64>],
    ) -> Result<Self, RayembError> {
        let result = registration.register_xray(xray)?;
        let ((seen, found_px), true_px): ((Vec<_>, Vec<_>), Vec<_>) = result
            .landmarks
            .iter()
            .enumerate()
            .filter_map(|(i, l)| case.camera.project(&registration.points()[l.point]).map(|uv| ((i, l.pixel), uv)))
            .unzip();
        let pnp = ViewMetrics::new(landmarks, &case.camera, &result.estimate.pnp.pose)?
            .with_landmark_errors(&found_px, &true_px)?;
        let registered = ViewMetrics::new(landmarks, &case.camera, &result.estimate.pose)?;
        Ok(Self { result, pnp, registered, seen, found_px, true_px })
    }
}

/// The paper's "DiffDRR-only" baseline: intensity refinement alone
/// ([`RefineConfig::diffdrr_only`]: the default schedule stretched to 150 iterations) from a
/// standard AP view, the CT's centre at 850 mm from the source; no landmarks.
///
/// ```
/// use rayemb::drr::{HuConversion, Phantom, Renderer, Siddon};
/// use rayemb::eval::ApBaseline;
/// use rayemb::geom::{CArmPose, Camera, Detector};
/// use rayemb::Xray;
/// let p = Phantom::builder().dims([48, 48, 48]).build()?;
/// let baseline = ApBaseline::new(p.hu(), 2.0)?;
/// let density = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(p.hu())?;
/// let detector = Detector::square(128, 300.0, 1020.0)?;
/// let truth = CArmPose::new(0.05, 0.02, 0.0, 850.0, density.center()).world_to_camera();
/// let xray = Siddon::default().render(&density, &Camera::new(detector, truth))?;
/// let refined = baseline.register(&Xray::new(xray), &detector, 128)?;
/// let start = CArmPose::ap(850.0, density.center()).world_to_camera();
/// assert!(refined.pose.distance(&truth).0 < start.distance(&truth).0);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug)]
pub struct ApBaseline {
    refiner: Refiner,
    center: Point3<f64>,
}

impl ApBaseline {
    /// The baseline for `ct` (HU, CT world affine), its DRRs integrating DiffDRR's density with
    /// `bone_multiplier` (as [`PrepareConfig::bone_multiplier`](crate::PrepareConfig::bone_multiplier)).
    pub fn new(ct: &Volume<f32>, bone_multiplier: f32) -> Result<Self, RayembError> {
        let density = HuConversion::diffdrr().with_bone_multiplier(bone_multiplier).apply(ct)?;
        Ok(Self { refiner: Refiner::new(&density, RefineConfig::diffdrr_only())?, center: ct.center() })
    }

    /// The pose of `xray` (taken with `detector`), refined from the AP view on the working
    /// image of `working_size` px (as [`Registration`] resamples X-rays).
    pub fn register(&self, xray: &Xray, detector: &Detector, working_size: usize) -> Result<Refinement, RayembError> {
        let working = WorkingXray::new(xray, detector, working_size)?;
        let start = CArmPose::ap(850.0, self.center).world_to_camera();
        Ok(self.refiner.refine_masked(&working.image, working.fov.as_ref(), &Camera::new(working.detector, start))?)
    }
}

/// How well a confidence check separates a method's gross failures (mTRE over 10 mm, GFR@10mm's)
/// from its good poses (under 2 mm) over a set of views: how many of each it flagged. A view the
/// method could not register (`None`) is a failure, and flagged (the error says so).
///
/// ```
/// use rayemb::eval::FlagRates;
/// // (mTRE in mm, or None for an error; whether the check flagged it)
/// let views = [(Some(0.4), false), (Some(1.1), true), (Some(55.0), true), (Some(12.0), false), (None, false)];
/// let r = FlagRates::new(&views);
/// assert_eq!((r.failures, r.failures_flagged, r.good, r.good_flagged), (3, 2, 2, 1));
/// assert_eq!((r.flagged_share(), r.false_alarm_share()), (Some(2.0 / 3.0), Some(0.5)));
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct FlagRates {
    /// Views over 10 mm, errors included.
    pub failures: usize,
    /// Those flagged.
    pub failures_flagged: usize,
    /// Views under 2 mm.
    pub good: usize,
    /// Those flagged: false alarms.
    pub good_flagged: usize,
}

impl FlagRates {
    /// Counts `views`: each view's mTRE (mm; `None` where the method failed) and whether the
    /// check flagged it.
    pub fn new(views: &[(Option<f64>, bool)]) -> Self {
        let mut r = Self { failures: 0, failures_flagged: 0, good: 0, good_flagged: 0 };
        for &(mtre, flagged) in views {
            match mtre {
                None => {
                    r.failures += 1;
                    r.failures_flagged += 1;
                }
                Some(e) if e > 10.0 => {
                    r.failures += 1;
                    r.failures_flagged += usize::from(flagged);
                }
                Some(e) if e < 2.0 => {
                    r.good += 1;
                    r.good_flagged += usize::from(flagged);
                }
                Some(_) => {}
            }
        }
        r
    }

    /// The share of the failures flagged (`None` without failures).
    pub fn flagged_share(&self) -> Option<f64> {
        (self.failures > 0).then(|| self.failures_flagged as f64 / self.failures as f64)
    }

    /// The share of the good views flagged (`None` without good views).
    pub fn false_alarm_share(&self) -> Option<f64> {
        (self.good > 0).then(|| self.good_flagged as f64 / self.good as f64)
    }
}

/// One method's results over a set of views, in the paper's columns. Fractions in [0, 1]; a
/// view the method could not register (`None`) counts as infinitely wrong: a gross failure,
/// and in every percentile it reaches.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MethodSummary {
    /// Number of views.
    pub cases: usize,
    /// 25th percentile of mTRE (mm).
    pub mtre_p25: f64,
    /// Median mTRE (mm).
    pub mtre_p50: f64,
    /// 95th percentile of mTRE (mm).
    pub mtre_p95: f64,
    /// 25th percentile of mPD (mm on the detector).
    pub mpd_p25: f64,
    /// Median mPD (mm).
    pub mpd_p50: f64,
    /// 95th percentile of mPD (mm).
    pub mpd_p95: f64,
    /// Fraction of views with mTRE above 10 mm (the paper's gross failure rate).
    pub gfr10: f64,
    /// Fraction above 5 mm.
    pub gfr5: f64,
    /// Fraction under 2 mm.
    pub success_2mm: f64,
    /// Mean time per view (ms).
    pub ms_per_image: f64,
}

impl MethodSummary {
    /// Summarises `views` (one per view; `None` where the method failed) that took
    /// `ms_per_image` each on average. Errors on no views.
    ///
    /// See the [module](self) example.
    pub fn new(views: &[Option<ViewMetrics>], ms_per_image: f64) -> Result<Self, RayembError> {
        let mtres: Vec<f64> = views.iter().map(|v| v.as_ref().map_or(f64::INFINITY, |v| v.mtre_mm)).collect();
        let mpds: Vec<f64> = views.iter().map(|v| v.as_ref().map_or(f64::INFINITY, |v| v.mpd_mm)).collect();
        let under = |t: f64| mtres.iter().filter(|e| **e < t).count() as f64 / mtres.len().max(1) as f64;
        Ok(Self {
            cases: views.len(),
            mtre_p25: percentile(&mtres, 25.0)?,
            mtre_p50: percentile(&mtres, 50.0)?,
            mtre_p95: percentile(&mtres, 95.0)?,
            mpd_p25: percentile(&mpds, 25.0)?,
            mpd_p50: percentile(&mpds, 50.0)?,
            mpd_p95: percentile(&mpds, 95.0)?,
            gfr10: gfr(&mtres, 10.0)?,
            gfr5: gfr(&mtres, 5.0)?,
            success_2mm: under(2.0),
            ms_per_image,
        })
    }
}

/// The paper's Tables 1 (mTRE) and 2 (mPD): one row per method, in the order added.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Table {
    /// The methods' names and summaries.
    pub methods: Vec<(String, MethodSummary)>,
}

impl Table {
    /// An empty table.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a method's row.
    pub fn with_method(mut self, name: impl Into<String>, summary: MethodSummary) -> Self {
        self.methods.push((name.into(), summary));
        self
    }

    /// Table 1 as Markdown: mTRE percentiles (mm) and GFR at 10 and 5 mm (%).
    pub fn mtre_markdown(&self) -> String {
        self.markdown("mTRE", |s| [s.mtre_p25, s.mtre_p50, s.mtre_p95])
    }

    /// Table 2 as Markdown: mPD percentiles (mm) and GFR at 10 and 5 mm (%, by mTRE as in the
    /// paper).
    pub fn mpd_markdown(&self) -> String {
        self.markdown("mPD", |s| [s.mpd_p25, s.mpd_p50, s.mpd_p95])
    }

    /// The table as one JSON object `{"cases": .., "methods": {name: summary, ..}}`.
    ///
    /// ```
    /// # use rayemb::eval::Table;
    /// assert_eq!(Table::new().to_json()["methods"], serde_json::json!({}));
    /// ```
    pub fn to_json(&self) -> serde_json::Value {
        let methods: serde_json::Map<String, serde_json::Value> = self
            .methods
            .iter()
            .map(|(name, s)| (name.clone(), serde_json::to_value(s).unwrap_or(serde_json::Value::Null)))
            .collect();
        let cases = self.methods.first().map(|(_, s)| s.cases);
        serde_json::json!({"cases": cases, "methods": methods})
    }

    fn markdown(&self, metric: &str, columns: impl Fn(&MethodSummary) -> [f64; 3]) -> String {
        let mut out = format!(
            "| method | {metric} 25th (mm) | {metric} 50th (mm) | {metric} 95th (mm) | GFR@10mm | GFR@5mm |\n|---|---|---|---|---|---|\n"
        );
        for (name, s) in &self.methods {
            let [a, b, c] = columns(s).map(fmt_mm);
            out += &format!("| {name} | {a} | {b} | {c} | {:.1} % | {:.1} % |\n", s.gfr10 * 100.0, s.gfr5 * 100.0);
        }
        out
    }
}

fn fmt_mm(v: f64) -> String {
    if v.is_finite() { format!("{v:.2}") } else { "failed".into() }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use rayemb_geom::{CArmPose, Detector, RigidTransform};

    fn camera() -> Camera {
        Camera::new(
            Detector::square(256, 300.0, 1020.0).unwrap(),
            CArmPose::ap(850.0, Point3::origin()).world_to_camera(),
        )
    }

    fn shifted(by: Vector3<f64>) -> Pose {
        camera().world_to_camera().then(&RigidTransform::from_axis_angle(Vector3::zeros(), by))
    }

    #[test]
    fn depth_and_lateral_errors_split_the_offset_along_the_viewing_axis() {
        let landmarks = [Point3::new(-20.0, 5.0, 3.0), Point3::new(25.0, -5.0, -3.0)];
        let v = ViewMetrics::new(&landmarks, &camera(), &shifted(Vector3::new(3.0, 4.0, 12.0))).unwrap();
        assert!((v.depth_err_mm - 12.0).abs() < 1e-9, "{v:?}");
        assert!((v.lateral_err_mm - 5.0).abs() < 1e-9, "{v:?}");
        assert!((v.mtre_mm - 13.0).abs() < 1e-9 && (v.translation_err_mm - 13.0).abs() < 1e-9);
        assert!(v.rotation_err_rad.abs() < 1e-12);
        // Moving along the viewing axis shrinks the projection a little; moving across it
        // shifts it by the magnification (1020 / 850 = 1.2) on the detector.
        let lateral = ViewMetrics::new(&landmarks, &camera(), &shifted(Vector3::new(5.0, 0.0, 0.0))).unwrap();
        assert!((lateral.mpd_mm / 5.0 - 1020.0 / 850.0).abs() < 0.05, "{lateral:?}");
    }

    #[test]
    fn failed_views_are_gross_failures_and_reach_the_upper_percentiles() {
        let landmarks = [Point3::new(0.0, 0.0, 0.0), Point3::new(10.0, 0.0, 0.0)];
        let views: Vec<Option<ViewMetrics>> = [1.0, 2.0, 3.0, 6.0, 20.0]
            .iter()
            .map(|d| ViewMetrics::new(&landmarks, &camera(), &shifted(Vector3::new(*d, 0.0, 0.0))).ok())
            .chain([None])
            .collect();
        let s = MethodSummary::new(&views, 10.0).unwrap();
        assert_eq!(s.cases, 6);
        assert!((s.gfr10 - 2.0 / 6.0).abs() < 1e-12 && (s.gfr5 - 3.0 / 6.0).abs() < 1e-12);
        assert!((s.success_2mm - 1.0 / 6.0).abs() < 1e-12, "2.0 is not under 2 mm");
        assert!((s.mtre_p50 - 4.5).abs() < 1e-9, "{s:?}");
        assert!(s.mtre_p95.is_infinite() && s.mtre_p25 > 1.0);
        assert!(MethodSummary::new(&[], 1.0).is_err());
    }

    #[test]
    fn bad_inputs_are_errors() {
        assert!(ViewMetrics::new(&[], &camera(), &shifted(Vector3::zeros())).is_err());
        let nan = RigidTransform::from_axis_angle(Vector3::zeros(), Vector3::new(f64::NAN, 0.0, 0.0));
        assert!(ViewMetrics::new(&[Point3::origin()], &camera(), &nan).is_err());
        assert!(ViewMetrics::landmark_errors(&[Point2::origin()], &[]).is_err());
    }

    #[test]
    fn tables_list_methods_in_order_and_mark_failures() {
        let landmarks = [Point3::origin()];
        let ok = ViewMetrics::new(&landmarks, &camera(), &shifted(Vector3::new(1.0, 0.0, 0.0))).unwrap();
        let good = MethodSummary::new(&[Some(ok.clone()), Some(ok)], 5.0).unwrap();
        let bad = MethodSummary::new(&[None, None], 5.0).unwrap();
        let t = Table::new().with_method("rayemb_refined", good).with_method("refine_only_ap", bad);
        let md = t.mtre_markdown();
        let rows: Vec<&str> = md.lines().skip(2).collect();
        assert_eq!(rows.len(), 2);
        assert!(rows[0].starts_with("| rayemb_refined | 1.00 | 1.00 | 1.00 | 0.0 % | 0.0 % |"), "{md}");
        assert!(rows[1].contains("failed") && rows[1].ends_with("| 100.0 % | 100.0 % |"), "{md}");
        assert!(t.mpd_markdown().contains("mPD 50th"));
        let json = t.to_json();
        assert_eq!(json["cases"], 2);
        assert_eq!(json["methods"]["rayemb_refined"]["gfr10"], 0.0);
    }
}
