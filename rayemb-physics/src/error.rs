use rayemb_drr::DrrError;
use rayemb_geom::GeomError;
use rayemb_image::ImageError;
use thiserror::Error;

/// Everything that can go wrong when simulating an X-ray.
///
/// ```
/// use rayemb_physics::{Material, PhysicsError};
/// let err = Material::Water.mass_attenuation(0.5).unwrap_err();
/// assert!(matches!(err, PhysicsError::EnergyOutOfRange { .. }));
/// ```
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum PhysicsError {
    /// A parameter outside the range it can take.
    #[error("{what}: {reason}")]
    InvalidParameter {
        /// Which parameter.
        what: &'static str,
        /// Why it is refused.
        reason: String,
    },
    /// An energy outside a material's attenuation table.
    #[error("{material}: {energy_kev} keV is outside its attenuation table ({min_kev}-{max_kev} keV)")]
    EnergyOutOfRange {
        /// The material.
        material: &'static str,
        /// The energy asked for (keV).
        energy_kev: f64,
        /// The table's lowest energy (keV).
        min_kev: f64,
        /// The table's highest energy (keV).
        max_kev: f64,
    },
    /// A data table shipped with the crate does not parse (a packaging fault).
    #[error("data table {name}: {reason}")]
    Data {
        /// The table.
        name: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// From the volumes and renderers.
    #[error(transparent)]
    Drr(#[from] DrrError),
    /// From the geometry.
    #[error(transparent)]
    Geom(#[from] GeomError),
    /// From the image type.
    #[error(transparent)]
    Image(#[from] ImageError),
}

/// Refuses a parameter that is not finite or lies outside `[lo, hi]`.
pub(crate) fn check_range(what: &'static str, v: f64, lo: f64, hi: f64) -> Result<(), PhysicsError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(PhysicsError::InvalidParameter { what, reason: format!("{v} is outside [{lo}, {hi}]") })
    }
}
