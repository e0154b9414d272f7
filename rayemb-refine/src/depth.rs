//! The search along the viewing direction that may end a refinement ([`DepthSearch`], whose docs
//! say why it is needed), run on the last level's best pose.

use nalgebra::Point3;
use rayemb_geom::{Pose, RigidTransform};

use crate::config::DepthSearch;
use crate::error::RefineError;

/// [`DepthSearch`] from `base` (CT world -> camera): `base` moved along the ray from the source
/// through `center` (CT world) by multiples of the search's step, climbing from no shift towards
/// the better neighbour while the score rises (at most the search's range), then the vertex of
/// the parabola through the best sample and its neighbours; returns the best-scoring of these
/// poses, its score and its shift (mm).
///
/// The climb scores the samples an exhaustive scan of the range would prefer whenever the score
/// along the range has one peak, in two to four renders fewer; where it has two, it keeps the
/// one nearer the refinement's pose, which is also the one the refinement's own valley holds.
pub(crate) fn search_depth(
    search: &DepthSearch,
    base: &Pose,
    center: &Point3<f64>,
    mut score: impl FnMut(&Pose) -> Result<f64, RefineError>,
) -> Result<(Pose, f64, f64), RefineError> {
    let ray = base.apply(center).coords.normalize();
    let shifted = |d: f64| base.then(&RigidTransform::new(Default::default(), ray * d));
    let n = (search.half_range_mm / search.step_mm + 1e-9).floor() as i32;
    let mut at = |k: i32| -> Result<f64, RefineError> { score(&shifted(f64::from(k) * search.step_mm)) };
    let centre = at(0)?;
    if n == 0 {
        return Ok((shifted(0.0), centre, 0.0));
    }
    let (left, right) = (at(-1)?, at(1)?);
    // (index, score) of the best sample and the scores of its neighbours (None beyond the range).
    let (mut k, mut s, mut below, mut above) = (0i32, centre, Some(left), Some(right));
    if left > centre || right > centre {
        let dir = if right >= left { 1 } else { -1 };
        let (mut prev, mut cur) = (centre, right.max(left));
        k = dir;
        loop {
            let next = if k.abs() < n { Some(at(k + dir)?) } else { None };
            match next {
                Some(v) if v > cur => {
                    prev = cur;
                    cur = v;
                    k += dir;
                }
                _ => {
                    s = cur;
                    let (back, ahead) = (Some(prev), next);
                    (below, above) = if dir > 0 { (back, ahead) } else { (ahead, back) };
                    break;
                }
            }
        }
    }
    let d = f64::from(k) * search.step_mm;
    let mut best = (d, s);
    if let (Some(a), Some(c)) = (below, above) {
        let curvature = a - 2.0 * s + c;
        if curvature < 0.0 {
            let vertex = d + 0.5 * search.step_mm * (a - c) / curvature;
            let at_vertex = score(&shifted(vertex))?;
            if at_vertex > best.1 {
                best = (vertex, at_vertex);
            }
        }
    }
    Ok((shifted(best.0), best.1, best.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    /// A camera 850 mm in front of the origin, looking along +z.
    fn base() -> Pose {
        RigidTransform::new(Default::default(), Vector3::new(0.0, 0.0, 850.0))
    }

    /// The shift along the ray of `pose` from `base()`.
    fn shift_of(pose: &Pose) -> f64 {
        pose.apply(&Point3::origin()).z - 850.0
    }

    /// Every sample of the range scored, the best and its neighbours' parabola: the search the
    /// climb replaces, as the reference it must agree with on one-peaked scores.
    fn exhaustive(search: &DepthSearch, f: impl Fn(f64) -> f64) -> (f64, f64) {
        let n = (search.half_range_mm / search.step_mm + 1e-9).floor() as i32;
        let samples: Vec<(f64, f64)> = (-n..=n).map(|k| f64::from(k) * search.step_mm).map(|d| (d, f(d))).collect();
        let (i, &(d, s)) = samples.iter().enumerate().max_by(|a, b| a.1.1.total_cmp(&b.1.1)).unwrap();
        let mut best = (d, s);
        if i > 0 && i + 1 < samples.len() {
            let (a, c) = (samples[i - 1].1, samples[i + 1].1);
            let curvature = a - 2.0 * s + c;
            if curvature < 0.0 {
                let vertex = d + 0.5 * search.step_mm * (a - c) / curvature;
                if f(vertex) > best.1 {
                    best = (vertex, f(vertex));
                }
            }
        }
        best
    }

    /// The climb's shift and score for the score `f` of the shift, and how many poses it scored.
    fn climb(search: &DepthSearch, f: impl Fn(f64) -> f64) -> (f64, f64, usize) {
        let mut calls = 0;
        let (pose, s, d) = search_depth(search, &base(), &Point3::origin(), |p| {
            calls += 1;
            Ok(f(shift_of(p)))
        })
        .unwrap();
        assert!((shift_of(&pose) - d).abs() < 1e-9, "the pose is shifted by the shift returned");
        (d, s, calls)
    }

    #[test]
    fn the_climb_finds_what_the_whole_range_finds_on_one_peak_in_fewer_renders() {
        let search = DepthSearch::at_working_resolution();
        for peak in [-5.0, -3.9, -2.6, -1.2, -0.3, 0.0, 0.4, 1.1, 2.2, 3.3, 4.0, 6.0] {
            // A peak of either sharpness, and one whose score is not symmetric about it.
            for f in [
                Box::new(move |d: f64| -(d - peak).powi(2)) as Box<dyn Fn(f64) -> f64>,
                Box::new(move |d: f64| (-(d - peak).abs()).exp() + 0.01 * d),
            ] {
                let (d, s, calls) = climb(&search, &f);
                let (de, se) = exhaustive(&search, &f);
                // The climb scores the poses, the reference the shifts: equal to rounding.
                assert!((d - de).abs() < 1e-9 && (s - se).abs() < 1e-9, "peak at {peak} mm: {d} {s}, {de} {se}");
                assert!(calls <= 5, "peak at {peak} mm: {calls} renders, the whole range takes 6");
            }
        }
        // A peak at the pose: three samples and the vertex.
        assert_eq!(climb(&search, |d| -(d - 0.3).powi(2)).2, 4);
    }

    #[test]
    fn of_two_peaks_the_climb_keeps_the_one_nearer_the_pose() {
        let search = DepthSearch::at_working_resolution();
        // Peaks at -2 mm (lower) and +4 mm (higher); the climb from 0 goes left.
        let f = |d: f64| if d < 1.0 { 1.0 - (d + 2.0).powi(2) } else { 2.0 - (d - 4.0).powi(2) };
        let (d, _, _) = climb(&search, f);
        assert!((d + 2.0).abs() < 0.5, "{d}");
        assert!((exhaustive(&search, f).0 - 4.0).abs() < 1e-9);
    }

    #[test]
    fn a_range_under_one_step_scores_the_pose_alone() {
        let search = DepthSearch { half_range_mm: 1.0, step_mm: 2.0, image_binning: None };
        assert_eq!(climb(&search, |d| -d * d + d), (0.0, 0.0, 1));
    }
}
