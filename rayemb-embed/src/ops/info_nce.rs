//! The subspace InfoNCE fused into one op: on one query's pixel embeddings ([`SubspaceInfoNce`])
//! and, for a whole step's queries, on the encoder's raw cells upsampled inside the op
//! ([`RawSubspaceInfoNce`]); with the branch-free `exp` that lets the softmax over every pixel
//! vectorise.

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::taps::{PixelTaps, pixel_taps};
use super::{Kernel, gemm, slice, tally, values};

/// The subspace InfoNCE of one query (Eqs. 6 and 8) fused into one op: for points `i` with
/// orthonormal bases `U_i` (`N x T x D`) and the query's pixel embeddings `e_x` (`P x D`),
/// `loss_i = logsumexp_x(s_ix / τ) - s_i,target / τ` with `s_ix = |U_iᵀ e_x| / |e_x|`.
///
/// Composed from candle's ops this is a dozen `N x P` tensors (each a pass over memory forward,
/// two backward, plus a zero-fill and an add per node); fused it is one GEMM and one pass
/// forward, three GEMMs and two passes backward, which recompute the scores rather than keep
/// them.
pub(crate) struct SubspaceInfoNce {
    pub(crate) targets: Vec<u32>,
    pub(crate) temperature: f32,
}

/// `1 / |e_x|` with the same small constant as the unfused similarity.
fn inverse_norms(e: &[f32], d: usize) -> Vec<f32> {
    e.chunks(d).map(|x| 1.0 / (x.iter().map(|v| v * v).sum::<f32>() + 1e-12).sqrt()).collect()
}

impl SubspaceInfoNce {
    /// `G = U Eᵀ` (`N·T x P`), then per point the scores (overwriting its first template row of a
    /// separate `N x P` buffer) and the log-sum-exp of the logits.
    fn scores(
        &self,
        u: &[f32],
        e: &[f32],
        (n, t, d, p): (usize, usize, usize, usize),
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
        let mut g = vec![0f32; n * t * p];
        gemm(&mut g, u, false, e, true, n * t, d, p);
        let inv = inverse_norms(e, d);
        let mut s = vec![0f32; n * p];
        let inv_tau = 1.0 / self.temperature;
        let lse: Vec<f32> = s
            .par_chunks_mut(p)
            .enumerate()
            .map(|(i, si)| {
                let gi = &g[i * t * p..(i + 1) * t * p];
                let mut max = f32::NEG_INFINITY;
                for (x, sx) in si.iter_mut().enumerate() {
                    let mut proj = 0f32;
                    for k in 0..t {
                        let v = gi[k * p + x];
                        proj += v * v;
                    }
                    *sx = (proj + 1e-12).sqrt() * inv[x];
                    max = max.max(*sx * inv_tau);
                }
                max + exp_sum(si, inv_tau, max).ln() as f32
            })
            .collect();
        (g, s, inv, lse)
    }
}

impl CustomOp2 for SubspaceInfoNce {
    fn name(&self) -> &'static str {
        "subspace_info_nce"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, t, d) = l1.shape().dims3()?;
        let (p, d2) = l2.shape().dims2()?;
        if d != d2 || self.targets.len() != n || self.targets.iter().any(|x| *x as usize >= p) {
            return Err(candle_core::Error::Msg("subspace_info_nce: mismatched shapes or targets".into()));
        }
        let (_, s, _, lse) = self.scores(slice(s1, l1)?, slice(s2, l2)?, (n, t, d, p));
        let inv_tau = 1.0 / self.temperature;
        let out: Vec<f32> = (0..n).map(|i| lse[i] - s[i * p + self.targets[i] as usize] * inv_tau).collect();
        Ok((CpuStorage::F32(out), Shape::from(n)))
    }

    fn bwd(
        &self,
        basis: &Tensor,
        pixels: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (n, t, d) = basis.dims3()?;
        let p = pixels.dim(0)?;
        let (u, e, go) = (values(basis)?, values(pixels)?, values(grad)?);
        let (mut g, mut s, inv, lse) = self.scores(&u, &e, (n, t, d, p));
        let inv_tau = 1.0 / self.temperature;
        // a_ix = dloss_i/ds_ix; then g becomes B = a g / (r |e|) (the gradient wrt G) and s
        // becomes a s / |e|² (for the gradient through |e|).
        g.par_chunks_mut(t * p).zip(s.par_chunks_mut(p)).enumerate().for_each(|(i, (gi, si))| {
            let target = self.targets[i] as usize;
            for x in 0..p {
                let soft = fast_exp(si[x] * inv_tau - lse[i]);
                let a = go[i] * (soft - f32::from(u8::from(x == target))) * inv_tau;
                // r = s |e|, so a / (r |e|) = a / (s |e|²).
                let r = si[x] / inv[x];
                let scale = a * inv[x] / r.max(1e-30);
                for k in 0..t {
                    gi[k * p + x] *= scale;
                }
                si[x] = a * si[x] * inv[x] * inv[x];
            }
        });
        let mut du = vec![0f32; n * t * d];
        gemm(&mut du, &g, false, &e, false, n * t, p, d);
        let mut de = vec![0f32; p * d];
        gemm(&mut de, &g, true, &u, false, p, n * t, d);
        de.par_chunks_mut(d).enumerate().for_each(|(x, dex)| {
            let c: f32 = (0..n).map(|i| s[i * p + x]).sum();
            for (o, ev) in dex.iter_mut().zip(&e[x * d..(x + 1) * d]) {
                *o -= c * ev;
            }
        });
        let dev = basis.device();
        Ok((Some(Tensor::from_vec(du, (n, t, d), dev)?), Some(Tensor::from_vec(de, (p, d), dev)?)))
    }
}

/// [`SubspaceInfoNce`] of a step's queries at once, on the encoder's raw `B x h x w x D` cells
/// instead of pixel embeddings: point `i` is scored against the pixels of image `slots[i]` of
/// the batch, upsampled bilinearly inside the op. The values are those of
/// `subspace_info_nce(basis_i, upsample_to_pixels(raw[slots[i]]))`.
///
/// One graph node for a step's whole loss: selecting each query's cells with `narrow` costs, in
/// backward, a zero-filled gradient of the whole batch per query. Per query the product
/// `U Eᵀ` is one GEMM at pixel resolution (faster than gathering four cells per pixel per
/// template row), and the backward, which recomputes the scores rather than keep them, is two
/// more and the adjoint of the upsampling.
pub(crate) struct RawSubspaceInfoNce {
    /// Per point, the batch image of its query.
    pub(crate) slots: Vec<u32>,
    /// Per point, the pixel (row-major index) of its true projection.
    pub(crate) targets: Vec<u32>,
    pub(crate) temperature: f32,
    /// `(H, W)`, the pixel grid.
    pub(crate) pixels: (usize, usize),
}

/// One image's pixel embeddings `E` (`P x D`, interpolated from its cells `raw`, `h·w x D`) and
/// `1 / |e(x)|` per pixel, with the same small constant as the unfused similarity.
fn upsample_cells(raw: &[f32], taps: &[PixelTaps], d: usize) -> (Vec<f32>, Vec<f32>) {
    const BLOCK: usize = 512;
    let mut e = vec![0f32; taps.len() * d];
    let mut inv = vec![0f32; taps.len()];
    e.par_chunks_mut(BLOCK * d).zip(inv.par_chunks_mut(BLOCK)).enumerate().for_each(|(blk, (eb, ib))| {
        interpolate_pixels(raw, &taps[blk * BLOCK..], d, eb, ib);
    });
    (e, inv)
}

multiversion! {
/// [`upsample_cells`] for the pixels of `eb` (`ib.len()` of them, from `taps[0]` on).
fn interpolate_pixels(raw: &[f32], taps: &[PixelTaps], d: usize, eb: &mut [f32], ib: &mut [f32]) {
    for ((ex, ix), (c, wt)) in eb.chunks_mut(d).zip(ib.iter_mut()).zip(taps) {
        let r = [&raw[c[0] * d..][..d], &raw[c[1] * d..][..d], &raw[c[2] * d..][..d], &raw[c[3] * d..][..d]];
        for k in 0..d {
            ex[k] = wt[0] * r[0][k] + wt[1] * r[1][k] + wt[2] * r[2][k] + wt[3] * r[3][k];
        }
        let mut acc = [0f32; 8];
        let mut chunks = ex.chunks_exact(8);
        for c in &mut chunks {
            for (a, v) in acc.iter_mut().zip(c) {
                *a += v * v;
            }
        }
        let n2 = acc.iter().sum::<f32>() + chunks.remainder().iter().map(|v| v * v).sum::<f32>();
        *ix = 1.0 / (n2 + 1e-12).sqrt();
    }
}
}

/// The adjoint of [`upsample_cells`]' interpolation: adds each pixel's gradient `de` to its
/// cells in `draw`.
fn spread_to_cells(de: &[f32], taps: &[PixelTaps], d: usize, draw: &mut [f32]) {
    for ((c, wt), g) in taps.iter().zip(de.chunks(d)) {
        for j in 0..4 {
            let dst = &mut draw[c[j] * d..][..d];
            for (o, v) in dst.iter_mut().zip(g) {
                *o += wt[j] * v;
            }
        }
    }
}

multiversion! {
/// One point's scores `s_x = |U_iᵀ e(x)| / |e(x)|` from its rows of `G = U Eᵀ` (`T x P`) into `s`,
/// and their log-sum-exp at `1 / τ`. In blocks of 16 pixels, all `T` rows at once, so that one
/// pass over `s` vectorises.
fn point_scores(gi: &[f32], inv: &[f32], inv_tau: f32, s: &mut [f32]) -> f32 {
    const L: usize = 16;
    let p = s.len();
    let t = gi.len() / p;
    let mut maxv = [f32::NEG_INFINITY; L];
    let full = p / L * L;
    for x0 in (0..full).step_by(L) {
        let mut acc = [1e-12f32; L];
        for k in 0..t {
            let row = &gi[k * p + x0..k * p + x0 + L];
            for j in 0..L {
                acc[j] += row[j] * row[j];
            }
        }
        let (iv, out) = (&inv[x0..x0 + L], &mut s[x0..x0 + L]);
        for j in 0..L {
            out[j] = acc[j].sqrt() * iv[j];
            maxv[j] = if out[j] > maxv[j] { out[j] } else { maxv[j] };
        }
    }
    let mut max = maxv.iter().fold(f32::NEG_INFINITY, |m, v| m.max(*v));
    for x in full..p {
        let proj: f32 = (0..t).map(|k| gi[k * p + x] * gi[k * p + x]).sum();
        s[x] = (proj + 1e-12).sqrt() * inv[x];
        max = max.max(s[x]);
    }
    let max = max * inv_tau;
    max + exp_sum(s, inv_tau, max).ln() as f32
}
}

multiversion! {
/// One point's backward: with `gi` its rows of `G = U Eᵀ`, `a_x = dloss/ds_x` (softmax part
/// minus the target's one, times the output gradient `go_tau` / τ), `gi` becomes the gradient wrt
/// `G`, `a g / (|U_iᵀ e| |e|)`, and `ci` holds `a s / |e|²`, `e(x)`'s coefficient in the gradient
/// through `1 / |e(x)|`; `s` is scratch. Whole-row passes, so that they vectorise.
fn point_gradient(gi: &mut [f32], ci: &mut [f32], s: &mut [f32], inv: &[f32], inv_tau: f32, go_tau: f32, target: usize) {
    let p = s.len();
    let lse = point_scores(gi, inv, inv_tau, s);
    let s_target = s[target];
    // |U_iᵀ e| = s |e| = s / inv.
    for ((sx, cx), ix) in s.iter_mut().zip(ci.iter_mut()).zip(inv) {
        let a = go_tau * fast_exp(*sx * inv_tau - lse);
        let i2 = ix * ix;
        *cx = a * *sx * i2;
        *sx = a * i2 / sx.max(1e-30);
    }
    let i2 = inv[target] * inv[target];
    ci[target] -= go_tau * s_target * i2;
    s[target] -= go_tau * i2 / s_target.max(1e-30);
    for row in gi.chunks_exact_mut(p) {
        row.iter_mut().zip(s.iter()).for_each(|(g, scale)| *g *= scale);
    }
}
}

/// The points of each query: `(slot, point indices)`, in order of first appearance.
fn points_by_slot(slots: &[u32]) -> Vec<(usize, Vec<usize>)> {
    let mut groups: Vec<(usize, Vec<usize>)> = Vec::new();
    for (i, s) in slots.iter().enumerate() {
        match groups.iter_mut().find(|g| g.0 == *s as usize) {
            Some(g) => g.1.push(i),
            None => groups.push((*s as usize, vec![i])),
        }
    }
    groups
}

/// The rows of `u` (`N x T·D`) of the points `idx`, side by side.
fn gather_points(u: &[f32], idx: &[usize], row: usize) -> Vec<f32> {
    idx.iter().flat_map(|i| u[i * row..(i + 1) * row].iter().copied()).collect()
}

impl RawSubspaceInfoNce {
    fn dims(&self, l1: &Layout, l2: &Layout) -> Result<(usize, usize, usize, usize, usize, usize)> {
        let (n, t, d) = l1.shape().dims3()?;
        let (b, h, w, d2) = l2.shape().dims4()?;
        let p = self.pixels.0 * self.pixels.1;
        let bad_target = self.targets.iter().any(|x| *x as usize >= p);
        let bad_slot = self.slots.iter().any(|x| *x as usize >= b);
        if d != d2 || self.targets.len() != n || self.slots.len() != n || bad_target || bad_slot || h * w * t * d == 0 {
            return Err(candle_core::Error::Msg("raw_subspace_info_nce: mismatched shapes, slots or targets".into()));
        }
        Ok((n, t, d, b, h, w))
    }
}

/// `Σ exp(scale · s - shift)` in lanes of 16 that the compiler vectorises.
#[inline(always)]
fn exp_sum(s: &[f32], scale: f32, shift: f32) -> f64 {
    let mut acc = [0f32; 16];
    let mut chunks = s.chunks_exact(16);
    for c in &mut chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            *a += fast_exp(v * scale - shift);
        }
    }
    let tail: f64 = chunks.remainder().iter().map(|v| f64::from(fast_exp(v * scale - shift))).sum();
    acc.iter().map(|a| f64::from(*a)).sum::<f64>() + tail
}

/// `exp(x)` to below 5e-7 relative error (tested), branch-free so that loops over it vectorise: the
/// softmax over all pixels takes hundreds of thousands per point and glibc's scalar `expf` took
/// most of the loss's time. Exactly 0 below -87 (where f32 would go subnormal).
#[inline(always)]
fn fast_exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Round to nearest by the 1.5·2²³ trick: `f32::floor` is a libm call on the baseline x86-64
    // target (no SSE4.1), which stops the loop from vectorising.
    const ROUND: f32 = 12_582_912.0;
    let xc = x.clamp(-87.0, 88.0);
    let n = (xc * LOG2E + ROUND) - ROUND;
    let r = xc - n * LN2_HI - n * LN2_LO;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
    if x < -87.0 { 0.0 } else { p * scale }
}

impl CustomOp2 for RawSubspaceInfoNce {
    fn name(&self) -> &'static str {
        "raw_subspace_info_nce"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let t0 = std::time::Instant::now();
        let (n, t, d, _, h, w) = self.dims(l1, l2)?;
        let (u, raw) = (slice(s1, l1)?, slice(s2, l2)?);
        let (hw, p) = (h * w, self.pixels.0 * self.pixels.1);
        let taps = pixel_taps(self.pixels, (h, w));
        let inv_tau = 1.0 / self.temperature;
        let mut out = vec![0f32; n];
        for (slot, idx) in points_by_slot(&self.slots) {
            let ug = gather_points(u, &idx, t * d);
            let (e, inv) = upsample_cells(&raw[slot * hw * d..(slot + 1) * hw * d], &taps, d);
            let mut g = vec![0f32; idx.len() * t * p];
            gemm(&mut g, &ug, false, &e, true, idx.len() * t, d, p);
            let losses: Vec<f32> = g
                .par_chunks(t * p)
                .zip(&idx)
                .map_init(
                    || vec![0f32; p],
                    |s, (gi, i)| {
                        let lse = point_scores(gi, &inv, inv_tau, s);
                        lse - s[self.targets[*i] as usize] * inv_tau
                    },
                )
                .collect();
            for (i, l) in idx.iter().zip(losses) {
                out[*i] = l;
            }
        }
        tally(Kernel::LossForward, t0);
        Ok((CpuStorage::F32(out), Shape::from(n)))
    }

    fn bwd(
        &self,
        basis: &Tensor,
        raw: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let t0 = std::time::Instant::now();
        let (n, t, d) = basis.dims3()?;
        let (b, h, w, _) = raw.dims4()?;
        let (hw, p) = (h * w, self.pixels.0 * self.pixels.1);
        let (u, r, go) = (values(basis)?, values(raw)?, values(grad)?);
        let taps = pixel_taps(self.pixels, (h, w));
        let inv_tau = 1.0 / self.temperature;
        let mut du = vec![0f32; n * t * d];
        let mut dr = vec![0f32; b * hw * d];
        for (slot, idx) in points_by_slot(&self.slots) {
            let ng = idx.len();
            let ug = gather_points(&u, &idx, t * d);
            let (e, inv) = upsample_cells(&r[slot * hw * d..(slot + 1) * hw * d], &taps, d);
            let mut g = vec![0f32; ng * t * p];
            gemm(&mut g, &ug, false, &e, true, ng * t, d, p);
            // a_ix = dloss_i/ds_ix; then g becomes the gradient wrt G, a g / (|U_iᵀ e| |e|), and
            // coef holds a s / |e|², e(x)'s coefficient in the gradient through 1 / |e(x)|. In
            // whole-row passes (the softmax part, then the target's -1) so that they vectorise.
            let mut coef = vec![0f32; ng * p];
            g.par_chunks_mut(t * p).zip(coef.par_chunks_mut(p)).zip(&idx).for_each_init(
                || vec![0f32; p],
                |s, ((gi, ci), i)| {
                    let target = self.targets[*i] as usize;
                    point_gradient(gi, ci, s, &inv, inv_tau, go[*i] * inv_tau, target);
                },
            );
            let mut dug = vec![0f32; ng * t * d];
            gemm(&mut dug, &g, false, &e, false, ng * t, p, d);
            for (j, i) in idx.iter().enumerate() {
                du[i * t * d..(i + 1) * t * d].copy_from_slice(&dug[j * t * d..(j + 1) * t * d]);
            }
            let mut de = vec![0f32; p * d];
            gemm(&mut de, &g, true, &ug, false, p, ng * t, d);
            let mut csum = vec![0f32; p];
            for row in coef.chunks_exact(p) {
                csum.iter_mut().zip(row).for_each(|(c, v)| *c += v);
            }
            de.par_chunks_mut(d).zip(e.par_chunks(d)).zip(&csum).for_each(|((dex, ex), c)| {
                for (o, ev) in dex.iter_mut().zip(ex) {
                    *o -= c * ev;
                }
            });
            spread_to_cells(&de, &taps, d, &mut dr[slot * hw * d..(slot + 1) * hw * d]);
        }
        let dev = basis.device();
        tally(Kernel::LossBackward, t0);
        Ok((Some(Tensor::from_vec(du, (n, t, d), dev)?), Some(Tensor::from_vec(dr, (b, h, w, d), dev)?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::BASELINE_ONLY;
    use crate::ops::testing::{check_grad, uniform};
    use candle_core::{Device, Var};
    use std::sync::atomic::Ordering;

    #[test]
    fn fused_subspace_info_nce_matches_the_composed_loss_and_its_gradients() {
        let dev = Device::Cpu;
        let (n, t, d, p) = (3, 4, 6, 50);
        let f = uniform(-1f32, 1f32, (n, t, d), 8);
        let mask = Tensor::ones((n, t), candle_core::DType::F32, &dev).unwrap();
        let basis = crate::loss::gram_schmidt(&f, &mask).unwrap();
        let e = uniform(-1f32, 1f32, (p, d), 9);
        let targets = vec![3u32, 17, 49];
        let tau = 0.05;
        let composed = |b: &Tensor, e: &Tensor| -> Result<Tensor> {
            let sim = crate::loss::subspace_similarity(b, e)?;
            crate::loss::info_nce(&sim, &targets, &[1.0; 3], tau)
        };
        let fused = |b: &Tensor, e: &Tensor| -> Result<Tensor> {
            b.apply_op2(e, SubspaceInfoNce { targets: targets.clone(), temperature: tau as f32 })?.mean_all()
        };
        let ve = same_loss_and_gradients(composed, fused, &basis, &e);
        check_grad(|x| fused(&basis, x), &ve, &[0, 40, 133, 299]);
    }

    /// Checks that two losses of `(basis, embeddings)` agree in value and in both gradients;
    /// returns the embeddings as a variable for further checks.
    fn same_loss_and_gradients(
        reference: impl Fn(&Tensor, &Tensor) -> Result<Tensor>,
        ours: impl Fn(&Tensor, &Tensor) -> Result<Tensor>,
        basis: &Tensor,
        e: &Tensor,
    ) -> Var {
        let a = reference(basis, e).unwrap().to_scalar::<f32>().unwrap();
        let b = ours(basis, e).unwrap().to_scalar::<f32>().unwrap();
        assert!((a - b).abs() < 1e-4 * (1.0 + a.abs()), "{a} vs {b}");
        let vb = Var::from_tensor(basis).unwrap();
        let ve = Var::from_tensor(e).unwrap();
        let ga = reference(vb.as_tensor(), ve.as_tensor()).unwrap().backward().unwrap();
        let gb = ours(vb.as_tensor(), ve.as_tensor()).unwrap().backward().unwrap();
        for v in [&vb, &ve] {
            let x = values(ga.get(v.as_tensor()).unwrap()).unwrap();
            let y = values(gb.get(v.as_tensor()).unwrap()).unwrap();
            let scale = x.iter().fold(0f32, |m, v| m.max(v.abs()));
            let err = x.iter().zip(&y).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(scale > 1e-3 && err < 1e-3 * scale, "gradient error {err} of scale {scale}");
        }
        ve
    }

    #[test]
    fn every_instruction_set_gives_the_same_scores() {
        let gi: Vec<f32> = (0..4 * 1000).map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0).collect();
        let inv: Vec<f32> = (0..1000).map(|i| 0.5 + (i % 13) as f32 / 10.0).collect();
        let (mut a, mut b) = (vec![0f32; 1000], vec![0f32; 1000]);
        let best = point_scores(&gi, &inv, 20.0, &mut a);
        BASELINE_ONLY.store(true, Ordering::Relaxed);
        let baseline = point_scores(&gi, &inv, 20.0, &mut b);
        BASELINE_ONLY.store(false, Ordering::Relaxed);
        assert!((best - baseline).abs() <= 1e-6 * best.abs(), "{best} vs {baseline}");
        assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 1e-6 * x.abs().max(1e-6)));
    }

    #[test]
    fn fast_exp_matches_exp() {
        let mut worst = 0f64;
        for i in 0..=20_000 {
            let x = -87.0 + 175.0 * i as f32 / 20_000.0;
            let (a, b) = (f64::from(fast_exp(x)), f64::from(x).exp());
            worst = worst.max((a - b).abs() / b);
        }
        assert!(worst < 5e-7, "relative error {worst}");
        assert_eq!(fast_exp(-1e4), 0.0);
        let s = [0.1f32, 0.5, 0.9];
        let direct: f64 = s.iter().map(|v| (f64::from(*v) * 10.0 - 2.0).exp()).sum();
        assert!((exp_sum(&s, 10.0, 2.0) - direct).abs() < 1e-5 * direct);
    }

    #[test]
    fn raw_subspace_info_nce_matches_the_loss_on_upsampled_pixels() {
        let dev = Device::Cpu;
        let (n, t, d, b, h, w, hp, wp) = (5, 4, 6, 3, 3, 4, 12, 16);
        let f = uniform(-1f32, 1f32, (n, t, d), 10);
        let mask = Tensor::ones((n, t), candle_core::DType::F32, &dev).unwrap();
        let basis = crate::loss::gram_schmidt(&f, &mask).unwrap();
        let raw = uniform(-1f32, 1f32, (b, h, w, d), 11);
        // Two queries of a batch of three, their points interleaved.
        let slots = vec![2u32, 0, 2, 0, 2];
        let targets = vec![5u32, 100, 191, 0, 77];
        let tau = 0.05;
        let upsampled = |u: &Tensor, r: &Tensor| -> Result<Tensor> {
            let px = crate::Encoder::upsample_to_pixels(r, hp, wp)?;
            let mut total = Tensor::zeros((), candle_core::DType::F32, &dev)?;
            for (i, (s, target)) in slots.iter().zip(&targets).enumerate() {
                let e = px.narrow(0, *s as usize, 1)?.reshape((hp * wp, d))?;
                let op = SubspaceInfoNce { targets: vec![*target], temperature: tau };
                total = (total + u.narrow(0, i, 1)?.apply_op2(&e, op)?.sum_all()?)?;
            }
            total / n as f64
        };
        let folded = |u: &Tensor, r: &Tensor| -> Result<Tensor> {
            let op = RawSubspaceInfoNce {
                slots: slots.clone(),
                targets: targets.clone(),
                temperature: tau,
                pixels: (hp, wp),
            };
            u.apply_op2(r, op)?.mean_all()
        };
        let vr = same_loss_and_gradients(upsampled, folded, &basis, &raw);
        check_grad(|x| folded(&basis, x), &vr, &[0, 17, 40, 71, 200]);
        // Mismatched inputs are an error, not a panic.
        let bad = RawSubspaceInfoNce { slots: vec![0], targets: vec![999], temperature: tau, pixels: (hp, wp) };
        assert!(basis.narrow(0, 0, 1).unwrap().apply_op2(&raw, bad).is_err());
        let bad = RawSubspaceInfoNce { slots: vec![3], targets: vec![0], temperature: tau, pixels: (hp, wp) };
        assert!(basis.narrow(0, 0, 1).unwrap().apply_op2(&raw, bad).is_err());
    }
}
