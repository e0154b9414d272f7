//! Encoder weights with the hyper-parameters that define them, in one safetensors file.
//!
//! Tensors are the encoder's parameters under their layer names (`stem.conv.weight`,
//! `block2.a.norm.bias`, ...). The safetensors metadata holds `rayemb.format` (this module's
//! version), `rayemb.encoder` (the [`EncoderConfig`] as JSON), `rayemb.preprocess` (the
//! [`Preprocess`] as JSON) and `rayemb.training` (free-form JSON: data, steps, seed, time).
//! Loading checks every name, shape and dtype against the configuration and says what differs.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};

use crate::encoder::{Encoder, EncoderConfig};
use crate::error::EmbedError;
use crate::preprocess::Preprocess;

/// The version of the weights format.
pub const WEIGHTS_FORMAT: &str = "rayemb-encoder-1";

/// The largest weights file read (1 GiB; the default encoder's is 3.4 MB, a checkpoint with its
/// optimiser moments three times that), checked from its size before it is read.
const MAX_WEIGHTS_FILE_BYTES: u64 = 1 << 30;

/// Names of tensors that are not encoder parameters (a checkpoint's optimiser state) start so.
pub const EXTRA_PREFIX: &str = "optimizer.";

/// An encoder with its preprocessing and the record of how it was trained.
///
/// ```
/// use candle_core::Device;
/// use rayemb_embed::{Encoder, EncoderConfig, Preprocess, Weights};
/// let enc = Encoder::new(EncoderConfig::default().with_input_size(32).with_widths([4, 8, 8, 8], 8), 1, &Device::Cpu)?;
/// let w = Weights { encoder: enc, preprocess: Preprocess::default(), training: serde_json::json!({"steps": 0}) };
/// let dir = std::env::temp_dir().join("rayemb-weights-doc");
/// std::fs::create_dir_all(&dir)?;
/// w.save(dir.join("w.safetensors"))?;
/// let back = Weights::load(dir.join("w.safetensors"))?;
/// assert_eq!(back.encoder.config(), w.encoder.config());
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone)]
pub struct Weights {
    /// The encoder.
    pub encoder: Encoder,
    /// How images are prepared for it.
    pub preprocess: Preprocess,
    /// How it was trained (JSON).
    pub training: serde_json::Value,
}

/// Lower-case hex of `bytes`.
fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn weights_err(path: &Path, reason: impl Into<String>) -> EmbedError {
    EmbedError::Weights { path: path.to_path_buf(), reason: reason.into() }
}

impl Weights {
    /// The CT block-averaging factors the encoder was trained with (`downsample` in the training
    /// record, which `rayemb train` writes), if recorded: templates rendered from the CT
    /// averaged the same way look like the training views.
    ///
    /// ```
    /// # use candle_core::Device; use rayemb_embed::{Encoder, EncoderConfig, Preprocess, Weights};
    /// # let enc = Encoder::new(EncoderConfig::default().with_input_size(16).with_widths([4, 4, 4, 4], 4), 1, &Device::Cpu)?;
    /// let mut w = Weights { encoder: enc, preprocess: Preprocess::default(), training: serde_json::json!({"downsample": [2, 2, 1]}) };
    /// assert_eq!(w.trained_downsample(), Some([2, 2, 1]));
    /// w.training = serde_json::json!({"downsample": [2, 2]});
    /// assert_eq!(w.trained_downsample(), None);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn trained_downsample(&self) -> Option<[usize; 3]> {
        serde_json::from_value(self.training.get("downsample")?.clone()).ok()
    }

    /// The block-averaging factors to render templates from a CT of voxel `spacing` (mm) as the
    /// encoder saw its training scenes: the recorded `downsample` when there is one (one CT),
    /// else factors that bring the CT nearest the recorded `template_spacing_mm` (an encoder
    /// trained on varied resolutions), else `None`.
    ///
    /// ```
    /// # use candle_core::Device; use rayemb_embed::{Encoder, EncoderConfig, Preprocess, Weights};
    /// # let enc = Encoder::new(EncoderConfig::default().with_input_size(16).with_widths([4, 4, 4, 4], 4), 1, &Device::Cpu)?;
    /// let w = Weights { encoder: enc, preprocess: Preprocess::default(), training: serde_json::json!({"template_spacing_mm": 2.0}) };
    /// assert_eq!(w.template_downsample_for([0.7, 0.7, 2.5]), Some([3, 3, 1]));
    /// assert_eq!(w.template_downsample_for([3.0, 3.0, 3.0]), Some([1, 1, 1]));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn template_downsample_for(&self, spacing: [f64; 3]) -> Option<[usize; 3]> {
        if let Some(f) = self.trained_downsample() {
            return Some(f);
        }
        let target = self.training.get("template_spacing_mm")?.as_f64()?;
        Some(spacing.map(|s| if s > 0.0 { ((target / s).round() as usize).max(1) } else { 1 }))
    }

    /// The safetensors bytes (parameters and metadata).
    ///
    /// ```
    /// # use candle_core::Device; use rayemb_embed::{Encoder, EncoderConfig, Preprocess, Weights};
    /// # let enc = Encoder::new(EncoderConfig::default().with_input_size(16).with_widths([4, 4, 4, 4], 4), 1, &Device::Cpu)?;
    /// let w = Weights { encoder: enc, preprocess: Preprocess::default(), training: serde_json::Value::Null };
    /// assert!(w.to_bytes()?.len() > 1000);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn to_bytes(&self) -> Result<Vec<u8>, EmbedError> {
        self.to_bytes_with(&[])
    }

    /// A SHA-256 (hex) of what the encoder computes: its configuration, its preprocessing and
    /// every parameter (by name, shape and value), not the training record. Two loads of one
    /// file, or a file and its re-save, have the same fingerprint; a prepared CT records the
    /// fingerprint of the weights its templates were embedded with.
    ///
    /// ```
    /// # use candle_core::Device; use rayemb_embed::{Encoder, EncoderConfig, Preprocess, Weights};
    /// let small = EncoderConfig::default().with_input_size(16).with_widths([4, 4, 4, 4], 4);
    /// let w = |seed| -> Result<Weights, rayemb_embed::EmbedError> {
    ///     Ok(Weights { encoder: Encoder::new(small.clone(), seed, &Device::Cpu)?, preprocess: Preprocess::default(),
    ///                  training: serde_json::json!({"seed": seed}) })
    /// };
    /// let a = w(1)?.fingerprint()?;
    /// assert_eq!(a.len(), 64);
    /// assert_eq!(a, w(1)?.fingerprint()?);
    /// assert_ne!(a, w(2)?.fingerprint()?);
    /// # Ok::<(), rayemb_embed::EmbedError>(())
    /// ```
    pub fn fingerprint(&self) -> Result<String, EmbedError> {
        use sha2::Digest;
        let json =
            |r: serde_json::Result<String>| r.map_err(|e| EmbedError::Training { reason: format!("fingerprint: {e}") });
        let mut hash = sha2::Sha256::new();
        hash.update(json(serde_json::to_string(self.encoder.config()))?.as_bytes());
        hash.update(json(serde_json::to_string(&self.preprocess))?.as_bytes());
        // The parameters are kept sorted by name.
        for (name, var) in &self.encoder.params.vars {
            let t = var.as_tensor();
            hash.update(name.as_bytes());
            for d in t.dims() {
                hash.update((*d as u64).to_le_bytes());
            }
            let bytes: Vec<u8> = t.flatten_all()?.to_vec1::<f32>()?.iter().flat_map(|v| v.to_le_bytes()).collect();
            hash.update(&bytes);
        }
        Ok(hex(&hash.finalize()))
    }

    /// The safetensors bytes with `extra` tensors (names under [`EXTRA_PREFIX`], such as an
    /// optimiser's state in a checkpoint) beside the parameters.
    pub(crate) fn to_bytes_with(&self, extra: &[(String, Tensor)]) -> Result<Vec<u8>, EmbedError> {
        let mut raw: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        let params = self.encoder.params.vars.iter().map(|(n, v)| (n.clone(), v.as_tensor().clone()));
        for (name, t) in params.chain(extra.iter().cloned()) {
            let values = t.flatten_all()?.to_vec1::<f32>()?;
            let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
            raw.push((name.clone(), t.dims().to_vec(), bytes));
        }
        let mut views = Vec::with_capacity(raw.len());
        for (name, shape, bytes) in &raw {
            let view = TensorView::new(Dtype::F32, shape.clone(), bytes)
                .map_err(|e| EmbedError::Training { reason: format!("tensor {name}: {e}") })?;
            views.push((name.clone(), view));
        }
        let json =
            |r: serde_json::Result<String>| r.map_err(|e| EmbedError::Training { reason: format!("metadata: {e}") });
        let mut meta = HashMap::new();
        meta.insert("rayemb.format".to_string(), WEIGHTS_FORMAT.to_string());
        meta.insert("rayemb.encoder".to_string(), json(serde_json::to_string(self.encoder.config()))?);
        meta.insert("rayemb.preprocess".to_string(), json(serde_json::to_string(&self.preprocess))?);
        meta.insert("rayemb.training".to_string(), self.training.to_string());
        safetensors::serialize(views, Some(meta))
            .map_err(|e| EmbedError::Training { reason: format!("serialise: {e}") })
    }

    /// Writes the weights; the file appears complete or not at all (written beside it, then
    /// renamed).
    ///
    /// See [`Weights`] for an example.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), EmbedError> {
        self.save_with(path.as_ref(), &[])
    }

    /// [`save`](Self::save) with extra tensors (see `to_bytes_with`).
    pub(crate) fn save_with(&self, path: &Path, extra: &[(String, Tensor)]) -> Result<(), EmbedError> {
        let bytes = self.to_bytes_with(extra)?;
        rayemb_image::write_atomically(path, "weights path", |tmp| {
            std::fs::write(tmp, &bytes).map_err(|e| rayemb_image::ImageError::Io { path: tmp.into(), source: e })
        })?;
        Ok(())
    }

    /// Reads weights written by [`save`](Self::save), on the CPU (every kernel of the encoder
    /// is a CPU kernel).
    ///
    /// ```
    /// let err = rayemb_embed::Weights::load("no/such.safetensors").unwrap_err();
    /// assert!(err.to_string().contains("no/such.safetensors"));
    /// ```
    pub fn load(path: impl AsRef<Path>) -> Result<Self, EmbedError> {
        Ok(Self::load_with_extra(path.as_ref(), &Device::Cpu)?.0)
    }

    /// [`load`](Self::load), also returning the extra tensors (see `to_bytes_with`).
    pub(crate) fn load_with_extra(path: &Path, device: &Device) -> Result<(Self, HashMap<String, Tensor>), EmbedError> {
        let size = std::fs::metadata(path).map_err(|e| EmbedError::Io { path: path.to_path_buf(), source: e })?.len();
        if size > MAX_WEIGHTS_FILE_BYTES {
            return Err(weights_err(
                path,
                format!("the file is {size} bytes, more than the {MAX_WEIGHTS_FILE_BYTES} of any encoder rayemb reads"),
            ));
        }
        let bytes = std::fs::read(path).map_err(|e| EmbedError::Io { path: path.to_path_buf(), source: e })?;
        Self::parse(&bytes, path, device)
    }

    /// The default encoder, carried inside the crates (`rayemb-weights`): trained across CTs
    /// with anatomy augmentation, on DRRs and on physically simulated X-rays; the one the
    /// `rayemb` command uses when given no `--weights`.
    /// A patient of its own can still gain from fine-tuning it (`rayemb train --init`).
    ///
    /// ```
    /// let w = rayemb_embed::Weights::default_patient_wide()?;
    /// assert_eq!(w.encoder.config().embedding_dim, 32);
    /// # Ok::<(), rayemb_embed::EmbedError>(())
    /// ```
    #[cfg(feature = "default-weights")]
    pub fn default_patient_wide() -> Result<Self, EmbedError> {
        Self::from_bytes(rayemb_weights::PATIENT_WIDE, Path::new("<default patient-wide weights>"))
    }

    /// Reads weights from bytes, on the CPU; `path` names them in errors.
    ///
    /// ```
    /// let err = rayemb_embed::Weights::from_bytes(b"junk", "x".as_ref()).unwrap_err();
    /// assert!(matches!(err, rayemb_embed::EmbedError::Weights { .. }));
    /// ```
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, EmbedError> {
        Ok(Self::parse(bytes, path, &Device::Cpu)?.0)
    }

    fn parse(bytes: &[u8], path: &Path, device: &Device) -> Result<(Self, HashMap<String, Tensor>), EmbedError> {
        let (_, header) =
            SafeTensors::read_metadata(bytes).map_err(|e| weights_err(path, format!("not safetensors: {e}")))?;
        let meta = header.metadata().clone().unwrap_or_default();
        let get = |k: &str| meta.get(k).ok_or_else(|| weights_err(path, format!("metadata has no `{k}`")));
        let format = get("rayemb.format")?;
        if format != WEIGHTS_FORMAT {
            return Err(weights_err(path, format!("format `{format}`, this build reads `{WEIGHTS_FORMAT}`")));
        }
        let config: EncoderConfig = serde_json::from_str(get("rayemb.encoder")?)
            .map_err(|e| weights_err(path, format!("rayemb.encoder: {e}")))?;
        let preprocess: Preprocess = serde_json::from_str(get("rayemb.preprocess")?)
            .map_err(|e| weights_err(path, format!("rayemb.preprocess: {e}")))?;
        let training = meta.get("rayemb.training").and_then(|t| serde_json::from_str(t).ok()).unwrap_or_default();
        let encoder = Encoder::new(config, 0, device)?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| weights_err(path, format!("not safetensors: {e}")))?;
        let mut names: Vec<String> =
            st.names().into_iter().filter(|n| !n.starts_with(EXTRA_PREFIX)).map(String::from).collect();
        names.sort();
        let expected: Vec<&String> = encoder.params.vars.keys().collect();
        let missing: Vec<&&String> = expected.iter().filter(|n| !names.contains(n)).collect();
        let unexpected: Vec<&String> = names.iter().filter(|n| !encoder.params.vars.contains_key(*n)).collect();
        if !missing.is_empty() || !unexpected.is_empty() {
            return Err(weights_err(
                path,
                format!("do not match the configuration: missing {missing:?}, unexpected {unexpected:?}"),
            ));
        }
        for (name, var) in &encoder.params.vars {
            let view = st.tensor(name).map_err(|e| weights_err(path, format!("{name}: {e}")))?;
            if view.dtype() != Dtype::F32 {
                return Err(weights_err(path, format!("{name} is {:?}, expected F32", view.dtype())));
            }
            if view.shape() != var.as_tensor().dims() {
                return Err(weights_err(
                    path,
                    format!(
                        "{name} has shape {:?}, the configuration needs {:?}",
                        view.shape(),
                        var.as_tensor().dims()
                    ),
                ));
            }
            let values: Vec<f32> =
                view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(weights_err(path, format!("{name} holds a non-finite value at {i}")));
            }
            var.set(&Tensor::from_vec(values, view.shape(), device)?)?;
        }
        let mut extra = HashMap::new();
        for name in st.names().into_iter().filter(|n| n.starts_with(EXTRA_PREFIX)) {
            let view = st.tensor(name).map_err(|e| weights_err(path, format!("{name}: {e}")))?;
            if view.dtype() != Dtype::F32 {
                return Err(weights_err(path, format!("{name} is {:?}, expected F32", view.dtype())));
            }
            let values: Vec<f32> =
                view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            extra.insert(name.to_string(), Tensor::from_vec(values, view.shape(), device)?);
        }
        Ok((Self { encoder, preprocess, training }, extra))
    }
}
