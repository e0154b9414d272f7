//! X-ray spectra: tungsten-anode tubes by TASMIP (Boone and Seibert 1997), filtration, and
//! monochromatic beams.

use std::sync::OnceLock;

use serde::{Deserialize, Serialize};

use crate::error::{PhysicsError, check_range};
use crate::material::{Material, numeric_rows};

/// A photon spectrum in bins: each bin's mean energy (keV) and its photon fluence (photons per
/// mm² per mAs at 1 m; only ratios matter to the simulator, whose exposure control sets the
/// scale).
///
/// ```
/// use rayemb_physics::{Material, Spectrum};
/// let raw = Spectrum::tungsten(80.0)?;
/// let beam = raw.filtered(Material::Aluminium, 3.0)?;
/// // Filtration removes the soft photons first: the beam hardens.
/// assert!(beam.mean_energy() > raw.mean_energy() + 2.0);
/// assert!(beam.energies().iter().zip(beam.photons()).all(|(e, n)| *e <= 80.0 || *n == 0.0));
/// # Ok::<(), rayemb_physics::PhysicsError>(())
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Spectrum {
    energies: Vec<f64>,
    photons: Vec<f64>,
}

/// TASMIP's coefficients, one row per 1 keV bin.
struct Tasmip {
    /// Bin centres (keV).
    energy: Vec<f64>,
    /// `a0..a3` of `N(E) = a0 + a1 kV + a2 kV² + a3 kV³`.
    coef: Vec<[f64; 4]>,
}

fn tasmip() -> Result<&'static Tasmip, PhysicsError> {
    static T: OnceLock<Result<Tasmip, String>> = OnceLock::new();
    let t = T.get_or_init(|| parse_tasmip(include_str!("../data/tasmip.txt")));
    t.as_ref().map_err(|reason| PhysicsError::Data { name: "tasmip", reason: reason.clone() })
}

fn parse_tasmip(text: &str) -> Result<Tasmip, String> {
    let (mut energy, mut coef) = (Vec::new(), Vec::new());
    for (n, c) in numeric_rows(text)? {
        if c.len() != 5 || c.iter().any(|v| !v.is_finite()) {
            return Err(format!("line {}: want energy and four coefficients", n + 1));
        }
        // The table's row E holds the bin centred at E - 1 keV: its tungsten K lines then fall
        // in the bins of 58, 59 (K-alpha 57.98, 59.32) and 67 keV (K-beta 67.2), as in the
        // copy that labels the same rows one lower (see the file's header).
        energy.push(c[0] - 1.0);
        coef.push([c[1], c[2], c[3], c[4]]);
    }
    if energy.len() < 100 {
        return Err(format!("{} rows, want the 1 keV bins up to 140 keV", energy.len()));
    }
    Ok(Tasmip { energy, coef })
}

/// The lowest energy a spectrum keeps (keV): below it a C-arm's beam has no photons left after
/// the tube's window, and NIST's tables are steep.
const MIN_ENERGY_KEV: f64 = 10.0;

impl Spectrum {
    /// A tungsten anode's spectrum at `kvp` (30-140 kV) with the tube's inherent filtration
    /// only, by TASMIP: 1 keV bins, negative fits set to 0.
    ///
    /// See [`Spectrum`] for an example.
    pub fn tungsten(kvp: f64) -> Result<Self, PhysicsError> {
        check_range("kVp", kvp, 30.0, 140.0)?;
        let t = tasmip()?;
        let (mut energies, mut photons) = (Vec::new(), Vec::new());
        for (e, a) in t.energy.iter().zip(&t.coef) {
            if *e < MIN_ENERGY_KEV || *e > kvp - 0.5 {
                continue;
            }
            let n = a[0] + kvp * (a[1] + kvp * (a[2] + kvp * a[3]));
            energies.push(*e);
            photons.push(n.max(0.0));
        }
        Spectrum::new(energies, photons)
    }

    /// One energy (keV, 10-150).
    ///
    /// ```
    /// let s = rayemb_physics::Spectrum::monochromatic(60.0)?;
    /// assert_eq!(s.mean_energy(), 60.0);
    /// # Ok::<(), rayemb_physics::PhysicsError>(())
    /// ```
    pub fn monochromatic(energy_kev: f64) -> Result<Self, PhysicsError> {
        check_range("energy (keV)", energy_kev, MIN_ENERGY_KEV, 150.0)?;
        Spectrum::new(vec![energy_kev], vec![1.0])
    }

    /// A spectrum from its bins: energies (keV, 10-150, increasing) and photon fluences (finite,
    /// non-negative, not all zero).
    pub fn new(energies: Vec<f64>, photons: Vec<f64>) -> Result<Self, PhysicsError> {
        let bad = |reason: String| PhysicsError::InvalidParameter { what: "spectrum", reason };
        if energies.len() != photons.len() || energies.is_empty() {
            return Err(bad(format!("{} energies, {} fluences", energies.len(), photons.len())));
        }
        if energies.iter().any(|e| !(e.is_finite() && (MIN_ENERGY_KEV..=150.0).contains(e)))
            || energies.windows(2).any(|w| w[0] >= w[1])
        {
            return Err(bad("energies must increase within 10-150 keV".into()));
        }
        if photons.iter().any(|n| !(n.is_finite() && *n >= 0.0)) || photons.iter().sum::<f64>() <= 0.0 {
            return Err(bad("fluences must be finite, non-negative and not all zero".into()));
        }
        Ok(Self { energies, photons })
    }

    /// After `thickness_mm` of `material` at its nominal density: each bin times
    /// `exp(-μ(E) t)`. Errors: a negative thickness, one that leaves no photon.
    ///
    /// See [`Spectrum`] for an example.
    pub fn filtered(&self, material: Material, thickness_mm: f64) -> Result<Self, PhysicsError> {
        check_range("filter thickness (mm)", thickness_mm, 0.0, 1e4)?;
        let mut photons = self.photons.clone();
        for (n, e) in photons.iter_mut().zip(&self.energies) {
            *n *= (-material.linear_attenuation_mm(*e)? * thickness_mm).exp();
        }
        Spectrum::new(self.energies.clone(), photons)
    }

    /// The bins' energies (keV).
    pub fn energies(&self) -> &[f64] {
        &self.energies
    }

    /// The bins' photon fluences.
    pub fn photons(&self) -> &[f64] {
        &self.photons
    }

    /// The photon-weighted mean energy (keV).
    pub fn mean_energy(&self) -> f64 {
        let n: f64 = self.photons.iter().sum();
        self.energies.iter().zip(&self.photons).map(|(e, n)| e * n).sum::<f64>() / n
    }

    /// The half-value layer in `material` (mm): the thickness that halves the beam's air kerma
    /// (each photon weighted by its energy and air's μ_en/ρ). A C-arm's beam is specified by it:
    /// at least 2.9 mm aluminium at 80 kV by IEC 60601-1-3.
    ///
    /// ```
    /// use rayemb_physics::{Material, Spectrum};
    /// let beam = Spectrum::tungsten(80.0)?.filtered(Material::Aluminium, 2.5)?;
    /// let hvl = beam.half_value_layer(Material::Aluminium)?;
    /// assert!(hvl > 2.0 && hvl < 5.0, "{hvl}");
    /// # Ok::<(), rayemb_physics::PhysicsError>(())
    /// ```
    pub fn half_value_layer(&self, material: Material) -> Result<f64, PhysicsError> {
        let mu: Vec<f64> =
            self.energies.iter().map(|e| material.linear_attenuation_mm(*e)).collect::<Result<_, _>>()?;
        let kerma: Vec<f64> = self
            .energies
            .iter()
            .zip(&self.photons)
            .map(|(e, n)| Ok(e * n * Material::Air.mass_energy_absorption(*e)?))
            .collect::<Result<_, PhysicsError>>()?;
        let fluence = |t: f64| -> f64 { kerma.iter().zip(&mu).map(|(k, m)| k * (-m * t).exp()).sum() };
        let half = 0.5 * fluence(0.0);
        let (mut lo, mut hi) = (0.0f64, 1.0f64);
        while fluence(hi) > half && hi < 1e4 {
            hi *= 2.0;
        }
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if fluence(mid) > half { lo = mid } else { hi = mid }
        }
        Ok(0.5 * (lo + hi))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tasmip_spectra_have_their_shape() {
        for kvp in [60.0, 80.0, 100.0, 120.0] {
            let s = Spectrum::tungsten(kvp).unwrap();
            // Bremsstrahlung ends at the tube voltage.
            assert!(*s.energies().last().unwrap() <= kvp);
            // The mean energy of a beam with only the tube's own filtration is a third to 60 % of the kVp.
            let m = s.mean_energy() / kvp;
            assert!((0.33..0.6).contains(&m), "{kvp} kV: mean {}", s.mean_energy());
        }
        // Above the K edge (69.5 keV), the K lines stand out of the continuum.
        let s = Spectrum::tungsten(100.0).unwrap();
        let at = |e: f64| s.photons()[s.energies().iter().position(|x| *x == e).unwrap()];
        assert!(at(59.0) > 1.3 * at(55.0) && at(67.0) > 1.1 * at(65.0));
        // No K lines below the K edge's voltage.
        let s = Spectrum::tungsten(65.0).unwrap();
        let at = |e: f64| s.photons()[s.energies().iter().position(|x| *x == e).unwrap()];
        assert!(at(59.0) < 1.05 * at(55.0));
        assert!(Spectrum::tungsten(20.0).is_err() && Spectrum::tungsten(f64::NAN).is_err());
    }

    /// Half-value layers of diagnostic tungsten beams: near 3 mm Al at 80 kV with 2.5 mm Al
    /// added (IEC 60601-1-3 asks for at least 2.9 mm), 4.5-5 mm at 120 kV.
    #[test]
    fn half_value_layers_are_a_c_arms() {
        let hvl = |kv: f64, al: f64| {
            Spectrum::tungsten(kv)
                .unwrap()
                .filtered(Material::Aluminium, al)
                .unwrap()
                .half_value_layer(Material::Aluminium)
                .unwrap()
        };
        let (a, b) = (hvl(80.0, 2.5), hvl(120.0, 2.5));
        assert!((2.6..3.8).contains(&a), "{a}");
        assert!((3.8..5.8).contains(&b), "{b}");
    }
}
