//! `rayemb evaluate`: every method on every view of a registration benchmark (the eval-dev
//! format, [`rayemb::benchmark`]), as JSON lines and the paper's Tables 1-2.

use std::path::PathBuf;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use rayemb::benchmark::Benchmark;
use rayemb::drr::{BoneSource, Volume};
use rayemb::embed::Weights;
use rayemb::eval::{ApBaseline, FlagRates, MethodSummary, RegisteredView, Table, ViewMetrics};
use rayemb::fixed_landmark::FixedLandmarks;
use rayemb::geom::percentile;
use rayemb::registration::Timings;
use rayemb::{Registration, RegistrationConfig, Xray};

use crate::{CliError, SetupArgs, config_for, input, load_weights};

/// The arguments of `rayemb evaluate`.
#[derive(clap::Args)]
pub(crate) struct EvaluateArgs {
    /// The benchmark directory (`landmarks.json` and `caseNNN/{image.npy, case.json}`).
    dataset: PathBuf,
    /// Its CT (NIfTI or a DICOM series directory).
    ct: PathBuf,
    /// Its bone mask: a binary 0/1 NIfTI, a TotalSegmentator label map, or `hu:T`; default:
    /// `--bone-hu`.
    mask: Option<String>,
    /// Bone = voxels at or above this HU (instead of MASK).
    #[arg(long, conflicts_with = "mask")]
    bone_hu: Option<f32>,
    #[command(flatten)]
    setup: SetupArgs,
    /// Only the first N views.
    #[arg(long)]
    cases: Option<usize>,
    /// A Fixed Landmark network (`rayemb train --fixed-landmarks`) for the `fixed_landmark` and
    /// `fixed_landmark_refined` methods (its landmarks, the same PnP and refinement); default: the
    /// embedded network of the example CT's 14 landmarks (`weights/fixed-landmark.safetensors`),
    /// used when the benchmark's landmarks are those.
    #[arg(long)]
    fixed_weights: Option<PathBuf>,
    /// Leave out the Fixed Landmark methods.
    #[arg(long, conflicts_with = "fixed_weights")]
    no_fixed: bool,
    /// Leave out the DiffDRR-only baseline from an AP view (about as long as a registration).
    #[arg(long)]
    no_baseline: bool,
    /// Also write the two tables (Markdown) to this file; they always go to stderr.
    #[arg(long)]
    tables: Option<PathBuf>,
    /// Register pairs of views instead: each view alone, then the pair together
    /// (`Registration::register_views`, the second view's camera placed by the benchmark's
    /// truth relative to the first); pairs are disjoint, their viewing axes --pair-angles apart.
    #[arg(long, conflicts_with_all = ["figures", "tables", "fixed_weights"])]
    pairs: bool,
    /// The pairs' angle between viewing axes, `MIN,MAX` (degrees).
    #[arg(long, value_parser = crate::list::<f64, 2>, default_value = "60,110")]
    pair_angles: [f64; 2],
    /// Write the paper's figures as PNGs into this directory (made if missing):
    /// `mtre_boxplot.png` (Fig. 5), `heatmaps.png` and `similarity_vs_error.png` (Fig. 6) and
    /// `overlays/CASE.png`, the registered DRR's bone outline over each X-ray.
    #[arg(long)]
    figures: Option<PathBuf>,
}

/// One method's name, its views' metrics (`None`: not registered) and its times (ms).
type MethodRun<'a> = (&'static str, &'a [Option<ViewMetrics>], &'a [f64]);

/// How many points the heatmap figure shows.
const HEATMAP_POINTS: usize = 4;

/// Registers every view with each method, printing one JSON line per view and the summary
/// `{"cases", "methods": {name: MethodSummary}, "ms_per_image", "stages", "confidence"}` last
/// (`confidence`: for each warning of the registered views, and any, a `FlagRates`).
pub(crate) fn evaluate(args: EvaluateArgs) -> Result<(), CliError> {
    let set = Benchmark::open(&args.dataset).map_err(input("dataset"))?;
    let n = args.cases.map_or(set.len(), |c| c.min(set.len()));
    if n == 0 {
        return Err(CliError::Input(format!("dataset {}: no cases", args.dataset.display())));
    }
    let landmarks = set.landmark_points();
    let first = set.load(0).map_err(input("dataset"))?;
    let ct = Volume::open(&args.ct).map_err(input(format!("CT {}", args.ct.display())))?;
    let source = match (&args.mask, args.bone_hu) {
        (Some(m), _) => m.parse::<BoneSource>().map_err(input("mask"))?,
        (None, Some(t)) => BoneSource::HuThreshold(t),
        (None, None) => return Err(CliError::Input("give the CT's bone: MASK or --bone-hu T".into())),
    };
    let bone = source.mask_for(&ct).map_err(input("bone mask"))?;
    let weights = load_weights(args.setup.weights.as_deref())?;
    let fixed = if args.pairs { None } else { fixed_landmarks(&args, &set)? };
    let config = config_for(&args.setup, RegistrationConfig::default())?;
    let working_size = config.prepare.working_size;
    let bar = crate::spinner("preparing the CT (templates, bone points, refinement volumes)");
    let t = Instant::now();
    let registration = Registration::new(weights, &ct, &bone, first.camera.detector(), config);
    bar.finish_and_clear();
    let registration = registration.map_err(input("preparing the CT"))?;
    if args.pairs {
        return crate::evaluate_pairs::evaluate_pairs(&set, n, &registration, &landmarks, args.pair_angles, ms(t));
    }
    let baseline = if args.no_baseline {
        None
    } else {
        Some(ApBaseline::new(&ct, registration.config().prepare.bone_multiplier).map_err(input("baseline"))?)
    };
    let prepare_ms = ms(t);

    let bar = ProgressBar::new(n as u64);
    if let Ok(style) = ProgressStyle::with_template("{bar:40} {pos}/{len} views {elapsed_precise} eta {eta} {msg}") {
        bar.set_style(style);
    }
    let (mut pnp, mut refined, mut ap) = (Vec::new(), Vec::new(), Vec::new());
    let (mut pnp_ms, mut refined_ms, mut ap_ms) = (Vec::new(), Vec::new(), Vec::new());
    let mut stage_times: Vec<Timings> = Vec::new();
    let (mut fixed_pnp, mut fixed_refined, mut fixed_pnp_ms, mut fixed_ms) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    if let Some(dir) = &args.figures {
        std::fs::create_dir_all(dir.join("overlays"))
            .map_err(|e| CliError::Input(format!("--figures {}: {e}", dir.display())))?;
    }
    // Every landmark's (similarity, 2D error in px) for Fig. 6 right.
    let mut similarity_errors: Vec<(f32, f64)> = Vec::new();
    let mut heatmap_drawn = false;
    // Each registered view's mTRE (None: an error) and its warnings, for the confidence summary.
    let mut flagged: Vec<(Option<f64>, Vec<&'static str>)> = Vec::new();
    for i in 0..n {
        let case = set.load(i).map_err(input("dataset"))?;
        // The X-ray with the intensity model its case.json names (a physical benchmark's raw or
        // inverted views), no field of view given.
        let case_xray = case.xray(false).map_err(input("dataset"))?;
        let t = Instant::now();
        let view = RegisteredView::new(&registration, &case, &landmarks);
        let total = ms(t);
        let mut line = serde_json::json!({"case": case.name, "partial_view": case.meta.render.partial_view});
        match view {
            Ok(v) => {
                let tm = v.result.timings;
                stage_times.push(tm);
                pnp_ms.push(tm.input_ms + tm.landmarks_ms + tm.pnp_ms);
                refined_ms.push(total);
                line["rayemb"] = view_json(&v.pnp);
                line["rayemb"]["pnp_inliers"] = v.result.estimate.pnp.num_inliers.into();
                line["rayemb"]["landmark_median_px"] = percentile(&v.pnp.landmark_errors_px, 50.0).ok().into();
                line["rayemb_refined"] = view_json(&v.registered);
                line["rayemb_refined"]["agreement"] = v.result.estimate.agreement.into();
                line["rayemb_refined"]["aligned_tiles"] = v.result.estimate.alignment.map(|a| a.fraction()).into();
                let warnings: Vec<&'static str> = v.result.warnings.iter().map(rayemb::Warning::name).collect();
                line["rayemb_refined"]["warnings"] = warnings.clone().into();
                flagged.push((Some(v.registered.mtre_mm), warnings));
                line["rayemb_refined"]["hypothesis"] = v.result.estimate.hypothesis.index().into();
                line["rayemb_refined"]["finest_level_starts"] = v.result.estimate.finest_level_starts.into();
                line["rayemb_refined"]["similarity"] =
                    v.result.estimate.refinement.as_ref().map(|r| r.similarity).into();
                line["ms"] = total.into();
                if let Some(dir) = &args.figures {
                    for (&i, (found, truth)) in v.seen.iter().zip(v.found_px.iter().zip(&v.true_px)) {
                        similarity_errors.push((v.result.landmarks[i].similarity, (found - truth).norm()));
                    }
                    let xray = case_xray.clone();
                    let overlay = dir.join("overlays").join(format!("{}.png", case.name));
                    crate::overlay::write(&overlay, &registration, &xray, &v.result).map_err(failed("overlay"))?;
                    if !heatmap_drawn {
                        heatmap_figure(&dir.join("heatmaps.png"), &registration, &case.name, &xray, &v)?;
                        heatmap_drawn = true;
                    }
                }
                pnp.push(Some(v.pnp));
                refined.push(Some(v.registered));
            }
            Err(e) => {
                // A view the pipeline cannot register is a gross failure, as in the paper.
                line["rayemb"] = serde_json::json!({"error": e.to_string()});
                flagged.push((None, Vec::new()));
                refined_ms.push(total);
                pnp_ms.push(total);
                pnp.push(None);
                refined.push(None);
            }
        }
        if let Some(f) = &fixed {
            let found = f.register(&registration, &case_xray);
            let measured = found.and_then(|r| {
                let at_pnp = ViewMetrics::new(&landmarks, &case.camera, &r.estimate.pnp.pose)?;
                let at_end = ViewMetrics::new(&landmarks, &case.camera, &r.estimate.pose)?;
                Ok((r, at_pnp, at_end))
            });
            match measured {
                Ok((r, at_pnp, at_end)) => {
                    line["fixed_landmark"] = view_json(&at_pnp);
                    line["fixed_landmark"]["found"] = r.detections.len().into();
                    line["fixed_landmark"]["pnp_inliers"] = r.estimate.pnp.num_inliers.into();
                    // Each detection against its landmark's true projection (px of the X-ray).
                    let errors: Vec<f64> = r
                        .detections
                        .iter()
                        .filter_map(|d| {
                            let p = f.detector().landmarks().get(d.landmark)?;
                            let uv = case.camera.project(&nalgebra::Point3::from(p.world_mm))?;
                            Some((d.pixel - uv).norm())
                        })
                        .collect();
                    line["fixed_landmark"]["landmark_median_px"] = percentile(&errors, 50.0).ok().into();
                    line["fixed_landmark_refined"] = view_json(&at_end);
                    line["fixed_landmark_refined"]["agreement"] = r.estimate.agreement.into();
                    line["fixed_landmark_refined"]["hypothesis"] = r.estimate.hypothesis.index().into();
                    line["fixed_landmark_refined"]["similarity"] =
                        r.estimate.refinement.as_ref().map(|r| r.similarity).into();
                    fixed_pnp_ms.push(r.pnp_ms);
                    fixed_ms.push(r.total_ms);
                    fixed_pnp.push(Some(at_pnp));
                    fixed_refined.push(Some(at_end));
                }
                Err(e) => {
                    line["fixed_landmark"] = serde_json::json!({"error": e.to_string()});
                    fixed_pnp.push(None);
                    fixed_refined.push(None);
                }
            }
        }
        if let Some(b) = &baseline {
            let t = Instant::now();
            let found = b.register(&case_xray, case.camera.detector(), working_size);
            ap_ms.push(ms(t));
            let metrics = found.and_then(|r| ViewMetrics::new(&landmarks, &case.camera, &r.pose));
            line["refine_only_ap"] = match &metrics {
                Ok(m) => view_json(m),
                Err(e) => serde_json::json!({"error": e.to_string()}),
            };
            ap.push(metrics.ok());
        }
        bar.suspend(|| println!("{line}"));
        bar.inc(1);
        if let Some(Some(v)) = refined.last() {
            bar.set_message(format!("{}: {:.2} mm", case.name, v.mtre_mm));
        }
    }
    bar.finish_and_clear();
    let summary = |views: &[Option<ViewMetrics>], times: &[f64]| {
        MethodSummary::new(views, mean(times)).map_err(|e| CliError::Failed(e.to_string()))
    };
    // Every method that ran: its views and times, in the tables' and the figures' order.
    let mut methods: Vec<MethodRun<'_>> = vec![("rayemb", &pnp, &pnp_ms), ("rayemb_refined", &refined, &refined_ms)];
    if fixed.is_some() {
        methods.push(("fixed_landmark", &fixed_pnp, &fixed_pnp_ms));
        methods.push(("fixed_landmark_refined", &fixed_refined, &fixed_ms));
    }
    if baseline.is_some() {
        methods.push(("refine_only_ap", &ap, &ap_ms));
    }
    let mut table = Table::new();
    for (name, views, times) in &methods {
        table = table.with_method(*name, summary(views, times)?);
    }
    let markdown = format!(
        "Table 1 (mTRE), {n} views of {}:\n\n{}\nTable 2 (mPD):\n\n{}",
        args.dataset.display(),
        table.mtre_markdown(),
        table.mpd_markdown()
    );
    eprintln!("{markdown}");
    if let Some(path) = &args.tables {
        rayemb::image::write_atomically(path, "--tables", |tmp| {
            std::fs::write(tmp, &markdown).map_err(|e| rayemb::image::ImageError::Io { path: tmp.into(), source: e })
        })
        .map_err(input(format!("--tables {}", path.display())))?;
    }
    if let Some(dir) = &args.figures {
        let mtre: Vec<(String, Vec<Option<f64>>)> = methods
            .iter()
            .map(|(name, views, _)| (name.to_string(), views.iter().map(|v| v.as_ref().map(|m| m.mtre_mm)).collect()))
            .collect();
        let name =
            args.dataset.file_name().map_or_else(|| args.dataset.display().to_string(), |f| f.to_string_lossy().into());
        crate::figures::mtre_boxplot(
            &dir.join("mtre_boxplot.png"),
            &format!("mTRE per method, {n} views of {name}"),
            &mtre,
        )
        .map_err(failed("figure"))?;
        crate::figures::similarity_vs_error(
            &dir.join("similarity_vs_error.png"),
            &format!("{} landmarks of {n} views of {name}", similarity_errors.len()),
            &similarity_errors,
        )
        .map_err(failed("figure"))?;
    }
    let mut out = table.to_json();
    out["ms_per_image"] = mean(&refined_ms).into();
    out["prepare_ms"] = prepare_ms.into();
    out["stages"] = stage_summary(&stage_times);
    out["confidence"] = confidence_summary(&flagged);
    println!("{out}");
    Ok(())
}

/// How each warning of the registered views (and any warning) separates the views over 10 mm
/// from those under 2 mm: `{name: FlagRates}`.
fn confidence_summary(views: &[(Option<f64>, Vec<&'static str>)]) -> serde_json::Value {
    let names = ["Misaligned", "FlatSimilarity", "LowSimilarity", "NegativeAgreement", "FewInliers"];
    let rates = |flag: &dyn Fn(&[&str]) -> bool| {
        let v: Vec<(Option<f64>, bool)> = views.iter().map(|(m, w)| (*m, flag(w))).collect();
        serde_json::to_value(FlagRates::new(&v)).unwrap_or_default()
    };
    let mut out = serde_json::Map::new();
    for name in names {
        out.insert(name.into(), rates(&|w| w.contains(&name)));
    }
    out.insert("any".into(), rates(&|w| !w.is_empty()));
    out.into()
}

/// Each stage of the registered views: its median milliseconds, and its share of the time of all
/// stages of all views (shares sum to 1), so that runs on machines of different speeds compare.
fn stage_summary(times: &[Timings]) -> serde_json::Value {
    type Stage = (&'static str, fn(&Timings) -> f64);
    let stages: [Stage; 5] = [
        ("input", |t| t.input_ms),
        ("landmarks", |t| t.landmarks_ms),
        ("pnp", |t| t.pnp_ms),
        ("refine", |t| t.refine_ms),
        ("check", |t| t.check_ms),
    ];
    let total: f64 = times.iter().map(Timings::total_ms).sum();
    let mut out = serde_json::json!({});
    for (name, ms_of) in stages {
        let ms: Vec<f64> = times.iter().map(ms_of).collect();
        let share = (total > 0.0).then(|| ms.iter().sum::<f64>() / total);
        out[name] = serde_json::json!({"median_ms": percentile(&ms, 50.0).ok(), "share": share});
    }
    out
}

/// `--fixed-weights`, or the embedded network when its landmarks are the benchmark's (by name
/// and within 1e-3 mm), or none.
fn fixed_landmarks(args: &EvaluateArgs, set: &Benchmark) -> Result<Option<FixedLandmarks>, CliError> {
    if args.no_fixed {
        return Ok(None);
    }
    if let Some(p) = &args.fixed_weights {
        let name = format!("--fixed-weights {}", p.display());
        let w = Weights::load(p).map_err(input(name.clone()))?;
        return Ok(Some(FixedLandmarks::new(w).map_err(input(name))?));
    }
    let what = "the embedded Fixed Landmark weights";
    let w = Weights::from_bytes(rayemb_weights::FIXED_LANDMARK, std::path::Path::new(what)).map_err(input(what))?;
    let fixed = FixedLandmarks::new(w).map_err(input(what))?;
    let same = fixed.detector().landmarks().len() == set.landmarks.len()
        && fixed
            .detector()
            .landmarks()
            .iter()
            .zip(&set.landmarks)
            .all(|(a, b)| a.name == b.name && (0..3).all(|i| (a.world_mm[i] - b.world_mm[i]).abs() < 1e-3));
    if !same {
        eprintln!(
            "rayemb: {what} are for the example CT's landmarks, not this benchmark's: no fixed_landmark \
             methods (train a network for them with `rayemb train --fixed-landmarks` and pass --fixed-weights)"
        );
        return Ok(None);
    }
    Ok(Some(fixed))
}

/// Fig. 6 left for one view: the similarity maps of a few of its landmarks' points, chosen at
/// even steps of similarity from the highest to the lowest kept.
fn heatmap_figure(
    path: &std::path::Path,
    registration: &Registration,
    case: &str,
    xray: &Xray,
    view: &RegisteredView,
) -> Result<(), CliError> {
    // (landmark, true projection) of the landmarks whose points are in view, best first.
    let mut seen: Vec<(&rayemb::landmarks::Landmark, nalgebra::Point2<f64>)> =
        view.seen.iter().zip(&view.true_px).map(|(&i, t)| (&view.result.landmarks[i], *t)).collect();
    seen.sort_by(|a, b| b.0.similarity.total_cmp(&a.0.similarity));
    if seen.is_empty() {
        return Ok(());
    }
    let k = HEATMAP_POINTS.min(seen.len());
    let chosen: Vec<_> = (0..k).map(|i| seen[if k == 1 { 0 } else { i * (seen.len() - 1) / (k - 1) }]).collect();
    let indices: Vec<usize> = chosen.iter().map(|(l, _)| l.point).collect();
    let maps = registration.similarity_maps(xray, &indices).map_err(failed("similarity maps"))?;
    let points: Vec<crate::figures::HeatmapPoint<'_>> = maps
        .iter()
        .zip(&chosen)
        .map(|(map, (l, truth))| crate::figures::HeatmapPoint { map, truth: *truth, found: Some(l.pixel) })
        .collect();
    let title = format!("{case}: similarity maps (green: true projection, red: landmark found)");
    crate::figures::heatmaps(path, &title, xray.image(), &points).map_err(failed("figure"))
}

/// A failure to write a figure, naming what.
fn failed<E: std::fmt::Display>(what: &'static str) -> impl Fn(E) -> CliError {
    move |e| CliError::Failed(format!("{what}: {e}"))
}

fn view_json(v: &ViewMetrics) -> serde_json::Value {
    serde_json::json!({
        "mtre_mm": v.mtre_mm, "mpd_mm": v.mpd_mm, "rot_err_deg": v.rotation_err_rad.to_degrees(),
        "trans_err_mm": v.translation_err_mm, "depth_err_mm": v.depth_err_mm, "lateral_err_mm": v.lateral_err_mm,
    })
}

/// The mean time; 0 for no views.
fn mean(v: &[f64]) -> f64 {
    rayemb::geom::mean(v).unwrap_or(0.0)
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
