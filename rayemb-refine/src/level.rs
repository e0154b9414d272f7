//! One level's inputs and buffers: the X-ray and its field-of-view mask binned to the level's
//! resolution with the detector whose pixels they are ([`LevelImage`], [`bin`]), and the
//! workspace that renders and scores a pose at every iteration without allocating
//! ([`LevelWorkspace`]).

use std::borrow::Cow;

use nalgebra::{Matrix6, Point3, Vector6};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rayemb_geom::{Camera, Detector};
use rayemb_image::Image;

use crate::config::Sparse;
use crate::error::RefineError;
use crate::intensity::FittedContrast;
use crate::ncc::{Similarity, SimilarityWorkspace, global_ncc, global_ncc_drawn};
use crate::ray_march::{MarchVolume, RayMarcher, pose_gradient};

/// The least weight a field-of-view mask must keep at every level (the sum of its binned
/// weights, in that level's pixels).
const MIN_INSIDE_PIXELS: f64 = 16.0;

/// Refuses a (binned) mask whose weights sum to fewer than [`MIN_INSIDE_PIXELS`].
pub(crate) fn check_inside_weight(mask: &Image, binning: usize) -> Result<(), RefineError> {
    let weight = mask.data().iter().map(|v| f64::from(*v)).sum::<f64>();
    if weight < MIN_INSIDE_PIXELS {
        return Err(RefineError::MaskTooSmall { what: "FOV mask", binning, weight, required: MIN_INSIDE_PIXELS });
    }
    Ok(())
}

/// One level's X-ray, its field-of-view weights (if masked) and the detector whose pixels they
/// are.
pub(crate) struct LevelImage {
    pub(crate) image: Image,
    pub(crate) mask: Option<Image>,
    pub(crate) detector: Detector,
}

/// A level's inputs after its set-up ([`Refiner::level_inputs`]): the X-ray (its contrast
/// matched or as binned), the volume (with the fitted bone factor or as prepared), the mask
/// (with the rejected pixels, or as binned) and the level's marcher.
///
/// [`Refiner::level_inputs`]: crate::Refiner
pub(crate) struct LevelInputs<'a> {
    pub(crate) image: Cow<'a, Image>,
    pub(crate) volume: Cow<'a, MarchVolume>,
    pub(crate) mask: Option<Cow<'a, Image>>,
    pub(crate) contrast: Option<FittedContrast>,
    pub(crate) marcher: RayMarcher,
}

/// `xray` averaged over `b x b` blocks ([`Image::binned`]: trailing rows and columns that do not
/// fill a block are dropped) and the detector whose pixels are those blocks. With a mask, each
/// block's weight is the least weight of its pixels (see [`Refiner::refine_masked`] for why
/// not their mean), and blocks of weight 0, whose means may have read anything, are set to 0.
///
/// [`Refiner::refine_masked`]: crate::Refiner::refine_masked
pub(crate) fn bin(xray: &Image, fov: Option<&Image>, det: &Detector, b: usize) -> Result<LevelImage, RefineError> {
    if b == 1 {
        return Ok(LevelImage { image: xray.clone(), mask: fov.cloned(), detector: *det });
    }
    let mut image =
        xray.binned(b).map_err(|e| RefineError::InvalidParameter { what: "image binning", reason: e.to_string() })?;
    let (h, w) = (image.height(), image.width());
    let mask = match fov {
        None => None,
        Some(fov) => {
            let mut weight = vec![f32::INFINITY; h * w];
            for r in 0..h * b {
                for c in 0..w * b {
                    let o = (r / b) * w + c / b;
                    weight[o] = weight[o].min(fov.get(r, c));
                }
            }
            for (v, wt) in image.data_mut().iter_mut().zip(&weight) {
                if *wt <= 0.0 {
                    *v = 0.0;
                }
            }
            Some(Image::new(h, w, weight)?)
        }
    };
    let detector = det.cropped(0, 0, h * b, w * b)?.rescaled(h, w)?;
    Ok(LevelImage { image, mask, detector })
}

/// Buffers of one level, allocated once per level and reused every iteration.
pub(crate) struct LevelWorkspace {
    values: Vec<f32>,
    jacobian: Vec<[f32; 6]>,
    grad: Vec<f64>,
    similarity: SimilarityWorkspace,
    /// Sparse mode: a permutation of all pixels (with a mask: of those of weight > 0) whose
    /// prefix is the current draw, and the X-ray's values and the mask's weights at those pixels.
    permutation: Vec<usize>,
    subset: Vec<usize>,
    fixed: Vec<f32>,
    fixed_weights: Vec<f32>,
    /// A Newton level's buffers ([`curvature`](Self::curvature)): the DRR moved along one
    /// column of its Jacobian and the similarity's gradient there; empty until first used.
    moved: Vec<f32>,
    moved_grad: Vec<f64>,
}

impl LevelWorkspace {
    pub(crate) fn new(image: &Image, mask: Option<&Image>, sparse: Option<Sparse>) -> Self {
        let n = image.data().len();
        let permutation: Vec<usize> = match (sparse, mask) {
            (None, _) => Vec::new(),
            (Some(_), None) => (0..n).collect(),
            (Some(_), Some(m)) => (0..n).filter(|i| m.data()[*i] > 0.0).collect(),
        };
        let drawable = if sparse.is_some() { permutation.len() } else { n };
        let k =
            sparse.map_or(n, |s| ((s.fraction * drawable as f64).round() as usize).clamp(2.min(drawable), drawable));
        let sparse_len = if sparse.is_some() { k } else { 0 };
        Self {
            values: vec![0.0; k],
            jacobian: vec![[0.0; 6]; k],
            grad: vec![0.0; k],
            similarity: SimilarityWorkspace::new(image.height(), image.width()),
            permutation,
            subset: vec![0; sparse_len],
            fixed: vec![0.0; sparse_len],
            fixed_weights: vec![0.0; if mask.is_some() { sparse_len } else { 0 }],
            moved: Vec::new(),
            moved_grad: Vec::new(),
        }
    }

    /// Sparse mode: draws the next subset of pixels and gathers the X-ray's values (and the
    /// mask's weights) there.
    pub(crate) fn draw(&mut self, rng: &mut ChaCha8Rng, image: &Image, mask: Option<&Image>) {
        // A partial Fisher-Yates shuffle draws k distinct pixels without allocating.
        let (n, k) = (self.permutation.len(), self.subset.len());
        for i in 0..k {
            let j = rng.random_range(i..n);
            self.permutation.swap(i, j);
        }
        self.subset.copy_from_slice(&self.permutation[..k]);
        // Sorted, neighbouring rays run one after another through the same voxels.
        self.subset.sort_unstable();
        for (f, p) in self.fixed.iter_mut().zip(&self.subset) {
            *f = image.data()[*p];
        }
        if let Some(m) = mask {
            for (f, p) in self.fixed_weights.iter_mut().zip(&self.subset) {
                *f = m.data()[*p];
            }
        }
    }

    /// The similarity at `camera` and its gradient with respect to the pose perturbation; in
    /// sparse mode on a fresh draw of pixels.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn score_and_gradient(
        &mut self,
        marcher: &RayMarcher,
        volume: &MarchVolume,
        camera: &Camera,
        pivot: &Point3<f64>,
        image: &Image,
        mask: Option<&Image>,
        similarity: &Similarity,
        rng: Option<&mut ChaCha8Rng>,
    ) -> Result<(f64, Vector6<f64>), RefineError> {
        if let Some(rng) = rng {
            self.draw(rng, image, mask);
        }
        let score = self.evaluate(marcher, volume, camera, pivot, image, mask, similarity, true)?;
        Ok((score, pose_gradient(&self.grad, &self.jacobian)?))
    }

    /// The similarity at `camera` (in sparse mode on the pixels drawn last, global NCC, so that
    /// the scores of one depth search compare), with the pixels' gradient and the pose Jacobian
    /// filled in when `gradient`.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn evaluate(
        &mut self,
        marcher: &RayMarcher,
        volume: &MarchVolume,
        camera: &Camera,
        pivot: &Point3<f64>,
        image: &Image,
        mask: Option<&Image>,
        similarity: &Similarity,
        gradient: bool,
    ) -> Result<f64, RefineError> {
        let sparse = !self.subset.is_empty();
        let pixels = sparse.then_some(self.subset.as_slice());
        let jacobian = gradient.then_some(self.jacobian.as_mut_slice());
        marcher.render_into(volume, camera, pivot, pixels, &mut self.values, jacobian)?;
        let grad = gradient.then_some(self.grad.as_mut_slice());
        let fixed = Fixed { image, mask, values: &self.fixed, weights: &self.fixed_weights, sparse };
        fixed.score(similarity, &mut self.similarity, &self.values, grad)
    }

    /// The curvature (`-Hessian`) of the similarity in the pose perturbation at the pose last
    /// evaluated with its gradient ([`evaluate`](Self::evaluate) with `gradient`): `-Jᵀ (∇²S) J`,
    /// each column a forward difference of the similarity's pixel gradient along a column of
    /// the pose Jacobian `J` ([`crate::newton`]). Six similarity evaluations, no render.
    pub(crate) fn curvature(
        &mut self,
        image: &Image,
        mask: Option<&Image>,
        similarity: &Similarity,
    ) -> Result<Matrix6<f64>, RefineError> {
        let n = self.values.len();
        if self.moved.len() != n {
            self.moved = vec![0.0; n];
            self.moved_grad = vec![0.0; n];
        }
        let mean = self.values.iter().map(|v| f64::from(*v)).sum::<f64>() / n as f64;
        let var = self.values.iter().map(|v| (f64::from(*v) - mean).powi(2)).sum::<f64>() / n as f64;
        let sparse = !self.subset.is_empty();
        let fixed = Fixed { image, mask, values: &self.fixed, weights: &self.fixed_weights, sparse };
        let mut h = Matrix6::zeros();
        for a in 0..6 {
            let rms = (self.jacobian.iter().map(|j| f64::from(j[a]).powi(2)).sum::<f64>() / n as f64).sqrt();
            if rms == 0.0 || var == 0.0 {
                continue;
            }
            // A move of the DRR by a small share of its spread: far above f32's resolution of
            // its values, small enough that the gradient changes linearly.
            let eps = CURVATURE_PROBE * var.sqrt() / rms;
            for (m, (v, j)) in self.moved.iter_mut().zip(self.values.iter().zip(&self.jacobian)) {
                *m = (f64::from(*v) + eps * f64::from(j[a])) as f32;
            }
            fixed.score(similarity, &mut self.similarity, &self.moved, Some(&mut self.moved_grad))?;
            for (m, g) in self.moved_grad.iter_mut().zip(&self.grad) {
                *m = (*m - g) / eps;
            }
            h.set_column(a, &pose_gradient(&self.moved_grad, &self.jacobian)?);
        }
        Ok(-(h + h.transpose()) * 0.5)
    }
}

/// The move of the DRR along one column of its pose Jacobian that
/// [`LevelWorkspace::curvature`] differences over, as a share of the DRR's standard deviation.
const CURVATURE_PROBE: f64 = 1e-2;

/// What a level's DRR is scored against: the X-ray (and mask) whole, or in sparse mode its
/// values (and weights) at the pixels drawn.
struct Fixed<'a> {
    image: &'a Image,
    mask: Option<&'a Image>,
    values: &'a [f32],
    weights: &'a [f32],
    sparse: bool,
}

impl Fixed<'_> {
    /// The similarity of the rendered `values` (in sparse mode global NCC), with its pixel
    /// gradient into `grad`.
    fn score(
        &self,
        similarity: &Similarity,
        ws: &mut SimilarityWorkspace,
        values: &[f32],
        grad: Option<&mut [f64]>,
    ) -> Result<f64, RefineError> {
        match (self.sparse, self.mask) {
            (true, None) => global_ncc(values, self.values, grad),
            (true, Some(_)) => global_ncc_drawn(values, self.values, self.weights, grad),
            (false, _) => similarity.evaluate_masked_with(
                ws,
                values,
                self.image.data(),
                self.mask.map(Image::data),
                self.image.height(),
                self.image.width(),
                grad,
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rayemb_geom::Pose;

    #[test]
    fn binning_keeps_projections() {
        let det = Detector::new(10, 12, 1000.0, 1.0, 1.5).unwrap().with_principal_point(5.5, 4.0).unwrap();
        let img = Image::new(10, 12, (0..120).map(|i| i as f32).collect()).unwrap();
        let LevelImage { image: b, mask, detector: d } = bin(&img, None, &det, 2).unwrap();
        assert!(mask.is_none());
        assert_eq!((b.height(), b.width()), (5, 6));
        assert_eq!(b.get(0, 0), (0.0 + 1.0 + 12.0 + 13.0) / 4.0);
        let p = Point3::new(30.0, -20.0, 800.0);
        let pose = Pose::identity();
        let (fine, coarse) = (Camera::new(det, pose).project(&p).unwrap(), Camera::new(d, pose).project(&p).unwrap());
        assert!((fine.x / 2.0 - coarse.x).abs() < 1e-12 && (fine.y / 2.0 - coarse.y).abs() < 1e-12);
    }

    #[test]
    fn masked_binning_takes_each_blocks_least_weight_and_never_reads_outside() {
        let det = Detector::new(4, 6, 1000.0, 1.0, 1.0).unwrap();
        let mut img = Image::new(4, 6, (0..24).map(|i| i as f32).collect()).unwrap();
        // Block (0, 2) (pixels 4, 5, 10, 11) has one pixel outside, which holds NaN.
        let mut fov = Image::new(4, 6, vec![1.0; 24]).unwrap();
        fov.data_mut()[5] = 0.0;
        img.data_mut()[5] = f32::NAN;
        fov.data_mut()[18] = 0.5; // a partly covered pixel in block (1, 0)
        let LevelImage { image, mask, .. } = bin(&img, Some(&fov), &det, 2).unwrap();
        let mask = mask.unwrap();
        assert_eq!(mask.data(), &[1.0, 1.0, 0.0, 0.5, 1.0, 1.0]);
        assert_eq!(image.get(0, 0), (0.0 + 1.0 + 6.0 + 7.0) / 4.0); // an inside block: its plain mean
        assert_eq!(image.get(0, 2), 0.0); // the block reaching outside: not its NaN mean
        assert!(image.data().iter().all(|v| v.is_finite()));
    }

    #[test]
    fn sparse_draws_only_pixels_inside_the_mask() {
        let (h, w) = (8, 8);
        let img = Image::new(h, w, (0..h * w).map(|i| i as f32).collect()).unwrap();
        let fov = Image::new(h, w, (0..h * w).map(|i| if i % w < 3 { 0.0 } else { 0.75 }).collect()).unwrap();
        let sparse = Sparse { fraction: 0.5, seed: 1 };
        let mut ws = LevelWorkspace::new(&img, Some(&fov), Some(sparse));
        // Half of the 40 inside pixels.
        assert_eq!(ws.subset.len(), 20);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut seen = vec![false; h * w];
        for _ in 0..20 {
            ws.draw(&mut rng, &img, Some(&fov));
            for (k, p) in ws.subset.iter().enumerate() {
                assert!(fov.data()[*p] > 0.0, "pixel {p} is outside");
                assert_eq!((ws.fixed[k], ws.fixed_weights[k]), (img.data()[*p], 0.75));
                seen[*p] = true;
            }
        }
        // The draws vary and reach every inside pixel.
        assert_eq!(seen.iter().filter(|s| **s).count(), 40);
    }

    #[test]
    fn the_curvature_is_the_scores_hessian_at_a_perfect_match() {
        use crate::ncc::Similarity;
        use rayemb_drr::Phantom;
        use rayemb_geom::CArmPose;
        // At a pose whose DRR is the X-ray, the similarity's pixel gradient is zero, so the
        // term the curvature drops (that gradient times the render's second derivatives)
        // vanishes: the curvature must be minus the Hessian of the score in the pose, here by
        // central differences of the rendered gradient.
        let mu = Phantom::builder().seed(3).dims([40, 40, 40]).build().unwrap().attenuation().unwrap();
        let volume = MarchVolume::new(&mu).unwrap();
        let marcher = RayMarcher::default().with_step_mm(1.0).unwrap();
        let camera = Camera::new(
            Detector::square(48, 300.0, 1020.0).unwrap(),
            CArmPose::new(0.2, 0.1, 0.0, 850.0, mu.center()).world_to_camera(),
        );
        let pivot = camera.world_to_camera().apply(&mu.center());
        let xray = marcher.render(&volume, &camera).unwrap();
        let similarity = Similarity::with_gradient();
        let mut ws = LevelWorkspace::new(&xray, None, None);
        let gradient_at = |ws: &mut LevelWorkspace, d: &Vector6<f64>| {
            let moved = Camera::new(*camera.detector(), crate::ray_march::perturb(camera.world_to_camera(), &pivot, d));
            ws.evaluate(&marcher, &volume, &moved, &pivot, &xray, None, &similarity, true).unwrap();
            pose_gradient(&ws.grad, &ws.jacobian).unwrap()
        };
        gradient_at(&mut ws, &Vector6::zeros());
        let curvature = ws.curvature(&xray, None, &similarity).unwrap();
        let steps = [0.05, 0.05, 0.2, 2e-4, 2e-4, 2e-4];
        let mut hessian = Matrix6::zeros();
        for a in 0..6 {
            let mut d = Vector6::zeros();
            d[a] = steps[a];
            let column = (gradient_at(&mut ws, &d) - gradient_at(&mut ws, &-d)) / (2.0 * steps[a]);
            hessian.set_column(a, &column);
        }
        let hessian = (hessian + hessian.transpose()) * 0.5;
        for a in 0..6 {
            let (c, h) = (curvature[(a, a)], -hessian[(a, a)]);
            assert!(c > 0.0 && (c - h).abs() < 0.1 * h, "axis {a}: curvature {c} against {h}");
        }
        // The couplings too: the whole matrix within a tenth, in units where a milliradian
        // counts as a tenth of a millimetre (so that no block swamps the others).
        let s = Matrix6::from_diagonal(&Vector6::new(1.0, 1.0, 1.0, 0.01, 0.01, 0.01));
        let (c, h) = (s * curvature * s, -(s * hessian * s));
        assert!((c - h).norm() < 0.1 * h.norm(), "{c} against {h}");
    }
}
