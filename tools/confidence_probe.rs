//! The tile check (`rayemb::refine::tile_alignment`) at registered poses and at the true ones,
//! computed after the fact with several tile sizes and tolerances: for each view of a benchmark
//! and its pose in a `register_eval` JSON-lines file, a DRR at the working resolution is cut into
//! tiles, and each tile with bone edges is matched to the X-ray over small shifts by gradient
//! correlation. At the right pose every tile's best shift is near zero; at a wrong pose that
//! still sits on a sharp peak of the whole-image similarity, tiles disagree. The mask is the
//! field of view times the scan's coverage of the templates' attenuation (the registration's
//! check takes the coverage from its refinement volume: a tile more or less at the scan's ends).
//!
//! ```text
//! cargo run --release --example confidence_probe -- data/physics/eval-vhf RUN.jsonl \
//!     ../shared/data/vhf.nii.gz ../shared/data/vhf_bone.nii.gz --auto-fov
//! ```
//! One JSON line per view: the run's `mtre_mm` and, at the registered pose (`found`) and the
//! true one (`truth`), for each tile side, the tiles taking part and the fraction of them aligned
//! within 1 px (`aligned1`) and 2 px (`aligned2`).

use std::io::BufRead;
use std::path::PathBuf;

use clap::Parser;
use rayemb::drr::{Renderer, Siddon, Volume};
use rayemb::embed::Weights;
use rayemb::geom::{Camera, Pose};
use rayemb::image::Image;
use rayemb::refine::{TileAlignment, tile_alignment};
use rayemb::{Registration, RegistrationConfig};
use rayemb_dev::eval_dev::EvalDev;

/// Tile-alignment signals at the poses of a register_eval run.
#[derive(Parser)]
struct Args {
    /// The benchmark (eval-dev format).
    dataset: PathBuf,
    /// register_eval's output with `pose` on each line.
    run: PathBuf,
    /// Its CT (NIfTI, HU).
    ct: PathBuf,
    /// Its bone mask.
    mask: Option<String>,
    /// Encoder weights (only for building the registration; no landmarks are found).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Find each view's field of view, as register_eval --auto-fov.
    #[arg(long)]
    auto_fov: bool,
    /// Tile sides tried (px of the working image).
    #[arg(long, value_delimiter = ',', default_value = "16,24,32")]
    tiles: Vec<usize>,
    /// Largest shift tried (px).
    #[arg(long, default_value_t = 6)]
    reach: usize,
}

fn main() -> Result<(), rayemb_dev::DevError> {
    let args = Args::parse();
    let weights_path = args.weights.clone().unwrap_or_else(|| rayemb_dev::repo_root().join("weights/cxr.safetensors"));
    let weights = Weights::load(&weights_path)?;
    let set = EvalDev::open(&args.dataset)?;
    let first = set.load(0)?;
    let ct = Volume::from_nifti(&args.ct)?;
    let bone = rayemb_dev::bone_source(args.mask.as_deref(), None)?.mask_for(&ct)?;
    let registration = Registration::new(weights, &ct, &bone, first.camera.detector(), RegistrationConfig::default())?;
    let march = rayemb::refine::MarchVolume::new(registration.attenuation())?;
    let file = std::fs::File::open(&args.run).map_err(|e| format!("{}: {e}", args.run.display()))?;
    for line in std::io::BufReader::new(file).lines() {
        let line = line.map_err(|e| e.to_string())?;
        let run: serde_json::Value = serde_json::from_str(&line)?;
        let (Some(name), Some(pose)) = (run["case"].as_str(), run.get("pose")) else { continue };
        let rows: [[f64; 4]; 4] = serde_json::from_value(pose.clone())?;
        let found = Pose::from_rows(&rows)?;
        let Some(i) = (0..set.len()).find(|&i| set.load(i).map(|c| c.name == name).unwrap_or(false)) else {
            continue;
        };
        let case = set.load(i)?;
        let mut xray = case.xray(false)?;
        if args.auto_fov {
            xray = xray.with_detected_fov()?;
        }
        let working = registration.working_xray(&xray)?;
        let at = |pose: Pose| -> Result<serde_json::Value, rayemb_dev::DevError> {
            let camera = Camera::new(working.detector, pose);
            let drr = Siddon::default().render(registration.attenuation(), &camera)?;
            let field = match &working.fov {
                Some(f) => f.clone(),
                None => Image::new(drr.height(), drr.width(), vec![1.0; drr.height() * drr.width()])?,
            };
            let mut mask = march.scan_coverage(&camera, 1.0)?;
            for (m, f) in mask.data_mut().iter_mut().zip(field.data()) {
                *m *= f;
            }
            // As the refinement does: the field alone where the scan covers under a quarter of it.
            let count = |i: &Image| i.data().iter().filter(|v| **v >= 0.5).count();
            if 4 * count(&mask) < count(&field) {
                mask = field;
            }
            let mut out = serde_json::Map::new();
            let long = drr.height().max(drr.width()) as f64;
            for &tile in &args.tiles {
                let mut row = serde_json::Map::new();
                for (name, tolerance) in [("aligned1", 1.0), ("aligned2", 2.0)] {
                    let t = TileAlignment {
                        tile: tile as f64 / long,
                        reach: args.reach as f64 / long,
                        tolerance: tolerance / long,
                        ..Default::default()
                    };
                    let a = tile_alignment(&drr, &working.image, Some(&mask), &t)?;
                    row.insert("tiles".into(), a.tiles.into());
                    row.insert(name.into(), a.fraction().into());
                }
                out.insert(tile.to_string(), row.into());
            }
            Ok(out.into())
        };
        let s = at(found)?;
        let t = at(*case.camera.world_to_camera())?;
        println!(
            "{}",
            serde_json::json!({
                "case": name, "mtre_mm": run["mtre_mm"], "check_similarity": run["check_similarity"],
                "check_drop": run["check_drop"], "hypothesis": run["hypothesis"], "warnings": run["warnings"],
                "found": s, "truth": t,
            })
        );
    }
    Ok(())
}
