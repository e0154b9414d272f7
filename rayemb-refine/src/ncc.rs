//! Normalised cross-correlation between a DRR (the moving image `x`) and an X-ray (the fixed
//! image `y`): global NCC, local (patch) NCC from box sums, gradient NCC and the paper's weighted
//! multi-scale sum, each with its exact gradient with respect to the DRR's pixels.
//!
//! Images are row-major `f32` slices with row 0 at the top. Both images are standardised first
//! (zero mean, unit variance over the whole image), so every score is invariant to a positive
//! affine change of either image's intensities, and the patch NCC's `eps` is relative to the
//! image's global variance rather than to its arbitrary units.

use crate::error::{RefineError, check_finite, check_len};

/// Standard deviations below this (relative to the mean magnitude plus one) count as a constant
/// image.
const CONSTANT_STD: f64 = 1e-12;

/// Global NCC of `x` against `y` (the Pearson correlation of all pixels), in `[-1, 1]`; with
/// `grad`, writes `d NCC / d x` into it (same length as `x`).
///
/// A constant image correlates with nothing: the score is 0 and the gradient is 0.
///
/// ```
/// use rayemb_refine::global_ncc;
/// let x = [1.0f32, 2.0, 4.0, 3.0];
/// let y: Vec<f32> = x.iter().map(|v| 10.0 - 3.0 * v).collect();
/// assert!((global_ncc(&x, &y, None)? + 1.0).abs() < 1e-12); // anti-correlated
/// let mut g = [0.0; 4];
/// assert!((global_ncc(&x, &x, Some(&mut g))? - 1.0).abs() < 1e-12);
/// assert!(g.iter().all(|v| v.abs() < 1e-12)); // a maximum
/// # Ok::<(), rayemb_refine::RefineError>(())
/// ```
pub fn global_ncc(x: &[f32], y: &[f32], grad: Option<&mut [f64]>) -> Result<f64, RefineError> {
    check_len("moving image", x, x.len())?;
    check_len("fixed image", y, x.len())?;
    check_finite("moving image", x)?;
    check_finite("fixed image", y)?;
    let (mx, sx) = mean_std(x);
    let (my, sy) = mean_std(y);
    let n = x.len() as f64;
    if is_constant(mx, sx) || is_constant(my, sy) {
        if let Some(g) = grad {
            check_grad(g, x.len())?.fill(0.0);
        }
        return Ok(0.0);
    }
    let cov = x.iter().zip(y).map(|(a, b)| (*a as f64 - mx) * (*b as f64 - my)).sum::<f64>() / n;
    let ncc = cov / (sx * sy);
    if let Some(g) = grad {
        let g = check_grad(g, x.len())?;
        // d/dx_i of cov / (sx sy) = (y~_i - ncc x~_i) / (n sx), with ~ the standardised values.
        for ((g, a), b) in g.iter_mut().zip(x).zip(y) {
            *g = ((*b as f64 - my) / sy - ncc * (*a as f64 - mx) / sx) / (n * sx);
        }
    }
    Ok(ncc)
}

/// Mean local NCC over every `patch x patch` window (stride 1, windows inside the image) of two
/// `height x width` images, each standardised globally first; windows' variances get `eps` added
/// (in units of the global variance), so flat windows score near 0 instead of dividing by 0.
/// With `grad`, writes `d score / d x`. Uses integral images: O(pixels) whatever the patch size.
///
/// ```
/// use rayemb_refine::local_ncc;
/// let (h, w) = (16, 16);
/// let x: Vec<f32> = (0..h * w).map(|i| ((i * 37) % 11) as f32).collect();
/// let y: Vec<f32> = x.iter().map(|v| 2.0 * v + 1.0).collect();
/// let s = local_ncc(&x, &y, h, w, 5, 1e-4, None)?;
/// assert!(s > 0.999 && s <= 1.0);
/// # Ok::<(), rayemb_refine::RefineError>(())
/// ```
pub fn local_ncc(
    x: &[f32],
    y: &[f32],
    height: usize,
    width: usize,
    patch: usize,
    eps: f64,
    grad: Option<&mut [f64]>,
) -> Result<f64, RefineError> {
    let sim =
        Similarity::default().with_weights(0.0, 1.0, 0.0)?.with_patch_size(PatchSize::Pixels(patch))?.with_eps(eps)?;
    let mut ws = SimilarityWorkspace::new(height, width);
    sim.evaluate_with(&mut ws, x, y, height, width, grad)
}

/// The size of the local-NCC window.
///
/// ```
/// use rayemb_refine::PatchSize;
/// assert_eq!(PatchSize::default().pixels(224), 23);
/// assert_eq!(PatchSize::default().pixels(256), 26); // scaled with the resolution
/// assert_eq!(PatchSize::Pixels(9).pixels(64), 9);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum PatchSize {
    /// `size` pixels at a 224-pixel-wide image, scaled in proportion to the image's width
    /// (the paper's 23 at 224 px), at least 3.
    At224(f64),
    /// A fixed number of pixels.
    Pixels(usize),
}

impl Default for PatchSize {
    fn default() -> Self {
        PatchSize::At224(23.0)
    }
}

impl PatchSize {
    /// The window's side in pixels for an image `width` pixels wide.
    ///
    /// ```
    /// assert_eq!(rayemb_refine::PatchSize::At224(23.0).pixels(112), 12);
    /// ```
    pub fn pixels(&self, width: usize) -> usize {
        match *self {
            PatchSize::At224(s) => ((s * width as f64 / 224.0).round() as usize).max(3),
            PatchSize::Pixels(p) => p,
        }
    }
}

/// The image similarity the refiner maximises: `global_weight * NCC + local_weight * patch NCC +
/// gradient_weight * gradient NCC`. The default is the paper's (and DiffPose's) multi-scale NCC:
/// weights 0.5 and 0.5 on the whole image and on 23-pixel patches at 224 px, no gradient term.
///
/// ```
/// use rayemb_refine::{Similarity, SimilarityWorkspace};
/// let (h, w) = (32, 32);
/// let x: Vec<f32> = (0..h * w).map(|i| ((i % w) as f32 * 0.3).sin() + (i / w) as f32 * 0.05).collect();
/// let sim = Similarity::default();
/// let mut ws = SimilarityWorkspace::new(h, w);
/// let mut grad = vec![0.0; h * w];
/// let s = sim.evaluate_with(&mut ws, &x, &x, h, w, Some(&mut grad))?;
/// assert!(s > 0.99 && s <= 1.0); // the patch term's eps keeps it a hair below 1
/// # Ok::<(), rayemb_refine::RefineError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Similarity {
    global_weight: f64,
    local_weight: f64,
    gradient_weight: f64,
    patch: PatchSize,
    eps: f64,
}

impl Default for Similarity {
    fn default() -> Self {
        Self { global_weight: 0.5, local_weight: 0.5, gradient_weight: 0.0, patch: PatchSize::default(), eps: 1e-4 }
    }
}

impl Similarity {
    /// Sets the weights of global NCC, patch NCC and gradient NCC (finite, >= 0, not all 0).
    ///
    /// ```
    /// use rayemb_refine::Similarity;
    /// assert!(Similarity::default().with_weights(0.0, 0.0, 0.0).is_err());
    /// let gncc = Similarity::default().with_weights(0.0, 0.0, 1.0)?;
    /// assert_eq!(gncc.weights(), [0.0, 0.0, 1.0]);
    /// # Ok::<(), rayemb_refine::RefineError>(())
    /// ```
    pub fn with_weights(mut self, global: f64, local: f64, gradient: f64) -> Result<Self, RefineError> {
        let w = [global, local, gradient];
        if w.iter().any(|v| !v.is_finite() || *v < 0.0) || w.iter().all(|v| *v == 0.0) {
            return Err(RefineError::InvalidParameter {
                what: "similarity weights",
                reason: format!("{w:?} must be finite, >= 0 and not all 0"),
            });
        }
        [self.global_weight, self.local_weight, self.gradient_weight] = w;
        Ok(self)
    }

    /// Sets the local-NCC window (at least 2 pixels).
    ///
    /// ```
    /// use rayemb_refine::{PatchSize, Similarity};
    /// assert!(Similarity::default().with_patch_size(PatchSize::Pixels(1)).is_err());
    /// ```
    pub fn with_patch_size(mut self, patch: PatchSize) -> Result<Self, RefineError> {
        let ok = match patch {
            PatchSize::At224(s) => s.is_finite() && s > 0.0,
            PatchSize::Pixels(p) => p >= 2,
        };
        if !ok {
            return Err(RefineError::InvalidParameter { what: "patch size", reason: format!("{patch:?}") });
        }
        self.patch = patch;
        Ok(self)
    }

    /// Sets the variance regulariser of the patch NCC, relative to the global variance (finite, > 0).
    ///
    /// ```
    /// assert!(rayemb_refine::Similarity::default().with_eps(0.0).is_err());
    /// ```
    pub fn with_eps(mut self, eps: f64) -> Result<Self, RefineError> {
        if !eps.is_finite() || eps <= 0.0 {
            return Err(RefineError::InvalidParameter { what: "NCC eps", reason: format!("{eps}") });
        }
        self.eps = eps;
        Ok(self)
    }

    /// `[global, local, gradient]` weights.
    ///
    /// ```
    /// assert_eq!(rayemb_refine::Similarity::default().weights(), [0.5, 0.5, 0.0]);
    /// ```
    pub fn weights(&self) -> [f64; 3] {
        [self.global_weight, self.local_weight, self.gradient_weight]
    }

    /// The local-NCC window.
    ///
    /// ```
    /// assert_eq!(rayemb_refine::Similarity::default().patch_size().pixels(128), 13);
    /// ```
    pub fn patch_size(&self) -> PatchSize {
        self.patch
    }

    /// The patch variance regulariser.
    ///
    /// ```
    /// assert_eq!(rayemb_refine::Similarity::default().eps(), 1e-4);
    /// ```
    pub fn eps(&self) -> f64 {
        self.eps
    }

    /// The similarity of `x` (DRR) to `y` (X-ray), both `height x width`; with `grad`, writes
    /// `d similarity / d x`. Allocates a workspace; see [`evaluate_with`](Self::evaluate_with).
    ///
    /// ```
    /// use rayemb_refine::{RefineError, Similarity};
    /// let err = Similarity::default().evaluate(&[0.0; 4], &[0.0; 5], 2, 2, None).unwrap_err();
    /// assert!(matches!(err, RefineError::SizeMismatch { .. }));
    /// ```
    pub fn evaluate(
        &self,
        x: &[f32],
        y: &[f32],
        height: usize,
        width: usize,
        grad: Option<&mut [f64]>,
    ) -> Result<f64, RefineError> {
        let mut ws = SimilarityWorkspace::new(height, width);
        self.evaluate_with(&mut ws, x, y, height, width, grad)
    }

    /// [`evaluate`](Self::evaluate) with reusable buffers (no allocation once `ws` has grown to
    /// the image size). A constant `x` scores 0 with a zero gradient.
    ///
    /// ```
    /// use rayemb_refine::{Similarity, SimilarityWorkspace};
    /// let mut ws = SimilarityWorkspace::new(8, 8);
    /// let y: Vec<f32> = (0..64).map(|i| (i % 7) as f32).collect();
    /// assert_eq!(Similarity::default().evaluate_with(&mut ws, &[1.0; 64], &y, 8, 8, None)?, 0.0);
    /// # Ok::<(), rayemb_refine::RefineError>(())
    /// ```
    pub fn evaluate_with(
        &self,
        ws: &mut SimilarityWorkspace,
        x: &[f32],
        y: &[f32],
        height: usize,
        width: usize,
        mut grad: Option<&mut [f64]>,
    ) -> Result<f64, RefineError> {
        let n = height * width;
        if n == 0 {
            return Err(RefineError::Empty { what: "moving image" });
        }
        check_len("moving image", x, n)?;
        check_len("fixed image", y, n)?;
        check_finite("moving image", x)?;
        check_finite("fixed image", y)?;
        if let Some(g) = grad.as_deref_mut() {
            check_grad(g, n)?.fill(0.0);
        }
        let patch = self.patch.pixels(width);
        if self.local_weight > 0.0 && (patch > height || patch > width) {
            return Err(RefineError::InvalidParameter {
                what: "patch size",
                reason: format!("{patch} px window does not fit a {height} x {width} image"),
            });
        }
        ws.resize(height, width);
        let (mx, sx) = mean_std(x);
        let (my, sy) = mean_std(y);
        if is_constant(mx, sx) || is_constant(my, sy) {
            return Ok(0.0);
        }
        for i in 0..n {
            ws.a[i] = (x[i] as f64 - mx) / sx;
            ws.b[i] = (y[i] as f64 - my) / sy;
        }
        let want_grad = grad.is_some();
        ws.ga[..n].fill(0.0);
        let mut score = 0.0;
        if self.global_weight > 0.0 {
            let ncc = ws.a[..n].iter().zip(&ws.b[..n]).map(|(a, b)| a * b).sum::<f64>() / n as f64;
            score += self.global_weight * ncc;
            if want_grad {
                let k = self.global_weight / n as f64;
                for i in 0..n {
                    ws.ga[i] += k * ws.b[i];
                }
            }
        }
        if self.local_weight > 0.0 {
            score += self.local_weight * ws.local(height, width, patch, self.eps, self.local_weight, want_grad);
        }
        if let Some(g) = grad.as_deref_mut() {
            // Through the standardisation a~ = (x - mean) / std: project out the mean and the
            // direction of a~ itself, which leave every standardised score unchanged.
            let gm = ws.ga[..n].iter().sum::<f64>() / n as f64;
            let ga = ws.ga[..n].iter().zip(&ws.a[..n]).map(|(g, a)| g * a).sum::<f64>() / n as f64;
            for ((g, d), a) in g.iter_mut().zip(&ws.ga[..n]).zip(&ws.a[..n]) {
                *g = (d - gm - a * ga) / sx;
            }
        }
        if self.gradient_weight > 0.0 {
            score += self.gradient_weight * ws.gradient_ncc(x, y, height, width, self.gradient_weight, grad)?;
        }
        Ok(score)
    }
}

/// Buffers for [`Similarity::evaluate_with`], grown on demand and reused across iterations.
///
/// ```
/// let ws = rayemb_refine::SimilarityWorkspace::new(64, 64);
/// # let _ = ws;
/// ```
#[derive(Debug, Clone, Default)]
pub struct SimilarityWorkspace {
    a: Vec<f64>,
    b: Vec<f64>,
    ga: Vec<f64>,
    sums: [Vec<f64>; 5],
    coef: [Vec<f64>; 4],
    grad_x: [Vec<f32>; 4],
    grad_g: [Vec<f64>; 2],
}

impl SimilarityWorkspace {
    /// Buffers for `height x width` images.
    ///
    /// ```
    /// let _ws = rayemb_refine::SimilarityWorkspace::new(128, 128);
    /// ```
    pub fn new(height: usize, width: usize) -> Self {
        let mut ws = Self::default();
        ws.resize(height, width);
        ws
    }

    fn resize(&mut self, height: usize, width: usize) {
        let n = height * width;
        let ni = (height + 1) * (width + 1);
        for v in [&mut self.a, &mut self.b, &mut self.ga] {
            if v.len() < n {
                v.resize(n, 0.0);
            }
        }
        for v in self.sums.iter_mut().chain(self.coef.iter_mut()) {
            if v.len() < ni {
                v.resize(ni, 0.0);
            }
        }
        for v in &mut self.grad_x {
            if v.len() < n {
                v.resize(n, 0.0);
            }
        }
        for v in &mut self.grad_g {
            if v.len() < n {
                v.resize(n, 0.0);
            }
        }
    }

    /// Mean patch NCC of the standardised `a`, `b`; adds `weight * d/da` into `ga`.
    fn local(&mut self, h: usize, w: usize, p: usize, eps: f64, weight: f64, want_grad: bool) -> f64 {
        let (a, b) = (&self.a[..h * w], &self.b[..h * w]);
        let w1 = w + 1;
        // Integral images of a, b, a², b², ab: S[r][c] = sum over rows < r, cols < c.
        let [sa, sb, saa, sbb, sab] = &mut self.sums;
        for s in [&mut *sa, &mut *sb, &mut *saa, &mut *sbb, &mut *sab] {
            s[..w1].fill(0.0);
        }
        for r in 0..h {
            let (mut ra, mut rb, mut raa, mut rbb, mut rab) = (0.0, 0.0, 0.0, 0.0, 0.0);
            sa[(r + 1) * w1] = 0.0;
            sb[(r + 1) * w1] = 0.0;
            saa[(r + 1) * w1] = 0.0;
            sbb[(r + 1) * w1] = 0.0;
            sab[(r + 1) * w1] = 0.0;
            for c in 0..w {
                let (va, vb) = (a[r * w + c], b[r * w + c]);
                ra += va;
                rb += vb;
                raa += va * va;
                rbb += vb * vb;
                rab += va * vb;
                let (i, up) = ((r + 1) * w1 + c + 1, r * w1 + c + 1);
                sa[i] = sa[up] + ra;
                sb[i] = sb[up] + rb;
                saa[i] = saa[up] + raa;
                sbb[i] = sbb[up] + rbb;
                sab[i] = sab[up] + rab;
            }
        }
        let (ph, pw) = (h + 1 - p, w + 1 - p);
        let np = (p * p) as f64;
        let box_sum = |s: &[f64], r: usize, c: usize| {
            s[(r + p) * w1 + c + p] - s[r * w1 + c + p] - s[(r + p) * w1 + c] + s[r * w1 + c]
        };
        // Per window: ncc = cov / D, D = sqrt((va + eps)(vb + eps)); and the coefficients of its
        // gradient, d ncc / d a_k = (b_k / D - mb / D - a_k ncc / (va + eps) + ma ncc / (va + eps)) / n.
        let pw1 = pw + 1;
        let [ca, cb, cc, cd] = &mut self.coef;
        let mut total = 0.0;
        for c in [&mut *ca, &mut *cb, &mut *cc, &mut *cd] {
            c[..pw1].fill(0.0);
        }
        for r in 0..ph {
            let (mut ra, mut rb, mut rc, mut rd) = (0.0, 0.0, 0.0, 0.0);
            for c in [&mut *ca, &mut *cb, &mut *cc, &mut *cd] {
                c[(r + 1) * pw1] = 0.0;
            }
            for c in 0..pw {
                let ma = box_sum(sa, r, c) / np;
                let mb = box_sum(sb, r, c) / np;
                let va = (box_sum(saa, r, c) / np - ma * ma).max(0.0) + eps;
                let vb = (box_sum(sbb, r, c) / np - mb * mb).max(0.0) + eps;
                let cov = box_sum(sab, r, c) / np - ma * mb;
                let inv_d = 1.0 / (va * vb).sqrt();
                let ncc = cov * inv_d;
                total += ncc;
                if want_grad {
                    let g = ncc / va;
                    ra += inv_d;
                    rb += mb * inv_d;
                    rc += g;
                    rd += ma * g;
                    let (i, up) = ((r + 1) * pw1 + c + 1, r * pw1 + c + 1);
                    ca[i] = ca[up] + ra;
                    cb[i] = cb[up] + rb;
                    cc[i] = cc[up] + rc;
                    cd[i] = cd[up] + rd;
                }
            }
        }
        let count = (ph * pw) as f64;
        if want_grad {
            let k = weight / (np * count);
            // Pixel (r, c) lies in the windows with top-left rows max(0, r + 1 - p) ..= min(r, ph - 1).
            for r in 0..h {
                let (r0, r1) = (r.saturating_sub(p - 1), r.min(ph - 1) + 1);
                for c in 0..w {
                    let (c0, c1) = (c.saturating_sub(p - 1), c.min(pw - 1) + 1);
                    let rect = |s: &[f64]| s[r1 * pw1 + c1] - s[r0 * pw1 + c1] - s[r1 * pw1 + c0] + s[r0 * pw1 + c0];
                    let i = r * w + c;
                    self.ga[i] += k * (b[i] * rect(ca) - rect(cb) - a[i] * rect(cc) + rect(cd));
                }
            }
        }
        total / count
    }

    /// Mean of the global NCCs of the Sobel derivatives along rows and columns; adds
    /// `weight * d/dx` into `grad`.
    fn gradient_ncc(
        &mut self,
        x: &[f32],
        y: &[f32],
        h: usize,
        w: usize,
        weight: f64,
        grad: Option<&mut [f64]>,
    ) -> Result<f64, RefineError> {
        if h < 3 || w < 3 {
            return Err(RefineError::InvalidParameter {
                what: "gradient NCC",
                reason: format!("needs at least 3 x 3 pixels, got {h} x {w}"),
            });
        }
        let m = (h - 2) * (w - 2);
        let [xu, xv, yu, yv] = &mut self.grad_x;
        sobel(x, h, w, &mut xu[..m], &mut xv[..m]);
        sobel(y, h, w, &mut yu[..m], &mut yv[..m]);
        let want = grad.is_some();
        let [gu, gv] = &mut self.grad_g;
        let su = global_ncc(&xu[..m], &yu[..m], want.then_some(&mut gu[..m]))?;
        let sv = global_ncc(&xv[..m], &yv[..m], want.then_some(&mut gv[..m]))?;
        if let Some(g) = grad {
            sobel_adjoint(&gu[..m], &gv[..m], h, w, 0.5 * weight, g);
        }
        Ok(0.5 * (su + sv))
    }
}

/// Sobel derivatives along columns (`du`) and rows (`dv`) at the interior pixels.
fn sobel(x: &[f32], h: usize, w: usize, du: &mut [f32], dv: &mut [f32]) {
    let at = |r: usize, c: usize| x[r * w + c];
    for r in 1..h - 1 {
        for c in 1..w - 1 {
            let o = (r - 1) * (w - 2) + c - 1;
            du[o] = (at(r - 1, c + 1) + 2.0 * at(r, c + 1) + at(r + 1, c + 1))
                - (at(r - 1, c - 1) + 2.0 * at(r, c - 1) + at(r + 1, c - 1));
            dv[o] = (at(r + 1, c - 1) + 2.0 * at(r + 1, c) + at(r + 1, c + 1))
                - (at(r - 1, c - 1) + 2.0 * at(r - 1, c) + at(r - 1, c + 1));
        }
    }
}

/// Adds `weight` times the transpose of [`sobel`] applied to `(gu, gv)` into `out`.
fn sobel_adjoint(gu: &[f64], gv: &[f64], h: usize, w: usize, weight: f64, out: &mut [f64]) {
    for r in 1..h - 1 {
        for c in 1..w - 1 {
            let o = (r - 1) * (w - 2) + c - 1;
            let (u, v) = (gu[o] * weight, gv[o] * weight);
            for (dr, k) in [(0usize, 1.0), (1, 2.0), (2, 1.0)] {
                out[(r + dr - 1) * w + c + 1] += k * u;
                out[(r + dr - 1) * w + c - 1] -= k * u;
            }
            for (dc, k) in [(0usize, 1.0), (1, 2.0), (2, 1.0)] {
                out[(r + 1) * w + c + dc - 1] += k * v;
                out[(r - 1) * w + c + dc - 1] -= k * v;
            }
        }
    }
}

fn mean_std(x: &[f32]) -> (f64, f64) {
    let n = x.len() as f64;
    let m = x.iter().map(|v| *v as f64).sum::<f64>() / n;
    let var = x.iter().map(|v| (*v as f64 - m).powi(2)).sum::<f64>() / n;
    (m, var.sqrt())
}

fn is_constant(mean: f64, std: f64) -> bool {
    std <= CONSTANT_STD * (1.0 + mean.abs())
}

fn check_grad(g: &mut [f64], n: usize) -> Result<&mut [f64], RefineError> {
    if g.len() != n {
        return Err(RefineError::SizeMismatch { what: "gradient buffer", expected: n, got: g.len() });
    }
    Ok(g)
}

/// Standard deviation of an image, for the refiner's check that the X-ray has contrast.
pub(crate) fn std_of(x: &[f32]) -> (f64, bool) {
    let (m, s) = mean_std(x);
    (s, is_constant(m, s))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn smooth_image(h: usize, w: usize, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (a, b, c): (f32, f32, f32) = (rng.random_range(0.1..0.5), rng.random_range(0.1..0.5), rng.random());
        (0..h * w)
            .map(|i| {
                let (r, col) = ((i / w) as f32, (i % w) as f32);
                (a * r).sin() * (b * col).cos() + c * r / h as f32 + 0.3 * rng.random::<f32>()
            })
            .collect()
    }

    /// Central differences of `f` at every `step`-th pixel against `grad`.
    fn check_fd(f: &dyn Fn(&[f32]) -> f64, x: &[f32], grad: &[f64], stride: usize) {
        // f32 pixels: the step must be large enough to be represented, small enough for curvature.
        let hstep = 1e-2f32;
        let scale = grad.iter().fold(0.0f64, |m, g| m.max(g.abs()));
        for i in (0..x.len()).step_by(stride) {
            let mut xp = x.to_vec();
            xp[i] += hstep;
            let mut xm = x.to_vec();
            xm[i] -= hstep;
            let fd = (f(&xp) - f(&xm)) / (2.0 * hstep as f64);
            assert!((fd - grad[i]).abs() <= 2e-3 * scale, "pixel {i}: fd {fd} vs analytic {}", grad[i]);
        }
    }

    #[test]
    fn global_gradient_matches_finite_differences() {
        let (h, w) = (12, 10);
        let x = smooth_image(h, w, 1);
        let y = smooth_image(h, w, 2);
        let mut g = vec![0.0; h * w];
        global_ncc(&x, &y, Some(&mut g)).unwrap();
        check_fd(&|x| global_ncc(x, &y, None).unwrap(), &x, &g, 1);
    }

    #[test]
    fn multiscale_and_gradient_ncc_gradients_match_finite_differences() {
        let (h, w) = (20, 17);
        let x = smooth_image(h, w, 3);
        let y = smooth_image(h, w, 4);
        for sim in [
            Similarity::default().with_patch_size(PatchSize::Pixels(5)).unwrap(),
            Similarity::default().with_weights(0.0, 1.0, 0.0).unwrap().with_patch_size(PatchSize::Pixels(17)).unwrap(),
            Similarity::default().with_weights(0.2, 0.3, 0.5).unwrap().with_patch_size(PatchSize::Pixels(4)).unwrap(),
            Similarity::default().with_weights(0.0, 0.0, 1.0).unwrap(),
        ] {
            let mut g = vec![0.0; h * w];
            sim.evaluate(&x, &y, h, w, Some(&mut g)).unwrap();
            check_fd(&|x| sim.evaluate(x, &y, h, w, None).unwrap(), &x, &g, 3);
        }
    }

    #[test]
    fn local_ncc_equals_brute_force_windows() {
        let (h, w, p, eps) = (9, 11, 4, 1e-3);
        let x = smooth_image(h, w, 5);
        let y = smooth_image(h, w, 6);
        let std = |v: &[f32]| {
            let (m, s) = mean_std(v);
            v.iter().map(|a| (*a as f64 - m) / s).collect::<Vec<f64>>()
        };
        let (a, b) = (std(&x), std(&y));
        let mut total = 0.0;
        let mut count = 0.0;
        for r in 0..=h - p {
            for c in 0..=w - p {
                let idx: Vec<usize> = (0..p * p).map(|k| (r + k / p) * w + c + k % p).collect();
                let n = idx.len() as f64;
                let ma = idx.iter().map(|i| a[*i]).sum::<f64>() / n;
                let mb = idx.iter().map(|i| b[*i]).sum::<f64>() / n;
                let va = idx.iter().map(|i| (a[*i] - ma).powi(2)).sum::<f64>() / n + eps;
                let vb = idx.iter().map(|i| (b[*i] - mb).powi(2)).sum::<f64>() / n + eps;
                let cov = idx.iter().map(|i| (a[*i] - ma) * (b[*i] - mb)).sum::<f64>() / n;
                total += cov / (va * vb).sqrt();
                count += 1.0;
            }
        }
        let fast = local_ncc(&x, &y, h, w, p, eps, None).unwrap();
        assert!((fast - total / count).abs() < 1e-10, "{fast} vs {}", total / count);
    }

    #[test]
    fn self_similarity_is_one_and_affine_invariant() {
        let (h, w) = (32, 30);
        let x = smooth_image(h, w, 7);
        let y = smooth_image(h, w, 8);
        let sim = Similarity::default().with_weights(0.3, 0.5, 0.2).unwrap();
        assert!((global_ncc(&x, &x, None).unwrap() - 1.0).abs() < 1e-12);
        // The patch term's eps keeps it a hair below 1 (3-pixel windows of a smooth image have
        // small variances); with a negligible eps it is 1.
        let own = sim.evaluate(&x, &x, h, w, None).unwrap();
        assert!(own < 1.0 && own > 0.995, "{own}");
        assert!((local_ncc(&x, &x, h, w, 3, 1e-12, None).unwrap() - 1.0).abs() < 1e-6);
        let base = sim.evaluate(&x, &y, h, w, None).unwrap();
        let xs: Vec<f32> = x.iter().map(|v| 250.0 * v - 40.0).collect();
        let ys: Vec<f32> = y.iter().map(|v| 0.01 * v + 3.0).collect();
        let moved = sim.evaluate(&xs, &ys, h, w, None).unwrap();
        assert!((base - moved).abs() < 1e-5, "{base} vs {moved}");
        assert!(base < 0.9);
        let neg: Vec<f32> = x.iter().map(|v| -v).collect();
        assert!((global_ncc(&x, &neg, None).unwrap() + 1.0).abs() < 1e-12);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let sim = Similarity::default();
        assert!(matches!(sim.evaluate(&[], &[], 0, 0, None), Err(RefineError::Empty { .. })));
        let mut img = vec![1.0f32; 64];
        img[5] = f32::NAN;
        let ok: Vec<f32> = (0..64).map(|i| i as f32).collect();
        assert!(matches!(sim.evaluate(&ok, &img, 8, 8, None), Err(RefineError::NonFinite { index: 5, .. })));
        assert!(matches!(sim.evaluate(&ok, &ok[..63], 8, 8, None), Err(RefineError::SizeMismatch { .. })));
        let mut g = vec![0.0; 3];
        assert!(matches!(global_ncc(&ok, &ok, Some(&mut g)), Err(RefineError::SizeMismatch { .. })));
        let big = Similarity::default().with_patch_size(PatchSize::Pixels(9)).unwrap();
        assert!(matches!(big.evaluate(&ok, &ok, 8, 8, None), Err(RefineError::InvalidParameter { .. })));
    }
}
