//! Test-time shift ensembling: embeddings averaged over copies of the image moved by whole
//! pixels, each map moved back.
//!
//! The encoder is not shift-equivariant below its coarsest stride (16 px): its stride-4 cells see
//! an image moved by a few pixels through different phases of the stride-8 and stride-16 levels,
//! and the differences are noise at the scale of a cell. Averaging the maps of the moved copies
//! is an ensemble of the one encoder that needs no training, and it finds landmarks closer to
//! the truth (`docs/weights.md` in the repository has the measurement). Templates and query must be
//! embedded with the same ensemble, which is why it is part of [`Preprocess`](crate::Preprocess).

use serde::{Deserialize, Serialize};

/// A grid of shifts: every `(dy, dx)` with `dy, dx` in `{-radius·step, …, 0, …, radius·step}`
/// (pixels of the encoder's input image), so `(2·radius + 1)²` encoder passes per image; or,
/// with [`EnsembleShape::Plus`], only those on the two axes, `4·radius + 1` passes. The
/// default, radius 1 and step 4 (one stride-4 cell), is a 3 x 3 grid; [`ShiftEnsemble::none`]
/// is the encoder alone.
///
/// ```
/// use rayemb_embed::{EnsembleShape, ShiftEnsemble};
/// let e = ShiftEnsemble::default();
/// assert_eq!((e.passes(), e.shifts()[0]), (9, (-4, -4)));
/// assert_eq!(ShiftEnsemble::none().shifts(), vec![(0, 0)]);
/// let plus = ShiftEnsemble::plus(4, 1);
/// assert_eq!(plus.shifts(), vec![(-4, 0), (0, -4), (0, 0), (0, 4), (4, 0)]);
/// assert_eq!(plus.shape, EnsembleShape::Plus);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShiftEnsemble {
    /// Pixels between neighbouring shifts.
    pub step: usize,
    /// Shifts on each side of zero, per axis.
    pub radius: usize,
    /// Which shifts of the grid: all, or those on its axes. Not written for a square grid, so
    /// that weights and their fingerprints read as they did before shapes existed.
    #[serde(default, skip_serializing_if = "EnsembleShape::is_square")]
    pub shape: EnsembleShape,
}

/// The shifts a [`ShiftEnsemble`] takes of its grid.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum EnsembleShape {
    /// Every shift of the square grid.
    #[default]
    Square,
    /// The shifts along either axis only (a plus sign): fewer passes, every phase of the
    /// coarser strides along each axis still seen.
    Plus,
}

impl EnsembleShape {
    /// Whether it is [`EnsembleShape::Square`].
    pub fn is_square(&self) -> bool {
        *self == EnsembleShape::Square
    }
}

impl Default for ShiftEnsemble {
    fn default() -> Self {
        Self { step: 4, radius: 1, shape: EnsembleShape::Square }
    }
}

impl ShiftEnsemble {
    /// The grid `radius` shifts of `step` pixels on each side of zero.
    ///
    /// ```
    /// assert_eq!(rayemb_embed::ShiftEnsemble::new(2, 2).passes(), 25);
    /// ```
    pub fn new(step: usize, radius: usize) -> Self {
        Self { step, radius, shape: EnsembleShape::Square }
    }

    /// The shifts of [`new`](Self::new)'s grid on its two axes only: `4·radius + 1` passes.
    ///
    /// ```
    /// assert_eq!(rayemb_embed::ShiftEnsemble::plus(4, 2).passes(), 9);
    /// ```
    pub fn plus(step: usize, radius: usize) -> Self {
        Self { step, radius, shape: EnsembleShape::Plus }
    }

    /// No ensemble: one pass of the encoder on the image as it is.
    ///
    /// ```
    /// assert_eq!(rayemb_embed::ShiftEnsemble::none().passes(), 1);
    /// ```
    pub fn none() -> Self {
        Self { step: 0, radius: 0, shape: EnsembleShape::Square }
    }

    /// Encoder passes per image: `(2·radius + 1)²`, or `4·radius + 1` for a plus.
    ///
    /// ```
    /// assert_eq!(rayemb_embed::ShiftEnsemble::new(4, 1).passes(), 9);
    /// ```
    pub fn passes(&self) -> usize {
        match self.shape {
            EnsembleShape::Square => (2 * self.radius + 1).pow(2),
            EnsembleShape::Plus => 4 * self.radius + 1,
        }
    }

    /// The shifts `(dy, dx)` (pixels), row-major from `(-radius·step, -radius·step)` (a plus:
    /// those with `dy` or `dx` zero, in the same order). A shifted copy shows at its pixel
    /// `(r, c)` the image's pixel `(r + dy, c + dx)`.
    ///
    /// ```
    /// let s = rayemb_embed::ShiftEnsemble::new(3, 1).shifts();
    /// assert_eq!((s.len(), s[4], s[8]), (9, (0, 0), (3, 3)));
    /// ```
    pub fn shifts(&self) -> Vec<(isize, isize)> {
        let r = self.radius as isize;
        let step = self.step as isize;
        let plus = self.shape == EnsembleShape::Plus;
        (-r..=r)
            .flat_map(|y| (-r..=r).filter(move |x| !plus || y == 0 || *x == 0).map(move |x| (y * step, x * step)))
            .collect()
    }

    /// Whether every shift is a whole number of cells of `stride` pixels, so that the copies'
    /// raw cells fold into one grid ([`fold_raw`](Self::fold_raw)).
    ///
    /// ```
    /// use rayemb_embed::ShiftEnsemble;
    /// assert!(ShiftEnsemble::default().folds(4) && ShiftEnsemble::none().folds(4));
    /// assert!(!ShiftEnsemble::new(2, 1).folds(4));
    /// ```
    pub fn folds(&self, stride: usize) -> bool {
        stride > 0 && (self.radius == 0 || self.step.is_multiple_of(stride))
    }

    /// Folds the raw cells of one image's shifted copies (`h x w x D` each, as
    /// [`Encoder::embed_raw_ensemble`](crate::Encoder::embed_raw_ensemble) returns them) into
    /// one grid of their mean, each copy moved back by whole cells, when every shift is a
    /// multiple of the cell `stride` (`None` otherwise). Bilinear reads commute with the mean,
    /// so [`Encoder::sample_raw`](crate::Encoder::sample_raw) of the folded grid is
    /// [`Encoder::sample_raw_ensemble`](crate::Encoder::sample_raw_ensemble) of the copies
    /// (away from the border, which the copies replicate) in a `passes()`-th of the memory.
    ///
    /// ```
    /// use rayemb_embed::ShiftEnsemble;
    /// // The 9 copies of a 3 x 3 grid of 4 px shifts, 1 x 2 cells each, D = 1, copy k all k.
    /// let copies: Vec<f32> = (0..9).flat_map(|k| [k as f32; 2]).collect();
    /// assert_eq!(ShiftEnsemble::new(4, 1).fold_raw(&copies, (1, 2, 1), 4), Some(vec![4.0, 4.0]));
    /// assert!(ShiftEnsemble::new(2, 1).fold_raw(&copies, (1, 2, 1), 4).is_none()); // 2 px: half cells
    /// ```
    pub fn fold_raw(&self, copies: &[f32], (h, w, d): (usize, usize, usize), stride: usize) -> Option<Vec<f32>> {
        let shifts = self.shifts();
        if copies.len() != shifts.len() * h * w * d || !self.folds(stride) {
            return None;
        }
        let stride = stride as isize;
        let mut out = vec![0f32; h * w * d];
        let weight = 1.0 / shifts.len() as f32;
        for (copy, &(dy, dx)) in copies.chunks_exact(h * w * d).zip(&shifts) {
            add_shifted_back(copy, (h, w, d), (dy / stride, dx / stride), weight, &mut out);
        }
        Some(out)
    }
}

/// Clamps `i + d` into `0..n`: shifted copies replicate the image's edge.
fn clamped(i: usize, d: isize, n: usize) -> usize {
    (i as isize + d).clamp(0, n as isize - 1) as usize
}

/// The copy of a row-major `side x side` image that shows at `(r, c)` its pixel
/// `(r + dy, c + dx)`, edges replicated.
pub(crate) fn shifted(image: &[f32], side: usize, (dy, dx): (isize, isize)) -> Vec<f32> {
    (0..side * side).map(|p| image[clamped(p / side, dy, side) * side + clamped(p % side, dx, side)]).collect()
}

/// Adds `weight` times the grid `src` (`h x w x d`, pixels or cells) of a copy shifted by
/// `(dy, dx)` of its own units into `out`, moved back: element `(r, c)` of the image is element
/// `(r - dy, c - dx)` of the copy, clamped to the copy's edge.
pub(crate) fn add_shifted_back(
    src: &[f32],
    (h, w, d): (usize, usize, usize),
    (dy, dx): (isize, isize),
    weight: f32,
    out: &mut [f32],
) {
    for r in 0..h {
        let sr = clamped(r, -dy, h);
        for c in 0..w {
            let from = (sr * w + clamped(c, -dx, w)) * d;
            let to = (r * w + c) * d;
            for (o, s) in out[to..to + d].iter_mut().zip(&src[from..from + d]) {
                *o += weight * s;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shifting_then_shifting_back_is_the_identity_away_from_the_edges() {
        let side = 20;
        let image: Vec<f32> = (0..side * side).map(|i| ((i * 7919) % 101) as f32).collect();
        let ensemble = ShiftEnsemble::new(3, 2);
        let mut out = vec![0f32; side * side];
        for s in ensemble.shifts() {
            add_shifted_back(&shifted(&image, side, s), (side, side, 1), s, 1.0 / ensemble.passes() as f32, &mut out);
        }
        let margin = ensemble.step * ensemble.radius;
        for r in margin..side - margin {
            for c in margin..side - margin {
                let (a, b) = (out[r * side + c], image[r * side + c]);
                assert!((a - b).abs() < 1e-4, "pixel ({r}, {c}): {a} vs {b}");
            }
        }
        // At the edge the replicated border enters the average.
        assert_ne!(out[0], image[0]);
    }

    #[test]
    fn a_shifted_copy_shows_the_pixel_the_shift_names() {
        let side = 8;
        let image: Vec<f32> = (0..side * side).map(|i| i as f32).collect();
        let copy = shifted(&image, side, (2, -3));
        assert_eq!(copy[3 * side + 5], image[5 * side + 2]);
        assert_eq!(copy[7 * side], image[7 * side]); // rows clamp at the bottom, columns at the left
    }

    #[test]
    fn the_grid_is_symmetric_and_holds_the_unshifted_image() {
        let s = ShiftEnsemble::default().shifts();
        assert_eq!(s.len(), 9);
        assert!(s.contains(&(0, 0)));
        assert!(s.iter().all(|&(y, x)| s.contains(&(-y, -x))));
    }

    #[test]
    fn a_plus_takes_the_grids_axes_and_folds_their_mean() {
        for r in 1..=3 {
            let (grid, plus) = (ShiftEnsemble::new(4, r), ShiftEnsemble::plus(4, r));
            let s = plus.shifts();
            assert_eq!(s.len(), plus.passes());
            assert!(s.iter().all(|sh| grid.shifts().contains(sh) && (sh.0 == 0 || sh.1 == 0)));
            assert!(s.iter().all(|&(y, x)| s.contains(&(-y, -x))) && s.contains(&(0, 0)));
        }
        // Five copies of a 3 x 3 grid of cells (D = 1), copy k all k: the fold is their mean
        // away from the edges, where each copy is moved back by its whole cells.
        let plus = ShiftEnsemble::plus(4, 1);
        let copies: Vec<f32> = (0..5).flat_map(|k| [k as f32; 9]).collect();
        let folded = plus.fold_raw(&copies, (3, 3, 1), 4).unwrap();
        assert_eq!(folded[4], 2.0);
        assert!(plus.fold_raw(&copies[..36], (3, 3, 1), 4).is_none());
        // Older files name no shape: a grid; a grid is written as before (the weights'
        // fingerprint hashes it), a plus with its shape.
        let old: ShiftEnsemble = serde_json::from_str(r#"{"step": 4, "radius": 1}"#).unwrap();
        assert_eq!(old, ShiftEnsemble::default());
        assert_eq!(serde_json::to_string(&ShiftEnsemble::default()).unwrap(), r#"{"step":4,"radius":1}"#);
        let written = serde_json::to_string(&plus).unwrap();
        assert_eq!(serde_json::from_str::<ShiftEnsemble>(&written).unwrap(), plus);
    }
}
