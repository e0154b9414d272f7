//! Renders anatomy-augmentation variants of a training scene (AP views, the variant's bone
//! points drawn over them) as PNGs, to see what the patient-wide encoder trains on.
//!
//! ```text
//! cargo run --release --example anatomy_preview -- --manifest weights/patient-wide.manifest.json --scene 2 --variants 6
//! ```
//! Prints one JSON line per variant: its grid, spacing, bone voxels and the render's time.

use std::path::PathBuf;
use std::time::Instant;

use clap::Parser;
use rayemb::embed::{AnatomyAugmentation, SceneManifest};
use rayemb::geom::{CArmPose, Camera, Detector};
use rayemb::image::{Image, PngOptions};

/// Preview anatomy variants.
#[derive(Parser)]
struct Args {
    /// The training manifest.
    #[arg(long)]
    manifest: PathBuf,
    /// Which of its scenes (0-based).
    #[arg(long, default_value_t = 0)]
    scene: usize,
    /// How many variants.
    #[arg(long, default_value_t = 4)]
    variants: u64,
    /// Output directory.
    #[arg(long, default_value = "out/anatomy")]
    out: PathBuf,
    /// Image side (px, 300 mm detector at 1020 mm).
    #[arg(long, default_value_t = 256)]
    size: usize,
}

fn main() -> Result<(), rayemb_dev::DevError> {
    let args = Args::parse();
    let manifest = SceneManifest::load(&args.manifest)?;
    let entry = manifest.scenes.get(args.scene).ok_or("--scene: no such scene in the manifest")?;
    let base = args.manifest.parent().unwrap_or(std::path::Path::new("."));
    let (name, scene) = entry.load(base, 1000, 0)?;
    std::fs::create_dir_all(&args.out)?;
    let det = Detector::square(args.size, 300.0, 1020.0)?;
    let a = AnatomyAugmentation::default();
    for v in 0..=args.variants {
        let t0 = Instant::now();
        // Variant 0 is the scene itself.
        let (s, _) =
            if v == 0 { (scene.clone(), None) } else { scene.augmented(&a, 300, v).map(|(s, t)| (s, Some(t)))? };
        let build_ms = t0.elapsed().as_secs_f64() * 1e3;
        let cam = Camera::new(det, CArmPose::new(0.0, 0.0, 0.0, 850.0, s.isocenter()).world_to_camera());
        let img = s.render(&cam, 1.0)?.normalized();
        let mut data = img.data().to_vec();
        for p in s.bone_points() {
            if let Some(uv) = cam.project(p) {
                let (c, r) = (uv.x.floor() as isize, uv.y.floor() as isize);
                if (0..args.size as isize).contains(&c) && (0..args.size as isize).contains(&r) {
                    data[r as usize * args.size + c as usize] = 1.5;
                }
            }
        }
        let path = args.out.join(format!("scene{}-variant{v}.png", args.scene));
        Image::new(args.size, args.size, data)?.save_png(&path, &PngOptions::default())?;
        let m = s.bone_mask();
        println!(
            "{}",
            serde_json::json!({"scene": name, "variant": v, "dims": m.dims(), "spacing_mm": m.spacing(),
                "bone_voxels": m.count(), "build_ms": build_ms, "png": path.display().to_string()})
        );
    }
    Ok(())
}
