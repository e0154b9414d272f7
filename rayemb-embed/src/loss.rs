//! The training objective of Sec. 3.2: each 3D point's template embeddings span a subspace (built
//! differentiably by Gram-Schmidt), every query pixel is scored by `|Uᵀe| / |e|`, and InfoNCE over
//! all pixels of the query (Eq. 8) pulls the true projection's score up.

use candle_core::{D, DType, Device, Result, Tensor};

/// Orthonormal bases by modified Gram-Schmidt, written with basic ops so that gradients flow.
///
/// `f`: `N x T x D` (point, template, embedding); `mask`: `N x T`, 1 for templates that see the
/// point and 0 for those that do not (their columns come out zero, so they neither count nor
/// poison the others). Returns `N x T x D`, rows orthonormal or zero. A column (nearly) in the
/// span of the previous ones also comes out (nearly) zero: its residual is scaled by
/// `|v| / (|v|² + ε|f|²)^{1/2}`-style damping rather than blown up to unit length.
///
/// ```
/// use candle_core::{Device, Tensor};
/// let f = Tensor::new(&[[[3f32, 0.0], [1.0, 1.0]]], &Device::Cpu)?; // N = 1, T = 2, D = 2
/// let mask = Tensor::new(&[[1f32, 1.0]], &Device::Cpu)?;
/// let u = rayemb_embed::gram_schmidt(&f, &mask)?.to_vec3::<f32>()?;
/// assert!((u[0][0][0] - 1.0).abs() < 1e-5 && (u[0][1][1] - 1.0).abs() < 1e-5);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn gram_schmidt(f: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let (_n, t, _d) = f.dims3()?;
    let mut basis: Vec<Tensor> = Vec::with_capacity(t);
    for k in 0..t {
        let fk = f.narrow(1, k, 1)?.squeeze(1)?; // N x D
        let mut v = fk.clone();
        for u in &basis {
            let proj = (u * &v)?.sum_keepdim(1)?; // N x 1
            v = (v - u.broadcast_mul(&proj)?)?;
        }
        let scale = fk.sqr()?.sum_keepdim(1)?; // |f|²
        let norm2 = v.sqr()?.sum_keepdim(1)?;
        // Relative damping: a residual far below |f| is numerical noise, not a direction.
        let denom = ((norm2 + (scale * 1e-6)?)? + 1e-12)?.sqrt()?;
        let m = mask.narrow(1, k, 1)?; // N x 1
        basis.push(v.broadcast_div(&denom)?.broadcast_mul(&m)?);
    }
    Tensor::stack(&basis, 1)
}

/// Eq. 6 for every point and pixel: `sim[i, x] = |U_iᵀ e(x)| / |e(x)|`.
///
/// `basis`: `N x T x D` (from [`gram_schmidt`]); `pixels`: `P x D` query embeddings. Returns
/// `N x P`, in `[0, 1]`.
///
/// ```
/// use candle_core::{Device, Tensor};
/// let u = Tensor::new(&[[[1f32, 0.0]]], &Device::Cpu)?; // one point, basis e1
/// let e = Tensor::new(&[[2f32, 0.0], [0.0, 1.0], [1.0, 1.0]], &Device::Cpu)?;
/// let s = rayemb_embed::subspace_similarity(&u, &e)?.to_vec2::<f32>()?;
/// assert!((s[0][0] - 1.0).abs() < 1e-4 && s[0][1].abs() < 1e-4 && (s[0][2] - 0.7071).abs() < 1e-3);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn subspace_similarity(basis: &Tensor, pixels: &Tensor) -> Result<Tensor> {
    let (n, t, d) = basis.dims3()?;
    let p = pixels.dim(0)?;
    let g = basis.reshape((n * t, d))?.matmul(&pixels.t()?)?; // (N T) x P
    let proj2 = g.sqr()?.reshape((n, t, p))?.sum(1)?; // N x P
    let e2 = pixels.sqr()?.sum(1)?.reshape((1, p))?;
    // The small constants keep sqrt differentiable at 0 and a zero embedding at score 0.
    (proj2 + 1e-12)?.sqrt()?.broadcast_div(&(e2 + 1e-12)?.sqrt()?)
}

/// InfoNCE over all pixels (Eq. 8): the mean over points of `-log softmax(sim / τ)[target]`.
///
/// `similarity`: `N x P`; `targets`: the true pixel (flat index) of each point; `weights`: 1 for
/// points that count, 0 for those that do not (for example points with no visible template).
///
/// ```
/// use candle_core::{Device, Tensor};
/// let s = Tensor::new(&[[0.9f32, 0.1, 0.2]], &Device::Cpu)?;
/// let good = rayemb_embed::info_nce(&s, &[0], &[1.0], 0.1)?.to_scalar::<f32>()?;
/// let bad = rayemb_embed::info_nce(&s, &[1], &[1.0], 0.1)?.to_scalar::<f32>()?;
/// assert!(good < bad);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn info_nce(similarity: &Tensor, targets: &[u32], weights: &[f32], temperature: f64) -> Result<Tensor> {
    let (n, _p) = similarity.dims2()?;
    let dev = similarity.device();
    let logits = (similarity / temperature)?;
    let log_p = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
    let idx = Tensor::from_slice(targets, (n, 1), dev)?;
    let picked = log_p.gather(&idx, 1)?.squeeze(1)?; // N
    let w = Tensor::from_slice(weights, n, dev)?;
    let total: f32 = weights.iter().sum();
    (picked * w)?.sum_all()?.affine(-1.0 / total.max(1.0) as f64, 0.0)
}

/// Eqs. 6 and 8 fused: per point `i`, `-log softmax_x(sim[i, x] / τ)[target_i]` over all
/// pixels `x`, the same values as [`subspace_similarity`] then [`info_nce`] without the `N x P`
/// intermediate tensors (the training loop's hot path; its backward is hand-written).
///
/// `basis`: `N x T x D`; `pixels`: `P x D`; `targets`: one flat pixel index per point. Returns
/// the `N` per-point losses.
///
/// ```
/// use candle_core::{Device, Tensor};
/// let u = Tensor::new(&[[[1f32, 0.0]]], &Device::Cpu)?;
/// let e = Tensor::new(&[[2f32, 0.0], [0.0, 1.0]], &Device::Cpu)?;
/// let right = rayemb_embed::subspace_info_nce(&u, &e, &[0], 0.1)?.to_vec1::<f32>()?[0];
/// let wrong = rayemb_embed::subspace_info_nce(&u, &e, &[1], 0.1)?.to_vec1::<f32>()?[0];
/// assert!(right < 1e-3 && wrong > 9.0);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn subspace_info_nce(basis: &Tensor, pixels: &Tensor, targets: &[u32], temperature: f64) -> Result<Tensor> {
    let op = crate::ops::SubspaceInfoNce { targets: targets.to_vec(), temperature: temperature as f32 };
    basis.contiguous()?.apply_op2(&pixels.contiguous()?, op)
}

/// [`subspace_info_nce`] on pixel embeddings interpolated bilinearly from the encoder's raw
/// cells: `raw` is one image's `h x w x D` cells (as [`crate::Encoder::forward`] gives per image)
/// and `pixels` the `(H, W)` grid that [`crate::Encoder::upsample_to_pixels`] would produce. The
/// same values and gradients as `subspace_info_nce(basis, upsample_to_pixels(raw, H, W), ..)`;
/// [`subspace_info_nce_queries`] with every point in the one image.
///
/// ```
/// use candle_core::{Device, Tensor};
/// let u = Tensor::new(&[[[1f32, 0.0]]], &Device::Cpu)?;
/// let raw = Tensor::new(&[[[2f32, 0.0], [0.0, 1.0]]], &Device::Cpu)?; // 1 x 2 cells
/// // Pixel 0 of a 1 x 8 grid reads the first cell only: the true projection scores 1.
/// let right = rayemb_embed::subspace_info_nce_cells(&u, &raw, (1, 8), &[0], 0.1)?.to_vec1::<f32>()?[0];
/// let wrong = rayemb_embed::subspace_info_nce_cells(&u, &raw, (1, 8), &[7], 0.1)?.to_vec1::<f32>()?[0];
/// assert!(right < wrong);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn subspace_info_nce_cells(
    basis: &Tensor,
    raw: &Tensor,
    pixels: (usize, usize),
    targets: &[u32],
    temperature: f64,
) -> Result<Tensor> {
    let slots = vec![0u32; targets.len()];
    subspace_info_nce_queries(basis, &raw.unsqueeze(0)?, &slots, pixels, targets, temperature)
}

/// The InfoNCE of every point of a batch of queries in one op: point `i` (basis `basis[i]`,
/// `N x T x D`) is scored over the pixels of query `slots[i]` of `raw` (`B x h x w x D` cells,
/// upsampled to `pixels` = `(H, W)`) with its true projection at pixel `targets[i]`
/// (row-major). Returns the `N` per-point losses. One graph node, where a loop over queries
/// would select each query's cells with a `narrow` whose backward is a zero-filled gradient of
/// the whole batch.
///
/// ```
/// use candle_core::{Device, Tensor};
/// let u = Tensor::new(&[[[1f32, 0.0]], [[0.0, 1.0]]], &Device::Cpu)?; // two points
/// let raw = Tensor::new(&[[[[2f32, 0.0], [0.0, 1.0]]], [[[0.0, 1.0], [2.0, 0.0]]]], &Device::Cpu)?;
/// // Point 0 in query 0 (basis e1: its best pixel is 0), point 1 in query 1 (e2: also pixel 0).
/// let l = rayemb_embed::subspace_info_nce_queries(&u, &raw, &[0, 1], (1, 8), &[0, 0], 0.1)?;
/// let swapped = rayemb_embed::subspace_info_nce_queries(&u, &raw, &[1, 0], (1, 8), &[0, 0], 0.1)?;
/// assert!(l.sum_all()?.to_scalar::<f32>()? < swapped.sum_all()?.to_scalar::<f32>()?);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn subspace_info_nce_queries(
    basis: &Tensor,
    raw: &Tensor,
    slots: &[u32],
    pixels: (usize, usize),
    targets: &[u32],
    temperature: f64,
) -> Result<Tensor> {
    let op = crate::ops::RawSubspaceInfoNce {
        slots: slots.to_vec(),
        targets: targets.to_vec(),
        temperature: temperature as f32,
        pixels,
    };
    basis.contiguous()?.apply_op2(&raw.contiguous()?, op)
}

/// The `n x (h·w)` matrix that samples an `h x w` grid of cells bilinearly at pixel positions
/// `(u, v)` of an image `stride` times larger (cell `(i, j)` centred at pixel
/// `((j + 0.5) stride, (i + 0.5) stride)`), clamping at the outer cell centres. Multiplying it
/// with the grid's `(h·w) x D` embeddings reads each point's embedding, differentiably.
///
/// ```
/// use candle_core::Device;
/// let m = rayemb_embed::bilinear_sampling_matrix(&[(4.0, 4.0)], 2, 2, 4.0, &Device::Cpu)?;
/// let row = m.to_vec2::<f32>()?;
/// assert!(row[0].iter().all(|w| (w - 0.25).abs() < 1e-6)); // the centre of a 2 x 2 grid
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn bilinear_sampling_matrix(uv: &[(f64, f64)], h: usize, w: usize, stride: f64, device: &Device) -> Result<Tensor> {
    let mut m = vec![0f32; uv.len() * h * w];
    for (k, (u, v)) in uv.iter().enumerate() {
        let x = (u / stride - 0.5).clamp(0.0, (w - 1) as f64);
        let y = (v / stride - 0.5).clamp(0.0, (h - 1) as f64);
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
        let row = &mut m[k * h * w..(k + 1) * h * w];
        row[y0 * w + x0] += (1.0 - fx) * (1.0 - fy);
        row[y0 * w + x1] += fx * (1.0 - fy);
        row[y1 * w + x0] += (1.0 - fx) * fy;
        row[y1 * w + x1] += fx * fy;
    }
    Tensor::from_vec(m, (uv.len(), h * w), device)?.to_dtype(DType::F32)
}
