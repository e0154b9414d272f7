//! A PnP problem laid out for the solvers: validated, structure-of-arrays, with EPnP's control
//! points and every point's barycentric coordinates computed once.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

use crate::correspondence::Correspondences;
use crate::error::PnpError;
use rayemb_geom::Intrinsics;

/// Below this ratio of the smallest to the largest standard deviation of the 3D points, EPnP uses
/// three control points in their plane. Above it the fourth control point is observable: a
/// thickness of 1 % of the extent moves points by far more than the planar model's error.
pub(crate) const PLANAR_RATIO: f64 = 1e-2;
/// Below this ratio of the second to the largest standard deviation the points are a line.
const COLLINEAR_RATIO: f64 = 1e-6;
/// Below this spread (relative to the distance from the origin, at least 1 mm) the points coincide.
const COINCIDENT_RATIO: f64 = 1e-9;

/// Whether the 3D points span space or a plane.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Mode {
    /// Four control points.
    NonPlanar,
    /// Three control points in the points' plane.
    Planar,
}

impl Mode {
    /// Number of control points.
    pub(crate) fn control_points(self) -> usize {
        match self {
            Mode::NonPlanar => 4,
            Mode::Planar => 3,
        }
    }
}

/// EPnP's control points (object frame): the centroid and one step of one standard deviation
/// along each principal direction, as Lepetit et al. choose them.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ControlFrame {
    pub(crate) mode: Mode,
    /// Control points in the object frame (`[3]` unused when planar).
    pub(crate) cw: [[f64; 3]; 4],
    /// Principal standard deviations, largest first (mm).
    pub(crate) spread: [f64; 3],
}

impl ControlFrame {
    /// From the centroid, the principal axes (columns, largest spread first) and the spreads.
    fn new(centroid: Vector3<f64>, axes: Matrix3<f64>, spread: [f64; 3], mode: Mode) -> Self {
        let mut cw = [[0.0; 3]; 4];
        cw[0] = [centroid.x, centroid.y, centroid.z];
        for j in 0..3 {
            let c = centroid + axes.column(j) * spread[j];
            cw[j + 1] = [c.x, c.y, c.z];
        }
        Self { mode, cw, spread }
    }
}

/// The solvers' view of a problem. Points are object frame (mm); `u`, `v` pixels; `xn`, `yn`
/// normalised image coordinates `((u - cx) / fx, (v - cy) / fy)`.
#[derive(Debug, Clone)]
pub(crate) struct Problem {
    pub(crate) intrinsics: Intrinsics,
    pub(crate) x: Vec<f64>,
    pub(crate) y: Vec<f64>,
    pub(crate) z: Vec<f64>,
    pub(crate) u: Vec<f64>,
    pub(crate) v: Vec<f64>,
    pub(crate) xn: Vec<f64>,
    pub(crate) yn: Vec<f64>,
    /// Barycentric coordinates of every point in the control points (`[3]` is 0 when planar).
    pub(crate) alphas: Vec<[f64; 4]>,
    pub(crate) frame: ControlFrame,
    /// Area of the observations' bounding box (px^2): where outliers land.
    pub(crate) pixel_area: f64,
}

impl Problem {
    /// Validates the geometry (at least `min_points`, not coincident, not collinear) and lays it out.
    pub(crate) fn new(
        correspondences: &Correspondences,
        intrinsics: &Intrinsics,
        min_points: usize,
    ) -> Result<Self, PnpError> {
        let n = correspondences.len();
        let required = min_points.max(4);
        if n < required {
            return Err(PnpError::TooFewCorrespondences { got: n, required });
        }
        let points = correspondences.points();
        let mut centroid = Vector3::zeros();
        for p in points {
            centroid += p.coords;
        }
        centroid /= n as f64;
        let mut scatter = Matrix3::zeros();
        for p in points {
            let d = p.coords - centroid;
            scatter += d * d.transpose();
        }
        scatter /= n as f64;
        let eig = SymmetricEigen::new(scatter);
        let mut order = [0usize, 1, 2];
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let spread = order.map(|i| eig.eigenvalues[i].max(0.0).sqrt());
        let mut axes = Matrix3::zeros();
        for (j, &i) in order.iter().enumerate() {
            axes.set_column(j, &eig.eigenvectors.column(i));
        }
        // The eigen solver's signs are arbitrary, and EPnP's answer under noise depends on them (the
        // null space is taken under a norm that is not invariant to the control points): make the
        // j-th component of the j-th axis positive, the sign a Jacobi eigen solver started from the
        // identity gives for near-diagonal scatter, which reproduces OpenCV's EPnP on all 15
        // reference cases (44 of 45 when regenerated with other seeds).
        for j in 0..3 {
            if axes[(j, j)] < 0.0 {
                axes.set_column(j, &(-axes.column(j)));
            }
        }
        let total = (spread[0] * spread[0] + spread[1] * spread[1] + spread[2] * spread[2]).sqrt();
        if !(total > COINCIDENT_RATIO * centroid.norm().max(1.0)) {
            return Err(PnpError::CoincidentPoints { spread_mm: total });
        }
        if !(spread[1] > COLLINEAR_RATIO * spread[0]) {
            return Err(PnpError::CollinearPoints { along_mm: spread[0], across_mm: spread[1] });
        }
        let mode = if spread[2] < PLANAR_RATIO * spread[0] { Mode::Planar } else { Mode::NonPlanar };
        let frame = ControlFrame::new(centroid, axes, spread, mode);

        let intr = *intrinsics;
        let mut out = Self {
            intrinsics: intr,
            x: Vec::with_capacity(n),
            y: Vec::with_capacity(n),
            z: Vec::with_capacity(n),
            u: Vec::with_capacity(n),
            v: Vec::with_capacity(n),
            xn: Vec::with_capacity(n),
            yn: Vec::with_capacity(n),
            alphas: Vec::with_capacity(n),
            frame,
            pixel_area: 0.0,
        };
        let axes_t = axes.transpose();
        for (p, q) in points.iter().zip(correspondences.pixels()) {
            out.x.push(p.x);
            out.y.push(p.y);
            out.z.push(p.z);
            out.u.push(q.x);
            out.v.push(q.y);
            out.xn.push((q.x - intr.cx) / intr.fx);
            out.yn.push((q.y - intr.cy) / intr.fy);
            // The control-point offsets are orthogonal with lengths `spread`, so the barycentric
            // coordinates are the principal coordinates divided by the spreads.
            let local = axes_t * (p.coords - centroid);
            let a1 = local.x / spread[0];
            let a2 = local.y / spread[1];
            let a3 = if mode == Mode::Planar { 0.0 } else { local.z / spread[2] };
            out.alphas.push([1.0 - a1 - a2 - a3, a1, a2, a3]);
        }
        out.pixel_area = pixel_area(correspondences);
        Ok(out)
    }

    /// Lays out correspondences that need not fix a pose on their own (a rig view with too few,
    /// coincident or collinear points): they are scored and enter the joint fits, but EPnP cannot
    /// sample them, so there are no barycentric coordinates and the control frame is the centroid
    /// alone (the origin when there are no points), with zero spread.
    pub(crate) fn scoring_only(correspondences: &Correspondences, intrinsics: &Intrinsics) -> Self {
        let n = correspondences.len();
        let mut centroid = Vector3::zeros();
        for p in correspondences.points() {
            centroid += p.coords;
        }
        if n > 0 {
            centroid /= n as f64;
        }
        let c = [centroid.x, centroid.y, centroid.z];
        let intr = *intrinsics;
        let (points, pixels) = (correspondences.points(), correspondences.pixels());
        Self {
            intrinsics: intr,
            x: points.iter().map(|p| p.x).collect(),
            y: points.iter().map(|p| p.y).collect(),
            z: points.iter().map(|p| p.z).collect(),
            u: pixels.iter().map(|q| q.x).collect(),
            v: pixels.iter().map(|q| q.y).collect(),
            xn: pixels.iter().map(|q| (q.x - intr.cx) / intr.fx).collect(),
            yn: pixels.iter().map(|q| (q.y - intr.cy) / intr.fy).collect(),
            alphas: Vec::new(),
            frame: ControlFrame { mode: Mode::NonPlanar, cw: [c; 4], spread: [0.0; 3] },
            pixel_area: pixel_area(correspondences),
        }
    }

    /// Number of correspondences.
    pub(crate) fn len(&self) -> usize {
        self.x.len()
    }
}

/// Area of the pixels' bounding box (px^2); 0 for fewer than two.
fn pixel_area(correspondences: &Correspondences) -> f64 {
    if correspondences.len() < 2 {
        return 0.0;
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for q in correspondences.pixels() {
        lo = [lo[0].min(q.x), lo[1].min(q.y)];
        hi = [hi[0].max(q.x), hi[1].max(q.y)];
    }
    (hi[0] - lo[0]) * (hi[1] - lo[1])
}

/// How far apart two poses are: `(|R_a - R_b|_F / sqrt 2, |t_a - t_b|)`, the first about the
/// rotation angle (rad) but, unlike an `acos` of the trace, accurate down to 1e-16.
pub(crate) fn pose_gap(a: &rayemb_geom::Pose, b: &rayemb_geom::Pose) -> (f64, f64) {
    let rot = (a.rotation().matrix() - b.rotation().matrix()).norm() / std::f64::consts::SQRT_2;
    (rot, (a.translation() - b.translation()).norm())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Point2, Point3};

    fn problem(points: &[Point3<f64>]) -> Result<Problem, PnpError> {
        let pixels = vec![Point2::new(1.0, 2.0); points.len()];
        let c = Correspondences::new(points, &pixels)?;
        Problem::new(&c, &Intrinsics::new(800.0, 800.0, 64.0, 64.0)?, 4)
    }

    #[test]
    fn barycentric_coordinates_reconstruct_points() -> Result<(), PnpError> {
        let pts: Vec<_> = (0..10)
            .map(|i| {
                let t = i as f64;
                Point3::new(t.sin() * 50.0 + 3.0, (t * 1.7).cos() * 30.0 - 2.0, t * 4.0 - 20.0)
            })
            .collect();
        let p = problem(&pts)?;
        assert_eq!(p.frame.mode, Mode::NonPlanar);
        for (a, q) in p.alphas.iter().zip(&pts) {
            let mut r = [0.0; 3];
            for (aj, cj) in a.iter().zip(&p.frame.cw) {
                for (rk, ck) in r.iter_mut().zip(cj) {
                    *rk += aj * ck;
                }
            }
            assert!((Point3::from(r) - q).norm() < 1e-9);
        }
        Ok(())
    }

    #[test]
    fn degenerate_geometry_is_named() {
        let same = [Point3::new(1.0, 2.0, 3.0); 6];
        assert!(matches!(problem(&same), Err(PnpError::CoincidentPoints { .. })));
        let line: Vec<_> = (0..6).map(|i| Point3::new(i as f64, 2.0 * i as f64, -(i as f64))).collect();
        assert!(matches!(problem(&line), Err(PnpError::CollinearPoints { .. })));
        let plane: Vec<_> = (0..6).map(|i| Point3::new(i as f64, (i * i) as f64, 5.0)).collect();
        assert_eq!(problem(&plane).map(|p| p.frame.mode).ok(), Some(Mode::Planar));
        assert!(matches!(problem(&plane[..3]), Err(PnpError::TooFewCorrespondences { got: 3, required: 4 })));
    }
}
