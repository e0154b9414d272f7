//! What an X-ray shows that the CT does not: K-wires, screws, plates, retractors, cables and
//! the table, as solids placed in CT world and traced exactly along each ray.

use nalgebra::{Point3, Rotation3, Vector3};
use rayemb_geom::Camera;
use rayemb_image::Image;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{PhysicsError, check_range};
use crate::material::Material;

/// A solid's shape, in CT world (mm).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Shape {
    /// A capped cylinder from `a` to `b` (its axis' ends) of `radius`: a wire, a screw's shaft
    /// or head, a cable's segment.
    Cylinder {
        /// One end of the axis.
        a: [f64; 3],
        /// The other end.
        b: [f64; 3],
        /// Radius (mm).
        radius: f64,
    },
    /// A box: `center`, its axes as the columns of `rotation` (a rotation matrix, rows given),
    /// and its half extents along them: a plate, a retractor's blade, the table.
    Cuboid {
        /// Centre.
        center: [f64; 3],
        /// Rotation whose columns are the box's axes (row-major).
        rotation: [[f64; 3]; 3],
        /// Half extents along the axes (mm).
        half: [f64; 3],
    },
}

/// A solid of one material.
///
/// ```
/// use rayemb_physics::{Material, Shape, Tool};
/// let wire = Tool::new(Material::Steel, Shape::Cylinder { a: [0.0, 0.0, -50.0], b: [0.0, 0.0, 50.0], radius: 1.0 })?;
/// // A ray across the wire's axis through its centre crosses its diameter.
/// let len = wire.path_length(&[-100.0, 0.0, 0.0].into(), &[1.0, 0.0, 0.0].into(), 1000.0);
/// assert!((len - 2.0).abs() < 1e-9);
/// # Ok::<(), rayemb_physics::PhysicsError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Tool {
    /// Its material (at the material's nominal density).
    pub material: Material,
    /// Its shape.
    pub shape: Shape,
}

impl Tool {
    /// A tool; errors on a shape that is not finite, has no extent, or a rotation that is not one.
    pub fn new(material: Material, shape: Shape) -> Result<Self, PhysicsError> {
        let bad = |reason: String| PhysicsError::InvalidParameter { what: "tool shape", reason };
        match shape {
            Shape::Cylinder { a, b, radius } => {
                check_range("tool radius (mm)", radius, 1e-6, 1e4)?;
                if a.iter().chain(&b).any(|v| !v.is_finite()) || Vector3::from(a) == Vector3::from(b) {
                    return Err(bad(format!("cylinder from {a:?} to {b:?}")));
                }
            }
            Shape::Cuboid { center, rotation, half } => {
                let r = nalgebra::Matrix3::from_fn(|i, j| rotation[i][j]);
                let orthonormal =
                    (r.transpose() * r - nalgebra::Matrix3::identity()).norm() < 1e-6 && r.determinant() > 0.0;
                if center.iter().any(|v| !v.is_finite()) || !orthonormal {
                    return Err(bad(format!("cuboid at {center:?} with rotation {rotation:?}")));
                }
                for h in half {
                    check_range("cuboid half extent (mm)", h, 1e-6, 1e4)?;
                }
            }
        }
        Ok(Self { material, shape })
    }

    /// A cuboid from its centre, a rotation and half extents.
    pub fn cuboid(
        material: Material,
        center: Point3<f64>,
        rotation: &Rotation3<f64>,
        half: [f64; 3],
    ) -> Result<Self, PhysicsError> {
        let m = rotation.matrix();
        let rows =
            [[m[(0, 0)], m[(0, 1)], m[(0, 2)]], [m[(1, 0)], m[(1, 1)], m[(1, 2)]], [m[(2, 0)], m[(2, 1)], m[(2, 2)]]];
        Tool::new(material, Shape::Cuboid { center: center.into(), rotation: rows, half })
    }

    /// The length (mm) of the ray `origin + t dir`, `0 <= t <= t_max`, inside the solid; `dir`
    /// must be a unit vector.
    ///
    /// See [`Tool`] for an example.
    pub fn path_length(&self, origin: &Point3<f64>, dir: &Vector3<f64>, t_max: f64) -> f64 {
        let (t0, t1) = match self.shape {
            Shape::Cylinder { a, b, radius } => cylinder_interval(origin, dir, &a.into(), &b.into(), radius),
            Shape::Cuboid { center, rotation, half } => {
                let r = nalgebra::Matrix3::from_fn(|i, j| rotation[i][j]);
                let o = r.transpose() * (origin - Point3::from(center));
                let d = r.transpose() * dir;
                slab_interval(&o, &d, &half)
            }
        };
        (t1.min(t_max) - t0.max(0.0)).max(0.0)
    }
}

/// The ray parameters where a ray enters and leaves a capped cylinder (empty: `t0 >= t1`).
fn cylinder_interval(o: &Point3<f64>, d: &Vector3<f64>, a: &Point3<f64>, b: &Point3<f64>, r: f64) -> (f64, f64) {
    let axis = b - a;
    let h = axis.norm();
    let k = axis / h;
    let w = o - a;
    // Along the axis: 0 <= (w + t d) . k <= h.
    let (wk, dk) = (w.dot(&k), d.dot(&k));
    let (mut t0, mut t1) = if dk.abs() < 1e-12 {
        if (0.0..=h).contains(&wk) { (f64::NEG_INFINITY, f64::INFINITY) } else { return (0.0, 0.0) }
    } else {
        let (p, q) = (-wk / dk, (h - wk) / dk);
        (p.min(q), p.max(q))
    };
    // Across it: |w_perp + t d_perp| <= r.
    let wp = w - k * wk;
    let dp = d - k * dk;
    let qa = dp.dot(&dp);
    let qb = 2.0 * wp.dot(&dp);
    let qc = wp.dot(&wp) - r * r;
    if qa < 1e-18 {
        if qc > 0.0 {
            return (0.0, 0.0);
        }
    } else {
        let disc = qb * qb - 4.0 * qa * qc;
        if disc <= 0.0 {
            return (0.0, 0.0);
        }
        let s = disc.sqrt();
        t0 = t0.max((-qb - s) / (2.0 * qa));
        t1 = t1.min((-qb + s) / (2.0 * qa));
    }
    (t0, t1)
}

/// The ray parameters inside the box `|x_i| <= half_i` (the ray in the box's frame).
fn slab_interval(o: &Vector3<f64>, d: &Vector3<f64>, half: &[f64; 3]) -> (f64, f64) {
    let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
    for i in 0..3 {
        if d[i].abs() < 1e-12 {
            if o[i].abs() > half[i] {
                return (0.0, 0.0);
            }
        } else {
            let (p, q) = ((-half[i] - o[i]) / d[i], (half[i] - o[i]) / d[i]);
            t0 = t0.max(p.min(q));
            t1 = t1.min(p.max(q));
        }
    }
    (t0, t1)
}

/// The tools' areal densities along every pixel's ray (g/cm³ × mm), one image per material of
/// `materials` (tools of another material are an error), rays from the source to the detector.
pub fn render_tools(tools: &[Tool], materials: &[Material], camera: &Camera) -> Result<Vec<Image>, PhysicsError> {
    let slot: Vec<usize> = tools
        .iter()
        .map(|t| {
            materials.iter().position(|m| *m == t.material).ok_or_else(|| PhysicsError::InvalidParameter {
                what: "tool material",
                reason: format!("{} is not among the channels", t.material.name()),
            })
        })
        .collect::<Result<_, _>>()?;
    let d = camera.detector();
    let (h, w, nc) = (d.height(), d.width(), materials.len());
    let source = camera.source();
    let c2w = camera.camera_to_world();
    let mut interleaved = vec![0f32; h * w * nc];
    interleaved.par_chunks_mut(w * nc).enumerate().for_each(|(r, row)| {
        for c in 0..w {
            let p = c2w.apply(&camera.detector_point_camera(c as f64 + 0.5, r as f64 + 0.5));
            let v = p - source;
            let len = v.norm();
            let dir = v / len;
            for (t, s) in tools.iter().zip(&slot) {
                row[c * nc + s] += (t.path_length(&source, &dir, len) * t.material.density()) as f32;
            }
        }
    });
    (0..nc).map(|k| Ok(Image::new(h, w, interleaved.iter().skip(k).step_by(nc).copied().collect())?)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn path_lengths_through_a_box_and_a_cylinder_end_on() {
        let plate =
            Tool::cuboid(Material::Titanium, Point3::origin(), &Rotation3::identity(), [10.0, 20.0, 2.0]).unwrap();
        let down = Vector3::new(0.0, 0.0, 1.0);
        assert!((plate.path_length(&Point3::new(0.0, 0.0, -100.0), &down, 1000.0) - 4.0).abs() < 1e-9);
        assert_eq!(plate.path_length(&Point3::new(11.0, 0.0, -100.0), &down, 1000.0), 0.0);
        // Stops at t_max: the detector inside the plate sees half of it.
        assert!((plate.path_length(&Point3::new(0.0, 0.0, -100.0), &down, 100.0) - 2.0).abs() < 1e-9);
        // A rotated plate, 45 degrees about y: a vertical ray crosses 4 / cos 45.
        let tilted = Tool::cuboid(
            Material::Titanium,
            Point3::origin(),
            &Rotation3::from_euler_angles(0.0, std::f64::consts::FRAC_PI_4, 0.0),
            [10.0, 20.0, 2.0],
        )
        .unwrap();
        assert!((tilted.path_length(&Point3::new(0.0, 0.0, -100.0), &down, 1000.0) - 4.0 * 2f64.sqrt()).abs() < 1e-9);
        // Along a screw's axis: its length.
        let screw =
            Tool::new(Material::Steel, Shape::Cylinder { a: [0.0, 0.0, 0.0], b: [0.0, 0.0, 40.0], radius: 3.0 })
                .unwrap();
        assert!((screw.path_length(&Point3::new(1.0, 1.0, -50.0), &down, 1000.0) - 40.0).abs() < 1e-9);
        assert_eq!(screw.path_length(&Point3::new(3.5, 0.0, -50.0), &down, 1000.0), 0.0);
        // Obliquely through the side of the shaft: a chord 2 sqrt(r^2 - y^2).
        let across = Vector3::new(1.0, 0.0, 0.0);
        assert!((screw.path_length(&Point3::new(-50.0, 2.0, 20.0), &across, 1000.0) - 2.0 * 5f64.sqrt()).abs() < 1e-9);
        assert!(Tool::new(Material::Steel, Shape::Cylinder { a: [0.0; 3], b: [0.0; 3], radius: 1.0 }).is_err());
        assert!(
            Tool::new(
                Material::Steel,
                Shape::Cuboid {
                    center: [0.0; 3],
                    rotation: [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                    half: [1.0; 3]
                }
            )
            .is_err()
        );
    }
}
