//! A benchmark in the `shared/eval-dev` format rendered again by the physical simulator
//! (`rayemb::physics`): the same CT, poses and landmarks, each view with its own physics drawn
//! by `PhysicsRandomizer` (kV, filtration, scatter and grid, dose and noise, blur, saturation,
//! bit depth, heel, intensifier or flat panel, collimation, raw or processed display, K-wires,
//! screws, plates, cables, table), the body continued beyond the CT's ends, at `--size` px.
//!
//! ```text
//! cargo run --release --example make_physics_set -- ../shared/eval-vhf ../shared/data/vhf.nii.gz \
//!     ../shared/data/vhf_bone.nii.gz --out data/physics/eval-vhf
//! ```
//! Writes `landmarks.json` and `caseNNN/{image.png, case.json}`: a 16-bit PNG of the stored
//! values, and the source's `case.json` with the geometry at the new size, the landmarks'
//! pixels scaled, `intensity` (`raw`, `line-integral` or `inverted`: how to read the image),
//! the field of view (`fov_circle`, `fov_rect`) and the whole `physics` record. Large: keep it
//! out of git (`data/` is ignored). One JSON line per view on stdout.

use std::path::PathBuf;
use std::time::Instant;

use clap::Parser;
use nalgebra::Matrix3;
use rayemb::drr::Volume;
use rayemb::geom::{Camera, Detector, RigidTransform};
use rayemb::image::{PngOptions, Window};
use rayemb::physics::{Decomposition, Display, FieldShape, MaterialCt, PhysicsRandomizer, simulate};

#[derive(Parser)]
struct Args {
    /// The benchmark to render again (eval-dev format).
    dataset: PathBuf,
    /// Its CT (NIfTI, HU).
    ct: PathBuf,
    /// A bone mask (binary 0/1 or TotalSegmentator labels) for where tools go; default HU >= 250.
    mask: Option<String>,
    /// Where to write the new set.
    #[arg(long)]
    out: PathBuf,
    /// Detector side (px).
    #[arg(long, default_value_t = 1024)]
    size: usize,
    /// Seed of the physics and the noise (view i uses seed * 1000 + i).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// How far to continue the body beyond the CT's ends (mm).
    #[arg(long, default_value_t = 150.0)]
    body_extension: f64,
    /// A `PhysicsRandomizer` as JSON (default: its defaults).
    #[arg(long)]
    randomizer: Option<PathBuf>,
    /// Only the first N views.
    #[arg(long)]
    cases: Option<usize>,
}

fn main() -> Result<(), rayemb_dev::DevError> {
    let args = Args::parse();
    let randomizer: PhysicsRandomizer = match &args.randomizer {
        Some(p) => serde_json::from_str(&std::fs::read_to_string(p)?)?,
        None => PhysicsRandomizer::default(),
    };
    let hu = Volume::from_nifti(&args.ct)?;
    let bone = rayemb_dev::bone_source(args.mask.as_deref(), if args.mask.is_none() { Some(250.0) } else { None })?
        .mask_for(&hu)?;
    let anchors = bone.sample_points(256, args.seed)?;
    let mut ct = MaterialCt::new(&hu, Decomposition::default())?;
    if args.body_extension > 0.0 {
        ct = ct.with_body_extension(args.body_extension, 3)?;
    }
    std::fs::create_dir_all(&args.out)?;
    std::fs::copy(args.dataset.join("landmarks.json"), args.out.join("landmarks.json"))?;
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&args.dataset)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("case.json").exists())
        .collect();
    dirs.sort();
    for (i, dir) in dirs.iter().enumerate().take(args.cases.unwrap_or(usize::MAX)) {
        let mut case: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("case.json"))?)?;
        let get = |v: &serde_json::Value| -> Result<Vec<Vec<f64>>, rayemb_dev::DevError> {
            Ok(serde_json::from_value(v.clone())?)
        };
        let k = get(&case["K"])?;
        let k = Matrix3::from_fn(|r, c| k[r][c]);
        let (h, w) = (case["height"].as_u64().unwrap_or(0) as usize, case["width"].as_u64().unwrap_or(0) as usize);
        let sdd = case["sdd_mm"].as_f64().unwrap_or(0.0);
        let detector = Detector::from_intrinsics(&k, h, w, sdd)?.rescaled(args.size, args.size)?;
        let w2c = get(&case["world_to_camera"])?;
        let pose = RigidTransform::from_matrix4(&nalgebra::Matrix4::from_fn(|r, c| w2c[r][c]))?;
        let camera = Camera::new(detector, pose);
        let seed = args.seed * 1000 + i as u64;
        let config = randomizer.sample(&anchors, args.size, seed)?;
        let t = Instant::now();
        let xray = simulate(&ct, &camera, &config, seed)?;
        let seconds = t.elapsed().as_secs_f64();
        let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let out = args.out.join(&name);
        std::fs::create_dir_all(&out)?;
        xray.image.save_png(
            out.join("image.png"),
            &PngOptions::default().with_sixteen_bit(true).with_window(Window::Range { lo: 0.0, hi: 65535.0 }),
        )?;
        let scale = [args.size as f64 / w as f64, args.size as f64 / h as f64];
        let px: Vec<Vec<f64>> = get(&case["landmarks_px"])?;
        let px: Vec<[f64; 2]> = px.iter().map(|p| [p[0] * scale[0], p[1] * scale[1]]).collect();
        let kk = detector.intrinsics();
        let intensity = match xray.record.config.display {
            Display::Raw => "raw",
            Display::Processed { invert: true, .. } => "inverted",
            Display::Processed { .. } => "line-integral",
        };
        let partial = case["render"]["partial_view"].as_bool().unwrap_or(false);
        case["height"] = args.size.into();
        case["width"] = args.size.into();
        case["K"] =
            serde_json::json!((0..3).map(|r| (0..3).map(|c| kk[(r, c)]).collect::<Vec<_>>()).collect::<Vec<_>>());
        case["pixel_spacing_mm"] = serde_json::json!(detector.pixel_spacing());
        case["landmarks_px"] = serde_json::json!(px);
        case["render"] = serde_json::json!({"renderer": "rayemb-physics", "partial_view": partial, "seconds_cpu_2threads": seconds, "source": dir});
        case["intensity"] = intensity.into();
        case["fov_circle"] = serde_json::json!(xray.record.field_circle.map(|c| [c.u, c.v, c.radius]));
        case["fov_rect"] = serde_json::json!(xray.record.config.collimator.map(|_| xray.record.field_rect));
        case["physics"] = serde_json::to_value(&xray.record)?;
        std::fs::write(out.join("case.json"), serde_json::to_string_pretty(&case)?)?;
        let r = &xray.record;
        println!(
            "{}",
            serde_json::json!({
                "case": name, "seconds": seconds, "kvp": r.config.beam.kvp, "spr": r.scatter_to_primary_measured,
                "quanta": r.config.exposure.target_quanta, "saturated": r.saturated_fraction, "bits": r.config.detector.bits,
                "intensity": intensity, "intensifier": matches!(r.config.field, FieldShape::Circle { .. }),
                "collimated": r.config.collimator.is_some(), "tools": r.config.tools.len(),
            })
        );
    }
    Ok(())
}
