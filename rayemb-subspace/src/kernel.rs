//! The exact rescoring kernel: `sim^2` of one subspace over a run of pixels, with SIMD along
//! pixels. Every search rescores with it (the peak and its neighbourhood, the second peak, the
//! coarse-to-fine refinement, the heatmap); the exhaustive pass uses a GEMM instead.

use faer::traits::pulp::{Arch, Simd, WithSimd};

use crate::embedding::EmbeddingMap;

/// Exact `sim^2` of one subspace (`basis`: `D x cols` column-major) at the flat pixels
/// `start..start + out.len()` of `map`, vectorised along pixels (the rescoring behind the peak
/// refinements; the exhaustive pass uses the GEMM instead).
pub(crate) fn score_run(map: &EmbeddingMap, basis: &[f32], cols: usize, start: usize, out: &mut [f32]) {
    Arch::new().dispatch(ScoreRun { map, basis, cols, start, out });
}

struct ScoreRun<'a> {
    map: &'a EmbeddingMap,
    basis: &'a [f32],
    cols: usize,
    start: usize,
    out: &'a mut [f32],
}

/// Basis columns accumulated per sweep over the channels by [`score_run`].
const RUN_COLS: usize = 4;

impl WithSimd for ScoreRun<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        let ScoreRun { map, basis, cols, start, out } = self;
        let d = map.dim();
        out.fill(0.0);
        let mut k0 = 0;
        while k0 < cols {
            let chunk = &basis[k0 * d..];
            match cols - k0 {
                1 => add_squares::<S, 1>(simd, map, chunk, start, out),
                2 => add_squares::<S, 2>(simd, map, chunk, start, out),
                3 => add_squares::<S, 3>(simd, map, chunk, start, out),
                _ => add_squares::<S, RUN_COLS>(simd, map, chunk, start, out),
            }
            k0 += RUN_COLS;
        }
        let inv = &map.inv_norm_sq()[start..start + out.len()];
        for (o, &w) in out.iter_mut().zip(inv) {
            *o *= w;
        }
    }
}

/// `out[x] += sum_{k < R} (u_k . e(start + x))^2` for the first `R` columns of `basis`, two
/// vectors of pixels at a time so that each broadcast basis entry feeds two FMAs.
#[inline(always)]
fn add_squares<S: Simd, const R: usize>(simd: S, map: &EmbeddingMap, basis: &[f32], start: usize, out: &mut [f32]) {
    let (p, d) = (map.pixels(), map.dim());
    let lanes = S::F32_LANES;
    let cols: [&[f32]; R] = std::array::from_fn(|k| &basis[k * d..(k + 1) * d]);
    let planes = map.planar();
    let len = out.len();
    let zero = simd.splat_f32s(0.0);
    let mut x = 0;
    while x + 2 * lanes <= len {
        let (mut a0, mut a1) = ([zero; R], [zero; R]);
        for (c, plane) in planes.chunks_exact(p).enumerate() {
            let (ev, _) = S::as_simd_f32s(&plane[start + x..start + x + 2 * lanes]);
            let (e0, e1) = (ev[0], ev[1]);
            for k in 0..R {
                let u = simd.splat_f32s(cols[k][c]);
                a0[k] = simd.mul_add_e_f32s(u, e0, a0[k]);
                a1[k] = simd.mul_add_e_f32s(u, e1, a1[k]);
            }
        }
        let (ov, _) = S::as_mut_simd_f32s(&mut out[x..x + 2 * lanes]);
        let (mut s0, mut s1) = (ov[0], ov[1]);
        for k in 0..R {
            s0 = simd.mul_add_e_f32s(a0[k], a0[k], s0);
            s1 = simd.mul_add_e_f32s(a1[k], a1[k], s1);
        }
        ov[0] = s0;
        ov[1] = s1;
        x += 2 * lanes;
    }
    while x < len {
        let n = lanes.min(len - x);
        let mut a = [zero; R];
        for (c, plane) in planes.chunks_exact(p).enumerate() {
            let e = simd.partial_load_f32s(&plane[start + x..start + x + n]);
            for k in 0..R {
                a[k] = simd.mul_add_e_f32s(simd.splat_f32s(cols[k][c]), e, a[k]);
            }
        }
        let mut s = simd.partial_load_f32s(&out[x..x + n]);
        for ak in a {
            s = simd.mul_add_e_f32s(ak, ak, s);
        }
        simd.partial_store_f32s(&mut out[x..x + n], s);
        x += n;
    }
}
