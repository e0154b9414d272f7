//! `rayemb evaluate --pairs`: every pair of a benchmark's views whose viewing axes are 60-110
//! degrees apart by default ([`view_pairs`]); each view in a pair registered alone (once), then
//! each pair together ([`Registration::register_views`]), the pair's cameras related by the
//! benchmark's truth (the first view's camera is the rig frame). One JSON line per view alone
//! and per pair, the summary last.
//!
//! [`Registration::register_views`]: rayemb::Registration::register_views

use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use rayemb::benchmark::{Benchmark, BenchmarkCase, view_pairs, viewing_angle};
use rayemb::eval::ViewMetrics;
use rayemb::geom::{Pose, nalgebra::Point3, percentile};
use rayemb::{Registration, View};

use crate::CliError;
use crate::ms;

/// The views that end more than this far off (mTRE, mm) are gross failures (the paper's GFR).
const GROSS_FAILURE_MM: f64 = 10.0;

/// One registration's errors and time.
struct Measured {
    mtre_mm: f64,
    /// Along and across the first view's viewing axis.
    depth_mm: f64,
    lateral_mm: f64,
    ms: f64,
}

fn measured(metrics: &ViewMetrics, ms: f64) -> Measured {
    Measured { mtre_mm: metrics.mtre_mm, depth_mm: metrics.depth_err_mm.abs(), lateral_mm: metrics.lateral_err_mm, ms }
}

fn json(m: &Measured) -> serde_json::Value {
    serde_json::json!({"mtre_mm": m.mtre_mm, "depth_mm": m.depth_mm, "lateral_mm": m.lateral_mm, "ms": m.ms})
}

/// A registration that failed: a gross failure with its time.
fn failure(ms: f64) -> Measured {
    Measured { mtre_mm: f64::INFINITY, depth_mm: f64::INFINITY, lateral_mm: f64::INFINITY, ms }
}

/// Registers every pair of `set`'s first `n` views, printing a JSON line per pair and the
/// summary; `angles` (degrees) bound the pairs' separation.
pub(crate) fn evaluate_pairs(
    set: &Benchmark,
    n: usize,
    registration: &Registration,
    landmarks: &[Point3<f64>],
    angles: [f64; 2],
    prepare_ms: f64,
) -> Result<(), CliError> {
    let cases =
        (0..n).map(|i| set.load(i)).collect::<Result<Vec<BenchmarkCase>, _>>().map_err(crate::input("dataset"))?;
    let poses: Vec<Pose> = cases.iter().map(|c| *c.camera.world_to_camera()).collect();
    let pairs = view_pairs(&poses, angles[0].to_radians(), angles[1].to_radians());
    if pairs.is_empty() {
        return Err(CliError::Input(format!(
            "dataset {}: no two of its {n} views are {}-{} degrees apart",
            set.dir.display(),
            angles[0],
            angles[1]
        )));
    }
    let bar = ProgressBar::new(pairs.len() as u64);
    if let Ok(style) =
        ProgressStyle::with_template("{bar:40} {pos}/{len} pairs (after each view alone) {elapsed_precise} eta {eta}")
    {
        bar.set_style(style);
    }
    let (mut together, mut pnp_together) = (Vec::new(), Vec::new());
    // Each view of a pair alone, once, its errors measured in its own camera.
    let mut used: Vec<usize> = pairs.iter().flat_map(|&(i, j)| [i, j]).collect();
    used.sort_unstable();
    used.dedup();
    let xrays = cases.iter().map(|c| c.xray(false)).collect::<Result<Vec<_>, _>>().map_err(crate::input("dataset"))?;
    let mut alone = Vec::with_capacity(used.len());
    for &i in &used {
        let t = Instant::now();
        let found = registration.register_xray(&xrays[i]);
        let elapsed = ms(t);
        let mut line = serde_json::json!({"alone": cases[i].name});
        match found.map(|r| ViewMetrics::new(landmarks, &cases[i].camera, &r.pose())) {
            Ok(Ok(metrics)) => {
                let m = measured(&metrics, elapsed);
                line["rayemb_refined"] = json(&m);
                alone.push(m);
            }
            Ok(Err(e)) | Err(e) => {
                line["rayemb_refined"] = serde_json::json!({"error": e.to_string()});
                alone.push(failure(elapsed));
            }
        }
        bar.suspend(|| println!("{line}"));
    }
    for &(i, j) in &pairs {
        let (a, b) = (&cases[i], &cases[j]);
        let (xa, xb) = (xrays[i].clone(), xrays[j].clone());
        let mut line = serde_json::json!({
            "pair": [a.name, b.name],
            "angle_deg": viewing_angle(&poses[i], &poses[j]).to_degrees(),
        });
        // Together: the rig frame is the first view's camera, the second placed by the truth.
        let views = [
            View::new(xa, *a.camera.detector(), Pose::identity()),
            View::new(xb, *b.camera.detector(), poses[i].inverse().then(&poses[j])),
        ];
        let t = Instant::now();
        let found = registration.register_views(&views);
        let elapsed = ms(t);
        match found {
            Ok(r) => {
                let metrics = ViewMetrics::new(landmarks, &a.camera, &r.views[0].world_to_camera);
                let in_b = ViewMetrics::new(landmarks, &b.camera, &r.views[1].world_to_camera);
                let pnp = ViewMetrics::new(landmarks, &a.camera, &r.pnp.pose);
                match (metrics, in_b, pnp) {
                    (Ok(m), Ok(mb), Ok(p)) => {
                        let m = measured(&m, elapsed);
                        line["together"] = json(&m);
                        // The second view's depth is the first's lateral error, and back.
                        line["together"]["depth_in_second_mm"] = mb.depth_err_mm.abs().into();
                        line["together"]["pnp_mtre_mm"] = p.mtre_mm.into();
                        line["together"]["warnings"] =
                            r.warnings().map(|(v, w)| format!("view {v}: {w}")).collect::<Vec<_>>().into();
                        line["together"]["timings"] = serde_json::to_value(r.timings).unwrap_or_default();
                        pnp_together.push(p.mtre_mm);
                        together.push(m);
                    }
                    (Err(e), _, _) | (_, Err(e), _) | (_, _, Err(e)) => {
                        line["together"] = serde_json::json!({"error": e.to_string()});
                        together.push(failure(elapsed));
                        pnp_together.push(f64::INFINITY);
                    }
                }
            }
            Err(e) => {
                line["together"] = serde_json::json!({"error": e.to_string()});
                together.push(failure(elapsed));
                pnp_together.push(f64::INFINITY);
            }
        }
        bar.suspend(|| println!("{line}"));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let summary = |ms: &[Measured]| {
        let errors: Vec<f64> = ms.iter().map(|m| m.mtre_mm).collect();
        let depth: Vec<f64> = ms.iter().map(|m| m.depth_mm).collect();
        let lateral: Vec<f64> = ms.iter().map(|m| m.lateral_mm).collect();
        let times: Vec<f64> = ms.iter().map(|m| m.ms).collect();
        let p = |v: &[f64], q: f64| percentile(v, q).ok();
        serde_json::json!({
            "registrations": ms.len(),
            "mtre_mm": {"p25": p(&errors, 25.0), "median": p(&errors, 50.0), "p95": p(&errors, 95.0)},
            "gfr_10mm": errors.iter().filter(|e| e.is_nan() || **e > GROSS_FAILURE_MM).count() as f64 / ms.len() as f64,
            "under_2mm": errors.iter().filter(|e| **e < 2.0).count() as f64 / ms.len() as f64,
            "depth_median_mm": p(&depth, 50.0),
            "lateral_median_mm": p(&lateral, 50.0),
            "median_ms": p(&times, 50.0),
        })
    };
    let (single, joint) = (summary(&alone), summary(&together));
    let ratio = |key: &str| match (joint[key]["median"].as_f64(), single[key]["median"].as_f64()) {
        (Some(a), Some(b)) if b > 0.0 => Some(a / b),
        _ => None,
    };
    let time_ratio = match (joint["median_ms"].as_f64(), single["median_ms"].as_f64()) {
        (Some(a), Some(b)) if b > 0.0 => Some(a / b),
        _ => None,
    };
    println!(
        "{}",
        serde_json::json!({
            "pairs": pairs.len(),
            "views": used.len(),
            "angles_deg": angles,
            "alone": single,
            "together": joint,
            "together_pnp_median_mm": percentile(&pnp_together, 50.0).ok(),
            "mtre_median_ratio": ratio("mtre_mm"),
            "time_median_ratio": time_ratio,
            "prepare_ms": prepare_ms,
        })
    );
    Ok(())
}
