//! A procedural CT phantom and its label map, deterministic from a seed: the embedded default
//! for examples and for tests that must not download anything.
//!
//! The anatomy is a torso in CT world coordinates (RAS+, mm, the grid centre at the origin):
//! soft tissue with a fat layer, two unequal lungs, a heart and liver placed off the midline, a
//! slightly curved spine of vertebra-like blocks with posterior and transverse processes, rib
//! pairs (one rib missing on the left), sternum, clavicles, scapulae, a pelvis-like ring with
//! iliac wings, and a small metal clip. Nothing in it is mirror-symmetric, so no two views of
//! it look alike.

use nalgebra::{Matrix4, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::attenuation::HuConversion;
use crate::error::DrrError;
use crate::mask::Mask;
use crate::volume::{LabelMap, Volume};

/// Label ids of the phantom's structures.
///
/// ```
/// use rayemb_drr::PhantomLabel;
/// assert_eq!(PhantomLabel::Pelvis as u16, 71);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u16)]
pub enum PhantomLabel {
    /// Soft tissue and fat.
    SoftTissue = 1,
    /// Both lungs.
    Lung = 2,
    /// The heart.
    Heart = 3,
    /// The liver.
    Liver = 4,
    /// The first (lowest) vertebra; vertebra `i` is `FirstVertebra + i`, up to 12 of them.
    FirstVertebra = 10,
    /// The first rib; rib `i` is `FirstRib + i`, up to 24.
    FirstRib = 40,
    /// The sternum.
    Sternum = 70,
    /// The pelvis-like ring and its iliac wings.
    Pelvis = 71,
    /// The right clavicle.
    ClavicleRight = 72,
    /// The left clavicle.
    ClavicleLeft = 73,
    /// The right scapula.
    ScapulaRight = 74,
    /// The left scapula.
    ScapulaLeft = 75,
    /// A metal clip.
    Clip = 80,
}

/// Builder for a [`Phantom`]. Defaults: seed 0, 128³ voxels over a 320 mm cube (2.5 mm voxels).
///
/// ```
/// use rayemb_drr::Phantom;
/// let p = Phantom::builder().seed(3).dims([40, 40, 40]).field_mm(320.0).build()?;
/// assert_eq!(p.hu().dims(), [40, 40, 40]);
/// assert_eq!(p.hu().spacing(), [8.0, 8.0, 8.0]);
/// # Ok::<(), rayemb_drr::DrrError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhantomBuilder {
    seed: u64,
    dims: [usize; 3],
    field_mm: f64,
}

/// A procedural CT (HU) with its label map; see the module docs.
///
/// ```
/// use rayemb_drr::Phantom;
/// let a = Phantom::builder().seed(1).dims([32, 32, 32]).build()?;
/// let b = Phantom::builder().seed(1).dims([32, 32, 32]).build()?;
/// let c = Phantom::builder().seed(2).dims([32, 32, 32]).build()?;
/// assert_eq!(a.hu(), b.hu());
/// assert_ne!(a.hu(), c.hu());
/// # Ok::<(), rayemb_drr::DrrError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Phantom {
    hu: Volume<f32>,
    labels: LabelMap,
    seed: u64,
}

impl Default for PhantomBuilder {
    fn default() -> Self {
        Self { seed: 0, dims: [128, 128, 128], field_mm: 320.0 }
    }
}

impl PhantomBuilder {
    /// The random seed: the same seed gives the same phantom.
    ///
    /// ```
    /// # let b = rayemb_drr::Phantom::builder().seed(7);
    /// ```
    pub fn seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }

    /// Grid dimensions `[nx, ny, nz]`.
    ///
    /// ```
    /// # let b = rayemb_drr::Phantom::builder().dims([64, 64, 64]);
    /// ```
    pub fn dims(mut self, dims: [usize; 3]) -> Self {
        self.dims = dims;
        self
    }

    /// Edge of the cubic field the largest dimension covers (mm); voxels are isotropic.
    ///
    /// ```
    /// # let b = rayemb_drr::Phantom::builder().field_mm(400.0);
    /// ```
    pub fn field_mm(mut self, field_mm: f64) -> Self {
        self.field_mm = field_mm;
        self
    }

    /// Builds the phantom.
    ///
    /// ```
    /// assert!(rayemb_drr::Phantom::builder().dims([0, 4, 4]).build().is_err());
    /// ```
    pub fn build(self) -> Result<Phantom, DrrError> {
        if self.dims.contains(&0) {
            return Err(DrrError::Empty { what: "phantom", dims: self.dims.to_vec() });
        }
        if !self.field_mm.is_finite() || self.field_mm <= 0.0 {
            return Err(DrrError::InvalidParameter { what: "phantom field", reason: format!("{} mm", self.field_mm) });
        }
        let spacing = self.field_mm / *self.dims.iter().max().unwrap_or(&1) as f64;
        let half = |d: usize| (d as f64 - 1.0) / 2.0 * spacing;
        let mut affine = Matrix4::new_nonuniform_scaling(&Vector3::new(spacing, spacing, spacing));
        affine[(0, 3)] = -half(self.dims[0]);
        affine[(1, 3)] = -half(self.dims[1]);
        affine[(2, 3)] = -half(self.dims[2]);
        let mut canvas = Canvas {
            hu: Volume::filled(self.dims, -1000.0f32, affine)?,
            labels: LabelMap::filled(self.dims, 0u16, affine)?,
            spacing,
        };
        paint_anatomy(&mut canvas, &mut ChaCha8Rng::seed_from_u64(self.seed));
        // Soften the painted edges (a partial-volume effect, as a scanner has), so that DRRs of
        // the phantom show no staircase aliasing.
        for axis in 0..3 {
            blur_axis(&mut canvas.hu, axis);
        }
        Ok(Phantom { hu: canvas.hu, labels: canvas.labels, seed: self.seed })
    }
}

impl Phantom {
    /// A builder with the defaults.
    ///
    /// ```
    /// let p = rayemb_drr::Phantom::builder().dims([24, 24, 24]).build()?;
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn builder() -> PhantomBuilder {
        PhantomBuilder::default()
    }

    /// The CT in Hounsfield units.
    ///
    /// ```
    /// let p = rayemb_drr::Phantom::builder().dims([24, 24, 24]).build()?;
    /// assert_eq!(p.hu().get(0, 0, 0), -1000.0); // air in the corner
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn hu(&self) -> &Volume<f32> {
        &self.hu
    }

    /// The label map (see [`PhantomLabel`]).
    ///
    /// ```
    /// let p = rayemb_drr::Phantom::builder().dims([24, 24, 24]).build()?;
    /// assert_eq!(p.labels().dims(), p.hu().dims());
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn labels(&self) -> &LabelMap {
        &self.labels
    }

    /// The seed it was built from.
    ///
    /// ```
    /// assert_eq!(rayemb_drr::Phantom::builder().seed(9).dims([8, 8, 8]).build()?.seed(), 9);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Linear attenuation (mm⁻¹) by [`HuConversion::physical`].
    ///
    /// ```
    /// let p = rayemb_drr::Phantom::builder().dims([24, 24, 24]).build()?;
    /// assert_eq!(p.attenuation()?.get(0, 0, 0), 0.0);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn attenuation(&self) -> Result<Volume<f32>, DrrError> {
        HuConversion::physical().apply(&self.hu)
    }

    /// The labels of every bone structure.
    ///
    /// ```
    /// let p = rayemb_drr::Phantom::builder().dims([24, 24, 24]).build()?;
    /// assert!(p.bone_labels().contains(&(rayemb_drr::PhantomLabel::Pelvis as u16)));
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn bone_labels(&self) -> Vec<u16> {
        let mut v: Vec<u16> = (10..22).chain(40..64).collect();
        v.extend([70, 71, 72, 73, 74, 75]);
        v
    }

    /// The voxels of the bone labels.
    ///
    /// ```
    /// let p = rayemb_drr::Phantom::builder().dims([48, 48, 48]).build()?;
    /// assert!(p.bone_mask().count() > 100);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn bone_mask(&self) -> Mask {
        Mask::from_labels(&self.labels, &self.bone_labels())
    }
}

/// A [1, 2, 1] / 4 filter along one axis, edges replicated.
fn blur_axis(v: &mut Volume<f32>, axis: usize) {
    let dims = v.dims();
    let stride = [1, dims[0], dims[0] * dims[1]][axis];
    let n = dims[axis];
    if n < 3 {
        return;
    }
    let src = v.data().to_vec();
    let out = v.data_mut();
    for (i, o) in out.iter_mut().enumerate() {
        let pos = (i / stride) % n;
        let prev = if pos == 0 { i } else { i - stride };
        let next = if pos + 1 == n { i } else { i + stride };
        *o = 0.25 * src[prev] + 0.5 * src[i] + 0.25 * src[next];
    }
}

struct Canvas {
    hu: Volume<f32>,
    labels: LabelMap,
    spacing: f64,
}

/// A solid in CT world coordinates.
enum Shape {
    /// An ellipsoid with radii along the axes of `rot` (a rotation about z by the angle).
    Ellipsoid { c: Point3<f64>, r: Vector3<f64>, yaw: f64 },
    /// An elliptic cylinder along z between `z0` and `z1`.
    Cylinder { c: Point3<f64>, rx: f64, ry: f64, z0: f64, z1: f64 },
    /// An axis-aligned box.
    Cuboid { lo: Point3<f64>, hi: Point3<f64> },
    /// All points within `radius` of a polyline.
    Tube { path: Vec<Point3<f64>>, radius: f64 },
}

impl Shape {
    fn bounds(&self) -> (Point3<f64>, Point3<f64>) {
        match self {
            Shape::Ellipsoid { c, r, .. } => {
                let m = r.max();
                (c - Vector3::repeat(m), c + Vector3::repeat(m))
            }
            Shape::Cylinder { c, rx, ry, z0, z1 } => {
                (Point3::new(c.x - rx, c.y - ry, *z0), Point3::new(c.x + rx, c.y + ry, *z1))
            }
            Shape::Cuboid { lo, hi } => (*lo, *hi),
            Shape::Tube { path, radius } => {
                let mut lo = Point3::from(Vector3::repeat(f64::INFINITY));
                let mut hi = Point3::from(Vector3::repeat(f64::NEG_INFINITY));
                for p in path {
                    lo = lo.inf(p);
                    hi = hi.sup(p);
                }
                (lo - Vector3::repeat(*radius), hi + Vector3::repeat(*radius))
            }
        }
    }

    fn contains(&self, p: &Point3<f64>) -> bool {
        match self {
            Shape::Ellipsoid { c, r, yaw } => {
                let d = p - c;
                let (s, co) = yaw.sin_cos();
                let (x, y) = (co * d.x + s * d.y, -s * d.x + co * d.y);
                (x / r.x).powi(2) + (y / r.y).powi(2) + (d.z / r.z).powi(2) <= 1.0
            }
            Shape::Cylinder { c, rx, ry, z0, z1 } => {
                p.z >= *z0 && p.z <= *z1 && ((p.x - c.x) / rx).powi(2) + ((p.y - c.y) / ry).powi(2) <= 1.0
            }
            Shape::Cuboid { lo, hi } => (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a]),
            Shape::Tube { path, radius } => path.windows(2).any(|w| {
                let (a, b) = (w[0], w[1]);
                let ab = b - a;
                let t = ((p - a).dot(&ab) / ab.norm_squared().max(1e-12)).clamp(0.0, 1.0);
                (p - (a + ab * t)).norm_squared() <= radius * radius
            }),
        }
    }

    /// The same shape with every extent reduced by `by` mm (a bone's cancellous core).
    fn shrunk(&self, by: f64) -> Shape {
        match self {
            Shape::Ellipsoid { c, r, yaw } => Shape::Ellipsoid { c: *c, r: r.map(|v| (v - by).max(0.1)), yaw: *yaw },
            Shape::Cylinder { c, rx, ry, z0, z1 } => Shape::Cylinder {
                c: *c,
                rx: (rx - by).max(0.1),
                ry: (ry - by).max(0.1),
                z0: z0 + by,
                z1: (z1 - by).max(z0 + by),
            },
            Shape::Cuboid { lo, hi } => Shape::Cuboid {
                lo: lo + Vector3::repeat(by),
                hi: (hi - Vector3::repeat(by)).sup(&(lo + Vector3::repeat(by))),
            },
            Shape::Tube { path, radius } => Shape::Tube { path: path.clone(), radius: (radius - by).max(0.1) },
        }
    }
}

impl Canvas {
    /// Sets every voxel whose centre lies in `shape` to `hu` and `label`.
    fn paint(&mut self, shape: &Shape, hu: f32, label: u16) {
        let (lo, hi) = shape.bounds();
        let dims = self.hu.dims();
        let a = self.hu.world_to_voxel_point(&lo);
        let b = self.hu.world_to_voxel_point(&hi);
        let range = |ax: usize| {
            let (x, y) = (a[ax].min(b[ax]), a[ax].max(b[ax]));
            let start = x.floor().max(0.0) as usize;
            let end = (y.ceil().max(-1.0) + 1.0).min(dims[ax] as f64) as usize;
            start..end.max(start)
        };
        let (ri, rj, rk) = (range(0), range(1), range(2));
        for k in rk {
            for j in rj.clone() {
                for i in ri.clone() {
                    let p = self.hu.voxel_to_world_point(&Point3::new(i as f64, j as f64, k as f64));
                    if shape.contains(&p) {
                        let idx = self.hu.index(i, j, k);
                        self.hu.data_mut()[idx] = hu;
                        self.labels.data_mut()[idx] = label;
                    }
                }
            }
        }
    }

    /// A bone: cortical shell and a cancellous core (when the core is at least a voxel thick).
    fn paint_bone(&mut self, shape: &Shape, cortical: f32, cancellous: f32, label: u16) {
        self.paint(shape, cortical, label);
        let shell = (0.6 * self.spacing).max(2.0);
        self.paint(&shape.shrunk(shell), cancellous, label);
    }
}

/// `1 ± spread`, uniformly.
fn jit(rng: &mut ChaCha8Rng, spread: f64) -> f64 {
    1.0 + rng.random_range(-spread..spread)
}

/// A random offset of up to `mm` along each axis.
fn shift(rng: &mut ChaCha8Rng, mm: f64) -> Vector3<f64> {
    Vector3::new(rng.random_range(-mm..mm), rng.random_range(-mm..mm), rng.random_range(-mm..mm))
}

fn paint_anatomy(cv: &mut Canvas, rng: &mut ChaCha8Rng) {
    use PhantomLabel::*;
    let body_rx = 150.0 * jit(rng, 0.06);
    let body_ry = 105.0 * jit(rng, 0.06);
    let soft = SoftTissue as u16;
    // Body: fat layer, then soft tissue; an anterior-left bulge breaks left-right symmetry.
    let body = Shape::Cylinder { c: Point3::new(0.0, -10.0, 0.0), rx: body_rx, ry: body_ry, z0: -170.0, z1: 170.0 };
    cv.paint(&body, -90.0, soft);
    cv.paint(&body.shrunk(12.0), 40.0, soft);
    cv.paint(
        &Shape::Ellipsoid {
            c: Point3::new(-45.0, 55.0, -70.0) + shift(rng, 8.0),
            r: Vector3::new(70.0, 50.0, 60.0) * jit(rng, 0.05),
            yaw: 0.3,
        },
        35.0,
        soft,
    );
    // Lungs (patient's right, +x, is larger), heart to the left, liver to the right.
    let (rl, ll) = (jit(rng, 0.05), jit(rng, 0.05));
    cv.paint(
        &Shape::Ellipsoid {
            c: Point3::new(62.0, 0.0, 70.0) + shift(rng, 8.0),
            r: Vector3::new(48.0, 62.0, 78.0) * rl,
            yaw: 0.1,
        },
        -820.0,
        Lung as u16,
    );
    cv.paint(
        &Shape::Ellipsoid {
            c: Point3::new(-60.0, -8.0, 78.0) + shift(rng, 8.0),
            r: Vector3::new(40.0, 55.0, 68.0) * ll,
            yaw: -0.15,
        },
        -810.0,
        Lung as u16,
    );
    cv.paint(
        &Shape::Ellipsoid {
            c: Point3::new(-28.0, 38.0, 42.0) + shift(rng, 8.0),
            r: Vector3::new(48.0, 38.0, 50.0) * jit(rng, 0.05),
            yaw: 0.5,
        },
        50.0,
        Heart as u16,
    );
    cv.paint(
        &Shape::Ellipsoid {
            c: Point3::new(58.0, 12.0, -22.0) + shift(rng, 8.0),
            r: Vector3::new(72.0, 60.0, 42.0) * jit(rng, 0.05),
            yaw: -0.2,
        },
        60.0,
        Liver as u16,
    );

    // Spine: 12 vertebrae from the pelvis up, a gentle lateral curve (scoliosis) and growing size.
    let curve_phase = rng.random_range(0.0..std::f64::consts::TAU);
    let curve_mm = rng.random_range(3.0..10.0);
    let lateral = |z: f64| curve_mm * (z / 110.0 + curve_phase).sin();
    let mut tips = Vec::new();
    for i in 0..12usize {
        let z = -108.0 + 22.0 * i as f64;
        let scale = 1.25 - 0.03 * i as f64;
        let x = lateral(z);
        let label = FirstVertebra as u16 + i as u16;
        let r = 17.0 * scale * (1.0 + rng.random_range(-0.05..0.05));
        let h = 8.5 * (1.0 + rng.random_range(-0.05..0.05));
        cv.paint_bone(
            &Shape::Cylinder { c: Point3::new(x, -42.0, 0.0), rx: r, ry: 0.85 * r, z0: z - h, z1: z + h },
            900.0,
            250.0,
            label,
        );
        // Posterior arch, spinous process pointing down and back, transverse processes.
        cv.paint_bone(
            &Shape::Tube {
                path: vec![Point3::new(x, -55.0, z), Point3::new(x + 1.0, -88.0 * scale, z - 12.0)],
                radius: 5.5,
            },
            800.0,
            250.0,
            label,
        );
        for side in [-1.0, 1.0] {
            let tip = Point3::new(x + side * 38.0 * scale, -62.0, z + 2.0);
            cv.paint_bone(
                &Shape::Tube { path: vec![Point3::new(x + side * 8.0, -55.0, z), tip], radius: 5.0 },
                800.0,
                250.0,
                label,
            );
            tips.push((i, side, tip));
        }
        // Intervertebral disc.
        cv.paint(
            &Shape::Cylinder {
                c: Point3::new(x, -42.0, 0.0),
                rx: 0.9 * r,
                ry: 0.75 * r,
                z0: z + h,
                z1: z + 11.0 - 0.5,
            },
            90.0,
            soft,
        );
    }

    // Ribs from the upper six vertebrae's transverse processes, curving round to the front and
    // down. The left third rib is missing.
    let mut rib = 0u16;
    for (i, side, tip) in tips.into_iter().filter(|(i, _, _)| *i >= 6) {
        let level = i - 6;
        if side < 0.0 && level == 2 {
            continue;
        }
        let reach = (1.0 - 0.04 * level as f64) * if side > 0.0 { 1.0 } else { 0.94 };
        let (ax, ay) = (body_rx * 0.88 * reach, body_ry * 0.85 * reach);
        let mut path = Vec::new();
        for s in 0..=16 {
            // From behind (angle -100°) round the side to the front (+60°).
            let t = s as f64 / 16.0;
            let ang = (-100.0 + 160.0 * t).to_radians();
            let p = Point3::new(side * ax * ang.cos(), -10.0 + ay * ang.sin(), tip.z - 45.0 * t * (1.0 + 0.2 * t));
            path.push(p);
        }
        path.insert(0, tip);
        cv.paint_bone(&Shape::Tube { path, radius: 5.0 }, 700.0, 200.0, FirstRib as u16 + rib);
        rib += 1;
    }
    // Sternum, clavicles, scapulae.
    cv.paint_bone(
        &Shape::Cuboid { lo: Point3::new(-13.0, 82.0, 20.0), hi: Point3::new(13.0, 94.0, 135.0) },
        650.0,
        200.0,
        Sternum as u16,
    );
    cv.paint_bone(
        &Shape::Tube {
            path: vec![Point3::new(15.0, 85.0, 140.0), Point3::new(70.0, 60.0, 150.0), Point3::new(125.0, 35.0, 158.0)],
            radius: 7.0,
        },
        850.0,
        250.0,
        ClavicleRight as u16,
    );
    cv.paint_bone(
        &Shape::Tube {
            path: vec![
                Point3::new(-15.0, 85.0, 140.0),
                Point3::new(-65.0, 62.0, 146.0),
                Point3::new(-118.0, 40.0, 150.0),
            ],
            radius: 6.5,
        },
        850.0,
        250.0,
        ClavicleLeft as u16,
    );
    cv.paint_bone(
        &Shape::Ellipsoid {
            c: Point3::new(88.0, -80.0, 100.0) + shift(rng, 8.0),
            r: Vector3::new(42.0, 8.0, 58.0),
            yaw: 0.5,
        },
        700.0,
        200.0,
        ScapulaRight as u16,
    );
    cv.paint_bone(
        &Shape::Ellipsoid {
            c: Point3::new(-84.0, -78.0, 92.0) + shift(rng, 8.0),
            r: Vector3::new(38.0, 8.0, 52.0),
            yaw: -0.45,
        },
        700.0,
        200.0,
        ScapulaLeft as u16,
    );
    // Pelvis: a ring low in the body and two iliac wings, the left one smaller.
    let mut ring = Vec::new();
    for s in 0..=36 {
        let a = (s as f64 * 10.0).to_radians();
        ring.push(Point3::new(88.0 * a.cos(), -10.0 + 62.0 * a.sin(), -150.0 + 10.0 * a.sin()));
    }
    cv.paint_bone(&Shape::Tube { path: ring, radius: 11.0 }, 850.0, 250.0, Pelvis as u16);
    cv.paint_bone(
        &Shape::Ellipsoid {
            c: Point3::new(78.0, -25.0, -115.0) + shift(rng, 8.0),
            r: Vector3::new(38.0, 11.0, 42.0),
            yaw: 0.6,
        },
        800.0,
        250.0,
        Pelvis as u16,
    );
    cv.paint_bone(
        &Shape::Ellipsoid {
            c: Point3::new(-74.0, -22.0, -118.0) + shift(rng, 8.0),
            r: Vector3::new(33.0, 11.0, 38.0),
            yaw: -0.7,
        },
        800.0,
        250.0,
        Pelvis as u16,
    );
    // A surgical clip in the left upper abdomen.
    cv.paint(
        &Shape::Ellipsoid {
            c: Point3::new(-62.0, 48.0, -40.0) + shift(rng, 8.0),
            r: Vector3::new(4.0, 4.0, 9.0),
            yaw: 0.0,
        },
        2500.0,
        Clip as u16,
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phantom_has_its_structures_and_no_mirror_symmetry() {
        let p = Phantom::builder().dims([64, 64, 64]).build().unwrap();
        let l = p.labels();
        for id in [1u16, 2, 3, 4, 10, 21, 40, 70, 71, 72, 73, 74, 75, 80] {
            assert!(l.data().contains(&id), "label {id} missing");
        }
        // Mirror x -> -x: the label maps differ in many voxels.
        let [nx, ny, nz] = l.dims();
        let mut differ = 0;
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    if l.get(i, j, k) != l.get(nx - 1 - i, j, k) {
                        differ += 1;
                    }
                }
            }
        }
        assert!(differ > 1000, "{differ}");
        // Bone is dense, lung light.
        let hu = p.hu();
        let bone = p.bone_mask();
        let mean_bone: f32 =
            hu.data().iter().zip(bone.data()).filter(|(_, b)| **b).map(|(v, _)| *v).sum::<f32>() / bone.count() as f32;
        assert!(mean_bone > 300.0, "{mean_bone}");
    }
}
