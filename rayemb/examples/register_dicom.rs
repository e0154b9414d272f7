//! Register a DICOM X-ray: the detector's geometry and the intensity model come from the file's
//! tags, the field of view is found in the pixels.
//!
//! ```text
//! cargo run --release -p rayemb --features dicom-write --example register_dicom
//! cargo run --release -p rayemb --features dicom-write --example register_dicom -- \
//!     shot.dcm data/cxr.nii.gz data/mask.nii.gz        # your X-ray, CT and bone mask
//! ```
//! Without arguments it writes a simulated shot of the built-in phantom as a DICOM file first
//! (`out/register_dicom/shot.dcm`), with the tags a C-arm writes, and registers that.

use std::path::PathBuf;

use rayemb::drr::{BoneSource, HuConversion, Mask, Phantom, Renderer, Siddon, Volume};
use rayemb::embed::Weights;
use rayemb::geom::{CArmPose, Camera, Detector, Pose, mtre};
use rayemb::image::{DicomXrayOptions, Image, IntensityModel, IntensityRelationship, XrayFile};
use rayemb::{Registration, RegistrationConfig, Xray};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (shot, ct, bone, weights, truth) = match args.as_slice() {
        [shot, ct, mask] => {
            let ct = Volume::open(ct)?; // a NIfTI file or a directory of DICOM slices, in HU
            let bone = mask.parse::<BoneSource>()?.mask_for(&ct)?; // a mask file, or "hu:250"
            (PathBuf::from(shot), ct, bone, Weights::default_patient_wide()?, None)
        }
        [] => {
            let (shot, ct, bone, truth) = simulated_shot()?;
            let weights = Weights::load(concat!(env!("CARGO_MANIFEST_DIR"), "/../weights/phantoms.safetensors"))?;
            (shot, ct, bone, weights, Some(truth))
        }
        _ => return Err("usage: register_dicom [XRAY.dcm CT MASK]".into()),
    };

    // The file: pixels as stored (rescale applied) and the tags that matter for registration.
    let file = XrayFile::read(&shot)?;
    let meta = &file.meta;
    let [row_mm, col_mm] = meta.pixel_spacing_mm.ok_or("no ImagerPixelSpacing or PixelSpacing")?;
    let sdd = meta.source_to_detector_mm.ok_or("no DistanceSourceToDetector")?;
    let detector = Detector::new(file.image.height(), file.image.width(), sdd, row_mm, col_mm)?;
    // LIN: values grow with the beam's intensity; LOG with its sign says which way.
    let intensity =
        IntensityModel::from_meta(meta).ok_or("the file does not say how its values relate to intensity")?;
    println!(
        "{}: {} x {} px of {row_mm} x {col_mm} mm, SDD {sdd} mm, {intensity:?}",
        shot.display(),
        detector.height(),
        detector.width()
    );

    // Once per CT: templates rendered and embedded (keep `reg` for every shot of this patient).
    let reg = Registration::new(weights, &ct, &bone, &detector, RegistrationConfig::default())?;
    let xray = Xray::new(file.image).with_intensity(intensity).with_detected_fov()?;
    let result = reg.register_xray(&xray)?;
    println!("CT world -> camera (mm):\n{}", result.estimate.pose.to_matrix4());
    println!(
        "{} landmarks, {} PnP inliers, agreement {:.3}",
        result.landmarks.len(),
        result.estimate.pnp.num_inliers,
        result.estimate.agreement
    );
    for w in &result.warnings {
        println!("warning: {w}");
    }
    if let Some(truth) = truth {
        println!("mTRE against the simulated truth: {:.2} mm", mtre(reg.points(), &truth, &result.estimate.pose)?);
    }
    Ok(())
}

/// A simulated shot: the DICOM file, the CT and its bone, and the true pose.
type Shot = (PathBuf, Volume<f32>, Mask, Pose);

/// A C-arm shot of the phantom as a DICOM file: raw intensities (`LIN`), 0.6 mm pixels, the
/// source-to-detector distance, a 16-bit range.
fn simulated_shot() -> Result<Shot, Box<dyn std::error::Error>> {
    let phantom = Phantom::builder().build()?;
    let detector = Detector::new(256, 256, 1020.0, 0.6, 0.6)?;
    let density = HuConversion::diffdrr().with_bone_multiplier(2.0).apply(phantom.hu())?;
    let truth = CArmPose::new(0.35, -0.15, 0.05, 880.0, density.center()).world_to_camera();
    let line_integrals = Siddon::default().render(&density, &Camera::new(detector, truth))?;
    // Beer-Lambert: what reaches the detector, with the open field at 60000 counts. The DRR's
    // units are arbitrary, so it is scaled for the densest ray to keep e^-6 of the beam.
    let scale = 6.0 / line_integrals.max();
    let raw: Vec<f32> = line_integrals.data().iter().map(|&p| 60_000.0 * (-p * scale).exp()).collect();
    let raw = Image::new(line_integrals.height(), line_integrals.width(), raw)?;
    let dir = PathBuf::from("out/register_dicom");
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("shot.dcm");
    let options = DicomXrayOptions::default()
        .with_pixel_spacing_mm([0.6, 0.6])
        .with_source_to_detector_mm(1020.0)
        .with_intensity_relationship(IntensityRelationship::Lin, 1);
    raw.save_dicom(&path, &options)?;
    Ok((path, phantom.hu().clone(), phantom.bone_mask(), truth))
}
