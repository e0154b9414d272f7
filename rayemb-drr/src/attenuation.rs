//! From Hounsfield units to the quantity a DRR integrates: DiffDRR's normalised density (to
//! match the peer) or a physical linear attenuation coefficient.

use serde::{Deserialize, Serialize};

use crate::error::DrrError;
use crate::volume::Volume;

/// The paper's bone threshold (HU): voxels above it are bone.
pub const BONE_HU: f32 = 350.0;

/// Linear attenuation of water near 60 keV (mm⁻¹), [`HuConversion::physical`]'s `mu_water`: one
/// HU is `MU_WATER / 1000` of attenuation.
///
/// ```
/// let mu = rayemb_drr::HuConversion::physical();
/// assert!(matches!(mu, rayemb_drr::HuConversion::Physical { mu_water, .. } if mu_water == rayemb_drr::MU_WATER));
/// ```
pub const MU_WATER: f32 = 0.02;

/// How a CT in Hounsfield units becomes the volume a DRR integrates.
///
/// ```
/// use rayemb_drr::{HuConversion, Volume};
/// use rayemb_drr::nalgebra::Matrix4;
/// let ct = Volume::new([4, 1, 1], vec![-1000.0f32, 0.0, 40.0, 1000.0], Matrix4::identity())?;
/// let mu = HuConversion::physical().apply(&ct)?;
/// assert_eq!(mu.get(0, 0, 0), 0.0);            // air
/// assert!((mu.get(1, 0, 0) - 0.02).abs() < 1e-7); // water, mm^-1
/// let d = HuConversion::diffdrr().apply(&ct)?;
/// assert_eq!((d.get(0, 0, 0), d.get(3, 0, 0)), (0.0, 1.0));
/// # Ok::<(), rayemb_drr::DrrError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum HuConversion {
    /// DiffDRR 0.6.1's `transform_hu_to_density`: HU ≤ -800 (air) takes the smallest soft-tissue
    /// value, -800 < HU ≤ 350 stays, HU > 350 (bone) is multiplied by `bone_multiplier`; then the
    /// whole volume is min-max normalised to `[0, 1]`. Dimensionless.
    DiffDrr {
        /// DiffDRR's `bone_attenuation_multiplier` (1 by default).
        bone_multiplier: f32,
    },
    /// Linear attenuation `mu_water * (1 + HU / 1000)`, clamped at 0, in mm⁻¹; voxels at or above
    /// `bone_threshold_hu` are multiplied by `bone_multiplier` (a contrast knob for training).
    Physical {
        /// Attenuation of water (mm⁻¹); 0.02 is water near 60 keV.
        mu_water: f32,
        /// HU at and above which a voxel is bone.
        bone_threshold_hu: f32,
        /// Factor on bone attenuation.
        bone_multiplier: f32,
    },
}

impl Default for HuConversion {
    fn default() -> Self {
        Self::physical()
    }
}

impl HuConversion {
    /// DiffDRR's density with bone multiplier 1.
    ///
    /// ```
    /// assert!(matches!(rayemb_drr::HuConversion::diffdrr(), rayemb_drr::HuConversion::DiffDrr { .. }));
    /// ```
    pub fn diffdrr() -> Self {
        Self::DiffDrr { bone_multiplier: 1.0 }
    }

    /// Physical attenuation with `mu_water = 0.02 mm⁻¹`, bone at ≥ 350 HU, multiplier 1.
    ///
    /// ```
    /// assert!(matches!(rayemb_drr::HuConversion::physical(), rayemb_drr::HuConversion::Physical { .. }));
    /// ```
    pub fn physical() -> Self {
        Self::Physical { mu_water: MU_WATER, bone_threshold_hu: BONE_HU, bone_multiplier: 1.0 }
    }

    /// The same conversion with another bone multiplier.
    ///
    /// ```
    /// use rayemb_drr::HuConversion;
    /// let c = HuConversion::diffdrr().with_bone_multiplier(2.0);
    /// assert_eq!(c, HuConversion::DiffDrr { bone_multiplier: 2.0 });
    /// ```
    pub fn with_bone_multiplier(self, m: f32) -> Self {
        match self {
            Self::DiffDrr { .. } => Self::DiffDrr { bone_multiplier: m },
            Self::Physical { mu_water, bone_threshold_hu, .. } => {
                Self::Physical { mu_water, bone_threshold_hu, bone_multiplier: m }
            }
        }
    }

    /// Converts a CT in HU. Errors on non-finite voxels or parameters, and (DiffDRR) on a volume
    /// with no soft-tissue voxel or a constant one, where the normalisation is undefined.
    ///
    /// ```
    /// use rayemb_drr::{HuConversion, Volume};
    /// use rayemb_drr::nalgebra::Matrix4;
    /// let flat = Volume::filled([2, 2, 2], 0.0f32, Matrix4::identity())?;
    /// assert!(HuConversion::diffdrr().apply(&flat).is_err());
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn apply(&self, hu: &Volume<f32>) -> Result<Volume<f32>, DrrError> {
        hu.check_finite()?;
        match *self {
            Self::DiffDrr { bone_multiplier } => {
                finite_param("bone_multiplier", bone_multiplier)?;
                let soft_min =
                    hu.data().iter().filter(|v| **v > -800.0 && **v <= BONE_HU).fold(f32::INFINITY, |a, v| a.min(*v));
                if !soft_min.is_finite() {
                    return Err(DrrError::InvalidParameter {
                        what: "CT for DiffDRR density",
                        reason: "no voxel in (-800, 350] HU (soft tissue)".into(),
                    });
                }
                let raw = hu.map(|v| {
                    if v <= -800.0 {
                        soft_min
                    } else if v <= BONE_HU {
                        v
                    } else {
                        v * bone_multiplier
                    }
                });
                let (lo, hi) = raw.min_max();
                if hi <= lo || hi.is_nan() || lo.is_nan() {
                    return Err(DrrError::InvalidParameter {
                        what: "CT for DiffDRR density",
                        reason: format!("constant after conversion ({lo}); min-max normalisation is undefined"),
                    });
                }
                // DiffDRR subtracts then divides in float32; doing the same keeps us bit-close.
                let range = hi - lo;
                Ok(raw.map(|v| (v - lo) / range))
            }
            Self::Physical { mu_water, bone_threshold_hu, bone_multiplier } => {
                finite_param("mu_water", mu_water)?;
                finite_param("bone_threshold_hu", bone_threshold_hu)?;
                finite_param("bone_multiplier", bone_multiplier)?;
                Ok(hu.map(|v| {
                    let mu = (mu_water * (1.0 + v / 1000.0)).max(0.0);
                    if v >= bone_threshold_hu { mu * bone_multiplier } else { mu }
                }))
            }
        }
    }
}

fn finite_param(what: &'static str, v: f32) -> Result<(), DrrError> {
    if v.is_finite() { Ok(()) } else { Err(DrrError::InvalidParameter { what, reason: format!("{v} is not finite") }) }
}
