//! The paper's formulation of the similarity, as a reference and a baseline: per point the
//! `D x D` projector `P = F F^+` (Eq. 5, faer's `f32` pseudo-inverse, whose rank cut is
//! `max(D, T) * eps * sigma_max` like torch's), then `P e` for every pixel (faer's matmul on
//! blocks of 4096 pixels) and the cosine `e . P e / (|e| |P e|)` (Eq. 6).
//!
//! It costs `2 D^2` multiply-adds per point and pixel against `2 D r` for `|U^T e|` with an
//! orthonormal `U` ([`search`](crate::search)): 8 times more at `D = 32`, `r = 4`, before the
//! memory traffic of the `D x P` product.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par};
use rayon::prelude::*;

use crate::embedding::EmbeddingMap;
use crate::error::{SubspaceError, check_dim};
use crate::template::{TemplateBank, TemplateSubsets};

/// Pixels per block of `P E`.
const BLOCK: usize = 4096;

/// The paper's projector `P = F F^+` of a `D x T` template matrix (columns are templates).
///
/// ```
/// use faer::Mat;
/// use rayemb_subspace::naive::projector;
/// let f = Mat::<f32>::from_fn(3, 1, |i, _| [0.0, 2.0, 0.0][i]);
/// let p = projector(f.as_ref())?;
/// assert!((p[(1, 1)] - 1.0).abs() < 1e-6 && p[(0, 0)].abs() < 1e-6);
/// # Ok::<(), rayemb_subspace::SubspaceError>(())
/// ```
pub fn projector(templates: MatRef<'_, f32>) -> Result<Mat<f32>, SubspaceError> {
    let d = templates.nrows();
    if templates.ncols() == 0 || (0..templates.ncols()).all(|j| (0..d).all(|i| templates[(i, j)] == 0.0)) {
        return Ok(Mat::zeros(d, d));
    }
    for j in 0..templates.ncols() {
        for i in 0..d {
            let v = templates[(i, j)];
            if !v.is_finite() {
                return Err(SubspaceError::NonFiniteTemplate { point: 0, template: j, channel: i, value: v });
            }
        }
    }
    let pinv = templates.thin_svd().map_err(|_| SubspaceError::SvdFailed { point: 0 })?.pseudoinverse();
    let mut p = Mat::<f32>::zeros(d, d);
    matmul(p.as_mut(), Accum::Replace, templates, pinv.as_ref(), 1.0f32, Par::Seq);
    Ok(p)
}

/// The heatmap `cos(e, P e)` of one template matrix over `map`, row-major `H x W` (0 where
/// `e = 0` or `P e = 0`).
///
/// ```
/// use faer::Mat;
/// use rayemb_subspace::{EmbeddingMap, naive::naive_heatmap};
/// let map = EmbeddingMap::from_interleaved(1, 2, 2, &[1.0, 0.0, 1.0, 1.0])?;
/// let f = Mat::<f32>::from_fn(2, 1, |i, _| [1.0, 0.0][i]);
/// let h = naive_heatmap(&map, f.as_ref())?;
/// assert!((h[0] - 1.0).abs() < 1e-6 && (h[1] - 0.5f32.sqrt()).abs() < 1e-6);
/// # Ok::<(), rayemb_subspace::SubspaceError>(())
/// ```
pub fn naive_heatmap(map: &EmbeddingMap, templates: MatRef<'_, f32>) -> Result<Vec<f32>, SubspaceError> {
    check_dim("template matrix", map.dim(), templates.nrows())?;
    let p = projector(templates)?;
    let mut out = vec![0.0f32; map.pixels()];
    let mut y = vec![0.0f32; map.dim() * BLOCK];
    for (b, chunk) in out.chunks_mut(BLOCK).enumerate() {
        cosine_block(map, p.as_ref(), b * BLOCK, &mut y, |x, cos| chunk[x] = cos);
    }
    Ok(out)
}

/// The argmax pixel (flat index `r * W + c`) and its similarity for every entry of `subsets`,
/// by the paper's formulation, in parallel over entries; `None` for a point seen in no template.
///
/// ```
/// use rayemb_subspace::{SearchConfig, SubspaceSet, SyntheticConfig, SyntheticWorkload, TemplateSubsets, search};
/// use rayemb_subspace::naive::naive_search;
/// let w = SyntheticWorkload::generate(&SyntheticConfig::default().with_size(32, 32).with_points(3))?;
/// let lists: Vec<_> = (0..3).map(|i| (i, w.bank.visible_templates(i).take(4).collect())).collect();
/// let subsets = TemplateSubsets::from_lists(&w.bank, &lists)?;
/// let naive = naive_search(&w.map, &w.bank, &subsets)?;
/// let fast = search(&w.map, &SubspaceSet::from_bank(&w.bank, &subsets)?, &SearchConfig::default())?;
/// for (n, f) in naive.iter().zip(&fast) {
///     let (n, f) = (n.unwrap(), f.unwrap());
///     assert!((n.1 - f.value).abs() < 1e-5);
/// }
/// # Ok::<(), rayemb_subspace::SubspaceError>(())
/// ```
pub fn naive_search(
    map: &EmbeddingMap,
    bank: &TemplateBank,
    subsets: &TemplateSubsets,
) -> Result<Vec<Option<(usize, f32)>>, SubspaceError> {
    check_dim("template bank", map.dim(), bank.dim())?;
    let d = map.dim();
    (0..subsets.len())
        .into_par_iter()
        .map_init(
            || vec![0.0f32; d * BLOCK],
            |y, i| {
                let (point, templates) = subsets.get(i);
                if templates.is_empty() {
                    return Ok(None);
                }
                let f = Mat::<f32>::from_fn(d, templates.len(), |r, c| bank.embedding(point, templates[c])[r]);
                let p = projector(f.as_ref()).map_err(|e| relabel(e, point))?;
                let mut best = (0usize, f32::NEG_INFINITY);
                for start in (0..map.pixels()).step_by(BLOCK) {
                    cosine_block(map, p.as_ref(), start, y, |x, cos| {
                        if cos > best.1 {
                            best = (start + x, cos);
                        }
                    });
                }
                Ok(Some(best))
            },
        )
        .collect()
}

fn relabel(e: SubspaceError, point: usize) -> SubspaceError {
    match e {
        SubspaceError::NonFiniteTemplate { template, channel, value, .. } => {
            SubspaceError::NonFiniteTemplate { point, template, channel, value }
        }
        SubspaceError::SvdFailed { .. } => SubspaceError::SvdFailed { point },
        other => other,
    }
}

/// `Y = P E[:, start..start + len]` into `y` (row-major `D x len`), then `sink(x, cos)` for each
/// pixel of the block in order.
fn cosine_block(map: &EmbeddingMap, p: MatRef<'_, f32>, start: usize, y: &mut [f32], mut sink: impl FnMut(usize, f32)) {
    let (d, pixels) = (map.dim(), map.pixels());
    let len = BLOCK.min(pixels - start);
    let e = MatRef::from_row_major_slice_with_stride(&map.planar()[start..], d, len, pixels);
    let y = &mut y[..d * len];
    matmul(MatMut::from_row_major_slice_mut(y, d, len), Accum::Replace, p, e, 1.0f32, Par::Seq);
    let mut dot = [0.0f32; BLOCK];
    let mut ee = [0.0f32; BLOCK];
    let mut yy = [0.0f32; BLOCK];
    for c in 0..d {
        let (er, yr) = (&map.planar()[c * pixels + start..c * pixels + start + len], &y[c * len..(c + 1) * len]);
        for x in 0..len {
            dot[x] += er[x] * yr[x];
            ee[x] += er[x] * er[x];
            yy[x] += yr[x] * yr[x];
        }
    }
    for x in 0..len {
        // In f64: |e|^2 |P e|^2 can overflow f32.
        let den = (f64::from(ee[x]) * f64::from(yy[x])).sqrt();
        sink(x, if den > 0.0 { (f64::from(dot[x]) / den) as f32 } else { 0.0 });
    }
}
