//! `rayemb render`: a DRR, or with `--physics` an X-ray as a C-arm makes it.

use std::path::PathBuf;

use rayemb::drr::{HuConversion, Mask, Renderer, Siddon, Volume};
use rayemb::geom::{CArmPose, Camera, Detector};
use rayemb::image::{PngOptions, Window, write_atomically};
use rayemb::physics::{Decomposition, MaterialCt, PhysicsConfig, PhysicsRandomizer, Scatter, simulate};

use crate::{CliError, RenderArgs, input, rows};

/// The physical simulator's options of `rayemb render`.
#[derive(clap::Args)]
pub(crate) struct PhysicsArgs {
    /// Simulate the X-ray physically (`rayemb::physics`): materials, a tungsten spectrum, scatter,
    /// exposure control and noise, the detector and display processing, with the defaults of
    /// `PhysicsConfig` unless changed below.
    #[arg(long)]
    physics: bool,
    /// A `PhysicsConfig` as JSON (implies --physics).
    #[arg(long)]
    physics_config: Option<PathBuf>,
    /// Draw every effect at random (`PhysicsRandomizer`'s ranges) with this seed (implies
    /// --physics); tools go into bone voxels (HU >= 250).
    #[arg(long)]
    randomize: Option<u64>,
    /// Tube voltage (kV).
    #[arg(long)]
    kvp: Option<f64>,
    /// Scatter-to-primary ratio behind the body, before the grid (0: no scatter).
    #[arg(long)]
    spr: Option<f64>,
    /// Detected photons per pixel at exposure control.
    #[arg(long)]
    dose: Option<f64>,
    /// Continue the body this far (mm) beyond the CT's ends along its long axis.
    #[arg(long, default_value_t = 0.0)]
    body_extension: f64,
    /// Seed of the noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write what was simulated and measured (`SimulationRecord`) to this JSON file.
    #[arg(long)]
    record: Option<PathBuf>,
}

impl PhysicsArgs {
    fn wanted(&self) -> bool {
        self.physics || self.physics_config.is_some() || self.randomize.is_some()
    }

    fn config(&self, ct: &Volume<f32>, width: usize) -> Result<PhysicsConfig, CliError> {
        let mut config = match (&self.physics_config, self.randomize) {
            (Some(path), _) => {
                let text =
                    std::fs::read_to_string(path).map_err(input(format!("--physics-config {}", path.display())))?;
                serde_json::from_str(&text).map_err(input(format!("--physics-config {}", path.display())))?
            }
            (None, Some(seed)) => {
                let bone = Mask::from_hu_threshold(ct, 250.0);
                let anchors = if bone.count() > 0 {
                    bone.sample_points(64, seed).map_err(input("bone anchors"))?
                } else {
                    vec![ct.center()]
                };
                PhysicsRandomizer::default().sample(&anchors, width, seed).map_err(input("--randomize"))?
            }
            (None, None) => PhysicsConfig::default(),
        };
        if let Some(kvp) = self.kvp {
            config.beam.kvp = kvp;
        }
        if let Some(spr) = self.spr {
            config.scatter =
                (spr > 0.0).then(|| Scatter { scatter_to_primary: spr, ..config.scatter.unwrap_or_default() });
        }
        if let Some(dose) = self.dose {
            config.exposure.target_quanta = dose;
        }
        Ok(config)
    }
}

pub(crate) fn render(args: RenderArgs) -> Result<(), CliError> {
    let ct = Volume::open(&args.ct).map_err(input(format!("CT {}", args.ct.display())))?;
    let [lao, cra, inplane, sid] = args.view;
    let view = CArmPose::new(lao.to_radians(), cra.to_radians(), inplane.to_radians(), sid, ct.center());
    view.validate().map_err(input("--view"))?;
    let detector = Detector::square(args.size, args.field, args.sdd).map_err(input("detector"))?;
    let camera = Camera::new(detector, view.world_to_camera());
    let mut out = serde_json::json!({"out": args.out, "world_to_camera": rows(&view.world_to_camera()), "height": args.size, "width": args.size});
    if args.physics.wanted() {
        let config = args.physics.config(&ct, args.size)?;
        let mut materials = MaterialCt::new(&ct, Decomposition::default()).map_err(input("CT"))?;
        if args.physics.body_extension > 0.0 {
            materials =
                materials.with_body_extension(args.physics.body_extension, 3).map_err(input("--body-extension"))?;
        }
        let xray = simulate(&materials, &camera, &config, args.physics.seed).map_err(input("simulation"))?;
        xray.image
            .save_png(
                &args.out,
                &PngOptions::default().with_sixteen_bit(true).with_window(Window::Range { lo: 0.0, hi: 65535.0 }),
            )
            .map_err(input(args.out.display()))?;
        if let Some(path) = &args.physics.record {
            let text = serde_json::to_string_pretty(&xray.record).map_err(input("record"))?;
            write_atomically(path, "record", |tmp| {
                std::fs::write(tmp, &text)
                    .map_err(|e| rayemb::image::ImageError::Io { path: tmp.to_path_buf(), source: e })
            })
            .map_err(input(path.display()))?;
        }
        let r = &xray.record;
        out["physics"] = serde_json::json!({
            "kvp": r.config.beam.kvp, "mean_energy_kev": r.mean_energy_kev, "hvl_al_mm": r.hvl_al_mm,
            "scatter_to_primary": r.scatter_to_primary_measured, "saturated_fraction": r.saturated_fraction,
            "bits": r.config.detector.bits, "display": r.config.display, "tools": r.config.tools.len(),
        });
    } else {
        let mu = HuConversion::physical().apply(&ct).map_err(input("CT"))?;
        let drr = Siddon::default().render(&mu, &camera).map_err(input("DRR"))?;
        drr.save_png(&args.out, &PngOptions::default().with_window(Window::MinMax))
            .map_err(input(args.out.display()))?;
    }
    println!("{out}");
    Ok(())
}
