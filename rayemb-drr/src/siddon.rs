//! Exact Siddon ray tracing, incremental (Jacobs et al. 1998): the ray walks from voxel to
//! neighbouring voxel, so its cost is linear in the voxels it crosses. DiffDRR instead sorts the
//! ray's crossings with every plane of the grid.

use rayemb_geom::Camera;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::DrrError;
use crate::render::{RayExtent, RayFrame, Renderer};
use crate::volume::{LabelMap, Volume};
use rayemb_image::Image;

/// Exact Siddon ray tracing: each pixel is `∑ voxel value × intersection length (mm)` over the
/// voxels the ray crosses, voxel `(i, j, k)` covering `[i - 0.5, i + 0.5) x ...` in CT voxel
/// coordinates, zero outside the volume. This is DiffDRR's Siddon renderer (`voxel_shift = 0.5`,
/// nearest voxel at each segment's midpoint); the ray runs past the detector by default
/// ([`RayExtent`]), as DiffDRR's does.
///
/// ```
/// use rayemb_drr::{Renderer, Siddon, Volume};
/// use rayemb_drr::nalgebra::Matrix4;
/// // A 10 x 10 x 10 volume of 1 mm voxels holding 2.0: a ray straight through is 10 mm long.
/// let v = Volume::filled([10, 10, 10], 2.0f32, Matrix4::identity())?;
/// let line = Siddon::default().integrate(&v, &[-20.0, 4.5, 4.5], &[30.0, 4.5, 4.5], 50.0);
/// assert!((line - 20.0).abs() < 1e-5);
/// # Ok::<(), rayemb_drr::DrrError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Siddon {
    extent: RayExtent,
}

impl Siddon {
    /// Sets how far rays run.
    ///
    /// ```
    /// use rayemb_drr::{RayExtent, Siddon};
    /// let s = Siddon::default().with_extent(RayExtent::SourceToDetector);
    /// assert_eq!(s.extent(), RayExtent::SourceToDetector);
    /// ```
    pub fn with_extent(mut self, extent: RayExtent) -> Self {
        self.extent = extent;
        self
    }

    /// How far rays run.
    ///
    /// ```
    /// assert_eq!(rayemb_drr::Siddon::default().extent(), rayemb_drr::RayExtent::BeyondDetector);
    /// ```
    pub fn extent(&self) -> RayExtent {
        self.extent
    }
}

/// Axis components below this (in voxels over the whole ray) count as parallel to the planes.
const PARALLEL: f64 = 1e-12;

/// Walks the voxels the ray `source + α (target - source)`, `0 <= α <= alpha_max`, crosses and
/// calls `visit(offset, dalpha)` for each, where `offset` indexes the volume's bricked copy
/// (`tables` are its per-axis offset tables) and `dalpha` is the ray-parameter length inside
/// that voxel. `source` and `target` are CT voxel coordinates.
#[inline(always)]
pub(crate) fn traverse<F: FnMut(usize, f64)>(
    dims: [usize; 3],
    tables: &[Vec<usize>; 3],
    source: &[f64; 3],
    target: &[f64; 3],
    alpha_max: f64,
    mut visit: F,
) {
    // Boundary coordinates: voxel k covers [k, k + 1).
    let s = [source[0] + 0.5, source[1] + 0.5, source[2] + 0.5];
    let d = [target[0] - source[0], target[1] - source[1], target[2] - source[2]];
    let n = [dims[0] as f64, dims[1] as f64, dims[2] as f64];
    // Degenerate rays (no direction, or not finite) cross nothing.
    if s.iter().chain(&d).any(|v| !v.is_finite()) || d.iter().all(|v| v.abs() <= PARALLEL) {
        return;
    }
    let (mut amin, mut amax) = (0.0f64, alpha_max);
    for a in 0..3 {
        if d[a].abs() > PARALLEL {
            let a0 = -s[a] / d[a];
            let a1 = (n[a] - s[a]) / d[a];
            amin = amin.max(a0.min(a1));
            amax = amax.min(a0.max(a1));
        } else if s[a] < 0.0 || s[a] >= n[a] {
            return;
        }
    }
    if amin >= amax || amin.is_nan() || amax.is_nan() {
        return;
    }
    let mut idx = [0usize; 3];
    let mut next = [f64::INFINITY; 3];
    let mut delta = [f64::INFINITY; 3];
    let mut forward = [true; 3];
    let last = [dims[0] - 1, dims[1] - 1, dims[2] - 1];
    for a in 0..3 {
        let p = s[a] + amin * d[a];
        if d[a] > PARALLEL {
            let i = (p.floor().max(0.0) as usize).min(last[a]);
            idx[a] = i;
            next[a] = ((i + 1) as f64 - s[a]) / d[a];
            delta[a] = 1.0 / d[a];
        } else if d[a] < -PARALLEL {
            // ceil - 1 puts a point exactly on a plane into the voxel the ray moves into.
            let i = ((p.ceil() - 1.0).max(0.0) as usize).min(last[a]);
            idx[a] = i;
            next[a] = (i as f64 - s[a]) / d[a];
            delta[a] = -1.0 / d[a];
            forward[a] = false;
        } else {
            idx[a] = (p.floor().max(0.0) as usize).min(last[a]);
        }
    }
    // Walk slab by slab along the axis the ray crosses most planes of; within a slab the other
    // two axes cross at most one plane each. Keeping their next crossings in named variables
    // (not an array indexed by the axis just chosen) keeps the loop-carried dependency to a few
    // additions, and the "no crossing in this slab" branch is almost always taken.
    let dom = if d[0].abs() >= d[1].abs() && d[0].abs() >= d[2].abs() {
        0
    } else if d[1].abs() >= d[2].abs() {
        1
    } else {
        2
    };
    let (o1, o2) = ((dom + 1) % 3, (dom + 2) % 3);
    let p = s[dom] + amax * d[dom];
    let exit = if forward[dom] {
        ((p.ceil() - 1.0).max(0.0) as usize).min(last[dom])
    } else {
        (p.floor().max(0.0) as usize).min(last[dom])
    };
    let slabs = exit.abs_diff(idx[dom]) + 1;
    let sign = |a: usize| if forward[a] { 1isize } else { -1 };
    let (step_d, step_1, step_2) = (sign(dom), sign(o1), sign(o2));
    let (delta_d, delta_1, delta_2) = (delta[dom], delta[o1], delta[o2]);
    let (mut next_d, mut next_1, mut next_2) = (next[dom], next[o1], next[o2]);
    let (table_d, table_1, table_2) = (&tables[dom], &tables[o1], &tables[o2]);
    let (mut i_d, mut i_1, mut i_2) = (idx[dom] as isize, idx[o1] as isize, idx[o2] as isize);
    // Offsets into the bricked data; an index off the grid (rounding at the exit can take one
    // step too many on a minor axis, over no length) gives `len` or more, which is skipped.
    let len = table_d[0];
    let offset = |table: &[usize], i: isize| table.get(i.wrapping_add(1) as usize).copied().unwrap_or(len);
    let (mut off_d, mut off_1, mut off_2) = (offset(table_d, i_d), offset(table_1, i_1), offset(table_2, i_2));
    let mut alpha = amin;
    let mut emit = |lin: usize, da: f64| {
        if lin < len {
            visit(lin, da);
        }
    };
    // Inner slabs end on their dominant-axis plane; only the last one ends at the exit. The
    // slab end does not depend on `alpha`, so the loop-carried chains are a few additions.
    macro_rules! minor_crossings {
        ($end:expr) => {
            while next_1 < $end || next_2 < $end {
                if next_1 <= next_2 {
                    let e = next_1.max(alpha);
                    emit(off_d + off_1 + off_2, e - alpha);
                    alpha = e;
                    i_1 += step_1;
                    off_1 = offset(table_1, i_1);
                    next_1 += delta_1;
                } else {
                    let e = next_2.max(alpha);
                    emit(off_d + off_1 + off_2, e - alpha);
                    alpha = e;
                    i_2 += step_2;
                    off_2 = offset(table_2, i_2);
                    next_2 += delta_2;
                }
            }
        };
    }
    for _ in 1..slabs {
        let end = next_d;
        minor_crossings!(end);
        emit(off_d + off_1 + off_2, end - alpha);
        alpha = end;
        i_d += step_d;
        off_d = offset(table_d, i_d);
        next_d += delta_d;
    }
    minor_crossings!(amax);
    emit(off_d + off_1 + off_2, amax - alpha);
}

impl Renderer for Siddon {
    #[inline]
    fn integrate(&self, volume: &Volume<f32>, source: &[f64; 3], target: &[f64; 3], length_mm: f64) -> f32 {
        let bricks = volume.bricks();
        let data = &bricks.data;
        let mut sum = 0.0f64;
        traverse(volume.dims(), &bricks.tables, source, target, self.extent.alpha_max(), |i, da| {
            sum += data[i] as f64 * da
        });
        (sum * length_mm) as f32
    }
}

impl Siddon {
    /// The DRRs of two volumes on one grid (soft tissue and bone, say) in one walk of each ray:
    /// the same images as two [`Renderer::render`] calls, bit for bit, for about the price of one,
    /// since the walk, not the voxel reads, is the cost.
    ///
    /// ```
    /// use rayemb_drr::{Phantom, Renderer, Siddon};
    /// use rayemb_geom::{CArmPose, Camera, Detector};
    /// let mu = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
    /// let bone = mu.map(|v| (v - 0.02).max(0.0));
    /// let camera = Camera::new(Detector::square(16, 300.0, 1020.0)?, CArmPose::ap(850.0, mu.center()).world_to_camera());
    /// let (a, b) = Siddon::default().render_pair(&mu, &bone, &camera)?;
    /// assert_eq!(a, Siddon::default().render(&mu, &camera)?);
    /// assert_eq!(b, Siddon::default().render(&bone, &camera)?);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn render_pair(&self, a: &Volume<f32>, b: &Volume<f32>, camera: &Camera) -> Result<(Image, Image), DrrError> {
        a.check_same_grid(b)?;
        let frame = RayFrame::new(a, camera)?;
        let (h, w) = (camera.detector().height(), camera.detector().width());
        let (ba, bb) = (a.bricks(), b.bricks());
        let (da, db) = (&ba.data, &bb.data);
        let alpha_max = self.extent.alpha_max();
        // Rows are the rayon tasks; the pixels of a row are interleaved (a, b) while rendering.
        let mut both = vec![0f32; 2 * h * w];
        both.par_chunks_mut(2 * w).enumerate().for_each(|(r, row)| {
            for c in 0..w {
                let (target, len) = frame.pixel_target(camera, r * w + c);
                let (mut sa, mut sb) = (0.0f64, 0.0f64);
                traverse(a.dims(), &ba.tables, &frame.source, &target, alpha_max, |i, d| {
                    sa += da[i] as f64 * d;
                    sb += db[i] as f64 * d;
                });
                row[2 * c] = (sa * len) as f32;
                row[2 * c + 1] = (sb * len) as f32;
            }
        });
        let first = both.iter().step_by(2).copied().collect();
        let second = both.iter().skip(1).step_by(2).copied().collect();
        Ok((Image::new(h, w, first)?, Image::new(h, w, second)?))
    }

    /// How many voxel segments a render of `camera` walks, summed over all rays: the work a
    /// DRR costs, for throughput figures (voxels visited per second).
    ///
    /// ```
    /// use rayemb_drr::{Phantom, Siddon};
    /// use rayemb_geom::{CArmPose, Camera, Detector};
    /// let volume = Phantom::builder().dims([32, 32, 32]).build()?.attenuation()?;
    /// let camera = Camera::new(Detector::square(8, 300.0, 1020.0)?,
    ///                          CArmPose::ap(850.0, volume.center()).world_to_camera());
    /// let n = Siddon::default().voxels_visited(&volume, &camera)?;
    /// assert!(n > 64 * 32 / 2);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn voxels_visited(&self, volume: &Volume<f32>, camera: &Camera) -> Result<u64, DrrError> {
        let frame = RayFrame::new(volume, camera)?;
        let n = camera.detector().num_pixels();
        let tables = &volume.bricks().tables;
        Ok((0..n)
            .into_par_iter()
            .map(|p| {
                let (t, _) = frame.pixel_target(camera, p);
                let mut count = 0u64;
                traverse(volume.dims(), tables, &frame.source, &t, self.extent.alpha_max(), |_, da| {
                    count += u64::from(da > 0.0)
                });
                count
            })
            .sum())
    }

    /// One DRR channel per group of labels, as DiffDRR's `mask_to_channels`: channel `c` sums the
    /// voxels whose label is in `groups[c]` (each voxel by its nearest label, so the channels of
    /// all labels add up to the plain DRR). `labels` must be on `volume`'s grid.
    ///
    /// ```
    /// use rayemb_drr::{Phantom, Renderer, Siddon};
    /// use rayemb_geom::{CArmPose, Camera, Detector};
    /// let phantom = Phantom::builder().dims([32, 32, 32]).build()?;
    /// let volume = phantom.attenuation()?;
    /// let camera = Camera::new(Detector::square(16, 300.0, 1020.0)?,
    ///                          CArmPose::ap(850.0, volume.center()).world_to_camera());
    /// let bones = phantom.bone_labels();
    /// let channels = Siddon::default().render_channels(&volume, phantom.labels(), &camera, &[bones])?;
    /// let all = Siddon::default().render(&volume, &camera)?;
    /// assert!(channels[0].max() > 0.0 && channels[0].max() <= all.max());
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn render_channels(
        &self,
        volume: &Volume<f32>,
        labels: &LabelMap,
        camera: &Camera,
        groups: &[Vec<u16>],
    ) -> Result<Vec<Image>, DrrError> {
        volume.check_same_grid(labels)?;
        if groups.is_empty() {
            return Err(DrrError::InvalidParameter { what: "label groups", reason: "no channel requested".into() });
        }
        if groups.len() >= u16::MAX as usize {
            return Err(DrrError::InvalidParameter { what: "label groups", reason: "too many channels".into() });
        }
        // Label -> channel + 1 (0: in no channel).
        let mut lut = vec![0u16; 65536];
        for (c, g) in groups.iter().enumerate() {
            for l in g {
                lut[*l as usize] = c as u16 + 1;
            }
        }
        let frame = RayFrame::new(volume, camera)?;
        let (h, w) = (camera.detector().height(), camera.detector().width());
        let nc = groups.len();
        let (bricks, label_bricks) = (volume.bricks(), labels.bricks());
        let (data, lab) = (&bricks.data, &label_bricks.data);
        // Pixel-major while rendering so that each row is one independent chunk.
        let mut interleaved = vec![0f32; h * w * nc];
        interleaved.par_chunks_mut(w * nc).enumerate().for_each(|(r, row)| {
            let mut acc = vec![0f64; nc + 1];
            for c in 0..w {
                acc.iter_mut().for_each(|a| *a = 0.0);
                let (t, len) = frame.pixel_target(camera, r * w + c);
                traverse(volume.dims(), &bricks.tables, &frame.source, &t, self.extent.alpha_max(), |i, da| {
                    acc[lut[lab[i] as usize] as usize] += data[i] as f64 * da;
                });
                for k in 0..nc {
                    row[c * nc + k] = (acc[k + 1] * len) as f32;
                }
            }
        });
        (0..nc).map(|k| Ok(Image::new(h, w, interleaved.iter().skip(k).step_by(nc).copied().collect())?)).collect()
    }
}

impl Siddon {
    /// Per-material DRRs of a CT decomposed into materials, in one walk of each ray: voxel `i`
    /// adds `base[i] × length` to channel `labels[i]` (its base material, `0..base_channels`)
    /// and `mixed[i] × length` to the last channel (a material mixed into any voxel, such as
    /// bone into soft tissue). With densities in g/cm³ each channel is a material's areal
    /// density along the ray (g/cm³ × mm), what a polychromatic projection needs. Returns
    /// `base_channels + 1` images; labels at or above `base_channels` are an error.
    ///
    /// ```
    /// use rayemb_drr::{Renderer, Siddon, Volume};
    /// use rayemb_drr::nalgebra::Matrix4;
    /// use rayemb_geom::{CArmPose, Camera, Detector};
    /// let dims = [8, 8, 8];
    /// let labels = Volume::new(dims, (0..512).map(|i| (i % 2) as u16).collect(), Matrix4::identity())?;
    /// let base = Volume::filled(dims, 1.0f32, Matrix4::identity())?;
    /// let bone = Volume::filled(dims, 0.5f32, Matrix4::identity())?;
    /// let camera = Camera::new(Detector::square(4, 40.0, 1020.0)?, CArmPose::ap(500.0, base.center()).world_to_camera());
    /// let ch = Siddon::default().render_materials(&labels, &base, &bone, 2, &camera)?;
    /// let all = Siddon::default().render(&base, &camera)?;
    /// let sum = ch[0].get(2, 2) + ch[1].get(2, 2);
    /// assert!((sum - all.get(2, 2)).abs() < 1e-4 && (ch[2].get(2, 2) - 0.5 * all.get(2, 2)).abs() < 1e-4);
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn render_materials(
        &self,
        labels: &LabelMap,
        base: &Volume<f32>,
        mixed: &Volume<f32>,
        base_channels: usize,
        camera: &Camera,
    ) -> Result<Vec<Image>, DrrError> {
        base.check_same_grid(labels)?;
        base.check_same_grid(mixed)?;
        if base_channels == 0 || base_channels >= u16::MAX as usize {
            return Err(DrrError::InvalidParameter {
                what: "material channels",
                reason: format!("{base_channels} base channels (1 to 65534)"),
            });
        }
        if let Some(l) = labels.data().iter().find(|l| **l as usize >= base_channels) {
            return Err(DrrError::InvalidParameter {
                what: "material labels",
                reason: format!("label {l} with {base_channels} base channels"),
            });
        }
        let frame = RayFrame::new(base, camera)?;
        let (h, w) = (camera.detector().height(), camera.detector().width());
        let nc = base_channels + 1;
        let (bb, lb, mb) = (base.bricks(), labels.bricks(), mixed.bricks());
        let (data, lab, mix) = (&bb.data, &lb.data, &mb.data);
        let alpha_max = self.extent.alpha_max();
        let mut interleaved = vec![0f32; h * w * nc];
        interleaved.par_chunks_mut(w * nc).enumerate().for_each(|(r, row)| {
            let mut acc = vec![0f64; nc];
            for c in 0..w {
                acc.iter_mut().for_each(|a| *a = 0.0);
                let (t, len) = frame.pixel_target(camera, r * w + c);
                traverse(base.dims(), &bb.tables, &frame.source, &t, alpha_max, |i, da| {
                    acc[lab[i] as usize] += data[i] as f64 * da;
                    acc[nc - 1] += mix[i] as f64 * da;
                });
                for k in 0..nc {
                    row[c * nc + k] = (acc[k] * len) as f32;
                }
            }
        });
        (0..nc).map(|k| Ok(Image::new(h, w, interleaved.iter().skip(k).step_by(nc).copied().collect())?)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix4;
    use proptest::prelude::*;

    /// Reference: DiffDRR's method, every plane crossing sorted, the voxel at each midpoint.
    fn sorted_planes(dims: [usize; 3], data: &[f32], s: &[f64; 3], t: &[f64; 3]) -> f64 {
        let d = [t[0] - s[0], t[1] - s[1], t[2] - s[2]];
        let mut alphas = vec![];
        for a in 0..3 {
            if d[a].abs() > 1e-12 {
                for k in 0..=dims[a] {
                    alphas.push((k as f64 - 0.5 - s[a]) / d[a]);
                }
            }
        }
        alphas.retain(|a| (0.0..=1.0).contains(a));
        alphas.push(0.0);
        alphas.push(1.0);
        alphas.sort_by(f64::total_cmp);
        let mut sum = 0.0;
        for w in alphas.windows(2) {
            let m = 0.5 * (w[0] + w[1]);
            let p = [s[0] + m * d[0], s[1] + m * d[1], s[2] + m * d[2]];
            let i = [p[0].round(), p[1].round(), p[2].round()];
            if (0..3).all(|a| i[a] >= 0.0 && i[a] < dims[a] as f64) {
                let idx = i[0] as usize + dims[0] * (i[1] as usize + dims[1] * i[2] as usize);
                sum += data[idx] as f64 * (w[1] - w[0]);
            }
        }
        sum
    }

    fn random_volume(dims: [usize; 3], seed: u64) -> Volume<f32> {
        let mut x = seed;
        let data = (0..dims[0] * dims[1] * dims[2])
            .map(|_| {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (x >> 40) as f32 / (1u64 << 24) as f32
            })
            .collect();
        Volume::new(dims, data, Matrix4::identity()).unwrap()
    }

    proptest! {
        #[test]
        fn matches_sorted_plane_siddon(seed in 0u64..1000,
                                       s in prop::array::uniform3(-30.0..30.0f64),
                                       t in prop::array::uniform3(-30.0..30.0f64)) {
            let v = random_volume([7, 5, 9], seed);
            let ours = Siddon::default().with_extent(RayExtent::SourceToDetector).integrate(&v, &s, &t, 1.0) as f64;
            let reference = sorted_planes(v.dims(), v.data(), &s, &t);
            prop_assert!((ours - reference).abs() < 1e-5 * (1.0 + reference.abs()), "{} vs {}", ours, reference);
        }

        #[test]
        fn uniform_volume_gives_chord_length(s in prop::array::uniform3(-40.0..40.0f64),
                                             t in prop::array::uniform3(-40.0..40.0f64)) {
            // A uniform box [-0.5, 7.5] x [-0.5, 4.5] x [-0.5, 8.5]: the integral is the chord length.
            let v = Volume::filled([8, 5, 9], 1.0f32, Matrix4::identity()).unwrap();
            let len = ((t[0] - s[0]).powi(2) + (t[1] - s[1]).powi(2) + (t[2] - s[2]).powi(2)).sqrt();
            let ours = Siddon::default().with_extent(RayExtent::SourceToDetector).integrate(&v, &s, &t, len) as f64;
            let (lo, hi) = ([-0.5, -0.5, -0.5], [7.5, 4.5, 8.5]);
            let (mut a0, mut a1) = (0.0f64, 1.0f64);
            let mut miss = false;
            for a in 0..3 {
                let d = t[a] - s[a];
                if d.abs() < 1e-12 { if s[a] < lo[a] || s[a] >= hi[a] { miss = true; } continue; }
                let (p, q) = ((lo[a] - s[a]) / d, (hi[a] - s[a]) / d);
                a0 = a0.max(p.min(q));
                a1 = a1.min(p.max(q));
            }
            let chord = if miss || a1 <= a0 { 0.0 } else { (a1 - a0) * len };
            prop_assert!((ours - chord).abs() < 1e-4 * (1.0 + chord), "{} vs {}", ours, chord);
        }
    }

    #[test]
    fn axis_aligned_rays_on_voxel_faces() {
        // A ray exactly on the plane between two voxel columns still sees a full column.
        let v = Volume::filled([4, 4, 4], 1.0f32, Matrix4::identity()).unwrap();
        let line = Siddon::default().integrate(&v, &[1.5, -10.0, 1.5], &[1.5, 10.0, 1.5], 20.0);
        assert!((line - 4.0).abs() < 1e-5, "{line}");
        let miss = Siddon::default().integrate(&v, &[5.0, -10.0, 1.0], &[5.0, 10.0, 1.0], 20.0);
        assert_eq!(miss, 0.0);
        // Degenerate rays: no direction, or NaN.
        assert_eq!(Siddon::default().integrate(&v, &[1.0, 1.0, 1.0], &[1.0, 1.0, 1.0], 0.0), 0.0);
        assert_eq!(Siddon::default().integrate(&v, &[1.0, 1.0, 1.0], &[f64::NAN, 1.0, 1.0], 1.0), 0.0);
        // Backwards along every axis.
        let back = Siddon::default().integrate(&v, &[10.0, 10.0, 10.0], &[-10.0, -10.0, -10.0], 20.0 * 3f64.sqrt());
        assert!((back - 4.0 * 3f32.sqrt()).abs() < 1e-4, "{back}");
    }

    #[test]
    fn rays_run_past_a_detector_inside_the_box_unless_told_not_to() {
        // Target in the middle of the 4-voxel column: the half-line sees all 4 voxels.
        let v = Volume::filled([4, 4, 4], 1.0f32, Matrix4::identity()).unwrap();
        let half = Siddon::default().integrate(&v, &[1.0, -10.0, 1.0], &[1.0, 1.5, 1.0], 11.5);
        assert!((half - 4.0).abs() < 1e-5, "{half}");
        let clipped = Siddon::default().with_extent(RayExtent::SourceToDetector).integrate(
            &v,
            &[1.0, -10.0, 1.0],
            &[1.0, 1.5, 1.0],
            11.5,
        );
        assert!((clipped - 2.0).abs() < 1e-5, "{clipped}");
    }
}
