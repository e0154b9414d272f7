//! Trilinear ray marching: the volume interpolated between voxel centres and integrated with the
//! midpoint rule at a fixed step. Smooth in the pose, which gradient-based refinement needs.

use serde::{Deserialize, Serialize};

use crate::error::DrrError;
use crate::render::{RayExtent, Renderer};
use crate::volume::Volume;

/// Trilinear ray marching with steps of at most `step_mm`.
///
/// Inside the volume's box (voxel faces at `-0.5` and `n - 0.5`) the volume is trilinear between
/// voxel centres and constant from the outermost centres to the faces; outside it is zero. The
/// part of each ray inside the box is split into `ceil(length / step_mm)` equal steps, sampled at
/// their midpoints. On a uniform volume this equals Siddon exactly.
///
/// ```
/// use rayemb_drr::{Renderer, Trilinear, Volume};
/// use rayemb_drr::nalgebra::Matrix4;
/// let v = Volume::filled([10, 10, 10], 2.0f32, Matrix4::identity())?;
/// let line = Trilinear::default().integrate(&v, &[-20.0, 4.2, 4.7], &[30.0, 4.2, 4.7], 50.0);
/// assert!((line - 20.0).abs() < 1e-4);
/// # Ok::<(), rayemb_drr::DrrError>(())
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Trilinear {
    step_mm: f64,
    extent: RayExtent,
}

impl Default for Trilinear {
    /// 1 mm steps.
    fn default() -> Self {
        Self { step_mm: 1.0, extent: RayExtent::default() }
    }
}

impl Trilinear {
    /// Sets the largest step along the ray (mm, finite and > 0).
    ///
    /// ```
    /// use rayemb_drr::Trilinear;
    /// assert!(Trilinear::default().with_step_mm(0.0).is_err());
    /// assert_eq!(Trilinear::default().with_step_mm(0.5)?.step_mm(), 0.5);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn with_step_mm(mut self, step_mm: f64) -> Result<Self, DrrError> {
        if !step_mm.is_finite() || step_mm <= 0.0 {
            return Err(DrrError::InvalidParameter { what: "trilinear step", reason: format!("{step_mm} mm") });
        }
        self.step_mm = step_mm;
        Ok(self)
    }

    /// Sets how far rays run (see [`RayExtent`]).
    ///
    /// ```
    /// use rayemb_drr::{RayExtent, Trilinear};
    /// let t = Trilinear::default().with_extent(RayExtent::SourceToDetector);
    /// assert_eq!(t.extent(), RayExtent::SourceToDetector);
    /// ```
    pub fn with_extent(mut self, extent: RayExtent) -> Self {
        self.extent = extent;
        self
    }

    /// How far rays run.
    ///
    /// ```
    /// assert_eq!(rayemb_drr::Trilinear::default().extent(), rayemb_drr::RayExtent::BeyondDetector);
    /// ```
    pub fn extent(&self) -> RayExtent {
        self.extent
    }

    /// The step (mm).
    ///
    /// ```
    /// assert_eq!(rayemb_drr::Trilinear::default().step_mm(), 1.0);
    /// ```
    pub fn step_mm(&self) -> f64 {
        self.step_mm
    }
}

/// The part `[amin, amax]` of the ray `source + α d`, `0 <= α <= alpha_max`, inside the box
/// `[-0.5, n - 0.5]^3`.
#[inline(always)]
pub(crate) fn clip_to_box(dims: [usize; 3], s: &[f64; 3], d: &[f64; 3], alpha_max: f64) -> Option<(f64, f64)> {
    if s.iter().chain(d).any(|v| !v.is_finite()) || d.iter().all(|v| v.abs() <= 1e-12) {
        return None;
    }
    let (mut amin, mut amax) = (0.0f64, alpha_max);
    for a in 0..3 {
        let (lo, hi) = (-0.5, dims[a] as f64 - 0.5);
        if d[a].abs() > 1e-12 {
            let a0 = (lo - s[a]) / d[a];
            let a1 = (hi - s[a]) / d[a];
            amin = amin.max(a0.min(a1));
            amax = amax.min(a0.max(a1));
        } else if s[a] < lo || s[a] >= hi {
            return None;
        }
    }
    (amin < amax).then_some((amin, amax))
}

/// Trilinear interpolation at continuous voxel coordinates `p`, clamped to the outermost voxel
/// centres.
#[inline(always)]
pub(crate) fn sample(data: &[f32], dims: [usize; 3], p: &[f64; 3]) -> f32 {
    let mut base = [0usize; 3];
    let mut frac = [0f32; 3];
    for a in 0..3 {
        let x = p[a].clamp(0.0, (dims[a] - 1) as f64);
        // `x >= 0`, so truncation is the floor (and, unlike `f64::floor` on baseline x86-64, it
        // is one instruction rather than a libm call).
        let i = (x as usize).min(dims[a].saturating_sub(2));
        base[a] = i;
        frac[a] = (x - i as f64) as f32;
    }
    let sx = usize::from(dims[0] > 1);
    let sy = dims[0] * usize::from(dims[1] > 1);
    let sz = dims[0] * dims[1] * usize::from(dims[2] > 1);
    let b = base[0] + dims[0] * (base[1] + dims[1] * base[2]);
    let (fx, fy, fz) = (frac[0], frac[1], frac[2]);
    let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
    let c00 = lerp(data[b], data[b + sx], fx);
    let c10 = lerp(data[b + sy], data[b + sy + sx], fx);
    let c01 = lerp(data[b + sz], data[b + sz + sx], fx);
    let c11 = lerp(data[b + sz + sy], data[b + sz + sy + sx], fx);
    lerp(lerp(c00, c10, fy), lerp(c01, c11, fy), fz)
}

impl Renderer for Trilinear {
    fn integrate(&self, volume: &Volume<f32>, source: &[f64; 3], target: &[f64; 3], length_mm: f64) -> f32 {
        let dims = volume.dims();
        let d = [target[0] - source[0], target[1] - source[1], target[2] - source[2]];
        let Some((amin, amax)) = clip_to_box(dims, source, &d, self.extent.alpha_max()) else {
            return 0.0;
        };
        let inside_mm = (amax - amin) * length_mm;
        let n = (inside_mm / self.step_mm).ceil().max(1.0);
        let da = (amax - amin) / n;
        let data = volume.data();
        let mut p = [
            source[0] + (amin + 0.5 * da) * d[0],
            source[1] + (amin + 0.5 * da) * d[1],
            source[2] + (amin + 0.5 * da) * d[2],
        ];
        let dp = [da * d[0], da * d[1], da * d[2]];
        let mut sum = 0.0f64;
        for _ in 0..n as usize {
            sum += sample(data, dims, &p) as f64;
            p[0] += dp[0];
            p[1] += dp[1];
            p[2] += dp[2];
        }
        (sum * da * length_mm) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::siddon::Siddon;
    use nalgebra::Matrix4;

    #[test]
    fn interpolates_linearly_between_centres() {
        // Values equal to the x index: the interpolant is x itself (clamped at the ends).
        let data: Vec<f32> = (0..4 * 2 * 2).map(|i| (i % 4) as f32).collect();
        let v = Volume::new([4, 2, 2], data, Matrix4::identity()).unwrap();
        assert!((sample(v.data(), v.dims(), &[1.25, 0.3, 0.9]) - 1.25).abs() < 1e-6);
        assert_eq!(sample(v.data(), v.dims(), &[-0.4, 0.0, 0.0]), 0.0);
        assert_eq!(sample(v.data(), v.dims(), &[3.4, 1.0, 1.0]), 3.0);
    }

    #[test]
    fn converges_to_the_exact_integral_of_a_linear_field() {
        // Along x through a field equal to x, clamped to [0, 3] beyond the outer centres:
        // ∫_{-0.5}^{0} 0 + ∫_0^3 x + ∫_3^{3.5} 3 = 4.5 + 1.5 = 6.0.
        let data: Vec<f32> = (0..4 * 2 * 2).map(|i| (i % 4) as f32).collect();
        let v = Volume::new([4, 2, 2], data, Matrix4::identity()).unwrap();
        let fine = Trilinear::default().with_step_mm(0.01).unwrap();
        let line = fine.integrate(&v, &[-10.0, 0.5, 0.5], &[10.0, 0.5, 0.5], 20.0);
        assert!((line - 6.0).abs() < 1e-3, "{line}");
        // Siddon's piecewise-constant integral of the same voxels: 0 + 1 + 2 + 3 = 6.
        let exact = Siddon::default().integrate(&v, &[-10.0, 0.5, 0.5], &[10.0, 0.5, 0.5], 20.0);
        assert!((exact - 6.0).abs() < 1e-5);
    }

    #[test]
    fn single_voxel_dimensions_work() {
        let v = Volume::filled([1, 1, 5], 1.0f32, Matrix4::identity()).unwrap();
        let line = Trilinear::default().integrate(&v, &[0.0, 0.0, -10.0], &[0.0, 0.0, 10.0], 20.0);
        assert!((line - 5.0).abs() < 1e-4, "{line}");
    }
}
