//! The prepared CT: what [`Registration::new`](crate::Registration::new) computes once per CT
//! (the templates' ray embeddings, the bone points, the volumes of the agreement check and of
//! refinement), kept in one file so that a later run starts from it instead of spending the
//! 40-60 s again.
//!
//! The file is safetensors. Its tensors: `templates` (f32, templates x embeddings of each),
//! `points` (f64, N x 3, CT world mm), `attenuation` and `bone` (f32, the templates' grid: the
//! CT block-averaged, physical attenuation and bone fraction), `density_AxBxC` (f32:
//! refinement's DiffDRR density block-averaged by A x B x C, one per volume downsampling of the
//! config's refinement levels, a [`RefinePyramid`]; none without
//! refinement). Its metadata: `rayemb.format` ([`PREPARED_FORMAT`]) and
//! `rayemb.prepared` (the [`PreparedInfo`] as JSON: SHA-256 digests of the CT, the mask and
//! the weights, the config, the detectors, the volumes' grids). Loading checks the format,
//! every shape, and, when it is used, that the weights, the detector and the config are those
//! it was prepared with ([`RayembError::PreparedMismatch`]).
//!
//! ```
//! use rayemb::drr::Phantom;
//! use rayemb::embed::{Encoder, EncoderConfig, Preprocess, Weights};
//! use rayemb::geom::{Detector, TemplateGrid};
//! use rayemb::prepared::PreparedCt;
//! use rayemb::{Registration, RegistrationConfig};
//! let p = Phantom::builder().dims([32, 32, 32]).build()?;
//! let enc = Encoder::new(EncoderConfig::default().with_input_size(32), 0, &candle_core::Device::Cpu)?;
//! let weights = Weights { encoder: enc, preprocess: Preprocess::default(), training: serde_json::Value::Null };
//! let detector = Detector::square(64, 300.0, 1020.0)?;
//! let config = RegistrationConfig::default().with_templates(TemplateGrid::default().with_steps(2, 2)).with_points(50);
//! let prepared = PreparedCt::new(&weights, p.hu(), &p.bone_mask(), &detector, &config)?;
//! let path = std::env::temp_dir().join("rayemb-doc-prepared.safetensors");
//! prepared.save(&path)?;
//! let back = PreparedCt::load(&path)?;
//! assert_eq!(back.info(), prepared.info());
//! let registration = Registration::from_prepared(weights, back, &detector, config)?;
//! assert_eq!(registration.points().len(), 50);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::collections::HashMap;
use std::path::Path;

use nalgebra::{Matrix4, Point3};
use safetensors::tensor::{Metadata, TensorView};
use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};
use sha2::Digest;

use crate::config::{PrepareConfig, RegistrationConfig};
use crate::drr::{HuConversion, Mask, Volume};
use crate::embed::Weights;
use crate::error::RayembError;
use crate::geom::Detector;
use crate::landmarks::{Templates, sample_points};
use crate::progress::{self, PrepareStage, Progress, ProgressFn};
use crate::refine::RefinePyramid;
use crate::xray::working_dims;

/// The format of prepared-CT files, in their `rayemb.format` metadata; a file of another
/// version is refused, not guessed at.
pub const PREPARED_FORMAT: &str = "rayemb-prepared-ct-2";

/// What a prepared-CT file records about how it was made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct PreparedInfo {
    /// SHA-256 of the CT (its grid, affine and HU values; [`volume_digest`]).
    pub ct_sha256: String,
    /// SHA-256 of the bone mask ([`mask_digest`]).
    pub mask_sha256: String,
    /// [`Weights::fingerprint`] of the encoder that embedded the templates.
    pub weights_sha256: String,
    /// The settings it was prepared with: their [`prepare`](RegistrationConfig::prepare) part is
    /// fixed by the file, the rest is a record (the command starts `register --prepared` from
    /// it).
    pub config: RegistrationConfig,
    /// The detector it was prepared for.
    pub detector: Detector,
    /// That detector at the working resolution, what the templates were rendered for: any
    /// detector with this working detector can use the file.
    pub working_detector: Detector,
    /// The CT's centre (CT world, mm).
    pub ct_center_mm: [f64; 3],
    /// The grid of `attenuation` and `bone`: dims and voxel -> world (row-major 4 x 4).
    pub template_grid: VolumeGrid,
    /// The block-averaging factors and grids of refinement's volumes (`density_AxBxC`), coarse
    /// to fine as the refinement levels come.
    pub refinement_grids: Vec<([usize; 3], VolumeGrid)>,
    /// The factors and grids of the bone parts of those volumes (`density_bone_AxBxC`), for
    /// levels that fit the bone contrast; empty when none does (and in files from before they
    /// existed).
    #[serde(default)]
    pub refinement_bone_grids: Vec<([usize; 3], VolumeGrid)>,
}

/// A volume's grid in a prepared-CT file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VolumeGrid {
    /// Voxels along i, j, k.
    pub dims: [usize; 3],
    /// Voxel -> CT world (mm), row-major.
    pub voxel_to_world: [f64; 16],
}

impl VolumeGrid {
    fn of<T: Copy>(v: &Volume<T>) -> Self {
        let m = v.voxel_to_world();
        Self { dims: v.dims(), voxel_to_world: std::array::from_fn(|i| m[(i / 4, i % 4)]) }
    }

    fn affine(&self) -> Matrix4<f64> {
        Matrix4::from_row_slice(&self.voxel_to_world)
    }
}

/// Everything [`Registration`](crate::Registration) needs of a CT, computed once
/// ([`new`](Self::new)), saved ([`save`](Self::save)) and loaded ([`load`](Self::load));
/// [`Registration::from_prepared`](crate::Registration::from_prepared) uses it. See the
/// [module](self) for an example.
#[derive(Debug, Clone)]
pub struct PreparedCt {
    pub(crate) info: PreparedInfo,
    pub(crate) templates: Vec<f32>,
    pub(crate) points: Vec<Point3<f64>>,
    pub(crate) attenuation: Volume<f32>,
    pub(crate) bone: Volume<f32>,
    pub(crate) refinement: RefinePyramid,
}

impl PreparedCt {
    /// Prepares `ct` (HU, CT-world affine) with its `bone` mask (any grid) for X-rays of
    /// `detector` with `weights` and `config`: renders and embeds the template grid, samples the
    /// bone points, converts the CT for the agreement check and refinement. The 40-60 s of a
    /// registration's set-up; see [`Registration::new`](crate::Registration::new).
    pub fn new(
        weights: &Weights,
        ct: &Volume<f32>,
        bone: &Mask,
        detector: &Detector,
        config: &RegistrationConfig,
    ) -> Result<Self, RayembError> {
        Self::new_with_progress(weights, ct, bone, detector, config, &progress::ignore)
    }

    /// [`new`](Self::new), telling `progress` how far it is (templates rendered, templates
    /// embedded, the refinement's volumes) from whichever thread does the work; a
    /// [`ControlFlow::Break`](std::ops::ControlFlow::Break) from it cancels the preparation
    /// with [`RayembError::Cancelled`].
    ///
    /// ```
    /// use std::ops::ControlFlow;
    /// use std::sync::atomic::{AtomicUsize, Ordering};
    /// use rayemb::drr::Phantom;
    /// use rayemb::embed::Weights;
    /// use rayemb::geom::{Detector, TemplateGrid};
    /// use rayemb::prepared::PreparedCt;
    /// use rayemb::progress::{PrepareStage, Progress};
    /// use rayemb::{RayembError, RegistrationConfig};
    /// let p = Phantom::builder().dims([32, 32, 32]).build()?;
    /// let weights = Weights::default_patient_wide()?;
    /// let config = RegistrationConfig::default().with_templates(TemplateGrid::default().with_steps(2, 2)).with_points(50);
    /// let det = Detector::square(64, 300.0, 1020.0)?;
    /// let rendered = AtomicUsize::new(0);
    /// let stop_at_embedding = |p: Progress| match p.stage {
    ///     PrepareStage::RenderingTemplates => { rendered.fetch_add(1, Ordering::Relaxed); ControlFlow::Continue(()) }
    ///     _ => ControlFlow::Break(()),
    /// };
    /// let r = PreparedCt::new_with_progress(&weights, p.hu(), &p.bone_mask(), &det, &config, &stop_at_embedding);
    /// assert!(matches!(r, Err(RayembError::Cancelled)));
    /// assert_eq!(rendered.load(Ordering::Relaxed), 4); // every template of the 2 x 2 grid
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn new_with_progress(
        weights: &Weights,
        ct: &Volume<f32>,
        bone: &Mask,
        detector: &Detector,
        config: &RegistrationConfig,
        progress: &ProgressFn<'_>,
    ) -> Result<Self, RayembError> {
        config.validate()?;
        ct.check_same_grid(bone).map_err(|e| RayembError::MaskGrid(Box::new(e)))?;
        let points = sample_points(bone, config.prepare.points, config.prepare.seed)?;
        let factors = config.prepare.template_downsample_for(weights, ct.spacing());
        let fraction = bone.map(|b| if b { 1.0f32 } else { 0.0 });
        let (coarse, bone_coarse) = if factors == [1, 1, 1] {
            (ct.clone(), fraction)
        } else {
            (ct.downsample(factors)?, fraction.downsample(factors)?)
        };
        let attenuation = HuConversion::physical().apply(&coarse)?;
        let (wh, ww) = working_dims(detector.height(), detector.width(), config.prepare.working_size);
        let working = detector.rescaled(wh, ww)?;
        let ensemble = config.prepare.template_ensemble_for(weights);
        let grid = &config.prepare.templates;
        let templates = Templates::render_with_progress(weights, &attenuation, grid, &working, ensemble, progress)?;
        let volumes = |done| Progress { stage: PrepareStage::RefinementVolumes, done, total: 1 };
        if progress(volumes(0)).is_break() {
            return Err(RayembError::Cancelled);
        }
        // Only the levels' block averages are kept: the full-resolution density is several times
        // their size and takes a second to average down at every load.
        let refinement = match &config.refine {
            Some(rc) => {
                let conversion = HuConversion::diffdrr().with_bone_multiplier(config.prepare.bone_multiplier);
                let pyramid = RefinePyramid::new(&conversion.apply(ct)?, rc.volume_factors())?;
                let bone_factors = rc.bone_factors();
                if bone_factors.is_empty() {
                    pyramid
                } else {
                    pyramid.with_bone_part(&conversion.bone_part(ct)?, bone_factors)?
                }
            }
            None => RefinePyramid::from_parts(ct.center(), Vec::new())?,
        };
        // The last report; the work is done, so a cancellation here changes nothing.
        let _ = progress(volumes(1));
        let info = PreparedInfo {
            ct_sha256: volume_digest(ct),
            mask_sha256: mask_digest(bone),
            weights_sha256: weights.fingerprint()?,
            config: config.clone(),
            detector: *detector,
            working_detector: working,
            ct_center_mm: ct.center().coords.into(),
            template_grid: VolumeGrid::of(&attenuation),
            refinement_grids: refinement.levels().iter().map(|(f, v)| (*f, VolumeGrid::of(v))).collect(),
            refinement_bone_grids: refinement.bone_levels().iter().map(|(f, v)| (*f, VolumeGrid::of(v))).collect(),
        };
        Ok(Self { info, templates: templates.raw().to_vec(), points, attenuation, bone: bone_coarse, refinement })
    }

    /// How it was made.
    pub fn info(&self) -> &PreparedInfo {
        &self.info
    }

    /// The bone points (CT world, mm).
    pub fn points(&self) -> &[Point3<f64>] {
        &self.points
    }

    /// Writes the file; it appears complete or not at all (written beside it, then renamed).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), RayembError> {
        let path = path.as_ref();
        let le32 = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        let points: Vec<u8> = self.points.iter().flat_map(|p| [p.x, p.y, p.z]).flat_map(f64::to_le_bytes).collect();
        let k = self.info.config.prepare.templates.len();
        let per = self.templates.len() / k.max(1);
        let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = vec![
            ("templates".into(), Dtype::F32, vec![k, per], le32(&self.templates)),
            ("points".into(), Dtype::F64, vec![self.points.len(), 3], points),
            ("attenuation".into(), Dtype::F32, self.attenuation.dims().to_vec(), le32(self.attenuation.data())),
            ("bone".into(), Dtype::F32, self.bone.dims().to_vec(), le32(self.bone.data())),
        ];
        for (f, v) in self.refinement.levels() {
            tensors.push((density_name(*f), Dtype::F32, v.dims().to_vec(), le32(v.data())));
        }
        for (f, v) in self.refinement.bone_levels() {
            tensors.push((bone_name(*f), Dtype::F32, v.dims().to_vec(), le32(v.data())));
        }
        let bad = |reason: String| RayembError::PreparedFile { path: path.to_path_buf(), reason };
        let mut views = Vec::with_capacity(tensors.len());
        for (name, dtype, shape, bytes) in &tensors {
            views.push((
                name.as_str(),
                TensorView::new(*dtype, shape.clone(), bytes).map_err(|e| bad(format!("{name}: {e}")))?,
            ));
        }
        let mut meta = HashMap::new();
        meta.insert("rayemb.format".to_string(), PREPARED_FORMAT.to_string());
        let info = serde_json::to_string(&self.info).map_err(|e| bad(format!("metadata: {e}")))?;
        meta.insert("rayemb.prepared".to_string(), info);
        let bytes = safetensors::serialize(views, Some(meta)).map_err(|e| bad(format!("serialise: {e}")))?;
        crate::image::write_atomically(path, "prepared-CT path", |tmp| {
            std::fs::write(tmp, &bytes).map_err(|e| crate::image::ImageError::Io { path: tmp.into(), source: e })
        })?;
        Ok(())
    }

    /// Reads a file [`save`](Self::save) wrote. A file that is not one (another format or
    /// version, a missing or misshapen tensor, bad metadata) is a
    /// [`RayembError::PreparedFile`] naming what is wrong.
    ///
    /// The tensors are read from the file straight into their arrays, a little at a time: the
    /// file is never held in memory whole beside them (each fresh page a process touches costs a
    /// fault, and the file is over 100 MB for a chest CT).
    pub fn load(path: impl AsRef<Path>) -> Result<Self, RayembError> {
        let path = path.as_ref();
        let bad = |reason: String| RayembError::PreparedFile { path: path.to_path_buf(), reason };
        let file = std::fs::File::open(path).map_err(|e| bad(e.to_string()))?;
        Self::parse(TensorSource::file(file).map_err(bad)?, path)
    }

    /// [`load`](Self::load) from bytes in memory; `path` names them in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, RayembError> {
        let bad = |reason: String| RayembError::PreparedFile { path: path.to_path_buf(), reason };
        let (n, header) = SafeTensors::read_metadata(bytes).map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        Self::parse(TensorSource { header, data: TensorData::Memory(&bytes[8 + n..]) }, path)
    }

    /// The prepared CT in `source`, checked as [`load`](Self::load) says.
    fn parse(mut source: TensorSource<'_>, path: &Path) -> Result<Self, RayembError> {
        let bad = |reason: String| RayembError::PreparedFile { path: path.to_path_buf(), reason };
        let meta = source.header.metadata().clone().unwrap_or_default();
        match meta.get("rayemb.format").map(String::as_str) {
            Some(PREPARED_FORMAT) => {}
            Some(other) => {
                return Err(bad(format!("format {other}: not a prepared CT this rayemb reads ({PREPARED_FORMAT})")));
            }
            None => return Err(bad("no rayemb.format metadata: not a prepared CT (encoder weights?)".into())),
        }
        let info: PreparedInfo = serde_json::from_str(meta.get("rayemb.prepared").map_or("", String::as_str))
            .map_err(|e| bad(format!("rayemb.prepared metadata: {e}")))?;
        let templates_shape =
            source.header.info("templates").ok_or_else(|| bad("no tensor templates".into()))?.shape.clone();
        if templates_shape.len() != 2 || templates_shape[0] != info.config.prepare.templates.len() {
            return Err(bad(format!(
                "tensor templates is {templates_shape:?}, expected {} templates",
                info.config.prepare.templates.len()
            )));
        }
        let templates = source.values("templates", Dtype::F32, &templates_shape, f32::from_le_bytes).map_err(bad)?;
        let n = info.config.prepare.points;
        let points: Vec<Point3<f64>> = source
            .values("points", Dtype::F64, &[n, 3], f64::from_le_bytes)
            .map_err(bad)?
            .chunks_exact(3)
            .map(|c| Point3::new(c[0], c[1], c[2]))
            .collect();
        let mut volume = |name: &str, grid: &VolumeGrid| -> Result<Volume<f32>, RayembError> {
            let data = source.values(name, Dtype::F32, &grid.dims, f32::from_le_bytes).map_err(bad)?;
            Volume::new(grid.dims, data, grid.affine()).map_err(|e| bad(format!("{name}: {e}")))
        };
        let attenuation = volume("attenuation", &info.template_grid)?;
        let bone = volume("bone", &info.template_grid)?;
        let mut levels = Vec::with_capacity(info.refinement_grids.len());
        for (f, grid) in &info.refinement_grids {
            levels.push((*f, volume(&density_name(*f), grid)?));
        }
        let center = Point3::from(info.ct_center_mm);
        let mut bone_levels = Vec::with_capacity(info.refinement_bone_grids.len());
        for (f, grid) in &info.refinement_bone_grids {
            bone_levels.push((*f, volume(&bone_name(*f), grid)?));
        }
        let refinement = RefinePyramid::from_parts(center, levels)
            .and_then(|p| p.with_bone_levels(bone_levels))
            .map_err(|e| bad(format!("refinement volumes: {e}")))?;
        Ok(Self { info, templates, points, attenuation, bone, refinement })
    }

    /// Checks that the file can serve `weights`, X-rays of `detector` and `config`: the same
    /// weights fingerprint, the same working detector, the same
    /// [`PrepareConfig`], and refinement volumes for `config`'s levels (the
    /// search, the solver and refinement may otherwise differ).
    pub fn check(
        &self,
        weights: &Weights,
        detector: &Detector,
        config: &RegistrationConfig,
    ) -> Result<(), RayembError> {
        let given = weights.fingerprint()?;
        if given != self.info.weights_sha256 {
            return Err(RayembError::PreparedMismatch {
                what: "weights",
                prepared: self.info.weights_sha256.clone(),
                given,
            });
        }
        let (wh, ww) = working_dims(detector.height(), detector.width(), config.prepare.working_size);
        let working = detector.rescaled(wh, ww)?;
        if !same_detector(&working, &self.info.working_detector) {
            return Err(RayembError::PreparedMismatch {
                what: "detector (at the working resolution)",
                prepared: format!("{:?}", self.info.working_detector),
                given: format!("{working:?}"),
            });
        }
        if let Some(rc) = &config.refine {
            let missing: Vec<[usize; 3]> =
                rc.volume_factors().into_iter().filter(|f| !self.refinement.provides(*f)).collect();
            if !missing.is_empty() {
                return Err(RayembError::PreparedMismatch {
                    what: "refinement volumes (block-averaging factors; prepare with this refinement)",
                    prepared: format!("{:?}", self.info.refinement_grids.iter().map(|(f, _)| *f).collect::<Vec<_>>()),
                    given: format!("{missing:?}"),
                });
            }
            let held: Vec<[usize; 3]> = self.refinement.bone_levels().iter().map(|(f, _)| *f).collect();
            let missing: Vec<[usize; 3]> =
                rc.bone_factors().into_iter().filter(|f| !self.refinement.provides_bone(*f)).collect();
            if !missing.is_empty() {
                return Err(RayembError::PreparedMismatch {
                    what: "bone parts of refinement's volumes (levels that fit the bone contrast; prepare with this \
                           refinement)",
                    prepared: format!("{held:?}"),
                    given: format!("{missing:?}"),
                });
            }
        }
        if config.prepare != self.info.config.prepare {
            let json = |c: &PrepareConfig| serde_json::to_string(c).unwrap_or_default();
            return Err(RayembError::PreparedMismatch {
                what: "config's preparation (templates, template_downsample, points, seed, bone_multiplier, working_size)",
                prepared: json(&self.info.config.prepare),
                given: json(&config.prepare),
            });
        }
        Ok(())
    }

    /// Checks that `ct` is the CT it was prepared from (its digest).
    pub fn check_ct(&self, ct: &Volume<f32>) -> Result<(), RayembError> {
        let given = volume_digest(ct);
        if given != self.info.ct_sha256 {
            return Err(RayembError::PreparedMismatch { what: "CT", prepared: self.info.ct_sha256.clone(), given });
        }
        Ok(())
    }

    /// Checks that `bone` is the mask it was prepared with (its digest).
    pub fn check_mask(&self, bone: &Mask) -> Result<(), RayembError> {
        let given = mask_digest(bone);
        if given != self.info.mask_sha256 {
            return Err(RayembError::PreparedMismatch {
                what: "bone mask",
                prepared: self.info.mask_sha256.clone(),
                given,
            });
        }
        Ok(())
    }
}

/// The tensor of refinement's volume block-averaged by `f`.
fn density_name(f: [usize; 3]) -> String {
    format!("density_{}x{}x{}", f[0], f[1], f[2])
}

/// The tensor of the bone part of refinement's volume block-averaged by `f`.
fn bone_name(f: [usize; 3]) -> String {
    format!("density_bone_{}x{}x{}", f[0], f[1], f[2])
}

/// Two detectors that project alike: sizes equal, intrinsics and distance equal to 1e-9 relative.
fn same_detector(a: &Detector, b: &Detector) -> bool {
    let close = |x: f64, y: f64| (x - y).abs() <= 1e-9 * x.abs().max(y.abs()).max(1.0);
    let (ka, kb) = (a.intrinsics(), b.intrinsics());
    a.height() == b.height()
        && a.width() == b.width()
        && a.x_flip() == b.x_flip()
        && close(a.sdd(), b.sdd())
        && ka.iter().zip(kb.iter()).all(|(x, y)| close(*x, *y))
}

/// SHA-256 (hex) of a volume: its dims, its voxel -> world affine and its values.
///
/// ```
/// use rayemb::drr::{Volume, nalgebra::Matrix4};
/// let a = Volume::filled([2, 2, 2], 1.0f32, Matrix4::identity())?;
/// let b = Volume::filled([2, 2, 2], 1.0f32, Matrix4::new_scaling(2.0))?;
/// assert_eq!(rayemb::prepared::volume_digest(&a), rayemb::prepared::volume_digest(&a.clone()));
/// assert_ne!(rayemb::prepared::volume_digest(&a), rayemb::prepared::volume_digest(&b));
/// # Ok::<(), rayemb::drr::DrrError>(())
/// ```
pub fn volume_digest(v: &Volume<f32>) -> String {
    let mut hash = grid_hash(v);
    // In chunks: a CT's bytes are hundreds of MB, one buffer of them is not needed.
    let mut bytes = Vec::with_capacity(4 * 65536);
    for chunk in v.data().chunks(65536) {
        bytes.clear();
        bytes.extend(chunk.iter().flat_map(|x| x.to_le_bytes()));
        hash.update(&bytes);
    }
    hex(&hash.finalize())
}

/// SHA-256 (hex) of a bone mask: its dims, affine and voxels.
pub fn mask_digest(m: &Mask) -> String {
    let mut hash = grid_hash(m);
    let bytes: Vec<u8> = m.data().iter().map(|b| u8::from(*b)).collect();
    hash.update(&bytes);
    hex(&hash.finalize())
}

fn grid_hash<T: Copy>(v: &Volume<T>) -> sha2::Sha256 {
    let mut hash = sha2::Sha256::new();
    for d in v.dims() {
        hash.update((d as u64).to_le_bytes());
    }
    for x in v.voxel_to_world().iter() {
        hash.update(x.to_le_bytes());
    }
    hash
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// A safetensors file's header and where its tensors' bytes are: in memory, or still in the
/// file, read from it tensor by tensor.
struct TensorSource<'a> {
    header: Metadata,
    data: TensorData<'a>,
}

enum TensorData<'a> {
    /// The bytes after the header.
    Memory(&'a [u8]),
    /// The file, the offset of the bytes after its header, and how many there are.
    File { file: std::fs::File, start: u64, len: usize },
}

/// The largest header read from a file (safetensors' own bound).
const MAX_HEADER_BYTES: u64 = 100_000_000;

/// Bytes read from a file at a time into the values' array.
const READ_CHUNK: usize = 1 << 20;

impl TensorSource<'static> {
    /// The header of the safetensors file `file`, its tensors left in it; the reason it is not
    /// one when it is not.
    fn file(mut file: std::fs::File) -> Result<Self, String> {
        use std::io::Read;
        let size = file.metadata().map_err(|e| e.to_string())?.len();
        let mut n = [0u8; 8];
        file.read_exact(&mut n).map_err(|e| format!("not a safetensors file: {e}"))?;
        let n = u64::from_le_bytes(n);
        if n > MAX_HEADER_BYTES || 8 + n > size {
            return Err(format!("not a safetensors file: a header of {n} bytes in a file of {size}"));
        }
        let mut text = vec![0u8; n as usize];
        file.read_exact(&mut text).map_err(|e| format!("not a safetensors file: {e}"))?;
        let header: Metadata =
            serde_json::from_slice(&text).map_err(|e| format!("not a safetensors file: its header: {e}"))?;
        let len = header.data_len();
        if 8 + n + len as u64 != size {
            return Err(format!(
                "not a safetensors file: its header counts {len} bytes of tensors, the file has {}",
                size - 8 - n
            ));
        }
        Ok(Self { header, data: TensorData::File { file, start: 8 + n, len } })
    }
}

impl TensorSource<'_> {
    /// The tensor `name`, checked to be `dtype` of `shape`, converted value by value by `from_le`
    /// (`N` bytes each).
    fn values<T, const N: usize>(
        &mut self,
        name: &str,
        dtype: Dtype,
        shape: &[usize],
        from_le: impl Fn([u8; N]) -> T,
    ) -> Result<Vec<T>, String> {
        let t = self.header.info(name).ok_or_else(|| format!("no tensor {name}"))?;
        if t.dtype != dtype || t.shape != shape {
            return Err(format!("tensor {name} is {:?} {:?}, expected {dtype:?} {shape:?}", t.dtype, t.shape));
        }
        let (begin, end) = t.data_offsets;
        let count = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        let (data_len, bytes) = match &self.data {
            TensorData::Memory(b) => (b.len(), end.checked_sub(begin)),
            TensorData::File { len, .. } => (*len, end.checked_sub(begin)),
        };
        if end > data_len || bytes.is_none() || count.and_then(|c| c.checked_mul(N)) != bytes {
            return Err(format!("tensor {name}: bytes {begin}..{end} do not hold {shape:?} values of {N} bytes"));
        }
        let convert = |chunk: &[u8], out: &mut Vec<T>| {
            out.extend(chunk.chunks_exact(N).map(|c| from_le(c.try_into().unwrap_or([0; N]))));
        };
        let mut out = Vec::with_capacity(count.unwrap_or(0));
        match &mut self.data {
            TensorData::Memory(b) => convert(&b[begin..end], &mut out),
            TensorData::File { file, start, .. } => {
                use std::io::{Read, Seek, SeekFrom};
                file.seek(SeekFrom::Start(*start + begin as u64)).map_err(|e| format!("tensor {name}: {e}"))?;
                let mut buf = vec![0u8; READ_CHUNK.min(end - begin)];
                let mut left = end - begin;
                while left > 0 {
                    let chunk = &mut buf[..left.min(READ_CHUNK)];
                    file.read_exact(chunk).map_err(|e| format!("tensor {name}: {e}"))?;
                    convert(chunk, &mut out);
                    left -= chunk.len();
                }
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use crate::drr::{Phantom, Renderer, Siddon};
    use crate::embed::{Encoder, EncoderConfig, Preprocess};
    use crate::geom::{CArmPose, Camera, TemplateGrid};
    use crate::{Registration, RegistrationConfig};

    fn weights(seed: u64) -> Weights {
        let enc = Encoder::new(EncoderConfig::default().with_input_size(32), seed, &candle_core::Device::Cpu).unwrap();
        Weights { encoder: enc, preprocess: Preprocess::default(), training: serde_json::Value::Null }
    }

    fn config() -> RegistrationConfig {
        // The working size is the 64 px detector's, so that the same C-arm at 256 px shares it.
        RegistrationConfig::default()
            .with_templates(TemplateGrid::default().with_steps(3, 3))
            .with_points(60)
            .with_working_size(64)
    }

    /// Templates embedded with another shift ensemble than the weights' differ, are what the
    /// file holds, and bind the file: a config asking for the weights' ensemble is refused.
    #[test]
    fn the_template_ensemble_is_part_of_the_preparation() {
        let p = Phantom::builder().dims([40, 40, 40]).build().unwrap();
        let det = Detector::square(64, 300.0, 1020.0).unwrap();
        let mut single = config();
        single.prepare.template_ensemble = Some(crate::embed::ShiftEnsemble::none());
        let with = PreparedCt::new(&weights(1), p.hu(), &p.bone_mask(), &det, &config()).unwrap();
        let without = PreparedCt::new(&weights(1), p.hu(), &p.bone_mask(), &det, &single).unwrap();
        assert_eq!(with.templates.len(), without.templates.len()); // 4 px shifts fold into one grid
        assert_ne!(with.templates, without.templates);
        assert!(Registration::from_prepared(weights(1), without.clone(), &det, single).is_ok());
        let err = Registration::from_prepared(weights(1), without, &det, config()).unwrap_err();
        assert!(err.to_string().contains("template_ensemble"), "{err}");
    }

    #[test]
    fn a_saved_prepared_ct_loads_as_it_was_and_registers_as_new_does() {
        let p = Phantom::builder().dims([40, 40, 40]).build().unwrap();
        let det = Detector::square(64, 300.0, 1020.0).unwrap();
        let prepared = PreparedCt::new(&weights(1), p.hu(), &p.bone_mask(), &det, &config()).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.safetensors");
        prepared.save(&path).unwrap();
        let back = PreparedCt::load(&path).unwrap();
        assert_eq!(back.info, prepared.info);
        assert_eq!(back.templates, prepared.templates);
        assert_eq!(back.points, prepared.points);
        assert_eq!(
            (&back.attenuation, &back.bone, &back.refinement),
            (&prepared.attenuation, &prepared.bone, &prepared.refinement)
        );
        assert_eq!(back.refinement.levels().len(), 3); // precise(): 8x8x4, 4x4x2, 2x2x1
        back.check_ct(p.hu()).unwrap();
        back.check_mask(&p.bone_mask()).unwrap();

        let direct = Registration::new(weights(1), p.hu(), &p.bone_mask(), &det, config()).unwrap();
        let loaded = Registration::from_prepared(weights(1), back.clone(), &det, config()).unwrap();
        let truth = CArmPose::new(0.2, -0.1, 0.0, 850.0, p.hu().center()).world_to_camera();
        let density = crate::drr::HuConversion::diffdrr().with_bone_multiplier(2.0).apply(p.hu()).unwrap();
        let xray = Siddon::default().render(&density, &Camera::new(det, truth)).unwrap();
        let (a, b) = (direct.register(&xray), loaded.register(&xray));
        match (a, b) {
            (Ok(a), Ok(b)) => {
                assert_eq!((a.estimate.pose, a.estimate.pnp.pose), (b.estimate.pose, b.estimate.pnp.pose))
            }
            (Err(a), Err(b)) => assert_eq!(a.to_string(), b.to_string()),
            (a, b) => panic!("direct {:?} vs prepared {:?}", a.map(|r| r.estimate.pose), b.map(|r| r.estimate.pose)),
        }
        // The same C-arm at 4x the pixels has the same working detector: the file serves it; a
        // refinement-free or differently searched config too.
        let large = det.rescaled(256, 256).unwrap();
        let c = config().without_refinement();
        Registration::from_prepared(weights(1), back.clone(), &large, c).unwrap();
        // A coarser refinement is made from the stored volumes; one at full resolution is not.
        let coarser = config().with_refine(Some(crate::refine::RefineConfig::default()));
        Registration::from_prepared(weights(1), back.clone(), &det, coarser).unwrap();
        // What it was not made for.
        let mismatch = |r: Result<Registration, RayembError>| match r {
            Err(RayembError::PreparedMismatch { what, .. }) => what,
            other => panic!("expected a mismatch, got {:?}", other.map(|_| ())),
        };
        assert_eq!(mismatch(Registration::from_prepared(weights(2), back.clone(), &det, config())), "weights");
        let other_det = Detector::square(64, 280.0, 1020.0).unwrap();
        assert!(
            mismatch(Registration::from_prepared(weights(1), back.clone(), &other_det, config()))
                .starts_with("detector")
        );
        assert!(
            mismatch(Registration::from_prepared(weights(1), back.clone(), &det, config().with_points(61)))
                .starts_with("config")
        );
        let full = crate::refine::RefineConfig::default()
            .with_levels(vec![crate::refine::Level::new(1, [1, 1, 1], 1.0, 10).unwrap()]);
        assert!(
            mismatch(Registration::from_prepared(weights(1), back.clone(), &det, config().with_refine(Some(full))))
                .starts_with("refinement volumes")
        );
        // Prepared without refinement: no density kept, and refinement refused.
        let bare = PreparedCt::new(&weights(1), p.hu(), &p.bone_mask(), &det, &config().without_refinement()).unwrap();
        assert!(bare.refinement.levels().is_empty());
        assert!(
            mismatch(Registration::from_prepared(weights(1), bare, &det, config())).starts_with("refinement volumes")
        );
        let other = Phantom::builder().dims([40, 40, 40]).seed(9).build().unwrap();
        assert!(matches!(back.check_ct(other.hu()), Err(RayembError::PreparedMismatch { what: "CT", .. })));
        assert!(matches!(
            back.check_mask(&other.bone_mask()),
            Err(RayembError::PreparedMismatch { what: "bone mask", .. })
        ));
    }

    #[test]
    fn bone_parts_for_contrast_matching_are_saved_loaded_and_required() {
        let p = Phantom::builder().dims([40, 40, 40]).build().unwrap();
        let det = Detector::square(64, 300.0, 1020.0).unwrap();
        let matched = config().with_refine(Some(crate::refine::RefineConfig::contrast_matched()));
        let prepared = PreparedCt::new(&weights(1), p.hu(), &p.bone_mask(), &det, &matched).unwrap();
        // The bone part of the full-resolution level: the conversion's, on that level's grid.
        let bone = &prepared.refinement.bone_levels();
        assert_eq!(bone.len(), 1);
        let expected = HuConversion::diffdrr().with_bone_multiplier(2.0).bone_part(p.hu()).unwrap();
        assert_eq!((bone[0].0, &bone[0].1), ([1, 1, 1], &expected));
        assert!(expected.data().iter().any(|v| *v > 0.0));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.safetensors");
        prepared.save(&path).unwrap();
        let back = PreparedCt::load(&path).unwrap();
        assert_eq!((&back.info, &back.refinement), (&prepared.info, &prepared.refinement));
        Registration::from_prepared(weights(1), back, &det, matched.clone()).unwrap();
        // A file prepared for the full resolution without the bone part cannot fit the contrast.
        let full = config().with_refine(Some(crate::refine::RefineConfig::full_resolution()));
        let plain = PreparedCt::new(&weights(1), p.hu(), &p.bone_mask(), &det, &full).unwrap();
        assert!(plain.refinement.bone_levels().is_empty());
        match Registration::from_prepared(weights(1), plain, &det, matched) {
            Err(RayembError::PreparedMismatch { what, .. }) => assert!(what.starts_with("bone parts"), "{what}"),
            other => panic!("expected a mismatch, got {:?}", other.map(|_| ())),
        }
    }

    #[test]
    fn files_that_are_not_prepared_cts_are_refused_by_name() {
        let p = Phantom::builder().dims([24, 24, 24]).build().unwrap();
        let det = Detector::square(32, 300.0, 1020.0).unwrap();
        let c = RegistrationConfig::default().with_templates(TemplateGrid::default().with_steps(2, 2)).with_points(8);
        let prepared = PreparedCt::new(&weights(1), p.hu(), &p.bone_mask(), &det, &c).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.safetensors");
        prepared.save(&path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        // Refused from memory and from a file alike, for the same reason.
        let bad = dir.path().join("bad.safetensors");
        let refused = |b: &[u8]| {
            let reason = |r: Result<PreparedCt, RayembError>| match r {
                Err(RayembError::PreparedFile { reason, .. }) => reason,
                Err(other) => panic!("wrong error {other}"),
                Ok(_) => panic!("accepted"),
            };
            std::fs::write(&bad, b).unwrap();
            let (memory, file) =
                (reason(PreparedCt::from_bytes(b, Path::new("x.safetensors"))), reason(PreparedCt::load(&bad)));
            assert!(!file.is_empty());
            // Both name the file's format or its tensors; a cut header reads as no safetensors file.
            assert_eq!(
                memory.starts_with("not a safetensors file"),
                file.starts_with("not a safetensors file"),
                "{memory} / {file}"
            );
            memory
        };
        // Every cut of the file, a stride of prefixes.
        for n in (0..bytes.len()).step_by(bytes.len() / 97 + 1) {
            refused(&bytes[..n]);
        }
        // Encoder weights.
        assert!(refused(&weights(1).to_bytes().unwrap()).contains("not a prepared CT"));
        // Another format version: the header rewritten with the same length.
        let at = bytes.windows(PREPARED_FORMAT.len()).position(|w| w == PREPARED_FORMAT.as_bytes()).unwrap();
        let mut older = bytes.clone();
        older[at + PREPARED_FORMAT.len() - 1] = b'0';
        assert!(refused(&older).contains("rayemb-prepared-ct-0"));
        // A header claiming more bytes than the file has.
        let mut huge = bytes.clone();
        huge[..8].copy_from_slice(&(bytes.len() as u64).to_le_bytes());
        assert!(refused(&huge).starts_with("not a safetensors file"));
        // A tensor of another shape than the grid it should fill: the header rewritten.
        let points = b"\"shape\":[8,3]";
        let at = bytes.windows(points.len()).position(|w| w == points).unwrap();
        let mut reshaped = bytes.clone();
        reshaped[at..at + points.len()].copy_from_slice(b"\"shape\":[3,8]");
        assert!(refused(&reshaped).contains("tensor points"));
        std::fs::remove_file(&bad).unwrap();
        // A save that cannot write leaves nothing behind.
        let nowhere = dir.path().join("missing").join("p.safetensors");
        assert!(prepared.save(&nowhere).is_err());
        assert!(!nowhere.exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
