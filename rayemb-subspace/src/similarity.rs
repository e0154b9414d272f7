//! The similarity hot loop: `sim_i(x) = |U_i^T e(x)| / |e(x)|` (Eq. 6) for `N` subspaces and
//! every pixel, as a tiled GEMM with the reduction fused in.
//!
//! With `E^T` the `P x D` pixel embeddings and `B = [U_1 | ... | U_N]` the stacked bases
//! (`D x N R`), `G = E^T B` holds every `U_i^T e(x)`, and
//! `sim_i(x)^2 = sum_{k < R} G[x, i R + k]^2 / |e(x)|^2`. `G` (`P x N R`, 2.4 GB for the paper's
//! 3000 points on 224 x 224 pixels) is never formed: the kernel walks pixel tiles (rayon, one
//! tile at a time per worker) and point tiles inside each, computes the `tile_pixels x
//! tile_points R` block of `G` with faer's matmul into a per-worker scratch that stays in L2, and
//! immediately reduces it, with SIMD along pixels, to the maximum of `sim^2` over each *cell*
//! (`cell_pixels` consecutive flat pixels) for each point. Only these cell maxima
//! (`N x P / cell_pixels` floats) leave the tile; the argmax, the second peak and the sub-pixel
//! peak are then recovered per point by rescoring a few cells exactly (see [`Peak`]).

use std::sync::Mutex;

use faer::linalg::matmul::matmul;
use faer::traits::pulp::{Arch, Simd, WithSimd};
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

use crate::embedding::EmbeddingMap;
use crate::error::{SubspaceError, check_dim};
use crate::kernel::score_run;
use crate::peak::{Peak, extract_peak};
use crate::search_config::{SearchConfig, n_cells};
use crate::subspace::{Subspace, SubspaceSet};

/// Scratch of the exhaustive search: one `tile_pixels x tile_points R` block of `G` per worker
/// and the `cells x N` cell maxima. Reuse one across searches so the kernel allocates nothing.
///
/// ```
/// use rayemb_subspace::{EmbeddingMap, SearchConfig, SearchScratch, Subspace, SubspaceSet, search_into};
/// let map = EmbeddingMap::from_planar(1, 8, 1, vec![1.0; 8])?;
/// let set = SubspaceSet::new(1, &[Subspace::invalid(1)])?;
/// let config = SearchConfig::default();
/// let mut scratch = SearchScratch::new();
/// scratch.reserve(&map, &set, &config)?;
/// let mut out = vec![None; 1];
/// search_into(&map, &set, &config, &mut scratch, &mut out)?; // no allocation
/// assert!(out[0].is_none()); // the invalid subspace never wins
/// # Ok::<(), rayemb_subspace::SubspaceError>(())
/// ```
#[derive(Debug, Clone, Default)]
pub struct SearchScratch {
    tiles: Vec<f32>,
    cells: Vec<f32>,
}

/// Floats of padding per worker tile so that each tile can start on a 64-byte boundary.
const ALIGN_PAD: usize = 16;

impl SearchScratch {
    /// An empty scratch (grown by [`SearchScratch::reserve`]).
    ///
    /// ```
    /// let s = rayemb_subspace::SearchScratch::new();
    /// assert_eq!(s.floats(), 0);
    /// ```
    pub fn new() -> Self {
        Self::default()
    }

    /// Grows the scratch (never shrinks it) to fit a search of `set` over `map` with `config`
    /// on rayon's current pool.
    ///
    /// ```
    /// # use rayemb_subspace::{EmbeddingMap, SearchConfig, SearchScratch, Subspace, SubspaceSet};
    /// let map = EmbeddingMap::from_planar(4, 4, 2, vec![1.0; 32])?;
    /// let set = SubspaceSet::new(2, &[Subspace::invalid(2)])?;
    /// let mut s = SearchScratch::new();
    /// s.reserve(&map, &set, &SearchConfig::default())?;
    /// assert!(s.floats() > 0);
    /// # Ok::<(), rayemb_subspace::SubspaceError>(())
    /// ```
    pub fn reserve(
        &mut self,
        map: &EmbeddingMap,
        set: &SubspaceSet,
        config: &SearchConfig,
    ) -> Result<(), SubspaceError> {
        config.validate()?;
        let (tiles, cells) = scratch_floats(map, set, config);
        if self.tiles.len() < tiles {
            self.tiles.resize(tiles, 0.0);
        }
        if self.cells.len() < cells {
            self.cells.resize(cells, 0.0);
        }
        Ok(())
    }

    /// Floats held.
    ///
    /// ```
    /// assert_eq!(rayemb_subspace::SearchScratch::default().floats(), 0);
    /// ```
    pub fn floats(&self) -> usize {
        self.tiles.len() + self.cells.len()
    }

    /// The cell maxima of the last pass, `[cell][point]`.
    pub(crate) fn cells(&self) -> &[f32] {
        &self.cells
    }
}

/// `(tile floats for all workers, cell floats)` a search needs.
fn scratch_floats(map: &EmbeddingMap, set: &SubspaceSet, config: &SearchConfig) -> (usize, usize) {
    let tile = tile_stride(map, set, config);
    (tile * config.workers(), n_cells(map.pixels(), config) * set.len())
}

fn tile_stride(map: &EmbeddingMap, set: &SubspaceSet, config: &SearchConfig) -> usize {
    let rows = config.tile_pixels.min(map.pixels());
    let pts = config.tile_points.min(set.len().max(1));
    rows * pts * set.cols_per_point() + ALIGN_PAD
}

/// Exhaustive search for every subspace of `set` over every pixel of `map`: the argmax, its
/// similarity, the second peak outside `config.exclusion_radius` and a sub-pixel peak, or `None`
/// for an invalid (rank 0) subspace. Allocates its scratch; see [`search_into`] to reuse one.
///
/// ```
/// use faer::Mat;
/// use rayemb_subspace::{EmbeddingMap, SearchConfig, Subspace, SubspaceSet, search};
/// // 3 x 4 pixels, D = 2: every pixel is (1, 0) except (row 1, col 2) = (0, 1).
/// let mut data = vec![1.0f32; 12];
/// data.extend(vec![0.0f32; 12]);
/// data[6] = 0.0;
/// data[12 + 6] = 1.0;
/// let map = EmbeddingMap::from_planar(3, 4, 2, data)?;
/// let s = Subspace::from_templates(Mat::<f32>::from_fn(2, 1, |i, _| [0.1, 1.0][i]).as_ref())?;
/// let peaks = search(&map, &SubspaceSet::new(2, &[s])?, &SearchConfig::default())?;
/// let peak = peaks[0].as_ref().unwrap();
/// assert_eq!((peak.row, peak.col), (1, 2));
/// assert!(peak.value > 0.99);
/// # Ok::<(), rayemb_subspace::SubspaceError>(())
/// ```
pub fn search(
    map: &EmbeddingMap,
    set: &SubspaceSet,
    config: &SearchConfig,
) -> Result<Vec<Option<Peak>>, SubspaceError> {
    let mut scratch = SearchScratch::new();
    scratch.reserve(map, set, config)?;
    let mut out = vec![None; set.len()];
    search_into(map, set, config, &mut scratch, &mut out)?;
    Ok(out)
}

/// The allocation-free kernel under [`search`]: writes one result per subspace into `out`
/// (length `set.len()`), using `scratch` (see [`SearchScratch::reserve`]).
///
/// ```
/// use rayemb_subspace::{EmbeddingMap, SearchConfig, SearchScratch, Subspace, SubspaceSet, SubspaceError, search_into};
/// let map = EmbeddingMap::from_planar(1, 8, 1, vec![1.0; 8])?;
/// let set = SubspaceSet::new(1, &[Subspace::invalid(1)])?;
/// let mut out = vec![None; 1];
/// let err = search_into(&map, &set, &SearchConfig::default(), &mut SearchScratch::new(), &mut out);
/// assert!(matches!(err, Err(SubspaceError::ScratchTooSmall { .. })));
/// # Ok::<(), SubspaceError>(())
/// ```
pub fn search_into(
    map: &EmbeddingMap,
    set: &SubspaceSet,
    config: &SearchConfig,
    scratch: &mut SearchScratch,
    out: &mut [Option<Peak>],
) -> Result<(), SubspaceError> {
    crate::error::check_len("search output", set.len(), out.len())?;
    cell_maxima(map, set, config, scratch)?;
    let n = set.len();
    let cells = &scratch.cells[..n_cells(map.pixels(), config) * n];
    let fill = |(chunk, block): (usize, &mut [Option<Peak>])| {
        for (j, slot) in block.iter_mut().enumerate() {
            *slot = extract_peak(map, set, chunk * PEAK_CHUNK + j, cells, config);
        }
    };
    if config.parallel {
        out.par_chunks_mut(PEAK_CHUNK).enumerate().for_each(fill);
    } else {
        out.chunks_mut(PEAK_CHUNK).enumerate().for_each(fill);
    }
    Ok(())
}

/// Points per rayon job of the peak extraction: consecutive points share the cache lines of the
/// `[cell][point]` cell maxima.
const PEAK_CHUNK: usize = 64;

/// Fills `scratch.cells[c * N + i]` with `max sim_i^2` over cell `c` (`-inf` for cells past the
/// image).
pub(crate) fn cell_maxima(
    map: &EmbeddingMap,
    set: &SubspaceSet,
    config: &SearchConfig,
    scratch: &mut SearchScratch,
) -> Result<(), SubspaceError> {
    config.validate()?;
    check_dim("subspace set", map.dim(), set.dim())?;
    let (_, cell_need) = scratch_floats(map, set, config);
    let stride = tile_stride(map, set, config);
    // A scratch reserved on a smaller pool runs with fewer workers rather than failing.
    let workers = config.workers().min(scratch.tiles.len() / stride);
    if workers == 0 {
        return Err(SubspaceError::ScratchTooSmall { what: "GEMM tiles", needed: stride, got: scratch.tiles.len() });
    }
    if scratch.cells.len() < cell_need {
        return Err(SubspaceError::ScratchTooSmall {
            what: "cell maxima",
            needed: cell_need,
            got: scratch.cells.len(),
        });
    }
    let n = set.len();
    if n == 0 {
        return Ok(());
    }
    let per_tile = (config.tile_pixels / config.cell_pixels) * n;
    let queue = Mutex::new(scratch.cells[..cell_need].chunks_mut(per_tile).enumerate());
    let work = |tile: &mut [f32]| {
        let offset = tile.as_ptr().align_offset(64).min(ALIGN_PAD);
        let tile = &mut tile[offset..];
        loop {
            let next = match queue.lock() {
                Ok(mut q) => q.next(),
                Err(poisoned) => poisoned.into_inner().next(),
            };
            let Some((j, cells)) = next else { break };
            pixel_tile(map, set, config, j, tile, cells);
        }
    };
    if workers > 1 {
        rayon::scope(|s| {
            for tile in scratch.tiles.chunks_mut(stride).take(workers) {
                let work = &work;
                s.spawn(move |_| work(tile));
            }
        });
    } else {
        work(&mut scratch.tiles[..stride]);
    }
    Ok(())
}

/// One pixel tile against every point tile: GEMM into `g`, then the fused cell maxima.
fn pixel_tile(
    map: &EmbeddingMap,
    set: &SubspaceSet,
    config: &SearchConfig,
    j: usize,
    g: &mut [f32],
    cells: &mut [f32],
) {
    let (p, d, r, n) = (map.pixels(), map.dim(), set.cols_per_point(), set.len());
    let p0 = j * config.tile_pixels;
    let np = config.tile_pixels.min(p - p0);
    // E^T rows p0..p0+np: column d of E^T is channel plane d, so the column stride is P.
    let lhs = MatRef::from_column_major_slice_with_stride(&map.planar()[p0..], np, d, p);
    let inv = &map.inv_norm_sq()[p0..p0 + np];
    let arch = Arch::new();
    let mut i0 = 0;
    while i0 < n {
        let ni = config.tile_points.min(n - i0);
        let cols = ni * r;
        let rhs = MatRef::from_column_major_slice(&set.stacked()[i0 * r * d..(i0 + ni) * r * d], d, cols);
        let dst = MatMut::from_column_major_slice_mut(&mut g[..np * cols], np, cols);
        matmul(dst, Accum::Replace, lhs, rhs, 1.0f32, Par::Seq);
        arch.dispatch(ReduceTile {
            g: &g[..np * cols],
            np,
            ni,
            r,
            inv,
            cell: config.cell_pixels,
            cells_per_tile: config.tile_pixels / config.cell_pixels,
            out: cells,
            n,
            i0,
        });
        i0 += ni;
    }
}

/// The fused reduction of one `np x ni R` block of `G`.
struct ReduceTile<'a> {
    g: &'a [f32],
    np: usize,
    ni: usize,
    r: usize,
    inv: &'a [f32],
    cell: usize,
    cells_per_tile: usize,
    out: &'a mut [f32],
    n: usize,
    i0: usize,
}

impl WithSimd for ReduceTile<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        match self.r {
            1 => reduce_tile::<S, 1>(simd, self),
            2 => reduce_tile::<S, 2>(simd, self),
            3 => reduce_tile::<S, 3>(simd, self),
            4 => reduce_tile::<S, 4>(simd, self),
            5 => reduce_tile::<S, 5>(simd, self),
            6 => reduce_tile::<S, 6>(simd, self),
            7 => reduce_tile::<S, 7>(simd, self),
            8 => reduce_tile::<S, 8>(simd, self),
            _ => reduce_tile_dyn(self),
        }
    }
}

#[inline(always)]
fn reduce_tile<S: Simd, const R: usize>(simd: S, t: ReduceTile<'_>) {
    let ReduceTile { g, np, ni, inv, cell, cells_per_tile, out, n, i0, .. } = t;
    for a in 0..ni {
        let cols: [&[f32]; R] = std::array::from_fn(|k| &g[(a * R + k) * np..(a * R + k + 1) * np]);
        for q in 0..cells_per_tile {
            let s = q * cell;
            let e = (s + cell).min(np);
            out[q * n + i0 + a] = if s >= e { f32::NEG_INFINITY } else { cell_max::<S, R>(simd, &cols, inv, s, e) };
        }
    }
}

/// `max_x sum_k cols[k][x]^2 * inv[x]` over `x in s..e`.
#[inline(always)]
fn cell_max<S: Simd, const R: usize>(simd: S, cols: &[&[f32]; R], inv: &[f32], s: usize, e: usize) -> f32 {
    let (wv, wt) = S::as_simd_f32s(&inv[s..e]);
    let len = wv.len();
    let split: [(&[S::f32s], &[f32]); R] = std::array::from_fn(|k| S::as_simd_f32s(&cols[k][s..e]));
    let heads: [&[S::f32s]; R] = std::array::from_fn(|k| &split[k].0[..len]);
    let mut m = simd.splat_f32s(f32::NEG_INFINITY);
    for (x, &w) in wv.iter().enumerate() {
        let g0 = heads[0][x];
        let mut acc = simd.mul_f32s(g0, g0);
        for h in &heads[1..] {
            let gk = h[x];
            acc = simd.mul_add_e_f32s(gk, gk, acc);
        }
        m = simd.max_f32s(m, simd.mul_f32s(acc, w));
    }
    let mut best = simd.reduce_max_f32s(m);
    for (x, &w) in wt.iter().enumerate() {
        let acc: f32 = split.iter().map(|(_, tail)| tail[x] * tail[x]).sum();
        best = best.max(acc * w);
    }
    best
}

fn reduce_tile_dyn(t: ReduceTile<'_>) {
    let ReduceTile { g, np, ni, r, inv, cell, cells_per_tile, out, n, i0 } = t;
    for a in 0..ni {
        for q in 0..cells_per_tile {
            let s = q * cell;
            let e = (s + cell).min(np);
            let mut best = f32::NEG_INFINITY;
            for x in s..e {
                let acc: f32 = (0..r).map(|k| g[(a * r + k) * np + x]).map(|v| v * v).sum();
                best = best.max(acc * inv[x]);
            }
            out[q * n + i0 + a] = best;
        }
    }
}

/// The full similarity heatmap of one subspace over `map`, row-major `H x W` (for figures; the
/// search never materialises it). Zero for an invalid subspace or a zero embedding.
///
/// ```
/// use faer::Mat;
/// use rayemb_subspace::{EmbeddingMap, Subspace, heatmap};
/// let map = EmbeddingMap::from_interleaved(1, 2, 2, &[1.0, 0.0, 1.0, 1.0])?;
/// let s = Subspace::from_templates(Mat::<f32>::from_fn(2, 1, |i, _| [1.0, 0.0][i]).as_ref())?;
/// let h = heatmap(&map, &s)?;
/// assert!((h[0] - 1.0).abs() < 1e-6 && (h[1] - 0.5f32.sqrt()).abs() < 1e-6);
/// # Ok::<(), rayemb_subspace::SubspaceError>(())
/// ```
pub fn heatmap(map: &EmbeddingMap, subspace: &Subspace) -> Result<Vec<f32>, SubspaceError> {
    check_dim("subspace", map.dim(), subspace.dim())?;
    let mut out = vec![0.0f32; map.pixels()];
    if subspace.is_valid() {
        let basis: Vec<f32> = (0..subspace.rank())
            .flat_map(|k| (0..subspace.dim()).map(move |i| (k, i)))
            .map(|(k, i)| subspace.basis()[(i, k)])
            .collect();
        out.par_chunks_mut(4096).enumerate().for_each(|(c, chunk)| {
            score_run(map, &basis, subspace.rank(), c * 4096, chunk);
            chunk.iter_mut().for_each(|v| *v = v.sqrt());
        });
    }
    Ok(out)
}
