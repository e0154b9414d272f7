//! Domain randomisation: every physical effect drawn from a broad range, seeded, so that a
//! benchmark or a training set spans C-arms rather than one simulator's settings.

use nalgebra::{Point3, Rotation3, Unit, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{PhysicsError, check_range};
use crate::material::Material;
use crate::simulate::{
    Beam, Collimator, DetectorPhysics, Display, Exposure, FieldShape, Filter, Grid, PhysicsConfig, Scatter,
};
use crate::tools::{Shape, Tool};

/// The ranges a [`PhysicsConfig`] is drawn from (each `[lo, hi]`, uniform unless said; the
/// probabilities are of an effect being present). The defaults span mobile C-arms: image
/// intensifiers and flat panels, 60-120 kV, thin to heavy scatter, low to high dose, saturating
/// or not, raw or processed, with and without metal in the field.
///
/// ```
/// use rayemb_physics::PhysicsRandomizer;
/// let r = PhysicsRandomizer::default();
/// let anchors = [[0.0, 0.0, 0.0].into(), [20.0, 10.0, -30.0].into()];
/// let a = r.sample(&anchors, 512, 3)?;
/// assert_eq!(a, r.sample(&anchors, 512, 3)?);      // seeded
/// assert_ne!(a, r.sample(&anchors, 512, 4)?);
/// assert!((60.0..=120.0).contains(&a.beam.kvp));
/// # Ok::<(), rayemb_physics::PhysicsError>(())
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PhysicsRandomizer {
    /// Tube voltage (kV).
    pub kvp: [f64; 2],
    /// Aluminium filtration (mm).
    pub aluminium_mm: [f64; 2],
    /// Probability of copper filtration, and its thickness (mm).
    pub copper: (f64, [f64; 2]),
    /// Probability of scatter; scatter-to-primary ratio (log-uniform); kernel sigma (mm).
    pub scatter: (f64, [f64; 2], [f64; 2]),
    /// Probability of a grid; its primary and scatter transmissions.
    pub grid: (f64, [f64; 2], [f64; 2]),
    /// Detected photons per pixel at exposure control (log-uniform).
    pub target_quanta: [f64; 2],
    /// Electronic noise (photon equivalents).
    pub electronic_noise: [f64; 2],
    /// Detector blur (px at 1024 px; scaled to the image).
    pub blur_px: [f64; 2],
    /// Probability of saturation, and the full scale over the target.
    pub saturation: (f64, [f64; 2]),
    /// Bit depths to choose from.
    pub bits: Vec<u32>,
    /// Heel effect.
    pub heel: [f64; 2],
    /// Probability of an image intensifier (a circular field with vignetting); its radius
    /// fraction and vignetting.
    pub intensifier: (f64, [f64; 2], [f64; 2]),
    /// Probability of collimator blades closed in, and each blade's fraction.
    pub collimator: (f64, [f64; 2]),
    /// Probability of raw output (otherwise processed).
    pub raw: f64,
    /// Processed: edge enhancement; its sigma as a fraction of the image width; gamma;
    /// probability of inversion.
    pub processing: ([f64; 2], [f64; 2], [f64; 2], f64),
    /// Expected numbers of K-wires, screws, cables (each drawn 0 to twice this, uniformly).
    pub tool_counts: [f64; 3],
    /// Probabilities of a plate, a retractor, the table.
    pub tool_chances: [f64; 3],
}

impl Default for PhysicsRandomizer {
    fn default() -> Self {
        PhysicsRandomizer {
            kvp: [60.0, 120.0],
            aluminium_mm: [2.5, 5.0],
            copper: (0.5, [0.05, 0.3]),
            scatter: (0.95, [0.2, 3.0], [20.0, 80.0]),
            grid: (0.6, [0.6, 0.8], [0.08, 0.3]),
            target_quanta: [200.0, 8000.0],
            electronic_noise: [0.0, 10.0],
            blur_px: [0.3, 1.5],
            saturation: (0.7, [2.0, 10.0]),
            bits: vec![12, 14, 16],
            heel: [-0.15, 0.15],
            intensifier: (0.5, [0.85, 1.02], [0.05, 0.4]),
            collimator: (0.4, [0.0, 0.2]),
            raw: 0.35,
            processing: ([0.0, 2.0], [0.005, 0.03], [0.7, 1.4], 0.3),
            tool_counts: [1.0, 1.0, 0.5],
            tool_chances: [0.3, 0.25, 0.5],
        }
    }
}

fn uni(rng: &mut ChaCha8Rng, [lo, hi]: [f64; 2]) -> f64 {
    if hi > lo { rng.random_range(lo..hi) } else { lo }
}

fn log_uni(rng: &mut ChaCha8Rng, [lo, hi]: [f64; 2]) -> f64 {
    uni(rng, [lo.ln(), hi.ln()]).exp()
}

fn direction(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    let z: f64 = rng.random_range(-1.0..1.0);
    let phi: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let s = (1.0 - z * z).sqrt();
    Vector3::new(s * phi.cos(), s * phi.sin(), z)
}

fn rotation(rng: &mut ChaCha8Rng) -> Rotation3<f64> {
    let axis = Unit::new_normalize(direction(rng));
    Rotation3::from_axis_angle(&axis, rng.random_range(0.0..std::f64::consts::TAU))
}

fn count(rng: &mut ChaCha8Rng, mean: f64) -> usize {
    uni(rng, [0.0, 2.0 * mean + 1.0]).floor() as usize
}

impl PhysicsRandomizer {
    /// Draws one configuration for an image `width_px` wide. `anchors` (CT world, mm; bone
    /// points, say) are where tools go: wires and screws into them, plates on them, the table
    /// below them (posterior: world -y). Errors: no anchor, a non-finite one, ranges out of
    /// order.
    ///
    /// See [`PhysicsRandomizer`] for an example.
    pub fn sample(&self, anchors: &[Point3<f64>], width_px: usize, seed: u64) -> Result<PhysicsConfig, PhysicsError> {
        if anchors.is_empty() || anchors.iter().any(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(PhysicsError::InvalidParameter { what: "tool anchors", reason: "none, or not finite".into() });
        }
        if self.bits.is_empty() {
            return Err(PhysicsError::InvalidParameter {
                what: "randomizer bits",
                reason: "no bit depth to choose".into(),
            });
        }
        for r in [self.kvp, self.aluminium_mm, self.target_quanta, self.electronic_noise, self.blur_px, self.heel] {
            if r[0].partial_cmp(&r[1]).is_none_or(|o| o == std::cmp::Ordering::Greater) {
                return Err(PhysicsError::InvalidParameter {
                    what: "randomizer range",
                    reason: format!("{r:?} is not ordered"),
                });
            }
        }
        check_range("randomizer target quanta", self.target_quanta[0], 1e-3, 1e9)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let scale = width_px as f64 / 1024.0;
        let mut filtration =
            vec![Filter { material: Material::Aluminium, thickness_mm: uni(&mut rng, self.aluminium_mm) }];
        if rng.random::<f64>() < self.copper.0 {
            filtration.push(Filter { material: Material::Copper, thickness_mm: uni(&mut rng, self.copper.1) });
        }
        let beam = Beam { kvp: uni(&mut rng, self.kvp), filtration };
        let scatter = (rng.random::<f64>() < self.scatter.0).then(|| {
            let spr = log_uni(&mut rng, self.scatter.1);
            let sigma = uni(&mut rng, self.scatter.2);
            let grid = (rng.random::<f64>() < self.grid.0).then(|| Grid {
                primary_transmission: uni(&mut rng, self.grid.1),
                scatter_transmission: uni(&mut rng, self.grid.2),
            });
            Scatter { scatter_to_primary: spr, kernel_sigma_mm: sigma, grid }
        });
        let exposure = Exposure {
            target_quanta: log_uni(&mut rng, self.target_quanta),
            electronic_noise: uni(&mut rng, self.electronic_noise),
            noise: true,
        };
        let intensifier = rng.random::<f64>() < self.intensifier.0;
        let (field, vignetting) = if intensifier {
            (
                FieldShape::Circle { radius_fraction: uni(&mut rng, self.intensifier.1) },
                uni(&mut rng, self.intensifier.2),
            )
        } else {
            (FieldShape::Rectangle, 0.0)
        };
        let detector = DetectorPhysics {
            scintillator_mm: uni(&mut rng, [0.4, 0.7]),
            blur_px: uni(&mut rng, self.blur_px) * scale,
            saturation: (rng.random::<f64>() < self.saturation.0).then(|| uni(&mut rng, self.saturation.1)),
            bits: self.bits[rng.random_range(0..self.bits.len())],
            heel: uni(&mut rng, self.heel),
            vignetting,
        };
        let collimator = (rng.random::<f64>() < self.collimator.0).then(|| Collimator {
            blades: [0; 4].map(|_| uni(&mut rng, self.collimator.1)),
            leakage: uni(&mut rng, [0.005, 0.03]),
        });
        let display = if rng.random::<f64>() < self.raw {
            Display::Raw
        } else {
            let (edge, sigma, gamma, invert) = &self.processing;
            Display::Processed {
                window_percentiles: [uni(&mut rng, [0.0, 2.0]), uni(&mut rng, [98.0, 100.0])],
                edge_enhancement: uni(&mut rng, *edge),
                edge_sigma_px: uni(&mut rng, *sigma) * width_px as f64,
                gamma: uni(&mut rng, *gamma),
                invert: rng.random::<f64>() < *invert,
            }
        };
        let tools = self.tools(&mut rng, anchors)?;
        Ok(PhysicsConfig { beam, scatter, exposure, detector, field, collimator, display, tools })
    }

    fn tools(&self, rng: &mut ChaCha8Rng, anchors: &[Point3<f64>]) -> Result<Vec<Tool>, PhysicsError> {
        let mut tools = Vec::new();
        let anchor = |rng: &mut ChaCha8Rng| anchors[rng.random_range(0..anchors.len())];
        let metal = |rng: &mut ChaCha8Rng| if rng.random::<bool>() { Material::Steel } else { Material::Titanium };
        let cyl = |m: Material, a: Point3<f64>, b: Point3<f64>, r: f64| {
            Tool::new(m, Shape::Cylinder { a: a.into(), b: b.into(), radius: r })
        };
        for _ in 0..count(rng, self.tool_counts[0]) {
            // A K-wire through a bone point, a third of it out of the bone.
            let p = anchor(rng);
            let d = direction(rng);
            let len = uni(rng, [100.0, 250.0]);
            tools.push(cyl(Material::Steel, p - d * len / 3.0, p + d * 2.0 * len / 3.0, uni(rng, [0.7, 1.25]))?);
        }
        for _ in 0..count(rng, self.tool_counts[1]) {
            // A screw: shaft into the bone, head at its entry.
            let p = anchor(rng);
            let d = direction(rng);
            let (len, r) = (uni(rng, [30.0, 90.0]), uni(rng, [2.0, 3.5]));
            let m = metal(rng);
            tools.push(cyl(m, p, p + d * len, r)?);
            tools.push(cyl(m, p - d * uni(rng, [3.0, 5.0]), p, r * uni(rng, [1.6, 2.0]))?);
        }
        for _ in 0..count(rng, self.tool_counts[2]) {
            // A cable: a copper core wandering across the field.
            let mut p = anchor(rng) + direction(rng) * uni(rng, [50.0, 200.0]);
            let r = uni(rng, [0.4, 1.0]);
            let mut d = direction(rng);
            for _ in 0..rng.random_range(4..9) {
                d = (d + direction(rng) * 0.6).normalize();
                let q = p + d * uni(rng, [40.0, 100.0]);
                tools.push(cyl(Material::Copper, p, q, r)?);
                p = q;
            }
        }
        if rng.random::<f64>() < self.tool_chances[0] {
            let p = anchor(rng);
            let m = metal(rng);
            tools.push(Tool::cuboid(
                m,
                p,
                &rotation(rng),
                [uni(rng, [30.0, 75.0]), uni(rng, [5.0, 8.0]), uni(rng, [1.5, 2.5])],
            )?);
        }
        if rng.random::<f64>() < self.tool_chances[1] {
            let p = anchor(rng) + direction(rng) * uni(rng, [30.0, 80.0]);
            tools.push(Tool::cuboid(
                Material::Steel,
                p,
                &rotation(rng),
                [uni(rng, [60.0, 100.0]), uni(rng, [10.0, 20.0]), uni(rng, [0.75, 1.25])],
            )?);
        }
        if rng.random::<f64>() < self.tool_chances[2] {
            // The table: a carbon-fibre top (its areal density as a few mm of solid carbon)
            // below the lowest anchor, and its aluminium side rails.
            let (mut lo, mut hi) = (anchors[0], anchors[0]);
            for a in anchors {
                lo = lo.inf(a);
                hi = hi.sup(a);
            }
            let mid = nalgebra::center(&lo, &hi);
            let thick = uni(rng, [1.5, 4.0]);
            let top = lo.y - uni(rng, [40.0, 100.0]) - thick;
            let id = Rotation3::identity();
            tools.push(Tool::cuboid(Material::Carbon, Point3::new(mid.x, top, mid.z), &id, [260.0, thick, 1000.0])?);
            for side in [-1.0, 1.0] {
                tools.push(Tool::cuboid(
                    Material::Aluminium,
                    Point3::new(mid.x + side * 275.0, top - 10.0, mid.z),
                    &id,
                    [15.0, 5.0, 1000.0],
                )?);
            }
        }
        Ok(tools)
    }
}
