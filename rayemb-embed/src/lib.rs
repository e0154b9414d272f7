//! Ray-embedding encoders in candle.
//!
//! An [`Encoder`] maps every pixel of an X-ray or DRR to a D = 32 ray embedding (the paper's
//! Sec. 3.1): a small feature-pyramid CNN (widths 16-32-64-128, residual blocks, group norm,
//! top-down 1x1 laterals to stride 4) whose stride-4 output is interpolated bilinearly to pixels
//! for the query and sampled bilinearly at projected points in the templates. Query and templates
//! share the encoder. Layers are channels-last and every heavy layer is a hand-written candle
//! custom op with its backward (im2col + GEMM convolutions, fused group norm + ReLU, and the
//! subspace InfoNCE fused into one op, [`subspace_info_nce`]), because candle's own conv backward
//! and its per-node bookkeeping dominated a CPU training step.
//!
//! [`Trainer`] (feature `train`, like everything training uses) is the paper's self-supervised
//! training (Secs. 3 and 4.3): query DRRs at random
//! poses with random bone contrast, gamma, blur and noise ([`Augmentation`]), templates from the
//! 324-pose grid, 40 visible bone points per query, 4 templates per point (points outside a
//! template's field of view masked, not clamped), Gram-Schmidt subspaces built differentiably
//! ([`gram_schmidt`]), InfoNCE over all query pixels at temperature 1e-4, Adam with gradient
//! clipping at 10; seeded, with checkpoints that resume the same run. [`Weights`] stores the
//! parameters with the hyper-parameters that define them (safetensors metadata) and refuses a
//! mismatch; [`Preprocess`] prepares real X-rays (resize keeping the intrinsics, min-max or
//! percentile normalisation, optional log transform).
//!
//! A patient-wide encoder (the paper's RayEmb*) trains across scenes: a [`SceneManifest`] lists CTs
//! (with bone masks by [`rayemb_drr::BoneSource`]'s rule, downsampling and a weight) and phantoms,
//! each step draws its scene by weight, and [`TrainConfig::anatomy`] ([`AnatomyAugmentation`])
//! turns each CT into many plausible patients: scaled, smoothly deformed, resampled at 1-3 mm,
//! truncated, with other tissue and bone densities, with or without the table and limbs, the bone
//! mask following the same map ([`TrainingScene::augmented`], [`AnatomyTransform`]).
//!
//! [`EncoderConfig::local_contrast`] gives the encoder a second input channel, the local
//! contrast of the intensities ([`LocalContrast`]), which scatter's fog and the body beyond a
//! scan change little; [`Encoder::with_local_contrast`] adds it to trained weights for
//! fine-tuning (`rayemb train --local-contrast`). The shipped weights do not have it.
//!
//! At inference templates and queries are embedded with a [`ShiftEnsemble`]
//! ([`Preprocess::shift_ensemble`], default 3 x 3 shifts of 4 px): the mean of the embedding maps
//! of copies of the image moved by whole pixels, each moved back, an ensemble of the one encoder
//! that needs no training ([`Encoder::embed_pixels_ensemble`], [`Encoder::sample_raw_ensemble`]).
//!
//! With [`TrainConfig::zoom`] = 2 the encoder trains on 128 px windows of 256 px views (finer
//! pixels, half the field per window) and sees larger images in overlapping windows
//! ([`Encoder::embed_raw_windows`]; [`Preprocess::zoom`] records the scale). On the example CT it
//! learned far more slowly than on whole views (see `docs/weights.md`), so the shipped weights use
//! whole views.
//!
//! A training step's passes (6 queries + 4 templates at 128 x 128, 40 points, 0.85 M parameters)
//! take less time than the same step in PyTorch on the same cores (`scripts/step-time-vs-torch`
//! measures both; `docs/patient-wide.md` in the repository has the figures); rendering the next
//! step's queries runs beside them. What made them fast, each a hand-written op with its backward in `ops`:
//! convolutions as GEMMs over a few rows' gathered windows at a time (the input gradient is the
//! convolution of the output gradient with the flipped weights), group norm in one pass to
//! gather moments and one to write, the whole step's loss as one op that scores each query's
//! pixels with one GEMM ([`subspace_info_nce_queries`]), element-wise loops compiled for AVX-512
//! and AVX2 as well and picked at run time (`RAYEMB_SIMD=avx2` or `baseline` caps them), and few
//! graph nodes: each costs a zero-filled gradient and an add in candle's backward.
//! `StepRecord` logs the split per step; `RAYEMB_PROFILE=1` makes `rayemb train` print the time
//! of each kernel.
#![deny(missing_docs)]

#[cfg(feature = "train")]
mod anatomy;
#[cfg(feature = "train")]
mod augment;
mod contrast;
mod encoder;
mod ensemble;
mod error;
mod layers;
#[cfg(feature = "train")]
mod loss;
#[cfg(feature = "train")]
mod manifest;
pub(crate) mod ops;
mod preprocess;
#[cfg(feature = "train")]
mod scene;
#[cfg(feature = "train")]
mod training;
mod weights;

#[cfg(feature = "train")]
pub use anatomy::{AnatomyAugmentation, AnatomyTransform};
#[cfg(feature = "train")]
pub use augment::{Augmentation, Range};
/// The candle device type [`Encoder::new`] and [`Weights::load`] take (only `Device::Cpu` runs).
pub use candle_core::Device;
pub use contrast::LocalContrast;
pub use encoder::{Encoder, EncoderConfig};
pub use ensemble::{EnsembleShape, ShiftEnsemble};
pub use error::EmbedError;
#[cfg(feature = "train")]
pub use loss::{
    bilinear_sampling_matrix, gram_schmidt, info_nce, subspace_info_nce, subspace_info_nce_cells,
    subspace_info_nce_queries, subspace_similarity,
};
#[cfg(feature = "train")]
pub use manifest::{SceneEntry, SceneManifest};
pub use ops::{KernelTimes, take_kernel_times};
pub use preprocess::{Normalization, Preprocess};
#[cfg(feature = "train")]
pub use scene::{BODY_EXTENSION_MM, BoneContrast, TrainingScene};
#[cfg(feature = "train")]
pub use training::{
    FixedDetection, FixedLandmark, FixedLandmarkDetector, FixedLandmarkTrainer, StepRecord, TrainConfig, Trainer,
};
pub use weights::{EXTRA_PREFIX, WEIGHTS_FORMAT, Weights};
