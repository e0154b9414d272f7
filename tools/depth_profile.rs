//! Where the refinement's objective peaks in depth: the similarity of each view of a benchmark at
//! its true pose moved along the ray through the CT's centre (-6 to +6 mm in 0.75 mm steps), at
//! the resolution of `RefineConfig::precise`'s last level (the X-ray binned 2 x 2, the volume
//! 2 x 2 x 1, 1.25 mm steps) and at the full one (the X-ray as it is, the full volume, 0.625 mm).
//! A registration's remaining error is almost all depth; this shows how much of it the
//! objective itself puts there.
//!
//! ```text
//! cargo run --release --example depth_profile -- ../shared/eval-vhf ../shared/data/vhf.nii.gz --cases 12
//! cargo run --release --example depth_profile -- ../shared/eval-vhf ../shared/data/vhf.nii.gz --cases 12 --ungamma --true-multiplier
//! ```
//! Prints one JSON line per view `{"case", "levels": [{"binning", "scores": [[d_mm, similarity]],
//! "argmax_mm", "peak_mm"}]}` (`peak_mm`: the vertex of a parabola fitted to the 9 central
//! samples; positive is farther from the source) and a summary last
//! `{"cases", "mean_abs_peak_mm": [per level], "max_abs_peak_mm": [..]}`.
//!
//! `--ungamma` and `--true-multiplier` are diagnostics that read the benchmark's render record,
//! which a real X-ray does not have: the first undoes each view's gamma (`x^(1/gamma)`, the
//! gamma was applied after min-max scaling), the second renders with each view's own bone
//! multiplier instead of the registration's 2.

use std::path::PathBuf;

use clap::Parser;
use rayemb::drr::{HuConversion, Volume};
use rayemb::geom::RigidTransform;
use rayemb::refine::{Level, RefineConfig, Refiner};
use rayemb_dev::eval_dev::EvalDev;

/// The similarity along depth around each view's true pose.
#[derive(Parser)]
struct Args {
    /// A dataset directory (landmarks.json and caseNNN/).
    dataset: PathBuf,
    /// The CT the views were rendered from (NIfTI, HU).
    ct: PathBuf,
    /// Only the first N cases.
    #[arg(long)]
    cases: Option<usize>,
    /// Undo each view's recorded gamma first (diagnostic).
    #[arg(long)]
    ungamma: bool,
    /// Render with each view's recorded bone multiplier (diagnostic).
    #[arg(long)]
    true_multiplier: bool,
    /// Straighten the X-ray's intensities first by the response curve (`ResponseCurve`) fitted
    /// to a DRR at the true pose moved this far along the ray (mm), as a refinement level with
    /// intensity matching does at the pose it starts from.
    #[arg(long)]
    match_intensity_at: Option<f64>,
}

/// Samples each side of the true depth, and their spacing (mm).
const HALF_SAMPLES: i32 = 8;
const SPACING_MM: f64 = 0.75;

fn main() -> Result<(), rayemb_dev::DevError> {
    let args = Args::parse();
    let set = EvalDev::open(&args.dataset)?;
    let ct = Volume::from_nifti(&args.ct)?;
    let levels = [Level::new(2, [2, 2, 1], 1.25, 1)?, Level::new(1, [1, 1, 1], 0.625, 1)?];
    let refiners_for = |multiplier: f32| -> Result<Vec<Refiner>, rayemb_dev::DevError> {
        let density = HuConversion::diffdrr().with_bone_multiplier(multiplier).apply(&ct)?;
        // One iteration: the refinement's score at the pose it starts from.
        Ok(levels
            .iter()
            .map(|l| Refiner::new(&density, RefineConfig::precise().with_levels(vec![*l])))
            .collect::<Result<_, _>>()?)
    };
    let default_refiners = refiners_for(2.0)?;
    let density2 = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(&ct)?;
    let center = ct.center();
    let n = args.cases.map_or(set.len(), |c| c.min(set.len()));
    let mut peaks: Vec<Vec<f64>> = vec![Vec::new(); levels.len()];
    for i in 0..n {
        let mut case = set.load(i)?;
        if args.ungamma {
            let g = 1.0 / case.meta.render.gamma as f32;
            case.image.data_mut().iter_mut().for_each(|v| *v = v.max(0.0).powf(g));
        }
        let own;
        let refiners = if args.true_multiplier {
            own = refiners_for(case.meta.render.bone_attenuation_multiplier as f32)?;
            &own
        } else {
            &default_refiners
        };
        let truth = *case.camera.world_to_camera();
        let ray = truth.apply(&center).coords.normalize();
        if let Some(d) = args.match_intensity_at {
            use rayemb::drr::Renderer;
            let pose = truth.then(&RigidTransform::new(Default::default(), ray * d));
            let drr = rayemb::drr::Siddon::default().render(&density2, &case.camera.with_pose(pose))?;
            let curve = rayemb::refine::ResponseCurve::fit(case.image.data(), drr.data(), None)?;
            case.image.data_mut().iter_mut().for_each(|v| *v = curve.apply(*v));
        }
        let mut out = Vec::new();
        for ((level, refiner), found) in levels.iter().zip(refiners).zip(&mut peaks) {
            let mut scores = Vec::new();
            for k in -HALF_SAMPLES..=HALF_SAMPLES {
                let d = f64::from(k) * SPACING_MM;
                let pose = truth.then(&RigidTransform::new(Default::default(), ray * d));
                scores.push((d, refiner.refine(&case.image, &case.camera.with_pose(pose))?.similarity));
            }
            let argmax = scores.iter().max_by(|a, b| a.1.total_cmp(&b.1)).map_or(f64::NAN, |s| s.0);
            let central = &scores[(HALF_SAMPLES - 4) as usize..=(HALF_SAMPLES + 4) as usize];
            let peak = parabola_vertex(central);
            found.push(peak.abs());
            out.push(serde_json::json!({
                "binning": level.image_binning, "scores": scores, "argmax_mm": argmax, "peak_mm": peak,
            }));
        }
        println!("{}", serde_json::json!({"case": case.name, "levels": out}));
    }
    let mean: Vec<f64> = peaks.iter().map(|p| p.iter().sum::<f64>() / p.len().max(1) as f64).collect();
    let max: Vec<f64> = peaks.iter().map(|p| p.iter().copied().fold(0.0, f64::max)).collect();
    println!(
        "{}",
        serde_json::json!({"cases": n, "mean_abs_peak_mm": mean, "max_abs_peak_mm": max,
                           "ungamma": args.ungamma, "true_multiplier": args.true_multiplier})
    );
    Ok(())
}

/// The vertex of the least-squares parabola through `(x, y)` samples (NaN when it opens upwards
/// or is degenerate).
fn parabola_vertex(samples: &[(f64, f64)]) -> f64 {
    let m = nalgebra::DMatrix::from_fn(samples.len(), 3, |r, c| samples[r].0.powi(2 - c as i32));
    let y = nalgebra::DVector::from_iterator(samples.len(), samples.iter().map(|s| s.1));
    match m.svd(true, true).solve(&y, 1e-12) {
        Ok(abc) if abc[0] < 0.0 => -abc[1] / (2.0 * abc[0]),
        _ => f64::NAN,
    }
}
