//! Anatomy augmentation: one CT made into many plausible patients for training a patient-wide
//! encoder (the paper's RayEmb* trains on 103 CTs; we have a few, so each is varied).
//!
//! A variant of a scene is the scene seen through a random [`AnatomyTransform`] (anisotropic
//! scaling about the volume's centre and a smooth random displacement field), resampled onto a
//! new grid of random spacing (1-3 mm) that may keep only part of the volume (a truncated field of
//! view), with a random HU gain and offset, a random bone density, and the table and limbs outside
//! the body kept or removed. Attenuation, bone contrast and bone mask are resampled through the same
//! map, so the landmark points (drawn from the variant's mask) stay on the variant's bone.

use nalgebra::{Matrix4, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayemb_drr::{MU_WATER, Mask, Volume};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::augment::{Range, uniform};
use crate::error::EmbedError;

/// How much a scene's anatomy varies between training variants. The defaults are our recipe for
/// the patient-wide encoder (the paper augments only the views; it has 103 CTs).
///
/// ```
/// let a = rayemb_embed::AnatomyAugmentation::default();
/// assert_eq!((a.spacing_mm, a.every), ([1.0, 3.0], 20));
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
#[non_exhaustive]
pub struct AnatomyAugmentation {
    /// Scale factor along each of the volume's axes, drawn per axis (default 0.9-1.1).
    pub scale: Range,
    /// Standard deviation of the smooth displacement field's control points (mm; default 0-6).
    pub deformation_mm: Range,
    /// Control points of the displacement field per axis (default 4: one bend per ~15 cm).
    pub deformation_grid: usize,
    /// HU gain `g` in `HU' = g HU + o` on tissue (default 0.92-1.08).
    pub hu_gain: Range,
    /// HU offset `o` (default -40-40 HU).
    pub hu_offset: Range,
    /// Bone density: a factor on the bone's share of the attenuation (default 0.75-1.25).
    pub bone_density: Range,
    /// Probability that a variant keeps only part of the volume (default 0.5).
    pub truncate_probability: f64,
    /// The fraction of each axis' extent a truncated variant keeps (default 0.55-1).
    pub truncate_keep: Range,
    /// Probability that a variant removes everything outside the body: the table and limbs that
    /// air separates from the trunk (default 0.5).
    pub remove_outside_body: f64,
    /// Isotropic voxel spacing of the variant (mm; default 1-3).
    pub spacing_mm: Range,
    /// Training steps that share one variant (building one costs a resampling; default 20).
    pub every: usize,
}

impl Default for AnatomyAugmentation {
    fn default() -> Self {
        Self {
            scale: [0.9, 1.1],
            deformation_mm: [0.0, 6.0],
            deformation_grid: 4,
            hu_gain: [0.92, 1.08],
            hu_offset: [-40.0, 40.0],
            bone_density: [0.75, 1.25],
            truncate_probability: 0.5,
            truncate_keep: [0.55, 1.0],
            remove_outside_body: 0.5,
            spacing_mm: [1.0, 3.0],
            every: 20,
        }
    }
}

impl AnatomyAugmentation {
    /// Checks that every range is finite and ordered, probabilities lie in [0, 1] and the
    /// scales, spacings and counts are positive.
    ///
    /// ```
    /// let mut a = rayemb_embed::AnatomyAugmentation::default();
    /// assert!(a.validate().is_ok());
    /// a.spacing_mm = [0.0, 2.0];
    /// assert!(a.validate().is_err());
    /// ```
    pub fn validate(&self) -> Result<(), EmbedError> {
        let bad = |what: &str, r: Range| EmbedError::Config { reason: format!("anatomy augmentation {what} {r:?}") };
        // (name, range, its smallest allowed low end, whether that end is excluded)
        let ranges = [
            ("scale", self.scale, 0.0, true),
            ("deformation_mm", self.deformation_mm, 0.0, false),
            ("hu_gain", self.hu_gain, 0.0, true),
            ("hu_offset", self.hu_offset, f64::NEG_INFINITY, false),
            ("bone_density", self.bone_density, 0.0, false),
            ("truncate_keep", self.truncate_keep, 0.0, true),
            ("spacing_mm", self.spacing_mm, 0.0, true),
        ];
        for (what, r, lo, strict) in ranges {
            if !r.iter().all(|v| v.is_finite()) || r[0] > r[1] || r[0] < lo || (strict && r[0] == lo) {
                return Err(bad(what, r));
            }
        }
        if self.truncate_keep[1] > 1.0 {
            return Err(bad("truncate_keep (at most 1)", self.truncate_keep));
        }
        for (what, p) in
            [("truncate_probability", self.truncate_probability), ("remove_outside_body", self.remove_outside_body)]
        {
            if !(0.0..=1.0).contains(&p) {
                return Err(EmbedError::Config { reason: format!("anatomy augmentation {what} {p} is not in [0, 1]") });
            }
        }
        if self.deformation_grid < 2 || self.every == 0 {
            return Err(EmbedError::Config {
                reason: format!(
                    "anatomy augmentation needs deformation_grid >= 2 and every >= 1, got {} and {}",
                    self.deformation_grid, self.every
                ),
            });
        }
        Ok(())
    }
}

/// The geometric part of a variant: where a point of the original scene lies in the variant
/// (both CT world, mm). The map is `x_variant = c + S (y - c)` with `y + d(y) = x_original`: a
/// smooth displacement `d` of the original anatomy, then a scaling `S` along the volume's axes
/// about its centre `c`.
///
/// ```
/// use rayemb_embed::AnatomyTransform;
/// use rayemb_drr::nalgebra::Point3;
/// let t = AnatomyTransform::identity(Point3::origin());
/// let p = Point3::new(10.0, -5.0, 3.0);
/// assert_eq!(t.to_variant(&p), p);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct AnatomyTransform {
    centre: Point3<f64>,
    axes: [Vector3<f64>; 3],
    scale: [f64; 3],
    extent: [f64; 3],
    grid: usize,
    displacements: Vec<Vector3<f64>>,
}

impl AnatomyTransform {
    /// The identity about `centre`.
    ///
    /// See [`AnatomyTransform`] for an example.
    pub fn identity(centre: Point3<f64>) -> Self {
        Self {
            centre,
            axes: [Vector3::x(), Vector3::y(), Vector3::z()],
            scale: [1.0; 3],
            extent: [1.0; 3],
            grid: 2,
            displacements: vec![Vector3::zeros(); 8],
        }
    }

    /// The displacement field at `y` (original frame): smooth-step-weighted interpolation of the
    /// control points over the volume's box (continuous with its first derivative), constant
    /// beyond it.
    fn displacement(&self, y: &Point3<f64>) -> Vector3<f64> {
        let g = self.grid;
        let mut idx = [0usize; 3];
        let mut w = [0f64; 3];
        for a in 0..3 {
            let t = ((y - self.centre).dot(&self.axes[a]) / self.extent[a] + 0.5).clamp(0.0, 1.0) * (g - 1) as f64;
            let i = (t.floor() as usize).min(g - 2);
            let f = t - i as f64;
            idx[a] = i;
            w[a] = f * f * (3.0 - 2.0 * f);
        }
        let mut d = Vector3::zeros();
        for dz in 0..2 {
            for dy in 0..2 {
                for dx in 0..2 {
                    let wt = (if dx == 1 { w[0] } else { 1.0 - w[0] })
                        * (if dy == 1 { w[1] } else { 1.0 - w[1] })
                        * (if dz == 1 { w[2] } else { 1.0 - w[2] });
                    let k = (idx[0] + dx) + g * ((idx[1] + dy) + g * (idx[2] + dz));
                    d += self.displacements[k] * wt;
                }
            }
        }
        d
    }

    /// The original point that lands at `x` of the variant (the map resampling pulls through).
    ///
    /// ```
    /// # use rayemb_embed::AnatomyTransform; use rayemb_drr::nalgebra::Point3;
    /// let t = AnatomyTransform::identity(Point3::origin());
    /// assert_eq!(t.to_original(&Point3::new(1.0, 2.0, 3.0)), Point3::new(1.0, 2.0, 3.0));
    /// ```
    pub fn to_original(&self, x: &Point3<f64>) -> Point3<f64> {
        let y = self.unscale(x);
        y + self.displacement(&y)
    }

    /// Where the original point `p` lies in the variant (the inverse of
    /// [`to_original`](Self::to_original), by fixed-point iteration: the field is smooth and a
    /// few millimetres, so it contracts).
    ///
    /// See [`AnatomyTransform`] for an example.
    pub fn to_variant(&self, p: &Point3<f64>) -> Point3<f64> {
        let mut y = *p;
        for _ in 0..50 {
            let next = p - self.displacement(&y);
            let done = (next - y).norm() < 1e-9;
            y = next;
            if done {
                break;
            }
        }
        let mut x = self.centre;
        for a in 0..3 {
            x += self.axes[a] * ((y - self.centre).dot(&self.axes[a]) * self.scale[a]);
        }
        x
    }

    fn unscale(&self, x: &Point3<f64>) -> Point3<f64> {
        let mut y = self.centre;
        for a in 0..3 {
            y += self.axes[a] * ((x - self.centre).dot(&self.axes[a]) / self.scale[a]);
        }
        y
    }
}

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random::<f64>());
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// The parts of a scene a variant is resampled from.
pub(crate) struct AnatomySource<'a> {
    pub soft: &'a Volume<f32>,
    pub bone: &'a Volume<f32>,
    pub mask: &'a Mask,
    pub body: &'a Mask,
}

/// A variant's volumes: soft tissue, bone contrast and bone mask on its grid, and its transform.
pub(crate) struct AnatomyVariant {
    pub soft: Volume<f32>,
    pub bone: Volume<f32>,
    pub mask: Mask,
    pub transform: AnatomyTransform,
}

/// Builds the variant of `src` that `seed` draws from `a`.
pub(crate) fn variant(
    src: &AnatomySource<'_>,
    a: &AnatomyAugmentation,
    seed: u64,
) -> Result<AnatomyVariant, EmbedError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let base = src.soft;
    let dims = base.dims();
    let m = base.voxel_to_world();
    let spacing = base.spacing();
    let mut axes = [Vector3::zeros(); 3];
    let mut extent = [0f64; 3];
    for ax in 0..3 {
        axes[ax] = m.fixed_view::<3, 1>(0, ax).into_owned() / spacing[ax];
        extent[ax] = dims[ax] as f64 * spacing[ax];
    }
    let centre = base.center();
    let scale = [uniform(&mut rng, a.scale), uniform(&mut rng, a.scale), uniform(&mut rng, a.scale)];
    let amp = uniform(&mut rng, a.deformation_mm);
    let g = a.deformation_grid;
    let displacements = (0..g * g * g)
        .map(|_| {
            Vector3::new(gaussian(&mut rng), gaussian(&mut rng), gaussian(&mut rng)).map(|v| v.clamp(-2.5, 2.5) * amp)
        })
        .collect();
    let transform = AnatomyTransform { centre, axes, scale, extent, grid: g, displacements };
    let gain = uniform(&mut rng, a.hu_gain) as f32;
    let offset = uniform(&mut rng, a.hu_offset) as f32;
    let density = uniform(&mut rng, a.bone_density) as f32;
    let truncate = rng.random::<f64>() < a.truncate_probability;
    let remove = rng.random::<f64>() < a.remove_outside_body;
    let step = uniform(&mut rng, a.spacing_mm);
    // The variant's box: the scaled original box, or a random part of it.
    let mut out_dims = [0usize; 3];
    let mut out_centre = centre;
    for ax in 0..3 {
        let keep = if truncate { uniform(&mut rng, a.truncate_keep) } else { 1.0 };
        let shift = if keep < 1.0 { rng.random_range(-(1.0 - keep) / 2.0..=(1.0 - keep) / 2.0) } else { 0.0 };
        let len = extent[ax] * scale[ax] * keep;
        out_dims[ax] = ((len / step).round() as usize).max(1);
        out_centre += axes[ax] * (shift * extent[ax] * scale[ax]);
    }
    let mut affine = Matrix4::identity();
    let mut origin = out_centre.coords;
    for ax in 0..3 {
        for r in 0..3 {
            affine[(r, ax)] = axes[ax][r] * step;
        }
        origin -= axes[ax] * step * (out_dims[ax] as f64 - 1.0) / 2.0;
    }
    for r in 0..3 {
        affine[(r, 3)] = origin[r];
    }
    let n = out_dims[0] * out_dims[1] * out_dims[2];
    let plane = out_dims[0] * out_dims[1];
    let mut soft = vec![0f32; n];
    let mut bone = vec![0f32; n];
    let mut mask = vec![false; n];
    let to_voxel = *base.world_to_voxel();
    let tissue = 0.3 * MU_WATER;
    // mu = MU_WATER (1 + HU / 1000), so HU' = g HU + o is mu' = g mu + MU_WATER (1 - g + o / 1000).
    let mu_offset = MU_WATER * (1.0 - gain + offset / 1000.0);
    soft.par_chunks_mut(plane).zip(bone.par_chunks_mut(plane)).zip(mask.par_chunks_mut(plane)).enumerate().for_each(
        |(k, ((soft, bone), mask))| {
            for j in 0..out_dims[1] {
                for i in 0..out_dims[0] {
                    let x = affine.transform_point(&Point3::new(i as f64, j as f64, k as f64));
                    let v = to_voxel.transform_point(&transform.to_original(&x));
                    let Some((s, b, inside, body)) = sample(src, &v) else { continue };
                    if remove && !body {
                        continue;
                    }
                    let o = i + out_dims[0] * j;
                    let in_tissue = s + b > tissue;
                    soft[o] = if in_tissue { (gain * s + mu_offset).max(0.0) } else { s };
                    bone[o] = (gain * density * b).max(0.0);
                    mask[o] = inside;
                }
            }
        },
    );
    Ok(AnatomyVariant {
        soft: Volume::new(out_dims, soft, affine)?,
        bone: Volume::new(out_dims, bone, affine)?,
        mask: Mask::new(out_dims, mask, affine)?,
        transform,
    })
}

/// Trilinear soft tissue and bone, the bone mask by majority of the 8 neighbours' weights and the
/// body mask of the nearest voxel, at voxel coordinates `v` of the source (`None` outside).
fn sample(src: &AnatomySource<'_>, v: &Point3<f64>) -> Option<(f32, f32, bool, bool)> {
    let d = src.soft.dims();
    let mut i0 = [0usize; 3];
    let mut f = [0f64; 3];
    for a in 0..3 {
        let x = v[a];
        if !(x > -0.5 && x < d[a] as f64 - 0.5) {
            return None;
        }
        let c = x.clamp(0.0, (d[a] - 1) as f64);
        let i = (c.floor() as usize).min(d[a].saturating_sub(2));
        i0[a] = i;
        f[a] = if d[a] > 1 { c - i as f64 } else { 0.0 };
    }
    let (soft, bone, mask) = (src.soft.data(), src.bone.data(), src.mask.data());
    let (mut s, mut b, mut m) = (0f64, 0f64, 0f64);
    for dz in 0..2usize {
        for dy in 0..2usize {
            for dx in 0..2usize {
                let (x, y, z) = ((i0[0] + dx).min(d[0] - 1), (i0[1] + dy).min(d[1] - 1), (i0[2] + dz).min(d[2] - 1));
                let w = (if dx == 1 { f[0] } else { 1.0 - f[0] })
                    * (if dy == 1 { f[1] } else { 1.0 - f[1] })
                    * (if dz == 1 { f[2] } else { 1.0 - f[2] });
                let k = x + d[0] * (y + d[1] * z);
                s += w * soft[k] as f64;
                b += w * bone[k] as f64;
                if mask[k] {
                    m += w;
                }
            }
        }
    }
    let near = |a: usize| (v[a].round().max(0.0) as usize).min(d[a] - 1);
    let body = src.body.data()[near(0) + d[0] * (near(1) + d[1] * near(2))];
    Some((s as f32, b as f32, m >= 0.5, body))
}

/// The body: everything but the air outside it (reached from each axial slice's border through
/// voxels under -500 HU, so lungs and airways stay in), reduced to its largest 3D connected piece
/// (6-neighbours), so the table and limbs that air separates from the trunk are out. Slices are
/// the third voxel axis (the CT's axial slices).
pub(crate) fn body_mask(total: &Volume<f32>) -> Result<Mask, EmbedError> {
    let [nx, ny, nz] = total.dims();
    let air = 0.5 * MU_WATER;
    let data = total.data();
    let plane = nx * ny;
    let mut outside = vec![false; data.len()];
    outside.par_chunks_mut(plane).enumerate().for_each(|(k, out)| {
        let slice = &data[k * plane..(k + 1) * plane];
        let mut stack = Vec::new();
        for i in 0..nx {
            stack.push((i, 0));
            stack.push((i, ny - 1));
        }
        for j in 0..ny {
            stack.push((0, j));
            stack.push((nx - 1, j));
        }
        while let Some((i, j)) = stack.pop() {
            let o = i + nx * j;
            if out[o] || slice[o] > air {
                continue;
            }
            out[o] = true;
            if i > 0 {
                stack.push((i - 1, j));
            }
            if i + 1 < nx {
                stack.push((i + 1, j));
            }
            if j > 0 {
                stack.push((i, j - 1));
            }
            if j + 1 < ny {
                stack.push((i, j + 1));
            }
        }
    });
    // Largest connected piece of what is not outside air.
    let mut label = vec![0u32; data.len()];
    let mut best = (0u32, 0usize);
    let mut next = 0u32;
    let mut stack = Vec::new();
    for start in 0..data.len() {
        if outside[start] || label[start] != 0 {
            continue;
        }
        next += 1;
        let mut size = 0usize;
        label[start] = next;
        stack.push(start);
        while let Some(o) = stack.pop() {
            size += 1;
            let (i, j, k) = (o % nx, (o / nx) % ny, o / plane);
            let mut visit = |n: usize| {
                if !outside[n] && label[n] == 0 {
                    label[n] = next;
                    stack.push(n);
                }
            };
            if i > 0 {
                visit(o - 1);
            }
            if i + 1 < nx {
                visit(o + 1);
            }
            if j > 0 {
                visit(o - nx);
            }
            if j + 1 < ny {
                visit(o + nx);
            }
            if k > 0 {
                visit(o - plane);
            }
            if k + 1 < nz {
                visit(o + plane);
            }
        }
        if size > best.1 {
            best = (next, size);
        }
    }
    let keep = best.0;
    Ok(Mask::new(total.dims(), label.iter().map(|l| *l == keep && keep != 0).collect(), *total.voxel_to_world())?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn transform(seed: u64) -> AnatomyTransform {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        AnatomyTransform {
            centre: Point3::new(1.0, 2.0, 3.0),
            axes: [Vector3::x(), Vector3::y(), Vector3::z()],
            scale: [0.9, 1.1, 1.05],
            extent: [200.0, 150.0, 120.0],
            grid: 4,
            displacements: (0..64)
                .map(|_| Vector3::new(gaussian(&mut rng), gaussian(&mut rng), gaussian(&mut rng)) * 5.0)
                .collect(),
        }
    }

    #[test]
    fn to_variant_inverts_to_original() {
        let t = transform(3);
        for p in [Point3::new(0.0, 0.0, 0.0), Point3::new(60.0, -40.0, 30.0), Point3::new(-90.0, 70.0, -55.0)] {
            let back = t.to_original(&t.to_variant(&p));
            assert!((back - p).norm() < 1e-6, "{p} -> {back}");
        }
        // The field is not the identity: the test above would pass trivially otherwise.
        assert!((t.to_variant(&Point3::new(60.0, -40.0, 30.0)) - Point3::new(60.0, -40.0, 30.0)).norm() > 1.0);
    }

    #[test]
    fn displacement_is_continuous_across_control_cells() {
        let t = transform(5);
        // A cell boundary of the 4-point grid along x lies at a third of the extent.
        let x = t.centre.x - 100.0 + 200.0 / 3.0;
        let a = t.displacement(&Point3::new(x - 1e-6, 10.0, 5.0));
        let b = t.displacement(&Point3::new(x + 1e-6, 10.0, 5.0));
        assert!((a - b).norm() < 1e-4);
    }

    #[test]
    fn body_mask_drops_a_separate_table_and_keeps_enclosed_air() {
        // A 20 x 20 x 4 volume: a body block with a lung hole, and a table slab below it.
        let (nx, ny, nz) = (20, 20, 4);
        let mut v = vec![0f32; nx * ny * nz];
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let o = i + nx * (j + ny * k);
                    if (3..15).contains(&i) && (3..13).contains(&j) {
                        v[o] = MU_WATER;
                    }
                    if (7..10).contains(&i) && (6..9).contains(&j) {
                        v[o] = 0.0; // lung
                    }
                    if (16..18).contains(&j) {
                        v[o] = MU_WATER * 1.5; // table
                    }
                }
            }
        }
        let vol = Volume::new([nx, ny, nz], v, Matrix4::identity()).unwrap_or_else(|e| panic!("{e}"));
        let body = body_mask(&vol).unwrap_or_else(|e| panic!("{e}"));
        assert!(body.get(8, 7, 1), "the lung is in the body");
        assert!(body.get(4, 4, 2));
        assert!(!body.get(5, 17, 2), "the table is out");
        assert!(!body.get(0, 0, 0));
    }
}
