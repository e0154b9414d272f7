//! The ray-embedding encoder: a small feature-pyramid CNN that maps a grayscale X-ray or DRR to
//! a D-dimensional embedding per pixel (at stride 4, or 2, interpolated to pixels).

use candle_core::{Device, Result, Tensor};
use serde::{Deserialize, Serialize};

use rayemb_image::OutsideFov;

use crate::contrast::LocalContrast;
use crate::ensemble::{ShiftEnsemble, add_shifted_back, shifted};
use crate::error::EmbedError;
use crate::layers::{ConvBlock, Dense, Params, Patchify, Residual, add_upsampled, interpolation_matrix};

/// The hyper-parameters that define an encoder's weights. Defaults: D = 32 embeddings from
/// 128 x 128 inputs, widths 16-32-64-128-128 over strides 1-2-4-8-16, a 64-wide feature pyramid
/// summed top-down to stride 4, group norm with 4 groups (about 0.86 M parameters).
///
/// ```
/// use rayemb_embed::EncoderConfig;
/// let c = EncoderConfig::default().with_embedding_dim(16);
/// assert_eq!((c.embedding_dim, c.input_size), (16, 128));
/// ```
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct EncoderConfig {
    /// D, the embedding dimension.
    pub embedding_dim: usize,
    /// Side of the square input image (pixels, a multiple of 16).
    pub input_size: usize,
    /// Channels at strides 1, 2, 4, 8 (stride 16 reuses the last).
    pub widths: [usize; 4],
    /// Channels of the feature pyramid and head.
    pub fpn_width: usize,
    /// Groups of every group norm (must divide every width).
    pub groups: usize,
    /// Pixels per raw embedding cell: 4 (the pyramid ends at stride 4) or 2 (one more pyramid
    /// level, fed by the stride-2 stage, for finer landmarks). Weights saved before this field
    /// existed read as 4.
    #[serde(default = "default_stride")]
    pub output_stride: usize,
    /// A second input channel beside the intensities: their local contrast
    /// ([`LocalContrast`]), which scatter's fog and the body beyond a scan's ends change
    /// little. `None` (the default, and weights saved before the field existed): the
    /// intensities alone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub local_contrast: Option<LocalContrast>,
    /// What the encoder was shown outside an X-ray's field of view, in training and so at
    /// registration ([`OutsideFov`]). Weights saved before this field existed read as
    /// [`OutsideFov::Lowest`], the flat plateau they were trained with.
    #[serde(default, skip_serializing_if = "is_lowest")]
    pub outside_fov: OutsideFov,
}

fn is_lowest(fill: &OutsideFov) -> bool {
    *fill == OutsideFov::Lowest
}

fn default_stride() -> usize {
    4
}

impl Default for EncoderConfig {
    fn default() -> Self {
        Self {
            embedding_dim: 32,
            input_size: 128,
            widths: [16, 32, 64, 128],
            fpn_width: 64,
            groups: 4,
            output_stride: default_stride(),
            local_contrast: None,
            outside_fov: OutsideFov::Lowest,
        }
    }
}

impl EncoderConfig {
    /// Sets D (default `32`).
    pub fn with_embedding_dim(mut self, d: usize) -> Self {
        self.embedding_dim = d;
        self
    }

    /// Sets the input size (default `128`).
    pub fn with_input_size(mut self, size: usize) -> Self {
        self.input_size = size;
        self
    }

    /// Sets the widths at strides 1, 2, 4 and 8 and of the pyramid.
    ///
    /// ```
    /// let c = rayemb_embed::EncoderConfig::default().with_widths([8, 16, 32, 64], 32);
    /// assert_eq!(c.fpn_width, 32);
    /// ```
    pub fn with_widths(mut self, widths: [usize; 4], fpn_width: usize) -> Self {
        self.widths = widths;
        self.fpn_width = fpn_width;
        self
    }

    /// Sets the output stride (2 or 4 pixels per embedding cell) (default `4`).
    pub fn with_output_stride(mut self, stride: usize) -> Self {
        self.output_stride = stride;
        self
    }

    /// Sets the local-contrast channel (default `None`).
    ///
    /// ```
    /// use rayemb_embed::{EncoderConfig, LocalContrast};
    /// let c = EncoderConfig::default().with_local_contrast(Some(LocalContrast::default()));
    /// assert_eq!(c.input_channels(), 2);
    /// ```
    pub fn with_local_contrast(mut self, local_contrast: Option<LocalContrast>) -> Self {
        self.local_contrast = local_contrast;
        self
    }

    /// Sets what the encoder is shown outside the field of view (default
    /// [`OutsideFov::Lowest`]).
    ///
    /// ```
    /// use rayemb_embed::EncoderConfig;
    /// use rayemb_image::OutsideFov;
    /// let c = EncoderConfig::default().with_outside_fov(OutsideFov::Nearest);
    /// assert_eq!(c.outside_fov, OutsideFov::Nearest);
    /// ```
    pub fn with_outside_fov(mut self, outside_fov: OutsideFov) -> Self {
        self.outside_fov = outside_fov;
        self
    }

    /// Channels the stem reads: the intensities, and their local contrast when
    /// [`local_contrast`](Self::local_contrast) is set.
    pub fn input_channels(&self) -> usize {
        1 + usize::from(self.local_contrast.is_some())
    }

    /// The stride of the encoder's raw output (pixels per embedding cell).
    ///
    /// ```
    /// assert_eq!(rayemb_embed::EncoderConfig::default().output_stride(), 4);
    /// ```
    pub fn output_stride(&self) -> usize {
        self.output_stride
    }

    /// Checks that the sizes fit together.
    ///
    /// ```
    /// assert!(rayemb_embed::EncoderConfig::default().with_input_size(100).validate().is_err());
    /// ```
    pub fn validate(&self) -> std::result::Result<(), EmbedError> {
        let bad = |reason: String| Err(EmbedError::Config { reason });
        if self.embedding_dim == 0 {
            return bad("embedding_dim must be > 0".into());
        }
        if self.input_size == 0 || !self.input_size.is_multiple_of(16) {
            return bad(format!("input_size {} is not a positive multiple of 16", self.input_size));
        }
        if self.output_stride != 2 && self.output_stride != 4 {
            return bad(format!("output_stride {} is not 2 or 4", self.output_stride));
        }
        if let Some(lc) = &self.local_contrast {
            lc.validate()?;
        }
        if self.groups == 0 || self.widths.iter().chain([&self.fpn_width]).any(|w| *w == 0 || w % self.groups != 0) {
            return bad(format!(
                "groups {} must divide every width {:?} and {}",
                self.groups, self.widths, self.fpn_width
            ));
        }
        Ok(())
    }
}

/// The encoder: weights and the layers built from them.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use rayemb_embed::{Encoder, EncoderConfig};
/// let enc = Encoder::new(EncoderConfig::default().with_input_size(32), 0, &Device::Cpu)?;
/// let x = Tensor::zeros((2, 32, 32), candle_core::DType::F32, &Device::Cpu)?;
/// assert_eq!(enc.forward(&x)?.dims(), &[2, 8, 8, 32]);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone)]
pub struct Encoder {
    config: EncoderConfig,
    pub(crate) params: Params,
    stem: ConvBlock,
    down: Vec<Patchify>,
    down_norm: Vec<crate::layers::GroupNorm>,
    blocks: Vec<Residual>,
    lateral: [Dense; 3],
    head: ConvBlock,
    fine: Option<FineLevel>,
    out: Dense,
}

/// The stem convolution's weights (`9 · C x width`, C the input channels).
const STEM_WEIGHT: &str = "stem.conv.weight";

/// The stride-2 pyramid level of an `output_stride = 2` encoder: the stride-2 stage's lateral
/// projection plus the upsampled stride-4 head, then a narrower 3x3 block (the widest layer at
/// this resolution, so it is kept at half the pyramid's width).
#[derive(Debug, Clone)]
struct FineLevel {
    lateral: Dense,
    block: ConvBlock,
}

impl Encoder {
    /// A freshly initialised encoder (He-normal weights from `seed`).
    ///
    /// ```
    /// # use candle_core::Device; use rayemb_embed::{Encoder, EncoderConfig};
    /// let a = Encoder::new(EncoderConfig::default(), 7, &Device::Cpu)?;
    /// assert!(a.num_parameters() > 500_000);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn new(config: EncoderConfig, seed: u64, device: &Device) -> std::result::Result<Self, EmbedError> {
        if !device.is_cpu() {
            return Err(EmbedError::UnsupportedDevice { device: format!("{:?}", device.location()) });
        }
        config.validate()?;
        let mut p = Params::new(seed, device);
        let [w0, w1, w2, w3] = config.widths;
        let (g, f) = (config.groups, config.fpn_width);
        let stem = ConvBlock::new(&mut p, "stem", config.input_channels(), w0, g)?;
        let ins = [w0, w1, w2, w3];
        let outs = [w1, w2, w3, w3];
        let mut down = Vec::new();
        let mut down_norm = Vec::new();
        let mut blocks = Vec::new();
        for s in 0..4 {
            down.push(Patchify::new(&mut p, &format!("down{s}"), 2, ins[s], outs[s])?);
            down_norm.push(crate::layers::GroupNorm::new(&mut p, &format!("down{s}.norm"), outs[s], g)?);
            blocks.push(Residual::new(&mut p, &format!("block{s}"), outs[s], g)?);
        }
        let lateral = [
            Dense::new(&mut p, "fpn.lateral4", w2, f)?,
            Dense::new(&mut p, "fpn.lateral8", w3, f)?,
            Dense::new(&mut p, "fpn.lateral16", w3, f)?,
        ];
        let head = ConvBlock::new(&mut p, "head", f, f, g)?;
        let (fine, out_width) = if config.output_stride == 2 {
            let half = (f / 2).max(g);
            let fine = FineLevel {
                lateral: Dense::new(&mut p, "fpn.lateral2", w1, f)?,
                block: ConvBlock::new(&mut p, "head.fine", f, half, g)?,
            };
            (Some(fine), half)
        } else {
            (None, f)
        };
        let out = Dense::new(&mut p, "head.out", out_width, config.embedding_dim)?;
        Ok(Self { config, params: p, stem, down, down_norm, blocks, lateral, head, fine, out })
    }

    /// Its hyper-parameters.
    ///
    /// ```
    /// # use candle_core::Device; use rayemb_embed::{Encoder, EncoderConfig};
    /// let e = Encoder::new(EncoderConfig::default(), 0, &Device::Cpu)?;
    /// assert_eq!(e.config().embedding_dim, 32);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn config(&self) -> &EncoderConfig {
        &self.config
    }

    /// This encoder, with the same weights, trained from here on (and so used) with `outside_fov`
    /// outside the field of view ([`EncoderConfig::outside_fov`]).
    ///
    /// ```
    /// # use candle_core::Device; use rayemb_embed::{Encoder, EncoderConfig};
    /// use rayemb_image::OutsideFov;
    /// let e = Encoder::new(EncoderConfig::default().with_input_size(16), 0, &Device::Cpu)?;
    /// assert_eq!(e.with_outside_fov(OutsideFov::Nearest).config().outside_fov, OutsideFov::Nearest);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn with_outside_fov(&self, outside_fov: OutsideFov) -> Self {
        let mut out = self.clone();
        out.config.outside_fov = outside_fov;
        out
    }

    /// This encoder with the local-contrast channel added ([`EncoderConfig::local_contrast`]),
    /// computing at first exactly what it computes now: the new channel's stem weights are zero,
    /// for fine-tuning to learn what to read from it. Errors: it has the channel already, or
    /// `local_contrast` is invalid.
    ///
    /// ```
    /// # use candle_core::{Device, Tensor}; use rayemb_embed::{Encoder, EncoderConfig, LocalContrast};
    /// let e = Encoder::new(EncoderConfig::default().with_input_size(16), 0, &Device::Cpu)?;
    /// let two = e.with_local_contrast(LocalContrast::default())?;
    /// let x = Tensor::rand(0f32, 1f32, (1, 16, 16), &Device::Cpu)?;
    /// let d = (e.forward(&x)? - two.forward(&x)?)?.abs()?.max_all()?.to_scalar::<f32>()?;
    /// assert!(d < 1e-5 && two.num_parameters() > e.num_parameters());
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn with_local_contrast(&self, local_contrast: LocalContrast) -> std::result::Result<Self, EmbedError> {
        if self.config.local_contrast.is_some() {
            return Err(EmbedError::Config { reason: "the encoder has a local-contrast channel already".into() });
        }
        let config = self.config.clone().with_local_contrast(Some(local_contrast));
        let device = self.device();
        let out = Self::new(config, 0, &device)?;
        for (name, var) in &out.params.vars {
            let old =
                self.params.vars.get(name).ok_or_else(|| EmbedError::Config {
                    reason: format!("parameter {name} missing from the encoder"),
                })?;
            if name == STEM_WEIGHT {
                // Rows are tap-major (`tap · C + channel`): the intensity rows keep their
                // weights, the local-contrast rows start at zero.
                let (rows, cols) = old.as_tensor().dims2()?;
                let w: Vec<f32> = old.as_tensor().flatten_all()?.to_vec1()?;
                let mut padded = vec![0f32; 2 * rows * cols];
                for tap in 0..rows {
                    padded[2 * tap * cols..(2 * tap + 1) * cols].copy_from_slice(&w[tap * cols..(tap + 1) * cols]);
                }
                var.set(&Tensor::from_vec(padded, (2 * rows, cols), &device)?)?;
            } else {
                var.set(old.as_tensor())?;
            }
        }
        Ok(out)
    }

    /// The number of trainable scalars.
    ///
    /// ```
    /// # use candle_core::Device; use rayemb_embed::{Encoder, EncoderConfig};
    /// let e = Encoder::new(EncoderConfig::default().with_widths([4, 8, 8, 8], 8), 0, &Device::Cpu)?;
    /// assert!(e.num_parameters() < 20_000);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn num_parameters(&self) -> usize {
        self.params.vars.values().map(|v| v.as_tensor().elem_count()).sum()
    }

    /// The raw embeddings: `images` (`B x H x W`, f32, normalised to about `[0, 1]`) to
    /// `B x H/s x W/s x D` for the output stride `s`. Cell `(i, j)` covers pixels
    /// `[s j, s j + s) x [s i, s i + s)`.
    ///
    /// ```
    /// # use candle_core::{Device, Tensor}; use rayemb_embed::{Encoder, EncoderConfig};
    /// let e = Encoder::new(EncoderConfig::default().with_input_size(16), 0, &Device::Cpu)?;
    /// let x = Tensor::ones((1, 16, 16), candle_core::DType::F32, &Device::Cpu)?;
    /// assert_eq!(e.forward(&x)?.dims(), &[1, 4, 4, 32]);
    /// let fine = Encoder::new(EncoderConfig::default().with_input_size(16).with_output_stride(2), 0, &Device::Cpu)?;
    /// assert_eq!(fine.forward(&x)?.dims(), &[1, 8, 8, 32]);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let (b, h, w) = images.dims3()?;
        let input = match &self.config.local_contrast {
            None => images.reshape((b, h, w, 1))?,
            Some(lc) => Tensor::stack(&[images.clone(), lc.apply(images)?], 3)?,
        };
        let x = self.stem.forward(&input)?;
        let mut x = x;
        let mut levels = Vec::with_capacity(4);
        for s in 0..4 {
            x = self.down_norm[s].forward(&self.down[s].forward(&x)?, true)?;
            x = self.blocks[s].forward(&x)?;
            levels.push(x.clone());
        }
        // levels: strides 2, 4, 8, 16. Top-down: 16 -> 8 -> 4.
        let p16 = self.lateral[2].forward(&levels[3])?;
        let p8 = add_upsampled(&self.lateral[1].forward(&levels[2])?, &p16)?;
        let p4 = add_upsampled(&self.lateral[0].forward(&levels[1])?, &p8)?;
        let h4 = self.head.forward(&p4)?;
        match &self.fine {
            Some(fine) => {
                let p2 = add_upsampled(&fine.lateral.forward(&levels[0])?, &h4)?;
                self.out.forward(&fine.block.forward(&p2)?)
            }
            None => self.out.forward(&h4),
        }
    }

    /// Interpolates raw embeddings (`B x h x w x D`) bilinearly to `B x H x W x D` pixel
    /// embeddings (pixel centres at `c + 0.5`, cells at stride `H / h`), as two matrix products
    /// so that gradients flow through it.
    ///
    /// ```
    /// # use candle_core::{Device, Tensor}; use rayemb_embed::Encoder;
    /// let raw = Tensor::ones((1, 4, 4, 3), candle_core::DType::F32, &Device::Cpu)?;
    /// let px = Encoder::upsample_to_pixels(&raw, 16, 16)?;
    /// assert_eq!(px.dims(), &[1, 16, 16, 3]);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn upsample_to_pixels(raw: &Tensor, height: usize, width: usize) -> Result<Tensor> {
        let (b, h, w, d) = raw.dims4()?;
        let dev = raw.device();
        let ah = interpolation_matrix(height, h, dev)?; // H x h
        let aw = interpolation_matrix(width, w, dev)?; // W x w
        // Rows: (H x h) . (h x (b w d)) after moving h first.
        let x = raw.permute((1, 0, 2, 3))?.reshape((h, b * w * d))?;
        let x = ah.matmul(&x)?.reshape((height, b, w, d))?.permute((1, 0, 2, 3))?; // b H w d
        let x = x.permute((0, 1, 3, 2))?.reshape((b * height * d, w))?; // (b H d) x w
        let x = x.matmul(&aw.t()?)?.reshape((b, height, d, width))?;
        x.permute((0, 1, 3, 2))?.contiguous()
    }

    /// Inference: the raw embeddings (`h x w x D` per image, `h = w = input_size / output_stride`,
    /// interleaved, row-major cells) of preprocessed `input_size x input_size` images, in
    /// batches of `batch` (memory), without recording gradients.
    ///
    /// ```
    /// # use candle_core::Device; use rayemb_embed::{Encoder, EncoderConfig};
    /// let e = Encoder::new(EncoderConfig::default().with_input_size(16), 0, &Device::Cpu)?;
    /// let img = vec![0.5f32; 16 * 16];
    /// let raw = e.embed_raw(&[&img, &img], 8)?;
    /// assert_eq!(raw.len(), 2 * 4 * 4 * 32);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn embed_raw(&self, images: &[&[f32]], batch: usize) -> std::result::Result<Vec<f32>, EmbedError> {
        let s = self.config.input_size;
        let dev = self.device();
        let mut out = Vec::new();
        for chunk in images.chunks(batch.max(1)) {
            let mut flat = Vec::with_capacity(chunk.len() * s * s);
            for (i, img) in chunk.iter().enumerate() {
                if img.len() != s * s {
                    return Err(EmbedError::Image {
                        reason: format!("image {i} has {} values, the encoder takes {s} x {s}", img.len()),
                    });
                }
                if img.iter().any(|v| !v.is_finite()) {
                    return Err(EmbedError::Image { reason: format!("image {i} has non-finite pixels") });
                }
                flat.extend_from_slice(img);
            }
            let x = Tensor::from_vec(flat, (chunk.len(), s, s), &dev)?;
            out.extend(self.forward(&x)?.detach().flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    }

    /// Inference on images larger than the input size, as an encoder trained with zoom
    /// ([`crate::TrainConfig::zoom`]) sees them: each `side x side` image (`side` a multiple of
    /// the input size `s`) is cut into windows of `s x s` overlapping by half (`2 side / s - 1`
    /// per axis), each min-max normalised as training windows are, and every cell of the
    /// `side / output_stride` grid is read from the window whose centre is nearest, away from
    /// window borders. Returns raw cells as [`embed_raw`](Self::embed_raw) does; `side == s` is
    /// `embed_raw` itself.
    ///
    /// ```
    /// # use candle_core::Device; use rayemb_embed::{Encoder, EncoderConfig};
    /// let e = Encoder::new(EncoderConfig::default().with_input_size(16), 0, &Device::Cpu)?;
    /// let img: Vec<f32> = (0..32 * 32).map(|i| (i % 7) as f32).collect();
    /// let raw = e.embed_raw_windows(&[&img], 32, 8)?;
    /// assert_eq!(raw.len(), 8 * 8 * 32);
    /// assert!(e.embed_raw_windows(&[&img], 24, 8).is_err()); // not a multiple of 16
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn embed_raw_windows(
        &self,
        images: &[&[f32]],
        side: usize,
        batch: usize,
    ) -> std::result::Result<Vec<f32>, EmbedError> {
        let s = self.config.input_size;
        if side == s {
            return self.embed_raw(images, batch);
        }
        if side < s || !side.is_multiple_of(s) {
            return Err(EmbedError::Image { reason: format!("side {side} is not a multiple of the input size {s}") });
        }
        let (step, per_axis) = (s / 2, 2 * side / s - 1);
        let (h, d) = (s / self.config.output_stride(), self.config.embedding_dim);
        let (big, half) = (side / self.config.output_stride(), h / 2);
        // The window that holds cell `c` (of the big grid) nearest its centre.
        let owner = |c: usize| -> usize {
            let k = ((c as f64 + 0.5 - h as f64 / 2.0) / half as f64).round();
            k.clamp(0.0, (per_axis - 1) as f64) as usize
        };
        let mut out = vec![0f32; images.len() * big * big * d];
        for (i, img) in images.iter().enumerate() {
            if img.len() != side * side {
                return Err(EmbedError::Image {
                    reason: format!("image {i} has {} values, expected {side} x {side}", img.len()),
                });
            }
            let windows = (0..per_axis * per_axis)
                .map(|k| crate::preprocess::window(img, side, ((k / per_axis) * step, (k % per_axis) * step), s))
                .collect::<std::result::Result<Vec<_>, _>>()?;
            let refs: Vec<&[f32]> = windows.iter().map(Vec::as_slice).collect();
            let raw = self.embed_raw(&refs, batch)?;
            let dst = &mut out[i * big * big * d..(i + 1) * big * big * d];
            for r in 0..big {
                let kr = owner(r);
                for c in 0..big {
                    let kc = owner(c);
                    let (wr, wc) = (r - kr * half, c - kc * half);
                    let src = ((kr * per_axis + kc) * h * h + wr * h + wc) * d;
                    dst[(r * big + c) * d..(r * big + c + 1) * d].copy_from_slice(&raw[src..src + d]);
                }
            }
        }
        Ok(out)
    }

    /// Raw embeddings of preprocessed `side x side` images under a shift ensemble: for each
    /// image and each of `ensemble`'s shifts (image-major), the raw cells of the shifted copy
    /// ([`embed_raw_windows`](Self::embed_raw_windows)). Read them with
    /// [`sample_raw_ensemble`](Self::sample_raw_ensemble); [`ShiftEnsemble::none`] is
    /// `embed_raw_windows` itself.
    ///
    /// ```
    /// # use candle_core::Device; use rayemb_embed::{Encoder, EncoderConfig, ShiftEnsemble};
    /// let e = Encoder::new(EncoderConfig::default().with_input_size(16), 0, &Device::Cpu)?;
    /// let img: Vec<f32> = (0..16 * 16).map(|i| (i % 5) as f32).collect();
    /// let raw = e.embed_raw_ensemble(&[&img], 16, ShiftEnsemble::default(), 8)?;
    /// assert_eq!(raw.len(), 9 * 4 * 4 * 32);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn embed_raw_ensemble(
        &self,
        images: &[&[f32]],
        side: usize,
        ensemble: ShiftEnsemble,
        batch: usize,
    ) -> std::result::Result<Vec<f32>, EmbedError> {
        if ensemble.passes() == 1 {
            return self.embed_raw_windows(images, side, batch);
        }
        let mut copies = Vec::with_capacity(images.len() * ensemble.passes());
        for (i, img) in images.iter().enumerate() {
            if img.len() != side * side {
                return Err(EmbedError::Image {
                    reason: format!("image {i} has {} values, expected {side} x {side}", img.len()),
                });
            }
            copies.extend(ensemble.shifts().into_iter().map(|s| shifted(img, side, s)));
        }
        let refs: Vec<&[f32]> = copies.iter().map(Vec::as_slice).collect();
        self.embed_raw_windows(&refs, side, batch)
    }

    /// Pixel embeddings (`side x side x D`) of one preprocessed `side x side` image embedded in
    /// windows ([`embed_raw_windows`](Self::embed_raw_windows)), upsampled to pixels, and
    /// averaged over `ensemble`'s shifted copies, each moved back.
    ///
    /// ```
    /// # use candle_core::Device; use rayemb_embed::{Encoder, EncoderConfig, ShiftEnsemble};
    /// let e = Encoder::new(EncoderConfig::default().with_input_size(16), 0, &Device::Cpu)?;
    /// let px = e.embed_pixels_ensemble(&vec![0.5f32; 32 * 32], 32, ShiftEnsemble::default())?;
    /// assert_eq!(px.len(), 32 * 32 * 32);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn embed_pixels_ensemble(
        &self,
        image: &[f32],
        side: usize,
        ensemble: ShiftEnsemble,
    ) -> std::result::Result<Vec<f32>, EmbedError> {
        let (h, d, m) = (side / self.config.output_stride(), self.config.embedding_dim, ensemble.passes());
        let raw = self.embed_raw_ensemble(&[image], side, ensemble, 8)?;
        let raw = Tensor::from_vec(raw, (m, h, h, d), &self.device())?;
        let maps = Self::upsample_to_pixels(&raw, side, side)?.flatten_all()?.to_vec1::<f32>()?;
        if m == 1 {
            return Ok(maps);
        }
        let mut out = vec![0f32; side * side * d];
        for (map, s) in maps.chunks_exact(side * side * d).zip(ensemble.shifts()) {
            add_shifted_back(map, (side, side, d), s, 1.0 / m as f32, &mut out);
        }
        Ok(out)
    }

    /// Pixel embeddings (`side x side x D`) of one preprocessed `side x side` image embedded in
    /// windows ([`embed_raw_windows`](Self::embed_raw_windows)), upsampled to pixels: the
    /// encoder alone, [`embed_pixels_ensemble`](Self::embed_pixels_ensemble) with
    /// [`ShiftEnsemble::none`].
    ///
    /// ```
    /// # use candle_core::Device; use rayemb_embed::{Encoder, EncoderConfig};
    /// let e = Encoder::new(EncoderConfig::default().with_input_size(16), 0, &Device::Cpu)?;
    /// assert_eq!(e.embed_pixels_windows(&vec![0.5f32; 32 * 32], 32)?.len(), 32 * 32 * 32);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn embed_pixels_windows(&self, image: &[f32], side: usize) -> std::result::Result<Vec<f32>, EmbedError> {
        self.embed_pixels_ensemble(image, side, ShiftEnsemble::none())
    }

    /// Inference: pixel embeddings (`input_size x input_size x D`, interleaved, row-major
    /// pixels) of one preprocessed image: [`forward`](Self::forward), then
    /// [`upsample_to_pixels`](Self::upsample_to_pixels).
    ///
    /// ```
    /// # use candle_core::Device; use rayemb_embed::{Encoder, EncoderConfig};
    /// let e = Encoder::new(EncoderConfig::default().with_input_size(16), 0, &Device::Cpu)?;
    /// assert_eq!(e.embed_pixels(&vec![0.5f32; 256])?.len(), 256 * 32);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn embed_pixels(&self, image: &[f32]) -> std::result::Result<Vec<f32>, EmbedError> {
        self.embed_pixels_windows(image, self.config.input_size)
    }

    /// Writes into `out` (`D` values) the embedding at pixel position `(u, v)` (pixel frame of
    /// the `input_size` image), read bilinearly from one image's raw cells (`h x w x D`, as
    /// [`embed_raw`](Self::embed_raw) returns) with the cell centres and clamping of
    /// [`crate::bilinear_sampling_matrix`]. No allocation: banks read millions of these.
    ///
    /// ```
    /// # use rayemb_embed::Encoder;
    /// let raw = vec![1.0f32, 3.0]; // 1 x 2 cells, D = 1, stride 4
    /// let mut e = [0f32];
    /// Encoder::sample_raw(&raw, (1, 2, 1), 4.0, (4.0, 2.0), &mut e);
    /// assert_eq!(e, [2.0]);
    /// ```
    pub fn sample_raw(raw: &[f32], dims: (usize, usize, usize), stride: f64, uv: (f64, f64), out: &mut [f32]) {
        out.iter_mut().for_each(|o| *o = 0.0);
        Self::add_sample_raw(raw, dims, stride, uv, 1.0, out);
    }

    /// Writes into `out` (`D` values) the shift-ensemble embedding at pixel position `(u, v)`:
    /// the mean over `shifts` of [`sample_raw`](Self::sample_raw) of each shifted copy's raw
    /// cells (as [`embed_raw_ensemble`](Self::embed_raw_ensemble) returns them for one image) at
    /// the point's place in that copy, `(u - dx, v - dy)`. What
    /// [`embed_pixels_ensemble`](Self::embed_pixels_ensemble) gives the query at a pixel centre,
    /// read at any point for the templates; no allocation.
    ///
    /// ```
    /// # use rayemb_embed::Encoder;
    /// let raw = vec![1.0f32, 3.0, 5.0, 7.0]; // two copies of 1 x 2 cells, D = 1, stride 4
    /// let mut e = [0f32];
    /// Encoder::sample_raw_ensemble(&raw, (1, 2, 1), 4.0, &[(0, 0), (0, 4)], (6.0, 2.0), &mut e);
    /// assert_eq!(e, [(3.0 + 5.0) / 2.0]); // copy 0 at u = 6, copy 1 at u = 2
    /// ```
    pub fn sample_raw_ensemble(
        raw: &[f32],
        (h, w, d): (usize, usize, usize),
        stride: f64,
        shifts: &[(isize, isize)],
        (u, v): (f64, f64),
        out: &mut [f32],
    ) {
        out.iter_mut().for_each(|o| *o = 0.0);
        let weight = 1.0 / shifts.len().max(1) as f32;
        for (copy, &(dy, dx)) in raw.chunks_exact(h * w * d).zip(shifts) {
            Self::add_sample_raw(copy, (h, w, d), stride, (u - dx as f64, v - dy as f64), weight, out);
        }
    }

    fn add_sample_raw(
        raw: &[f32],
        (h, w, d): (usize, usize, usize),
        stride: f64,
        (u, v): (f64, f64),
        weight: f32,
        out: &mut [f32],
    ) {
        let x = (u / stride - 0.5).clamp(0.0, (w - 1) as f64);
        let y = (v / stride - 0.5).clamp(0.0, (h - 1) as f64);
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
        let cell = |r: usize, c: usize| &raw[(r * w + c) * d..(r * w + c + 1) * d];
        let (a, b, c, e) = (cell(y0, x0), cell(y0, x1), cell(y1, x0), cell(y1, x1));
        for (k, o) in out.iter_mut().enumerate().take(d) {
            *o += weight * ((a[k] * (1.0 - fx) + b[k] * fx) * (1.0 - fy) + (c[k] * (1.0 - fx) + e[k] * fx) * fy);
        }
    }

    /// The device the weights live on.
    ///
    /// ```
    /// # use candle_core::Device; use rayemb_embed::{Encoder, EncoderConfig};
    /// let e = Encoder::new(EncoderConfig::default(), 0, &Device::Cpu)?;
    /// assert!(e.device().is_cpu());
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn device(&self) -> Device {
        self.params.vars.values().next().map(|v| v.as_tensor().device().clone()).unwrap_or(Device::Cpu)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Weights saved before `outside_fov` existed have no such key and read as `Lowest`; the
    /// default writes none, so their metadata stays as it was; `Nearest` goes there and back.
    #[test]
    fn outside_fov_is_read_from_old_and_new_metadata() {
        let plain = serde_json::to_value(EncoderConfig::default()).unwrap();
        assert!(plain.get("outside_fov").is_none(), "{plain}");
        let back: EncoderConfig = serde_json::from_value(plain).unwrap();
        assert_eq!(back.outside_fov, OutsideFov::Lowest);
        let near = EncoderConfig::default().with_outside_fov(OutsideFov::Nearest);
        let json = serde_json::to_value(&near).unwrap();
        assert_eq!(json["outside_fov"], "Nearest");
        assert_eq!(serde_json::from_value::<EncoderConfig>(json).unwrap(), near);
    }
}
