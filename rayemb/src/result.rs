//! What a registration returns: the pose with how it was found ([`PoseEstimate`], which PnP
//! start it kept, [`Hypothesis`]), the whole result of one X-ray ([`RegistrationResult`]), what
//! looks wrong with it ([`Warning`]) and the time of each stage ([`Timings`]).

use crate::geom::Pose;
use crate::landmarks::Landmark;
use crate::pnp::PnpResult;
use crate::refine::Refinement;

/// Wall time of each stage of one [`Registration::register`](crate::Registration::register) call, in milliseconds.
///
/// ```
/// let t = rayemb::registration::Timings { input_ms: 5.0, landmarks_ms: 300.0, pnp_ms: 2.0, refine_ms: 400.0, check_ms: 3.0 };
/// assert_eq!(t.total_ms(), 710.0);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Timings {
    /// The intensity conversion, the field of view and the resampling to the working image.
    pub input_ms: f64,
    /// Preprocessing, the encoder, the similarity search and TTA.
    pub landmarks_ms: f64,
    /// The robust PnP solve.
    pub pnp_ms: f64,
    /// Refinement of every start, the search over poses included (0 without refinement).
    pub refine_ms: f64,
    /// The agreement check of the found pose ([`PoseEstimate::agreement`]) and the tile check
    /// ([`PoseEstimate::alignment`]).
    pub check_ms: f64,
}

impl RegistrationResult {
    /// The C-arm pose found, [`estimate.pose`](PoseEstimate::pose): CT world (the NIfTI
    /// affine's frame, mm) to camera.
    pub fn pose(&self) -> Pose {
        self.estimate.pose
    }
}

impl Timings {
    /// All stages together.
    ///
    /// See [`Timings`] for an example.
    pub fn total_ms(&self) -> f64 {
        self.input_ms + self.landmarks_ms + self.pnp_ms + self.refine_ms + self.check_ms
    }
}

/// What [`Registration::register`](crate::Registration::register) found: the [`PoseEstimate`] from its landmarks, the
/// landmarks, warnings and the time of each stage.
///
/// ```
/// # use rayemb::registration::RegistrationResult;
/// fn report(r: &RegistrationResult) -> String {
///     let inliers = r.estimate.pnp.num_inliers;
///     format!("{} landmarks, {inliers} PnP inliers, {:.0} ms", r.landmarks.len(), r.timings.total_ms())
/// }
/// ```
#[derive(Debug, Clone)]
pub struct RegistrationResult {
    /// The pose and how it was found from the landmarks: the PnP solves, the start kept, its
    /// refinement and the agreement check. `estimate.pnp`'s weights are in landmark order.
    pub estimate: PoseEstimate,
    /// The landmarks the pose was solved from, best first (the top `tta.top_k` of the points
    /// the X-ray's view holds, fewer when it holds fewer, none outside its field of view), in
    /// the pixel frame of the X-ray as given; `landmarks[i]` is correspondence `i` of
    /// [`estimate.pnp`](PoseEstimate::pnp)'s weights, and its `point` indexes
    /// [`Registration::points`](crate::Registration::points).
    pub landmarks: Vec<Landmark>,
    /// What looks wrong with this registration, in words a user can act on.
    pub warnings: Vec<Warning>,
    /// Time per stage.
    pub timings: Timings,
}

/// Something a registration found suspicious: the pose is returned, but should not be trusted
/// without a look.
///
/// ```
/// let w = rayemb::registration::Warning::NegativeAgreement { ncc: -0.4 };
/// assert!(w.to_string().contains("intensity model"));
/// ```
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum Warning {
    /// The X-ray anti-correlates with the DRR at the found pose.
    #[error(
        "the X-ray anti-correlates with the CT's DRR at the found pose (NCC {ncc:.2}): its intensity model is \
         likely wrong, e.g. raw detector intensities or a display-inverted image given as line integrals \
         (try the raw or the inverted intensity model)"
    )]
    NegativeAgreement {
        /// The agreement found.
        ncc: f64,
    },
    /// Few of the landmarks agree with the PnP pose.
    #[error(
        "only {inliers} of {landmarks} landmarks agree with the PnP pose: the X-ray's intensity model may be \
         wrong (raw intensities or a display-inverted image given as line integrals: try the raw or the \
         inverted intensity model), it may show another part of the body than the CT, or the detector geometry \
         (pixel spacing, source-to-detector distance) may be wrong"
    )]
    FewInliers {
        /// PnP inliers.
        inliers: usize,
        /// Landmarks found.
        landmarks: usize,
    },
    /// The refined pose explains the X-ray poorly ([`RegistrationConfig::low_similarity`](crate::RegistrationConfig::low_similarity)).
    #[error(
        "the refinement's similarity at the found pose is {similarity:.2}, below {threshold:.2}: the pose may be \
         a gross failure (landmarks not found, or an X-ray the CT does not explain: another region, metal, \
         a wrong field of view or intensity model), though strong scatter lowers it at good poses too"
    )]
    LowSimilarity {
        /// The refinement's check similarity at its finest level.
        similarity: f64,
        /// The threshold it fell below.
        threshold: f64,
    },
    /// The similarity barely changes around the found pose
    /// ([`RegistrationConfig::flat_similarity`](crate::RegistrationConfig::flat_similarity)): the stronger sign of a gross failure.
    #[error(
        "the refinement's similarity falls by only {drop:.3} (less than {threshold:.3}) when the found pose moves \
         5 mm or rolls 3 degrees: the pose explains no structure of the X-ray and is likely a gross failure"
    )]
    FlatSimilarity {
        /// [`Refinement::check_drop`](crate::refine::Refinement::check_drop) at the found pose.
        drop: f64,
        /// The threshold it fell below.
        threshold: f64,
    },
    /// Too few tiles of the DRR at the found pose line up with the X-ray
    /// ([`RegistrationConfig::alignment_check`](crate::RegistrationConfig::alignment_check)): the
    /// sign of a gross failure that holds whatever the image's contrast.
    #[error(
        "only {aligned} of {tiles} tiles of the CT's DRR at the found pose line up with the X-ray (at least \
         {min_aligned:.2} of them, and {min_tiles} tiles, are needed): the bone edges sit elsewhere, and the pose \
         is likely a gross failure"
    )]
    Misaligned {
        /// Tiles that line up.
        aligned: usize,
        /// Tiles with edges to judge by.
        tiles: usize,
        /// The fraction required ([`AlignmentCheck::min_aligned`](crate::AlignmentCheck::min_aligned)).
        min_aligned: f64,
        /// The tiles required ([`AlignmentCheck::min_tiles`](crate::AlignmentCheck::min_tiles)).
        min_tiles: usize,
    },
}

impl Warning {
    /// The variant's name, as the evaluation tools' JSON writes it.
    ///
    /// ```
    /// let w = rayemb::Warning::FlatSimilarity { drop: 0.01, threshold: 0.03 };
    /// assert_eq!(w.name(), "FlatSimilarity");
    /// ```
    pub fn name(&self) -> &'static str {
        match self {
            Self::NegativeAgreement { .. } => "NegativeAgreement",
            Self::FewInliers { .. } => "FewInliers",
            Self::LowSimilarity { .. } => "LowSimilarity",
            Self::FlatSimilarity { .. } => "FlatSimilarity",
            Self::Misaligned { .. } => "Misaligned",
        }
    }
}

/// The pose [`Registration`](crate::Registration) finds from 2D/3D correspondences
/// ([`Registration::register_correspondences`](crate::Registration::register_correspondences); [`Registration::register`](crate::Registration::register) finds its own
/// landmarks first): the solves, the start kept, its refinement, pose and agreement.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub struct PoseEstimate {
    /// The found pose (CT world -> camera): the refined pose of the start kept, or that start
    /// without refinement.
    pub pose: Pose,
    /// The robust PnP solve on every correspondence.
    pub pnp: PnpResult,
    /// The second solve, on the correspondences outside [`pnp`](Self::pnp)'s consensus
    /// ([`RegistrationConfig::second_hypothesis`](crate::RegistrationConfig::second_hypothesis); its weights in correspondence order, 0 for
    /// those it was not given); `None` when off or when the leftovers have no consensus.
    pub second_pnp: Option<PnpResult>,
    /// Which solve [`pose`](Self::pose) starts from: [`pnp`](Self::pnp), or
    /// [`second_pnp`](Self::second_pnp) when the refinement scores its refined pose higher
    /// (after the coarser levels when the starts differ there,
    /// [`RegistrationConfig::prune_hypotheses`](crate::RegistrationConfig::prune_hypotheses); by [`agreement`](Self::agreement) without
    /// refinement).
    pub hypothesis: Hypothesis,
    /// How many starts ran the finest refinement level, the costliest: 0 without refinement, 1
    /// when there was one start or the coarser levels pruned the other
    /// ([`RegistrationConfig::prune_hypotheses`](crate::RegistrationConfig::prune_hypotheses)),
    /// 2 when both ran it (their coarse results in one basin, or pruning off); plus the starts
    /// of the search over poses, when it ran ([`RegistrationConfig::search_starts`](crate::RegistrationConfig::search_starts)).
    pub finest_level_starts: usize,
    /// The refinement of the start kept, when the config has refinement.
    pub refinement: Option<Refinement>,
    /// How well the X-ray agrees with a DRR of the CT at [`pose`](Self::pose): their NCC
    /// inside the field of view, at a quarter of the working resolution, in `[-1, 1]`. A
    /// correct pose of a correctly converted X-ray correlates clearly positively; a negative
    /// value means the X-ray is likely not line integrals
    /// ([`Warning::NegativeAgreement`]).
    pub agreement: f64,
    /// The tile check at [`pose`](Self::pose)
    /// ([`RegistrationConfig::alignment_check`](crate::RegistrationConfig::alignment_check)):
    /// how many tiles of the DRR there line up with the X-ray; `None` when the check is off.
    pub alignment: Option<crate::refine::Alignment>,
    /// Milliseconds in PnP (both solves), refinement (every start, and the search over poses
    /// with its starts' tile checks) and the checks (agreement, and the tile check of the
    /// refined PnP start).
    pub pnp_ms: f64,
    /// See [`pnp_ms`](Self::pnp_ms).
    pub refine_ms: f64,
    /// See [`pnp_ms`](Self::pnp_ms).
    pub check_ms: f64,
}

/// Which start a registration's pose comes from: a PnP solve ([`RegistrationConfig::second_hypothesis`](crate::RegistrationConfig::second_hypothesis))
/// or the search over poses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Hypothesis {
    /// The solve on all the landmarks ([`PoseEstimate::pnp`]).
    First,
    /// The solve on the first one's outliers ([`PoseEstimate::second_pnp`]), kept when
    /// its refined pose explains the X-ray better.
    Second,
    /// A start from the search over poses ([`RegistrationConfig::search_starts`](crate::RegistrationConfig::search_starts)),
    /// kept when its refined pose explains the X-ray better than the PnP starts'.
    Search,
}

impl Hypothesis {
    /// 0 for [`First`](Self::First), 1 for [`Second`](Self::Second), 2 for
    /// [`Search`](Self::Search): the number the command's JSON writes.
    ///
    /// ```
    /// assert_eq!(rayemb::registration::Hypothesis::Second.index(), 1);
    /// ```
    pub fn index(self) -> usize {
        match self {
            Self::First => 0,
            Self::Second => 1,
            Self::Search => 2,
        }
    }
}
