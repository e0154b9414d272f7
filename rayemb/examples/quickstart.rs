//! The main job on the embedded default: registers a simulated X-ray of the built-in phantom
//! with the shipped phantom weights (templates, landmarks, PnP, refinement), prints how far the
//! found C-arm pose is from the truth, and writes the X-ray and the DRRs at the found poses as
//! PNGs.
//!
//! ```text
//! cargo run --release -p rayemb --example quickstart            # writes out/quickstart/*.png
//! cargo run --release -p rayemb --example quickstart -- --ct data/cxr.nii.gz --mask data/mask.nii.gz \
//!     --weights weights/cxr.safetensors --out out/ct
//! ```
//! Prints one JSON line per stage (`prepare`, `register`) and a summary last:
//! `{"volume", "mtre_pnp_mm", "mtre_mm", "rot_err_deg", "trans_err_mm", "register_ms", ...}`, mTRE
//! over 100 bone points (mm).

use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::Parser;
use rayemb::drr::{BoneSource, HuConversion, Phantom, Renderer, Siddon, Volume};
use rayemb::embed::Weights;
use rayemb::geom::{CArmPose, Camera, Detector, Pose, mtre};
use rayemb::image::{Image, PngOptions, Window};
use rayemb::landmarks::sample_points;
use rayemb::{Registration, RegistrationConfig};

/// Register a simulated X-ray of the phantom (or of a CT) and save the images as PNGs.
#[derive(Parser)]
struct Args {
    /// Output directory.
    #[arg(long, default_value = "out/quickstart")]
    out: PathBuf,
    /// Register an X-ray of this CT (NIfTI, HU) instead of the phantom (needs --mask or
    /// --bone-hu).
    #[arg(long)]
    ct: Option<PathBuf>,
    /// The CT's bone: a TotalSegmentator label map or a binary 0/1 mask (all 0 and 1: binary),
    /// or `hu:T` for the voxels at or above T HU.
    #[arg(long)]
    mask: Option<BoneSource>,
    /// Encoder weights (default: the shipped phantom weights, or with --ct the example CT's).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Phantom seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Detector size in pixels (square, 300 mm field of view, 1020 mm source-to-detector).
    #[arg(long, default_value_t = 256)]
    size: usize,
    /// The simulated X-ray's view: LAO (+) / RAO (-), CRA (+) / CAU (-), in-plane (degrees) and
    /// source-to-isocentre distance (mm); off the template grid by default.
    #[arg(long, value_delimiter = ',', default_value = "23,-11,4,880")]
    view: Vec<f64>,
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args = Args::parse();
    // The repository's root, where the shipped weights are.
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let (name, hu, bone, default_weights) = match (&args.ct, &args.mask) {
        (Some(ct), Some(mask)) => {
            let hu = Volume::open(ct)?;
            let bone = mask.mask_for(&hu)?;
            (ct.display().to_string(), hu, bone, root.join("weights/cxr.safetensors"))
        }
        (Some(_), None) => return Err("--ct needs --mask (a mask file, or hu:250)".into()),
        (None, Some(_)) => return Err("--mask needs --ct".into()),
        (None, None) => {
            let p = Phantom::builder().seed(args.seed).build()?;
            (
                format!("phantom seed {}", args.seed),
                p.hu().clone(),
                p.bone_mask(),
                root.join("weights/phantoms.safetensors"),
            )
        }
    };
    let [lao, cra, roll, distance]: [f64; 4] = args
        .view
        .as_slice()
        .try_into()
        .map_err(|_| "--view takes four numbers: LAO, CRA, in-plane (deg), distance (mm)")?;
    let weights_path = args.weights.clone().unwrap_or(default_weights);
    let weights = Weights::load(&weights_path)?;
    let detector = Detector::square(args.size, 300.0, 1020.0)?;

    // The "X-ray": a DRR of the volume at a pose the registration is not told.
    let density = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(&hu)?;
    let truth = CArmPose::new(lao.to_radians(), cra.to_radians(), roll.to_radians(), distance, density.center())
        .world_to_camera();
    let xray = Siddon::default().render(&density, &Camera::new(detector, truth))?;

    let t0 = Instant::now();
    let registration = Registration::new(weights, &hu, &bone, &detector, RegistrationConfig::default())?;
    let prepare_ms = t0.elapsed().as_secs_f64() * 1e3;
    println!(
        "{}",
        serde_json::json!({"stage": "prepare", "templates": registration.templates().len(),
                                      "points": registration.points().len(), "ms": prepare_ms})
    );
    let result = registration.register(&xray)?;
    println!(
        "{}",
        serde_json::json!({"stage": "register", "landmarks": result.landmarks.len(),
                                      "pnp_inliers": result.estimate.pnp.num_inliers, "landmarks_ms": result.timings.landmarks_ms,
                                      "pnp_ms": result.timings.pnp_ms, "refine_ms": result.timings.refine_ms})
    );

    std::fs::create_dir_all(&args.out)?;
    let png = PngOptions::default().with_window(Window::Percentile { lo: 1.0, hi: 99.5 }).with_invert(true);
    let drr_at = |pose: Pose| -> Result<Image, rayemb::drr::DrrError> {
        Siddon::default().render(&density, &Camera::new(detector, pose))
    };
    xray.save_png(args.out.join("xray.png"), &png)?;
    drr_at(result.estimate.pnp.pose)?.save_png(args.out.join("drr_pnp.png"), &png)?;
    drr_at(result.estimate.pose)?.save_png(args.out.join("drr_registered.png"), &png)?;

    let check = sample_points(&bone, 100, 1_000_003)?;
    let (rot, trans) = result.estimate.pose.distance(&truth);
    println!(
        "{}",
        serde_json::json!({
            "volume": name, "weights": weights_path.display().to_string(),
            "mtre_pnp_mm": mtre(&check, &truth, &result.estimate.pnp.pose)?, "mtre_mm": mtre(&check, &truth, &result.estimate.pose)?,
            "rot_err_deg": rot.to_degrees(), "trans_err_mm": trans,
            "register_ms": result.timings.total_ms(), "prepare_ms": prepare_ms,
            "out": args.out.display().to_string(),
        })
    );
    Ok(())
}
