//! Seeded synthetic workloads for benchmarks, examples and tests (no encoder needed).
//!
//! The query map is a spatially smooth random field: independent standard normal values per pixel
//! and channel, blurred by a separable Gaussian of `smoothness` pixels (clamped at the borders), so
//! neighbouring pixels have similar embeddings and a similarity heatmap has real, smooth peaks
//! rather than single-pixel spikes. Each 3D point gets a uniformly random *true pixel*; its
//! embedding in template `k` is the query embedding at the true pixel plus independent Gaussian
//! noise of relative size `template_noise` (per component `template_noise * |e| / sqrt(D)`), and
//! it is visible in each template with probability `visibility` (invisible entries hold NaN,
//! which [`TemplateBank`] never reads). So every point has one clear peak near its true pixel,
//! distractors elsewhere, and a pool of `templates` noisy views for test-time augmentation.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::embedding::EmbeddingMap;
use crate::error::{SubspaceError, config};
use crate::template::TemplateBank;

/// Settings of a [`SyntheticWorkload`]; the default is the paper-sized workload (3000 points,
/// `D = 32`, 224 x 224 pixels) with a pool of 12 candidate templates per point.
///
/// ```
/// use rayemb_subspace::SyntheticConfig;
/// let c = SyntheticConfig::default().with_points(10).with_size(16, 20);
/// assert_eq!((c.points, c.height, c.width, c.dim), (10, 16, 20, 32));
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct SyntheticConfig {
    /// Image rows.
    pub height: usize,
    /// Image columns.
    pub width: usize,
    /// Embedding dimension `D`.
    pub dim: usize,
    /// Number of 3D points `N`.
    pub points: usize,
    /// Candidate templates per point `K`.
    pub templates: usize,
    /// Probability that a point is visible in a template.
    pub visibility: f64,
    /// Standard deviation in pixels of the Gaussian blur that makes the field smooth.
    pub smoothness: f64,
    /// Relative size of the template noise.
    pub template_noise: f64,
    /// Seed of every random choice.
    pub seed: u64,
}

impl Default for SyntheticConfig {
    fn default() -> Self {
        Self {
            height: 224,
            width: 224,
            dim: 32,
            points: 3000,
            templates: 12,
            visibility: 0.9,
            smoothness: 3.0,
            template_noise: 0.5,
            seed: 0,
        }
    }
}

impl SyntheticConfig {
    /// Sets the image size.
    ///
    /// ```
    /// assert_eq!(rayemb_subspace::SyntheticConfig::default().with_size(8, 9).width, 9);
    /// ```
    pub fn with_size(mut self, height: usize, width: usize) -> Self {
        self.height = height;
        self.width = width;
        self
    }

    /// Sets [`SyntheticConfig::dim`] (default `32`).
    pub fn with_dim(mut self, dim: usize) -> Self {
        self.dim = dim;
        self
    }

    /// Sets [`SyntheticConfig::points`] (default `3000`).
    pub fn with_points(mut self, points: usize) -> Self {
        self.points = points;
        self
    }

    /// Sets [`SyntheticConfig::templates`] (default `12`).
    pub fn with_templates(mut self, templates: usize) -> Self {
        self.templates = templates;
        self
    }

    /// Sets [`SyntheticConfig::visibility`] (default `0.9`).
    pub fn with_visibility(mut self, visibility: f64) -> Self {
        self.visibility = visibility;
        self
    }

    /// Sets [`SyntheticConfig::smoothness`] (default `3.0`).
    pub fn with_smoothness(mut self, smoothness: f64) -> Self {
        self.smoothness = smoothness;
        self
    }

    /// Sets [`SyntheticConfig::template_noise`] (default `0.5`).
    pub fn with_template_noise(mut self, template_noise: f64) -> Self {
        self.template_noise = template_noise;
        self
    }

    /// Sets [`SyntheticConfig::seed`] (default `0`).
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }
}

/// A query embedding map, a template bank and each point's true pixel, made as the
/// [module docs](crate::synthetic) describe.
///
/// ```
/// use rayemb_subspace::{SyntheticConfig, SyntheticWorkload};
/// let w = SyntheticWorkload::generate(&SyntheticConfig::default().with_size(24, 24).with_points(5))?;
/// assert_eq!((w.map.height(), w.bank.points(), w.truth.len()), (24, 5, 5));
/// # Ok::<(), rayemb_subspace::SubspaceError>(())
/// ```
#[derive(Debug, Clone)]
pub struct SyntheticWorkload {
    /// The query embedding map.
    pub map: EmbeddingMap,
    /// Template embeddings of every point in every candidate template.
    pub bank: TemplateBank,
    /// True pixel `(row, col)` of every point.
    pub truth: Vec<(usize, usize)>,
}

impl SyntheticWorkload {
    /// Generates the workload (deterministic in `config.seed`).
    ///
    /// ```
    /// use rayemb_subspace::{SyntheticConfig, SyntheticWorkload};
    /// let c = SyntheticConfig::default().with_size(16, 16).with_points(3);
    /// let (a, b) = (SyntheticWorkload::generate(&c)?, SyntheticWorkload::generate(&c)?);
    /// assert_eq!(a.map, b.map);
    /// assert_eq!(a.truth, b.truth);
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn generate(config: &SyntheticConfig) -> Result<Self, SubspaceError> {
        let c = config;
        check_config(c)?;
        let mut rng = ChaCha8Rng::seed_from_u64(c.seed);
        let (h, w, d) = (c.height, c.width, c.dim);
        let pixels = h * w;
        let mut data: Vec<f32> = (0..pixels * d).map(|_| normal(&mut rng) as f32).collect();
        if c.smoothness > 0.0 {
            let kernel = gaussian_kernel(c.smoothness);
            for plane in data.chunks_exact_mut(pixels) {
                blur(plane, h, w, &kernel);
            }
        }
        let map = EmbeddingMap::from_planar(h, w, d, data)?;
        let (k, n) = (c.templates, c.points);
        let mut bank = vec![f32::NAN; n * k * d];
        let mut visible = vec![false; n * k];
        let mut truth = Vec::with_capacity(n);
        let mut e = vec![0.0f32; d];
        for i in 0..n {
            let (row, col) = (rng.random_range(0..h), rng.random_range(0..w));
            truth.push((row, col));
            for (ch, v) in e.iter_mut().enumerate() {
                *v = map.channel(ch)[row * w + col];
            }
            let norm = e.iter().map(|&v| f64::from(v) * f64::from(v)).sum::<f64>().sqrt();
            let sigma = c.template_noise * norm / (d as f64).sqrt();
            for t in 0..k {
                let vis = rng.random::<f64>() < c.visibility;
                visible[i * k + t] = vis;
                if vis {
                    let dst = &mut bank[(i * k + t) * d..(i * k + t + 1) * d];
                    for (o, &v) in dst.iter_mut().zip(&e) {
                        *o = (f64::from(v) + sigma * normal(&mut rng)) as f32;
                    }
                }
            }
        }
        let bank = TemplateBank::new(d, k, n, bank, visible)?;
        Ok(Self { map, bank, truth })
    }
}

fn check_config(c: &SyntheticConfig) -> Result<(), SubspaceError> {
    config(c.height > 0 && c.width > 0, "height/width", || format!("must be > 0, got {} x {}", c.height, c.width))?;
    config(c.dim > 0, "dim", || "must be > 0".to_string())?;
    config((0.0..=1.0).contains(&c.visibility), "visibility", || format!("must be in [0, 1], got {}", c.visibility))?;
    config(c.smoothness.is_finite() && c.smoothness >= 0.0, "smoothness", || {
        format!("must be finite and >= 0, got {}", c.smoothness)
    })?;
    config(c.template_noise.is_finite() && c.template_noise >= 0.0, "template_noise", || {
        format!("must be finite and >= 0, got {}", c.template_noise)
    })
}

/// A standard normal sample (Box-Muller).
fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn gaussian_kernel(sigma: f64) -> Vec<f32> {
    let radius = (3.0 * sigma).ceil() as isize;
    let weights: Vec<f64> = (-radius..=radius).map(|x| (-(x * x) as f64 / (2.0 * sigma * sigma)).exp()).collect();
    let total: f64 = weights.iter().sum();
    weights.iter().map(|&x| (x / total) as f32).collect()
}

/// Separable blur of a row-major `h x w` plane, clamping at the borders.
fn blur(plane: &mut [f32], h: usize, w: usize, kernel: &[f32]) {
    let radius = (kernel.len() / 2) as isize;
    let mut tmp = vec![0.0f32; plane.len()];
    let clamp = |x: isize, n: usize| x.clamp(0, n as isize - 1) as usize;
    for r in 0..h {
        for c in 0..w {
            tmp[r * w + c] = kernel
                .iter()
                .enumerate()
                .map(|(t, &k)| k * plane[r * w + clamp(c as isize + t as isize - radius, w)])
                .sum();
        }
    }
    for r in 0..h {
        for c in 0..w {
            plane[r * w + c] = kernel
                .iter()
                .enumerate()
                .map(|(t, &k)| k * tmp[clamp(r as isize + t as isize - radius, h) * w + c])
                .sum();
        }
    }
}
