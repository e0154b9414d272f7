//! The settings of a registration ([`RegistrationConfig`]): the paper's defaults, their checks
//! and setters. [`crate::prepared`] stores them with a prepared CT; [`crate::registration`]
//! runs them.

use crate::embed::{ShiftEnsemble, Weights};
use crate::error::RayembError;
use crate::geom::{Detector, TemplateGrid};
use crate::pnp::PnpConfig;
use crate::refine::{RefineConfig, Settle};
use crate::subspace::TtaConfig;

/// Settings of [`Registration`](crate::Registration): what a preparation of the CT fixes
/// ([`prepare`](Self::prepare), a [`PrepareConfig`]) and what each X-ray's registration may
/// change (the rest). The defaults are the paper's: the 18 x 18 template grid, 3000
/// points in the bone mask, the top 600 by similarity over 10 test-time-augmentation rounds of 4
/// templates (each round's search coarse to fine,
/// [`SearchMode::CoarseToFine`](crate::subspace::SearchMode::CoarseToFine): a search on a
/// map of half the resolution, then each point's best candidates at full resolution, which
/// finds the exhaustive search's landmarks in a fraction of its time; docs/speed.md has the
/// benchmarks it was measured on), MAGSAC++ with a 10 px threshold, 10000 iterations and confidence 0.9999 (with the
/// bone kept between the source and the detector, [`bone_depth`](Self::bone_depth)); then the
/// paper's multi-scale NCC refinement on a schedule of ours, [`RefineConfig::precise`] (32, 64
/// and 128 px levels of the 256 px working image every X-ray is resampled to), with a quarter
/// of the whole-image NCC's weight given to gradient NCC, which X-rays made by physics need.
///
/// ```
/// use rayemb::registration::RegistrationConfig;
/// let c = RegistrationConfig::default();
/// assert_eq!((c.prepare.points, c.tta.top_k, c.tta.rounds, c.pnp.threshold_px), (3000, 600, 10, 10.0));
/// assert_eq!(c.refine, Some(rayemb::refine::RefineConfig::precise()));
/// assert!(c.second_hypothesis && c.bone_depth == Some([0.0, 1.0]));
/// let fast = c.with_points(1000).with_seed(7).without_refinement();
/// assert!(fast.refine.is_none() && fast.prepare.points == 1000 && fast.prepare.seed == 7);
/// // Stored as JSON, the preparation's fields beside the others; missing fields read as the
/// // defaults.
/// let json = serde_json::to_string(&fast).unwrap();
/// assert_eq!(serde_json::from_str::<RegistrationConfig>(&json).unwrap(), fast);
/// assert_eq!(serde_json::from_str::<RegistrationConfig>(r#"{"points": 500}"#).unwrap().tta.top_k, 600);
/// ```
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
#[non_exhaustive]
pub struct RegistrationConfig {
    /// What a preparation of the CT fixes: templates, bone points, the refinement's density,
    /// the working resolution. A prepared CT serves only configs with the same `prepare`.
    #[serde(flatten)]
    pub prepare: PrepareConfig,
    /// Landmark search and test-time augmentation, with its own seed (the template subsets').
    pub tta: TtaConfig,
    /// The robust PnP solver, with its own seed (the minimal samples').
    pub pnp: PnpConfig,
    /// Refinement of the PnP pose; `None` stops at PnP.
    pub refine: Option<RefineConfig>,
    /// `[near, far]`, as fractions of the detector's source-to-detector distance: where along
    /// the beam the solved pose may put the centroid of the bone points that have landmarks.
    /// The default `[0, 1]` is the geometry of every X-ray: the patient lies between the source
    /// and the detector. The solver drops poses outside it ([`PnpConfig::depth_range_mm`],
    /// intersected with the range [`pnp`](Self::pnp) has of its own), which from few inlying
    /// landmarks can otherwise win with the CT a metre behind the detector; `None` leaves
    /// [`pnp`](Self::pnp)'s as it is.
    pub bone_depth: Option<[f64; 2]>,
    /// Whether to solve PnP a second time on the landmarks the first pose leaves out, refine
    /// that pose too, and keep whichever the refinement scores higher at its finest level
    /// (without refinement, whichever has the higher
    /// [`agreement`](crate::PoseEstimate::agreement)). A consensus of a few hundred landmarks
    /// can still be a wrong pose, tens of degrees off, from which no refinement recovers; the
    /// right pose's landmarks are then among the outliers. It costs a second refinement, of the
    /// coarser levels only when the two starts part there ([`prune_hypotheses`](Self::prune_hypotheses)). The
    /// Fixed Landmark baseline (`rayemb::fixed_landmark`, feature `eval`) follows the same rule
    /// with its own landmarks. Default `true`.
    pub second_hypothesis: bool,
    /// With [`second_hypothesis`](Self::second_hypothesis) and a refinement of several levels:
    /// whether both starts run through every level but the finest and, when they end there in
    /// different places (a wrong consensus and its rival), only the one scoring higher runs the
    /// finest (`true`); or both always run every level and are compared at the finest
    /// (`false`). The finest level costs about as much as the coarser ones together, and the
    /// confidence check runs there. Two starts that end the coarse levels at one optimum (within
    /// 10 mm and 2 degrees) both run it: the better of two nearly equal optima is worth it.
    /// docs/speed.md has what it saves and costs. Default `true`.
    pub prune_hypotheses: bool,
    /// With [`prune_hypotheses`](Self::prune_hypotheses): whether two starts that end the
    /// coarse levels at one optimum both run the finest level, the better kept (`true`, a
    /// restart), or only the one scoring higher at the coarse levels does (`false`, one
    /// finest level less). docs/speed.md has what it saves and costs. Default `true`.
    pub restart_in_basin: bool,
    /// The confidence check: a refined result whose check similarity at the refinement's finest
    /// level ([`Refinement::check_similarity`](crate::refine::Refinement::check_similarity):
    /// global and patch NCC, 0.5 each, inside the field of view, whatever the refinement's
    /// objective) is below this carries a [`Warning::LowSimilarity`](crate::Warning::LowSimilarity). That similarity tells a
    /// gross failure from a good pose where the whole-image
    /// [`agreement`](crate::PoseEstimate::agreement) does not (the body's outline dominates
    /// it), but scatter's fog lowers it at good poses too; docs/physics.md says how the
    /// default 0.8 separates the benchmarks' views. `None`: no check.
    pub low_similarity: Option<f64>,
    /// The sharpness check: a refined result whose check similarity falls by less than this,
    /// on average, when the pose moves 5 mm across the view or rolls 3 degrees
    /// ([`Refinement::check_drop`](crate::refine::Refinement::check_drop)) carries a
    /// [`Warning::FlatSimilarity`](crate::Warning::FlatSimilarity). A pose that explains the X-ray's bone sits on a sharp peak
    /// whatever the image's contrast, one that fits only a fog or the body's outline on a
    /// flat one, so this check holds on X-rays where [`low_similarity`](Self::low_similarity)
    /// cannot; docs/physics.md has the views it was chosen on. Default 0.03; `None`: no check.
    pub flat_similarity: Option<f64>,
    /// The joint refinement's last phase in [`Registration::register_views`](crate::Registration::register_views)
    /// ([`Settle`]: falling steps at the last level, where a view pair's error is its views'
    /// lateral precision). `None`: the schedule alone.
    pub views_settle: Option<Settle>,
    /// Starts that do not come from the landmarks: a search over the template grid's poses
    /// ([`SearchStarts`]), refined like the PnP starts and kept when the refinement scores
    /// them higher. For X-rays whose landmarks are lost (heavy scatter, the body beyond the
    /// scan), from which PnP starts far outside the refinement's basin. By default it searches
    /// only when the refined PnP start sits on a flat similarity peak
    /// ([`SearchStarts::only_when_flat`]) or fails the tile check
    /// ([`SearchStarts::when_misaligned`]), so registrations that succeed cost nothing more;
    /// docs/physics.md has what it gains and costs. `None`: no search.
    pub search_starts: Option<SearchStarts>,
    /// The tile check of the found pose ([`AlignmentCheck`]): a pose at which too few tiles of
    /// the DRR line up with the X-ray carries a [`Warning::Misaligned`](crate::Warning::Misaligned),
    /// whatever the image's contrast, fog or noise. docs/physics.md has the views it was chosen
    /// on and the views it was tested on. `None`: no check.
    pub alignment_check: Option<AlignmentCheck>,
}

/// The tile check of a found pose ([`RegistrationConfig::alignment_check`]): a DRR at the
/// pose, at the working resolution, cut into tiles that are each matched to the X-ray over
/// small shifts ([`tile_alignment`](crate::refine::tile_alignment)), inside the field of view
/// and, where the refinement leaves out the pixels beyond the scan, inside the scan's coverage.
/// The pose is flagged when fewer than [`min_aligned`](Self::min_aligned) of the tiles match
/// best where they are, or when fewer than [`min_tiles`](Self::min_tiles) tiles have edges to
/// judge by.
///
/// ```
/// use rayemb::{AlignmentCheck, refine::Alignment};
/// let c = AlignmentCheck::default();
/// assert!(c.flags(&Alignment { tiles: 20, aligned: 9 }));
/// assert!(!c.flags(&Alignment { tiles: 20, aligned: 10 }));
/// assert!(c.flags(&Alignment { tiles: 3, aligned: 3 }));
/// ```
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AlignmentCheck {
    /// How the tiles are cut and matched.
    pub tiles: crate::refine::TileAlignment,
    /// The least fraction of the tiles that must line up (0-1).
    pub min_aligned: f64,
    /// The fewest tiles with edges to judge a pose by (at least 1): a pose that puts almost no
    /// bone edge inside the field of view explains little of the X-ray.
    pub min_tiles: usize,
}

impl Default for AlignmentCheck {
    /// The default tiles, half of them aligned, at least 4 tiles.
    fn default() -> Self {
        Self { tiles: Default::default(), min_aligned: 0.5, min_tiles: 4 }
    }
}

impl AlignmentCheck {
    /// Whether `alignment` fails the check.
    pub fn flags(&self, alignment: &crate::refine::Alignment) -> bool {
        alignment.tiles < self.min_tiles || alignment.fraction() < self.min_aligned
    }
}

/// Refinement starts from a coarse search over poses ([`Refiner::search`](crate::refine::Refiner::search)):
/// the template grid's views, each also rolled about the beam by [`in_plane`](Self::in_plane),
/// ranked by the gradient correlation of small DRRs with the X-ray (each shifted across the
/// beam to its best match), the best few refined.
///
/// ```
/// let s = rayemb::SearchStarts::default();
/// assert!(s.only_when_flat && s.when_misaligned && s.starts == 3 && s.in_plane.len() == 3);
/// ```
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SearchStarts {
    /// How the candidates are compared with the X-ray.
    pub search: crate::refine::PoseSearch,
    /// Rolls about the beam tried at each template view (radians); the benchmarks' views roll
    /// by up to 10 degrees.
    pub in_plane: Vec<f64>,
    /// How many of the best-ranked candidates are refined (candidates in one basin with one
    /// taken before are passed over).
    pub starts: usize,
    /// Search only when the refined pose from the landmarks sits on a flat similarity peak
    /// (its [`check_drop`](crate::refine::Refinement::check_drop) below
    /// [`RegistrationConfig::flat_similarity`], a
    /// [`Warning::FlatSimilarity`](crate::Warning::FlatSimilarity)), and replace it only by a
    /// search start whose refined pose sits on a sharp one (the best of those by the
    /// refinement's similarity) (`true`); or search always and keep whichever refined pose
    /// sits on a sharp peak when the other does not, else the one of higher similarity
    /// (`false`). On the physical benchmarks a wrong pose can score a higher similarity than
    /// the right one, but a flat peak is nearly always a wrong pose (docs/physics.md); without
    /// `flat_similarity` the first rule searches only for [`when_misaligned`](Self::when_misaligned).
    pub only_when_flat: bool,
    /// With [`only_when_flat`](Self::only_when_flat) and [`RegistrationConfig::alignment_check`]:
    /// search also when the refined pose from the landmarks sits on a sharp peak but fails the
    /// tile check, and replace it then only by a search start that passes; among the search's
    /// starts, one that passes the check is preferred to one that fails it. On the physical
    /// benchmarks a wrong pose can sit on a sharp peak; the tile check still flags it
    /// (docs/physics.md). Default `true`.
    pub when_misaligned: bool,
}

impl SearchStarts {
    /// The candidate poses (CT world -> camera): each view of `grid` about `center` (CT world,
    /// mm), rolled by each of [`in_plane`](Self::in_plane).
    ///
    /// ```
    /// use rayemb::geom::{TemplateGrid, nalgebra::Point3};
    /// let poses = rayemb::SearchStarts::default().candidates(&TemplateGrid::default(), Point3::origin())?;
    /// assert_eq!(poses.len(), 18 * 18 * 3);
    /// # Ok::<(), rayemb::RayembError>(())
    /// ```
    pub fn candidates(
        &self,
        grid: &crate::geom::TemplateGrid,
        center: nalgebra::Point3<f64>,
    ) -> Result<Vec<crate::geom::Pose>, RayembError> {
        Ok(grid
            .views(center)?
            .iter()
            .flat_map(|v| {
                self.in_plane.iter().map(move |roll| crate::geom::CArmPose { in_plane: v.in_plane + roll, ..*v })
            })
            .map(|v| v.world_to_camera())
            .collect())
    }
}

impl Default for SearchStarts {
    /// The default search, rolls of -7, 0 and 7 degrees, 3 starts, only when flat or misaligned.
    fn default() -> Self {
        let r = 7f64.to_radians();
        Self {
            search: Default::default(),
            in_plane: vec![-r, 0.0, r],
            starts: 3,
            only_when_flat: true,
            when_misaligned: true,
        }
    }
}

impl Default for RegistrationConfig {
    fn default() -> Self {
        Self {
            prepare: PrepareConfig::default(),
            tta: TtaConfig::default(),
            pnp: PnpConfig::default(),
            refine: Some(RefineConfig::precise()),
            bone_depth: Some([0.0, 1.0]),
            second_hypothesis: true,
            prune_hypotheses: true,
            restart_in_basin: true,
            low_similarity: Some(LOW_SIMILARITY),
            flat_similarity: Some(FLAT_SIMILARITY),
            views_settle: Some(Settle::default()),
            search_starts: Some(SearchStarts::default()),
            alignment_check: Some(AlignmentCheck::default()),
        }
    }
}

/// The most embeddings a template bank holds, bone points times templates: 2^24 (the paper's
/// 3000 x 324 is about 2^20), 2 GiB at D = 32. A config asking for more is refused
/// ([`PrepareConfig::validate`]) instead of allocating them.
pub const MAX_BANK_ENTRIES: usize = 1 << 24;

/// [`RegistrationConfig::low_similarity`]'s default.
const LOW_SIMILARITY: f64 = 0.8;

/// [`RegistrationConfig::flat_similarity`]'s default.
const FLAT_SIMILARITY: f64 = 0.03;

impl RegistrationConfig {
    /// Checks the settings that can be checked without a CT: the preparation's
    /// ([`PrepareConfig::validate`]), the PnP solver's, the similarity search's and the
    /// refinement's ([`RefineConfig::validate`]). [`Registration::new`](crate::Registration::new) and
    /// [`Registration::from_prepared`](crate::Registration::from_prepared) call it; the setters do not.
    ///
    /// ```
    /// use rayemb::RegistrationConfig;
    /// assert!(RegistrationConfig::default().validate().is_ok());
    /// assert!(RegistrationConfig::default().with_points(3).validate().is_err());
    /// assert!(RegistrationConfig::default().with_working_size(8).validate().is_err());
    /// let mut c = RegistrationConfig::default();
    /// c.low_similarity = Some(f64::NAN);
    /// assert!(c.validate().is_err());
    /// c.low_similarity = None;
    /// c.flat_similarity = Some(f64::INFINITY);
    /// assert!(c.validate().is_err());
    /// ```
    pub fn validate(&self) -> Result<(), RayembError> {
        self.prepare.validate()?;
        for (what, threshold) in [("low_similarity", self.low_similarity), ("flat_similarity", self.flat_similarity)] {
            if let Some(t) = threshold
                && !t.is_finite()
            {
                return Err(RayembError::Config { what, reason: format!("must be finite, got {t}") });
            }
        }
        if let Some([near, far]) = self.bone_depth
            && !(near.is_finite() && far.is_finite() && near < far)
        {
            return Err(RayembError::Config {
                what: "bone_depth",
                reason: format!("must be finite with near < far, got [{near}, {far}]"),
            });
        }
        self.pnp.validate()?;
        self.tta.search.validate()?;
        if let Some(refine) = &self.refine {
            refine.validate()?;
        }
        if let Some(settle) = &self.views_settle {
            settle.validate()?;
        }
        if let Some(s) = &self.search_starts {
            s.search.validate()?;
            if s.in_plane.is_empty() || s.in_plane.len() > 64 || s.in_plane.iter().any(|r| !r.is_finite()) {
                return Err(RayembError::Config {
                    what: "search_starts.in_plane",
                    reason: format!("1-64 finite angles, got {:?}", s.in_plane),
                });
            }
            if !(1..=64).contains(&s.starts) {
                return Err(RayembError::Config {
                    what: "search_starts.starts",
                    reason: format!("1-64, got {}", s.starts),
                });
            }
        }
        if let Some(a) = &self.alignment_check {
            a.tiles.validate()?;
            if !(0.0..=1.0).contains(&a.min_aligned) {
                return Err(RayembError::Config {
                    what: "alignment_check.min_aligned",
                    reason: format!("in [0, 1], got {}", a.min_aligned),
                });
            }
            if a.min_tiles == 0 {
                return Err(RayembError::Config {
                    what: "alignment_check.min_tiles",
                    reason: "at least 1, got 0".into(),
                });
            }
        }
        Ok(())
    }

    /// The depth range (mm, camera frame) the solver allows the bone points' centroid for X-rays
    /// of `detector`: [`bone_depth`](Self::bone_depth) scaled by its source-to-detector distance,
    /// intersected with [`pnp`](Self::pnp)'s own range; an error when they do not overlap.
    ///
    /// ```
    /// use rayemb::RegistrationConfig;
    /// use rayemb::geom::Detector;
    /// let detector = Detector::square(256, 300.0, 1020.0)?;
    /// let c = RegistrationConfig::default();
    /// assert_eq!(c.pnp_depth_range_mm(&detector)?, Some([0.0, 1020.0]));
    /// let pnp = c.pnp.with_depth_range_mm(Some([600.0, 2000.0]));
    /// let c = c.with_pnp(pnp);
    /// assert_eq!(c.pnp_depth_range_mm(&detector)?, Some([600.0, 1020.0]));
    /// assert_eq!(c.clone().with_bone_depth(None).pnp_depth_range_mm(&detector)?, Some([600.0, 2000.0]));
    /// assert!(c.with_bone_depth(Some([0.0, 0.5])).pnp_depth_range_mm(&detector).is_err());
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn pnp_depth_range_mm(&self, detector: &Detector) -> Result<Option<[f64; 2]>, RayembError> {
        let scaled = self.bone_depth.map(|[near, far]| [near * detector.sdd(), far * detector.sdd()]);
        match (scaled, self.pnp.depth_range_mm) {
            (Some([a0, a1]), Some([b0, b1])) => {
                let (near, far) = (a0.max(b0), a1.min(b1));
                if near < far {
                    Ok(Some([near, far]))
                } else {
                    Err(RayembError::Config {
                        what: "bone_depth",
                        reason: format!(
                            "[{a0:.0}, {a1:.0}] mm for this detector does not overlap pnp.depth_range_mm [{b0:.0}, {b1:.0}]"
                        ),
                    })
                }
            }
            (a, b) => Ok(a.or(b)),
        }
    }

    /// Sets [`second_hypothesis`](Self::second_hypothesis) (default `true`).
    pub fn with_second_hypothesis(mut self, second_hypothesis: bool) -> Self {
        self.second_hypothesis = second_hypothesis;
        self
    }

    /// Sets [`prune_hypotheses`](Self::prune_hypotheses) (default `true`).
    pub fn with_prune_hypotheses(mut self, prune_hypotheses: bool) -> Self {
        self.prune_hypotheses = prune_hypotheses;
        self
    }

    /// Sets [`restart_in_basin`](Self::restart_in_basin) (default `true`).
    pub fn with_restart_in_basin(mut self, restart_in_basin: bool) -> Self {
        self.restart_in_basin = restart_in_basin;
        self
    }

    /// Sets [`search_starts`](Self::search_starts) (default `Some(SearchStarts::default())`).
    pub fn with_search_starts(mut self, search_starts: Option<SearchStarts>) -> Self {
        self.search_starts = search_starts;
        self
    }

    /// Sets [`alignment_check`](Self::alignment_check) (default `Some(AlignmentCheck::default())`).
    pub fn with_alignment_check(mut self, alignment_check: Option<AlignmentCheck>) -> Self {
        self.alignment_check = alignment_check;
        self
    }

    /// Sets [`bone_depth`](Self::bone_depth) (default `Some([0.0, 1.0])`).
    pub fn with_bone_depth(mut self, bone_depth: Option<[f64; 2]>) -> Self {
        self.bone_depth = bone_depth;
        self
    }

    /// Sets [`prepare`](Self::prepare) (default `PrepareConfig::default()`).
    pub fn with_prepare(mut self, prepare: PrepareConfig) -> Self {
        self.prepare = prepare;
        self
    }

    /// Sets the preparation's [`templates`](PrepareConfig::templates) (default
    /// `TemplateGrid::default()`).
    pub fn with_templates(mut self, templates: TemplateGrid) -> Self {
        self.prepare.templates = templates;
        self
    }

    /// Sets the preparation's [`template_downsample`](PrepareConfig::template_downsample)
    /// (default `None`).
    pub fn with_template_downsample(mut self, factors: Option<[usize; 3]>) -> Self {
        self.prepare.template_downsample = factors;
        self
    }

    /// Sets the preparation's [`points`](PrepareConfig::points) (default `3000`).
    pub fn with_points(mut self, points: usize) -> Self {
        self.prepare.points = points;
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

    /// Sets the preparation's [`bone_multiplier`](PrepareConfig::bone_multiplier) (default `2.0`).
    pub fn with_bone_multiplier(mut self, multiplier: f32) -> Self {
        self.prepare.bone_multiplier = multiplier;
        self
    }

    /// Sets the preparation's [`working_size`](PrepareConfig::working_size) (default `256`).
    pub fn with_working_size(mut self, working_size: usize) -> Self {
        self.prepare.working_size = working_size;
        self
    }

    /// Seeds every random choice with `seed`: the points ([`PrepareConfig::seed`]), the
    /// template subsets ([`tta`](Self::tta)'s) and the minimal samples ([`pnp`](Self::pnp)'s);
    /// default 0.
    ///
    /// ```
    /// let c = rayemb::RegistrationConfig::default().with_seed(7);
    /// assert_eq!((c.prepare.seed, c.tta.seed, c.pnp.seed), (7, 7, 7));
    /// ```
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.prepare.seed = seed;
        self.tta.seed = seed;
        self.pnp = self.pnp.with_seed(seed);
        self
    }
}

/// What a preparation of a CT fixes ([`PreparedCt`](crate::prepared::PreparedCt)): the
/// templates, the bone points, the refinement's density and the working resolution. A prepared
/// CT serves a [`RegistrationConfig`] whose [`prepare`](RegistrationConfig::prepare) equals the
/// one it was made with; the search, the solver and the refinement may differ.
///
/// ```
/// use rayemb::{PrepareConfig, RegistrationConfig};
/// let p = PrepareConfig::default();
/// assert_eq!((p.templates.len(), p.points, p.working_size, p.bone_multiplier), (324, 3000, 256, 2.0));
/// let mut fewer = p.clone();
/// fewer.points = 500;
/// assert_eq!(RegistrationConfig::default().with_points(500).prepare, fewer);
/// ```
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
#[non_exhaustive]
pub struct PrepareConfig {
    /// The template views (rendered once per CT).
    pub templates: TemplateGrid,
    /// Block-averaging of the CT before the templates are rendered; `None`: as the weights'
    /// training record says ([`Weights::template_downsample_for`]: its CT's factors, or a
    /// patient-wide encoder's spacing), else the full CT. Templates should look like the
    /// encoder's training views.
    pub template_downsample: Option<[usize; 3]>,
    /// Points sampled in the bone mask (once per CT, seeded by [`seed`](Self::seed)).
    pub points: usize,
    /// Seed of the bone points' draw. [`RegistrationConfig::with_seed`] sets it and the seeds
    /// of the search and the solver; each is used as it stands, none overwrites another.
    pub seed: u64,
    /// The bone multiplier of the DiffDRR-style density that refinement's DRRs integrate
    /// ([`HuConversion::with_bone_multiplier`](crate::drr::HuConversion::with_bone_multiplier)):
    /// one value for every X-ray, since a real X-ray's bone contrast is unknown. 2 is the
    /// middle of the range DiffDRR's users draw from.
    pub bone_multiplier: f32,
    /// The long side (px) of the working image every X-ray is resampled to (area weights,
    /// aspect ratio kept; a smaller X-ray is used as it is). The refinement's levels bin the
    /// working image, so they are the same in pixels whatever the C-arm's resolution.
    pub working_size: usize,
    /// The shift ensemble the templates are embedded with; `None`: the weights'
    /// ([`Preprocess::shift_ensemble`](crate::embed::Preprocess::shift_ensemble), the one the
    /// X-rays are embedded with). Embedding is most of a preparation's time, one encoder pass
    /// per template and shift.
    pub template_ensemble: Option<ShiftEnsemble>,
}

impl Default for PrepareConfig {
    fn default() -> Self {
        Self {
            templates: TemplateGrid::default(),
            template_downsample: None,
            points: 3000,
            seed: 0,
            bone_multiplier: 2.0,
            working_size: 256,
            template_ensemble: None,
        }
    }
}

impl PrepareConfig {
    /// Checks at least 4 points, a positive finite bone multiplier and a working size of at
    /// least 16 px, and that the template bank fits the limits: at most
    /// [`MAX_TEMPLATES`](crate::geom::MAX_TEMPLATES) templates and [`MAX_BANK_ENTRIES`] points
    /// times templates; [`RegistrationConfig::validate`] calls it.
    ///
    /// ```
    /// let mut c = rayemb::PrepareConfig::default();
    /// c.points = 100_000; // x 324 templates: a bank of 3.2e7 embeddings
    /// assert!(c.validate().unwrap_err().to_string().contains("MAX_BANK_ENTRIES"));
    /// ```
    pub fn validate(&self) -> Result<(), RayembError> {
        if self.points < 4 {
            return Err(RayembError::Config {
                what: "points",
                reason: format!("registration needs at least 4 points, the config asks for {}", self.points),
            });
        }
        self.templates.check_len()?;
        let templates = self.templates.len();
        if self.points.saturating_mul(templates) > MAX_BANK_ENTRIES {
            return Err(RayembError::Config {
                what: "points",
                reason: format!(
                    "{} points in {templates} templates, more than the {MAX_BANK_ENTRIES} embeddings of a template bank (MAX_BANK_ENTRIES)",
                    self.points
                ),
            });
        }
        if !self.bone_multiplier.is_finite() || self.bone_multiplier <= 0.0 {
            return Err(RayembError::Config {
                what: "bone_multiplier",
                reason: format!("must be positive and finite, got {}", self.bone_multiplier),
            });
        }
        if self.working_size < 16 {
            return Err(RayembError::Config {
                what: "working_size",
                reason: format!("must be at least 16 px, got {}", self.working_size),
            });
        }
        Ok(())
    }

    /// The block-averaging factors the templates of a CT with voxel `spacing` (mm) are rendered
    /// at: [`template_downsample`](Self::template_downsample) when set, else what `weights`
    /// record ([`Weights::template_downsample_for`]), else none (`[1, 1, 1]`).
    ///
    /// ```
    /// # use rayemb::embed::{Device, Encoder, EncoderConfig, Preprocess, Weights};
    /// # let enc = Encoder::new(EncoderConfig::default().with_input_size(16).with_widths([4, 4, 4, 4], 4), 1, &Device::Cpu)?;
    /// let weights = Weights { encoder: enc, preprocess: Preprocess::default(), training: serde_json::Value::Null };
    /// let config = rayemb::PrepareConfig::default();
    /// assert_eq!(config.template_downsample_for(&weights, [1.0, 1.0, 1.0]), [1, 1, 1]);
    /// let mut config = config;
    /// config.template_downsample = Some([2, 2, 1]);
    /// assert_eq!(config.template_downsample_for(&weights, [1.0, 1.0, 1.0]), [2, 2, 1]);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn template_downsample_for(&self, weights: &Weights, spacing: [f64; 3]) -> [usize; 3] {
        self.template_downsample.or_else(|| weights.template_downsample_for(spacing)).unwrap_or([1, 1, 1])
    }

    /// The shift ensemble the templates are embedded with:
    /// [`template_ensemble`](Self::template_ensemble), else the weights'.
    pub fn template_ensemble_for(&self, weights: &Weights) -> ShiftEnsemble {
        self.template_ensemble.unwrap_or(weights.preprocess.shift_ensemble)
    }
}
