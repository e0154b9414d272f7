//! The main job on the embedded default: renders DRRs of the built-in phantom at a few C-arm
//! views with both renderers and writes PNGs.
//!
//! ```text
//! cargo run --release --example quickstart            # writes out/quickstart/*.png
//! cargo run --release --example quickstart -- --ct data/cxr.nii.gz --out out/ct
//! ```
//! Prints one JSON line per DRR and a summary line last.

use std::path::PathBuf;
use std::time::Instant;

use clap::Parser;
use rayemb::drr::{HuConversion, Phantom, PngOptions, Renderer, Siddon, Trilinear, Volume, Window};
use rayemb::geom::{CArmPose, Camera, Detector};

/// Render DRRs of the phantom (or of a CT) and save them as PNGs.
#[derive(Parser)]
struct Args {
    /// Output directory.
    #[arg(long, default_value = "out/quickstart")]
    out: PathBuf,
    /// Render this CT (NIfTI, HU) instead of the phantom.
    #[arg(long)]
    ct: Option<PathBuf>,
    /// Phantom seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Detector size in pixels (square, 300 mm field of view, 1020 mm source-to-detector).
    #[arg(long, default_value_t = 256)]
    size: usize,
}

fn main() -> Result<(), rayemb_dev::DevError> {
    let args = Args::parse();
    let t0 = Instant::now();
    let (name, mu): (String, Volume<f32>) = match &args.ct {
        Some(path) => (path.display().to_string(), HuConversion::physical().apply(&Volume::from_nifti(path)?)?),
        None => (format!("phantom seed {}", args.seed), Phantom::builder().seed(args.seed).build()?.attenuation()?),
    };
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    std::fs::create_dir_all(&args.out)?;
    let detector = Detector::square(args.size, 300.0, 1020.0)?;
    let iso = mu.center();
    let views = [
        ("ap", CArmPose::ap(850.0, iso)),
        ("lao30", CArmPose::new(30f64.to_radians(), 0.0, 0.0, 850.0, iso)),
        ("rao45_cra20", CArmPose::new(-45f64.to_radians(), 20f64.to_radians(), 0.0, 850.0, iso)),
        ("lateral", CArmPose::new(90f64.to_radians(), 0.0, 0.0, 850.0, iso)),
    ];
    let png = PngOptions::default().with_window(Window::Percentile { lo: 1.0, hi: 99.5 }).with_invert(true);
    let mut total_ms = 0.0;
    for (view_name, view) in views {
        let camera = Camera::new(detector, view.world_to_camera());
        for (renderer_name, drr) in [
            ("siddon", {
                let t = Instant::now();
                let img = Siddon::default().render(&mu, &camera)?;
                (img, t.elapsed().as_secs_f64() * 1e3)
            }),
            ("trilinear", {
                let t = Instant::now();
                let img = Trilinear::default().render(&mu, &camera)?;
                (img, t.elapsed().as_secs_f64() * 1e3)
            }),
        ] {
            let (img, ms) = drr;
            total_ms += ms;
            let path = args.out.join(format!("{view_name}_{renderer_name}.png"));
            img.save_png(&path, &png)?;
            println!(
                "{}",
                serde_json::json!({"view": view_name, "renderer": renderer_name, "ms": ms,
                                   "max_optical_depth": img.max(), "png": path.display().to_string()})
            );
        }
    }
    println!(
        "{}",
        serde_json::json!({"volume": name, "dims": mu.dims(), "load_ms": load_ms, "drrs": 8,
                           "render_ms_total": total_ms, "out": args.out.display().to_string()})
    );
    Ok(())
}
