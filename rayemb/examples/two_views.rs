//! Two shots of one C-arm registered together: an AP-ish and a lateral-ish view of the built-in
//! phantom, placed by their C-arm angles (`View::from_c_arm`), each registered alone and then
//! both at once. Alone, each view's error is mostly depth, along its beam; together the other
//! view sees that depth across its image.
//!
//! ```text
//! cargo run --release -p rayemb --example two_views
//! ```

use rayemb::drr::{HuConversion, Phantom, Renderer, Siddon};
use rayemb::embed::Weights;
use rayemb::geom::nalgebra::{Point3, Vector3};
use rayemb::geom::{Camera, Detector, Pose, TemplateGrid, mtre};
use rayemb::{Registration, RegistrationConfig, View, Xray};

/// The mTRE (mm) of `found` over `points`, and the points' centroid error along and across the
/// true camera's beam (mm).
fn errors(points: &[Point3<f64>], truth: &Camera, found: &Pose) -> Result<(f64, f64, f64), Box<dyn std::error::Error>> {
    let centroid = Point3::from(points.iter().map(|p| p.coords).sum::<Vector3<f64>>() / points.len() as f64);
    let gap = found.apply(&centroid) - truth.world_to_camera().apply(&centroid);
    Ok((mtre(points, truth.world_to_camera(), found)?, gap.z.abs(), gap.x.hypot(gap.y)))
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let phantom = Phantom::builder().build()?;
    let detector = Detector::square(256, 300.0, 1020.0)?;
    let weights = Weights::load(concat!(env!("CARGO_MANIFEST_DIR"), "/../weights/phantoms.safetensors"))?;
    // A coarse template grid keeps the example quick; the defaults are the paper's.
    let config =
        RegistrationConfig::default().with_templates(TemplateGrid::default().with_steps(6, 6)).with_points(1000);
    let reg = Registration::new(weights, phantom.hu(), &phantom.bone_mask(), &detector, config)?;

    // The patient on the table: the CT's centre 7 mm off the C-arm's isocentre.
    let density = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(phantom.hu())?;
    let ct_to_rig = Pose::new(Default::default(), Vector3::new(4.0, -3.0, 5.0) - density.center().coords);
    // RAO 45 and LAO 45 degrees (the angles a DICOM's PositionerPrimaryAngle and
    // PositionerSecondaryAngle give), the source 860 mm from the isocentre.
    let mut views = Vec::new();
    for (lao_deg, cra_deg) in [(-45.0f64, 2.0f64), (45.0, -1.0)] {
        let camera_from_rig = View::c_arm_camera(lao_deg.to_radians(), cra_deg.to_radians(), 860.0);
        let truth = Camera::new(detector, ct_to_rig.then(&camera_from_rig));
        let shot = Xray::new(Siddon::default().render(&density, &truth)?);
        views.push((View::new(shot, detector, camera_from_rig), truth));
    }

    let points = rayemb::landmarks::sample_points(&phantom.bone_mask(), 200, 1)?;
    for (i, (view, truth)) in views.iter().enumerate() {
        let alone = reg.register_xray(&view.xray)?;
        let (err, depth, across) = errors(&points, truth, &alone.pose())?;
        println!(
            "view {i} alone:  mTRE {err:.3} mm (depth {depth:.3} mm, across the beam {across:.3} mm), {:.0} ms",
            alone.timings.total_ms()
        );
    }
    let only_views: Vec<View> = views.iter().map(|(v, _)| v.clone()).collect();
    let together = reg.register_views(&only_views)?;
    for (i, ((_, truth), found)) in views.iter().zip(&together.views).enumerate() {
        let (err, depth, across) = errors(&points, truth, &found.world_to_camera)?;
        println!("together, in view {i}: mTRE {err:.3} mm (depth {depth:.3} mm, across {across:.3} mm)");
    }
    println!(
        "together: {:.0} ms; CT world -> C-arm frame:\n{}",
        together.timings.total_ms(),
        together.ct_to_rig.to_matrix4()
    );
    for (i, warning) in together.warnings() {
        eprintln!("warning: view {i}: {warning}");
    }
    Ok(())
}
