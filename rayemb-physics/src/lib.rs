//! Physical X-ray simulation: the images a C-arm makes, for benchmarks and training that do not
//! share the DRR's contrast model.
//!
//! - [`Material`]: attenuation from the NIST tables (Hubbell and Seltzer, NIST SRD 126);
//! - [`Decomposition`] and [`MaterialCt`]: a CT in HU as air, lung, fat, soft tissue and bone,
//!   and the body beyond its scanned range;
//! - [`Spectrum`]: tungsten spectra by TASMIP (Boone and Seibert 1997), filtration;
//! - [`Tool`]: K-wires, screws, plates, cables and the table, solids the CT does not hold;
//! - [`simulate`] with a [`PhysicsConfig`]: polychromatic projection (beam hardening), an
//!   energy-integrating caesium iodide detector, scatter by kernel superposition with or without
//!   a grid, exposure control, Poisson and electronic noise, blur, saturation, bit depth, the heel
//!   effect, vignetting, an intensifier's circle or collimator blades, and display processing;
//! - [`PhysicsRandomizer`]: every effect drawn from broad ranges, seeded (domain randomisation).
//!
//! Units follow `rayemb_geom`'s crate docs: millimetres, CT world for the tools; densities in
//! g/cm³, attenuation tables in cm²/g, energies in keV. A channel of areal density is
//! `∑ density × length` in g/cm³ × mm.
//!
//! ```
//! use rayemb_drr::Phantom;
//! use rayemb_geom::{CArmPose, Camera, Detector};
//! use rayemb_physics::{Decomposition, MaterialCt, PhysicsRandomizer, simulate};
//! let phantom = Phantom::builder().dims([32, 32, 32]).build()?;
//! let ct = MaterialCt::new(phantom.hu(), Decomposition::default())?;
//! let camera = Camera::new(Detector::square(32, 300.0, 1020.0)?, CArmPose::ap(850.0, ct.center()).world_to_camera());
//! let config = PhysicsRandomizer::default().sample(&[ct.center()], 32, 11)?;
//! let xray = simulate(&ct, &camera, &config, 11)?;
//! assert_eq!(xray.image.data().len(), 32 * 32);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(missing_docs)]

mod decompose;
mod error;
mod material;
mod randomize;
mod simulate;
mod spectrum;
mod tools;

pub use decompose::{BODY_MATERIALS, Decomposition, MaterialCt};
pub use error::PhysicsError;
pub use material::Material;
pub use randomize::PhysicsRandomizer;
pub use simulate::{
    Beam, Collimator, DetectorPhysics, Display, Exposure, FieldShape, Filter, Grid, PhysicsConfig, Scatter,
    SimulatedXray, SimulationRecord, line_integrals, simulate,
};
pub use spectrum::Spectrum;
pub use tools::{Shape, Tool, render_tools};
