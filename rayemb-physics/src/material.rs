//! Materials and their X-ray attenuation: the NIST mass attenuation tables (Hubbell and Seltzer,
//! NIST Standard Reference Database 126), carried over as data in `data/xcom/`, interpolated
//! log-log between the tabulated energies as NIST recommends.

use std::sync::OnceLock;

use serde::{Deserialize, Serialize};

use crate::error::PhysicsError;

/// A material whose attenuation the simulator knows.
///
/// ```
/// use rayemb_physics::Material;
/// // Water at 60 keV: 0.2059 cm^2/g in NIST's table.
/// let mu = Material::Water.mass_attenuation(60.0)?;
/// assert!((mu - 0.2059).abs() < 1e-6);
/// // Bone attenuates more than soft tissue, and the gap closes with energy.
/// let gap = |e| Ok::<f64, rayemb_physics::PhysicsError>(
///     Material::CorticalBone.linear_attenuation_mm(e)? / Material::SoftTissue.linear_attenuation_mm(e)?);
/// assert!(gap(40.0)? > gap(100.0)? && gap(100.0)? > 1.0);
/// # Ok::<(), rayemb_physics::PhysicsError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum Material {
    /// Dry air near sea level.
    Air,
    /// Lung tissue (ICRU-44).
    Lung,
    /// Adipose tissue, fat (ICRU-44).
    Adipose,
    /// Soft tissue (ICRU-44).
    SoftTissue,
    /// Cortical bone (ICRU-44).
    CorticalBone,
    /// Liquid water.
    Water,
    /// Aluminium (Z = 13): beam filtration, table rails.
    Aluminium,
    /// Copper (Z = 29): beam filtration, cable cores.
    Copper,
    /// Stainless steel (K-wires, screws, retractors), taken as iron (Z = 26, NIST's table) at
    /// steel's density of 8.0 g/cm³: chromium and nickel sit beside iron in the periodic table
    /// and change its attenuation by a few per cent.
    Steel,
    /// Titanium (Z = 22): implants.
    Titanium,
    /// Graphite (Z = 6), the stand-in for a carbon-fibre table at its own density.
    Carbon,
    /// Tungsten (Z = 74): the anode.
    Tungsten,
    /// Caesium iodide: the flat panel's scintillator.
    CesiumIodide,
}

struct Table {
    /// Energies (keV), non-decreasing; an absorption edge appears twice, below then above.
    energy_kev: Vec<f64>,
    /// Mass attenuation coefficient with coherent scattering (cm²/g).
    mu_rho: Vec<f64>,
    /// Mass energy-absorption coefficient (cm²/g).
    mu_en_rho: Vec<f64>,
}

impl Material {
    /// Every material, in declaration order.
    pub const ALL: [Material; 13] = [
        Material::Air,
        Material::Lung,
        Material::Adipose,
        Material::SoftTissue,
        Material::CorticalBone,
        Material::Water,
        Material::Aluminium,
        Material::Copper,
        Material::Steel,
        Material::Titanium,
        Material::Carbon,
        Material::Tungsten,
        Material::CesiumIodide,
    ];

    /// The snake-case name (as in JSON and on the command line).
    ///
    /// ```
    /// assert_eq!(rayemb_physics::Material::CorticalBone.name(), "cortical_bone");
    /// ```
    pub fn name(self) -> &'static str {
        match self {
            Material::Air => "air",
            Material::Lung => "lung",
            Material::Adipose => "adipose",
            Material::SoftTissue => "soft_tissue",
            Material::CorticalBone => "cortical_bone",
            Material::Water => "water",
            Material::Aluminium => "aluminium",
            Material::Copper => "copper",
            Material::Steel => "steel",
            Material::Titanium => "titanium",
            Material::Carbon => "carbon",
            Material::Tungsten => "tungsten",
            Material::CesiumIodide => "cesium_iodide",
        }
    }

    /// Nominal density (g/cm³): NIST's, but steel's (8.0) and a carbon-fibre table top's (1.6).
    ///
    /// ```
    /// assert_eq!(rayemb_physics::Material::Water.density(), 1.0);
    /// ```
    pub fn density(self) -> f64 {
        match self {
            Material::Air => 1.205e-3,
            Material::Lung => 1.05,
            Material::Adipose => 0.95,
            Material::SoftTissue => 1.06,
            Material::CorticalBone => 1.92,
            Material::Water => 1.0,
            Material::Aluminium => 2.699,
            Material::Copper => 8.96,
            Material::Steel => 8.0,
            Material::Titanium => 4.54,
            Material::Carbon => 1.6,
            Material::Tungsten => 19.3,
            Material::CesiumIodide => 4.51,
        }
    }

    /// The mass attenuation coefficient μ/ρ (cm²/g) at `energy_kev`, interpolated log-log in
    /// NIST's table; at an absorption edge's energy, the value above the edge. Energies outside
    /// the table (1 keV to its last row) are an error.
    ///
    /// See [`Material`] for an example.
    pub fn mass_attenuation(self, energy_kev: f64) -> Result<f64, PhysicsError> {
        let t = table(self)?;
        self.interpolate(&t.energy_kev, &t.mu_rho, energy_kev)
    }

    /// The mass energy-absorption coefficient μ_en/ρ (cm²/g) at `energy_kev`, interpolated as
    /// [`mass_attenuation`](Self::mass_attenuation): what weighs a beam's air kerma.
    ///
    /// ```
    /// let m = rayemb_physics::Material::Air.mass_energy_absorption(60.0)?;
    /// assert!((m - 0.03041).abs() < 1e-9);
    /// # Ok::<(), rayemb_physics::PhysicsError>(())
    /// ```
    pub fn mass_energy_absorption(self, energy_kev: f64) -> Result<f64, PhysicsError> {
        let t = table(self)?;
        self.interpolate(&t.energy_kev, &t.mu_en_rho, energy_kev)
    }

    fn interpolate(self, e: &[f64], m: &[f64], energy_kev: f64) -> Result<f64, PhysicsError> {
        let (lo, hi) = (e[0], e[e.len() - 1]);
        if !(energy_kev.is_finite() && energy_kev >= lo && energy_kev <= hi) {
            return Err(PhysicsError::EnergyOutOfRange { material: self.name(), energy_kev, min_kev: lo, max_kev: hi });
        }
        // The first row above the energy: an edge's duplicated energy resolves to the row above.
        let j = e.partition_point(|x| *x <= energy_kev).min(e.len() - 1).max(1);
        let i = j - 1;
        if e[i] == energy_kev || e[j] == e[i] {
            return Ok(m[i]);
        }
        let f = (energy_kev / e[i]).ln() / (e[j] / e[i]).ln();
        Ok((m[i].ln() + f * (m[j] / m[i]).ln()).exp())
    }

    /// The linear attenuation coefficient at the nominal [`density`](Self::density), in mm⁻¹.
    ///
    /// ```
    /// let mu = rayemb_physics::Material::Water.linear_attenuation_mm(60.0)?;
    /// assert!((mu - 0.02059).abs() < 1e-7);
    /// # Ok::<(), rayemb_physics::PhysicsError>(())
    /// ```
    pub fn linear_attenuation_mm(self, energy_kev: f64) -> Result<f64, PhysicsError> {
        Ok(self.mass_attenuation(energy_kev)? * self.density() / 10.0)
    }
}

impl std::str::FromStr for Material {
    type Err = PhysicsError;

    /// A material by its [`name`](Material::name).
    ///
    /// ```
    /// assert_eq!("steel".parse::<rayemb_physics::Material>()?, rayemb_physics::Material::Steel);
    /// assert!("lead".parse::<rayemb_physics::Material>().is_err());
    /// # Ok::<(), rayemb_physics::PhysicsError>(())
    /// ```
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Material::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| PhysicsError::InvalidParameter {
            what: "material",
            reason: format!(
                "unknown '{s}' (one of {})",
                Material::ALL.iter().map(|m| m.name()).collect::<Vec<_>>().join(", ")
            ),
        })
    }
}

/// The NIST table file a material's coefficients come from.
fn source(m: Material) -> (&'static str, &'static str) {
    match m {
        Material::Air => ("air", include_str!("../data/xcom/air.txt")),
        Material::Lung => ("lung", include_str!("../data/xcom/lung.txt")),
        Material::Adipose => ("adipose", include_str!("../data/xcom/adipose.txt")),
        Material::SoftTissue => ("soft_tissue", include_str!("../data/xcom/soft_tissue.txt")),
        Material::CorticalBone => ("cortical_bone", include_str!("../data/xcom/cortical_bone.txt")),
        Material::Water => ("water", include_str!("../data/xcom/water.txt")),
        Material::Aluminium => ("aluminium", include_str!("../data/xcom/aluminium.txt")),
        Material::Copper => ("copper", include_str!("../data/xcom/copper.txt")),
        Material::Steel => ("iron", include_str!("../data/xcom/iron.txt")),
        Material::Titanium => ("titanium", include_str!("../data/xcom/titanium.txt")),
        Material::Carbon => ("carbon", include_str!("../data/xcom/carbon.txt")),
        Material::Tungsten => ("tungsten", include_str!("../data/xcom/tungsten.txt")),
        Material::CesiumIodide => ("cesium_iodide", include_str!("../data/xcom/cesium_iodide.txt")),
    }
}

type Tables = Vec<Result<Table, PhysicsError>>;

fn table(m: Material) -> Result<&'static Table, PhysicsError> {
    static TABLES: OnceLock<Tables> = OnceLock::new();
    let tables = TABLES.get_or_init(|| {
        Material::ALL
            .iter()
            .map(|&m| {
                let (name, text) = source(m);
                parse(name, text)
            })
            .collect()
    });
    let i = Material::ALL.iter().position(|x| *x == m).unwrap_or(0);
    match &tables[i] {
        Ok(t) => Ok(t),
        Err(e) => Err(PhysicsError::Data { name: source(m).0, reason: e.to_string() }),
    }
}

/// The rows of a data table, numbered from 0 as lines: `#` comments and blank lines skipped,
/// each other line whitespace-separated numbers.
pub(crate) fn numeric_rows(text: &str) -> Result<Vec<(usize, Vec<f64>)>, String> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !(l.trim().is_empty() || l.trim().starts_with('#')))
        .map(|(n, l)| {
            let cols = l
                .split_whitespace()
                .map(|c| c.parse::<f64>().map_err(|_| format!("line {}: '{c}' is not a number", n + 1)))
                .collect::<Result<Vec<_>, _>>()?;
            Ok((n, cols))
        })
        .collect()
}

/// Parses a NIST table: `#` comments, then rows of energy (MeV), μ/ρ, μ_en/ρ (cm²/g).
fn parse(name: &'static str, text: &str) -> Result<Table, PhysicsError> {
    let bad = |reason: String| PhysicsError::Data { name, reason };
    let (mut energy_kev, mut mu_rho, mut mu_en_rho) = (Vec::new(), Vec::new(), Vec::new());
    for (n, cols) in numeric_rows(text).map_err(bad)? {
        if cols.len() != 3 || cols.iter().any(|c| !(c.is_finite() && *c > 0.0)) {
            return Err(bad(format!("line {}: want energy, mu/rho and mu_en/rho, positive", n + 1)));
        }
        let e = cols[0] * 1000.0;
        if energy_kev.last().is_some_and(|last| e < *last) {
            return Err(bad(format!("line {}: energies must not decrease", n + 1)));
        }
        energy_kev.push(e);
        mu_rho.push(cols[1]);
        mu_en_rho.push(cols[2]);
    }
    if energy_kev.len() < 2 {
        return Err(bad("fewer than two rows".into()));
    }
    Ok(Table { energy_kev, mu_rho, mu_en_rho })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_table_parses_and_spans_the_diagnostic_range() {
        for m in Material::ALL {
            let t = table(m).unwrap();
            assert!(t.energy_kev[0] <= 1.0 + 1e-9, "{}", m.name());
            assert!(*t.energy_kev.last().unwrap() >= 150.0, "{}", m.name());
            // Attenuation falls with energy between 15 and 150 keV except across an edge.
            let (a, b) = (m.mass_attenuation(15.0).unwrap(), m.mass_attenuation(150.0).unwrap());
            assert!(a > b, "{}: {a} vs {b}", m.name());
        }
    }

    #[test]
    fn interpolation_hits_rows_and_is_log_linear_between_them() {
        // Water: 60 keV 0.2059, 80 keV 0.1837.
        let w = Material::Water;
        assert!((w.mass_attenuation(80.0).unwrap() - 0.1837).abs() < 1e-9);
        let mid = w.mass_attenuation(70.0).unwrap();
        let expect = (0.2059f64.ln() + (70f64 / 60.0).ln() / (80f64 / 60.0).ln() * (0.1837f64 / 0.2059).ln()).exp();
        assert!((mid - expect).abs() < 1e-12);
        assert!(w.mass_attenuation(0.9).is_err() && w.mass_attenuation(f64::NAN).is_err());
    }

    #[test]
    fn the_k_edges_jump_where_nist_puts_them() {
        // Tungsten's K edge at 69.525 keV, iodine's (in CsI) at 33.17 keV.
        let w = Material::Tungsten;
        assert!(w.mass_attenuation(69.6).unwrap() > 3.0 * w.mass_attenuation(69.4).unwrap());
        let c = Material::CesiumIodide;
        assert!(c.mass_attenuation(33.3).unwrap() > 3.0 * c.mass_attenuation(33.0).unwrap());
    }

    #[test]
    fn a_broken_table_is_an_error_naming_the_line() {
        assert!(parse("t", "# x\n1e-3 5 4\n").is_err());
        let e = parse("t", "1e-3 5 4\n2e-3 x 1\n").err().unwrap().to_string();
        assert!(e.contains("line 2"), "{e}");
        assert!(parse("t", "2e-3 5 4\n1e-3 6 5\n").is_err());
        assert!(parse("t", "1e-3 5\n2e-3 4\n").is_err());
        assert!(parse("t", "1e-3 5 4\n2e-3 4 3\n").is_ok());
    }
}
