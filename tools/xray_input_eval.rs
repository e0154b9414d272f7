//! The X-ray input path against the benchmark it came from: every view of an eval-dev dataset
//! registered as given (256 px line integrals) and as a C-arm would deliver it (1536 px raw
//! 16-bit counts `I = I0 exp(-x)` with photon noise and a circular collimator, written as a DICOM
//! with its geometry and intensity relationship in the tags and as a 16-bit PNG, read back from
//! disk). Issue 19's target: the C-arm versions within 0.2 mm median mTRE of the original, the
//! same GFR@10mm, in at most 1.5x the time.
//!
//! ```text
//! cargo run --release --example xray_input_eval -- ../shared/eval-dev data/cxr.nii.gz data/mask.nii.gz \
//!     --weights weights/cxr-long-stage2.safetensors
//! ```
//! One JSON line per view and input, `{"case", "input", "mtre_mm", "mtre_pnp_mm", "ms", "read_ms",
//! "input_ms", "agreement", "warnings"}`, then a summary: per input a `rayemb::eval::MethodSummary`,
//! the median time, and the differences from the original.

use std::path::PathBuf;
use std::time::Instant;

use clap::Parser;
use rayemb::drr::Volume;
use rayemb::embed::Weights;
use rayemb::eval::{MethodSummary, ViewMetrics};
use rayemb::geom::median;
use rayemb::image::{DicomXrayOptions, IntensityModel, IntensityRelationship, PngOptions, Window, XrayFile};
use rayemb::prepared::PreparedCt;
use rayemb::{Registration, RegistrationConfig, Xray};
use rayemb_dev::c_arm::{CArmStyle, simulate};
use rayemb_dev::eval_dev::EvalDev;

/// Register every view of an eval-dev dataset as given and as C-arm files.
#[derive(Parser)]
struct Args {
    /// A dataset directory in the eval-dev format.
    dataset: PathBuf,
    /// Its CT (NIfTI, HU).
    ct: PathBuf,
    /// The CT's bone mask (label map, 0/1 mask or `hu:T`).
    mask: String,
    /// Encoder weights (default: the shipped example-CT weights).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Side of the C-arm images in pixels.
    #[arg(long, default_value_t = 1536)]
    size: usize,
    /// Counts of an unattenuated pixel.
    #[arg(long, default_value_t = 30000.0)]
    photons: f32,
    /// The collimator's radius as a fraction of the side (0.71 or more: nothing collimated).
    #[arg(long, default_value_t = 0.49)]
    collimator: f64,
    /// Only the first N views.
    #[arg(long)]
    cases: Option<usize>,
    /// Seed of the registration and of the noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where the DICOM and PNG files are written (default: a directory under the system's temp).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// The inputs each view is registered from.
const INPUTS: [&str; 3] = ["original", "dicom", "png"];

fn main() -> Result<(), rayemb_dev::DevError> {
    let args = Args::parse();
    let weights_path = args.weights.clone().unwrap_or_else(|| rayemb_dev::repo_root().join("weights/cxr.safetensors"));
    let weights = Weights::load(&weights_path)?;
    let config = RegistrationConfig::default().with_seed(args.seed);
    let set = EvalDev::open(&args.dataset)?;
    let landmarks = set.landmark_points();
    let out = args.out.clone().unwrap_or_else(|| std::env::temp_dir().join("rayemb-xray-input-eval"));
    std::fs::create_dir_all(&out)?;

    let first = set.load(0)?;
    let small = *first.camera.detector();
    let large = small.rescaled(args.size, args.size)?;
    let ct = Volume::from_nifti(&args.ct)?;
    let bone = rayemb_dev::bone_source(Some(&args.mask), None)?.mask_for(&ct)?;
    let t = Instant::now();
    // One preparation serves both detectors: they share the working resolution.
    let prepared = PreparedCt::new(&weights, &ct, &bone, &small, &config)?;
    let reg_small = Registration::from_prepared(weights.clone(), prepared.clone(), &small, config.clone())?;
    let reg_large = Registration::from_prepared(weights, prepared, &large, config)?;
    eprintln!("prepared in {:.1} s", t.elapsed().as_secs_f64());

    let n = args.cases.map_or(set.len(), |c| c.min(set.len()));
    let mut metrics: [Vec<Option<ViewMetrics>>; 3] = Default::default();
    let mut times: [Vec<f64>; 3] = Default::default();
    for i in 0..n {
        let case = set.load(i)?;
        if case.camera.detector() != &small {
            return Err(format!("{}: another detector than the first view's", case.name).into());
        }
        let style = CArmStyle {
            size: args.size,
            photons: args.photons,
            collimator_radius: args.collimator,
            seed: args.seed + i as u64,
        };
        let (raw, fov) = simulate(&case.image, &style)?;
        let spacing = large.pixel_spacing();
        let dicom_path = out.join(format!("{}.dcm", case.name));
        let options = DicomXrayOptions::default()
            .with_pixel_spacing_mm([spacing[1], spacing[0]])
            .with_source_to_detector_mm(large.sdd())
            .with_intensity_relationship(IntensityRelationship::Lin, 1);
        raw.save_dicom(&dicom_path, &options)?;
        let png_path = out.join(format!("{}.png", case.name));
        raw.save_png(
            &png_path,
            &PngOptions::default().with_sixteen_bit(true).with_window(Window::Range { lo: 0.0, hi: 65535.0 }),
        )?;

        for (k, input) in INPUTS.iter().enumerate() {
            let t = Instant::now();
            let (xray, registration) = match *input {
                "original" => (Xray::new(case.image.clone()), &reg_small),
                "dicom" => {
                    let file = XrayFile::read(&dicom_path)?;
                    let model =
                        IntensityModel::from_meta(&file.meta).ok_or("the DICOM does not say its intensities")?;
                    if file.meta.pixel_spacing_mm.is_none() || file.meta.source_to_detector_mm.is_none() {
                        return Err("the DICOM lost its geometry".into());
                    }
                    (Xray::new(file.image).with_intensity(model).with_fov(fov.clone()), &reg_large)
                }
                _ => {
                    let file = XrayFile::read(&png_path)?;
                    let model = IntensityModel::Raw { air_level: None };
                    (Xray::new(file.image).with_intensity(model).with_fov(fov.clone()), &reg_large)
                }
            };
            let read_ms = t.elapsed().as_secs_f64() * 1e3;
            let t = Instant::now();
            let result = registration.register_xray(&xray);
            let ms = t.elapsed().as_secs_f64() * 1e3;
            times[k].push(ms);
            let measured = result.and_then(|r| {
                let at_end = ViewMetrics::new(&landmarks, &case.camera, &r.estimate.pose)?;
                let at_pnp = ViewMetrics::new(&landmarks, &case.camera, &r.estimate.pnp.pose)?;
                Ok((r, at_end, at_pnp))
            });
            match measured {
                Ok((r, at_end, at_pnp)) => {
                    println!(
                        "{}",
                        serde_json::json!({
                            "case": case.name, "input": input, "mtre_mm": at_end.mtre_mm,
                            "mtre_pnp_mm": at_pnp.mtre_mm, "pnp_inliers": r.estimate.pnp.num_inliers,
                            "ms": ms, "read_ms": read_ms, "input_ms": r.timings.input_ms,
                            "agreement": r.estimate.agreement,
                            "warnings": r.warnings.iter().map(|w| w.to_string()).collect::<Vec<_>>(),
                        })
                    );
                    metrics[k].push(Some(at_end));
                }
                // A view the pipeline cannot register counts as a gross failure.
                Err(e) => {
                    println!("{}", serde_json::json!({"case": case.name, "input": input, "error": e.to_string()}));
                    metrics[k].push(None);
                }
            }
        }
    }
    let mut summary = serde_json::Map::new();
    let mut base: Option<(MethodSummary, f64)> = None;
    for (k, input) in INPUTS.iter().enumerate() {
        let med = median(&times[k])?;
        let s = MethodSummary::new(&metrics[k], med)?;
        let mut entry = serde_json::to_value(s)?;
        if let Some((b, bt)) = &base {
            entry["mtre_p50_minus_original_mm"] = (s.mtre_p50 - b.mtre_p50).into();
            entry["gfr10_minus_original"] = (s.gfr10 - b.gfr10).into();
            entry["time_over_original"] = (med / bt).into();
        } else {
            base = Some((s, med));
        }
        summary.insert(input.to_string(), entry);
    }
    summary.insert("size".into(), args.size.into());
    summary.insert("photons".into(), f64::from(args.photons).into());
    summary.insert("collimator".into(), args.collimator.into());
    summary.insert("weights".into(), weights_path.display().to_string().into());
    println!("{}", serde_json::Value::Object(summary));
    Ok(())
}
