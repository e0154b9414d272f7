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
                let (raw, lo, range) = diffdrr_raw(hu, bone_multiplier)?;
                // DiffDRR subtracts then divides in float32; doing the same keeps us bit-close.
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

    /// The part of [`apply`](Self::apply)'s volume that the bone multiplier scales: the bone
    /// voxels' share, 0 elsewhere. With `b` this part of the conversion with multiplier `m`,
    /// the conversion with multiplier `k * m` is `apply + (k - 1) * b`, exactly for
    /// [`Physical`](Self::Physical) and up to a global scale (DiffDRR's min-max normalisation)
    /// for [`DiffDrr`](Self::DiffDrr). A scale is what NCC ignores, so a refinement can fit an
    /// X-ray's unknown bone contrast as one weight on this volume
    /// (`rayemb_refine::Level::with_bone_matching`) instead of converting the CT again.
    ///
    /// ```
    /// use rayemb_drr::{HuConversion, Volume};
    /// use rayemb_drr::nalgebra::Matrix4;
    /// let ct = Volume::new([4, 1, 1], vec![-1000.0f32, 0.0, 300.0, 1000.0], Matrix4::identity())?;
    /// let c = HuConversion::physical().with_bone_multiplier(2.0);
    /// let (mu, bone) = (c.apply(&ct)?, c.bone_part(&ct)?);
    /// let tripled = HuConversion::physical().with_bone_multiplier(6.0).apply(&ct)?;
    /// for i in 0..4 {
    ///     assert!((mu.get(i, 0, 0) + 2.0 * bone.get(i, 0, 0) - tripled.get(i, 0, 0)).abs() < 1e-6);
    /// }
    /// assert_eq!(bone.get(2, 0, 0), 0.0); // below the bone threshold
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn bone_part(&self, hu: &Volume<f32>) -> Result<Volume<f32>, DrrError> {
        match *self {
            Self::DiffDrr { bone_multiplier } => {
                hu.check_finite()?;
                let (_, _, range) = diffdrr_raw(hu, bone_multiplier)?;
                // apply maps a raw value r to (r - lo) / range: the bone part is r / range.
                Ok(hu.map(|v| if v > BONE_HU { v * bone_multiplier / range } else { 0.0 }))
            }
            Self::Physical { bone_threshold_hu, .. } => {
                let mu = self.apply(hu)?;
                let mut out = mu;
                for (o, &v) in out.data_mut().iter_mut().zip(hu.data()) {
                    if v < bone_threshold_hu {
                        *o = 0.0;
                    }
                }
                Ok(out)
            }
        }
    }
}

/// DiffDRR's density before its min-max normalisation, with the normalisation's offset and range.
fn diffdrr_raw(hu: &Volume<f32>, bone_multiplier: f32) -> Result<(Volume<f32>, f32, f32), DrrError> {
    finite_param("bone_multiplier", bone_multiplier)?;
    let soft_min = hu.data().iter().filter(|v| **v > -800.0 && **v <= BONE_HU).fold(f32::INFINITY, |a, v| a.min(*v));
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
    Ok((raw, lo, hi - lo))
}

fn finite_param(what: &'static str, v: f32) -> Result<(), DrrError> {
    if v.is_finite() { Ok(()) } else { Err(DrrError::InvalidParameter { what, reason: format!("{v} is not finite") }) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix4;

    /// DiffDRR's density at multiplier `k * m` is, up to one scale, the density at `m` plus
    /// `k - 1` times its bone part: the identity bone-contrast matching relies on.
    #[test]
    fn the_bone_part_turns_one_multiplier_into_another_up_to_scale() {
        let hu: Vec<f32> = (0..64).map(|i| -1100.0 + 47.0 * i as f32).collect();
        let ct = Volume::new([4, 4, 4], hu, Matrix4::identity()).unwrap();
        for (m, k) in [(2.0f32, 0.5f32), (2.0, 1.5), (1.0, 3.0)] {
            let c = HuConversion::diffdrr().with_bone_multiplier(m);
            let (d, b) = (c.apply(&ct).unwrap(), c.bone_part(&ct).unwrap());
            let target = HuConversion::diffdrr().with_bone_multiplier(k * m).apply(&ct).unwrap();
            let mixed: Vec<f32> = d.data().iter().zip(b.data()).map(|(d, b)| d + (k - 1.0) * b).collect();
            // One scale maps the mix onto the target: fit it at the brightest voxel, check all.
            let (i, _) = mixed.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap();
            let scale = target.data()[i] / mixed[i];
            for (t, x) in target.data().iter().zip(&mixed) {
                assert!((t - scale * x).abs() < 1e-5, "m {m}, k {k}: {t} vs {}", scale * x);
            }
            assert!(b.data().iter().zip(ct.data()).all(|(b, h)| (*h > BONE_HU) == (*b > 0.0)));
        }
    }
}
