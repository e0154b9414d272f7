//! Landmark detection, the paper's Sec. 3.3: 3D points in the CT, their ray embeddings in
//! template DRRs, and their 2D locations in an X-ray where the query embedding lies closest to
//! each point's template subspace, with test-time augmentation over template subsets.
//!
//! [`Templates`] renders and embeds the template grid once per CT; [`Templates::bank`] reads
//! the points' template embeddings; [`detect`] finds them in one X-ray. [`sample_points`] draws
//! the candidate points from a bone mask.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use nalgebra::{Point2, Point3};
use rayon::prelude::*;

use crate::drr::{Mask, Renderer, Siddon, Volume};
use crate::embed::{Encoder, ShiftEnsemble, Weights};
use crate::error::RayembError;
use crate::geom::{Camera, Detector, TemplateGrid};
use crate::image::Image;
use crate::progress::{self, PrepareStage, Progress, ProgressFn};
use crate::subspace::{EmbeddingMap, Subspace, TemplateBank, TtaConfig, choose_subsets, heatmap, run_tta};

/// A point counts as seen by a template when its projection lies at least this far inside the
/// template's border (pixels of the encoder's image size, input size x zoom), as in training:
/// points outside the field of view are masked, never clamped to the border.
const VISIBLE_MARGIN_PX: f64 = 2.0;

/// `n` points (CT world, mm) drawn uniformly from the voxels of `mask`, each jittered uniformly
/// within its voxel; seeded.
///
/// ```
/// use rayemb::drr::Phantom;
/// let p = Phantom::builder().dims([32, 32, 32]).build()?;
/// let pts = rayemb::landmarks::sample_points(&p.bone_mask(), 100, 0)?;
/// assert_eq!(pts, rayemb::landmarks::sample_points(&p.bone_mask(), 100, 0)?);
/// assert_eq!(pts.len(), 100);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn sample_points(mask: &Mask, n: usize, seed: u64) -> Result<Vec<Point3<f64>>, RayembError> {
    if mask.count() == 0 {
        return Err(RayembError::EmptyMask);
    }
    Ok(mask.sample_points(n, seed)?)
}

/// Where the templates of a grid are and how their embeddings are laid out, which the weights
/// and the detector decide.
struct Layout {
    cameras: Vec<Camera>,
    size: usize,
    cells: usize,
    dim: usize,
    stride: usize,
    shifts: Vec<(isize, isize)>,
}

impl Layout {
    fn new(
        weights: &Weights,
        center: Point3<f64>,
        grid: &TemplateGrid,
        detector: &Detector,
        ensemble: ShiftEnsemble,
    ) -> Result<Self, RayembError> {
        let config = weights.encoder.config();
        let size = weights.preprocess.image_size(config.input_size);
        let det = detector.rescaled(size, size)?;
        let cameras: Vec<Camera> = grid.views(center)?.iter().map(|v| Camera::new(det, v.world_to_camera())).collect();
        if cameras.is_empty() {
            return Err(RayembError::Config { what: "templates", reason: "the template grid has no views".into() });
        }
        let (stride, dim) = (config.output_stride(), config.embedding_dim);
        let shifts = if ensemble.folds(stride) { vec![(0, 0)] } else { ensemble.shifts() };
        Ok(Self { cameras, size, cells: size / stride, dim, stride, shifts })
    }
}

/// The template grid of one CT, rendered (Siddon) at the encoder's input size and embedded.
///
/// ```
/// use rayemb::drr::Phantom;
/// use rayemb::embed::{Encoder, EncoderConfig, Preprocess, Weights};
/// use rayemb::geom::{Detector, TemplateGrid};
/// use rayemb::landmarks::Templates;
/// let p = Phantom::builder().dims([32, 32, 32]).build()?;
/// let enc = Encoder::new(EncoderConfig::default().with_input_size(32), 0, &candle_core::Device::Cpu)?;
/// let w = Weights { encoder: enc, preprocess: Preprocess::default(), training: serde_json::Value::Null };
/// let grid = TemplateGrid::default().with_steps(2, 2);
/// let t = Templates::render(&w, &p.attenuation()?, &grid, &Detector::square(64, 300.0, 1020.0)?)?;
/// assert_eq!(t.len(), 4);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone)]
pub struct Templates {
    cameras: Vec<Camera>,
    raw: Vec<f32>,
    cells: usize,
    dim: usize,
    stride: f64,
    size: usize,
    /// The shift ensemble's shifts; `raw` holds one copy per shift and template.
    shifts: Vec<(isize, isize)>,
}

impl Templates {
    /// Renders `grid`'s views of `attenuation` around its centre with `detector` (rescaled to
    /// the encoder's input size times the weights' zoom, same field of view), normalises them as
    /// `weights` prescribes, and embeds them (in windows, with zoom) with the weights' shift
    /// ensemble ([`Preprocess::shift_ensemble`](rayemb_embed::Preprocess::shift_ensemble)): one
    /// encoder pass per template and shift.
    ///
    /// See [`Templates`] for an example.
    pub fn render(
        weights: &Weights,
        attenuation: &Volume<f32>,
        grid: &TemplateGrid,
        detector: &Detector,
    ) -> Result<Self, RayembError> {
        let ensemble = weights.preprocess.shift_ensemble;
        Self::render_with_progress(weights, attenuation, grid, detector, ensemble, &progress::ignore)
    }

    /// [`render`](Self::render) with the shift `ensemble` given (not necessarily the weights'),
    /// telling `progress` of each template rendered and each group embedded; a
    /// [`ControlFlow::Break`](std::ops::ControlFlow::Break) from it ends the work with
    /// [`RayembError::Cancelled`].
    pub fn render_with_progress(
        weights: &Weights,
        attenuation: &Volume<f32>,
        grid: &TemplateGrid,
        detector: &Detector,
        ensemble: ShiftEnsemble,
        progress: &ProgressFn<'_>,
    ) -> Result<Self, RayembError> {
        let Layout { cameras, size, cells, dim: d, stride, shifts } =
            Layout::new(weights, attenuation.center(), grid, detector, ensemble)?;
        let det = *cameras[0].detector();
        let total = cameras.len();
        let (rendered, cancelled) = (AtomicUsize::new(0), AtomicBool::new(false));
        let images = cameras
            .par_iter()
            .map(|cam| {
                if cancelled.load(Ordering::Relaxed) {
                    return Err(RayembError::Cancelled);
                }
                let drr = Siddon::default().render(attenuation, cam)?;
                let image = weights.preprocess.apply(&drr, &det, size)?.0.into_data();
                let done = rendered.fetch_add(1, Ordering::Relaxed) + 1;
                if progress(Progress { stage: PrepareStage::RenderingTemplates, done, total }).is_break() {
                    cancelled.store(true, Ordering::Relaxed);
                    return Err(RayembError::Cancelled);
                }
                Ok(image)
            })
            .collect::<Result<Vec<Vec<f32>>, RayembError>>()?;
        let refs: Vec<&[f32]> = images.iter().map(Vec::as_slice).collect();
        let per_template = cells * cells * d * ensemble.passes();
        // Shifts by whole cells fold into one grid per template (a few templates at a time):
        // the default ensemble's templates then take the memory of the encoder alone's.
        let mut raw = Vec::new();
        for (i, chunk) in refs.chunks(8).enumerate() {
            let copies = weights.encoder.embed_raw_ensemble(chunk, size, ensemble, 8)?;
            let done = (8 * (i + 1)).min(total);
            if progress(Progress { stage: PrepareStage::EmbeddingTemplates, done, total }).is_break() {
                return Err(RayembError::Cancelled);
            }
            let folded: Option<Vec<Vec<f32>>> =
                copies.chunks_exact(per_template).map(|t| ensemble.fold_raw(t, (cells, cells, d), stride)).collect();
            match folded {
                Some(grids) => raw.extend(grids.into_iter().flatten()),
                None => raw.extend(copies),
            }
        }
        Ok(Self { cameras, raw, cells, dim: d, stride: stride as f64, size, shifts })
    }

    /// The templates whose embeddings [`raw`](Self::raw) returned, for the same `weights`,
    /// `grid`, `detector` and `ensemble`, with the attenuation volume centred at `center` (a
    /// prepared CT's file): the cameras are recomputed, the embeddings checked for their count.
    pub(crate) fn from_raw(
        weights: &Weights,
        center: Point3<f64>,
        grid: &TemplateGrid,
        detector: &Detector,
        ensemble: ShiftEnsemble,
        raw: Vec<f32>,
    ) -> Result<Self, RayembError> {
        let Layout { cameras, size, cells, dim, stride, shifts } =
            Layout::new(weights, center, grid, detector, ensemble)?;
        let expected = cameras.len() * shifts.len() * cells * cells * dim;
        if raw.len() != expected {
            return Err(RayembError::Mismatch { what: "template embedding values", expected, got: raw.len() });
        }
        if raw.iter().any(|v| !v.is_finite()) {
            return Err(RayembError::NonFinite { what: "the template embeddings" });
        }
        Ok(Self { cameras, raw, cells, dim, stride: stride as f64, size, shifts })
    }

    /// The embeddings as they are kept: per template (and shift of the ensemble, where the
    /// shifts do not fold into one grid) a cells x cells x D grid.
    pub(crate) fn raw(&self) -> &[f32] {
        &self.raw
    }

    /// The number of templates `K`.
    ///
    /// See [`Templates`] for an example.
    pub fn len(&self) -> usize {
        self.cameras.len()
    }

    /// Whether there are no templates.
    ///
    /// See [`Templates`] for an example.
    pub fn is_empty(&self) -> bool {
        self.cameras.is_empty()
    }

    /// The templates' cameras (at the encoder's input size).
    ///
    /// See [`Templates`] for an example.
    pub fn cameras(&self) -> &[Camera] {
        &self.cameras
    }

    /// The template embeddings of `points` (CT world, mm): for each point and template, the
    /// embedding read bilinearly at the point's projection, where the template sees it.
    ///
    /// ```
    /// # use rayemb::drr::Phantom;
    /// # use rayemb::embed::{Encoder, EncoderConfig, Preprocess, Weights};
    /// # use rayemb::geom::{Detector, TemplateGrid};
    /// # use rayemb::landmarks::{Templates, sample_points};
    /// # let p = Phantom::builder().dims([32, 32, 32]).build()?;
    /// # let enc = Encoder::new(EncoderConfig::default().with_input_size(32), 0, &candle_core::Device::Cpu)?;
    /// # let w = Weights { encoder: enc, preprocess: Preprocess::default(), training: serde_json::Value::Null };
    /// let t = Templates::render(&w, &p.attenuation()?, &TemplateGrid::default().with_steps(2, 2),
    ///                           &Detector::square(64, 300.0, 1020.0)?)?;
    /// let bank = t.bank(&sample_points(&p.bone_mask(), 10, 0)?)?;
    /// assert_eq!((bank.points(), bank.templates(), bank.dim()), (10, 4, 32));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn bank(&self, points: &[Point3<f64>]) -> Result<TemplateBank, RayembError> {
        let (k, d) = (self.cameras.len(), self.dim);
        // Written in place: the bank is the largest buffer of a registration (points x
        // templates x D), and every fresh page of it costs a fault.
        let (mut data, mut visible) = (vec![0f32; points.len() * k * d], vec![false; points.len() * k]);
        data.par_chunks_mut(k * d).zip(visible.par_chunks_mut(k)).zip(points.par_iter()).for_each(
            |((data, visible), p)| {
                for t in 0..k {
                    visible[t] = self.sample(p, t, &mut data[t * d..(t + 1) * d]);
                }
            },
        );
        Ok(TemplateBank::new(d, k, points.len(), data, visible)?)
    }

    /// [`bank`](Self::bank) keeping only the embeddings `tta`'s rounds can pick
    /// ([`TemplateBank::for_tta`]): what every search with `tta` reads, to the last bit, in
    /// a fraction of the memory (at most the default's 11 rounds of 4 templates per point,
    /// against the 324 templates of the grid); `Registration` uses it.
    ///
    /// ```
    /// # use rayemb::drr::Phantom;
    /// # use rayemb::embed::{Encoder, EncoderConfig, Preprocess, Weights};
    /// # use rayemb::geom::{Detector, TemplateGrid};
    /// # use rayemb::landmarks::{Templates, sample_points};
    /// # use rayemb::subspace::TtaConfig;
    /// # let p = Phantom::builder().dims([32, 32, 32]).build()?;
    /// # let enc = Encoder::new(EncoderConfig::default().with_input_size(32), 0, &candle_core::Device::Cpu)?;
    /// # let w = Weights { encoder: enc, preprocess: Preprocess::default(), training: serde_json::Value::Null };
    /// let t = Templates::render(&w, &p.attenuation()?, &TemplateGrid::default().with_steps(6, 6),
    ///                           &Detector::square(64, 300.0, 1020.0)?)?;
    /// let points = sample_points(&p.bone_mask(), 10, 0)?;
    /// let tta = TtaConfig::default().with_rounds(2);
    /// let (all, kept) = (t.bank(&points)?, t.bank_for(&points, &tta)?);
    /// assert!(kept.held() <= 10 * 3 * 4 && all.held() == 10 * 36);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn bank_for(&self, points: &[Point3<f64>], tta: &TtaConfig) -> Result<TemplateBank, RayembError> {
        let k = self.cameras.len();
        let mut visible = vec![false; points.len() * k];
        let hi = self.size as f64 - VISIBLE_MARGIN_PX;
        visible.par_chunks_mut(k).zip(points.par_iter()).for_each(|(visible, p)| {
            for (t, v) in visible.iter_mut().enumerate() {
                *v = self.projection(p, t, hi).is_some();
            }
        });
        let fill = |point: usize, t: usize, out: &mut [f32]| {
            self.sample(&points[point], t, out);
        };
        Ok(TemplateBank::for_tta(self.dim, k, points.len(), visible, tta, fill)?)
    }

    /// Where template `t` sees `p` (its pixel frame), if at least [`VISIBLE_MARGIN_PX`] inside
    /// its edges (`hi`: the side less that margin).
    fn projection(&self, p: &Point3<f64>, t: usize, hi: f64) -> Option<Point2<f64>> {
        self.cameras[t]
            .project(p)
            .filter(|uv| uv.x >= VISIBLE_MARGIN_PX && uv.y >= VISIBLE_MARGIN_PX && uv.x < hi && uv.y < hi)
    }

    /// Writes template `t`'s embedding at `p`'s projection into `out` (D values) and returns
    /// true, or leaves `out` and returns false where the template does not see `p`.
    fn sample(&self, p: &Point3<f64>, t: usize, out: &mut [f32]) -> bool {
        let (d, n) = (self.dim, self.cells);
        let Some(uv) = self.projection(p, t, self.size as f64 - VISIBLE_MARGIN_PX) else {
            return false;
        };
        let copies = n * n * d * self.shifts.len();
        let raw = &self.raw[t * copies..(t + 1) * copies];
        Encoder::sample_raw_ensemble(raw, (n, n, d), self.stride, &self.shifts, (uv.x, uv.y), out);
        true
    }
}

/// A detected landmark: the index of the 3D point, its pixel in the query X-ray (the query's
/// own pixel frame, sub-pixel) and the subspace similarity of the peak.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Landmark {
    /// Index into the points the bank was built from.
    pub point: usize,
    /// The detected location (pixel frame of the query image as given).
    pub pixel: Point2<f64>,
    /// Peak similarity `|U^T e| / |e|`.
    pub similarity: f32,
    /// The test-time-augmentation round that found it (0: the first subsets).
    pub round: usize,
}

/// Finds the points of `bank` in `image` (taken by `detector`): preprocessing to the encoder's
/// input size, pixel embeddings (averaged over the weights' shift ensemble, as the templates'
/// are), the similarity search of every point with `tta` (the paper's:
/// top 600 by peak similarity, 10 rounds of other template subsets, keep the best), and the
/// peaks mapped back to `image`'s pixels. Best first.
///
/// ```
/// # use rayemb::drr::{Phantom, Renderer, Siddon};
/// # use rayemb::embed::{Encoder, EncoderConfig, Preprocess, Weights};
/// # use rayemb::geom::{CArmPose, Camera, Detector, TemplateGrid};
/// # use rayemb::landmarks::{Templates, detect, sample_points};
/// # use rayemb::subspace::TtaConfig;
/// # let p = Phantom::builder().dims([32, 32, 32]).build()?;
/// # let enc = Encoder::new(EncoderConfig::default().with_input_size(32), 0, &candle_core::Device::Cpu)?;
/// # let w = Weights { encoder: enc, preprocess: Preprocess::default(), training: serde_json::Value::Null };
/// let det = Detector::square(64, 300.0, 1020.0)?;
/// let vol = p.attenuation()?;
/// let t = Templates::render(&w, &vol, &TemplateGrid::default().with_steps(3, 3), &det)?;
/// let bank = t.bank(&sample_points(&p.bone_mask(), 20, 0)?)?;
/// let xray = Siddon::default().render(&vol, &Camera::new(det, CArmPose::ap(850.0, vol.center()).world_to_camera()))?;
/// let found = detect(&w, &bank, &xray, &det, &TtaConfig::default().with_top_k(5).with_rounds(2))?;
/// assert_eq!(found.len(), 5);
/// assert!(found.iter().all(|l| l.pixel.x >= 0.0 && l.pixel.x <= 64.0));
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn detect(
    weights: &Weights,
    bank: &TemplateBank,
    image: &Image,
    detector: &Detector,
    tta: &TtaConfig,
) -> Result<Vec<Landmark>, RayembError> {
    check_bank(weights, bank)?;
    let (map, (sx, sy)) = query_map(weights, image, detector)?;
    Ok(run_tta(&map, bank, tta)?
        .into_iter()
        .map(|c| Landmark {
            point: c.point,
            pixel: Point2::new(c.peak.u * sx, c.peak.v * sy),
            similarity: c.peak.value,
            round: c.round,
        })
        .collect())
}

/// Refuses a bank made by an encoder of another embedding dimension.
fn check_bank(weights: &Weights, bank: &TemplateBank) -> Result<(), RayembError> {
    let expected = weights.encoder.config().embedding_dim;
    if bank.dim() != expected {
        return Err(RayembError::Mismatch {
            what: "embedding dimension of the template bank (the encoder's expected)",
            expected,
            got: bank.dim(),
        });
    }
    Ok(())
}

/// The query's ray embeddings at the encoder's input size, and the scale from its pixels to
/// `image`'s (x, y).
fn query_map(weights: &Weights, image: &Image, detector: &Detector) -> Result<(EmbeddingMap, (f64, f64)), RayembError> {
    let config = weights.encoder.config();
    let size = weights.preprocess.image_size(config.input_size);
    let (small, _) = weights.preprocess.apply(image, detector, size)?;
    let pixels = weights.encoder.embed_pixels_ensemble(small.data(), size, weights.preprocess.shift_ensemble)?;
    let map = EmbeddingMap::from_interleaved(size, size, config.embedding_dim, &pixels)?;
    Ok((map, (image.width() as f64 / size as f64, image.height() as f64 / size as f64)))
}

/// One point's similarity over a whole X-ray (the paper's Fig. 6 heatmaps): sim(x) =
/// |U^T e(x)| / |e(x)| at every pixel of the encoder's input, row-major, 0 where the point's
/// subspace is invalid.
#[derive(Debug, Clone, PartialEq)]
pub struct SimilarityMap {
    /// The bank's point it belongs to.
    pub point: usize,
    /// Width and height of the map (the encoder's input size).
    pub size: usize,
    /// `size * size` similarities in [0, 1], row-major.
    pub values: Vec<f32>,
    /// Multiply a map pixel (x, y) by this to get a pixel of the X-ray it was made from.
    pub to_image: (f64, f64),
}

impl SimilarityMap {
    /// The map's highest pixel, in the pixels of the X-ray (the pixel's centre), and its value.
    ///
    /// ```
    /// # use rayemb::landmarks::SimilarityMap;
    /// let m = SimilarityMap { point: 0, size: 2, values: vec![0.1, 0.9, 0.2, 0.3], to_image: (4.0, 4.0) };
    /// assert_eq!(m.peak(), Some((nalgebra::Point2::new(6.0, 2.0), 0.9)));
    /// ```
    pub fn peak(&self) -> Option<(Point2<f64>, f32)> {
        let (i, v) = self.values.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
        let (x, y) = ((i % self.size) as f64 + 0.5, (i / self.size) as f64 + 0.5);
        Some((Point2::new(x * self.to_image.0, y * self.to_image.1), *v))
    }
}

/// The similarity maps of `points` (indices into `bank`) over `image`, each from the point's
/// round-0 template subset of `tta` (the subset detection searches first).
///
/// Errors: a point outside the bank, an encoder whose embedding dimension is not the bank's,
/// an image the preprocessing refuses.
pub fn similarity_maps(
    weights: &Weights,
    bank: &TemplateBank,
    image: &Image,
    detector: &Detector,
    tta: &TtaConfig,
    points: &[usize],
) -> Result<Vec<SimilarityMap>, RayembError> {
    check_bank(weights, bank)?;
    let (map, to_image) = query_map(weights, image, detector)?;
    let (subsets, _) = choose_subsets(bank, points, 0, 0, false, tta)?;
    (0..subsets.len())
        .map(|i| {
            let (point, templates) = subsets.get(i);
            let values = heatmap(&map, &Subspace::from_bank(bank, point, templates)?)?;
            Ok(SimilarityMap { point, size: map.width(), values, to_image })
        })
        .collect()
}
