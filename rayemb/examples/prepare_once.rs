//! Prepare a CT once, register many X-rays: the preparation (templates rendered and embedded,
//! bone points, refinement volumes) is saved to a file, and a navigation system loads it at
//! start-up in about a second instead of preparing for most of a minute.
//!
//! ```text
//! cargo run --release -p rayemb --example prepare_once
//! ```
//! It prepares the built-in phantom for a 256 px detector, saves the preparation to
//! `out/prepare_once/phantom.rayemb`, loads it back, and registers five simulated shots at
//! different C-arm angles, printing each one's error and time.

use std::time::Instant;

use rayemb::drr::{HuConversion, Phantom, Renderer, Siddon};
use rayemb::embed::Weights;
use rayemb::geom::{CArmPose, Camera, Detector, mtre};
use rayemb::prepared::PreparedCt;
use rayemb::{Registration, RegistrationConfig, Xray};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let weights_path = concat!(env!("CARGO_MANIFEST_DIR"), "/../weights/phantoms.safetensors");
    let phantom = Phantom::builder().build()?;
    let detector = Detector::square(256, 300.0, 1020.0)?;
    let config = RegistrationConfig::default();
    let dir = std::path::Path::new("out/prepare_once");
    std::fs::create_dir_all(dir)?;
    let file = dir.join("phantom.rayemb");

    // Before surgery, once per CT (and per detector resolution and encoder).
    let t = Instant::now();
    let prepared =
        PreparedCt::new(&Weights::load(weights_path)?, phantom.hu(), &phantom.bone_mask(), &detector, &config)?;
    prepared.save(&file)?;
    println!("prepared and saved in {:.1} s: {}", t.elapsed().as_secs_f64(), file.display());

    // At start-up: the file, checked against the weights, detector and settings it was made with.
    let t = Instant::now();
    let reg = Registration::from_prepared(Weights::load(weights_path)?, PreparedCt::load(&file)?, &detector, config)?;
    println!("loaded in {:.2} s", t.elapsed().as_secs_f64());

    // Every shot: one call on the shared registration (`&self`, so threads can share it too).
    let density = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(phantom.hu())?;
    for (lao_deg, cra_deg) in [(0.0, 0.0), (20.0, -10.0), (-30.0, 15.0), (40.0, 5.0), (-15.0, -20.0)] {
        let truth = CArmPose::new(f64::to_radians(lao_deg), f64::to_radians(cra_deg), 0.0, 880.0, density.center())
            .world_to_camera();
        let shot = Xray::new(Siddon::default().render(&density, &Camera::new(detector, truth))?);
        let t = Instant::now();
        let result = reg.register_xray(&shot)?;
        println!(
            "LAO {lao_deg:>5.1}, CRA {cra_deg:>5.1}: mTRE {:.2} mm in {:.2} s",
            mtre(reg.points(), &truth, &result.estimate.pose)?,
            t.elapsed().as_secs_f64()
        );
    }
    Ok(())
}
