//! Hand-written CPU kernels, as candle custom ops with their backward passes, for the layers
//! whose composition from candle's generic ops was slow: convolutions (candle's strided copies
//! and concatenations for the im2col took most of a training step, and every recorded node costs
//! a zero-fill and an add in backward) and group normalisation (ten broadcasting passes over the
//! activations, twice as many backwards). Measured with `examples/encoder_probe`.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};

/// Nanoseconds spent in each kernel since the last [`take_kernel_times`] (indexed by `Kernel`).
/// Process-wide because candle's custom ops carry no context; only the profiling of examples
/// reads it.
static KERNEL_NANOS: [AtomicU64; 6] = [const { AtomicU64::new(0) }; 6];

/// The hand-written kernels whose time [`take_kernel_times`] reports.
#[derive(Clone, Copy)]
enum Kernel {
    ConvForward,
    ConvBackward,
    NormForward,
    NormBackward,
    LossForward,
    LossBackward,
}

fn tally(kernel: Kernel, since: std::time::Instant) {
    KERNEL_NANOS[kernel as usize].fetch_add(since.elapsed().as_nanos() as u64, Ordering::Relaxed);
}

/// Milliseconds the hand-written kernels spent, summed over every thread of the process, since
/// the previous call (which this one resets), for profiling a training step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct KernelTimes {
    /// Convolution, forward passes.
    pub conv_forward_ms: f64,
    /// Convolution, backward passes.
    pub conv_backward_ms: f64,
    /// Group normalisation, forward passes.
    pub norm_forward_ms: f64,
    /// Group normalisation, backward passes.
    pub norm_backward_ms: f64,
    /// The fused subspace InfoNCE loss, forward passes.
    pub loss_forward_ms: f64,
    /// The fused subspace InfoNCE loss, backward passes.
    pub loss_backward_ms: f64,
}

/// Reads and resets the kernels' time counters (see [`KernelTimes`]).
///
/// ```
/// let t = rayemb_embed::take_kernel_times();
/// println!("convolutions: {:.0} ms forward, {:.0} ms backward", t.conv_forward_ms, t.conv_backward_ms);
/// ```
pub fn take_kernel_times() -> KernelTimes {
    let ms = |k: Kernel| KERNEL_NANOS[k as usize].swap(0, Ordering::Relaxed) as f64 / 1e6;
    KernelTimes {
        conv_forward_ms: ms(Kernel::ConvForward),
        conv_backward_ms: ms(Kernel::ConvBackward),
        norm_forward_ms: ms(Kernel::NormForward),
        norm_backward_ms: ms(Kernel::NormBackward),
        loss_forward_ms: ms(Kernel::LossForward),
        loss_backward_ms: ms(Kernel::LossBackward),
    }
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => Err(candle_core::Error::Msg("custom op needs a contiguous input".into())),
    }
}

fn values(t: &Tensor) -> Result<Vec<f32>> {
    t.contiguous()?.flatten_all()?.to_vec1::<f32>()
}

/// The 3x3 neighbourhoods (zero padded) of `B x H x W x C` as `B·H·W x 9C`, order `(dy, dx, c)`.
fn im2col(x: &[f32], (b, h, w, c): (usize, usize, usize, usize)) -> Vec<f32> {
    let mut out = vec![0f32; b * h * w * 9 * c];
    out.par_chunks_mut(w * 9 * c).enumerate().for_each(|(row, o)| {
        let (n, y) = (row / h, row % h);
        for xx in 0..w {
            for dy in 0..3 {
                let sy = y as isize + dy as isize - 1;
                if sy < 0 || sy >= h as isize {
                    continue;
                }
                for dx in 0..3 {
                    let sx = xx as isize + dx as isize - 1;
                    if sx < 0 || sx >= w as isize {
                        continue;
                    }
                    let src = ((n * h + sy as usize) * w + sx as usize) * c;
                    let dst = (xx * 9 + dy * 3 + dx) * c;
                    o[dst..dst + c].copy_from_slice(&x[src..src + c]);
                }
            }
        }
    });
    out
}

/// The adjoint of [`im2col`]: each input pixel gathers from the nine windows that hold it.
fn col2im(g: &[f32], (b, h, w, c): (usize, usize, usize, usize)) -> Vec<f32> {
    let mut dx = vec![0f32; b * h * w * c];
    dx.par_chunks_mut(w * c).enumerate().for_each(|(row, o)| {
        let (n, y) = (row / h, row % h);
        for xx in 0..w {
            let dst = &mut o[xx * c..xx * c + c];
            for dy in 0..3 {
                let oy = y as isize - dy as isize + 1;
                if oy < 0 || oy >= h as isize {
                    continue;
                }
                for ddx in 0..3 {
                    let ox = xx as isize - ddx as isize + 1;
                    if ox < 0 || ox >= w as isize {
                        continue;
                    }
                    let src = (((n * h + oy as usize) * w + ox as usize) * 9 + dy * 3 + ddx) * c;
                    for (d, s) in dst.iter_mut().zip(&g[src..src + c]) {
                        *d += s;
                    }
                }
            }
        }
    });
    dx
}

/// Space to depth: `B x H x W x C` to `B·(H/k)·(W/k) x k·k·C`, order `(ky, kx, c)`.
fn space_to_depth(x: &[f32], (b, h, w, c): (usize, usize, usize, usize), k: usize) -> Vec<f32> {
    let (ho, wo) = (h / k, w / k);
    let mut out = vec![0f32; b * ho * wo * k * k * c];
    out.par_chunks_mut(wo * k * k * c).enumerate().for_each(|(row, o)| {
        let (n, yo) = (row / ho, row % ho);
        for xo in 0..wo {
            for ky in 0..k {
                let src = ((n * h + yo * k + ky) * w + xo * k) * c;
                let dst = (xo * k + ky) * k * c;
                o[dst..dst + k * c].copy_from_slice(&x[src..src + k * c]);
            }
        }
    });
    out
}

/// The inverse permutation of [`space_to_depth`].
fn depth_to_space(g: &[f32], (b, h, w, c): (usize, usize, usize, usize), k: usize) -> Vec<f32> {
    let (ho, wo) = (h / k, w / k);
    let mut out = vec![0f32; b * h * w * c];
    out.par_chunks_mut(k * w * c).enumerate().for_each(|(row, o)| {
        let (n, yo) = (row / ho, row % ho);
        for ky in 0..k {
            for xo in 0..wo {
                let src = ((((n * ho + yo) * wo + xo) * k) + ky) * k * c;
                let dst = (ky * w + xo * k) * c;
                o[dst..dst + k * c].copy_from_slice(&g[src..src + k * c]);
            }
        }
    });
    out
}

/// `out = op(a) · op(b)` for row-major `a` (`m x k`, or `k x m` when `ta`) and `b` (`k x n`, or
/// `n x k` when `tb`), through faer's GEMM.
///
/// Parallel over blocks of rows of `out` on rayon's pool (or, when `out` has few rows, over
/// blocks of the reduction, summed afterwards) with each block's GEMM sequential: candle, faer
/// and rayon each bring a thread pool, and on two cores their spinning barriers cost more than
/// the arithmetic.
#[allow(clippy::too_many_arguments)]
fn gemm(out: &mut [f32], a: &[f32], ta: bool, b: &[f32], tb: bool, m: usize, k: usize, n: usize) {
    let threads = rayon::current_num_threads().max(1);
    let sub = |rows: std::ops::Range<usize>, red: std::ops::Range<usize>, dst: &mut [f32]| {
        let a =
            if ta { MatRef::from_row_major_slice(a, k, m).transpose() } else { MatRef::from_row_major_slice(a, m, k) };
        let b =
            if tb { MatRef::from_row_major_slice(b, n, k).transpose() } else { MatRef::from_row_major_slice(b, k, n) };
        let a = a.subrows(rows.start, rows.len()).subcols(red.start, red.len());
        let b = b.subrows(red.start, red.len());
        let dst = MatMut::from_row_major_slice_mut(dst, rows.len(), n);
        matmul(dst, Accum::Replace, a, b, 1.0f32, Par::Seq);
    };
    if threads == 1 || m * n * k < 1 << 16 {
        sub(0..m, 0..k, out);
    } else if m >= 64 * threads {
        let block = m.div_ceil(threads * 4);
        out.par_chunks_mut(block * n).enumerate().for_each(|(i, dst)| {
            let r0 = i * block;
            sub(r0..r0 + dst.len() / n, 0..k, dst);
        });
    } else {
        let block = k.div_ceil(threads);
        let partial: Vec<Vec<f32>> = (0..threads)
            .into_par_iter()
            .filter(|i| i * block < k)
            .map(|i| {
                let mut dst = vec![0f32; m * n];
                sub(0..m, i * block..((i + 1) * block).min(k), &mut dst);
                dst
            })
            .collect();
        out.fill(0.0);
        for p in partial {
            out.iter_mut().zip(&p).for_each(|(o, v)| *o += v);
        }
    }
}

/// How a [`ConvOp`] gathers each output pixel's inputs.
#[derive(Clone, Copy)]
pub(crate) enum Window {
    /// 3x3, stride 1, zero padding 1.
    Same3x3,
    /// `k x k` with stride `k` (downsampling).
    Patch(usize),
}

/// A convolution without bias on `B x H x W x C` with weights `taps·C x out`, as one GEMM over
/// the gathered windows; backward is two GEMMs and the gather's adjoint. One graph node instead
/// of the dozen candle would record (each of which costs a zero-fill and an add in backward).
pub(crate) struct ConvOp(pub(crate) Window);

impl ConvOp {
    fn gather(&self, x: &[f32], dims: (usize, usize, usize, usize)) -> Vec<f32> {
        match self.0 {
            Window::Same3x3 => im2col(x, dims),
            Window::Patch(k) => space_to_depth(x, dims, k),
        }
    }

    fn scatter(&self, g: &[f32], dims: (usize, usize, usize, usize)) -> Vec<f32> {
        match self.0 {
            Window::Same3x3 => col2im(g, dims),
            Window::Patch(k) => depth_to_space(g, dims, k),
        }
    }

    fn out_hw(&self, h: usize, w: usize) -> (usize, usize) {
        match self.0 {
            Window::Same3x3 => (h, w),
            Window::Patch(k) => (h / k, w / k),
        }
    }
}

impl CustomOp2 for ConvOp {
    fn name(&self) -> &'static str {
        "conv"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let t0 = std::time::Instant::now();
        let dims = l1.shape().dims4()?;
        let (k, co) = l2.shape().dims2()?;
        let (ho, wo) = self.out_hw(dims.1, dims.2);
        let rows = dims.0 * ho * wo;
        let cols = self.gather(slice(s1, l1)?, dims);
        let mut out = vec![0f32; rows * co];
        gemm(&mut out, &cols, false, slice(s2, l2)?, false, rows, k, co);
        tally(Kernel::ConvForward, t0);
        Ok((CpuStorage::F32(out), Shape::from((dims.0, ho, wo, co))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let t0 = std::time::Instant::now();
        let dims = x.dims4()?;
        let (k, co) = w.dims2()?;
        let (ho, wo) = self.out_hw(dims.1, dims.2);
        let rows = dims.0 * ho * wo;
        let (xv, wv, dy) = (values(x)?, values(w)?, values(grad)?);
        let cols = self.gather(&xv, dims);
        let mut dw = vec![0f32; k * co];
        gemm(&mut dw, &cols, true, &dy, false, k, rows, co);
        let mut dcols = cols;
        gemm(&mut dcols, &dy, false, &wv, true, rows, co, k);
        let dx = self.scatter(&dcols, dims);
        let dev = x.device();
        tally(Kernel::ConvBackward, t0);
        Ok((Some(Tensor::from_vec(dx, dims, dev)?), Some(Tensor::from_vec(dw, (k, co), dev)?)))
    }
}

/// Group normalisation of `B x H x W x C` over each sample's `H x W x C/G` values per group,
/// then `gamma * x + beta` per channel, then (optionally) a ReLU: one pass each way instead of a
/// dozen.
pub(crate) struct GroupNormOp {
    pub(crate) groups: usize,
    pub(crate) eps: f64,
    pub(crate) relu: bool,
}

/// Per (sample, group): mean and 1 / std.
fn group_stats(x: &[f32], b: usize, hw: usize, c: usize, groups: usize, eps: f64) -> Vec<(f32, f32)> {
    let cg = c / groups;
    (0..b * groups)
        .into_par_iter()
        .map(|ng| {
            let (n, g) = (ng / groups, ng % groups);
            let (mut s, mut s2) = (0f64, 0f64);
            for p in 0..hw {
                let base = (n * hw + p) * c + g * cg;
                for v in &x[base..base + cg] {
                    let v = *v as f64;
                    s += v;
                    s2 += v * v;
                }
            }
            let count = (hw * cg) as f64;
            let mean = s / count;
            let var = (s2 / count - mean * mean).max(0.0);
            (mean as f32, (1.0 / (var + eps).sqrt()) as f32)
        })
        .collect()
}

impl CustomOp3 for GroupNormOp {
    fn name(&self) -> &'static str {
        "group_norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let t0 = std::time::Instant::now();
        let (b, h, w, c) = l1.shape().dims4()?;
        let (x, gamma, beta) = (slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?);
        let hw = h * w;
        let cg = c / self.groups;
        let stats = group_stats(x, b, hw, c, self.groups, self.eps);
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(c).enumerate().for_each(|(pix, o)| {
            let n = pix / hw;
            let xs = &x[pix * c..pix * c + c];
            for ch in 0..c {
                let (mean, rstd) = stats[n * self.groups + ch / cg];
                let y = (xs[ch] - mean) * rstd * gamma[ch] + beta[ch];
                o[ch] = if self.relu { y.max(0.0) } else { y };
            }
        });
        tally(Kernel::NormForward, t0);
        Ok((CpuStorage::F32(out), Shape::from((b, h, w, c))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let t0 = std::time::Instant::now();
        let (b, h, w, c) = x.dims4()?;
        let (xv, gv, mut dy) = (values(x)?, values(gamma)?, values(grad)?);
        if self.relu {
            // Through the ReLU: no gradient where the output was clamped.
            let y = values(res)?;
            dy.par_iter_mut().zip(y.par_iter()).for_each(|(d, y)| {
                if *y <= 0.0 {
                    *d = 0.0;
                }
            });
        }
        let (hw, groups) = (h * w, self.groups);
        let cg = c / groups;
        let stats = group_stats(&xv, b, hw, c, groups, self.eps);
        // Per (sample, group): mean of dxhat and of dxhat * xhat.
        let sums: Vec<(f64, f64)> = (0..b * groups)
            .into_par_iter()
            .map(|ng| {
                let (n, g) = (ng / groups, ng % groups);
                let (mean, rstd) = stats[ng];
                let (mut a, mut bsum) = (0f64, 0f64);
                for p in 0..hw {
                    let base = (n * hw + p) * c + g * cg;
                    for k in 0..cg {
                        let xhat = (xv[base + k] - mean) * rstd;
                        let dxhat = dy[base + k] * gv[g * cg + k];
                        a += dxhat as f64;
                        bsum += (dxhat * xhat) as f64;
                    }
                }
                let count = (hw * cg) as f64;
                (a / count, bsum / count)
            })
            .collect();
        let mut dx = vec![0f32; xv.len()];
        dx.par_chunks_mut(c).enumerate().for_each(|(pix, o)| {
            let n = pix / hw;
            for ch in 0..c {
                let ng = n * groups + ch / cg;
                let (mean, rstd) = stats[ng];
                let (ma, mb) = sums[ng];
                let i = pix * c + ch;
                let xhat = (xv[i] - mean) * rstd;
                let dxhat = dy[i] * gv[ch];
                o[ch] = rstd * (dxhat - ma as f32 - xhat * mb as f32);
            }
        });
        // dgamma = sum dy * xhat, dbeta = sum dy, per channel, reduced over pixels in chunks.
        let chunk = 4096;
        let (dgamma, dbeta) = (0..(b * hw).div_ceil(chunk))
            .into_par_iter()
            .map(|k| {
                let mut dg = vec![0f64; c];
                let mut db = vec![0f64; c];
                for pix in k * chunk..((k + 1) * chunk).min(b * hw) {
                    let n = pix / hw;
                    for ch in 0..c {
                        let (mean, rstd) = stats[n * groups + ch / cg];
                        let i = pix * c + ch;
                        dg[ch] += (dy[i] * (xv[i] - mean) * rstd) as f64;
                        db[ch] += dy[i] as f64;
                    }
                }
                (dg, db)
            })
            .reduce(
                || (vec![0f64; c], vec![0f64; c]),
                |(mut a, mut b), (c2, d2)| {
                    a.iter_mut().zip(&c2).for_each(|(x, y)| *x += y);
                    b.iter_mut().zip(&d2).for_each(|(x, y)| *x += y);
                    (a, b)
                },
            );
        tally(Kernel::NormBackward, t0);
        let dev = x.device();
        let to = |v: Vec<f64>| Tensor::from_vec(v.into_iter().map(|x| x as f32).collect::<Vec<_>>(), c, dev);
        Ok((Some(Tensor::from_vec(dx, (b, h, w, c), dev)?), Some(to(dgamma)?), Some(to(dbeta)?)))
    }
}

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

/// The two taps of 1D linear interpolation from `inp` samples to `out`: output sample `o` reads
/// `w0 · in[i0] + w1 · in[i1]`, sample `i` of a grid of `n` covering `[i, i + 1)` in units of its
/// own pitch (centres at `i + 0.5`), clamped at the outer centres.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Taps {
    pub(crate) i0: usize,
    pub(crate) w0: f32,
    pub(crate) i1: usize,
    pub(crate) w1: f32,
}

/// [`Taps`] of every output sample.
pub(crate) fn linear_taps(out: usize, inp: usize) -> Vec<Taps> {
    let scale = inp as f64 / out as f64;
    (0..out)
        .map(|o| {
            let x = ((o as f64 + 0.5) * scale - 0.5).clamp(0.0, (inp - 1) as f64);
            let i0 = x.floor() as usize;
            let f = (x - i0 as f64) as f32;
            Taps { i0, w0: 1.0 - f, i1: (i0 + 1).min(inp - 1), w1: f }
        })
        .collect()
}

/// [`SubspaceInfoNce`] on the encoder's raw `h x w x D` cells instead of `H x W x D` pixel
/// embeddings, with the bilinear upsampling to pixels folded in: because interpolation is linear,
/// `Uᵀ e(x)` is the interpolation of `Uᵀ r(c)` over the four cells `c` around `x`, so the
/// expensive product is taken at cell resolution (16x fewer columns at stride 4) and only the
/// per-pixel scores at pixel resolution. The values are those of
/// `subspace_info_nce(basis, upsample_to_pixels(raw))`; the backward skips the pixels whose
/// softmax weight underflowed to zero (nearly all of them at τ = 1e-4).
pub(crate) struct RawSubspaceInfoNce {
    pub(crate) targets: Vec<u32>,
    pub(crate) temperature: f32,
    /// `(H, W)`, the pixel grid.
    pub(crate) pixels: (usize, usize),
}

/// A pixel's four cells (flat indices) and their bilinear weights.
type PixelTaps = ([usize; 4], [f32; 4]);

/// Channel `k` of interleaved `values` (`stride` channels per cell) interpolated at a pixel.
#[inline(always)]
fn at_pixel(values: &[f32], (c, wt): &PixelTaps, stride: usize, k: usize) -> f32 {
    wt[0] * values[c[0] * stride + k]
        + wt[1] * values[c[1] * stride + k]
        + wt[2] * values[c[2] * stride + k]
        + wt[3] * values[c[3] * stride + k]
}

/// The [`PixelTaps`] of each pixel, row-major pixels.
fn pixel_taps((hp, wp): (usize, usize), (h, w): (usize, usize)) -> Vec<PixelTaps> {
    let (ty, tx) = (linear_taps(hp, h), linear_taps(wp, w));
    let mut out = Vec::with_capacity(hp * wp);
    for a in &ty {
        for b in &tx {
            out.push((
                [a.i0 * w + b.i0, a.i0 * w + b.i1, a.i1 * w + b.i0, a.i1 * w + b.i1],
                [a.w0 * b.w0, a.w0 * b.w1, a.w1 * b.w0, a.w1 * b.w1],
            ));
        }
    }
    out
}

impl RawSubspaceInfoNce {
    fn dims(&self, l1: &Layout, l2: &Layout) -> Result<(usize, usize, usize, usize, usize)> {
        let (n, t, d) = l1.shape().dims3()?;
        let (h, w, d2) = l2.shape().dims3()?;
        let p = self.pixels.0 * self.pixels.1;
        if d != d2 || self.targets.len() != n || self.targets.iter().any(|x| *x as usize >= p) || h * w == 0 {
            return Err(candle_core::Error::Msg("raw_subspace_info_nce: mismatched shapes or targets".into()));
        }
        Ok((n, t, d, h, w))
    }

    /// The cell products `Uᵀ r` (`N·T x h·w`), the pixel taps and `1 / |e(x)|` per pixel.
    fn prepare(
        &self,
        u: &[f32],
        raw: &[f32],
        (n, t, d, h, w): (usize, usize, usize, usize, usize),
    ) -> (Vec<f32>, Vec<PixelTaps>, Vec<f32>) {
        let hw = h * w;
        let mut g = vec![0f32; n * t * hw];
        gemm(&mut g, u, false, raw, true, n * t, d, hw);
        let taps = pixel_taps(self.pixels, (h, w));
        let inv: Vec<f32> = taps
            .par_iter()
            .map(|tap| {
                let e2: f32 = (0..d).map(|k| at_pixel(raw, tap, d, k).powi(2)).sum();
                1.0 / (e2 + 1e-12).sqrt()
            })
            .collect();
        (g, taps, inv)
    }

    /// One point's scores over all pixels into `s` and their log-sum-exp at `1 / τ`.
    fn point_scores(gi: &[f32], hw: usize, taps: &[PixelTaps], inv: &[f32], inv_tau: f32, s: &mut [f32]) -> f32 {
        let t = gi.len() / hw;
        let mut max = f32::NEG_INFINITY;
        for (x, sx) in s.iter_mut().enumerate() {
            let proj: f32 = (0..t).map(|k| at_pixel(&gi[k * hw..(k + 1) * hw], &taps[x], 1, 0).powi(2)).sum();
            *sx = (proj + 1e-12).sqrt() * inv[x];
            max = max.max(*sx * inv_tau);
        }
        max + exp_sum(s, inv_tau, max).ln() as f32
    }
}

/// `Σ exp(scale · s - shift)` in lanes of 16 that the compiler vectorises.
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
    let xc = x.clamp(-87.0, 88.0);
    let n = (xc * LOG2E + 0.5).floor();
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
        let dims = self.dims(l1, l2)?;
        let (n, t, _, h, w) = dims;
        let hw = h * w;
        let p = self.pixels.0 * self.pixels.1;
        let (g, taps, inv) = self.prepare(slice(s1, l1)?, slice(s2, l2)?, dims);
        let inv_tau = 1.0 / self.temperature;
        let out: Vec<f32> = (0..n)
            .into_par_iter()
            .map_init(
                || vec![0f32; p],
                |s, i| {
                    let lse = Self::point_scores(&g[i * t * hw..(i + 1) * t * hw], hw, &taps, &inv, inv_tau, s);
                    lse - s[self.targets[i] as usize] * inv_tau
                },
            )
            .collect();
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
        let (h, w, _) = raw.dims3()?;
        let (hw, p) = (h * w, self.pixels.0 * self.pixels.1);
        let (u, r, go) = (values(basis)?, values(raw)?, values(grad)?);
        let (g, taps, inv) = self.prepare(&u, &r, (n, t, d, h, w));
        let inv_tau = 1.0 / self.temperature;
        // Per point: dloss/dG at cell resolution (the adjoint of the interpolation) and, per
        // pixel, the coefficient c_x of e(x) in the gradient through 1 / |e(x)|.
        let mut dg = vec![0f32; n * t * hw];
        let mut coef = vec![0f32; n * p];
        dg.par_chunks_mut(t * hw).zip(coef.par_chunks_mut(p)).enumerate().for_each_init(
            || (vec![0f32; p], vec![0f32; t]),
            |(s, v), (i, (dgi, ci))| {
                let gi = &g[i * t * hw..(i + 1) * t * hw];
                let lse = Self::point_scores(gi, hw, &taps, &inv, inv_tau, s);
                let target = self.targets[i] as usize;
                for x in 0..p {
                    let soft = fast_exp(s[x] * inv_tau - lse);
                    let a = go[i] * (soft - f32::from(u8::from(x == target))) * inv_tau;
                    if a == 0.0 {
                        continue;
                    }
                    let (c, wt) = &taps[x];
                    let mut proj = 0f32;
                    for (k, vk) in v.iter_mut().enumerate() {
                        *vk = at_pixel(&gi[k * hw..(k + 1) * hw], &taps[x], 1, 0);
                        proj += *vk * *vk;
                    }
                    let scale = a * inv[x] / (proj + 1e-12).sqrt();
                    for (k, vk) in v.iter().enumerate() {
                        let b = vk * scale;
                        let dk = &mut dgi[k * hw..(k + 1) * hw];
                        for j in 0..4 {
                            dk[c[j]] += wt[j] * b;
                        }
                    }
                    ci[x] = a * s[x] * inv[x] * inv[x];
                }
            },
        );
        let mut du = vec![0f32; n * t * d];
        gemm(&mut du, &dg, false, &r, false, n * t, hw, d);
        let mut dr = vec![0f32; hw * d];
        gemm(&mut dr, &dg, true, &u, false, hw, n * t, d);
        // Through the norms: de(x) = -(Σ_i c_ix) e(x), spread back over the pixel's cells.
        for (x, tap) in taps.iter().enumerate() {
            let cx: f32 = (0..n).map(|i| coef[i * p + x]).sum();
            if cx == 0.0 {
                continue;
            }
            let (c, wt) = tap;
            for k in 0..d {
                let e = at_pixel(&r, tap, d, k);
                for j in 0..4 {
                    dr[c[j] * d + k] -= cx * wt[j] * e;
                }
            }
        }
        let dev = basis.device();
        tally(Kernel::LossBackward, t0);
        Ok((Some(Tensor::from_vec(du, (n, t, d), dev)?), Some(Tensor::from_vec(dr, (h, w, d), dev)?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};

    /// A seeded uniform tensor (candle's CPU `rand` cannot be seeded; these tests must not be
    /// flaky: a finite difference across a ReLU kink fails).
    fn uniform(lo: f32, hi: f32, shape: impl Into<Shape>, seed: u64) -> Tensor {
        let shape = shape.into();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let v: Vec<f32> = (0..shape.elem_count()).map(|_| rng.random_range(lo..hi)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// Central finite differences of `f` at `x` along a few coordinates, against autograd.
    fn check_grad(f: impl Fn(&Tensor) -> Result<Tensor>, x: &Var, coords: &[usize]) {
        let loss = f(x.as_tensor()).unwrap();
        let grads = loss.backward().unwrap();
        let g = values(grads.get(x.as_tensor()).unwrap()).unwrap();
        let base = values(x.as_tensor()).unwrap();
        for &i in coords {
            let eps = 1e-2f32;
            let mut plus = base.clone();
            plus[i] += eps;
            let mut minus = base.clone();
            minus[i] -= eps;
            let shape = x.as_tensor().shape().clone();
            let dev = Device::Cpu;
            let lp = f(&Tensor::from_vec(plus, shape.clone(), &dev).unwrap()).unwrap().to_scalar::<f32>().unwrap();
            let lm = f(&Tensor::from_vec(minus, shape, &dev).unwrap()).unwrap().to_scalar::<f32>().unwrap();
            let fd = (lp - lm) / (2.0 * eps);
            assert!((fd - g[i]).abs() < 2e-2 * (1.0 + fd.abs()), "coord {i}: fd {fd} vs autograd {}", g[i]);
        }
    }

    /// The reference convolution from candle's own ops (shifted copies, concatenation, matmul).
    fn reference_conv(x: &Tensor, w: &Tensor, window: Window) -> Result<Tensor> {
        let (b, h, wd, c) = x.dims4()?;
        let cols = match window {
            Window::Same3x3 => {
                let padded = x.pad_with_zeros(1, 1, 1)?.pad_with_zeros(2, 1, 1)?;
                let mut parts = vec![];
                for dy in 0..3 {
                    for dx in 0..3 {
                        parts.push(padded.narrow(1, dy, h)?.narrow(2, dx, wd)?);
                    }
                }
                Tensor::cat(&parts, 3)?.reshape((b * h * wd, 9 * c))?
            }
            Window::Patch(k) => x
                .reshape((b, h / k, k, wd / k, k, c))?
                .permute((0, 1, 3, 2, 4, 5))?
                .reshape((b * (h / k) * (wd / k), k * k * c))?,
        };
        cols.matmul(w)
    }

    #[test]
    fn kernel_times_count_the_kernels_that_ran() {
        let x = uniform(-1f32, 1f32, (1, 64, 64, 16), 7);
        let w = uniform(-1f32, 1f32, (9 * 16, 16), 8);
        let before = take_kernel_times();
        let y = x.apply_op2(&w, ConvOp(Window::Same3x3)).unwrap();
        assert_eq!(y.dims4().unwrap(), (1, 64, 64, 16));
        // Other tests' kernels may run meanwhile and add to the counters, never take from them.
        assert!(take_kernel_times().conv_forward_ms > 0.0, "before: {before:?}");
    }

    #[test]
    fn convolutions_match_candle_ops_and_their_gradients() {
        for (window, taps) in [(Window::Same3x3, 9), (Window::Patch(2), 4)] {
            let x = uniform(-1f32, 1f32, (2, 6, 4, 3), 1);
            let w = uniform(-1f32, 1f32, (taps * 3, 5), 2);
            let ours = x.apply_op2(&w, ConvOp(window)).unwrap().flatten_all().unwrap();
            let reference = reference_conv(&x, &w, window).unwrap().flatten_all().unwrap();
            let diff = (ours - reference).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(diff < 1e-5, "{diff}");
            let (ho, wo) = if taps == 9 { (6, 4) } else { (3, 2) };
            let weights = uniform(-1f32, 1f32, (2, ho, wo, 5), 3);
            let vx = Var::from_tensor(&x).unwrap();
            check_grad(|t| t.apply_op2(&w, ConvOp(window))?.mul(&weights)?.sum_all(), &vx, &[0, 7, 33, 140]);
            let vw = Var::from_tensor(&w).unwrap();
            check_grad(|t| x.apply_op2(t, ConvOp(window))?.mul(&weights)?.sum_all(), &vw, &[0, 4, 11]);
        }
    }

    #[test]
    fn group_norm_normalises_and_its_gradients_match_finite_differences() {
        let x = uniform(-2f32, 3f32, (2, 3, 3, 8), 4);
        let gamma = uniform(0.5f32, 1.5f32, 8, 5);
        let beta = uniform(-1f32, 1f32, 8, 6);
        let y = x
            .apply_op3(
                &gamma.ones_like().unwrap(),
                &gamma.zeros_like().unwrap(),
                GroupNormOp { groups: 2, eps: 1e-5, relu: false },
            )
            .unwrap();
        // Each (sample, group) has mean 0 and variance 1.
        let yg = y.reshape((2, 9, 2, 4)).unwrap();
        let mean = yg.mean_keepdim((1, 3)).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        let var = yg.sqr().unwrap().mean_keepdim((1, 3)).unwrap();
        let var_err = (var - 1.0).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(mean < 1e-5 && var_err < 1e-3, "{mean} {var_err}");
        let weights = uniform(-1f32, 1f32, (2, 3, 3, 8), 7);
        let vx = Var::from_tensor(&x).unwrap();
        check_grad(
            |t| t.apply_op3(&gamma, &beta, GroupNormOp { groups: 2, eps: 1e-5, relu: false })?.mul(&weights)?.sum_all(),
            &vx,
            &[0, 5, 40, 143],
        );
        check_grad(
            |t| t.apply_op3(&gamma, &beta, GroupNormOp { groups: 2, eps: 1e-5, relu: true })?.mul(&weights)?.sum_all(),
            &vx,
            &[1, 6, 41, 140],
        );
        let vg = Var::from_tensor(&gamma).unwrap();
        check_grad(
            |t| x.apply_op3(t, &beta, GroupNormOp { groups: 2, eps: 1e-5, relu: false })?.mul(&weights)?.sum_all(),
            &vg,
            &[0, 3, 7],
        );
    }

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
        let (n, t, d, h, w, hp, wp) = (3, 4, 6, 3, 4, 12, 16);
        let f = uniform(-1f32, 1f32, (n, t, d), 10);
        let mask = Tensor::ones((n, t), candle_core::DType::F32, &dev).unwrap();
        let basis = crate::loss::gram_schmidt(&f, &mask).unwrap();
        let raw = uniform(-1f32, 1f32, (h, w, d), 11);
        let targets = vec![5u32, 100, 191];
        let tau = 0.05;
        let upsampled = |b: &Tensor, r: &Tensor| -> Result<Tensor> {
            let px = crate::Encoder::upsample_to_pixels(&r.unsqueeze(0)?, hp, wp)?.reshape((hp * wp, d))?;
            b.apply_op2(&px, SubspaceInfoNce { targets: targets.clone(), temperature: tau })?.mean_all()
        };
        let folded = |b: &Tensor, r: &Tensor| -> Result<Tensor> {
            b.apply_op2(r, RawSubspaceInfoNce { targets: targets.clone(), temperature: tau, pixels: (hp, wp) })?
                .mean_all()
        };
        let vr = same_loss_and_gradients(upsampled, folded, &basis, &raw);
        check_grad(|x| folded(&basis, x), &vr, &[0, 17, 40, 71]);
        // Mismatched inputs are an error, not a panic.
        let bad = RawSubspaceInfoNce { targets: vec![999], temperature: tau, pixels: (hp, wp) };
        assert!(basis.narrow(0, 0, 1).unwrap().apply_op2(&raw, bad).is_err());
    }
}
