//! The X-ray a C-arm makes of a [`MaterialCt`]: polychromatic projection through the CT and
//! the tools, scatter, exposure control, quantum and electronic noise, the detector's blur,
//! saturation and bit depth, the heel effect, vignetting, the field's shape and collimation, and
//! the display processing C-arms apply.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Poisson};
use rayemb_geom::Camera;
use rayemb_image::{Circle, FieldOfView, Image, gaussian_blur};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::decompose::MaterialCt;
use crate::error::{PhysicsError, check_range};
use crate::material::Material;
use crate::spectrum::Spectrum;
use crate::tools::{Tool, render_tools};

/// A filter in the beam: a material and its thickness (mm).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Filter {
    /// The filter's material.
    pub material: Material,
    /// Its thickness (mm).
    pub thickness_mm: f64,
}

/// The tube: its voltage and the filtration after it. Default: 80 kV, 3 mm aluminium and 0.1 mm
/// copper, a C-arm's beam for a pelvis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Beam {
    /// Tube voltage (kV, 30-140).
    pub kvp: f64,
    /// Filters, in any order (attenuation commutes).
    pub filtration: Vec<Filter>,
}

impl Default for Beam {
    fn default() -> Self {
        Beam {
            kvp: 80.0,
            filtration: vec![
                Filter { material: Material::Aluminium, thickness_mm: 3.0 },
                Filter { material: Material::Copper, thickness_mm: 0.1 },
            ],
        }
    }
}

impl Beam {
    /// The filtered tungsten spectrum.
    ///
    /// ```
    /// let s = rayemb_physics::Beam::default().spectrum()?;
    /// assert!(s.mean_energy() > 45.0 && s.mean_energy() < 60.0, "{}", s.mean_energy());
    /// # Ok::<(), rayemb_physics::PhysicsError>(())
    /// ```
    pub fn spectrum(&self) -> Result<Spectrum, PhysicsError> {
        let mut s = Spectrum::tungsten(self.kvp)?;
        for f in &self.filtration {
            s = s.filtered(f.material, f.thickness_mm)?;
        }
        Ok(s)
    }
}

/// An anti-scatter grid: the fractions of primary and scattered photons it lets through.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Grid {
    /// Primary transmission (0.6-0.8 for a C-arm's grid).
    pub primary_transmission: f64,
    /// Scatter transmission (0.1-0.3).
    pub scatter_transmission: f64,
}

impl Default for Grid {
    fn default() -> Self {
        Grid { primary_transmission: 0.7, scatter_transmission: 0.15 }
    }
}

/// Scatter by kernel superposition: each pixel's scatter source is its primary times its
/// optical depth (the open field, with no matter in the beam, scatters nothing), spread by a
/// Gaussian kernel on the detector and scaled so that the scatter-to-primary ratio over the
/// pixels behind the body is `scatter_to_primary` before the grid.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Scatter {
    /// Scatter-to-primary ratio behind the body, before any grid (0.3-1 for a chest, 1-5 for a
    /// pelvis).
    pub scatter_to_primary: f64,
    /// The kernel's standard deviation on the detector (mm).
    pub kernel_sigma_mm: f64,
    /// The anti-scatter grid, if any.
    pub grid: Option<Grid>,
}

impl Default for Scatter {
    fn default() -> Self {
        Scatter { scatter_to_primary: 1.0, kernel_sigma_mm: 40.0, grid: Some(Grid::default()) }
    }
}

/// Dose and noise: automatic exposure control brings the mean signal of the central region to
/// `target_quanta` detected photons per pixel; the signal then carries the quantum noise of an
/// energy-integrating detector (Poisson in the photon count, each photon weighted by its
/// energy) and Gaussian electronic noise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Exposure {
    /// Mean detected photons per pixel in the exposure-control region (a fluoroscopy frame:
    /// hundreds to a few thousand).
    pub target_quanta: f64,
    /// Electronic noise, standard deviation in photon equivalents per pixel.
    pub electronic_noise: f64,
    /// Whether to draw noise at all (off: the expected image).
    pub noise: bool,
}

impl Default for Exposure {
    fn default() -> Self {
        Exposure { target_quanta: 2000.0, electronic_noise: 2.0, noise: true }
    }
}

/// The detector and the tube's non-uniformities.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DetectorPhysics {
    /// Caesium iodide scintillator thickness (mm): which photons it stops.
    pub scintillator_mm: f64,
    /// Blur of the scintillator's light spread, Gaussian standard deviation (px).
    pub blur_px: f64,
    /// Full scale as a multiple of the exposure control's target: signals above it saturate
    /// (the open field beside the patient, typically). `None`: the full scale is the image's
    /// brightest signal, nothing saturates.
    pub saturation: Option<f64>,
    /// Bits per pixel of the output (8-16).
    pub bits: u32,
    /// Heel effect: the tube's output varies by `1 + heel * t` along the image's rows, `t` from
    /// -1 (top) to 1 (bottom) (the anode-cathode axis; a tenth or so).
    pub heel: f64,
    /// Vignetting: the gain falls by `1 - vignetting * (r / R)^2` towards the field's edge `R`
    /// (an image intensifier's; 0 for a flat panel).
    pub vignetting: f64,
}

impl Default for DetectorPhysics {
    fn default() -> Self {
        DetectorPhysics {
            scintillator_mm: 0.6,
            blur_px: 0.8,
            saturation: Some(6.0),
            bits: 16,
            heel: 0.1,
            vignetting: 0.0,
        }
    }
}

/// The field's shape on the detector: a flat panel's full rectangle, or an image intensifier's
/// circle (nothing outside it).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FieldShape {
    /// The whole detector.
    #[default]
    Rectangle,
    /// A circle about the image's centre, its radius a fraction of half the smaller side.
    Circle {
        /// Radius / (min(height, width) / 2), in (0, 1.5].
        radius_fraction: f64,
    },
}

/// Collimator blades: the fractions of the image's height or width they cover from each edge,
/// with what lead lets through.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Collimator {
    /// Fractions covered from the top, bottom, left and right edges (each in [0, 0.45]).
    pub blades: [f64; 4],
    /// Transmission of the blades (0.01: a percent leaks through).
    pub leakage: f64,
}

/// What the C-arm does with the detector's signal before it is stored.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Display {
    /// The detector's counts, linear in the photons (DICOM `LIN`): bone dark.
    Raw,
    /// Log-converted (`-ln` of the counts: bone bright, or dark with `invert`), windowed to
    /// percentiles of the field, edge-enhanced by unsharp masking and bent by a gamma.
    Processed {
        /// The window's lower and upper percentiles of the field's pixels.
        window_percentiles: [f64; 2],
        /// Unsharp-mask strength (0: none; C-arms use 0.5-2).
        edge_enhancement: f64,
        /// The unsharp mask's Gaussian (px).
        edge_sigma_px: f64,
        /// The gamma applied to the windowed values.
        gamma: f64,
        /// Bone dark instead of bright.
        invert: bool,
    },
}

impl Default for Display {
    fn default() -> Self {
        Display::Processed {
            window_percentiles: [0.5, 99.5],
            edge_enhancement: 1.0,
            edge_sigma_px: 8.0,
            gamma: 1.0,
            invert: false,
        }
    }
}

/// Everything the simulator models, but the CT. As JSON, missing fields take the defaults.
///
/// The default is a C-arm's pelvis frame: 80 kV, 3 mm Al + 0.1 mm Cu, scatter-to-primary 1
/// with a grid, 2000 photons per pixel, an open field that saturates at 6 times the target,
/// 16-bit processed output with edge enhancement, a flat panel without tools.
///
/// ```
/// use rayemb_drr::Phantom;
/// use rayemb_geom::{CArmPose, Camera, Detector};
/// use rayemb_physics::{Decomposition, MaterialCt, PhysicsConfig, simulate};
/// let phantom = Phantom::builder().dims([32, 32, 32]).build()?;
/// let ct = MaterialCt::new(phantom.hu(), Decomposition::default())?;
/// let camera = Camera::new(Detector::square(48, 300.0, 1020.0)?, CArmPose::ap(850.0, ct.center()).world_to_camera());
/// let xray = simulate(&ct, &camera, &PhysicsConfig::default(), 7)?;
/// assert_eq!((xray.image.height(), xray.image.width()), (48, 48));
/// assert!(xray.image.max() <= 65535.0 && xray.record.mean_energy_kev > 40.0);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct PhysicsConfig {
    /// The tube and its filtration.
    pub beam: Beam,
    /// Scatter (`None`: primary only).
    pub scatter: Option<Scatter>,
    /// Dose and noise.
    pub exposure: Exposure,
    /// The detector.
    pub detector: DetectorPhysics,
    /// The field's shape.
    pub field: FieldShape,
    /// Collimator blades, if closed in.
    pub collimator: Option<Collimator>,
    /// Display processing.
    pub display: Display,
    /// What is in the beam but not in the CT.
    pub tools: Vec<Tool>,
}

/// What a simulation did, for the record of a benchmark's view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimulationRecord {
    /// The configuration simulated.
    pub config: PhysicsConfig,
    /// The filtered beam's mean photon energy (keV).
    pub mean_energy_kev: f64,
    /// The beam's aluminium half-value layer (mm).
    pub hvl_al_mm: f64,
    /// The exposure control's tube output, relative (mAs times the spectrum's units).
    pub exposure_mas: f64,
    /// The scatter-to-primary ratio behind the body at the detector (after the grid).
    pub scatter_to_primary_measured: f64,
    /// The share of the field's pixels that saturated.
    pub saturated_fraction: f64,
    /// The signal (photon equivalents) at the top of the output's range.
    pub full_scale: f64,
    /// The field of view: the circle of an image intensifier (px), if any.
    pub field_circle: Option<Circle>,
    /// The collimated rectangle `[top, bottom, left, right]` (px: first and one-past-last row and
    /// column inside the blades).
    pub field_rect: [usize; 4],
}

/// A simulated X-ray.
#[derive(Debug, Clone)]
pub struct SimulatedXray {
    /// The stored image: integer values in `[0, 2^bits - 1]` (as f32), row 0 at the top.
    pub image: Image,
    /// The pixels the beam reached: the field's shape inside the collimator's blades.
    pub field_of_view: FieldOfView,
    /// The expected primary signal (detected photon equivalents per pixel, after the grid and
    /// every gain, before noise and blur).
    pub primary: Image,
    /// The expected scatter signal, likewise.
    pub scatter: Image,
    /// What was simulated and measured.
    pub record: SimulationRecord,
}

/// The spectrum as the detector weighs it: per energy bin, the detected photons (absorbed in
/// the scintillator) and their energies relative to the open beam's mean detected energy.
struct DetectedSpectrum {
    /// Detected photons per bin (fluence units x absorption).
    quanta: Vec<f64>,
    /// Energy of each bin over the open beam's mean absorbed energy.
    weight: Vec<f64>,
    /// Attenuation per channel per bin: 0.1 μ/ρ (so that μ/ρ (cm²/g) times g/cm³ × mm is
    /// an optical depth).
    mu: Vec<Vec<f64>>,
}

impl DetectedSpectrum {
    fn new(spectrum: &Spectrum, scintillator_mm: f64, materials: &[Material]) -> Result<Self, PhysicsError> {
        let mut quanta = Vec::new();
        let mut energies = Vec::new();
        let max = spectrum.photons().iter().copied().fold(0.0, f64::max);
        for (e, n) in spectrum.energies().iter().zip(spectrum.photons()) {
            // Bins below a millionth of the peak change nothing and cost an exp per pixel.
            if *n <= 1e-6 * max {
                continue;
            }
            let eta = 1.0 - (-Material::CesiumIodide.linear_attenuation_mm(*e)? * scintillator_mm).exp();
            quanta.push(n * eta);
            energies.push(*e);
        }
        let total: f64 = quanta.iter().sum();
        let mean = quanta.iter().zip(&energies).map(|(q, e)| q * e).sum::<f64>() / total;
        let weight = energies.iter().map(|e| e / mean).collect();
        let mu = materials
            .iter()
            .map(|m| {
                energies.iter().map(|e| Ok(0.1 * m.mass_attenuation(*e)?)).collect::<Result<Vec<_>, PhysicsError>>()
            })
            .collect::<Result<_, _>>()?;
        Ok(Self { quanta, weight, mu })
    }

    /// Mean and variance (photon equivalents) of one pixel's signal behind areal densities `a`.
    #[inline]
    fn moments(&self, a: &[f32]) -> (f64, f64) {
        let (mut m1, mut m2) = (0.0, 0.0);
        for j in 0..self.quanta.len() {
            let mut tau = 0.0;
            for (m, a) in self.mu.iter().zip(a) {
                tau += m[j] * *a as f64;
            }
            let n = self.quanta[j] * (-tau).exp();
            m1 += n * self.weight[j];
            m2 += n * self.weight[j] * self.weight[j];
        }
        (m1, m2)
    }

    /// The open field's mean signal.
    fn open(&self) -> f64 {
        self.quanta.iter().zip(&self.weight).map(|(q, w)| q * w).sum()
    }
}

/// The effective line integrals of a polychromatic beam: `-ln(S / S_open)` per pixel, where `S`
/// is the signal an energy-integrating caesium iodide detector of `scintillator_mm` records
/// behind `ct` and `tools`, and `S_open` without them. With a monochromatic beam these are the
/// DRR of the CT's attenuation at that energy; with a spectrum, bone and metal harden the beam
/// and the image is no longer linear in the materials (beam hardening).
///
/// ```
/// use rayemb_drr::Phantom;
/// use rayemb_geom::{CArmPose, Camera, Detector};
/// use rayemb_physics::{Beam, Decomposition, MaterialCt, line_integrals};
/// let phantom = Phantom::builder().dims([32, 32, 32]).build()?;
/// let ct = MaterialCt::new(phantom.hu(), Decomposition::default())?;
/// let camera = Camera::new(Detector::square(16, 300.0, 1020.0)?, CArmPose::ap(850.0, ct.center()).world_to_camera());
/// let li = line_integrals(&ct, &[], &camera, &Beam::default().spectrum()?, 0.6)?;
/// assert!(li.max() > 1.0 && li.min() >= 0.0);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn line_integrals(
    ct: &MaterialCt,
    tools: &[Tool],
    camera: &Camera,
    spectrum: &Spectrum,
    scintillator_mm: f64,
) -> Result<Image, PhysicsError> {
    check_range("scintillator thickness (mm)", scintillator_mm, 1e-3, 10.0)?;
    let (materials, channels) = all_channels(ct, tools, camera)?;
    let detected = DetectedSpectrum::new(spectrum, scintillator_mm, &materials)?;
    let open = detected.open();
    let d = camera.detector();
    let mut out = vec![0f32; d.num_pixels()];
    out.par_chunks_mut(d.width().max(1)).enumerate().for_each(|(r, row)| {
        let mut a = vec![0f32; channels.len()];
        for (c, o) in row.iter_mut().enumerate() {
            for (a, ch) in a.iter_mut().zip(&channels) {
                *a = ch.data()[r * d.width() + c];
            }
            *o = (open / detected.moments(&a).0).ln() as f32;
        }
    });
    Ok(Image::new(d.height(), d.width(), out)?)
}

/// The areal-density channels of the CT's materials, then of the tools' other materials.
fn all_channels(ct: &MaterialCt, tools: &[Tool], camera: &Camera) -> Result<(Vec<Material>, Vec<Image>), PhysicsError> {
    let mut materials = ct.materials().to_vec();
    let mut channels = ct.render(camera)?;
    let mut tool_materials: Vec<Material> = Vec::new();
    for t in tools {
        if !tool_materials.contains(&t.material) {
            tool_materials.push(t.material);
        }
    }
    if !tool_materials.is_empty() {
        channels.extend(render_tools(tools, &tool_materials, camera)?);
        materials.extend(tool_materials);
    }
    Ok((materials, channels))
}

fn check_config(c: &PhysicsConfig) -> Result<(), PhysicsError> {
    check_range("kVp", c.beam.kvp, 30.0, 140.0)?;
    if let Some(s) = &c.scatter {
        check_range("scatter-to-primary ratio", s.scatter_to_primary, 0.0, 20.0)?;
        check_range("scatter kernel sigma (mm)", s.kernel_sigma_mm, 0.1, 1000.0)?;
        if let Some(g) = &s.grid {
            check_range("grid primary transmission", g.primary_transmission, 1e-3, 1.0)?;
            check_range("grid scatter transmission", g.scatter_transmission, 0.0, 1.0)?;
        }
    }
    check_range("target quanta per pixel", c.exposure.target_quanta, 1e-3, 1e9)?;
    check_range("electronic noise", c.exposure.electronic_noise, 0.0, 1e6)?;
    let d = &c.detector;
    check_range("scintillator thickness (mm)", d.scintillator_mm, 1e-3, 10.0)?;
    check_range("detector blur (px)", d.blur_px, 0.0, 100.0)?;
    if let Some(s) = d.saturation {
        check_range("saturation (x target)", s, 1.0, 1e6)?;
    }
    check_range("bits", d.bits as f64, 8.0, 16.0)?;
    check_range("heel effect", d.heel, -0.9, 0.9)?;
    check_range("vignetting", d.vignetting, 0.0, 0.95)?;
    if let FieldShape::Circle { radius_fraction } = c.field {
        check_range("field circle radius fraction", radius_fraction, 0.05, 1.5)?;
    }
    if let Some(col) = &c.collimator {
        for b in col.blades {
            check_range("collimator blade", b, 0.0, 0.45)?;
        }
        check_range("collimator leakage", col.leakage, 0.0, 1.0)?;
    }
    if let Display::Processed { window_percentiles: [lo, hi], edge_enhancement, edge_sigma_px, gamma, .. } = c.display {
        check_range("window percentiles", lo, 0.0, 100.0)?;
        check_range("window percentiles", hi, lo + 1e-3, 100.0)?;
        check_range("edge enhancement", edge_enhancement, 0.0, 10.0)?;
        check_range("edge sigma (px)", edge_sigma_px, 0.0, 200.0)?;
        check_range("display gamma", gamma, 0.1, 10.0)?;
    }
    Ok(())
}

/// Simulates the X-ray `camera` takes of `ct` under `config`; `seed` draws the noise (the same
/// seed gives the same image on any number of threads).
///
/// Errors: parameters out of range (each named), a source inside the CT, and a view whose
/// exposure-control region sees no photons (all collimated).
///
/// See [`PhysicsConfig`] for an example.
pub fn simulate(
    ct: &MaterialCt,
    camera: &Camera,
    config: &PhysicsConfig,
    seed: u64,
) -> Result<SimulatedXray, PhysicsError> {
    check_config(config)?;
    let det = camera.detector();
    let (h, w) = (det.height(), det.width());
    let n = h * w;
    let (materials, channels) = all_channels(ct, &config.tools, camera)?;
    let spectrum = config.beam.spectrum()?;
    let detected = DetectedSpectrum::new(&spectrum, config.detector.scintillator_mm, &materials)?;
    let open = detected.open();

    // Geometry, heel and collimation: the primary's per-pixel gain (photons per pixel per mAs).
    let [du, dv] = det.pixel_spacing();
    let gain_at = |r: usize, c: usize| -> f64 {
        let p = camera.detector_point_camera(c as f64 + 0.5, r as f64 + 0.5);
        let len = p.coords.norm();
        let cos = det.sdd() / len;
        let t = 2.0 * (r as f64 + 0.5) / h as f64 - 1.0;
        du * dv * (1000.0 / len).powi(2) * cos * (1.0 + config.detector.heel * t).max(0.0)
    };
    let field_rect = match &config.collimator {
        None => [0, h, 0, w],
        Some(c) => {
            let [t, b, l, r] = c.blades;
            [
                (t * h as f64).round() as usize,
                h - (b * h as f64).round() as usize,
                (l * w as f64).round() as usize,
                w - (r * w as f64).round() as usize,
            ]
        }
    };
    let leakage = config.collimator.map_or(1.0, |c| c.leakage);
    let in_rect =
        |r: usize, c: usize| r >= field_rect[0] && r < field_rect[1] && c >= field_rect[2] && c < field_rect[3];
    let field_circle = match config.field {
        FieldShape::Rectangle => None,
        FieldShape::Circle { radius_fraction } => {
            Some(Circle { u: w as f64 / 2.0, v: h as f64 / 2.0, radius: radius_fraction * h.min(w) as f64 / 2.0 })
        }
    };
    let circle_weights = match field_circle {
        None => None,
        Some(c) => Some(FieldOfView::default().with_circle(Some(c)).weights(h, w)?),
    };

    let mut primary = vec![0f64; n];
    let mut primary_var = vec![0f64; n];
    let mut open_field = vec![0f64; n];
    primary
        .par_chunks_mut(w)
        .zip(primary_var.par_chunks_mut(w))
        .zip(open_field.par_chunks_mut(w))
        .enumerate()
        .for_each(|(r, ((p, v), o))| {
            let mut a = vec![0f32; channels.len()];
            for c in 0..w {
                for (a, ch) in a.iter_mut().zip(&channels) {
                    *a = ch.data()[r * w + c];
                }
                let g = gain_at(r, c) * if in_rect(r, c) { 1.0 } else { leakage };
                let (m1, m2) = detected.moments(&a);
                p[c] = m1 * g;
                v[c] = m2 * g;
                o[c] = open * g;
            }
        });

    // Scatter: source P * tau, Gaussian kernel, scaled to the ratio behind the body.
    let mut scatter = vec![0f64; n];
    let mut spr_measured = 0.0;
    let (mut tp, mut ts) = (1.0, 1.0);
    if let Some(s) = &config.scatter {
        let tau: Vec<f64> = primary
            .iter()
            .zip(&open_field)
            .map(|(p, o)| if *p > 0.0 && *o > 0.0 { (o / p).ln().clamp(0.0, 20.0) } else { 0.0 })
            .collect();
        let source: Vec<f64> = primary.iter().zip(&tau).map(|(p, t)| p * t).collect();
        let sigma_px = s.kernel_sigma_mm / du.min(dv);
        let spread = smooth(&source, h, w, sigma_px);
        let body: Vec<bool> = (0..n).map(|i| tau[i] > 0.05 && in_rect(i / w, i % w)).collect();
        let (sp, ss) = (0..n).filter(|i| body[*i]).fold((0.0, 0.0), |(a, b), i| (a + primary[i], b + spread[i]));
        if ss > 0.0 {
            let alpha = s.scatter_to_primary * sp / ss;
            scatter.iter_mut().zip(&spread).for_each(|(o, v)| *o = alpha * v);
        }
        if let Some(g) = &s.grid {
            tp = g.primary_transmission;
            ts = g.scatter_transmission;
        }
        if sp > 0.0 {
            let sc: f64 = (0..n).filter(|i| body[*i]).map(|i| scatter[i]).sum();
            spr_measured = sc * ts / (sp * tp);
        }
    }

    // Vignetting and the intensifier's circle: a gain after detection.
    let radius = field_circle.map_or(0.5 * ((h * h + w * w) as f64).sqrt(), |c| c.radius);
    let optical: Vec<f64> = (0..n)
        .map(|i| {
            let (r, c) = ((i / w) as f64 + 0.5 - h as f64 / 2.0, (i % w) as f64 + 0.5 - w as f64 / 2.0);
            let rr = (r * r + c * c) / (radius * radius);
            let inside = circle_weights.as_ref().map_or(1.0, |cw| cw.data()[i] as f64);
            (1.0 - config.detector.vignetting * rr).max(0.0) * inside
        })
        .collect();

    // Exposure control: the central disc of a quarter of the smaller side, inside the field.
    let aec_r = 0.25 * h.min(w) as f64;
    let (mut sum, mut count) = (0.0, 0usize);
    for i in 0..n {
        let (r, c) = (i / w, i % w);
        let (dr, dc) = (r as f64 + 0.5 - h as f64 / 2.0, c as f64 + 0.5 - w as f64 / 2.0);
        if dr * dr + dc * dc <= aec_r * aec_r && in_rect(r, c) && optical[i] > 0.5 {
            sum += (primary[i] * tp + scatter[i] * ts) * optical[i];
            count += 1;
        }
    }
    if count == 0 || sum <= 0.0 {
        return Err(PhysicsError::InvalidParameter {
            what: "exposure control",
            reason: "its central region receives no photons".into(),
        });
    }
    let mas = config.exposure.target_quanta / (sum / count as f64);

    // Expected signal and its variance (photon equivalents), then the noise.
    let mut signal = vec![0f32; n];
    let sigma_e = config.exposure.electronic_noise;
    signal.par_chunks_mut(w).enumerate().for_each(|(r, row)| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(r as u64);
        let electronic = Normal::new(0.0, sigma_e.max(1e-30)).ok();
        for (c, out) in row.iter_mut().enumerate() {
            let i = r * w + c;
            let g = optical[i];
            let mean = mas * (primary[i] * tp + scatter[i] * ts) * g;
            // Scattered photons have about the open beam's mean energy: weight 1.
            let var = mas * (primary_var[i] * tp + scatter[i] * ts) * g * g;
            let mut v = mean;
            if config.exposure.noise {
                if mean > 0.0 && var > 0.0 {
                    // A Poisson count of photons of the effective energy var / mean: the compound
                    // Poisson's mean and variance, with the Poisson's skew at low counts.
                    let scale = var / mean;
                    let lambda = mean / scale;
                    v = match Poisson::new(lambda) {
                        Ok(p) => scale * p.sample(&mut rng),
                        Err(_) => mean,
                    };
                }
                if sigma_e > 0.0
                    && let Some(e) = &electronic
                {
                    v += e.sample(&mut rng);
                }
            }
            *out = v as f32;
        }
    });
    let mut signal = gaussian_blur(&signal, h, w, config.detector.blur_px as f32);

    // Full scale, saturation and bit depth.
    let levels = ((1u64 << config.detector.bits) - 1) as f64;
    let full_scale = match config.detector.saturation {
        Some(s) => s * config.exposure.target_quanta,
        None => signal.iter().copied().fold(0.0f32, f32::max).max(1e-6) as f64,
    };
    let field_pixels: Vec<usize> = (0..n).filter(|i| in_rect(i / w, i % w) && optical[*i] > 0.0).collect();
    let saturated = field_pixels.iter().filter(|i| signal[**i] as f64 >= full_scale).count();
    for v in signal.iter_mut() {
        *v = ((*v as f64).clamp(0.0, full_scale) / full_scale * levels).round() as f32;
    }

    let image = match config.display {
        Display::Raw => signal,
        Display::Processed { window_percentiles, edge_enhancement, edge_sigma_px, gamma, invert } => process(
            &signal,
            h,
            w,
            levels,
            &field_pixels,
            window_percentiles,
            edge_enhancement,
            edge_sigma_px,
            gamma,
            invert,
        ),
    };
    let mut image = image;
    // Outside an intensifier's circle the image is black whatever the processing.
    if let Some(cw) = &circle_weights {
        image.iter_mut().zip(cw.data()).for_each(|(v, w)| {
            if *w < 0.5 {
                *v = 0.0
            }
        });
    }
    let mask = if config.collimator.is_some() {
        let m: Vec<f32> = (0..n).map(|i| if in_rect(i / w, i % w) { 1.0 } else { 0.0 }).collect();
        Some(Image::new(h, w, m)?)
    } else {
        None
    };
    let field_of_view = FieldOfView::default().with_circle(field_circle).with_mask(mask);
    let record = SimulationRecord {
        config: config.clone(),
        mean_energy_kev: spectrum.mean_energy(),
        hvl_al_mm: spectrum.half_value_layer(Material::Aluminium)?,
        exposure_mas: mas,
        scatter_to_primary_measured: spr_measured,
        saturated_fraction: saturated as f64 / field_pixels.len().max(1) as f64,
        full_scale,
        field_circle,
        field_rect,
    };
    let expected = |v: &[f64], t: f64| -> Result<Image, PhysicsError> {
        let data = v.iter().zip(&optical).map(|(x, g)| (mas * x * t * g) as f32).collect();
        Ok(Image::new(h, w, data)?)
    };
    Ok(SimulatedXray {
        image: Image::new(h, w, image)?,
        field_of_view,
        primary: expected(&primary, tp)?,
        scatter: expected(&scatter, ts)?,
        record,
    })
}

/// A smooth field blurred by a wide Gaussian, computed on a grid coarse enough that the kernel
/// spans a few cells, then bilinearly brought back.
fn smooth(v: &[f64], h: usize, w: usize, sigma_px: f64) -> Vec<f64> {
    let f = ((sigma_px / 4.0).floor() as usize).clamp(1, h.min(w).max(1));
    let (hc, wc) = (h.div_ceil(f), w.div_ceil(f));
    let mut coarse = vec![0f32; hc * wc];
    let mut cnt = vec![0f32; hc * wc];
    for (i, x) in v.iter().enumerate() {
        let j = (i / w / f) * wc + (i % w) / f;
        coarse[j] += *x as f32;
        cnt[j] += 1.0;
    }
    coarse.iter_mut().zip(&cnt).for_each(|(c, n)| *c /= n.max(1.0));
    let blurred = gaussian_blur(&coarse, hc, wc, (sigma_px / f as f64) as f32);
    (0..h * w)
        .map(|i| {
            let (y, x) = (((i / w) as f64 + 0.5) / f as f64 - 0.5, ((i % w) as f64 + 0.5) / f as f64 - 0.5);
            let (y0, x0) = (y.floor().clamp(0.0, (hc - 1) as f64), x.floor().clamp(0.0, (wc - 1) as f64));
            let (y1, x1) = ((y0 as usize + 1).min(hc - 1), (x0 as usize + 1).min(wc - 1));
            let (fy, fx) = ((y - y0).clamp(0.0, 1.0), (x - x0).clamp(0.0, 1.0));
            let (y0, x0) = (y0 as usize, x0 as usize);
            let at = |y: usize, x: usize| blurred[y * wc + x] as f64;
            (1.0 - fy) * ((1.0 - fx) * at(y0, x0) + fx * at(y0, x1)) + fy * ((1.0 - fx) * at(y1, x0) + fx * at(y1, x1))
        })
        .collect()
}

/// Log conversion, windowing, unsharp masking, gamma and inversion, back to `levels`.
#[allow(clippy::too_many_arguments)]
fn process(
    counts: &[f32],
    h: usize,
    w: usize,
    levels: f64,
    field: &[usize],
    [plo, phi]: [f64; 2],
    edge: f64,
    edge_sigma: f64,
    gamma: f64,
    invert: bool,
) -> Vec<f32> {
    let log: Vec<f32> = counts.iter().map(|c| (((levels + 1.0) / (*c as f64 + 1.0)).ln()) as f32).collect();
    let mut inside: Vec<f32> = field.iter().map(|i| log[*i]).collect();
    inside.sort_by(f32::total_cmp);
    let pick = |p: f64| -> f32 {
        if inside.is_empty() {
            return 0.0;
        }
        inside[((p / 100.0) * (inside.len() - 1) as f64).round() as usize]
    };
    let (lo, hi) = (pick(plo), pick(phi));
    let span = (hi - lo).max(1e-6);
    let y: Vec<f32> = log.iter().map(|v| ((v - lo) / span).clamp(0.0, 1.0)).collect();
    let y = if edge > 0.0 && edge_sigma > 0.0 {
        let blurred = gaussian_blur(&y, h, w, edge_sigma as f32);
        y.iter().zip(&blurred).map(|(a, b)| (a + edge as f32 * (a - b)).clamp(0.0, 1.0)).collect()
    } else {
        y
    };
    y.iter()
        .map(|v| {
            let g = v.powf(gamma as f32);
            let g = if invert { 1.0 - g } else { g };
            (g as f64 * levels).round() as f32
        })
        .collect()
}
