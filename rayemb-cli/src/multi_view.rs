//! `rayemb register` with two or more `--xray`s: the views registered together to one pose
//! ([`Registration::register_views`]), each view's camera from `--calibration` or from its C-arm
//! angles.
//!
//! [`Registration::register_views`]: rayemb::Registration::register_views

use std::path::PathBuf;
use std::time::Instant;

use rayemb::View;
use rayemb::geom::nalgebra::{Matrix3, Matrix4};
use rayemb::geom::{Detector, Pose};
use rayemb::image::XrayFile;
use rayemb::{RayembError, Xray};
use serde::Deserialize;

use crate::{
    CliError, Prepared, RegisterArgs, detector_for, fov_for, input, intensity_for, list, prepared_registration, rows,
    timings_json, warning_text,
};

/// Where each view's camera is, for two or more X-rays.
#[derive(clap::Args)]
pub(crate) struct ViewArgs {
    /// Each view's camera in one rig frame (mm), in the order of the --xray flags:
    /// `{"views": [{"K": 3x3 px, "camera_from_rig": 4x4, "height": H, "width": W}, ...]}`
    /// (optionally `"sdd_mm"`; it changes no projection). Without it, each view is placed by
    /// its C-arm angles.
    #[arg(long)]
    pub(crate) calibration: Option<PathBuf>,
    /// A view's C-arm angles `LAO,CRA` (degrees; RAO and caudal negative), once per --xray in
    /// order; default: each DICOM's PositionerPrimaryAngle and PositionerSecondaryAngle.
    #[arg(long, value_parser = list::<f64, 2>, allow_hyphen_values = true)]
    view_angles: Vec<[f64; 2]>,
    /// The source-to-isocentre distance (mm) of views placed by their angles; default: each
    /// DICOM's DistanceSourceToPatient.
    #[arg(long)]
    source_to_isocenter: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Calibration {
    views: Vec<CalibratedView>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CalibratedView {
    #[serde(rename = "K")]
    k: [[f64; 3]; 3],
    camera_from_rig: [[f64; 4]; 4],
    height: usize,
    width: usize,
    #[serde(default)]
    sdd_mm: Option<f64>,
}

/// The source-to-detector distance a calibrated view's detector is built with when neither the
/// calibration nor the file gives one: with `K` fixed it moves no ray.
const CALIBRATED_SDD_MM: f64 = 1000.0;

fn read_calibration(path: &PathBuf, views: usize) -> Result<Calibration, CliError> {
    let what = format!("--calibration {}", path.display());
    let text = std::fs::read_to_string(path).map_err(input(&what))?;
    let calibration: Calibration = serde_json::from_str(&text).map_err(input(&what))?;
    if calibration.views.len() != views {
        return Err(CliError::Input(format!("{what}: {} views for {views} --xray files", calibration.views.len())));
    }
    Ok(calibration)
}

/// Registers every `--xray` together and prints one JSON object: `ct_to_rig` and, per view,
/// `world_to_camera` as single-view registration prints it.
pub(crate) fn register_views(args: &RegisterArgs) -> Result<(), CliError> {
    let start = Instant::now();
    if args.overlay.is_some() {
        return Err(CliError::Input("--overlay takes a single --xray".into()));
    }
    let v = &args.views;
    if !v.view_angles.is_empty() && v.view_angles.len() != args.xray.len() {
        return Err(CliError::Input(format!(
            "--view-angles given {} times for {} --xray files: give it once per X-ray, in order",
            v.view_angles.len(),
            args.xray.len()
        )));
    }
    let calibration = match &v.calibration {
        Some(path) => Some(read_calibration(path, args.xray.len())?),
        None => None,
    };
    let mut views = Vec::with_capacity(args.xray.len());
    for (i, path) in args.xray.iter().enumerate() {
        let what = format!("X-ray {}", path.display());
        let file = XrayFile::read(path).map_err(input(&what))?;
        file.image.check_finite().map_err(input(&what))?;
        let (h, w) = (file.image.height(), file.image.width());
        let (detector, camera_from_rig) = match &calibration {
            Some(c) => {
                let c = &c.views[i];
                if (c.height, c.width) != (h, w) {
                    return Err(CliError::Input(format!(
                        "--calibration view {i} is {} x {} px, {what} {h} x {w}",
                        c.height, c.width
                    )));
                }
                let k = Matrix3::from_fn(|r, col| c.k[r][col]);
                let sdd =
                    c.sdd_mm.or(args.geometry.sdd).or(file.meta.source_to_detector_mm).unwrap_or(CALIBRATED_SDD_MM);
                let detector =
                    Detector::from_intrinsics(&k, h, w, sdd).map_err(input(format!("--calibration view {i}: K")))?;
                let m = Matrix4::from_fn(|r, col| c.camera_from_rig[r][col]);
                let pose = Pose::from_matrix4(&m).map_err(input(format!("--calibration view {i}: camera_from_rig")))?;
                (detector, pose)
            }
            None => {
                let detector = detector_for(h, w, &file.meta, &args.geometry)?;
                let [lao, cra] = match v.view_angles.get(i) {
                    Some(a) => *a,
                    None => file.meta.positioner_angles_deg.ok_or_else(|| {
                        CliError::Input(format!(
                            "{what}: no C-arm angles (the file has no PositionerPrimaryAngle): pass --view-angles \
                             LAO,CRA once per X-ray, or --calibration FILE"
                        ))
                    })?,
                };
                let sid = v.source_to_isocenter.or(file.meta.source_to_patient_mm).ok_or_else(|| {
                    CliError::Input(format!(
                        "{what}: no source-to-isocentre distance (the file has no DistanceSourceToPatient): pass \
                         --source-to-isocenter MM"
                    ))
                })?;
                (detector, View::c_arm_camera(lao.to_radians(), cra.to_radians(), sid))
            }
        };
        let intensity = intensity_for(&args.intensity, &file.meta)?;
        let fov = fov_for(args, h, w)?;
        let given_fov = !fov.is_full();
        let mut xray = Xray::new(file.image).with_intensity(intensity).with_fov(fov);
        if !given_fov && !args.no_auto_fov {
            xray = xray.with_detected_fov().map_err(input(format!("{what}: field of view")))?;
        }
        views.push(View::new(xray, detector, camera_from_rig));
    }
    let Prepared { registration, prepare_ms, read_ms, .. } = prepared_registration(args, &views[0].detector, start)?;
    let result = registration.register_views(&views).map_err(|e| match e {
        RayembError::Image(_) | RayembError::XraySize { .. } => CliError::Input(format!("X-ray: {e}")),
        other => CliError::Failed(other.to_string()),
    })?;
    for (i, warning) in result.warnings() {
        eprintln!("rayemb: warning: view {i} ({}): {}", args.xray[i].display(), warning_text(warning));
    }
    let per_view: Vec<serde_json::Value> = result
        .views
        .iter()
        .zip(&args.xray)
        .zip(&views)
        .map(|((r, path), view)| {
            serde_json::json!({
                "xray": path,
                "world_to_camera": rows(&r.world_to_camera),
                "camera_from_rig": rows(&view.camera_from_rig),
                "landmarks": r.landmarks.len(),
                "pnp_inliers": r.inliers,
                "check_similarity": r.refinement.as_ref().map(|f| f.check_similarity),
                "check_drop": r.refinement.as_ref().map(|f| f.check_drop),
                "intensity": view.xray.intensity().name(),
                "warnings": r.warnings.iter().map(warning_text).collect::<Vec<_>>(),
            })
        })
        .collect();
    let json = serde_json::json!({
        "ct_to_rig": rows(&result.ct_to_rig),
        "pnp_ct_to_rig": rows(&result.pnp.pose),
        "pnp_inliers": result.pnp.num_inliers,
        "refined": result.refinement.is_some(),
        "similarity": result.refinement.as_ref().map(|r| r.similarity),
        "views": per_view,
        "timings_ms": timings_json(read_ms, prepare_ms, &result.timings, start),
    });
    println!("{json}");
    Ok(())
}
