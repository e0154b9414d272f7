//! The bodies of the fuzz targets (`fuzz/fuzz_targets/`, cargo-fuzz on nightly), one function
//! per reader of outside bytes, so that the stable test `tests/fuzz_smoke.rs` runs the very code
//! libFuzzer runs, on the seeds, the findings kept in `fuzz/regressions/` and mutations of them.
//!
//! Each takes any bytes and must return: a reader may refuse them, never panic, never allocate
//! what the bytes do not back, never take seconds.

use std::path::Path;

use rayemb::RegistrationConfig;
use rayemb::drr::{LabelMap, Volume};
use rayemb::embed::{SceneManifest, Weights};
use rayemb::geom::nalgebra::Point3;
use rayemb::image::XrayFile;
use rayemb::prepared::PreparedCt;

/// A fuzz target's body: any bytes in, nothing out.
pub type Target = fn(&[u8]);

/// The targets, by name: what `cargo fuzz list` shows and the folders of `fuzz/corpus` and
/// `fuzz/regressions` are called.
pub const TARGETS: [(&str, Target); 7] = [
    ("nifti", nifti),
    ("xray", xray),
    ("dicom_series", dicom_series),
    ("weights", weights),
    ("prepared", prepared),
    ("manifest", manifest),
    ("config", config),
];

/// Both NIfTI readers (CT and label map), gzipped or not.
pub fn nifti(data: &[u8]) {
    let _ = Volume::from_nifti_bytes(data);
    let _ = LabelMap::from_nifti_labels_bytes(data);
}

/// The X-ray readers, the format recognised by content: DICOM, PNG, TIFF, npy.
pub fn xray(data: &[u8]) {
    if let Ok(file) = XrayFile::from_bytes(data) {
        // What a caller does next with a decoded image.
        let _ = file.image.check_finite();
    }
}

/// The DICOM CT series reader, given two slice files of one folder: the input's first 4 bytes
/// (little-endian) are the first file's length, the rest the second file.
pub fn dicom_series(data: &[u8]) {
    let Some((head, rest)) = data.split_first_chunk::<4>() else { return };
    let dir = std::env::temp_dir().join(format!("rayemb-fuzz-series-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    if std::fs::create_dir_all(&dir).is_err() {
        return;
    }
    let split = (u32::from_le_bytes(*head) as usize).min(rest.len());
    let (a, b) = rest.split_at(split);
    if std::fs::write(dir.join("a.dcm"), a).is_ok() && std::fs::write(dir.join("b.dcm"), b).is_ok() {
        let _ = Volume::from_dicom_series(&dir);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Encoder weights (safetensors with rayemb's metadata).
pub fn weights(data: &[u8]) {
    let _ = Weights::from_bytes(data, Path::new("<fuzz>"));
}

/// A prepared CT (safetensors: templates, points, volumes, and the config as JSON metadata).
pub fn prepared(data: &[u8]) {
    let _ = PreparedCt::from_bytes(data, Path::new("<fuzz>"));
}

/// A training manifest (JSON), parsed as `SceneManifest::load` parses the file.
pub fn manifest(data: &[u8]) {
    let _ = serde_json::from_slice::<SceneManifest>(data);
}

/// A `--config` file (JSON), parsed and checked as the command does, then the template grid
/// it asks for laid out (the first allocation a config sizes).
pub fn config(data: &[u8]) {
    if let Ok(config) = serde_json::from_slice::<RegistrationConfig>(data)
        && config.validate().is_ok()
    {
        let _ = config.prepare.templates.views(Point3::origin());
    }
}

/// A seed input of a target: the target, a file name, the bytes.
pub struct Seed {
    /// The target it feeds (a name of [`TARGETS`]).
    pub target: &'static str,
    /// Its file name in `fuzz/corpus/TARGET`.
    pub name: String,
    /// The input.
    pub bytes: Vec<u8>,
}

/// The seeds every target starts from, built from the test fixtures and small objects written
/// by rayemb's own writers (so that each reader's path to success is in the corpus): the
/// fixture CT and mask (NIfTI, gzipped and not), npy X-rays, a 16-bit PNG, a TIFF and a DICOM
/// of one; two DICOM files as a series; small encoder weights; a small prepared CT; the
/// manifests of `weights/`; the default config. `../shared`'s DICOM slices are added by
/// `scripts/fuzz-seeds`, where they are.
pub fn seeds() -> Result<Vec<Seed>, crate::DevError> {
    use rayemb::drr::Phantom;
    use rayemb::embed::{Encoder, EncoderConfig, Preprocess};
    use rayemb::geom::{Detector, TemplateGrid};
    use rayemb::image::{DicomXrayOptions, PngOptions};

    let root = crate::repo_root();
    let fixtures = root.join("tests/fixtures");
    let mut out = Vec::new();
    let mut add = |target: &'static str, name: &str, bytes: Vec<u8>| {
        out.push(Seed { target, name: name.to_string(), bytes });
    };
    let small = fixtures.join("drr-small");
    for name in ["ct_small.nii.gz", "mask_small.nii.gz"] {
        add("nifti", name, std::fs::read(small.join(name))?);
    }
    let mask = Volume::from_nifti(small.join("mask_small.nii.gz"))?;
    add("nifti", "mask_small.nii", rayemb::drr::nifti_bytes(&mask));
    for case in ["case000", "case003"] {
        add("xray", &format!("{case}.npy"), std::fs::read(fixtures.join("eval-dev").join(case).join("image.npy"))?);
    }
    let drr = XrayFile::read(small.join("case00/drr.npy"))?.image;
    add("xray", "drr.npy", std::fs::read(small.join("case00/drr.npy"))?);
    let dir = tempfile_dir()?;
    let png = dir.join("drr.png");
    drr.save_png(&png, &PngOptions::default().with_sixteen_bit(true))?;
    add("xray", "drr.png", std::fs::read(&png)?);
    let grey: Vec<u16> = drr.data().iter().map(|v| (v.clamp(0.0, 1.0) * 65535.0) as u16).collect();
    let tiff_image = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(drr.width() as u32, drr.height() as u32, grey)
        .ok_or("TIFF buffer")?;
    let tiff = dir.join("drr.tif");
    tiff_image.save_with_format(&tiff, image::ImageFormat::Tiff)?;
    add("xray", "drr.tif", std::fs::read(&tiff)?);
    let dcm = dir.join("drr.dcm");
    drr.save_dicom(&dcm, &DicomXrayOptions::default())?;
    let dicom = std::fs::read(&dcm)?;
    add("xray", "drr.dcm", dicom.clone());
    let mut series = (dicom.len() as u32).to_le_bytes().to_vec();
    series.extend_from_slice(&dicom);
    series.extend_from_slice(&dicom);
    add("dicom_series", "two-x-rays", series);

    let encoder = Encoder::new(
        EncoderConfig::default().with_input_size(16).with_widths([4, 4, 4, 4], 4),
        0,
        &rayemb::embed::Device::Cpu,
    )?;
    let weights = Weights { encoder, preprocess: Preprocess::default(), training: serde_json::Value::Null };
    add("weights", "tiny.safetensors", weights.to_bytes()?);
    let phantom = Phantom::builder().dims([16, 16, 16]).build()?;
    let detector = Detector::square(16, 300.0, 1020.0)?;
    let config = RegistrationConfig::default().with_templates(TemplateGrid::default().with_steps(2, 2)).with_points(8);
    let prepared = PreparedCt::new(&weights, phantom.hu(), &phantom.bone_mask(), &detector, &config)?;
    let path = dir.join("prepared.safetensors");
    prepared.save(&path)?;
    add("prepared", "tiny.safetensors", std::fs::read(&path)?);
    std::fs::remove_dir_all(&dir)?;

    for entry in std::fs::read_dir(root.join("weights"))? {
        let path = entry?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
        if name.ends_with(".manifest.json") {
            add("manifest", &name, std::fs::read(&path)?);
        }
    }
    add("config", "default.json", serde_json::to_vec_pretty(&RegistrationConfig::default())?);
    add("config", "points.json", br#"{"points": 500, "tta": {"rounds": 3}}"#.to_vec());
    Ok(out)
}

/// A fresh folder under the system's temporary one.
fn tempfile_dir() -> Result<std::path::PathBuf, crate::DevError> {
    let dir = std::env::temp_dir().join(format!("rayemb-fuzz-seeds-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}
