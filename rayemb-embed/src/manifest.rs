//! Training manifests: the list of CTs (and phantoms) a patient-wide encoder trains on, as a
//! small JSON file.

use std::path::{Path, PathBuf};

use rayemb_drr::{BoneSource, Phantom, Volume};
use serde::{Deserialize, Serialize};

use crate::error::EmbedError;
use crate::scene::{BoneContrast, TrainingScene};

/// One scene of a [`SceneManifest`]: a CT with its bone mask, or a procedural phantom.
///
/// ```
/// let e: rayemb_embed::SceneEntry = serde_json::from_str(r#"{"ct": "vhf.nii.gz", "mask": "hu:250", "weight": 2}"#)?;
/// assert_eq!((e.weight, e.downsample), (2.0, None));
/// # Ok::<(), serde_json::Error>(())
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneEntry {
    /// A CT (NIfTI, HU), relative to the manifest's folder unless absolute.
    #[serde(default)]
    pub ct: Option<PathBuf>,
    /// Its bone mask: a file (TotalSegmentator label map or binary 0/1 mask, by
    /// [`rayemb_drr::Mask::bone_from_labels`]'s rule; relative to the manifest's folder) or
    /// `hu:T` (voxels at or above T HU). Default `hu:350`.
    #[serde(default)]
    pub mask: Option<String>,
    /// Block-average the CT by these factors first (its working resolution).
    #[serde(default)]
    pub downsample: Option<[usize; 3]>,
    /// What the bone-contrast augmentation scales (default `hu`, DiffDRR's convention).
    #[serde(default)]
    pub contrast: Option<BoneContrast>,
    /// A procedural phantom of this seed instead of a CT.
    #[serde(default)]
    pub phantom_seed: Option<u64>,
    /// How often a step draws this scene, relative to the others (default 1).
    #[serde(default = "unit_weight")]
    pub weight: f64,
}

fn unit_weight() -> f64 {
    1.0
}

/// A training set: scenes, each drawn by a step with probability proportional to its weight.
///
/// ```
/// let m: rayemb_embed::SceneManifest = serde_json::from_str(r#"{"scenes": [
///     {"ct": "cxr.nii.gz", "mask": "mask.nii.gz", "downsample": [2, 2, 1]},
///     {"phantom_seed": 0, "weight": 0.5}
/// ]}"#)?;
/// assert_eq!(m.scenes.len(), 2);
/// # Ok::<(), serde_json::Error>(())
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneManifest {
    /// The scenes.
    pub scenes: Vec<SceneEntry>,
}

impl SceneManifest {
    /// Reads a manifest file (JSON).
    ///
    /// ```
    /// assert!(rayemb_embed::SceneManifest::load("no/such/manifest.json").is_err());
    /// ```
    pub fn load(path: impl AsRef<Path>) -> Result<Self, EmbedError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| EmbedError::Io { path: path.to_path_buf(), source: e })?;
        serde_json::from_str(&text)
            .map_err(|e| EmbedError::Config { reason: format!("manifest {}: {e}", path.display()) })
    }

    /// Loads every scene (paths relative to `base`, the manifest's folder), each with
    /// `n_points` bone points drawn from `seed` plus its index; returns each with a one-line
    /// description.
    ///
    /// ```
    /// let m: rayemb_embed::SceneManifest = serde_json::from_str(r#"{"scenes": [{"phantom_seed": 1}]}"#)?;
    /// let scenes = m.scenes(std::path::Path::new("."), 100, 0)?;
    /// assert_eq!(scenes[0].1.bone_points().len(), 100);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn scenes(&self, base: &Path, n_points: usize, seed: u64) -> Result<Vec<(String, TrainingScene)>, EmbedError> {
        if self.scenes.is_empty() {
            return Err(EmbedError::Config { reason: "the manifest lists no scene".into() });
        }
        self.scenes.iter().enumerate().map(|(i, e)| e.load(base, n_points, seed.wrapping_add(i as u64))).collect()
    }
}

impl SceneEntry {
    /// Loads this scene (see [`SceneManifest::scenes`]).
    ///
    /// ```
    /// let e: rayemb_embed::SceneEntry = serde_json::from_str(r#"{"phantom_seed": 2, "ct": "x.nii"}"#)?;
    /// assert!(e.load(std::path::Path::new("."), 10, 0).is_err()); // a CT or a phantom, not both
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn load(&self, base: &Path, n_points: usize, seed: u64) -> Result<(String, TrainingScene), EmbedError> {
        let scene = match (&self.ct, self.phantom_seed) {
            (Some(ct), None) => {
                let path = base.join(ct);
                let mut hu = Volume::from_nifti(&path)?;
                let source = match &self.mask {
                    Some(m) => match m.parse::<BoneSource>()? {
                        BoneSource::File(f) => BoneSource::File(base.join(f)),
                        t => t,
                    },
                    None => BoneSource::HuThreshold(rayemb_drr::BONE_HU),
                };
                let mut bone = source.mask_for(&hu)?;
                if let Some(f) = self.downsample {
                    hu = hu.downsample(f)?;
                    bone = bone.downsample_majority(f)?;
                }
                let contrast = self.contrast.unwrap_or(BoneContrast::Hu);
                let scene = TrainingScene::from_ct(&hu, &bone, contrast, n_points, seed)?;
                (format!("{} ({:?} voxels, {:?} mm)", path.display(), hu.dims(), hu.spacing()), scene)
            }
            (None, Some(s)) => {
                if self.mask.is_some() || self.downsample.is_some() {
                    return Err(EmbedError::Config { reason: format!("phantom {s}: mask and downsample are for CTs") });
                }
                let p = Phantom::builder().seed(s).build()?;
                (format!("phantom seed {s}"), TrainingScene::new(&p.attenuation()?, &p.bone_mask(), n_points, seed)?)
            }
            _ => {
                return Err(EmbedError::Config {
                    reason: "each manifest scene names a ct or a phantom_seed, not both".into(),
                });
            }
        };
        Ok((scene.0, scene.1.with_weight(self.weight)?))
    }
}
