//! Correspondences from elsewhere: 2D-3D pairs from another detector (fiducial markers, a
//! landmark network, a surgeon's clicks) turned into a pose, first by the robust PnP alone,
//! then by the whole registration (PnP, refinement against the X-ray, the agreement check).
//!
//! ```text
//! cargo run --release -p rayemb --example correspondences
//! ```
//! The markers here are twelve bone points of the built-in phantom seen 1-2 px off in a
//! simulated shot, and three of them matched to the wrong pixel.

use rayemb::drr::{HuConversion, Phantom, Renderer, Siddon};
use rayemb::embed::Weights;
use rayemb::geom::{CArmPose, Camera, Detector, TemplateGrid, mtre};
use rayemb::pnp::nalgebra::{Point2, Vector2};
use rayemb::pnp::{Correspondences, Intrinsics, PnpConfig, PnpSolver};
use rayemb::{Registration, RegistrationConfig, Xray};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let phantom = Phantom::builder().build()?;
    let detector = Detector::square(256, 300.0, 1020.0)?;
    let density = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(phantom.hu())?;
    let truth = CArmPose::new(0.3, -0.2, 0.1, 880.0, density.center()).world_to_camera();
    let camera = Camera::new(detector, truth);
    let shot = Xray::new(Siddon::default().render(&density, &camera)?);

    // The markers (CT world, mm) and where the other detector found them (pixels).
    let markers = rayemb::landmarks::sample_points(&phantom.bone_mask(), 12, 7)?;
    let mut pixels: Vec<Point2<f64>> = markers
        .iter()
        .enumerate()
        .map(|(i, p)| {
            Ok(camera.project(p).ok_or("a marker behind the source")? + Vector2::new(1.5 * (i % 3) as f64 - 1.5, 1.0))
        })
        .collect::<Result<_, &str>>()?;
    pixels.swap(0, 1);
    pixels[2].x += 60.0;

    // PnP alone: EPnP inside MAGSAC++, the mismatches found as outliers.
    let correspondences = Correspondences::new(&markers, &pixels)?;
    let pnp = PnpSolver::new(PnpConfig::default())?.solve(&correspondences, &Intrinsics::from_detector(&detector))?;
    println!(
        "PnP: {} of {} inliers, mTRE {:.2} mm",
        pnp.num_inliers,
        markers.len(),
        mtre(&markers, &truth, &pnp.pose)?
    );

    // The whole registration from the same pairs: it refines the PnP pose against the X-ray.
    let weights = Weights::load(concat!(env!("CARGO_MANIFEST_DIR"), "/../weights/phantoms.safetensors"))?;
    // Few templates: the correspondences replace the landmarks, only refinement and the check
    // use the registration's CT.
    let config = RegistrationConfig::default().with_templates(TemplateGrid::default().with_steps(2, 2)).with_points(50);
    let reg = Registration::new(weights, phantom.hu(), &phantom.bone_mask(), &detector, config)?;
    let found = reg.register_correspondences(&shot, &markers, &pixels, &[1.0; 12])?;
    println!("registration: mTRE {:.2} mm, agreement {:.3}", mtre(&markers, &truth, &found.pose)?, found.agreement);
    Ok(())
}
