//! The search along the viewing direction that may end a refinement ([`DepthSearch`], whose docs
//! say why it is needed), run on the last level's best pose.

use nalgebra::Point3;
use rayemb_geom::{Pose, RigidTransform};

use crate::config::DepthSearch;
use crate::error::RefineError;

/// [`DepthSearch`] from `base` (CT world -> camera): the best-scoring of `base` moved along the
/// ray from the source through `center` (CT world) by the search's samples and the vertex of
/// the parabola through the best sample and its neighbours; returns that pose, its score and
/// its shift (mm).
pub(crate) fn search_depth(
    search: &DepthSearch,
    base: &Pose,
    center: &Point3<f64>,
    mut score: impl FnMut(&Pose) -> Result<f64, RefineError>,
) -> Result<(Pose, f64, f64), RefineError> {
    let ray = base.apply(center).coords.normalize();
    let shifted = |d: f64| base.then(&RigidTransform::new(Default::default(), ray * d));
    let n = (search.half_range_mm / search.step_mm + 1e-9).floor() as i32;
    let mut samples = Vec::with_capacity(2 * n as usize + 1);
    for k in -n..=n {
        let d = f64::from(k) * search.step_mm;
        samples.push((d, score(&shifted(d))?));
    }
    let (i, &(d, s)) = samples.iter().enumerate().max_by(|a, b| a.1.1.total_cmp(&b.1.1)).unwrap_or((0, &(0.0, 0.0)));
    let mut best = (d, s);
    if i > 0 && i + 1 < samples.len() {
        let (a, b, c) = (samples[i - 1].1, s, samples[i + 1].1);
        let curvature = a - 2.0 * b + c;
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
