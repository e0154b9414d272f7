//! Group normalisation with its affine part and an optional ReLU ([`GroupNormOp`]): one pass to
//! gather each group's moments and one to write, each way, where candle's ops made ten
//! broadcasting passes forward and twice as many backward.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::sync::Mutex;

use super::{HostF32, Kernel, non_empty, slice, tally, values};

/// Group normalisation of `B x H x W x C` over each sample's `H x W x C/G` values per group,
/// then `gamma * x + beta` per channel, then (optionally) a ReLU: one pass to gather moments and
/// one to write, each way, instead of a dozen candle ops.
pub(crate) struct GroupNormOp {
    groups: usize,
    eps: f64,
    relu: bool,
    /// Per (sample, group), the forward pass's mean and 1 / std, which the backward reuses.
    stats: Mutex<Vec<(f32, f32)>>,
}

impl GroupNormOp {
    pub(crate) fn new(groups: usize, eps: f64, relu: bool) -> Self {
        Self { groups, eps, relu, stats: Mutex::new(Vec::new()) }
    }
}

/// Pixels per task of the group norm's passes (a task stays within one sample).
const NORM_BLOCK: usize = 1024;

/// `(sample, pixel range)` of each task over `b` samples of `hw` pixels.
fn norm_tasks(b: usize, hw: usize) -> Vec<(usize, std::ops::Range<usize>)> {
    (0..b)
        .flat_map(|n| (0..hw.div_ceil(NORM_BLOCK)).map(move |k| (n, k * NORM_BLOCK..((k + 1) * NORM_BLOCK).min(hw))))
        .collect()
}

/// Per sample and channel, the sums that `moments` gathers over that sample's pixels (`2 x C`
/// per sample: `Σ first`, `Σ second`), reduced in f64 over tasks of [`NORM_BLOCK`] pixels.
fn per_channel_sums(
    b: usize,
    hw: usize,
    c: usize,
    moments: impl Fn(usize, std::ops::Range<usize>, &mut [f32], &mut [f32]) + Sync,
) -> Vec<f64> {
    let tasks = norm_tasks(b, hw);
    let parts: Vec<(usize, Vec<f32>)> = tasks
        .into_par_iter()
        .map(|(n, px)| {
            let mut m = vec![0f32; 2 * c];
            let (m1, m2) = m.split_at_mut(c);
            moments(n, px, m1, m2);
            (n, m)
        })
        .collect();
    let mut sums = vec![0f64; b * 2 * c];
    for (n, m) in parts {
        for (s, v) in sums[n * 2 * c..(n + 1) * 2 * c].iter_mut().zip(&m) {
            *s += f64::from(*v);
        }
    }
    sums
}

multiversion! {
/// Per channel of the pixels `x` (`px x c`): `Σ x` into `m1`, `Σ x²` into `m2`.
fn moments_of(x: &[f32], c: usize, m1: &mut [f32], m2: &mut [f32]) {
    for px in x.chunks_exact(c) {
        for ((a, b), v) in m1.iter_mut().zip(m2.iter_mut()).zip(px) {
            *a += v;
            *b += v * v;
        }
    }
}
}

multiversion! {
/// Per channel: `Σ dy'` into `m1` and `Σ dy' x` into `m2`, `dy'` being `dy` with the ReLU's
/// clamped outputs (`y <= 0`) zeroed when `relu`.
fn grad_moments_of(x: &[f32], y: &[f32], dy: &[f32], c: usize, relu: bool, m1: &mut [f32], m2: &mut [f32]) {
    for ((px, py), pg) in x.chunks_exact(c).zip(y.chunks_exact(c)).zip(dy.chunks_exact(c)) {
        for ch in 0..c {
            let g = if relu && py[ch] <= 0.0 { 0.0 } else { pg[ch] };
            m1[ch] += g;
            m2[ch] += g * px[ch];
        }
    }
}
}

multiversion! {
/// `out = max(a x + b, 0)` (or without the max) per channel, over pixels of `c` channels.
fn affine_rows(x: &[f32], out: &mut [f32], a: &[f32], b: &[f32], relu: bool) {
    let c = a.len();
    for (o, px) in out.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
        for ch in 0..c {
            let v = px[ch] * a[ch] + b[ch];
            o[ch] = if relu && v < 0.0 { 0.0 } else { v };
        }
    }
}
}

multiversion! {
/// `dx = A dy' + B x + C` per channel (`coef` holds `A`, `B`, `C`, `c` each), `dy'` as in
/// [`grad_moments_of`].
fn grad_rows(x: &[f32], y: &[f32], dy: &[f32], dx: &mut [f32], coef: &[f32], relu: bool) {
    let c = coef.len() / 3;
    let (a, rest) = coef.split_at(c);
    let (bc, cc) = rest.split_at(c);
    for (((o, px), py), pg) in dx.chunks_exact_mut(c).zip(x.chunks_exact(c)).zip(y.chunks_exact(c)).zip(dy.chunks_exact(c)) {
        for ch in 0..c {
            let g = if relu && py[ch] <= 0.0 { 0.0 } else { pg[ch] };
            o[ch] = a[ch] * g + bc[ch] * px[ch] + cc[ch];
        }
    }
}
}

/// Per (sample, group) of `B x HW x C`: mean and 1 / std.
fn group_stats(x: &[f32], b: usize, hw: usize, c: usize, groups: usize, eps: f64) -> Vec<(f32, f32)> {
    let sums = per_channel_sums(b, hw, c, |n, px, m1, m2| {
        moments_of(&x[(n * hw + px.start) * c..(n * hw + px.end) * c], c, m1, m2)
    });
    let cg = c / groups;
    let count = (hw * cg) as f64;
    (0..b * groups)
        .map(|ng| {
            let (n, g) = (ng / groups, ng % groups);
            let s = &sums[n * 2 * c..(n + 1) * 2 * c];
            let s1: f64 = s[g * cg..(g + 1) * cg].iter().sum();
            let s2: f64 = s[c + g * cg..c + (g + 1) * cg].iter().sum();
            let mean = s1 / count;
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
        non_empty(l1, "group_norm")?;
        let (x, gamma, beta) = (slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?);
        if self.groups == 0 || c % self.groups != 0 || gamma.len() != c || beta.len() != c {
            return Err(candle_core::Error::Msg("group_norm: channels, groups and affine parameters disagree".into()));
        }
        let hw = h * w;
        let cg = c / self.groups;
        let stats = group_stats(x, b, hw, c, self.groups, self.eps);
        // Per (sample, channel): y = a x + b.
        let mut ab = vec![0f32; b * 2 * c];
        for n in 0..b {
            for ch in 0..c {
                let (mean, rstd) = stats[n * self.groups + ch / cg];
                let a = rstd * gamma[ch];
                ab[n * 2 * c + ch] = a;
                ab[n * 2 * c + c + ch] = beta[ch] - mean * a;
            }
        }
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(hw * c).zip(x.par_chunks(hw * c)).zip(ab.par_chunks(2 * c)).for_each(|((o, xs), ab)| {
            o.par_chunks_mut(NORM_BLOCK * c).zip(xs.par_chunks(NORM_BLOCK * c)).for_each(|(o, xs)| {
                affine_rows(xs, o, &ab[..c], &ab[c..], self.relu);
            });
        });
        *self.stats.lock().map_err(|_| candle_core::Error::Msg("group_norm: poisoned statistics".into()))? = stats;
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
        let (hw, groups) = (h * w, self.groups);
        let cg = c / groups;
        let (x, res, grad) = (x.contiguous()?, res.contiguous()?, grad.contiguous()?);
        let (xh, yh, gh) = (HostF32::of(&x), HostF32::of(&res), HostF32::of(&grad));
        let (xv, yv, dy) = (xh.slice()?, yh.slice()?, gh.slice()?);
        let gv = values(gamma)?;
        // Cloned, not taken: a graph may be differentiated more than once.
        let stats =
            self.stats.lock().map_err(|_| candle_core::Error::Msg("group_norm: poisoned statistics".into()))?.clone();
        if stats.len() != b * groups {
            return Err(candle_core::Error::Msg("group_norm: backward without its forward".into()));
        }
        let relu = self.relu;
        let sums = per_channel_sums(b, hw, c, |n, px, m1, m2| {
            let r = (n * hw + px.start) * c..(n * hw + px.end) * c;
            grad_moments_of(&xv[r.clone()], &yv[r.clone()], &dy[r], c, relu, m1, m2)
        });
        let count = (hw * cg) as f64;
        let mut dgamma = vec![0f64; c];
        let mut dbeta = vec![0f64; c];
        // Per (sample, channel): dx = A dy' + B x + C.
        let mut coef = vec![0f32; b * 3 * c];
        for n in 0..b {
            let s = &sums[n * 2 * c..(n + 1) * 2 * c];
            for g in 0..groups {
                let (mean, rstd) = stats[n * groups + g];
                let (mean, rstd) = (f64::from(mean), f64::from(rstd));
                let (mut ma, mut mb) = (0f64, 0f64);
                for ch in g * cg..(g + 1) * cg {
                    let t = rstd * (s[c + ch] - mean * s[ch]); // Σ dy' xhat
                    dgamma[ch] += t;
                    dbeta[ch] += s[ch];
                    ma += f64::from(gv[ch]) * s[ch];
                    mb += f64::from(gv[ch]) * t;
                }
                let (ma, mb) = (ma / count, mb / count);
                for ch in g * cg..(g + 1) * cg {
                    let k = &mut coef[n * 3 * c..(n + 1) * 3 * c];
                    k[ch] = (rstd * f64::from(gv[ch])) as f32;
                    k[c + ch] = (-rstd * rstd * mb) as f32;
                    k[2 * c + ch] = (rstd * (rstd * mean * mb - ma)) as f32;
                }
            }
        }
        let mut dx = vec![0f32; xv.len()];
        let block = NORM_BLOCK * c;
        dx.par_chunks_mut(hw * c).enumerate().for_each(|(n, dxn)| {
            let base = n * hw * c;
            dxn.par_chunks_mut(block).enumerate().for_each(|(k, o)| {
                let r = base + k * block..base + k * block + o.len();
                grad_rows(&xv[r.clone()], &yv[r.clone()], &dy[r], o, &coef[n * 3 * c..(n + 1) * 3 * c], relu);
            });
        });
        tally(Kernel::NormBackward, t0);
        let dev = x.device();
        let to = |v: Vec<f64>| Tensor::from_vec(v.into_iter().map(|x| x as f32).collect::<Vec<_>>(), c, dev);
        Ok((Some(Tensor::from_vec(dx, (b, h, w, c), dev)?), Some(to(dgamma)?), Some(to(dbeta)?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::testing::{check_grad, same_as_reference, uniform};
    use candle_core::Var;

    #[test]
    fn group_norm_normalises_and_its_gradients_match_finite_differences() {
        let x = uniform(-2f32, 3f32, (2, 3, 3, 8), 4);
        let gamma = uniform(0.5f32, 1.5f32, 8, 5);
        let beta = uniform(-1f32, 1f32, 8, 6);
        let y = x
            .apply_op3(&gamma.ones_like().unwrap(), &gamma.zeros_like().unwrap(), GroupNormOp::new(2, 1e-5, false))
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
            |t| t.apply_op3(&gamma, &beta, GroupNormOp::new(2, 1e-5, false))?.mul(&weights)?.sum_all(),
            &vx,
            &[0, 5, 40, 143],
        );
        check_grad(
            |t| t.apply_op3(&gamma, &beta, GroupNormOp::new(2, 1e-5, true))?.mul(&weights)?.sum_all(),
            &vx,
            &[1, 6, 41, 140],
        );
        let vg = Var::from_tensor(&gamma).unwrap();
        check_grad(
            |t| x.apply_op3(t, &beta, GroupNormOp::new(2, 1e-5, false))?.mul(&weights)?.sum_all(),
            &vg,
            &[0, 3, 7],
        );
    }

    #[test]
    fn group_norm_over_many_blocks_matches_candle_ops() {
        // More pixels than one task's block, several samples, with and without the ReLU.
        let (b, h, w, c, groups) = (3, 40, 36, 8, 4);
        let x = (uniform(-2f32, 3f32, (b, h, w, c), 22) * 1.5).unwrap();
        let gamma = uniform(0.5f32, 1.5f32, c, 23);
        let beta = uniform(-1f32, 1f32, c, 24);
        for relu in [false, true] {
            let reference = |t: &[Tensor]| -> Result<Tensor> {
                let xg = t[0].reshape((b, h * w, groups, c / groups))?;
                let mean = xg.mean_keepdim((1, 3))?;
                let centred = xg.broadcast_sub(&mean)?;
                let var = centred.sqr()?.mean_keepdim((1, 3))?;
                let xhat = centred.broadcast_div(&(var + 1e-5)?.sqrt()?)?.reshape((b, h, w, c))?;
                let y = xhat.broadcast_mul(&t[1])?.broadcast_add(&t[2])?;
                if relu { y.relu() } else { Ok(y) }
            };
            let ours = |t: &[Tensor]| t[0].apply_op3(&t[1], &t[2], GroupNormOp::new(groups, 1e-5, relu));
            same_as_reference(reference, ours, &[x.clone(), gamma.clone(), beta.clone()]);
        }
    }
}
