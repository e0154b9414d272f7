//! Coarse-to-fine search, the fix the paper suggests for its correspondence-search bottleneck:
//! search an average-pooled embedding map exhaustively, then refine a few candidates in small
//! windows at full resolution.
//!
//! For each subspace: the exhaustive kernel runs on the coarse map (`factor^2` times fewer
//! pixels) and keeps its cell maxima; the best `2 * candidates` cells are rescored to their
//! argmax coarse pixels, of which up to `candidates` that are not 8-neighbours of a better one
//! are kept (distinct basins, so a peak that averaging demotes still gets its chance). Each
//! candidate's footprint, grown by `margin` pixels, is scored exactly at full resolution; while
//! the window's maximum lies on its border (not the image's), the window moves to centre on it,
//! at most `max_moves` times. The best full-resolution pixel over all candidates is the peak.
//!
//! Only the windows are seen at full resolution, so [`Peak::second`] is the best window maximum of
//! the *other* candidates farther than the exclusion radius from the peak (a lower bound of the
//! exhaustive search's second peak, 0 if there is none).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::embedding::EmbeddingMap;
use crate::error::{SubspaceError, check_dim, check_len, config};
use crate::kernel::score_run;
use crate::peak::{Peak, peak_at};
use crate::search_config::{MAX_CELL_PIXELS, SearchConfig, n_cells};
use crate::similarity::{SearchScratch, cell_maxima};
use crate::subspace::SubspaceSet;

/// The most candidates per point.
const MAX_CANDIDATES: usize = 8;
/// The widest window side in pixels.
const MAX_WINDOW: usize = 65;

/// Settings of [`coarse_to_fine`].
///
/// The default factor 2 (4 times fewer coarse pixels) keeps the exhaustive peak on maps whose
/// embeddings decorrelate within a pixel or two; factor 4 is about twice as fast again but needs
/// embeddings that are smooth at the 4-pixel scale (as stride-4 encoder features upsampled to
/// pixels are): on the synthetic workload it found the exhaustive peak (within 1 px) for 100% of
/// the points with a 3-pixel blur, but 87% with 1.5 and 54% with 1 (factor 2: 100%, 100%, 99.7%).
///
/// ```
/// use rayemb_subspace::CoarseToFineConfig;
/// let c = CoarseToFineConfig::default().with_factor(4).with_candidates(2);
/// assert_eq!((c.factor, c.candidates, c.margin), (4, 2, 2));
/// assert!(c.validate().is_ok());
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[non_exhaustive]
pub struct CoarseToFineConfig {
    /// Downsampling factor of the coarse map (per axis).
    pub factor: usize,
    /// Distinct coarse candidates refined per point (1 to 8).
    pub candidates: usize,
    /// Full-resolution pixels added around a coarse pixel's footprint (window side
    /// `2 (factor / 2 + margin) + 1`, at most 65).
    pub margin: usize,
    /// How often a window may move to re-centre on a maximum found on its border.
    pub max_moves: usize,
    /// Radius in full-resolution pixels around the peak excluded from the second peak.
    pub exclusion_radius: f64,
    /// Tiling of the coarse exhaustive pass (its `exclusion_radius` is unused).
    pub coarse: SearchConfig,
}

impl Default for CoarseToFineConfig {
    fn default() -> Self {
        Self {
            factor: 2,
            candidates: 4,
            margin: 2,
            max_moves: 3,
            exclusion_radius: 5.0,
            coarse: SearchConfig::default().with_cell_pixels(8),
        }
    }
}

impl CoarseToFineConfig {
    /// Sets [`CoarseToFineConfig::factor`] (default `2`).
    pub fn with_factor(mut self, factor: usize) -> Self {
        self.factor = factor;
        self
    }

    /// Sets [`CoarseToFineConfig::candidates`] (default `4`).
    pub fn with_candidates(mut self, candidates: usize) -> Self {
        self.candidates = candidates;
        self
    }

    /// Sets [`CoarseToFineConfig::margin`] (default `2`).
    pub fn with_margin(mut self, margin: usize) -> Self {
        self.margin = margin;
        self
    }

    /// Sets [`CoarseToFineConfig::max_moves`] (default `3`).
    pub fn with_max_moves(mut self, max_moves: usize) -> Self {
        self.max_moves = max_moves;
        self
    }

    /// Sets [`CoarseToFineConfig::exclusion_radius`] (default `5.0`).
    pub fn with_exclusion_radius(mut self, exclusion_radius: f64) -> Self {
        self.exclusion_radius = exclusion_radius;
        self
    }

    /// Sets [`CoarseToFineConfig::coarse`] (default `SearchConfig::default().with_cell_pixels(8)`).
    pub fn with_coarse(mut self, coarse: SearchConfig) -> Self {
        self.coarse = coarse;
        self
    }

    /// Checks the settings.
    ///
    /// ```
    /// use rayemb_subspace::CoarseToFineConfig;
    /// assert!(CoarseToFineConfig::default().with_candidates(0).validate().is_err());
    /// assert!(CoarseToFineConfig::default().with_margin(40).validate().is_err());
    /// ```
    pub fn validate(&self) -> Result<(), SubspaceError> {
        config(self.factor >= 1, "factor", || format!("must be >= 1, got {}", self.factor))?;
        config((1..=MAX_CANDIDATES).contains(&self.candidates), "candidates", || {
            format!("must be in [1, {MAX_CANDIDATES}], got {}", self.candidates)
        })?;
        config(self.window_side() <= MAX_WINDOW, "margin", || {
            format!("window side 2 (factor / 2 + margin) + 1 = {} exceeds {MAX_WINDOW}", self.window_side())
        })?;
        let r = self.exclusion_radius;
        config(r.is_finite() && r >= 0.0, "exclusion_radius", || format!("must be finite and >= 0, got {r}"))?;
        self.coarse.validate()
    }

    fn half_window(&self) -> usize {
        self.factor / 2 + self.margin
    }

    fn window_side(&self) -> usize {
        2 * self.half_window() + 1
    }
}

/// Coarse-to-fine search of every subspace of `set`; `coarse` must be `map.downsample(factor)`
/// (built once per query image and shared by all rounds). Results are as for
/// [`search`](crate::search), in `map`'s pixel frame; see the [module docs](self) for the method.
///
/// ```
/// use rayemb_subspace::{CoarseToFineConfig, SearchConfig, SubspaceSet, SyntheticConfig, SyntheticWorkload,
///                       TemplateSubsets, coarse_to_fine, search};
/// let w = SyntheticWorkload::generate(&SyntheticConfig::default().with_size(64, 64).with_points(20))?;
/// let lists: Vec<_> = (0..20).map(|i| (i, w.bank.visible_templates(i).take(4).collect())).collect();
/// let set = SubspaceSet::from_bank(&w.bank, &TemplateSubsets::from_lists(&w.bank, &lists)?)?;
/// let config = CoarseToFineConfig::default();
/// let fast = coarse_to_fine(&w.map, &w.map.downsample(config.factor)?, &set, &config)?;
/// let full = search(&w.map, &set, &SearchConfig::default())?;
/// let same = fast.iter().zip(&full).filter(|(a, b)| a.map(|p| (p.row, p.col)) == b.map(|p| (p.row, p.col))).count();
/// assert!(same >= 18);
/// # Ok::<(), rayemb_subspace::SubspaceError>(())
/// ```
pub fn coarse_to_fine(
    map: &EmbeddingMap,
    coarse: &EmbeddingMap,
    set: &SubspaceSet,
    config: &CoarseToFineConfig,
) -> Result<Vec<Option<Peak>>, SubspaceError> {
    let mut scratch = SearchScratch::new();
    scratch.reserve(coarse, set, &config.coarse)?;
    let mut out = vec![None; set.len()];
    coarse_to_fine_into(map, coarse, set, config, &mut scratch, &mut out)?;
    Ok(out)
}

/// The kernel under [`coarse_to_fine`]: `scratch` must be reserved for `(coarse, set,
/// &config.coarse)`; `out` has one slot per subspace.
///
/// ```
/// use rayemb_subspace::{CoarseToFineConfig, EmbeddingMap, SearchScratch, Subspace, SubspaceSet, coarse_to_fine_into};
/// let map = EmbeddingMap::from_planar(8, 8, 1, vec![1.0; 64])?;
/// let config = CoarseToFineConfig::default();
/// let coarse = map.downsample(config.factor)?;
/// let set = SubspaceSet::new(1, &[Subspace::invalid(1)])?;
/// let mut scratch = SearchScratch::new();
/// scratch.reserve(&coarse, &set, &config.coarse)?;
/// let mut out = vec![None];
/// coarse_to_fine_into(&map, &coarse, &set, &config, &mut scratch, &mut out)?;
/// assert!(out[0].is_none());
/// # Ok::<(), rayemb_subspace::SubspaceError>(())
/// ```
pub fn coarse_to_fine_into(
    map: &EmbeddingMap,
    coarse: &EmbeddingMap,
    set: &SubspaceSet,
    config: &CoarseToFineConfig,
    scratch: &mut SearchScratch,
    out: &mut [Option<Peak>],
) -> Result<(), SubspaceError> {
    config.validate()?;
    check_dim("coarse embedding map", map.dim(), coarse.dim())?;
    check_dim("subspace set", map.dim(), set.dim())?;
    check_len("coarse map rows", map.height().div_ceil(config.factor), coarse.height())?;
    check_len("coarse map columns", map.width().div_ceil(config.factor), coarse.width())?;
    check_len("search output", set.len(), out.len())?;
    cell_maxima(coarse, set, &config.coarse, scratch)?;
    let n = set.len();
    let cells = &scratch.cells()[..n_cells(coarse.pixels(), &config.coarse) * n];
    let fill = |(chunk, block): (usize, &mut [Option<Peak>])| {
        for (j, slot) in block.iter_mut().enumerate() {
            *slot = refine(map, coarse, set, chunk * 64 + j, cells, config);
        }
    };
    if config.coarse.parallel {
        out.par_chunks_mut(64).enumerate().for_each(fill);
    } else {
        out.chunks_mut(64).enumerate().for_each(fill);
    }
    Ok(())
}

/// A full-resolution maximum: `(sim^2, row, col)`.
type Hit = (f32, usize, usize);

fn refine(
    map: &EmbeddingMap,
    coarse: &EmbeddingMap,
    set: &SubspaceSet,
    i: usize,
    cells: &[f32],
    config: &CoarseToFineConfig,
) -> Option<Peak> {
    if !set.is_valid(i) {
        return None;
    }
    let (n, basis, r) = (set.len(), set.block(i), set.cols_per_point());
    let cell = config.coarse.cell_pixels;
    let used = coarse.pixels().div_ceil(cell);
    // The best 2 * candidates cells, best first (ties to the lower cell).
    let want = (2 * config.candidates).min(used);
    let mut top = [(f32::NEG_INFINITY, 0usize); 2 * MAX_CANDIDATES];
    for c in 0..used {
        let v = cells[c * n + i];
        if v > top[want - 1].0 {
            let mut k = want - 1;
            while k > 0 && v > top[k - 1].0 {
                top[k] = top[k - 1];
                k -= 1;
            }
            top[k] = (v, c);
        }
    }
    let mut chosen = [(0usize, 0usize); MAX_CANDIDATES];
    let mut count = 0;
    let mut buf = [0.0f32; MAX_CELL_PIXELS];
    let wc = coarse.width();
    for &(v, c) in &top[..want] {
        if count == config.candidates || v == f32::NEG_INFINITY {
            break;
        }
        let start = c * cell;
        let len = cell.min(coarse.pixels() - start);
        score_run(coarse, basis, r, start, &mut buf[..len]);
        let (mut arg, mut best) = (0, f32::NEG_INFINITY);
        for (x, &s) in buf[..len].iter().enumerate() {
            if s > best {
                best = s;
                arg = x;
            }
        }
        let (cr, cc) = ((start + arg) / wc, (start + arg) % wc);
        if chosen[..count].iter().any(|&(a, b)| a.abs_diff(cr) <= 1 && b.abs_diff(cc) <= 1) {
            continue;
        }
        chosen[count] = (cr, cc);
        count += 1;
    }
    let mut hits = [(f32::NEG_INFINITY, 0usize, 0usize); MAX_CANDIDATES];
    let f = config.factor;
    for (hit, &(cr, cc)) in hits.iter_mut().zip(&chosen[..count]) {
        let centre = ((cr * f + f / 2).min(map.height() - 1), (cc * f + f / 2).min(map.width() - 1));
        *hit = window_search(map, basis, r, centre, config);
    }
    let hits = &hits[..count];
    let &(score, row, col) = hits.iter().reduce(|a, b| if better(b, a) { b } else { a })?;
    let rad2 = config.exclusion_radius * config.exclusion_radius;
    let second = hits
        .iter()
        .filter(|h| {
            let (dr, dc) = (h.1 as f64 - row as f64, h.2 as f64 - col as f64);
            dr * dr + dc * dc > rad2
        })
        .map(|h| h.0)
        .fold(0.0f32, f32::max);
    Some(peak_at(map, basis, r, (row, col), score, second))
}

/// Whether `a` beats `b`: higher score, then the lower flat pixel.
fn better(a: &Hit, b: &Hit) -> bool {
    a.0 > b.0 || (a.0 == b.0 && (a.1, a.2) < (b.1, b.2))
}

/// The maximum of a full-resolution window around `centre`, moving it while the maximum sits on
/// an inner border.
fn window_search(
    map: &EmbeddingMap,
    basis: &[f32],
    r: usize,
    mut centre: (usize, usize),
    config: &CoarseToFineConfig,
) -> Hit {
    let (h, w, hw) = (map.height(), map.width(), config.half_window());
    let mut buf = [0.0f32; MAX_WINDOW];
    let mut moves = 0;
    loop {
        let (r0, r1) = (centre.0.saturating_sub(hw), (centre.0 + hw).min(h - 1));
        let (c0, c1) = (centre.1.saturating_sub(hw), (centre.1 + hw).min(w - 1));
        let mut best: Hit = (f32::NEG_INFINITY, r0, c0);
        for row in r0..=r1 {
            let len = c1 - c0 + 1;
            score_run(map, basis, r, row * w + c0, &mut buf[..len]);
            for (k, &s) in buf[..len].iter().enumerate() {
                if s > best.0 {
                    best = (s, row, c0 + k);
                }
            }
        }
        let on_inner_border = (best.1 == r0 && r0 > 0)
            || (best.1 == r1 && r1 < h - 1)
            || (best.2 == c0 && c0 > 0)
            || (best.2 == c1 && c1 < w - 1);
        if !on_inner_border || moves == config.max_moves {
            return best;
        }
        centre = (best.1, best.2);
        moves += 1;
    }
}
