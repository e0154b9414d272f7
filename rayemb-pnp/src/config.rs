//! The robust solver's settings.

use serde::{Deserialize, Serialize};

use crate::error::PnpError;

/// How minimal samples are drawn.
///
/// ```
/// use rayemb_pnp::Sampling;
/// assert_eq!(Sampling::default(), Sampling::Uniform);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum Sampling {
    /// Every sample equally likely (OpenCV's `USAC_MAGSAC`, which the paper used).
    #[default]
    Uniform,
    /// PROSAC (Chum & Matas 2005): samples are drawn from progressively larger sets of the
    /// best-scored correspondences, so good matches are tried first; needs a score on every
    /// correspondence (RayEmb's similarity is one).
    Prosac,
}

/// How the final Levenberg-Marquardt polish weighs the correspondences.
///
/// ```
/// use rayemb_pnp::FinalFit;
/// assert_eq!(FinalFit::default(), FinalFit::MaximumLikelihood);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum FinalFit {
    /// Maximum likelihood with the noise scale estimated instead of marginalised: inliers have 2D
    /// Gaussian residuals (truncated at `threshold_px`), outliers are uniform over the
    /// observations' bounding box, and EM alternates the inliers' posterior probabilities (the
    /// weights), `sigma` and a weighted Levenberg-Marquardt fit. Only correspondences within
    /// `threshold_px` take part. Close to least squares on the true inliers: the most accurate
    /// choice when the inlier noise is Gaussian.
    #[default]
    MaximumLikelihood,
    /// σ-consensus++, MAGSAC++'s own final fit: iteratively reweighted Levenberg-Marquardt with the
    /// MAGSAC++ weights, marginalised over `sigma <= threshold_px / k`. More conservative: the
    /// weights fall with the residual even well inside the noise, which costs accuracy when
    /// `threshold_px` is close to the noise.
    SigmaConsensus,
}

/// Settings of [`PnpSolver`](crate::PnpSolver). The defaults are the paper's (RayEmb used OpenCV's
/// `USAC_MAGSAC` with a 10 px threshold at full resolution, 10000 iterations and confidence
/// 0.9999); scale `threshold_px` with the image (a 224 px image of a 1536 px detector needs
/// about 1.5 px).
///
/// ```
/// use rayemb_pnp::{PnpConfig, Sampling};
/// let c = PnpConfig::default().with_threshold_px(4.0).with_sampling(Sampling::Prosac).with_seed(7);
/// assert_eq!((c.threshold_px, c.max_iterations, c.confidence), (4.0, 10_000, 0.9999));
/// assert!(c.validate().is_ok());
/// let json = serde_json::to_string(&c).unwrap();
/// assert_eq!(serde_json::from_str::<PnpConfig>(&json).unwrap(), c);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
#[non_exhaustive]
pub struct PnpConfig {
    /// The largest reprojection error (px) an inlier may have: MAGSAC++'s `k sigma_max`.
    pub threshold_px: f64,
    /// At most this many minimal samples.
    pub max_iterations: usize,
    /// Stop once a sample of inliers has been drawn with this probability, given the best pose's
    /// inlier ratio.
    pub confidence: f64,
    /// How samples are drawn.
    pub sampling: Sampling,
    /// Correspondences per minimal sample (at least 4, EPnP's minimum).
    pub sample_size: usize,
    /// Iterations of σ-consensus++ (IRLS with the MAGSAC++ weights, weighted EPnP then a short
    /// Levenberg-Marquardt) run on each new best pose; 0 turns local optimisation off.
    pub local_optimisation_iterations: usize,
    /// How the final polish weighs the correspondences.
    pub final_fit: FinalFit,
    /// Reweighting rounds of the final Levenberg-Marquardt polish; 0 skips the polish.
    pub polish_iterations: usize,
    /// Levenberg-Marquardt steps per polishing round.
    pub lm_iterations: usize,
    /// Seed of the sampler's random number generator.
    pub seed: u64,
    /// `[near, far]` (mm): where along the optical axis the correspondences' 3D centroid may lie,
    /// as the camera-frame depth `z` a pose gives it; `None` (the default) accepts any depth in
    /// front of the camera. A prior on the scene, e.g. that the object of an X-ray lies between
    /// its source and its detector: minimal-sample poses outside are dropped before they are
    /// scored, and local optimisation and the polish may not leave the range. From few or
    /// clustered correspondences a pose far too deep (or too close) can gather more inliers
    /// than the right one, since depth is what a projection constrains least.
    pub depth_range_mm: Option<[f64; 2]>,
}

impl Default for PnpConfig {
    fn default() -> Self {
        Self {
            threshold_px: 10.0,
            max_iterations: 10_000,
            confidence: 0.9999,
            sampling: Sampling::Uniform,
            sample_size: 4,
            local_optimisation_iterations: 10,
            final_fit: FinalFit::MaximumLikelihood,
            polish_iterations: 10,
            lm_iterations: 20,
            seed: 0,
            depth_range_mm: None,
        }
    }
}

impl PnpConfig {
    /// Sets [`threshold_px`](Self::threshold_px) (default `10.0`).
    pub fn with_threshold_px(mut self, threshold_px: f64) -> Self {
        self.threshold_px = threshold_px;
        self
    }

    /// Sets [`max_iterations`](Self::max_iterations) (default `10_000`).
    pub fn with_max_iterations(mut self, max_iterations: usize) -> Self {
        self.max_iterations = max_iterations;
        self
    }

    /// Sets [`confidence`](Self::confidence) (default `0.9999`).
    pub fn with_confidence(mut self, confidence: f64) -> Self {
        self.confidence = confidence;
        self
    }

    /// Sets [`sampling`](Self::sampling) (default `Sampling::Uniform`).
    pub fn with_sampling(mut self, sampling: Sampling) -> Self {
        self.sampling = sampling;
        self
    }

    /// Sets [`sample_size`](Self::sample_size) (default `4`).
    pub fn with_sample_size(mut self, sample_size: usize) -> Self {
        self.sample_size = sample_size;
        self
    }

    /// Sets [`local_optimisation_iterations`](Self::local_optimisation_iterations) (default `10`).
    pub fn with_local_optimisation_iterations(mut self, iterations: usize) -> Self {
        self.local_optimisation_iterations = iterations;
        self
    }

    /// Sets [`final_fit`](Self::final_fit) (default `FinalFit::MaximumLikelihood`).
    pub fn with_final_fit(mut self, final_fit: FinalFit) -> Self {
        self.final_fit = final_fit;
        self
    }

    /// Sets [`polish_iterations`](Self::polish_iterations) (default `10`).
    pub fn with_polish_iterations(mut self, iterations: usize) -> Self {
        self.polish_iterations = iterations;
        self
    }

    /// Sets [`lm_iterations`](Self::lm_iterations) (default `20`).
    pub fn with_lm_iterations(mut self, iterations: usize) -> Self {
        self.lm_iterations = iterations;
        self
    }

    /// Sets [`seed`](Self::seed) (default `0`).
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }

    /// Sets [`depth_range_mm`](Self::depth_range_mm) (default `None`).
    ///
    /// ```
    /// use rayemb_pnp::PnpConfig;
    /// assert!(PnpConfig::default().with_depth_range_mm(Some([0.0, 1020.0])).validate().is_ok());
    /// assert!(PnpConfig::default().with_depth_range_mm(Some([900.0, 800.0])).validate().is_err());
    /// ```
    pub fn with_depth_range_mm(mut self, range: Option<[f64; 2]>) -> Self {
        self.depth_range_mm = range;
        self
    }

    /// Checks every setting's range.
    ///
    /// ```
    /// use rayemb_pnp::{PnpConfig, PnpError};
    /// let err = PnpConfig::default().with_confidence(1.0).validate().unwrap_err();
    /// assert!(matches!(err, PnpError::InvalidConfig { what: "confidence", .. }));
    /// ```
    pub fn validate(&self) -> Result<(), PnpError> {
        let bad = |what, value, reason| Err(PnpError::InvalidConfig { what, value, reason });
        if !(self.threshold_px.is_finite() && self.threshold_px > 0.0) {
            return bad("threshold_px", self.threshold_px, "must be finite and > 0");
        }
        if self.max_iterations == 0 {
            return bad("max_iterations", 0.0, "must be >= 1");
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return bad("confidence", self.confidence, "must be in (0, 1)");
        }
        if self.sample_size < 4 {
            return bad("sample_size", self.sample_size as f64, "must be >= 4");
        }
        if let Some([near, far]) = self.depth_range_mm {
            if !(near.is_finite() && far.is_finite()) {
                return bad("depth_range_mm", if near.is_finite() { far } else { near }, "must be finite");
            }
            if near >= far {
                return bad("depth_range_mm", near, "near must be below far");
            }
        }
        Ok(())
    }
}
