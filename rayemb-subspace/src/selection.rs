//! Top-k selection of correspondences by peak similarity (the paper keeps the 600 best of 3000).

use crate::peak::Peak;

/// Indices of the `k` entries with the highest peak similarity, best first; ties go to the lower
/// index, and `None` (invalid subspaces) is never selected, so fewer than `k` may come back.
///
/// ```
/// use rayemb_subspace::{Peak, top_k};
/// let peak = |value| Some(Peak { row: 0, col: 0, value, second: 0.0, u: 0.5, v: 0.5 });
/// let peaks = vec![peak(0.5), None, peak(0.9), peak(0.5), peak(0.7)];
/// assert_eq!(top_k(&peaks, 3), vec![2, 4, 0]);
/// assert_eq!(top_k(&peaks, 10), vec![2, 4, 0, 3]);
/// ```
pub fn top_k(peaks: &[Option<Peak>], k: usize) -> Vec<usize> {
    top_k_by(peaks, k, |p| p.value)
}

/// Like [`top_k`] with another score (higher is better), e.g. `|p| 1.0 - p.peak_ratio()`.
/// NaN scores are never selected.
///
/// ```
/// use rayemb_subspace::{Peak, top_k_by};
/// let peak = |value, second| Some(Peak { row: 0, col: 0, value, second, u: 0.5, v: 0.5 });
/// let peaks = vec![peak(0.9, 0.8), peak(0.6, 0.1)];
/// assert_eq!(top_k_by(&peaks, 1, |p| 1.0 - p.peak_ratio()), vec![1]);
/// ```
pub fn top_k_by(peaks: &[Option<Peak>], k: usize, score: impl Fn(&Peak) -> f32) -> Vec<usize> {
    let mut scored: Vec<(f32, usize)> = peaks
        .iter()
        .enumerate()
        .filter_map(|(i, p)| p.as_ref().map(|p| (score(p), i)))
        .filter(|(s, _)| !s.is_nan())
        .collect();
    let by_score = |a: &(f32, usize), b: &(f32, usize)| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1));
    if k < scored.len() {
        if k == 0 {
            return Vec::new();
        }
        scored.select_nth_unstable_by(k - 1, by_score);
        scored.truncate(k);
    }
    scored.sort_unstable_by(by_score);
    scored.into_iter().map(|(_, i)| i).collect()
}
