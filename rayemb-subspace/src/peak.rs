//! Per-point peaks: the argmax pixel, its similarity, the second peak outside a radius (a
//! peak-ratio confidence) and a sub-pixel peak from a quadratic fit on the 3 x 3 neighbourhood.

use serde::{Deserialize, Serialize};

use crate::embedding::EmbeddingMap;
use crate::kernel::score_run;
use crate::search_config::{MAX_CELL_PIXELS, SearchConfig, n_cells};
use crate::subspace::SubspaceSet;

/// The similarity peak of one subspace over a query embedding map.
///
/// Locations are in the *pixel* frame of `rayemb-geom`: `(row, col)` is the argmax pixel, which
/// covers `u in [col, col + 1)`, `v in [row, row + 1)`; `(u, v)` is the sub-pixel peak, equal to
/// the pixel centre `(col + 0.5, row + 0.5)` plus the offset of the quadratic fit (each
/// component within +-0.5 px of the centre).
///
/// ```
/// use rayemb_subspace::Peak;
/// let p = Peak { row: 2, col: 5, value: 0.9, second: 0.45, u: 5.7, v: 2.4 };
/// assert_eq!(p.center(), (5.5, 2.5));
/// assert!((p.peak_ratio() - 0.5).abs() < 1e-7);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Peak {
    /// Row of the argmax pixel.
    pub row: usize,
    /// Column of the argmax pixel.
    pub col: usize,
    /// Similarity `|U^T e| / |e|` at the argmax, in `[0, 1]` up to `f32` rounding.
    pub value: f32,
    /// Best similarity over the pixels farther than the exclusion radius from the argmax (0 if
    /// there are none).
    pub second: f32,
    /// Sub-pixel peak along columns (pixel frame).
    pub u: f64,
    /// Sub-pixel peak along rows (pixel frame).
    pub v: f64,
}

impl Peak {
    /// The centre `(u, v) = (col + 0.5, row + 0.5)` of the argmax pixel.
    ///
    /// ```
    /// # use rayemb_subspace::Peak;
    /// let p = Peak { row: 0, col: 3, value: 1.0, second: 0.0, u: 3.5, v: 0.5 };
    /// assert_eq!(p.center(), (3.5, 0.5));
    /// ```
    pub fn center(&self) -> (f64, f64) {
        (self.col as f64 + 0.5, self.row as f64 + 0.5)
    }

    /// The ratio `second / value` (Lowe-style: lower is more distinctive; 0 for a zero peak).
    ///
    /// ```
    /// # use rayemb_subspace::Peak;
    /// let p = Peak { row: 0, col: 0, value: 0.8, second: 0.2, u: 0.5, v: 0.5 };
    /// assert!((p.peak_ratio() - 0.25).abs() < 1e-7);
    /// ```
    pub fn peak_ratio(&self) -> f32 {
        if self.value > 0.0 { self.second / self.value } else { 0.0 }
    }
}

/// The peak of subspace `i` from the cell maxima `cells[c * N + i]` of an exhaustive pass.
pub(crate) fn extract_peak(
    map: &EmbeddingMap,
    set: &SubspaceSet,
    i: usize,
    cells: &[f32],
    config: &SearchConfig,
) -> Option<Peak> {
    let (flat, score) = best_pixel(map, set, i, cells, config)?;
    Some(complete_peak(map, set, i, flat, score, cells, config))
}

/// The argmax pixel (flat index) of subspace `i` and its `sim^2`: the best cell, rescored
/// exactly (ties go to the lower pixel); `None` for an invalid subspace.
pub(crate) fn best_pixel(
    map: &EmbeddingMap,
    set: &SubspaceSet,
    i: usize,
    cells: &[f32],
    config: &SearchConfig,
) -> Option<(usize, f32)> {
    if !set.is_valid(i) {
        return None;
    }
    let n = set.len();
    let (p, cell) = (map.pixels(), config.cell_pixels);
    let used = p.div_ceil(cell);
    debug_assert!(used <= n_cells(p, config));
    let mut best_cell = 0;
    let mut best = f32::NEG_INFINITY;
    for c in 0..used {
        let v = cells[c * n + i];
        if v > best {
            best = v;
            best_cell = c;
        }
    }
    let mut buf = [0.0f32; MAX_CELL_PIXELS];
    let start = best_cell * cell;
    let len = cell.min(p - start);
    score_run(map, set.block(i), set.cols_per_point(), start, &mut buf[..len]);
    let (mut arg, mut score) = (0, f32::NEG_INFINITY);
    for (x, &s) in buf[..len].iter().enumerate() {
        if s > score {
            score = s;
            arg = x;
        }
    }
    Some((start + arg, score))
}

/// The [`Peak`] of subspace `i` at its argmax `flat` (score `sim^2`): the second peak from the
/// cell maxima and the sub-pixel fit.
pub(crate) fn complete_peak(
    map: &EmbeddingMap,
    set: &SubspaceSet,
    i: usize,
    flat: usize,
    score: f32,
    cells: &[f32],
    config: &SearchConfig,
) -> Peak {
    let (n, basis, r) = (set.len(), set.block(i), set.cols_per_point());
    let (row, col) = (flat / map.width(), flat % map.width());
    let second =
        second_peak(map, basis, r, row, col, config.exclusion_radius, config.cell_pixels, |c| cells[c * n + i]);
    peak_at(map, basis, r, (row, col), score, second)
}

/// The [`Peak`] at `(row, col)` from squared scores (`|U^T e|^2 / |e|^2`) of the peak and of
/// the best pixel outside the exclusion radius, with the sub-pixel offset of its 3 x 3
/// neighbourhood.
pub(crate) fn peak_at(
    map: &EmbeddingMap,
    basis: &[f32],
    r: usize,
    (row, col): (usize, usize),
    score: f32,
    second: f32,
) -> Peak {
    let (du, dv) = subpixel_offset(&neighbourhood(map, basis, r, row, col));
    Peak {
        row,
        col,
        value: score.max(0.0).sqrt(),
        second: second.max(0.0).sqrt(),
        u: col as f64 + 0.5 + du,
        v: row as f64 + 0.5 + dv,
    }
}

/// Best `sim^2` over pixels farther than `radius` from `(row, col)`: the cell maximum of every
/// cell with no pixel within the radius, and an exact rescoring of the pixels outside the radius
/// of the cells that have one.
#[allow(clippy::too_many_arguments)]
fn second_peak(
    map: &EmbeddingMap,
    basis: &[f32],
    r: usize,
    row: usize,
    col: usize,
    radius: f64,
    cell: usize,
    cell_max: impl Fn(usize) -> f32,
) -> f32 {
    let (h, w, p) = (map.height(), map.width(), map.pixels());
    let used = p.div_ceil(cell);
    let rad2 = radius * radius;
    let band = radius.floor() as usize;
    let (r_lo, r_hi) = (row.saturating_sub(band), (row + band).min(h - 1));
    // Only cells overlapping rows r_lo..=r_hi can hold a pixel within the radius.
    let (c_lo, c_hi) = ((r_lo * w) / cell, ((r_hi + 1) * w - 1) / cell);
    let within = |px: usize| {
        let (pr, pc) = ((px / w) as f64 - row as f64, (px % w) as f64 - col as f64);
        pr * pr + pc * pc <= rad2
    };
    let touches = |c: usize| {
        let start = c * cell;
        (c_lo..=c_hi).contains(&c) && touches_disc(start, cell.min(p - start), w, row, col, band, rad2)
    };
    // Cells clear of the disc first, so that the rescoring below can skip every touching cell
    // whose maximum cannot beat them.
    let mut best = 0.0f32;
    for c in (0..used).filter(|&c| !touches(c)) {
        best = best.max(cell_max(c));
    }
    let mut buf = [0.0f32; MAX_CELL_PIXELS];
    for c in (c_lo..=c_hi.min(used - 1)).filter(|&c| touches(c)) {
        if cell_max(c) <= best {
            continue;
        }
        let start = c * cell;
        let len = cell.min(p - start);
        score_run(map, basis, r, start, &mut buf[..len]);
        for (x, &s) in buf[..len].iter().enumerate() {
            if s > best && !within(start + x) {
                best = s;
            }
        }
    }
    best
}

/// Whether any pixel of the flat run `start..start + len` lies within the disc.
fn touches_disc(start: usize, len: usize, w: usize, row: usize, col: usize, band: usize, rad2: f64) -> bool {
    let (first, last) = (start / w, (start + len - 1) / w);
    (first..=last).any(|pr| {
        if pr.abs_diff(row) > band {
            return false;
        }
        let c0 = if pr == first { start % w } else { 0 };
        let c1 = if pr == last { (start + len - 1) % w } else { w - 1 };
        let dc = if col < c0 { c0 - col } else { col.saturating_sub(c1) };
        let dr = pr.abs_diff(row);
        ((dr * dr + dc * dc) as f64) <= rad2
    })
}

/// Similarities of the 3 x 3 neighbourhood of `(row, col)`, `[dv + 1][du + 1]`; NaN outside the
/// image.
pub(crate) fn neighbourhood(map: &EmbeddingMap, basis: &[f32], r: usize, row: usize, col: usize) -> [[f32; 3]; 3] {
    let (h, w) = (map.height(), map.width());
    let mut out = [[f32::NAN; 3]; 3];
    let (c0, c1) = (col.saturating_sub(1), (col + 1).min(w - 1));
    for (dv, slot) in out.iter_mut().enumerate() {
        let Some(rr) = (row + dv).checked_sub(1) else { continue };
        if rr >= h {
            continue;
        }
        let mut buf = [0.0f32; 3];
        let len = c1 - c0 + 1;
        score_run(map, basis, r, rr * w + c0, &mut buf[..len]);
        for (k, &s) in buf[..len].iter().enumerate() {
            slot[c0 + k + 1 - col] = s.max(0.0).sqrt();
        }
    }
    out
}

/// Sub-pixel offset `(du, dv)` of the peak of a 3 x 3 neighbourhood `f[dv + 1][du + 1]` whose
/// centre is the argmax, each in `[-0.5, 0.5]`.
///
/// With the whole neighbourhood inside the image, the offset is the stationary point of the
/// least-squares quadratic `a + b u + c v + d u^2 + e u v + g v^2` when that is a maximum;
/// otherwise (a border, a saddle, a flat top) each axis gets its own 3-point parabola, or 0
/// without both neighbours.
///
/// ```
/// use rayemb_subspace::subpixel_offset;
/// // Samples of -(u - 0.25)^2 - (v + 0.1)^2 on the 3 x 3 grid.
/// let mut f = [[0.0f32; 3]; 3];
/// for (i, row) in f.iter_mut().enumerate() {
///     for (j, x) in row.iter_mut().enumerate() {
///         let (u, v) = (j as f32 - 1.0, i as f32 - 1.0);
///         *x = -(u - 0.25).powi(2) - (v + 0.1).powi(2);
///     }
/// }
/// let (du, dv) = subpixel_offset(&f);
/// assert!((du - 0.25).abs() < 1e-6 && (dv + 0.1).abs() < 1e-6);
/// ```
pub fn subpixel_offset(f: &[[f32; 3]; 3]) -> (f64, f64) {
    let g = |v: usize, u: usize| f64::from(f[v][u]);
    if f.iter().flatten().all(|x| x.is_finite()) {
        let col_sum = |u: usize| g(0, u) + g(1, u) + g(2, u);
        let row_sum = |v: usize| g(v, 0) + g(v, 1) + g(v, 2);
        let b = (col_sum(2) - col_sum(0)) / 6.0;
        let c = (row_sum(2) - row_sum(0)) / 6.0;
        let d = (col_sum(0) + col_sum(2)) / 6.0 - col_sum(1) / 3.0;
        let gq = (row_sum(0) + row_sum(2)) / 6.0 - row_sum(1) / 3.0;
        let e = (g(2, 2) - g(2, 0) - g(0, 2) + g(0, 0)) / 4.0;
        let det = 4.0 * d * gq - e * e;
        if d < 0.0 && gq < 0.0 && det > 0.0 {
            // Stationary point of the quadratic: [2d e; e 2g] [u; v] = -[b; c].
            let u = (-b * 2.0 * gq + c * e) / det;
            let v = (-c * 2.0 * d + b * e) / det;
            if u.abs() <= 1.0 && v.abs() <= 1.0 {
                return (u.clamp(-0.5, 0.5), v.clamp(-0.5, 0.5));
            }
        }
    }
    let du = parabola(g(1, 0), g(1, 1), g(1, 2));
    let dv = parabola(g(0, 1), g(1, 1), g(2, 1));
    (du, dv)
}

/// Vertex offset of the parabola through `(-1, a), (0, b), (1, c)`, in `[-0.5, 0.5]`; 0 if a
/// sample is missing or the parabola has no maximum.
fn parabola(a: f64, b: f64, c: f64) -> f64 {
    let curv = a - 2.0 * b + c;
    if !(a.is_finite() && c.is_finite()) || curv >= 0.0 {
        return 0.0;
    }
    (0.5 * (a - c) / curv).clamp(-0.5, 0.5)
}
